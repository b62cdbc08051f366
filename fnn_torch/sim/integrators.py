"""Fixed-step integrators of the second-order system q̈ = f(q, q̇), chosen by name.

Each takes ``f(q, qd) -> (qdd, aux)`` and one step ``h`` (s) and returns
``(q_next, qd_next, qdd0, aux0)``, where ``qdd0`` and ``aux0`` are f at the step's start (what
the rollout records at a control instant).
"""

from __future__ import annotations

__all__ = ["INTEGRATORS", "get_integrator"]


def euler(f, q, qd, h):
    """Explicit Euler: q⁺ = q + h q̇, q̇⁺ = q̇ + h q̈. First order; for comparison only."""
    qdd, aux = f(q, qd)
    return q + h * qd, qd + h * qdd, qdd, aux


def semi_implicit(f, q, qd, h):
    """Semi-implicit (symplectic) Euler: q̇⁺ = q̇ + h q̈(q, q̇), q⁺ = q + h q̇⁺."""
    qdd, aux = f(q, qd)
    qd1 = qd + h * qdd
    return q + h * qd1, qd1, qdd, aux


def rk4(f, q, qd, h):
    """Classical fourth-order Runge-Kutta on the state (q, q̇)."""
    a1, aux = f(q, qd)
    v1 = qd
    a2, _ = f(q + 0.5 * h * v1, qd + 0.5 * h * a1)
    v2 = qd + 0.5 * h * a1
    a3, _ = f(q + 0.5 * h * v2, qd + 0.5 * h * a2)
    v3 = qd + 0.5 * h * a2
    a4, _ = f(q + h * v3, qd + h * a3)
    v4 = qd + h * a3
    q1 = q + (h / 6.0) * (v1 + 2 * v2 + 2 * v3 + v4)
    qd1 = qd + (h / 6.0) * (a1 + 2 * a2 + 2 * a3 + a4)
    return q1, qd1, a1, aux


INTEGRATORS = {"euler": euler, "semi_implicit": semi_implicit, "rk4": rk4}


def get_integrator(name: str):
    if name not in INTEGRATORS:
        raise ValueError(f'unknown integrator "{name}"; choose one of {", ".join(INTEGRATORS)}')
    return INTEGRATORS[name]
