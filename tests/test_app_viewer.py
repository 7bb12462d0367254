"""The web viewer without a browser: callbacks change the tab's state and scene, toggles pick the right
model, radar off feeds no radar, stale boxes never stay up, and every tab is its own session."""

from __future__ import annotations

import json
import time
from dataclasses import replace

import numpy as np
import pytest
from app_fixtures import ctx, server, tiny_zoo  # noqa: F401 (pytest fixtures)
from drive_factory import write_tiny_dataset

from app import scene_draw, viewer_session
from app.compare import compare
from app.controller import Slot
from app.export import results_dict
from app.frame_source import open_dataset
from app.models import ModelRunner
from app.prediction import ModelSettings
from app.viewer_session import ViewerSession
from lirafusion.config import FusionMode, GateMode, HeadKind
from lirafusion.zoo.variants import APP_VARIANTS, BASELINES, VARIANTS, heads_for, variant_for

WAIT_S = 120  # tiny models take well under a second alone; the shared 2-core machine can be busy


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root, drive = write_tiny_dataset(tmp_path_factory.mktemp("app"), n_scenes=2, n_keyframes=3, rain_scene=1)
    return root, drive


@pytest.fixture
def session(ctx, server):
    s = ViewerSession(server, ctx)
    s.panels.model.threshold.value = 0.0  # random weights score ~0.1: show them all
    assert s.controller.wait_for_predictions(WAIT_S)
    yield s
    s.close()
    server.gui.reset()
    server.scene.reset()


def node(server, name):
    return server.scene.get_handle_by_name(name)


def label_nodes(server, kind):
    prefix = f"{scene_draw.NODE_LABELS}/{kind}/"
    return [n for n in server.scene._handle_from_node_name if n.startswith(prefix)]


def test_scene_nodes_match_the_frame(session, server):
    f = session.frame
    lidar = node(server, scene_draw.NODE_LIDAR)
    assert lidar.points.shape == (len(f.lidar), 3) and lidar.points.dtype == np.float32
    np.testing.assert_allclose(lidar.points, f.lidar[:, :3])
    assert node(server, scene_draw.NODE_RADAR).points.shape == (len(f.radar), 3)
    from lirafusion.data.schema import RADAR

    speed = np.hypot(RADAR.col(f.radar, "vx_comp"), RADAR.col(f.radar, "vy_comp"))
    moving = int((speed >= scene_draw.RADAR_ARROW_MIN_SPEED_MPS).sum())
    arrows = node(server, scene_draw.NODE_RADAR_VELOCITY)
    assert moving > 0 and arrows.points.shape == (3 * moving, 2, 3)  # shaft + 2 barbs per moving return
    np.testing.assert_allclose(arrows.points[0, 1, :2] - arrows.points[0, 0, :2],
                               RADAR.cols(f.radar, "vx_comp", "vy_comp")[speed >= scene_draw.RADAR_ARROW_MIN_SPEED_MPS][0] * scene_draw.RADAR_ARROW_HORIZON_S,
                               rtol=1e-5, atol=1e-5)
    assert node(server, scene_draw.NODE_EGO) is not None
    gt = node(server, "/boxes/gt")
    assert gt.points.shape == (scene_draw.SEGMENTS_PER_BOX * len(f.gt), 2, 3)
    pred = session.controller.shown(Slot.A)
    n = len(pred.boxes)
    assert n > 0
    assert session.box_node(scene_draw.NODE_BOXES, "pred").points.shape == (scene_draw.SEGMENTS_PER_BOX * n, 2, 3)
    # Predicted velocity arrows: shaft and two barbs for each box predicted to move.
    speed = np.hypot(*np.nan_to_num(pred.boxes.velocity).T)
    moving = int((speed >= scene_draw.RADAR_ARROW_MIN_SPEED_MPS).sum())
    vel = session.box_node(scene_draw.NODE_VELOCITY, "pred")
    assert (vel.points.shape if vel is not None else (0, 2, 3)) == (3 * moving, 2, 3)
    assert session.counts[Slot.A.value].arrows == moving
    # Labels only when asked, and then the nearest MAX_LABELS of each kind.
    assert not label_nodes(server, "gt") and not label_nodes(server, "pred")
    session.panels.model.show_labels.value = True
    assert len(label_nodes(server, "gt")) == min(len(f.gt), scene_draw.MAX_LABELS)
    assert len(label_nodes(server, "pred")) == min(n, scene_draw.MAX_LABELS)
    first = node(server, f"{scene_draw.NODE_LABELS}/pred/0").position
    nearest = pred.boxes.center[np.argmin(np.hypot(pred.boxes.center[:, 0], pred.boxes.center[:, 1])), :2]
    assert np.hypot(*first[:2]) <= np.hypot(*nearest) + 0.1


