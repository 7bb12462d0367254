"""The velocity-error diagnosis (lirafusion/eval/velocity_errors.py) on hand-made frames whose answers are
known: the evaluation's TP pairs in the global frame, the frame checks, the counterfactuals re-scored by
the evaluation, the heading read-outs and the radar Doppler read-out."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from lirafusion.classes import CLASS_INDEX
from lirafusion.data.frame import Boxes, Frame, GroundTruth
from lirafusion.data.schema import LIDAR, RADAR
from lirafusion.eval.config import DetectionConfig
from lirafusion.eval.detection_metrics import compute_metrics
from lirafusion.eval.eval_set import build_eval_set
from lirafusion.eval.velocity_errors import counterfactual_velocities, doppler_velocity, match_tp_pairs
from lirafusion.geometry import rotz

EGO_YAW = 1.0  # rad: LiDAR -> global is a real rotation, so a missing or inverted one shows
CAR = CLASS_INDEX["car"]
CONFIG = DetectionConfig.for_classes(("car",))


def _frame(token: str, gt: Boxes) -> Frame:
    ego = np.eye(4)
    ego[:3, :3] = rotz(EGO_YAW)
    ego[:3, 3] = [100.0, -50.0, 0.0]
    n = len(gt)
    truth = GroundTruth(gt, [f"{token}-a{i}" for i in range(n)], [f"i{i}" for i in range(n)], [""] * n,
                        np.full(n, 50), np.full(n, 3), np.full(n, 4))
    return Frame(token, "scene-0001", "", 0, False, LIDAR.empty(), RADAR.empty(), np.zeros(0, np.int8), truth,
                 np.eye(4), ego, 1)


def _cars(center, yaw, velocity, scores=None) -> Boxes:
    n = len(center)
    lwh = np.tile([4.5, 1.9, 1.6], (n, 1))
    return Boxes(np.asarray(center, float), lwh, np.asarray(yaw, float), np.asarray(velocity, float),
                 np.full(n, CAR), None if scores is None else np.asarray(scores, float))


CENTERS = [[10.0, 0.0, 0.0], [0.0, 15.0, 0.0], [-20.0, 5.0, 0.0]]
GT_V = [[8.0, 0.0], [0.0, 3.0], [0.0, 0.0]]  # two moving cars along their heading, one still
GT_YAW = [0.0, np.pi / 2, 0.3]


@pytest.fixture
def scene():
    frame = _frame("s0", _cars(CENTERS, GT_YAW, GT_V))
    # Car 0 at half speed with its heading flipped (its velocity still points forward); car 1 exact; the
    # still car predicted moving at 0.5 m/s.
    pred = _cars(CENTERS, [np.pi, np.pi / 2, 0.3], [[4.0, 0.0], [0.0, 3.0], [0.5, 0.0]], [0.9, 0.8, 0.7])
    es = build_eval_set([frame], {"s0": pred}, CONFIG)
    return frame, pred, es


def test_pairs_are_the_evaluations_matches_in_the_global_frame(scene):
    _, _, es = scene
    pairs = match_tp_pairs(es, CONFIG, np.array([[1.0, 2.0]]))
    order = np.argsort(pairs.gt_row)
    assert len(pairs.gt_row) == 3
    np.testing.assert_allclose(pairs.gt_speed[order], [8.0, 3.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(pairs.pred_speed[order], [4.0, 3.0, 0.5], atol=1e-9)
    np.testing.assert_allclose(pairs.error[order], [4.0, 0.0, 0.5], atol=1e-9)
    # Rotated into the global frame by the ego's yaw: the LiDAR-frame (8, 0) is 8 (cos 1, sin 1) there.
    np.testing.assert_allclose(pairs.gt_v[order][0], 8.0 * np.array([np.cos(EGO_YAW), np.sin(EGO_YAW)]), atol=1e-9)
    np.testing.assert_allclose(pairs.err_along[order][0], -4.0, atol=1e-9)  # too slow, not sideways
    np.testing.assert_allclose(pairs.err_across[order][0], 0.0, atol=1e-9)
    np.testing.assert_allclose(pairs.cosine[order][:2], [1.0, 1.0], atol=1e-9)
    np.testing.assert_allclose(pairs.ego_v, [[1.0, 2.0]] * 3)


def test_frame_checks_undo_the_rotation(scene):
    _, _, es = scene
    pairs = match_tp_pairs(es, CONFIG, np.zeros((1, 2)))
    order = np.argsort(pairs.gt_row)
    np.testing.assert_allclose(pairs.pred_lidar[order], [[4.0, 0.0], [0.0, 3.0], [0.5, 0.0]], atol=1e-9)
    # R^T applied twice: the LiDAR-frame value turned by -EGO_YAW once more.
    np.testing.assert_allclose(pairs.pred_wrong_rot[order][0], 4.0 * np.array([np.cos(-EGO_YAW), np.sin(-EGO_YAW)]), atol=1e-9)
    # As evaluated is the frame with the smallest error here; the LiDAR values read as global are worse.
    assert np.linalg.norm(pairs.pred_lidar - pairs.gt_v, axis=1).sum() > pairs.error.sum()


def test_heading_read_outs(scene):
    _, _, es = scene
    pairs = match_tp_pairs(es, CONFIG, np.zeros((1, 2)))
    order = np.argsort(pairs.gt_row)
    np.testing.assert_allclose(pairs.heading_error[order], [np.pi, 0.0, 0.0], atol=1e-9)
    # Car 0 is predicted moving against its predicted heading, car 1 along it.
    np.testing.assert_allclose(pairs.velocity_heading_cosine[order][:2], [-1.0, 1.0], atol=1e-9)


def test_counterfactuals_rescored_by_the_evaluation(scene):
    _, _, es = scene
    pairs = match_tp_pairs(es, CONFIG, np.zeros((1, 2)))
    cf = counterfactual_velocities(es, pairs)

    def ave(vel):
        return compute_metrics(replace(es, pred=replace(es.pred, velocity=vel)), CONFIG).label_tp_errors["car"]["vel_err"]

    assert ave(cf["as predicted"]) == pytest.approx(compute_metrics(es, CONFIG).label_tp_errors["car"]["vel_err"])
    assert ave(cf["as predicted"]) > 0
    # GT on the still car and on the moving ones: nothing is left but what the other rows keep.
    assert ave(cf["GT on still, as predicted on moving"]) < ave(cf["as predicted"])
    assert ave(cf["as predicted on still, GT on moving"]) < ave(cf["as predicted"])
    # The still car's GT is 0, so GT on still / 0 on moving is the zero predictor.
    assert ave(cf["GT on still, 0 on moving"]) == pytest.approx(ave(cf["zero everywhere"]))
    # The GT speed along the predicted (correct) directions fixes car 0; car 1 was exact already.
    fixed = cf["GT speed along the predicted direction"]
    np.testing.assert_allclose(np.sort(np.linalg.norm(fixed, axis=1)), [0.5, 3.0, 8.0], atol=1e-9)


def test_doppler_read_out():
    # A car 10 m ahead on +x moving at +6 m/s: its returns' compensated velocity is radial, (6, 0).
    center = np.array([[10.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 12.0, 0.0], [-30.0, 0.0, 0.0]])
    lwh = np.tile([4.5, 1.9, 1.6], (4, 1))
    yaw = np.array([0.0, np.pi, 0.0, 0.0])  # the second box: the same car with its heading flipped
    vel = np.array([[1.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    radar_xy = np.array([[9.0, 0.3], [11.0, -0.4], [0.5, 12.0], [10.0, 0.0]])
    radar_v = np.array([[6.0, 0.0], [6.0, 0.0], [0.0, 0.0], [50.0, 0.0]])
    radar_dt = np.array([0.0, 0.0, 0.0, 0.2])  # the last return is from an older sweep: not used
    out, decided = doppler_velocity(center, lwh, yaw, vel, radar_xy, radar_v, radar_dt)
    # (Returns 0.3-0.4 m off the axis see 6 cos(2 deg): the read-out is good to ~0.1 %.)
    np.testing.assert_allclose(out[0], [6.0, 0.0], atol=0.01)
    np.testing.assert_allclose(out[1], out[0], atol=1e-9)  # along -heading: the same world velocity
    # Box 2 is seen side-on (heading across the line of sight): undecided, kept. Box 3 has no return.
    np.testing.assert_allclose(out[2:], vel[2:])
    assert decided.tolist() == [True, True, False, False]
