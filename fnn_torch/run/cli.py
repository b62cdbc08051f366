"""The command line's error contract: a user error is one line, ``error: <what, where, what is allowed>``.

``run_cli(main)`` runs a ``@hydra.main`` function. Errors in what the user gave (the config and
its overrides, a URDF or YAML, a checkpoint, the run dir, a training that diverged, a disk that
is full or read-only) print one line on stderr and exit with status 1, with no traceback. Any
other exception is a bug and keeps its traceback. ``HYDRA_FULL_ERROR=1`` shows the traceback of
every error.

``checked_config`` is how each of the four scripts (train.py, evaluate.py, identify.py, export.py)
reads its config: Hydra's composition as plain data, through the script's check, before any work;
with ``owner`` (the script's name) it then claims the script's output dir
(:func:`fnn_torch.run.rundir.claim_dir`: a dir another script made, the working directory, the
source tree and a config value that would rename or move a templated ``hydra.run.dir`` are refused).
A check is built from :mod:`fnn_torch.schema`: ``check_top_level`` for the top-level keys (a dict of
rule fields), ``check_section`` for each section (a dataclass), then the rules across keys.
"""

from __future__ import annotations

import contextlib
import os
import sys
from pathlib import Path
from typing import Callable, Iterator

import yaml
from omegaconf import OmegaConf

from ..learn.logs import LogError
from ..schema import ConfigError, kill_point
from .checkpoint import CheckpointError
from .export import ExportError
from .rundir import RunDirError, check_dir_names, claim_dir, removed_if_left_empty

__all__ = ["USER_ERRORS", "run_cli", "checked_config", "one_line", "save_config_dir", "kill_point"]

# LogError: a measured log (data=) that cannot be used; ExportError: a controller export.py cannot write;
# FloatingPointError: a training or rollout that diverged (SimulationError is one); OSError: the disk.
USER_ERRORS = (ConfigError, CheckpointError, RunDirError, LogError, ExportError, FloatingPointError, OSError)


def _is_composition_error(exc: BaseException) -> bool:
    """Hydra's and OmegaConf's errors about the config files and overrides (checked by module: no Hydra import)."""
    return type(exc).__module__.split(".")[0] in ("hydra", "omegaconf")


_OMEGACONF_DETAIL = ("full_key:", "object_type=", "reference_type=")  # OmegaConf's context lines


def one_line(exc: BaseException) -> str:
    parts = [str(exc)]
    if _is_composition_error(exc) and exc.__cause__ is not None:
        parts.append(str(exc.__cause__))
    if isinstance(exc, OSError) and exc.filename is not None and exc.strerror:
        parts = [f"cannot write {exc.filename}: {exc.strerror}"]
    out: list[str] = []
    listing = False  # after "Available options in 'plant':" the options follow, one per line
    for line in (line.strip().rstrip(".") for part in parts for line in part.splitlines()):
        if line.startswith("Config search path"):  # Hydra's config dirs: not the user's mistake
            break
        if not line or line.startswith(_OMEGACONF_DETAIL) or line in out:
            continue
        if listing:
            out[-1] += (" " if out[-1].endswith(":") else ", ") + line
        else:
            out.append(line)
            listing = line.endswith(":")
    return "; ".join(out) or type(exc).__name__


class _WithoutJobEcho:
    """stderr without Hydra's "Error executing job with overrides: [...]" (written before it re-raises)."""

    def __init__(self, stream):
        self._stream = stream

    def write(self, text: str) -> int:
        return len(text) if text.startswith("Error executing job with overrides") else self._stream.write(text)

    def __getattr__(self, name):
        return getattr(self._stream, name)


def run_cli(main) -> None:
    if os.environ.get("HYDRA_FULL_ERROR") == "1":
        main()
        return
    os.environ["HYDRA_FULL_ERROR"] = "1"  # Hydra re-raises instead of printing; the reporting is ours
    stderr, sys.stderr = sys.stderr, _WithoutJobEcho(sys.stderr)
    try:
        main()
    except Exception as exc:
        if not (isinstance(exc, USER_ERRORS) or _is_composition_error(exc)):
            raise
        print(f"error: {one_line(exc)}", file=stderr)
        raise SystemExit(1) from None
    finally:
        sys.stderr = stderr


def _hydra_dir() -> tuple[str, str, str] | None:
    """(the job's run dir as written, with its interpolations; as Hydra made it, before normalising ``..``; the
    setting that names it) while a Hydra job runs, else None. Hydra's ``now`` resolver is cached: the second is
    the dir Hydra made."""
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode

    if not HydraConfig.initialized():
        return None
    hc = HydraConfig.get()
    names = (("sweep", "dir"), ("sweep", "subdir")) if hc.mode == RunMode.MULTIRUN else (("run", "dir"),)
    raw = {group: OmegaConf.to_container(hc[group], resolve=False) for group, _ in names}
    written = "/".join(str(raw[group][key]) for group, key in names)
    setting = f"hydra.{'.'.join(names[-1])}=<{'name' if len(names) > 1 else 'dir'}>"
    return written, os.path.join(*(str(hc[group][key]) for group, key in names)), setting


@contextlib.contextmanager
def checked_config(cfg, check: Callable[[dict], dict], out_dir: Path | None = None,
                   owner: str | None = None) -> Iterator[dict]:
    """``cfg`` (Hydra's DictConfig) resolved to plain data and passed through ``check``, the script's schema.

    A bad key is a one-line :class:`~fnn_torch.schema.ConfigError` before any work. With ``out_dir``, an error
    raised here or in the body leaves no empty ``out_dir`` behind (the dir Hydra made for the run). With
    ``owner`` too, ``out_dir`` is then claimed as that script's (:func:`~fnn_torch.run.rundir.claim_dir`), after
    the names that the templated run dir takes from config keys are checked
    (:func:`~fnn_torch.run.rundir.check_dir_names`).
    """
    hydra_dir = _hydra_dir() if out_dir is not None else None
    made = hydra_dir[1] if hydra_dir and os.path.abspath(hydra_dir[1]) == os.path.abspath(out_dir) else out_dir
    with removed_if_left_empty(made) if out_dir is not None else contextlib.nullcontext():
        config = check(OmegaConf.to_container(cfg, resolve=True))
        if owner is not None and out_dir is not None:
            if hydra_dir is not None:
                check_dir_names(config, hydra_dir[0], instead=hydra_dir[2])
            claim_dir(out_dir, owner)
        yield config


def _write_atomic(path: Path, text: str) -> None:
    """``text`` into ``path`` via a temp file in its dir and ``os.replace``: a kill leaves the old file or the new."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def save_config_dir(out_dir: Path, config: dict, overrides: list[str], hydra_yaml: str) -> None:
    """``<out>/.hydra/``: the validated config (what ``evaluate.py run_dir=`` reads), the overrides, Hydra's config.

    The entry scripts write it themselves after their checks (``hydra.output_subdir: null``), so a
    refused run never overwrites the record of another. Each file is replaced atomically.
    """
    out = Path(out_dir) / ".hydra"
    out.mkdir(parents=True, exist_ok=True)
    _write_atomic(out / "config.yaml", yaml.safe_dump(config, sort_keys=False))
    _write_atomic(out / "overrides.yaml", yaml.safe_dump(overrides))
    _write_atomic(out / "hydra.yaml", hydra_yaml)
