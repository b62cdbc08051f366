"""The flat module paths of 0.1 (``fnn_torch.rollout``, ...) kept for one release as aliases that warn.

Each old module file calls :func:`moved`, which imports the new home, warns once with a
``DeprecationWarning`` naming it, and puts the new module in ``sys.modules`` under the old name, so
``import fnn_torch.rollout`` and ``from fnn_torch.rollout import simulate`` give the very same objects
(monkeypatching either path patches both).
"""

from __future__ import annotations

import importlib
import sys
import warnings


def _internal(frame) -> bool:
    name = frame.f_code.co_filename
    return "importlib" in name and "_bootstrap" in name


def moved(old: str, new: str) -> None:
    module = importlib.import_module(new)
    # stacklevel 3 is the frame above the old module's, counting as warnings.warn does (importlib's frozen
    # bootstrap frames skipped); step past importlib.import_module too, to the line that asked for the old path
    level, frame = 3, sys._getframe(2)
    while frame is not None and _internal(frame):
        frame = frame.f_back
    while frame is not None and frame.f_code.co_filename.endswith(("importlib/__init__.py", "importlib\\__init__.py")):
        level, frame = level + 1, frame.f_back
        while frame is not None and _internal(frame):
            frame = frame.f_back
    warnings.warn(f"{old} has moved to {new}; import it from there (the old path goes in the next release)",
                  DeprecationWarning, stacklevel=level)
    sys.modules[old] = module
    parent, _, name = old.rpartition(".")
    setattr(sys.modules[parent], name, module)
