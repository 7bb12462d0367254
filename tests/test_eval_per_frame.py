"""Per-frame metrics: counts, matches in the caller's rows, and agreement with the split-level metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest
from factories import make_frame

from lirafusion.classes import CLASS_INDEX
from lirafusion.data.frame import Boxes, Frame
from lirafusion.eval.bike_racks import RackBoxes
from lirafusion.eval.config import DetectionConfig, EmptyClassPolicy
from lirafusion.eval.detection_metrics import evaluate
from lirafusion.eval.per_frame import NOT_EVALUATED, UNMATCHED, per_frame_metrics
from lirafusion.geometry import rotz


def _frame(gt: Boxes, npts) -> Frame:
    """A rainy keyframe holding `gt` only, LIDAR_TOP turned and mounted as on the nuScenes car."""
    l2e = np.eye(4)
    l2e[:3, :3] = rotz(-np.pi / 2)
    l2e[:3, 3] = [0.94, 0.0, 1.84]
    e2g = np.eye(4)
    e2g[:3, :3] = rotz(0.8)
    e2g[:3, 3] = [410.0, 1170.0, 0.0]
    return make_frame(gt, scene_name="scene-0916", rain=True, ann_prefix="a", instance_prefix="i", num_lidar_pts=npts,
                      lidar_to_ego=l2e, ego_to_global=e2g)


def _boxes(rows, scores=None) -> Boxes:
    """rows: (class, x, y) in the LiDAR frame."""
    labels = np.array([CLASS_INDEX[c] for c, _, _ in rows])
    center = np.array([[x, y, 0.0] for _, x, y in rows]).reshape(-1, 3)
    return Boxes(center, np.tile([4.0, 2.0, 1.5], (len(rows), 1)), np.zeros(len(rows)), np.zeros((len(rows), 2)),
                 labels, None if scores is None else np.array(scores, dtype=float))


GT = _boxes([("car", 10, 0), ("car", 20, 5), ("pedestrian", 5, 5), ("car", 80, 0), ("barrier", 3, -3), ("car", -8, 0)])
NPTS = [5, 5, 5, 5, 0, 3]  # the far car is out of range, the barrier has no point
PRED = _boxes([("car", 10.5, 0), ("car", 20, 8), ("pedestrian", 5, 5.2), ("car", 10.2, 0.1), ("car", 90, 0),
               ("truck", 0, 20), ("car", -8, 1.0)], [0.9, 0.8, 0.3, 0.7, 0.99, 0.6, 0.05])


def test_counts_and_rows():
    m = per_frame_metrics(_frame(GT, NPTS), PRED)
    # Matches at 2 m: pred 0 -> GT 0, pred 2 -> GT 2 (ped), pred 6 -> GT 5; pred 3 is a duplicate of GT 0,
    # pred 1 is 3 m from GT 1, pred 5 a truck with no truck GT; pred 4 lies beyond the car range.
    assert m.pred_match.tolist() == [0, UNMATCHED, 2, UNMATCHED, NOT_EVALUATED, UNMATCHED, 5]
    assert m.gt_evaluated.tolist() == [True, True, True, False, False, True]
    assert m.gt_matched.tolist() == [True, False, True, False, False, True]
    assert (m.tp, m.fp, m.fn) == (3, 3, 1)
    car = m.classes["car"]
    assert (car.tp, car.fp, car.fn) == (2, 2, 1)
    assert car.ate == pytest.approx((0.5 + 1.0) / 2)
    assert car.ave == pytest.approx(0.0)
    assert (m.classes["truck"].tp, m.classes["truck"].fp, m.classes["truck"].fn) == (0, 1, 0)
    assert np.isnan(m.classes["truck"].ap)
    assert "barrier" not in m.classes  # its only GT has no point and nothing predicted it
    assert m.ate == pytest.approx((0.5 + 0.2 + 1.0) / 3)
    json.dumps(m.to_dict(), allow_nan=False)


def test_score_threshold_drops_low_predictions_from_counts_only():
    low = per_frame_metrics(_frame(GT, NPTS), PRED)
    high = per_frame_metrics(_frame(GT, NPTS), PRED, score_threshold=0.5)
    assert (high.tp, high.fp, high.fn) == (1, 3, 3)  # the pedestrian (0.3) and the last car (0.05) drop out
    assert high.classes["car"].ap == low.classes["car"].ap  # AP always ranks every prediction
    assert high.pred_match[2] == UNMATCHED and high.pred_match[6] == UNMATCHED


def test_frame_ap_equals_the_split_metrics_on_one_frame():
    frame = _frame(GT, NPTS)
    m = per_frame_metrics(frame, PRED)
    split = evaluate([frame], {"tok": PRED}, DetectionConfig().with_empty_classes(EmptyClassPolicy.SKIP))
    for name, c in m.classes.items():
        if not np.isnan(c.ap):
            assert c.ap == split.mean_dist_aps[name]
    assert m.mean_ap == pytest.approx(split.mean_ap)


def test_racks_and_empty_inputs():
    gt = _boxes([("bicycle", 6, 2), ("bicycle", 12, -4)])
    preds = _boxes([("bicycle", 6, 2.1), ("bicycle", 12, -4)], [0.8, 0.7])
    frame = _frame(gt, [4, 4])
    rack_centre = frame.lidar_to_global @ np.array([6.0, 2.0, 0.0, 1.0])
    rack = RackBoxes(rack_centre[None, :3], [[2.0, 3.0, 2.0]], [[1.0, 0, 0, 0]])
    m = per_frame_metrics(frame, preds, racks=rack)
    assert m.gt_evaluated.tolist() == [False, True]
    assert m.pred_match.tolist() == [NOT_EVALUATED, 1]
    assert (m.tp, m.fp, m.fn) == (1, 0, 0)

    none = per_frame_metrics(_frame(Boxes.empty(), []), Boxes.empty())
    assert (none.tp, none.fp, none.fn) == (0, 0, 0) and np.isnan(none.mean_ap) and none.classes == {}
    json.dumps(none.to_dict(), allow_nan=False)


def test_barriers_and_cones_have_no_velocity_error():
    # As the devkit: a matched barrier or cone counts in ATE, never in AVE (its GT velocity is meaningless).
    gt = _boxes([("barrier", 5, 0), ("traffic_cone", 0, 6), ("car", 12, 0)])
    gt.velocity[:] = [[0.0, 0.0], [0.0, 0.0], [3.0, 0.0]]
    pred = _boxes([("barrier", 5.2, 0), ("traffic_cone", 0, 6.1), ("car", 12, 0)], [0.9, 0.9, 0.9])
    pred.velocity[:] = [[4.0, 0.0], [0.0, 5.0], [1.0, 0.0]]
    m = per_frame_metrics(_frame(gt, [5, 5, 5]), pred)
    assert m.tp == 3
    assert np.isnan(m.classes["barrier"].ave) and np.isnan(m.classes["traffic_cone"].ave)
    assert m.classes["barrier"].ate == pytest.approx(0.2)
    assert m.classes["car"].ave == pytest.approx(2.0)
    assert m.ave == pytest.approx(2.0)  # the car's alone
