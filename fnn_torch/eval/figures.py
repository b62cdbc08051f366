"""Figures of the FN-GS (paper Fig. 4, 5): membership functions, control surface, gain maps.

Each function returns a matplotlib ``Figure`` (for TensorBoard's ``add_figure``) and, given
``path``, also writes it as PNG. The Agg backend is used, so no display is needed.
"""

from __future__ import annotations

import copy
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from ..control.fuzzy import FNGS, SETS  # noqa: E402

__all__ = ["plot_membership_functions", "plot_control_surface", "plot_gain_maps", "plot_trajectory", "plot_comparison",
           "plot_gains", "plot_fn_output", "plot_robustness", "save_figure", "rendered", "DPI"]


DPI = 110  # of the PNGs (and of the images TensorBoard gets from rendered())


def save_figure(fig, path: str | Path | None) -> None:
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=DPI, bbox_inches="tight")


def rendered(fig) -> np.ndarray:
    """(H, W, 3) uint8: the figure as last drawn by :func:`_finish` (no second rendering; TensorBoard's
    ``add_image(..., dataformats="HWC")`` takes it where ``add_figure`` would draw the figure again)."""
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def _finish(fig, path: str | Path | None, title: str = ""):
    """The figure titled (when ``title``), laid out, drawn once at :data:`DPI`, written to ``path`` (when given)
    from that drawing, and returned (:func:`rendered` gives the same pixels without drawing it again)."""
    if title:
        fig.suptitle(title)
    fig.set_dpi(DPI)
    fig.tight_layout()
    fig.canvas.draw()
    if path is not None:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        plt.imsave(path, np.asarray(fig.canvas.buffer_rgba()))
    return fig


def _grid(fngs: FNGS, joint: int, span: float, points: int):
    sp, sv = (float(s) for s in fngs.scales[joint])
    ep = torch.linspace(-span * sp, span * sp, points, dtype=torch.float64)
    ev = torch.linspace(-span * sv, span * sv, points, dtype=torch.float64)
    EP, EV = torch.meshgrid(ep, ev, indexing="ij")
    return EP, EV


def _joint_errors(fngs: FNGS, joint: int, EP, EV):
    """Errors of shape (P, P, n) with the chosen joint varied and the others at zero."""
    ep = torch.zeros(*EP.shape, fngs.dof, dtype=torch.float64)
    ev = torch.zeros_like(ep)
    ep[..., joint], ev[..., joint] = EP, EV
    return ep, ev


@torch.no_grad()
def plot_membership_functions(fngs: FNGS, joint: int = 0, before: FNGS | None = None, span: float = 3.0,
                              path: str | Path | None = None):
    """A_i(e_p) and A_i(e_v) of one joint's network (dashed: ``before`` training)."""
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.2))
    x = torch.linspace(-span, span, 401, dtype=torch.float64)
    for model, style in ((before, "--"), (fngs, "-")):
        if model is None:
            continue
        sp, sv = (float(s) for s in model.scales[joint])
        errors = torch.zeros(x.shape[0], model.dof, dtype=torch.float64)
        ep, ev = errors.clone(), errors.clone()
        ep[:, joint], ev[:, joint] = x * sp, x * sv
        A = model.memberships(ep, ev)[:, joint]  # (P, 2, 3)
        for k, (ax, name, scale) in enumerate(zip(axes, ("e_p [rad]", "e_v [rad/s]"), (sp, sv))):
            for s, label in enumerate(SETS):
                ax.plot((x * scale).numpy(), A[:, k, s].numpy(), style, color=f"C{s}",
                        label=f"{label}{' (before)' if model is before else ''}")
            ax.set_xlabel(name)
    axes[0].set_ylabel("membership")
    axes[1].legend(fontsize=7)
    return _finish(fig, path, f"FN-GS membership functions, joint {joint}")


@torch.no_grad()
def plot_control_surface(fngs: FNGS, joint: int = 0, span: float = 3.0, points: int = 41,
                         path: str | Path | None = None):
    """u_FN(e_p, e_v) of one joint with zero integral state (the control surface)."""
    EP, EV = _grid(fngs, joint, span, points)
    ep, ev = _joint_errors(fngs, joint, EP, EV)
    model = copy.deepcopy(fngs)
    u, _, _ = model.compensate(model.init_state(EP.shape), ep, ev)
    fig = plt.figure(figsize=(5.5, 4.2))
    ax = fig.add_subplot(projection="3d")
    ax.plot_surface(EP.numpy(), EV.numpy(), u[..., joint].numpy(), cmap="viridis")
    ax.set_xlabel("e_p [rad]")
    ax.set_ylabel("e_v [rad/s]")
    ax.set_zlabel("u_FN")
    ax.set_title(f"FN-GS control surface, joint {joint}")
    save_figure(fig, path)
    return fig


@torch.no_grad()
def plot_gain_maps(fngs: FNGS, joint: int = 0, span: float = 3.0, points: int = 81, path: str | Path | None = None):
    """Scheduled gains K_p, K_i, K_v (eq. 30) over the (e_p, e_v) plane (paper Fig. 5)."""
    EP, EV = _grid(fngs, joint, span, points)
    ep, ev = _joint_errors(fngs, joint, EP, EV)
    Kp, Ki, Kv, _ = fngs.scheduled_gains(ep, ev)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.4))
    for ax, K, name in zip(axes, (Kp, Ki, Kv), ("K_p", "K_i", "K_v")):
        im = ax.pcolormesh(EP.numpy(), EV.numpy(), K[..., joint].numpy(), shading="auto", cmap="magma")
        fig.colorbar(im, ax=ax)
        ax.set_title(f"{name}(e_p, e_v)")
        ax.set_xlabel("e_p [rad]")
    axes[0].set_ylabel("e_v [rad/s]")
    return _finish(fig, path, f"FN-GS scheduled gains, joint {joint}")


