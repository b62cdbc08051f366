"""The flat module paths of 0.1 (``fnn_torch.rollout``, ...) kept for one release as aliases that warn.

Each old module file calls :func:`moved`, which imports the new home, warns once with a
``DeprecationWarning`` naming it, and puts the new module in ``sys.modules`` under the old name, so
``import fnn_torch.rollout`` and ``from fnn_torch.rollout import simulate`` give the very same objects
(monkeypatching either path patches both). ``fnn_torch.config``, split into ``run.config`` (the schema)
and ``run.experiment`` (the builders), is a module that reads from both.
"""

from __future__ import annotations

import importlib
import sys
import types
import warnings


def _external(frame):
    """``frame`` or the first frame above it outside importlib's frozen bootstrap (which warnings.warn skips)."""
    while frame is not None and "importlib" in frame.f_code.co_filename and "_bootstrap" in frame.f_code.co_filename:
        frame = frame.f_back
    return frame


def _merged(old: str, modules: list) -> types.ModuleType:
    """A module whose attributes are those of ``modules``, the first that has one (a 0.1 module split in two)."""
    merged = types.ModuleType(old, modules[0].__doc__)

    def __getattr__(name):
        for module in modules:
            if hasattr(module, name):
                return getattr(module, name)
        raise AttributeError(f"module {old!r} has no attribute {name!r}")

    merged.__getattr__ = __getattr__
    merged.__dir__ = lambda: sorted(set().union(*map(dir, modules)))
    return merged


def moved(old: str, new: str, *more: str) -> None:
    """Alias ``old`` to ``new`` (or, when the module was split, to ``new`` and ``more`` together), warning once."""
    module = importlib.import_module(new)
    if more:
        module = _merged(old, [module, *map(importlib.import_module, more)])
    # stacklevel 3 is the frame above the old module's, counting as warnings.warn does (importlib's frozen
    # bootstrap frames skipped); step past importlib.import_module too, to the line that asked for the old path
    level, frame = 3, _external(sys._getframe(2))
    while frame is not None and frame.f_code.co_filename.endswith(("importlib/__init__.py", "importlib\\__init__.py")):
        level, frame = level + 1, _external(frame.f_back)
    warnings.warn(f"{old} has moved to {' and '.join((new, *more))}; import it from there (the old path goes in "
                  "the next release)",
                  DeprecationWarning, stacklevel=level)
    sys.modules[old] = module
    parent, _, name = old.rpartition(".")
    setattr(sys.modules[parent], name, module)