def test_display_toggles_redraw_without_inference(session, server, ctx):
    runs = ctx.worker.runs
    scores = session.controller.shown(Slot.A).boxes.scores
    th = float(np.median(scores))
    session.panels.model.threshold.value = th
    assert session.box_node(scene_draw.NODE_BOXES, "pred").points.shape[0] == scene_draw.SEGMENTS_PER_BOX * int((scores >= th).sum())
    session.panels.model.threshold.value = 1.0
    assert session.box_node(scene_draw.NODE_BOXES, "pred") is None and not label_nodes(server, "pred")
    session.panels.model.threshold.value = 0.0
    labels = session.controller.shown(Slot.A).boxes.label_names()
    session.panels.model.classes["car"].value = False
    assert session.counts[Slot.A.value].segments == scene_draw.SEGMENTS_PER_BOX * sum(c != "car" for c in labels)
    assert session.counts["gt"].segments == scene_draw.SEGMENTS_PER_BOX * sum(
        c != "car" for c in session.frame.gt.boxes.label_names())
    session.panels.model.classes["car"].value = True
    session.panels.model.show_gt.value = False
    assert node(server, "/boxes/gt") is None
    session.panels.model.show_pred.value = False
    assert session.box_node(scene_draw.NODE_BOXES, "pred") is None
    session.panels.model.show_pred.value = True
    session.panels.display.show_radar.value = False
    assert node(server, scene_draw.NODE_RADAR) is None and node(server, scene_draw.NODE_RADAR_VELOCITY) is None
    session.panels.display.point_size.value = 0.2
    assert node(server, scene_draw.NODE_LIDAR).point_size == pytest.approx(0.2)
    session.panels.display.color.value = "intensity"
    assert session.state.color_mode.value == "intensity"
    assert ctx.worker.runs == runs, "display-only toggles must not run the model"


def test_toggles_select_the_matching_model(ctx):
    zoo = ctx.zoo
    canonical = {}
    for head in HeadKind:
        for mode in FusionMode:
            for gate in GateMode:
                for seven in (False, True):
                    for radar in (True, False):
                        settings = ModelSettings(radar, mode, gate, head, seven)
                        spec = zoo.spec(settings)
                        v = spec.variant
                        assert v == variant_for(mode, gate, head, seven) and v.fusion is mode
                        assert spec.checkpoint is None and spec.name.startswith(f"tiny/{v.name} ")
                        # The tests' zoo: the six CenterHead variants at random init, the others untrained.
                        assert spec.runnable == (v in VARIANTS)
                        assert ("random init" if v in VARIANTS else "(not trained)") in spec.name
                        c = settings.canonical()
                        assert c.variant == v and ModelSettings.of_variant(v, c.radar) == c
                        assert settings.normalized().variant == v and settings.normalized().radar == radar
                        canonical.setdefault(v.name, set()).add(c)
    # One variant per choice, every variant some choice, and one cache entry per (variant, radar fed).
    assert set(canonical) == {v.name for v in APP_VARIANTS}
    assert all(len(cs) == (2 if ModelSettings.of_variant(variant_for(*_fields(cs))).fusion.uses_radar else 1)
               for cs in canonical.values())
    assert ctx.untrained == tuple(v.name for v in APP_VARIANTS if v not in VARIANTS)
    # Radar off is the same weights, fed differently; gates do not exist without middle fusion.
    assert zoo.spec(ModelSettings(False)) == zoo.spec(ModelSettings(True))
    assert ModelSettings(True, FusionMode.EARLY, GateMode.CHANNEL_CONSTANT).canonical() == \
        ModelSettings(True, FusionMode.EARLY, GateMode.CHANNEL_SPECIFIC).canonical()
    assert ModelSettings(True, FusionMode.LO).canonical() == ModelSettings(False, FusionMode.LO).canonical()


def _fields(settings):
    s = next(iter(settings))
    return s.fusion, s.gate, s.head, s.seven_classes


