"""Spread over training seeds and the ordering rule the report's "What the seeds say" applies
(lirafusion/eval/seed_stats.py): mean and sample std, separable or not, one seed, the sentences and cells."""

from __future__ import annotations

import math
import statistics

import pytest

from lirafusion.eval.seed_stats import (
    Spread,
    Verdict,
    claim,
    combined_spread,
    format_gain,
    format_spread,
    separable,
)


def test_spread_is_the_mean_and_sample_std_of_the_seeds():
    s = Spread.of([0.40, 0.42, 0.44])
    assert s.n == 3 and s.values == (0.40, 0.42, 0.44)
    assert s.mean == pytest.approx(0.42)
    assert s.std == pytest.approx(0.02)  # ddof = 1: sqrt((0.02² + 0 + 0.02²) / 2)
    assert s.std == pytest.approx(statistics.stdev([0.40, 0.42, 0.44]))
    one = Spread.of([0.5])
    assert one.n == 1 and one.mean == 0.5 and one.std is None


def test_spread_skips_seeds_without_the_value_and_refuses_none():
    s = Spread.of([0.3, None, math.nan, 0.5])
    assert s.values == (0.3, 0.5) and s.mean == pytest.approx(0.4)
    assert Spread.of([]) is None and Spread.of([None, math.nan]) is None
    with pytest.raises(ValueError):
        Spread(())
    with pytest.raises(ValueError):
        Spread((0.1, math.inf))


def test_paired_differences_keep_the_seed_order():
    rain, clear = Spread.of([0.30, 0.32, 0.31]), Spread.of([0.28, 0.29, 0.31])
    d = rain.minus(clear)
    assert d.values == pytest.approx((0.02, 0.03, 0.0))
    with pytest.raises(ValueError):
        rain.minus(Spread.of([0.1]))


def test_separable_needs_two_seeds_each_and_a_gap_wider_than_std_a_plus_std_b():
    a = Spread.of([0.40, 0.42, 0.44])  # std 0.02
    far = Spread.of([0.50, 0.51, 0.52])  # std 0.01; gap 0.09 > 0.03
    near = Spread.of([0.43, 0.44, 0.45])  # std 0.01; gap 0.02 <= 0.03
    assert combined_spread(a, far) == pytest.approx(0.03)
    assert separable(a, far) and separable(far, a)  # symmetric: the direction is the claim's business
    assert not separable(a, near) and not separable(near, a)
    assert not separable(Spread.of([0.1]), Spread.of([0.9, 0.91]))  # one seed: never
    assert combined_spread(Spread.of([0.1]), far) is None
    # With a margin the gap beyond it is what must exceed the combined spread.
    assert separable(far, a, margin=0.05) and not separable(far, a, margin=0.07)


def test_claim_sentences_for_each_verdict():
    full = Spread.of([0.350, 0.360, 0.340])  # std 0.01
    middle = Spread.of([0.330, 0.335, 0.325])  # std 0.005
    c = claim("full_cs", "middle_cs", full, middle)
    assert c.verdict is Verdict.HOLDS
    assert c.sentence == "full_cs > middle_cs: +2.00 ± 1.50 NDS points (holds)"
    close = Spread.of([0.345, 0.350, 0.340])
    c = claim("full_cs", "middle_cs", full, close)
    assert c.verdict is Verdict.NOT_SEPARABLE
    assert c.sentence == ("full_cs > middle_cs: +0.50 ± 1.50 NDS points, not separable here "
                          "(difference 0.50 ≤ combined spread 1.50)")
    c = claim("middle_cs", "full_cs", middle, full)
    assert c.verdict is Verdict.REVERSED and "does not hold" in c.sentence and "(holds)" not in c.sentence
    c = claim("full_cs", "middle_cs", Spread.of([0.36]), middle, unit="mAP points")
    assert c.verdict is Verdict.ONE_SEED
    assert c.sentence == "full_cs > middle_cs: +3.00 mAP points, not separable here (1 seed)"
    c = claim("full_cs", "middle_cs", full, None)
    assert c.verdict is Verdict.MISSING and c.sentence == "full_cs > middle_cs: not trained (middle_cs)"


def test_claim_with_a_margin_is_about_the_gap_beyond_it():
    full = Spread.of([0.350, 0.360, 0.340])
    lo = Spread.of([0.300, 0.305, 0.295])  # gap 5 points, combined spread 1.5
    assert claim("full_cs", "lo", full, lo, margin=0.02).verdict is Verdict.HOLDS
    c = claim("full_cs", "lo", full, lo, margin=0.045)
    assert c.verdict is Verdict.NOT_SEPARABLE and c.sentence.startswith("full_cs > lo by ≥ 4.50 NDS points: +5.00 ± 1.50")
    assert ("difference − 4.50 = 0.50 ≤ combined spread 1.50; the difference itself is ≥ 4.50 and separable "
            "from none (5.00 > 1.50)") in c.sentence
    c = claim("full_cs", "lo", full, lo, margin=0.08)
    assert c.verdict is Verdict.REVERSED
    assert "the difference itself is < 8.00 and separable from none (5.00 > 1.50)" in c.sentence
    # A gap within the spread is not separable from none either way.
    c = claim("full_cs", "lo", Spread.of([0.33, 0.36, 0.30]), lo, margin=0.02)
    assert c.verdict is Verdict.NOT_SEPARABLE
    assert "the difference itself is ≥ 2.00 and not separable from none (3.00 ≤ 3.50)" in c.sentence
    assert "the difference itself" not in claim("full_cs", "lo", full, lo).sentence  # no margin: one reading


def test_cells_in_the_papers_percent():
    assert format_spread(Spread.of([0.4100, 0.4146])) == "41.23 ± 0.33"
    assert format_spread(Spread.of([0.4123])) == "41.23 (1 seed)"
    assert format_spread(Spread.of([0.4123]), count=False) == "41.23"
    assert format_spread(None) == "-"
    assert format_spread(Spread.of([0.5, 0.7]), scale=1.0, digits=3) == "0.600 ± 0.141"
    a, b = Spread.of([0.35, 0.36, 0.34]), Spread.of([0.30, 0.305, 0.295])
    assert format_gain(a, b) == "+5.00 ± 1.50"
    assert format_gain(Spread.of([0.35]), b) == "+5.00"
    assert format_gain(a, None) == "-"
