"""The per-frame glue of issue 13 (observation, recorders) computes exactly what the code it replaced computed.

Each rewritten function is checked bit for bit (no tolerance) against a copy of the code it replaced,
kept here as a private reference, on random and edge inputs:

* ``object_table`` / ``ground_truth_observation``: unrolled frame transform (kept rows only, their yaw
  wrapped in Python floats) vs ``objects_to_local`` of every row;
* ``lead_ttc_from_world``: all rows with the ego left out of the path vs ``time_to_collision`` of the
  copied other rows;
* ``match_frame`` (greedy): one candidate matrix with taken columns set to inf vs the per-row free mask;
* ``FrameBoxes.trusted`` / ``Boxes.trusted`` (the recorders' unvalidated constructors) vs the validated
  ones, and the recorders' evaluated ground truth and "other boxes" vs the code they replaced;
* the env's table of decoded discrete actions equals ``ControlConfig.decode``;
* ``fusion_counts`` (infos and the fusion recorder) equals ``dict(FusionStats)``;
* ``FrameRecord.derived`` computes a value once per record and key;
* ``ChannelReport.agent_summaries`` / ``pdrs_by_distance`` and the pipeline's comm counters vs the per-agent
  code (values and pickled bytes), ``ego_vector`` vs its item assignments, ``DetectionCounter`` and
  ``SafetyRecorder.add_frame`` with the faster paths vs the numpy ones.
"""

from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest
from conftest import assert_identical
from test_perception import make_world

from refpts_env import observation
from refpts_env.comm.codec import Codec, CodecConfig
from refpts_env.comm.receiver import Receiver
from refpts_env.comm.report import ChannelReport
from refpts_env.control import DISCRETE_ACTIONS
from refpts_env.env import RefPtsParallelEnv
from refpts_env.frame import AgentFrame, FrameRecord
from refpts_env.fusion.result import FusionStats
from refpts_env.geometry import objects_to_local, wrap_angle
from refpts_env.infos import fusion_counts
from refpts_env.kernels import metrics_kernels
from refpts_env.metrics import detection, safety
from refpts_env.metrics.detection import match_frame
from refpts_env.metrics.planning import Boxes
from refpts_env.metrics.recorders import _eval_boxes, _others
from refpts_env.metrics.safety import collision_partners, lead_ttc_from_world, time_to_collision
from refpts_env.metrics.tracking import FrameBoxes
from refpts_env.observation import OBJ, OBJECT_FEATURES, ObservationConfig, ground_truth_observation, object_table
from refpts_env.perception.config import LocalizationConfig
from refpts_env.perception.localization import Localizer
from refpts_env.types import ObjectSet, Pose, WorldState

EDGES = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1e-300, 119.99999999999999, 120.0, 120.00000000000001])


def _ref_object_table(
    cfg: ObservationConfig, objects: ObjectSet, pose: Pose, track_age: np.ndarray | None = None, exclude_row: int = -1
) -> tuple[np.ndarray, np.ndarray]:
    """``object_table`` as it was before issue 13 (objects_to_local of every row)."""
    m = cfg.max_objects
    table = np.zeros((m, len(OBJECT_FEATURES)), np.float32)
    mask = np.zeros(m, np.int8)
    if len(objects) == 0:
        return table, mask
    local = objects_to_local(objects, pose)
    d = np.hypot(local.pos[:, 0], local.pos[:, 1])
    if exclude_row >= 0:
        d[exclude_row] = np.inf
    keep = np.flatnonzero(d <= cfg.range_m)
    keep = keep[np.argsort(d[keep], kind="stable")][:m]
    k = keep.size
    table[:k, OBJ["x"]] = local.pos[keep, 0]
    table[:k, OBJ["y"]] = local.pos[keep, 1]
    table[:k, OBJ["vx"]] = local.vel[keep, 0]
    table[:k, OBJ["vy"]] = local.vel[keep, 1]
    table[:k, OBJ["length"]] = objects.size[keep, 0]
    table[:k, OBJ["width"]] = objects.size[keep, 1]
    table[:k, OBJ["yaw"]] = local.yaw[keep]
    table[:k, OBJ["score"]] = objects.score[keep]
    table[:k, OBJ["cls"]] = objects.cls[keep]
    if track_age is not None:
        table[:k, OBJ["track_age"]] = track_age[keep]
    mask[:k] = 1
    return table, mask


