#!/usr/bin/env python
"""Torch ops (aten dispatches) and wall time per control step of ``simulate``, eager, batch 1.

At small batch a rollout's cost is per-op overhead, so the op count of one control step is the
number to drive down. Counted with a ``TorchDispatchMode`` over a 40-step rollout (no_grad,
float64, one thread), divided by the steps; the time is the best of three runs. Uses only
``simulate`` and the public constructors, so the same script measures an older checkout
(``PYTHONPATH=<checkout> python benchmarks/step_ops.py``), which is how the README's "before"
column was made.

    python benchmarks/step_ops.py [--out benchmarks/results/step_ops.json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

import fnn_torch
from fnn_torch import make_plant, reference
from fnn_torch.controllers import ComputedTorque
from fnn_torch.ffnn import FFNN
from fnn_torch.fuzzy import FNGS
from fnn_torch.proposed import FNNController
from fnn_torch.rollout import simulate

STEPS = 40
CONTROL_DT = 2e-3  # s


class OpCounter(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.count = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.count += 1
        return func(*args, **(kwargs or {}))


def measure(name, plant, controller, dt, integrator):
    t = torch.arange(STEPS, dtype=torch.float64) * CONTROL_DT
    ref = reference.sine(t, batch=1, dof=plant.dof, amplitude=math.radians(1.0), omega=1.0)
    run = lambda: simulate(plant, controller, ref, dt=dt, control_dt=CONTROL_DT, integrator=integrator)  # noqa: E731
    with torch.no_grad():
        run()
        counter = OpCounter()
        with counter:
            run()
        best = math.inf
        for _ in range(3):
            t0 = time.perf_counter()
            run()
            best = min(best, time.perf_counter() - t0)
    return {"case": name, "ops_per_step": round(counter.count / STEPS), "us_per_step": round(best / STEPS * 1e6)}


def cases():
    two, puma = fnn_torch.load_robot("two_link"), fnn_torch.load_robot("puma560")
    ctc = ComputedTorque(two, kp=[100.0, 100.0], ki=[10.0, 10.0], dt=CONTROL_DT)
    fnn_servo = FNNController(FFNN(2, bias=True), FNGS(2, kp=30.0, ki=5.0, kv=3.0), mode="servo")
    fnn_torque = FNNController(FFNN(2, bias=True), FNGS(2, kp=30.0, ki=5.0, kv=3.0), nominal=two, mode="torque")
    servo_plant = make_plant(two, "servo", friction=("viscous", "stribeck"))
    return [
        ("two_link, torque, computed torque, semi-implicit 1 ms", make_plant(two, "torque"), ctc, 1e-3, "semi_implicit"),
        ("two_link, torque, computed torque, RK4 1 ms", make_plant(two, "torque"), ctc, 1e-3, "rk4"),
        ("two_link, servo, FF-NN + FN-GS, semi-implicit 2 ms (training step)", servo_plant, fnn_servo, 2e-3, "semi_implicit"),
        ("two_link, torque, FF-NN + decoupled FN-GS, semi-implicit 1 ms", make_plant(two, "torque"), fnn_torque, 1e-3, "semi_implicit"),
        ("puma560, torque, computed torque, semi-implicit 1 ms", make_plant(puma, "torque"), ComputedTorque(puma, kp=100.0, ki=10.0, dt=CONTROL_DT), 1e-3, "semi_implicit"),
    ]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="JSON output (default: print only)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows = [measure(*c) for c in cases()]
    for r in rows:
        print(f"{r['case']:70s} {r['ops_per_step']:5d} ops {r['us_per_step']:6d} us")
    if args.out:
        load = os.getloadavg()
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"torch": torch.__version__, "load_average": load, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
