"""Actuator models: what turns the controller's output u into joint torque τ.

* ``torque`` mode: τ = sat(u, ±τ_max); u is a torque command (N m).
* ``servo`` mode (eq. 9, Table 2): each joint is a DC motor behind an analog position/velocity
  loop, ``V = sat(K_a (K_p (u - q) - K_v q̇), ±V_c)``, ``τ = K_τ V``; u is a position command
  (rad). With small errors (no saturation) the joint obeys ``J q̈ = -k_v q̇ - k_p q + k_p u`` with
  ``k_p = K_τ K_a K_p`` (N m/rad) and ``k_v = K_τ K_a K_v`` (N m s/rad), eq. 9, and its inverse is
  eq. 10, ``u = r + (k_v/k_p) ṙ + (J/k_p) r̈``.

Optional nonlinearities (off by default): a dead zone on the servo's position error (rad) or on
the torque command (N m) — Table 2's D_z = 10° does not say on which signal; we read it as the
position-error dead zone of the servo.

A URDF without an actuator YAML gets gear ratio 1, motor constant 1 N m/V (12 N m from the Table 2
servo) and no limits; ``python -m fnn_torch.model.actuators arm.urdf`` writes a starting ``arm.yaml`` sized
from the arm's own model (:mod:`fnn_torch.model.sizing`, which documents the rules).
"""

from __future__ import annotations

import math
import numbers
import warnings
from dataclasses import dataclass

import torch

__all__ = ["ServoLoop", "ACTUATOR_MODES", "deadzone"]

ACTUATOR_MODES = ("torque", "servo")

# `python -m fnn_torch.model.actuators` runs this module after the package __init__ has imported it (through
# the plant); runpy's warning about that is harmless here: the command only calls fnn_torch.model.sizing.
warnings.filterwarnings("ignore", message="'fnn_torch.model.actuators' found in sys.modules", category=RuntimeWarning)


@dataclass(frozen=True)
class ServoLoop:
    """Inner analog loop of the servo amplifier (Table 2 defaults)."""

    kp: float = 10.0  # K_p, position gain, V/rad (before the amplifier)
    ka: float = 1.2  # K_a, amplifier gain
    kv: float = 2.5  # K_v, velocity gain (incl. back-EMF), V s/rad
    voltage_limit: float = 12.0  # V_c, V

    def __post_init__(self):
        for name in ("kp", "ka", "kv", "voltage_limit"):
            value = getattr(self, name)
            number = isinstance(value, numbers.Real) and not isinstance(value, bool)
            if name == "voltage_limit":  # inf: no saturation
                if not (number and value > 0):
                    raise ValueError(f"servo {name} must be > 0 V (inf for none), got {value!r}")
            elif not (number and 0 < value < math.inf):
                raise ValueError(f"servo {name} must be > 0 and finite, got {value!r}")

    def equivalent_gains(self, motor_constant: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(k_p, k_v) of eq. 9 in N m/rad and N m s/rad for motor constants K_τ (N m/V)."""
        return motor_constant * self.ka * self.kp, motor_constant * self.ka * self.kv

    def voltage(self, u: torch.Tensor, q: torch.Tensor, qd: torch.Tensor, dz: float = 0.0, limit=None) -> torch.Tensor:
        """V = sat(K_a (K_p dz(u - q) - K_v q̇), ±limit); ``limit`` (per joint) defaults to V_c."""
        err = deadzone(u - q, dz) if dz > 0 else u - q
        lim = self.voltage_limit if limit is None else limit
        return torch.clamp(self.ka * (self.kp * err - self.kv * qd), -lim, lim)


def deadzone(x: torch.Tensor, width: float) -> torch.Tensor:
    """Zero inside ±width/2, shifted identity outside (continuous)."""
    half = 0.5 * width
    return torch.sign(x) * torch.clamp(x.abs() - half, min=0.0)


if __name__ == "__main__":
    import sys

    from fnn_torch.model.sizing import main  # here, not at the top: the library's actuators never depend on the sizing

    sys.exit(main())
