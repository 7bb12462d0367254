"""A clicked box's label (viser has no hover for scene nodes): the click's ray picks the drawn box it enters
first, any box (not only the nearest twelve that get labels), its label says class, score, speed and the
heading error against its matched GT, and a click on nothing, or a redraw, takes the label away."""

from __future__ import annotations

import math

import numpy as np
import pytest
from app_fixtures import ctx, server, tiny_zoo  # noqa: F401 (pytest fixtures)
from drive_factory import write_tiny_dataset

from app import box_pick, scene_draw
from app.controller import Slot
from app.metrics_panel import BoxError
from app.viewer_session import PICK_HINT, ViewerSession
from lirafusion.data.frame import Boxes

WAIT_S = 120
DOWN = (0.0, 0.0, -1.0)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_tiny_dataset(tmp_path_factory.mktemp("pick"), n_scenes=1, n_keyframes=2)


def _boxes(centres, lwh, yaw) -> Boxes:
    n = len(centres)
    return Boxes(np.asarray(centres, float), np.asarray(lwh, float), np.asarray(yaw, float), np.zeros((n, 2)),
                 np.zeros(n, np.int64))


def test_a_ray_enters_a_turned_box_inside_its_outline_only():
    b = _boxes([(10.0, 0.0, 0.0)], [(4.0, 1.0, 2.0)], [math.pi / 4])  # 4 m long, turned 45 degrees
    along = np.array([math.cos(math.pi / 4), math.sin(math.pi / 4)])
    inside = (10.0 + 1.8 * along[0], 1.8 * along[1], 50.0)  # near its front end, on its long axis
    outside = (10.0 + 1.8, 0.0, 50.0)  # as far from the centre, but along x: outside the turned box
    assert box_pick.ray_box_distances(inside, DOWN, b)[0] == pytest.approx(49.0)  # the top face at z = 1
    assert np.isinf(box_pick.ray_box_distances(outside, DOWN, b)[0])
    assert np.isinf(box_pick.ray_box_distances((10.0, 0.0, 50.0), (0.0, 0.0, 1.0), b)[0])  # behind the camera
    assert box_pick.ray_box_distances((10.0, 0.0, 0.0), (1.0, 0.0, 0.0), b)[0] == 0.0  # from inside
    # A ray along a face's plane (a zero direction component) is handled, not divided by zero.
    assert np.isfinite(box_pick.ray_box_distances((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), b)[0])
    with pytest.raises(ValueError, match="no length"):
        box_pick.ray_box_distances((0, 0, 0), (0, 0, 0), b)


def test_the_first_box_along_the_ray_wins_and_a_prediction_over_its_gt():
    low = _boxes([(0.0, 0.0, 0.0)], [(2.0, 2.0, 1.0)], [0.0])
    high = _boxes([(0.0, 0.0, 3.0)], [(2.0, 2.0, 1.0)], [0.0])
    assert box_pick.pick_box((0, 0, 20), DOWN, [("pred", low), ("gt", high)]) == box_pick.Pick("gt", 0, 16.5)
    same = _boxes([(0.0, 0.0, 0.2)], [(2.0, 2.0, 1.0)], [0.0])  # a GT box and its prediction, 0.2 m apart
    assert box_pick.pick_box((0, 0, 20), DOWN, [("pred", low), ("gt", same)]).kind == "pred"
    # A miss picks the box whose centre it passes within the radius, else nothing.
    assert box_pick.pick_box((1.2, 0.6, 20), DOWN, [("pred", low)]) == box_pick.Pick("pred", 0, 20.0)  # 1.34 m
    assert box_pick.pick_box((5.0, 5.0, 20), DOWN, [("pred", low)]) is None


def test_the_label_names_class_score_speed_and_heading_error():
    b = Boxes(np.zeros((1, 3)), np.ones((1, 3)), np.zeros(1), np.array([[3.0, 4.0]]), np.zeros(1, np.int64),
              np.array([0.62]))
    err = BoxError(0, 2, "car", 0.62, 12.0, 0.4, math.radians(171.0), 5.0, 5.0, 0.3)
    text = box_pick.pick_label("pred", b, 0, err, "full_cs")
    assert text.startswith("car (A full_cs)") and "score 0.62" in text and "5.0 m/s" in text
    assert "heading err 171° vs GT" in text and "0.4 m off" in text
    assert "no GT match" in box_pick.pick_label("pred_b", b, 0, None)
    gt = box_pick.pick_label("gt", Boxes(b.center, b.lwh, b.yaw, b.velocity, b.labels), 0, None)
    assert gt == "car (GT) · 5.0 m/s"


def test_a_click_labels_any_drawn_box_and_a_click_on_nothing_clears_it(ctx, server):
    s = ViewerSession(server, ctx)
    try:
        s.panels.model.threshold.value = 0.0  # random weights score ~0.1: hundreds of boxes, 12 labelled
        assert s.controller.wait_for_predictions(WAIT_S)
        boxes = s.visible_boxes(Slot.A)
        gt = s.frame.gt.boxes
        labelled = set(scene_draw.label_order(boxes)[:scene_draw.MAX_LABELS].tolist())
        # A box past the label limit that a straight-down ray over its centre enters alone (no box above it).
        alone = [i for i in scene_draw.label_order(boxes)[::-1] if i not in labelled
                 and np.isfinite(box_pick.ray_box_distances((*boxes.center[i, :2], 80.0), DOWN, boxes)).sum() == 1
                 and not np.isfinite(box_pick.ray_box_distances((*boxes.center[i, :2], 80.0), DOWN, gt)).any()]
        assert alone, "the random init draws boxes apart from the others"
        i = int(alone[0])
        s.on_pick((*boxes.center[i, :2], 80.0), DOWN)
        assert s.picked == box_pick.Pick(Slot.A.value, i, pytest.approx(80.0 - boxes.center[i, 2] - boxes.lwh[i, 2] / 2))
        node = server.scene.get_handle_by_name(scene_draw.NODE_PICKED)
        name = boxes.classes[int(boxes.labels[i])]
        assert node is not None and node.text.startswith(f"{name} (A {s.state.model.label})")
        assert f"score {boxes.scores[i]:.2f}" in node.text and node.text in s.picked_line.content
        np.testing.assert_allclose(node.position[:2], boxes.center[i, :2], atol=1e-4)
        # A GT box: its label, class and speed.
        s.on_pick((*gt.center[0, :2], 80.0), DOWN)
        if s.picked.kind == "gt":  # unless a prediction covers it
            assert server.scene.get_handle_by_name(scene_draw.NODE_PICKED).text.endswith("m/s")
        # Nothing under the click: no label, the hint back.
        s.on_pick((500.0, 500.0, 80.0), DOWN)
        assert s.picked is None and server.scene.get_handle_by_name(scene_draw.NODE_PICKED) is None
        assert s.picked_line.content == PICK_HINT
        # A redraw of the picked kind (a new threshold, a frame) takes the label with it.
        s.on_pick((*boxes.center[i, :2], 80.0), DOWN)
        assert s.picked is not None
        s.panels.model.threshold.value = 0.05
        assert s.picked is None and server.scene.get_handle_by_name(scene_draw.NODE_PICKED) is None
    finally:
        s.close()
        server.gui.reset()
        server.scene.reset()
