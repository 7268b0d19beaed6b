"""Static optimal grasping (paper Sec. 4, eq. contactfunctional), batched in Warp kernels.

    G(u) = 1/2 int_{[0,1]\\I} u^2 ds
           + 1/(2 tau) int_0^1 dist^2(q, boundary) (chi_inside(q) + mu0(s) chi_outside(q)) ds

Objects are signed distances phi (negative inside): :class:`Circle`, :class:`Rectangle`
(axis-aligned; a square is a rectangle with equal half sides) and :class:`Polygon` (any simple
polygon, convex or concave). The grasp weight mu0 (:class:`GraspWeight`) is a sum of interval
indicators (trapezoid rule on the joints) and unit point masses (no ds weight, docs/conventions.md
section 3; an off-grid point snaps to the nearest joint with a warning). The obstacle term
chi_inside uses the trapezoid weights on every joint.

Non-smoothness: dist^2 chi_inside + mu0 dist^2 chi_outside = phi^2 (W_in [phi<0] + W_out [phi>=0])
is C^1 in q (both one-sided derivatives vanish on the boundary), piecewise C^2; it is used
exactly, without smoothing. The kinks of phi (medial axis inside a polygon, outside a concave
one) are minimum-of-smooth kinks, which a local minimizer avoids generically. Penetration is
only penalized: a node can sit inside the object by O(tau * force / W_in); solutions report
``min_signed_distance`` (< 0 means penetration depth).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Sequence, Union

import numpy as np

from warp_softarm.model.equilibrium import signed_curvature
from warp_softarm.errors import InputError
from warp_softarm.model.params import ArmParams
from warp_softarm.statics.reach import (REACH_CHUNK, STATUS_ABANDONED, StaticSolution, _to_wp, _warp, as_start_array,
                                        as_params_list, best_starts, check_positive, cost_gradient,
                                        curvature_lengths, model_arrays, run_projected_newton, shape_fields,
                                        solution_summary, start_controls, warm_start)

#: First tau-continuation stage of the grasp solver (then /10 per stage down to tau;
#: statics/kernels/common.TAU_START) and the KKT tolerance of the intermediate stages (STAGE_TOL).
GRASP_TAU_START = 1.0e-1
GRASP_STAGE_TOL = 1.0e-3
#: Abandoning (``solve_grasp(abandon=True)``): the reach rule on the stage costs (statics.ABANDON_RATIO,
#: ABANDON_MARGIN) without its same-point rule: grasp starts that meet at a soft stage (large tau)
#: split again when the contact sets form (a start within 1e-2 of an earlier one at tau = 0.1
#: ended 4% below it, tests/test_grasping.py::test_grasp_chunks_and_abandoning).
GRASP_ABANDON_SAME_POINT = 0.0


# ----------------------------------------------------------------------------------------------
# objects


def _point(value, field):
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(field, value, "expected two numbers") from None
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise InputError(field, value, "expected two finite numbers")
    return arr


@dataclasses.dataclass(frozen=True)
class Circle:
    """Disc of ``radius`` around ``center`` (arm length 1)."""

    center: tuple
    radius: float

    def __post_init__(self):
        object.__setattr__(self, "center", tuple(_point(self.center, "object.center")))
        object.__setattr__(self, "radius", check_positive(self.radius, "object.radius"))

    def signed_distance(self, points) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)
        return np.linalg.norm(pts - np.asarray(self.center), axis=-1) - self.radius

    def vertices(self) -> np.ndarray:
        return np.zeros((0, 2))

    def outline(self, samples: int = 256) -> np.ndarray:
        a = np.linspace(0, 2 * np.pi, samples)
        return np.asarray(self.center) + self.radius * np.column_stack([np.cos(a), np.sin(a)])


@dataclasses.dataclass(frozen=True)
class Polygon:
    """Simple polygon (convex or concave); vertices stored counter-clockwise, no repeat."""

    points: tuple

    def __post_init__(self):
        try:
            v = np.asarray(self.points, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError("object.vertices", self.points, "expected a list of [x, y]") from None
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3 or not np.all(np.isfinite(v)):
            raise InputError("object.vertices", self.points, "expected >= 3 finite [x, y] vertices")
        if np.allclose(v[0], v[-1]):
            v = v[:-1]
        area = 0.5 * np.sum(v[:, 0] * np.roll(v[:, 1], -1) - np.roll(v[:, 0], -1) * v[:, 1])
        if abs(area) < 1e-12:
            raise InputError("object.vertices", self.points, "polygon has zero area")
        if area < 0:
            v = v[::-1]
        if _self_intersects(v):
            raise InputError("object.vertices", self.points, "polygon is not simple (edges cross)")
        object.__setattr__(self, "points", tuple(map(tuple, v)))

    def vertices(self) -> np.ndarray:
        return np.asarray(self.points, dtype=np.float64)

    def signed_distance(self, points) -> np.ndarray:
        """NumPy reference of the kernel's polygon SDF (even-odd inside test)."""
        pts = np.asarray(points, dtype=np.float64)
        flat = pts.reshape(-1, 2)
        v = self.vertices()
        a, b = v, np.roll(v, -1, axis=0)
        e = b - a
        rel = flat[:, None, :] - a[None]
        s = np.clip(np.sum(rel * e, -1) / np.sum(e * e, -1), 0, 1)
        d = np.linalg.norm(rel - s[..., None] * e, axis=-1).min(axis=1)
        ay, by = a[:, 1][None], b[:, 1][None]
        y = flat[:, 1:2]
        crosses = (ay > y) != (by > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            xc = a[:, 0][None] + (y - ay) * e[:, 0][None] / e[:, 1][None]
        inside = np.sum(crosses & (flat[:, 0:1] < xc), axis=1) % 2 == 1
        return np.where(inside, -d, d).reshape(pts.shape[:-1])

    def outline(self, samples: int = 0) -> np.ndarray:
        v = self.vertices()
        return np.vstack([v, v[:1]])


def Rectangle(center, half_width, half_height=None) -> Polygon:  # noqa: N802 (a constructor)
    """Axis-aligned rectangle as a Polygon; ``half_height`` defaults to ``half_width`` (square)."""
    c = _point(center, "object.center")
    hw = check_positive(half_width, "object.half_width")
    hh = hw if half_height is None else check_positive(half_height, "object.half_height")
    return Polygon(((c[0] - hw, c[1] - hh), (c[0] + hw, c[1] - hh), (c[0] + hw, c[1] + hh), (c[0] - hw, c[1] + hh)))


def _self_intersects(v: np.ndarray) -> bool:
    n = len(v)

    def orient(p, q, r):
        return np.sign((q[0] - p[0]) * (r[1] - p[1]) - (q[1] - p[1]) * (r[0] - p[0]))

    for i in range(n):
        a, b = v[i], v[(i + 1) % n]
        for j in range(i + 1, n):
            if j == i or (j + 1) % n == i or j == (i + 1) % n:
                continue
            c, d = v[j], v[(j + 1) % n]
            if orient(a, b, c) * orient(a, b, d) < 0 and orient(c, d, a) * orient(c, d, b) < 0:
                return True
    return False


GraspObject = Union[Circle, Polygon]


def object_from_spec(spec, field: str = "object") -> GraspObject:
    """Object from a preset/CLI dict: {"type": circle|square|rectangle|polygon, ...}."""
    if isinstance(spec, (Circle, Polygon)):
        return spec
    if not isinstance(spec, dict) or "type" not in spec:
        raise InputError(field, spec, "expected {'type': 'circle'|'square'|'rectangle'|'polygon', ...}")
    kind = spec["type"]
    try:
        if kind == "circle":
            return Circle(spec["center"], spec["radius"])
        if kind == "square":
            return Rectangle(spec["center"], spec["half_side"])
        if kind == "rectangle":
            return Rectangle(spec["center"], spec["half_width"], spec["half_height"])
        if kind == "polygon":
            return Polygon(spec["vertices"])
    except KeyError as exc:
        raise InputError(f"{field}.{exc.args[0]}", None, f"missing for a {kind}") from None
    raise InputError(f"{field}.type", kind, "expected circle, square, rectangle or polygon")


# ----------------------------------------------------------------------------------------------
# grasp weights


@dataclasses.dataclass(frozen=True)
class GraspWeight:
    """mu0 = sum of indicators of closed intervals [a, b] plus unit point masses at s."""

    intervals: tuple = ()
    points: tuple = ()

    def __post_init__(self):
        iv = []
        for item in self.intervals:
            try:
                a, b = (float(x) for x in item)
            except (TypeError, ValueError):
                raise InputError("grasp_weight.intervals", self.intervals, "expected [a, b] pairs") from None
            if not (0 <= a <= b <= 1):
                raise InputError("grasp_weight.intervals", self.intervals, "need 0 <= a <= b <= 1")
            iv.append((a, b))
        pts = []
        for s in self.points:
            try:
                s = float(s)
            except (TypeError, ValueError):
                raise InputError("grasp_weight.points", self.points, "expected numbers in [0, 1]") from None
            if not 0 <= s <= 1:
                raise InputError("grasp_weight.points", self.points, "points must lie in [0, 1]")
            pts.append(s)
        object.__setattr__(self, "intervals", tuple(iv))
        object.__setattr__(self, "points", tuple(pts))

    @classmethod
    def from_spec(cls, spec) -> "GraspWeight":
        if isinstance(spec, GraspWeight):
            return spec
        if spec is None:
            return cls()
        if not isinstance(spec, dict):
            raise InputError("grasp_weight", spec, "expected {'intervals': [[a, b]], 'points': [s]}")
        return cls(tuple(spec.get("intervals", ())), tuple(spec.get("points", ())))

    def node_weights(self, params: ArmParams) -> np.ndarray:
        """Quadrature weights of int mu0 f ds on the joints, (N+1,) (the "paper" rule; "consistent"
        integrates along the links, contact_quadrature, and reports these lumped weights only)."""
        s, n = params.s, params.nodes
        w = np.zeros(n + 1)
        for a, b in self.intervals:
            # trapezoid rule over the joints in [a, b]: half a cell at the end joints
            idx = np.flatnonzero((s >= a - 1e-9) & (s <= b + 1e-9))
            if idx.size == 1:
                w[idx] += b - a
            elif idx.size > 1:
                wi = np.full(idx.size, params.link_length)
                wi[0] *= 0.5
                wi[-1] *= 0.5
                w[idx] += wi
        for p in self.points:
            k = int(round(p * n))
            if abs(k / n - p) > 1e-9 and getattr(params, "discretization", "paper") == "paper":
                warnings.warn(f"grasp_weight.points: {p} is not a joint at N = {n}; snapped to s = {k / n:.6g}",
                              stacklevel=3)
            w[k] += 1.0
        return w


# ----------------------------------------------------------------------------------------------
# solution


@dataclasses.dataclass(kw_only=True)
class GraspSolution(StaticSolution):
    """Best local minimizer per instance (shapes as :class:`warp_softarm.statics.reach.ReachSolution`).

    Attributes (besides u, theta, q, kappa, tip, costs, kkt_residual, converged, iterations,
    best_start, n_starts, nodes, start_costs, start_converged, s, omega_bar, controlled):
        distance_cost: the penalty term 1/(2 tau) int dist^2 (...) ds, (B,).
        reach_error: |phi(tip)|, the tip's distance to the object boundary, (B,).
        min_signed_distance: min_k phi(q_k) (< 0: the deepest penetration), (B,).
        signed_distance: phi(q_k), (B, N+1).
        grasp_weight: W_out, the mu0 node weights, (B, N+1).
        start_abandoned, starts_abandoned, start_iterations: as ReachSolution (abandoned starts:
            stopped after a continuation stage, never returned).
        mesh_levels: the N of every mesh-continuation level solved, coarsest first, N last ((N,):
            no continuation); n_starts then counts the finest level's starts (the defaults, the
            interpolated coarser optimum, any extra starts) and best_start indexes them.
    """

    min_signed_distance: np.ndarray
    signed_distance: np.ndarray
    grasp_weight: np.ndarray
    mesh_levels: tuple = ()

    def summary(self, i: int = 0) -> dict:
        return solution_summary(self, i, min_signed_distance=float(self.min_signed_distance[i]),
                                mesh_levels=[int(x) for x in self.mesh_levels])


# ----------------------------------------------------------------------------------------------
# solver


def _listify(value, kind, batch, field):
    if isinstance(value, kind):
        return [value]
    items = list(value)
    if len(items) not in (1, batch):
        raise InputError(field, len(items), f"expected 1 or B = {batch} items")
    return items


def _object_arrays(objects: Sequence[GraspObject]):
    kinds = np.array([0 if isinstance(o, Circle) else 1 for o in objects], dtype=np.int32)
    circ = np.array([[*o.center, o.radius] if isinstance(o, Circle) else [0.0, 0.0, 0.0] for o in objects])
    nv = np.array([len(o.vertices()) for o in objects], dtype=np.int32)
    verts = np.zeros((len(objects), max(1, int(nv.max())), 2))
    for i, o in enumerate(objects):
        v = o.vertices()
        verts[i, : len(v)] = v
    return kinds, circ, verts, nv


def _problem(params, objects, weights):
    objs = objects if not isinstance(objects, (Circle, Polygon, dict)) else [objects]
    objs = [object_from_spec(o) for o in objs]
    wts = weights if not isinstance(weights, (GraspWeight, dict)) and weights is not None else [weights]
    wts = [GraspWeight.from_spec(w) for w in wts]
    nparams = 1 if isinstance(params, ArmParams) else len(list(params))
    b = max(len(objs), len(wts), nparams)
    plist = as_params_list(params, b)
    objs = _listify(objs, (Circle, Polygon), b, "objects")
    wts = _listify(wts, GraspWeight, b, "grasp_weight")
    return b, plist, objs, wts


def _weight_arrays(plist, wts, b):
    """W_in (trapezoid weights) and W_out (GraspWeight.node_weights) on the joints, rows 1 or B."""
    rows = max(len(plist), len(wts))
    w_in = np.stack([plist[i % len(plist)].quadrature_weights for i in range(rows)])
    w_out = np.stack([wts[i % len(wts)].node_weights(plist[i % len(plist)]) for i in range(rows)])
    return w_in, w_out


#: Gauss-Legendre points per link (and per piece of a grasp-weight interval inside a link) of the
#: "consistent" contact integrals (exact for polynomials of degree 5 along a link).
CONTACT_GAUSS = 3


def contact_quadrature(params: ArmParams, weight: "GraspWeight") -> dict:
    """The contact points of the grasp functional: link (ascending; 0 = the base joint), fraction
    along the link in (0, 1] (1 = the joint q_k), W_in and W_out per point.

    "paper": the joints k = 0..N (link k, fraction 1) with the trapezoid weights (W_in) and
    GraspWeight.node_weights (W_out; an off-joint point mass snaps to the nearest joint).
    "consistent": the integrals along the links, CONTACT_GAUSS Gauss-Legendre points per link for
    W_in (all of [0, 1]) and per piece of every grasp-weight interval cut at the link ends (W_out),
    and every unit point mass at its exact arclength (inside a link when it is not a joint); a
    point on link k moves with theta_i, i <= k-1, like q_k. Points of both rules at the same
    place are merged (their weights added)."""
    n = params.nodes
    if getattr(params, "discretization", "paper") == "paper":
        return {"link": np.arange(n + 1, dtype=np.int32), "frac": np.ones(n + 1),
                "w_in": params.quadrature_weights, "w_out": weight.node_weights(params)}
    l = 1.0 / n
    x, wg = np.polynomial.legendre.leggauss(CONTACT_GAUSS)
    tg, wg = 0.5 * (x + 1.0), 0.5 * wg
    points = {}  # (link, frac) -> [w_in, w_out]

    def add(link, frac, w_in, w_out):
        entry = points.setdefault((int(link), float(frac)), [0.0, 0.0])
        entry[0] += w_in
        entry[1] += w_out

    for k in range(1, n + 1):
        for t, w in zip(tg, wg):
            add(k, t, l * w, 0.0)
    for a, b in weight.intervals:
        for k in range(max(1, int(np.floor(a * n))), min(n, int(np.ceil(b * n))) + 1):
            s0, s1 = (k - 1) * l, k * l
            lo, hi = max(a, s0), min(b, s1)
            if hi <= lo:
                continue
            full = lo == s0 and hi == s1
            for t, w in zip(tg, wg):
                add(k, t if full else ((lo - s0) + (hi - lo) * t) / l, 0.0, (hi - lo) * w)
    for sp in weight.points:
        if sp <= 0.0:
            add(0, 1.0, 0.0, 1.0)
            continue
        k = min(n, max(1, int(np.ceil(sp * n - 1e-12))))
        frac = min(1.0, max((sp - (k - 1) * l) / l, np.finfo(float).tiny))
        add(k, 1.0 if abs(frac - 1.0) < 1e-12 else frac, 0.0, 1.0)
    keys = sorted(points)
    return {"link": np.array([k for k, _ in keys], dtype=np.int32), "frac": np.array([f for _, f in keys]),
            "w_in": np.array([points[k][0] for k in keys]), "w_out": np.array([points[k][1] for k in keys])}


def contact_points(q: np.ndarray, quad: dict) -> np.ndarray:
    """The contact points' positions (M, 2) on the arm with joints q (N+1, 2) (NumPy reference)."""
    link, frac = quad["link"], quad["frac"][:, None]
    prev = q[np.maximum(link - 1, 0)]
    return np.where(frac < 1.0, (1.0 - frac) * prev + frac * q[link], q[link])


def _grasp_data(wp, K, plist, objs, wts, b, device):
    """The GraspData rows (objects: 1 or B; contact quadrature: max(len(plist), len(wts))) and the
    instances' W_out on the joints (the result's grasp_weight)."""
    kinds, circ, verts, nv = _object_arrays(objs)
    rows = max(len(plist), len(wts))
    quad = [contact_quadrature(plist[i % len(plist)], wts[i % len(wts)]) for i in range(rows)]
    m = max(len(q["link"]) for q in quad)
    pad = {"link": np.zeros((rows, m), dtype=np.int32), "frac": np.ones((rows, m)), "w_in": np.zeros((rows, m)),
           "w_out": np.zeros((rows, m))}
    for i, q in enumerate(quad):
        for key, arr in pad.items():
            arr[i, :len(q["link"])] = q[key]
    arrays = {"obj_kind": _to_wp(wp, kinds, device, wp.int32), "obj_circle": _to_wp(wp, circ, device),
              "obj_verts": _to_wp(wp, verts, device), "obj_nverts": _to_wp(wp, nv, device, wp.int32),
              "pt_link": _to_wp(wp, pad["link"], device, wp.int32), "pt_frac": _to_wp(wp, pad["frac"], device),
              "pt_w_in": _to_wp(wp, pad["w_in"], device), "pt_w_out": _to_wp(wp, pad["w_out"], device),
              "pt_count": _to_wp(wp, np.array([len(q["link"]) for q in quad], dtype=np.int32), device, wp.int32)}

    def data(b0=0, b1=b):
        d = K.GraspData()
        for name, arr in arrays.items():
            setattr(d, name, arr if arr.shape[0] == 1 else arr[b0:b1])
        return d

    _, w_out = _weight_arrays(plist, wts, b)
    return data, w_out


def grasp_cost_and_gradient(params, objects, weights, u, tau: float = 1e-4, *, device: str = "cpu"):
    """G(u), dG/du and min_k phi(q_k) for a batch; returns ((B,), (B, N+1), (B,))."""
    u = np.atleast_2d(np.asarray(u, dtype=np.float64))
    b, plist, objs, wts = _problem(params, objects, weights)
    b = max(b, u.shape[0])
    n = plist[0].nodes
    u = np.broadcast_to(u, (b, n + 1))
    tau = check_positive(tau, "tau")
    plist_b = [plist[i % len(plist)] for i in range(b)]
    objs_b = [objs[i % len(objs)] for i in range(b)]
    wts_b = [wts[i % len(wts)] for i in range(b)]
    wp = _warp(device)
    from warp_softarm.statics.kernels import grasp as K

    data, _ = _grasp_data(wp, K, plist_b, objs_b, wts_b, b, device)
    d = data()
    cost, grad, q = cost_gradient(wp, K, model_arrays(plist_b), d, tau, u, device)
    dmin = wp.zeros(b, dtype=wp.float64, device=device)
    wp.launch(K.grasp_min_distance_kernel, dim=b, device=device, inputs=[d, _to_wp(wp, q, device)], outputs=[dmin])
    return cost, grad, dmin.numpy()


#: Mesh continuation (``solve_grasp(mesh_continuation=None)``, the default from N >= 2 MESH_COARSEST):
#: the problem is solved first at MESH_COARSEST links (about; N halved until the next halving
#: would go below it), then at every doubling up to N, each level from the default starts plus
#: the coarser level's optimum interpolated in s (one basin followed in N). Large N alone lands
#: in worse basins (paper Test 8, N = 400: 30% above the continued optimum, docs/statics.md).
MESH_COARSEST = 50
#: Starts of the coarsest mesh level (at least; cheap there): 8 default starts at N = 50 miss the
#: best Test 8 basin in the consistent discretization (0.0945 vs 0.0705), 64 find it.
MESH_COARSE_STARTS = 64


def mesh_levels(nodes: int, coarsest: int = MESH_COARSEST) -> tuple:
    """The mesh-continuation levels for N = ``nodes``: N halved (floor) while the half is >= coarsest,
    coarsest first, N last; (N,) below 2 coarsest (no continuation)."""
    levels = [int(nodes)]
    while levels[-1] // 2 >= coarsest:
        levels.append(levels[-1] // 2)
    return tuple(reversed(levels))


class _Interpolant:
    """A sampled profile as a function of s: its piecewise-linear interpolant (picklable)."""

    def __init__(self, values):
        self.values = np.asarray(values, dtype=np.float64)

    def __call__(self, s):
        return np.interp(s, np.linspace(0.0, 1.0, self.values.size), self.values)


def params_at(params: ArmParams, nodes: int) -> ArmParams:
    """The same arm at another N (mesh continuation): "consistent" from its profile specs, "paper"
    (whose sampled arrays are the truth, with_profiles keeps no specs) from its arrays; array specs
    become their piecewise-linear interpolants; deactivation, bound and discretization kept."""
    if nodes == params.nodes:
        return params
    from warp_softarm.model.params import PROFILE_NAMES, make_params

    discretization = getattr(params, "discretization", "paper")
    specs = getattr(params, "specs", None)
    if discretization == "paper" or specs is None:
        specs = {name: getattr(params, name) for name in PROFILE_NAMES}
    specs = {k: (v if isinstance(v, str) or callable(v) or np.ndim(v) == 0 else _Interpolant(v))
             for k, v in specs.items() if k in PROFILE_NAMES}
    kw = {} if not hasattr(params, "discretization") else {"discretization": discretization}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return make_params(int(nodes), **specs, deactivate=[list(x) for x in params.deactivation] or None,
                           controlled_points=params.controlled_points or None,
                           curvature_bound=params.curvature_bound, **kw)


def _as_extra_starts(extra, b: int, n: int) -> np.ndarray:
    """Extra starts as (B, K, N+1) (a (K, N+1) or (N+1,) array is shared by every instance)."""
    if extra is None:
        return np.zeros((b, 0, n + 1))
    return as_start_array(extra, b, n, "extra_starts")


def _interpolated(u: np.ndarray, nodes: int) -> np.ndarray:
    """Controls (B, M+1) interpolated in s onto N+1 joints, (B, N+1)."""
    s_new, s_old = np.linspace(0.0, 1.0, nodes + 1), np.linspace(0.0, 1.0, u.shape[1])
    return np.stack([np.interp(s_new, s_old, row) for row in u])


def _solve_level(plist, objs, wts, b, starts, *, tau, tol, max_iterations, abandon, device) -> dict:
    """One batched grasp solve from per-instance starts (B, S, N+1): the per-thread outputs."""
    wp = _warp(device)
    from warp_softarm.statics.kernels import grasp as K

    data, w_out = _grasp_data(wp, K, plist, objs, wts, b, device)
    u, q, cost, control, kkt, iterations, status = run_projected_newton(
        wp, K.KERNELS, model_arrays(plist), data, np.full(b, tau), starts, tol=tol, max_iterations=max_iterations,
        tau_first=GRASP_TAU_START, first_tol=GRASP_STAGE_TOL, abandon=abandon, n_fields=K.N_FIELDS,
        chunk=REACH_CHUNK, dense=True, same_point=GRASP_ABANDON_SAME_POINT, device=device)
    return {"u": u, "q": q, "cost": cost, "control": control, "kkt": kkt, "iterations": iterations,
            "status": status, "w_out": w_out}


def solve_grasp(params, objects, weights, *, tau: float = 1e-4, n_starts: int = 8, seed: int = 0,
                tol: float = 1e-6, max_iterations: int = 300, abandon: bool = True, mesh_continuation=None,
                extra_starts=None, u0=None, device: str = "cpu") -> GraspSolution:
    """Static optimal grasping for B instances, n_starts starts each (one kernel launch per mesh level).

    Args:
        params: one ArmParams or B of them (same N).
        objects: one object (Circle, Polygon/Rectangle, or a spec dict) or B of them.
        weights: one GraspWeight (or spec dict) or B of them.
        tau: penalty (> 0).
        n_starts, seed, tol, max_iterations, abandon, device: as :func:`warp_softarm.statics.reach.solve_reach`
            (the same projected-Newton skeleton, statics/kernels/newton; abandoning hopeless starts
            between continuation stages by the same rule).
        mesh_continuation: None (default): on where :func:`mesh_levels` has more than one level
            (N >= 2 MESH_COARSEST), and below that the one level is solved as a coarsest level,
            from max(n_starts, MESH_COARSE_STARTS) starts; True: the same; False: off, one solve
            at N from the n_starts starts.
            With it, each level (MESH_COARSEST ... N, doubling; the coarsest from
            max(n_starts, MESH_COARSE_STARTS) starts) adds the coarser level's optimum,
            interpolated in s, to the default starts; ``mesh_levels`` of the result records the
            levels solved ((N,) when off).
        extra_starts: further starts, (K, N+1) shared or (B, K, N+1) per instance, after the
            default ones (at N; with mesh continuation they join the finest level only). With
            extra starts, n_starts = 0 runs them alone (and no mesh continuation).
        u0: a warm start, (N+1,) shared or (B, N+1) per instance, as in
            :func:`warp_softarm.statics.reach.solve_reach`: one more start (before the extra ones).
    """
    b, plist, objs, wts = _problem(params, objects, weights)
    tau = check_positive(tau, "tau")
    tol = check_positive(tol, "tol")
    if mesh_continuation not in (None, True, False):
        raise InputError("mesh_continuation", mesh_continuation, "expected None (auto), True or False")
    n = plist[0].nodes
    extra = _as_extra_starts(extra_starts, b, n)
    if u0 is not None:
        extra = np.concatenate([warm_start(u0, b, n)[:, None], extra], axis=1)
    if extra.shape[1] and isinstance(n_starts, (int, np.integer)) and not isinstance(n_starts, bool) and n_starts == 0:
        base, levels = np.zeros((0, n + 1)), (n,)  # the extra starts alone (nothing to continue from)
    else:
        start_controls(n, n_starts, seed)  # validates n_starts
        levels = mesh_levels(n) if mesh_continuation is not False else (n,)
        # with continuation on, a solve with no coarser level is itself the coarsest level: it
        # searches MESH_COARSE_STARTS basins (consistent Test 8, N = 50: 8 starts end 34% above
        # the best basin, 0.0945 vs 0.0705; 64 cost 0.32 s instead of 0.04 s)
        single = len(levels) == 1 and mesh_continuation is not False
        base = start_controls(n, max(n_starts, MESH_COARSE_STARTS) if single else n_starts, seed)
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 0:
        raise InputError("max_iterations", max_iterations, "expected an integer >= 0")
    kw = dict(tau=tau, tol=tol, max_iterations=max_iterations, abandon=bool(abandon), device=device)
    previous = None
    for level in levels[:-1]:
        coarse = [params_at(p, level) for p in plist]
        count = n_starts if previous is not None else max(n_starts, MESH_COARSE_STARTS)
        starts = np.repeat(start_controls(level, count, seed)[None], b, axis=0)
        if previous is not None:
            starts = np.concatenate([starts, _interpolated(previous, level)[:, None]], axis=1)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # point masses snap to joints at the coarse levels
            out = _solve_level(coarse, objs, wts, b, starts, **kw)
        *_, rows = best_starts(out["cost"], out["kkt"], b, starts.shape[1], tol,
                               out["status"].reshape(b, -1) == STATUS_ABANDONED)
        previous = out["u"][rows]
    starts = np.repeat(base[None], b, axis=0)
    if previous is not None:
        starts = np.concatenate([starts, _interpolated(previous, n)[:, None]], axis=1)
    starts = np.concatenate([starts, extra], axis=1)
    out = _solve_level(plist, objs, wts, b, starts, **kw)
    total = starts.shape[1]
    cost_all, control_all = out["cost"], out["control"]
    abandoned = out["status"].reshape(b, total) == STATUS_ABANDONED
    cost_bs, conv_bs, best, rows = best_starts(cost_all, out["kkt"], b, total, tol, abandoned)
    u, q = out["u"][rows], out["q"][rows]
    theta, omega_bar, controlled = shape_fields(plist, u)
    sd = np.stack([objs[i % len(objs)].signed_distance(q[i]) for i in range(b)])
    control_cost = control_all[rows]
    w_out = out["w_out"]
    return GraspSolution(
        u=u, theta=theta, q=q, kappa=signed_curvature(theta, curvature_lengths(plist)), tip=q[:, -1, :].copy(),
        cost=cost_all[rows], control_cost=control_cost, distance_cost=cost_all[rows] - control_cost,
        reach_error=np.abs(sd[:, -1]), min_signed_distance=sd.min(axis=1), signed_distance=sd,
        kkt_residual=out["kkt"][rows], converged=conv_bs[np.arange(b), best],
        iterations=out["iterations"][rows].astype(int), best_start=best.astype(int), n_starts=int(total), nodes=n,
        start_costs=cost_bs, start_converged=conv_bs, s=plist[0].s.copy(), omega_bar=omega_bar,
        controlled=controlled, grasp_weight=np.stack([w_out[i % len(w_out)] for i in range(b)]),
        mesh_levels=tuple(int(x) for x in levels), start_abandoned=abandoned,
        starts_abandoned=abandoned.sum(axis=1).astype(int),
        start_iterations=out["iterations"].reshape(b, total).astype(int),
    )
