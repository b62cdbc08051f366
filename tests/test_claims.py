"""fnn_torch.eval.claims: each claim's quantity and verdict on synthetic per-seed results with known answers."""

from __future__ import annotations

import json
import math

import pytest
from scipy import stats

from fnn_torch.eval.claims import CLAIMS, format_claims, judge, main, paper_claims, runs_by_scenario
from fnn_torch.eval.statistics import Interval


def _result(scenario: str, controllers: dict, **extra) -> dict:
    return {"scenario": scenario, "robot": "two_link", "controllers": controllers, **extra}


def _metrics(per_seed: list[list[dict]]) -> dict:
    """An aggregated evaluate.py metrics.json: per_seed[i] is run i's list of scenario results."""
    return {"runs": [{"run_dir": f"run{i}", "seed": i, "scenarios": s} for i, s in enumerate(per_seed)],
            "aggregate": {}}


def _row(rows, source, quantity):
    (row,) = [r for r in rows if r["source"] == source and r["quantity"] == quantity]
    return row


def test_judge_rules():
    below = Interval(0.5, 0.4, 0.6, 5)
    straddle = Interval(0.9, 0.7, 1.1, 5)
    above = Interval(1.5, 1.2, 1.8, 5)
    assert judge([below, below], 1.0) == "holds"
    assert judge([below, straddle], 1.0) == "partly"
    assert judge([below, above], 1.0) == "partly"
    assert judge([straddle], 1.0) == "partly"
    assert judge([above, Interval(1.1, 0.9, 1.3, 5)], 1.0) == "does not"
    assert judge([Interval(0.5, math.nan, math.nan, 1)], 1.0) == "partly"  # one seed: no interval, never "holds"
    assert judge([], 1.0) == "not measured"


def test_case1_ratio_interval_equals_the_t_interval_of_the_per_seed_ratios():
    ratios = [0.05, 0.07, 0.06, 0.08, 0.04]
    runs = [[_result("case1_sine", {"fnn": {"rmse": [r * 1e-3, 2 * r * 1e-3]}, "pid": {"rmse": [1e-3, 1e-3]},
                                    "ffnn_pid": {"rmse": [1e-5, 1e-5]}})] for r in ratios]
    rows = paper_claims(_metrics(runs), None)
    row = _row(rows, "Fig. 6 (case 1)", "RMSE proposed / tuned PID")
    mean = sum(ratios) / 5
    half = stats.t.ppf(0.975, 4) * stats.tstd(ratios) / math.sqrt(5)
    j0 = row["intervals"][0]
    assert j0["mean"] == pytest.approx(mean) and j0["low"] == pytest.approx(mean - half)
    assert row["intervals"][1]["mean"] == pytest.approx(2 * mean)
    assert row["verdict"] == "holds" and row["runs"] == 5
    # ten times better on joint 0 only: partly
    assert _row(rows, "issue target (case 1)", "RMSE proposed / tuned PID")["verdict"] == "partly"
    # the ablation is far better: the FN-GS adds nothing
    assert _row(rows, "Fig. 6 (case 1)", "RMSE proposed / FF-NN + PID")["verdict"] == "does not"
    # scenarios that were not evaluated are reported, not guessed
    assert _row(rows, "Fig. 7 (case 2)", "coupling index proposed / tuned PID")["verdict"] == "not measured"
    assert all(r["verdict"] == "not measured" for r in rows if r["source"].endswith("(experiment)"))


def test_step_claims_and_the_saturation_note():
    runs = [[_result("case3_step", {
        "fnn": {"rmse": [0.1], "overshoot": [2.0 + 0.1 * i], "settling_time": [0.3], "saturation_fraction": [0.7]},
        "pid": {"rmse": [0.1], "overshoot": [20.0], "settling_time": [0.6], "saturation_fraction": [0.7]},
        "mrgs": {"rmse": [0.1], "overshoot": [1.0], "settling_time": [0.25], "saturation_fraction": [0.0]}})]
        for i in range(5)]
    rows = paper_claims(_metrics(runs), None)
    assert _row(rows, "Fig. 8 (case 3)", "overshoot of the proposed controller [%]")["verdict"].startswith("holds")
    assert _row(rows, "Fig. 8 (case 3)", "2 % settling time proposed / tuned PID")["verdict"].startswith("holds")
    mrgs = _row(rows, "Fig. 8 (case 3)", "2 % settling time proposed / MRGS")
    assert mrgs["verdict"] == "does not" and mrgs["intervals"][0]["mean"] == pytest.approx(1.2)
    assert mrgs["note"] == "the proposed controller is at its actuator limit 70 % of the time: the limit decides"


