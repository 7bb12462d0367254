"""Issue 24 without a browser: the controls that do nothing in the current setting say so, the BEV PNG and
the gate maps carry headings, velocities, metres, the ego and its forward arrow, and the metrics panel and the
exported JSON give every matched box's heading and velocity error (AOE)."""

from __future__ import annotations

import contextlib
import math
from dataclasses import replace

import numpy as np
import pytest
from app_fixtures import server  # noqa: F401 (pytest fixture)
from drive_factory import write_tiny_dataset

from app import colormap
from app import gates as G
from app.bev import (
    VELOCITY_MIN_SPEED_MPS,
    BevView,
    BoxLayer,
    heading_tick_ends,
    render_bev,
    velocity_arrow_ends,
)
from app.client_state import ClientState, GateModality, GateView
from app.export import results_dict
from app.frame_source import open_dataset
from app.metrics_panel import box_errors, frame_metrics_dict, frame_summary, summary_markdown
from app.panels import ModelPanel, inert_controls
from app.prediction import GateArrays, ModelSettings, Prediction
from app.scene_draw import ego_forward
from lirafusion.config import FusionMode, GateMode, HeadKind
from lirafusion.data.frame import Boxes
from lirafusion.model.timings import StageTimings

TOL = 60  # L1 RGB distance that still counts as a colour (antialiased lines)


@pytest.fixture(scope="module")
def frame(tmp_path_factory):
    from app_fixtures import tiny_zoo

    root, drive = write_tiny_dataset(tmp_path_factory.mktemp("panels"), n_scenes=1, n_keyframes=2)
    zoo = tiny_zoo(root)
    source = open_dataset(root, drive.version, zoo.input_config)
    return source.frame(source.token(0, 1))


def _has(img: np.ndarray, uv, color, radius: int = 2) -> bool:
    u, v = (int(round(float(x))) for x in uv)
    win = img[max(v - radius, 0): v + radius + 1, max(u - radius, 0): u + radius + 1].reshape(-1, 3).astype(int)
    return bool(len(win)) and bool((np.abs(win - np.array(color)).sum(axis=1) < TOL).any())


def _prediction(frame, boxes: Boxes) -> Prediction:
    return Prediction(frame.sample_token, ModelSettings(), "test/full_cs", boxes, None, StageTimings({"head": 1.0}),
                      100, 5)


def _car(boxes: Boxes) -> int:
    return next(i for i, k in enumerate(boxes.labels) if boxes.classes[k] == "car")


def _flipped(frame) -> Boxes:
    """The frame's GT as predictions, score 0.9: the car turned around and every box predicted still."""
    gt = frame.gt.boxes
    yaw = gt.yaw.copy()
    yaw[_car(gt)] += math.pi
    return replace(gt, yaw=yaw, velocity=np.zeros_like(gt.velocity), scores=np.full(len(gt), 0.9, np.float32))


# ----- controls -----


def test_inert_controls_name_why():
    lo = inert_controls(ModelSettings(fusion=FusionMode.LO))
    assert set(lo) == {"radar", "gate"} and "lo has no gates" in lo["gate"] and "no radar" in lo["radar"]
    early = inert_controls(ModelSettings(fusion=FusionMode.EARLY))
    assert set(early) == {"gate"} and "early" in early["gate"]
    assert inert_controls(ModelSettings(fusion=FusionMode.FULL)) == {}
    assert inert_controls(ModelSettings(fusion=FusionMode.MIDDLE)) == {}
    query = inert_controls(ModelSettings(fusion=FusionMode.QUERY, head=HeadKind.TRANS))
    assert "head" in query and "trans head only" in query["head"]


def test_the_model_panel_disables_what_lo_ignores_and_keeps_its_value(server):
    changes = []
    panel = ModelPanel(server.gui, ClientState(), lambda **c: changes.append(c), lambda _: None, lambda **c: None,
                       contextlib.nullcontext())
    try:
        assert not panel.radar.disabled and not panel.gate.disabled and panel.inert.content == ""
        panel.gate.value = GateMode.CHANNEL_CONSTANT.value
        panel.fusion.value = FusionMode.LO.value  # a server-side edit runs the callbacks, as a user's does
        assert {"fusion": FusionMode.LO} in changes
        assert panel.radar.disabled and panel.gate.disabled and not panel.fusion.disabled
        assert panel.gate.hint.startswith("no effect now: lo has no gates")
        assert "**gating**: lo has no gates" in panel.inert.content and "kept" in panel.inert.content
        assert panel.gate.value == GateMode.CHANNEL_CONSTANT.value  # remembered for when it applies again
        panel.fusion.value = FusionMode.EARLY.value
        assert not panel.radar.disabled and panel.gate.disabled and "early" in panel.gate.hint
        panel.fusion.value = FusionMode.FULL.value
        assert not panel.radar.disabled and not panel.gate.disabled and panel.inert.content == ""
        assert not panel.gate.hint.startswith("no effect")
    finally:
        server.gui.reset()


