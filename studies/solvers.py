"""Solver adapters: how a shard's instances become one batched call of a warp_softarm solver.

Each adapter names the inputs it accepts, which of them may vary inside one batch
(``per_row``; every other input is shared by the whole shard, so the arm parameters are built
once per shard and passed with leading dimension 1), validates an instance (bad inputs raise
:class:`InputError` naming ``study.<input>``), and solves a shard into a dict of arrays with
one row per instance. Adapters hold no physics: they build :class:`ArmParams` and call the
solver modules.

Inputs shared by the arm-parameter adapters:
    deactivation: a reach preset name (``paper-test1`` .. ``paper-test4``: its deactivation
        set, control points, curvature bound and N) or a deactivation set ``"0.35:0.65,0.8"``
        / ``[[a, b], s]`` on the paper's arm (Test 1 otherwise).
    nodes: N, overriding the preset's (null: the preset's own N; Test 4 uses 48).
    eps_scale, mu_scale, omega_scale: factors multiplying the sampled profiles.
    curvature_bound: override of the preset's |u| <= 1 bound.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from warp_softarm.errors import InputError

ARM_INPUTS = ("deactivation", "nodes", "eps_scale", "mu_scale", "omega_scale", "curvature_bound")


def _number(row: dict, key: str, *, positive=False, minimum=None, integer=False):
    v = row.get(key)
    if v is None:
        return
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise InputError(f"study.{key}", v, "expected a number")
    if integer and int(v) != v:
        raise InputError(f"study.{key}", v, "expected an integer")
    if positive and not v > 0:
        raise InputError(f"study.{key}", v, "must be > 0")
    if minimum is not None and v < minimum:
        raise InputError(f"study.{key}", v, f"must be >= {minimum}")


_ARM_VALID: set = set()


def _validate_arm(row: dict) -> None:
    key = repr([row.get(k) for k in ARM_INPUTS])
    if key in _ARM_VALID:  # a study repeats the same arm over many targets: check it once
        return
    _check_arm(row)
    _ARM_VALID.add(key)


def _check_arm(row: dict) -> None:
    from warp_softarm.params import MAX_NODES, MIN_NODES, parse_deactivation
    from warp_softarm.presets import REACH_PRESETS

    d = row.get("deactivation")
    if d is None:
        pass
    elif isinstance(d, str) and d.startswith("paper-"):
        if d not in REACH_PRESETS:
            raise InputError("study.deactivation", d, f"unknown reach preset (known: {', '.join(REACH_PRESETS)})")
    else:
        parse_deactivation(d, field="study.deactivation")
    _number(row, "nodes", integer=True, minimum=MIN_NODES)
    if row.get("nodes") is not None and row["nodes"] > MAX_NODES:
        raise InputError("study.nodes", row["nodes"], f"must be <= {MAX_NODES}")
    for key in ("eps_scale", "mu_scale", "omega_scale"):
        _number(row, key, positive=True)
    cb = row.get("curvature_bound")
    if cb is not None and not isinstance(cb, bool):
        raise InputError("study.curvature_bound", cb, "expected true or false")


def build_params(row: dict, base: dict | None = None):
    """ArmParams of one instance's arm inputs (see the module docstring).

    ``base`` is the preset dict used when ``deactivation`` is not a preset name (default
    paper-test1); a grasp study passes its grasp preset.
    """
    import warnings

    from warp_softarm.presets import get_preset, params_from_preset

    d = row.get("deactivation")
    if isinstance(d, str) and d.startswith("paper-"):
        preset = get_preset(d, field="study.deactivation")
    else:
        preset = dict(base) if base is not None else get_preset("paper-test1")
        if d is not None:
            preset["deactivate"] = d
    if row.get("curvature_bound") is not None:
        preset["curvature_bound"] = bool(row["curvature_bound"])
    with warnings.catch_warnings():  # off-grid control points are snapped; the study records N
        warnings.simplefilter("ignore")
        params = params_from_preset(preset, nodes=row.get("nodes"))
    changes = {}
    for name in ("eps", "mu", "omega"):
        scale = row.get(f"{name}_scale")
        if scale is not None and scale != 1:
            changes[name] = getattr(params, name) * float(scale)
    return params.with_profiles(**changes) if changes else params


def _validate_target(row: dict, *, required: bool) -> None:
    t = row.get("target")
    if t is None:
        if required:
            raise InputError("study.target", None, "every instance needs a target (x, y)")
        return
    if not (isinstance(t, list) and len(t) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                         for x in t)):
        raise InputError("study.target", t, "expected a pair (x, y)")


@dataclasses.dataclass(frozen=True)
class SolverAdapter:
    """How a study calls one solver.

    Attributes:
        name: registry key.
        inputs: input names an instance may set.
        per_row: inputs that may differ inside one batch.
        version: bumped when the adapter's outputs change (part of the inputs hash).
        validate: raises InputError for a bad instance.
        solve: (rows, *, seed, device) -> dict of arrays, one row per instance.
    """

    name: str
    inputs: tuple
    per_row: tuple
    version: str
    validate: Callable
    solve: Callable


# -- reach: static optimal reachability (warp_softarm.statics) --------------------------------
REACH_INPUTS = ARM_INPUTS + ("target", "tau", "n_starts", "tol", "max_iterations", "tolerance")
REACH_DEFAULTS = {"tau": 1e-4, "n_starts": 4, "tol": 1e-6, "max_iterations": 200, "tolerance": 1e-2}


def _validate_reach(row: dict) -> None:
    _validate_arm(row)
    _validate_target(row, required=True)
    _number(row, "tau", positive=True)
    _number(row, "tol", positive=True)
    _number(row, "tolerance", positive=True)
    _number(row, "n_starts", integer=True, minimum=1)
    _number(row, "max_iterations", integer=True, minimum=1)


def solve_reach_shard(rows: list[dict], *, seed: int, device: str) -> dict[str, np.ndarray]:
    """One batched :func:`warp_softarm.statics.solve_reach` call for a shard."""
    from warp_softarm.statics import solve_reach

    first = {**REACH_DEFAULTS, **{k: v for k, v in rows[0].items() if v is not None}}
    params = build_params(first)
    targets = np.asarray([r["target"] for r in rows], dtype=np.float64)
    sol = solve_reach(params, targets, tau=float(first["tau"]), n_starts=int(first["n_starts"]), seed=int(seed),
                      tol=float(first["tol"]), max_iterations=int(first["max_iterations"]), device=device)
    out = {name: np.asarray(getattr(sol, name)) for name in
           ("tip", "cost", "control_cost", "distance_cost", "reach_error", "kkt_residual", "converged",
            "iterations", "u", "kappa")}
    out["converged"] = out["converged"].astype(bool)
    out["iterations"] = out["iterations"].astype(np.int64)
    out["reached"] = out["reach_error"] <= float(first["tolerance"])
    out["resolved_nodes"] = np.full(len(rows), params.nodes, dtype=np.int64)
    return out


# -- equilibrium: the static shape under given controls (warp_softarm.equilibrium) -------------
EQUILIBRIUM_INPUTS = ARM_INPUTS + ("control", "target")


def _validate_equilibrium(row: dict) -> None:
    from warp_softarm.expressions import parse_expression

    _validate_arm(row)
    _validate_target(row, required=False)
    c = row.get("control")
    if c is None:
        raise InputError("study.control", None, "every instance needs a control u(s) (expression or number)")
    if isinstance(c, bool) or not isinstance(c, (str, int, float)):
        raise InputError("study.control", c, "expected an expression in s or a number")
    parse_expression(c, "study.control", variables=("s",))


def solve_equilibrium_shard(rows: list[dict], *, seed: int, device: str) -> dict[str, np.ndarray]:
    """Equilibrium shapes of a shard's controls (NumPy reference, CONVENTIONS section 1)."""
    from warp_softarm.equilibrium import equilibrium_shape, equilibrium_turning_angles, signed_curvature
    from warp_softarm.expressions import parse_expression

    params = build_params(rows[0])
    u = np.stack([np.broadcast_to(parse_expression(r["control"], "study.control", variables=("s",))
                                  .evaluate(params.s), params.s.shape) for r in rows]).astype(np.float64)
    if params.curvature_bound:
        u = np.clip(u, -1.0, 1.0)
    q = equilibrium_shape(params, u)
    kappa = signed_curvature(equilibrium_turning_angles(params, u), params.link_length)
    tip = q[:, -1, :]
    targets = np.asarray([r["target"] if r.get("target") is not None else [np.nan, np.nan] for r in rows])
    return {"tip": tip, "u": u, "kappa": kappa,
            "reach_error": np.linalg.norm(tip - targets, axis=-1),
            "control_cost": 0.5 * (u**2) @ params.control_weights,
            "max_abs_kappa": np.max(np.abs(kappa), axis=-1),
            "resolved_nodes": np.full(len(rows), params.nodes, dtype=np.int64)}


