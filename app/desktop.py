"""The frame browser in a native Open3D window (`open3d.visualization.gui`), for a workstation.

The same data, models, background worker, detection controller and per-frame metrics as the web viewer:
a 3D scene widget (points, boxes with 3D labels, radar, ego) and a side panel (scene, frame slider,
prev/next, radar / head / fusion / gating toggles, score threshold, GT / prediction switches, the metrics text;
an untrained variant's text there is the command that trains it).
Left/right arrow keys step through keyframes. Inference runs on the worker thread; the controller hands
its results to the GUI thread (`post_to_main_thread`) and this window only draws what it shows.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import open3d as o3d
from open3d.visualization import gui, rendering
from PIL import ImageGrab

from app import colormap, scene_draw
from app.client_state import ClientState
from app.context import AppContext
from app.controller import DetectionController, Slot, SlotChange
from app.export import save_png
from app.frame_source import FrameSource
from app.metrics_panel import frame_summary, summary_text
from app.models import ModelRunner
from app.offscreen import LINE_WIDTH_PX, POINT_SIZE_PX, RADAR_POINT_SIZE_PX, BoxSet, box_lineset_arrays
from app.prediction import ModelSettings
from lirafusion.config import FusionMode, GateMode, HeadKind
from lirafusion.data.schema import LIDAR, RADAR

log = logging.getLogger(__name__)

WINDOW_SIZE = (1400, 860)
PANEL_WIDTH_EM = 22
MAX_DESKTOP_LABELS = 60  # Open3D draws every 3D label each frame: keep the highest scores only
SCREENSHOT_SETTLE_S = 1.5  # after the first detections are drawn, before the window is captured


class DesktopViewer:
    def __init__(self, ctx: AppContext, scene_index: int = 0, frame_index: int = 0):
        self.ctx = ctx
        self.state = ClientState(scene_index=scene_index, frame_index=frame_index)
        self.frame = None
        self._labels: list = []
        app = gui.Application.instance
        self.app = app
        self.window = app.create_window("LiRaFusion inspector (desktop)", *WINDOW_SIZE)
        self.controller = DetectionController(ctx.worker, self._on_detections, dispatch=self._on_gui_thread)
        self.controller.set_settings(Slot.A, self._slot_settings(self.state.model))
        w = self.window
        em = w.theme.font_size
        self.widget = gui.SceneWidget()
        self.widget.scene = rendering.Open3DScene(w.renderer)
        self.widget.scene.set_background(np.array([*colormap.BACKGROUND_RGB, 255.0]) / 255.0)
        self.widget.scene.view.set_post_processing(False)  # no tone mapping: box colours stay as given
        self.widget.set_on_key(self._on_key)
        self.panel = gui.Vert(0.4 * em, gui.Margins(0.6 * em, 0.6 * em, 0.6 * em, 0.6 * em))
        self._build_panel(em)
        w.add_child(self.widget)
        w.add_child(self.panel)
        w.set_on_layout(self._on_layout)
        self.show_frame(reset_camera=True)

    # ----- layout and widgets -----

    def _build_panel(self, em: float) -> None:
        src, st = self.ctx.source, self.state
        p = self.panel
        p.add_child(gui.Label("Scene"))
        self.scene_combo = gui.Combobox()
        for s in src.scenes:
            self.scene_combo.add_item(s.label)
        self.scene_combo.selected_index = st.scene_index
        self.scene_combo.set_on_selection_changed(lambda text, i: self.set_scene(i))
        p.add_child(self.scene_combo)
        self.frame_slider = gui.Slider(gui.Slider.INT)
        self.frame_slider.set_on_value_changed(lambda v: self.set_frame(int(v)))
        p.add_child(self.frame_slider)
        row = gui.Horiz(0.3 * em)
        prev, nxt = gui.Button("< prev"), gui.Button("next >")
        prev.set_on_clicked(lambda: self.step(-1))
        nxt.set_on_clicked(lambda: self.step(+1))
        row.add_child(prev)
        row.add_child(nxt)
        p.add_child(row)
        self.info = gui.Label("")
        p.add_child(self.info)
        p.add_fixed(0.5 * em)
        p.add_child(gui.Label("Model"))
        self.radar_check = gui.Checkbox("radar")
        self.radar_check.checked = st.model.radar
        self.radar_check.set_on_checked(lambda on: self.set_model(radar=bool(on)))
        p.add_child(self.radar_check)
        self.head_combo = gui.Combobox()
        for h in HeadKind:
            self.head_combo.add_item(h.value)
        self.head_combo.selected_text = st.model.head.value
        self.head_combo.set_on_selection_changed(lambda text, i: self.set_model(head=HeadKind(text)))
        p.add_child(self.head_combo)
        self.fusion_combo = gui.Combobox()
        for m in FusionMode:
            self.fusion_combo.add_item(m.value)
        self.fusion_combo.selected_text = st.model.fusion.value
        self.fusion_combo.set_on_selection_changed(lambda text, i: self.set_model(fusion=FusionMode(text)))
        p.add_child(self.fusion_combo)
        self.gate_combo = gui.Combobox()
        for g in GateMode:
            self.gate_combo.add_item(g.value)
        self.gate_combo.selected_text = st.model.gate.value
        self.gate_combo.set_on_selection_changed(lambda text, i: self.set_model(gate=GateMode(text)))
        p.add_child(self.gate_combo)
        p.add_child(gui.Label("score threshold"))
        self.threshold = gui.Slider(gui.Slider.DOUBLE)
        self.threshold.set_limits(0.0, 1.0)
        self.threshold.double_value = st.score_threshold
        self.threshold.set_on_value_changed(lambda v: self.set_display(score_threshold=float(v)))
        p.add_child(self.threshold)
        self.gt_check = gui.Checkbox("ground truth")
        self.gt_check.checked = st.show_gt
        self.gt_check.set_on_checked(lambda on: self.set_display(show_gt=bool(on)))
        p.add_child(self.gt_check)
        self.pred_check = gui.Checkbox("predictions")
        self.pred_check.checked = st.show_pred
        self.pred_check.set_on_checked(lambda on: self.set_display(show_pred=bool(on)))
        p.add_child(self.pred_check)
        p.add_fixed(0.5 * em)
        p.add_child(gui.Label("Metrics"))
        self.metrics = gui.Label("")
        p.add_child(self.metrics)
        p.add_child(gui.Label("keys: left / right = previous / next keyframe"))

    def _on_layout(self, layout_context) -> None:
        r = self.window.content_rect
        pw = PANEL_WIDTH_EM * self.window.theme.font_size
        self.widget.frame = gui.Rect(r.x, r.y, r.width - pw, r.height)
        self.panel.frame = gui.Rect(r.get_right() - pw, r.y, pw, r.height)

    def _on_key(self, event):
        if event.type == gui.KeyEvent.DOWN and event.key in (gui.KeyName.RIGHT, gui.KeyName.LEFT):
            self.step(+1 if event.key == gui.KeyName.RIGHT else -1)
            return gui.Widget.EventCallbackResult.HANDLED
        return gui.Widget.EventCallbackResult.IGNORED

    # ----- state changes (GUI thread) -----

    def set_scene(self, i: int) -> None:
        self.state = replace(self.state, scene_index=int(i), frame_index=0)
        self.show_frame(reset_camera=True)

    def set_frame(self, i: int) -> None:
        n = len(self.ctx.source.scenes[self.state.scene_index].sample_tokens)
        i = min(max(i, 0), n - 1)
        if i != self.state.frame_index:
            self.state = replace(self.state, frame_index=i)
            self.show_frame()

    def step(self, delta: int) -> None:
        self.set_frame(self.state.frame_index + delta)

    def set_model(self, **changes) -> None:
        model = replace(self.state.model, **changes).normalized()
        self.state = replace(self.state, model=model)
        if self.head_combo.selected_text != model.head.value:  # a `query` fusion takes the TransHead
            self.head_combo.selected_text = model.head.value
        self.controller.set_settings(Slot.A, self._slot_settings(model))
        self.draw_boxes()  # the metrics text says what there is now

    def _slot_settings(self, settings: ModelSettings) -> ModelSettings | None:
        """Nothing is asked of the worker for an untrained variant (its text says how to train it)."""
        return settings if self.ctx.zoo.spec(settings).runnable else None

    def set_display(self, **changes) -> None:
        self.state = replace(self.state, **changes)
        self.draw_boxes()

    # ----- detections -----

    def _on_gui_thread(self, fn) -> None:
        """The controller's dispatch: Open3D widgets may only be touched from the GUI thread."""
        if threading.current_thread() is threading.main_thread():
            fn()
        else:
            self.app.post_to_main_thread(self.window, fn)

    def _on_detections(self, change: SlotChange) -> None:
        if change.error is not None:
            self.metrics.text = f"inference failed: {type(change.error).__name__}: {change.error}"
            return
        try:
            self.draw_boxes()
        except Exception as e:  # Open3D swallows exceptions of posted callbacks: log them
            log.exception("drawing the detections failed")
            self.metrics.text = f"drawing failed: {type(e).__name__}: {e}"

    # ----- drawing -----

    def show_frame(self, reset_camera: bool = False) -> None:
        st, src = self.state, self.ctx.source
        self.frame = src.frame(src.token(st.scene_index, st.frame_index))
        f = self.frame
        n = len(src.scenes[st.scene_index].sample_tokens)
        self.frame_slider.set_limits(0, max(n - 1, 1))
        self.frame_slider.int_value = st.frame_index
        sc = src.scenes[st.scene_index]
        self.info.text = (f"{sc.name} ({'rain' if sc.is_rain else 'dry'}), frame {st.frame_index + 1}/{n}\n"
                          f"{len(f.lidar)} LiDAR, {len(f.radar)} radar points, {len(f.gt)} GT boxes")
        scene = self.widget.scene
        for name in ("lidar", "radar"):
            if scene.has_geometry(name):
                scene.remove_geometry(name)
        V = o3d.utility.Vector3dVector
        pc = o3d.geometry.PointCloud(V(LIDAR.cols(f.lidar, "x", "y", "z").astype(np.float64)))
        pc.colors = V(scene_draw.point_colors(f, st.color_mode).astype(np.float64) / 255.0)
        scene.add_geometry("lidar", pc, self._material(POINT_SIZE_PX, False))
        if len(f.radar):
            rc = o3d.geometry.PointCloud(V(RADAR.cols(f.radar, "x", "y", "z").astype(np.float64)))
            rc.colors = V(scene_draw.radar_colors(f, st.color_mode).astype(np.float64) / 255.0)
            scene.add_geometry("radar", rc, self._material(RADAR_POINT_SIZE_PX, False))
        if reset_camera:
            eye, target = scene_draw.chase_view(f)
            self.widget.look_at(target.astype(np.float32), eye.astype(np.float32), np.array([0, 0, 1], np.float32))
        self.controller.set_frame(f.sample_token)  # drops the previous frame's boxes, or draws cached ones
        self.draw_boxes()

    def _material(self, size: float, line: bool):
        m = rendering.MaterialRecord()
        m.shader = "unlitLine" if line else "defaultUnlit"
        if line:
            m.line_width = size
        else:
            m.point_size = size
        return m

    def _lineset(self, bs: BoxSet):
        pts, idx = box_lineset_arrays(bs.boxes)
        ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(pts), o3d.utility.Vector2iVector(idx.astype(np.int32)))
        ls.colors = o3d.utility.Vector3dVector(np.tile(np.array(bs.color, np.float64) / 255.0, (len(idx), 1)))
        return ls

    def draw_boxes(self) -> None:
        scene, st, f = self.widget.scene, self.state, self.frame
        shown = self.controller.shown(Slot.A)
        for name in ("gt", "pred", "ego"):
            if scene.has_geometry(name):
                scene.remove_geometry(name)
        for lab in self._labels:
            self.widget.remove_3d_label(lab)
        self._labels = []
        scene.add_geometry("ego", self._lineset(BoxSet(scene_draw.ego_box_in_lidar(f), colormap.EGO_COLOR)),
                           self._material(LINE_WIDTH_PX, True))
        if st.show_gt and len(f.gt):
            scene.add_geometry("gt", self._lineset(BoxSet(f.gt.boxes, colormap.GT_COLOR)), self._material(LINE_WIDTH_PX, True))
        if st.show_pred and shown is not None:
            b = scene_draw.filter_boxes(shown.boxes, st.score_threshold, st.classes)
            if len(b):
                scene.add_geometry("pred", self._lineset(BoxSet(b, colormap.PRED_COLOR)), self._material(LINE_WIDTH_PX, True))
                order = np.argsort(-b.scores)[:MAX_DESKTOP_LABELS]
                texts, pos = scene_draw.box_label_texts(b), scene_draw.label_positions(b, "pred")
                for i in order:
                    lab = self.widget.add_3d_label(pos[i], texts[i])
                    lab.color = gui.Color(0.6, 0.3, 0.0)
                    self._labels.append(lab)
        if not self.ctx.zoo.spec(st.model).runnable:
            self.metrics.text = self.ctx.zoo.describe(st.model).untrained_text
        else:
            self.metrics.text = ("computing detections ..." if shown is None
                                 else summary_text(frame_summary(f, shown, st.score_threshold)))
        self.window.set_needs_layout()  # the metrics text changes height