# ----- the BEV PNG -----


def test_bev_boxes_carry_heading_ticks_and_velocity_arrows(frame):
    view = BevView(extent_m=30.0, size_px=600)
    gt = frame.gt.boxes
    moving = np.linalg.norm(np.nan_to_num(gt.velocity[:, :2]), axis=1) > 0.5
    assert moving.any(), "the tiny drive has moving tracks"
    img = render_bev(frame, [BoxLayer(gt, colormap.PRED_COLOR, velocity=True)], view, show_radar=False)
    # The heading tick pokes out of the front face: its end is drawn, and outside the box's outline.
    _, tips = heading_tick_ends(gt)
    inside = np.abs(tips - gt.center[:, :2]).max(axis=1) < view.extent_m - 2
    px = view.to_pixels(tips[inside])
    assert all(_has(img, p, colormap.PRED_COLOR) for p in px)
    assert (np.linalg.norm(tips - gt.center[:, :2], axis=1) > gt.lwh[:, 0] / 2 + 0.5).all()
    # A velocity arrow per box faster than the threshold, ending where it would be a second later: the car's
    # (6 m/s) ends well beyond its heading tick, where nothing is drawn without the arrows.
    speed = np.linalg.norm(np.nan_to_num(gt.velocity[:, :2]), axis=1)
    start, arrow = velocity_arrow_ends(gt)
    assert len(arrow) == (speed >= VELOCITY_MIN_SPEED_MPS).sum()
    car = _car(gt)
    tip = view.to_pixels((gt.center[car, :2] + gt.velocity[car, :2])[None])[0]
    assert speed[car] > 5 and _has(img, tip, colormap.PRED_COLOR)
    plain = render_bev(frame, [BoxLayer(gt, colormap.PRED_COLOR)], view, show_radar=False)
    assert not _has(plain, tip, colormap.PRED_COLOR)


def test_radar_is_drawn_in_one_okabe_ito_colour_apart_from_the_boxes(frame):
    """The BEV PNG's radar dots, the 3D view's radar points and arrows, and the legend take one colour from the
    colour table, away from every box colour (a red would sit beside vermillion for protan eyes)."""
    from app import scene_draw
    from app.client_state import ColorMode
    from lirafusion.data.schema import RADAR

    box_colors = (colormap.GT_COLOR, colormap.PRED_COLOR, colormap.PRED_B_COLOR, colormap.ONLY_A_COLOR,
                  colormap.ONLY_B_COLOR)
    assert colormap.COLOR_NAMES[colormap.RADAR_COLOR] == "reddish purple"
    assert all(np.abs(np.subtract(colormap.RADAR_COLOR, c)).sum() > 2 * TOL for c in box_colors)
    view = BevView(extent_m=30.0, size_px=600)
    xy = RADAR.cols(frame.radar, "x", "y")
    inside = np.abs(xy).max(axis=1) < view.extent_m - 2
    assert inside.sum() > 5, "the tiny drive's radar sees something near the ego"
    img = render_bev(frame, [], view)
    bare = render_bev(frame, [], view, show_radar=False)
    px = view.to_pixels(xy[inside])
    assert np.mean([_has(img, p, colormap.RADAR_COLOR, radius=0) for p in px]) > 0.9
    assert not any(_has(bare, p, colormap.RADAR_COLOR, radius=0) for p in px)
    assert (scene_draw.radar_colors(frame, ColorMode.HEIGHT) == colormap.RADAR_COLOR).all()
    assert f"rgb{colormap.RADAR_COLOR}" in scene_draw.legend_html()


def test_bev_has_the_ego_its_forward_arrow_and_metres(frame):
    view = BevView(extent_m=30.0, size_px=600)
    img = render_bev(frame, [], view, show_radar=False)
    bare = render_bev(frame, [], view, show_radar=False, metres=False)
    black = (0, 0, 0)
    assert _has(img, view.to_pixels(np.zeros((1, 2)))[0], black, radius=1)  # the ego dot on the LiDAR origin
    fwd = ego_forward(frame)[:2]
    assert abs(np.linalg.norm(fwd) - 1) < 1e-6
    from app.scene_draw import ego_box_in_lidar

    centre = ego_box_in_lidar(frame).center[0, :2]
    assert _has(img, view.to_pixels((centre + 6.0 * fwd)[None])[0], black, radius=2)  # along the forward arrow
    # Metres: a 10 m scale bar in the bottom-right corner, ticks on the bottom edge; gone with metres=False.
    row = view.size_px - 30
    bar = (img[row, :, :].astype(int).sum(axis=1) < 60).nonzero()[0]
    assert abs((bar.max() - bar.min()) * view.m_per_px - 10.0) < 1.0
    assert not (bare[row, bar.min() + 5: bar.max() - 5].astype(int).sum(axis=1) < 60).all()
    tick = int(round(view.to_pixels(np.array([[10.0, 0.0]]))[0, 0]))
    assert (img[-4:, tick].astype(int).sum(axis=1) < 60).all()


