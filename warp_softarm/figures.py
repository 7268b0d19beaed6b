"""Matplotlib figures of a simulation, like the paper's (Sec. 3.2, Fig. "energy").

matplotlib is imported lazily (Agg backend) so that the core modules stay light.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_snapshots(traj, path, *, arm: int = 0, count: int = 9, target=None) -> Path:
    """Arm shapes at ``count`` evenly spaced frames, coloured by time; the target as a cross."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 5))
    frames = np.unique(np.linspace(0, traj.t.size - 1, count).round().astype(int))
    cmap = plt.get_cmap("viridis")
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
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_energies(traj, path, *, arm: int = 0) -> Path:
    """The paper's three curves J_q*(t), J_u(t), J_v(t), plus the total mechanical energy."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(14, 3.2))
    curves = (("J_q", r"$\mathcal{J}_{q^*}(t)=|q(1,t)-q^*|^2$"), ("J_u", r"$\mathcal{J}_u(t)=\int u^2 ds$"),
              ("J_v", r"$\mathcal{J}_v(t)=\frac{1}{2}\int\rho|q_t|^2 ds$"), ("total_energy", "total mechanical energy"))
    for ax, (name, title) in zip(axes, curves):
        ax.plot(traj.t, getattr(traj, name)[:, arm], lw=1.2)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("t")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def plot_trajectory(traj, out_dir, *, arm: int = 0, target=None) -> list[Path]:
    """snapshots.png and energies.png in ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    return [plot_snapshots(traj, out_dir / "snapshots.png", arm=arm, target=target),
            plot_energies(traj, out_dir / "energies.png", arm=arm)]
