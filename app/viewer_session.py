"""One browser tab: its panels, its 3D scene, its state, and what its detection controller hands it.

Built on a tab's own `client.gui` / `client.scene` in `on_client_connect` (viser's `server.gui` /
`server.scene` broadcast to every tab), so each tab browses and toggles on its own. GUI callbacks run on
viser's thread pool and may overlap: every one takes this session's lock, which its
`DetectionController` shares, so a result arriving from the worker and a toggle never interleave.
Inference never runs on a callback thread; the controller drops stale boxes and calls `_on_detections`,
and redraws that touch several scene nodes go out in one `atomic()` batch. A setting whose zoo variant is
not trained asks nothing of the worker: its slot is off, the scene keeps points and ground truth, and the
model panel names the variant, its folder and the command that trains it (docs/design.md §4 "The app").
The metrics panel's *Seeds* block follows the tab's scene and setting (`app.seed_spread`: its evaluations
are background work; the block is refreshed at most every `SEEDS_REFRESH_S`).

Tests drive a session without a browser by building it on a `ViserServer` (whose `gui` / `scene`
stand in for a tab's) and assigning GUI values (viser runs update callbacks synchronously on assignment).
"""

from __future__ import annotations

import collections
import functools
import logging
import math
import threading
import time
from dataclasses import dataclass, replace

import numpy as np

from app import box_pick, colormap, scene_draw
from app.box_pool import BoxPool
from app import gates as gate_images
from app.ablation import (
    AblationRunner,
    Throttle,
    ablation_chart,
    ablation_markdown,
    row_label,
    settings_of_label,
)
from app.bev import BevView, BoxLayer, render_bev
from app.client_state import MAX_FPS, MIN_FPS, ClientState, step_frame
from app.compare import compare
from app.context import AppContext
from app.controller import DetectionController, Slot, SlotChange
from app.export import png_bytes, results_json_bytes
from app.metrics_panel import box_errors, frame_summary, per_frame_metrics, scene_metrics_markdown, summary_markdown
from app.panels import (
    BLANK_GATES,
    NO_BASELINE,
    VELOCITY_LABELS,
    AblationPanel,
    ComparePanel,
    DisplayPanel,
    ExportPanel,
    FramesPanel,
    GatesPanel,
    MetricsPanel,
    ModelPanel,
    Panels,
    add_legend,
    baseline_label,
    readout_inert,
    variant_markdown,
)
from app.prediction import ModelSettings, Prediction
from app.seed_spread import SeedSpreadRunner, seed_spread_markdown
from lirafusion.config import FusionMode
from lirafusion.data.frame import Frame
from lirafusion.model.radar_velocity import DopplerReadout, RadarVelocity, ReadoutCount, read_out_boxes
from lirafusion.zoo.variants import baseline_variant

log = logging.getLogger(__name__)

PREFETCH_FRAMES = 3  # keyframes ahead whose detections are computed while playing
PLAY_WAIT_S = 120.0  # playback waits this long at most for a frame's detections before moving on
SCREENSHOT_PX = (720, 1280)  # (height, width) asked of the browser's renderer
SCREENSHOT_TIMEOUT_S = 15.0
# A model change whose result is not cached keeps the tab's old boxes and panels this long at most: a result
# in time replaces them in one batch, a later one finds them gone and "computing" shown (docs/design.md §4).
STALE_GRACE_S = 0.4
ABLATION_REFRESH_S = 1.0  # the ablation panel's refresh period: its progress changes every model run
SEEDS_REFRESH_S = 0.5  # the Seeds block's: its progress changes every model run too
READOUTS_KEPT = 16  # slot A's predictions whose radar Doppler read-out is kept (~1 ms each to redo)
COMPARE_BEV = BevView(extent_m=40.0, size_px=360)
VIEW_CHASE, VIEW_TOP = "chase", "top-down"
PICK_HINT = "*click a box for its label: class, score, speed, heading error vs its GT*"
BOX_COLORS = {Slot.A: colormap.PRED_COLOR, Slot.B: colormap.PRED_B_COLOR}
# Under the scene metrics and the Seeds block while the read-out is on: they are the head's own velocities.
HEAD_VELOCITY_NOTE = "velocity: the head's (the radar Doppler read-out applies to this frame only)"


@dataclass(frozen=True)
class _Readout:
    """Slot A's prediction `source` read out by the radar's Doppler: `shown` (its boxes with the read-out's
    velocity and heading) and the read-out's record (per box: decided, turned)."""

    source: Prediction
    shown: Prediction
    readout: DopplerReadout

    @property
    def count(self) -> ReadoutCount:
        return self.readout.count()


def _guarded(fn):
    """A GUI callback that logs its failure and shows it in the status line instead of dying."""

    @functools.wraps(fn)
    def wrapper(self, *a, **kw):
        try:
            return fn(self, *a, **kw)
        except Exception as e:
            if isinstance(e, ValueError):  # a value the tab sent that is not one of the widget's (one line)
                log.warning("tab %s: %s refused: %s", self.client_id, fn.__name__, e)
            else:
                log.exception("tab %s: %s failed", self.client_id, fn.__name__)
            self.status.content = f"⚠ {fn.__name__} failed: {type(e).__name__}: {e}"
            return None

    return wrapper


