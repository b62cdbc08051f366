"""Statistics over seeds: the mean and its Student-t confidence interval, paired differences.

Pure Python (``math`` only): no torch, no scipy at run time. :func:`aggregate_runs` applies them
to the plain-data results of several evaluations (``evaluate.py runs=``). Conventions:

* a value that is ``None`` or not finite (a diverged controller's metric, a settling time past
  the horizon) is left out, so ``n`` counts the values used;
* an undefined number is ``nan``: the mean of no value, the interval of fewer than two;
* intervals are two-sided, ``mean ± t_{(1+c)/2, n-1} s / sqrt(n)`` with ``s`` the sample standard
  deviation (Student 1908; any statistics text, e.g. Wasserman, *All of Statistics*, §10.4).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Iterable, Optional

__all__ = ["Interval", "Paired", "mean_interval", "paired_difference", "t_quantile", "t_cdf", "compare",
           "finite_values", "aggregate_runs", "OPTIMAL"]

NAN = float("nan")


@dataclass(frozen=True)
class Interval:
    """A sample mean and its two-sided confidence interval ``[low, high]`` over ``n`` values."""

    mean: float
    low: float
    high: float
    n: int

    @property
    def half_width(self) -> float:
        return (self.high - self.low) / 2

    def as_dict(self) -> dict:
        return {"n": self.n, "mean": self.mean, "low": self.low, "high": self.high, "half_width": self.half_width}


@dataclass(frozen=True)
class Paired:
    """``a - b`` and ``a / b`` over the pairs where both are finite (and ``b != 0`` for the ratio)."""

    difference: Interval
    ratio: Interval


def _ok(v) -> bool:
    return v is not None and not isinstance(v, bool) and math.isfinite(v)


def finite_values(values: Iterable[Optional[float]]) -> list[float]:
    """``values`` without None, NaN and ±inf."""
    return [float(v) for v in values if _ok(v)]


# -- the t distribution ---------------------------------------------------------------------------
def _beta_continued_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b), modified Lentz (Numerical Recipes 3rd ed., §6.4, betacf)."""
    tiny, eps = 1e-300, 1e-16
    c, d = 1.0, 1.0 - (a + b) * x / (a + 1)
    d = 1 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 10_000):
        for num in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),  # d_{2m}
                    -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):  # d_{2m+1}
            d = 1 + num * d
            d = 1 / (d if abs(d) > tiny else tiny)
            c = 1 + num / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1) < eps:
            return h
    raise ArithmeticError(f"incomplete beta I_{x}({a}, {b}): continued fraction did not converge")


def _incomplete_beta(a: float, b: float, x: float) -> float:
    """The regularized incomplete beta function I_x(a, b), 0 <= x <= 1."""
    if x <= 0:
        return 0.0
    if x >= 1:
        return 1.0
    # x^a (1-x)^b / B(a, b)
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1) / (a + b + 2):  # the fraction converges fast here; else use I_x(a,b) = 1 - I_{1-x}(b,a)
        return front * _beta_continued_fraction(a, b, x) / a
    return 1 - front * _beta_continued_fraction(b, a, 1 - x) / b


def _upper_tail(t: float, dof: float) -> float:
    """P(T > t) for t >= 0: I_{ν/(ν+t²)}(ν/2, 1/2) / 2."""
    return 0.5 * _incomplete_beta(dof / 2, 0.5, dof / (dof + t * t))


def t_cdf(t: float, dof: float) -> float:
    """P(T <= t) of Student's t with ``dof`` degrees of freedom."""
    tail = _upper_tail(abs(t), dof)
    return 1 - tail if t >= 0 else tail


def _check_t(p: float, dof: float) -> None:
    if not (isinstance(p, (int, float)) and 0 < p < 1):
        raise ValueError(f"t quantile: p is {p!r}; allowed: 0 < p < 1")
    if not (isinstance(dof, (int, float)) and dof > 0 and math.isfinite(dof)):
        raise ValueError(f"t quantile: dof is {dof!r}; allowed: a finite number > 0")


@lru_cache(maxsize=1024)
def t_quantile(p: float, dof: float) -> float:
    """The ``p`` quantile of Student's t with ``dof`` degrees of freedom (scipy.stats.t.ppf).

    Bisection on the upper tail ``P(T > t) = 1 - p`` (computed from the regularized incomplete
    beta, not as ``1 - cdf``, so p near 1 keeps its digits), to a relative 1e-13.
    """
    _check_t(p, dof)
    if p == 0.5:
        return 0.0
    q = min(p, 1 - p)  # the tail beyond |t|
    lo, hi = 0.0, 1.0
    while _upper_tail(hi, dof) > q:
        lo, hi = hi, 2 * hi
    while hi - lo > 1e-13 * hi:
        mid = (lo + hi) / 2
        if _upper_tail(mid, dof) > q:
            lo = mid
        else:
            hi = mid
    t = (lo + hi) / 2
    return t if p > 0.5 else -t


# -- intervals ------------------------------------------------------------------------------------
def _check_confidence(confidence: float) -> None:
    if not (isinstance(confidence, (int, float)) and 0 < confidence < 1):
        raise ValueError(f"confidence is {confidence!r}; allowed: 0 < confidence < 1 (e.g. 0.95)")


