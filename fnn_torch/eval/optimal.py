"""The optimal row: the best open-loop plant input for a scenario, found on the exact plant (SPEC §9).

For a plant, a reference and the rollout's timing, :func:`optimal_input` finds the input sequence
u_k (zero-order held over each control period, (T, B, n) at the control instants like
``Trajectory.u``) that minimises the tracking error ``mean e²`` (the square of the RMSE of
:func:`fnn_torch.eval.metrics.tracking_metrics`, averaged over joints and batch) within the actuator
limits, and returns it with its trajectory through the real plant.

What the row bounds. It is what a controller could reach that knows the exact plant, the whole
future reference, and has no sensor noise: no controller of the table can do better on this
scenario's metric. What it does not say: it is not a feedback controller and it is not robust (it
is computed for this one plant and this one reference); sensor noise, encoder effects and a
disturbance T_d in the scenario are assumed away while optimising (the sensor is ideal and T_d = 0),
and only the reported trajectory is the final input played open loop through the real plant, so
under a disturbance the row can lose to feedback controllers and is no bound. The optimiser finds a
local optimum: the row's RMSE is an achievable upper bound on the true optimum, and a controller's
ratio to it (``rmse/opt`` in :func:`fnn_torch.eval.evaluation.format_table`) is a lower bound on the
true ratio. Where nothing saturates, the exact-model, sampled-error optimum is perfect tracking at
the control instants (the fully actuated arm is flat, and one held input per period can put each
joint exactly on its next sample), so the row sits at numerical zero there: the optimiser stops at
``rmse_floor`` and ratios to it are only "very large".

Limits. Torque mode: |u| ≤ ``plant.torque_limit``. Servo mode (eq. 9) the input is a position
command and the amplifier voltage ``V = K_a (K_p (u - q) - K_v q̇)`` saturates at the lowest of
``plant.servo.voltage_limit``, the actuator YAML's voltage limit and ``torque_limit / K_τ``. Both are
one box on ``z = u - c(x)``: ``c = 0`` in torque mode, ``c = q + (K_v/K_p) q̇`` in servo mode, where
``V = K_a K_p z`` at the control instant. The input is written ``u_k = c(x_k) + clamp(z_k, ±w)``
along the rollout, so it never leaves the limits (a projection onto the box at the state the input
meets); the returned ``u`` is the sequence this produced, a plain open-loop sequence
(:class:`OpenLoop` plays it back bit for bit).

Method.

1. Warm starts. *flat*: the arm is fully actuated, so the input that realises the reference exactly
   is the exact inverse model (:func:`fnn_torch.learn.training.ffnn_targets`, target "full": rigid body,
   friction, servo inverse of eq. 10). The input held over [t_k, t_k+1) should realise the motion of
   that interval, so u_k is the inverse's mean over the interval, the average of its values at t_k
   and t_k+1 (the interval midpoint to second order). *controller*: a given input sequence (e.g. the
   best controller's ``Trajectory.u``). Each is rolled, projected, through the plant; the better one
   starts the refinement.
2. Refinement, ``method="gauss_newton"`` (the one method): Gauss-Newton on ½ Σ e², in the iLQR form
   with the box above (box-DDP: Li & Todorov 2004; Tassa, Mansard & Todorov 2014). Each iteration
   linearises the exact control step (:func:`fnn_torch.sim.rollout.control_step`, by autograd) at every
   instant of the current trajectory in one batched call (every interval depends only on its own
   state and input), solves the linear-quadratic tracking problem ``min Σ ½|e_k - δq_k|² + ½ρ|δz_k|²``
   by a backward Riccati pass with the box (clamped inputs lose their feedback rows), and rolls the
   new input ``z_k = z̄_k + d_k + K_k (x_k - x̄_k)`` through the plant (:func:`~fnn_torch.sim.rollout.simulate`).
   ρ is Levenberg-Marquardt damping (Nielsen's update from the ratio of the actual to the predicted
   decrease); a step that does not lower the loss is rejected and retried with 10x the damping.
3. The row: the final input rolled open loop through the real plant (same ``dt``, integrator and control
   period as the controllers' rows); its RMSE is the reported one, ``OptimalResult.rmse``.

Why not gradient descent through the rollout (measured on the 2-core CPU, two_link servo, dt = 1 ms):
on case1_sine (10 s) one rollout takes ~2.7 s and a gradient by back-propagation through it ~7.5 s, so
20 L-BFGS iterations take minutes; optimising time windows in parallel, each from the previous
rollout's state, made the stitched loss 5x worse (the windows' end states disagree), and windows tied
to the previous rollout's end states stalled on the 0.5 rad step (loss -34 % in 54 s). L-BFGS on the
input over a 0.5 s step reached a loss of 0.0112 in 14 s where Gauss-Newton reached 0.0109 in 4 s, and
in torque mode (an open-loop double integrator) L-BFGS did not leave its warm start. A Gauss-Newton
iteration costs about one rollout (linearisation ~0.1 s, Riccati pass ~0.5 s on case 1).

Measured with the defaults, warm-started from the best of the PID / CTC / MRGS baselines, on the shared
2-core CPU (load ~4), Table 2 servo plant, dt = 1 ms, semi-implicit Euler, control period 2 ms:
case1_sine (10 s) 17 s, 4 iterations, RMSE 1.7e-10 / 2.3e-10 rad (the floor; MRGS 7.1e-5 / 4.8e-4);
case3_step (3 s) 19 s, 14 iterations, 0.0565 / 0.0211 rad (MRGS 0.103 / 0.085); experiment_sine on
puma560 joint 1 (5 s, 110 N m needed of 97.6) 39 s, 19 iterations, 2.36e-3 rad (CTC 2.87e-2).

Stopping, checked after each iteration: ``converged`` when the RMSE is below ``rmse_floor`` (default:
1e-8, or 100 eps of the dtype if larger, times the largest of the reference's range, its largest |q| and
1 mrad: perfect to numerical precision), or when the loss improved by less than ``tolerance`` per
iteration, relative, on average over the last ``window`` iterations (default 1e-3 over 3), or when no
damped step lowers the loss while the first model of that iteration predicted less than ``tolerance``
of it. It stops with ``converged`` False after ``max_iterations``, or earlier when no damped step lowers
the loss although the model predicted more (a kink of a saturation or of the friction, not an optimum).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass, field

import torch

from ..learn.training import ffnn_targets
from ..sim.plant import Plant
from ..sim.reference import Reference
from ..sim.rollout import (
    LoopState,
    SimulationError,
    StepInputs,
    Timing,
    Trajectory,
    control_step,
    resolve_timing,
    simulate,
)

__all__ = ["OpenLoop", "OptimalResult", "optimal_input", "flat_input", "input_box", "METHODS", "LINEARIZE_ELEMENTS"]

METHODS = ("gauss_newton",)
# Instants × batch elements linearised in one batched control step: bounds the graph the linearisation holds
# (about STEP_WORDS · BACKWARD_FACTOR numbers per element, joint and substep: ~0.5 GB for two joints at RK4 1 ms),
# so a robustness grid's 27 arms × 10 s cost the memory of one arm's 10 s.
LINEARIZE_ELEMENTS = 10_001
RHO_START = 1e2  # initial damping, relative to the mean squared one-step response of a position to the input
RHO_MIN, RHO_MAX = 1e-8, 1e10  # damping range; beyond RHO_MAX no step is found and the refinement stops


class OpenLoop:
    """Plays back an input sequence u (T, B, n): the controller interface, ignoring ref and meas.

    The step index lives in the controller state (``{"step": k}``), so the playback is a pure
    function of its state and stays right under autograd, checkpointing and truncation.
    """

    def __init__(self, u: torch.Tensor, dt: float):
        if not isinstance(u, torch.Tensor) or u.dim() != 3:
            raise ValueError(f"OpenLoop needs u of shape (T, B, n), got {getattr(u, 'shape', type(u).__name__)}")
        self.u, self.dof, self.dt = u, u.shape[-1], float(dt)

    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu") -> dict[str, torch.Tensor]:
        if tuple(batch_shape) != tuple(self.u.shape[1:-1]):
            raise ValueError(f"OpenLoop holds inputs for batch {tuple(self.u.shape[1:-1])}, "
                             f"the rollout has batch {tuple(batch_shape)}")
        return {"step": torch.zeros((), dtype=torch.int64, device=self.u.device)}

    def __call__(self, state, ref, meas):
        k = state["step"]
        return self.u[k], {"step": k + 1}, {}


class _Shooting:
    """The input while optimising: ``u_k = c(x_k) + clamp(z_k, ±w)`` (see the module docstring), with

    * ``u`` given: ``z_k = u_k - c(x_k)`` (a given sequence projected onto the limits);
    * ``z`` given: ``z_k`` itself, or with a step ``z_k + d_k + K_k (x_k - x̄_k)`` (Gauss-Newton).

    Records the clamped z_k in ``info["z"]``. Meant for a plant with an ideal sensor (meas = state).
    """

    def __init__(self, box, dt, dof, *, u=None, z=None, d=None, K=None, x_bar=None):
        self.center_gain, self.w = box
        self.u, self.z, self.d, self.K, self.x_bar = u, z, d, K, x_bar
        self.dt, self.dof = dt, dof

    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu"):
        return {"step": torch.zeros((), dtype=torch.int64, device=device)}

    def __call__(self, state, ref, meas):
        k = state["step"]
        q, qd = meas
        c = torch.zeros_like(q) if self.center_gain is None else q + self.center_gain * qd
        if self.u is not None:
            z = self.u[k] - c
        else:
            z = self.z[k]
            if self.d is not None:
                dx = torch.cat([q, qd], -1) - self.x_bar[k]  # (B, 2n)
                z = z + self.d[k] + (self.K[k] @ dx[..., None])[..., 0]
        z = torch.clamp(z, -self.w, self.w)  # passes the gradient on the bound itself
        return c + z, {"step": k + 1}, {"z": z}


@dataclass
class OptimalResult:
    """What :func:`optimal_input` found."""

    u: torch.Tensor  # (T, B, n) the input sequence, within the limits
    trajectory: Trajectory  # u rolled open loop through the real plant (the row)
    iterations: int  # refinement iterations run
    converged: bool  # stopped by the tolerance or the floor, not by max_iterations
    loss_history: list[float] = field(default_factory=list)  # mean e² (rad²): warm start, then each iteration
    method: str = "gauss_newton"  # refinement method (METHODS)
    warm_start: str = "flat"  # which warm start won: "flat" or "controller"
    tolerance: float = 1e-3  # relative improvement per iteration below which it converged
    rollouts: int = 0  # plant rollouts spent (warm starts, trials, final)

    @property
    def rmse(self) -> torch.Tensor:
        """(B, n) RMSE of the row's trajectory, rad."""
        return self.trajectory.error.pow(2).mean(0).sqrt()