def test_zoo_checkpoint_backs_its_variant(tmp_path):
    from lirafusion.config import preset
    from lirafusion.model.checkpoint import save_checkpoint
    from lirafusion.model.detector import build_detector

    cfg = preset("tiny", fusion=FusionMode.MIDDLE, gate=GateMode.CHANNEL_CONSTANT)
    save_checkpoint(tmp_path / "middle_cc" / "model", build_detector(cfg), cfg)  # lirafusion/zoo.py's layout
    zoo = ModelRunner("tiny", zoo_dir=tmp_path)
    spec = zoo.spec(ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT))
    assert spec.checkpoint == tmp_path / "middle_cc" / "model" and "(middle_cc)" in spec.name
    assert zoo.spec(ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_SPECIFIC)).checkpoint is None
    assert ModelRunner("lite", zoo_dir=tmp_path).spec(  # a zoo of another preset is not used
        ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT)).checkpoint is None
    loaded = zoo.model(spec)
    assert loaded.config == cfg
    # A TransHead checkpoint backs its TransHead toggle only; the CenterHead one beside it is another model.
    trans = preset("tiny", fusion=FusionMode.MIDDLE, gate=GateMode.CHANNEL_CONSTANT, head="trans")
    save_checkpoint(tmp_path / "trans_middle_cc" / "model", build_detector(trans), trans)
    spec = zoo.spec(ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT, HeadKind.TRANS))
    assert spec.checkpoint == tmp_path / "trans_middle_cc" / "model" and spec.variant.name == "trans_middle_cc"
    assert zoo.spec(ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT)).checkpoint.parent.name == "middle_cc"
    assert not zoo.spec(ModelSettings(True, FusionMode.FULL, head=HeadKind.TRANS)).runnable  # no folder, no random init
    user = ModelRunner("tiny", checkpoint=tmp_path / "trans_middle_cc", zoo_dir=tmp_path / "none")
    assert user.spec(ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT, HeadKind.TRANS)).runnable
    assert not user.spec(ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT)).runnable
    assert user.runnable_variants() == (spec.variant,)
    user = ModelRunner("tiny", checkpoint=tmp_path / "middle_cc" / "model.json", zoo_dir=tmp_path / "none")
    assert user.spec(ModelSettings(False, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT)).checkpoint is not None
    assert user.spec(ModelSettings(True, FusionMode.FULL)).checkpoint is None
    folder = ModelRunner("tiny", checkpoint=tmp_path / "middle_cc", zoo_dir=tmp_path / "none")  # a zoo variant's folder
    assert folder.spec(ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT)).checkpoint == tmp_path / "middle_cc" / "model"


def test_an_untrained_variant_says_so_and_the_tab_keeps_serving(session, server, ctx):
    runs, gt = ctx.worker.runs, len(session.frame.gt)
    session.panels.model.head.value = "trans"  # trans_full_cs: not trained in the tests' zoo
    m, info = session.panels.model, ctx.zoo.describe(session.state.model)
    assert session.state.model == ModelSettings(True, FusionMode.FULL, GateMode.CHANNEL_SPECIFIC, HeadKind.TRANS)
    assert info.variant.name == "trans_full_cs" and not info.spec.runnable
    # The panel names the variant, its folder, and the commands that train and publish it.
    text = m.info.content
    assert "**variant `trans_full_cs` is not trained**" in text and str(ctx.zoo.zoo_dir / "trans_full_cs") in text
    assert info.train_command in text and info.train_command.startswith(
        "python main.py train --preset tiny --head trans --fusion full") and info.publish_command in text
    assert "not trained" in session.status.content and "computing" not in session.status.content
    # Nothing asked, nothing awaited, no boxes; points and ground truth stay.
    assert session.controller.settings(Slot.A) is None and not session.controller.pending()
    assert session.box_node(scene_draw.NODE_BOXES, "pred") is None and session.visible_boxes(Slot.A) is None
    assert node(server, "/boxes/gt").points.shape[0] == scene_draw.SEGMENTS_PER_BOX * gt
    assert node(server, scene_draw.NODE_LIDAR) is not None
    assert "not trained" in session.panels.metrics.frame.content and "not trained" in session.panels.gates.caption.content
    assert "model: none" in session.panels.frames.info.content and "computing" not in session.panels.frames.info.content
    session.on_scene_metrics()
    assert "not trained" in session.panels.metrics.scene.content
    session.panels.compare.compare.value = True  # B (radar off) has weights; A has none
    assert "nothing to compare: A = `trans_full_cs` not trained" in session.panels.compare.text.content
    session.panels.compare.compare.value = False
    # Browsing goes on: each frame draws its points and ground truth, and playback never waits.
    session.panels.frames.step.value = "next ▶"
    assert session.state.frame_index == 1 and session.controller.wait_for_predictions(1) is False
    assert node(server, "/boxes/gt").points.shape[0] == scene_draw.SEGMENTS_PER_BOX * len(session.frame.gt)
    assert ctx.worker.runs == runs and ctx.worker.failures == 0, "an untrained variant runs no model"
    # Back to a variant with weights: its detections come.
    session.panels.model.head.value = "center"
    assert session.controller.settings(Slot.A) == session.state.model
    assert session.controller.wait_for_predictions(WAIT_S)
    assert session.controller.shown(Slot.A).model_name.startswith("tiny/full_cs ")
    assert "variant `full_cs`: **random init**" in m.info.content and info.train_command not in m.info.content


