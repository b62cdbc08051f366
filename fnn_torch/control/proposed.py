"""The proposed controller (Fig. 1, Fig. 2): FF-NN feed-forward + decoupled FN-GS feedback.

Torque mode (eq. 2): ``τ = FFNN(x1) + α̂(q) u_FN(x2)`` with the decoupling matrix α̂ = M̂(q) of a
nominal model; the FF-NN is the model-base part β (it learned the inverse dynamics of eq. 6)
and ``α̂ u_FN`` the feedback error compensator α f'. ``nominal_bias=True`` adds the nominal
ĥ(q, q̇) = Ĉ q̇ + Ĝ as well (then ``τ = M̂ u_FN + ĥ + FFNN``: computed torque with a scheduled
gain and a learned residual). Without a nominal model α̂ = I.

Servo mode (Fig. 2): ``u = u_FF + u_FN``, both position commands.

With ``feedback=TunablePID`` instead of an FN-GS this is the FF-NN + fixed-PID ablation, with
``feedback=NoFeedback`` the FF-NN alone.
"""

from __future__ import annotations

import torch
from torch import nn

from ..model import dynamics
from ..model.robot import RobotModel

__all__ = ["FNNController", "NoFeedback"]


class NoFeedback(nn.Module):
    """A feedback part that outputs nothing: ``FNNController(ffnn, NoFeedback(n, dt))`` is the FF-NN alone
    (Fig. 10: the feed-forward network driving the servo open loop)."""

    def __init__(self, dof: int, dt: float):
        super().__init__()
        self.dof, self.dt = int(dof), float(dt)

    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu"):
        return {}

    def compensate(self, state, e, ed):
        return torch.zeros_like(e), state, {}


class FNNController(nn.Module):
    MODES = ("torque", "servo")

    def __init__(self, feedforward: nn.Module | None, feedback: nn.Module, nominal: RobotModel | None = None,
                 mode: str = "torque", nominal_bias: bool = False):
        super().__init__()
        if mode not in self.MODES:
            raise ValueError(f'unknown mode "{mode}"; choose one of {", ".join(self.MODES)}')
        if not hasattr(feedback, "compensate"):
            raise ValueError("feedback must provide compensate(state, e, ė) (FNGS or TunablePID), "
                             f"got {type(feedback).__name__}")
        if nominal is not None and not isinstance(nominal, RobotModel):
            raise ValueError(f"nominal must be a RobotModel or None, got {type(nominal).__name__}")
        if nominal_bias and nominal is None:
            raise ValueError("nominal_bias=True needs a nominal model")
        dofs = {"feedback": feedback.dof}
        if feedforward is not None:
            dofs["feedforward"] = feedforward.dof
        if nominal is not None:
            dofs["nominal"] = nominal.dof
        if len(set(dofs.values())) != 1:
            raise ValueError(f"parts disagree on the number of joints: {dofs}")
        self.feedforward, self.feedback = feedforward, feedback
        self.nominal, self.mode, self.nominal_bias = nominal, mode, nominal_bias
        self.dof, self.dt = feedback.dof, feedback.dt

    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu"):
        return self.feedback.init_state(batch_shape, dtype=dtype, device=device)

    def forward(self, state, ref, meas):
        (q_d, qd_d, qdd_d), (q, qd) = ref, meas
        u_fb, state, info = self.feedback.compensate(state, q_d - q, qd_d - qd)
        info = dict(info, u_fb=u_fb)
        if self.mode == "torque" and self.nominal is not None:
            # α̂(q) u_FN (+ ĥ) as one RNEA, without forming M̂: RNEA(q, q̇, u) = M̂ u + ĥ
            if self.nominal_bias:
                u_fb = dynamics.inverse_dynamics(self.nominal, q, qd, u_fb, check=False)
            else:
                u_fb = dynamics.mass_matrix_times(self.nominal, q, u_fb, check=False)
        if self.feedforward is None:
            return u_fb, state, info
        u_ff = self.feedforward(q_d, qd_d, qdd_d)
        info["u_ff"] = u_ff
        return u_ff + u_fb, state, info
