"""Checkpoints: dicts of plain types and tensors, written atomically, loaded with weights_only=True.

Layout (SPEC §7): ``format_version``, ``kind``, ``state_dict`` / controller data, ``model_args``,
``config`` (resolved, plain dict), ``robot`` (fingerprint), ``train_state`` (stage, step,
optimizer, RNG), ``metrics``, ``versions``. A crash while writing leaves the previous file intact
(temp file in the same directory, fsync, ``os.replace``).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch

__all__ = ["FORMAT_VERSION", "save_checkpoint", "load_checkpoint", "CheckpointError", "library_versions"]

FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint file is unreadable, corrupt, or for another robot/architecture."""


def library_versions() -> dict[str, str]:
    import numpy

    from . import __version__

    return {"fnn_torch": str(__version__), "torch": str(torch.__version__), "numpy": str(numpy.__version__)}  # plain str: TorchVersion is not weights_only-safe


def save_checkpoint(path: str | os.PathLike, data: dict) -> Path:
    """Write ``data`` (plus format_version and versions) to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format_version": FORMAT_VERSION, "versions": library_versions(), **data}
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def load_checkpoint(path: str | os.PathLike, kind: str | None = None, robot: dict | None = None) -> dict:
    """Load and check a checkpoint; errors name the file and the problem.

    ``kind``: the expected ``kind`` field; ``robot``: the expected robot fingerprint (its name,
    dof and joint names must match; a different parameter hash is reported too).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling error, truncated file, pickled code
        raise CheckpointError(f"checkpoint {path} cannot be loaded safely (weights_only=True): {type(exc).__name__}: {exc}"[:2000]) from exc
    if not isinstance(data, dict) or "format_version" not in data:
        raise CheckpointError(f"checkpoint {path} is not an fnn_torch checkpoint (no format_version)")
    if data["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format_version {data['format_version']}, this library reads {FORMAT_VERSION}")
    if kind is not None and data.get("kind") != kind:
        raise CheckpointError(f"checkpoint {path} holds a {data.get('kind')!r} checkpoint, expected {kind!r}")
    if robot is not None:
        check_fingerprint(data.get("robot"), robot, str(path))
    return data


def check_fingerprint(saved: dict | None, expected: dict, where: str) -> None:
    """Name, dof and joint names must agree; a parameter-hash mismatch is a different arm too."""
    if not isinstance(saved, dict):
        raise CheckpointError(f"{where} has no robot fingerprint")
    for key in ("name", "dof", "joint_names", "params_hash"):
        if saved.get(key) != expected.get(key):
            raise CheckpointError(
                f"{where} was made for robot {saved.get('name')!r} ({saved.get('dof')} joints {saved.get('joint_names')}, "
                f"params {saved.get('params_hash')}) but the robot here is {expected.get('name')!r} ({expected.get('dof')} joints "
                f"{expected.get('joint_names')}, params {expected.get('params_hash')}): {key} differs"
            )
