"""The package layout follows the data flow, and the flat import paths of 0.1 still work, with a warning.

Layers, lowest first: ``schema`` -> ``model`` -> ``sim`` -> ``control`` -> ``learn`` -> ``eval`` -> ``run``.
A module may import its own layer and those below it, at module level or inside a function; an import the
other way is an error, and so is an import cycle between modules.
"""

from __future__ import annotations

import ast
import importlib
import json
import sys
import warnings
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "fnn_torch"
LAYERS = ("schema", "model", "sim", "control", "learn", "eval", "run")
FLAT_API = json.loads((Path(__file__).parent / "data" / "flat_api_0_1.json").read_text())  # 0.1's public names
PUBLIC_ALIASES = {"dynamics": "fnn_torch.model.dynamics", "reference": "fnn_torch.sim.reference"}


def _layer(module: str) -> int | None:
    """Layer index of ``fnn_torch.<layer>[.<module>]``, None for the package root and the 0.1 aliases."""
    parts = module.split(".")
    return LAYERS.index(parts[1]) if len(parts) > 1 and parts[0] == "fnn_torch" and parts[1] in LAYERS else None


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(source: str, module: str) -> list[tuple[str, int]]:
    """(absolute fnn_torch module imported, line) for every import in ``source``, the module ``module``."""
    package = module.rsplit(".", 1)[0]
    found = []
    tree = ast.parse(source)
    typing_only = {id(n) for block in ast.walk(tree) if isinstance(block, ast.If) and _is_type_checking(block.test)
                   for stmt in block.body for n in ast.walk(stmt)}  # `if TYPE_CHECKING:` imports never run
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                target = f"{base}.{node.module}" if node.module else base
            else:
                target = node.module or ""
            names = [f"{target}.{a.name}" for a in node.names]
            # `from . import x` names a module when x is one; else the import is of `target` itself
            found += [(n if (PKG.parent / (n.replace(".", "/") + ".py")).exists() else target, node.lineno)
                      for n in names]
        elif isinstance(node, ast.Import):
            found += [(a.name, node.lineno) for a in node.names]
    return [(t, line) for t, line in found if t.startswith("fnn_torch")]


def upward_imports(source: str, module: str) -> list[str]:
    """One line per import in ``source`` (module ``module``) of a layer above the module's own."""
    own = _layer(module)
    return [f"{module}:{line} imports {target} ({LAYERS[_layer(target)]} is above {LAYERS[own]})"
            for target, line in _imports(source, module)
            if own is not None and _layer(target) is not None and _layer(target) > own]


def _layered_modules() -> dict[str, Path]:
    mods = {"fnn_torch.schema": PKG / "schema.py"}
    for layer in LAYERS[1:]:
        for path in sorted((PKG / layer).glob("*.py")):
            name = f"fnn_torch.{layer}" if path.stem == "__init__" else f"fnn_torch.{layer}.{path.stem}"
            mods[name] = path
    return mods


def test_no_import_runs_against_the_flow():
    errors = [e for name, path in _layered_modules().items() for e in upward_imports(path.read_text(), name)]
    assert not errors, "\n".join(errors)


def test_the_check_sees_an_upward_import():
    """The checker is not vacuous: relative, absolute and in-function imports of a higher layer are caught."""
    source = ("from ..run.config import Experiment\nimport fnn_torch.eval.metrics\n"
              "def f():\n    from ..sim import plant\n")
    errors = upward_imports(source, "fnn_torch.model.robot")
    assert len(errors) == 3 and "run is above model" in errors[0] and "eval is above model" in errors[1]
    assert upward_imports("from ..model import dynamics\nfrom . import plant\n", "fnn_torch.sim.rollout") == []
    typing_only = "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from ..run.config import Experiment\n"
    assert upward_imports(typing_only, "fnn_torch.model.robot") == []  # annotations only: nothing runs


def test_no_import_cycle_between_modules():
    graph = {name: {t for t, _ in _imports(path.read_text(), name) if t in _layered_modules()}
             for name, path in _layered_modules().items()}
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in graph[node]:
            if state.get(nxt) == 1:
                pytest.fail("import cycle: " + " -> ".join(stack[stack.index(nxt):] + [nxt]))
            if nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in graph:
        if node not in state:
            visit(node, [node])


def test_every_module_sits_in_a_layer():
    """Nothing but the 0.1 aliases, the alias helper and the foundation lives at the package root."""
    root = {p.stem for p in PKG.glob("*.py")} - {"__init__", "_moved", "schema"}
    assert root == set(FLAT_API) - set(PUBLIC_ALIASES) - {"schema"}
    for path in PKG.glob("*.py"):
        if path.stem in root:
            assert "moved(__name__" in path.read_text(), f"{path.name} is not an alias of its new home"


@pytest.mark.parametrize("old", sorted(set(FLAT_API) - {"schema"}))
def test_flat_path_of_0_1_still_imports_every_public_name(old):
    """``from fnn_torch.<module> import <name>`` keeps working for each public name of 0.1; the old path warns once
    with the new home (the two public aliases of the spec do not warn), and old and new are one module."""
    name = f"fnn_torch.{old}"
    if old not in PUBLIC_ALIASES:
        sys.modules.pop(name, None)  # import it afresh: the warning comes once per process
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        module = importlib.import_module(name)
    deprecations = [w for w in caught if issubclass(w.category, DeprecationWarning) and name in str(w.message)]
    if old in PUBLIC_ALIASES:
        assert not deprecations and module is importlib.import_module(PUBLIC_ALIASES[old])
    else:
        assert len(deprecations) == 1, [str(w.message) for w in caught]
        homes = str(deprecations[0].message).split(" has moved to ")[1].split(";")[0].split(" and ")
        assert all(_layer(new) is not None for new in homes)
        if len(homes) == 1:
            assert module is importlib.import_module(homes[0])
        else:  # a module split in two: every name is the object of one of its homes
            for n in FLAT_API[old]:
                assert any(getattr(importlib.import_module(h), n, None) is getattr(module, n) for h in homes), n
        assert Path(deprecations[0].filename).name == Path(__file__).name  # points at the importing line
    missing = [n for n in FLAT_API[old] if not hasattr(module, n)]
    assert not missing, f"fnn_torch.{old} lost {missing}"
    exec(f"from fnn_torch.{old} import {', '.join(FLAT_API[old]) or 'annotations'}", {})  # noqa: S102


# -- a controller is complete in its registry entry -----------------------------------------------------------
NAMED_NOWHERE_ELSE = ("train.py", "evaluate.py", *sorted(str(p.relative_to(PKG.parent)) for p in PKG.rglob("*.py")
                                                    if p.name != "registry.py"))


def _string_constants(source: str) -> set[str]:
    """Every string literal in ``source`` outside docstrings and f-string text."""
    tree = ast.parse(source)
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, (ast.Module, ast.FunctionDef, ast.ClassDef, ast.AsyncFunctionDef)) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    return {n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)
            and id(n) not in docs}


@pytest.mark.parametrize("path", NAMED_NOWHERE_ELSE)
def test_no_controller_name_outside_the_registry(path):
    """A controller is wired through its registry entry only. The FF-NN's stage-1 part is named "ffnn" like the
    controller that is the FF-NN alone; as the stage and checkpoint of stage 1 it is allowed."""
    from fnn_torch.control.registry import CONTROLLERS

    names = set(CONTROLLERS) - {"ffnn"}
    found = sorted(_string_constants((PKG.parent / path).read_text()) & names)
    assert not found, f"{path} names the controllers {found}; read them from fnn_torch.control.registry"
