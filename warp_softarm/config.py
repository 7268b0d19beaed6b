"""Simulation configs (TOML, docs/conventions.md section 4): preset + overrides -> params, control, batch.

No physics here: this module only reads, validates and samples. Every key is checked (an
unknown key is an :class:`InputError` naming it, exit code 2), every profile is an expression
of the safe evaluator (:mod:`warp_softarm.model.expressions`), nothing is executed.

Top-level keys: ``preset``, ``nodes``, ``T``, ``dt``, ``target``, ``tau``, ``curvature_bound``,
``discretization`` ("consistent" default | "paper", docs/model.md),
and the run options ``precision`` ("float64" default | "float32"), ``integrator`` ("explicit"
default | "implicit", docs/dynamics.md), ``substeps`` (internal steps per output interval; default
from the integrator's step rule), ``rtol`` (adaptive implicit steps: each step's local error
estimate at most rtol times the arm's length; a positive number, implicit integrator only;
default none: the fixed step; dynamics.implicit.DEFAULT_RTOL is the measured recommendation),
``scheme`` (the implicit step: "midpoint" default | "energy", the energy-consistent step; implicit
integrator only, ``softarm simulate`` only: control and mpc differentiate the midpoint rule),
``record_every`` (store every k-th
output frame; default 1, raised automatically when the frames of a large batch would exceed
``MAX_FRAME_BYTES``). Tables: ``[params]`` (eps, mu, omega, rho, nu, beta, gamma, deactivate,
controlled_points), ``[control]`` (``u``: expression in s and t; a t-dependent u is tabulated on
the output grid and is linear in t between output times), ``[initial]`` (``kappa``: initial
curvature of the rest shape), ``[batch]`` (``copies`` = B replicas, and/or per-instance lists
under dotted keys ``"control.u"``, ``"initial.kappa"``, ``"params.<name>"`` and ``target``, all of
equal length B).
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from warp_softarm.errors import InputError
from warp_softarm.model.expressions import parse_expression
from warp_softarm.model.params import DEFAULT_DISCRETIZATION, PAPER_PROFILES, PROFILE_NAMES, ArmParams, check_discretization
from warp_softarm.model.presets import PAPER_TAU, PAPER_TARGET, get_preset, params_from_preset
from warp_softarm.dynamics.state import TabulatedControl

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

TOP_KEYS = ("preset", "nodes", "T", "dt", "target", "tau", "curvature_bound", "discretization", "precision", "integrator",
            "substeps", "rtol", "scheme", "record_every", "params", "control", "initial", "batch")
PARAM_KEYS = PROFILE_NAMES + ("deactivate", "controlled_points")
CONTROL_KEYS = ("u",)
INITIAL_KEYS = ("kappa",)
BATCH_LIST_KEYS = ("control.u", "initial.kappa", "target") + tuple(f"params.{k}" for k in PARAM_KEYS)
MAX_FRAME_BYTES = 512 * 2**20
DEFAULTS = {"nodes": 50, "T": 2.0, "dt": 1e-3, "tau": PAPER_TAU, "target": list(PAPER_TARGET),
            "curvature_bound": True}


@dataclasses.dataclass
class SimulationSetup:
    """Everything :func:`warp_softarm.dynamics.integrator.simulate` needs, built from a config.

    Attributes:
        params: P ArmParams (P = 1 shared, or B).
        control: the control as a TabulatedControl (Bu = 1 or B rows).
        targets: (B or 1, 2) targets q*.
        initial_kappa: (B or 1, N+1) initial curvature, or None (straight).
        T, dt, tau: final time, output interval, target weight of total_J.
        batch: B.
        precision, substeps, record_every: run options (substeps None = automatic).
        rtol: the adaptive implicit step's tolerance, or None (the fixed step).
        scheme: the implicit step's scheme ("midpoint" / "energy"), None with the explicit integrator.
        integrator: "explicit" or "implicit" (docs/dynamics.md).
        echo: the merged inputs, for result.json.
    """

    params: list
    control: TabulatedControl
    targets: np.ndarray
    initial_kappa: np.ndarray | None
    T: float
    dt: float
    tau: float
    batch: int
    precision: str
    substeps: int | None
    record_every: int
    echo: dict
    integrator: str = "explicit"
    rtol: float | None = None
    scheme: str | None = None


def load_config(path) -> dict:
    """Parse a TOML file (InputError naming ``--config`` if unreadable or malformed)."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as exc:
        raise InputError("--config", str(path), f"cannot read ({exc.strerror})") from None
    try:
        return tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError("--config", str(path), f"not valid TOML ({exc})") from None