# -- grasp: static optimal grasping (warp_softarm.grasping) ------------------------------------
GRASP_INPUTS = ARM_INPUTS + ("preset", "object", "grasp_weight", "tau", "n_starts", "tol", "max_iterations")
GRASP_DEFAULTS = {"preset": "paper-test5", "tau": 1e-4, "n_starts": 8, "tol": 1e-6, "max_iterations": 300}


def _grasp_inputs(row: dict) -> tuple[dict, dict]:
    from warp_softarm.presets import GRASP_PRESETS, get_preset

    merged = {**GRASP_DEFAULTS, **{k: v for k, v in row.items() if v is not None}}
    if merged["preset"] not in GRASP_PRESETS:
        raise InputError("study.preset", merged["preset"], f"unknown grasp preset (known: {', '.join(GRASP_PRESETS)})")
    preset = get_preset(merged["preset"])
    merged.setdefault("object", preset["object"])
    merged.setdefault("grasp_weight", preset["grasp_weight"])
    return merged, preset


def _validate_grasp(row: dict) -> None:
    from warp_softarm.grasping import GraspWeight, object_from_spec

    merged, _ = _grasp_inputs(row)
    _validate_arm(row)
    object_from_spec(merged["object"], field="study.object")
    w = merged["grasp_weight"]
    if not isinstance(w, dict) or set(w) - {"intervals", "points"}:
        raise InputError("study.grasp_weight", w, "expected {intervals: [[a, b], ...], points: [s, ...]}")
    GraspWeight(tuple(tuple(x) for x in w.get("intervals", ())), tuple(w.get("points", ())))
    _number(row, "tau", positive=True)
    _number(row, "tol", positive=True)
    _number(row, "n_starts", integer=True, minimum=1)
    _number(row, "max_iterations", integer=True, minimum=1)


