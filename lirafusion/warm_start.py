"""`train --init-from`: start a model from another run's weights (docs/design.md §1 "Budgeted protocol").

The budgeted protocol pretrains `lo` and fine-tunes every other variant from it. A tensor is copied
when the source has one of the same name and shape. A layer that gains inputs keeps the source's
weights for the inputs it had and starts the new ones at zero, so the new inputs add nothing at first:
the radar columns of the first sparse conv in early fusion (the joint voxel features are
`xyz | LiDAR | radar`, radar last) and the radar half of a fused map (`cat(LiDAR, radar)`, radar
last). Every other tensor keeps the initialisation a fresh run of the same seed gives it.

Weights come from a checkpoint (safetensors + JSON) or, for a run still in progress, from its
`state.pt` read with `torch.load(weights_only=True)`: nothing is unpickled.
"""

from __future__ import annotations

import logging
import pickle
from dataclasses import dataclass
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file
from torch import nn

from lirafusion.config import DetectorConfig
from lirafusion.errors import CheckpointError, DataFileError, RunFolderError
from lirafusion.files import STATE_CAP, WEIGHTS_CAP, check_input, read_json
from lirafusion.model.checkpoint import nonfinite_tensors
from lirafusion.model.checkpoint_files import checkpoint_paths, folder_checkpoint, read_checkpoint_config
from lirafusion.run_files import RUN_CONFIG, STATE_FILE

log = logging.getLogger(__name__)

# The input dimension of every weight this applies to: Conv2d / Linear / SparseConv3d are all (out, in, ...).
INPUT_DIM = 1


@dataclass(frozen=True)
class WarmStart:
    """What `warm_start` did, tensor by tensor (the training log lists it)."""

    source: Path
    source_preset: str
    copied: tuple[str, ...]
    padded: tuple[str, ...]  # "name (in a -> b)": the source's inputs copied, the new inputs zero
    new: tuple[str, ...]  # no tensor of that name, or one of another shape: fresh initialisation
    unused: tuple[str, ...]  # source tensors the model has no place for (e.g. the old head)
    rescaled: tuple[str, ...] = ()  # copied tensors divided by a changed input scale (`_rescale_stem`)

    def to_json(self) -> dict:
        out = {"source": str(self.source), "source_preset": self.source_preset, "copied": len(self.copied),
               "padded": list(self.padded), "new": list(self.new), "unused": len(self.unused)}
        return {**out, "rescaled": list(self.rescaled)} if self.rescaled else out

    def log_lines(self) -> list[str]:
        lines = [f"init-from {self.source} ({self.source_preset}): {len(self.copied)} tensors copied, "
                 f"{len(self.padded)} zero-padded, {len(self.new)} new, {len(self.unused)} source tensors unused"]
        lines += [f"  zero-padded {p}" for p in self.padded]
        lines += [f"  rescaled {r}" for r in self.rescaled]
        lines += [f"  new {n}" for n in self.new]
        lines += [f"  unused {u}" for u in self.unused]
        return lines


def _state_weights(path: Path) -> dict[str, torch.Tensor]:
    check_input(path, "--init-from training state", STATE_CAP)  # a regular file within its cap, before torch reads it
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError, OSError) as e:
        raise RunFolderError(f"--init-from {path}: not a training state this code wrote ({type(e).__name__})") from None
    model = state.get("model") if isinstance(state, dict) else None
    if not isinstance(model, dict) or not all(isinstance(v, torch.Tensor) for v in model.values()):
        raise RunFolderError(f"--init-from {path}: not a training state this code wrote (no model tensors)")
    return model


def check_source(path: str | Path, config: DetectorConfig) -> None:
    """Refuse, from its config alone (no tensor read), a source that cannot warm-start `config`: missing,
    unreadable, or of another preset (`train` calls it before any work)."""
    _check_preset(path, source_config(path), config)


def _check_preset(path: str | Path, source: DetectorConfig, config: DetectorConfig) -> None:
    if source.preset != config.preset:
        raise CheckpointError(f"--init-from {path}: trained at preset {source.preset}, this run is "
                              f"{config.preset}; the grids and channel widths differ")


def source_config(path: str | Path) -> DetectorConfig:
    """The detector config of a checkpoint, a run folder's checkpoint, or a run folder's `train_config.json`."""
    path = Path(path)
    stem = folder_checkpoint(path) if path.is_dir() else path
    if stem is not None:
        return read_checkpoint_config(stem)
    return _run_config(path)


def _run_config(path: Path) -> DetectorConfig:
    state, run_config = path / STATE_FILE, path / RUN_CONFIG
    if not state.is_file() or not run_config.is_file():
        raise RunFolderError(f"--init-from {path}: a run folder holds model.safetensors + model.json, or "
                             f"{STATE_FILE} + {RUN_CONFIG}; this one has neither")
    doc = read_json(run_config, "run config")
    try:
        return DetectorConfig.from_dict(doc["detector"])
    except (KeyError, TypeError, ValueError) as e:
        raise DataFileError(run_config, f"--init-from: no usable detector config: {e}") from None


