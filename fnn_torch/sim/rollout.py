"""Closed-loop rollout: controller ⇄ plant, zero-order hold, fixed-step integration.

The only module that sees both the plant side and the controller side (SPEC §2). At each
control instant t_k = k T_c the sensor measures the plant, the controller computes u_k from the
measurement and the reference sample k, and u_k is held for the ``T_c / h`` integration steps
of the interval (ZOH).

One pure function does that: :func:`control_step` (MJX's ``step(model, data)``). :func:`simulate`
is input checks plus a loop over segments of it; a segment is run as chunks of ``K`` steps
(:func:`run_steps`), each chunk either eager or compiled once per structure and shape with
``torch.compile`` (``compile=True``). Everything is differentiable w.r.t. controller
parameters, plant parameters and initial state; ``truncate_every`` (truncated BPTT),
``checkpoint_every`` (gradient checkpointing per segment) and ``memory_budget`` (which picks the
checkpoint segment) bound the memory of long horizons. Before it allocates anything, :func:`simulate` sizes itself
(:func:`check_rollout_size`: :func:`rollout_bytes` against :func:`memory_limit`, integration steps against
:data:`STEP_LIMIT`) and refuses what would not fit or would run for days, in one line; the scripts size their whole
run with the same arithmetic (``fnn_torch.run.config.check_training_size``, ``check_scenario_size``).

Shapes: trajectories are time-first, (T, B, n), with T the number of control instants.
Timing: a :class:`~fnn_torch.sim.timing.Timing` (integration step, control period, integrator), validated once;
:func:`simulate` takes it as ``timing=`` or builds it from ``dt``, ``control_dt`` and ``integrator``.
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field, fields
from typing import NamedTuple

import torch
from torch.utils.checkpoint import checkpoint

from .integrators import INTEGRATORS
from .plant import Plant
from .reference import Reference
from .timing import Timing

__all__ = ["Trajectory", "Timing", "LoopState", "StepInputs", "Record", "control_step", "run_steps", "simulate",
           "SimulationError", "COMPILE_OPTIONS", "BACKWARD_FACTOR", "RECORD_FACTOR", "worth_compiling",
           "estimate_step_memory", "choose_checkpoint_every", "step_jacobian", "spectral_radii", "resolve_timing",
           "RECORD_FIELDS", "INFO_WORDS", "STEP_WORDS", "MEMORY_FRACTION", "STEP_LIMIT", "available_memory",
           "memory_limit", "format_bytes", "rollout_bytes", "check_rollout_size"]


class SimulationError(FloatingPointError):
    """The plant state became non-finite; the message names the step, time and batch element.

    The same facts are attributes (None when unknown) for callers that add their own context:
    ``step`` (control step index), ``time`` (s) and ``batch`` (batch element).
    """

    def __init__(self, message: str, *, step: int | None = None, time: float | None = None,
                 batch: int | None = None):
        super().__init__(message)
        self.step, self.time, self.batch = step, time, batch


@dataclass
class Trajectory:
    """A closed-loop run sampled at the control instants (time-first tensors)."""

    t: torch.Tensor  # (T,), s
    q: torch.Tensor  # (T, B, n) true joint positions
    qd: torch.Tensor  # (T, B, n)
    qdd: torch.Tensor  # (T, B, n) at the start of each control interval
    q_ref: torch.Tensor  # (T, B, n)
    qd_ref: torch.Tensor  # (T, B, n)
    qdd_ref: torch.Tensor  # (T, B, n)
    u: torch.Tensor  # (T, B, n) controller output (torque or position command)
    tau: torch.Tensor  # (T, B, n) actuator torque at the start of each interval
    q_meas: torch.Tensor  # (T, B, n) what the controller saw
    info: dict[str, torch.Tensor] = field(default_factory=dict)  # controller diagnostics, (T, B, k)

    @property
    def error(self) -> torch.Tensor:
        """Tracking error e = q_ref - q (T, B, n)."""
        return self.q_ref - self.q

    def detach(self) -> "Trajectory":
        out = {f.name: getattr(self, f.name).detach() for f in fields(self) if f.name != "info"}
        return Trajectory(**out, info={k: v.detach() for k, v in self.info.items()})


# ---------------------------------------------------------------------------------------------
# State, inputs
# ---------------------------------------------------------------------------------------------
class LoopState(NamedTuple):
    """Closed-loop state between control instants."""

    q: torch.Tensor  # (B, n) true joint positions
    qd: torch.Tensor  # (B, n)
    controller: dict[str, torch.Tensor]  # the controller's own state (integrals)
    encoder: torch.Tensor | None = None  # (B, n) motor-side position behind the backlash play, if any


class StepInputs(NamedTuple):
    """One control interval's inputs (or K of them, stacked on a leading time axis)."""

    ref: tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # (q_d, q̇_d, q̈_d), each (B, n)
    noise_q: torch.Tensor | None = None  # (B, n) position-sensor noise sample, rad
    noise_qd: torch.Tensor | None = None  # (B, n) velocity-sensor noise sample, rad/s
    disturbance: torch.Tensor | None = None  # (substeps, B, n) T_d at each integration step, N m

    def at(self, k: int) -> "StepInputs":
        """Interval k of stacked inputs."""
        pick = lambda x: None if x is None else x[k]  # noqa: E731
        return StepInputs(tuple(r[k] for r in self.ref), pick(self.noise_q), pick(self.noise_qd),
                          pick(self.disturbance))


