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

**Every script owns its directory** (issue 23). Each output dir (a train run, an evaluation, an
identification, an export) holds :data:`MARKER`, ``{"script": ..., "version": ..., "created": ...}``,
written atomically when the script claims the dir (:func:`claim_dir`, from
:func:`fnn_torch.run.cli.checked_config`), before any work. A script refuses, in one line naming the
owner, a non-empty dir that another script made (a dir made before markers is known by its layout:
:func:`legacy_owner`) or that no script made; the working directory; the source tree; and a name
taken from a config key that is not a plain name (:func:`check_dir_names`).
"""

from __future__ import annotations

import contextlib
import datetime
import fcntl
import json
import os
import re
import shutil
from pathlib import Path

import tomllib
import yaml
from omegaconf import OmegaConf

from ..control.registry import CONTROLLERS, TUNED_BASELINES, compared_controllers, controller_spec
from ..schema import ConfigError, kill_point
from .checkpoint import CheckpointError, _create_temp, load_checkpoint, load_controller, remove_orphans, save_checkpoint
from .config import robot_dir_name, upgrade_config
from .experiment import build_experiment
from .serialization import controller_to_dict

__all__ = ["RunDirError", "RunDir", "STAGES", "config_diff", "removed_if_left_empty", "read_run_dir",
           "load_controllers", "RUN_SECTIONS", "run_experiment", "MARKER", "SCRIPTS", "claim_dir", "check_owner",
           "mark_dir", "legacy_owner", "check_dir_name", "check_dir_names", "clear_outputs"]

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


def restarted_baselines(restart_at: str | None) -> list[str]:
    """The tuned baselines (config names) that ``restart_at`` trains again: its own stage's and every later one's."""
    if restart_at is None:
        return []
    first = STAGES.index(restart_at)
    return [name for name in TUNED_BASELINES if STAGES.index(CONTROLLERS[name].checkpoint) >= first]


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

    def open(self, resume: bool, overwrite: bool, resumable=(), restart_at: str | None = None) -> dict:
        """Lock and check the directory; returns the progress to resume from (``{"stage": "ffnn"}`` if fresh).

        ``restart_at`` (with ``resume``): a stage of :data:`STAGES` after the main controller's (a tuned
        baseline's checkpoint name or ``eval``) from which a run that got past it runs again; the
        ``baselines.<name>`` sections of the tuned baselines from there on may differ from the run's config.
        """
        self.lock()
        remove_orphans(self.ckpt)
        if restart_at is not None and not resume:
            raise RunDirError(f"restart_at={restart_at} restarts a stage of an existing run; give resume=true and "
                              "the run's hydra.run.dir")
        if resume:
            last = self.ckpt / "last.pt"
            if not last.is_file():
                raise RunDirError(f"resume=true, but {last} does not exist; the run never saved a checkpoint "
                                  "(start it again without resume=true)")
            data = load_checkpoint(last, kind="last", robot=self.fingerprint)
            redone = restarted_baselines(restart_at)
            allowed = (*resumable, *(f"baselines.{name}" for name in redone))
            diff = config_diff(upgrade_config(data["config"]), self.config, ignore=allowed)  # a 0.1 run too
            if diff:
                may = f"only {', '.join(allowed)} may change" if allowed else "no key may change"
                raise RunDirError(f"resume=true with a config that differs from the run's in {len(diff)} key(s): "
                                  + "; ".join(diff) + f" ({may})")
            state = data["train_state"]
            if not isinstance(state, dict) or state.get("stage") not in STAGES:
                stage = state.get("stage") if isinstance(state, dict) else state
                raise CheckpointError(f"checkpoint {last}: train_state stage is {stage!r}; a run is in one of "
                                      f"{', '.join(STAGES)} (the file was edited or is another program's)")
            if restart_at is not None and STAGES.index(state["stage"]) > STAGES.index(restart_at):
                state = {"stage": restart_at, "epoch": 0}  # the checkpoints of the stages before it are kept
            return state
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


# -- who owns a directory: every script's output dir (issue 23) -----------------------------------------
MARKER = ".fnn_torch.json"  # {"script": "train", "version": "0.1.0", "created": "<ISO 8601 time>"}
SCRIPTS = ("train", "evaluate", "identify", "export")
# A dir made before markers, by what it holds (the first match names its script). report.md is an
# evaluation's only after identification.json ruled out an identification (which writes one too).
_LAYOUTS = (("export", "manifest.json"), ("identify", "identification.json"), ("train", "checkpoints"),
            ("train", "eval.md"), ("evaluate", "report.md"), ("evaluate", "metrics.json"), ("evaluate", "metrics.csv"))
_CONFIG_KEYS = (("train", "trainer"), ("identify", "identify"), ("evaluate", "run_dir"), ("evaluate", "runs"))
_NOT_OUTPUT = {".lock", MARKER}  # a dir holding only these (and orphaned temp files) is a new one
# What an unfinished output of a script consists of, the file that marks it complete first: removed
# (clear_outputs) before the script writes again, so a kill never leaves a mix of two outputs.
UNFINISHED = {"evaluate": ("report.md", "metrics.json", "metrics.csv", "figures", "tb", ".hydra")}
_PLAIN_NAME = re.compile(r"[A-Za-z0-9._-]+")
_ROBOT_DIR_KEY = re.compile(r"\$\{robot_dir:\$\{([\w.]+)\}\}")  # ${robot_dir:${robot.name}}
_KEY = re.compile(r"\$\{([A-Za-z_][\w.]*)\}")  # ${experiment_name}, ${seed}; not ${now:...}
_PACKAGE = Path(__file__).resolve().parents[1]  # the fnn_torch package dir (editable install: in the repo)

_CLAIMED_HERE: set[Path] = set()  # new dirs this process claimed (their marker goes if the run writes nothing)


def check_dir_name(key: str, value, name: str | None = None, instead: str = "hydra.run.dir=<dir>") -> None:
    """A config value that becomes a directory's name (``name``: the name it gives, default ``str(value)``)
    is a plain name: letters, digits, ``.``, ``_``, ``-``, not ``.`` and no ``..``; else a one-line ConfigError."""
    name = str(value) if name is None else name
    if not _PLAIN_NAME.fullmatch(name) or name == "." or ".." in name:
        shown = repr(value) if name == str(value) else f"{value!r} (the directory's name: {name!r})"
        raise ConfigError(f"config key {key} is {shown}, which names an output directory; allowed: letters, digits, "
                          f"'.', '_' and '-', not '..' (or give the directory yourself: {instead})")


def _lookup(cfg: dict, key: str):
    for part in key.split("."):
        if not isinstance(cfg, dict) or part not in cfg:
            return None
        cfg = cfg[part]
    return cfg


def check_dir_names(cfg: dict, template: str, instead: str = "hydra.run.dir=<dir>") -> None:
    """Every config value that ``template`` (hydra.run.dir as written, before interpolation) puts into a
    directory name passes :func:`check_dir_name`: no value moves a templated run dir out of ``outputs/``
    (``experiment_name=../../..``), nor into a dir of another name. ``hydra.*`` values are Hydra's own."""
    for key in _ROBOT_DIR_KEY.findall(template):
        value = _lookup(cfg, key)
        if value is not None:
            check_dir_name(key, value, robot_dir_name(str(value)), instead)
    for key in _KEY.findall(_ROBOT_DIR_KEY.sub("", template)):
        value = _lookup(cfg, key)
        if not key.startswith("hydra.") and value is not None:
            check_dir_name(key, value, instead=instead)


