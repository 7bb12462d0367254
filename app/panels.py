"""The web viewer's GUI, one builder per folder (Frames, Model, Display, Metrics, Gates, A/B compare,
Export, Legend), in the manner of nerfstudio's viewer: each class builds its widgets on a tab's `gui`,
translates their values into typed changes for the callbacks it is given, and offers the `show_*`
methods the session calls to fill it. No panel draws into the 3D scene or holds the tab's state.

Controls that would change nothing in the current setting (gating without middle fusion, radar for a
LiDAR-only model, the head of a fusion that has one) are disabled, with the reason in their hint and in a
line under them (`inert_controls`); their value is kept for when they apply again, and the line says so.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass

import numpy as np

from app import gates as gate_images
from app import scene_draw
from app.ablation import AblationStatus, ablation_markdown, live_by_default
from app.client_state import MAX_FPS, ClientState, ColorMode, GateModality, GateView
from app.frame_source import FrameSource
from app.models import VariantInfo, Weights, display_path
from app.prediction import GateArrays, ModelSettings
from lirafusion.classes import CLASSES
from lirafusion.config import FusionMode, GateMode, HeadKind
from lirafusion.model.radar_velocity import RadarVelocity
from lirafusion.zoo.variants import BASELINES, heads_for

NO_GATES_IMAGE_PX = 64
BLANK_GATES = np.full((NO_GATES_IMAGE_PX, NO_GATES_IMAGE_PX, 3), 255, np.uint8)

log = logging.getLogger(__name__)

Changes = Callable[..., None]  # called with keyword changes, e.g. on_model(radar=False)


def on_value(handle, lock: AbstractContextManager, fn: Callable[[], None]) -> None:
    """`handle.on_update`, running `fn` (which reads the widgets) under the tab's lock.

    viser runs update callbacks on a thread pool, so two quick edits' callbacks can run in either order;
    a value read before taking the lock could then be applied last, leaving the tab's state behind its
    widget. Read under the lock, whichever callback runs last applies the latest value.
    """

    def callback(_) -> None:
        with lock:
            try:
                fn()
            except ValueError as e:  # a value no widget offers (a malformed client message): one line, no traceback
                log.warning("refused widget value %r: %s", getattr(handle, "value", None), e)

    handle.on_update(callback)


class FramesPanel:
    """Scene, keyframe slider, prev/next, playback."""

    def __init__(self, gui, source: FrameSource, state: ClientState, on_scene: Callable[[str], None],
                 on_frame: Callable[[int], None], on_step: Callable[[int], None], on_play: Callable[[bool], None],
                 on_fps: Callable[[float], None], lock: AbstractContextManager):
        labels = [s.label for s in source.scenes]
        with gui.add_folder("Frames"):
            self.scene = gui.add_dropdown("scene", labels, initial_value=labels[state.scene_index])
            n = len(source.scenes[state.scene_index].sample_tokens)
            self.frame = gui.add_slider("frame", 0, max(n - 1, 1), 1, state.frame_index)
            self.step = gui.add_button_group("step", ("◀ prev", "next ▶"))
            self.play = gui.add_checkbox("play", state.playing)
            self.fps = gui.add_number("fps", state.fps, min=0.1, max=MAX_FPS, step=0.1)
            self.info = gui.add_markdown("")
        on_value(self.scene, lock, lambda: on_scene(self.scene.value))
        on_value(self.frame, lock, lambda: on_frame(int(self.frame.value)))
        self.step.on_click(lambda _: on_step(-1 if self.step.value.startswith("◀") else 1))
        on_value(self.play, lock, lambda: on_play(bool(self.play.value)))
        on_value(self.fps, lock, lambda: on_fps(float(self.fps.value)))

    def show_frame(self, index: int, n_frames: int, move_slider: bool = True) -> None:
        """Move the slider (its callback then sees the frame already shown) before changing its range."""
        if move_slider:
            self.frame.value = index
        self.frame.max = max(n_frames - 1, 1)


NO_BASELINE = "none"  # the baseline selector's entry for LiRaFusion's own variants


def baseline_label(settings: ModelSettings) -> str:
    """What the baseline selector shows for a setting: the paper's name of its variant, or `none`."""
    return settings.variant.baseline or NO_BASELINE


