"""Save and rebuild learnable controllers as plain data: ``{kind, model_args, state_dict}``.

Only plain types (str, int, float, bool, None, lists, dicts) and tensors, so a file written with
``torch.save`` loads with ``torch.load(weights_only=True)`` and carries no pickled code. A state
dict of another dof or architecture is refused with a message naming the mismatch.
"""

from __future__ import annotations

import torch
from torch import nn

from ..control.registry import PARTS
from ..schema import first_line

__all__ = ["CONTROLLER_KINDS", "kind_of", "MODEL_ARGS", "controller_to_dict", "controller_from_dict"]

# The kinds, their classes and model arguments are the registry's (fnn_torch.control.registry.PARTS).
CONTROLLER_KINDS: dict[str, type[nn.Module]] = {kind: part.cls for kind, part in PARTS.items()}
_KIND_OF = {cls: kind for kind, cls in CONTROLLER_KINDS.items()}
_PLAIN = (str, int, float, bool, type(None))


def _check_plain(value, where: str) -> None:
    if isinstance(value, _PLAIN):
        return
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _check_plain(v, f"{where}[{i}]")
        return
    if isinstance(value, dict):
        for k, v in value.items():
            if not isinstance(k, str):
                raise ValueError(f"{where} has a non-string key {k!r}")
            _check_plain(v, f"{where}.{k}")
        return
    raise ValueError(f"{where} is a {type(value).__name__}, not a plain type")


def kind_of(module: nn.Module) -> str | None:
    """The serialization kind of ``module`` (a key of :data:`CONTROLLER_KINDS`), None if it is not serializable."""
    return _KIND_OF.get(type(module))


def controller_to_dict(module: nn.Module) -> dict:
    """``{"kind", "model_args", "state_dict"}`` of a serializable controller (tensors detached, on CPU)."""
    kind = kind_of(module)
    if kind is None:
        raise ValueError(f"cannot serialize {type(module).__name__}; "
                         f"serializable controllers: {', '.join(CONTROLLER_KINDS)}")
    args = module.model_args()
    _check_plain(args, "model_args")
    return {"kind": kind, "model_args": args,
            "state_dict": {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}}


# What each kind's model_args may hold: key -> accepted types (a number is an int or a float, never a bool).
MODEL_ARGS: dict[str, dict[str, tuple[str, ...]]] = {kind: part.args for kind, part in PARTS.items()}
_IS = {
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool),
    "bool": lambda v: isinstance(v, bool),
    "string": lambda v: isinstance(v, str),
    "None": lambda v: v is None,
}


def controller_from_dict(data: dict, kind: str | None = None, dof: int | None = None,
                         where: str | None = None) -> nn.Module:
    """Rebuild a controller from :func:`controller_to_dict` output.

    ``kind`` and ``dof``, when given, are what the caller expects; anything else is an error that
    names the mismatch (a checkpoint for another robot or architecture). Every problem with the
    data (missing, extra, misshapen or non-tensor state-dict entries, model_args of the wrong type)
    is a one-line ``ValueError``, prefixed with ``where`` (e.g. the file) when given.
    """
    try:
        return _from_dict(data, kind, dof)
    except ValueError as exc:
        if where is None:
            raise
        raise ValueError(f"{where}: {exc}") from exc


def _from_dict(data, kind: str | None, dof: int | None) -> nn.Module:
    if not isinstance(data, dict) or not {"kind", "model_args", "state_dict"} <= set(data):
        raise ValueError("controller data must be a dict with keys kind, model_args, state_dict")
    got = data["kind"]
    if not isinstance(got, str) or got not in CONTROLLER_KINDS:
        raise ValueError(f"unknown controller kind {got!r}; known kinds: {', '.join(CONTROLLER_KINDS)}")
    if kind is not None and got != kind:
        raise ValueError(f"expected a {kind!r} controller, got {got!r}")
    args = _check_model_args(got, data["model_args"])
    if dof is not None and args["dof"] != dof:
        raise ValueError(f"{got} controller is for {args['dof']} joints, but the robot has {dof}")
    state = _check_state_dict(got, data["state_dict"])
    module = _build(got, args, state)
    expected = module.state_dict()
    missing, unexpected = set(expected) - set(state), set(state) - set(expected)
    if missing or unexpected:
        raise ValueError(f"{got} state_dict does not match the architecture {args}: "
                         f"missing {sorted(missing)}, unexpected {sorted(unexpected)}")
    for key, tensor in expected.items():
        if tuple(state[key].shape) != tuple(tensor.shape):
            raise ValueError(f"{got} state_dict entry {key!r} has shape {tuple(state[key].shape)}, "
                             f"but the architecture {args} needs {tuple(tensor.shape)}")
    try:
        module.load_state_dict(state)
    except RuntimeError as exc:  # e.g. a dtype that cannot be copied into float64
        raise ValueError(f"{got} state_dict cannot be loaded: {first_line(exc)}") from exc
    return module


def _check_model_args(kind: str, args) -> dict:
    """``args`` as a dict, after checking its keys and value types against :data:`MODEL_ARGS`."""
    if not isinstance(args, dict):
        raise ValueError(f"{kind} model_args is a {type(args).__name__}, not a dict")
    schema = MODEL_ARGS[kind]
    unknown = [k for k in args if k not in schema]
    if unknown:
        raise ValueError(f"{kind} model_args has unknown keys {sorted(map(str, unknown))}; "
                         f"a {kind} controller takes {', '.join(schema)}")
    missing = [k for k in PARTS[kind].required if k not in args]
    if missing:
        raise ValueError(f"{kind} model_args lacks {', '.join(missing)}")
    for key, value in args.items():
        allowed = schema[key]
        if not any(_IS[t](value) for t in allowed):
            raise ValueError(f"{kind} model_args {key} = {value!r} is a {type(value).__name__}, "
                             f"expected {' or '.join(allowed)}")
    if args["dof"] < 1:
        raise ValueError(f"{kind} model_args dof = {args['dof']}; the number of joints must be >= 1")
    return dict(args)


def _check_state_dict(kind: str, state) -> dict:
    if not isinstance(state, dict):
        raise ValueError(f"{kind} state_dict is a {type(state).__name__}, not a dict of tensors")
    for key, value in state.items():
        if not isinstance(key, str):
            raise ValueError(f"{kind} state_dict has a non-string key {key!r}")
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{kind} state_dict entry {key!r} is a {type(value).__name__}, not a tensor")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{kind} state_dict entry {key!r} has non-finite values (saved from a diverged training?)")
    return state


def _build(kind: str, args: dict, state: dict) -> nn.Module:
    """Construct the ``kind`` from its model_args (gains are placeholders: the state dict overwrites them)."""
    part = PARTS[kind]
    if part.rebuild is not None:
        return part.rebuild(args, state)
    try:
        return part.cls(**args)
    except (TypeError, ValueError, RuntimeError) as exc:  # a value the constructor refuses
        raise ValueError(f"{kind} model_args {args} are invalid: {first_line(exc)}") from exc