def _random_objects(rng: np.random.Generator, n: int, edgy: bool, spread: float = 100.0) -> ObjectSet:
    def col(k: int, scale: float) -> np.ndarray:
        a = rng.normal(0.0, scale, (n, k))
        if edgy:
            hit = rng.random((n, k)) < 0.15
            a[hit] = rng.choice(EDGES, int(hit.sum()))
        return a

    return ObjectSet(
        pos=col(3, spread),
        vel=col(2, 20.0),
        size=np.abs(col(3, 3.0)),
        yaw=col(1, 4.0)[:, 0] * rng.choice([1.0, 10.0]),  # sometimes far outside (-pi, pi]: wrap_angle's np.mod path
        score=rng.random(n),
        cls=rng.integers(0, 7, n).astype(np.int16),
    )


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # inf - inf in the edge rows, as in the reference
@pytest.mark.parametrize("edgy", [False, True])
def test_object_table_is_bit_identical_to_the_reference(edgy: bool) -> None:
    rng = np.random.default_rng(3 + edgy)
    for trial in range(400):
        n = int(rng.choice([0, 1, 2, 5, 9, 31, 40, 120]))
        cfg = ObservationConfig(max_objects=int(rng.choice([1, 8, 32])), range_m=float(rng.choice([30.0, 120.0])))
        objs = _random_objects(rng, n, edgy)
        pose = Pose(*rng.normal(0.0, 50.0, 2), float(rng.normal(0.0, 3.0)), float(rng.normal()))
        age = rng.random(n) * 30.0 if trial % 2 else None
        ex = int(rng.integers(-1, n)) if n else -1
        assert_identical(object_table(cfg, objs, pose, age, ex), _ref_object_table(cfg, objs, pose, age, ex))


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.skipif(observation.observation_kernels() is None, reason="numba not installed: only the numpy path runs")
@pytest.mark.parametrize("edgy", [False, True])
def test_object_table_kernel_equals_the_numpy_path(edgy: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled table (and its fallback when a yaw needs np.mod) equals the numpy path bit for bit."""
    rng = np.random.default_rng(30 + edgy)
    cases = []
    for trial in range(300):
        n = int(rng.choice([0, 1, 2, 5, 9, 40, 120]))
        cfg = ObservationConfig(max_objects=int(rng.choice([1, 8, 32])), range_m=float(rng.choice([30.0, 120.0])))
        objs = _random_objects(rng, n, edgy)
        if trial % 3 == 0 and n:  # ties in distance and rows exactly at the range
            pos = objs.pos.copy()
            pos[:, :2] = rng.choice([0.0, 30.0, -30.0, 120.0, 5.0], (n, 2))
            objs = objs.with_(pos=pos)
        pose = Pose(*rng.normal(0.0, 50.0, 2), float(rng.normal(0.0, 3.0)), float(rng.normal()))
        if trial % 3 == 0:
            pose = Pose(0.0, 0.0, 0.0)
        age = rng.random(n) * 30.0 if trial % 2 else None
        ex = int(rng.integers(-1, n)) if n else -1
        cases.append((cfg, objs, pose, age, ex))
    fast = [object_table(*c) for c in cases]
    monkeypatch.setattr(observation, "observation_kernels", lambda: None)
    for c, got in zip(cases, fast, strict=True):
        assert_identical(got, object_table(*c))


def _random_world(rng: np.random.Generator, n: int, n_agents: int = 2) -> WorldState:
    rows = np.column_stack(
        [
            rng.normal(0.0, 60.0, (n, 2)).round(int(rng.integers(0, 3))),  # rounded: ties in distance and gap
            rng.normal(0.0, 1.0, n) * rng.choice([0.0, 1.0, 5.0]),
            rng.uniform(3.5, 14.0, n),
            rng.uniform(1.6, 2.6, n),
            np.full(n, 1.5),
            rng.normal(20.0, 8.0, (n, 2)) * rng.choice([0.0, 1.0]),
        ]
    )
    return make_world([tuple(r) for r in rows], n_agents=n_agents)


def test_ground_truth_observation_is_bit_identical_to_the_reference() -> None:
    rng = np.random.default_rng(11)
    cfg = ObservationConfig(max_objects=16, range_m=60.0)
    for _ in range(100):
        world = _random_world(rng, int(rng.integers(2, 60)))
        rec = FrameRecord(0, 0.0, world, (AgentFrame(True), AgentFrame(True)), "ground_truth")
        for i in range(2):
            obs = ground_truth_observation(cfg, rec, i)
            row = int(world.agent_rows[i])
            ref = _ref_object_table(cfg, world.as_objects(), world.agent_pose(i), None, exclude_row=row)
            assert_identical((obs["objects"], obs["mask"]), ref)


def test_lead_ttc_from_world_equals_time_to_collision_of_the_other_rows() -> None:
    rng = np.random.default_rng(5)
    seen = {"inf": 0, "zero": 0, "finite": 0}
    for _ in range(600):
        world = _random_world(rng, int(rng.integers(1, 40)), n_agents=1)
        margin = float(rng.choice([0.0, 0.5]))
        r = int(world.agent_rows[0])
        keep = np.arange(len(world)) != r
        ref, _ = time_to_collision(
            world.pos[r, :2],
            world.vel[r],
            float(world.size[r, 0]),
            float(world.size[r, 1]),
            float(world.yaw[r]),
            world.pos[keep, :2],
            world.vel[keep],
            world.size[keep, 0],
            world.size[keep, 1],
            world.yaw[keep],
            margin,
        )
        got = lead_ttc_from_world(world, 0, margin)
        assert_identical(got, ref)
        seen["inf" if got == np.inf else "zero" if got == 0.0 else "finite"] += 1
    assert min(seen.values()) >= 10  # every outcome was exercised


def test_collision_partners_without_collisions_is_an_empty_int64_array() -> None:
    for pairs in (np.zeros((0, 2), np.int64), [], np.zeros(0)):
        assert_identical(collision_partners(pairs, 3), np.unique(np.zeros(0, np.int64)))


def _ref_match_greedy(pred_xy: np.ndarray, pred_score: np.ndarray, gt_xy: np.ndarray, dist_th: float) -> tuple:
    """Greedy ``match_frame`` as it was before issue 13 (a free mask per row)."""
    n_p, n_g = pred_xy.shape[0], gt_xy.shape[0]
    gt_of_pred = np.full(n_p, -1, np.int64)
    dist = np.full(n_p, np.nan)
    if n_p == 0 or n_g == 0:
        return gt_of_pred, dist
    diff = pred_xy[:, None, :] - gt_xy[None, :, :]
    d = np.hypot(diff[..., 0], diff[..., 1])
    ok = d < dist_th
    order = np.lexsort((np.arange(n_p), pred_score))[::-1]
    free = np.ones(n_g, bool)
    for i in order:
        cand = np.where(ok[i] & free, d[i], np.inf)
        j = int(np.argmin(cand))
        if np.isfinite(cand[j]):
            gt_of_pred[i] = j
            free[j] = False
    hit = gt_of_pred >= 0
    dist[hit] = d[np.flatnonzero(hit), gt_of_pred[hit]]
    return gt_of_pred, dist


def test_greedy_match_is_bit_identical_to_the_reference() -> None:
    rng = np.random.default_rng(8)
    for _ in range(500):
        n_p, n_g = int(rng.integers(0, 25)), int(rng.integers(0, 25))
        q = float(rng.choice([0.5, 1.0]))  # positions on a grid: equal distances (ties) are common
        pred = (rng.normal(0.0, 6.0, (n_p, 2)) / q).round() * q
        gt = (rng.normal(0.0, 6.0, (n_g, 2)) / q).round() * q
        score = rng.choice([0.3, 0.5, 0.9], n_p)  # equal scores: the later prediction first
        th = float(rng.choice([1.0, 2.0, 4.0]))
        assert_identical(match_frame(pred, score, gt, th, "greedy"), _ref_match_greedy(pred, score, gt, th))


def _ref_estimate(loc: Localizer, true_pose: Pose) -> Pose:
    """``Localizer.estimate`` as it was before issue 13 (numpy arrays of three)."""
    n = loc.rng.standard_normal(6)
    loc.bias = loc.phi * loc.bias + math.sqrt(1.0 - loc.phi**2) * loc._bias_std * n[:3]
    e = loc.bias + loc._white_std * n[3:]
    return Pose(
        true_pose.x + float(e[0]), true_pose.y + float(e[1]), float(wrap_angle(true_pose.yaw + e[2])), true_pose.z
    )


@pytest.mark.parametrize("dt", [0.05, 0.2, 1.0])
def test_localizer_estimate_equals_the_numpy_reference(dt: float) -> None:
    """The estimate in Python floats draws the same numbers and gives the same poses and bias bit for bit
    (large noise: yaws far outside (-pi, pi], wrapped)."""
    cfgs = [
        LocalizationConfig(),
        LocalizationConfig(pos_std_m=3.0, yaw_std_deg=180.0, bias_pos_std_m=2.0, bias_yaw_std_deg=90.0),
    ]
    for k, cfg in enumerate(cfgs):
        fast = Localizer(cfg, np.random.default_rng(k), dt)
        ref = Localizer(cfg, np.random.default_rng(k), dt)
        rng = np.random.default_rng(10 + k)
        for _ in range(300):
            pose = Pose(*rng.normal(0.0, 500.0, 2), float(rng.normal(0.0, 4.0)), float(rng.normal()))
            got, want = fast.estimate(pose), _ref_estimate(ref, pose)
            assert_identical(vars(got), vars(want))
            assert_identical(fast.bias, ref.bias)


needs_metrics_kernels = pytest.mark.skipif(
    metrics_kernels() is None, reason="numba not installed: only the numpy path runs"
)


@needs_metrics_kernels
def test_greedy_match_kernel_equals_the_numpy_loop(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled greedy loop picks what the numpy loop picks: ties, distances exactly at the threshold."""
    rng = np.random.default_rng(18)
    cases = []
    for _ in range(400):
        n_p, n_g = int(rng.integers(0, 25)), int(rng.integers(0, 25))
        q = float(rng.choice([0.5, 1.0]))
        pred = (rng.normal(0.0, 6.0, (n_p, 2)) / q).round() * q
        gt = (rng.normal(0.0, 6.0, (n_g, 2)) / q).round() * q
        score = rng.choice([0.3, 0.5, 0.9], n_p)
        cases.append((pred, score, gt, float(rng.choice([0.5, 1.0, 2.0, 4.0]))))
    fast = [match_frame(*c, "greedy") for c in cases]
    monkeypatch.setattr(detection, "metrics_kernels", lambda: None)
    assert sum(int((g >= 0).sum()) for g, _ in fast) > 500
    for c, got in zip(cases, fast, strict=True):
        assert_identical(got, match_frame(*c, "greedy"))


@needs_metrics_kernels
@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # inf - inf in the edge rows, as in the numpy path
def test_lead_ttc_kernel_equals_the_numpy_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled TTC equals the numpy path: ties in the gap, closed gaps, no lead, NaN and inf sizes."""
    rng = np.random.default_rng(15)
    cases = []
    for trial in range(600):
        world = _random_world(rng, int(rng.integers(1, 40)), n_agents=1)
        if trial % 4 == 0 and len(world) > 1:  # non-finite sizes and positions: NaN gaps (argmin's first NaN)
            size, pos = world.size.copy(), world.pos.copy()
            rows = rng.integers(0, len(world), 2)
            size[rows[0], int(rng.integers(0, 2))] = rng.choice([np.nan, np.inf])
            pos[rows[1], int(rng.integers(0, 2))] = rng.choice([np.nan, np.inf, -np.inf])
            world = dataclasses.replace(world, size=size, pos=pos)
        elif trial % 4 == 1 and len(world) > 2:  # equal gaps: copies of a row's box, at other speeds
            pos, size, yaw, vel = (a.copy() for a in (world.pos, world.size, world.yaw, world.vel))
            src, r = 1, int(world.agent_rows[0])
            pos[src, :2] = pos[r, :2] + 6.0 * np.array([np.cos(yaw[r]), np.sin(yaw[r])])  # the lead, likely
            for dst in rng.integers(2, len(world), 3):
                pos[dst], size[dst], yaw[dst] = pos[src], size[src], yaw[src]
                vel[dst] = rng.normal(20.0, 8.0, 2)
            world = dataclasses.replace(world, pos=pos, size=size, yaw=yaw, vel=vel)
        cases.append((world, float(rng.choice([0.0, 0.5]))))
    fast = [lead_ttc_from_world(w, 0, m) for w, m in cases]
    monkeypatch.setattr(safety, "metrics_kernels", lambda: None)
    for (w, m), got in zip(cases, fast, strict=True):
        assert_identical(got, lead_ttc_from_world(w, 0, m))
    assert len({"nan" if v != v else v for v in fast}) > 20  # many outcomes, NaN among them


def _fields(obj: object, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    return {k: getattr(obj, k) for k in names}


_FB = ("ids", "cls", "xyz", "score", "ego_offset", "num_pts", "size", "yaw", "vel")


def test_trusted_frame_boxes_equal_validated_ones() -> None:
    rng = np.random.default_rng(2)
    for n in (0, 1, 7):
        objs = _random_objects(rng, n, False)
        ids = rng.permutation(1000)[:n].astype(np.int64)
        off = objs.pos[:, :2] - np.array([1.5, -2.0])
        kw = dict(xyz=objs.pos, score=objs.score, ego_offset=off, size=objs.size, yaw=objs.yaw, vel=objs.vel)
        fast = FrameBoxes.trusted(ids=ids, cls_codes=objs.cls, **kw)
        assert_identical(_fields(fast, _FB), _fields(FrameBoxes(ids=ids, cls=objs.cls, **kw), _FB))


def _ref_eval_boxes(record: FrameRecord, i: int, eval_range_m: float) -> tuple[FrameBoxes, np.ndarray]:
    """The recorders' evaluated ground truth as it was before issue 13 (validated boxes)."""
    world = record.world
    pose = record.true_pose(i)
    keep = np.ones(len(world), bool)
    keep[int(world.agent_rows[i])] = False
    off = world.pos[:, :2] - np.array([pose.x, pose.y])
    keep &= np.hypot(off[:, 0], off[:, 1]) <= eval_range_m
    gt = FrameBoxes(
        ids=world.ids[keep],
        cls=world.cls[keep],
        xyz=world.pos[keep],
        size=world.size[keep],
        yaw=world.yaw[keep],
        vel=world.vel[keep],
        score=np.ones(int(keep.sum())),
        ego_offset=off[keep],
    )
    return gt, keep


def test_recorder_ground_truth_equals_the_reference_and_is_shared() -> None:
    rng = np.random.default_rng(4)
    for _ in range(50):
        world = _random_world(rng, int(rng.integers(2, 50)))
        rec = FrameRecord(3, 0.6, world, (AgentFrame(True), AgentFrame(True)))
        for i in range(2):
            gt, keep = _eval_boxes(rec, i, 50.0)
            ref_gt, ref_keep = _ref_eval_boxes(rec, i, 50.0)
            assert_identical((_fields(gt, _FB), keep), (_fields(ref_gt, _FB), ref_keep))
            assert _eval_boxes(rec, i, 50.0)[0] is gt  # computed once per record, ego and range
            row = int(world.agent_rows[i])
            b = Boxes.from_world(world, exclude_ids=(int(world.ids[row]),))
            names = ("ids", "xy", "yaw", "lw")
            assert_identical(_fields(_others(rec, row), names), _fields(b, names))
            assert_identical(_fields(Boxes.trusted(b.ids, b.xy, b.yaw, b.lw), names), _fields(b, names))


def test_record_derived_computes_once_per_key() -> None:
    rec = FrameRecord(0, 0.0, make_world([(0.0, 0.0, 0.0, 4.5, 1.8, 1.5, 0.0, 0.0)]), (AgentFrame(True),))
    calls: list[int] = []

    def compute(v: int) -> int:
        calls.append(v)
        return v * 10

    assert rec.derived(("a", 1), lambda: compute(1)) == 10
    assert rec.derived(("a", 1), lambda: compute(2)) == 10
    assert rec.derived(("a", 2), lambda: compute(2)) == 20
    assert calls == [1, 2]


def test_fusion_counts_equal_dict_of_the_stats() -> None:
    stats = FusionStats(**{f.name: k + 1 for k, f in enumerate(dataclasses.fields(FusionStats))})
    assert_identical(fusion_counts(stats), dict(stats))
    assert_identical(fusion_counts(FusionStats()), dict(FusionStats()))


def test_plain_int_actions_decode_as_the_control_does() -> None:
    env = RefPtsParallelEnv("highway", backend="highway_env")  # no backend is started: nothing to close
    ctl = env.cfg.control
    assert len(env._discrete) == len(DISCRETE_ACTIONS)
    for k in range(len(DISCRETE_ACTIONS)):
        assert_identical(env._discrete[k], ctl.decode(k))
        assert_identical(env._discrete[np.int64(k)], ctl.decode(np.int64(k)))


def _random_report(rng: np.random.Generator, a: int, n_bins: int, p_finite: float) -> ChannelReport:
    """A channel report of ``a`` agents with random counts; AoI finite with probability ``p_finite``."""

    def counts(*shape: int) -> np.ndarray:
        return rng.integers(0, 4, shape) * (rng.random(shape) < 0.6)  # many zeros: nothing tried, nothing lost

    aoi = rng.random((a, a)) * 10.0 ** rng.integers(-3, 3, (a, a)).astype(float)
    aoi[rng.random((a, a)) >= p_finite] = np.inf
    aoi[rng.random((a, a)) < 0.05] = np.nan  # (not a channel's AoI, but left out like inf)
    aoi[rng.random((a, a)) < 0.05] = 0.0
    edges = tuple(float(x) for x in np.cumsum(rng.choice([12.5, 50.0, 100.0], n_bins + 1)) - 12.5)
    tried = counts(a, n_bins)
    return ChannelReport(
        t_start=0.0,
        t_end=0.2,
        packets_offered=counts(a),
        bytes_offered=counts(a) * 700,
        packets_sent=counts(a),
        bytes_sent=counts(a) * 745,
        dropped_queue=counts(a),
        dropped_expired_tx=counts(a),
        packets_delivered=counts(a, a),
        bytes_delivered=counts(a, a) * 700,
        dropped_loss=counts(a, a),
        dropped_expired=counts(a, a),
        dropped_out_of_range=counts(a, a),
        aoi=aoi,
        pdr_bin_edges_m=edges,
        link_tried=tried,
        link_ok=np.minimum(tried, counts(a, n_bins)),
    )


@pytest.mark.parametrize("a", [0, 1, 2, 4, 7, 8, 9, 13])
def test_report_summaries_of_every_agent_equal_the_per_agent_ones(a: int) -> None:
    """``agent_summaries`` / ``pdrs_by_distance`` vs ``agent_summary(i)`` / ``pdr_by_distance(i)``: the same
    values bit for bit and the same pickled bytes (the digest pickles the infos), AoI columns with 0 to ``a``
    finite entries (numpy's mean switches to pairwise sums at 8)."""
    rng = np.random.default_rng(a)
    for trial in range(60):
        rep = _random_report(rng, a, int(rng.integers(0, 5)), float(rng.choice([0.0, 0.5, 0.9, 1.0])))
        want = [rep.agent_summary(i) for i in range(a)]
        got = rep.agent_summaries()
        assert_identical(got, want, f"trial {trial}")
        assert pickle.dumps(got) == pickle.dumps(want)
        pdr_want = [rep.pdr_by_distance(i) for i in range(a)]
        pdr_got = rep.pdrs_by_distance()
        assert_identical(pdr_got, pdr_want, f"trial {trial}")
        assert pickle.dumps(pdr_got) == pickle.dumps(pdr_want)


def test_report_summaries_of_other_shapes_and_dtypes_are_the_per_agent_ones() -> None:
    """Float counts, a float32 AoI or a bin table of another width: each agent summarized on its own."""
    rng = np.random.default_rng(11)
    rep = _random_report(rng, 3, 2, 0.8)
    for other in (
        dataclasses.replace(rep, packets_delivered=rep.packets_delivered + 0.25, bytes_sent=rep.bytes_sent * 1.5),
        dataclasses.replace(rep, aoi=rep.aoi.astype(np.float32)),
        dataclasses.replace(rep, link_tried=rep.link_tried.astype(float) + 0.5),
    ):
        assert_identical(other.agent_summaries(), [other.agent_summary(i) for i in range(3)])
        assert_identical(other.pdrs_by_distance(), [other.pdr_by_distance(i) for i in range(3)])
    narrow = dataclasses.replace(rep, link_tried=rep.link_tried[:, :1], link_ok=rep.link_ok[:, :1])
    with pytest.raises(IndexError):
        narrow.pdr_by_distance(0)
    with pytest.raises(IndexError):
        narrow.pdrs_by_distance()
    empty = dataclasses.replace(rep, link_tried=np.zeros((0, 0), np.int64), link_ok=np.zeros((0, 0), np.int64))
    assert empty.pdrs_by_distance() == [{}, {}, {}] == [empty.pdr_by_distance(i) for i in range(3)]


def test_receiver_rejected_totals_every_reason_but_accepted() -> None:
    rx = Receiver(Codec(CodecConfig()))
    assert rx.rejected == 0
    rx.counts.update(accepted=5, checksum=2, replay=3)
    rx.counts["a_reason_added_later"] = 4
    assert rx.rejected == 9


def test_detection_counter_with_the_kernel_equals_the_numpy_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """``DetectionCounter`` over many frames (some with no match, no prediction or no ground truth), the greedy
    kernel filling the matched distances vs the numpy path: the same counts, error sum and summary."""
    from refpts_env.metrics.detection import DetectionCounter

    rng = np.random.default_rng(23)
    frames = []
    for _ in range(300):
        n_p, n_g = int(rng.integers(0, 12)), int(rng.integers(0, 12))
        pred = (rng.normal(0.0, 5.0, (n_p, 2)) * 2).round() / 2
        frames.append((pred, rng.choice([0.3, 0.6, 0.9], n_p), rng.normal(0.0, 5.0, (n_g, 2)) + 30.0 * (n_g % 3 == 0)))

    def run() -> tuple[dict[str, float], float]:
        c = DetectionCounter()
        for f in frames:
            c.add(*f)
        return c.summary(), c._err_sum

    fast = run()
    monkeypatch.setattr(detection, "metrics_kernels", lambda: None)
    assert fast[0]["tp"] > 200 and fast[0]["fn"] > 200
    assert_identical(fast, run())


def _ref_ego_vector(record: FrameRecord, i: int) -> np.ndarray:
    """``ego_vector`` as it was before issue 13's second round (one item assignment per feature)."""
    world = record.world
    ag = world.agents
    row = int(world.agent_rows[i])
    ego = np.zeros(len(observation.EGO_FEATURES), np.float32)
    e = observation.EGO
    ego[e["speed"]] = float(np.hypot(*world.vel[row]))
    ego[e["accel"]] = record.agents[i].accel
    ego[e["lane_index"]] = ag.lane_index[i]
    ego[e["num_lanes"]] = ag.num_lanes[i]
    ego[e["lane_width"]] = ag.lane_width[i]
    ego[e["lateral_offset"]] = ag.lateral_offset[i]
    ego[e["heading_error"]] = ag.heading_error[i]
    ego[e["dist_to_junction"]] = min(float(ag.dist_to_junction[i]), observation.JUNCTION_NONE)
    ego[e["speed_limit"]] = ag.speed_limit[i]
    ego[e["on_road"]] = float(bool(ag.on_road[i]))
    ego[e["length"]] = world.size[row, 0]
    ego[e["width"]] = world.size[row, 1]
    return ego


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # float32 overflow of the huge edge values, as in the reference
def test_ego_vector_is_bit_identical_to_the_reference() -> None:
    """The ego vector from one list vs the item assignments: random and edge values (NaN, inf, float32 rounding
    ties, huge lane counts, float32 and integer state arrays)."""
    from refpts_env.frame import Decision

    rng = np.random.default_rng(31)
    edges = np.array([np.nan, np.inf, -np.inf, 0.0, -0.0, 1.0 + 2.0**-24, 1.0 + 2.0**-23 + 2.0**-24, 3.5e38, 1e-46])
    for trial in range(200):
        n = int(rng.integers(1, 5))
        world = make_world([tuple(rng.normal(0.0, 10.0, 8)) for _ in range(n)], n_agents=n)

        def col(dtype: type, scale: float, n: int = n, edgy: bool = trial % 2 == 1) -> np.ndarray:
            a = rng.normal(0.0, scale, n)
            if edgy:
                hit = rng.random(n) < 0.3
                a[hit] = rng.choice(edges, int(hit.sum()))
            return a.astype(dtype)

        big = np.array([3, 2**24 + 1, 2**53 + 3])
        ag = dataclasses.replace(
            world.agents,
            lane_index=rng.choice(big, n).astype(rng.choice([np.int64, np.int8])) if trial % 3 else col(float, 2.0),
            num_lanes=rng.choice(big, n),
            lane_width=col(rng.choice([np.float64, np.float32]), 3.0),
            lateral_offset=col(float, 1.0),
            heading_error=col(float, 0.3),
            on_road=rng.random(n) < 0.5,
            dist_to_junction=col(float, 1500.0),
            speed_limit=col(float, 30.0),
        )
        world = dataclasses.replace(world, agents=ag, vel=world.vel * rng.choice([1.0, 1e300]))
        accel = float(rng.choice([0.5, -3.0 + 2.0**-30, np.nan]))
        agents = tuple(AgentFrame(True, decision=Decision(0.0, accel, 0) if k % 2 else None) for k in range(n))
        record = FrameRecord(1, 0.0, world, agents)
        for i in range(n):
            assert_identical(observation.ego_vector(record, i), _ref_ego_vector(record, i))


@pytest.mark.parametrize("kind", [float, np.float64, np.float32])
def test_safety_recorder_checks_floats_and_numpy_scalars_alike(kind: type) -> None:
    """The finiteness checks of ``SafetyRecorder.add_frame`` (math's for Python floats): the same errors."""
    from refpts_env.metrics.safety import SafetyRecorder

    r = SafetyRecorder()
    r.add_frame(kind(0.5), kind(1.0), kind(-1.0), ttc=kind(np.inf))
    for bad in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match="frame time must be finite and increasing"):
            r.add_frame(kind(bad), 2.0, 0.0)
        with pytest.raises(ValueError, match="odometer and accel must be finite"):
            r.add_frame(1.0, kind(bad), 0.0)
        with pytest.raises(ValueError, match="odometer and accel must be finite"):
            r.add_frame(1.0, 2.0, kind(bad))
    with pytest.raises(ValueError, match="ttc must be >= 0"):
        r.add_frame(1.0, 2.0, 0.0, ttc=kind(np.nan))
    with pytest.raises(ValueError, match="ttc must be >= 0"):
        r.add_frame(1.0, 2.0, 0.0, ttc=kind(-1.0))
    r.add_frame(1.0, 2.0, 0.0, ttc=kind(3.0))
    assert r.summary()["min_ttc"] == 3.0 and r.summary()["frames"] == 2.0


