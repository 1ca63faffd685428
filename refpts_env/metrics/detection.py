"""Per-frame detection precision / recall by BEV centre-distance matching, accumulated over frames.

Used to judge fusion before tracking. Matching within one frame, predictions and
ground truth in the same frame of reference:

* ``"greedy"`` (nuScenes detection style): predictions in descending score order
  each take the nearest still-free ground truth with ``distance < threshold``
  (score ties: the later prediction first, as the devkit's sort does);
* ``"hungarian"``: the assignment with the most pairs under the threshold and,
  among those, the least total distance.

Counts (TP, FP, FN), position errors of matches and per-prediction (score, TP)
records are accumulated, so :meth:`DetectionCounter.summary` also gives a
nuScenes-style average precision: precision interpolated at 101 recall points,
the part above ``min_recall`` and ``min_precision`` averaged and normalised.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.optimize import linear_sum_assignment

from refpts_env.config import ConfigError, check_choice, check_range
from refpts_env.kernels import metrics_kernels


class DetectionMetricError(ValueError):
    """Bad input to :class:`DetectionCounter`; the message names the argument."""


@dataclass(frozen=True)
class DetectionMatchConfig:
    """Matching settings.

    Attributes:
        dist_th: a pair matches only if its BEV centre distance is below this, metres.
        method: ``"greedy"`` (by score, nuScenes detection) or ``"hungarian"``.
        min_recall: AP ignores the precision below this recall (nuScenes: 0.1).
        min_precision: AP subtracts this precision and renormalises (nuScenes: 0.1).
    """

    dist_th: float = 2.0
    method: Literal["greedy", "hungarian"] = "greedy"
    min_recall: float = 0.1
    min_precision: float = 0.1

    def __post_init__(self) -> None:
        check_range("DetectionMatchConfig.dist_th", self.dist_th, 0.0, None, lo_open=True)
        check_choice("DetectionMatchConfig.method", self.method, ("greedy", "hungarian"))
        check_range("DetectionMatchConfig.min_recall", self.min_recall, 0.0, 1.0, hi_open=True)
        check_range("DetectionMatchConfig.min_precision", self.min_precision, 0.0, 1.0, hi_open=True)


#: ``ndarray.all``'s reduction without its Python-level wrapper (True for no elements, as ``all``).
_all_true = np.logical_and.reduce


def _xy(name: str, a: object) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] not in (2, 3):
        raise DetectionMetricError(f"{name} must have shape (N, 2) or (N, 3), got {arr.shape}")
    if not _all_true(np.isfinite(arr), axis=None):
        raise DetectionMetricError(f"{name} must be finite")
    return arr[:, :2]


def match_frame(
    pred_xy: np.ndarray,
    pred_score: np.ndarray,
    gt_xy: np.ndarray,
    dist_th: float = 2.0,
    method: str = "greedy",
) -> tuple[np.ndarray, np.ndarray]:
    """Match one frame's predictions to ground truth.

    Args:
        pred_xy: (P, 2) prediction centres.
        pred_score: (P,) confidences.
        gt_xy: (G, 2) ground-truth centres.
        dist_th: match only below this distance.
        method: ``"greedy"`` or ``"hungarian"``.

    Returns:
        ``(gt_of_pred, dist)``: (P,) matched ground-truth row or -1, and (P,) the
        match distance (NaN when unmatched).
    """
    n_p, n_g = pred_xy.shape[0], gt_xy.shape[0]
    # np.full without its Python wrapper (the same arrays).
    gt_of_pred = np.empty(n_p, np.int64)
    gt_of_pred.fill(-1)
    dist = np.empty(n_p)
    dist.fill(np.nan)
    if n_p == 0 or n_g == 0:
        return gt_of_pred, dist
    diff = pred_xy[:, None, :] - gt_xy[None, :, :]
    d = np.hypot(diff[..., 0], diff[..., 1])
    if method == "hungarian":
        ok = d < dist_th
        big = 2.0 * min(n_p, n_g) * (dist_th + 1.0) + 1.0  # any pair under the threshold beats any invalid one
        rows, cols = linear_sum_assignment(np.where(ok, d, big))
        keep = ok[rows, cols]
        gt_of_pred[rows[keep]] = cols[keep]
    else:
        # Descending score, ties broken by later index first (sorted((v, i))[::-1] in the devkit).
        # (A stable ascending argsort orders equal scores by index, as the lexsort on (index, score) does.)
        order = np.argsort(pred_score, kind="stable")[::-1]
        kernels = metrics_kernels()
        if kernels is not None and d.dtype == np.float64:
            # The loop below, compiled; it also copies the matched distances into dist.
            kernels.greedy_match(d, float(dist_th), order, gt_of_pred, dist)
            return gt_of_pred, dist
        # Candidate distances, inf where a pair cannot match; a taken ground truth's column becomes inf.
        cand = np.where(d < dist_th, d, np.inf)  # (the mask only here: the kernel tests the threshold itself)
        for i in order.tolist():  # inherently sequential: each pick removes a candidate for the next
            row = cand[i]
            j = int(row.argmin())  # the nearest free one, the first on ties
            if row[j] < np.inf:
                gt_of_pred[i] = j
                cand[:, j] = np.inf
    hit = gt_of_pred >= 0
    dist[hit] = d[np.flatnonzero(hit), gt_of_pred[hit]]
    return gt_of_pred, dist


class DetectionCounter:
    """Accumulates detection matches over frames.

    Example:
        >>> c = DetectionCounter()
        >>> c.add(np.array([[0.0, 0.0]]), np.array([0.9]), np.array([[0.5, 0.0]]))
        >>> c.summary()["recall"]
        1.0
    """

    def __init__(self, cfg: DetectionMatchConfig | None = None) -> None:
        self.cfg = DetectionMatchConfig() if cfg is None else cfg
        if not isinstance(self.cfg, DetectionMatchConfig):
            raise ConfigError(f"cfg must be a DetectionMatchConfig, got {type(cfg).__name__}")
        self.tp = 0
        self.fp = 0
        self.fn = 0
        self.frames = 0
        self._err_sum = 0.0
        self._scores: list[np.ndarray] = []
        self._is_tp: list[np.ndarray] = []

    def add(
        self,
        pred_xy: np.ndarray,
        pred_score: np.ndarray,
        gt_xy: np.ndarray,
        pred_cls: np.ndarray | None = None,
        gt_cls: np.ndarray | None = None,
    ) -> None:
        """Add one frame.

        Args:
            pred_xy: (P, 2) or (P, 3) predicted centres.
            pred_score: (P,) confidences.
            gt_xy: (G, 2) or (G, 3) ground-truth centres, same frame as ``pred_xy``.
            pred_cls: optional (P,) classes; with ``gt_cls``, only equal classes match.
            gt_cls: optional (G,) classes.

        Raises:
            DetectionMetricError: on mismatched shapes or non-finite values.
        """
        p = _xy("pred_xy", pred_xy)
        g = _xy("gt_xy", gt_xy)
        s = np.asarray(pred_score, dtype=np.float64).reshape(-1)
        if s.shape[0] != p.shape[0] or not _all_true(np.isfinite(s), axis=None):
            raise DetectionMetricError(f"pred_score must be {p.shape[0]} finite values, got shape {s.shape}")
        if (pred_cls is None) != (gt_cls is None):
            raise DetectionMetricError("give both pred_cls and gt_cls, or neither")
        if pred_cls is None:
            gt_of_pred, dist = match_frame(p, s, g, self.cfg.dist_th, self.cfg.method)
        else:
            gt_of_pred = np.full(p.shape[0], -1, np.int64)
            dist = np.full(p.shape[0], np.nan)
            pc = np.asarray(pred_cls).reshape(-1)
            gc = np.asarray(gt_cls).reshape(-1)
            if pc.shape[0] != p.shape[0] or gc.shape[0] != g.shape[0]:
                raise DetectionMetricError(
                    f"pred_cls/gt_cls must have {p.shape[0]}/{g.shape[0]} entries, got {pc.shape[0]}/{gc.shape[0]}"
                )
            for c in np.unique(np.r_[pc, gc]):
                pi, gi = np.flatnonzero(pc == c), np.flatnonzero(gc == c)
                m, dd = match_frame(p[pi], s[pi], g[gi], self.cfg.dist_th, self.cfg.method)
                gt_of_pred[pi] = np.where(m >= 0, gi[np.maximum(m, 0)] if gi.size else -1, -1)
                dist[pi] = dd
        hit = gt_of_pred >= 0
        n_tp = int(np.count_nonzero(hit))
        self.tp += n_tp
        self.fp += p.shape[0] - n_tp
        self.fn += g.shape[0] - n_tp
        self.frames += 1
        if n_tp:  # (no match adds a sum of nothing, 0.0: a no-op, the sum of distances is never -0.0)
            self._err_sum += float(dist[hit].sum())
        self._scores.append(s)
        self._is_tp.append(hit)

    def average_precision(self) -> float:
        """nuScenes-style AP over everything added (NaN if there was no ground truth)."""
        n_gt = self.tp + self.fn
        if n_gt == 0:
            return float("nan")
        scores = np.concatenate(self._scores) if self._scores else np.zeros(0)
        if scores.size == 0:
            return 0.0
        is_tp = np.concatenate(self._is_tp)
        order = np.lexsort((np.arange(scores.size), scores))[::-1]
        tp = np.cumsum(is_tp[order]).astype(np.float64)
        fp = np.cumsum(~is_tp[order]).astype(np.float64)
        prec = tp / (fp + tp)
        rec = tp / n_gt
        prec_i = np.interp(np.linspace(0, 1, 101), rec, prec, right=0)
        prec_i = prec_i[round(100 * self.cfg.min_recall) + 1 :] - self.cfg.min_precision
        prec_i[prec_i < 0] = 0
        return float(np.mean(prec_i)) / (1.0 - self.cfg.min_precision)

    def summary(self) -> dict[str, float]:
        """Counts and rates: tp, fp, fn, frames, precision, recall, mean_pos_error (m), ap.

        Precision is NaN without predictions, recall NaN without ground truth,
        mean_pos_error NaN without matches.
        """
        n_pred, n_gt = self.tp + self.fp, self.tp + self.fn
        return {
            "tp": float(self.tp),
            "fp": float(self.fp),
            "fn": float(self.fn),
            "frames": float(self.frames),
            "precision": self.tp / n_pred if n_pred else float("nan"),
            "recall": self.tp / n_gt if n_gt else float("nan"),
            "mean_pos_error": self._err_sum / self.tp if self.tp else float("nan"),
            "ap": self.average_precision(),
        }
