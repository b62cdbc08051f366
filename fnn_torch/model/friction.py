"""Joint friction models (the F_v q̇ + f_d(q̇) terms of eq. 1), chosen by name.

Every model maps joint velocities q̇ (..., n) (rad/s or m/s) to the friction torque (..., n)
(N m or N) that *opposes* the motion, i.e. the plant applies ``τ - friction(q̇)``. Parameters
come from the robot's actuator YAML (joint side): ``viscous`` F_v, ``coulomb`` F_c and
``static`` F_s (Table 2: F_c = 1.96e-2 N m, F_s = 3e-2 N m, C_q = 1.5e-3 N m s/rad).

The sign function is smoothed, ``sign(q̇) ≈ tanh(q̇ / ε)``, so the plant stays differentiable
for back-propagation through time; ε (rad/s) trades fidelity near q̇ = 0 for stiffness
(the friction slope F_c / ε must stay well inside the integrator's stability region).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["FrictionParams", "FRICTION_MODELS", "friction_torque", "check_friction_models"]


@dataclass(frozen=True)
class FrictionParams:
    viscous: torch.Tensor  # (..., n), N m s / rad
    coulomb: torch.Tensor  # (..., n), N m
    static: torch.Tensor  # (..., n), N m, >= coulomb
    eps: float = 0.02  # rad/s, width of the smooth sign
    stribeck_velocity: float = 0.05  # rad/s, decay velocity of static friction


def _smooth_sign(qd: torch.Tensor, eps: float) -> torch.Tensor:
    return torch.tanh(qd / eps)


def viscous(qd: torch.Tensor, p: FrictionParams) -> torch.Tensor:
    """F_v q̇."""
    return p.viscous * qd


def coulomb(qd: torch.Tensor, p: FrictionParams) -> torch.Tensor:
    """F_c sign(q̇), smoothed."""
    return p.coulomb * _smooth_sign(qd, p.eps)


def stribeck(qd: torch.Tensor, p: FrictionParams) -> torch.Tensor:
    """(F_c + (F_s - F_c) exp(-(q̇/v_s)²)) sign(q̇): breakaway friction F_s decaying to Coulomb F_c."""
    level = p.coulomb + (p.static - p.coulomb) * torch.exp(-((qd / p.stribeck_velocity) ** 2))
    return level * _smooth_sign(qd, p.eps)


FRICTION_MODELS = {"viscous": viscous, "coulomb": coulomb, "stribeck": stribeck}


def check_friction_models(models) -> tuple[str, ...]:
    models = tuple(models)
    for name in models:
        if name not in FRICTION_MODELS:
            raise ValueError(f"unknown friction model {name!r}; choose from {', '.join(FRICTION_MODELS)}")
    if "coulomb" in models and "stribeck" in models:
        raise ValueError("friction models 'coulomb' and 'stribeck' both include Coulomb friction; use one of them")
    if len(set(models)) != len(models):
        raise ValueError(f"friction models listed twice: {list(models)}")
    return models


def friction_torque(models: tuple[str, ...], qd: torch.Tensor, params: FrictionParams) -> torch.Tensor:
    """Sum of the named models' friction torques (..., n); zero when ``models`` is empty."""
    if not models:
        return torch.zeros_like(qd)
    total = FRICTION_MODELS[models[0]](qd, params)
    for name in models[1:]:
        total = total + FRICTION_MODELS[name](qd, params)
    return total
