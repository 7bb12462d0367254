"""Bicycle racks: the devkit drops bicycle and motorcycle boxes whose centre lies inside one.

Racks are `static_object.bicycle_rack` sample annotations (not a detection class). Real nuScenes
has them; a simulated drive has them only if its writer annotated racks. Without racks the
filter keeps every bike, which is what the devkit does on a sample with no rack either.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from lirafusion.errors import DatasetError
from lirafusion.files import TABLE_CAP, read_json
from lirafusion.geometry import quaternion_to_matrix

RACK_CATEGORY = "static_object.bicycle_rack"
# loaders.py filter_eval_boxes: only these classes are tested against racks.
RACK_FILTERED_CLASSES: tuple[str, ...] = ("bicycle", "motorcycle")


@dataclass
class RackBoxes:
    """The racks of one sample, global frame, nuScenes conventions (size w l h, rotation w x y z)."""

    translation: np.ndarray  # (R, 3)
    size: np.ndarray  # (R, 3)
    rotation: np.ndarray  # (R, 4)

    def __post_init__(self) -> None:
        self.translation = np.asarray(self.translation, dtype=np.float64).reshape(-1, 3)
        self.size = np.asarray(self.size, dtype=np.float64).reshape(-1, 3)
        self.rotation = np.asarray(self.rotation, dtype=np.float64).reshape(-1, 4)

    def __len__(self) -> int:
        return len(self.translation)


@dataclass
class RackTable:
    """Racks of many samples: one row per rack, `sample` indexes the owning set's sample list."""

    sample: np.ndarray  # (R,) int64
    translation: np.ndarray  # (R, 3)
    size: np.ndarray  # (R, 3) w l h
    rotation: np.ndarray  # (R, 4) w x y z

    def __len__(self) -> int:
        return len(self.sample)

    @classmethod
    def empty(cls) -> "RackTable":
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))

    @classmethod
    def from_mapping(cls, racks: Mapping[str, RackBoxes] | None, tokens: Sequence[str]) -> "RackTable":
        """Racks keyed by sample token -> rows for the samples in `tokens` (others are ignored)."""
        if not racks:
            return cls.empty()
        index = {t: i for i, t in enumerate(tokens)}
        parts = [(index[t], r) for t, r in racks.items() if t in index and len(r)]
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([np.full(len(r), i, np.int64) for i, r in parts]),
            np.concatenate([r.translation for _, r in parts]),
            np.concatenate([r.size for _, r in parts]),
            np.concatenate([r.rotation for _, r in parts]),
        )

    def select_samples(self, keep: np.ndarray, new_index: np.ndarray) -> "RackTable":
        """Rows of the kept samples (`keep` (S,) bool), sample indices renumbered by `new_index` (S,)."""
        m = keep[self.sample]
        return RackTable(new_index[self.sample[m]], self.translation[m], self.size[m], self.rotation[m])


def centres_in_racks(sample: np.ndarray, xyz: np.ndarray, racks: RackTable) -> np.ndarray:
    """(N,) bool: whether each point (a box centre, global) lies inside a rack of its own sample.

    The devkit's `points_in_box` test: project onto the rack's edges from one corner, closed
    intervals, the rack's full 3D rotation.
    """
    out = np.zeros(len(sample), dtype=bool)
    if not len(racks) or not len(sample):
        return out
    # Pairs (point, rack of the same sample) without a per-point loop: sort racks by sample, then
    # repeat each point over its sample's run of racks.
    order = np.argsort(racks.sample, kind="stable")
    rs = racks.sample[order]
    start = np.searchsorted(rs, sample, side="left")
    count = np.searchsorted(rs, sample, side="right") - start
    if not count.any():
        return out
    point = np.repeat(np.arange(len(sample)), count)
    offset = np.arange(len(point)) - np.repeat(np.cumsum(count) - count, count)
    rack = order[np.repeat(start, count) + offset]

    rot = quaternion_to_matrix(racks.rotation[rack])  # (K, 3, 3)
    w, l, h = racks.size[rack, 0], racks.size[rack, 1], racks.size[rack, 2]
    # Corner 0 of a devkit Box is (+l/2, +w/2, +h/2) in the box frame; its three edges run to -l, -w, -h.
    half = np.stack([l / 2, w / 2, h / 2], axis=1)
    p1 = np.einsum("kij,kj->ki", rot, half) + racks.translation[rack]
    v = xyz[point] - p1
    inside = np.ones(len(point), dtype=bool)
    for axis, extent in enumerate((l, w, h)):
        edge = -rot[:, :, axis] * extent[:, None]  # (K, 3)
        proj = np.einsum("ki,ki->k", edge, v)
        inside &= (proj >= 0) & (proj <= np.einsum("ki,ki->k", edge, edge))
    np.logical_or.at(out, point[inside], True)
    return out


def racks_from_tables(dataroot: str | Path, version: str) -> dict[str, RackBoxes]:
    """Bicycle racks per sample token, read straight from a dataset's JSON tables (no NuScenes object)."""
    folder = Path(dataroot) / version
    tables = {}
    for name in ("category", "instance", "sample_annotation"):
        tables[name] = read_json(folder / f"{name}.json", "nuScenes table",
                                 f"; is {folder} a nuScenes version folder?", cap=TABLE_CAP)
    try:
        rack_cats = {c["token"] for c in tables["category"] if c["name"] == RACK_CATEGORY}
        rack_instances = {i["token"] for i in tables["instance"] if i["category_token"] in rack_cats}
        rows = [a for a in tables["sample_annotation"] if a["instance_token"] in rack_instances]
    except (KeyError, TypeError) as e:
        raise DatasetError(f"{folder}: category/instance/sample_annotation tables lack a field: {e}") from None
    by_sample: dict[str, list[dict]] = {}
    for a in rows:
        by_sample.setdefault(a["sample_token"], []).append(a)
    return {
        tok: RackBoxes([a["translation"] for a in anns], [a["size"] for a in anns], [a["rotation"] for a in anns])
        for tok, anns in by_sample.items()
    }
