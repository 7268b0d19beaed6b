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
    discretization: "consistent" (default) or "paper" (docs/model.md).

Solvers: ``reach`` (statics.solve_reach), ``grasp`` (grasping.solve_grasp), ``equilibrium``
(the static shape under a control) and ``simulate`` (integrator.simulate: controls u(s, t),
targets, initial shapes per row; T, dt, tau, precision, substeps and the dynamic profile
scalings rho/nu/beta/gamma_scale per batch). See docs/studies.md for every input and output.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from warp_softarm.errors import InputError

ARM_INPUTS = ("deactivation", "nodes", "eps_scale", "mu_scale", "omega_scale", "curvature_bound", "discretization")
#: Profiles only the dynamics read (density, internal viscosity, friction); ``simulate`` scales them too.
DYNAMIC_SCALES = ("rho", "nu", "beta", "gamma")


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
    from warp_softarm.model.params import MAX_NODES, MIN_NODES, parse_deactivation
    from warp_softarm.model.presets import REACH_PRESETS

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
    if row.get("discretization") is not None:
        from warp_softarm.model.params import check_discretization

        check_discretization(row["discretization"], "study.discretization")


def build_params(row: dict, base: dict | None = None):
    """ArmParams of one instance's arm inputs (see the module docstring).

    ``base`` is the preset dict used when ``deactivation`` is not a preset name (default
    paper-test1); a grasp study passes its grasp preset.
    """
    import warnings

    from warp_softarm.model.presets import get_preset, params_from_preset

    d = row.get("deactivation")
    if isinstance(d, str) and d.startswith("paper-"):
        preset = get_preset(d, field="study.deactivation")
    else:
        preset = dict(base) if base is not None else get_preset("paper-test1")
        if d is not None:
            preset["deactivate"] = d
    if row.get("curvature_bound") is not None:
        preset["curvature_bound"] = bool(row["curvature_bound"])
    if row.get("discretization") is not None:
        preset["discretization"] = row["discretization"]
    with warnings.catch_warnings():  # off-grid control points are snapped; the study records N
        warnings.simplefilter("ignore")
        params = params_from_preset(preset, nodes=row.get("nodes"))
    factors = {}
    for name in ("eps", "mu", "omega") + DYNAMIC_SCALES:
        scale = row.get(f"{name}_scale")
        if scale is not None and scale != 1:
            factors[name] = float(scale)
    return params.rescaled(**factors) if factors else params