HINTS = {
    "radar": "feed the model the radar points (off: a radar failure)",
    "head": "center: CenterHead (CenterPoint); trans: TransHead (FUTR3D)",
    "fusion": "lo: LiDAR only; early: joint voxels; middle: gated BEV fusion; full: both (LiRaFusion); "
              "paint / query: baselines",
    "gate": "how the middle fusion gates each modality's BEV features: one weight per channel, or one per cell",
    "velocity": "head: the boxes' velocity as the model predicts it; radar Doppler: read from the radar returns "
                "in each box (a post-process, not in the paper; eval --radar-velocity doppler)",
}
# The velocity widget's labels for RadarVelocity's values.
VELOCITY_LABELS = {RadarVelocity.MODEL: "head", RadarVelocity.DOPPLER: "radar Doppler"}


def readout_inert(settings: ModelSettings) -> str | None:
    """Why the radar Doppler read-out cannot apply to this setting, or None. As `eval --radar-velocity doppler`:
    not for a radar model with its radar off (`eval` refuses `--radar off`: the read-out reads the radar a
    failure took away); a LiDAR-only model takes it as a LiDAR + radar system ("lo + radar read-out"; the
    radar checkbox is inert there, so its value does not matter)."""
    if settings.fusion.uses_radar and not settings.radar:
        return "radar is off: the read-out reads the radar"
    return None


def inert_controls(settings: ModelSettings) -> dict[str, str]:
    """The model widgets (`radar`, `head`, `gate`) that have no effect with these settings, each with why."""
    fusion = settings.fusion
    out = {}
    if not fusion.uses_radar:
        out["radar"] = f"`{fusion.value}` reads no radar (LiDAR only)"
    if not fusion.middle_fusion:
        why = {FusionMode.LO: "lo has no gates", FusionMode.EARLY: "early fusion stacks the points before the "
               "voxels: no gated BEV fusion"}.get(fusion, f"the {fusion.value} baseline has no gates")
        out["gate"] = f"{why} (only middle and full gate)"
    heads = heads_for(fusion)
    if len(heads) == 1:
        out["head"] = f"`{fusion.value}` exists with the {heads[0].value} head only"
    return out


def inert_markdown(inert: dict[str, str]) -> str:
    """The line under the model widgets naming the disabled ones and why."""
    if not inert:
        return ""
    names = {"radar": "radar", "head": "head", "gate": "gating", "velocity": "velocity from"}
    parts = "; ".join(f"**{names[k]}**: {why}" for k, why in inert.items())
    return f"*no effect now* — {parts}. Their values are kept for when they apply again."


def settings_of_widgets(radar, head, fusion, gate) -> ModelSettings:
    """What a panel's four model widgets say (the head its fusion forces, as the session normalises it)."""
    s = ModelSettings(bool(radar.value), FusionMode(fusion.value), GateMode(gate.value), HeadKind(head.value))
    heads = heads_for(s.fusion)
    return s if s.head in heads or not heads else ModelSettings(s.radar, s.fusion, s.gate, heads[0])


def _model_widgets(gui, prefix: str, settings: ModelSettings) -> tuple:
    radar = gui.add_checkbox(f"{prefix}radar", settings.radar, hint=HINTS["radar"])
    head = gui.add_dropdown(f"{prefix}head", [h.value for h in HeadKind], initial_value=settings.head.value,
                            hint=HINTS["head"])
    fusion = gui.add_dropdown(f"{prefix}fusion", [m.value for m in FusionMode], initial_value=settings.fusion.value,
                              hint=HINTS["fusion"])
    gate = gui.add_dropdown(f"{prefix}gating", [m.value for m in GateMode], initial_value=settings.gate.value,
                            hint=HINTS["gate"])
    return radar, head, fusion, gate


def show_applicable(widgets: dict, note, settings: ModelSettings, extra: dict[str, str] | None = None) -> dict[str, str]:
    """Disable the widgets with no effect, hint why, and write the reasons into `note` (a markdown handle).
    `extra`: reasons for widgets `inert_controls` does not know (the model panel's velocity source)."""
    inert = {**inert_controls(settings), **(extra or {})}
    for name, w in widgets.items():
        off = name in inert
        if w.disabled != off:
            w.disabled = off
        hint = f"no effect now: {inert[name]}" if off else HINTS[name]
        if w.hint != hint:
            w.hint = hint
    md = inert_markdown(inert)
    if note.content != md:
        note.content = md
    if note.visible != bool(md):  # an empty markdown still takes a line
        note.visible = bool(md)
    return inert


