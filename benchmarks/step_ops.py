#!/usr/bin/env python
"""Torch ops (aten dispatches) and µs per control step of ``simulate``: eager, batch 1, float64, one thread.

Ops are counted by a ``TorchDispatchMode`` over a 40-step no_grad rollout; ``us_per_step`` is that rollout's
best block (median and IQR beside it). Plants, steps and the sine come from ``conf/``. Only public API is
used, so ``PYTHONPATH=<old checkout> python benchmarks/step_ops.py`` measures an older release. The JSON is
written with --out FILE (or --quick) only.
"""

from __future__ import annotations

import harness
import torch
from torch.utils._python_dispatch import TorchDispatchMode

import fnn_torch
from fnn_torch import reference
from fnn_torch.control.controllers import ComputedTorque
from fnn_torch.control.ffnn import FFNN
from fnn_torch.control.fuzzy import FNGS
from fnn_torch.control.proposed import FNNController
from fnn_torch.run.experiment import build_plant
from fnn_torch.sim.rollout import simulate

STEPS = 40
TIMING = harness.conf("timing/default")
CONTROL_DT, TRAIN_DT, EVAL_DT = TIMING["train"]["control_dt"], TIMING["train"]["dt"], TIMING["eval"]["dt"]  # s
SINE = harness.conf("scenario/case1_sine", "reference")  # 1 deg, 1 rad/s


class OpCounter(TorchDispatchMode):
    count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += 1
        return func(*args, **(kwargs or {}))


def cases():
    """(name, plant, controller, dt, integrator): the benchmark's gains, the configured plants and steps."""
    two, puma = fnn_torch.load_robot("two_link"), fnn_torch.load_robot("puma560")
    torque = lambda robot: build_plant(harness.conf("plant/torque"), robot, {})
    ctc = ComputedTorque(two, kp=[100.0, 100.0], ki=[10.0, 10.0], dt=CONTROL_DT)
    fnn = lambda **kw: FNNController(FFNN(2, bias=True), FNGS(2, kp=30.0, ki=5.0, kv=3.0, dt=CONTROL_DT), **kw)
    ev, tr = f"{EVAL_DT * 1e3:g} ms", f"{TRAIN_DT * 1e3:g} ms"
    return [
        (f"two_link, torque, computed torque, semi-implicit {ev}", torque(two), ctc, EVAL_DT, "semi_implicit"),
        (f"two_link, torque, computed torque, RK4 {ev}", torque(two), ctc, EVAL_DT, "rk4"),
        (f"two_link, servo, FF-NN + FN-GS, semi-implicit {tr} (training step)",
         build_plant(harness.conf("plant/paper_table2"), two, {}), fnn(mode="servo"), TRAIN_DT, "semi_implicit"),
        (f"two_link, torque, FF-NN + decoupled FN-GS, semi-implicit {ev}", torque(two),
         fnn(nominal=two, mode="torque"), EVAL_DT, "semi_implicit"),
        (f"puma560, torque, computed torque, semi-implicit {ev}", torque(puma),
         ComputedTorque(puma, kp=100.0, ki=10.0, dt=CONTROL_DT), EVAL_DT, "semi_implicit"),
    ]


def measure(args, save) -> dict:
    torch.set_num_threads(1)
    bench, machine, rows = harness.Bench(0.05 if args.quick else 0.5), harness.machine_info(quick=args.quick), []
    for name, plant, controller, dt, integrator in cases():
        t = torch.arange(STEPS, dtype=torch.float64) * CONTROL_DT
        ref = reference.sine(t, batch=1, dof=plant.dof, amplitude=SINE["amplitude"], omega=SINE["omega"])
        run = lambda: simulate(plant, controller, ref, dt=dt, control_dt=CONTROL_DT, integrator=integrator)
        with torch.no_grad():
            run()
            with OpCounter() as counter:
                run()
            t = bench(run)
        us = lambda s: round(s / STEPS * 1e6)
        rows.append({"case": name, "ops_per_step": round(counter.count / STEPS), "us_per_step": us(t["min_s"]),
                     "us_per_step_median": us(t["median_s"]), "us_per_step_iqr": us(t["iqr_s"]),
                     "contended": t["contended"]})
    machine["loadavg_end"] = harness.load_check("end")
    return {"torch": torch.__version__, "load_average": machine["loadavg_start"], "machine": machine, "rows": rows}


def report(result: dict) -> str:
    rows = [[r["case"], r["ops_per_step"], r["us_per_step"], r.get("us_per_step_median", ""),
             r.get("us_per_step_iqr", ""), "yes" if r.get("contended") else ""] for r in result["rows"]]
    return harness.markdown(["control step", "ops", "µs (best)", "µs (median)", "µs (IQR)", "contended"], rows)


if __name__ == "__main__":
    raise SystemExit(harness.main("step_ops", __doc__, measure, report, write_default=False))  # JSON with --out
