"""Per-frame detection matching, precision / recall and nuScenes-style AP."""

from __future__ import annotations

import math

import numpy as np
import pytest

from refpts_env.config import ConfigError, build
from refpts_env.metrics.detection import DetectionCounter, DetectionMatchConfig, DetectionMetricError, match_frame


def test_counts_rates_and_position_error_by_hand():
    c = DetectionCounter()
    # Frame 1: two GT, one prediction 0.5 m off, one 3 m off (FP), one GT missed.
    c.add(np.array([[0.5, 0.0], [13.0, 0.0]]), np.array([0.9, 0.8]), np.array([[0.0, 0.0], [10.0, 0.0]]))
    # Frame 2: one exact hit (with z column), one FP, no misses.
    c.add(np.array([[5.0, 5.0, 1.0], [40.0, 0.0, 0.0]]), np.array([0.7, 0.1]), np.array([[5.0, 5.0, 0.0]]))
    s = c.summary()
    assert (s["tp"], s["fp"], s["fn"], s["frames"]) == (2.0, 2.0, 1.0, 2.0)
    assert s["precision"] == 0.5 and s["recall"] == 2 / 3
    assert s["mean_pos_error"] == 0.25


def test_threshold_is_strict():
    g, d = match_frame(np.array([[2.0, 0.0], [0.0, 1.999]]), np.array([0.5, 0.4]), np.zeros((1, 2)))
    assert g.tolist() == [-1, 0] and d[1] == pytest.approx(1.999) and math.isnan(d[0])


def test_greedy_by_score_vs_hungarian():
    gt = np.array([[0.0, 0.0], [3.0, 0.0]])
    pred = np.array([[1.4, 0.0], [-0.5, 0.0]])  # the confident one sits nearer GT 0, stealing it
    score = np.array([0.9, 0.5])
    g, _ = match_frame(pred, score, gt, method="greedy")
    assert g.tolist() == [0, -1]
    g, d = match_frame(pred, score, gt, method="hungarian")
    assert g.tolist() == [1, 0] and d == pytest.approx([1.6, 0.5])
    # Greedy order follows the score, not the row order.
    g, _ = match_frame(pred[::-1], score[::-1], gt, method="greedy")
    assert g.tolist() == [-1, 0]


def test_class_aware_matching():
    c = DetectionCounter()
    c.add(np.array([[0.0, 0.0], [0.2, 0.0]]), np.array([0.9, 0.8]), np.array([[0.1, 0.0]]), [0, 6], [6])
    s = c.summary()
    assert (s["tp"], s["fp"], s["fn"]) == (1.0, 1.0, 0.0) and s["mean_pos_error"] == pytest.approx(0.1)


def test_average_precision_by_hand():
    c = DetectionCounter()
    assert math.isnan(c.summary()["ap"]) and math.isnan(c.summary()["recall"])
    c.add(np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([0.9, 0.3]), np.array([[0.0, 0.0], [1.0, 1.0]]))
    assert c.summary()["ap"] == pytest.approx(1.0)  # perfect ranking and recall
    c2 = DetectionCounter()
    # One TP (score 0.9) then one FP: precision 1 below recall 0.5, 0.5 at recall 0.5 (the later point of
    # the repeated recall wins in np.interp), 0 beyond (right=0); minus min_precision 0.1, over 0.9.
    c2.add(np.array([[0.0, 0.0], [9.0, 9.0]]), np.array([0.9, 0.8]), np.array([[0.0, 0.0], [30.0, 0.0]]))
    rec = np.linspace(0, 1, 101)[11:]
    expected = np.mean(np.where(rec < 0.5, 0.9, np.where(rec == 0.5, 0.4, 0.0))) / 0.9
    assert c2.summary()["ap"] == pytest.approx(expected, abs=1e-12)
    c3 = DetectionCounter()
    c3.add(np.zeros((0, 2)), np.zeros(0), np.array([[0.0, 0.0]]))
    assert c3.summary()["ap"] == 0.0 and math.isnan(c3.summary()["precision"])


def test_ap_matches_nuscenes_detection_devkit():
    pytest.importorskip("nuscenes")
    from nuscenes.eval.common.data_classes import EvalBoxes
    from nuscenes.eval.common.utils import center_distance
    from nuscenes.eval.detection.algo import accumulate, calc_ap
    from nuscenes.eval.detection.data_classes import DetectionBox

    rng = np.random.default_rng(11)
    ours = DetectionCounter()
    gt_boxes, pred_boxes = EvalBoxes(), EvalBoxes()
    size, rot = (4.0, 2.0, 1.5), (1.0, 0.0, 0.0, 0.0)
    for f in range(30):
        ng = int(rng.integers(0, 8))
        gt = rng.uniform(-30, 30, (ng, 2))
        det = gt[rng.random(ng) < 0.8]
        det = det + rng.normal(0, 0.8, det.shape)
        fa = rng.uniform(-30, 30, (int(rng.integers(0, 3)), 2))
        pred = np.r_[det, fa]
        score = np.round(rng.uniform(0, 1, len(pred)), 2)  # rounded: some exact score ties
        ours.add(pred, score, gt)
        tok = f"s{f}"
        gt_boxes.add_boxes(tok, [DetectionBox(tok, (float(x), float(y), 0.0), size, rot) for x, y in gt])
        pred_boxes.add_boxes(
            tok,
            [
                DetectionBox(tok, (float(x), float(y), 0.0), size, rot, detection_score=float(s))
                for (x, y), s in zip(pred, score, strict=True)
            ],
        )
    md = accumulate(gt_boxes, pred_boxes, "car", center_distance, 2.0)
    assert ours.summary()["ap"] == pytest.approx(calc_ap(md, 0.1, 0.1), abs=1e-12)
    assert 0.2 < ours.summary()["ap"] < 1.0


def test_bad_input_and_config():
    c = DetectionCounter()
    with pytest.raises(DetectionMetricError, match="pred_xy"):
        c.add(np.zeros(3), np.zeros(3), np.zeros((1, 2)))
    with pytest.raises(DetectionMetricError, match="pred_score"):
        c.add(np.zeros((2, 2)), np.zeros(3), np.zeros((1, 2)))
    with pytest.raises(DetectionMetricError, match="finite"):
        c.add(np.array([[np.nan, 0.0]]), np.zeros(1), np.zeros((1, 2)))
    with pytest.raises(DetectionMetricError, match="both"):
        c.add(np.zeros((1, 2)), np.zeros(1), np.zeros((1, 2)), pred_cls=[0])
    assert c.frames == 0  # rejected frames are not counted
    with pytest.raises(ConfigError, match="method"):
        DetectionMatchConfig(method="iou")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="dist_th"):
        build(DetectionMatchConfig, {"dist_th": -1.0})
    assert build(DetectionMatchConfig, {"method": "hungarian"}).method == "hungarian"
