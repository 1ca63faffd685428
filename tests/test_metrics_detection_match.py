"""match_frame's greedy matching against the devkit order (lexsort on index then score) and loop, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from refpts_env.metrics.detection import match_frame


def _reference(pred_xy: np.ndarray, score: np.ndarray, gt_xy: np.ndarray, th: float) -> tuple[np.ndarray, np.ndarray]:
    """The greedy match as the nuScenes devkit orders it: descending score, ties by later index first."""
    n_p = pred_xy.shape[0]
    gt_of_pred = np.full(n_p, -1, np.int64)
    dist = np.full(n_p, np.nan)
    if n_p == 0 or gt_xy.shape[0] == 0:
        return gt_of_pred, dist
    diff = pred_xy[:, None, :] - gt_xy[None, :, :]
    d = np.hypot(diff[..., 0], diff[..., 1])
    taken: set[int] = set()
    for i in np.lexsort((np.arange(n_p), score))[::-1].tolist():
        best, j_best = np.inf, -1
        for j in range(gt_xy.shape[0]):
            if j not in taken and d[i, j] < th and d[i, j] < best:
                best, j_best = d[i, j], j
        if j_best >= 0:
            gt_of_pred[i], dist[i] = j_best, d[i, j_best]
            taken.add(j_best)
    return gt_of_pred, dist


@pytest.mark.parametrize("seed", range(10))
def test_greedy_match_equals_the_devkit_order(seed: int) -> None:
    rng = np.random.default_rng(seed)
    for n_p, n_g in ((0, 3), (3, 0), (1, 1), (6, 5), (12, 12)):
        gt = rng.uniform(-6.0, 6.0, (n_g, 2))
        # Predictions near the ground truth (contested pairs), tied and signed-zero scores.
        pred = (gt[rng.integers(0, n_g, n_p)] if n_g else rng.uniform(-6, 6, (n_p, 2))) + rng.normal(0, 0.8, (n_p, 2))
        score = rng.choice([0.0, -0.0, 0.3, 0.3, 0.8, 1.0], n_p)
        got, got_d = match_frame(pred, score, gt, 2.0)
        ref, ref_d = _reference(pred, score, gt, 2.0)
        assert got.dtype == ref.dtype and got.tobytes() == ref.tobytes()
        assert got_d.dtype == ref_d.dtype and got_d.tobytes() == ref_d.tobytes()