class ViewerSession:
    def __init__(self, handle, ctx: AppContext, client_id: int = 0):
        """`handle`: the tab's viser `ClientHandle`, or a `ViserServer` (tests: no camera, no downloads)."""
        self.gui, self.scene, self._atomic = handle.gui, handle.scene, handle.atomic
        self.client = handle if hasattr(handle, "get_render") else None  # only a tab renders and downloads
        self.ctx = ctx
        self.client_id = client_id
        self.state = ClientState()
        self.frame: Frame | None = None
        self.counts: dict[str, scene_draw.DrawCounts] = {}
        self._lock = threading.RLock()
        self._grace_timer: threading.Timer | None = None  # a model change's panels wait for its result
        # Only a tab renders (the tests' server handle draws at once; tests switch it on to check the grace).
        self.defer_model_panels = self.client is not None
        self.controller = DetectionController(ctx.worker, self._on_detections, lock=self._lock)
        self.controller.set_settings(Slot.A, self._slot_settings(self.state.model))
        self._loading_frame = False  # show_frame draws the detections once, after the controller's calls
        self._gates_key: tuple | None = None  # what the gates panel shows (`_update_gates`)
        self._gates_prediction = None
        self._player: threading.Thread | None = None
        self.played: collections.deque[int] = collections.deque(maxlen=1000)  # frames playback showed (tests)
        self._closed = False
        self.last_draw_latency_s: float | None = None  # wanted key changed -> boxes drawn, server side (benchmarks)
        self.points_drawn = 0  # point-cloud sends (the tests check that box-only changes send none)
        self._frame_info = ""
        self._last_change = "opened"  # what the tab's last edit changed, for the status line
        self._chart_rows: tuple | None = None  # the ablation rows the chart shows (redrawn when they change)
        self._ablation_refresh = Throttle(self._on_ablation_change, ABLATION_REFRESH_S)
        self.ablation = AblationRunner(ctx.worker, ctx.scene_metrics, ctx.source.frame, self._ablation_refresh,
                                       settings=ctx.ablation_settings)
        self._seeds_refresh = Throttle(self._on_seeds_change, SEEDS_REFRESH_S)
        self.seeds = SeedSpreadRunner(ctx.worker, ctx.scene_metrics, ctx.zoo, ctx.source.frame, self._seeds_refresh)
        self.box_pool = BoxPool(self.scene, Slot.A.value, BOX_COLORS[Slot.A])  # slot A's drawings, for toggles back
        # Slot A's predictions read out by the radar's Doppler, by id(source prediction), oldest first.
        self._readouts: collections.OrderedDict[int, _Readout] = collections.OrderedDict()
        self.scene.set_up_direction("+z")
        # No image-based lighting: prefiltering viser's default HDRI blocks a software-WebGL page for 8-17 s
        # after load (the first toggle's click waited for it); the default lights, without shadow maps,
        # light the one lit mesh (the ego box) well enough.
        self.scene.configure_environment_map(None)
        self.scene.configure_default_lights(True, cast_shadow=False)
        self.status = self.gui.add_markdown("loading…")
        self.views = self.gui.add_button_group("view", (VIEW_CHASE, VIEW_TOP))
        self.views.on_click(lambda _: self.on_view(str(self.views.value)))
        self.picked_line = self.gui.add_markdown(PICK_HINT)
        self.picked: box_pick.Pick | None = None
        # viser runs a plain function's click on its thread pool, not its event loop: a pick never blocks
        # the page's other messages.
        self._on_click = self.scene.on_click()(lambda e: self.on_pick(e.ray_origin, e.ray_direction))
        self.warm_line = self.gui.add_markdown("", visible=False)
        self.panels = self._build_panels()
        add_legend(self.gui)
        if ctx.warmup is not None and ctx.warmup.started:
            ctx.warmup.subscribe(self._on_warmup)
            self._on_warmup(*ctx.warmup.progress())
        self.show_frame()
        self.on_view(VIEW_CHASE)

    @_guarded
    def on_view(self, view: str) -> None:
        """The camera: behind the ego (chase), or straight down on it with its forward up the screen (top-down)."""
        if self.client is None or self.frame is None:
            return
        if view == VIEW_TOP:
            eye, target, up = scene_draw.top_view(self.frame)
        elif view == VIEW_CHASE:
            (eye, target), up = scene_draw.chase_view(self.frame), np.array([0.0, 0.0, 1.0])
        else:
            raise ValueError(f"unknown view {view!r}")
        cam = self.client.camera
        with self.client.atomic():
            cam.up_direction = tuple(float(v) for v in up)
            cam.position = tuple(float(v) for v in eye)
            cam.look_at = tuple(float(v) for v in target)

    def _build_panels(self) -> Panels:
        g, st, lock = self.gui, self.state, self._lock
        return Panels(
            frames=FramesPanel(g, self.ctx.source, st, self.on_scene, self.on_frame, self.step, self.on_play, self.on_fps, lock),
            model=ModelPanel(g, st, self.on_model, self.on_baseline, self.on_boxes, lock),
            display=DisplayPanel(g, st, self.on_points, lock),
            metrics=MetricsPanel(g, self.on_scene_metrics),
            gates=GatesPanel(g, st, self.on_gates, lock),
            compare=ComparePanel(g, st, self.on_compare, self.on_compare_model, lock),
            ablation=AblationPanel(g, self.ctx.live_ablation, [row_label(s) for s in self.ctx.ablation_settings],
                                   self.on_ablation_live, self.on_ablation_show, lock),
            export=ExportPanel(g, self.on_screenshot, self.on_export_results),
        )

    def _set_state(self, **changes) -> None:
        self.state = replace(self.state, **changes)

    def _n_frames(self) -> int:
        return len(self.ctx.source.scenes[self.state.scene_index].sample_tokens)

    def _untrained(self, settings: ModelSettings | None) -> str | None:
        """The name of the setting's variant when nothing backs it (no checkpoint, no random init), else None."""
        if settings is None:
            return None
        spec = self.ctx.zoo.spec(settings)
        return None if spec.runnable else spec.variant.name

    def _slot_settings(self, settings: ModelSettings) -> ModelSettings | None:
        """What a slot asks the worker for: the setting, or nothing (slot off) when its variant is untrained, so
        no request fails and nothing waits for it."""
        return None if self._untrained(settings) else settings

    # ----- callbacks: data -----

    @_guarded
    def on_scene(self, label: str) -> None:
        with self._lock:
            labels = [s.label for s in self.ctx.source.scenes]
            if label not in labels:
                raise ValueError(f"unknown scene {label!r}")
            self._set_state(scene_index=labels.index(label), frame_index=0)
            self._last_change = f"scene {self.ctx.source.scenes[self.state.scene_index].name}"
            self.show_frame()

    @_guarded
    def on_frame(self, index: int, move_slider: bool = False) -> None:
        """The slider's callback, and `step`'s (which moves the slider). The slider is not written back on
        its own edits: it already holds `index` or a newer edit, which writing `index` would clobber."""
        with self._lock:
            wanted = int(index)
            index = min(max(wanted, 0), self._n_frames() - 1)
            if self.frame is not None and self.frame.sample_token == self.ctx.source.token(self.state.scene_index, index):
                return  # already shown (the slider echoing a frame set here)
            self._set_state(frame_index=index)
            self._last_change = f"frame {index + 1}/{self._n_frames()}"
            self.show_frame(move_slider=move_slider or index != wanted)

    def step(self, delta: int, wrap: bool = False) -> None:
        """Prev/next (clamped) or playback (wrapping)."""
        with self._lock:
            i = step_frame(self.state, self._n_frames(), delta, wrap)
        self.on_frame(i, move_slider=True)

    @_guarded
    def on_play(self, playing: bool) -> None:
        with self._lock:
            self._set_state(playing=playing)
            if playing and (self._player is None or not self._player.is_alive()):
                self._player = threading.Thread(target=self._play_loop, name=f"play-{self.client_id}", daemon=True)
                self._player.start()

    @_guarded
    def on_fps(self, fps: float) -> None:
        with self._lock:
            if not math.isfinite(fps):
                raise ValueError(f"fps {fps} is not a number")
            self._set_state(fps=min(max(fps, MIN_FPS), MAX_FPS))  # the widget's range: a tab may send any number

    def _play_loop(self) -> None:
        """Every keyframe in turn, none skipped: each is shown with its boxes for at least 1/fps. A frame
        whose boxes take longer is held until they are drawn, and they then stay up a full 1/fps: stepping on
        at once would send the boxes and the next frame together, and the page would draw only the latter."""
        while self.state.playing and not self._closed:
            t0 = time.monotonic()
            self.step(+1, wrap=True)
            self.played.append(self.state.frame_index)
            if self.state.show_pred and self.controller.pending():
                # Playback shows every frame with its boxes: wait for them (a failure returns at once).
                self.controller.wait_for_predictions(PLAY_WAIT_S)
                t0 = time.monotonic()
            time.sleep(max(0.0, t0 + 1.0 / self.state.fps - time.monotonic()))

    # ----- callbacks: model and display -----

    @_guarded
    def on_model(self, **changes) -> None:
        """A model widget's edit (radar, head, fusion, gating)."""
        with self._lock:
            self._apply_model(changes, echo=False)

    @_guarded
    def on_baseline(self, label: str) -> None:
        """The baseline selector: a baseline sets head, fusion and classes; `none` returns to LiRaFusion (full
        fusion) on the current head. Its own echo (the selector following a hand-made setting) changes nothing."""
        with self._lock:
            if label == baseline_label(self.state.model):
                return
            if label == NO_BASELINE:
                self._apply_model({"fusion": FusionMode.FULL, "seven_classes": False}, echo=True)
            else:
                v = baseline_variant(label)
                self._apply_model({"head": v.head, "fusion": v.fusion, "seven_classes": v.seven_classes}, echo=True)

    def _apply_model(self, changes: dict, echo: bool) -> None:
        """(Under the lock.) See `_apply_model_now`: its messages go to the tab as one batch, so the page lays
        out its panels and renders its scene once per toggle (bench_app.py --trace)."""
        with self._atomic():
            self._apply_model_now(changes, echo)

    def _apply_model_now(self, changes: dict, echo: bool) -> None:
        """(Under the lock.) Change the tab's model setting, normalised to its variant's head and classes, and
        make the widgets show it. `echo`: write the changed fields' widgets too (a change made here, not by
        them). A widget the user edited is not written back (a newer edit of theirs may be waiting for the
        lock), except where the variant overrides it (a `query` fusion takes the TransHead)."""
        old = self.state.model
        wanted = replace(old, **changes)
        model = wanted.normalized()
        self._set_state(model=model)
        self._last_change = describe_change(old, model)
        m = self.panels.model
        # Their callbacks find the state already set: no extra request. An edit the variant overrides (the
        # CenterHead with `query`) is written back even when nothing else changes.
        for name, widget, value in (("radar", m.radar, model.radar), ("head", m.head, model.head.value),
                                    ("fusion", m.fusion, model.fusion.value), ("gate", m.gate, model.gate.value)):
            if getattr(model, name) != getattr(wanted, name) or (echo and name in changes):
                widget.value = value
        if model == old:
            return
        if baseline_label(model) != baseline_label(old):
            m.baseline.value = baseline_label(model)
        # Drawn once, after the controller's calls: a cached result arrives inside `set_settings`, and drawing
        # the dropped state first would send every panel twice.
        self._loading_frame = True
        try:
            self.controller.set_settings(Slot.A, self._slot_settings(model))
        finally:
            self._loading_frame = False
        if self.controller.pending() == [Slot.A] and self.defer_model_panels:
            # Every batch the page gets opens a window of software-WebGL frames that compete with the model
            # for the cores (docs/design.md §4): a result within STALE_GRACE_S comes as the only batch; a later
            # one finds the old boxes gone and "computing" shown when the grace ends.
            self._defer_model_panels()
            return
        self._model_panels()

    def _defer_model_panels(self) -> None:
        if self._grace_timer is not None:
            self._grace_timer.cancel()
        self._grace_timer = threading.Timer(STALE_GRACE_S, self._grace_ended)
        self._grace_timer.daemon = True
        self._grace_timer.start()

    def _grace_ended(self) -> None:
        with self._lock:
            if self._grace_timer is not threading.current_thread() or self._closed:  # replaced or answered
                return
            self._grace_timer = None
            try:
                with self._atomic():
                    self._model_panels()
            except Exception:
                log.exception("tab %s: drawing a pending model change failed", self.client_id)

    def _model_panels(self) -> None:
        """(Under the lock.) Slot A's boxes and every panel that follows the model setting."""
        if self._grace_timer is not None:
            self._grace_timer.cancel()
            self._grace_timer = None
        self._draw_detections(Slot.A)
        if self.controller.shown(Slot.A) is not None:
            self.last_draw_latency_s = time.perf_counter() - self.controller.requested_at
        self._update_model_info()
        self._update_frame_info()
        self._update_scene_metrics()
        self._update_seeds()
        self._report_pending()
        self.ablation.set_frame(self.current_token(), self.state.model)

    @_guarded
    def on_compare(self, on: bool) -> None:
        with self._lock, self._atomic():
            self._set_state(compare=on)
            self.controller.set_settings(Slot.B, self._slot_settings(self.state.compare_model) if on else None)
            self._draw_predictions((Slot.B,))
            self._report_pending()

    @_guarded
    def on_compare_model(self, **changes) -> None:
        with self._lock:
            wanted = replace(self.state.compare_model, **changes)
            model = wanted.normalized()
            self._set_state(compare_model=model)
            if model.head != wanted.head:  # a `query` fusion took the TransHead: the B head widget shows it
                self.panels.compare.head.value = model.head.value
            if self.state.compare:
                self.controller.set_settings(Slot.B, self._slot_settings(model))
                with self._atomic():
                    self._draw_predictions((Slot.B,))
                self._report_pending()

    @_guarded
    def on_boxes(self, **changes) -> None:
        with self._lock, self._atomic():
            t0 = time.perf_counter()
            self._set_state(**changes)
            if set(changes) == {"velocity"}:  # slot A's velocities only: its boxes, arrows, metrics and notes
                self._draw_detections(Slot.A)
                self._update_scene_metrics()
                self._show_seeds()
            else:
                self.redraw_boxes()
                if "score_threshold" in changes:
                    self._update_metrics()
            self._last_change = ", ".join(_change_text(k, v) for k, v in changes.items())
            self._report_pending(time.perf_counter() - t0)  # a redraw: no request, no model run

    @_guarded
    def on_points(self, **changes) -> None:
        with self._lock, self._atomic():
            self._set_state(**changes)
            self._draw_points()

    @_guarded
    def on_gates(self, **changes) -> None:
        with self._lock, self._atomic():
            self._set_state(**changes)
            self._update_gates()

    # ----- detections -----

    @_guarded
    def _on_detections(self, change: SlotChange) -> None:
        """The controller's callback (under this tab's lock): draw what the slot shows now."""
        if change.error is not None:
            label = self.controller.wanted(change.slot).settings.label
            self.status.content = f"⚠ inference failed ({label}): {type(change.error).__name__}: {change.error}"
            return
        if self._loading_frame:
            return
        if self._grace_timer is not None and change.slot is Slot.A:
            with self._atomic():  # the model change's one batch
                self._model_panels()
            return
        with self._atomic():  # boxes, panels and status in one batch
            self._draw_detections(change.slot)
            if change.prediction is not None:
                if change.slot is Slot.A:
                    self.last_draw_latency_s = time.perf_counter() - self.controller.requested_at
                self._report_pending()

    def _draw_detections(self, slot: Slot | None = None) -> None:
        """Predicted boxes and the panels that show slot A's prediction; `slot` None (a new frame): all of it,
        ground truth included."""
        if slot is None:
            self._draw_gt()
        self._draw_predictions(tuple(Slot) if slot is None else (slot,))
        if slot is not Slot.B:
            self._update_metrics()
            self._update_gates()
            self._update_frame_info()

    def _report_pending(self, redraw_s: float | None = None) -> None:
        """The status line. `redraw_s`: the edit only redrew (display settings): its time, marked cached."""
        pending = self.controller.pending()
        if pending:
            self.status.content = "computing detections: " + "; ".join(
                self.controller.wanted(s).settings.label for s in pending) + " …"
            return
        p = self.controller.shown(Slot.A)
        untrained = self._untrained(self.state.model)
        if untrained is not None:
            self.status.content = (f"no detections: zoo variant `{untrained}` is not trained "
                                   "(the Model panel gives the command that trains it)")
        elif p is not None:
            self.status.content = status_text(
                self._last_change, p, len(self.visible_boxes(Slot.A)),
                self.last_draw_latency_s if redraw_s is None else redraw_s,
                redraw_s is not None or self.controller.was_cached(Slot.A)) + self._readout_note()

    def _upcoming(self) -> list[str]:
        """The keyframes playback reaches next (prefetched), none while paused."""
        if not self.state.playing:
            return []
        tokens = self.ctx.source.scenes[self.state.scene_index].sample_tokens
        n = len(tokens)
        return [tokens[(self.state.frame_index + d) % n] for d in range(1, min(PREFETCH_FRAMES, n - 1) + 1)]

    def box_node(self, root: str, kind: str):
        """The drawn node of `kind` under `root` (`scene_draw.NODE_BOXES` or `NODE_VELOCITY`), None if none
        (slot A's is the box pool's shown drawing)."""
        if kind == Slot.A.value:
            return self.box_pool.handle(root)
        return self.scene.get_handle_by_name(f"{root}/{kind}")

    def shown(self, slot: Slot):
        """What the tab shows of the slot's prediction: the controller's, or for slot A with the velocity from
        the radar's Doppler (where it applies) that prediction read out (`lirafusion.model.radar_velocity`: the
        velocity and heading of the boxes with radar returns; positions, sizes and scores untouched)."""
        p = self.controller.shown(slot)
        if slot is not Slot.A or not self._readout_applies(p):
            return p
        return self._read_out(p).shown

    def _readout_on(self) -> bool:
        """The read-out is asked for and applies to the setting (not a radar model with its radar off)."""
        return self.state.velocity is RadarVelocity.DOPPLER and readout_inert(self.state.model) is None

    def _readout_applies(self, p: Prediction | None) -> bool:
        """Whether slot A's prediction `p` is shown read out: the read-out is on and `p` is the frame's."""
        return (p is not None and self._readout_on() and self.frame is not None
                and p.sample_token == self.frame.sample_token)

    def _read_out(self, p: Prediction) -> _Readout:
        """`p` read out on the radar of the frame the model read (its own sweep counts, as `eval
        --radar-velocity doppler` reads it), kept per prediction."""
        hit = self._readouts.get(id(p))
        if hit is not None and hit.source is p:
            self._readouts.move_to_end(id(p))
            return hit
        radar = self.ctx.source.frame(p.sample_token, self.ctx.zoo.input_for(p.settings)).radar
        boxes, r = read_out_boxes(p.boxes, radar)
        out = _Readout(p, replace(p, boxes=boxes), r)
        self._readouts[id(p)] = out
        while len(self._readouts) > READOUTS_KEPT:
            self._readouts.popitem(last=False)
        return out

    def _readout_note(self) -> str:
        """The status line's word on the velocity source, when the read-out is on."""
        p = self.controller.shown(Slot.A)
        if not self._readout_applies(p):
            return ""
        c = self._read_out(p).count
        lo = ("; lo + radar read-out: a LiDAR + radar system" if not p.settings.fusion.uses_radar else "")
        if not self._model_radar(p):
            return f" · **velocity: radar Doppler**: the frame has no radar returns, every box keeps the head's{lo}"
        return (f" · **velocity: radar Doppler** ({c.decided} of {c.boxes} boxes read out, "
                f"{_plural(c.flipped, 'heading')} turned{lo})")

    def _model_radar(self, p: Prediction) -> bool:
        """Whether the frame the model read has radar returns (what the read-out reads)."""
        return len(self.ctx.source.frame(p.sample_token, self.ctx.zoo.input_for(p.settings)).radar) > 0

    def visible_boxes(self, slot: Slot):
        p = self.shown(slot)
        if p is None:
            return None
        return scene_draw.filter_boxes(p.boxes, self.state.score_threshold, self.state.classes)

    # ----- drawing -----

    def current_token(self) -> str:
        return self.ctx.source.token(self.state.scene_index, self.state.frame_index)

    def show_frame(self, move_slider: bool = True) -> None:
        """Load the state's frame, draw its points, ego, ground truth and (cached) detections, ask for the rest."""
        with self._lock, self._atomic():
            frame = self.ctx.source.frame(self.current_token())
            self.frame = frame
            self._draw_points()
            scene_draw.draw_ego(self.scene, frame)
            sc = self.ctx.source.scenes[self.state.scene_index]
            self.panels.frames.show_frame(self.state.frame_index, len(sc.sample_tokens), move_slider)
            radar_sweeps = max(frame.num_radar_sweeps.values(), default=0)
            self._frame_info = (
                f"{sc.name} · {'**rain**' if sc.is_rain else 'dry'} · frame {self.state.frame_index + 1}/{len(sc.sample_tokens)}"
                f"  \n{sc.description}  \nshown: {len(frame.lidar):,} LiDAR points ({_plural(frame.num_lidar_sweeps, 'sweep')}), "
                f"{len(frame.radar):,} radar points ({_plural(radar_sweeps, 'sweep')}), "
                f"{len(frame.gt)} annotated boxes"
            )
            self._update_model_info()
            self._loading_frame = True
            try:
                self.controller.set_frame(frame.sample_token, self._upcoming())
            finally:
                self._loading_frame = False
            self._draw_detections()
            if self.controller.shown(Slot.A) is not None:
                self.last_draw_latency_s = time.perf_counter() - self.controller.requested_at
            self._report_pending()
            self._update_scene_metrics()
            self._update_seeds()
            if self.panels.ablation.live.value:
                self.ablation.start(sc.name, sc.sample_tokens, self.state.model, frame.sample_token)

    def _draw_points(self) -> None:
        if self.frame is None:
            return
        st = self.state
        scene_draw.draw_points(self.scene, self.frame, st.color_mode, st.point_size, st.show_radar, st.show_radar_arrows)
        self.points_drawn += 1

    def _update_frame_info(self) -> None:
        """The frame's text: what is drawn, then what slot A's model read (its own sweeps, not the drawn ones)."""
        if self.frame is None:
            return
        p = self.controller.shown(Slot.A)
        untrained = self._untrained(self.state.model)
        if untrained is not None:
            model = f"model: none, zoo variant `{untrained}` is not trained"
        elif p is not None:
            model = p.model_input
        else:
            # Not "model input:" yet: frontends and benchmarks wait for that text as the detections' arrival.
            inputs, s = self.ctx.zoo.input_for(self.state.model), self.state.model.canonical()
            radar = _plural(inputs.radar_sweeps, "radar sweep") if s.fusion.uses_radar and s.radar else "no radar"
            model = f"model reads {_plural(inputs.lidar_sweeps, 'LiDAR sweep')}, {radar}: computing …"
        self.panels.frames.info.content = f"{self._frame_info}  \n{model}"

    def _update_model_info(self) -> None:
        self.panels.model.info.content = variant_markdown(self.ctx.zoo.describe(self.state.model), self.state.model)

    def redraw_boxes(self) -> None:
        """Ground truth and every shown slot's boxes, filtered by threshold and classes (no inference)."""
        with self._lock:
            self._draw_gt()
            self._draw_predictions()

    def _draw_gt(self) -> None:
        self._drop_pick("gt")
        st = self.state
        if self.frame is not None and st.show_gt:
            gt = scene_draw.filter_boxes(self.frame.gt.boxes, None, st.classes)
            counts = scene_draw.draw_boxes(self.scene, "gt", gt, colormap.GT_COLOR, st.show_labels)
            # The annotated motion beside the predicted: a car predicted still shows at a glance.
            counts.arrows = scene_draw.draw_velocities(self.scene, "gt", gt, colormap.GT_COLOR)
            self.counts["gt"] = counts
        else:
            scene_draw.clear_boxes(self.scene, "gt")
            self.counts["gt"] = scene_draw.DrawCounts()

    def _draw_predictions(self, slots: tuple[Slot, ...] = tuple(Slot)) -> None:
        """These slots' boxes (each one line-segment node) and the compare view."""
        st = self.state
        for slot in slots:
            dropped = self._drop_pick(slot.value)
            boxes = self.visible_boxes(slot)
            if boxes is None or not st.show_pred:
                if slot is Slot.A:  # a pending result hides the boxes; hidden by the user, nothing is kept
                    if boxes is None and st.show_pred:
                        self.box_pool.hide()
                    else:
                        self.box_pool.clear()
                scene_draw.clear_boxes(self.scene, slot.value)
                self.counts[slot.value] = scene_draw.DrawCounts()
            elif slot is Slot.A:
                # A flip shows the boxes a frame before new nodes (labels, highlights, a dropped pick's removal)
                # would: those come with a drawing made anew, so the boxes and they change in the same frame.
                flip = not (st.show_labels or st.compare or dropped)
                counts = replace(self.box_pool.show(self.shown(slot), (st.score_threshold, st.classes), boxes, flip))
                if st.show_labels:
                    counts.labels = scene_draw.draw_labels(self.scene, slot.value, boxes)
                else:
                    self.scene.remove_by_name(f"{scene_draw.NODE_LABELS}/{slot.value}")
                self.counts[slot.value] = counts
            else:
                counts = scene_draw.draw_boxes(self.scene, slot.value, boxes, BOX_COLORS[slot], st.show_labels)
                counts.arrows = scene_draw.draw_velocities(self.scene, slot.value, boxes, BOX_COLORS[slot])
                self.counts[slot.value] = counts
        self._update_compare()

    # ----- a clicked box's label (app.box_pick) -----

    @_guarded
    def on_pick(self, origin, direction) -> None:
        """A click's ray (world = LiDAR frame): label the drawn box it picks, whatever the label limit; a click
        on nothing clears the label. The errors are computed outside the lock, then drawn if still current."""
        with self._lock:
            st, frame = self.state, self.frame
            if frame is None:
                return
            shown = {s.value: self.shown(s) for s in Slot}
            layers = [(s.value, self.visible_boxes(s)) for s in Slot if st.show_pred and shown[s.value] is not None]
            if st.show_gt:
                layers.append(("gt", scene_draw.filter_boxes(frame.gt.boxes, None, st.classes)))
        pick = box_pick.pick_box(origin, direction, layers)
        text = None
        if pick is not None:
            boxes = dict(layers)[pick.kind]
            error, label = None, ""
            p = shown.get(pick.kind)
            if p is not None:  # a prediction: the matched GT's errors, by its row in the unfiltered boxes
                label = p.settings.label
                row = int(np.flatnonzero(scene_draw.filter_mask(p.boxes, st.score_threshold, st.classes))[pick.index])
                matched = per_frame_metrics(frame, p, st.score_threshold).pred_match
                error = next((e for e in box_errors(frame, p.boxes, matched) if e.pred_index == row), None)
            text = box_pick.pick_label(pick.kind, boxes, pick.index, error, label)
        with self._lock:
            if (self.state is not st or self.frame is not frame
                    or any(self.shown(s) is not shown[s.value] for s in Slot)):
                return  # the tab changed meanwhile (its state is replaced on every edit): the pick is stale
            self.picked = pick
            if pick is None:
                self.scene.remove_by_name(scene_draw.NODE_PICKED)
                self.picked_line.content = PICK_HINT
                return
            pos = scene_draw.label_positions(boxes.select(np.arange(len(boxes)) == pick.index), pick.kind)[0]
            self.scene.add_label(scene_draw.NODE_PICKED, text, position=tuple(float(v) for v in pos),
                                 anchor=scene_draw.label_anchor(pick.kind), font_screen_scale=0.9)
            self.picked_line.content = f"**picked:** {text}"

    def _drop_pick(self, kind: str) -> bool:
        """(Under the lock.) A redraw of the picked box's kind takes its label away (the box may be gone);
        whether it did."""
        if self.picked is not None and self.picked.kind == kind:
            self.picked = None
            self.scene.remove_by_name(scene_draw.NODE_PICKED)
            self.picked_line.content = PICK_HINT
            return True
        return False

    # ----- panels -----

    def _update_metrics(self) -> None:
        p, f = self.shown(Slot.A), self.frame
        md = self.panels.metrics.frame
        untrained = self._untrained(self.state.model)
        if untrained is not None:
            md.content = f"metrics: no detections, zoo variant `{untrained}` is not trained"
            return
        if p is None or f is None:
            md.content = "metrics: waiting for detections"
            return
        md.content = summary_markdown(frame_summary(f, p, self.state.score_threshold))

    def _update_scene_metrics(self) -> None:
        sc = self.ctx.source.scenes[self.state.scene_index]
        untrained = self._untrained(self.state.model)
        if untrained is not None:
            self.panels.metrics.scene.content = f"scene {sc.name}: no scene metrics, `{untrained}` is not trained"
            return
        self.panels.metrics.scene.content = self._scene_markdown(
            self.ctx.scene_metrics.get(sc.name, self.state.model), sc.name, self.state.model)

    def _head_velocity_note(self) -> str:
        """Under a block of the head's own velocities (scene metrics, Seeds) while the frame's are read out."""
        return f"  \n*{HEAD_VELOCITY_NOTE}*" if self._readout_on() else ""

    def _scene_markdown(self, fut, name: str, settings: ModelSettings) -> str:
        return scene_metrics_markdown(fut, name, settings) + self._head_velocity_note()

    def _update_seeds(self) -> None:
        """(Under the lock.) The Seeds block follows the tab's scene and setting; its evaluations run elsewhere."""
        sc = self.ctx.source.scenes[self.state.scene_index]
        self.seeds.show(sc.name, sc.sample_tokens, self.state.model)
        self._show_seeds()

    def _show_seeds(self) -> None:
        md = seed_spread_markdown(self.seeds.status()) + self._head_velocity_note()
        if self.panels.metrics.seeds.content != md:
            self.panels.metrics.seeds.content = md

    def _on_seeds_change(self) -> None:
        """The seed runner's callback, throttled: the block, and the scene line once the loaded seed's scene
        metrics (the panel's own) are in. Runs on an evaluation or timer thread: a failure is logged."""
        with self._lock:
            if self._closed:
                return
            try:
                self._show_seeds()
                sc = self.ctx.source.scenes[self.state.scene_index]
                fut = self.ctx.scene_metrics.get(sc.name, self.state.model)
                if fut is not None and fut.done() and self._untrained(self.state.model) is None:
                    md = self._scene_markdown(fut, sc.name, self.state.model)
                    if self.panels.metrics.scene.content != md:
                        self.panels.metrics.scene.content = md
            except Exception:
                log.exception("tab %s: the Seeds block's refresh failed", self.client_id)

    @_guarded
    def on_scene_metrics(self) -> None:
        with self._lock:
            sc = self.ctx.source.scenes[self.state.scene_index]
            settings = self.state.model.canonical()
            if self._untrained(settings) is not None:
                self._update_scene_metrics()  # says it is not trained; nothing to evaluate
                return
        md = self.panels.metrics.scene

        def still_wanted() -> bool:
            return (self.ctx.source.scenes[self.state.scene_index].name == sc.name
                    and self.state.model.canonical() == settings)

        def progress(i, n):
            with self._lock:
                if still_wanted():
                    md.content = f"scene {sc.name}: detections {i}/{n} …"

        def done(fut):
            with self._lock:
                if still_wanted():
                    md.content = self._scene_markdown(fut, sc.name, settings)

        fut = self.ctx.scene_metrics.evaluate(
            sc.name, settings, sc.sample_tokens, self.ctx.source.frame, lambda t: self.controller.compute(t, settings),
            progress,
        )
        with self._lock:
            md.content = self._scene_markdown(fut, sc.name, settings)
        fut.add_done_callback(done)

    def _update_gates(self) -> None:
        p, st, panel = self.controller.shown(Slot.A), self.state, self.panels.gates
        # What the panel shows depends on these only: an unchanged key sends nothing (no PNG re-encoded).
        key = (st.model, st.gate_scale, st.gate_modality, st.gate_view, st.gate_channel, st.drape_gates,
               self.frame.sample_token if self.frame is not None else None)
        if key == self._gates_key and p is self._gates_prediction:
            return
        self._gates_key, self._gates_prediction = key, p
        untrained = self._untrained(st.model)
        if untrained is not None:
            panel.show_untrained(untrained)
            self.scene.remove_by_name(scene_draw.NODE_GATE_GROUND)
            return
        if p is None or p.gates is None:
            if p is None:
                panel.caption.content = "waiting for detections …"
                panel.image.image = BLANK_GATES
            else:
                panel.show_none(p.settings.fusion)
            self.scene.remove_by_name(scene_draw.NODE_GATE_GROUND)
            return
        scale = min(st.gate_scale, p.gates.num_scales - 1)
        panel.show(p.gates, st, scale, p.point_range, scene_draw.ego_forward(self.frame) if self.frame else None)
        if st.drape_gates and self.frame is not None and p.point_range:
            x0, y0, _, x1, y1, _ = p.point_range
            self.scene.add_image(
                scene_draw.NODE_GATE_GROUND, gate_images.ground_image(p.gates, st.gate_modality, scale),
                render_width=x1 - x0, render_height=y1 - y0, format="png",
                position=((x0 + x1) / 2, (y0 + y1) / 2, scene_draw.ground_z(self.frame) - 0.05),
                cast_shadow=False, receive_shadow=False,
            )
        else:
            self.scene.remove_by_name(scene_draw.NODE_GATE_GROUND)

    def _clear_compare_highlights(self) -> None:
        for kind in ("only_a", "only_b"):
            scene_draw.clear_boxes(self.scene, kind)
            self.counts[kind] = scene_draw.DrawCounts()

    def _update_compare(self) -> None:
        panel = self.panels.compare
        if not self.state.compare:
            self._clear_compare_highlights()
            panel.show_text("")
            return
        a, b = self.visible_boxes(Slot.A), self.visible_boxes(Slot.B)
        untrained = [f"{slot} = `{name}`" for slot, name in (("A", self._untrained(self.state.model)),
                                                             ("B", self._untrained(self.state.compare_model))) if name]
        if untrained:
            self._clear_compare_highlights()
            panel.show_text(f"nothing to compare: {' and '.join(untrained)} not trained")
            return
        if a is None or b is None:
            self._clear_compare_highlights()
            panel.show_text("waiting for both settings' detections …")
            return
        r = compare(a, b)
        only_a, only_b = a.select(r.only_a), b.select(r.only_b)
        self.counts["only_a"] = scene_draw.draw_boxes(self.scene, "only_a", only_a, colormap.ONLY_A_COLOR, False)
        self.counts["only_b"] = scene_draw.draw_boxes(self.scene, "only_b", only_b, colormap.ONLY_B_COLOR, False)
        pa, pb = self.shown(Slot.A), self.shown(Slot.B)
        doppler = " (A: velocity from radar Doppler)" if self._readout_applies(self.controller.shown(Slot.A)) else ""
        panel.show_text(
            f"A = {pa.settings.label}{doppler}: {len(a)} boxes, **{len(only_a)} only in A** ({colormap.COLOR_NAMES[colormap.ONLY_A_COLOR]})  \n"
            f"B = {pb.settings.label}: {len(b)} boxes, **{len(only_b)} only in B** ({colormap.COLOR_NAMES[colormap.ONLY_B_COLOR]})")
        if self.frame is not None:
            gt = BoxLayer(self.frame.gt.boxes, colormap.GT_COLOR, 1)
            img_a = render_bev(self.frame, [gt, BoxLayer(a, colormap.PRED_COLOR, velocity=True),
                                            BoxLayer(only_a, colormap.ONLY_A_COLOR, 3)], COMPARE_BEV, title="A")
            img_b = render_bev(self.frame, [gt, BoxLayer(b, colormap.PRED_B_COLOR, velocity=True),
                                            BoxLayer(only_b, colormap.ONLY_B_COLOR, 3)], COMPARE_BEV, title="B")
            sep = np.zeros((COMPARE_BEV.size_px, 4, 3), np.uint8)
            panel.show_image(np.concatenate([img_a, sep, img_b], axis=1))

    # ----- warm-up and the live ablation -----

    def _on_warmup(self, done: int, total: int) -> None:
        with self._lock:
            if self._closed:
                return
            failed = self.ctx.warmup.failed if self.ctx.warmup is not None else []
            if done < total:
                self.warm_line.content = f"warming models {done}/{total} …"
                self.warm_line.visible = True
            elif failed:
                self.warm_line.content = f"⚠ warm-up: {len(failed)} of {total} models failed: {'; '.join(failed)}"
            else:
                self.warm_line.visible = False

    @_guarded
    def on_ablation_live(self, on: bool) -> None:
        with self._lock:
            if on:
                sc = self.ctx.source.scenes[self.state.scene_index]
                self.ablation.start(sc.name, sc.sample_tokens, self.state.model, self.current_token())
            else:
                self.ablation.stop()

    @_guarded
    def on_ablation_show(self, label: str) -> None:
        """"Show this variant": the row's setting becomes the tab's (the model panel's widgets follow)."""
        s = settings_of_label(label, self.ctx.ablation_settings)
        with self._lock:
            radar = s.radar if s.fusion.uses_radar else self.state.model.radar
            gate = s.gate if s.fusion.middle_fusion else self.state.model.gate
            self._apply_model({"radar": radar, "head": s.head, "fusion": s.fusion, "gate": gate,
                               "seven_classes": s.seven_classes}, echo=True)

    def _on_ablation_change(self) -> None:
        """The runner's callback, throttled: refresh the table and progress; the chart when a row finished."""
        with self._lock:
            if self._closed:
                return
            st = self.ablation.status()
            done = tuple((r.settings, r.state) for r in st.rows if r.metrics is not None or r.state == "failed")
            chart = None
            if done != self._chart_rows:
                self._chart_rows = done
                chart = ablation_chart(st)
            self.panels.ablation.show(ablation_markdown(st, self.ctx.untrained, self.ctx.zoo.preset_name), st.fraction, chart)

    # ----- exports -----

    @_guarded
    def on_screenshot(self) -> None:
        if self.client is None:
            raise RuntimeError("screenshots need a connected browser tab")
        h, w = SCREENSHOT_PX
        img = self.client.get_render(h, w, transport_format="png", timeout=SCREENSHOT_TIMEOUT_S)
        self.client.send_file_download(f"{self.current_token()}.png", png_bytes(img), save_immediately=True)

    @_guarded
    def on_export_results(self) -> None:
        if self.client is None:
            raise RuntimeError("downloads need a connected browser tab")
        data, name = self.export_results()
        self.client.send_file_download(name, data, save_immediately=True)

    def export_results(self) -> tuple[bytes, str]:
        """Slot A's shown boxes above the threshold as a results JSON, and its file name; read out by the
        radar's Doppler, the file says so (`app.export`) and its name ends `_doppler`."""
        with self._lock:
            p, frame = self.shown(Slot.A), self.frame
            untrained = self._untrained(self.state.model)
            if untrained is not None:
                raise RuntimeError(f"no detections to export: zoo variant {untrained} is not trained")
            if p is None or frame is None:
                raise RuntimeError("no detections of this frame yet")
            keep = scene_draw.filter_mask(p.boxes, self.state.score_threshold, self.state.classes)
            source = self.controller.shown(Slot.A)
            readouts = None
            if self._readout_applies(source):
                r = self._read_out(source).readout
                readouts = {frame.sample_token: DopplerReadout(r.velocity[keep], r.yaw[keep], r.decided[keep],
                                                               r.flipped[keep])}
            data = results_json_bytes([(frame, replace(p, boxes=p.boxes.select(keep)))], readouts=readouts)
        return data, f"{frame.sample_token}_{p.settings.slug}{'_doppler' if readouts else ''}.json"

    # ----- lifetime -----

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._set_state(playing=False)
            if self._grace_timer is not None:
                self._grace_timer.cancel()
        if self.ctx.warmup is not None:
            self.ctx.warmup.unsubscribe(self._on_warmup)
        self._ablation_refresh.close()
        self.ablation.stop()
        self._seeds_refresh.close()
        self.seeds.stop()
        self.controller.close()
        if self.client is None:  # a server's scene outlives this session; a tab's goes with its connection
            self.scene.remove_click_callback(self._on_click)