class Record(NamedTuple):
    """What a control step records, at the start of its interval ((B, n) each; stacked: (K, B, n))."""

    q: torch.Tensor
    qd: torch.Tensor
    qdd: torch.Tensor
    u: torch.Tensor
    tau: torch.Tensor
    q_meas: torch.Tensor
    info: dict[str, torch.Tensor]


# ---------------------------------------------------------------------------------------------
# The step
# ---------------------------------------------------------------------------------------------
def control_step(plant: Plant, controller, state: LoopState, inputs: StepInputs, timing: Timing,
                 friction=None) -> tuple[LoopState, Record]:
    """One control interval: measure, control, then hold u for ``timing.substeps`` steps of ``timing.integrator``.

    Pure (no side effects, no checks): ``simulate``, the compiled chunks and the benchmarks all
    run this function. ``friction`` is ``plant.friction_params()``, hoisted by the caller.
    """
    step = INTEGRATORS[timing.integrator]
    friction = plant.friction_params() if friction is None else friction
    q, qd = state.q, state.qd
    q_m, qd_m, encoder = plant.measure(q, qd, inputs.noise_q, inputs.noise_qd, state.encoder)
    u, cstate, info = controller(state.controller, inputs.ref, (q_m, qd_m))
    q_next, qd_next = q, qd
    qdd_k = tau_k = None
    for s in range(timing.substeps):
        td = None if inputs.disturbance is None else inputs.disturbance[s]
        f = lambda q_, qd_: plant.acceleration(q_, qd_, u, td, friction)  # noqa: E731
        q_next, qd_next, qdd_s, tau_s = step(f, q_next, qd_next, timing.dt)
        if s == 0:
            qdd_k, tau_k = qdd_s, tau_s
    return LoopState(q_next, qd_next, cstate, encoder), Record(q, qd, qdd_k, u, tau_k, q_m, info)


def run_steps(plant: Plant, controller, state: LoopState, inputs: StepInputs, timing: Timing,
              friction=None) -> tuple[LoopState, Record]:
    """``K = len(inputs.ref[0])`` control steps in a row; records stacked (K, B, n). The compiled unit."""
    records = []
    for k in range(inputs.ref[0].shape[0]):
        state, rec = control_step(plant, controller, state, inputs.at(k), timing, friction)
        records.append(rec)
    return state, _stack(records)


def _stack(records: list[Record]) -> Record:
    info = {key: torch.stack([r.info[key] for r in records]) for key in records[0].info}
    return Record(*(torch.stack([r[i] for r in records]) for i in range(6)), info)


def _cat(records: list[Record]) -> Record:
    """Concatenate records along time, one field at a time, releasing the pieces as it goes (the list
    is emptied): the peak is the records plus one field, not twice the records."""
    if len(records) == 1:
        return records.pop()
    keys = list(records[0].info)
    pieces = [[r[i] for r in records] for i in range(6)] + [[r.info[k] for r in records] for k in keys]
    records.clear()
    out = []
    for chunks in pieces:
        out.append(torch.cat(chunks))
        chunks.clear()
    return Record(*out[:6], dict(zip(keys, out[6:])))


# ---------------------------------------------------------------------------------------------
# The one-step map's Jacobian (sampled-loop stability, gradient growth)
# ---------------------------------------------------------------------------------------------
def _flat_state(state: LoopState) -> tuple[torch.Tensor, list[str]]:
    keys = sorted(state.controller)
    parts = [state.q, state.qd, *(state.controller[k] for k in keys)]
    return torch.cat(parts, -1), keys  # (B, d): d = 2n + the controller's state