def source_weights(path: str | Path) -> tuple[dict[str, torch.Tensor], DetectorConfig, Path]:
    """(tensors, config, the file they came from) of a checkpoint, a run folder's checkpoint, or, for a
    run folder without one yet, its latest `state.pt` and the config in its `train_config.json`."""
    path = Path(path)
    stem = folder_checkpoint(path) if path.is_dir() else path
    if stem is not None:
        weights, _ = checkpoint_paths(stem)
        if not weights.is_file():
            raise DataFileError(weights, "--init-from: no checkpoint weights here (a checkpoint is "
                                         "<stem>.safetensors + <stem>.json, or a run folder)")
        config = read_checkpoint_config(stem)
        check_input(weights, "--init-from checkpoint weights", WEIGHTS_CAP)  # a regular file within its cap
        try:
            tensors = load_file(str(weights))
        except (SafetensorError, OSError, ValueError) as e:
            raise DataFileError(weights, f"--init-from: not a readable safetensors file: {e}") from None
        return tensors, config, weights
    config = _run_config(path)
    return _state_weights(path / STATE_FILE), config, path / STATE_FILE


def _padded_into(own: torch.Tensor, src: torch.Tensor) -> bool:
    """Whether `src` is `own` with fewer inputs: same shape except a smaller input dimension."""
    if own.ndim < 2 or own.ndim != src.ndim or own.dtype != src.dtype:
        return False
    same = all(a == b for d, (a, b) in enumerate(zip(own.shape, src.shape)) if d != INPUT_DIM)
    return same and src.shape[INPUT_DIM] < own.shape[INPUT_DIM]


# The sparse encoder's first conv: the one tensor that reads the voxel features (x y z intensity dt first).
STEM_WEIGHT = "sparse_encoder.conv_input.0.weight"


def _rescale_stem(own: dict[str, torch.Tensor], trained: DetectorConfig, config: DetectorConfig,
                  filled: set[str]) -> list[str]:
    """Where the source fed its voxel features at another scale (`LidarStreamConfig.feature_scale`), divide the
    copied stem weights of those inputs by the ratio, so the first forward is the source's (in place); the
    lines to log. `filled`: the tensors copied or padded from the source. What changes is how fast Adam moves
    each input's contribution: ~lr x the input's scale."""
    ratio = [a / b for a, b in zip(trained.lidar.feature_scale, config.lidar.feature_scale)]
    if all(r == 1.0 for r in ratio) or STEM_WEIGHT not in filled:
        return []
    w = own[STEM_WEIGHT]
    w.narrow(INPUT_DIM, 0, len(ratio)).mul_(torch.tensor(ratio, dtype=w.dtype).view(1, -1, *([1] * (w.ndim - 2))))
    return [f"{STEM_WEIGHT} (inputs x y z intensity dt rescaled by the feature scales' ratio "
            f"{', '.join(f'{r:g}' for r in ratio)})"]


@torch.no_grad()
def warm_start(model: nn.Module, config: DetectorConfig, source: str | Path) -> WarmStart:
    """Copy the source's matching tensors into `model` (in place); see the module docstring."""
    tensors, trained, origin = source_weights(source)
    _check_preset(source, trained, config)
    bad = nonfinite_tensors(tensors)
    if bad:
        raise CheckpointError(f"--init-from {origin}: weights hold NaN/Inf values: {', '.join(bad[:6])}")
    copied, padded, new = [], [], []
    filled: set[str] = set()  # the names copied or padded (`padded` holds them with their shapes)
    own = model.state_dict()
    for name, tensor in own.items():
        src = tensors.get(name)
        if src is not None and src.shape == tensor.shape and src.dtype == tensor.dtype:
            tensor.copy_(src)
            copied.append(name)
            filled.add(name)
        elif src is not None and _padded_into(tensor, src):
            tensor.zero_()
            tensor.narrow(INPUT_DIM, 0, src.shape[INPUT_DIM]).copy_(src)
            padded.append(f"{name} (in {src.shape[INPUT_DIM]} -> {tensor.shape[INPUT_DIM]})")
            filled.add(name)
        else:
            new.append(name if src is None else f"{name} {tuple(src.shape)} -> {tuple(tensor.shape)}")
    unused = tuple(sorted(set(tensors) - set(own)))
    rescaled = _rescale_stem(own, trained, config, filled)
    result = WarmStart(origin, trained.preset, tuple(copied), tuple(padded), tuple(new), unused, tuple(rescaled))
    for line in result.log_lines():
        log.info("%s", line)
    return result
