"""A training run's directory (SPEC §7): one writer at a time, never clobbered, resumed only as itself.

Layout: ``.hydra/`` (the config as composed), ``checkpoints/`` (``ffnn.pt``, ``fngs.pt``,
``pid.pt``, ``last.pt``), ``tb/``, ``eval.md``, and ``.lock`` while a process writes it.

- **Lock:** an exclusive ``flock`` on ``.lock`` for the writer's lifetime; a second writer is
  refused (the kernel drops the lock when the process dies, so a kill leaves no stale lock).
- **No clobbering:** a fresh run into a directory that already holds a run is refused unless
  ``overwrite=true`` (then the old outputs are removed first).
- **Resume as itself:** ``resume=true`` refuses a config that differs from the one in
  ``last.pt`` except in :data:`~fnn_torch.run.config.RESUMABLE_KEYS`, and shows the difference.
- Orphaned temp files of a killed checkpoint write are removed when the run is opened.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
from pathlib import Path

from omegaconf import OmegaConf

from ..control.registry import CONTROLLERS, TUNED_BASELINES, compared_controllers, controller_spec
from ..schema import ConfigError
from .checkpoint import CheckpointError, load_checkpoint, load_controller, remove_orphans, save_checkpoint
from .config import upgrade_config
from .experiment import build_experiment
from .serialization import controller_to_dict

__all__ = ["RunDirError", "RunDir", "STAGES", "config_diff", "removed_if_left_empty", "read_run_dir",
           "load_controllers", "RUN_SECTIONS", "run_experiment"]

# a run's stages in order (last.pt says which one it is in): stage 1, stage 2, each tuned baseline, the evaluation
STAGES = ("ffnn", "main", *(CONTROLLERS[name].checkpoint for name in TUNED_BASELINES), "eval", "done")
OUTPUTS = ("checkpoints", "tb", "eval.md", ".hydra")  # what a run writes (what overwrite=true removes)


_LOCKED_HERE: set[Path] = set()  # run dirs whose .lock this process took (another's lock is never removed)


class RunDirError(ValueError):
    """The run directory cannot be used as asked (in use, holds another run, differs on resume)."""


def _flatten(value, prefix: str = "") -> dict:
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(_flatten(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    return {prefix: value}


def config_diff(old: dict, new: dict, ignore=()) -> list[str]:
    """``key: old -> new`` for every leaf that differs, keys in ``ignore`` (and below them) left out."""
    a, b = _flatten(old), _flatten(new)
    skip = tuple(ignore)
    keys = sorted(k for k in set(a) | set(b) if not any(k == i or k.startswith(i + ".") for i in skip))
    return [f"{k}: {a.get(k, '<absent>')!r} -> {b.get(k, '<absent>')!r}" for k in keys if a.get(k) != b.get(k)]


class RunDir:
    """Where a run writes, and its checkpoints: one place that knows the layout."""

    def __init__(self, path: Path, config: dict, fingerprint: dict):
        self.path, self.config, self.fingerprint = Path(path), config, fingerprint
        self.ckpt = self.path / "checkpoints"
        self._lock = None

    # -- opening --------------------------------------------------------------------------------
    def has_run(self) -> bool:
        return any((self.path / name).exists() for name in ("checkpoints", "tb", "eval.md"))

    def lock(self) -> None:
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as exc:
            raise RunDirError(f"cannot write run dir {self.path}: {exc.strerror}; choose a writable "
                              "hydra.run.dir") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise RunDirError(f"run dir {self.path} is in use by another process (it holds {self.path / '.lock'}); "
                              "wait for it or choose another hydra.run.dir") from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._lock = fd
        _LOCKED_HERE.add(self.path.absolute())

    def open(self, resume: bool, overwrite: bool, resumable=()) -> dict:
        """Lock and check the directory; returns the progress to resume from (``{"stage": "ffnn"}`` if fresh)."""
        self.lock()
        remove_orphans(self.ckpt)
        if resume:
            last = self.ckpt / "last.pt"
            if not last.is_file():
                raise RunDirError(f"resume=true, but {last} does not exist; the run never saved a checkpoint "
                                  "(start it again without resume=true)")
            data = load_checkpoint(last, kind="last", robot=self.fingerprint)
            diff = config_diff(upgrade_config(data["config"]), self.config, ignore=resumable)  # a 0.1 run too
            if diff:
                raise RunDirError(f"resume=true with a config that differs from the run's in {len(diff)} key(s): "
                                  + "; ".join(diff) + " (only " + ", ".join(resumable) + " may change)")
            return data["train_state"]
        if self.has_run():
            if not overwrite:
                raise RunDirError(f"run dir {self.path} already holds a run; resume it (resume=true), choose another "
                                  "hydra.run.dir, or replace it (overwrite=true)")
            for name in OUTPUTS:
                target = self.path / name
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()
        return {"stage": "ffnn", "epoch": 0}

    def close(self) -> None:
        if self._lock is not None:
            os.close(self._lock)
            self._lock = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- checkpoints ----------------------------------------------------------------------------
    def save_module(self, name: str, module, train_state: dict, metrics: dict | None = None) -> Path:
        return save_checkpoint(self.ckpt / f"{name}.pt", {**controller_to_dict(module), "config": self.config,
                                                          "robot": self.fingerprint, "train_state": train_state,
                                                          "metrics": metrics or {}})

    def save_progress(self, state: dict) -> Path:
        """``last.pt``: the stage the run is in and, mid-stage, what resuming it needs."""
        return save_checkpoint(self.ckpt / "last.pt", {"kind": "last", "config": self.config, "robot": self.fingerprint,
                                                       "train_state": state, "metrics": {}})

    def load_metrics(self, name: str) -> dict:
        """The ``metrics`` of checkpoint ``name`` ({} if it has none)."""
        return load_checkpoint(self.ckpt / f"{name}.pt").get("metrics") or {}

    def load_module(self, name: str, kind: str, dof: int):
        return load_controller(self.ckpt / f"{name}.pt", kind=kind, robot=self.fingerprint, dof=dof)


@contextlib.contextmanager
def removed_if_left_empty(path: Path, top: Path | None = None):
    """On an exception, remove ``path`` (and its parents up to ``top``, the working directory by default)
    if the failed run left nothing in it but its lock: a refused start leaves no empty directories."""
    path, top = Path(path).absolute(), Path(top or os.getcwd()).absolute()
    try:
        yield
    except BaseException:
        with contextlib.suppress(OSError):
            ours = {".lock"} if path in _LOCKED_HERE else set()
            if path.is_dir() and {p.name for p in path.iterdir()} <= ours:
                (path / ".lock").unlink(missing_ok=True)
                path.rmdir()
                path = path.parent  # the parents Hydra made for it, inside the working directory
                while path != top and top in path.parents and not any(path.iterdir()):
                    path.rmdir()
                    path = path.parent
        raise


# -- reading a finished (or stopped) run: evaluate.py and export.py ---------------------------------
RUN_SECTIONS = ("robot", "plant", "controller", "baselines", "trainer", "timing")  # what evaluating/exporting reads


def run_experiment(train_cfg: dict, dtype: str, device: str):
    """The run's Experiment from its config validated on :data:`RUN_SECTIONS`, on ``dtype`` and ``device``."""
    return build_experiment({**{k: train_cfg[k] for k in RUN_SECTIONS}, "dtype": dtype, "device": device})


