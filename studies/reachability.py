"""Reachability maps: static optimal reach over a grid of targets x deactivation sets.

For every target of a G x G grid over the square [-1, 1]^2 (cell centres; by default only the
cells inside the disc of radius 1 around the base, which holds every tip position of an arm
of length 1) and every deactivation set (default: the paper's Tests 1-4), the study solves
the static optimal reach problem (paper eq. js, :func:`warp_softarm.statics.reach.solve_reach`) and
records the optimal cost J, the control energy 1/2 int u^2, the reach error |q(1) - q*| and
whether the target is reached within ``tolerance``. The per-set summary counts the reached
area; figures show a heat map per set and where the uncontrolled regions cost reachability.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from warp_softarm.errors import InputError

from .core import Factor, GridAxis, Product, Study
from .execution import run_study
from .store import StudyStore, export_csv, read_columns

PAPER_SETS = ("paper-test1", "paper-test2", "paper-test3", "paper-test4")
REGIONS = ("disc", "square")
DEFAULT_SHARD_SIZE = 512
MAX_GRID = 2000
#: Arm length 1: every tip position lies in the closed unit disc around the base.
REACH_RADIUS = 1.0


def grid_axis(grid: int) -> np.ndarray:
    """Cell centres of a G-cell axis over [-1, 1], shape (G,)."""
    h = 2.0 / grid
    return -1.0 + h * (np.arange(grid) + 0.5)


def grid_targets(grid: int, *, region: str = "disc") -> np.ndarray:
    """Targets of the map, (n, 2), row-major over (y, x); ``disc`` keeps |target| <= 1."""
    if isinstance(grid, bool) or not isinstance(grid, (int, np.integer)) or not 2 <= grid <= MAX_GRID:
        raise InputError("grid", grid, f"expected an integer in [2, {MAX_GRID}]")
    if region not in REGIONS:
        raise InputError("region", region, f"expected one of {', '.join(REGIONS)}")
    axis = grid_axis(grid)
    x, y = np.meshgrid(axis, axis)
    pts = np.stack([x.ravel(), y.ravel()], axis=-1)
    if region == "disc":
        pts = pts[np.hypot(pts[:, 0], pts[:, 1]) <= REACH_RADIUS]
    return pts


def grid_index(targets: np.ndarray, grid: int) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of each target in the G x G image (row = y index)."""
    h = 2.0 / grid
    col = np.rint((targets[:, 0] + 1.0) / h - 0.5).astype(int)
    row = np.rint((targets[:, 1] + 1.0) / h - 0.5).astype(int)
    return row, col


def parse_sets(text, field: str = "deactivation_sets") -> list[str]:
    """``paper`` (Tests 1-4) or ``;``-separated items: reach preset names or sets like ``0.35:0.65,0.8``."""
    from warp_softarm.model.params import parse_deactivation
    from warp_softarm.model.presets import REACH_PRESETS

    if isinstance(text, (list, tuple)):
        items = [str(x) for x in text]
    else:
        text = str(text).strip()
        items = list(PAPER_SETS) if text == "paper" else [x.strip() for x in text.split(";")]
    if not items or any(not x for x in items):
        raise InputError(field, text, "expected 'paper' or ';'-separated preset names / sets like 0.35:0.65")
    for item in items:
        if item.startswith("paper-"):
            if item not in REACH_PRESETS:
                raise InputError(field, item, f"unknown reach preset (known: {', '.join(REACH_PRESETS)})")
        else:
            parse_deactivation(item, field=field)
    if len(set(items)) != len(items):
        raise InputError(field, text, "a set appears twice")
    return items


def set_label(item: str) -> str:
    """Short label: ``paper-test2`` -> ``test2``; a set ``0.35:0.65`` -> ``I=0.35:0.65``."""
    return item[len("paper-"):] if item.startswith("paper-") else f"I={item}"


def _positive(value, field):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
        raise InputError(field, value, "expected a number > 0")
    return float(value)


