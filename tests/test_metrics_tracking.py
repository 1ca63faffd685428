"""nuScenes tracking metrics: hand-computed cases, input checks, and nuscenes-devkit 1.2.0 as the oracle.

The oracle tests run where ``tests/requirements-oracle.txt`` and
``pip install --no-deps nuscenes-devkit==1.2.0`` are installed (CI does both)
and are skipped elsewhere; the hand-computed tests need nothing but numpy.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from refpts_env.config import ConfigError, build
from refpts_env.metrics.tracking import (
    NUSCENES_CLASS_RANGE,
    TRACKING_METRICS,
    FrameBoxes,
    TrackingEvalConfig,
    TrackingEvalError,
    TrackingRecorder,
    evaluate_tracking,
)
from refpts_env.types import CLASS_NAMES, ObjectClass, ObjectSet

CAR, PED = int(ObjectClass.CAR), int(ObjectClass.PEDESTRIAN)


def _boxes(ids, xy, cls=CAR, score=None, num_pts=None, ego_offset=None) -> FrameBoxes:
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = xy.shape[0]
    return FrameBoxes(
        ids=np.asarray(ids).reshape(-1),
        cls=np.full(n, cls) if np.isscalar(cls) else cls,
        xyz=np.c_[xy, np.zeros(n)],
        score=score,
        num_pts=num_pts,
        ego_offset=ego_offset,
    )


def _single_track(pred_xy_of_frame, pred_id_of_frame, n=10, score=0.8) -> TrackingRecorder:
    """One car moving along x at 1 m per frame; the tracker output per frame is given by the callbacks."""
    rec = TrackingRecorder()
    for f in range(n):
        gt = _boxes([7], [[float(f), 0.0]])
        pxy = pred_xy_of_frame(f)
        pred = FrameBoxes.empty() if pxy is None else _boxes([pred_id_of_frame(f)], [pxy], score=[score])
        rec.add_frame("scene", 0.5 * f, gt, pred)
    return rec


# --------------------------------------------------------------------------- hand-computed cases


def test_perfect_tracker():
    rec = TrackingRecorder()
    for f in range(8):
        xy = np.c_[np.arange(4) * 6.0 + f, np.arange(4) * 1.0]
        rec.add_frame("s", 0.2 * f, _boxes(np.arange(4), xy), _boxes(np.arange(4) + 50, xy, score=np.full(4, 0.6)))
    res = evaluate_tracking(rec)
    car = {m: res.per_class[m]["car"] for m in TRACKING_METRICS}
    assert car["amota"] == 1.0 and car["recall"] == 1.0 and car["mota"] == 1.0 and car["motar"] == 1.0
    assert car["ids"] == 0 and car["fp"] == 0 and car["fn"] == 0 and car["frag"] == 0
    assert car["tp"] == 32 and car["gt"] == 32 and car["mt"] == 4 and car["ml"] == 0
    assert car["motp"] == 0.0 and car["amotp"] == 0.0  # exact distances (the devkit gives ~1e-7 here)
    assert car["tid"] == 0.0 and car["lgd"] == 0.0 and car["faf"] == 0.0
    # Classes without ground truth are NaN and do not enter the means.
    assert math.isnan(res.per_class["amota"]["bus"]) and math.isnan(res.per_class["ids"]["pedestrian"])
    assert res.overall["amota"] == 1.0 and res.overall["tp"] == 32


def test_one_identity_switch():
    rec = _single_track(lambda f: [f + 0.3, 0.0], lambda f: 100 if f < 5 else 101)
    r = {m: evaluate_tracking(rec).per_class[m]["car"] for m in TRACKING_METRICS}
    assert r["ids"] == 1 and r["tp"] == 9 and r["fn"] == 0 and r["fp"] == 0
    assert r["recall"] == 1.0  # matches + switches
    assert r["mota"] == pytest.approx(0.9, abs=1e-15)
    assert r["motar"] == pytest.approx(1.0, abs=1e-12)  # MOTAR subtracts the (1 - recall) misses
    assert r["motp"] == pytest.approx(0.3, abs=1e-12)
    assert r["frag"] == 0


def test_fragment_gap_and_amota_by_hand():
    # Frames 3 and 4: the track is 5 m off (a miss + a false positive), elsewhere 0.5 m off.
    rec = _single_track(lambda f: [f + (5.0 if f in (3, 4) else 0.5), 0.0], lambda f: 100)
    r = {m: evaluate_tracking(rec).per_class[m]["car"] for m in TRACKING_METRICS}
    assert (r["tp"], r["fn"], r["fp"], r["ids"], r["frag"]) == (8, 2, 2, 0, 1)
    assert r["mota"] == pytest.approx(0.6, abs=1e-15)
    assert r["motar"] == pytest.approx(1 - (4 - 0.2 * 10) / 8, abs=1e-12)  # 0.75
    assert r["lgd"] == 1.0 and r["tid"] == 0.0  # 2 frames x 0.5 s
    assert r["recall"] == 0.8 and r["mt"] == 1 and r["ml"] == 0
    # Recall 0.8 is reached by 31 of the 40 thresholds (0.1 + k * 0.9 / 39 <= 0.8); the rest score 0.
    assert r["amota"] == pytest.approx(31 * 0.75 / 40, abs=1e-12)
    assert r["amotp"] == pytest.approx((31 * 0.5 + 9 * 2.0) / 40, abs=1e-12)


def test_empty_tracker_gets_worst_values():
    rec = TrackingRecorder()
    for f in range(5):
        gt = _boxes([1, 2, 3], [[0.0 + f, 0], [10.0, 5], [20.0, -5]])
        rec.add_frame("s", float(f), gt, FrameBoxes.empty())
    r = {m: evaluate_tracking(rec).per_class[m]["car"] for m in TRACKING_METRICS}
    assert r["amota"] == 0.0 and r["amotp"] == 2.0 and r["recall"] == 0.0 and r["mota"] == 0.0
    assert r["ml"] == 3 and r["fn"] == 15 and r["gt"] == 15 and r["tp"] == 0
    assert math.isnan(r["fp"]) and math.isnan(r["ids"]) and math.isnan(r["frag"])
    assert r["tid"] == 20 and r["lgd"] == 20 and r["faf"] == 500


def test_track_score_is_averaged_before_thresholds():
    # Box scores 0.2 and 1.0 alternate: every box gets the track mean 0.6, so all thresholds are 0.6.
    rec = TrackingRecorder()
    for f in range(6):
        rec.add_frame("s", float(f), _boxes([1], [[f, 0]]), _boxes([9], [[f + 0.1, 0]], score=[0.2 if f % 2 else 1.0]))
    res = evaluate_tracking(rec)
    conf = res.curves["car"]["confidence"]
    assert np.all(conf == pytest.approx(0.6, abs=1e-15))
    assert res.per_class["recall"]["car"] == 1.0


def test_interpolation_reproduces_devkit_weighting():
    # GT at t=0 (x=0) and t=3 (x=30); at t=1 the box has 0 lidar points and is refilled by interpolation.
    # The devkit weights the right box by (t_r - t) / (t_r - t_l) = 2/3: x = 20, not the linear 10.
    def run(pred_x_at_1: float) -> dict[str, float]:
        rec = TrackingRecorder()
        for t, x, npts in ((0.0, 0.0, 5), (1.0, 10.0, 0), (3.0, 30.0, 5)):
            gt = _boxes([1], [[x, 0]], num_pts=[npts])
            px = pred_x_at_1 if t == 1.0 else x
            rec.add_frame("s", t, gt, _boxes([4], [[px, 0]], score=[0.9]))
        res = evaluate_tracking(rec)
        return {m: res.per_class[m]["car"] for m in ("gt", "tp", "fn", "fp")}

    assert run(20.0) == {"gt": 3.0, "tp": 3.0, "fn": 0.0, "fp": 0.0}
    assert run(10.0) == {"gt": 3.0, "tp": 2.0, "fn": 1.0, "fp": 1.0}


def test_prediction_holes_are_interpolated():
    # The tracker (0.2 m ahead) skips frames 3..5 and is refilled with the devkit's weights: frame 3 gets
    # r = (6-3)/(6-2) = 0.75 on the right box -> x = 0.25*2.2 + 0.75*6.2 = 5.2 (2.2 m off: miss + FP),
    # frame 4 -> 4.2 (0.2 off), frame 5 -> 3.2 (1.8 off, still a match).
    rec = _single_track(lambda f: None if f in (3, 4, 5) else [f + 0.2, 0.0], lambda f: 100)
    r = {m: evaluate_tracking(rec).per_class[m]["car"] for m in ("tp", "fn", "fp", "frag", "motp")}
    assert {k: r[k] for k in ("tp", "fn", "fp", "frag")} == {"tp": 9.0, "fn": 1.0, "fp": 1.0, "frag": 1.0}
    assert r["motp"] == pytest.approx((8 * 0.2 + 1.8) / 9, abs=1e-12)


def test_range_filter_is_strict_and_per_class():
    rec = TrackingRecorder()
    xy = [[49.99, 0.0], [0.0, 50.0], [30.0, 0.0]]
    off = np.array([[49.99, 0.0], [0.0, 50.0], [30.0, 40.0]])  # 50 m away: out (strict <)
    gt = FrameBoxes(ids=[1, 2, 3], cls=[CAR, CAR, PED], xyz=np.c_[xy, np.zeros(3)], ego_offset=off)
    rec.add_frame("s", 0.0, gt, FrameBoxes.empty())
    res = evaluate_tracking(rec)
    assert res.per_class["gt"]["car"] == 1.0  # 49.99 in, 50.0 out
    assert math.isnan(res.per_class["gt"]["pedestrian"])  # 50 m > 40 m pedestrian range
    res2 = evaluate_tracking(rec, TrackingEvalConfig(class_range={**NUSCENES_CLASS_RANGE, "pedestrian": 51.0}))
    assert res2.per_class["gt"]["pedestrian"] == 1.0


def test_scenes_are_separate_and_summary_row():
    # The same ids in two scenes are different objects: no identity switch across scenes.
    rec = TrackingRecorder()
    for f in range(4):
        for sc, pid in (("a", 10), ("b", 11)):
            rec.add_frame(sc, float(f), _boxes([1], [[f, 0]]), _boxes([pid], [[f, 0.1]], score=[0.5]))
    res = evaluate_tracking(rec)
    assert res.per_class["ids"]["car"] == 0 and res.per_class["tp"]["car"] == 8
    assert list(res.summary()) == list(TRACKING_METRICS)
    row = res.as_row(per_class=True)
    assert row["car/tp"] == 8.0 and row["tp"] == 8.0 and len(row) == len(TRACKING_METRICS) * 8


def test_from_objects_and_determinism():
    objs = ObjectSet(
        pos=[[1.0, 2.0, 0.0], [5.0, 0.0, 0.0]],
        vel=np.zeros((2, 2)),
        size=np.ones((2, 3)),
        yaw=[0.0, 0.0],
        score=[0.7, 0.4],
        cls=[CAR, PED],
        gt_id=[3, 4],
    )
    fb = FrameBoxes.from_objects(objs, ego_xy=(1.0, 2.0))
    assert fb.ids.tolist() == [3, 4] and np.array_equal(fb.ego_offset, [[0.0, 0.0], [4.0, -2.0]])
    assert np.array_equal(fb.num_pts, [1, 1]) and np.array_equal(fb.score, [0.7, 0.4])
    a = _episode(5)
    r1, r2 = evaluate_tracking(_record(a)), evaluate_tracking(_record(a))
    assert all(
        r1.per_class[m][c] == r2.per_class[m][c] or (math.isnan(r1.per_class[m][c]) and math.isnan(r2.per_class[m][c]))
        for m in TRACKING_METRICS
        for c in r1.class_names
    )


def test_bad_input_raises_named_errors():
    rec = TrackingRecorder()
    rec.add_frame("s", 1.0, FrameBoxes.empty(), FrameBoxes.empty())
    with pytest.raises(TrackingEvalError, match="does not follow"):
        rec.add_frame("s", 1.0, FrameBoxes.empty(), FrameBoxes.empty())
    with pytest.raises(TrackingEvalError, match="unique"):
        _boxes([1, 1], [[0, 0], [1, 1]])
    with pytest.raises(TrackingEvalError, match="xyz"):
        FrameBoxes(ids=[1], cls=[0], xyz=[[0.0, 0.0]])
    with pytest.raises(TrackingEvalError, match="finite"):
        _boxes([1], [[np.nan, 0]])
    with pytest.raises(TrackingEvalError, match="cls"):
        _boxes([1], [[0, 0]], cls=9)
    with pytest.raises(TrackingEvalError, match="score"):
        _boxes([1], [[0, 0]], score=[0.1, 0.2])
    with pytest.raises(TrackingEvalError, match="no frames"):
        evaluate_tracking(TrackingRecorder())
    big = TrackingRecorder()
    big.add_frame("s", 0.0, FrameBoxes.empty(), _boxes(np.arange(3), np.zeros((3, 2))))
    with pytest.raises(TrackingEvalError, match="max_boxes_per_sample=2"):
        evaluate_tracking(big, TrackingEvalConfig(max_boxes_per_sample=2))


def test_config_from_toml_and_validation():
    cfg = build(TrackingEvalConfig, {"class_range": {"car": 30}, "dist_th_tp": 1.5, "metric_worst": {"tid": 10}})
    assert cfg.class_range == {"car": 30.0} and cfg.dist_th_tp == 1.5 and cfg.metric_worst.tid == 10.0
    with pytest.raises(ConfigError, match="unknown class 'van'"):
        TrackingEvalConfig(class_range={"van": 10.0})
    with pytest.raises(ConfigError, match="dist_th_tp"):
        TrackingEvalConfig(dist_th_tp=0.0)
    with pytest.raises(ConfigError, match="min_recall"):
        TrackingEvalConfig(min_recall=1.0)
    with pytest.raises(ConfigError, match="unknown key"):
        build(TrackingEvalConfig, {"dist_fcn": "iou"})


# --------------------------------------------------------------------------- synthetic episodes


def _episode(seed: int) -> list[tuple[str, float, FrameBoxes, FrameBoxes]]:
    """A random episode: 1-2 scenes, 15-30 frames, 3-8 objects of 1-3 classes, with misses, false
    alarms (short tracks), identity swaps and id changes, class flips, track holes, 0-point GT
    boxes, objects leaving the range of a moving ego, and per-box scores around a track score."""
    rng = np.random.default_rng(seed)
    classes = rng.choice(len(CLASS_NAMES), size=int(rng.integers(1, 4)), replace=False)
    frames = []
    for s in range(int(rng.integers(1, 3))):
        nf, no = int(rng.integers(15, 30)), int(rng.integers(3, 9))
        start = rng.integers(0, nf // 2, no)
        end = np.minimum(nf, start + rng.integers(5, nf, no))
        p0, v = rng.uniform(-45, 45, (no, 2)), rng.uniform(-3, 3, (no, 2))
        ocls = rng.choice(classes, no)
        sigma, pdet = rng.uniform(0.1, 1.2), rng.uniform(0.5, 0.95)
        tid, base = np.arange(no) + 1000, rng.uniform(0.2, 1.0, no)
        next_id, fa = 2000, []
        ego, ego_v, dt = np.zeros(2), rng.uniform(-2, 2, 2), 0.5
        for f in range(nf):
            ego = ego + ego_v * dt
            ids = np.flatnonzero((start <= f) & (f < end))
            pos = p0[ids] + v[ids] * f * dt
            gt = FrameBoxes(
                ids=ids,
                cls=ocls[ids],
                xyz=np.c_[pos, rng.uniform(0, 2, ids.size)],
                ego_offset=pos - ego,
                num_pts=np.where(rng.random(ids.size) < 0.1, 0, rng.integers(1, 50, ids.size)),
                yaw=rng.uniform(-3, 3, ids.size),
                vel=v[ids],
            )
            if rng.random() < 0.05 and no >= 2:
                a, b = rng.choice(no, 2, replace=False)
                tid[[a, b]] = tid[[b, a]]
            if rng.random() < 0.05:
                tid[rng.integers(no)] = next_id
                next_id += 1
            det = ids[rng.random(ids.size) < pdet]
            ppos = p0[det] + v[det] * f * dt + rng.normal(0, sigma, (det.size, 2))
            pcls = ocls[det].copy()
            flip = rng.random(det.size) < 0.03
            pcls[flip] = rng.choice(classes, int(flip.sum()))
            psc = np.clip(base[det] + rng.normal(0, 0.05, det.size), 0.01, 1.0)
            if rng.random() < 0.3:  # false-alarm track: [id, x, y, vx, vy, cls, until, score]
                xy0, v0, c0 = rng.uniform(-50, 50, 2), rng.uniform(-2, 2, 2), rng.choice(classes)
                fa.append([next_id, *xy0, *v0, c0, f + int(rng.integers(1, 6)), rng.uniform(0.05, 0.6)])
                next_id += 1
            fa = [x for x in fa if x[6] > f]
            kept = [x for x in fa if rng.random() < 0.85]
            fpos = np.array([[x[1] + x[3] * f * dt, x[2] + x[4] * f * dt] for x in kept]).reshape(-1, 2)
            allpos = np.r_[ppos, fpos]
            pred = FrameBoxes(
                ids=np.r_[tid[det], [int(x[0]) for x in kept]].astype(int),
                cls=np.r_[pcls, [int(x[5]) for x in kept]].astype(int),
                xyz=np.c_[allpos, np.zeros(len(allpos))],
                score=np.r_[psc, [x[7] + rng.normal(0, 0.02) for x in kept]],
                ego_offset=allpos - ego,
            )
            frames.append((f"scene{s}", f * dt, gt, pred))
    return frames


def _record(frames) -> TrackingRecorder:
    rec = TrackingRecorder()
    for fr in frames:
        rec.add_frame(*fr)
    return rec


# --------------------------------------------------------------------------- the devkit oracle


def _devkit_eval(frames, class_range: dict[str, float]):
    """Run nuscenes-devkit 1.2.0's own filter_eval_boxes, create_tracks and TrackingEval.evaluate in memory."""
    pytest.importorskip("motmetrics")
    pytest.importorskip("nuscenes")
    import motmetrics.lap
    import nuscenes.eval.tracking.loaders as tl
    from nuscenes.eval.common.config import config_factory
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.loaders import filter_eval_boxes
    from nuscenes.eval.tracking.data_classes import TrackingBox, TrackingConfig
    from nuscenes.eval.tracking.evaluate import TrackingEval

    content = config_factory("tracking_nips_2019").serialize()
    content["class_range"], content["tracking_names"] = dict(class_range), list(class_range)
    cfg = TrackingConfig.deserialize(content)  # also sets the devkit's global TRACKING_NAMES
    samples: dict[str, dict] = {}
    scenes: dict[str, dict] = {}
    gt_boxes, pred_boxes = EvalBoxes(), EvalBoxes()
    counts: dict[str, int] = {}
    for scene, t, gt, pred in frames:
        i = counts[scene] = counts.get(scene, -1) + 1
        tok = f"{scene}#{i}"
        samples[tok] = {"scene_token": scene, "timestamp": t, "next": f"{scene}#{i + 1}", "anns": []}
        scenes.setdefault(scene, {"name": scene, "first_sample_token": tok})["last_sample_token"] = tok
        for boxes, store, is_gt in ((gt, gt_boxes, True), (pred, pred_boxes, False)):
            lst = []
            for k in range(len(boxes)):
                y = float(boxes.yaw[k])
                lst.append(
                    TrackingBox(
                        sample_token=tok,
                        translation=tuple(float(v) for v in boxes.xyz[k]),
                        size=(4.0, 2.0, 1.5),
                        rotation=(math.cos(y / 2), 0.0, 0.0, math.sin(y / 2)),
                        velocity=tuple(float(v) for v in boxes.vel[k]),
                        ego_translation=(float(boxes.ego_offset[k, 0]), float(boxes.ego_offset[k, 1]), 0.0),
                        num_pts=int(boxes.num_pts[k]) if is_gt else -1,
                        tracking_id=str(int(boxes.ids[k])),
                        tracking_name=CLASS_NAMES[int(boxes.cls[k])],
                        tracking_score=-1.0 if is_gt else float(boxes.score[k]),
                    )
                )
            store.add_boxes(tok, lst)

    class FakeNuScenes:  # the two tables create_tracks and filter_eval_boxes read
        def get(self, table: str, token: str) -> dict:
            return samples[token] if table == "sample" else scenes[token]

    nusc = FakeNuScenes()
    old_split, old_solver = tl.get_scenes_of_split, motmetrics.lap.default_solver
    tl.get_scenes_of_split = lambda split_name, nusc: list(scenes)
    motmetrics.lap.default_solver = "scipy"  # the solver CI has; 'lap' would only differ on exact ties
    try:
        for eb in (gt_boxes, pred_boxes):
            if any(eb.boxes.values()):  # the devkit's filter cannot run on a set without boxes
                filter_eval_boxes(nusc, eb, cfg.class_range)
        ev = TrackingEval.__new__(TrackingEval)  # skip __init__: it loads the dataset from disk
        ev.cfg, ev.verbose, ev.output_dir, ev.render_classes = cfg, False, None, None
        ev.tracks_gt = tl.create_tracks(gt_boxes, nusc, "val", gt=True)
        ev.tracks_pred = tl.create_tracks(pred_boxes, nusc, "val", gt=False)
        metrics, md_list = ev.evaluate()
    finally:
        tl.get_scenes_of_split, motmetrics.lap.default_solver = old_split, old_solver
    return metrics, md_list


