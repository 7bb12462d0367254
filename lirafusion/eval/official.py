"""The devkit's own evaluation, and our tables to and from its `EvalBoxes`.

`run_detection_eval` runs `nuscenes.eval.detection.evaluate.DetectionEval` on a results file over
a dataset's evaluation split and returns its metrics summary (the metrics_summary.json dict).
`gt_from_nuscenes` loads a split's GT through the devkit's own `load_gt`, so our vectorized
metrics can be run on exactly the boxes the official path sees.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import tempfile
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from nuscenes.eval.common.data_classes import EvalBoxes
from nuscenes.eval.common.loaders import load_gt, load_gt_of_sample_tokens
from nuscenes.eval.detection.data_classes import DetectionBox
from nuscenes.eval.detection.data_classes import DetectionConfig as DevkitConfig
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.utils.splits import create_splits_scenes

from lirafusion.classes import CLASS_INDEX, CLASSES
from lirafusion.data.nuscenes_frames import is_rain_description
from lirafusion.data.nuscenes_tables import load_nuscenes
from lirafusion.errors import DatasetError
from lirafusion.eval.bike_racks import RACK_CATEGORY, RackBoxes, RackTable
from lirafusion.eval.config import ATTRIBUTE_INDEX, ATTRIBUTES, NO_ATTRIBUTE, DetectionConfig
from lirafusion.eval.eval_set import BoxTable, GroundTruthSet, SampleInfo
from lirafusion.files import RESULTS_CAP, check_input
from lirafusion.geometry import transform_matrix

log = logging.getLogger(__name__)

# The split each version is evaluated on (as the LiRaFusion plugin's NuScenesDatasetRadar maps it).
EVAL_SPLITS: dict[str, str] = {"v1.0-trainval": "val", "v1.0-mini": "mini_val", "v1.0-test": "test"}


def eval_split_for(version: str) -> str:
    try:
        return EVAL_SPLITS[version]
    except KeyError:
        raise ValueError(f"no evaluation split for version {version!r}; known versions are {list(EVAL_SPLITS)}") from None


def to_eval_boxes(tokens: Sequence[str], table: BoxTable, ego_translation: np.ndarray | None = None):
    """A BoxTable -> the devkit's EvalBoxes of DetectionBox, samples in `tokens` order (every one
    present, maybe empty), rows in table order. `ego_translation` (S, 3) fills box.ego_translation."""
    out = EvalBoxes()
    order = np.argsort(table.sample, kind="stable")
    bounds = np.searchsorted(table.sample[order], np.arange(len(tokens) + 1))
    tr, sz, rot, vel = table.translation.tolist(), table.size.tolist(), table.rotation.tolist(), table.velocity.tolist()
    ego = None if ego_translation is None else (table.translation - ego_translation[table.sample]).tolist()
    for i, tok in enumerate(tokens):
        boxes = []
        for r in order[bounds[i]: bounds[i + 1]]:
            a = int(table.attribute[r])
            boxes.append(DetectionBox(
                sample_token=tok, translation=tuple(tr[r]), size=tuple(sz[r]), rotation=tuple(rot[r]),
                velocity=tuple(vel[r]), ego_translation=(0.0, 0.0, 0.0) if ego is None else tuple(ego[r]),
                num_pts=int(table.num_pts[r]), detection_name=CLASSES[table.label[r]],
                detection_score=float(table.score[r]), attribute_name=ATTRIBUTES[a] if a != NO_ATTRIBUTE else "",
            ))
        out.add_boxes(tok, boxes)
    return out


def from_eval_boxes(eval_boxes, tokens: Sequence[str]) -> BoxTable:
    """The devkit's EvalBoxes -> a BoxTable whose `sample` indexes `tokens`."""
    index = {t: i for i, t in enumerate(tokens)}
    boxes = [(index[tok], b) for tok in eval_boxes.sample_tokens for b in eval_boxes[tok]]
    if not boxes:
        return BoxTable.empty()
    return BoxTable(
        np.array([i for i, _ in boxes]), [b.translation for _, b in boxes], [b.size for _, b in boxes],
        [b.rotation for _, b in boxes], [b.velocity for _, b in boxes],
        [CLASS_INDEX[b.detection_name] for _, b in boxes], [ATTRIBUTE_INDEX[b.attribute_name] for _, b in boxes],
        [b.detection_score for _, b in boxes], [b.num_pts for _, b in boxes],
    )


