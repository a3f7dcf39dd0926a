"""Welch's t-test of two groups of seeds, without SciPy: is one method's return above another's?

A sweep's ordering claims ("COMPILER beats GAIL at this env and α") compare a handful of
seeds per method whose spreads differ by orders of magnitude, so the test is Welch's
(unequal variances, Welch–Satterthwaite degrees of freedom), two-sided, and its p-value comes
from Student's t distribution through the regularised incomplete beta function (evaluated by
its continued fraction, the modified Lentz method).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

__all__ = ["Welch", "welch", "student_t_sf"]


@dataclass(frozen=True)
class Welch:
    """Welch's t-test of ``mean(a) - mean(b)``.

    Attributes:
        difference: mean of the first group minus mean of the second.
        t: the statistic (``inf`` where both groups are constant and differ).
        df: Welch–Satterthwaite degrees of freedom.
        p: two-sided p-value: how often a difference this large in either direction would show
            if both groups had the same mean.
    """

    difference: float
    t: float
    df: float
    p: float


def welch(a: Sequence[float], b: Sequence[float]) -> Welch:
    """Welch's two-sided t-test of two groups of at least two values each."""
    if len(a) < 2 or len(b) < 2:
        raise ValueError("Welch's test needs at least two values per group")
    mean_a, mean_b = math.fsum(a) / len(a), math.fsum(b) / len(b)
    var_a = math.fsum((x - mean_a) ** 2 for x in a) / (len(a) - 1)  # unbiased: the test's own estimate
    var_b = math.fsum((x - mean_b) ** 2 for x in b) / (len(b) - 1)
    difference = mean_a - mean_b
    error_a, error_b = var_a / len(a), var_b / len(b)
    standard_error = math.sqrt(error_a + error_b)
    if standard_error == 0.0:  # both constant: the groups are equal or certainly apart
        return Welch(difference, 0.0 if difference == 0 else math.copysign(math.inf, difference),
                     float(len(a) + len(b) - 2), 1.0 if difference == 0 else 0.0)
    t = difference / standard_error
    df = (error_a + error_b) ** 2 / (error_a ** 2 / (len(a) - 1) + error_b ** 2 / (len(b) - 1))
    return Welch(difference, t, df, min(1.0, 2.0 * student_t_sf(abs(t), df)))


def student_t_sf(t: float, df: float) -> float:
    """P(T > t) for Student's t with ``df`` degrees of freedom (``df`` > 0, any real)."""
    if df <= 0:
        raise ValueError("degrees of freedom must be positive")
    if math.isinf(t):
        return 0.0 if t > 0 else 1.0
    # P(|T| > |t|) = I_x(df/2, 1/2) with x = df / (df + t²)
    tail = 0.5 * _incomplete_beta(df / (df + t * t), df / 2.0, 0.5)
    return tail if t >= 0 else 1.0 - tail


def _incomplete_beta(x: float, a: float, b: float) -> float:
    """The regularised incomplete beta function I_x(a, b), 0 <= x <= 1."""
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x)
    # the continued fraction converges fast for x < (a + 1) / (a + b + 2); use the symmetry otherwise
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_fraction(x, a, b) / a
    return 1.0 - math.exp(log_front) * _beta_fraction(1.0 - x, b, a) / b


def _beta_fraction(x: float, a: float, b: float, tiny: float = 1e-300, tolerance: float = 1e-15) -> float:
    """The continued fraction of I_x(a, b), by the modified Lentz method."""
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    result = d
    for m in range(1, 500):
        # the even step, then the odd step of the fraction's terms
        for numerator in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                          -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + numerator * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + numerator / c
            c = c if abs(c) > tiny else tiny
            result *= c * d
        if abs(c * d - 1.0) < tolerance:
            return result
    raise ArithmeticError("the incomplete beta's continued fraction did not converge")
