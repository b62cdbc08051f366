"""Offline training by autograd (SPEC §6): stage 1 FF-NN, stage 2 FN-GS (and the PID baseline).

Stage 1 (eq. 10-14): the FF-NN regresses the plant input Φ that makes the arm follow a reference
exactly, computed from the differentiable model: in servo mode the position command of eq. 10
generalised to the multivariable arm, ``u = q + (τ/(K_τ K_a) + K_v q̇)/K_p`` with
``τ = M q̈ + C q̇ + G + friction``; in torque mode τ itself, either the full torque or eq. 6's
(gravity and Coulomb friction excluded). Loss ``E = ½ (Φ̂ - Φ)²`` (eq. 14), Adam.

Stage 2 (eq. 28): back-propagation through the closed-loop rollout over a batch of references
and randomized plants, loss ``E_p = ½ e_p²`` averaged over time, batch and joints (+ optional
effort penalty), or the relative form that divides each reference's error by its own size
(:func:`reference_size`), gradient clipping, a learning-rate schedule (:func:`learning_rate`),
truncated BPTT / checkpointing for bounded memory, and the loss on a held-out set
(:meth:`ClosedLoopTrainer.validation_loss`) that picks the best epoch. The PID baselines are tuned
by the same function with the same loss and budget.

Every epoch draws its references and plants from ``seed + epoch``, so an interrupted run resumed
from its last checkpoint reproduces the uninterrupted one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from ..control.ffnn import FFNN_TARGETS
from ..model import dynamics
from ..model.friction import friction_torque
from ..sim.plant import Plant
from ..sim.reference import Reference
from ..sim.rollout import SimulationError, Trajectory, simulate

__all__ = ["ffnn_targets", "fit_ffnn", "closed_loop_loss", "ClosedLoopTrainer", "FFNN_TARGETS", "TrainingDiverged",
           "PARAMETER_LIMIT", "LOSSES", "LR_SCHEDULES", "reference_size", "learning_rate"]

# |weight| beyond which an optimizer step has blown up: w² (a gain or a width) overflows float32 at 1.8e19, and
# TensorBoard's histogram buckets end at 1e20 ("the histogram is empty"); a trained weight sits near O(1)-O(1e3).
PARAMETER_LIMIT = 1e18


class TrainingDiverged(FloatingPointError):
    """Training produced a non-finite loss or gradient, non-finite or exploded weights, or a diverging rollout.

    One line naming the stage and the epoch (or iteration), and what to lower.
    """


def _check_lr(lr: float, stage: str) -> None:
    if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not (lr > 0 and math.isfinite(lr)):
        raise ValueError(f"{stage}: learning rate must be a positive finite number, got {lr!r}")


def _blown_up(worst: list[float], names: list[str]) -> str | None:
    """The first weight whose max |w| (``worst``, one per parameter) is non-finite or past PARAMETER_LIMIT."""
    for name, w in zip(names, worst):
        if not w <= PARAMETER_LIMIT:  # NaN fails every comparison
            return f"{name} reached max |w| = {w:.3g}"
    return None


def _names(module, parameters) -> list[str]:
    """Names of ``parameters`` inside ``module`` (``param<i>`` for any it does not own)."""
    named = {id(p): n for n, p in module.named_parameters()} if hasattr(module, "named_parameters") else {}
    return [named.get(id(p), f"param{i}") for i, p in enumerate(parameters)]


def ffnn_targets(plant: Plant, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor,
                 target: str = "full") -> torch.Tensor:
    """Plant input Φ (..., n) that produces the motion (q, q̇, q̈) exactly (no saturation)."""
    if target not in FFNN_TARGETS:
        raise ValueError(f'unknown FF-NN target "{target}"; choose one of {", ".join(FFNN_TARGETS)}')
    robot = plant.robot
    fp = plant.friction_params()
    tau = dynamics.inverse_dynamics(robot, q, qd, qdd, check=False)
    if target == "full":
        tau = tau + friction_torque(plant.friction, qd, fp)
    else:  # eq. 6: M q̈ + C q̇ + F_v q̇ (gravity and Coulomb friction excluded)
        tau = tau - dynamics.gravity_torques(robot, q, check=False) + fp.viscous * qd
    if plant.mode == "torque":
        return tau
    s, k_tau = plant.servo, robot.actuators.motor_constant
    return q + (tau / (k_tau * s.ka) + s.kv * qd) / s.kp  # eq. 10, multivariable


def fit_ffnn(ffnn, inputs: tuple[torch.Tensor, torch.Tensor, torch.Tensor], targets: torch.Tensor, iterations: int,
             lr: float = 1e-2, batch_size: int = 256, seed: int = 0,
             on_step: Callable[[int, float], None] | None = None, optimizer: torch.optim.Optimizer | None = None,
             start: int = 0, stage: str = "ffnn") -> list[float]:
    """Stage 1: Adam on ``½ (Φ̂ - Φ)²`` (eq. 14) over minibatches of the (N, n) samples.

    A non-finite loss, or weights that the step made non-finite or larger than
    :data:`PARAMETER_LIMIT`, raise :class:`TrainingDiverged` (naming ``stage`` and the iteration)
    before ``on_step`` sees them; the check shares the loss's one host sync per iteration.
    """
    if optimizer is None:
        _check_lr(lr, stage)
    q, qd, qdd = inputs
    N = q.shape[0]
    params = list(ffnn.parameters())
    names = _names(ffnn, params)
    opt = optimizer or torch.optim.Adam(params, lr=lr)
    lr_now = float(opt.param_groups[0].get("lr", lr))
    losses = []
    for it in range(start, iterations):
        gen = torch.Generator().manual_seed(seed * 1_000_003 + it)
        idx = torch.randint(0, N, (min(batch_size, N),), generator=gen)
        pred = ffnn(q[idx], qd[idx], qdd[idx])
        scale = ffnn.output_scale.to(pred.dtype)  # loss in units of the output scale: O(1)
        loss = 0.5 * (((pred - targets[idx]) / scale) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():  # the loss and every weight's max |w| in one transfer
            loss_value, *worst = torch.stack([loss.detach(), *(p.abs().max() for p in params)]).double().tolist()
        if not math.isfinite(loss_value):
            raise TrainingDiverged(f"{stage} training diverged at iteration {it}: non-finite loss {loss_value} "
                                   f"(lr = {lr_now:g}); lower the learning rate or check the FF-NN targets")
        blown = _blown_up(worst, names)
        if blown is not None:
            raise TrainingDiverged(f"{stage} training diverged at iteration {it}: after the optimizer step {blown} "
                                   f"(lr = {lr_now:g}); lower the learning rate")
        losses.append(loss_value)
        if on_step is not None:
            on_step(it, losses[-1])
    return losses


LOSSES = ("absolute", "relative")
LR_SCHEDULES = ("constant", "cosine")
RELATIVE_FLOOR = 1e-3  # rad: the smallest reference size a relative error is taken against


def reference_size(q_ref: torch.Tensor) -> torch.Tensor:
    """(B, n) half the range of each reference (T, B, n), at least :data:`RELATIVE_FLOOR`: a sine's amplitude,
    half a step's size."""
    return ((q_ref.amax(0) - q_ref.amin(0)) / 2).clamp_min(RELATIVE_FLOOR)


