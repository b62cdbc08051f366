"""Simulated bench logs in the format ``train.py data=`` and ``identify.py data=`` read (fnn_torch/learn/logs.py).

A stand-in for a real arm's logger: the arm of ``--robot`` on the plant of ``--plant`` (the
``conf/plant`` options), its masses and inertias scaled by ``--inertia-scale`` and its friction by
``--friction-scale`` (so the "true" arm differs from its URDF, as a real one does), with encoder
noise of ``--noise-deg`` degrees. Each run is a PID (servo mode, position feed-forward) or a
computed-torque controller on the URDF's own model (torque mode) tracking a random smooth
reference, logged at the control period (``timing.train.control_dt``): t, the measured q, the commands
u, and the mode the file declares (``# mode: servo`` or ``torque``: what u is), which ``train.py data=``
and ``identify.py data=`` check against their ``plant.mode``.

    python examples/make_logs.py --robot one_link --out logs/one_link           # 3 runs of 12 s, CSV
    python examples/make_logs.py --robot two_link --plant torque --inertia-scale 1.2 --friction-scale 1.3 \\
        --out logs/two_link_torque --format npz
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from fnn_torch.control.controllers import PID, ComputedTorque
from fnn_torch.learn.logs import record_log, write_log
from fnn_torch.run.config import validate
from fnn_torch.run.experiment import build_experiment
from fnn_torch.sim.plant import randomize_plant
from fnn_torch.sim.reference import make_reference, time_grid

CONF = Path(__file__).resolve().parents[1] / "conf"


def bench_plant(robot: str, plant: str, noise_deg: float, inertia_scale: float, friction_scale: float):
    """(true plant, experiment) for the logs: the config's plant, the arm scaled away from its URDF."""
    arm = ["robot=urdf", f"robot.name={robot}"] if robot.endswith(".urdf") else [f"robot={robot}"]
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("train", overrides=[*arm, f"plant={plant}", f"plant.sensor_noise={math.radians(noise_deg)}",
                                          "scenario=arm_sine"])
    exp = build_experiment(validate(OmegaConf.to_container(cfg, resolve=True)))
    one = torch.ones(1, dtype=exp.dtype)
    true = randomize_plant(exp.plant, 1, values={"inertia_scale": inertia_scale * one,
                                                 "friction_scale": friction_scale * one})
    return true, exp


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--robot", default="one_link", help="built-in robot name or a URDF path")
    p.add_argument("--plant", default="paper_table2", help="a conf/plant option: paper_table2, servo or torque")
    p.add_argument("--out", required=True, help="directory to write the runs to (created; existing runs are kept)")
    p.add_argument("--runs", type=int, default=3, help="number of runs (files)")
    p.add_argument("--seconds", type=float, default=12.0, help="length of each run, s")
    p.add_argument("--amplitude", type=float, default=0.4, help="peak of the random smooth reference, rad")
    p.add_argument("--bandwidth", type=float, default=1.5, help="highest frequency of the reference, Hz")
    p.add_argument("--noise-deg", type=float, default=0.05, help="encoder noise (std), degrees")
    p.add_argument("--inertia-scale", type=float, default=1.0, help="true masses and inertias / the URDF's")
    p.add_argument("--friction-scale", type=float, default=1.0, help="true friction / the actuator YAML's")
    p.add_argument("--format", choices=("csv", "npz"), default="csv")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    plant, exp = bench_plant(args.robot, args.plant, args.noise_deg, args.inertia_scale, args.friction_scale)
    n, dt = exp.dof, exp.control_dt
    if plant.mode == "servo":
        ctrl = PID(kp=2.0, kd=0.05, dof=n, dt=dt, feedforward="position")
    else:
        ctrl = ComputedTorque(exp.nominal, kp=100.0, dt=dt)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t = time_grid(args.seconds, dt, dtype=exp.dtype)
    for k in range(args.runs):
        seed = args.seed * 1000 + k
        ref = make_reference("random_smooth", t, batch=1, dof=n, amplitude=args.amplitude, bandwidth=args.bandwidth,
                             n_components=6, seed=seed)
        log = record_log(plant, ctrl, ref, dt=dt / 2, control_dt=dt, seed=seed)
        path = write_log(out / f"run{k}.{args.format}", log["t"], log["q"], log["u"], joints=exp.nominal.joint_names,
                         mode=log["mode"])  # declared in the file: identify.py and train.py check it against plant=
        print(f"{path}: {log['t'].shape[0]} samples at {dt * 1e3:g} ms, {log['mode']} mode, "
              f"peak |u| {float(log['u'].abs().max()):.3g}")


if __name__ == "__main__":
    main()