def _check_keys(table, allowed, section: str) -> None:
    if not isinstance(table, dict):
        raise InputError(section, table, "expected a table")
    for key in table:
        if key not in allowed:
            name = f"{section}.{key}" if section else key
            raise InputError(name, table[key], f"unknown key (allowed: {', '.join(allowed)})")


def _number(value, field: str, *, positive: bool = False, integer: bool = False):
    ok_type = (int,) if integer else (int, float)
    if isinstance(value, bool) or not isinstance(value, ok_type) or not math.isfinite(value):
        raise InputError(field, value, "expected an integer" if integer else "expected a number")
    if positive and value <= 0:
        raise InputError(field, value, "must be > 0")
    return value


def vec2_field(value, field: str) -> tuple[float, float]:
    """A finite [x, y] of a user file (InputError naming ``field`` otherwise)."""
    try:
        x, y = (float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(field, value, "expected [x, y]") from None
    if not (math.isfinite(x) and math.isfinite(y)):
        raise InputError(field, value, "must be finite")
    return (x, y)


def _target(value, field: str) -> list[float]:
    return list(vec2_field(value, field))


def _kappa(spec, s: np.ndarray, field: str) -> np.ndarray:
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        spec = str(spec)
    return parse_expression(spec, field, variables=("s",)).evaluate(s)


def _control(spec, s: np.ndarray, T: float, dt: float, field: str) -> np.ndarray:
    """u sampled as (M, N+1): M = 1 if it does not depend on t, else on the output grid."""
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        spec = str(spec)
    expr = parse_expression(spec, field, variables=("s", "t"))
    if "t" not in expr.uses:
        return expr.evaluate(s, 0.0)[None]
    times = np.arange(int(round(T / dt)) + 1) * dt
    return expr.evaluate(s[None, :], times[:, None])


def setup_from_config(cfg: dict, *, discretization: str | None = None, integrator: str | None = None) -> SimulationSetup:
    """Validate a parsed config and build the batch (``discretization`` and ``integrator`` override the config's)."""
    _check_keys(cfg, TOP_KEYS, "")
    merged = dict(DEFAULTS)
    if "preset" in cfg:
        if not isinstance(cfg["preset"], str):
            raise InputError("preset", cfg["preset"], "expected a preset name")
        preset = get_preset(cfg["preset"])
        for key in ("nodes", "T", "dt", "tau", "target", "curvature_bound", "deactivate", "controlled_points"):
            if key in preset:
                merged[key] = preset[key]
        merged["params"] = dict(preset.get("params", {}))
    merged.setdefault("params", dict(PAPER_PROFILES))
    for key in ("nodes", "T", "dt", "tau", "target", "curvature_bound", "precision", "substeps", "record_every"):
        if key in cfg:
            merged[key] = cfg[key]
    params_tab = cfg.get("params", {})
    _check_keys(params_tab, PARAM_KEYS, "params")
    for key, value in params_tab.items():
        if key in PROFILE_NAMES:
            merged["params"][key] = value
        else:
            merged[key] = value
    control_tab = cfg.get("control", {})
    _check_keys(control_tab, CONTROL_KEYS, "control")
    initial_tab = cfg.get("initial", {})
    _check_keys(initial_tab, INITIAL_KEYS, "initial")
    batch_tab = cfg.get("batch", {})
    _check_keys(batch_tab, ("copies",) + BATCH_LIST_KEYS, "batch")

    nodes = _number(merged["nodes"], "nodes", integer=True)
    T = float(_number(merged["T"], "T", positive=True))
    dt = float(_number(merged["dt"], "dt", positive=True))
    if dt > T:
        raise InputError("dt", dt, f"output interval larger than T = {T}")
    if abs(round(T / dt) * dt - T) > 1e-6 * dt:
        raise InputError("dt", dt, f"T = {T} must be a whole number of output intervals dt")
    tau = float(_number(merged["tau"], "tau", positive=True))
    if discretization is not None:
        discretization = check_discretization(discretization, "--discretization")
    else:
        discretization = check_discretization(cfg.get("discretization", DEFAULT_DISCRETIZATION))
    if not isinstance(merged["curvature_bound"], bool):
        raise InputError("curvature_bound", merged["curvature_bound"], "expected true or false")
    precision = merged.get("precision", "float64")
    if precision not in ("float32", "float64"):
        raise InputError("precision", precision, "expected 'float32' or 'float64'")
    from warp_softarm.dynamics.integrator import DEFAULT_INTEGRATOR, check_integrator, check_rtol, check_scheme

    if integrator is not None:
        integrator = check_integrator(integrator, "--integrator")
    else:
        integrator = check_integrator(cfg.get("integrator", DEFAULT_INTEGRATOR))
    rtol = cfg.get("rtol")
    if rtol is not None:
        rtol = check_rtol(_number(rtol, "rtol", positive=True), integrator)
    scheme = check_scheme(cfg.get("scheme"), integrator)
    substeps = merged.get("substeps")
    if substeps is not None:
        substeps = _number(substeps, "substeps", positive=True, integer=True)
    record_every = merged.get("record_every")
    if record_every is not None:
        record_every = _number(record_every, "record_every", positive=True, integer=True)

    # batch size
    lists = {}
    for key in BATCH_LIST_KEYS:
        if key in batch_tab:
            value = batch_tab[key]
            if not isinstance(value, list) or not value:
                raise InputError(f"batch.{key}", value, "expected a non-empty list (one item per instance)")
            lists[key] = value
    lengths = {len(v) for v in lists.values()}
    if len(lengths) > 1:
        raise InputError("batch", {k: len(v) for k, v in lists.items()}, "per-instance lists must have equal length")
    copies = batch_tab.get("copies")
    if copies is not None:
        copies = _number(copies, "batch.copies", positive=True, integer=True)
    B = lengths.pop() if lengths else (copies or 1)
    if copies is not None and lists and copies != B:
        raise InputError("batch.copies", copies, f"disagrees with the per-instance lists of length {B}")

    def params_for(i: int | None) -> ArmParams:
        prof = dict(merged["params"])
        extra = {}
        for key in PARAM_KEYS:
            field = f"params.{key}"
            if i is not None and field in lists:
                if key in PROFILE_NAMES:
                    prof[key] = lists[field][i]
                else:
                    extra[key] = lists[field][i]
        preset_like = {"nodes": nodes, "params": prof, "deactivate": extra.get("deactivate", merged.get("deactivate")),
                       "controlled_points": extra.get("controlled_points", merged.get("controlled_points")),
                       "curvature_bound": merged["curvature_bound"], "discretization": discretization}
        return params_from_preset(preset_like)

    per_instance_params = any(k.startswith("params.") for k in lists)
    params = [params_for(i) for i in range(B)] if per_instance_params else [params_for(None)]
    s = params[0].s

    if "control.u" in lists:
        rows = [_control(u, s, T, dt, f"batch.control.u[{i}]") for i, u in enumerate(lists["control.u"])]
        m = {r.shape[0] for r in rows}
        if len(m) > 1:  # mix of constant and t-dependent: tabulate all on the output grid
            M = max(m)
            rows = [np.broadcast_to(r, (M, r.shape[1])) for r in rows]
        values = np.stack(rows)
    else:
        values = _control(control_tab.get("u", "0"), s, T, dt, "control.u")[None]
    times = np.zeros(1) if values.shape[1] == 1 else np.arange(values.shape[1]) * dt
    control = TabulatedControl(times, values)

    if "target" in lists:
        targets = np.array([_target(t, f"batch.target[{i}]") for i, t in enumerate(lists["target"])])
    else:
        targets = np.array([_target(merged["target"], "target")])

    if targets.shape[0] == 1 and B > 1:  # `copies`: the batch size is carried by the targets
        targets = np.repeat(targets, B, axis=0)

    if "initial.kappa" in lists:
        kappa = np.stack([_kappa(k, s, f"batch.initial.kappa[{i}]") for i, k in enumerate(lists["initial.kappa"])])
    elif "kappa" in initial_tab:
        kappa = _kappa(initial_tab["kappa"], s, "initial.kappa")[None]
    else:
        kappa = None

    frames_bytes = (round(T / dt) + 1) * B * (nodes + 1) * 2 * 8 * 2
    if record_every is None:
        record_every = max(1, math.ceil(frames_bytes / MAX_FRAME_BYTES))
    echo = {k: merged[k] for k in ("nodes", "T", "dt", "tau", "target", "curvature_bound") if k in merged}
    echo.update({"discretization": discretization, "integrator": integrator, "preset": cfg.get("preset"), "params": merged["params"], "deactivate": merged.get("deactivate"),
                 "control": control_tab, "initial": initial_tab, "batch": batch_tab})
    return SimulationSetup(params=params, control=control, targets=targets, initial_kappa=kappa, T=T, dt=dt, tau=tau,
                           batch=B, precision=precision, substeps=substeps, record_every=record_every, echo=echo,
                           integrator=integrator, rtol=rtol, scheme=scheme)