def closed_loop_loss(traj: Trajectory, effort_weight: float = 0.0, loss: str = "absolute") -> torch.Tensor:
    """Eq. 28, ``E_p = ½ e_p²`` averaged over time, batch and joints, plus ``effort_weight · mean u_fb²``.

    ``loss="relative"`` divides each reference's error by its own size (:func:`reference_size`), so a 1°
    sine weighs as much as a 0.5 rad step in a batch of mixed references (SPEC §9: a plain mean of e²
    is dominated by the largest ones).
    """
    if loss not in LOSSES:
        raise ValueError(f"loss is {loss!r}; choose one of {', '.join(LOSSES)}")
    error = traj.error
    if loss == "relative":
        error = error / reference_size(traj.q_ref.detach())
    loss = 0.5 * error.pow(2).mean()
    if effort_weight > 0:
        u = traj.info.get("u_fb", traj.u)
        loss = loss + effort_weight * u.pow(2).mean()
    return loss


def learning_rate(lr: float, epoch: int, epochs: int, schedule: str = "constant", final: float = 1.0) -> float:
    """The learning rate of ``epoch`` (0-based) of ``epochs``: constant, or a cosine from ``lr`` down to ``final · lr``
    at the last epoch. A pure function of the epoch, so a resumed run continues the same schedule."""
    if schedule not in LR_SCHEDULES:
        raise ValueError(f"lr_schedule is {schedule!r}; choose one of {', '.join(LR_SCHEDULES)}")
    if schedule == "constant" or epochs <= 1:
        return lr
    return lr * (final + (1 - final) * 0.5 * (1 + math.cos(math.pi * min(epoch, epochs - 1) / (epochs - 1))))


