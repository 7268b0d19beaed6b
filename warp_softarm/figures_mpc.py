"""The figure of ``softarm mpc``: tracking error |q(1,t) - q*(t)| and control effort int u^2 ds
against t, closed loop (solid) and open-loop optimum (dashed), one colour per scenario, as a
``matplotlib.figure.Figure`` (no pyplot; see :mod:`warp_softarm.figures`)."""

from __future__ import annotations

import numpy as np

from warp_softarm.figures import new_figure

#: scenarios drawn (one colour each); the rest are in arrays.npz
MAX_SCENARIOS = 8


def plot_mpc(t, error_closed, error_open, effort_closed, effort_open, *, labels=None):
    """Two panels; every array is batch-first (B, F)."""
    t = np.asarray(t)
    fig, axes = new_figure(1, 2, figsize=(12, 4.5), sharex=True)
    B = min(np.shape(error_closed)[0], MAX_SCENARIOS)
    for b in range(B):
        name = labels[b] if labels else f"scenario {b}"
        for ax, closed, opened in ((axes[0], error_closed, error_open), (axes[1], effort_closed, effort_open)):
            ax.plot(t, np.asarray(closed)[b], color=f"C{b}", lw=1.3, label=f"{name}, MPC")
            ax.plot(t, np.asarray(opened)[b], color=f"C{b}", lw=1.0, ls="--", label=f"{name}, open loop")
    axes[0].set_title(r"tracking error $|q(1,t)-q^*(t)|$")
    axes[0].set_yscale("log")
    axes[1].set_title(r"control effort $\int u^2\,ds$")
    for ax in axes:
        ax.set_xlabel("t")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return fig
