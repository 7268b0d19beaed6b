"""Matplotlib figures of a simulation, like the paper's (Sec. 3.2, Fig. "energy").

Every figure function returns a ``matplotlib.figure.Figure`` built without pyplot: no backend
is chosen and no global state is touched, so the figures work in a notebook (display them) and
on a headless machine (:func:`save_figure`, which the CLI calls). matplotlib is imported only
when a figure is made, so the core modules stay light.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize=None, layout=None, **subplot_kw):
    """A Figure and its axes (``Figure.subplots``), without pyplot."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, layout=layout)
    return fig, fig.subplots(nrows, ncols, **subplot_kw)


def save_figure(fig, path, *, dpi: int = 120) -> Path:
    """Write ``fig`` to ``path`` (PNG by its suffix); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    return path


def plot_snapshots(traj, *, arm: int = 0, count: int = 9, target=None):
    """Arm shapes at ``count`` evenly spaced frames, coloured by time; the target as a cross."""
    import matplotlib

    fig, ax = new_figure(figsize=(5, 5))
    frames = np.unique(np.linspace(0, traj.t.size - 1, count).round().astype(int))
    cmap = matplotlib.colormaps["viridis"]
    for i, f in enumerate(frames):
        q = traj.q[f, arm]
        ax.plot(q[:, 0], q[:, 1], "-", color=cmap(i / max(1, len(frames) - 1)), lw=1.5, label=f"t = {traj.t[f]:.3g}")
    if target is not None:
        ax.plot([target[0]], [target[1]], "rx", ms=10, label="target q*")
    ax.plot([0], [0], "ks", ms=6)
    ax.set_aspect("equal")
    ax.set_xlim(-1.05, 1.05)
    ax.set_ylim(-1.05, 1.05)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(f"arm {arm}: snapshots over time")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return fig


def plot_energies(traj, *, arm: int = 0):
    """The paper's three curves J_q*(t), J_u(t), J_v(t), plus the total mechanical energy."""
    fig, axes = new_figure(1, 4, figsize=(14, 3.2))
    curves = (("J_q", r"$\mathcal{J}_{q^*}(t)=|q(1,t)-q^*|^2$"), ("J_u", r"$\mathcal{J}_u(t)=\int u^2 ds$"),
              ("J_v", r"$\mathcal{J}_v(t)=\frac{1}{2}\int\rho|q_t|^2 ds$"), ("total_energy", "total mechanical energy"))
    for ax, (name, title) in zip(axes, curves):
        ax.plot(traj.t, getattr(traj, name)[:, arm], lw=1.2)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("t")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def trajectory_figures(traj, *, arm: int = 0, target=None) -> dict:
    """{"snapshots": Figure, "energies": Figure} of one arm of a trajectory."""
    return {"snapshots": plot_snapshots(traj, arm=arm, target=target), "energies": plot_energies(traj, arm=arm)}
