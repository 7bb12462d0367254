"""The heading-error diagnosis: wrapping, greedy 2 m matching, front/back shares, motion offsets."""

from __future__ import annotations

import numpy as np

from lirafusion.classes import CLASS_INDEX
from lirafusion.data.frame import Boxes, Frame, GroundTruth
from lirafusion.eval.heading_errors import match_pairs, motion_heading_offsets, wrapped_abs_diff


def _frame(token: str, gt: Boxes) -> Frame:
    n = len(gt)
    z = np.zeros(n, np.int64)
    return Frame(token, "scene", "", 0, False, np.zeros((0, 5), np.float32), np.zeros((0, 7), np.float32),
                 np.zeros(0, np.int8), GroundTruth(gt, [""] * n, [""] * n, [""] * n, z, z.copy(), z.copy()),
                 np.eye(4), np.eye(4), 1)


def _boxes(xy, yaw, vel=None, scores=None, label="car") -> Boxes:
    n = len(xy)
    xy = np.asarray(xy, float)
    return Boxes(np.c_[xy, np.ones(n)], np.tile([4.6, 1.9, 1.7], (n, 1)), np.asarray(yaw, float),
                 np.zeros((n, 2)) if vel is None else np.asarray(vel, float), np.full(n, CLASS_INDEX[label]),
                 None if scores is None else np.asarray(scores, float))


def test_wrapped_difference_is_on_the_circle() -> None:
    np.testing.assert_allclose(wrapped_abs_diff(np.array([0.1, 3.1, -3.1, 6.2]), np.array([0.0, -3.1, 3.1, 0.0])),
                               [0.1, 2 * np.pi - 6.2, 2 * np.pi - 6.2, 2 * np.pi - 6.2], atol=1e-12)


def test_greedy_matching_and_front_back_shares() -> None:
    gt = _boxes([[10, 0], [20, 0], [30, 5]], [0.0, 0.0, 1.0], vel=[[5, 0], [0, 0], [0, 0]])
    # Highest score first takes the nearest GT; a far prediction (> 2 m) matches nothing.
    pred = _boxes([[10.5, 0], [20, 0.3], [40, 0]], [np.pi, 0.05, 0.0], scores=[0.9, 0.8, 0.7])
    pairs = match_pairs([_frame("a", gt)], {"a": pred}, "car")
    assert len(pairs.error) == 2
    np.testing.assert_allclose(sorted(pairs.error), [0.05, np.pi], atol=1e-9)
    s = pairs.summary()
    assert s["near_0"] == 0.5 and s["near_pi"] == 0.5 and s["between"] == 0.0
    np.testing.assert_allclose(sorted(pairs.gt_speed), [0.0, 5.0])
    assert pairs.histogram().sum() == 2


def test_motion_offsets_measure_yaw_against_velocity() -> None:
    gt = _boxes([[10, 0], [20, 0], [30, 0]], [0.0, np.pi / 2, 0.3], vel=[[5, 0], [0, -4], [0.1, 0]])
    off = motion_heading_offsets([_frame("a", gt)], "car")
    np.testing.assert_allclose(off, [0.0, np.pi], atol=1e-9)  # the slow third box is left out
