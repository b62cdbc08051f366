"""FF-NN: the feed-forward neural compensator that learns the servo's inverse dynamics (eq. 6-14, Fig. 3).

One 3-4-1 network per joint. Joint j's input is ``I(k) = [r, ṙ, r̈]`` of its own reference
(eq. 11), or, with ``all_joints=True``, the whole ``x1 = [q_d, q̇_d, q̈_d]`` of every joint (eq. 8;
the per-joint networks are the diagonal blocks of eq. 7). The units are linear, ``f(x) = x``
(eq. 12-13), unless ``activation="tanh"``:

    ψ_i = Σ_j ω_ij I_j        (eq. 13, hidden layer, no bias in the linear network)
    Φ̂  = Σ_i ω_i ψ_i         (eq. 12; the garbled "ω_i²" is read as the second layer's weights)

trained on ``E = ½ (Φ̂ - Φ)²`` (eq. 14). For the linear network the input-output map is linear,
``Φ̂ = c · I`` with ``c = W2 W1`` (``effective_coefficients()``); fitted on the linear servo of
eq. 9 it converges to the inverse dynamics of eq. 10, ``c = [1, k_v/k_p, J/k_p]``.

Inputs are divided by ``input_scale`` and the output multiplied by ``output_scale`` (both stored
with the model as buffers) so the weights are O(1) whatever the units. ``bias=True`` adds an output
bias to the linear network (an extension: it lets the feed-forward carry a constant torque such as
gravity at the working point; the paper's network has none).
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["FFNN", "FFNN_ACTIVATIONS", "FFNN_TARGETS"]

FFNN_ACTIVATIONS = {"linear": lambda x: x, "tanh": torch.tanh}
FFNN_TARGETS = ("full", "eq6")  # what the FF-NN learns: the whole inverse model, or eq. 6 (fnn_torch.learn.training)


class FFNN(nn.Module):
    """Per-joint feed-forward network u_FF = FFNN(q_d, q̇_d, q̈_d), shapes (..., n) -> (..., n)."""

    def __init__(self, dof: int, hidden: int = 4, activation: str = "linear", all_joints: bool = False,
                 input_scale=None, output_scale=None, seed: int | None = None, bias: bool = False):
        super().__init__()
        if not (isinstance(dof, int) and dof >= 1):
            raise ValueError(f"dof must be a positive integer, got {dof!r}")
        if not (isinstance(hidden, int) and hidden >= 1):
            raise ValueError(f"hidden must be a positive integer number of units, got {hidden!r}")
        if activation not in FFNN_ACTIVATIONS:
            raise ValueError(f'unknown FF-NN activation "{activation}"; choose one of {", ".join(FFNN_ACTIVATIONS)}')
        self.dof, self.hidden, self.activation, self.all_joints = dof, hidden, activation, bool(all_joints)
        self.bias = bool(bias) or activation != "linear"  # tanh units always have biases
        m = 3 * dof if all_joints else 3
        self.inputs = m
        gen = torch.Generator().manual_seed(seed) if seed is not None else None
        bound = 1.0 / math.sqrt(m)
        w1 = (torch.rand(dof, hidden, m, generator=gen, dtype=torch.float64) * 2 - 1) * bound
        w2 = (torch.rand(dof, hidden, generator=gen, dtype=torch.float64) * 2 - 1) / math.sqrt(hidden)
        self.w1, self.w2 = nn.Parameter(w1), nn.Parameter(w2)  # ω_ij, ω_i
        if activation != "linear":  # the paper's linear network has no biases
            self.b1 = nn.Parameter(torch.zeros(dof, hidden, dtype=torch.float64))
        if self.bias:
            self.b2 = nn.Parameter(torch.zeros(dof, dtype=torch.float64))
        self.register_buffer("input_scale", self._scale(input_scale, (dof, m), "input_scale"))
        self.register_buffer("output_scale", self._scale(output_scale, (dof,), "output_scale"))

    @staticmethod
    def _scale(value, shape, name) -> torch.Tensor:
        if value is None:
            return torch.ones(shape, dtype=torch.float64)
        s = torch.as_tensor(value, dtype=torch.float64)
        try:
            s = s.expand(shape).clone()
        except RuntimeError:
            raise ValueError(f"{name} must broadcast to shape {shape}, got {tuple(s.shape)}") from None
        if not bool(torch.all(s > 0)):
            raise ValueError(f"{name} must be > 0, got {s.tolist()}")
        return s

    def model_args(self) -> dict:
        return {"dof": self.dof, "hidden": self.hidden, "activation": self.activation, "all_joints": self.all_joints,
                "bias": self.bias}

    def features(self, q_d: torch.Tensor, qd_d: torch.Tensor, qdd_d: torch.Tensor) -> torch.Tensor:
        """Network inputs (..., n, m): per joint [r, ṙ, r̈] (eq. 11) or the whole x1 (eq. 8), unscaled."""
        if self.all_joints:
            x1 = torch.cat([q_d, qd_d, qdd_d], -1)  # (..., 3n) = [q_d1..q_dn, q̇_d1.., q̈_d1..]
            return x1.unsqueeze(-2).expand(*x1.shape[:-1], self.dof, self.inputs)
        return torch.stack([q_d, qd_d, qdd_d], -1)  # (..., n, 3)

    def forward(self, q_d: torch.Tensor, qd_d: torch.Tensor, qdd_d: torch.Tensor) -> torch.Tensor:
        x = self.features(q_d, qd_d, qdd_d) / self.input_scale.to(q_d.dtype)
        w1, w2 = self.w1.to(q_d.dtype), self.w2.to(q_d.dtype)
        psi = (w1 * x.unsqueeze(-2)).sum(-1)  # ψ (..., n, hidden), eq. 13
        if self.activation != "linear":
            psi = FFNN_ACTIVATIONS[self.activation](psi + self.b1.to(q_d.dtype))
        out = (w2 * psi).sum(-1)  # Φ̂ (..., n), eq. 12
        if self.bias:
            out = out + self.b2.to(q_d.dtype)
        return out * self.output_scale.to(q_d.dtype)

    def effective_coefficients(self) -> torch.Tensor:
        """c (n, m) with Φ̂ = c · I for the linear network: output_scale · (W2 W1) / input_scale."""
        if self.activation != "linear":
            raise ValueError("effective_coefficients() needs the linear network; "
                             f"this one uses {self.activation!r} units")
        c = (self.w2.unsqueeze(-1) * self.w1).sum(-2)  # W2 · W1, (n, m)
        return self.output_scale.unsqueeze(-1) * c / self.input_scale

    def effective_offset(self) -> torch.Tensor:
        """Constant term (n,) of the linear network's map (zero without ``bias``)."""
        if self.activation != "linear":
            raise ValueError(f"effective_offset() needs the linear network; this one uses {self.activation!r} units")
        return self.output_scale * self.b2 if self.bias else torch.zeros_like(self.output_scale)
