"""Every published vector of PROTOCOL.md (p to 4 significant digits, intervals to 4 decimals)."""

import math

import pytest

from evalharness.stats.intervals import clopper_pearson, newcombe_paired, tango, wilson
from evalharness.stats.mcnemar import mcnemar

# table [[a, b], [c, d]] -> exact, mid-p, (Yates X2, p), (uncorrected X2, p), auto
MCNEMAR = [
    (
        (794, 150, 86, 570),
        3.7159e-05,
        2.8934e-05,
        (16.8178, 4.1146e-05),
        (17.3559, 3.0993e-05),
        4.1146e-05,
    ),
    ((59, 6, 16, 80), 0.052479, 0.034690, (3.6818, 0.055009), (4.5455, 0.033006), 0.052479),
    ((26, 15, 7, 37), 0.1338, 0.09314, (2.2273, 0.13559), (2.9091, 0.088082), 0.1338),
    (
        (0, 20, 49, 12),
        6.3617e-04,
        4.4029e-04,
        (11.3623, 7.4949e-04),
        (12.1884, 4.8087e-04),
        7.4949e-04,
    ),
    ((5, 13, 13, 5), 1, 0.92251, (0, 1), (0, 1), 1),
    ((0, 7, 17, 0), 0.063915, 0.043285, (3.3750, 0.066193), (4.1667, 0.041227), 0.063915),
    ((0, 7, 18, 0), 0.043285, 0.028959, (4.0000, 0.0455), (4.8400, 0.027807), 0.0455),
]


def close4(got, want):
    """Agrees with `want` to 4 significant digits (or to the digits printed, if fewer): within
    half a unit of the last digit compared."""
    if want == 0:
        return got == 0
    shown = len(f"{want:e}".split("e")[0].replace(".", "").rstrip("0"))
    digits = max(1, min(4, shown))
    unit = 10 ** (math.floor(math.log10(abs(want))) - (digits - 1))
    return abs(got - want) <= 0.5 * unit * (1 + 1e-9)


@pytest.mark.parametrize("table,exact,midp,yates,chi2,auto", MCNEMAR)
def test_mcnemar_vectors(table, exact, midp, yates, chi2, auto):
    _, b, c, _ = table
    assert close4(mcnemar(b, c, "exact").p_value, exact)
    assert close4(mcnemar(b, c, "midp").p_value, midp)
    y = mcnemar(b, c, "yates")
    assert close4(y.statistic, yates[0]) and close4(y.p_value, yates[1])
    u = mcnemar(b, c, "chi2")
    assert close4(u.statistic, chi2[0]) and close4(u.p_value, chi2[1])
    assert close4(mcnemar(b, c, "auto").p_value, auto)


def test_auto_names_the_method_and_jumps_at_the_threshold():
    assert mcnemar(7, 17).method == "exact"
    assert mcnemar(7, 18).method == "yates"
    assert mcnemar(7, 18, threshold=26).method == "exact"
    zero = mcnemar(0, 0)
    assert zero.p_value == 1 and zero.method == "none" and zero.statistic is None
    assert mcnemar(0, 0, "yates").p_value == 1


def test_chi_square_does_not_underflow():
    assert 0 < mcnemar(0, 1200, "yates").p_value < 1e-200


@pytest.mark.parametrize(
    "table,method,low,high,decimals",
    [
        ((59, 6, 16, 80), tango, -0.1240, -0.0054, 4),
        ((59, 6, 16, 80), newcombe_paired, -0.1186, -0.0046, 4),
        ((1, 1, 7, 12), tango, -0.517, -0.026, 3),
        ((1, 1, 7, 12), newcombe_paired, -0.507, -0.026, 3),
        ((4, 9, 3, 16), tango, -0.027, 0.390, 3),
        ((20, 12, 2, 16), newcombe_paired, 0.0562, 0.3292, 4),
    ],
)
def test_paired_difference_intervals(table, method, low, high, decimals):
    ci = method(*table)
    assert round(ci.low, decimals) == low and round(ci.high, decimals) == high
    _, b, c, _ = table
    assert ci.estimate == pytest.approx((b - c) / sum(table))


@pytest.mark.parametrize(
    "k,n,method,low,high",
    [
        (15, 148, wilson, 0.0624, 0.1605),
        (15, 148, clopper_pearson, 0.0578, 0.1617),
        (0, 20, wilson, 0.0, 0.1611),
        (0, 20, clopper_pearson, 0.0, 0.1684),
    ],
)
def test_proportion_intervals(k, n, method, low, high):
    ci = method(k, n)
    assert (round(ci.low, 4), round(ci.high, 4)) == (low, high)


def test_bad_inputs():
    with pytest.raises(ValueError):
        mcnemar(-1, 3)
    with pytest.raises(ValueError):
        mcnemar(1, 3, "fisher")
    with pytest.raises(ValueError):
        wilson(5, 3)
