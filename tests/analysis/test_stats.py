"""z-tests, Wilson intervals and Holm, including every edge case a summary can hold."""

from __future__ import annotations

import math

import pytest

from analysis.stats import Proportion, holm, two_proportion_ztest, wilson_interval


def reference_z(s1: int, n1: int, s2: int, n2: int) -> tuple[float, float]:
    """The pooled two-proportion z-test from its formula, independent of statsmodels."""
    pooled = (s1 + s2) / (n1 + n2)
    se = math.sqrt(pooled * (1 - pooled) * (1 / n1 + 1 / n2))
    z = (s1 / n1 - s2 / n2) / se
    return z, math.erfc(abs(z) / math.sqrt(2))


@pytest.mark.parametrize(
    "a, b", [((45, 50), (30, 50)), ((12, 48), (5, 50)), ((1, 3), (2, 7)), ((0, 50), (3, 50))]
)
def test_ztest_matches_the_formula(a, b):
    test = two_proportion_ztest(Proportion(*a), Proportion(*b))
    z, p = reference_z(*a, *b)
    assert test.z == pytest.approx(z, rel=1e-9)
    assert test.p_value == pytest.approx(p, rel=1e-9)


def test_borderline_significance_is_decided_exactly():
    # 12/48 against 5/50: z = 1.9604, p = 0.04995, just significant at 0.05.
    test = two_proportion_ztest(Proportion(12, 48), Proportion(5, 50))
    assert test.p_value == pytest.approx(0.04994997645, abs=1e-10)
    assert test.significant()


@pytest.mark.parametrize("a, b", [((20, 50), (20, 50)), ((50, 50), (50, 50)), ((0, 50), (0, 40))])
def test_equal_rates_are_not_significant(a, b):
    test = two_proportion_ztest(Proportion(*a), Proportion(*b))
    assert test.defined and test.z == 0.0 and test.p_value == 1.0
    assert not test.significant()


@pytest.mark.parametrize("a, b", [((0, 0), (3, 50)), ((3, 50), (0, 0)), ((0, 0), (0, 0))])
def test_nothing_observed_is_undefined(a, b):
    test = two_proportion_ztest(Proportion(*a), Proportion(*b))
    assert not test.defined and test.z is None and test.p_value is None
    assert not test.significant()
    assert Proportion(0, 0).rate is None and wilson_interval(Proportion(0, 0)) is None


def test_wilson_interval_by_hand():
    # 25/50: centre 0.5, half-width 1.96 * sqrt(0.25/50 + 1.96^2/(4 * 50^2)) / (1 + 1.96^2/50).
    lo, hi = wilson_interval(Proportion(25, 50))
    z = 1.959963984540054
    half = z * math.sqrt(0.25 / 50 + z**2 / (4 * 50**2)) / (1 + z**2 / 50)
    assert (lo, hi) == pytest.approx((0.5 - half, 0.5 + half), abs=1e-12)
    assert wilson_interval(Proportion(50, 50))[1] == pytest.approx(1.0)
    assert wilson_interval(Proportion(0, 50))[0] == pytest.approx(0.0, abs=1e-12)


def test_counts_from_rates_and_bad_counts():
    assert Proportion.from_rate(0.66, 50) == Proportion(33, 50)
    assert Proportion.from_rate(0.333, 48) == Proportion(16, 48)
    with pytest.raises(ValueError):
        Proportion(51, 50)


def test_holm_by_hand_and_skips_undefined():
    # sorted p: 0.01, 0.02, 0.04 -> 3*0.01, max(0.03, 2*0.02), max(0.04, 1*0.04)
    assert holm([0.04, None, 0.01, 0.02]) == pytest.approx([0.04, None, 0.03, 0.04])
    assert holm([None, None]) == [None, None]


def test_mcnemar_exact_against_a_hand_count():
    from analysis.stats import mcnemar_exact

    # Trials 5 and 9 are invalid on one side ("."): 9 pairs. A only: trials 0-4, 6, 7 -> 7;
    # B only: trial 10 -> 1; trial 8 fails on both. Exact two-sided binomial on the 8
    # discordant pairs: 2 * P(X <= 1 | 8, 1/2) = 2 * (1 + 8) / 256 = 18/256 = 0.0703.
    m = mcnemar_exact("111110110.0", "00000.00011")
    assert (m.pairs, m.a_only, m.b_only) == (9, 7, 1)
    assert abs(m.p_value - 18 / 256) < 1e-12 and not m.significant()
    six = mcnemar_exact("111111", "000000")  # 2 * (1/2)^6 = 1/32
    assert abs(six.p_value - 1 / 32) < 1e-12 and six.significant()
    assert mcnemar_exact("1100", "1100").p_value == 1.0  # no discordant pair
    assert mcnemar_exact("..", "11").p_value is None  # nothing paired
