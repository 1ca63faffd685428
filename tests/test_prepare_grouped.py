"""prepare._grouped numbers the senders left with points as the cumulative-count formula it replaces did."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

import refpts_env.fusion.prepare as prepare
from refpts_env.types import ObjectSet


def test_grouped_numbers_present_senders_like_the_cumsum_formula() -> None:
    """Random counts with empty senders (first, last, all but one, none): the same group ids (values and
    dtype), sizes and per-sender flags as ``((counts > 0).cumsum() - 1)[sid]`` and ``flags[present]``."""
    rng = np.random.default_rng(5)
    cases = [[0, 3, 0, 2], [4, 0, 0], [0, 0, 1], [2, 5], [0, 7, 0, 0, 0, 1, 0, 0]]
    cases += [rng.integers(0, 3, int(rng.integers(1, 9))).tolist() for _ in range(300)]
    n_partial = 0
    for c in cases:
        counts = np.array(c, np.int64)
        if counts.sum() == 0:
            continue
        sid = np.arange(counts.size).repeat(counts)
        n = int(counts.sum())
        aligned = ObjectSet.from_canonical(
            {
                "pos": np.zeros((n, 3)), "vel": np.zeros((n, 2)), "size": np.zeros((n, 3)), "yaw": np.zeros(n),
                "score": np.zeros(n), "cls": np.zeros(n, np.int16), "query": None, "gt_id": np.zeros(n, np.int64),
                "source": np.zeros(n, np.int64), "age": np.zeros(n),
            }
        )  # fmt: skip
        msgs = [SimpleNamespace(fields=0) for _ in c]
        use_vel, use_size = rng.random(counts.size) < 0.5, rng.random(counts.size) < 0.5
        s = prepare._grouped(aligned, sid, counts, None, msgs, c, use_vel, use_size)  # type: ignore[arg-type]
        present = counts > 0
        want = (present.cumsum() - 1)[sid]
        assert s.group.dtype == want.dtype and np.array_equal(s.group, want)
        assert s.sizes == counts[present].tolist()
        assert np.array_equal(s.has_vel, use_vel[present]) and np.array_equal(s.has_size, use_size[present])
        assert s.queries == [None] * int(present.sum())
        n_partial += not present.all()
    assert n_partial > 100
