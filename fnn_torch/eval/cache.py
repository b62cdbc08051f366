"""The optimal row, computed once: keyed by what it depends on, kept in memory and on disk.

The optimal row (:mod:`fnn_torch.eval.optimal`) is the best open-loop input on the exact plant. It depends on
the plant (the arm with its payload, actuators, friction and sensor), the reference, the numerics (step,
control period, integrator, dtype, device) and the optimiser's options, and on nothing a training run
learns. The seeds of a sweep, and every later evaluation of the same scenario, therefore share it; it costs
17–39 s each on two_link, more than the controllers' rows.

:func:`optimal_key` hashes those inputs (every tensor's bytes, every other field's ``repr``) into a
SHA-256 key. :class:`OptimalCache` maps keys to :class:`~fnn_torch.eval.optimal.OptimalResult` in
memory and, with a directory, in ``<dir>/<key>.pt`` files (tensors and plain values only, written to a
temp file and renamed into place, read back with ``weights_only=True``: a cache file cannot run code).
The warm start only decides where the optimiser begins; an entry records which controller's input it
started from, and is reused whichever controller would warm-start it now.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import tempfile
from pathlib import Path

import torch

from ..sim.plant import Plant
from ..sim.reference import Reference
from ..sim.rollout import Trajectory
from ..sim.timing import Timing
from .optimal import OptimalResult

__all__ = ["optimal_key", "OptimalCache", "CACHE_VERSION"]

CACHE_VERSION = 1  # bump when the optimiser or the entry layout changes: old entries are then never read


def _digest(h, value) -> None:
    """Feed ``value`` into the hash: tensors by dtype, shape and bytes; dataclasses field by field; the rest by repr."""
    if isinstance(value, torch.Tensor):
        x = value.detach().to("cpu").contiguous()
        h.update(f"tensor{x.dtype}{tuple(x.shape)}".encode())
        h.update(x.numpy().tobytes() if x.dtype != torch.bfloat16 else x.float().numpy().tobytes())
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        h.update(type(value).__name__.encode())
        for f in dataclasses.fields(value):
            h.update(f.name.encode())
            _digest(h, getattr(value, f.name))
    elif isinstance(value, dict):
        for k in sorted(value, key=repr):
            h.update(repr(k).encode())
            _digest(h, value[k])
    elif isinstance(value, (list, tuple)):
        h.update(f"{type(value).__name__}{len(value)}".encode())
        for v in value:
            _digest(h, v)
    else:
        h.update(repr(value).encode())


def optimal_key(plant: Plant, reference: Reference, timing: Timing, options: dict, initial: dict) -> str:
    """The SHA-256 of everything the optimal row depends on (module docstring)."""
    h = hashlib.sha256(f"fnn_torch optimal row v{CACHE_VERSION}".encode())
    for part in (plant, reference, timing, dict(options), dict(initial)):
        _digest(h, part)
    return h.hexdigest()


_TRAJECTORY = [f.name for f in dataclasses.fields(Trajectory) if f.name != "info"]


def _to_entry(found: OptimalResult, start: str | None) -> dict:
    traj = found.trajectory
    return {"version": CACHE_VERSION, "u": found.u.detach().cpu(), "start": start,
            "trajectory": {k: getattr(traj, k).detach().cpu() for k in _TRAJECTORY},
            "info": {k: v.detach().cpu() for k, v in traj.info.items()},
            "iterations": found.iterations, "converged": found.converged, "loss_history": list(found.loss_history),
            "method": found.method, "warm_start": found.warm_start, "tolerance": found.tolerance,
            "rollouts": found.rollouts}


def _from_entry(entry: dict, dtype: torch.dtype, device) -> tuple[OptimalResult, str | None]:
    move = lambda x: x.to(dtype=dtype, device=device)  # noqa: E731
    traj = Trajectory(**{k: move(v) for k, v in entry["trajectory"].items()},
                      info={k: move(v) for k, v in entry["info"].items()})
    found = OptimalResult(u=move(entry["u"]), trajectory=traj, iterations=entry["iterations"],
                          converged=entry["converged"], loss_history=entry["loss_history"], method=entry["method"],
                          warm_start=entry["warm_start"], tolerance=entry["tolerance"], rollouts=entry["rollouts"])
    return found, entry["start"]


class OptimalCache:
    """Optimal rows by :func:`optimal_key`: in memory, and in ``directory`` when given (shared by processes)."""

    def __init__(self, directory: str | os.PathLike | None = None):
        self.directory = None if directory is None else Path(directory)
        self._memory: dict[str, tuple[OptimalResult, str | None]] = {}
        self.hits = self.misses = 0

    def _path(self, key: str) -> Path:
        return self.directory / f"{key}.pt"

    def __contains__(self, key: str) -> bool:
        return key in self._memory or (self.directory is not None and self._path(key).is_file())

    def get(self, key: str, dtype: torch.dtype, device) -> tuple[OptimalResult, str | None] | None:
        """The cached (result, warm-start controller) or None; an unreadable or foreign file counts as absent."""
        if key in self._memory:
            self.hits += 1
            return self._memory[key]
        if self.directory is not None and self._path(key).is_file():
            try:
                entry = torch.load(self._path(key), map_location="cpu", weights_only=True)
                if entry.get("version") == CACHE_VERSION:
                    self._memory[key] = _from_entry(entry, dtype, device)
                    self.hits += 1
                    return self._memory[key]
            except Exception:  # noqa: BLE001 - a truncated or foreign file is recomputed and replaced
                pass
        self.misses += 1
        return None

    def put(self, key: str, found: OptimalResult, start: str | None) -> None:
        """Keep the row; on disk atomically (temp file, then rename), so readers never see half an entry."""
        self._memory[key] = (found, start)
        if self.directory is None:
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{key[:12]}.", suffix=".tmp", dir=self.directory)
        try:
            with os.fdopen(fd, "wb") as f:
                torch.save(_to_entry(found, start), f)
            os.replace(tmp, self._path(key))
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
