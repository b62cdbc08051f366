"""The command line's error contract: a user error is one line, ``error: <what, where, what is allowed>``.

``run_cli(main)`` runs a ``@hydra.main`` function. Errors in what the user gave (the config and
its overrides, a URDF or YAML, a checkpoint, the run dir, a training that diverged, a disk that
is full or read-only) print one line on stderr and exit with status 1, with no traceback. Any
other exception is a bug and keeps its traceback. ``HYDRA_FULL_ERROR=1`` shows the traceback of
every error.

``checked_config`` is how each of the four scripts (train.py, evaluate.py, identify.py, export.py)
reads its config: Hydra's composition as plain data, through the script's check, before any work.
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
from ..schema import ConfigError
from .checkpoint import CheckpointError
from .export import ExportError
from .rundir import RunDirError, removed_if_left_empty

__all__ = ["USER_ERRORS", "run_cli", "checked_config", "one_line", "save_config_dir"]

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


@contextlib.contextmanager
def checked_config(cfg, check: Callable[[dict], dict], out_dir: Path | None = None) -> Iterator[dict]:
    """``cfg`` (Hydra's DictConfig) resolved to plain data and passed through ``check``, the script's schema.

    A bad key is a one-line :class:`~fnn_torch.schema.ConfigError` before any work. With ``out_dir``, an error
    raised here or in the body leaves no empty ``out_dir`` behind (the dir Hydra made for the run).
    """
    with removed_if_left_empty(out_dir) if out_dir is not None else contextlib.nullcontext():
        yield check(OmegaConf.to_container(cfg, resolve=True))


def save_config_dir(out_dir: Path, config: dict, overrides: list[str], hydra_yaml: str) -> None:
    """``<out>/.hydra/``: the validated config (what ``evaluate.py run_dir=`` reads), the overrides, Hydra's config.

    The entry scripts write it themselves after their checks (``hydra.output_subdir: null``), so a
    refused run never overwrites the record of another.
    """
    out = Path(out_dir) / ".hydra"
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    (out / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    (out / "hydra.yaml").write_text(hydra_yaml)