def input_box(plant: Plant) -> tuple[torch.Tensor | None, torch.Tensor]:
    """(center gain, w): the limits as a box ``|u - c(x)| ≤ w`` (module docstring).

    Torque mode: (None, τ_max), c = 0. Servo mode: (K_v/K_p, V_max/(K_a K_p)), c = q + (K_v/K_p) q̇,
    with V_max the lowest of the servo's, the YAML's and the torque limit's voltage (inf: no limit).
    """
    a = plant.robot.actuators
    if plant.mode == "torque":
        return None, plant.torque_limit
    s = plant.servo
    v_max = torch.clamp(torch.minimum(a.voltage_limit, a.torque_limit / a.motor_constant), max=s.voltage_limit)
    return torch.full_like(v_max, s.kv / s.kp), v_max / (s.ka * s.kp)


def flat_input(plant: Plant, reference: Reference) -> torch.Tensor:
    """(T, B, n) the exact inverse model's input (target "full", eq. 10 in servo mode) held per interval.

    u_k is the inverse's mean over [t_k, t_k+1), the average of its values at both ends (the last
    instant keeps its own value); not yet projected onto the limits (the rollout does that).
    """
    u = ffnn_targets(plant, reference.q, reference.qd, reference.qdd, target="full")
    return torch.cat([0.5 * (u[1:] + u[:-1]), u[-1:]])