def _grab_window(path: Path, viewer: DesktopViewer) -> None:
    """The whole window (widgets included) from the X display, else the 3D scene alone."""
    display = os.environ.get("DISPLAY")
    if display:
        img = np.asarray(ImageGrab.grab(xdisplay=display).convert("RGB"))
        save_png(path, img)
        return
    img = viewer.app.render_to_image(viewer.widget.scene, *WINDOW_SIZE)
    save_png(path, np.asarray(img))


def run_desktop(
    source: FrameSource, zoo: ModelRunner, scene: str | None = None, frame: int = 0,
    screenshot: str | None = None, quit_after_s: float | None = None,
) -> int:
    ctx = AppContext.create(source, zoo)
    app = gui.Application.instance
    app.initialize()
    viewer = DesktopViewer(ctx, source.scene_index(scene) if scene else 0, frame)
    screenshot_failed = threading.Event()

    def background():
        # A screenshot waits for the first detections (at most until the time limit), lets the window
        # redraw, grabs it, and then quits if a time limit was given; without one the window stays open.
        t0 = time.monotonic()
        if screenshot:
            left = None if quit_after_s is None else max(quit_after_s - SCREENSHOT_SETTLE_S, 0.0)
            viewer.controller.wait_for_predictions(left)
            time.sleep(SCREENSHOT_SETTLE_S)
            done = threading.Event()

            def grab():
                try:
                    _grab_window(Path(screenshot), viewer)
                    log.info("desktop screenshot: %s", screenshot)
                except Exception as e:  # reported by the exit code; the window still closes
                    log.error("desktop screenshot %s failed: %s", screenshot, e)
                    screenshot_failed.set()
                finally:
                    done.set()

            app.post_to_main_thread(viewer.window, grab)
            if not done.wait(60):
                log.error("desktop screenshot %s: the window did not answer within 60 s", screenshot)
                screenshot_failed.set()
        elif quit_after_s is not None:
            time.sleep(max(0.0, quit_after_s - (time.monotonic() - t0)))
        if quit_after_s is not None:
            app.post_to_main_thread(viewer.window, app.quit)

    if screenshot or quit_after_s is not None:
        threading.Thread(target=background, daemon=True).start()
    app.run()
    viewer.controller.close()
    ctx.close()
    return 1 if screenshot_failed.is_set() else 0
