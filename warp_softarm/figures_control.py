"""The paper's Sec. 3.2 figure: J_q*(t), J_u(t), J_v(t) for the static (top) and dynamic
(bottom) optimal control, as a ``matplotlib.figure.Figure`` (no pyplot; see :mod:`warp_softarm.figures`)."""

from __future__ import annotations

import numpy as np

from warp_softarm.figures import new_figure


def plot_control_comparison(t, static: dict, dynamic: dict, *, arm: int = 0):
    """Two rows (static, dynamic) of three panels; ``static``/``dynamic``: J_q, J_u, J_v (F, B)."""
    t = np.asarray(t)
    fig, axes = new_figure(2, 3, figsize=(12, 6), sharex=True)
    titles = (r"$\mathcal{J}_{q^*}(t)=|q(1,t)-q^*|^2$", r"$\mathcal{J}_u(t)=\int u^2\,ds$",
              r"$\mathcal{J}_v(t)=\frac{1}{2}\int\rho|q_t|^2\,ds$")
    for row, (label, curves) in enumerate((("static $u^s$", static), ("dynamic $u^d$", dynamic))):
        for col, key in enumerate(("J_q", "J_u", "J_v")):
            ax = axes[row, col]
            y = np.asarray(curves[key])[:, arm]
            ax.plot(t, y, lw=1.2, color="C0" if row == 0 else "C3")
            if row == 0:
                ax.set_title(titles[col])
            if col == 0:
                ax.set_ylabel(label)
            if key == "J_q":
                ax.set_yscale("log")
            if row == 1:
                ax.set_xlabel("t")
            ax.grid(alpha=0.3)
    # same y-range per column so the rows compare
    for col in range(3):
        lo = min(axes[0, col].get_ylim()[0], axes[1, col].get_ylim()[0])
        hi = max(axes[0, col].get_ylim()[1], axes[1, col].get_ylim()[1])
        for row in range(2):
            axes[row, col].set_ylim(lo, hi)
    fig.tight_layout()
    return fig


def plot_grasp_shapes(outline, shapes: dict, static_shape=None):
    """The object and the arm's shapes at T (name -> (N+1, 2)); ``static_shape``: the static grasp optimum."""
    fig, ax = new_figure(1, 1, figsize=(6, 6))
    poly = np.asarray(outline)
    ax.fill(poly[:, 0], poly[:, 1], color="0.85", edgecolor="0.3", lw=1.0, label="object")
    if static_shape is not None:
        q = np.asarray(static_shape)
        ax.plot(q[:, 0], q[:, 1], "k--", lw=1.0, label="static optimum")
    for i, (name, q) in enumerate(shapes.items()):
        q = np.asarray(q)
        ax.plot(q[:, 0], q[:, 1], lw=1.6, color=f"C{i}", label=f"{name} at T")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig
