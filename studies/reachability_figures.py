"""Figures of a reachability map from its store: ``matplotlib.figure.Figure``s (no pyplot, no backend
chosen; :mod:`warp_softarm.figures`), written by :func:`write_figures`."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _image(data, item, grid, key):
    from .reachability import grid_index

    img = np.full((grid, grid), np.nan)
    sel = (data["deactivation"] == item) & data["finished"]
    row, col = grid_index(data["target"][sel], grid)
    img[row, col] = np.asarray(data[key][sel], dtype=np.float64)
    return img


#: Legend of the maps' circle: the bound it draws (no target beyond the arm's length is reachable).
REACH_LIMIT_LABEL = "|q*| = 1: arm length"


def _decorate(ax):
    t = np.linspace(0, 2 * np.pi, 256)
    ax.plot(np.cos(t), np.sin(t), color="0.5", lw=0.6, label=REACH_LIMIT_LABEL)
    ax.plot([0, 0], [0, -1], color="0.3", lw=1.0, ls=":", label="arm at rest")
    ax.plot(0, 0, "k^", ms=5, label="base")
    ax.legend(loc="upper right", fontsize=6, framealpha=0.8)
    ax.set_xlim(-1.02, 1.02)
    ax.set_ylim(-1.02, 1.02)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")


def write_figures(data: dict, sets: list[str], grid: int, fig_dir: Path) -> list[Path]:
    """A heat map of log10(optimal cost) per set, and a comparison of the reached regions.

    ``data``: the map's columns from the store (:func:`studies.reachability.map_columns`).
    """
    fig_dir = Path(fig_dir)
    fig_dir.mkdir(parents=True, exist_ok=True)
    costs = [_image(data, item, grid, "cost") for item in sets]
    finite = np.concatenate([c[np.isfinite(c) & (c > 0)] for c in costs]) if costs else np.array([1.0])
    vmin, vmax = (np.log10(finite.min()), np.log10(finite.max())) if finite.size else (0, 1)
    from warp_softarm.figures import save_figure

    from .reachability import set_label

    paths = []
    for item in sets:
        name = f"reachability_{set_label(item).replace('=', '_').replace(':', '-').replace(',', '_')}.png"
        paths.append(save_figure(heatmap_figure(data, item, grid, vmin, vmax), fig_dir / name))
    paths.append(save_figure(comparison_figure(data, sets, grid), fig_dir / "reachability_comparison.png", dpi=110))
    return paths


def heatmap_figure(data, item, grid, vmin, vmax):
    """log10 of the optimal cost over the targets of one set, the reached region outlined."""
    from warp_softarm.figures import new_figure

    from .reachability import set_label

    extent = (-1, 1, -1, 1)
    cost = _image(data, item, grid, "cost")
    reached = _image(data, item, grid, "reached")
    fig, ax = new_figure(figsize=(5.4, 4.6), layout="constrained")
    im = ax.imshow(np.log10(np.where(cost > 0, cost, np.nan)), origin="lower", extent=extent, cmap="viridis",
                   vmin=vmin, vmax=vmax, interpolation="nearest")
    if np.nanmax(np.nan_to_num(reached, nan=0)) > 0 and np.nanmin(np.nan_to_num(reached, nan=1)) < 1:
        axis = -1 + (np.arange(grid) + 0.5) * 2 / grid
        ax.contour(axis, axis, np.nan_to_num(reached, nan=0.0), levels=[0.5], colors="w", linewidths=0.8)
    _decorate(ax)
    frac = np.nanmean(reached) if np.isfinite(reached).any() else float("nan")
    ax.set_title(f"{set_label(item)}: log10 optimal cost (reached {100 * frac:.1f}% of targets)", fontsize=9)
    fig.colorbar(im, ax=ax, label="log10 J")
    return fig


def comparison_figure(data, sets, grid):
    """The reached region of each set against the first set's, and the reached fractions."""
    from matplotlib.colors import ListedColormap

    from warp_softarm.figures import new_figure

    from .reachability import set_label

    extent = (-1, 1, -1, 1)
    base = np.nan_to_num(_image(data, sets[0], grid, "reached"), nan=0.0) > 0.5
    n = len(sets)
    fig, axes = new_figure(1, n + 1, figsize=(3.2 * (n + 1), 3.4), layout="constrained", squeeze=False)
    cmap = ListedColormap(["#f0f0f0", "#2c7fb8", "#d7301f"])
    fractions = []
    for ax, item in zip(axes[0], sets):
        img = _image(data, item, grid, "reached")
        r = np.nan_to_num(img, nan=0.0) > 0.5
        code = np.where(r, 1, np.where(base, 2, 0)).astype(float)
        code[~np.isfinite(img) & ~base] = np.nan
        ax.imshow(code, origin="lower", extent=extent, cmap=cmap, vmin=0, vmax=2, interpolation="nearest")
        _decorate(ax)
        lost = int((base & ~r).sum())
        fractions.append(float(r.sum()) / max(1, int(np.isfinite(img).sum())))
        ax.set_title(f"{set_label(item)}: reached (blue), lost vs {set_label(sets[0])} (red: {lost})", fontsize=8)
    ax = axes[0][n]
    ax.bar(range(n), [100 * f for f in fractions], color="#2c7fb8")
    ax.set_xticks(range(n), [set_label(s) for s in sets], rotation=30, fontsize=8)
    ax.set_ylabel("targets reached (%)")
    ax.set_title("reached fraction", fontsize=9)
    return fig
