"""Per-stage wall-clock times of one detector forward: the stages in the order they ran, and their total."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field


@dataclass(frozen=True)
class StageTimings:
    """Milliseconds per named stage (voxelize, voxel_encoder, sparse_encoder, ..., decode), in run order.

    Empty in training (nothing is timed there). `total` is the sum of the stages: the model's own time,
    without the caller's batch assembly or transfers.
    """

    stages: Mapping[str, float] = field(default_factory=dict)

    @property
    def total(self) -> float:
        return float(sum(self.stages.values()))

    def __iter__(self) -> Iterator[tuple[str, float]]:
        return iter(self.stages.items())

    def __bool__(self) -> bool:
        return bool(self.stages)

    def to_dict(self) -> dict[str, float]:
        """JSON form: the stages and a `total` entry."""
        return {**{k: float(v) for k, v in self.stages.items()}, "total": self.total}

    @classmethod
    def from_dict(cls, d: Mapping[str, float]) -> "StageTimings":
        return cls({k: float(v) for k, v in d.items() if k != "total"})
