"""Checkpoints: `<stem>.safetensors` (weights) + `<stem>.json` (config, classes, variant, extra info);
where they live and the JSON half are in `checkpoint_files.py`.

Nothing is ever unpickled: weights go through safetensors, everything else is JSON. Loading into
a model of another configuration fails with an error that names the differing config fields or
the missing / unexpected / mis-shaped tensors.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file
from safetensors.torch import save as safetensors_bytes
from torch import nn

from lirafusion.config import DetectorConfig, config_differences
from lirafusion.errors import CheckpointError, DataFileError
from lirafusion.files import WEIGHTS_CAP, atomic_write_bytes, atomic_write_text, check_input
from lirafusion.model.checkpoint_files import (
    CHECKPOINT_FORMAT,
    CheckpointMeta,
    checkpoint_paths,
    read_checkpoint_config,
)
from lirafusion.model.detector import build_detector

log = logging.getLogger(__name__)


def save_checkpoint(path_stem: str | Path, model: nn.Module, config: DetectorConfig, extra: dict[str, Any] | None = None) -> tuple[Path, Path]:
    """Write the weights and the JSON description; returns (weights path, JSON path)."""
    weights, meta = checkpoint_paths(path_stem)
    weights.parent.mkdir(parents=True, exist_ok=True)
    # safetensors refuses shared or strided storage: store contiguous copies.
    state = {k: v.detach().cpu().contiguous().clone() for k, v in model.state_dict().items()}
    doc = CheckpointMeta.for_model(meta, config, weights.name, extra).to_json()
    try:
        text = json.dumps(doc, indent=2, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint extra info must be plain JSON (no NaN, no objects): {e}") from None
    # Both halves go to temporary names first, then replace the old pair: a crash while writing leaves
    # the old checkpoint whole, never new weights under an old description.
    tmp_weights, tmp_meta = weights.with_name(f".{weights.name}.new"), meta.with_name(f".{meta.name}.new")
    try:
        atomic_write_bytes(tmp_weights, safetensors_bytes(state, metadata={"format": CHECKPOINT_FORMAT}))
        atomic_write_text(tmp_meta, text + "\n")
        os.replace(tmp_weights, weights)
        os.replace(tmp_meta, meta)
    finally:
        tmp_weights.unlink(missing_ok=True)
        tmp_meta.unlink(missing_ok=True)
    log.info("saved checkpoint %s (+ %s)", weights, meta.name)
    return weights, meta


def state_dict_mismatches_shapes(own: dict[str, tuple[int, ...]], other: dict[str, tuple[int, ...]]) -> list[str]:
    """Missing, unexpected and mis-shaped tensors between a model's shapes and a checkpoint's."""
    out = [f"missing tensor {k} {own[k]}" for k in own if k not in other]
    out += [f"unexpected tensor {k} {other[k]}" for k in other if k not in own]
    out += [f"tensor {k}: checkpoint shape {other[k]} != model shape {own[k]}"
            for k in own if k in other and other[k] != own[k]]
    return out


def state_dict_mismatches(model: nn.Module, state: dict[str, torch.Tensor]) -> list[str]:
    """Missing, unexpected and mis-shaped tensors between a model and a state dict."""
    return state_dict_mismatches_shapes({k: tuple(v.shape) for k, v in model.state_dict().items()},
                                        {k: tuple(v.shape) for k, v in state.items()})


def _open_error(weights: Path, e: Exception) -> DataFileError:
    if not weights.exists():
        return DataFileError(weights, "checkpoint weights do not exist")
    if not weights.is_file():
        return DataFileError(weights, "checkpoint weights are not a regular file")
    return DataFileError(weights, f"not a readable safetensors file: {e}")


def _check_weights(weights: Path) -> None:
    """safetensors opens (and maps) the path itself: a FIFO would hang it, a device map it. Refused first."""
    check_input(weights, "checkpoint weights", WEIGHTS_CAP)


def _refuse(weights: Path, what: str, problems: list[str]) -> CheckpointError:
    shown = "; ".join(problems[:12]) + (f"; ... {len(problems) - 12} more" if len(problems) > 12 else "")
    return CheckpointError(f"{weights}: {what}: {shown}")


def header_shapes(path: str | Path) -> dict[str, tuple[int, ...]]:
    """Tensor name -> shape from a safetensors header, without reading (or allocating) the tensors."""
    weights, _ = checkpoint_paths(path)
    _check_weights(weights)
    try:
        with safe_open(str(weights), framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as e:
        raise _open_error(weights, e) from None


def nonfinite_tensors(state: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors holding NaN or Inf (a diverged or corrupted model)."""
    return [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]


def load_weights(model: nn.Module, path: str | Path, map_location: str | torch.device = "cpu") -> None:
    """Load a checkpoint's tensors into an existing model; any mismatch raises CheckpointError naming it."""
    weights, _ = checkpoint_paths(path)
    _check_weights(weights)
    try:
        state = load_file(str(weights), device=str(map_location))
    except (SafetensorError, OSError, ValueError) as e:
        raise _open_error(weights, e) from None
    problems = state_dict_mismatches(model, state)
    if problems:
        raise _refuse(weights, "checkpoint does not fit the model", problems)
    bad = nonfinite_tensors(state)
    if bad:
        raise _refuse(weights, "checkpoint weights hold NaN/Inf values", bad)
    model.load_state_dict(state, strict=True)


def load_checkpoint(
    path: str | Path, expected_config: DetectorConfig | None = None, map_location: str | torch.device = "cpu"
):
    """Build the checkpoint's detector and load its weights -> (model in eval mode, config).

    With `expected_config`, a checkpoint of any other configuration is refused, naming the fields.
    The tensor shapes in the weights' header are checked against the config before the model is built.
    """
    config = read_checkpoint_config(path)
    weights, meta = checkpoint_paths(path)
    if expected_config is not None:
        diffs = config_differences(config, expected_config)
        if diffs:
            raise ValueError(f"{meta}: checkpoint config differs from the expected one: " + "; ".join(diffs))
    shapes = header_shapes(path)
    # The meta device gives the config's tensor shapes without allocating them.
    with torch.device("meta"):
        expected = build_detector(config).state_dict()
    problems = state_dict_mismatches_shapes({k: tuple(v.shape) for k, v in expected.items()}, shapes)
    if problems:
        raise _refuse(weights, f"checkpoint weights do not fit the config in {meta.name}", problems)
    model = build_detector(config)
    load_weights(model, path, map_location)
    model.to(map_location).eval()
    return model, config