def step_jacobian(plant: Plant, controller, state: LoopState, inputs: StepInputs, timing: Timing,
                  friction=None) -> torch.Tensor:
    """∂x_{k+1}/∂x_k (B, d, d) of one :func:`control_step`, x = (q, q̇, controller state) (B, d).

    The closed loop sampled at the control period is x_{k+1} = Φ(x_k): its Jacobian's spectral radius
    ρ tells whether a perturbation grows from one control instant to the next (ρ > 1), and a real
    eigenvalue below -1 is a flip (Nyquist-frequency) instability, the chatter that a too-coarse
    integrator or a too-high sampled derivative gain produces. The BPTT gradient over a window of K
    steps is a product of K such Jacobians. Batch elements are independent: row i of every element's
    Jacobian comes from one backward pass. The backlash encoder state, if any, is held fixed.
    """
    x, keys = _flat_state(state)
    n, B = state.q.shape[-1], x.shape[0]
    with torch.enable_grad():
        x = x.detach().requires_grad_(True)
        sizes = [n, n] + [state.controller[k].shape[-1] for k in keys]
        parts = torch.split(x, sizes, -1)
        start = LoopState(parts[0], parts[1], dict(zip(keys, parts[2:])), state.encoder)
        new, _ = control_step(plant, controller, start, inputs, timing, friction)
        y, _ = _flat_state(new)
        rows = [torch.autograd.grad(y[:, i].sum(), x, retain_graph=i < y.shape[-1] - 1, allow_unused=True)[0]
                for i in range(y.shape[-1])]
    rows = [torch.zeros(B, x.shape[-1], dtype=x.dtype, device=x.device) if r is None else r for r in rows]
    return torch.stack(rows, 1)  # (B, d, d)


