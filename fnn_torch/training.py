"""Offline training by autograd (SPEC §6): stage 1 FF-NN, stage 2 FN-GS (and the PID baseline).

Stage 1 (eq. 10-14): the FF-NN regresses the plant input Φ that makes the arm follow a reference
exactly, computed from the differentiable model: in servo mode the position command of eq. 10
generalised to the multivariable arm, ``u = q + (τ/(K_τ K_a) + K_v q̇)/K_p`` with
``τ = M q̈ + C q̇ + G + friction``; in torque mode τ itself, either the full torque or eq. 6's
(gravity and Coulomb friction excluded). Loss ``E = ½ (Φ̂ - Φ)²`` (eq. 14), Adam.

Stage 2 (eq. 28): back-propagation through the closed-loop rollout over a batch of references
and randomized plants, loss ``E_p = ½ e_p²`` averaged over time, batch and joints (+ optional
effort penalty), gradient clipping, truncated BPTT / checkpointing for bounded memory. The PID
baseline is tuned by the same function with the same loss and budget.

Every epoch draws its references and plants from ``seed + epoch``, so an interrupted run resumed
from its last checkpoint reproduces the uninterrupted one.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from . import dynamics
from .friction import friction_torque
from .plant import Plant
from .reference import Reference
from .rollout import Trajectory, simulate

__all__ = ["ffnn_targets", "fit_ffnn", "closed_loop_loss", "ClosedLoopTrainer", "FFNN_TARGETS"]

FFNN_TARGETS = ("full", "eq6")


def ffnn_targets(plant: Plant, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor, target: str = "full") -> torch.Tensor:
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
             lr: float = 1e-2, batch_size: int = 256, seed: int = 0, on_step: Callable[[int, float], None] | None = None,
             optimizer: torch.optim.Optimizer | None = None, start: int = 0) -> list[float]:
    """Stage 1: Adam on ``½ (Φ̂ - Φ)²`` (eq. 14) over minibatches of the (N, n) samples."""
    q, qd, qdd = inputs
    N = q.shape[0]
    opt = optimizer or torch.optim.Adam(ffnn.parameters(), lr=lr)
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
        losses.append(float(loss.detach()))
        if on_step is not None:
            on_step(it, losses[-1])
    return losses


def closed_loop_loss(traj: Trajectory, effort_weight: float = 0.0) -> torch.Tensor:
    """Eq. 28, ``E_p = ½ e_p²`` averaged over time, batch and joints, plus ``effort_weight · mean u_fb²``."""
    loss = 0.5 * traj.error.pow(2).mean()
    if effort_weight > 0:
        u = traj.info.get("u_fb", traj.u)
        loss = loss + effort_weight * u.pow(2).mean()
    return loss


@dataclass
class ClosedLoopTrainer:
    """Stage 2: BPTT of a controller's parameters through simulated closed loops.

    ``plant_for_epoch(epoch)`` and ``reference_for_epoch(epoch)`` supply the (randomized,
    batched) plant and references of each epoch; ``rollout`` holds :func:`simulate` options.
    """

    controller: torch.nn.Module
    parameters: list[torch.nn.Parameter]
    plant_for_epoch: Callable[[int], Plant]
    reference_for_epoch: Callable[[int], Reference]
    lr: float = 1e-2
    clip: float = 1.0
    effort_weight: float = 0.0
    rollout: dict | None = None

    def __post_init__(self):
        if not self.parameters:
            raise ValueError("no parameters to train")
        self.optimizer = torch.optim.Adam(self.parameters, lr=self.lr)

    def epoch(self, epoch: int) -> dict[str, float]:
        plant = self.plant_for_epoch(epoch)
        ref = self.reference_for_epoch(epoch)
        traj = simulate(plant, self.controller, ref, seed=epoch, **(self.rollout or {}))
        loss = closed_loop_loss(traj, self.effort_weight)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        grads = [p.grad for p in self.parameters if p.grad is not None]
        if not torch.isfinite(loss) or not all(bool(torch.isfinite(g).all()) for g in grads):
            raise FloatingPointError(f"non-finite loss or gradient at epoch {epoch} (loss = {float(loss)}); "
                                     "lower the learning rate or the initial gains")
        grad_norm = torch.nn.utils.clip_grad_norm_(self.parameters, self.clip) if self.clip else torch.tensor(0.0)
        self.optimizer.step()
        rmse = traj.error.detach().pow(2).mean((0, 1)).sqrt()
        return {"loss": float(loss.detach()), "grad_norm": float(grad_norm), **{f"rmse_j{j}": float(v) for j, v in enumerate(rmse)}}