def optimal_input(
    plant: Plant,
    reference: Reference,
    *,
    dt: float = 1e-3,
    control_dt: float | None = None,
    integrator: str = "rk4",
    warm_start: torch.Tensor | None = None,
    method: str = "gauss_newton",
    max_iterations: int = 30,
    tolerance: float = 1e-3,
    window: int = 3,
    rmse_floor: float | None = None,
    q0: torch.Tensor | None = None,
    qd0: torch.Tensor | None = None,
    seed: int = 0,
    progress=None,
) -> OptimalResult:
    """The open-loop input within the actuator limits that minimises mean e² on the exact plant.

    ``dt``, ``control_dt`` and ``integrator`` as in :func:`~fnn_torch.sim.rollout.simulate` (use the
    controllers' rows' values); ``warm_start`` (T, B, n) an input sequence to start from besides the
    flat one (the better of the two wins); ``method`` one of :data:`METHODS`; stopping by
    ``max_iterations``, ``tolerance``, ``window`` and ``rmse_floor`` (rad) as in the module
    docstring; ``q0``/``qd0``/``seed`` passed to the final rollout. ``progress(iteration, loss)``, where given, is
    called after each Gauss-Newton iteration (evaluate.py's progress bar). See the module docstring for what the
    result bounds.
    """
    if not isinstance(reference, Reference):
        raise ValueError(f"reference must be a fnn_torch.sim.reference.Reference, got {type(reference).__name__}")
    if not isinstance(plant, Plant):
        raise ValueError(f"plant must be a fnn_torch.Plant, got {type(plant).__name__}")
    if method not in METHODS:
        raise ValueError(f'unknown method "{method}"; choose one of {", ".join(METHODS)}')
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or max_iterations < 0:
        raise ValueError(f"max_iterations must be an integer >= 0, got {max_iterations!r}")
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"window must be an integer >= 1, got {window!r}")
    for name, value in (("tolerance", tolerance), ("rmse_floor", 0.0 if rmse_floor is None else rmse_floor)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not (0 <= value < math.inf):
            raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    robot = plant.robot
    if reference.q.dtype != robot.dtype or reference.q.device != robot.device:
        raise ValueError(f"reference is {reference.q.dtype} on {reference.q.device} "
                         f"but the plant is {robot.dtype} on {robot.device}")
    T, B, n = reference.q.shape
    if n != plant.dof:
        raise ValueError(f"reference has {n} joints but the plant {robot.name!r} has {plant.dof}")
    timing = resolve_timing(dt=dt, control_dt=control_dt, integrator=integrator,
                            grid_dt=reference.dt if T > 1 else None, where="optimal_input")  # validates all three
    if warm_start is not None:
        if not isinstance(warm_start, torch.Tensor) or tuple(warm_start.shape) != (T, B, n):
            shape = tuple(warm_start.shape) if isinstance(warm_start, torch.Tensor) else type(warm_start).__name__
            raise ValueError(f"warm_start must be a tensor of shape {(T, B, n)} (the reference's), got {shape}")
        if not bool(torch.isfinite(warm_start).all()):
            raise ValueError("warm_start has non-finite values")
        warm_start = warm_start.detach().to(dtype=reference.q.dtype, device=reference.q.device)
    if rmse_floor is None:
        span = float((reference.q.amax(0) - reference.q.amin(0)).max())
        rel = max(1e-8, 100 * torch.finfo(reference.q.dtype).eps)
        rmse_floor = rel * max(span, float(reference.q.abs().max()), 1e-3)

    # The plant the optimiser sees: the same arm with an ideal sensor and no disturbance.
    ideal = {"disturbance": None, "sensor_noise": 0.0, "velocity_noise": 0.0, "quantization": 0.0, "backlash": 0.0}
    same = all(getattr(plant, k) == v for k, v in ideal.items())
    model = plant if same else dataclasses.replace(plant, **ideal)
    opt = _Optimiser(model, reference, timing, input_box(model), q0, qd0)
    starts = {"flat": flat_input(model, reference)}
    if warm_start is not None:
        starts["controller"] = warm_start
    best_name, best = None, None
    for name, u in starts.items():
        traj = opt.rollout(u=u)
        if traj is not None and (best is None or opt.loss(traj) < opt.loss(best)):
            best_name, best = name, traj
    if best is None:
        raise SimulationError(f"optimal_input: the plant diverged under every warm start ({', '.join(starts)})")

    traj, iterations, converged, history = opt.gauss_newton(best, max_iterations, float(tolerance), window,
                                                            float(rmse_floor), progress)
    u = traj.u.detach()
    if same:  # the same plant: this rollout is what the playback of u gives, bit for bit
        final = dataclasses.replace(traj.detach(), info={})
    else:
        with torch.no_grad():
            final = simulate(plant, OpenLoop(u, timing.control_dt), reference, timing=timing, q0=q0, qd0=qd0,
                             seed=seed)
        opt.rollouts += 1
    return OptimalResult(u=u, trajectory=final, iterations=iterations, converged=converged, loss_history=history,
                         method=method, warm_start=best_name, tolerance=float(tolerance), rollouts=opt.rollouts)


class _Optimiser:
    """The refinement methods on one model plant, reference and timing (private)."""

    def __init__(self, model: Plant, reference: Reference, timing: Timing, box, q0, qd0):
        self.model, self.ref, self.timing = model, reference, timing
        self.box, self.q0, self.qd0 = box, q0, qd0
        self.rollouts = 0

    # -- rollouts ----------------------------------------------------------------------------
    def rollout(self, **shooting) -> Trajectory | None:
        """The plant under ``_Shooting(**shooting)``; None when the rollout diverged."""
        ctrl = _Shooting(self.box, self.timing.control_dt, self.model.dof, **shooting)
        self.rollouts += 1
        try:
            with torch.no_grad():
                return simulate(self.model, ctrl, self.ref, timing=self.timing, q0=self.q0, qd0=self.qd0)
        except SimulationError:
            return None

    @staticmethod
    def loss(traj: Trajectory | None) -> float:
        """mean e² (rad²); inf for a diverged rollout."""
        return math.inf if traj is None else float(traj.error.detach().pow(2).mean())

    @staticmethod
    def _stop(history: list[float], tolerance: float, window: int, floor: float) -> bool:
        if history[-1] <= floor * floor:
            return True
        if len(history) <= window:
            return False
        old = history[-1 - window]
        return old <= 0 or (old - history[-1]) / old < tolerance * window

    # -- Gauss-Newton (box-DDP) --------------------------------------------------------------
    def gauss_newton(self, traj, max_iterations, tolerance, window, floor, progress=None):
        T, B, n = traj.q.shape
        history = [self.loss(traj)]
        rho, iterations, converged = RHO_START, 0, self._stop(history, tolerance, window, floor)
        while not converged and iterations < max_iterations and T > 1:
            iterations += 1
            z = traj.info["z"]
            A, Bu = self.linearize(traj.q[:-1], traj.qd[:-1], z[:-1])  # (T-1, B, 2n, 2n), (T-1, B, 2n, n)
            scale = float(Bu[..., :n, :].pow(2).sum((-2, -1)).mean()) or 1.0
            x_bar = torch.cat([traj.q, traj.qd], -1)  # (T, B, 2n)
            objective = 0.5 * history[-1] * T * B * n  # ½ Σ e²
            first_predicted = None
            while True:
                K, d, predicted = _box_lq(A, Bu, traj.error, rho * scale, z[:-1], self.box[1])
                first_predicted = predicted if first_predicted is None else first_predicted
                K = torch.cat([K, torch.zeros_like(K[:1])])  # the last instant's input moves nothing recorded
                d = torch.cat([d, torch.zeros_like(d[:1])])
                trial = self.rollout(z=z, d=d, K=K, x_bar=x_bar)
                loss = self.loss(trial)
                ratio = (objective - 0.5 * loss * T * B * n) / predicted if predicted > 0 else -math.inf
                if loss < history[-1]:  # Nielsen's update: down by up to 3x after a step the model predicted well
                    rho = max(rho * max(1 / 3, 1 - (2 * min(ratio, 1.0) - 1) ** 3), RHO_MIN)
                else:  # rejected: 10x, 100x after a step that made things more than 10x worse
                    rho *= 100 if not loss < 10 * history[-1] else 10
                if loss < history[-1] or rho > RHO_MAX:
                    break
            if not loss < history[-1]:  # no damped step lowers the loss: a (local) optimum, if the model agrees
                converged = first_predicted <= tolerance * objective
                break
            traj = trial
            history.append(loss)
            converged = self._stop(history, tolerance, window, floor)
            if progress is not None:
                progress(iterations, loss)
        return traj, iterations, converged, history

    def linearize(self, q, qd, z):
        """A = ∂x⁺/∂x (T-1, B, 2n, 2n) and B = ∂x⁺/∂z (T-1, B, 2n, n) of one control interval at each instant.

        Batched :func:`~fnn_torch.sim.rollout.control_step` calls over blocks of instants of at most
        :data:`LINEARIZE_ELEMENTS` instants × batch elements (each interval depends only on its own state and
        input, so a block is exact; one block for a single arm's 10 s), then 2n backward passes, one per row.
        """
        per = max(1, LINEARIZE_ELEMENTS // max(1, math.prod(q.shape[1:-1])))  # instants per block
        if q.shape[0] > per:
            blocks = [self.linearize(*(x[i:i + per] for x in (q, qd, z))) for i in range(0, q.shape[0], per)]
            return torch.cat([b[0] for b in blocks]), torch.cat([b[1] for b in blocks])
        n = q.shape[-1]
        q, qd, z = (x.detach().clone().requires_grad_(True) for x in (q, qd, z))
        ctrl = _Shooting(self.box, self.timing.control_dt, n, z=z[None])
        zero = torch.zeros_like(q)
        with torch.enable_grad():
            state = LoopState(q, qd, ctrl.init_state())
            after, _ = control_step(self.model, ctrl, state, StepInputs((zero, zero, zero)), self.timing)
            x_next = torch.cat([after.q, after.qd], -1)  # (T-1, B, 2n)
            A = q.new_empty(*q.shape[:-1], 2 * n, 2 * n)
            Bu = q.new_empty(*q.shape[:-1], 2 * n, n)
            for i in range(2 * n):
                gq, gqd, gz = torch.autograd.grad(x_next[..., i].sum(), (q, qd, z), retain_graph=i < 2 * n - 1,
                                                  allow_unused=True)
                A[..., i, :n] = 0 if gq is None else gq
                A[..., i, n:] = 0 if gqd is None else gqd
                Bu[..., i, :] = 0 if gz is None else gz
        return A, Bu


def _box_lq(A, Bu, e, rho, z_bar, w):
    """Box-constrained LQ tracking step (box-DDP): ``min Σ_k ½|e_k - δq_k|² + ½ρ|δz_k|²`` s.t. the linear
    dynamics ``δx_k+1 = A_k δx_k + B_k δz_k``, ``δx_0 = 0`` and ``|z̄_k + δz_k| ≤ w``.

    Returns the feedback gains K (T-1, B, n, 2n), the feed-forward steps d (T-1, B, n) and the predicted
    decrease of the objective (½ Σ e² + ½ρ Σ |δz|², on the linear model). Backward pass (value
    ½ δxᵀ P δx + pᵀ δx), with C = [I 0] picking positions:
    ``Q_uu = ρI + Bᵀ P B``, ``Q_ux = Bᵀ P A``, ``Q_u = Bᵀ p``; ``d = -Q_uu⁻¹ Q_u``, clamped to the box,
    the free inputs re-solved with the clamped ones fixed, clamped rows of K zero (Tassa et al. 2014);
    ``P ← Aᵀ P A + Kᵀ Q_uu K + Kᵀ Q_ux + Q_uxᵀ K + CᵀC``, ``p ← Aᵀ p + Kᵀ Q_uu d + Kᵀ Q_u + Q_uxᵀ d - Cᵀ e``.
    Runs in float64 whatever the plant's dtype.
    """
    dtype = A.dtype
    A, Bu, e, z_bar = (x.double() for x in (A, Bu, e, z_bar))
    w = w.double().to(A.device)
    steps, batch, n2, n = Bu.shape[0], Bu.shape[1:-2], Bu.shape[-2], Bu.shape[-1]
    eye = torch.eye(n, dtype=A.dtype, device=A.device)
    P = A.new_zeros(*batch, n2, n2)
    P[..., :n, :n] = eye  # the last instant's error: ½|e - δq|²
    p = A.new_zeros(*batch, n2, 1)
    p[..., :n, 0] = -e[-1]
    Ks, ds = [None] * steps, [None] * steps
    decrease = A.new_zeros(())
    for k in range(steps - 1, -1, -1):
        Ak, Bk = A[k], Bu[k]
        PB = P @ Bk
        Quu = Bk.mT @ PB + rho * eye
        Qux = PB.mT @ Ak
        Qu = Bk.mT @ p
        d = -torch.linalg.solve(Quu, Qu)[..., 0]  # (B, n)
        target = z_bar[k] + d
        clamped = (target > w) | (target < -w)
        if bool(clamped.any()):
            free, fixed = (~clamped).to(A.dtype), clamped.to(A.dtype)
            d_fixed = (torch.clamp(target, -w, w) - z_bar[k]) * fixed
            M = Quu * (free[..., :, None] * free[..., None, :]) + torch.diag_embed(fixed)
            rhs = -(Qu[..., 0] + (Quu @ d_fixed[..., None])[..., 0]) * free + d_fixed
            d = torch.linalg.solve(M, rhs[..., None])[..., 0]
            K = -torch.linalg.solve(M, Qux * free[..., None])
        else:
            K = -torch.linalg.solve(Quu, Qux)
        dc = d[..., None]
        Ks[k], ds[k] = K, d
        decrease = decrease - (dc.mT @ Qu).sum() - 0.5 * (dc.mT @ Quu @ dc).sum()
        KQuu = K.mT @ Quu
        P = Ak.mT @ P @ Ak + KQuu @ K + K.mT @ Qux + Qux.mT @ K
        p = Ak.mT @ p + KQuu @ dc + K.mT @ Qu + Qux.mT @ dc
        if k >= 1:  # instant k's error (instant 0 is the given initial state)
            P[..., :n, :n] += eye
            p[..., :n, 0] -= e[k]
        P = 0.5 * (P + P.mT)
    return torch.stack(Ks).to(dtype), torch.stack(ds).to(dtype), float(decrease)
