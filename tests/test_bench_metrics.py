"""Benchmark metrics against values worked out by hand."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from galilai_detect.bench.metrics import (
    METRICS,
    auroc,
    average_precision,
    bootstrap_ci,
    detector_metrics,
    fpr_at_tpr,
    heatmap_counts,
    rate_intervals,
    rates,
    write_metrics_csv,
)
from galilai_detect.bench.active_report import format_table
from galilai_detect.conformal import exact_interval

INF = math.inf


def test_ties_counted_half_and_grouped():
    # positives 3, 2, 2; negatives 2, 1.
    scores, labels = [3, 2, 2, 2, 1], [1, 1, 1, 0, 0]
    # pairs (pos, neg): (3,2) 1, (3,1) 1, (2,2) 1/2, (2,1) 1, (2,2) 1/2, (2,1) 1  ->  5/6
    assert auroc(scores, labels) == pytest.approx(5 / 6)
    # thresholds 3: P=1, R=1/3; 2 (tie group p,p,n): P=3/4, R=1; 1: R stays 1  ->  1/3 + 2/3 * 3/4
    assert average_precision(scores, labels) == pytest.approx(1 / 3 + 0.5)
    # TPR >= 95% first at threshold 2, where one of two negatives is flagged
    assert fpr_at_tpr(scores, labels) == pytest.approx(0.5)


def test_infinite_scores():
    scores = [INF, INF, 1.0, INF, -INF, 0.5]
    labels = [1, 1, 1, 0, 0, 0]
    # each inf positive: tie with the inf negative (1/2) + beats -inf and 0.5 -> 2.5; the 1.0 positive beats 2
    assert auroc(scores, labels) == pytest.approx((2.5 + 2.5 + 2) / 9)
    # inf group (p, p, n): P=2/3, R=2/3; then 1.0: P=3/4, R=1
    assert average_precision(scores, labels) == pytest.approx(2 / 3 * 2 / 3 + 1 / 3 * 3 / 4)
    assert fpr_at_tpr(scores, labels) == pytest.approx(1 / 3)


def test_one_sided_never_flipped():
    scores, labels = [0, 1, 2, 3], [1, 1, 0, 0]  # OOTD rows score *lower*: a bad detector
    assert auroc(scores, labels) == 0.0
    assert fpr_at_tpr(scores, labels) == 1.0
    # thresholds 3, 2: precision 0; 1: P=1/3, R=1/2; 0: P=1/2, R=1
    assert average_precision(scores, labels) == pytest.approx(0.5 / 3 + 0.5 * 0.5)


def test_perfect_and_constant_scores():
    assert auroc([5, 4, 1, 0], [1, 1, 0, 0]) == 1.0
    assert average_precision([5, 4, 1, 0], [1, 1, 0, 0]) == 1.0
    assert fpr_at_tpr([5, 4, 1, 0], [1, 1, 0, 0]) == 0.0
    assert auroc([1, 1, 1], [1, 0, 1]) == 0.5
    assert average_precision([1, 1, 1], [1, 0, 1]) == pytest.approx(2 / 3)
    assert math.isnan(auroc([1, 2], [1, 1]))  # no negatives
    with pytest.raises(ValueError, match="NaN"):
        auroc([1, math.nan], [1, 0])


def test_fpr_at_95_tpr_thresholds():
    # 20 positives, the lowest-scoring one below two of the three negatives: 19/20 = 95% exactly
    # is reached at threshold 100, where no negative is flagged.
    scores, labels = list(range(100, 119)) + [0] + [50, 10, -1], [1] * 20 + [0] * 3
    assert fpr_at_tpr(scores, labels) == 0.0
    assert fpr_at_tpr(scores, labels, tpr=1.0) == pytest.approx(2 / 3)  # threshold 0 flags 50 and 10
    # 10 positives, one low: 9/10 < 95%, so the threshold must come down to it
    scores, labels = list(range(100, 109)) + [0] + [50, 10, -1], [1] * 10 + [0] * 3
    assert fpr_at_tpr(scores, labels) == pytest.approx(2 / 3)


def test_rates_and_balanced_accuracy():
    out = rates([1, 0, 1, 1, 0], [1, 1, 1, 0, 0])
    assert out["detection_rate"] == pytest.approx(2 / 3)
    assert out["fpr"] == pytest.approx(1 / 2)
    assert out["balanced_accuracy"] == pytest.approx((2 / 3 + 1 / 2) / 2)


def test_heatmap_counts():
    flagged, total = heatmap_counts(
        unseen=[0.0, 0.0, 5.0, 5.0, 5.0], seen=[1.0, 1.0, 1.0, 2.0, 2.0], flags=[1, 0, 1, 1, 0],
        unseen_values=[0.0, 5.0], seen_values=[1.0, 2.0])
    assert flagged.tolist() == [[1, 1], [0, 1]]
    assert total.tolist() == [[2, 1], [0, 2]]


def test_bootstrap_seeded_and_sensible():
    rng = np.random.default_rng(1)
    labels = np.r_[np.ones(40, bool), np.zeros(40, bool)]
    scores = np.where(labels, rng.normal(1.0, 1.0, 80), rng.normal(0.0, 1.0, 80))
    flags = scores > 0.5
    a = bootstrap_ci(flags, labels, scores, n_bootstrap=300, seed=7)
    b = bootstrap_ci(flags, labels, scores, n_bootstrap=300, seed=7)
    assert a == b
    point = auroc(scores, labels)
    assert a["auroc"][0] < point < a["auroc"][1]
    assert 0.0 <= a["fpr"][0] <= a["fpr"][1] <= 1.0
    assert set(a) == set(METRICS)
    only_pos = bootstrap_ci([1, 1], [1, 1], [1.0, 2.0], n_bootstrap=20)
    assert all(math.isnan(v) for v in only_pos["auroc"])


def _row(unseen, seen, flag, score, status="ok"):
    return {"status": status, "is_ootd": flag, "score": score, "in_distribution": unseen == 0.0,
            "unseen_value": unseen, "seen_value": seen}


def test_detector_metrics_skips_errors_and_nan_scores(tmp_path):
    rows = [_row(0.0, 1.0, False, 0.1), _row(0.0, 1.0, True, None), _row(5.0, 1.0, True, 2.0),
            _row(5.0, 1.0, False, 0.0), _row(5.0, 1.0, None, None, status="error")]
    m = detector_metrics(rows, [0.0, 5.0], [1.0], sweep="s", detector="d", n_seeds=3, n_bootstrap=50)
    assert (m.n_rows, m.n_errors) == (4, 1)
    assert m.values["fpr"] == 0.5 and m.values["detection_rate"] == 0.5
    # scores of the three rows with one: negative 0.1, positives 2.0 and 0.0 -> AUROC 1/2
    assert m.values["auroc"] == pytest.approx(0.5)
    assert m.flagged.tolist() == [[1, 1]] and m.total.tolist() == [[2, 2]]
    path = write_metrics_csv([m], tmp_path / "m.csv")
    with path.open() as f:
        (line,) = list(csv.DictReader(f))
    assert line["detector"] == "d" and float(line["auroc"]) == pytest.approx(0.5)
    assert {"auroc_lo", "auroc_hi", "n_bootstrap", "fpr_at_95tpr"} <= set(line)


def test_bootstrap_leaves_out_resamples_without_negatives_for_average_precision():
    # one negative among 10 rows, scored highest: every resample holding it has AP < 1; the third
    # that lack it (AP would be 1) must be left out rather than pull the interval up to 1
    scores = [0.9, 0.1, 0.8, 0.2, 0.7, 0.3, 0.6, 0.4, 0.5, 0.95]
    labels = [True] * 9 + [False]
    ci = bootstrap_ci([True] * 10, labels, scores, n_bootstrap=400, seed=0)
    assert ci["average_precision"][1] < 1.0
    assert ci["average_precision"][0] <= average_precision(scores, labels) <= ci["average_precision"][1]


def test_rate_intervals_are_exact_where_every_row_agrees():
    # 6 in-distribution rows none flagged, 4 shifted rows all flagged: a bootstrap gives [0, 0] and
    # [1, 1]; the exact interval of 0/6 reaches 1 - 0.025**(1/6) and that of 4/4 down to 0.025**(1/4)
    rows = [_row(0.0, 1.0, False, 0.1 * i) for i in range(6)] + [_row(5.0, 1.0, True, 2.0 + i) for i in range(4)]
    m = detector_metrics(rows, [0.0, 5.0], [1.0], n_bootstrap=50)
    assert m.ci["fpr"] == exact_interval(0, 6) and m.ci["fpr"][1] == pytest.approx(1 - 0.025 ** (1 / 6), abs=1e-9)
    assert m.ci["detection_rate"] == exact_interval(4, 4)
    assert m.ci["detection_rate"][0] == pytest.approx(0.025 ** (1 / 4), abs=1e-9)
    # balanced accuracy: both rates' 97.5% intervals at once (a bootstrap gives [1, 1])
    fpr_hi, tpr_lo = exact_interval(0, 6, 0.975)[1], exact_interval(4, 4, 0.975)[0]
    assert m.ci["balanced_accuracy"] == pytest.approx(((tpr_lo + 1 - fpr_hi) / 2, 1.0))
    assert m.ci["auroc"] == (1.0, 1.0)  # the score metrics keep their bootstrap
    assert all(math.isnan(v) for v in rate_intervals([True], [True])["fpr"])  # no in-distribution row
    assert "exact (Clopper-Pearson" in format_table([m], 50)
