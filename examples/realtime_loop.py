#!/usr/bin/env python
"""An exported controller driving the simulated plant at a wall-clock rate (default 500 Hz, 2 ms).

    python examples/realtime_loop.py                                   # export a fresh controller, run 5 s
    python examples/realtime_loop.py --export outputs/export/<dir> --duration 10
    python examples/realtime_loop.py --rate 1000 --format numpy

Each period k starts at its absolute deadline ``t0 + k T`` (sleep until ``--spin-us`` before it, then
spin), so lateness does not accumulate. In the period the loop measures the plant, calls the
exported ``step`` (the part a robot runs) and advances the package's torch plant by one period
(the part the robot's physics does). Reported at the end: the period jitter (actual start-to-start
period minus T: p50 / p99 / max), the controller step's and the whole cycle's compute time, the
deadline misses (a cycle whose work overran its period), the refused steps, and the tracking RMSE. ``--spin-us 2000``
busy-waits the whole period (no sleep: on a VM a sleeping core wakes slowly, and the step after it runs
several times slower); ``--cpu`` pins the loop to one core, ``--fifo`` asks for SCHED_FIFO (then keep
some sleep: Linux throttles a FIFO task that never sleeps, 50 ms in every second by default).

A refused step (the export's ``ExportRuntimeError``: a non-finite measurement, or finite inputs whose u
would not be finite) is handled as a robot should: hold the last safe command for that period, ``reset()``
the controller's integral, and go on; with no safe command yet, or ``--max-refused`` refusals in a row,
stop (a robot would brake there). A damaged or edited export is refused when it loads.

Without ``--export`` the controller is built here: the proposed FF-NN + FN-GS for the servo two_link
of the paper's Table 2 plant, its FF-NN fitted on the nominal servo's inverse dynamics (stage 1,
``fnn_torch.learn.training.fit_ffnn``, about a second), its FN-GS at the initial gains of
conf/controller/fnn.yaml; then exported with ``fnn_torch.run.export`` into a temporary directory.
The plant is conf/plant/paper_table2.yaml (servo) or conf/plant/torque.yaml (torque), by the
export's mode, for the robot the manifest names. Garbage collection is off during the loop.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # run from a checkout without installing

import fnn_torch  # noqa: E402
from fnn_torch.run.experiment import build_plant  # noqa: E402
from fnn_torch.run.export import ExportError, export_controller, load_exported  # noqa: E402
from fnn_torch.sim.rollout import LoopState, StepInputs, Timing, control_step  # noqa: E402


def conf(name: str) -> dict:
    return yaml.safe_load((ROOT / "conf" / f"{name}.yaml").read_text())


def fresh_export(out_dir: Path, fmt: str, dt: float) -> Path:
    """The proposed controller for the servo two_link (FF-NN fitted on the nominal inverse servo), exported."""
    from fnn_torch.control.ffnn import FFNN
    from fnn_torch.control.fuzzy import FNGS
    from fnn_torch.control.proposed import FNNController
    from fnn_torch.learn.training import ffnn_targets, fit_ffnn
    from fnn_torch.sim.reference import multisine, time_grid

    robot = fnn_torch.load_robot("two_link")
    plant = build_plant(conf("plant/paper_table2"), robot, {})
    n, section = robot.dof, conf("controller/fnn")
    ref = multisine(time_grid(60.0, 0.01, dtype=torch.float64), dof=n, amplitudes=(0.4, 0.1, 0.03),
                    omegas=(0.7, 2.3, 6.1))
    q, qd, qdd = (x[:, 0] for x in (ref.q, ref.qd, ref.qdd))  # (N, n) samples of stage 1
    with torch.no_grad():
        target = ffnn_targets(plant, q, qd, qdd)
    ffnn = FFNN(n, hidden=section["ffnn"]["hidden"], bias=section["ffnn"]["bias"], seed=0,
                input_scale=torch.stack([q, qd, qdd], -1).std(0), output_scale=target.std(0))
    fit_ffnn(ffnn, (q, qd, qdd), target, iterations=1500, lr=0.02)
    s = section["fngs"]
    fngs = FNGS(n, error_scale=s["error_scale"], rate_scale=s["rate_scale"], centers=s["centers"], width=s["width"],
                membership=s["membership"], use_table1=s["use_table1"], dt=dt, integral_limit=s["integral_limit"],
                **s["gains"]["servo"])
    return export_controller(FNNController(ffnn, fngs, mode="servo"), robot, "servo", out_dir, fmt, name="fnn")


def wait_until(deadline: float, spin: float) -> float:
    """Sleep until ``spin`` s before ``deadline`` (perf_counter s), then busy-wait; the time it returned."""
    remaining = deadline - time.perf_counter() - spin
    if remaining > 0:
        time.sleep(remaining)
    while (now := time.perf_counter()) < deadline:
        pass
    return now


class Held:
    """The command computed outside, held by the plant's zero-order hold (the rollout's controller slot)."""

    def __init__(self, dof: int, dt: float):
        self.dof, self.dt, self.u = dof, dt, None

    def __call__(self, state, ref, meas):
        return self.u, state, {}


def percentiles(x_us: np.ndarray, sign: str = "") -> str:
    f = f"{sign}8.1f"
    return f"p50 {np.percentile(x_us, 50):{f}} µs, p99 {np.percentile(x_us, 99):{f}} µs, max {x_us.max():{f}} µs"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--export", type=Path, help="an export dir (python export.py ...); default: export a fresh one")
    ap.add_argument("--format", choices=("numpy", "numba"), default="numba", help="of the fresh export")
    ap.add_argument("--robot", help="the simulated arm: a built-in name or a URDF path (default: the export's robot "
                                    "name, a built-in)")
    ap.add_argument("--duration", type=float, default=5.0, help="s of wall-clock control")
    ap.add_argument("--rate", type=float, default=500.0, help="control rate, Hz (must match the export's dt)")
    ap.add_argument("--amplitude", type=float, default=0.3, help="rad, reference sine on every joint")
    ap.add_argument("--omega", type=float, default=2.0, help="rad/s, its frequency")
    ap.add_argument("--spin-us", type=float, default=300.0, help="µs before each deadline to stop sleeping and spin")
    ap.add_argument("--substeps", type=int, default=2, help="plant integration steps per period (semi-implicit)")
    ap.add_argument("--max-refused", type=int, default=10,
                    help="refused steps in a row (held commands) before the loop stops, as a robot would brake")
    ap.add_argument("--cpu", type=int, help="pin the process to this CPU (Linux sched_setaffinity)")
    ap.add_argument("--fifo", type=int, metavar="PRIORITY",
                    help="run under SCHED_FIFO at this priority, 1-99 (Linux; root or CAP_SYS_NICE)")
    args = ap.parse_args(argv)
    if not (args.duration > 0 and args.rate > 0 and args.substeps >= 1 and args.max_refused >= 1):
        ap.error(f"--duration, --rate, --substeps and --max-refused must be positive, got {args.duration}, "
                 f"{args.rate}, {args.substeps}, {args.max_refused}")
    torch.set_num_threads(1)
    period = 1.0 / args.rate

    with tempfile.TemporaryDirectory() as tmp:
        if args.export is None:
            t0 = time.perf_counter()
            export_dir = fresh_export(Path(tmp) / "fnn", args.format, period)
            print(f"exported a fresh controller into {export_dir} in {time.perf_counter() - t0:.1f} s")
        else:
            export_dir = args.export
        try:
            ctrl = load_exported(export_dir)  # checked: hashes, and the manifest against the parameters
        except ExportError as exc:
            ap.error(str(exc))
        m = ctrl.manifest
        if abs(ctrl.dt - period) > 1e-9:  # ctrl.dt: the period the integral advances by
            ap.error(f"--rate {args.rate} Hz is a period of {period} s, but the export integrates with "
                     f"dt = {ctrl.dt} s; use --rate {1 / ctrl.dt:g}")
        try:
            robot = fnn_torch.load_robot(args.robot or m["robot"]["name"])
        except (ValueError, OSError) as exc:
            ap.error(f"cannot load the arm to simulate ({exc}); give --robot <built-in name or URDF path>")
        if robot.fingerprint() != m["robot"]:
            print(f"note: the plant's {robot.name} differs from the export's nominal model {m['robot']} "
                  "(locked joints or another URDF): the loop still runs", file=sys.stderr)
        if robot.dof != m["dof"]:
            ap.error(f"the export has {m['dof']} joints, the robot {robot.name!r} {robot.dof}")
        plant = build_plant(conf("plant/paper_table2" if m["mode"] == "servo" else "plant/torque"), robot, {})
        print(f"{m['controller']} ({m['mode']} mode, {robot.name}: {', '.join(m['joint_names'])}), format "
              f"{m['format']}{f', loaded in {ctrl.compile_s:.2f} s' if m['format'] == 'numba' else ''}")
        realtime_setup(args)
        try:
            run(ctrl, plant, args, period)
        except FloatingPointError as exc:  # stopped: refused steps in a row, or the closed loop diverged
            print(f"error: {exc}", file=sys.stderr)
            return 1
    return 0


def realtime_setup(args) -> None:
    """Optional CPU pinning and real-time scheduling; says what it did or why it could not."""
    if args.cpu is not None:
        try:
            os.sched_setaffinity(0, {args.cpu})
            print(f"pinned to CPU {args.cpu}")
        except (AttributeError, OSError, ValueError) as exc:
            print(f"note: could not pin to CPU {args.cpu}: {exc}", file=sys.stderr)
    if args.fifo is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.fifo))
            print(f"SCHED_FIFO priority {args.fifo}")
        except (AttributeError, OSError, ValueError) as exc:
            print(f"note: could not switch to SCHED_FIFO {args.fifo}: {exc}", file=sys.stderr)


def run(ctrl, plant, args, period: float) -> None:
    n, steps = plant.dof, int(round(args.duration / period))
    t = torch.arange(steps + 1, dtype=torch.float64) * period
    ref = fnn_torch.sim.reference.sine(t, dof=n, amplitude=args.amplitude, omega=args.omega)
    timing, held = Timing(period / args.substeps, period, "semi_implicit"), Held(n, period)
    friction = plant.friction_params()
    state = LoopState(ref.q[0].clone(), ref.qd[0].clone(), {})
    refs = [tuple(x[k, 0].numpy() for x in (ref.q, ref.qd, ref.qdd)) for k in range(steps)]
    starts, compute, cycle = np.empty(steps), np.empty(steps), np.empty(steps)
    err = np.empty((steps, n))
    spin = args.spin_us * 1e-6
    refused_error = getattr(ctrl, "ExportRuntimeError", ValueError)  # ValueError: an export of format 1
    u_safe, refused, in_a_row = None, 0, 0
    gc.collect()
    gc.disable()
    try:
        with torch.no_grad():
            t_start = time.perf_counter() + 0.01
            for k in range(steps):
                deadline = t_start + k * period
                starts[k] = wait_until(deadline, spin)
                q_m, qd_m, _ = plant.measure(state.q, state.qd)
                err[k] = refs[k][0] - state.q[0].numpy()  # e = q_ref - q at the start of period k
                q_now, qd_now = q_m[0].numpy(), qd_m[0].numpy()
                c0 = time.perf_counter()
                try:
                    u = ctrl.step(q_now, qd_now, *refs[k])  # the robot's part
                    u_safe, in_a_row = u, 0
                except refused_error as exc:  # never a non-finite u: hold the last safe one, restart the integral
                    refused, in_a_row = refused + 1, in_a_row + 1
                    ctrl.reset()
                    if u_safe is None or in_a_row >= args.max_refused:
                        raise FloatingPointError(f"step {k} (t = {k * period:.3f} s) refused {in_a_row} time(s) in a "
                                                 f"row, stopping (a robot would brake here): {exc}") from None
                    u = u_safe
                    if refused == 1:
                        print(f"note: step {k} refused, holding the last safe command: {exc}", file=sys.stderr)
                compute[k] = time.perf_counter() - c0
                held.u = torch.from_numpy(u).unsqueeze(0)
                inputs = StepInputs(tuple(x[k] for x in (ref.q, ref.qd, ref.qdd)))
                state, _ = control_step(plant, held, state, inputs, timing, friction)
                cycle[k] = time.perf_counter() - starts[k]
                if not np.isfinite(err[k]).all():
                    raise FloatingPointError(f"the closed loop diverged at step {k} (t = {k * period:.3f} s)")
    finally:
        gc.enable()
    jitter = (np.diff(starts) - period) * 1e6  # µs
    misses = int((cycle > period).sum())
    print(f"{args.rate:g} Hz for {args.duration:g} s: {steps} periods (plant: {args.substeps} semi-implicit "
          f"substeps per period, torch)")
    print(f"period jitter (actual period - {period * 1e3:g} ms): {percentiles(jitter, '+')}")
    print(f"controller step:                  {percentiles(compute * 1e6)}")
    print(f"cycle (step + simulated plant):   {percentiles(cycle * 1e6)}")
    print(f"deadline misses: {misses} of {steps} cycles overran the {period * 1e3:g} ms period "
          f"(controller step alone: {int((compute > period).sum())})")
    print(f"refused steps: {refused} of {steps} (each held the last safe command and reset the integral)")
    rmse = np.sqrt((err ** 2).mean(0))
    print(f"tracking RMSE = {float(rmse.mean()):.3e} rad (mean over joints); per joint "
          f"[{', '.join(f'{r:.3e}' for r in rmse)}] rad, {math.degrees(float(rmse.max())):.3g} deg at most; "
          f"sine {args.amplitude:g} rad at {args.omega:g} rad/s")


if __name__ == "__main__":
    raise SystemExit(main())
