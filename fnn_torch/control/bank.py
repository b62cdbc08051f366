"""Several controllers side by side in one batch: one rollout of the plant for all of them.

An evaluation runs every controller on the same arm and reference. On a CPU the eager rollout's cost is
per operation, not per batch element (a 2-link step costs about the same at batch 1 and batch 30), so
running K controllers as K rollouts pays for the plant's dynamics K times. :class:`ControllerBank` is
a controller whose batch is cut into contiguous blocks, block ``i`` driven by controller ``i``; the
plant integrates all blocks at once::

    bank = ControllerBank([pid, ctc, fngs], [3, 3, 3])   # each drives 3 batch elements
    traj = simulate(plant, bank, reference_of_batch_9, timing=timing)
    pid_traj, ctc_traj, fngs_traj = bank.split(traj)

Batch elements never interact in the plant, so each block's trajectory is the one the controller
would give alone (up to the floating-point order of a batched matrix product). What differs is what is
drawn per batch element: sensor noise and disturbances are drawn for the whole batch, so a noisy plant
gives each block another noise sequence than a solo rollout would (:func:`fnn_torch.eval.evaluation`
runs such plants one controller at a time).

Each controller keeps its own state (its keys prefixed ``"<i>/"``) and its own diagnostics
(``info``, also prefixed; :meth:`ControllerBank.split` gives each its own back).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import torch

from ..sim.rollout import Trajectory

__all__ = ["ControllerBank", "batch_slice"]


class ControllerBank:
    """Controllers ``controllers[i]`` on batch elements ``[offsets[i], offsets[i + 1])`` of one rollout."""

    def __init__(self, controllers: Sequence, sizes: Sequence[int]):
        controllers, sizes = list(controllers), list(sizes)
        if not controllers or len(controllers) != len(sizes):
            raise ValueError(f"ControllerBank needs one batch size per controller, got {len(controllers)} "
                             f"controller(s) and {len(sizes)} size(s)")
        if any(isinstance(s, bool) or not isinstance(s, int) or s < 1 for s in sizes):
            raise ValueError(f"ControllerBank sizes must be positive integers, got {sizes}")
        dofs = {c.dof for c in controllers}
        dts = {float(c.dt) for c in controllers}
        if len(dofs) != 1 or len(dts) != 1:
            raise ValueError(f"the controllers of a bank must share dof and dt, got dof {sorted(dofs)} and "
                             f"dt {sorted(dts)}")
        self.controllers, self.sizes = controllers, sizes
        self.dof, self.dt = dofs.pop(), dts.pop()
        self.offsets = [0]
        for s in sizes:
            self.offsets.append(self.offsets[-1] + s)
        self._keys: list[list[str]] = [[] for _ in controllers]

    @property
    def batch(self) -> int:
        return self.offsets[-1]

    def init_state(self, batch_shape=(), dtype=torch.float64, device="cpu") -> dict[str, torch.Tensor]:
        if tuple(batch_shape) != (self.batch,):
            raise ValueError(f"ControllerBank drives a batch of {self.batch} elements (sizes {self.sizes}), "
                             f"got batch shape {tuple(batch_shape)}")
        state = {}
        for i, (c, size) in enumerate(zip(self.controllers, self.sizes)):
            own = c.init_state((size,), dtype=dtype, device=device)
            self._keys[i] = list(own)
            state.update({f"{i}/{k}": v for k, v in own.items()})
        return state

    def __call__(self, state, ref, meas):
        us, new, info = [], {}, {}
        for i, c in enumerate(self.controllers):
            a, b = self.offsets[i], self.offsets[i + 1]
            own = {k: state[f"{i}/{k}"] for k in self._keys[i]}
            u, cstate, cinfo = c(own, tuple(r[a:b] for r in ref), tuple(m[a:b] for m in meas))
            us.append(u)
            new.update({f"{i}/{k}": v for k, v in cstate.items()})
            info.update({f"{i}/{k}": v for k, v in cinfo.items()})
        return torch.cat(us), new, info

    def block(self, batch_element: int) -> int:
        """The controller that drives ``batch_element``."""
        for i in range(len(self.controllers)):
            if batch_element < self.offsets[i + 1]:
                return i
        raise ValueError(f"batch element {batch_element} is outside the bank's {self.batch}")

    def split(self, traj: Trajectory) -> list[Trajectory]:
        """One trajectory per controller: its batch block, and its own diagnostics under their own names."""
        out = []
        for i in range(len(self.controllers)):
            prefix = f"{i}/"
            info = {k[len(prefix):]: v for k, v in traj.info.items() if k.startswith(prefix)}
            out.append(batch_slice(traj, self.offsets[i], self.offsets[i + 1], info))
        return out


def batch_slice(traj: Trajectory, a: int, b: int, info: dict | None = None) -> Trajectory:
    """Batch elements [a, b) of ``traj``; its diagnostics sliced alike, or ``info`` (already per block) as given."""
    fields = {f.name: getattr(traj, f.name)[:, a:b] for f in dataclasses.fields(traj) if f.name not in ("t", "info")}
    info = {k: v[:, a:b] for k, v in traj.info.items()} if info is None else info
    return Trajectory(t=traj.t, **fields, info=info)