def spectral_radii(plant: Plant, controller, reference: Reference, *, dt: float, control_dt: float | None = None,
                   integrator: str = "rk4", every: int = 10, q0: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The one-step Jacobian along a closed-loop run, every ``every`` control steps.

    Returns ``{"t": (K,), "radius": (K, B), "min_real": (K, B)}``: the spectral radius of
    :func:`step_jacobian` and its most negative real eigenvalue part (< -1: a flip instability) at the
    sampled control instants. The run itself is the same loop as :func:`simulate` (no noise, no disturbance).
    """
    if not (isinstance(every, int) and every >= 1):
        raise ValueError(f"every must be a positive integer number of control steps, got {every!r}")
    T, B, n = reference.q.shape
    timing = Timing(dt, reference.dt if control_dt is None else control_dt, integrator)
    friction = plant.friction_params()
    q = reference.q[0] if q0 is None else q0
    state = LoopState(q, reference.qd[0], controller.init_state((B,), dtype=q.dtype, device=q.device),
                      q if plant.backlash > 0 else None)
    times, radius, min_real = [], [], []
    with torch.no_grad():
        for k in range(T):
            inputs = StepInputs(tuple(r[k] for r in (reference.q, reference.qd, reference.qdd)))
            if k % every == 0:
                eig = torch.linalg.eigvals(step_jacobian(plant, controller, state, inputs, timing, friction))  # (B, d)
                times.append(float(reference.t[k]))
                radius.append(eig.abs().amax(-1))
                min_real.append(torch.where(eig.imag.abs() < 1e-12, eig.real, torch.full_like(eig.real, math.inf))
                                .amin(-1))
            state, _ = control_step(plant, controller, state, inputs, timing, friction)
            state = _detach(state)
    return {"t": torch.tensor(times, dtype=torch.float64), "radius": torch.stack(radius),
            "min_real": torch.stack(min_real)}


# ---------------------------------------------------------------------------------------------
# Compiled chunks
# ---------------------------------------------------------------------------------------------
# How chunks are compiled, measured on the 2-core CPU (benchmarks/rollout.py, README): inductor
# with its C++ wrapper on the CPU (half the run time of the Python wrapper), static shapes (one
# graph per batch shape and chunk length), and a persistent on-disk cache, so a second process
# re-traces but does not re-compile.
COMPILE_OPTIONS = {
    "backend": "inductor",
    "chunk": 4,  # control steps per compiled chunk (K)
    "cpp_wrapper_on_cpu": True,
    "recompile_limit": 64,  # one graph per controller type x plant structure x shape
    "auto_min_steps": 50_000,  # compile="auto" on the CPU: steps of one structure from which a cold compile pays
}
COMPILE_MODES = (True, False, "auto")
_COMPILED: dict = {}  # (device type, backend) -> compiled run_steps
# Raised inside a checkpointed segment's recomputation once it has what the backward needs (torch's early stop).
_STOP_RECOMPUTATION = getattr(torch.utils.checkpoint, "_StopRecomputationError", ())
_COMPILE_FAILED: set = set()  # structures whose compilation failed once (eager from then on)


def worth_compiling(compile, device, control_steps: int) -> bool:
    """Resolve ``compile`` (True, False or "auto") for ``control_steps`` steps of one structure on ``device``.

    "auto" compiles on CUDA (per-kernel launch cost dominates eager) and, on the CPU, when the
    steps outweigh a cold compile: ``COMPILE_OPTIONS["auto_min_steps"]`` (measured, README).
    """
    if compile not in COMPILE_MODES:
        raise ValueError(f"compile must be true, false or 'auto', got {compile!r}")
    if compile != "auto":
        return bool(compile)
    return torch.device(device).type == "cuda" or control_steps >= int(COMPILE_OPTIONS["auto_min_steps"])


def default_cache_dir() -> str:
    """Where inductor keeps compiled kernels between processes: ~/.cache/fnn_torch/inductor.

    ``$TORCHINDUCTOR_CACHE_DIR``, when set, wins (``$XDG_CACHE_HOME`` replaces ~/.cache).
    """
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "fnn_torch", "inductor")


def _compiled_run_steps(device: torch.device):
    key = (device.type, str(COMPILE_OPTIONS["backend"]))
    if key not in _COMPILED:
        os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", default_cache_dir())
        import torch._dynamo

        limit, dynamo = int(COMPILE_OPTIONS["recompile_limit"]), torch._dynamo.config
        dynamo.recompile_limit = max(dynamo.recompile_limit, limit)
        dynamo.accumulated_recompile_limit = max(dynamo.accumulated_recompile_limit, 4 * limit)
        backend = COMPILE_OPTIONS["backend"]
        options = None
        if backend == "inductor" and device.type == "cpu" and COMPILE_OPTIONS["cpp_wrapper_on_cpu"]:
            options = {"cpp_wrapper": True}
        _COMPILED[key] = torch.compile(run_steps, backend=backend, fullgraph=True, dynamic=False, options=options)
    return _COMPILED[key]


def _structure(plant: Plant, controller, state: LoopState, timing: Timing, K: int) -> tuple:
    q = state.q
    return (type(controller).__name__, plant.robot.name, plant.mode, plant.friction, timing.integrator, K,
            tuple(q.shape), q.dtype, q.device.type, torch.is_grad_enabled())


# ---------------------------------------------------------------------------------------------
# Memory
# ---------------------------------------------------------------------------------------------
def estimate_step_memory(plant: Plant, controller, state: LoopState, inputs: StepInputs, timing: Timing,
                         friction=None) -> int:
    """Bytes the autograd graph keeps per control step (saved tensors of one eager step, storages counted once).

    The probe's state requires grad, as every state after the first does in a training rollout.
    """
    return _probe_step(plant, controller, state, inputs, timing, friction)[0]


def _probe_step(plant, controller, state, inputs, timing, friction) -> tuple[int, Record]:
    """(saved bytes of one control step, its record), from one eager step under saved-tensor hooks."""
    seen: dict[tuple, int] = {}
    grad = lambda x: None if x is None else x.detach().clone().requires_grad_(x.is_floating_point())  # noqa: E731
    state = LoopState(grad(state.q), grad(state.qd), {k: grad(v) for k, v in state.controller.items()},
                      grad(state.encoder))

    def pack(t):
        if isinstance(t, torch.Tensor):
            s = t.untyped_storage()
            seen[(s.data_ptr(), t.device.type)] = max(seen.get((s.data_ptr(), t.device.type), 0), s.nbytes())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        _, record = control_step(plant, controller, state, inputs, timing, friction)
    return sum(seen.values()), record


# The backward of a segment holds its recomputed graph and, beside it, the gradients flowing through
# it: measured 1.45x the saved tensors (benchmarks/rollout.py, B = 1024, 10 s); 1.6 leaves a margin.
BACKWARD_FACTOR = 1.6
# What a trajectory holds after the forward (its records, the loss's graph over them, allocator slack)
# measured 1.9x the record tensors themselves (same benchmark).
RECORD_FACTOR = 2.0


def choose_checkpoint_every(T: int, step_bytes: int, state_bytes: int, record_bytes: int, budget: int) -> int | None:
    """The longest checkpoint segment (control steps) whose backward fits ``budget`` bytes; None = no checkpointing.

    Peak ≈ records (T · record_bytes · RECORD_FACTOR, kept either way) + segment boundaries
    (T / K · state_bytes) + one segment's graph recomputed in the backward, with its gradients
    (K · step_bytes · BACKWARD_FACTOR).
    """
    step_bytes = math.ceil(step_bytes * BACKWARD_FACTOR)
    fixed = T * math.ceil(record_bytes * RECORD_FACTOR)
    if fixed + T * step_bytes <= budget:
        return None
    best = None
    for K in range(1, T + 1):
        if fixed + math.ceil(T / K) * state_bytes + K * step_bytes <= budget:
            best = K
        elif best is not None:
            break
    if best is None:
        need = fixed + math.ceil(T ** 0.5) * (state_bytes + step_bytes)
        raise ValueError(f"memory_budget = {budget / 2**20:.0f} MiB cannot hold this rollout's backward (about "
                         f"{need / 2**20:.0f} MiB at best: {T} steps x {record_bytes} B of records plus checkpoints); "
                         "raise it, shorten the horizon or use truncate_every")
    return best


# ---------------------------------------------------------------------------------------------
# Sizing: what a rollout will hold and how long it runs, by arithmetic on its sizes (nothing allocated)
# ---------------------------------------------------------------------------------------------
RECORD_FIELDS = 6  # (T, B, n) tensors of every Record: q, q̇, q̈, u, τ, q_meas
# The most a controller records per joint besides (Trajectory.info): the FN-GS' K_p, K_i, K_v, u_fb, u_ff and its 9
# rule strengths (the PIDs 3-4).
INFO_WORDS = 14
# Numbers autograd keeps per batch element, joint and integration step: estimate_step_memory of one RK4 control step,
# every controller of the registry, measured 180-260 (puma560 with one joint driven), 545-620 (two_link) and
# 710-910 (puma560) per joint.
STEP_WORDS = 1000
MEMORY_FRACTION = 0.5  # of the machine's available memory that one run may plan to hold
STEP_LIMIT = 10**10  # integration steps one after another in a run: beyond it, days of machine time


def available_memory(device="cpu") -> int | None:
    """Bytes free for new tensors on ``device``: the GPU's free memory on CUDA, else the machine's MemAvailable
    (/proc/meminfo, or the free physical pages of os.sysconf); None where neither can be read."""
    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024  # kB
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, AttributeError):
        return None


def memory_limit(device="cpu", available: int | None = None) -> tuple[float, str] | None:
    """(bytes, what they are) that one run may plan to hold on ``device``: :data:`MEMORY_FRACTION` of ``available``
    (default: :func:`available_memory`); None where the machine says nothing."""
    available = available_memory(device) if available is None else available
    if available is None:
        return None
    return MEMORY_FRACTION * available, f"{100 * MEMORY_FRACTION:g} % of the {format_bytes(available)} available"


def format_bytes(n: float) -> str:
    """``n`` bytes in binary units, three digits: 512 B, 2.0 GiB, 1.1 TiB."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def rollout_bytes(T: int, B: int, n: int, *, substeps: int = 1, word: int = 8, grad: bool = False,
                  bounded: bool = False, info: int = INFO_WORDS, inputs: int = 3, disturbance: bool = False,
                  trajectories: int = 1, extra: float = 0) -> tuple[int, str]:
    """(bytes, how) one :func:`simulate` call holds at its peak, from its sizes: T control steps, B, n joints.

    Per control step, batch element and joint: ``inputs`` tensors still to be allocated (the reference's q, q̇,
    q̈: 3; sensor noise: one per noisy sensor), ``substeps`` of the disturbance T_d when there is one, and the
    ``trajectories`` records kept (:data:`RECORD_FIELDS` + ``info`` each, :data:`RECORD_FACTOR` of that with
    ``grad``: the loss's graph over them). With ``grad`` the backward keeps :data:`STEP_WORDS` ·
    :data:`BACKWARD_FACTOR` per integration step: of every step when it is not ``bounded``, of at least one
    control step (one checkpoint segment) when it is; ``extra`` adds the caller's own numbers. ``how`` spells the
    product out for a message.
    """
    numbers = extra + inputs + (substeps if disturbance else 0) + trajectories * (RECORD_FIELDS + info) * (
        RECORD_FACTOR if grad else 1)
    graph = STEP_WORDS * BACKWARD_FACTOR * substeps if grad else 0  # per control step, element and joint
    per_step = numbers + (0 if bounded else graph)
    how = f"{T:.3g} steps x {B} x {n} joint{'s' if n != 1 else ''} x {per_step:.3g} numbers x {word} B"
    total = T * B * n * per_step * word
    if bounded and graph:
        total += B * n * graph * word
        how += f", + one control step's graph: {substeps} substeps x {B} x {n} x {graph / substeps:.3g} x {word} B"
    return math.ceil(total), how