def mean_interval(values: Iterable[Optional[float]], confidence: float = 0.95) -> Interval:
    """The mean of the finite ``values`` and its Student-t interval with n - 1 degrees of freedom.

    ``n = 0`` gives a NaN mean; ``n = 1`` the value with a NaN interval.
    """
    _check_confidence(confidence)
    x = finite_values(values)
    n = len(x)
    if n == 0:
        return Interval(NAN, NAN, NAN, 0)
    mean = math.fsum(x) / n
    if n == 1:
        return Interval(mean, NAN, NAN, 1)
    s = math.sqrt(math.fsum((v - mean) ** 2 for v in x) / (n - 1))  # sample standard deviation
    half = t_quantile((1 + confidence) / 2, n - 1) * s / math.sqrt(n)
    return Interval(mean, mean - half, mean + half, n)


def paired_difference(a: Iterable[Optional[float]], b: Iterable[Optional[float]],
                      confidence: float = 0.95) -> Paired:
    """``d_i = a_i - b_i`` and ``r_i = a_i / b_i`` over the pairs i (same seed) where both are finite.

    The difference's interval is the paired t interval (n - 1 dof over the n pairs); the ratio's is
    the t interval of the ``r_i``, over the pairs with ``b_i != 0``.
    """
    a, b = list(a), list(b)
    if len(a) != len(b):
        raise ValueError(f"paired_difference: {len(a)} values against {len(b)}; give one pair per seed")
    pairs = [(float(x), float(y)) for x, y in zip(a, b) if _ok(x) and _ok(y)]
    return Paired(mean_interval([x - y for x, y in pairs], confidence),
                  mean_interval([x / y for x, y in pairs if y != 0], confidence))


def compare(difference: Interval, confidence: float = 0.95) -> str:
    """For a lower-is-better metric, ``a - b``'s interval in words: better, worse or no difference."""
    if difference.n < 2:
        return f"n = {difference.n}: no interval"
    if difference.high < 0:
        return "better"
    if difference.low > 0:
        return "worse"
    return f"no difference at {100 * confidence:g} %"


# -- over the runs of an evaluation ---------------------------------------------------------------
OPTIMAL = "optimal"  # a reference row (the best achievable): never the main controller nor a baseline


def _union(keys_lists) -> list:
    out = []
    for keys in keys_lists:
        out += [k for k in keys if k not in out]
    return out


def aggregate_runs(runs: list[dict], main: str, confidence: float = 0.95) -> dict:
    """Statistics over seeds of several evaluations of one experiment.

    ``runs``: ``[{"run_dir", "seed", "scenarios": [result]}]`` with each result in
    :func:`fnn_torch.eval.evaluation.evaluate_scenario`'s layout (``{"scenario", "robot", "controllers":
    {name: {metric: [per joint]}}, "status", "diverged"?}``), the same scenarios in the same order in
    every run. Per scenario it returns ``controllers: {name: {metric: [Interval dict per joint]}}``,
    ``paired: {baseline: {metric: [{"difference", "ratio", "verdict" (RMSE only)} per joint]}}`` for
    ``main`` against every other controller but :data:`OPTIMAL`, ``optimal: {metric: [ratio]}``
    (``main / optimal``) when that row is present, ``status: {name: [per run]}`` and
    ``diverged: {name: runs}`` when any diverged. Values that are None or NaN in a run are left out
    of that statistic's n.
    """
    names = [[r["scenario"] for r in run["scenarios"]] for run in runs]
    if any(n != names[0] for n in names):
        raise ValueError(f"aggregate_runs: the runs evaluated different scenarios: {names}")
    out = {"confidence": confidence, "main": main, "seeds": [run["seed"] for run in runs],
           "runs": [run["run_dir"] for run in runs], "scenarios": []}
    for results in zip(*(run["scenarios"] for run in runs)):
        controllers = _union(r["controllers"] for r in results)
        metrics = {n: _union(r["controllers"][n] for r in results if n in r["controllers"]) for n in controllers}
        dof = len(next(iter(results[0]["controllers"].values()))["rmse"])

        def series(name, metric, j):  # one value per run, None where the run lacks it
            return [((r["controllers"].get(name) or {}).get(metric) or [None] * dof)[j] for r in results]

        entry = {"scenario": results[0]["scenario"], "robot": results[0]["robot"], "controllers": {}, "paired": {}}
        for n in controllers:
            entry["controllers"][n] = {m: [mean_interval(series(n, m, j), confidence).as_dict() for j in range(dof)]
                                       for m in metrics[n]}
        for b in (c for c in controllers if c not in (main, OPTIMAL) and main in controllers):
            entry["paired"][b] = {}
            for m in (m for m in metrics[main] if m in metrics[b]):
                per_joint = []
                for j in range(dof):
                    p = paired_difference(series(main, m, j), series(b, m, j), confidence)
                    per_joint.append({"difference": p.difference.as_dict(), "ratio": p.ratio.as_dict(),
                                      **({"verdict": compare(p.difference, confidence)} if m == "rmse" else {})})
                entry["paired"][b][m] = per_joint
        if OPTIMAL in controllers and main in controllers and main != OPTIMAL:
            entry["optimal"] = {m: [paired_difference(series(main, m, j), series(OPTIMAL, m, j), confidence)
                                    .ratio.as_dict() for j in range(dof)]
                                for m in metrics[main] if m in metrics[OPTIMAL]}
        entry["status"] = {n: [r.get("status", {}).get(n) for r in results] for n in controllers}
        diverged = {n: sum(n in r.get("diverged", {}) for r in results) for n in controllers}
        if any(diverged.values()):
            entry["diverged"] = {n: k for n, k in diverged.items() if k}
        out["scenarios"].append(entry)
    return out
