"""The sampled loop's timing: integration step, control period and integrator, one typed object.

:class:`Timing` travels from the config (``conf/timing/default.yaml``: ``timing.train`` for the
training rollouts, ``timing.eval`` for the evaluation) to :func:`~fnn_torch.sim.rollout.control_step`;
the controllers that integrate over the control period (PID, FN-GS, CTC, MRGS) take its
``control_dt`` when they are built. Nothing here has a default period: the config says it.

Units: s. The control period is a whole multiple of the integration step (zero-order hold over
``substeps`` steps of ``integrator``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from .integrators import INTEGRATORS

__all__ = ["Timing"]


def _seconds(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and x > 0 and math.isfinite(x)


@dataclass(frozen=True)
class Timing:
    """Integration step ``dt`` (s), control period ``control_dt`` (s) and the ``integrator`` (a name of
    :data:`~fnn_torch.sim.integrators.INTEGRATORS`); u is held for ``substeps = control_dt / dt`` steps."""

    dt: float  # s, integration step
    control_dt: float  # s, control period (zero-order hold)
    integrator: str = "rk4"  # fixed-step scheme of the plant's ODE

    def __post_init__(self):
        if not _seconds(self.dt):
            raise ValueError(f"integration step dt must be a positive number of seconds, got {self.dt}")
        if not _seconds(self.control_dt):
            raise ValueError(f"control period control_dt must be a positive number of seconds, got {self.control_dt}")
        ratio = self.control_dt / self.dt
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"control period {self.control_dt} s is not a whole multiple of the integration step "
                             f"{self.dt} s")
        if not isinstance(self.integrator, str) or self.integrator not in INTEGRATORS:
            raise ValueError(f'unknown integrator "{self.integrator}"; choose one of {", ".join(INTEGRATORS)}')
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "control_dt", float(self.control_dt))

    @property
    def substeps(self) -> int:
        """Integration steps per control period."""
        return round(self.control_dt / self.dt)

    def replace(self, **changes) -> "Timing":
        """A copy with ``changes`` (``dt``, ``control_dt``, ``integrator``), validated again."""
        return dataclasses.replace(self, **changes)
