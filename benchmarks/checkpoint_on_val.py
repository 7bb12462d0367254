"""What the val-split diagnoses (heading_errors.py, velocity_errors.py) start from: a checkpoint loaded, its
dataset's frames read with the checkpoint's inputs, and the evaluation split's keyframe tokens."""

from __future__ import annotations

from pathlib import Path


def checkpoint_on_val(checkpoint: Path, dataroot: Path | None, version: str | None, threads: int,
                      max_frames: int | None = None):
    """(model, config, frames, tokens, dataroot): the first `max_frames` (None: all) eval-split keyframes of
    `dataroot` (None: the simulator's bench data), torch on `threads` threads."""
    import torch

    from commands.args import resolve_dataset
    from lirafusion.data.nuscenes_frames import NuScenesFrames
    from lirafusion.eval.official import eval_split_for
    from lirafusion.model.checkpoint import load_checkpoint
    from lirafusion.model.checkpoint_files import checkpoint_stem

    torch.set_num_threads(threads)
    model, config = load_checkpoint(checkpoint_stem(checkpoint))
    dataroot, version = resolve_dataset(dataroot, version, "bench")
    frames = NuScenesFrames.for_inputs(dataroot, version, config.input)
    tokens = frames.sample_tokens(frames.split_scene_names(eval_split_for(version)))[:max_frames]
    return model, config, frames, tokens, dataroot
