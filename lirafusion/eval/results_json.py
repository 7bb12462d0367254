"""The official nuScenes detection submission format: writing it from our boxes, reading it back checked.

    {"meta": {"use_camera": false, "use_lidar": true, "use_radar": true, "use_map": false,
              "use_external": false},
     "results": {sample_token: [{"sample_token", "translation" [x y z] global, "size" [w l h],
                                 "rotation" [w x y z] global, "velocity" [vx vy] global,
                                 "detection_name", "detection_score" (float), "attribute_name"}]}}

Every sample of the evaluated split must be present (an empty list where nothing was detected);
at most 500 boxes per sample (the devkit rejects more; the writer keeps the 500 best).
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from lirafusion.classes import CLASS_INDEX, CLASSES
from lirafusion.data.frame import Boxes, Frame
from lirafusion.errors import DataFileError
from lirafusion.eval.config import ATTRIBUTE_INDEX, ATTRIBUTES, CVPR_2019_MAX_BOXES_PER_SAMPLE, NO_ATTRIBUTE
from lirafusion.eval.eval_set import BoxTable, PredictionSet
from lirafusion.files import RESULTS_CAP, atomic_write_text, read_json

log = logging.getLogger(__name__)

BOX_FIELDS: tuple[str, ...] = (
    "sample_token", "translation", "size", "rotation", "velocity", "detection_name", "detection_score",
    "attribute_name",
)


@dataclass(frozen=True)
class Modality:
    """The results file's "meta" block: which inputs the method used."""

    use_camera: bool = False
    use_lidar: bool = True
    use_radar: bool = True
    use_map: bool = False
    use_external: bool = False

    def to_meta(self) -> dict[str, bool]:
        return asdict(self)


@dataclass
class ResultsFile:
    """A results file read back: its meta block and its predictions (global frame, file order)."""

    meta: dict[str, Any]
    predictions: PredictionSet


def keep_top_scores(table: BoxTable, n_samples: int, max_boxes: int) -> np.ndarray:
    """(N,) bool: the `max_boxes` highest-scoring rows of each sample (ties: the earlier row)."""
    order = np.lexsort((-table.score, table.sample))
    s = table.sample[order]
    first = np.searchsorted(s, np.arange(n_samples))
    place = np.arange(len(order)) - first[s]
    keep = np.zeros(len(table), dtype=bool)
    keep[order[place < max_boxes]] = True
    return keep


def results_dict(
    pred: PredictionSet, modality: Modality = Modality(), max_boxes: int = CVPR_2019_MAX_BOXES_PER_SAMPLE
) -> dict:
    """A global-frame PredictionSet -> the submission dict.

    Boxes keep their order within a sample: the devkit breaks score ties by file order, so an
    unchanged order keeps the file's metrics equal to those of the boxes it came from.
    """
    t = pred.boxes
    keep = keep_top_scores(t, len(pred.tokens), max_boxes)
    if not keep.all():
        log.warning("results: kept the %d best boxes per sample, dropped %d boxes", max_boxes, int((~keep).sum()))
        t = t.select(keep)
    order = np.argsort(t.sample, kind="stable")
    sample = t.sample[order]
    translation, size, rotation = t.translation[order].tolist(), t.size[order].tolist(), t.rotation[order].tolist()
    velocity, score = t.velocity[order].tolist(), t.score[order].tolist()  # tolist(): Python floats
    names = [CLASSES[k] for k in t.label[order]]
    attrs = [ATTRIBUTES[a] if a != NO_ATTRIBUTE else "" for a in t.attribute[order]]
    bounds = np.searchsorted(sample, np.arange(len(pred.tokens) + 1))
    results: dict[str, list[dict]] = {}
    for i, tok in enumerate(pred.tokens):
        results[tok] = [
            {
                "sample_token": tok, "translation": translation[j], "size": size[j], "rotation": rotation[j],
                "velocity": velocity[j], "detection_name": names[j], "detection_score": score[j],
                "attribute_name": attrs[j],
            }
            for j in range(bounds[i], bounds[i + 1])
        ]
    return {"meta": modality.to_meta(), "results": results}


def results_from_boxes(
    predictions: Mapping[str, Boxes],
    frames: Sequence[Frame] | Mapping[str, np.ndarray],
    modality: Modality = Modality(),
    max_boxes: int = CVPR_2019_MAX_BOXES_PER_SAMPLE,
) -> dict:
    """LiDAR-frame predictions per sample token -> the submission dict.

    `frames` gives each sample's LiDAR -> global transform: Frames, or {token: 4x4 lidar_to_global}.
    Attributes come from class and speed (mmdet3d's rule, see eval_set.default_attributes).
    """
    l2g = frames if isinstance(frames, Mapping) else {f.sample_token: f.lidar_to_global for f in frames}
    return results_dict(PredictionSet.from_lidar_boxes(predictions, l2g), modality, max_boxes)