def check_rollout_size(T: int, B: int, n: int, timing: Timing, *, word: int = 8, grad: bool = False,
                       bounded: bool = False, inputs: int = 0, disturbance: bool = False, device="cpu") -> None:
    """Refuse in one line (ValueError) a rollout that would run more than :data:`STEP_LIMIT` integration steps or
    hold more than :func:`memory_limit` (:func:`rollout_bytes`, its records without the controller's diagnostics),
    before it allocates anything: :func:`simulate`'s check of its own inputs."""
    problems = []
    steps = T * timing.substeps
    if steps > STEP_LIMIT:
        problems.append(f"runs {steps:.3g} integration steps ({T} control steps x {timing.substeps} substeps of "
                        f"dt = {timing.dt:g} s; the limit is {STEP_LIMIT:.0e})")
    need, how = rollout_bytes(T, B, n, substeps=timing.substeps, word=word, grad=grad, bounded=bounded, info=0,
                              inputs=inputs, disturbance=disturbance)
    limit = memory_limit(device)
    if limit is not None and need > limit[0]:
        problems.append(f"needs {format_bytes(need)} ({how}; the limit is {format_bytes(limit[0])}, {limit[1]})")
    if problems:
        fix = "shorten the reference, lower its batch or raise dt"
        if grad and not bounded:
            fix += ", or give memory_budget= or checkpoint_every= (gradient checkpointing)"
        raise ValueError(f"simulate: this rollout {' and '.join(problems)}: {fix}")


