"""`main.py render`: PNGs of chosen frames under chosen settings, for CI and reports.

Per (frame, settings) it writes `<scene>_<frame>_<settings>_3d.png` (Open3D, chase camera),
`_bev.png` (the exact BEV raster: heading ticks, predicted velocity arrows, the ego's forward arrow,
metres), `_gates.png` (the gate grid, models with middle fusion, marked the same way) and `_metrics.json`
(per-frame metrics with AOE and every matched box's errors, latency, what the model was fed, which files
were written).
Detections come through a `DetectionController` and the shared worker, the same path as the viewers'.
Every setting must name a variant with weights: an untrained one is refused before anything is rendered,
with the command that trains it.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from app import colormap
from app import gates as gate_images
from app.bev import BevView, BoxLayer, render_bev
from app.context import AppContext
from app.controller import DetectionController
from app.export import save_png
from app.frame_source import FrameSource
from app.metrics_panel import frame_metrics_dict
from app.models import ModelRunner, UntrainedVariant
from app.offscreen import BoxSet, OffscreenRenderer, chase_camera, get_renderer
from app.prediction import ModelSettings
from app.scene_draw import ego_forward, filter_boxes
from lirafusion.config import FusionMode, GateMode, HeadKind
from lirafusion.files import atomic_write_json, check_inside, safe_name
from lirafusion.zoo.variants import APP_VARIANTS

log = logging.getLogger(__name__)

_FRAME_PART = re.compile(r"(\d+)(?:-(\d+))?")  # an index or a range; no sign, so -1 is refused


SETTINGS_SYNTAX = "[HEAD:]FUSION[:GATE][:radar|:no-radar] or VARIANT[:radar|:no-radar]"


def parse_settings(text: str) -> ModelSettings:
    """`[HEAD:]FUSION[:GATE][:radar|:no-radar]`, e.g. `lo`, `middle:channel_constant`, `trans:full:no-radar`,
    or a zoo variant's name in place of head, fusion and gate (`centerpoint_7`, `futr3d_lr:radar`)."""
    parts = [p.strip() for p in text.split(":") if p.strip()]
    if not parts:
        raise ValueError(f"empty settings; expected {SETTINGS_SYNTAX}")
    variants = {v.name: v for v in APP_VARIANTS}
    head = HeadKind.CENTER
    if parts[0] in variants and parts[0] not in {m.value for m in FusionMode}:
        v = variants[parts[0]]
        base, rest = ModelSettings.of_variant(v), parts[1:]
        if any(p not in ("radar", "no-radar") for p in rest):
            raise ValueError(f"settings {text!r}: after a variant's name only radar / no-radar may follow")
        return ModelSettings(rest[-1] == "radar" if rest else True, base.fusion, base.gate, base.head, base.seven_classes)
    if parts[0] in {h.value for h in HeadKind}:
        head, parts = HeadKind(parts[0]), parts[1:]
        if not parts:
            raise ValueError(f"settings {text!r}: a fusion must follow the head; expected {SETTINGS_SYNTAX}")
    try:
        fusion = FusionMode(parts[0])
    except ValueError:
        raise ValueError(f"settings {text!r}: fusion must be one of {[m.value for m in FusionMode]} (after an optional "
                         f"head {[h.value for h in HeadKind]}), or the settings a zoo variant's name "
                         f"{sorted(variants)}") from None
    gate, radar = GateMode.CHANNEL_SPECIFIC, True
    for p in parts[1:]:
        if p in ("radar", "no-radar"):
            radar = p == "radar"
        else:
            try:
                gate = GateMode(p)
            except ValueError:
                raise ValueError(
                    f"settings {text!r}: {p!r} is neither a gate mode {[g.value for g in GateMode]} nor radar / no-radar"
                ) from None
    return ModelSettings(radar, fusion, gate, head).normalized()


def require_trained(zoo: ModelRunner, settings: Sequence[ModelSettings]) -> None:
    """Raise `UntrainedVariant` naming every setting whose variant has no weights, with its training command."""
    missing = {}
    for s in settings:
        if not zoo.spec(s).runnable:
            info = zoo.describe(s)
            missing[info.variant.name] = info.untrained_text
    if missing:
        raise UntrainedVariant("cannot render without detections: " + "; ".join(missing.values()))


