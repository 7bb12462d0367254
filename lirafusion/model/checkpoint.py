"""Checkpoints: `<stem>.safetensors` (weights) + `<stem>.json` (config, classes, variant, extra info);
where they live and the JSON half are in `checkpoint_files.py`.

Nothing is ever unpickled: weights go through safetensors, everything else is JSON. Loading into
a model of another configuration fails with an error that names the differing config fields or
the missing / unexpected / mis-shaped tensors.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from lirafusion.config import DetectorConfig, config_differences
from lirafusion.errors import DataFileError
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
    save_file(state, str(weights), metadata={"format": CHECKPOINT_FORMAT})
    doc = CheckpointMeta.for_model(meta, config, weights.name, extra).to_json()
    try:
        text = json.dumps(doc, indent=2, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ValueError(f"checkpoint extra info must be plain JSON (no NaN, no objects): {e}") from None
    meta.write_text(text + "\n")
    log.info("saved checkpoint %s (+ %s)", weights, meta.name)
    return weights, meta


def state_dict_mismatches(model: nn.Module, state: dict[str, torch.Tensor]) -> list[str]:
    """Missing, unexpected and mis-shaped tensors between a model and a state dict."""
    own = model.state_dict()
    out = [f"missing tensor {k} {tuple(own[k].shape)}" for k in own if k not in state]
    out += [f"unexpected tensor {k} {tuple(state[k].shape)}" for k in state if k not in own]
    out += [
        f"tensor {k}: checkpoint shape {tuple(state[k].shape)} != model shape {tuple(own[k].shape)}"
        for k in own if k in state and state[k].shape != own[k].shape
    ]
    return out


def load_weights(model: nn.Module, path: str | Path, map_location: str | torch.device = "cpu") -> None:
    """Load a checkpoint's tensors into an existing model; any mismatch raises ValueError naming it."""
    weights, _ = checkpoint_paths(path)
    try:
        state = load_file(str(weights), device=str(map_location))
    except FileNotFoundError:
        raise DataFileError(weights, "checkpoint weights do not exist") from None
    except (SafetensorError, OSError, ValueError) as e:
        raise DataFileError(weights, f"not a readable safetensors file: {e}") from None
    problems = state_dict_mismatches(model, state)
    if problems:
        shown = "; ".join(problems[:12]) + (f"; ... {len(problems) - 12} more" if len(problems) > 12 else "")
        raise ValueError(f"{weights}: checkpoint does not fit the model: {shown}")
    model.load_state_dict(state, strict=True)


def load_checkpoint(
    path: str | Path, expected_config: DetectorConfig | None = None, map_location: str | torch.device = "cpu"
):
    """Build the checkpoint's detector and load its weights -> (model in eval mode, config).

    With `expected_config`, a checkpoint of any other configuration is refused, naming the fields.
    """
    config = read_checkpoint_config(path)
    _, meta = checkpoint_paths(path)
    if expected_config is not None:
        diffs = config_differences(config, expected_config)
        if diffs:
            raise ValueError(f"{meta}: checkpoint config differs from the expected one: " + "; ".join(diffs))
    model = build_detector(config)
    load_weights(model, path, map_location)
    model.to(map_location).eval()
    return model, config
