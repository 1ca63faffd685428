"""Per-frame inputs built only where read: the planning boxes (``BoxReach``) and the received points' records.

``PlanningMetrics`` passes ``others=None`` for the frames whose boxes no plan can reach; the recorder's
summary must be the same as with every frame's boxes, bit for bit, for any pattern of plans and frame
times. ``FramePipeline`` builds each :class:`ReceivedRefPts` with ``frozen_record``: the same instance.
"""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest

from refpts_env.comm.message import Fields, RefPtsMessage
from refpts_env.env import parallel_env
from refpts_env.fusion import ReceivedRefPts
from refpts_env.metrics.planning import DEFAULT_TIMES, Boxes, BoxReach, PlanningMetricsConfig, PlanningRecorder
from refpts_env.metrics.recorders import PlanningMetrics
from refpts_env.pipeline import _received
from refpts_env.types import ObjectSet, Pose


def _boxes(rng: np.random.Generator, t: float) -> Boxes:
    # Near the ego's path (it drives at 10 m/s along x): plans often hit them, so every step's count matters.
    n = int(rng.integers(0, 5))
    xy = np.column_stack([10.0 * t + rng.uniform(0.0, 40.0, n), rng.uniform(-3.0, 3.0, n)])
    return Boxes(np.arange(n), xy, rng.uniform(-0.3, 0.3, n), np.tile([4.5, 1.9], (n, 1)))


def _feed(rng: np.random.Generator, times: tuple[float, ...], n_frames: int, p_plan: float, jitter: bool):
    """One random episode: per frame (t, plan, oracle plan, pose, boxes)."""
    k = len(times)
    tt = np.asarray(times)
    frames = []
    t = 0.0
    for _ in range(n_frames):
        # Mostly 0.2 s frames; with jitter some 0.1 or 0.5 s gaps and gaps a hair off a waypoint time.
        t += float(rng.choice([0.1, 0.2, 0.2, 0.5, 0.2 + 5e-7])) if jitter else 0.2
        plan = oracle = None
        if rng.uniform() < p_plan:
            plan = np.column_stack([10.0 * tt + rng.normal(0.0, 0.5, k), rng.normal(0.0, 0.5, k)])
            if rng.uniform() < 0.7:
                oracle = np.column_stack([10.0 * tt, np.zeros(k)])
        pose = Pose(10.0 * t, float(rng.normal(0.0, 0.2)), float(rng.normal(0.0, 0.02)))
        frames.append((t, plan, oracle, pose, _boxes(rng, t)))
    return frames


def _summary(frames, times: tuple[float, ...], lazy: bool) -> dict[str, float]:
    rec = PlanningRecorder(PlanningMetricsConfig(times=times, horizons=times))
    reach = BoxReach(times)
    for t, plan, oracle, pose, boxes in frames:
        keep = reach.needs(t, plan is not None) if lazy else True
        rec.add_frame(t, plan, oracle, pose, boxes if keep else None, ego_size=(4.5, 1.9))
    return rec.summary()


def _same(a: dict[str, float], b: dict[str, float]) -> None:
    assert list(a) == list(b)
    for k in a:
        va, vb = a[k], b[k]
        assert (math.isnan(va) and math.isnan(vb)) or va == vb, (k, va, vb)


@pytest.mark.parametrize("seed", range(40))
def test_lazy_boxes_keep_every_planning_metric(seed: int) -> None:
    rng = np.random.default_rng(seed)
    times = DEFAULT_TIMES if seed % 2 else (0.2, 0.4, 1.0)
    p_plan = (0.0, 0.05, 0.2, 0.6, 1.0)[seed % 5]
    frames = _feed(rng, times, int(rng.integers(1, 60)), p_plan, jitter=seed % 3 == 0)
    _same(_summary(frames, times, lazy=True), _summary(frames, times, lazy=False))


def test_lazy_boxes_skip_frames_no_plan_reaches() -> None:
    reach = BoxReach((0.5, 1.0))
    t = [round(0.2 * k, 10) for k in range(1, 16)]
    planned = {2}  # the frame at t = 0.6 s
    need = [reach.needs(v, k in planned) for k, v in enumerate(t)]
    # Nothing before the plan; from it up to the first frame at or after 0.6 + 1.0 s; nothing after.
    assert need == [v >= 0.6 - 1e-9 and v <= 1.6 + 1e-9 for v in t]
    assert not BoxReach((1.0,)).needs(0.2, False)


def _message() -> RefPtsMessage:
    objs = ObjectSet(
        pos=np.array([[1.0, 2.0, 0.0]]),
        vel=np.array([[3.0, 0.0]]),
        size=np.array([[4.5, 1.9, 1.5]]),
        yaw=np.zeros(1),
        score=np.array([0.9]),
        cls=np.zeros(1, np.int16),
    )
    return RefPtsMessage(2, 7, 1.25, Pose(1.0, 2.0, 0.1), Fields.VEL, objs)


def test_received_records_are_the_constructors() -> None:
    assert not hasattr(ReceivedRefPts, "__post_init__")  # frozen_record would skip it
    msg = _message()
    fast = _received(msg)
    ref = ReceivedRefPts(msg.sender_id, msg.sender_pose, msg.timestamp, msg.fields, msg.objects)
    assert type(fast) is ReceivedRefPts
    assert list(fast.__dict__) == [f.name for f in dataclasses.fields(ReceivedRefPts)]
    assert all(fast.__dict__[k] is ref.__dict__[k] for k in ref.__dict__)
    assert pickle.dumps(fast) == pickle.dumps(ref)
    with pytest.raises(dataclasses.FrozenInstanceError):
        fast.sender = 3  # type: ignore[misc]


class _AllBoxes(PlanningMetrics):
    """The planning recorder building every frame's boxes (the reference of the lazy one)."""

    def reset(self, seed: int) -> None:
        super().reset(seed)
        self._reach = {i: _Always() for i in self.egos}


class _Always:
    def needs(self, t: float, planned: bool) -> bool:
        return True


def test_env_planning_metrics_with_lazy_boxes_are_complete() -> None:
    """An env episode with plans on some frames: the recorder's summary equals the all-boxes one."""
    env = parallel_env("highway", pipeline="ground_truth", duration_s=3600.0)
    rng = np.random.default_rng(3)
    lazy, full = PlanningMetrics(env.cfg), _AllBoxes(env.cfg)
    try:
        env.reset(seed=0)
        for r in (lazy, full):
            r.reset(0)
        tt = np.asarray(DEFAULT_TIMES)
        for step in range(40):
            for name in env.agents:
                if step % 9 in (1, 2) or rng.uniform() < 0.1:
                    plan = np.column_stack([tt * rng.uniform(5.0, 30.0), rng.normal(0.0, 1.0, tt.size)])
                    env.record_plan(name, plan, plan + rng.normal(0.0, 0.3, plan.shape))
            env.step(dict.fromkeys(env.agents, 0))
            for r in (lazy, full):
                r.observe(env.record)
        a, b = lazy.summary(), full.summary()
        assert a and list(a) == list(b)
        for name in a:
            assert a[name]["plan_frames"] > 0
            _same(a[name], b[name])
    finally:
        env.close()
