"""A model's validation result: the one record training's validation, `zoo.publish`, `eval --checkpoint`
and the report read and write (`val_metrics.json`, the entries of a run's `metrics.json`). Torch-free."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lirafusion.errors import DataFileError
from lirafusion.files import atomic_write_json, read_json


@dataclass(frozen=True)
class ValidationResult:
    """Headline numbers, the full metrics (DetectionMetrics.to_dict()), and where in training they were taken.

    `threads` is part of the result: GEMM sums, and so the last digits, depend on the torch thread count
    (None in results written before it was recorded).
    """

    mean_ap: float | None  # None where undefined (as in DetectionMetrics.to_dict())
    nd_score: float | None
    metrics: dict[str, Any] = field(repr=False)
    threads: int | None = None
    epoch: int | None = None
    step: int | None = None

    @property
    def per_class_ap(self) -> dict[str, float]:
        return dict(self.metrics["mean_dist_aps"])

    @property
    def classes(self) -> tuple[str, ...]:
        """The classes mAP and NDS average over: the model's (`DetectionConfig.for_classes`). Results written
        before the metrics named them (the committed zoo's) scored every class they list APs for."""
        return tuple(self.metrics.get("classes") or self.metrics["mean_dist_aps"])

    def at(self, epoch: int, step: int) -> "ValidationResult":
        return ValidationResult(self.mean_ap, self.nd_score, self.metrics, self.threads, epoch, step)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        if self.epoch is not None:
            out["epoch"] = self.epoch
        if self.step is not None:
            out["step"] = self.step
        out.update({"mAP": self.mean_ap, "NDS": self.nd_score})
        if self.threads is not None:
            out["threads"] = self.threads
        out["metrics"] = self.metrics
        return out

    @classmethod
    def from_json(cls, d: dict[str, Any], where: str | Path = "validation result") -> "ValidationResult":
        try:
            return cls(d["mAP"], d["NDS"], dict(d["metrics"]), d.get("threads"), d.get("epoch"), d.get("step"))
        except (KeyError, TypeError, ValueError) as e:
            raise DataFileError(Path(where), f"not a validation result ({type(e).__name__}: {e})") from None

    @classmethod
    def read(cls, path: str | Path) -> "ValidationResult":
        return cls.from_json(read_json(path, "validation result"), path)

    def write(self, path: str | Path) -> None:
        atomic_write_json(path, self.to_json(), indent=2)


def read_history(path: str | Path) -> list[ValidationResult]:
    return [ValidationResult.from_json(d, path) for d in read_json(path, "validation history")]


def write_history(path: str | Path, history: list[ValidationResult]) -> None:
    atomic_write_json(path, [r.to_json() for r in history], indent=2)


def data_difference(ours: dict, committed: dict) -> str | None:
    """Why two metrics dicts were computed on different data (sample count, GT boxes per class), or None.

    Metrics of different datasets must not be compared: a "largest difference" between them means nothing.
    """
    if ours.get("num_samples") != committed.get("num_samples"):
        return f"{committed.get('num_samples')} samples there, {ours.get('num_samples')} here"
    a, b = ours.get("num_gt") or {}, committed.get("num_gt") or {}
    differ = [f"{c} {b.get(c)} vs {a.get(c)}" for c in sorted(set(a) | set(b)) if a.get(c) != b.get(c)]
    return f"GT boxes differ ({', '.join(differ)})" if differ else None


def max_difference(ours: dict, official: dict) -> float:
    """Largest absolute difference over the headline, per-class AP and TP numbers of two metrics dicts
    (DetectionMetrics.to_dict() or the devkit's summary); NaN pairs agree. Both must score the same classes."""
    if set(ours["label_aps"]) != set(official["label_aps"]):
        raise ValueError(f"cannot compare metrics over different classes: {sorted(ours['label_aps'])} vs "
                         f"{sorted(official['label_aps'])}")
    pairs = [(ours["mean_ap"], official["mean_ap"]), (ours["nd_score"], official["nd_score"])]
    for c, d in official["label_aps"].items():
        pairs += [(ours["label_aps"][c][str(float(t))], v) for t, v in d.items()]
    for c, d in official["label_tp_errors"].items():
        pairs += [(ours["label_tp_errors"][c][m], v) for m, v in d.items()]
    worst = 0.0
    for a, b in pairs:
        a = math.nan if a is None else a
        b = math.nan if b is None else b
        if math.isnan(a) and math.isnan(b):
            continue
        worst = max(worst, abs(a - b)) if not (math.isnan(a) or math.isnan(b)) else math.inf
    return worst


def strict_json(x):
    """NaN -> null throughout (the devkit's summary holds NaN for undefined cone/barrier errors)."""
    if isinstance(x, dict):
        return {k: strict_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [strict_json(v) for v in x]
    if isinstance(x, float) and math.isnan(x):
        return None
    return x
