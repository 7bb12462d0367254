"""Inference arithmetic the command lines and the app offer, without importing torch (so building a
parser stays fast). `lirafusion.model.detector.apply_precision` puts a model in one of these modes."""

from __future__ import annotations

from enum import Enum


class Precision(str, Enum):
    """Inference arithmetic: BF16 runs the sparse encoder's features in bf16 and the dense 2D part under
    bf16 autocast (voxelization, the voxel encoder and decoding stay fp32). Needs AMX (or a GPU) to pay off."""

    FP32 = "fp32"
    BF16 = "bf16"


# A choice on a command line: a Precision, or `auto` (bf16 where the hardware does it natively).
AUTO = "auto"
PRECISION_CHOICES = (Precision.FP32.value, Precision.BF16.value, AUTO)


def check_precision_choice(choice: str) -> str:
    if choice not in PRECISION_CHOICES:
        raise ValueError(f"precision must be one of {', '.join(PRECISION_CHOICES)}, got {choice!r}")
    return choice