def parse_frames(text: str, n_frames: int) -> list[int]:
    """`all`, or comma-separated keyframe indices / ranges (`0,3,5-7`), checked against the scene length."""
    if text.strip() == "all":
        return list(range(n_frames))
    out: list[int] = []
    for part in filter(None, (p.strip() for p in text.split(","))):
        m = _FRAME_PART.fullmatch(part)
        if m is None:
            raise ValueError(f"frames {text!r}: {part!r} is not an index or a range a-b (indices start at 0)")
        a, b = int(m[1]), int(m[2] if m[2] is not None else m[1])
        if b < a:
            raise ValueError(f"frames {text!r}: range {part!r} is empty (its start is after its end)")
        out.extend(range(a, b + 1))
    if not out:
        raise ValueError(f"frames {text!r}: no frame named")
    bad = [i for i in out if not 0 <= i < n_frames]
    if bad:
        raise ValueError(f"frames {bad} out of range: the scene has {n_frames} keyframes (0..{n_frames - 1})")
    return out


@dataclass(frozen=True)
class RenderOptions:
    width: int = 1280
    height: int = 720
    bev_px: int = 800
    score_threshold: float = 0.3
    show_gt: bool = True


RenderJob = tuple[int, int, ModelSettings]  # (scene index, frame index, settings)


def plan_jobs(source: FrameSource, scenes: Sequence[str], frames: str,
              settings: Sequence[ModelSettings]) -> list[RenderJob]:
    """Every (scene, frame, settings) combination, checked before anything is rendered or written."""
    jobs = []
    for name in scenes:
        si = source.scene_index(name)
        for fi in parse_frames(frames, len(source.scenes[si].sample_tokens)):
            jobs.extend((si, fi, s) for s in settings)
    return jobs


def render_frames(
    source: FrameSource,
    zoo: ModelRunner,
    jobs: Sequence[RenderJob],
    out_dir: str | Path,
    options: RenderOptions = RenderOptions(),
    renderer: OffscreenRenderer | None = None,
) -> list[Path]:
    """Render every job of `plan_jobs`; returns the files written."""
    require_trained(zoo, [s for _, _, s in jobs])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    renderer = renderer or get_renderer(options.width, options.height)
    ctx = AppContext.create(source, zoo)
    controller = DetectionController(ctx.worker)
    written: list[Path] = []
    try:
        for si, fi, s in tqdm(jobs, desc="render", unit="image set"):
            written += render_one(source, controller, si, fi, s, out_dir, options, renderer)
    finally:
        controller.close()
        ctx.close()
    log.info("wrote %d files to %s", len(written), out_dir)
    return written


def render_one(
    source: FrameSource, controller: DetectionController, scene_index: int, frame_index: int,
    settings: ModelSettings, out_dir: Path, options: RenderOptions, renderer: OffscreenRenderer,
) -> list[Path]:
    frame = source.frame(source.token(scene_index, frame_index))
    pred = controller.compute(frame.sample_token, settings)
    shown = filter_boxes(pred.boxes, options.score_threshold, None)
    # The scene name comes from the dataset: one safe path component, and the result must stay in out_dir.
    stem = f"{safe_name(frame.scene_name, 'scene name')}_{frame_index:03d}_{pred.settings.slug}"

    def out(suffix: str) -> Path:
        return check_inside(out_dir / f"{stem}_{suffix}", out_dir)

    gt = frame.gt.boxes if options.show_gt else filter_boxes(frame.gt.boxes, None, frozenset())
    files = []
    img3d = renderer.render(frame, [BoxSet(gt, colormap.GT_COLOR), BoxSet(shown, colormap.PRED_COLOR)],
                            chase_camera(frame, options.width, options.height))
    files.append(save_png(out("3d.png"), img3d))
    bev = render_bev(frame, [BoxLayer(gt, colormap.GT_COLOR), BoxLayer(shown, colormap.PRED_COLOR, velocity=True)],
                     BevView(size_px=options.bev_px), title=f"{frame.scene_name} #{frame_index} - {pred.settings.label}")
    files.append(save_png(out("bev.png"), bev))
    if pred.gates is not None:
        geometry = gate_images.MapGeometry.of(pred.point_range, ego_forward(frame))
        files.append(save_png(out("gates.png"), gate_images.summary_image(pred.gates, geometry=geometry)))
    report = frame_metrics_dict(frame, pred, options.score_threshold)
    report["files"] = [p.name for p in files]
    report["renderer"] = renderer.backend.value
    files.append(atomic_write_json(out("metrics.json"), report, indent=2))
    return files