def _our_pyproject(path: Path) -> bool:
    try:
        return tomllib.loads(path.read_text()).get("project", {}).get("name") in ("fnn_torch", "fnn-torch")
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, AttributeError):
        return False


def _check_not_source(path: Path, key: str, script: str) -> None:
    """Refuse the working directory and the source tree (the package dir, what is in it and every dir above it)."""
    real, default = Path(os.path.realpath(path)), "leave it out for a new dir under outputs/"
    if real == Path(os.path.realpath(os.getcwd())):
        raise RunDirError(f"{key} {path} is the working directory; {script}.py writes into a directory of its own "
                          f"({default})")
    if real == _PACKAGE or _PACKAGE in real.parents:
        raise RunDirError(f"{key} {path} is inside the fnn_torch package {_PACKAGE}; choose a directory outside the "
                          f"source tree ({default})")
    if real in _PACKAGE.parents or (real / "fnn_torch" / "__init__.py").is_file() or _our_pyproject(
            real / "pyproject.toml"):
        raise RunDirError(f"{key} {path} holds the fnn_torch source tree; choose a directory of its own ({default})")


def legacy_owner(path: Path) -> tuple[str, str] | None:
    """(script, what shows it) of a dir made before markers, by its layout; None where nothing matches."""
    path = Path(path)
    for script, name in _LAYOUTS:
        if (path / name).exists():
            return script, f"it holds {name}{'/' if (path / name).is_dir() else ''}"
    config = path / ".hydra" / "config.yaml"
    if config.is_file():
        try:
            keys = yaml.safe_load(config.read_text())
        except (OSError, UnicodeDecodeError, yaml.YAMLError):
            return None
        for script, key in _CONFIG_KEYS:
            if isinstance(keys, dict) and key in keys:
                return script, f"its .hydra/config.yaml has {key}"
    return None