def test_the_baseline_selector_sets_head_fusion_and_classes(session):
    m = session.panels.model
    for v in BASELINES:
        m.baseline.value = v.baseline
        st = session.state.model
        assert st.variant == v and (st.head, st.fusion, st.seven_classes) == (v.head, v.fusion, v.seven_classes)
        assert (m.head.value, m.fusion.value) == (v.head.value, v.fusion.value)
        assert f"`tiny/{v.name} (not trained)`" in m.info.content  # no baseline is random-init in the tests' zoo
    # Head and fusion by hand: the selector names the baseline they make, `none` for LiRaFusion's variants.
    m.fusion.value = "full"
    assert m.baseline.value == "none" and not session.state.model.seven_classes  # no 7-class full model
    m.fusion.value = "lo"
    assert m.baseline.value == "none" and session.state.model.variant.name == "lo"  # 10 classes: not CenterPoint-7
    m.head.value = "trans"
    assert m.baseline.value == "FUTR3D-LO" and session.state.model.variant.name == "trans_lo"
    m.head.value, m.fusion.value = "center", "paint"
    assert m.baseline.value == "EZFusion-LR*"
    m.fusion.value = "query"  # FUTR3D-LR's radar is read by the TransHead's queries: the head follows
    assert m.head.value == "trans" and m.baseline.value == "FUTR3D-LR"
    assert heads_for("query") == (HeadKind.TRANS,) and "with the trans head only" in m.info.content
    m.head.value = "center"  # refused: the widget shows the head the variant has
    assert m.head.value == "trans" and session.state.model.head is HeadKind.TRANS
    m.baseline.value = "none"  # LiRaFusion on the current head
    assert session.state.model.variant.name == "trans_full_cs" and m.fusion.value == "full"
    m.head.value = "center"
    assert session.state.model == ModelSettings() and session.controller.wait_for_predictions(WAIT_S)


def test_gui_toggles_change_model_and_radar_input(session, server):
    assert session.controller.shown(Slot.A).radar_points_in > 0
    session.panels.model.fusion.value = "middle"
    session.panels.model.gate.value = "channel_constant"
    assert session.state.model == ModelSettings(True, FusionMode.MIDDLE, GateMode.CHANNEL_CONSTANT)
    assert "tiny/middle_cc" in session.panels.model.info.content
    assert session.controller.wait_for_predictions(WAIT_S)
    p = session.controller.shown(Slot.A)
    assert p.model_name.startswith("tiny/middle_cc") and p.radar_points_in > 0
    assert p.gates is not None and all(g.shape[0] == 1 for g in p.gates.lidar + p.gates.radar)
    assert "one map" in session.panels.gates.caption.content
    session.panels.model.radar.value = False
    assert session.controller.wait_for_predictions(WAIT_S)
    p = session.controller.shown(Slot.A)
    assert p.radar_points_in == 0 and p.lidar_points_in > 0, "radar off must feed the model no radar points"
    assert "radar OFF" in session.panels.metrics.frame.content and "radar off (0 pts)" in session.panels.metrics.frame.content
    session.panels.model.fusion.value = "lo"
    assert session.controller.wait_for_predictions(WAIT_S)
    assert session.controller.shown(Slot.A).model_name.startswith("tiny/lo")
    assert "lo has no gates" in session.panels.gates.caption.content  # the panel says why (app.panels.inert_controls)


def test_new_setting_never_shows_stale_boxes(session, server, ctx):
    assert session.box_node(scene_draw.NODE_BOXES, "pred") is not None
    # Rapid toggling: each change drops the drawn boxes at once unless that setting is cached.
    for radar, fusion in ((False, "full"), (True, "early"), (False, "early"), (True, "full"), (True, "early")):
        session.panels.model.radar.value = radar
        session.panels.model.fusion.value = fusion
        want = session.state.model.canonical()
        shown = session.controller.shown(Slot.A)
        if shown is not None:
            assert shown.settings == want and shown.sample_token == session.frame.sample_token
        else:
            assert session.box_node(scene_draw.NODE_BOXES, "pred") is None
    assert session.controller.wait_for_predictions(WAIT_S)
    assert session.controller.shown(Slot.A).settings == ModelSettings(True, FusionMode.EARLY).canonical()
    n = len(session.controller.shown(Slot.A).boxes)
    assert session.box_node(scene_draw.NODE_BOXES, "pred").points.shape[0] == scene_draw.SEGMENTS_PER_BOX * n
    # Back to a cached setting: drawn immediately, no model run.
    runs = ctx.worker.runs
    session.panels.model.fusion.value = "full"
    assert session.controller.shown(Slot.A).settings == ModelSettings(True, FusionMode.FULL).canonical()
    assert ctx.worker.runs == runs