def solve_grasp_shard(rows: list[dict], *, seed: int, device: str) -> dict[str, np.ndarray]:
    """One batched :func:`warp_softarm.grasping.solve_grasp` call for a shard."""
    import warnings

    from warp_softarm.grasping import GraspWeight, object_from_spec, solve_grasp

    first, preset = _grasp_inputs(rows[0])
    params = build_params(first, base=preset)
    objects, weights = [], []
    for r in rows:
        m, _ = _grasp_inputs(r)
        objects.append(object_from_spec(m["object"], field="study.object"))
        w = m["grasp_weight"]
        weights.append(GraspWeight(tuple(tuple(x) for x in w.get("intervals", ())), tuple(w.get("points", ()))))
    with warnings.catch_warnings():  # off-grid weight points snap to joints (the study records N)
        warnings.simplefilter("ignore")
        sol = solve_grasp(params, objects, weights, tau=float(first["tau"]), n_starts=int(first["n_starts"]),
                          seed=int(seed), tol=float(first["tol"]), max_iterations=int(first["max_iterations"]),
                          device=device)
    out = {name: np.asarray(getattr(sol, name)) for name in
           ("tip", "cost", "control_cost", "distance_cost", "reach_error", "min_signed_distance", "kkt_residual",
            "converged", "iterations", "u", "kappa")}
    out["converged"] = out["converged"].astype(bool)
    out["iterations"] = out["iterations"].astype(np.int64)
    out["max_abs_kappa"] = np.max(np.abs(out["kappa"]), axis=-1)
    out["resolved_nodes"] = np.full(len(rows), params.nodes, dtype=np.int64)
    return out


SOLVERS: dict[str, SolverAdapter] = {
    "grasp": SolverAdapter("grasp", GRASP_INPUTS, ("object", "grasp_weight"), "1", _validate_grasp,
                           solve_grasp_shard),
    "reach": SolverAdapter("reach", REACH_INPUTS, ("target",), "1", _validate_reach, solve_reach_shard),
    "equilibrium": SolverAdapter("equilibrium", EQUILIBRIUM_INPUTS, ("control", "target"), "1",
                                 _validate_equilibrium, solve_equilibrium_shard),
}


def get_solver(name: str) -> SolverAdapter:
    if name not in SOLVERS:
        raise InputError("study.solver", name, f"unknown solver (known: {', '.join(SOLVERS)})")
    return SOLVERS[name]
