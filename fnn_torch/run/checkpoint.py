"""Checkpoints: dicts of plain types and tensors, written atomically, loaded with weights_only=True.

Layout (SPEC §7): ``format_version``, ``kind``, ``state_dict`` / controller data, ``model_args``,
``config`` (resolved, plain dict), ``robot`` (fingerprint), ``train_state`` (stage, step,
optimizer, RNG), ``metrics``, ``versions``. A crash while writing leaves the previous file intact:
the data goes to a temp file ``.<name>.XXXXXXXX.tmp`` in the same directory, is fsynced, renamed
over the target with ``os.replace``, and the directory is fsynced so that the rename survives a
power loss. A write that fails (disk full, read-only directory) raises a one-line
:class:`CheckpointError`; a kill mid-write leaves only the temp file, which :func:`remove_orphans`
deletes. Every error names the file.
"""

from __future__ import annotations

import errno
import os
import re
import secrets
import time
from pathlib import Path

import torch

from ..schema import first_line

__all__ = ["FORMAT_VERSION", "save_checkpoint", "load_checkpoint", "load_controller", "remove_orphans",
           "check_fingerprint", "CheckpointError", "library_versions"]

FORMAT_VERSION = 1

# tempfile.mkstemp's alphabet and length, so the one pattern also matches temp files of older versions
_TEMP_CHARS = "abcdefghijklmnopqrstuvwxyz0123456789_"
_TEMP_FILE = re.compile(r"\.(?P<target>.+)\.[a-z0-9_]{8}\.tmp")
# errno -> what the user can do about a failed write
_ADVICE = {
    errno.ENOSPC: "free disk space or write the run to another directory",
    errno.EROFS: "write the run to a writable directory",
    errno.EACCES: "make the directory writable or write the run to another directory",
    errno.EPERM: "make the directory writable or write the run to another directory",
}
if hasattr(errno, "EDQUOT"):
    _ADVICE[errno.EDQUOT] = "free space within your disk quota or write the run to another directory"
_NO_DIR_FSYNC = {errno.EINVAL, errno.ENOTSUP, errno.EBADF, errno.EISDIR}  # file systems that cannot fsync a directory


class CheckpointError(ValueError):
    """A checkpoint file is unreadable, corrupt, unwritable, or for another robot/architecture."""


def library_versions() -> dict[str, str]:
    import numpy

    from .. import __version__

    # plain str: TorchVersion is not weights_only-safe
    return {"fnn_torch": str(__version__), "torch": str(torch.__version__), "numpy": str(numpy.__version__)}


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------
def save_checkpoint(path: str | os.PathLike, data: dict) -> Path:
    """Write ``data`` (plus format_version and versions) to ``path`` atomically.

    The file gets the permissions of any file the process creates with ``open()`` (``0o666``
    less the umask, or the directory's default ACL): the temp file is created with mode 0o666
    and the kernel applies the umask, so no umask is read or changed. An ``OSError`` on the way
    (disk full, read-only or unwritable directory) becomes a one-line :class:`CheckpointError`
    naming the file, the step that failed and what to do; the previous file at ``path`` is then
    untouched and the temp file removed. Errors that are not the file system's (an object that
    cannot be pickled) propagate unchanged, with the same cleanup.
    """
    path = Path(path)
    payload = {"format_version": FORMAT_VERSION, "versions": library_versions(), **data}
    tmp, step = None, "creating the directory"
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        step = "creating a temporary file"
        tmp, fd = _create_temp(path)
        step = "writing the temporary file"
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)
            f.flush()
            step = "syncing the temporary file"
            os.fsync(f.fileno())
        step = "renaming the temporary file over it"
        os.replace(tmp, path)
        tmp = None
    except BaseException as exc:
        if tmp is not None:
            _discard(tmp)
        cause = _os_error(exc) if isinstance(exc, Exception) else None
        if cause is None:
            raise
        raise CheckpointError(f"cannot write checkpoint {path}: {step} failed ({_reason(cause)}); "
                              f"{_advice(cause)} (the previous {path.name}, if any, is unchanged)") from exc
    try:
        _fsync_dir(path.parent)
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} was written but syncing its directory failed ({_reason(exc)}), "
                              f"so it may not survive a power loss; {_advice(exc)}") from exc
    return path


def _create_temp(path: Path) -> tuple[Path, int]:
    """A new ``.<name>.XXXXXXXX.tmp`` next to ``path``, opened for writing (mode 0o666 less the umask)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0) | getattr(os, "O_CLOEXEC", 0)
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{''.join(secrets.choice(_TEMP_CHARS) for _ in range(8))}.tmp"
        try:
            return tmp, os.open(tmp, flags, 0o666)
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, f"no unused temporary file name next to {path}")


def _fsync_dir(directory: Path) -> None:
    """Make a rename in ``directory`` durable (POSIX; a no-op where directories cannot be fsynced)."""
    if os.name == "nt":
        return
    fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(fd)
    except OSError as exc:
        if exc.errno not in _NO_DIR_FSYNC:
            raise
    finally:
        os.close(fd)


def _discard(tmp: Path) -> None:
    try:
        os.unlink(tmp)
    except OSError:  # already gone, or the directory refuses: remove_orphans can retry later
        pass


def _os_error(exc: BaseException) -> OSError | None:
    """The OSError behind ``exc``: itself, or one torch.save wrapped in a RuntimeError (its cause/context)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, OSError):
            return exc
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return None