def test_experiment_claims_payload_lag_reversal_optimal():
    sine = [_result("experiment_sine", {
        "fnn": {"rmse": [0.03], "reversal_rmse": [0.01], "lag": [0.001]},
        "ffnn": {"rmse": [0.05], "reversal_rmse": [0.04], "lag": [-0.004 - 0.0001 * i]},
        "pid": {"rmse": [0.06], "reversal_rmse": [0.02], "lag": [0.02]},
        "optimal": {"rmse": [0.029]}}) for i in range(5)]
    payload = [_result("experiment_payload", {"fnn": {"rmse": [0.03 * (1.1 + 0.01 * i)]}}) for i in range(5)]
    rows = paper_claims(None, _metrics([[s, p] for s, p in zip(sine, payload)]))
    lag = _row(rows, "Fig. 10 (experiment)", "|lag| FF-NN alone / |lag| tuned PID")
    assert lag["intervals"][0]["mean"] == pytest.approx(0.0042 / 0.02) and lag["verdict"] == "holds"
    assert _row(rows, "Fig. 11 (experiment)", "error at velocity reversals, proposed / FF-NN alone")["verdict"] == \
        "holds"
    pay = _row(rows, "Fig. 12 (experiment)", "RMSE with / without the payload (proposed)")
    assert pay["intervals"][0]["mean"] == pytest.approx(1.12) and pay["verdict"] == "holds"
    opt = _row(rows, "issue target (experiment)", "RMSE proposed / optimal row")
    assert opt["intervals"][0]["mean"] == pytest.approx(0.03 / 0.029) and opt["verdict"] == "holds"


def test_robustness_worst_cell_over_the_nominal_point():
    points = [{"payload": p, "friction_scale": f, "inertia_scale": 1.0} for p in (0.0, 1.0) for f in (1.0, 3.0)]
    runs = [[_result("robustness", {"fnn": {"rmse": [1.0, 1.0]}}, grid={"points": points,
                                                                       "rmse": {"fnn": [1.0, 2.5, 1.2, 3.0 + i]}})]
            for i in range(5)]
    row = _row(paper_claims(_metrics(runs), None), "robustness grid", "worst grid RMSE / nominal-point RMSE (proposed)")
    assert row["intervals"][0]["mean"] == pytest.approx(5.0) and row["verdict"] == "does not"


def test_robustness_no_feasible_cell_lost():
    """Counts the cells the optimal row tracks and the proposed controller loses; an infeasible lost cell is not one."""
    points = [{"payload": p, "friction_scale": 1.0, "inertia_scale": 1.0} for p in (0.0, 1.0, 2.0)]

    def run(lost):
        grid = {"points": points, "rmse": {"fnn": [1e-4, 1e-3, 0.2]}, "feasible": [True, True, False],
                "lost": {"fnn": lost}}
        return [_result("robustness", {"fnn": {"rmse": [1.0, 1.0]}}, grid=grid)]

    quantity = "feasible cells the proposed controller loses (count)"
    ok = _row(paper_claims(_metrics([run([False, False, True])] * 5), None), "issue target (robustness)", quantity)
    assert ok["intervals"][0]["mean"] == 0 and ok["verdict"] == "holds"
    bad = _row(paper_claims(_metrics([run([False, True, True])] * 5), None), "issue target (robustness)", quantity)
    assert bad["intervals"][0]["mean"] == 1 and bad["verdict"] == "does not"
    no_optimal = [[_result("robustness", {"fnn": {"rmse": [1.0, 1.0]}}, grid={"points": points, "rmse": {}})]]
    row = _row(paper_claims(_metrics(no_optimal), None), "issue target (robustness)", quantity)
    assert row["verdict"] == "not measured"