def _validate_target(row: dict, *, required: bool) -> None:
    t = row.get("target")
    if type(t) is list and len(t) == 2:  # the common case, checked cheaply (run per row)
        x, y = t
        if (type(x) is float or type(x) is int) and (type(y) is float or type(y) is int):
            return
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
        validate_row: optional check of the per-row inputs alone; with it, ``validate`` runs once
            per batch key (the first row of each group) and ``validate_row`` on every other row.
        warm: optional (device) -> None run once in each worker process before its first shard:
            imports the solver and loads its kernels (a tiny solve).
        outputs: (first row of a batch) -> the batch's output schema, ``{name: (dtype, dims)}``
            with dtype ``f8``, ``i8``, ``bool`` or ``str`` and dims ``((name, size), ...)`` after
            the instance axis (``xy``: a pair, stored as NAME_x / NAME_y; ``s``: per joint, N + 1).
            The study store is created from it before any shard runs; a shard whose arrays do
            not fit it fails.
    """

    name: str
    inputs: tuple
    per_row: tuple
    version: str
    validate: Callable
    solve: Callable
    validate_row: Callable | None = None
    warm: Callable | None = None
    outputs: Callable | None = None


F8, I8, BOOL = ("f8", ()), ("i8", ()), ("bool", ())
XY = ("f8", (("xy", 2),))


def _joints(params) -> tuple:
    return ("f8", (("s", params.nodes + 1),))


def _reach_outputs(row: dict) -> dict:
    joints = _joints(build_params({**REACH_DEFAULTS, **{k: v for k, v in row.items() if v is not None}}))
    return {"tip": XY, "cost": F8, "control_cost": F8, "distance_cost": F8, "reach_error": F8, "kkt_residual": F8,
            "converged": BOOL, "iterations": I8, "u": joints, "kappa": joints, "reached": BOOL, "resolved_nodes": I8}


def _equilibrium_outputs(row: dict) -> dict:
    joints = _joints(build_params(row))
    return {"tip": XY, "u": joints, "kappa": joints, "reach_error": F8, "control_cost": F8, "max_abs_kappa": F8,
            "resolved_nodes": I8}


def _grasp_outputs(row: dict) -> dict:
    first, preset = _grasp_inputs(row)
    joints = _joints(build_params(first, base=preset))
    return {"tip": XY, "cost": F8, "control_cost": F8, "distance_cost": F8, "reach_error": F8,
            "min_signed_distance": F8, "kkt_residual": F8, "converged": BOOL, "iterations": I8, "u": joints,
            "kappa": joints, "max_abs_kappa": F8, "resolved_nodes": I8}


def _simulate_outputs_schema(row: dict) -> dict:
    m = {**_simulate_defaults(), **{k: v for k, v in row.items() if v is not None}}
    out = {"tip_final": XY, "int_Jq": F8, "int_Ju": F8, "Jv_final": F8, "total_J": F8, "max_constraint_error": F8,
           "max_speed_final": F8, "settled": BOOL, "internal_substeps": I8}
    k = int(m["tip_samples"])
    if k:
        out["tip_t"] = ("f8", (("sample", k),))
        out["tip_trajectory"] = ("f8", (("sample", k), ("xy", 2)))
    out.update({"failed": BOOL, "error": ("str", ()), "resolved_nodes": I8})
    return out


# -- reach: static optimal reachability (warp_softarm.statics.reach) --------------------------------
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
    """One batched :func:`warp_softarm.statics.reach.solve_reach` call for a shard."""
    from warp_softarm.statics.reach import solve_reach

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


# -- equilibrium: the static shape under given controls (warp_softarm.model.equilibrium) -------------
EQUILIBRIUM_INPUTS = ARM_INPUTS + ("control", "target")


def _validate_equilibrium(row: dict) -> None:
    from warp_softarm.model.expressions import parse_expression

    _validate_arm(row)
    _validate_target(row, required=False)
    c = row.get("control")
    if c is None:
        raise InputError("study.control", None, "every instance needs a control u(s) (expression or number)")
    if isinstance(c, bool) or not isinstance(c, (str, int, float)):
        raise InputError("study.control", c, "expected an expression in s or a number")
    parse_expression(c, "study.control", variables=("s",))


def solve_equilibrium_shard(rows: list[dict], *, seed: int, device: str) -> dict[str, np.ndarray]:
    """Equilibrium shapes of a shard's controls (NumPy reference, docs/conventions.md section 1)."""
    from warp_softarm.model.equilibrium import equilibrium_shape, equilibrium_turning_angles, signed_curvature
    from warp_softarm.model.expressions import parse_expression

    params = build_params(rows[0])
    u = np.stack([np.broadcast_to(parse_expression(r["control"], "study.control", variables=("s",))
                                  .evaluate(params.s), params.s.shape) for r in rows]).astype(np.float64)
    if params.curvature_bound:
        u = np.clip(u, -1.0, 1.0)
    q = equilibrium_shape(params, u)
    kappa = signed_curvature(equilibrium_turning_angles(params, u), params.curvature_lengths)
    tip = q[:, -1, :]
    targets = np.asarray([r["target"] if r.get("target") is not None else [np.nan, np.nan] for r in rows])
    return {"tip": tip, "u": u, "kappa": kappa,
            "reach_error": np.linalg.norm(tip - targets, axis=-1),
            "control_cost": 0.5 * (u**2) @ params.control_weights,
            "max_abs_kappa": np.max(np.abs(kappa), axis=-1),
            "resolved_nodes": np.full(len(rows), params.nodes, dtype=np.int64)}