def _reason(exc: OSError) -> str:
    if exc.errno is not None:
        return os.strerror(exc.errno).lower()
    return first_line(exc)


def _advice(exc: OSError) -> str:
    return _ADVICE.get(exc.errno, "check the file system and retry")


def remove_orphans(directory: str | os.PathLike, min_age: float = 0.0) -> list[Path]:
    """Delete the temp files ``.<name>.XXXXXXXX.tmp`` that a save killed mid-write left in ``directory``.

    Only regular files matching the temp-file pattern of :func:`save_checkpoint` are touched, and
    only those last modified at least ``min_age`` seconds ago (give a few seconds when another
    process may be saving into the same directory right now). Returns the removed paths, sorted;
    a directory that does not exist has none.
    """
    directory = Path(directory)
    if not directory.is_dir():
        return []
    now, removed = time.time(), []
    for entry in os.scandir(directory):
        if not (_TEMP_FILE.fullmatch(entry.name) and entry.is_file(follow_symlinks=False)):
            continue
        try:
            if now - entry.stat(follow_symlinks=False).st_mtime < min_age:
                continue
            os.unlink(entry.path)
        except FileNotFoundError:  # renamed or removed meanwhile by its writer
            continue
        except OSError as exc:
            raise CheckpointError(f"cannot remove the orphaned temp file {entry.path} ({_reason(exc)}); "
                                  f"{_advice(exc)}") from exc
        removed.append(Path(entry.path))
    return sorted(removed)


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------
def load_checkpoint(path: str | os.PathLike, kind: str | None = None, robot: dict | None = None) -> dict:
    """Load and check a checkpoint; errors are one-line :class:`CheckpointError` naming the file and the problem.

    ``kind``: the expected ``kind`` field; ``robot``: the expected robot fingerprint (its name,
    dof and joint names must match; a different parameter hash is reported too).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # unpickling error, truncated file, pickled code
        raise CheckpointError(f"checkpoint {path} cannot be loaded safely (weights_only=True): {_load_failure(exc)}; "
                              "restore it from a good copy or write it again") from exc
    if not isinstance(data, dict) or "format_version" not in data:
        raise CheckpointError(f"checkpoint {path} is not an fnn_torch checkpoint (no format_version)")
    if data["format_version"] != FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format_version {data['format_version']!r}, "
                              f"this library reads {FORMAT_VERSION}")
    if kind is not None and data.get("kind") != kind:
        raise CheckpointError(f"checkpoint {path} holds a {data.get('kind')!r} checkpoint, expected {kind!r}")
    if robot is not None:
        check_fingerprint(data.get("robot"), robot, f"checkpoint {path}")
    return data


def _load_failure(exc: Exception) -> str:
    """One line on why torch.load failed (its messages run over several lines and paragraphs)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if not lines:  # EOFError of an empty file
        return f"{type(exc).__name__}: the file is empty or truncated"
    # the weights-only unpickler says what it refused on a later line, after a paragraph about torch 2.6
    line = next((x for x in lines if "GLOBAL" in x or x.startswith("Unsupported")), lines[0])[:300].rstrip(".")
    if "GLOBAL" in line:
        line += " (the file holds pickled code or objects, not only plain data and tensors; nothing was run)"
    elif line.startswith("Unsupported"):
        line += " (not a PyTorch checkpoint, or a damaged one)"
    elif "PytorchStreamReader" in line:  # a truncated or damaged zip: the first sentence says which
        line = line.split(". ", 1)[0] + " (the file is truncated or corrupt)"
    return f"{type(exc).__name__}: {line}"


def load_controller(path: str | os.PathLike, kind: str | None = None, robot: dict | None = None,
                    dof: int | None = None):
    """Load the checkpoint at ``path`` and rebuild its controller (an FFNN, FNGS or TunablePID).

    ``kind``, ``robot`` (fingerprint) and ``dof`` are what the caller expects; ``dof`` defaults
    to the fingerprint's. Every problem (the file, its kind or robot, its state dict or
    model_args) is a one-line :class:`CheckpointError` beginning ``checkpoint <path>``.
    """
    from .serialization import controller_from_dict  # serialization imports the controllers, not the reverse

    data = load_checkpoint(path, kind=kind, robot=robot)
    if dof is None and robot is not None:
        dof = robot.get("dof")
    try:
        return controller_from_dict(data, kind=kind, dof=dof, where=f"checkpoint {Path(path)}")
    except ValueError as exc:
        raise CheckpointError(str(exc)) from exc


def check_fingerprint(saved: dict | None, expected: dict, where: str) -> None:
    """Name, dof and joint names must agree; a parameter-hash mismatch is a different arm too."""
    if not isinstance(saved, dict):
        raise CheckpointError(f"{where} has no robot fingerprint")
    for key in ("name", "dof", "joint_names", "params_hash"):
        if saved.get(key) != expected.get(key):
            raise CheckpointError(
                f"{where} was made for robot {saved.get('name')!r} ({saved.get('dof')} joints "
                f"{saved.get('joint_names')}, params {saved.get('params_hash')}) but the robot here is "
                f"{expected.get('name')!r} ({expected.get('dof')} joints {expected.get('joint_names')}, "
                f"params {expected.get('params_hash')}): {key} differs"
            )