def test_toggling_back_shows_the_kept_drawing_by_a_visibility_flip(session, server, monkeypatch):
    """Slot A's drawing of a setting shown moments ago stays in the scene, hidden: toggling back shows it by a
    visibility flip, no new node (viser draws a flip in the frame that applies it, a new node a frame later).
    What is shown is exactly a fresh drawing of the shown boxes; a threshold change drops the kept ones."""

    def pred_nodes():
        return {n: h for n, h in server.scene._handle_from_node_name.items()
                if n.startswith(f"{scene_draw.NODE_BOXES}/pred~")}

    session.panels.model.radar.value = False
    assert session.controller.wait_for_predictions(WAIT_S)
    off = session.box_node(scene_draw.NODE_BOXES, "pred")
    assert off is not None and off.visible and len(pred_nodes()) == 2, "radar on kept, hidden"
    added = []
    add = session.scene.add_line_segments
    monkeypatch.setattr(session.scene, "add_line_segments", lambda *a, **kw: added.append(a[0]) or add(*a, **kw))
    flips = session.box_pool.flips
    session.panels.model.radar.value = True  # cached: the kept drawing
    assert session.controller.shown(Slot.A).radar_points_in > 0 and session.box_pool.flips == flips + 1
    assert added == [], "a flip sends no line segments"
    back = session.box_node(scene_draw.NODE_BOXES, "pred")
    assert back.visible and not off.visible and sum(h.visible for h in pred_nodes().values()) == 1
    np.testing.assert_array_equal(back.points, scene_draw.box_segments(session.visible_boxes(Slot.A)))
    assert session.counts[Slot.A.value].segments == len(back.points)
    assert "radar on" in session.status.content
    monkeypatch.setattr(session.scene, "add_line_segments", add)
    session.panels.model.threshold.value = 0.05
    assert len(pred_nodes()) == 1, "another threshold's drawings are not kept"
    shown = session.box_node(scene_draw.NODE_BOXES, "pred")
    np.testing.assert_array_equal(shown.points, scene_draw.box_segments(session.visible_boxes(Slot.A)))