# -- grasp: static optimal grasping (warp_softarm.statics.grasp) ------------------------------------
GRASP_INPUTS = ARM_INPUTS + ("preset", "object", "grasp_weight", "tau", "n_starts", "tol", "max_iterations")
GRASP_DEFAULTS = {"preset": "paper-test5", "tau": 1e-4, "n_starts": 8, "tol": 1e-6, "max_iterations": 300}


def _grasp_inputs(row: dict) -> tuple[dict, dict]:
    from warp_softarm.model.presets import GRASP_PRESETS, get_preset

    merged = {**GRASP_DEFAULTS, **{k: v for k, v in row.items() if v is not None}}
    if merged["preset"] not in GRASP_PRESETS:
        raise InputError("study.preset", merged["preset"], f"unknown grasp preset (known: {', '.join(GRASP_PRESETS)})")
    preset = get_preset(merged["preset"])
    merged.setdefault("object", preset["object"])
    merged.setdefault("grasp_weight", preset["grasp_weight"])
    return merged, preset


def _validate_grasp(row: dict) -> None:
    from warp_softarm.statics.grasp import GraspWeight, object_from_spec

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
    """One batched :func:`warp_softarm.statics.grasp.solve_grasp` call for a shard."""
    import warnings

    from warp_softarm.statics.grasp import GraspWeight, object_from_spec, solve_grasp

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


# -- simulate: batched dynamics (warp_softarm.dynamics.integrator.simulate) ---------------------------
SIMULATE_INPUTS = ARM_INPUTS + tuple(f"{n}_scale" for n in DYNAMIC_SCALES) + ("control", "target", "initial_kappa", "T", "dt", "tau", "precision", "substeps",
                                "record_every", "settle_tol", "tip_samples")
SIMULATE_PER_ROW = ("control", "target", "initial_kappa")
#: Frames held in memory per simulate call (q and qdot, float64); a larger shard is run in chunks
#: (rows are independent of their batch, so the chunking does not change any row).
SIMULATE_CHUNK_BYTES = 256 * 2**20
#: At most this many diverging instances are split off one by one before the rest of the chunk is
#: run an instance at a time.
SIMULATE_MAX_SPLITS = 4


def _simulate_defaults() -> dict:
    from warp_softarm.model.presets import PAPER_TARGET, PAPER_TAU

    return {"T": 2.0, "dt": 1e-3, "tau": PAPER_TAU, "precision": "float64", "substeps": None, "record_every": 1,
            "settle_tol": 1e-3, "tip_samples": 0, "target": list(PAPER_TARGET)}


def _profile_spec(value, field: str, variables: tuple) -> None:
    """An expression (string), a number, or a list of numbers (one per joint, checked against N later)."""
    from warp_softarm.model.expressions import parse_expression

    if isinstance(value, list):
        if not value or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value):
            raise InputError(field, value, "expected an expression, a number or a list of N+1 numbers")
        return
    if isinstance(value, bool) or not isinstance(value, (str, int, float)):
        raise InputError(field, value, "expected an expression, a number or a list of N+1 numbers")
    parse_expression(value, field, variables=variables)


def _validate_simulate(row: dict) -> None:
    _validate_arm(row)
    _validate_target(row, required=False)
    if row.get("control") is None:
        raise InputError("study.control", None, "every instance needs a control u(s, t) (expression, number or "
                                                "list of N+1 numbers)")
    _profile_spec(row["control"], "study.control", ("s", "t"))
    if row.get("initial_kappa") is not None:
        _profile_spec(row["initial_kappa"], "study.initial_kappa", ("s",))
    for key in ("T", "dt", "tau", "settle_tol", "rho_scale"):
        _number(row, key, positive=True)
    for key in ("nu_scale", "beta_scale", "gamma_scale"):
        _number(row, key, minimum=0)
    for key in ("substeps", "record_every"):
        _number(row, key, integer=True, minimum=1)
    _number(row, "tip_samples", integer=True, minimum=0)
    p = row.get("precision")
    if p is not None and p not in ("float32", "float64"):
        raise InputError("study.precision", p, "expected 'float32' or 'float64'")
    T, dt = row.get("T"), row.get("dt")
    if T is not None or dt is not None:
        d = _simulate_defaults()
        T, dt = float(T if T is not None else d["T"]), float(dt if dt is not None else d["dt"])
        if dt > T or abs(round(T / dt) * dt - T) > 1e-6 * dt:
            raise InputError("study.dt", dt, f"T = {T} must be a whole number of output intervals dt")


