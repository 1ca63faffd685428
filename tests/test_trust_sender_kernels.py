"""The sender checks' compiled verdicts (``sender_verdicts`` of :mod:`refpts_env.fusion._trust_kernels`) equal
the numpy reference (``trust._numpy_verdicts``) and the per-sender loop of ``MisbehaviourScreen._sender_checks``
bit for bit: random poses, distances and speeds exactly at the limits, headings across +-pi, no reference,
NaN and infinite coordinates and times, stale, repeated and future references."""

from __future__ import annotations

import numpy as np
import pytest

import refpts_env.fusion.trust as trust
from refpts_env.fusion.config import PlausibilityConfig
from refpts_env.fusion.result import FusionStats
from refpts_env.kernels import trust_kernels
from refpts_env.types import Pose

KERNELS = trust_kernels()
pytestmark = pytest.mark.skipif(KERNELS is None, reason="numba not installed: only the numpy path runs")
NAN, INF = float("nan"), float("inf")


def _rows(rng: np.random.Generator, cfg: PlausibilityConfig, n: int) -> list[tuple[float, ...]]:
    """Per sender ``(x, y, yaw, t, x0, y0, yaw0, t0)`` around an ego at the origin, with edge cases mixed in."""
    r_max, age = cfg.max_plausible_range_m, cfg.history_max_age_s
    out = []
    for _ in range(n):
        x, y = rng.uniform(-1.2 * r_max, 1.2 * r_max, 2)
        yaw = rng.uniform(-np.pi, np.pi)
        t = float(rng.uniform(0, 10))
        dt = float(rng.choice([0.0, age, 0.5 * age, -0.1, 1.5 * age, float(rng.uniform(0, age))]))
        lim = cfg.v_max * dt + cfg.pos_tol_m
        x0, y0 = x - lim * float(rng.choice([1.0, 0.5, 1.5])), y  # moved exactly the limit, less, more
        yaw0 = yaw - float(rng.choice([np.deg2rad(cfg.max_heading_change_deg), np.pi, -np.pi, 2 * np.pi, 0.1]))
        row = [x, y, yaw, t, x0, y0, yaw0, t - dt]
        kind = int(rng.integers(0, 10))
        if kind == 0:
            row[4:] = [NAN] * 4  # no reference
        elif kind == 1:
            row[int(rng.integers(0, 8))] = float(rng.choice([NAN, INF, -INF]))
        elif kind == 2:
            row[:2] = [r_max, 0.0]  # exactly at the range
        out.append(tuple(float(v) for v in row))
    return out


def _limits(cfg: PlausibilityConfig) -> list[float]:
    return [cfg.max_plausible_range_m, cfg.history_max_age_s, cfg.v_max, cfg.pos_tol_m,
            float(np.deg2rad(cfg.max_heading_change_deg))]  # fmt: skip


@pytest.mark.parametrize("n", [0, 1, 3, 9, 40])
def test_sender_verdicts_equal_numpy(n: int) -> None:
    cfg = PlausibilityConfig()
    rng = np.random.default_rng(97 + n)
    n_far = n_jump = 0
    for _ in range(200):
        rows = _rows(rng, cfg, n)
        flat = [*_limits(cfg), 0.0, 0.0, *(v for r in rows for v in r)]
        out = np.empty((n, 2), bool)
        KERNELS.sender_verdicts(np.array(flat), out)
        ref = trust._numpy_verdicts(flat)
        assert list(map(tuple, out.tolist())) == ref
        n_far += sum(f for f, _ in ref)
        n_jump += sum(j for _, j in ref)
    if n:
        assert n_far > 10 and n_jump > 10


def test_sender_checks_compiled_equals_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """Whole sender checks over frames: the compiled verdicts and the loop drop the same points, count the
    same rejections, leave the same state (references at the limits, NaN poses, returning senders)."""
    cfg = PlausibilityConfig()
    rng = np.random.default_rng(101)
    fast, loop = trust.MisbehaviourScreen(cfg), trust.MisbehaviourScreen(cfg)
    n_rej = 0
    for frame in range(200):
        t = 0.1 * frame
        poses = {}
        for sid in rng.choice(np.arange(1, 7), int(rng.integers(0, 6)), replace=False).tolist():
            prev = loop._senders.get(sid)
            if prev is not None and prev.last_pose is not None and rng.random() < 0.7:
                x0, y0, yaw0 = prev.last_pose
                step = cfg.v_max * (t - prev.last_t) + cfg.pos_tol_m
                x, y = x0 + step * float(rng.choice([0.5, 1.0, 1.01])), y0
                yaw = yaw0 + float(rng.choice([0.1, np.deg2rad(cfg.max_heading_change_deg), 3.0]))
            else:
                x, y = rng.uniform(-500, 500, 2)
                yaw = rng.uniform(-np.pi, np.pi)
            if rng.random() < 0.05:
                x = NAN
            poses[int(sid)] = (float(t - rng.choice([0.0, 0.0, 0.3])), Pose(float(x), float(y), float(yaw)))
        src = np.repeat(np.array(list(poses) or [0], np.int64), 2)
        st_f, st_l = FusionStats(), FusionStats()
        got = fast._sender_checks(poses, Pose(1.0, -2.0, 0.0), src, st_f)
        monkeypatch.setattr(trust, "trust_kernels", lambda: None)
        monkeypatch.setattr(trust, "_BATCH_SENDERS", 10**9)  # the per-sender loop
        ref = loop._sender_checks(poses, Pose(1.0, -2.0, 0.0), src, st_l)
        monkeypatch.undo()
        np.testing.assert_array_equal(got, ref)
        assert st_f.as_dict() == st_l.as_dict()
        for sid, s in loop._senders.items():
            f = fast._senders[sid]
            assert (f.contradicted, f.last_t) == (s.contradicted, s.last_t)
            assert f.last_pose == s.last_pose or (np.isnan(f.last_pose[0]) and np.isnan(s.last_pose[0]))
        n_rej += st_l.n_rejected_range + st_l.n_rejected_motion
    assert n_rej > 50


def test_standing_at_score_ties() -> None:
    """``_standing``'s inline tests equal ``quarantined`` and ``established`` where scores equal the thresholds."""
    rng = np.random.default_rng(7)
    n_tie = 0
    for trial in range(60):
        conf, contra = float(rng.integers(0, 4)), float(rng.integers(0, 4))
        w = 2.0
        tie = (conf + 1.0) / (conf + 1.0 + w * contra)
        cfg = PlausibilityConfig(
            trust_quarantine=trial % 4 != 0, trust_contradiction_weight=w, trust_threshold=tie, trust_established=tie,
            trust_min_confirmed=float(rng.integers(0, 3)), trust_min_contradictions=float(rng.integers(0, 3)),
        )  # fmt: skip
        screen = trust.MisbehaviourScreen(cfg)
        for sid in range(12):
            s = screen._senders[sid] = trust._Trust()
            s.confirmed, s.contradicted = (conf, contra) if sid % 2 else (float(rng.integers(0, 4)), contra)
        ids = list(range(14))  # 12, 13 never judged
        bad = [s for s in ids if screen.quarantined(s)]
        assert screen._standing(ids) == (bad, [s for s in ids if s not in bad and not screen.established(s)])
        n_tie += len(bad) > 0
    assert n_tie > 5
