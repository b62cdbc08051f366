"""Closed-loop rollout: controller ⇄ plant, zero-order hold, fixed-step integration.

The only module that sees both the plant side and the controller side (SPEC §2). At each
control instant t_k = k T_c the sensor measures the plant, the controller computes u_k from the
measurement and the reference sample k, and u_k is held for the ``T_c / h`` integration steps
of the interval (ZOH). Everything is differentiable w.r.t. controller parameters, plant
parameters and initial state; ``truncate_every`` (truncated BPTT) and ``checkpoint_every``
(gradient checkpointing per segment) bound the memory of long horizons.

Shapes: trajectories are time-first, (T, B, n), with T the number of control instants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import torch
from torch.utils.checkpoint import checkpoint

from .integrators import get_integrator
from .plant import Plant
from .reference import Reference

__all__ = ["Trajectory", "simulate", "SimulationError"]


class SimulationError(FloatingPointError):
    """The plant state became non-finite; the message names the step, time and batch element."""


@dataclass
class Trajectory:
    """A closed-loop run sampled at the control instants (time-first tensors)."""

    t: torch.Tensor  # (T,), s
    q: torch.Tensor  # (T, B, n) true joint positions
    qd: torch.Tensor  # (T, B, n)
    qdd: torch.Tensor  # (T, B, n) at the start of each control interval
    q_ref: torch.Tensor  # (T, B, n)
    qd_ref: torch.Tensor  # (T, B, n)
    qdd_ref: torch.Tensor  # (T, B, n)
    u: torch.Tensor  # (T, B, n) controller output (torque or position command)
    tau: torch.Tensor  # (T, B, n) actuator torque at the start of each interval
    q_meas: torch.Tensor  # (T, B, n) what the controller saw
    info: dict[str, torch.Tensor] = field(default_factory=dict)  # controller diagnostics, (T, B, k)

    @property
    def error(self) -> torch.Tensor:
        """Tracking error e = q_ref - q (T, B, n)."""
        return self.q_ref - self.q

    def detach(self) -> "Trajectory":
        out = {f.name: getattr(self, f.name).detach() for f in fields(self) if f.name != "info"}
        return Trajectory(**out, info={k: v.detach() for k, v in self.info.items()})


def _flatten(state: dict[str, torch.Tensor]) -> tuple[list[str], list[torch.Tensor]]:
    keys = sorted(state)
    return keys, [state[k] for k in keys]


def simulate(
    plant: Plant,
    controller,
    reference: Reference,
    *,
    dt: float = 1e-3,
    control_dt: float | None = None,
    integrator: str = "rk4",
    q0: torch.Tensor | None = None,
    qd0: torch.Tensor | None = None,
    truncate_every: int | None = None,
    checkpoint_every: int | None = None,
    seed: int = 0,
    check_finite: bool = True,
) -> Trajectory:
    """Run ``controller`` on ``plant`` along ``reference`` and return the :class:`Trajectory`.

    ``reference`` is sampled at the control instants; its spacing is the control period
    ``control_dt`` (default 2 ms in the paper), which must be a whole multiple of the integration
    step ``dt`` (default 1 ms). ``q0``/``qd0`` (B, n) default to the reference's first sample.
    ``truncate_every=K`` detaches the state every K control steps (truncated BPTT);
    ``checkpoint_every=K`` recomputes each K-step segment in the backward pass instead of
    storing it. ``seed`` draws the sensor noise.
    """
    step = get_integrator(integrator)
    if not isinstance(reference, Reference):
        raise ValueError(f"reference must be a fnn_torch.reference.Reference, got {type(reference).__name__}")
    robot = plant.robot
    T, B, n = reference.q.shape
    if n != plant.dof:
        raise ValueError(f"reference has {n} joints but the plant {robot.name!r} has {plant.dof}")
    if getattr(controller, "dof", n) != n:
        raise ValueError(f"controller has {controller.dof} joints but the plant {robot.name!r} has {n}")
    ref_dt = reference.dt if T > 1 else (control_dt or 2e-3)
    control_dt = ref_dt if control_dt is None else control_dt
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"integration step dt must be a positive number of seconds, got {dt}")
    if abs(control_dt - ref_dt) > 1e-9 * max(1.0, ref_dt):
        raise ValueError(f"control_dt = {control_dt} s but the reference is sampled every {ref_dt} s; sample the reference at the control period")
    ratio = control_dt / dt
    substeps = round(ratio)
    if substeps < 1 or abs(ratio - substeps) > 1e-6:
        raise ValueError(f"control period {control_dt} s is not a whole multiple of the integration step {dt} s")
    ctrl_dt = getattr(controller, "dt", control_dt)
    if abs(ctrl_dt - control_dt) > 1e-9:
        raise ValueError(f"controller integrates with dt = {ctrl_dt} s but the control period is {control_dt} s")
    for name, k in (("truncate_every", truncate_every), ("checkpoint_every", checkpoint_every)):
        if k is not None and (not isinstance(k, int) or k < 1):
            raise ValueError(f"{name} must be a positive integer number of control steps or None, got {k!r}")
    plant_batch = plant.batch_shape
    if plant_batch not in ((), (B,), (1,)):
        raise ValueError(f"plant batch shape {tuple(plant_batch)} does not match the reference batch ({B},)")
    dtype, device = robot.dtype, robot.device
    if reference.q.dtype != dtype or reference.q.device != device:
        raise ValueError(f"reference is {reference.q.dtype} on {reference.q.device} but the plant is {dtype} on {device}")

    q = reference.q[0] if q0 is None else q0
    qd = reference.qd[0] if qd0 is None else qd0
    for name, x in (("q0", q), ("qd0", qd)):
        if x.shape != (B, n):
            raise ValueError(f"{name} must have shape ({B}, {n}), got {tuple(x.shape)}")
    q = q.to(dtype)
    qd = qd.to(dtype)

    # Everything random or time-varying is drawn up front: reproducible, and checkpoint-safe.
    gen = torch.Generator().manual_seed(int(seed))
    noise_q = (torch.randn(T, B, n, generator=gen, dtype=torch.float64) * plant.sensor_noise).to(dtype=dtype, device=device) if plant.sensor_noise > 0 else None
    noise_qd = (torch.randn(T, B, n, generator=gen, dtype=torch.float64) * plant.velocity_noise).to(dtype=dtype, device=device) if plant.velocity_noise > 0 else None
    if plant.disturbance is not None:
        t_fine = torch.arange(T * substeps, dtype=dtype, device=device) * dt
        disturbance = plant.disturbance.sample(t_fine, B, n).to(dtype=dtype, device=device)  # (T*substeps, B, n)
    else:
        disturbance = None
    friction = plant.friction_params()

    cstate = controller.init_state((B,), dtype=dtype, device=device)
    keys, cvals = _flatten(cstate)
    encoder = q if plant.backlash > 0 else None

    def control_step(k, q, qd, cvals, encoder):
        q_m, qd_m, encoder = plant.measure(q, qd, None if noise_q is None else noise_q[k],
                                           None if noise_qd is None else noise_qd[k], encoder)
        ref = (reference.q[k], reference.qd[k], reference.qdd[k])
        u, new_state, info = controller(dict(zip(keys, cvals)), ref, (q_m, qd_m))
        q_k, qd_k = q, qd
        qdd_k = tau_k = None
        for s in range(substeps):
            td = None if disturbance is None else disturbance[k * substeps + s]
            f = lambda q_, qd_: plant.acceleration(q_, qd_, u, td, friction)  # noqa: E731
            q, qd, qdd_s, tau_s = step(f, q, qd, dt)
            if s == 0:
                qdd_k, tau_k = qdd_s, tau_s
        _, new_vals = _flatten(new_state)
        record = (q_k, qd_k, qdd_k, u, tau_k, q_m, info)
        return q, qd, new_vals, encoder, record

    def segment(k0, k1, q, qd, cvals, encoder):
        records = []
        for k in range(k0, k1):
            q, qd, cvals, encoder, rec = control_step(k, q, qd, cvals, encoder)
            if check_finite:
                _check_finite(q, qd, k, reference.t)
            records.append(rec)
        return q, qd, cvals, encoder, records

    records = []
    seg = checkpoint_every or T
    k = 0
    while k < T:
        k1 = min(T, k + seg)
        if truncate_every is not None:
            k1 = min(k1, (k // truncate_every + 1) * truncate_every)
        if checkpoint_every is not None and torch.is_grad_enabled():
            q, qd, cvals, encoder, recs = _checkpointed_segment(segment, k, k1, q, qd, cvals, encoder)
        else:
            q, qd, cvals, encoder, recs = segment(k, k1, q, qd, cvals, encoder)
        records.extend(recs)
        k = k1
        if truncate_every is not None and k % truncate_every == 0:
            q, qd = q.detach(), qd.detach()
            cvals = [v.detach() for v in cvals]
            encoder = None if encoder is None else encoder.detach()

    stack = lambda i: torch.stack([r[i] for r in records])  # noqa: E731
    info_keys = records[0][6].keys()
    return Trajectory(
        t=reference.t, q=stack(0), qd=stack(1), qdd=stack(2), q_ref=reference.q, qd_ref=reference.qd,
        qdd_ref=reference.qdd, u=stack(3), tau=stack(4), q_meas=stack(5),
        info={key: torch.stack([r[6][key] for r in records]) for key in info_keys},
    )


def _checkpointed_segment(segment, k0, k1, q, qd, cvals, encoder):
    """Run ``segment`` under activation checkpointing; records are returned as flat tensors."""
    n_c = len(cvals)
    info_keys: list[str] = []

    def run(q, qd, *rest):
        cv, enc = list(rest[:n_c]), (rest[n_c] if encoder is not None else None)
        q, qd, cv, enc, recs = segment(k0, k1, q, qd, cv, enc)
        info_keys[:] = sorted(recs[0][6])
        flat = [torch.stack([r[i] for r in recs]) for i in range(6)]
        flat += [torch.stack([r[6][key] for r in recs]) for key in info_keys]
        return (q, qd, *cv, *([enc] if enc is not None else []), *flat)

    args = (q, qd, *cvals, *([encoder] if encoder is not None else []))
    out = checkpoint(run, *args, use_reentrant=False)
    q, qd = out[0], out[1]
    cvals = list(out[2:2 + n_c])
    pos = 2 + n_c
    if encoder is not None:
        encoder, pos = out[pos], pos + 1
    flat = out[pos:]
    recs = []
    for j in range(k1 - k0):
        info = {key: flat[6 + i][j] for i, key in enumerate(info_keys)}
        recs.append(tuple(flat[i][j] for i in range(6)) + (info,))
    return q, qd, cvals, encoder, recs


def _check_finite(q, qd, k, t):
    if bool(torch.isfinite(q).all() & torch.isfinite(qd).all()):
        return
    bad = ~(torch.isfinite(q).all(-1) & torch.isfinite(qd).all(-1))
    b = int(bad.reshape(-1).nonzero()[0])
    raise SimulationError(
        f"plant state became non-finite during control step {k} (t = {float(t[k]):.4f} s), batch element {b}: "
        f"q = {q.reshape(-1, q.shape[-1])[b].tolist()}, qd = {qd.reshape(-1, qd.shape[-1])[b].tolist()}; "
        "the controller output or the integration step is likely too large"
    )
