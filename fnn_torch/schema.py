"""The config schema's vocabulary: typed dataclass sections with a value rule per field.

A section is a dataclass whose fields carry their type (checked by OmegaConf's structured merge:
unknown keys, missing keys, wrong types) and, in ``metadata["rule"]``, what values are allowed
(checked here). Every failure is a :class:`ConfigError` whose one-line message names the dotted
key, the value given and what is allowed. A script's top-level keys are such fields in a dict,
checked by :func:`check_top_level`; each of the four scripts checks its config with these two
before any work (:func:`fnn_torch.run.cli.checked_config`).

    @dataclass
    class Adam:
        epochs: int = at_least(0)     # stage-2 epochs
        lr: float = positive()        # learning rate
"""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import typing
from dataclasses import MISSING, dataclass, field
from typing import Any, Callable

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

__all__ = ["ConfigError", "Rule", "rule", "positive", "at_least", "non_negative", "finite", "one_of", "seed_range",
           "boolean", "check_top_level", "check_section", "first_line", "kill_point"]


def first_line(exc: BaseException) -> str:
    """The first line of an exception's message (its type's name when it has none): one-line errors quote it."""
    return (str(exc).strip().splitlines() or [type(exc).__name__])[0]


def kill_point(name: str) -> None:
    """Tests only: with ``FNN_TORCH_TEST_KILL_AT=<name>`` the process ends here by SIGKILL (as ``kill -9``: no
    clean-up), so a test can check what a kill at this point leaves. Points are named ``<script>:<point>``."""
    if os.environ.get("FNN_TORCH_TEST_KILL_AT") == name:
        os.kill(os.getpid(), signal.SIGKILL)


class ConfigError(ValueError):
    """A config key is unknown, missing, of the wrong type or out of its range."""


@dataclass(frozen=True)
class Rule:
    """``ok(value)`` is True for allowed values; ``allowed`` says which, in words."""

    ok: Callable[[Any], bool]
    allowed: str


def _real(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def rule(ok: Callable[[Any], bool], allowed: str, optional: bool = False, default: Any = MISSING):
    """A required field (no default: the YAML gives every value) with a value rule; ``None`` passes if optional.

    ``default`` only for a key added after runs were saved without it: the value that reproduces what those
    runs did (their configs still validate; the YAML gives the value new runs use).
    """
    test = (lambda v: v is None or ok(v)) if optional else ok
    return field(default=default, metadata={"rule": Rule(test, allowed + (" or null" if optional else ""))})


def positive(optional: bool = False, default: Any = MISSING):
    return rule(lambda v: _real(v) and v > 0 and math.isfinite(v), "a finite number > 0", optional, default)


def non_negative(optional: bool = False):
    return rule(lambda v: _real(v) and v >= 0 and math.isfinite(v), "a finite number >= 0", optional)


def finite(optional: bool = False):
    return rule(lambda v: _real(v) and math.isfinite(v), "a finite number", optional)


def at_least(low: int, optional: bool = False):
    return rule(lambda v: _int(v) and v >= low, f"an integer >= {low}", optional)


def _yaml(x) -> str:
    return {True: "true", False: "false", None: "null"}.get(x, str(x)) if isinstance(x, (bool, type(None))) else str(x)


def one_of(choices, optional: bool = False, default: Any = MISSING):
    names = tuple(choices)
    return rule(lambda v: any(v == c and type(v) is type(c) for c in names), "one of " + ", ".join(map(_yaml, names)),
                optional, default)


def boolean(default: Any = MISSING):
    return rule(lambda v: isinstance(v, bool), "true or false", default=default)


def seed_range():
    return rule(lambda v: _int(v) and 0 <= v < 2**31, "an integer in [0, 2^31)")


def check_top_level(cfg: dict, rules: dict, sections=()) -> None:
    """A script's top level: no keys but those of ``rules`` and ``sections`` (and Hydra's), every key of
    ``rules`` given and allowed.

    ``rules`` maps a key to a field of this module (``positive(optional=True)``, ``rule(...)``); the
    ``sections`` are mappings the script checks with :func:`check_section`.
    """
    unknown = sorted(set(cfg) - set(rules) - set(sections) - {"hydra"})
    if unknown:
        raise ConfigError(f"config key {unknown[0]} is unknown; keys: {', '.join([*rules, *sections])}")
    for key, f in rules.items():
        r = f.metadata["rule"]
        if key not in cfg:
            raise ConfigError(f"config key {key} is missing")
        if not r.ok(cfg[key]):
            raise ConfigError(f"config key {key} is {cfg[key]!r}; allowed: {r.allowed}")


def check_section(value: Any, schema: type, key: str) -> dict:
    """``value`` (plain data) checked against the dataclass ``schema``; returns it as plain, typed data.

    Types come from OmegaConf's structured merge (ints where ints are declared, "3" → 3); value
    rules from each field's metadata, walked recursively through nested sections.
    """
    if not isinstance(value, dict):
        raise ConfigError(f"config key {key} must be a mapping, got {value!r}")
    _check_mappings(value, schema, key)
    try:
        merged = OmegaConf.merge(OmegaConf.structured(schema), value)
        plain = OmegaConf.to_container(merged, resolve=True, throw_on_missing=True)
    except OmegaConfBaseException as exc:
        raise ConfigError(_omegaconf_message(exc, key, schema)) from None
    _check_rules(plain, schema, key)
    return plain


def _check_mappings(value: dict, schema: type, key: str) -> None:
    """Sections given as scalars, named (OmegaConf's merge error names no key)."""
    for name, hint in typing.get_type_hints(schema).items():
        if dataclasses.is_dataclass(hint) and name in value:
            if not isinstance(value[name], dict):
                raise ConfigError(f"config key {key}.{name} must be a mapping, got {value[name]!r}")
            _check_mappings(value[name], hint, f"{key}.{name}")


def _check_rules(value: dict, schema: type, key: str) -> None:
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        v, where = value.get(f.name), f"{key}.{f.name}"
        if dataclasses.is_dataclass(hints[f.name]) and isinstance(v, dict):
            _check_rules(v, hints[f.name], where)
        r = f.metadata.get("rule")
        if r is not None and not r.ok(v):
            raise ConfigError(f"config key {where} is {v!r}; allowed: {r.allowed}")


def _allowed(schema: type, dotted: str) -> str | None:
    """The value rule's words for the field at ``dotted`` below ``schema``, if it has one."""
    *parents, last = dotted.split(".")
    for name in parents:
        hint = typing.get_type_hints(schema).get(name)
        if not dataclasses.is_dataclass(hint):
            return None
        schema = hint
    f = {f.name: f for f in dataclasses.fields(schema)}.get(last)
    r = f.metadata.get("rule") if f is not None else None
    return r.allowed if r is not None else None


def _omegaconf_message(exc: OmegaConfBaseException, key: str, schema: type) -> str:
    sub = getattr(exc, "full_key", "") or ""
    full = ".".join(x for x in (key, sub) if x)
    text = str(exc).splitlines()[0]
    if type(exc).__name__ == "MissingMandatoryValue":
        allowed = _allowed(schema, sub) if sub else None
        return f"config key {full} is missing" + (f"; give {allowed}" if allowed else "")
    if type(exc).__name__ == "ConfigKeyError":
        return f"config key {full} is unknown ({text})"
    return f"config key {full}: {text}"