def _ref_comm_counters(pl: object, report: ChannelReport, i: int, alive: np.ndarray, in_time: np.ndarray) -> dict:
    """``FramePipeline._comm_counters`` as it was before issue 13 (per-agent summary, int()/float() of items)."""
    c = dict(report.agent_summary(i))
    rx = pl.receivers[i]  # type: ignore[attr-defined]
    c["rejected_total"] = 0 if rx is None else int(rx.rejected)
    c["links"] = {
        pl._names[j]: {  # type: ignore[attr-defined]
            "packets_delivered": int(report.packets_delivered[i, j]),
            "bytes_delivered": int(report.bytes_delivered[i, j]),
            "lost": int(report.dropped_loss[i, j]),
            "expired": int(report.dropped_expired[i, j]),
            "out_of_range": int(report.dropped_out_of_range[i, j]),
            "aoi_s": float(report.aoi[i, j]),
        }
        for j in range(pl.n)  # type: ignore[attr-defined]
        if j != i
    }
    c["channel_busy_ratio"] = float(report.channel_busy_ratio[i])
    c["airtime_s"] = float(report.airtime_s[i])
    c["pdr_by_distance"] = report.pdr_by_distance(i)
    offered = pl._offered  # type: ignore[attr-defined]
    due = int(offered[alive].sum() - (offered[i] if alive[i] else 0))
    c["payload_bytes_due"] = due
    c["payload_bytes_in_time"] = int(in_time[i])
    if due > 0:
        c["payload_delivered_frac"] = int(in_time[i]) / due
    return c


