"""Welch's t-test against closed forms and printed tables of Student's t."""

import math

import pytest

from vpil_data.report.significance import student_t_sf, welch


@pytest.mark.parametrize("t", [0.0, 0.3, 1.0, 2.5, 12.706, -1.7])
def test_the_tail_matches_the_closed_forms_for_one_and_two_degrees_of_freedom(t):
    assert student_t_sf(t, 1.0) == pytest.approx(0.5 - math.atan(t) / math.pi, abs=1e-12)  # Cauchy
    assert student_t_sf(t, 2.0) == pytest.approx(0.5 - t / (2 * math.sqrt(t * t + 2)), abs=1e-12)


@pytest.mark.parametrize("df, critical, two_sided", [
    (4, 2.776445, 0.05), (10, 2.228139, 0.05), (5, 4.032143, 0.01), (30, 2.042272, 0.05), (3.5, 0.0, 1.0),
    (200, 1.971896, 0.05),
])
def test_the_tail_matches_printed_critical_values(df, critical, two_sided):
    assert 2 * student_t_sf(critical, df) == pytest.approx(two_sided, abs=2e-6)


def test_welch_statistic_and_degrees_of_freedom_by_hand():
    # means 3 and 6, variances 2.5 and 10: se² = 0.5 + 2, df = 2.5² / (0.5²/4 + 2²/4)
    result = welch([1, 2, 3, 4, 5], [2, 4, 6, 8, 10])
    assert result.difference == -3.0
    assert result.t == pytest.approx(-3 / math.sqrt(2.5))
    assert result.df == pytest.approx(6.25 / (0.0625 + 1.0))
    assert result.p == pytest.approx(2 * student_t_sf(3 / math.sqrt(2.5), result.df))
    assert 0.1 < result.p < 0.12


def test_welch_of_constant_groups_and_of_too_few_values():
    assert welch([3, 3], [3, 3]).p == 1.0
    apart = welch([5, 5, 5], [3, 3])
    assert apart.p == 0.0 and apart.t == math.inf
    with pytest.raises(ValueError):
        welch([1.0], [2.0, 3.0])
