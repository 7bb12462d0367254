"""Where a checkpoint lives and what its JSON half says, without importing torch.

A checkpoint is `<stem>.safetensors` (weights) + `<stem>.json` (format, config, extra info). A folder
(a zoo variant, a training run) holds its checkpoint as `model.safetensors` + `model.json`. This module
is the one place that rule is written; `checkpoint.py` saves and loads the weights.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lirafusion.config import DetectorConfig
from lirafusion.errors import DataFileError
from lirafusion.files import read_json

CHECKPOINT_FORMAT = "lirafusion-checkpoint"
CHECKPOINT_VERSION = 1
WEIGHTS_SUFFIX = ".safetensors"
META_SUFFIX = ".json"
FOLDER_STEM = "model"


def checkpoint_stem(path: str | Path) -> Path:
    """The stem a stem, a `.safetensors` or `.json` path, or a folder names."""
    p = Path(path)
    if p.is_dir():
        p = p / FOLDER_STEM
    for suffix in (WEIGHTS_SUFFIX, META_SUFFIX):
        if p.name.endswith(suffix):
            return p.with_name(p.name[: -len(suffix)])
    return p


def checkpoint_paths(path: str | Path) -> tuple[Path, Path]:
    """(weights, metadata) paths of the checkpoint `path` names (see `checkpoint_stem`)."""
    stem = checkpoint_stem(path)
    return stem.with_name(stem.name + WEIGHTS_SUFFIX), stem.with_name(stem.name + META_SUFFIX)


def folder_checkpoint(folder: str | Path) -> Path | None:
    """The stem of the checkpoint a folder holds (both files present), else None."""
    weights, meta = checkpoint_paths(Path(folder) / FOLDER_STEM)
    return weights.with_name(FOLDER_STEM) if weights.is_file() and meta.is_file() else None


def checkpoint_label(stem: Path) -> str:
    """A short name of a checkpoint for the app and logs: its folder for `<folder>/model`, else its stem."""
    return stem.parent.name if stem.name == FOLDER_STEM else stem.name


@dataclass(frozen=True)
class CheckpointMeta:
    """The JSON half of a checkpoint."""

    path: Path  # the JSON file
    preset: str
    fusion: str
    gate: str
    classes: tuple[str, ...]
    weights: str  # file name of the weights beside it
    config: DetectorConfig
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "preset": self.preset,
            "fusion": self.fusion,
            "gate": self.gate,
            "classes": list(self.classes),
            "weights": self.weights,
            "config": self.config.to_dict(),
            "extra": self.extra,
        }

    @classmethod
    def for_model(cls, path: Path, config: DetectorConfig, weights: str, extra: dict[str, Any] | None = None) -> "CheckpointMeta":
        return cls(path, config.preset, config.fusion.mode.value, config.fusion.gate.value, tuple(config.classes),
                   weights, config, dict(extra or {}))


def read_checkpoint_meta(path: str | Path) -> CheckpointMeta:
    """The JSON half of a checkpoint, checked for format and config; raises DataFileError naming the file."""
    _, meta = checkpoint_paths(path)
    doc = read_json(meta, "checkpoint JSON", " (a checkpoint is <stem>.safetensors + <stem>.json)")
    if not isinstance(doc, dict) or doc.get("format") != CHECKPOINT_FORMAT:
        raise DataFileError(meta, f"not a lirafusion checkpoint (no \"format\": \"{CHECKPOINT_FORMAT}\")")
    if doc.get("version") != CHECKPOINT_VERSION:
        raise DataFileError(meta, f"checkpoint version {doc.get('version')!r}; this code reads version {CHECKPOINT_VERSION}")
    try:
        config = DetectorConfig.from_dict(doc["config"])
    except (KeyError, ValueError, TypeError) as e:
        raise DataFileError(meta, f"checkpoint config is invalid: {e}") from None
    extra = doc.get("extra") or {}
    if not isinstance(extra, dict):
        raise DataFileError(meta, f"checkpoint \"extra\" must be an object, got {type(extra).__name__}")
    return CheckpointMeta(meta, config.preset, config.fusion.mode.value, config.fusion.gate.value, tuple(config.classes),
                          str(doc.get("weights", checkpoint_paths(path)[0].name)), config, extra)


def read_checkpoint_config(path: str | Path) -> DetectorConfig:
    return read_checkpoint_meta(path).config