def _split_tokens(nusc, eval_split: str) -> list[str]:
    splits = create_splits_scenes()
    if eval_split not in splits:
        raise ValueError(f"unknown split {eval_split!r}; the devkit knows {sorted(splits)}")
    names = set(splits[eval_split])
    return [s["token"] for s in nusc.sample if nusc.get("scene", s["scene_token"])["name"] in names]


def gt_from_nuscenes(nusc, eval_split: str | None = None, sample_tokens: Sequence[str] | None = None) -> GroundTruthSet:
    """A split's (or the given samples') GT through the devkit's own loader, with ego poses and racks."""
    if (eval_split is None) == (sample_tokens is None):
        raise ValueError("gt_from_nuscenes: give exactly one of eval_split and sample_tokens")
    with contextlib.redirect_stdout(io.StringIO()):
        if eval_split is not None:
            tokens = _split_tokens(nusc, eval_split)
            if not tokens:
                raise DatasetError(f"{nusc.dataroot}: no sample of {nusc.version} belongs to the split {eval_split!r}")
            eval_boxes = load_gt(nusc, eval_split, DetectionBox, verbose=False)
        else:
            tokens = list(sample_tokens)
            eval_boxes = load_gt_of_sample_tokens(nusc, tokens, DetectionBox, verbose=False)
    ego, l2g, rain, scenes, racks = [], [], [], [], {}
    for tok in tokens:
        sample = nusc.get("sample", tok)
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ego.append(pose["translation"])
        l2g.append(transform_matrix(pose["translation"], pose["rotation"]) @ transform_matrix(cs["translation"], cs["rotation"]))
        scene = nusc.get("scene", sample["scene_token"])
        rain.append(is_rain_description(scene["description"]))
        scenes.append(scene["name"])
        anns = [nusc.get("sample_annotation", a) for a in sample["anns"]]
        rack = [a for a in anns if a["category_name"] == RACK_CATEGORY]
        if rack:
            racks[tok] = RackBoxes([a["translation"] for a in rack], [a["size"] for a in rack], [a["rotation"] for a in rack])
    samples = SampleInfo(tuple(tokens), np.array(ego, dtype=np.float64).reshape(-1, 3), np.array(l2g).reshape(-1, 4, 4),
                         np.array(rain, dtype=bool), tuple(scenes))
    return GroundTruthSet(samples, from_eval_boxes(eval_boxes, tokens), RackTable.from_mapping(racks, tokens))


def devkit_config(config: DetectionConfig):
    """Our config as the devkit's DetectionConfig (which needs all ten classes: a model's subset,
    `DetectionConfig.for_classes`, has no devkit equivalent, so `eval --official` runs the devkit over ten
    and reports it beside the model's own classes)."""
    if set(config.classes) != set(CLASSES):
        raise ValueError(f"the devkit evaluates all ten classes; this config has {config.classes}")
    return DevkitConfig.deserialize(config.to_devkit())


def run_detection_eval(
    results_path: str | Path,
    dataroot: str | Path,
    version: str,
    config: DetectionConfig | None = None,
    output_dir: str | Path | None = None,
    nusc=None,
) -> dict[str, Any]:
    """The devkit's DetectionEval on a results file over the version's evaluation split.

    Returns the metrics summary (what the devkit writes to metrics_summary.json). The devkit's
    prints go to the debug log. `output_dir`: where it writes its JSON files (a temporary folder
    if None); plots are not rendered.
    """
    results_path = Path(results_path)
    check_input(results_path, "results file", RESULTS_CAP)  # the devkit opens it itself: no FIFO, no device
    nusc = nusc or load_nuscenes(dataroot, version)
    cfg = devkit_config(config or DetectionConfig.cvpr_2019())
    split = eval_split_for(version)
    captured = io.StringIO()
    with contextlib.ExitStack() as stack:
        out = Path(output_dir) if output_dir else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        try:
            with contextlib.redirect_stdout(captured):
                evaluator = DetectionEval(nusc, cfg, str(results_path), split, str(out), verbose=False)
                summary = evaluator.main(plot_examples=0, render_curves=False)
        except AssertionError as e:
            raise DatasetError(f"{results_path}: the devkit rejected the results on split {split!r}: {e}") from e
        finally:
            log.debug("devkit output:\n%s", captured.getvalue())
        summary = json.loads(json.dumps(summary))  # plain dicts (the devkit's hold defaultdicts)
    return summary
