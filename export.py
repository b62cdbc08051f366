"""python export.py — write a train.py run's controller as a self-contained real-time step (fnn_torch.run.export).

    python export.py run_dir=outputs/train/two_link-paper_simulation/<time>                    # NumPy only
    python export.py run_dir=<run> format=numba                                                # numba-compiled
    python export.py run_dir=<run> controller=pid out=deploy/pid overwrite=true
    python export.py run_dir=<a run still training> allow_unfinished=true                    # marked unfinished

The export dir holds ``controller.py`` (NumPy, and numba for format=numba; no torch, no fnn_torch),
``params.npz`` and ``manifest.json``; on the robot::

    import sys; sys.path.insert(0, "<export dir>"); import controller
    ctrl = controller.load()
    u = ctrl.step(q, qd, q_ref, qd_ref, qdd_ref)    # every dt s (manifest.json), holding the integral state

``load()`` checks the export (hashes, manifest against parameters) and ``step()`` raises
``controller.ExportRuntimeError`` rather than return a non-finite u (docs/guides/export.md). A run that
did not finish is refused unless ``allow_unfinished=true``; two exports into one ``out=`` at once: one
lands, the other is refused.
"""

from __future__ import annotations

import json
from pathlib import Path

import hydra
from omegaconf import DictConfig

from fnn_torch.run.cli import checked_config, run_cli
from fnn_torch.run.export import EXPORTABLE, FORMATS, export_run
from fnn_torch.schema import ConfigError, boolean, check_top_level, one_of, rule

TOP_LEVEL = {
    "run_dir": rule(lambda v: isinstance(v, str), "a train run dir", optional=True),
    "format": one_of(FORMATS),
    "out": rule(lambda v: isinstance(v, str) and v != "", "an export dir", optional=True),
    "overwrite": boolean(),
    "allow_unfinished": boolean(),
}
SECTIONS = ("controller",)  # conf/controller/<name>.yaml (a config group) or null: only its name is read


def check(cfg: dict) -> dict:
    """The whole config, checked before any work (one-line ConfigError naming the key)."""
    check_top_level(cfg, TOP_LEVEL, SECTIONS)
    if not cfg["run_dir"]:
        raise ConfigError("give run_dir=<train run dir>")
    name = (cfg.get("controller") or {}).get("name")
    if name is not None and name not in EXPORTABLE:
        raise ConfigError(f"controller={name} cannot be exported; choose one of {', '.join(EXPORTABLE)} "
                          "(or leave it out: the run's main controller)")
    return cfg


def export(cfg: dict) -> Path:
    """The checked config's controller (the run's main one where ``controller`` is null), exported."""
    name = (cfg.get("controller") or {}).get("name")
    return export_run(cfg["run_dir"], cfg["format"], name, cfg["out"], overwrite=cfg["overwrite"],
                      allow_unfinished=cfg["allow_unfinished"])


def summary(out: Path) -> list[str]:
    """What export.py prints about the export dir ``out``: from its manifest, unfinished runs flagged."""
    m = json.loads((out / "manifest.json").read_text())
    compiled = f", compiled in {m['compile_s']:.2f} s" if "compile_s" in m else ""
    lines = [f"exported {m['controller']} ({m['mode']} mode, {m['dof']} joints {', '.join(m['joint_names'])}, "
             f"dt = {m['dt']} s, u in {', '.join(sorted(set(m['u_units'])))}) as {m['format']}{compiled}"]
    if "unfinished" in m:
        lines.append(f"  UNFINISHED run ({m['unfinished']}): exported as asked (allow_unfinished=true); the manifest "
                     "says so")
    return lines + [f"  {out}/controller.py, params.npz, manifest.json",
                    f'  use: import sys; sys.path.insert(0, "{out}"); import controller; ctrl = controller.load(); '
                    "u = ctrl.step(q, qd, q_ref, qd_ref, qdd_ref)"]


@hydra.main(version_base="1.3", config_path="conf", config_name="export")
def main(cfg: DictConfig) -> None:
    with checked_config(cfg, check) as config:
        out = export(config)
    print("\n".join(summary(out)))


if __name__ == "__main__":
    run_cli(main)