def variant_markdown(info: VariantInfo, settings: ModelSettings) -> str:
    """The model panel's text: which variant the toggles name, where its checkpoint is, and, when it has
    none, that it is not trained and the commands that train and publish it."""
    v, spec = info.variant, info.spec
    lines = [f"model: `{spec.name}`  ", f"{settings.label}  "]
    only = heads_for(v.fusion)
    if len(only) == 1:
        lines.append(f"fusion `{v.fusion.value}` exists with the {only[0].value} head only  ")
    if spec.weights is Weights.CHECKPOINT:
        lines.append(f"variant `{v.name}`, checkpoint `{display_path(spec.checkpoint.parent)}`")
        return "\n".join(lines)
    where = info.note or f"no checkpoint in `{display_path(info.folder)}`"
    if spec.weights is Weights.RANDOM_INIT:
        lines.append(f"variant `{v.name}`: **random init** (seed {spec.seed}), {where}. Train it with:")
    else:
        lines.append(f"**variant `{v.name}` is not trained**: {where}, so no detections are shown. Train it with:")
    return "\n".join(lines) + f"\n\n```\n{info.train_command}\n{info.publish_command}\n```"


class ModelPanel:
    """The model setting (radar, head, fusion, gating, a baseline of the paper), which zoo variant it is, and
    what of its output is drawn."""

    def __init__(self, gui, state: ClientState, on_model: Changes, on_baseline: Callable[[str], None],
                 on_boxes: Changes, lock: AbstractContextManager):
        with gui.add_folder("Model"):
            self.radar, self.head, self.fusion, self.gate = _model_widgets(gui, "", state.model)
            self.inert = gui.add_markdown("")
            self.baseline = gui.add_dropdown(
                "baseline", [NO_BASELINE] + [v.baseline for v in BASELINES], initial_value=baseline_label(state.model),
                hint="one of the paper's baselines: sets head, fusion (and classes); none: LiRaFusion")
            self.info = gui.add_markdown("")
            self.threshold = gui.add_slider("score threshold", 0.0, 1.0, 0.01, state.score_threshold)
            self.show_gt = gui.add_checkbox("show ground truth", state.show_gt)
            self.show_pred = gui.add_checkbox("show predictions", state.show_pred)
            self.show_labels = gui.add_checkbox("labels", state.show_labels)
            self.velocity = gui.add_dropdown("velocity from", list(VELOCITY_LABELS.values()),
                                             initial_value=VELOCITY_LABELS[state.velocity], hint=HINTS["velocity"])
            with gui.add_folder("classes", expand_by_default=False):
                self.classes = {c: gui.add_checkbox(c, c in state.classes) for c in CLASSES}
        self.show_applicable()

        def model(**change):  # the change, then the widgets say what applies to the setting now
            on_model(**change)
            self.show_applicable()

        on_value(self.radar, lock, lambda: model(radar=bool(self.radar.value)))
        on_value(self.head, lock, lambda: model(head=HeadKind(self.head.value)))
        on_value(self.fusion, lock, lambda: model(fusion=FusionMode(self.fusion.value)))
        on_value(self.gate, lock, lambda: model(gate=GateMode(self.gate.value)))
        on_value(self.baseline, lock, lambda: on_baseline(str(self.baseline.value)))
        on_value(self.threshold, lock, lambda: on_boxes(score_threshold=float(self.threshold.value)))
        on_value(self.show_gt, lock, lambda: on_boxes(show_gt=bool(self.show_gt.value)))
        on_value(self.show_pred, lock, lambda: on_boxes(show_pred=bool(self.show_pred.value)))
        on_value(self.show_labels, lock, lambda: on_boxes(show_labels=bool(self.show_labels.value)))
        on_value(self.velocity, lock, lambda: on_boxes(velocity=velocity_of_label(str(self.velocity.value))))
        for box in self.classes.values():
            on_value(box, lock, lambda: on_boxes(classes=frozenset(c for c, b in self.classes.items() if b.value)))

    def show_applicable(self) -> dict[str, str]:
        """Disable (and explain) the widgets that have no effect on the setting the widgets show."""
        widgets = {"radar": self.radar, "head": self.head, "gate": self.gate, "velocity": self.velocity}
        settings = settings_of_widgets(self.radar, self.head, self.fusion, self.gate)
        why = readout_inert(settings)
        return show_applicable(widgets, self.inert, settings, {"velocity": why} if why else None)


def velocity_of_label(label: str) -> RadarVelocity:
    for v, text in VELOCITY_LABELS.items():
        if text == label:
            return v
    raise ValueError(f"velocity source {label!r} is not one of {list(VELOCITY_LABELS.values())}")


