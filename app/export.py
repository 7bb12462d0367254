"""Exports: detections as a nuScenes results JSON (the project's own writer, so the app and `eval`
agree on the format), and images as PNG bytes.

The results JSON also says how far off each exported box is: `meta["errors"][sample_token]` holds the
frame's ATE / AOE / AVE over the matched boxes and every matched box's centre, heading and velocity
error (`app.metrics_panel.box_errors`; `pred_index` is the box's row in `results[sample_token]`). The
devkit and `eval` read `meta` by key and ignore the extra one, so the file stays a valid submission.
Velocities read out by the radar's Doppler are marked as `detect` / `eval` mark them: `meta["radar_readout"]`
(the exported boxes' counts) and each box's `velocity_source` and `heading_turned_by_radar`."""

from __future__ import annotations

import io
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from app.metrics_panel import frame_errors_dict, per_frame_metrics
from app.prediction import Prediction
from lirafusion.data.frame import Frame
from lirafusion.eval.results_json import Modality, results_from_boxes
from lirafusion.model.detect import SOURCE_MODEL, SOURCE_RADAR
from lirafusion.model.radar_velocity import DopplerReadout, ReadoutCount
from lirafusion.files import atomic_write_bytes


def results_dict(frames_and_predictions: Sequence[tuple[Frame, Prediction]], errors: bool = True,
                 readouts: Mapping[str, DopplerReadout] | None = None) -> dict:
    """{"meta": ..., "results": {sample_token: [box, ...]}}; meta says whether radar was fed and (`errors`)
    each frame's matched errors. Every box of a prediction is exported (and matched) as given: filter first.
    `readouts`: per sample token, the Doppler read-out record of its (already read-out) boxes, row for row."""
    frames = [f for f, _ in frames_and_predictions]
    preds = {f.sample_token: p.boxes for f, p in frames_and_predictions}
    radar = any(p.settings.canonical().radar for _, p in frames_and_predictions) or bool(readouts)
    out = results_from_boxes(preds, frames, Modality(use_radar=radar))  # a LiDAR-only model read out: LiDAR + radar
    if readouts:
        total = ReadoutCount()
        for token, r in readouts.items():
            rows = out["results"][token]
            if len(rows) != len(r.decided):  # the writer keeps the boxes' order; it drops only past its cap
                raise ValueError(f"{token}: {len(r.decided)} read-out boxes exported as {len(rows)}")
            for row, decided, flipped in zip(rows, r.decided, r.flipped):
                row["velocity_source"] = SOURCE_RADAR if decided else SOURCE_MODEL
                row["heading_turned_by_radar"] = bool(flipped)
            total = total + r.count()
        out["meta"]["radar_readout"] = total.to_dict()
    if errors:
        out["meta"]["errors"] = {}
        for f, p in frames_and_predictions:
            m = per_frame_metrics(f, p, 0.0)
            d = frame_errors_dict(f, p.boxes, m.pred_match)
            d.update(ate=None if math.isnan(m.ate) else m.ate, tp=m.tp, fp=m.fp, fn=m.fn, dist_th=m.dist_th)
            out["meta"]["errors"][f.sample_token] = d
    return out


def results_json_bytes(frames_and_predictions: Sequence[tuple[Frame, Prediction]],
                       readouts: Mapping[str, DopplerReadout] | None = None) -> bytes:
    return json.dumps(results_dict(frames_and_predictions, readouts=readouts)).encode()


def png_bytes(img: np.ndarray) -> bytes:
    """(H, W, 3|4) uint8 RGB(A) -> PNG file bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG")
    return buf.getvalue()


def save_png(path: str | Path, img: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(path, png_bytes(img))
