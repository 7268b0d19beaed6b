"""The paper's tests as presets (docs/conventions.md sections 2 and 3).

A preset is a plain dict of inputs; the static solvers, the simulator and the controller read
the keys they need. Keys: kind ("reach", "grasp", "control"), nodes, target, tau, deactivate
(intervals/points for :func:`warp_softarm.model.params.parse_deactivation`), controlled_points
(Test 4), curvature_bound, object (grasping: {"type": "circle"|"square"|"rectangle"|"polygon",
...}) and grasp_weight ({"intervals": [[a, b], ...], "points": [s, ...]}: the weight mu0 is the
sum of interval indicators and unit point masses). Dynamic keys: T, dt, and the params of
Table 5.
"""

from __future__ import annotations

import copy

from warp_softarm.errors import InputError
from warp_softarm.model.params import DEFAULT_DISCRETIZATION, PAPER_PROFILES

PAPER_TARGET = (0.3563, -0.4423)
PAPER_TAU = 1e-4
PAPER_NODES = 50
GRASP_S0 = 0.55
GRASP_R0 = 0.1

_CIRCLE = {"type": "circle", "center": list(PAPER_TARGET), "radius": GRASP_R0}
_SQUARE = {"type": "square", "center": list(PAPER_TARGET), "half_side": GRASP_R0}

PRESETS: dict[str, dict] = {
    "paper-test1": {"kind": "reach", "nodes": PAPER_NODES, "deactivate": [], "curvature_bound": True},
    "paper-test2": {"kind": "reach", "nodes": PAPER_NODES, "deactivate": [[0.35, 0.65]], "curvature_bound": True},
    "paper-test3": {"kind": "reach", "nodes": PAPER_NODES, "deactivate": [[0.25, 0.4], [0.6, 0.75]],
                    "curvature_bound": True},
    # Point controls sit on joints: N = 48 puts 0.25, 0.5, 0.75 on the grid (docs/conventions.md section 3).
    "paper-test4": {"kind": "reach", "nodes": 48, "deactivate": [], "controlled_points": [0.0, 0.25, 0.5, 0.75],
                    "curvature_bound": False},
    "paper-test5": {"kind": "grasp", "nodes": PAPER_NODES, "deactivate": [], "curvature_bound": True,
                    "object": _CIRCLE, "grasp_weight": {"intervals": [[GRASP_S0, 1.0]], "points": []}},
    "paper-test6": {"kind": "grasp", "nodes": PAPER_NODES, "deactivate": [], "curvature_bound": True,
                    "object": _CIRCLE, "grasp_weight": {"intervals": [], "points": [GRASP_S0, 1.0]}},
    "paper-test7": {"kind": "grasp", "nodes": PAPER_NODES, "deactivate": [], "curvature_bound": False,
                    "object": _SQUARE, "grasp_weight": {"intervals": [[GRASP_S0, 1.0]], "points": []}},
    "paper-test8": {"kind": "grasp", "nodes": PAPER_NODES, "deactivate": [], "curvature_bound": True,
                    "object": _SQUARE,
                    "grasp_weight": {"intervals": [], "points": [GRASP_S0, (GRASP_S0 + 1.0) / 2, 1.0]}},
    "paper-dynamic": {"kind": "simulate", "nodes": PAPER_NODES, "deactivate": [], "curvature_bound": True,
                      "T": 2.0, "dt": 1e-3},
    "paper-dynamic-test2": {"kind": "control", "nodes": PAPER_NODES, "deactivate": [[0.35, 0.65]],
                            "curvature_bound": True, "T": 2.0, "dt": 1e-3},
}
for _name, _preset in PRESETS.items():
    _preset.setdefault("target", list(PAPER_TARGET))
    _preset.setdefault("tau", PAPER_TAU)
    _preset.setdefault("params", dict(PAPER_PROFILES))

REACH_PRESETS = tuple(k for k, v in PRESETS.items() if v["kind"] == "reach")
GRASP_PRESETS = tuple(k for k, v in PRESETS.items() if v["kind"] == "grasp")


def get_preset(name: str, field: str = "preset") -> dict:
    """A deep copy of the preset ``name`` (InputError naming ``field`` if unknown)."""
    if name not in PRESETS:
        raise InputError(field, name, f"unknown preset (known: {', '.join(PRESETS)})")
    return copy.deepcopy(PRESETS[name])


def params_from_preset(preset: dict, **overrides):
    """ArmParams of a preset dict (profiles, nodes, deactivation, curvature bound, discretization)."""
    from warp_softarm.model.params import make_params

    merged = {**preset, **{k: v for k, v in overrides.items() if v is not None}}
    profiles = dict(merged.get("params", PAPER_PROFILES))
    return make_params(
        merged["nodes"],
        **{k: profiles[k] for k in PAPER_PROFILES},
        deactivate=merged.get("deactivate"),
        controlled_points=merged.get("controlled_points"),
        curvature_bound=merged.get("curvature_bound", True),
        discretization=merged.get("discretization", DEFAULT_DISCRETIZATION),
    )