def reachability_study(*, grid: int = 100, nodes: int | None = None, deactivation_sets="paper", tau: float = 1e-4,
                       tolerance: float = 1e-2, n_starts: int = 4, seed: int = 0, region: str = "disc",
                       shard_size: int = DEFAULT_SHARD_SIZE, tol: float = 1e-6,
                       max_iterations: int = 200, discretization: str | None = None) -> Study:
    """The reachability-map study (targets x deactivation sets), ready for :func:`run_study`.

    Args:
        grid: G, cells per axis over [-1, 1].
        nodes: N for every set (None: each preset's own, 50; Test 4 uses 48).
        deactivation_sets: ``paper`` or a list / ``;``-string of presets or deactivation sets.
        tau: target penalty of the reach cost.
        tolerance: a target counts as reached when |q(1) - q*| <= tolerance (arm length 1).
        n_starts, seed, tol, max_iterations: passed to the solver.
        region: ``disc`` (targets with |q*| <= 1) or ``square`` (all G^2 cells).
        shard_size: targets per solver call.
        discretization: "consistent" or "paper" (None: the library default).
    """
    targets = grid_targets(grid, region=region)
    sets = parse_sets(deactivation_sets)
    fixed = {"tau": _positive(tau, "tau"), "tolerance": _positive(tolerance, "tolerance"),
             "tol": _positive(tol, "tol"), "n_starts": n_starts, "max_iterations": max_iterations}
    if nodes is not None:
        fixed["nodes"] = nodes
    from warp_softarm.model.params import DEFAULT_DISCRETIZATION, check_discretization

    fixed["discretization"] = check_discretization(discretization or DEFAULT_DISCRETIZATION, "discretization")
    for key in ("n_starts", "max_iterations"):
        v = fixed[key]
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(key, v, "expected an integer >= 1")
    if nodes is not None:
        from warp_softarm.model.params import MAX_NODES, MIN_NODES

        if isinstance(nodes, bool) or not isinstance(nodes, (int, np.integer)) or not MIN_NODES <= nodes <= 2000:
            raise InputError("nodes", nodes, f"expected an integer in [{MIN_NODES}, 2000] (library max {MAX_NODES})")
    factors = Product(Factor("deactivation", sets, labels=[set_label(s) for s in sets]),
                      Factor("target", targets.tolist()))
    study = Study("reachability-map", "reach", factors, fixed=fixed, shard_size=shard_size, seed=seed,
                  layout=map_layout(grid, sets))
    study.grid = int(grid)  # for figures; not an input (the targets are)
    study.region = region
    return study


def map_layout(grid: int, sets: list[str]) -> tuple[GridAxis, ...]:
    """The map's dataset dimensions (deactivation, y, x): the sets, and the G cell centres of
    each axis (``open_study`` gives NaN at the cells outside the disc)."""
    axis = grid_axis(grid).tolist()
    return (GridAxis("deactivation", "deactivation", sets, "deactivation set"),
            GridAxis("y", "target_y", axis, "target y"), GridAxis("x", "target_x", axis, "target x"))


#: The store arrays the summary, the figures, the recording and ``softarm paper`` read.
MAP_COLUMNS = ("deactivation", "target_x", "target_y", "cost", "control_cost", "reach_error", "reached",
               "converged", "resolved_nodes")


def map_columns(out_dir) -> dict[str, np.ndarray]:
    """A reachability map's columns from its store (NumPy, instance order): :data:`MAP_COLUMNS`,
    ``target`` (n, 2) and ``finished`` (rows of unfinished shards hold NaN / -1 / False)."""
    data = read_columns(out_dir, MAP_COLUMNS)
    data["target"] = np.stack([data["target_x"], data["target_y"]], axis=-1)
    return data