def _joint_profile(value, s: np.ndarray, field: str, times: np.ndarray | None) -> np.ndarray:
    """(M, N+1) samples of a profile: M = 1 unless it is an expression using t (then on ``times``)."""
    from warp_softarm.model.expressions import parse_expression

    if isinstance(value, list):
        u = np.asarray(value, dtype=np.float64)
        if u.shape != s.shape:
            raise InputError(field, value, f"a list needs N+1 = {s.size} values, got {u.size}")
        if not np.all(np.isfinite(u)):
            raise InputError(field, value, "non-finite value")
        return u[None]
    expr = parse_expression(value, field, variables=("s", "t") if times is not None else ("s",))
    if times is None or "t" not in expr.uses:
        return expr.evaluate(s, 0.0)[None]
    return expr.evaluate(s[None, :], times[:, None])


def simulate_instance_inputs(row: dict, params=None) -> dict:
    """The arguments of the direct ``simulate`` call one instance stands for (for tests and scripts).

    Returns ``{"params", "control" (TabulatedControl), "targets" (1, 2), "initial_kappa" (N+1,) or None,
    "T", "dt", "tau", "precision", "substeps", "record_every"}``. A control that depends on t is
    tabulated on the output grid ``t_k = k dt`` (linear in between, as ``softarm simulate`` does).
    """
    from warp_softarm.dynamics.state import TabulatedControl

    m = {**_simulate_defaults(), **{k: v for k, v in row.items() if v is not None}}
    params = build_params(m) if params is None else params
    T, dt = float(m["T"]), float(m["dt"])
    times = np.arange(int(round(T / dt)) + 1) * dt
    u = _joint_profile(m["control"], params.s, "study.control", times)
    control = TabulatedControl(np.zeros(1) if u.shape[0] == 1 else times, u)
    kappa = None
    if m.get("initial_kappa") is not None:
        kappa = _joint_profile(m["initial_kappa"], params.s, "study.initial_kappa", None)[0]
    return {"params": params, "control": control, "targets": np.asarray([m["target"]], dtype=np.float64),
            "initial_kappa": kappa, "T": T, "dt": dt, "tau": float(m["tau"]), "precision": m["precision"],
            "substeps": None if m["substeps"] is None else int(m["substeps"]),
            "record_every": int(m["record_every"])}


def _simulate_outputs(traj, b: np.ndarray, tau: float, settle_tol: float, tip_samples: int) -> dict:
    """Per-instance outputs of arms ``b`` of a trajectory."""
    # Trajectory.integrals per arm on a one-arm copy: the same sums (in the same order) as a direct
    # B = 1 call, so a row equals its own simulate call to the last bit.
    integ = {k: np.empty(b.size) for k in ("int_Jq", "int_Ju", "Jv_final", "total_J")}
    for j, arm in enumerate(b):
        one = dataclasses.replace(traj, **{k: np.ascontiguousarray(getattr(traj, k)[:, arm:arm + 1])
                                           for k in ("q", "J_q", "J_u", "J_v")})
        for k, v in one.integrals(tau).items():
            integ[k][j] = v[0]
    b = np.asarray(b)
    speed = np.linalg.norm(traj.qdot[-1][b], axis=-1).max(axis=-1)
    out = {"tip_final": traj.tip[-1][b], "int_Jq": integ["int_Jq"], "int_Ju": integ["int_Ju"],
           "Jv_final": integ["Jv_final"], "total_J": integ["total_J"],
           "max_constraint_error": traj.link_error[:, b].max(axis=0), "max_speed_final": speed,
           "settled": speed <= settle_tol,
           "internal_substeps": np.full(b.size, traj.substeps, dtype=np.int64)}
    if tip_samples:
        frames = np.unique(np.rint(np.linspace(0, traj.t.size - 1, tip_samples)).astype(np.int64))
        frames = np.resize(frames, tip_samples)  # fewer frames than samples: repeat the last
        out["tip_t"] = np.broadcast_to(traj.t[frames], (b.size, tip_samples)).copy()
        out["tip_trajectory"] = np.moveaxis(traj.tip[frames][:, b], 0, 1)
    return out


