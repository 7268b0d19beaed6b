"""Figures of the static problems (paper Figs. stationary1-square2): shape q(s) and curvature.

Both return a ``matplotlib.figure.Figure`` (no pyplot, no backend chosen; see
:mod:`warp_softarm.figures`), which the CLI saves with ``save_figure``.
Uncontrolled links (mu = 0 at both ends) are drawn hollow/light, as the paper draws them white.
"""

from __future__ import annotations

import numpy as np

from warp_softarm.figures import new_figure


def plot_shape(q: np.ndarray, controlled: np.ndarray, *, target=None, outline=None, title: str = ""):
    """q(s) (N+1, 2) with controlled links dark, uncontrolled links light; target point or object."""
    fig, ax = new_figure(figsize=(5, 5))
    seg_on = controlled[:-1] | controlled[1:]
    for j in range(len(q) - 1):
        style = dict(color="tab:blue", lw=4, solid_capstyle="round") if seg_on[j] else \
            dict(color="lightgray", lw=4, solid_capstyle="round")
        ax.plot(q[j:j + 2, 0], q[j:j + 2, 1], **style)
    ax.plot(q[:, 0], q[:, 1], "k.", ms=3)
    ax.plot([0], [0], "ks", ms=6)
    if outline is not None:
        ax.fill(outline[:, 0], outline[:, 1], color="tab:orange", alpha=0.35, lw=1.5, ec="tab:orange")
    if target is not None:
        ax.plot([target[0]], [target[1]], "r*", ms=12, label="target")
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(title or "q(s) (gray: uncontrolled)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


#: Legend of the curvature figure's bound curves: what they are (see :func:`plot_curvature`).
BOUND_LABEL = r"$\pm\bar\omega = \pm\mu\omega/(\mu+\varepsilon)$: $\kappa$ at $|u| = 1$"


def plot_curvature(s: np.ndarray, kappa: np.ndarray, omega_bar: np.ndarray, controlled: np.ndarray, *,
                   title: str = ""):
    """kappa(s) (bold) with the bounds +-omega_bar (thin); uncontrolled joints shaded.

    The bound curves are omega_bar = mu omega / (mu + eps): the equilibrium curvature at |u| = 1
    (kappa = omega_bar u), the static problem's curvature constraint |q_ss| <= omega_bar, as the
    paper's Figs. stationary1-4 draw it. It is not the maximal curvature omega (4 pi (1 + s^2),
    12.6 at s = 0, where omega_bar = 11.4 for mu = 10 eps); the legend says so (:data:`BOUND_LABEL`).
    """
    fig, ax = new_figure(figsize=(6, 3.5))
    ax.plot(s, omega_bar, "k-", lw=0.8, label=BOUND_LABEL)
    ax.plot(s, -omega_bar, "k-", lw=0.8)
    ax.plot(s, kappa, "-", color="tab:blue", lw=2.2, label=r"$\kappa(s)$")
    off = ~controlled
    if off.any():
        ax.fill_between(s, -np.max(omega_bar) - 1, np.max(omega_bar) + 1, where=off, color="lightgray", alpha=0.5,
                        step="mid", label="uncontrolled")
    ax.set_xlabel("s")
    ax.set_ylabel("signed curvature")
    ax.set_title(title or "kappa(s)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig
