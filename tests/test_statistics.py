"""``fnn_torch.eval.statistics`` against scipy, closed forms and simulation.

* the t quantile and CDF (own incomplete-beta code, no scipy at run time) against
  ``scipy.stats.t`` for dof 1..200, and the closed forms of dof 1 and 2;
* ``mean_interval`` against ``mean ± t s / sqrt(n)`` written out with the stdlib and scipy, and its
  95 % interval's coverage on simulated normal data;
* ``paired_difference`` against the same closed form on the differences and ratios by hand;
* ``aggregate_runs`` on hand-made results: None/NaN left out of n, the diverged counted, the
  ``optimal`` row never a baseline.
"""

from __future__ import annotations

import math
import random
import statistics as stdlib

import pytest
from scipy import stats as scipy_stats

from fnn_torch.eval.statistics import (
    OPTIMAL,
    Interval,
    aggregate_runs,
    compare,
    mean_interval,
    paired_difference,
    t_cdf,
    t_quantile,
)

QUANTILE_TOL = 1e-6  # absolute, the brief's accuracy (seen: < 1e-10 for dof <= 200)
CLOSED_FORM_TOL = 1e-12  # relative, between two ways of writing the same number


def closed_form(values: list[float], confidence: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): mean ± t_{(1+c)/2, n-1} s / sqrt(n), stdlib stdev and scipy's t."""
    n, mean = len(values), stdlib.fmean(values)
    half = scipy_stats.t.ppf((1 + confidence) / 2, n - 1) * stdlib.stdev(values) / math.sqrt(n)
    return mean, mean - half, mean + half


def assert_interval(got: Interval, values: list[float]) -> None:
    mean, low, high = closed_form(values)
    assert got.n == len(values)
    for g, e in ((got.mean, mean), (got.low, low), (got.high, high)):
        assert g == pytest.approx(e, rel=CLOSED_FORM_TOL, abs=1e-15), (got, (mean, low, high))


# -- the t distribution ---------------------------------------------------------------------------
@pytest.mark.parametrize("p", [0.9, 0.975, 0.995])
def test_t_quantile_matches_scipy(p):
    worst = max((abs(t_quantile(p, dof) - scipy_stats.t.ppf(p, dof)), dof) for dof in range(1, 201))
    assert worst[0] < QUANTILE_TOL, f"|t_quantile - scipy| = {worst[0]:.3g} at dof {worst[1]}"


@pytest.mark.parametrize("dof", [1, 2, 3, 7, 30, 200, 0.5, 2.5, 1e4])
def test_t_quantile_lower_tail_and_cdf(dof):
    for p in (0.001, 0.025, 0.1, 0.4, 0.6, 0.999):
        assert t_quantile(p, dof) == pytest.approx(scipy_stats.t.ppf(p, dof), rel=1e-8, abs=QUANTILE_TOL)
        assert t_quantile(p, dof) == pytest.approx(-t_quantile(1 - p, dof), rel=1e-12)
    for t in (-40.0, -2.0, -0.3, 0.0, 0.3, 2.0, 40.0):
        assert t_cdf(t, dof) == pytest.approx(scipy_stats.t.cdf(t, dof), rel=1e-9, abs=1e-14)
    assert t_quantile(0.5, dof) == 0.0


def test_t_quantile_closed_forms():
    """dof 1 is the Cauchy distribution, t = tan(π(p − 1/2)); dof 2: t = (2p − 1) / sqrt(2p(1 − p))."""
    for p in (0.6, 0.9, 0.975, 0.995, 0.9999):
        assert t_quantile(p, 1) == pytest.approx(math.tan(math.pi * (p - 0.5)), rel=1e-10)
        assert t_quantile(p, 2) == pytest.approx((2 * p - 1) / math.sqrt(2 * p * (1 - p)), rel=1e-10)


@pytest.mark.parametrize("p, dof, expected", [(0.0, 3, "p is 0.0"), (1.0, 3, "p is 1.0"), (0.9, 0, "dof is 0"),
                                              (0.9, float("nan"), "dof is nan")])
def test_t_quantile_refuses_bad_arguments(p, dof, expected):
    with pytest.raises(ValueError, match=expected):
        t_quantile(p, dof)


# -- mean_interval ----------------------------------------------------------------------------------
@pytest.mark.parametrize("values", [[1.0, 2.0], [1.0, 2.0, 3.0, 4.0], [0.3, -1.2, 5.5, 2.25, 0.0, 1e-3, 7.0],
                                    [3e-5, 3.1e-5, 2.9e-5]])
def test_mean_interval_matches_closed_form(values):
    assert_interval(mean_interval(values), values)


def test_mean_interval_dof_1_by_hand():
    """Two values a, b: mean ± tan(0.475 π) |a − b| / 2 (s = |a − b| / sqrt(2), t of dof 1 in closed form)."""
    got = mean_interval([1.0, 3.0])
    half = math.tan(0.475 * math.pi) * 2.0 / 2
    assert (got.mean, got.n) == (2.0, 2)
    assert got.low == pytest.approx(2.0 - half, rel=1e-10) and got.high == pytest.approx(2.0 + half, rel=1e-10)
    assert got.half_width == pytest.approx(half, rel=1e-10)


def test_mean_interval_other_confidence():
    values = [0.1, 0.4, 0.35, 0.8]
    got = mean_interval(values, confidence=0.99)
    half = scipy_stats.t.ppf(0.995, 3) * stdlib.stdev(values) / 2
    assert got.high - got.mean == pytest.approx(half, rel=CLOSED_FORM_TOL)
    with pytest.raises(ValueError, match="confidence is 95"):
        mean_interval(values, confidence=95)


def test_mean_interval_leaves_out_undefined_values():
    """None (a diverged controller) and NaN (a step that never settles) are not values: n counts the rest."""
    values = [1.0, None, 2.0, float("nan"), 4.0, float("inf")]
    assert_interval(mean_interval(values), [1.0, 2.0, 4.0])
    one = mean_interval([None, 5.0])
    assert (one.mean, one.n) == (5.0, 1) and math.isnan(one.low) and math.isnan(one.high)
    none = mean_interval([None, float("nan")])
    assert none.n == 0 and all(math.isnan(v) for v in (none.mean, none.low, none.high))
    assert mean_interval([2.0, 2.0, 2.0]) == Interval(2.0, 2.0, 2.0, 3)  # no spread: a zero-width interval


@pytest.mark.parametrize("n", [2, 5, 20])
def test_interval_covers_the_true_mean_95_percent_of_the_time(n):
    """4000 normal samples of size n (fixed seed): the 95 % interval holds the true mean 95 % ± 1.5 %
    of the time (the estimate's standard error is 0.34 %, so 1.5 % is 4.4 of them)."""
    rng, trials, mu, sigma = random.Random(20261215 + n), 4000, 1.3, 0.7
    hits = 0
    for _ in range(trials):
        ci = mean_interval([rng.gauss(mu, sigma) for _ in range(n)])
        hits += ci.low <= mu <= ci.high
    assert abs(hits / trials - 0.95) < 0.015, f"coverage {hits / trials:.4f} at n = {n}"


# -- paired differences -----------------------------------------------------------------------------
def test_paired_difference_matches_closed_form():
    a = [0.31, 0.35, 0.29, 0.40, 0.33]  # e.g. the main controller's RMSE, one per seed
    b = [0.52, 0.49, 0.47, 0.61, 0.50]  # a baseline's, same seeds
    got = paired_difference(a, b)
    assert_interval(got.difference, [x - y for x, y in zip(a, b)])
    assert_interval(got.ratio, [x / y for x, y in zip(a, b)])
    assert compare(got.difference) == "better"
    assert compare(paired_difference(b, a).difference) == "worse"


def test_paired_difference_is_not_the_difference_of_unpaired_intervals():
    """A seed effect shared by both controllers cancels in d_i: the paired interval is far narrower."""
    a, b = [1.0, 2.0, 3.0, 4.0], [1.1, 2.1, 3.1, 4.1]
    paired = paired_difference(a, b).difference
    assert paired.mean == pytest.approx(-0.1) and paired.half_width < 1e-9
    assert mean_interval(a).half_width > 1  # each alone: the seed spread


def test_paired_difference_uses_only_complete_pairs():
    a = [1.0, None, 3.0, 4.0, 2.0, float("nan")]
    b = [2.0, 2.0, float("nan"), 6.0, 0.0, 1.0]
    got = paired_difference(a, b)
    assert_interval(got.difference, [1.0 - 2.0, 4.0 - 6.0, 2.0 - 0.0])
    assert_interval(got.ratio, [1.0 / 2.0, 4.0 / 6.0])  # b = 0 has no ratio
    assert compare(paired_difference([1.0, 2.0], [0.0, None]).difference) == "n = 1: no interval"
    assert compare(paired_difference([1.0, 2.0, 3.0], [1.5, 1.0, 3.5]).difference) == "no difference at 95 %"
    with pytest.raises(ValueError, match="3 values against 2"):
        paired_difference([1.0, 2.0, 3.0], [1.0, 2.0])


