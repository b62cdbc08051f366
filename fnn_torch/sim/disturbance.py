"""Disturbance torque generators T_d(t) (eq. 1), chosen by name.

A generator samples the disturbance on the integration grid ``t`` (K,) for a batch, returning
(K, B, n) in N m (N for prismatic joints); the plant holds it constant over one integration step.
Noise is drawn from a seeded ``torch.Generator`` so rollouts are reproducible.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field

import torch

__all__ = ["Disturbance", "DISTURBANCES"]


def _per_joint(value, dof: int, like: torch.Tensor, name: str) -> torch.Tensor:
    v = torch.as_tensor(value, dtype=like.dtype, device=like.device)
    if v.dim() == 0:
        return v.expand(dof)
    if v.shape != (dof,):
        raise ValueError(f"disturbance parameter {name} must be a number or a list of {dof} values (one per joint), "
                         f"got shape {tuple(v.shape)}")
    return v


def step(t, batch, dof, magnitude=1.0, start=0.0):
    """magnitude (N m, per joint) from time ``start`` (s) on."""
    mag = _per_joint(magnitude, dof, t, "magnitude")
    on = (t >= start).to(t.dtype)[:, None, None]
    return (on * mag).expand(t.shape[0], batch, dof)


def sinusoid(t, batch, dof, amplitude=1.0, omega=1.0, phase=0.0):
    """amplitude sin(ω t + φ): amplitude N m, ω rad/s, φ rad (each per joint)."""
    a, w, ph = (_per_joint(v, dof, t, n) for v, n in ((amplitude, "amplitude"), (omega, "omega"), (phase, "phase")))
    return (a * torch.sin(w * t[:, None] + ph))[:, None, :].expand(t.shape[0], batch, dof)


def band_limited_noise(t, batch, dof, std=1.0, cutoff=5.0, seed=0):
    """White noise through a first-order low-pass of ``cutoff`` Hz, scaled to standard deviation ``std`` (N m)."""
    gen = torch.Generator(device="cpu").manual_seed(int(seed))
    K = t.shape[0]
    white = torch.randn(K, batch, dof, generator=gen, dtype=torch.float64)
    dt = float(t[1] - t[0]) if K > 1 else 1.0
    alpha = 1.0 - math.exp(-2 * math.pi * cutoff * dt)
    out = torch.empty_like(white)
    x = white[0] * math.sqrt(alpha / (2 - alpha))  # a draw from the stationary distribution
    out[0] = x
    for k in range(1, K):
        x = x + alpha * (white[k] - x)
        out[k] = x
    out = out / math.sqrt(alpha / (2 - alpha))  # unit stationary variance of the AR(1) filter
    return out.to(dtype=t.dtype, device=t.device) * _per_joint(std, dof, t, "std")


DISTURBANCES = {"step": step, "sinusoid": sinusoid, "band_limited_noise": band_limited_noise}


@dataclass(frozen=True)
class Disturbance:
    """A named generator and its parameters, e.g. ``Disturbance("step", {"magnitude": 0.5, "start": 2.0})``."""

    kind: str
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.kind not in DISTURBANCES:
            raise ValueError(f'unknown disturbance "{self.kind}"; choose one of {", ".join(DISTURBANCES)}')
        allowed = list(inspect.signature(DISTURBANCES[self.kind]).parameters)[3:]
        unknown = set(self.params) - set(allowed)
        if unknown:
            raise ValueError(f"disturbance {self.kind!r} has no parameter(s) {sorted(unknown)}; allowed: {allowed}")

    def sample(self, t: torch.Tensor, batch: int, dof: int) -> torch.Tensor:
        return DISTURBANCES[self.kind](t, batch, dof, **self.params)