@torch.no_grad()
def plot_trajectory(traj, element: int = 0, path: str | Path | None = None, title: str = ""):
    """Reference and response (top) and error (bottom) per joint of one batch element."""
    n = traj.q.shape[-1]
    fig, axes = plt.subplots(2, n, figsize=(4.2 * n, 5), squeeze=False, sharex=True)
    t = traj.t.cpu().numpy()
    for j in range(n):
        axes[0, j].plot(t, traj.q_ref[:, element, j].cpu().numpy(), "k--", lw=1, label="reference")
        axes[0, j].plot(t, traj.q[:, element, j].cpu().numpy(), lw=1.2, label="response")
        axes[0, j].set_title(f"joint {j}")
        axes[1, j].plot(t, traj.error[:, element, j].cpu().numpy(), lw=1)
        axes[1, j].set_xlabel("t [s]")
    axes[0, 0].set_ylabel("q [rad]")
    axes[1, 0].set_ylabel("e [rad]")
    axes[0, 0].legend(fontsize=7)
    return _finish(fig, path, title)


@torch.no_grad()
def plot_comparison(trajs: dict, element: int = 0, path: str | Path | None = None, title: str = "",
                    response: bool = False):
    """Every controller's error (or response, for steps) per joint on common axes (paper Fig. 6-8)."""
    first = next(iter(trajs.values()))
    n = first.q.shape[-1]
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n, 3.4), squeeze=False)
    t = first.t.cpu().numpy()
    for j in range(n):
        ax = axes[0, j]
        if response:
            ax.plot(t, first.q_ref[:, element, j].cpu().numpy(), "k--", lw=1, label="reference")
        for name, traj in trajs.items():
            y = traj.q if response else traj.error
            ax.plot(t, y[:, element, j].cpu().numpy(), lw=1.1, label=name)
        ax.set_title(f"joint {j}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("q [rad]" if response else "e [rad]")
    axes[0, -1].legend(fontsize=7)
    return _finish(fig, path, title)


@torch.no_grad()
def plot_gains(traj, element: int = 0, path: str | Path | None = None):
    """Scheduled gains K_p(t), K_i(t), K_v(t) (eq. 30) of the FN-GS along a run."""
    keys = [k for k in ("Kp", "Ki", "Kv") if k in traj.info]
    n = traj.q.shape[-1]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.2), squeeze=False)
    t = traj.t.cpu().numpy()
    for ax, key in zip(axes[0], keys):
        for j in range(n):
            ax.plot(t, traj.info[key][:, element, j].cpu().numpy(), lw=1, label=f"joint {j}")
        ax.set_title(f"{key}(t)")
        ax.set_xlabel("t [s]")
    axes[0, 0].legend(fontsize=7)
    return _finish(fig, path)


@torch.no_grad()
def plot_fn_output(trajs: dict, element: int = 0, path: str | Path | None = None):
    """The FN-GS output u_FN per joint for several runs (paper Fig. 12: with and without payload)."""
    first = next(iter(trajs.values()))
    n = first.q.shape[-1]
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n, 3.2), squeeze=False)
    t = first.t.cpu().numpy()
    for j in range(n):
        for label, traj in trajs.items():
            axes[0, j].plot(t, traj.info["u_fb"][:, element, j].cpu().numpy(), lw=1, label=label)
        axes[0, j].set_title(f"u_FN, joint {j}")
        axes[0, j].set_xlabel("t [s]")
    axes[0, -1].legend(fontsize=7)
    return _finish(fig, path)


def plot_robustness(grid: dict, axes: dict, path: str | Path | None = None):
    """Heat maps of RMSE over payload × friction scale (inertia scale nearest 1), one per controller."""
    points = grid["points"]
    inertias = sorted({p["inertia_scale"] for p in points})
    mid = min(inertias, key=lambda v: abs(v - 1.0))
    payloads, frictions = axes["payload"], axes["friction_scale"]
    names = list(grid["rmse"])
    fig, axs = plt.subplots(1, len(names), figsize=(3.6 * len(names), 3.2), squeeze=False)
    vmax = max(max(v) for v in grid["rmse"].values())
    # log scale, floored so that failures and successes are both visible
    vmin = max(min(min(v) for v in grid["rmse"].values()), vmax * 1e-6, 1e-12)
    for ax, name in zip(axs[0], names):
        img = np.full((len(payloads), len(frictions)), np.nan)
        for p, v in zip(points, grid["rmse"][name]):
            if p["inertia_scale"] == mid:
                img[payloads.index(p["payload"]), frictions.index(p["friction_scale"])] = v
        im = ax.imshow(img, origin="lower", cmap="viridis", norm=LogNorm(vmin=vmin, vmax=vmax), aspect="auto")
        ax.set_xticks(range(len(frictions)), [f"{f:g}" for f in frictions])
        ax.set_yticks(range(len(payloads)), [f"{p:g}" for p in payloads])
        ax.set_xlabel("friction scale")
        ax.set_title(name)
    axs[0, 0].set_ylabel("payload [kg]")
    fig.colorbar(im, ax=axs[0].tolist(), label=f"RMSE [rad] (inertia x{mid:g})")
    save_figure(fig, path)
    return fig