def test_comm_counters_equal_the_per_agent_reference() -> None:
    """The frame's comm counters (summaries in one pass, link counts from the matrices' lists) vs the per-agent
    code they replaced: the same values and pickled bytes, integer and float count matrices, float32 AoI."""
    from refpts_env.pipeline import FramePipeline
    from refpts_env.rng import SeedStreams
    from refpts_env.scenario import load_scenario

    pl = FramePipeline(load_scenario("intersection"))
    pl.reset(SeedStreams(0))
    n = pl.n
    rng = np.random.default_rng(41)
    for trial in range(40):
        rep = _random_report(rng, n, int(rng.integers(0, 4)), float(rng.choice([0.0, 0.6, 1.0])))
        rep = dataclasses.replace(rep, channel_busy_ratio=rng.random(n), airtime_s=rng.random(n) * 1e-3)
        if trial % 4 == 1:
            rep = dataclasses.replace(
                rep, dropped_loss=rep.dropped_loss.astype(float) + 0.5, aoi=rep.aoi.astype(np.float32)
            )
        if trial % 4 == 2:
            rep = dataclasses.replace(rep, packets_delivered=rep.packets_delivered.astype(np.int32))
        pl._offered = rng.integers(0, 3000, n)
        alive = rng.random(n) < 0.8
        in_time = rng.integers(0, 2000, n)
        rows = pl._report_rows(rep, alive)
        got = [pl._comm_counters(rep, i, alive, in_time, rows) for i in range(n)]
        want = [_ref_comm_counters(pl, rep, i, alive, in_time) for i in range(n)]
        assert_identical(got, want, f"trial {trial}")
        assert pickle.dumps(got) == pickle.dumps(want)