def read_run_dir(run_dir: Path, key: str = "run_dir") -> tuple[Path, dict]:
    """(checkpoint dir, training config as plain data) of a train run dir; a 0.1 run's config in today's keys."""
    config_file = Path(run_dir) / ".hydra" / "config.yaml"
    if not config_file.is_file():
        raise ConfigError(f"{key} {run_dir} has no .hydra/config.yaml; is it a train.py run dir?")
    return Path(run_dir) / "checkpoints", upgrade_config(OmegaConf.to_container(OmegaConf.load(config_file),
                                                                                 resolve=True))


def load_controllers(ckpt_dir: Path, exp, require_main: bool = True) -> dict:
    """Every controller of the comparison, rebuilt from a run's checkpoints and its ``exp`` (experiment.Experiment).

    With ``require_main`` a run whose main controller (or its FF-NN) was never saved is an error;
    without, that controller is left out and the baselines the run did save are returned.
    """
    config, fingerprint = exp.config, exp.nominal.fingerprint()
    name = config["controller"]["name"]
    spec = controller_spec(name)

    def module(stem, kind):
        path = Path(ckpt_dir) / f"{stem}.pt"
        return load_controller(path, kind=kind, robot=fingerprint, dof=exp.dof) if path.is_file() else None

    ffnn = module("ffnn", "ffnn") if spec.uses_ffnn else None
    trained = module(spec.checkpoint, spec.kind) if spec.checkpoint else None
    missing = [f"{s}.pt" for s, m in (("ffnn", ffnn if spec.uses_ffnn else 0), (spec.checkpoint, trained)) if m is None]
    main = None
    if missing and require_main:
        raise CheckpointError(f"{ckpt_dir} lacks {' and '.join(missing)} of the {name} controller "
                              "(did the run stop before saving it?)")
    if not missing:
        main, trainable = exp.build_controller(name, config["controller"], ffnn)
        if trainable is main:
            main = trained
        elif trainable is not None:  # the checkpoint's own module (its model_args: integral form, bounds, dt)
            slot = next(attr for attr, child in main.named_children() if child is trainable)
            setattr(main, slot, trained)
    tuned = {b: main if b == name else module(CONTROLLERS[b].checkpoint, CONTROLLERS[b].kind) for b in TUNED_BASELINES}
    return compared_controllers(config, exp.nominal, exp.plant, exp.timing, main, ffnn, tuned)