# -- aggregate_runs ---------------------------------------------------------------------------------
def result(rmse: dict, settling: dict, diverged=()) -> dict:
    """A two-joint evaluation result in evaluate_scenario's layout."""
    return {"scenario": "case3_step", "robot": "two_link",
            "controllers": {n: {"rmse": rmse[n], "settling_time": settling[n]} for n in rmse},
            "status": {n: "diverged" if n in diverged else "ok" for n in rmse},
            **({"diverged": {n: "it blew up" for n in diverged}} if diverged else {})}


def test_aggregate_runs_by_hand():
    runs = [
        {"run_dir": "a", "seed": 0, "scenarios": [result(
            {"fnn": [1.0, 2.0], "pid": [2.0, 2.5], OPTIMAL: [0.5, 1.0]},
            {"fnn": [0.1, None], "pid": [0.2, 0.3], OPTIMAL: [0.05, 0.1]})]},
        {"run_dir": "b", "seed": 1, "scenarios": [result(
            {"fnn": [1.2, 2.2], "pid": [None, None], OPTIMAL: [0.6, 1.0]},
            {"fnn": [0.15, float("nan")], "pid": [None, None], OPTIMAL: [0.05, 0.1]}, diverged=("pid",))]},
        {"run_dir": "c", "seed": 2, "scenarios": [result(
            {"fnn": [0.9, 2.1], "pid": [2.2, 2.4], OPTIMAL: [0.45, 1.05]},
            {"fnn": [0.12, 0.2], "pid": [0.25, 0.3], OPTIMAL: [0.05, 0.1]})]},
    ]
    agg = aggregate_runs(runs, main="fnn")
    assert (agg["main"], agg["seeds"], agg["runs"], agg["confidence"]) == ("fnn", [0, 1, 2], ["a", "b", "c"], 0.95)
    (sc,) = agg["scenarios"]
    assert list(sc["controllers"]) == ["fnn", "pid", OPTIMAL]
    assert list(sc["paired"]) == ["pid"]  # optimal is never a baseline
    assert sc["diverged"] == {"pid": 1} and sc["status"]["pid"] == ["ok", "diverged", "ok"]

    def check(stat: dict, values: list[float]):
        mean, low, high = closed_form(values) if len(values) > 1 else (values[0], math.nan, math.nan)
        assert stat["n"] == len(values) and stat["mean"] == pytest.approx(mean, rel=CLOSED_FORM_TOL)
        if len(values) > 1:
            assert (stat["low"], stat["high"]) == pytest.approx((low, high), rel=CLOSED_FORM_TOL)
            assert stat["half_width"] == pytest.approx((high - low) / 2, rel=CLOSED_FORM_TOL)
        else:
            assert math.isnan(stat["low"]) and math.isnan(stat["high"])

    check(sc["controllers"]["fnn"]["rmse"][0], [1.0, 1.2, 0.9])
    check(sc["controllers"]["pid"]["rmse"][1], [2.5, 2.4])  # the diverged run left out
    check(sc["controllers"]["fnn"]["settling_time"][1], [0.2])  # None and NaN left out
    check(sc["paired"]["pid"]["rmse"][0]["difference"], [1.0 - 2.0, 0.9 - 2.2])
    check(sc["paired"]["pid"]["rmse"][0]["ratio"], [1.0 / 2.0, 0.9 / 2.2])
    check(sc["paired"]["pid"]["settling_time"][0]["difference"], [0.1 - 0.2, 0.12 - 0.25])
    assert sc["paired"]["pid"]["rmse"][1]["verdict"] == compare(mean_interval([2.0 - 2.5, 2.1 - 2.4]))
    assert "verdict" not in sc["paired"]["pid"]["settling_time"][0]  # said for RMSE only
    check(sc["optimal"]["rmse"][0], [1.0 / 0.5, 1.2 / 0.6, 0.9 / 0.45])  # "× optimal"


def test_aggregate_runs_without_optimal_and_mismatched_scenarios():
    one = result({"fnn": [1.0], "pid": [2.0]}, {"fnn": [0.1], "pid": [0.2]})
    runs = [{"run_dir": d, "seed": s, "scenarios": [one]} for d, s in (("a", 0), ("b", 1))]
    sc = aggregate_runs(runs, main="fnn")["scenarios"][0]
    assert "optimal" not in sc and "diverged" not in sc
    assert sc["paired"]["pid"]["rmse"][0]["difference"]["mean"] == -1.0
    other = {**one, "scenario": "case1_sine"}
    with pytest.raises(ValueError, match="different scenarios"):
        aggregate_runs([runs[0], {"run_dir": "b", "seed": 1, "scenarios": [other]}], main="fnn")
