"""Proportions, their Wilson intervals, the two-sided two-proportion z-test, and McNemar's exact
test on paired per-trial outcomes (statsmodels).

Edge cases are answers, not crashes: a proportion of nothing (0 trials, nothing possible) is
undefined, and so is any test that involves it; two proportions with no variance between them
(0/n against 0/m, or all against all) are equal, z = 0 and p = 1.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

ALPHA = 0.05


@dataclass(frozen=True)
class Proportion:
    successes: int
    nobs: int

    def __post_init__(self) -> None:
        if not 0 <= self.successes <= self.nobs:
            raise ValueError(f"a proportion needs 0 <= successes <= nobs, got {self}")

    @property
    def defined(self) -> bool:
        return self.nobs > 0

    @property
    def rate(self) -> float | None:
        return self.successes / self.nobs if self.nobs else None

    @classmethod
    def from_rate(cls, rate: float, nobs: int) -> Proportion:
        """Counts recovered from a published rate: ``round(rate * n)`` successes."""
        return cls(int(round(rate * nobs)), nobs)


def wilson_interval(p: Proportion, alpha: float = ALPHA) -> tuple[float, float] | None:
    """The Wilson score interval at confidence 1 - alpha; None when undefined."""
    if not p.defined:
        return None
    from statsmodels.stats.proportion import proportion_confint

    lo, hi = proportion_confint(p.successes, p.nobs, alpha=alpha, method="wilson")
    return float(lo), float(hi)


@dataclass(frozen=True)
class ZTest:
    z: float | None
    p_value: float | None

    @property
    def defined(self) -> bool:
        return self.p_value is not None

    def significant(self, alpha: float = ALPHA) -> bool:
        return self.p_value is not None and self.p_value < alpha


UNDEFINED = ZTest(None, None)


def two_proportion_ztest(a: Proportion, b: Proportion) -> ZTest:
    """Two-sided, pooled-variance z-test of a against b (statsmodels ``proportions_ztest``)."""
    if not (a.defined and b.defined):
        return UNDEFINED
    pooled = (a.successes + b.successes) / (a.nobs + b.nobs)
    if pooled in (0.0, 1.0):  # both 0 or both 1: no variance, no difference
        return ZTest(0.0, 1.0)
    from statsmodels.stats.proportion import proportions_ztest

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        z, p = proportions_ztest([a.successes, b.successes], [a.nobs, b.nobs])
    return ZTest(float(z), float(p))


def holm(p_values: Sequence[float | None], alpha: float = ALPHA) -> list[float | None]:
    """Holm-adjusted p-values over a family (None stays None and is not counted)."""
    defined = [(i, p) for i, p in enumerate(p_values) if p is not None and not math.isnan(p)]
    out: list[float | None] = [None] * len(p_values)
    if not defined:
        return out
    from statsmodels.stats.multitest import multipletests

    _, adjusted, _, _ = multipletests([p for _, p in defined], alpha=alpha, method="holm")
    for (i, _), q in zip(defined, adjusted, strict=True):
        out[i] = float(q)
    return out


@dataclass(frozen=True)
class McNemar:
    """McNemar's exact test of paired binary outcomes (the same initial conditions)."""

    pairs: int  # trials with an outcome on both sides
    a_only: int  # discordant: a succeeded, b failed
    b_only: int  # discordant: b succeeded, a failed
    p_value: float | None  # None: no pair

    def significant(self, alpha: float = ALPHA) -> bool:
        return self.p_value is not None and self.p_value < alpha

    def as_dict(self) -> dict[str, int | float | None]:
        return dict(self.__dict__)


def mcnemar_exact(a: str, b: str) -> McNemar:
    """Outcomes as strings indexed by initial condition: ``1`` success, ``0`` failure, anything
    else not counted (an invalid or missing trial). Exact binomial test on the discordant pairs
    (statsmodels ``mcnemar(exact=True)``); no discordant pair means p = 1."""
    both = [(x, y) for x, y in zip(a, b, strict=False) if x in "01" and y in "01"]
    a_only = sum(x == "1" and y == "0" for x, y in both)
    b_only = sum(x == "0" and y == "1" for x, y in both)
    if not both:
        return McNemar(0, 0, 0, None)
    if a_only + b_only == 0:
        return McNemar(len(both), 0, 0, 1.0)
    from statsmodels.stats.contingency_tables import mcnemar

    concordant_1 = sum(x == y == "1" for x, y in both)
    concordant_0 = len(both) - concordant_1 - a_only - b_only
    result = mcnemar([[concordant_1, a_only], [b_only, concordant_0]], exact=True)
    return McNemar(len(both), a_only, b_only, float(result.pvalue))
