"""Save and rebuild learnable controllers as plain data: ``{kind, model_args, state_dict}``.

Only plain types (str, int, float, bool, None, lists, dicts) and tensors, so a file written with
``torch.save`` loads with ``torch.load(weights_only=True)`` and carries no pickled code. A state
dict of another dof or architecture is refused with a message naming the mismatch.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .controllers import TunablePID
from .ffnn import FFNN
from .fuzzy import FNGS

__all__ = ["CONTROLLER_KINDS", "controller_to_dict", "controller_from_dict"]

CONTROLLER_KINDS: dict[str, type[nn.Module]] = {"ffnn": FFNN, "fngs": FNGS, "pid": TunablePID}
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


def controller_to_dict(module: nn.Module) -> dict:
    """``{"kind", "model_args", "state_dict"}`` of an FFNN, FNGS or TunablePID (tensors detached, on CPU)."""
    kind = _KIND_OF.get(type(module))
    if kind is None:
        raise ValueError(f"cannot serialize {type(module).__name__}; serializable controllers: {', '.join(CONTROLLER_KINDS)}")
    args = module.model_args()
    _check_plain(args, "model_args")
    return {"kind": kind, "model_args": args,
            "state_dict": {k: v.detach().cpu().clone() for k, v in module.state_dict().items()}}


def controller_from_dict(data: dict, kind: str | None = None, dof: int | None = None) -> nn.Module:
    """Rebuild a controller from :func:`controller_to_dict` output.

    ``kind`` and ``dof``, when given, are what the caller expects; anything else is an error that
    names the mismatch (a checkpoint for another robot or architecture).
    """
    if not isinstance(data, dict) or not {"kind", "model_args", "state_dict"} <= set(data):
        raise ValueError("controller data must be a dict with keys kind, model_args, state_dict")
    got = data["kind"]
    if got not in CONTROLLER_KINDS:
        raise ValueError(f"unknown controller kind {got!r}; known kinds: {', '.join(CONTROLLER_KINDS)}")
    if kind is not None and got != kind:
        raise ValueError(f"expected a {kind!r} controller, got {got!r}")
    args = dict(data["model_args"])
    if dof is not None and args.get("dof") != dof:
        raise ValueError(f"{got} controller is for {args.get('dof')} joints, but the robot has {dof}")
    state = data["state_dict"]
    cls = CONTROLLER_KINDS[got]
    module = _build(cls, args, state)
    expected = module.state_dict()
    missing, unexpected = set(expected) - set(state), set(state) - set(expected)
    if missing or unexpected:
        raise ValueError(f"{got} state_dict does not match the architecture {args}: missing {sorted(missing)}, unexpected {sorted(unexpected)}")
    for key, tensor in expected.items():
        if tuple(state[key].shape) != tuple(tensor.shape):
            raise ValueError(f"{got} state_dict entry {key!r} has shape {tuple(state[key].shape)}, "
                             f"but the architecture {args} needs {tuple(tensor.shape)}")
    module.load_state_dict(state)
    return module


def _build(cls, args: dict, state: dict) -> nn.Module:
    """Construct ``cls`` from its model_args (gains are placeholders: the state dict overwrites them)."""
    if cls is FFNN:
        return FFNN(**args)
    if cls is FNGS:
        return FNGS(**args)
    gains = state.get("gain_weight")
    dof = args["dof"]
    if gains is None or tuple(gains.shape) != (3, dof):
        raise ValueError(f"pid state_dict entry 'gain_weight' must have shape (3, {dof}), got {None if gains is None else tuple(gains.shape)}")
    limit = args.get("integral_limit", math.inf)
    return TunablePID(torch.ones(dof), dof=dof, dt=args["dt"], feedforward=args["feedforward"],
                      integral_limit=limit, output_limit=args.get("output_limit"))
