"""Spread over training seeds, and when it lets the report claim an ordering (issue "a zoo worth toggling").

A zoo variant trained with several seeds gives one value per seed of every metric; `Spread` is their mean
and sample standard deviation. An ordering claim "a > b" is only made when the two are separable: both have
at least two seeds and their means differ by more than the combined spread, std_a + std_b (`separable`).
That sum is deliberately blunt: with the three or so seeds a zoo affords, a t-test's p-value would pretend a
precision the spread estimate does not have, and std_a + std_b is never smaller than the std of the
difference of two independent means. `claim` phrases one such check as a sentence for the report.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Iterable
from dataclasses import dataclass
from enum import Enum


@dataclass(frozen=True)
class Spread:
    """Per-seed values of one metric: their mean, sample std (ddof=1; None with one seed) and count."""

    values: tuple[float, ...]

    def __post_init__(self) -> None:
        if not self.values:
            raise ValueError("a spread needs at least one value")
        if not all(math.isfinite(v) for v in self.values):
            raise ValueError(f"a spread's values must be finite, got {self.values}")

    @classmethod
    def of(cls, values: Iterable[float | None]) -> Spread | None:
        """The spread of the values that are there (None, NaN and inf skipped: a seed without that metric);
        None when no value is."""
        kept = tuple(float(v) for v in values if v is not None and math.isfinite(float(v)))
        return cls(kept) if kept else None

    @property
    def n(self) -> int:
        return len(self.values)

    @property
    def mean(self) -> float:
        return statistics.fmean(self.values)

    @property
    def std(self) -> float | None:
        return statistics.stdev(self.values) if self.n >= 2 else None

    def minus(self, other: Spread) -> Spread:
        """Per-seed differences, pairing seed i of this with seed i of `other` (the same checkpoints: e.g. a
        model's rain metric minus its clear metric); both need the same number of values."""
        if self.n != other.n:
            raise ValueError(f"paired differences need as many values on both sides ({self.n} vs {other.n})")
        return Spread(tuple(a - b for a, b in zip(self.values, other.values)))


def combined_spread(a: Spread, b: Spread) -> float | None:
    """std_a + std_b, the yardstick `separable` measures a difference of means with; None unless both have
    two or more seeds."""
    return None if a.std is None or b.std is None else a.std + b.std


def separable(a: Spread, b: Spread, margin: float = 0.0) -> bool:
    """Whether the seeds tell a and b apart: both have >= 2 seeds and |mean_a - mean_b - margin| exceeds the
    combined spread std_a + std_b (`margin`: the difference a claim is about, 0 for a plain ordering)."""
    c = combined_spread(a, b)
    return c is not None and abs(a.mean - b.mean - margin) > c


class Verdict(Enum):
    HOLDS = "holds"
    REVERSED = "reversed"  # separable, the other way round
    NOT_SEPARABLE = "not separable"
    ONE_SEED = "one seed"
    MISSING = "missing"


@dataclass(frozen=True)
class Claim:
    verdict: Verdict
    sentence: str


def claim(a_name: str, b_name: str, a: Spread | None, b: Spread | None, unit: str = "NDS points",
          scale: float = 100.0, digits: int = 2, margin: float = 0.0, missing: str = "not trained") -> Claim:
    """The claim "a > b" (or "a > b by at least `margin`", in the values' units) checked with `separable`,
    as a sentence in `unit`s after `scale`:

        full_cs > middle_cs: +1.20 ± 0.80 NDS points (holds)
        full_cs > middle_cs: +0.30 ± 0.90 NDS points, not separable here (difference 0.30 ≤ combined spread 0.90)
        full_cs > middle_cs: +0.30 NDS points, not separable here (1 seed)

    ± is the combined spread std_a + std_b. `missing` says why a side without values has none."""
    title = f"{a_name} > {b_name}" + (f" by ≥ {scale * margin:.{digits}f} {unit}" if margin else "")
    absent = [name for name, s in ((a_name, a), (b_name, b)) if s is None]
    if absent:
        return Claim(Verdict.MISSING, f"{title}: {missing} ({', '.join(absent)})")
    assert a is not None and b is not None
    diff = scale * (a.mean - b.mean)
    c = combined_spread(a, b)
    if c is None:
        return Claim(Verdict.ONE_SEED, f"{title}: {diff:+.{digits}f} {unit}, not separable here (1 seed)")
    c *= scale
    stated = f"{title}: {diff:+.{digits}f} ± {c:.{digits}f} {unit}"
    m = scale * margin
    excess = diff - m  # what the claim is about: the difference beyond the margin
    what = "difference" if not margin else f"difference − {m:.{digits}f} ="
    # With a margin the verdict asks for the excess over it to clear the spread; the weaker reading (the
    # difference reaches the margin and is itself separable from none, issue 23's must-show test) is said too.
    plain = "" if not margin else (
        f"; the difference itself is {'≥' if diff >= m else '<'} {m:.{digits}f} and "
        + (f"separable from none ({abs(diff):.{digits}f} > {c:.{digits}f})" if abs(diff) > c
           else f"not separable from none ({abs(diff):.{digits}f} ≤ {c:.{digits}f})"))
    if separable(a, b, margin):
        if excess > 0:
            return Claim(Verdict.HOLDS, f"{stated} (holds)")
        return Claim(Verdict.REVERSED, f"{stated}, does not hold: separably the other way "
                                       f"({what} {excess:+.{digits}f}, combined spread {c:.{digits}f}{plain})")
    return Claim(Verdict.NOT_SEPARABLE, f"{stated}, not separable here ({what} {abs(excess):.{digits}f} ≤ combined "
                                        f"spread {c:.{digits}f}{plain})")


def format_spread(s: Spread | None, scale: float = 100.0, digits: int = 2, count: bool = True) -> str:
    """A table cell: "41.23 ± 0.45" (mean ± sample std after `scale`: 100 for the paper's percent), one seed
    "41.23 (1 seed)" (just "41.23" with count=False, where the row shows its seed count), none "-"."""
    if s is None:
        return "-"
    mean = f"{scale * s.mean:.{digits}f}"
    if s.std is None:
        return f"{mean} (1 seed)" if count else mean
    return f"{mean} ± {scale * s.std:.{digits}f}"


def format_gain(a: Spread | None, b: Spread | None, scale: float = 100.0, digits: int = 2) -> str:
    """a's gain over b: "+1.20 ± 0.80" (the mean difference ± the combined spread std_a + std_b), "+1.20"
    while either has one seed, "-" while either has no value."""
    if a is None or b is None:
        return "-"
    diff = f"{scale * (a.mean - b.mean):+.{digits}f}"
    c = combined_spread(a, b)
    return diff if c is None else f"{diff} ± {scale * c:.{digits}f}"