def _owner(path: Path, key: str) -> tuple[str | None, str | None]:
    """(script, how it is known) of an existing dir: (None, None) for an empty one, (None, what it holds) for
    a non-empty one that no script made."""
    marker = path / MARKER
    if marker.is_file():
        try:
            script = json.loads(marker.read_text()).get("script")
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):
            script = None
        if not isinstance(script, str):
            raise RunDirError(f"{key} {path} has a {MARKER} that does not name its script (edited or not written by "
                              "fnn_torch); choose another directory")
        shown = legacy_owner(path)  # what the dir holds must be that script's: a marker copied or edited is not
        if shown is not None and shown[0] != script:
            raise RunDirError(f"{key} {path} has a {MARKER} naming {script}.py, but {shown[1]}, which {shown[0]}.py "
                              "writes (the marker was edited or copied); choose another directory")
        return script, f"its {MARKER}"
    held = sorted(p.name for p in path.iterdir() if p.name not in _NOT_OUTPUT and not _orphaned_temp(p))
    if not held:
        return None, None
    return legacy_owner(path) or (None, ", ".join(held[:3]) + (", ..." if len(held) > 3 else ""))


def _orphaned_temp(p: Path) -> bool:
    return p.name.startswith(".") and p.name.endswith(".tmp") and p.is_file()


def check_owner(path, script: str, key: str = "hydra.run.dir") -> str | None:
    """Whether ``script`` may write its outputs into ``path``: its own dir (returns ``script``) or a new or empty
    one (returns None). Refused in one line (RunDirError): the working directory, the source tree, a dir
    another script made (named) and a non-empty dir no script made. ``key`` names the setting in messages."""
    path = Path(os.path.abspath(path))
    _check_not_source(path, key, script)
    if not path.exists():
        return None
    if not path.is_dir():
        raise RunDirError(f"{key} {path} is a file, not a directory; choose another {key}")
    owner, how = _owner(path, key)
    if owner == script or (owner, how) == (None, None):
        return owner
    mine = f"{script}.py writes only into a new or empty directory or one it made itself; choose another {key}"
    if owner is None:
        raise RunDirError(f"{key} {path} is not empty and no fnn_torch script made it (it holds {how}); {mine}")
    raise RunDirError(f"{key} {path} belongs to {owner}.py ({how}); {mine}")