class DisplayPanel:
    """How the points look."""

    def __init__(self, gui, state: ClientState, on_points: Changes, lock: AbstractContextManager):
        with gui.add_folder("Display", expand_by_default=False):
            self.color = gui.add_dropdown("colour by", [m.value for m in ColorMode], initial_value=state.color_mode.value)
            self.point_size = gui.add_slider("point size", 0.01, 0.3, 0.01, state.point_size)
            self.show_radar = gui.add_checkbox("radar points", state.show_radar)
            self.arrows = gui.add_checkbox("radar velocity arrows", state.show_radar_arrows)
        on_value(self.color, lock, lambda: on_points(color_mode=ColorMode(self.color.value)))
        on_value(self.point_size, lock, lambda: on_points(point_size=float(self.point_size.value)))
        on_value(self.show_radar, lock, lambda: on_points(show_radar=bool(self.show_radar.value)))
        on_value(self.arrows, lock, lambda: on_points(show_radar_arrows=bool(self.arrows.value)))


class MetricsPanel:
    """The frame's metrics and latency, the scene's mAP/NDS on request, and the spread of the scene's mAP/NDS
    over the variant's training seeds (`app.seed_spread`)."""

    def __init__(self, gui, on_scene_metrics: Callable[[], None]):
        with gui.add_folder("Metrics"):
            self.frame = gui.add_markdown("metrics: waiting for detections")
            self.scene_button = gui.add_button("scene mAP/NDS")
            self.scene = gui.add_markdown("")
            self.seeds = gui.add_markdown("")
        self.scene_button.on_click(lambda _: on_scene_metrics())


class GatesPanel:
    """The middle fusion's gates of slot A as an image."""

    def __init__(self, gui, state: ClientState, on_gates: Changes, lock: AbstractContextManager):
        with gui.add_folder("Gates", expand_by_default=False):
            self.modality = gui.add_dropdown("modality", [m.value for m in GateModality], initial_value=state.gate_modality.value)
            self.scale = gui.add_dropdown("scale", ("0", "1"), initial_value=str(state.gate_scale))
            self.view = gui.add_dropdown("view", [v.value for v in GateView], initial_value=state.gate_view.value)
            self.channel = gui.add_slider("channel", 0, 255, 1, state.gate_channel)
            self.caption = gui.add_markdown("")
            self.image = gui.add_image(BLANK_GATES, format="png")
            self.drape = gui.add_checkbox("drape on ground", state.drape_gates)
        on_value(self.modality, lock, lambda: on_gates(gate_modality=GateModality(self.modality.value)))
        on_value(self.scale, lock, lambda: on_gates(gate_scale=int(self.scale.value)))
        on_value(self.view, lock, lambda: on_gates(gate_view=GateView(self.view.value)))
        on_value(self.channel, lock, lambda: on_gates(gate_channel=int(self.channel.value)))
        on_value(self.drape, lock, lambda: on_gates(drape_gates=bool(self.drape.value)))

    def _enable(self, on: bool, why: str = "") -> None:
        """The gate widgets work only when there are gates; off, each says why in its hint."""
        for w in (self.modality, self.scale, self.view, self.channel, self.drape):
            if w.disabled == on:
                w.disabled = not on
            hint = None if on else f"no effect now: {why}"
            if w.hint != hint:
                w.hint = hint

    def show_none(self, fusion: FusionMode) -> None:
        why = inert_controls(ModelSettings(fusion=fusion)).get("gate", f"fusion '{fusion.value}' has no gates")
        self.caption.content = f"no gates: {why}"
        self.image.image = BLANK_GATES
        self._enable(False, why)

    def show_untrained(self, name: str) -> None:
        self.caption.content = f"no gates: variant `{name}` is not trained"
        self.image.image = BLANK_GATES
        self._enable(False, f"variant {name} is not trained")

    def show(self, gates: GateArrays, state: ClientState, scale: int, point_range: tuple[float, ...] = (),
             forward=None) -> None:
        """The gates of `scale`; with the model's point range (and the ego's forward direction), marked with
        the ego, a forward arrow and metres."""
        self._enable(True)
        channels = gate_images.gate_tensor(gates, state.gate_modality, scale).shape[0]
        self.channel.max = max(channels - 1, 1)
        img, caption = gate_images.panel_image(gates, state.gate_modality, scale, state.gate_view, state.gate_channel,
                                               gate_images.MapGeometry.of(point_range, forward))
        self.image.image = img
        self.caption.content = caption


