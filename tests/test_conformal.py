"""The conformal test's guarantees, checked by simulation: marginal, training-conditional, and the
exact interval a fit's own rate is reported with."""

from __future__ import annotations

import numpy as np
import pytest

from galilai_detect.conformal import (
    Calibration,
    RateEstimate,
    conditional_threshold_rank,
    exact_interval,
    min_probes_conditional,
    probes_for_top_rank,
)

DRAWS = 4000


def _fit_rates(n: int, rank: int, rng: np.random.Generator) -> np.ndarray:
    """The false-positive rate of thresholding at the ``rank``-th smallest of ``n`` uniform probe
    statistics, for ``DRAWS`` draws of the probes (a uniform statistic's rate above t is 1 - t)."""
    probes = np.sort(rng.uniform(size=(DRAWS, n)), axis=1)
    return 1.0 - probes[:, rank - 1]


@pytest.mark.parametrize("n", [45, 99, 158, 300])
def test_the_conditional_rank_holds_this_fits_rate_with_probability_one_minus_delta(n):
    alpha, delta = 0.05, 0.1
    rng = np.random.default_rng(n)
    j = conditional_threshold_rank(n, alpha, delta)
    broken = np.mean(_fit_rates(n, j, rng) > alpha)
    assert broken <= delta + 3 * np.sqrt(delta * (1 - delta) / DRAWS)
    if j > 1:  # and it is the lowest such rank: one probe lower breaks it more often than delta
        assert np.mean(_fit_rates(n, j - 1, rng) > alpha) > delta - 3 * np.sqrt(delta * (1 - delta) / DRAWS)


def test_the_marginal_threshold_breaks_a_fits_rate_far_more_often():
    """Why the conditional guarantee: at 99 probes, the marginal threshold (the 95th smallest)
    leaves about 4 fits in 10 with a rate above alpha, though the rate is alpha on average."""
    rates = _fit_rates(99, 95, np.random.default_rng(1))
    assert abs(rates.mean() - 0.05) < 0.003
    assert np.mean(rates > 0.05) > 0.35


def test_too_few_probes_for_the_conditional_guarantee_are_refused_with_the_count_needed():
    assert min_probes_conditional(0.05, 0.1) == 45
    assert conditional_threshold_rank(45, 0.05, 0.1) == 45
    with pytest.raises(ValueError, match="at least 45 probes"):
        conditional_threshold_rank(44, 0.05, 0.1)
    for bad in (0.0, 1.0, True, "0.1"):
        with pytest.raises(ValueError, match="delta"):
            conditional_threshold_rank(100, 0.05, bad)


def test_probes_for_the_fifth_highest_threshold():
    assert probes_for_top_rank(0.05, None, 5) == 99  # the marginal default the views verdict always had
    n = probes_for_top_rank(0.05, 0.1, 5)
    assert n + 1 - conditional_threshold_rank(n, 0.05, 0.1) >= 5
    assert (n - 1) + 1 - conditional_threshold_rank(n - 1, 0.05, 0.1) < 5


def test_the_exact_interval_covers_the_rate_at_its_level():
    assert exact_interval(5, 80) == pytest.approx((0.0206, 0.1399), abs=1e-4)  # published Clopper-Pearson values
    assert exact_interval(0, 4)[0] == 0.0 and exact_interval(4, 4)[1] == 1.0
    rng = np.random.default_rng(3)
    for p, n in ((0.05, 40), (0.3, 15)):
        ks = rng.binomial(n, p, size=600)
        covered = np.mean([lo <= p <= hi for lo, hi in (exact_interval(int(k), n) for k in ks)])
        assert covered >= 0.95 - 3 * np.sqrt(0.05 * 0.95 / 600)
    with pytest.raises(ValueError):
        exact_interval(5, 4)


def test_a_conditional_calibration_flags_exactly_above_its_rank_and_saves_its_guarantee():
    probes = tuple(float(v) for v in np.random.default_rng(0).permutation(199))
    cal = Calibration("multi_experiment", 0.05, probes, "distribution", delta=0.1)
    j = conditional_threshold_rank(199, 0.05, 0.1)
    cut = sorted(probes)[j - 1]
    assert not cal.is_ootd(cut) and cal.is_ootd(cut + 0.5) and not cal.is_ootd(float("nan"))
    assert cal.level == pytest.approx((200 - j) / 200) and cal.level < 0.05
    marginal = Calibration("multi_experiment", 0.05, probes, "distribution")
    assert marginal.level == 0.05 and marginal.is_ootd(cut)  # the marginal threshold is lower
    held = Calibration("multi_experiment", 0.05, probes, "distribution", delta=0.1, held_out=RateEstimate(3, 100))
    assert Calibration.from_dict(held.to_dict()) == held
    assert Calibration.from_dict(marginal.to_dict()) == marginal and "delta" not in marginal.to_dict()
    with pytest.raises(ValueError, match="at least 45"):
        Calibration("multi_experiment", 0.05, probes[:30], "distribution", delta=0.1)


def test_a_rate_estimate_prints_its_interval_and_refuses_impossible_counts():
    assert str(RateEstimate(3, 100)) == "3/100 = 0.030 (exact 95% CI 0.006-0.085)"
    for flagged, n in ((5, 4), (-1, 4), (0, 0), (True, 4)):
        with pytest.raises(ValueError):
            RateEstimate(flagged, n)


@pytest.mark.parametrize("delta", [None, 0.1])
def test_a_calibrations_floor_and_threshold_are_those_its_verdict_uses(delta):
    probes = tuple(float(v) for v in np.random.default_rng(1).normal(size=158))
    cal = Calibration("local_views", 0.05, probes, "distribution", delta=delta)
    assert cal.p_value_floor == 1 / 159 == cal.p_value(max(probes) + 1.0)
    t = cal.threshold
    assert t in probes and not cal.is_ootd(t) and cal.is_ootd(np.nextafter(t, np.inf))
    # every statistic is flagged exactly when above the threshold, probes and values between them
    for s in sorted(probes) + [(a + b) / 2 for a, b in zip(sorted(probes), sorted(probes)[1:])]:
        assert cal.is_ootd(s) == (s > t)