def _compare(frames, tol: float = 1e-9, loose: frozenset[str] = frozenset(), loose_tol: float = 0.0) -> None:
    ours = evaluate_tracking(_record(frames))
    dk, md_list = _devkit_eval(frames, NUSCENES_CLASS_RANGE)
    errors = []
    for m in TRACKING_METRICS:
        for c in (*ours.class_names, "all"):
            a = ours.overall[m] if c == "all" else ours.per_class[m][c]
            b = dk.compute_metric(m, c)
            t = loose_tol if m in loose else tol
            if math.isnan(a) != math.isnan(b) or (not math.isnan(a) and abs(a - b) > t):
                errors.append(f"{c}.{m}: ours {a!r} devkit {b!r}")
    for c in ours.class_names:  # the per-threshold curves as well
        for m in ("confidence", "motar", "mota", "ids", "fp"):
            a, b = ours.curves[c][m], np.asarray(md_list[c].get_metric(m), float)
            if not np.allclose(a, b, rtol=0, atol=tol, equal_nan=True):
                errors.append(f"{c} curve {m}: ours {a} devkit {b}")
    assert not errors, "\n".join(errors)


@pytest.mark.parametrize("seed", range(24))
def test_matches_devkit_on_random_episodes(seed):
    _compare(_episode(seed))