def test_gate_maps_mark_the_ego_forward_and_metres():
    rng = np.random.default_rng(0)
    gates = GateArrays([rng.random((4, 32, 32), dtype=np.float32)], [rng.random((4, 32, 32), dtype=np.float32)])
    geo = G.MapGeometry.of((-51.2, -51.2, -5.0, 51.2, 51.2, 3.0), (0.0, 1.0))
    plain, _ = G.panel_image(gates, GateModality.LIDAR, 0, GateView.MEAN, 0)
    img, caption = G.panel_image(gates, GateModality.LIDAR, 0, GateView.MEAN, 0, geo)
    assert "the ego" in caption and "forward" in caption and "in m" in caption
    left, bottom = G.AXIS_MARGIN_PX
    assert img.shape[0] == plain.shape[0] + bottom and img.shape[1] == plain.shape[1] + left
    # The map starts `left` px in; its centre (the LiDAR origin) is the white ego dot, the arrow goes up (+y).
    c, r = left + G.PANEL_PX // 2, G.PANEL_PX // 2

    def white(row: int) -> bool:
        return bool((img[row, c - 1: c + 2] == 255).all(axis=1).any())

    assert white(r) and white(r - 15) and not white(r + 15)
    summary = G.summary_image(gates, geometry=geo)
    assert summary.shape[0] > G.summary_image(gates).shape[0]  # the line saying what the marks are


# ----- heading and velocity errors -----


def test_box_errors_find_the_backwards_box_and_the_still_prediction(frame):
    boxes = _flipped(frame)
    pred = _prediction(frame, boxes)
    s = frame_summary(frame, pred, 0.5)
    assert s.table is not None and s.table.total.tp == len(boxes)
    errs = {e.pred_index: e for e in s.boxes}
    car = _car(boxes)
    assert errs[car].backwards and errs[car].yaw_err_rad == pytest.approx(math.pi, abs=1e-4)
    assert all(e.yaw_err_rad == pytest.approx(0.0, abs=1e-4) for i, e in errs.items()
               if i != car and not math.isnan(e.yaw_err_rad))
    gt_speed = np.hypot(*frame.gt.boxes.velocity[:, :2].T)
    for i, e in errs.items():
        if not math.isnan(e.velocity_err_mps):
            assert e.velocity_err_mps == pytest.approx(gt_speed[e.gt_index], abs=1e-4)  # predicted still
    md = summary_markdown(s)
    assert "AOE rad" in md and "face backwards" in md and "predicted still" in md and "| heading err |" in md
    d = frame_metrics_dict(frame, pred, 0.5)
    assert d["metrics"]["aoe"] is not None and len(d["metrics"]["boxes"]) == len(boxes)
    assert {"yaw_err_rad", "velocity_err_mps", "pred_speed_mps", "gt_speed_mps"} <= set(d["metrics"]["boxes"][0])
    # AVE as the devkit takes it: none for the barrier (its parked 0 m/s would pull the mean down), the car's
    # whole speed (predicted still), and the frame's over the boxes that have one.
    classes = d["metrics"]["classes"]
    assert classes["barrier"]["ave"] is None and classes["car"]["ave"] == pytest.approx(gt_speed[_car(boxes)], abs=1e-4)
    defined = [e.velocity_err_mps for e in s.boxes if not math.isnan(e.velocity_err_mps)]
    assert d["metrics"]["ave"] == pytest.approx(np.mean(defined)) and s.table.total.ave == pytest.approx(np.mean(defined))


def test_exported_json_carries_each_frames_errors(frame):
    boxes = _flipped(frame)
    out = results_dict([(frame, _prediction(frame, boxes))])
    errs = out["meta"]["errors"][frame.sample_token]
    assert errs["tp"] == len(boxes) and errs["aoe"] == pytest.approx(
        np.nanmean([b["yaw_err_rad"] if b["yaw_err_rad"] is not None else np.nan for b in errs["boxes"]]), abs=1e-3)
    assert [b["pred_index"] for b in errs["boxes"]] == sorted(b["pred_index"] for b in errs["boxes"])
    assert len(out["results"][frame.sample_token]) == len(boxes)
    assert set(out["meta"]) >= {"use_camera", "use_lidar", "use_radar", "use_map", "use_external"}
    assert len(box_errors(frame, boxes, np.full(len(boxes), -1))) == 0