def _requires_grad(*objects, depth: int = 3) -> bool:
    """Whether a tensor in ``objects`` (modules' parameters, dataclass fields, containers, a few levels deep)
    requires grad: whether a rollout of them builds an autograd graph."""
    for x in objects:
        if isinstance(x, torch.Tensor):
            if x.requires_grad:
                return True
        elif isinstance(x, torch.nn.Module):
            if any(p.requires_grad for p in x.parameters()):
                return True
        elif depth > 0:
            if isinstance(x, dict):
                parts = list(x.values())
            elif isinstance(x, (list, tuple)):
                parts = list(x)
            elif hasattr(x, "__dict__") and not isinstance(x, type):
                parts = list(vars(x).values())
            else:
                continue
            if _requires_grad(*parts, depth=depth - 1):
                return True
    return False


def _nbytes(x) -> int:
    if isinstance(x, torch.Tensor):
        return x.numel() * x.element_size()
    if isinstance(x, dict):
        return sum(_nbytes(v) for v in x.values())
    if isinstance(x, (tuple, list)):
        return sum(_nbytes(v) for v in x)
    return 0


# ---------------------------------------------------------------------------------------------
# simulate
# ---------------------------------------------------------------------------------------------
def simulate(
    plant: Plant,
    controller,
    reference: Reference,
    *,
    timing: Timing | None = None,
    dt: float | None = None,
    control_dt: float | None = None,
    integrator: str | None = None,
    q0: torch.Tensor | None = None,
    qd0: torch.Tensor | None = None,
    truncate_every: int | None = None,
    checkpoint_every: int | None = None,
    memory_budget: float | None = None,
    compile: bool | str = False,
    chunk: int | None = None,
    seed: int = 0,
    check_finite: bool = True,
) -> Trajectory:
    """Run ``controller`` on ``plant`` along ``reference`` and return the :class:`Trajectory`.

    ``timing`` (:class:`~fnn_torch.sim.timing.Timing`) gives the integration step, the control period
    and the integrator; without it they are ``dt`` (default 1 ms), ``control_dt`` and ``integrator``
    (default rk4), never both. ``reference`` is sampled at the control instants: a missing control
    period is its spacing (a one-sample reference: the controller's ``dt``; else an error).
    ``q0``/``qd0`` (B, n) default to the reference's first sample.
    ``truncate_every=K`` detaches the state every K control steps (truncated BPTT);
    ``checkpoint_every=K`` recomputes each K-step segment in the backward pass instead of
    storing it; ``memory_budget`` (bytes) picks ``checkpoint_every`` so the backward fits
    (when grad is enabled and no ``checkpoint_every`` is given). ``compile=True`` runs chunks of
    ``chunk`` control steps (default ``COMPILE_OPTIONS["chunk"]``) through ``torch.compile``
    (eager fallback with a warning if compilation fails); ``"auto"`` decides by
    :func:`worth_compiling` for this rollout's length. ``seed`` draws the sensor noise. A rollout that would
    not fit the device's memory or would run more than :data:`STEP_LIMIT` integration steps is refused
    (:func:`check_rollout_size`, a one-line ValueError) before anything is allocated.
    """
    if not isinstance(reference, Reference):
        raise ValueError(f"reference must be a fnn_torch.sim.reference.Reference, got {type(reference).__name__}")
    robot = plant.robot
    T, B, n = reference.q.shape
    if n != plant.dof:
        raise ValueError(f"reference has {n} joints but the plant {robot.name!r} has {plant.dof}")
    if getattr(controller, "dof", n) != n:
        raise ValueError(f"controller has {controller.dof} joints but the plant {robot.name!r} has {n}")
    grid_dt = reference.dt if T > 1 else getattr(controller, "dt", None)  # a one-sample reference has no grid
    timing = resolve_timing(timing, dt=dt, control_dt=control_dt, integrator=integrator, grid_dt=grid_dt)
    if T > 1 and abs(timing.control_dt - grid_dt) > 1e-9 * max(1.0, grid_dt):
        raise ValueError(f"control_dt = {timing.control_dt} s but the reference is sampled every {grid_dt} s; "
                         "sample the reference at the control period")
    ctrl_dt = getattr(controller, "dt", timing.control_dt)
    if abs(ctrl_dt - timing.control_dt) > 1e-9:
        raise ValueError(f"controller integrates with dt = {ctrl_dt} s but the control period is {timing.control_dt} s")
    for name, k in (("truncate_every", truncate_every), ("checkpoint_every", checkpoint_every), ("chunk", chunk)):
        if k is not None and (not isinstance(k, int) or isinstance(k, bool) or k < 1):
            raise ValueError(f"{name} must be a positive integer number of control steps or None, got {k!r}")
    if memory_budget is not None and not (memory_budget > 0 and math.isfinite(memory_budget)):
        raise ValueError(f"memory_budget must be a positive number of bytes or None, got {memory_budget!r}")
    plant_batch = plant.batch_shape
    if plant_batch not in ((), (B,), (1,)):
        raise ValueError(f"plant batch shape {tuple(plant_batch)} does not match the reference batch ({B},)")
    dtype, device = robot.dtype, robot.device
    if reference.q.dtype != dtype or reference.q.device != device:
        raise ValueError(f"reference is {reference.q.dtype} on {reference.q.device} "
                         f"but the plant is {dtype} on {device}")
    compile = worth_compiling(compile, device, T)

    q = reference.q[0] if q0 is None else q0
    qd = reference.qd[0] if qd0 is None else qd0
    for name, x in (("q0", q), ("qd0", qd)):
        if x.shape != (B, n):
            raise ValueError(f"{name} must have shape ({B}, {n}), got {tuple(x.shape)}")
    grad = torch.is_grad_enabled() and _requires_grad(controller, plant, reference, q, qd)
    check_rollout_size(T, B, n, timing, word=reference.q.element_size(), grad=grad,
                       bounded=checkpoint_every is not None or memory_budget is not None,
                       inputs=(plant.sensor_noise > 0) + (plant.velocity_noise > 0),
                       disturbance=plant.disturbance is not None, device=device)

    # Everything random or time-varying is drawn up front: reproducible, and checkpoint-safe.
    gen = torch.Generator().manual_seed(int(seed))
    def noise(std):  # drawn in float64 on the CPU: one seed, one noise sequence on every device and dtype
        return (torch.randn(T, B, n, generator=gen, dtype=torch.float64) * std).to(dtype=dtype, device=device)
    noise_q = noise(plant.sensor_noise) if plant.sensor_noise > 0 else None
    noise_qd = noise(plant.velocity_noise) if plant.velocity_noise > 0 else None
    disturbance = None
    if plant.disturbance is not None:
        t_fine = torch.arange(T * timing.substeps, dtype=dtype, device=device) * timing.dt
        disturbance = plant.disturbance.sample(t_fine, B, n).to(dtype=dtype, device=device)
        disturbance = disturbance.reshape(T, timing.substeps, B, n)  # (T, substeps, B, n), held per integration step
    inputs = StepInputs((reference.q, reference.qd, reference.qdd), noise_q, noise_qd, disturbance)
    friction = plant.friction_params()
    state = LoopState(q.to(dtype), qd.to(dtype), controller.init_state((B,), dtype=dtype, device=device),
                      q.to(dtype) if plant.backlash > 0 else None)

    if memory_budget is not None and checkpoint_every is None and torch.is_grad_enabled():
        step_bytes, rec = _probe_step(plant, controller, state, inputs.at(0), timing, friction)
        seg = truncate_every or T
        checkpoint_every = choose_checkpoint_every(seg, step_bytes, _nbytes(state), _nbytes(rec), int(memory_budget))

    runner = _Runner(plant, controller, timing, friction, compile, chunk or int(COMPILE_OPTIONS["chunk"]))
    records = []
    k = 0
    while k < T:
        k1 = T if checkpoint_every is None else min(T, k + checkpoint_every)
        if truncate_every is not None:
            k1 = min(k1, (k // truncate_every + 1) * truncate_every)
        seg_inputs = _slice(inputs, k, k1)
        if checkpoint_every is not None and torch.is_grad_enabled():
            state, rec = _checkpointed(runner, state, seg_inputs)
        else:
            state, rec = runner(state, seg_inputs)
        if check_finite:
            _check_finite(rec.q, state, k, reference.t)
        records.append(rec)
        k = k1
        if truncate_every is not None and k % truncate_every == 0:
            state = _detach(state)

    rec = _cat(records)
    return Trajectory(t=reference.t, q=rec.q, qd=rec.qd, qdd=rec.qdd, q_ref=reference.q, qd_ref=reference.qd,
                      qdd_ref=reference.qdd, u=rec.u, tau=rec.tau, q_meas=rec.q_meas, info=rec.info)


def resolve_timing(timing: Timing | None = None, *, dt: float | None = None, control_dt: float | None = None,
                   integrator: str | None = None, grid_dt: float | None = None, where: str = "simulate") -> Timing:
    """The Timing of a call that takes ``timing=`` or its parts (simulate, evaluate_scenario, optimal_input).

    ``timing`` alone, or ``Timing(dt, control_dt, integrator)`` with ``dt`` 1 ms and ``integrator`` rk4 when
    not given, and a missing ``control_dt`` taken from ``grid_dt`` (the reference's spacing); with neither
    it is an error, never a default period.
    """
    if timing is not None:
        given = [k for k, v in (("dt", dt), ("control_dt", control_dt), ("integrator", integrator)) if v is not None]
        if given:
            raise ValueError(f"{where} got timing= and {', '.join(k + '=' for k in given)}; give the Timing alone or "
                             "its parts")
        if not isinstance(timing, Timing):
            raise ValueError(f"timing must be a fnn_torch.sim.timing.Timing, got {type(timing).__name__}")
        return timing
    control_dt = grid_dt if control_dt is None else control_dt
    if control_dt is None:
        raise ValueError(f"{where} has no control period: give control_dt= or timing=")
    return Timing(1e-3 if dt is None else dt, control_dt, "rk4" if integrator is None else integrator)


class _Runner:
    """Runs a segment as chunks of K control steps, compiled (``compile=True``) or eager; the remainder eager."""

    def __init__(self, plant, controller, timing, friction, compile: bool, chunk: int):
        self.plant, self.controller, self.timing, self.friction = plant, controller, timing, friction
        self.compile, self.chunk = compile, chunk

    def eager(self, state, inputs):
        return run_steps(self.plant, self.controller, state, inputs, self.timing, self.friction)

    def compiled(self, state, inputs):
        key = _structure(self.plant, self.controller, state, self.timing, inputs.ref[0].shape[0])
        if key not in _COMPILE_FAILED:
            fn = _compiled_run_steps(state.q.device)
            try:
                return fn(self.plant, self.controller, state, inputs, self.timing, self.friction)
            except _STOP_RECOMPUTATION:  # checkpointing's early stop of a recomputation: control flow, not a failure
                raise
            except Exception as exc:  # noqa: BLE001 - any compiler failure falls back to the same eager code
                _COMPILE_FAILED.add(key)
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                warnings.warn(f"torch.compile failed for {key[0]} on {key[1]} ({type(exc).__name__}: {first[:200]}); "
                              "running this rollout eagerly", RuntimeWarning, stacklevel=4)
        return self.eager(state, inputs)

    def __call__(self, state: LoopState, inputs: StepInputs) -> tuple[LoopState, Record]:
        T = inputs.ref[0].shape[0]
        if not self.compile or T < self.chunk:
            return self.eager(state, inputs)
        records, k = [], 0
        if torch.is_grad_enabled() and not state.q.requires_grad:
            # The first chunk from a constant initial state runs eagerly: every compiled chunk then sees a
            # state that requires grad, so training compiles one graph instead of two.
            state, rec = self.eager(state, _slice(inputs, 0, self.chunk))
            records.append(rec)
            k = self.chunk
        while k + self.chunk <= T:
            state, rec = self.compiled(state, _slice(inputs, k, k + self.chunk))
            records.append(rec)
            k += self.chunk
        if k < T:
            state, rec = self.eager(state, _slice(inputs, k, T))
            records.append(rec)
        return state, _cat(records)


def _slice(inputs: StepInputs, k0: int, k1: int) -> StepInputs:
    cut = lambda x: None if x is None else x[k0:k1]  # noqa: E731
    return StepInputs(tuple(r[k0:k1] for r in inputs.ref), cut(inputs.noise_q), cut(inputs.noise_qd),
                      cut(inputs.disturbance))


def _detach(state: LoopState) -> LoopState:
    return LoopState(state.q.detach(), state.qd.detach(), {k: v.detach() for k, v in state.controller.items()},
                     None if state.encoder is None else state.encoder.detach())


def _checkpointed(runner: _Runner, state: LoopState, inputs: StepInputs) -> tuple[LoopState, Record]:
    """Run a segment under activation checkpointing (recomputed in the backward pass)."""
    keys = sorted(state.controller)
    has_encoder = state.encoder is not None
    info_keys: list[str] = []

    def run(q, qd, *rest):
        cv = dict(zip(keys, rest[:len(keys)]))
        enc = rest[len(keys)] if has_encoder else None
        new, rec = runner(LoopState(q, qd, cv, enc), inputs)
        info_keys[:] = sorted(rec.info)
        return (new.q, new.qd, *(new.controller[k] for k in keys), *([new.encoder] if has_encoder else []),
                *rec[:6], *(rec.info[k] for k in info_keys))

    args = (state.q, state.qd, *(state.controller[k] for k in keys), *([state.encoder] if has_encoder else []))
    out = checkpoint(run, *args, use_reentrant=False)
    pos = 2 + len(keys)
    encoder = None
    if has_encoder:
        encoder, pos = out[pos], pos + 1
    new = LoopState(out[0], out[1], dict(zip(keys, out[2:2 + len(keys)])), encoder)
    rec = Record(*out[pos:pos + 6], dict(zip(info_keys, out[pos + 6:])))
    return new, rec


def _check_finite(q_start: torch.Tensor, final: LoopState, k0: int, t: torch.Tensor) -> None:
    """Raise SimulationError naming the first control step after which the state was non-finite."""
    q_next = torch.cat([q_start[1:], final.q.unsqueeze(0)])  # (K, B, n): the state after each step
    if bool(torch.isfinite(q_next).all() & torch.isfinite(final.qd).all()):
        return
    bad = ~torch.isfinite(q_next).all(-1)  # (K, B)
    bad[-1] |= ~torch.isfinite(final.qd).all(-1)
    j = int(bad.any(-1).nonzero()[0])
    b = int(bad[j].nonzero()[0])
    k = k0 + j
    raise SimulationError(
        f"plant state became non-finite during control step {k} (t = {float(t[k]):.4f} s), batch element {b}: "
        f"q = {q_next[j, b].tolist()}; the controller output or the integration step is likely too large",
        step=k, time=float(t[k]), batch=b,
    )