def test_oracle_episodes_exercise_the_hard_parts():
    """The random episodes do contain switches, fragments, NaN classes and interpolated boxes."""
    stats = {"ids": 0.0, "frag": 0.0, "nan_classes": 0, "interp": 0}
    for seed in range(24):
        frames = _episode(seed)
        res = evaluate_tracking(_record(frames))
        stats["ids"] += res.overall["ids"]
        stats["frag"] += res.overall["frag"]
        stats["nan_classes"] += sum(math.isnan(res.per_class["amota"][c]) for c in res.class_names)
        rng = np.array([NUSCENES_CLASS_RANGE[n] for n in CLASS_NAMES])
        kept = sum(int(np.sum((g.num_pts != 0) & (np.hypot(*g.ego_offset.T) < rng[g.cls]))) for _, _, g, _ in frames)
        stats["interp"] += int(np.nansum(list(res.per_class["gt"].values())) > kept)  # holes were refilled
    assert stats["ids"] >= 10 and stats["frag"] >= 10 and stats["nan_classes"] >= 24 and stats["interp"] >= 5


def test_matches_devkit_special_cases():
    base = _episode(3)
    _compare([(s, t, g, FrameBoxes.empty()) for s, t, g, _ in base])  # empty tracker
    tied = [(s, t, g, FrameBoxes(p.ids, p.cls, p.xyz, np.full(len(p), 0.7), p.ego_offset)) for s, t, g, p in base]
    _compare(tied)  # one score for every box: all thresholds coincide
    # A tracker on the exact ground-truth positions: the devkit's sklearn distances are ~1e-7 m, ours 0.
    exact = [(s, t, g, FrameBoxes(g.ids + 500, g.cls, g.xyz, np.full(len(g), 0.5))) for s, t, g, _ in base]
    _compare(exact, loose=frozenset({"motp", "amotp"}), loose_tol=1e-6)


def test_ids_must_be_integers_and_keep_full_precision():
    with pytest.raises(TrackingEvalError, match="integers"):
        _boxes([1.5], [[0, 0]])
    big = 2**62 + 1  # not representable as float64
    assert _boxes([big], [[0, 0]]).ids[0] == big