def solve_simulate_shard(rows: list[dict], *, seed: int, device: str) -> dict[str, np.ndarray]:
    """Batched :func:`warp_softarm.dynamics.integrator.simulate` over a shard (controls, targets, initial shapes per row).

    Rows whose control is time-constant and rows tabulated in t are run as separate calls (so are
    rows with and without ``initial_kappa``), and a large shard in chunks of at most :data:`SIMULATE_CHUNK_BYTES` of frames; an arm's result
    does not depend on its batch, so every row equals the direct ``simulate`` call of
    :func:`simulate_instance_inputs`. An instance that diverges is split off and reported in
    ``failed`` / ``error`` (its outputs NaN); the others are kept.
    """
    import re

    from warp_softarm.errors import SimulationDiverged
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.dynamics.state import TabulatedControl

    first = {**_simulate_defaults(), **{k: v for k, v in rows[0].items() if v is not None}}
    params = build_params(first)
    inputs = [simulate_instance_inputs(r, params) for r in rows]
    common = inputs[0]
    tau, settle_tol, tip_samples = common["tau"], float(first["settle_tol"]), int(first["tip_samples"])
    n_frames = int(round(common["T"] / common["dt"])) // common["record_every"] + 2
    per_arm = n_frames * (params.nodes + 1) * 2 * 8 * 4  # q, qdot + the measured rows
    chunk = max(1, SIMULATE_CHUNK_BYTES // per_arm)
    B = len(rows)
    results: dict[str, np.ndarray] = {}
    errors = np.full(B, "", dtype=object)

    def run(ids: list[int]):
        ctl = [inputs[i]["control"] for i in ids]
        kap = [inputs[i]["initial_kappa"] for i in ids]
        if any(k is not None for k in kap):
            zero = np.zeros(params.nodes + 1)
            kap = np.stack([zero if k is None else k for k in kap])
        else:
            kap = None
        return simulate(params, TabulatedControl(ctl[0].times, np.concatenate([c.values for c in ctl])),
                        T=common["T"], dt=common["dt"], targets=np.concatenate([inputs[i]["targets"] for i in ids]),
                        initial_kappa=kap, precision=common["precision"], device=device,
                        substeps=common["substeps"], record_every=common["record_every"])

    def store(ids: list[int], traj) -> None:
        out = _simulate_outputs(traj, np.arange(len(ids)), tau, settle_tol, tip_samples)
        for k, v in out.items():
            if k not in results:
                results[k] = np.zeros((B,) + v.shape[1:], dtype=v.dtype)
            results[k][ids] = v

    def message(exc) -> tuple[int | None, str]:
        m = re.match(r"arm (\d+) ", str(exc))
        text = f"SimulationDiverged: {exc}"
        return (int(m.group(1)), text.replace(m.group(0), "this instance ", 1)) if m else (None, text)

    def solve(ids: list[int], splits: int) -> None:
        try:
            traj = run(ids)
        except SimulationDiverged as exc:
            arm, text = message(exc)
            if len(ids) == 1:
                errors[ids[0]] = text
            elif arm is None or splits >= SIMULATE_MAX_SPLITS:  # one instance at a time
                for i in ids:
                    solve([i], SIMULATE_MAX_SPLITS)
            else:  # split the diverging instance off and rerun the others (same results: independent rows)
                errors[ids[arm]] = text
                solve([i for k, i in enumerate(ids) if k != arm], splits + 1)
            return
        if traj.interrupted:
            raise KeyboardInterrupt
        store(ids, traj)

    # time-constant controls (one sample) and t-tabulated ones cannot share a control table; rows
    # with and without an initial shape run apart too, so each gets exactly its direct call's start
    groups: dict[tuple, list[int]] = {}
    for i, inp in enumerate(inputs):
        groups.setdefault((inp["control"].times.size, inp["initial_kappa"] is None), []).append(i)
    for ids in groups.values():
        for start in range(0, len(ids), chunk):
            solve(ids[start:start + chunk], 0)
    failed = errors != ""
    if not results:  # every instance diverged: shapes from a one-frame dry run are not worth it
        raise SimulationDiverged("every instance of the shard diverged: " + str(errors[0]))
    for k, v in results.items():
        if failed.any():
            if v.dtype == bool:
                v[failed] = False
            elif np.issubdtype(v.dtype, np.floating):
                v[failed] = np.nan
            elif np.issubdtype(v.dtype, np.integer):
                v[failed] = -1
    results["failed"] = failed
    results["error"] = errors.astype(str)
    results["resolved_nodes"] = np.full(B, params.nodes, dtype=np.int64)
    return results


def _validate_reach_row(row: dict) -> None:
    _validate_target(row, required=True)


def _validate_equilibrium_row(row: dict) -> None:
    _validate_target(row, required=False)
    _validate_control(row.get("control"), ("s",))


def _validate_simulate_row(row: dict) -> None:
    _validate_target(row, required=False)
    _validate_control(row.get("control"), ("s", "t"))
    if row.get("initial_kappa") is not None:
        _profile_spec(row["initial_kappa"], "study.initial_kappa", ("s",))


_CONTROL_VALID: set = set()


def _validate_control(c, variables: tuple) -> None:
    """A control: expression / number (parsed once per distinct text) or, for simulate, a list."""
    if c is None:
        raise InputError("study.control", None, "every instance needs a control (expression or number)")
    if isinstance(c, (str, int, float)) and not isinstance(c, bool):
        key = (c, variables)
        if key in _CONTROL_VALID:
            return
    if variables == ("s",):
        from warp_softarm.model.expressions import parse_expression

        if isinstance(c, bool) or not isinstance(c, (str, int, float)):
            raise InputError("study.control", c, "expected an expression in s or a number")
        parse_expression(c, "study.control", variables=variables)
    else:
        _profile_spec(c, "study.control", variables)
    if not isinstance(c, list):
        _CONTROL_VALID.add((c, variables))


def _warm_reach(device: str) -> None:
    from warp_softarm.model.presets import get_preset, params_from_preset
    from warp_softarm.statics.reach import solve_reach

    params = params_from_preset(get_preset("paper-test1"), nodes=8)
    solve_reach(params, np.array([[0.3, -0.4]]), n_starts=1, max_iterations=2, device=device)


def _warm_simulate(device: str) -> None:
    from warp_softarm.dynamics.integrator import simulate
    from warp_softarm.model.presets import get_preset, params_from_preset

    params = params_from_preset(get_preset("paper-test1"), nodes=4)
    for precision in ("float64", "float32"):
        simulate(params, 0.0, T=1e-3, dt=1e-3, substeps=1, precision=precision, device=device)


SOLVERS: dict[str, SolverAdapter] = {
    "grasp": SolverAdapter("grasp", GRASP_INPUTS, ("object", "grasp_weight"), "1", _validate_grasp,
                           solve_grasp_shard, outputs=_grasp_outputs),
    "reach": SolverAdapter("reach", REACH_INPUTS, ("target",), "1", _validate_reach, solve_reach_shard,
                           validate_row=_validate_reach_row, warm=_warm_reach, outputs=_reach_outputs),
    "equilibrium": SolverAdapter("equilibrium", EQUILIBRIUM_INPUTS, ("control", "target"), "1",
                                 _validate_equilibrium, solve_equilibrium_shard,
                                 validate_row=_validate_equilibrium_row, outputs=_equilibrium_outputs),
    "simulate": SolverAdapter("simulate", SIMULATE_INPUTS, SIMULATE_PER_ROW, "1", _validate_simulate,
                              solve_simulate_shard, validate_row=_validate_simulate_row, warm=_warm_simulate,
                              outputs=_simulate_outputs_schema),
}


def get_solver(name: str) -> SolverAdapter:
    if name not in SOLVERS:
        raise InputError("study.solver", name, f"unknown solver (known: {', '.join(SOLVERS)})")
    return SOLVERS[name]