def summarize(data: dict[str, np.ndarray], sets: list[str], grid: int) -> dict:
    """Per-set statistics: targets, reached count and fraction, reached area, cost statistics."""
    cell_area = (2.0 / grid) ** 2
    out = {}
    for item in sets:
        sel = (data["deactivation"] == item) & data["finished"]
        reached = data["reached"][sel]
        cost = data["cost"][sel]
        ok = reached.astype(bool)
        out[set_label(item)] = {
            "deactivation": item,
            "targets": int(sel.sum()),
            "reached": int(ok.sum()),
            "reached_fraction": float(ok.mean()) if ok.size else None,
            "reached_area": float(ok.sum() * cell_area),
            "converged_fraction": float(data["converged"][sel].mean()) if ok.size else None,
            "median_cost": float(np.nanmedian(cost)) if ok.size else None,
            "median_cost_reached": float(np.nanmedian(cost[ok])) if ok.any() else None,
            "median_control_cost_reached": float(np.nanmedian(data["control_cost"][sel][ok])) if ok.any() else None,
            "max_reach_error_reached": float(np.nanmax(data["reach_error"][sel][ok])) if ok.any() else None,
            "nodes": int(data["resolved_nodes"][sel][0]) if ok.size else None,
        }
    return out


def run_reachability_map(out_dir, *, grid: int = 100, nodes: int | None = None, deactivation_sets="paper",
                         tau: float = 1e-4, tolerance: float = 1e-2, n_starts: int = 4, seed: int = 0,
                         region: str = "disc", shard_size: int = DEFAULT_SHARD_SIZE, workers: int | None = None,
                         executor: str | None = None,
                         scheduler: str | None = None, device: str = "cpu", progress: bool = True,
                         figures: bool = True, recording: bool = True, csv: bool = False,
                         discretization: str | None = None) -> tuple[dict, dict]:
    """Run (or resume) a reachability map into ``out_dir``; returns (result dict, the map's columns).

    The results are the store ``out_dir/study.zarr`` (:func:`studies.open_study`); ``csv``
    also exports dataset.csv. The caller writes result.json (the CLI does it).
    ``result["failure"]`` is set when shards failed (the others are kept; rerun to retry them).
    """
    out_dir = Path(out_dir)
    study = reachability_study(grid=grid, nodes=nodes, deactivation_sets=deactivation_sets, tau=tau,
                               tolerance=tolerance, n_starts=n_starts, seed=seed, region=region,
                               shard_size=shard_size, discretization=discretization)
    sets = list(study.factors.parts[0].values)
    store = StudyStore(out_dir, study)
    report, shards = run_study(study, store, workers=workers, executor=executor, scheduler=scheduler, device=device,
                               progress=progress, attrs={"grid": int(grid), "region": region})
    data = map_columns(out_dir)
    result = {
        "study": study.name,
        "discretization": study.fixed["discretization"],
        "inputs": {"grid": grid, "nodes": nodes, "deactivation_sets": sets, "tau": tau, "tolerance": tolerance,
                   "n_starts": n_starts, "seed": seed, "region": region, "shard_size": shard_size,
                   "device": device},
        "inputs_hash": store.inputs_hash,
        "n_instances": len(study),
        "targets_per_set": len(study) // len(sets),
        "execution": report.as_dict(),
        "compute_seconds": report.shard_seconds,
        "sets": summarize(data, sets, grid),
        "files": {"dataset": "study.zarr", "table": "dataset.csv" if csv else None},
    }
    if report.failed:
        result["failure"] = (f"{len(report.failed)} of {report.n_shards} shards failed: {sorted(report.failed)}; "
                             "the others are kept; run it again into the same folder to retry them")
    if figures:
        from .reachability_figures import write_figures

        result["figures"] = [str(p.relative_to(out_dir)) for p in write_figures(data, sets, grid, out_dir / "figures")]
    if csv:
        export_csv(out_dir, out_dir / "dataset.csv")
    if recording:
        result["recording"] = str(record_map(data, sets, grid, out_dir / "reachability.rrd").relative_to(out_dir))
    return result, data


def record_map(data: dict[str, np.ndarray], sets: list[str], grid: int, path: Path) -> Path:
    """A Rerun recording of the maps: maps/<set>/targets coloured by log10(cost), reached marks."""
    from warp_softarm.recording import RerunRecorder

    with RerunRecorder(path, application_id="warp_softarm-reachability-map") as rec:
        for item in sets:
            sel = (data["deactivation"] == item) & data["finished"]
            rec.log_map(set_label(item), targets=data["target"][sel], values=data["cost"][sel],
                        reached=data["reached"][sel], cell_size=2.0 / grid)
    return Path(path)