@dataclass
class ClosedLoopTrainer:
    """Stage 2: BPTT of a controller's parameters through simulated closed loops.

    ``plant_for_epoch(epoch)`` and ``reference_for_epoch(epoch)`` supply the (randomized,
    batched) plant and references of each epoch; ``rollout`` holds :func:`simulate` options;
    ``stage`` names the stage in errors (``"fngs"``, ``"pid"``, ...). A diverging rollout, a
    non-finite loss or gradient (checked before the step) and weights that the step made
    non-finite or larger than :data:`PARAMETER_LIMIT` (checked right after it, before anything
    logs them) raise :class:`TrainingDiverged`; each check costs one host sync per epoch.
    """

    controller: torch.nn.Module
    parameters: list[torch.nn.Parameter]
    plant_for_epoch: Callable[[int], Plant]
    reference_for_epoch: Callable[[int], Reference]
    lr: float = 1e-2
    clip: float = 1.0
    effort_weight: float = 0.0
    rollout: dict | None = None
    stage: str = "closed-loop"
    loss: str = "absolute"  # or "relative" (closed_loop_loss)
    lr_schedule: str = "constant"  # or "cosine" over ``epochs`` down to ``lr_final · lr``
    epochs: int = 1
    lr_final: float = 1.0

    def __post_init__(self):
        if not self.parameters:
            raise ValueError(f"{self.stage}: no parameters to train")
        _check_lr(self.lr, self.stage)
        learning_rate(self.lr, 0, self.epochs, self.lr_schedule, self.lr_final)  # a bad schedule fails here
        if self.loss not in LOSSES:
            raise ValueError(f"{self.stage}: loss is {self.loss!r}; choose one of {', '.join(LOSSES)}")
        self.optimizer = torch.optim.Adam(self.parameters, lr=self.lr)
        self._names = _names(self.controller, self.parameters)

    def epoch(self, epoch: int) -> dict[str, float]:
        plant = self.plant_for_epoch(epoch)
        ref = self.reference_for_epoch(epoch)
        lr = learning_rate(self.lr, epoch, self.epochs, self.lr_schedule, self.lr_final)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        try:
            traj = simulate(plant, self.controller, ref, seed=epoch, **(self.rollout or {}))
        except SimulationError as exc:
            raise TrainingDiverged(f"{self.stage} training diverged at epoch {epoch} (lr = {lr:g}): the rollout "
                                   f"blew up: {exc}; lower the learning rate or the initial gains") from exc
        loss = closed_loop_loss(traj, self.effort_weight, self.loss)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grads = [p.grad for p in self.parameters if p.grad is not None]
        finite = torch.stack([torch.isfinite(loss), *(torch.isfinite(g).all() for g in grads)]).all()
        if not bool(finite):
            raise TrainingDiverged(f"{self.stage}: non-finite loss or gradient at epoch {epoch} "
                                   f"(loss = {float(loss.detach())}, lr = {lr:g}); "
                                   "lower the learning rate or the initial gains")
        grad_norm = torch.nn.utils.clip_grad_norm_(self.parameters, self.clip) if self.clip else torch.tensor(0.0)
        self.optimizer.step()
        with torch.no_grad():
            worst = torch.stack([p.abs().max().double() for p in self.parameters]).tolist()
        blown = _blown_up(worst, self._names)
        if blown is not None:
            raise TrainingDiverged(f"{self.stage} training diverged at epoch {epoch}: after the optimizer step "
                                   f"{blown} (lr = {lr:g}); lower the learning rate")
        rmse = traj.error.detach().pow(2).mean((0, 1)).sqrt()
        return {"loss": float(loss.detach()), "grad_norm": float(grad_norm), "lr": lr,
                **{f"rmse_j{j}": float(v) for j, v in enumerate(rmse)}}

    def validation_loss(self, plant: Plant, reference: Reference) -> dict[str, float]:
        """The training loss (and per-joint RMSE) on a held-out set, no gradient: what picks the best epoch."""
        options = {k: v for k, v in (self.rollout or {}).items() if k not in ("truncate_every", "checkpoint_every",
                                                                                  "memory_budget")}
        with torch.no_grad():
            try:
                traj = simulate(plant, self.controller, reference, **options)
            except SimulationError:  # weights that diverge on the held-out set are never the best
                return {"loss": math.inf}
        rmse = traj.error.pow(2).mean((0, 1)).sqrt().tolist()
        return {"loss": float(closed_loop_loss(traj, self.effort_weight, self.loss)),
                **{f"rmse_j{j}": v for j, v in enumerate(rmse)}}