def describe_change(old: ModelSettings, new: ModelSettings) -> str:
    """What a model edit changed, in the status line's words: `radar OFF`, `fusion middle`, `gating cc`..."""
    parts = []
    if new.radar != old.radar:
        parts.append("radar on" if new.radar else "radar OFF")
    if new.fusion != old.fusion:
        parts.append(f"fusion {new.fusion.value}")
    if new.gate != old.gate:
        parts.append(f"gating {new.gate.value}")
    if new.head != old.head:
        parts.append(f"head {new.head.value}")
    if new.seven_classes != old.seven_classes:
        parts.append("7 classes" if new.seven_classes else "10 classes")
    return ", ".join(parts) or "no change"


def _change_text(key: str, value) -> str:
    """A display edit in the status line's words."""
    if key == "score_threshold":
        return f"threshold {value:.2f}"
    if key == "velocity":
        return f"velocity from {VELOCITY_LABELS[value]}"
    return key.replace("_", " ")


def status_text(change: str, p, drawn: int, request_s: float | None, cached: bool) -> str:
    """The status line: what changed, the variant, the boxes drawn, and this request's time (click to drawn,
    server side), `(cached)` when no model ran for it. The model's own time is only shown when it ran now."""
    when = "" if request_s is None else f", {request_s * 1e3:.0f} ms"
    how = " (cached)" if cached else f" (model {p.timings.total:.0f} ms)"
    return (f"**{change}** → {p.settings.label}: **{drawn} boxes drawn** "
            f"({len(p.boxes)} above the decoder's floor){when}{how}")


def _plural(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"