def mark_dir(path, script: str) -> bool:
    """Write ``path``/:data:`MARKER` naming ``script`` unless the dir has one; True if written here.

    Atomic and exclusive: the content goes to a temp file that is then hard-linked to the marker's name,
    so a kill leaves no half-written marker and of two claims at once exactly one writes it.
    """
    from .. import __version__

    path = Path(path)
    text = json.dumps({"script": script, "version": __version__,
                       "created": datetime.datetime.now().astimezone().isoformat(timespec="seconds")}) + "\n"
    tmp, fd = _create_temp(path / MARKER)  # mode 0o666 less the umask, as any file the process writes
    try:
        os.write(fd, text.encode())
        os.fsync(fd)
        os.close(fd)
        fd = None
        try:
            os.link(tmp, path / MARKER)
        except FileExistsError:
            return False
        return True
    finally:
        if fd is not None:
            os.close(fd)
        os.unlink(tmp)


def claim_dir(path, script: str, key: str = "hydra.run.dir") -> None:
    """``path`` as ``script``'s output dir: checked by :func:`check_owner`, made, and marked as ``script``'s
    (a dir of its own made before markers gets its marker now). Called before any work."""
    path = Path(os.path.abspath(path))
    owner = check_owner(path, script, key)
    path.mkdir(parents=True, exist_ok=True)
    if not (path / MARKER).is_file():
        if mark_dir(path, script):
            if owner is None:
                _CLAIMED_HERE.add(path)
        else:  # another process claimed it in between
            check_owner(path, script, key)
    kill_point(f"{script}:claimed")


def clear_outputs(path, script: str) -> None:
    """Remove what an earlier run of ``script`` left in ``path`` (:data:`UNFINISHED`, the file that marks it
    complete first) and orphaned temp files ``.*.tmp``: a kill from here on leaves no output, never a mix of
    an old and a new one. The caller holds the dir's lock."""
    path = Path(path)
    for name in UNFINISHED[script]:
        target = path / name
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        elif target.exists() or target.is_symlink():
            target.unlink()
    for p in path.iterdir():
        if _orphaned_temp(p):
            p.unlink()
    kill_point(f"{script}:cleared")


@contextlib.contextmanager
def removed_if_left_empty(path: Path, top: Path | None = None):
    """On an exception, remove ``path`` (and its parents up to ``top``, the working directory by default)
    if the failed run left nothing in it but its lock and the marker of its claim: a refused start leaves no
    empty directories. ``path`` may be the run dir as Hydra made it (``a/b-../c``): the dirs of each of its
    names are removed, ``..`` included. Never ``top`` itself, nor a dir above it."""
    lexical, top = Path(path).absolute(), Path(top or os.getcwd()).absolute()
    try:
        yield
    except BaseException:
        with contextlib.suppress(OSError):
            _remove_if_empty(lexical, top)
        raise


def _remove_if_empty(lexical: Path, top: Path) -> None:
    path = Path(os.path.abspath(lexical))
    if path in _CLAIMED_HERE and path.is_dir() and {p.name for p in path.iterdir()} <= _NOT_OUTPUT:
        (path / MARKER).unlink(missing_ok=True)  # the claim of a run that wrote nothing
        _CLAIMED_HERE.discard(path)
    ours = {".lock"} if path in _LOCKED_HERE else set()
    if path == top or path in top.parents or not path.is_dir() or not {p.name for p in path.iterdir()} <= ours:
        return
    (path / ".lock").unlink(missing_ok=True)
    path.rmdir()
    for parent in lexical.parents:  # the parents Hydra made for it, inside the working directory
        parent = Path(os.path.abspath(parent))
        if top in parent.parents:
            with contextlib.suppress(OSError):  # not empty
                parent.rmdir()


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
    try:
        data = yaml.safe_load(config_file.read_text())  # safe: a !!python tag is refused, never constructed
    except yaml.YAMLError as exc:
        first = " ".join(str(exc).split())[:200]
        raise ConfigError(f"{config_file} is not a config this package wrote ({first}); is it a train.py run "
                          "dir?") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{config_file} holds {type(data).__name__}, not a config mapping; is it a train.py run dir?")
    return Path(run_dir) / "checkpoints", upgrade_config(OmegaConf.to_container(OmegaConf.create(data), resolve=True))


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