def test_table_and_command_line(tmp_path, capsys):
    runs = [[_result("case1_sine", {"fnn": {"rmse": [1e-4, 1e-4]}, "pid": {"rmse": [1e-3 * (1 + 0.1 * i)] * 2}})]
            for i in range(3)]
    (tmp_path / "metrics.json").write_text(json.dumps(_metrics(runs)))
    main(["--simulation", str(tmp_path), "--out", str(tmp_path / "claims.md")])
    out = capsys.readouterr().out
    assert out.startswith("| paper | claim |") and (tmp_path / "claims.md").read_text().strip() == out.strip()
    assert len(out.strip().splitlines()) == 2 + len(CLAIMS)
    assert format_claims(paper_claims(_metrics(runs), None)) == out.strip()
    with pytest.raises(SystemExit, match="does not exist"):
        main(["--simulation", str(tmp_path / "nowhere")])


def test_one_run_metrics_are_read_too():
    one = {"scenarios": [_result("case1_sine", {"fnn": {"rmse": [1.0]}}), _result("case3_step", {})]}
    assert sorted(runs_by_scenario(one)) == ["case1_sine", "case3_step"]
    assert list(runs_by_scenario(_result("case1_sine", {}))) == ["case1_sine"]


def test_several_evaluations_of_one_part_are_merged(tmp_path, capsys):
    """One evaluate.py call per scenario: the experiment's claims read both."""
    sine = [[_result("experiment_sine", {"fnn": {"rmse": [0.03]}, "optimal": {"rmse": [0.01]}})] for _ in range(3)]
    payload = [[_result("experiment_payload", {"fnn": {"rmse": [0.033]}})] for _ in range(3)]
    for name, runs in (("sine", sine), ("payload", payload)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.json").write_text(json.dumps(_metrics(runs)))
    main(["--experiment", str(tmp_path / "sine"), str(tmp_path / "payload")])
    rows = paper_claims(None, [_metrics(sine), _metrics(payload)])
    assert _row(rows, "Fig. 12 (experiment)", "RMSE with / without the payload (proposed)")["verdict"] == "holds"
    assert _row(rows, "issue target (experiment)", "RMSE proposed / optimal row")["verdict"] == "does not"
    assert "| Fig. 12 (experiment) |" in capsys.readouterr().out


def test_saturation_note_gives_the_optimal_rows_share():
    sat = [[_result("experiment_sine", {"fnn": {"rmse": [0.04], "saturation_fraction": [0.5 + 0.02 * i]},
                                        "optimal": {"rmse": [0.002], "saturation_fraction": [0.49]}})]
           for i in range(5)]
    row = _row(paper_claims(None, _metrics(sat)), "issue target (experiment)", "RMSE proposed / optimal row")
    assert row["verdict"] == "does not" and row["intervals"][0]["mean"] == pytest.approx(20.0)
    # the mean over seeds (54 %), not the worst seed; with the optimal row's share, no "the limit decides"
    assert row["note"] == "the proposed controller is at its actuator limit 54 % of the time, the optimal row 49 %"


def test_a_step_that_never_settles_fails_the_settling_claims():
    runs = [[_result("case3_step", {
        "fnn": {"rmse": [0.1], "overshoot": [2.0], "settling_time": [0.2 if i < 3 else None]},
        "pid": {"rmse": [0.1], "overshoot": [20.0], "settling_time": [0.6]},
        "mrgs": {"rmse": [0.1], "overshoot": [1.0], "settling_time": [0.5]}})] for i in range(5)]
    rows = paper_claims(_metrics(runs), None)
    pid = _row(rows, "Fig. 8 (case 3)", "2 % settling time proposed / tuned PID")
    assert pid["intervals"][0]["n"] == 3 and pid["intervals"][0]["high"] < 1  # the 3 seeds that settled are faster
    assert pid["verdict"] == "does not" and "j0 undefined in some seeds" in pid["note"]
    assert "0.333 [0.333, 0.333] (n = 3)" in format_claims(rows)


def test_pipes_in_cells_are_escaped():
    table = format_claims(paper_claims(None, None))
    lag = [line for line in table.splitlines() if line.startswith("| Fig. 10")][0]
    assert "\\|lag\\| FF-NN alone" in lag and lag.replace("\\|", "").count("|") == 8