class ComparePanel:
    """Slot B's setting and the A/B difference: counts and side-by-side BEV pictures."""

    def __init__(self, gui, state: ClientState, on_compare: Callable[[bool], None], on_compare_model: Changes,
                 lock: AbstractContextManager):
        with gui.add_folder("A/B compare", expand_by_default=False):
            self.compare = gui.add_checkbox("compare", state.compare)
            self.radar, self.head, self.fusion, self.gate = _model_widgets(gui, "B: ", state.compare_model)
            self.inert = gui.add_markdown("")
            self.text = gui.add_markdown("")
            self.image = gui.add_image(np.full((8, 16, 3), 255, np.uint8), format="jpeg", visible=False)
        on_value(self.compare, lock, lambda: on_compare(bool(self.compare.value)))
        self.show_applicable()

        def model(**change):
            on_compare_model(**change)
            self.show_applicable()

        on_value(self.radar, lock, lambda: model(radar=bool(self.radar.value)))
        on_value(self.head, lock, lambda: model(head=HeadKind(self.head.value)))
        on_value(self.fusion, lock, lambda: model(fusion=FusionMode(self.fusion.value)))
        on_value(self.gate, lock, lambda: model(gate=GateMode(self.gate.value)))

    def show_applicable(self) -> dict[str, str]:
        widgets = {"radar": self.radar, "head": self.head, "gate": self.gate}
        return show_applicable(widgets, self.inert, settings_of_widgets(self.radar, self.head, self.fusion, self.gate))

    def show_text(self, text: str) -> None:
        self.text.content = text
        if not text:
            self.image.visible = False

    def show_image(self, img: np.ndarray) -> None:
        self.image.image = img
        self.image.visible = True


NO_TRAINED_VARIANT = "(no trained variant)"


class AblationPanel:
    """The live ablation: a switch, its progress, the table, the bar chart, and "show this variant"."""

    def __init__(self, gui, live: bool, labels: list[str], on_live: Callable[[bool], None],
                 on_show: Callable[[str], None], lock: AbstractContextManager, cpus: int | None = None):
        """`live`: whether the app wants it running at once; it starts so only where `live_by_default` (enough
        cores that its background model runs never slow a toggle). Unticked, the finished rows stay."""
        live = live and live_by_default(cpus)
        with gui.add_folder("Ablation (live)", expand_by_default=False):
            self.live = gui.add_checkbox(
                "run ablation toggles live", live,
                hint="evaluate every trained variant on this scene in the background; starts off on a machine "
                     "with 2 cores or fewer (its model runs would compete with your toggles); unticking keeps "
                     "the finished rows")
            self.progress = gui.add_progress_bar(0.0, animated=False)  # animated: a CSS loop, costly in software GL
            self.table = gui.add_markdown("" if live else ablation_markdown(AblationStatus(None, (), 0, 0, False)))
            self.chart = gui.add_image(BLANK_GATES, format="png", visible=False)
            # A dropdown needs an option: without trained variants it holds a placeholder, and the button is off.
            self.choice = gui.add_dropdown("variant", labels or [NO_TRAINED_VARIANT], initial_value=(labels or [NO_TRAINED_VARIANT])[0])
            self.show_button = gui.add_button("show this variant", disabled=not labels)
        on_value(self.live, lock, lambda: on_live(bool(self.live.value)))
        self.show_button.on_click(lambda _: on_show(str(self.choice.value)))

    def show(self, table: str, fraction: float, chart: np.ndarray | None) -> None:
        self.table.content = table
        self.progress.value = float(np.clip(100.0 * fraction, 0.0, 100.0))
        if chart is not None:
            self.chart.image = chart
            self.chart.visible = True


class ExportPanel:
    def __init__(self, gui, on_screenshot: Callable[[], None], on_export_results: Callable[[], None]):
        with gui.add_folder("Export", expand_by_default=False):
            self.screenshot = gui.add_button("screenshot (PNG)")
            self.results = gui.add_button("detections (nuScenes JSON)")
        self.screenshot.on_click(lambda _: on_screenshot())
        self.results.on_click(lambda _: on_export_results())


def add_legend(gui) -> None:
    with gui.add_folder("Legend", expand_by_default=False):
        gui.add_html(scene_draw.legend_html())


@dataclass
class Panels:
    """A tab's panels, top to bottom."""

    frames: FramesPanel
    model: ModelPanel
    display: DisplayPanel
    metrics: MetricsPanel
    gates: GatesPanel
    compare: ComparePanel
    ablation: AblationPanel
    export: ExportPanel