def test_velocity_from_the_radar_doppler_reads_out_slot_a_without_a_model_run(session, ctx):
    """The Model panel's "velocity from: radar Doppler" reads slot A's cached boxes out of the radar of the frame
    the model read (lirafusion.model.radar_velocity, as `eval --radar-velocity doppler`): the drawn arrows, the
    frame's metrics, the status line and the export follow, no model runs, the read-out is kept per prediction,
    and the scene metrics and Seeds block say they are the head's. Disabled, with its reason, for a radar model
    with radar off (`eval` refuses `--radar off` with it); a LiDAR-only fusion takes it as LiDAR + radar."""
    from app.metrics_panel import frame_summary, summary_markdown
    from lirafusion.model.detect import SOURCE_MODEL, SOURCE_RADAR
    from lirafusion.model.radar_velocity import read_out_boxes

    panel = session.panels.model
    p, runs = session.controller.shown(Slot.A), ctx.worker.runs
    assert session.shown(Slot.A) is p and not panel.velocity.disabled
    panel.velocity.value = "radar Doppler"
    assert ctx.worker.runs == runs and session.controller.shown(Slot.A) is p
    model_frame = ctx.source.frame(p.sample_token, ctx.zoo.input_for(p.settings))
    want, r = read_out_boxes(p.boxes, model_frame.radar)
    c = r.count()
    assert c.decided > 0, "the tiny scene's radar returns fall in some boxes"
    read = session.shown(Slot.A)
    np.testing.assert_array_equal(read.boxes.velocity, want.velocity)
    np.testing.assert_array_equal(read.boxes.yaw, want.yaw)
    np.testing.assert_array_equal(read.boxes.center, p.boxes.center)
    vel = session.box_node(scene_draw.NODE_VELOCITY, "pred")
    arrows = scene_draw.velocity_arrow_segments(session.visible_boxes(Slot.A))
    np.testing.assert_array_equal(vel.points if vel is not None else np.zeros((0, 2, 3)), arrows)
    head_arrows = scene_draw.velocity_arrow_segments(
        scene_draw.filter_boxes(p.boxes, session.state.score_threshold, session.state.classes))
    assert not (arrows.shape == head_arrows.shape and np.array_equal(arrows, head_arrows)), "the arrows changed"
    th = session.state.score_threshold
    assert session.panels.metrics.frame.content == summary_markdown(frame_summary(session.frame, read, th))
    assert viewer_session.HEAD_VELOCITY_NOTE in session.panels.metrics.scene.content
    assert viewer_session.HEAD_VELOCITY_NOTE in session.panels.metrics.seeds.content
    assert f"velocity: radar Doppler** ({c.decided} of {c.boxes} boxes read out" in session.status.content
    assert "velocity from radar Doppler" in session.status.content and "(cached)" in session.status.content

    data, name = session.export_results()
    d = json.loads(data)
    rows = d["results"][session.frame.sample_token]
    keep = scene_draw.filter_mask(p.boxes, th, session.state.classes)
    assert name.endswith("_doppler.json") and len(rows) == int(keep.sum())
    assert d["meta"]["radar_readout"] == {"boxes": int(keep.sum()), "decided": int(r.decided[keep].sum()),
                                          "flipped": int(r.flipped[keep].sum())}
    assert [row["velocity_source"] for row in rows] == [SOURCE_RADAR if k else SOURCE_MODEL for k in r.decided[keep]]
    assert [row["heading_turned_by_radar"] for row in rows] == r.flipped[keep].tolist()
    assert [row["velocity"][0] for row in rows] != [row["velocity"][0] for row in
                                                    results_dict([(session.frame, replace(p, boxes=p.boxes.select(keep)))],
                                                                 errors=False)["results"][session.frame.sample_token]]

    panel.velocity.value = "head"
    assert session.shown(Slot.A) is p and "velocity: radar Doppler" not in session.status.content
    assert viewer_session.HEAD_VELOCITY_NOTE not in session.panels.metrics.scene.content
    assert viewer_session.HEAD_VELOCITY_NOTE not in session.panels.metrics.seeds.content
    d = json.loads(session.export_results()[0])
    assert "radar_readout" not in d["meta"] and all("velocity_source" not in row
                                                   for row in d["results"][session.frame.sample_token])
    panel.velocity.value = "radar Doppler"
    assert session.shown(Slot.A) is read, "kept, not read out again"
    panel.radar.value = False
    assert session.controller.wait_for_predictions(WAIT_S)
    assert panel.velocity.disabled and "radar is off" in panel.velocity.hint and "**velocity from**" in panel.inert.content
    assert session.shown(Slot.A) is session.controller.shown(Slot.A), "no read-out without radar"
    assert "velocity: radar Doppler" not in session.status.content
    panel.fusion.value = "lo"
    assert session.controller.wait_for_predictions(WAIT_S)
    assert not panel.velocity.disabled, "lo + radar read-out: a LiDAR + radar system, as eval runs it"
    assert session.shown(Slot.A) is not session.controller.shown(Slot.A)
    assert "lo + radar read-out: a LiDAR + radar system" in session.status.content
    panel.radar.value = True
    panel.fusion.value = "full"
    assert not panel.velocity.disabled and panel.velocity.value == "radar Doppler", "kept for when it applies"


def test_a_model_change_answered_within_the_grace_is_one_batch(session, server, ctx):
    """A tab keeps its old boxes and status until the new result or STALE_GRACE_S (each batch costs the page
    a window of software-WebGL frames); after either, nothing stale is up."""
    session.defer_model_panels = True  # what a browser tab does
    assert session.controller.wait_for_predictions(WAIT_S)
    session.panels.frames.frame.value = 2  # a frame whose radar-off result no other test computed
    assert session.controller.wait_for_predictions(WAIT_S)
    status0 = session.status.content
    session.panels.model.radar.value = False
    if session.controller.pending():
        assert session.box_node(scene_draw.NODE_BOXES, "pred") is not None and session.status.content == status0
    assert session.controller.wait_for_predictions(WAIT_S)
    time.sleep(viewer_session.STALE_GRACE_S + 0.2)
    shown = session.controller.shown(Slot.A)
    assert shown.settings == session.state.model.canonical() and shown.radar_points_in == 0
    n = len(session.visible_boxes(Slot.A))
    assert session.box_node(scene_draw.NODE_BOXES, "pred").points.shape[0] == scene_draw.SEGMENTS_PER_BOX * n
    assert "radar OFF" in session.status.content and "computing" not in session.status.content


