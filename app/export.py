"""Exports: detections as a nuScenes results JSON (the project's own writer, so the app and `eval`
agree on the format), and images as PNG bytes.

The results JSON also says how far off each exported box is: `meta["errors"][sample_token]` holds the
frame's ATE / AOE / AVE over the matched boxes and every matched box's centre, heading and velocity
error (`app.metrics_panel.box_errors`; `pred_index` is the box's row in `results[sample_token]`). The
devkit and `eval` read `meta` by key and ignore the extra one, so the file stays a valid submission."""

from __future__ import annotations

import io
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image

from app.metrics_panel import frame_errors_dict, per_frame_metrics
from app.prediction import Prediction
from lirafusion.data.frame import Frame
from lirafusion.eval.results_json import Modality, results_from_boxes
from lirafusion.files import atomic_write_bytes


def results_dict(frames_and_predictions: Sequence[tuple[Frame, Prediction]], errors: bool = True) -> dict:
    """{"meta": ..., "results": {sample_token: [box, ...]}}; meta says whether radar was fed and (`errors`)
    each frame's matched errors. Every box of a prediction is exported (and matched) as given: filter first."""
    frames = [f for f, _ in frames_and_predictions]
    preds = {f.sample_token: p.boxes for f, p in frames_and_predictions}
    radar = any(p.settings.canonical().radar for _, p in frames_and_predictions)
    out = results_from_boxes(preds, frames, Modality(use_radar=radar))
    if errors:
        out["meta"]["errors"] = {}
        for f, p in frames_and_predictions:
            m = per_frame_metrics(f, p, 0.0)
            d = frame_errors_dict(f, p.boxes, m.pred_match)
            d.update(ate=None if math.isnan(m.ate) else m.ate, tp=m.tp, fp=m.fp, fn=m.fn, dist_th=m.dist_th)
            out["meta"]["errors"][f.sample_token] = d
    return out


def results_json_bytes(frames_and_predictions: Sequence[tuple[Frame, Prediction]]) -> bytes:
    return json.dumps(results_dict(frames_and_predictions)).encode()


def png_bytes(img: np.ndarray) -> bytes:
    """(H, W, 3|4) uint8 RGB(A) -> PNG file bytes."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img)).save(buf, format="PNG")
    return buf.getvalue()


def save_png(path: str | Path, img: np.ndarray) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write_bytes(path, png_bytes(img))