def write_results(path: str | Path, results: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(results))
    n = sum(len(v) for v in results["results"].values())
    log.info("wrote %d boxes over %d samples to %s", n, len(results["results"]), path)
    return path


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _check_entry(entry: Any, token: str) -> str | None:
    """What is wrong with one box entry, or None. Only called on the slow path, to name the problem."""
    if not isinstance(entry, dict):
        return f"is a {type(entry).__name__}, not an object"
    missing = [k for k in BOX_FIELDS if k not in entry]
    if missing:
        return f"lacks the fields {missing}"
    if entry["sample_token"] != token:
        return f"has sample_token {entry['sample_token']!r} under the key {token!r}"
    for key, n, finite in (("translation", 3, True), ("size", 3, True), ("rotation", 4, True), ("velocity", 2, False)):
        v = entry[key]
        if not isinstance(v, list) or len(v) != n or not all(_is_number(x) for x in v):
            return f"{key!r} must be a list of {n} numbers, got {v!r}"
        if finite and not all(math.isfinite(x) for x in v):
            return f"{key!r} must be finite, got {v!r}"
    if not all(x > 0 for x in entry["size"]):
        return f"'size' must be positive (w, l, h), got {entry['size']!r}"
    if math.sqrt(sum(x * x for x in entry["rotation"])) < 1e-6:
        return f"'rotation' is not a quaternion (norm 0): {entry['rotation']!r}"
    if entry["detection_name"] not in CLASS_INDEX:
        return f"unknown detection_name {entry['detection_name']!r}; known are {CLASSES}"
    s = entry["detection_score"]
    if not _is_number(s) or not math.isfinite(s):
        return f"'detection_score' must be a finite number, got {s!r}"
    if entry["attribute_name"] not in ATTRIBUTE_INDEX:
        return f"unknown attribute_name {entry['attribute_name']!r}; known are {ATTRIBUTES} or ''"
    return None


def read_results(path: str | Path, max_boxes: int = CVPR_2019_MAX_BOXES_PER_SAMPLE) -> ResultsFile:
    """Read and check a results file; errors name the file, the sample and the entry."""
    path = Path(path)
    # A sample key given twice would silently keep only its last list of boxes: refused.
    data = read_json(path, "results file", cap=RESULTS_CAP, unique_keys=True)
    if not isinstance(data, dict) or "results" not in data or "meta" not in data:
        raise DataFileError(path, 'a results file is a JSON object with "meta" and "results"')
    meta, results = data["meta"], data["results"]
    if not isinstance(meta, dict):
        raise DataFileError(path, '"meta" must be an object')
    missing_meta = [k for k in Modality.__dataclass_fields__ if k not in meta]
    if missing_meta:
        raise DataFileError(path, f'"meta" lacks {missing_meta}')
    if not isinstance(results, dict):
        raise DataFileError(path, '"results" must be an object mapping sample tokens to lists of boxes')
    tokens = tuple(results)
    if not tokens:
        raise DataFileError(path, '"results" holds no sample; every sample of the evaluated split needs an entry (an empty list where nothing was detected)')
    for tok in tokens:
        boxes = results[tok]
        if not isinstance(boxes, list):
            raise DataFileError(path, f"results[{tok!r}] must be a list of boxes, got {type(boxes).__name__}")
        if len(boxes) > max_boxes:
            raise DataFileError(path, f"results[{tok!r}] has {len(boxes)} boxes; at most {max_boxes} per sample")

    entries = [e for tok in tokens for e in results[tok]]
    counts = [len(results[tok]) for tok in tokens]
    try:
        table = _table(entries, counts)
        bad = _first_bad_row(table, entries, tokens, counts)
    except (KeyError, TypeError, ValueError, IndexError) as e:
        bad = next((i for i, x in enumerate(entries) if _check_entry(x, _token_of(i, tokens, counts))), None)
        if bad is None:
            raise DataFileError(path, f"results could not be read as boxes: {e!r}") from None
    if bad is not None:
        tok = _token_of(bad, tokens, counts)
        local = bad - int(np.sum(counts[: tokens.index(tok)]))
        problem = _check_entry(entries[bad], tok) or "has an invalid value"
        raise DataFileError(path, f"results[{tok!r}][{local}] {problem}")
    log.info("read %d boxes over %d samples from %s", len(entries), len(tokens), path)
    return ResultsFile(meta, PredictionSet(tokens, replace(table, yaw=None)))


def _token_of(i: int, tokens: tuple[str, ...], counts: list[int]) -> str:
    return tokens[int(np.searchsorted(np.cumsum(counts), i, side="right"))]


def _table(entries: list[dict], counts: list[int]) -> BoxTable:
    """Columns of the entries (fast path: raises on any malformed entry)."""
    n = len(entries)

    def col(key: str, width: int) -> np.ndarray:
        a = np.array([e[key] for e in entries], dtype=np.float64)
        if n == 0:  # samples with no box at all: np.array([]) has no columns
            a = a.reshape(0, width)
        if a.shape != (n, width):
            raise ValueError(key)
        return a

    score = np.array([e["detection_score"] for e in entries], dtype=np.float64).reshape(n)
    return BoxTable(
        np.repeat(np.arange(len(counts)), counts), col("translation", 3), col("size", 3), col("rotation", 4),
        col("velocity", 2), np.array([CLASS_INDEX[e["detection_name"]] for e in entries], dtype=np.int64),
        np.array([ATTRIBUTE_INDEX[e["attribute_name"]] for e in entries], dtype=np.int64), score, np.full(n, -1),
        yaw=np.zeros(n),  # computed once the rotations are known to be valid
    )


def _first_bad_row(table: BoxTable, entries: list[dict], tokens: tuple[str, ...], counts: list[int]) -> int | None:
    """The first row with a value the devkit would reject (vectorized), or None."""
    ok = np.isfinite(table.translation).all(1) & np.isfinite(table.size).all(1) & (table.size > 0).all(1)
    ok &= np.isfinite(table.rotation).all(1) & (np.linalg.norm(table.rotation, axis=1) >= 1e-6)
    ok &= np.isfinite(table.score)
    sample_tokens = [e["sample_token"] for e in entries]
    own = np.repeat(np.arange(len(tokens)), counts)
    ok &= np.array([sample_tokens[i] == tokens[own[i]] for i in range(len(entries))], dtype=bool).reshape(-1)
    ok &= np.array([_is_number(e["detection_score"]) for e in entries], dtype=bool).reshape(-1)
    bad = np.flatnonzero(~ok)
    return int(bad[0]) if len(bad) else None