def test_frame_browser(session, server, ctx):
    src = ctx.source
    session.panels.frames.step.value = "next ▶"  # what a click on "next" sets; its callback steps
    assert session.state.frame_index == 1 and session.panels.frames.frame.value == 1
    assert session.frame.sample_token == src.token(0, 1)
    assert node(server, scene_draw.NODE_LIDAR).points.shape[0] == len(session.frame.lidar)
    shown = session.controller.shown(Slot.A)
    assert shown is None or shown.sample_token == src.token(0, 1)
    session.step(-5)
    assert session.state.frame_index == 0
    session.panels.frames.frame.value = 2
    assert session.frame.sample_token == src.token(0, 2)
    session.panels.frames.scene.value = src.scenes[1].label
    assert session.state.scene_index == 1 and session.state.frame_index == 0
    assert session.frame.sample_token == src.token(1, 0)
    assert "rain" in session.panels.frames.info.content and "rain" in src.scenes[1].label
    assert session.controller.wait_for_predictions(WAIT_S)
    assert session.controller.shown(Slot.A).sample_token == src.token(1, 0)


def test_playback_advances_with_detections(session, ctx):
    session.panels.frames.fps.value = 20.0
    session.panels.frames.play.value = True
    t_end = time.monotonic() + WAIT_S
    seen = set()
    while time.monotonic() < t_end and len(seen) < 3:
        seen.add(session.state.frame_index)
        time.sleep(0.02)
    session.panels.frames.play.value = False
    assert seen == {0, 1, 2}, "playback wraps through the scene's keyframes"


def test_playback_shows_every_frame_with_its_boxes_at_the_chosen_fps(dataset, server, monkeypatch):
    """A model slower than the frame period: every keyframe is still stepped to in order, none skipped, and
    each frame's boxes stay up a full 1/fps before the next frame replaces them (a frame whose boxes came
    and went at once would be skipped on screen: the page draws both batches in one render)."""
    from app.context import AppContext

    root, drive = dataset
    zoo = tiny_zoo(root)
    model_s, fps = 0.3, 4.0  # the model takes longer than a frame's 0.25 s
    predict = zoo.predict

    def slow_predict(*a, **kw):
        time.sleep(model_s)
        return predict(*a, **kw)

    monkeypatch.setattr(zoo, "predict", slow_predict)
    ctx = AppContext.create(open_dataset(root, drive.version, zoo.input_config), zoo)
    s = ViewerSession(server, ctx)
    try:
        assert s.controller.wait_for_predictions(WAIT_S)
        events: list[tuple[str, str, float]] = []  # (what, sample token, when)
        step, draw = s.step, s._draw_predictions

        def logged_step(*a, **kw):
            events.append(("begin", "", time.monotonic()))
            step(*a, **kw)  # the next frame replaces the boxes when its batch goes out, at the step's end
            events.append(("step", s.current_token(), time.monotonic()))

        def logged_draw(slots=tuple(Slot)):
            draw(slots)
            p = s.controller.shown(Slot.A)
            if Slot.A in slots and p is not None:
                events.append(("boxes", p.sample_token, time.monotonic()))

        s.step, s._draw_predictions = logged_step, logged_draw
        s.panels.frames.fps.value = fps
        s.panels.frames.play.value = True
        n_steps = 7  # more than two laps of the scene's three keyframes
        t_end = time.monotonic() + WAIT_S
        while len(s.played) < n_steps and time.monotonic() < t_end:
            time.sleep(0.02)
        s.panels.frames.play.value = False
        s._player.join(WAIT_S)
        played = list(s.played)
        assert played[:n_steps] == [(1 + i) % 3 for i in range(n_steps)], "every keyframe in order, wrapping"
        tokens = ctx.source.scenes[0].sample_tokens
        # Each step's boxes are the frame stepped to (never another's), drawn in the step (cached: its batch
        # goes out with the frame) or after it, and the next step begins 1/fps after the later of the two.
        begins = [i for i, e in enumerate(events) if e[0] == "begin"]
        ends = [i for i, e in enumerate(events) if e[0] == "step"]
        for k in range(len(ends) - 1):
            assert events[ends[k]][1] == tokens[played[k]]
            boxes = [i for i in range(begins[k], begins[k + 1]) if events[i][0] == "boxes"]
            assert boxes and {events[i][1] for i in boxes} == {tokens[played[k]]}, f"frame {played[k]}'s boxes"
            shown_at = events[begins[k] if boxes[-1] < ends[k] else boxes[-1]][2]
            up_s = events[begins[k + 1]][2] - shown_at
            assert up_s >= 1.0 / fps - 0.005, f"frame {played[k]}'s boxes stayed up {up_s:.3f} s"
    finally:
        s.close()
        ctx.close()
        server.gui.reset()
        server.scene.reset()


def test_compare_highlights_one_sided_detections(session, server):
    session.panels.compare.compare.value = True
    assert session.state.compare and session.state.compare_model.radar is False
    assert session.controller.wait_for_predictions(WAIT_S)
    a, b = session.visible_boxes(Slot.A), session.visible_boxes(Slot.B)
    assert session.controller.shown(Slot.B).radar_points_in == 0 and session.controller.shown(Slot.A).radar_points_in > 0
    r = compare(a, b)
    n_a, n_b = r.counts
    assert session.counts["only_a"].segments == scene_draw.SEGMENTS_PER_BOX * n_a
    assert session.counts["only_b"].segments == scene_draw.SEGMENTS_PER_BOX * n_b
    assert f"{n_a} only in A" in session.panels.compare.text.content
    assert session.panels.compare.image.visible and session.panels.compare.image.image.shape[2] == 3
    assert "(A: velocity from radar Doppler)" not in session.panels.compare.text.content
    session.panels.model.velocity.value = "radar Doppler"  # A's velocities read out: its line says so
    assert "(A: velocity from radar Doppler)" in session.panels.compare.text.content
    session.panels.model.velocity.value = "head"
    session.panels.compare.compare.value = False
    assert node(server, "/boxes/pred_b") is None and node(server, "/boxes/only_a") is None


def test_gate_panel_views(session):
    p = session.controller.shown(Slot.A)
    assert p.gates is not None and p.gates.lidar[0].shape[0] > 1  # default: full, channel-specific
    first = session.panels.gates.image.image.copy()
    session.panels.gates.view.value = "one channel"
    session.panels.gates.channel.value = 3
    assert "channel 3 of" in session.panels.gates.caption.content
    session.panels.gates.view.value = "most different channels"
    assert session.panels.gates.image.image.shape != first.shape
    session.panels.gates.modality.value = "radar"
    session.panels.gates.scale.value = "1"
    assert session.panels.gates.caption.content.startswith("radar gate, scale 1")
    session.panels.gates.drape.value = True
    assert session.scene.get_handle_by_name(scene_draw.NODE_GATE_GROUND) is not None


def test_failures_are_reported_not_raised(session):
    session.on_scene("no such scene")  # a callback failure: logged and shown, the tab keeps working
    assert "failed" in session.status.content and "no such scene" in session.status.content
    session.step(+1)
    assert session.state.frame_index == 1


def test_results_export_is_nuscenes_format(session):
    p = session.controller.shown(Slot.A)
    d = results_dict([(session.frame, p)])
    entries = d["results"][session.frame.sample_token]
    assert len(entries) == len(p.boxes) and d["meta"]["use_radar"] is True
    assert {"translation", "size", "rotation", "velocity", "detection_name", "detection_score", "attribute_name"} <= set(entries[0])
    json.dumps(d)


def test_each_tab_has_its_own_session(dataset):
    from app_fixtures import HeadlessTab

    from app.server import InspectionApp

    root, drive = dataset
    zoo = tiny_zoo(root)
    app = InspectionApp(open_dataset(root, drive.version, zoo.input_config), zoo, port=0)
    url = app.start()
    assert url.startswith("http://127.0.0.1:")
    try:
        with HeadlessTab(url), HeadlessTab(url):
            t_end = time.monotonic() + WAIT_S
            while len(app.sessions) < 2 and time.monotonic() < t_end:
                time.sleep(0.05)
            a, b = list(app.sessions.values())
            assert a.scene is not b.scene and a.gui is not b.gui and a.state is not b.state
            a.panels.model.radar.value = False
            a.panels.frames.frame.value = 2
            assert a.state.model.radar is False and a.state.frame_index == 2
            assert a.controller.settings(Slot.A).radar is False
            assert b.state.model.radar is True and b.state.frame_index == 0
            assert b.panels.model.radar.value is True
            assert a.scene.get_handle_by_name(scene_draw.NODE_LIDAR).points.shape[0] == len(a.frame.lidar)
            assert a.frame.sample_token != b.frame.sample_token
        t_end = time.monotonic() + 30
        while app.sessions and time.monotonic() < t_end:
            time.sleep(0.05)
        assert not app.sessions, "closing a tab tears its session down"
    finally:
        app.stop()
