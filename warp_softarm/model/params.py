"""Arm parameters: the seven profiles sampled on the joints, the deactivation set, validation.

Profiles (paper Tables 4 and 5, docs/conventions.md section 2) are given as expression strings in s,
numbers, callables of an array s, or arrays of length N+1, and sampled at the joints
s_k = k l, l = 1/N, k = 0..N. The deactivation set I (closed intervals and points) zeroes mu
there (paper Remark "Deactivated controls"); where mu = 0 the control has no effect and no cost.

Two discretizations of the same discrete energy form (``discretization``, docs/model.md):

- ``"paper"``: the paper's literal arm. Profiles sampled at the joints, mu zeroed on the joints
  inside I, the ghost joint at the clamp with a full cell. First order in l.
- ``"consistent"`` (the default): joint k = 0..N-1 at s_k = k l owns its dual cell
  D_k = [s_k - l/2, s_k + l/2] ∩ [0, 1] (a half cell at the base; the tip half cell has no
  joint), and the model's coefficients are integrals of the profiles over the cells, cut
  exactly by I (:class:`CellIntegrals`, Gauss-Legendre on every piece). Second order in l.

:attr:`ArmParams.coefficients` turns either into the one table of per-joint coefficients that
every solver reads (:class:`JointCoefficients`).

Every array attribute of :class:`ArmParams` has shape (N+1,), dtype float64, arm length 1.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import Callable, Sequence, Union

import numpy as np

from warp_softarm.errors import InputError
from warp_softarm.model.expressions import parse_expression

ProfileSpec = Union[str, float, int, Callable, Sequence[float], np.ndarray]
Deactivation = tuple  # tuple of (a, b) intervals; a point is (a, a)

PROFILE_NAMES = ("eps", "mu", "omega", "rho", "nu", "beta", "gamma")
DISCRETIZATIONS = ("consistent", "paper")
DEFAULT_DISCRETIZATION = "consistent"
#: Gauss-Legendre points per piece of a dual cell: exact for polynomials of degree 15, so the
#: cell integrals of smooth profiles are exact to round-off at any N the solvers run.
GAUSS_POINTS = 8

#: The paper's profiles (Tables 4 and 5), as expressions in s.
PAPER_PROFILES: dict[str, str] = {
    "eps": "0.1*(1-0.9*s)",
    "mu": "(1-s)*exp(-0.1*s**2/(1-s**2))",
    "omega": "4*pi*(1+s**2)",
    "rho": "exp(-s)",
    "nu": "1e-3*(1-0.09*s)",
    "beta": "2-s",
    "gamma": "1e-6*(2-s)",
}

MIN_NODES = 3
MAX_NODES = 100_000


@dataclasses.dataclass(frozen=True)
class ArmParams:
    """One arm instance, sampled on its N+1 joints.

    Attributes:
        nodes: number of links N (joints 0..N); link length l = 1/N.
        s: joint arclengths k/N, shape (N+1,).
        eps: bending elastic constant epsilon(s_k) (paper B_k), shape (N+1,).
        mu: curvature-control penalty mu(s_k), zero on the deactivation set, shape (N+1,).
        omega: maximal curvature omega(s_k); alpha_k = l*omega_k is the maximal joint angle.
        rho: mass density rho(s_k) (mass per unit length).
        nu: curvature-constraint penalty nu(s_k); zero when the curvature bound is dropped.
        beta: environmental friction coefficient beta(s_k).
        gamma: internal friction coefficient gamma(s_k).
        deactivation: the deactivation set I as a tuple of closed intervals (a, b), a <= b;
            a point is (a, a).
        controlled_points: if not empty, mu is zero everywhere but at these joints (Test 4).
        curvature_bound: whether |u| <= 1 is imposed (and nu is in force).
        discretization: "consistent" (dual cells, second order) or "paper" (the literal model).
        cells: the dual-cell integrals of the profiles (consistent only, else None).
        specs: the profile specifications the arrays were sampled from (for :meth:`rescaled`).
    """

    nodes: int
    s: np.ndarray
    eps: np.ndarray
    mu: np.ndarray
    omega: np.ndarray
    rho: np.ndarray
    nu: np.ndarray
    beta: np.ndarray
    gamma: np.ndarray
    deactivation: Deactivation = ()
    controlled_points: tuple = ()
    curvature_bound: bool = True
    discretization: str = DEFAULT_DISCRETIZATION
    cells: "CellIntegrals | None" = dataclasses.field(default=None, compare=False, repr=False)
    specs: dict = dataclasses.field(default=None, compare=False, repr=False)

    @property
    def link_length(self) -> float:
        """l = 1/N (arm length 1)."""
        return 1.0 / self.nodes

    @functools.cached_property
    def coefficients(self) -> "JointCoefficients":
        """The per-joint coefficients of the discrete model every solver reads."""
        if self.discretization == "paper":
            return _paper_coefficients(self)
        if self.cells is None:
            raise InputError("params.cells", None, "a consistent ArmParams needs its cell integrals: build it "
                                                   "with make_params")
        return _consistent_coefficients(self)

    @property
    def alpha(self) -> np.ndarray:
        """Angle gain of the control a_k: theta_k = asin(g_k sin(a_k u_k)) at equilibrium, shape (N+1,).

        "paper": a_k = l omega_k, the maximal joint angle (paper Sec. 2.1); "consistent":
        a_k = W_k = int_{D_k \\ I} omega_bar ds (with g_k = 1, theta_k = W_k u_k).
        """
        return self.coefficients.control_angle

    @property
    def controlled(self) -> np.ndarray:
        """Boolean mask of joints where the control acts and is charged, shape (N+1,)."""
        if self.discretization == "paper":
            return self.mu > 0.0
        return self.coefficients.control_weight > 0.0

    @property
    def omega_bar(self) -> np.ndarray:
        """Equilibrium curvature gain omega_bar = mu*omega/(mu+eps) at the joints (paper eq. reducedstationary)."""
        return self.mu * self.omega / (self.mu + self.eps)

    @property
    def control_gain(self) -> np.ndarray:
        """g_k of the equilibrium sin(theta_k) = g_k sin(a_k u_k): mu/(mu+eps) ("paper"), 1 ("consistent")."""
        return self.coefficients.control_gain

    @property
    def quadrature_weights(self) -> np.ndarray:
        """Trapezoid weights of int_0^1 f ds on the joints (l/2 at both ends), shape (N+1,)."""
        w = np.full(self.nodes + 1, self.link_length)
        w[0] *= 0.5
        w[-1] *= 0.5
        return w

    @property
    def control_weights(self) -> np.ndarray:
        """Weights c_k of 1/2 int_{[0,1]\\I} u^2 ds: "paper" trapezoid weights zeroed where mu = 0;
        "consistent" c_k = |D_k \\ I|."""
        return self.coefficients.control_weight

    @property
    def curvature_lengths(self) -> np.ndarray:
        """Lengths that turn joint angles into curvature, kappa_k = theta_k / length_k: l ("paper"),
        |D_k| ("consistent"; l at the tip joint, whose angle is 0), shape (N+1,)."""
        return self.coefficients.curvature_length

    def with_profiles(self, **changes) -> "ArmParams":
        """A copy with some sampled arrays replaced (shapes are checked).

        "consistent" integrates a replaced profile as the piecewise-linear interpolant of its
        array (second order); :meth:`rescaled` keeps the exact integrals of a scaled profile.
        """
        for name, value in changes.items():
            if name in PROFILE_NAMES and np.shape(value) != (self.nodes + 1,):
                raise InputError(f"params.{name}", np.shape(value), f"expected shape ({self.nodes + 1},)")
        if self.discretization == "paper" or not set(changes) & set(PROFILE_NAMES):
            return dataclasses.replace(self, **changes)
        specs = dict(self.specs)
        specs.update({k: np.asarray(v, dtype=np.float64) for k, v in changes.items() if k in PROFILE_NAMES})
        return self._rebuilt(specs)

    def rescaled(self, **factors: float) -> "ArmParams":
        """A copy with profiles multiplied by constant factors, e.g. ``rescaled(eps=2.0)``."""
        for name, f in factors.items():
            if name not in PROFILE_NAMES:
                raise InputError("profile", name, f"expected one of {', '.join(PROFILE_NAMES)}")
        if self.specs is None:
            raise InputError("params.specs", None, "rescaled needs the profile specs: build the ArmParams with make_params")
        specs = dict(self.specs)
        specs.update({k: ScaledProfile(self.specs[k], float(f)) for k, f in factors.items()})
        return self._rebuilt(specs)

    def with_nodes(self, nodes: int) -> "ArmParams":
        """The same arm (profiles, deactivation set, bound, discretization) on ``nodes`` links.

        The profiles are re-sampled from their specs (an array spec as the piecewise-linear
        interpolant of its samples), so "consistent" keeps the exact cell integrals on the new grid:
        the coarse planning arm of MPC (control/mpc.py) is this at ``plan_nodes``.
        """
        if nodes == self.nodes:
            return self
        if self.specs is None:
            raise InputError("params.specs", None, "with_nodes needs the profile specs: build the ArmParams with make_params")
        specs = {k: (InterpolatedProfile(tuple(np.asarray(v, dtype=np.float64)))
                     if not (callable(v) or isinstance(v, (str, int, float))) else v) for k, v in self.specs.items()}
        return make_params(nodes, **specs, deactivate=[list(x) for x in self.deactivation],
                           controlled_points=self.controlled_points or None, curvature_bound=self.curvature_bound,
                           discretization=self.discretization)

    @functools.cached_property
    def control_centroids(self) -> np.ndarray:
        """Where in s each joint's control acts, shape (N+1,).

        "consistent": the omega_bar-weighted centroid int_{D_k \\ I} s omega_bar ds / W_k of the
        joint's free cell (W_k u_k is the cell's turning angle, so u_k is the control at this point
        to second order; s_k + O(l^2) inside a segment of [0, 1] \\ I, inside the free part of a
        cell cut by I, l/4 + O(l^2) for the base half cell); s_k where the joint has no control.
        "paper": s_k.
        """
        if self.discretization == "paper" or self.cells is None:
            return self.s.copy()
        c = self.cells
        return np.where(c.omega_bar_free > 0.0, c.omega_bar_moment / np.where(c.omega_bar_free > 0.0,
                                                                               c.omega_bar_free, 1.0), self.s)

    def _rebuilt(self, specs: dict) -> "ArmParams":
        return make_params(self.nodes, **specs, deactivate=[list(x) for x in self.deactivation],
                           controlled_points=self.controlled_points or None, curvature_bound=self.curvature_bound,
                           discretization=self.discretization)


@dataclasses.dataclass(frozen=True)
class ScaledProfile:
    """factor x a profile spec (picklable; :meth:`ArmParams.rescaled`)."""

    spec: object
    factor: float

    def __call__(self, s):
        return self.factor * _profile_function(self.spec, "profile")(s)


@dataclasses.dataclass(frozen=True)
class InterpolatedProfile:
    """The piecewise-linear interpolant in s of samples on a uniform grid of [0, 1] (picklable;
    :meth:`ArmParams.with_nodes` of an array profile)."""

    values: tuple

    def __call__(self, s):
        v = np.asarray(self.values, dtype=np.float64)
        return np.interp(s, np.linspace(0.0, 1.0, v.size), v)


@dataclasses.dataclass(frozen=True)
class JointCoefficients:
    """The per-joint coefficients of the discrete energy form, shape (N+1,) each.

    The dynamics' joint potential of joint k (physics/terms.py; c = l^2 sin theta_k on the
    constraint, p = l^2 cos theta_k) is

        bending c^2/(2 l^5) + control_stiffness (sin(a_k u_k) - c/l^2)^2/(2 l)
        + constraint (cos(max_angle) - p/l^2)_+^2 / l^3,

    internal friction internal_friction |e_k|^2/(2 l^3), masses rho_k mass_weight_k; its
    equilibrium is sin theta_k = control_gain_k sin(control_angle_k u_k), which is the static
    solvers' joint relation, with the control cost 1/2 sum control_weight_k u_k^2.
    """

    bending: np.ndarray
    control_stiffness: np.ndarray
    control_angle: np.ndarray
    control_gain: np.ndarray
    control_weight: np.ndarray
    max_angle: np.ndarray
    constraint: np.ndarray
    internal_friction: np.ndarray
    mass_weight: np.ndarray
    curvature_length: np.ndarray


@dataclasses.dataclass(frozen=True)
class CellIntegrals:
    """Integrals of the profiles over the dual cells D_k (k = 0..N-1; row N is 0), shape (N+1,).

    length |D_k|, free_length |D_k \\ I|, compliance int_{D_k} ds / (eps + mu 1_{D_k \\ I}) (the
    bending compliance of the cell; the control stiffens the arm only where it acts), the
    integrals over D_k of omega, nu, gamma and over D_k \\ I of omega_bar = mu omega/(mu + eps) and
    of s omega_bar (omega_bar_moment: where in the cell the control acts, ArmParams.control_centroids).
    """

    length: np.ndarray
    free_length: np.ndarray
    compliance: np.ndarray
    omega: np.ndarray
    omega_bar_free: np.ndarray
    nu: np.ndarray
    gamma: np.ndarray
    omega_bar_moment: np.ndarray | None = None


def _paper_coefficients(p: ArmParams) -> JointCoefficients:
    """The literal model: node samples, full cells (the ghost joint's) everywhere."""
    l = p.link_length
    w = p.quadrature_weights
    mu_eps = p.mu + p.eps
    return JointCoefficients(
        bending=p.eps.copy(), control_stiffness=p.mu.copy(), control_angle=l * p.omega,
        control_gain=p.mu / mu_eps, control_weight=np.where(p.mu > 0.0, w, 0.0), max_angle=l * p.omega,
        constraint=p.nu.copy(), internal_friction=p.gamma.copy(), mass_weight=w, curvature_length=np.full_like(w, l))


def _consistent_coefficients(p: ArmParams) -> JointCoefficients:
    """Dual cells: the potential K_k/2 (sin theta_k - sin(W_k u_k))^2, K_k = 1 / int_{D_k} ds/(eps + mu).

    The continuum's elastic energy is int (eps + mu)/2 (kappa - omega_bar u)^2 ds (the paper's
    B + H up to a u-only term). Its least value over a cell whose curvature turns the tangent by
    theta_k is K_k/2 (theta_k - W_k u_k)^2 with the harmonic K_k above: the arithmetic mean
    would be first order in a cell cut by an end of I, where eps + mu jumps. The equilibrium is
    theta_k = W_k u_k exactly (|W_k u_k| < pi/2), the static relation. The cell scaling with
    kappa = theta_k / |D_k| gives the curvature penalty (cos A_k - cos theta_k)_+^2 nu_k / |D_k|^3
    (A_k = int omega) and the internal friction gamma_k |e_k|^2 / (2 l^2 |D_k|).
    """
    c = p.cells
    l = p.link_length
    n = p.nodes
    length = np.where(c.length > 0.0, c.length, l)
    stiffness = np.zeros(n + 1)
    stiffness[:n] = l / c.compliance[:n]
    zero = np.zeros(n + 1)
    return JointCoefficients(
        bending=zero, control_stiffness=stiffness, control_angle=c.omega_bar_free.copy(),
        control_gain=np.where(c.free_length > 0.0, 1.0, 0.0), control_weight=c.free_length.copy(),
        max_angle=c.omega.copy(), constraint=(c.nu / length) * (l / length) ** 3,
        internal_friction=(c.gamma / length) * (l / length), mass_weight=p.quadrature_weights,
        curvature_length=length)


def sample_profile(spec: ProfileSpec, s: np.ndarray, field: str) -> np.ndarray:
    """Sample one profile on the joints; rejects non-finite values naming ``field``."""
    if callable(spec) and not isinstance(spec, str):
        values = np.broadcast_to(np.asarray(spec(s), dtype=np.float64), s.shape).copy()
    elif isinstance(spec, (str, int, float)) and not isinstance(spec, bool):
        values = parse_expression(spec, field, variables=("s",)).evaluate(s, finite=False)
    else:
        try:
            values = np.asarray(spec, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(field, spec, "expected an expression, a number, a callable or an array") from None
        if values.shape != s.shape:
            raise InputError(field, values.shape, f"array profile must have N+1 = {s.size} values")
        values = values.copy()
    if not np.all(np.isfinite(values)):
        bad = int(np.flatnonzero(~np.isfinite(values))[0])
        raise InputError(field, spec, f"non-finite value at s = {s[bad]:.6g}")
    return values


def parse_deactivation(spec, field: str = "params.deactivate") -> Deactivation:
    """Parse a deactivation set.

    Accepts a string ``"0.35:0.65,0.8"`` (intervals a:b and points, comma separated), or a
    sequence whose items are [a, b] intervals or single numbers (points). Returns a tuple of
    (a, b) pairs with 0 <= a <= b <= 1.
    """
    if spec is None:
        return ()
    items: list[tuple[float, float]] = []
    if isinstance(spec, str):
        text = spec.strip()
        if not text:
            return ()
        for part in text.split(","):
            part = part.strip()
            try:
                if ":" in part:
                    a, b = (float(x) for x in part.split(":"))
                else:
                    a = b = float(part)
            except ValueError:
                raise InputError(field, spec, f"cannot read {part!r} as an interval a:b or a point") from None
            items.append((a, b))
    else:
        try:
            seq = list(spec)
        except TypeError:
            raise InputError(field, spec, "expected intervals [a, b] or points") from None
        for item in seq:
            if isinstance(item, (int, float)) and not isinstance(item, bool):
                items.append((float(item), float(item)))
            else:
                try:
                    a, b = (float(x) for x in item)
                except (TypeError, ValueError):
                    raise InputError(field, spec, f"item {item!r} is neither [a, b] nor a point") from None
                items.append((a, b))
    for a, b in items:
        if not (np.isfinite(a) and np.isfinite(b)) or a < 0.0 or b > 1.0 or a > b:
            raise InputError(field, spec, f"interval [{a}, {b}] must satisfy 0 <= a <= b <= 1")
    return tuple(items)


def deactivation_mask(deactivation: Deactivation, s: np.ndarray, *, field: str = "params.deactivate",
                      warn: bool = True) -> np.ndarray:
    """Joints inside the closed set I; an off-grid point is snapped to the nearest joint (warns if ``warn``)."""
    n = s.size - 1
    mask = np.zeros(s.size, dtype=bool)
    tol = 1e-9
    for a, b in deactivation:
        if b - a > tol:
            mask |= (s >= a - tol) & (s <= b + tol)
        else:
            k = int(round(a * n))
            if warn and abs(k / n - a) > tol:
                warnings.warn(f"{field}: point {a} is not a joint at N = {n}; snapped to s = {k / n:.6g}", stacklevel=3)
            mask[k] = True
    return mask


def complement_of_points(points: Sequence[float], s: np.ndarray) -> np.ndarray:
    """Mask of joints NOT at the given points (for 'all but the points' sets, paper Test 4)."""
    n = s.size - 1
    keep = np.zeros(s.size, dtype=bool)
    for p in points:
        k = int(round(p * n))
        if abs(k / n - p) > 1e-9:
            warnings.warn(f"control point {p} is not a joint at N = {n}; snapped to s = {k / n:.6g}", stacklevel=3)
        keep[k] = True
    return ~keep


def make_params(
    nodes: int = 50,
    *,
    eps: ProfileSpec = PAPER_PROFILES["eps"],
    mu: ProfileSpec = PAPER_PROFILES["mu"],
    omega: ProfileSpec = PAPER_PROFILES["omega"],
    rho: ProfileSpec = PAPER_PROFILES["rho"],
    nu: ProfileSpec = PAPER_PROFILES["nu"],
    beta: ProfileSpec = PAPER_PROFILES["beta"],
    gamma: ProfileSpec = PAPER_PROFILES["gamma"],
    deactivate=None,
    controlled_points: Sequence[float] | None = None,
    curvature_bound: bool = True,
    discretization: str = DEFAULT_DISCRETIZATION,
) -> ArmParams:
    """Sample the profiles on N+1 joints and apply the deactivation set.

    Args:
        nodes: number of links N (>= 3).
        eps, mu, omega, rho, nu, beta, gamma: profiles (expression in s, number, callable, array).
        deactivate: the set I where mu = 0 (see :func:`parse_deactivation`).
        controlled_points: alternatively, the only joints where mu is kept (paper Test 4:
            "all but the points 0, 0.25, 0.5, 0.75"); combined with ``deactivate`` by union of I.
        curvature_bound: if False, |u| <= 1 is not imposed and nu = 0 (docs/conventions.md).
        discretization: "consistent" (dual cells, second order; default) or "paper" (the
            literal model of the paper, first order), see the module docstring.
    """
    discretization = check_discretization(discretization)
    if isinstance(nodes, bool) or not isinstance(nodes, (int, np.integer)):
        raise InputError("nodes", nodes, "expected an integer number of links")
    if not MIN_NODES <= int(nodes) <= MAX_NODES:
        raise InputError("nodes", nodes, f"need {MIN_NODES} <= N <= {MAX_NODES}")
    n = int(nodes)
    s = np.linspace(0.0, 1.0, n + 1)
    sampled = {}
    for name, spec in zip(PROFILE_NAMES, (eps, mu, omega, rho, nu, beta, gamma)):
        sampled[name] = sample_profile(spec, s, f"params.{name}")
    for name in ("mu", "nu", "beta", "gamma"):
        if np.any(sampled[name] < 0):
            raise InputError(f"params.{name}", _spec_text(locals()[name]), "must be >= 0 on [0, 1]")
    for name in ("eps", "rho", "omega"):
        if np.any(sampled[name] <= 0):
            raise InputError(f"params.{name}", _spec_text(locals()[name]), "must be > 0 on [0, 1]")
    deactivation = parse_deactivation(deactivate)
    mask = deactivation_mask(deactivation, s, warn=discretization == "paper")  # "consistent": points are null sets
    points: tuple = ()
    if controlled_points is not None:
        points = tuple(sorted(float(p) for p in controlled_points))
        for p in points:
            if not 0.0 <= p <= 1.0:
                raise InputError("params.controlled_points", list(points), "points must lie in [0, 1]")
        mask |= complement_of_points(points, s)
    sampled["mu"] = np.where(mask, 0.0, sampled["mu"])
    if not curvature_bound:
        sampled["nu"] = np.zeros_like(s)
    specs = dict(zip(PROFILE_NAMES, (eps, mu, omega, rho, nu, beta, gamma)))
    cells = None
    if discretization == "consistent":
        cells = cell_integrals(specs, n, deactivation, points, bool(curvature_bound))
    return ArmParams(nodes=n, s=s, deactivation=deactivation, controlled_points=points,
                     curvature_bound=bool(curvature_bound), discretization=discretization, cells=cells,
                     specs=specs, **sampled)


def check_discretization(value, field: str = "discretization") -> str:
    """The discretization name, or InputError naming ``field``."""
    if value not in DISCRETIZATIONS:
        raise InputError(field, value, f"expected one of {', '.join(DISCRETIZATIONS)}")
    return value


def _profile_function(spec: ProfileSpec, field: str) -> Callable[[np.ndarray], np.ndarray]:
    """f(s) of a profile spec at any s in [0, 1]; an array spec is its piecewise-linear interpolant."""
    if callable(spec) and not isinstance(spec, str):
        return lambda x: np.broadcast_to(np.asarray(spec(x), dtype=np.float64), np.shape(x))
    if isinstance(spec, (str, int, float)) and not isinstance(spec, bool):
        expr = parse_expression(spec, field, variables=("s",))
        return lambda x: np.broadcast_to(expr.evaluate(x, finite=False), np.shape(x))
    values = np.asarray(spec, dtype=np.float64)
    nodes = np.linspace(0.0, 1.0, values.size)
    return lambda x: np.interp(x, nodes, values)


def _subtract_intervals(a: np.ndarray, b: np.ndarray, intervals) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Pieces (cell index, lo, hi) of the cells [a_k, b_k] minus the closed intervals (points are null sets)."""
    pieces = [(np.arange(a.size), a.copy(), b.copy())]
    for lo_i, hi_i in sorted(intervals):
        if hi_i <= lo_i:
            continue
        out = []
        for idx, lo, hi in pieces:
            left_hi = np.minimum(hi, lo_i)  # the part below the interval
            right_lo = np.maximum(lo, hi_i)  # the part above it
            keep_left = left_hi > lo
            keep_right = hi > right_lo
            out.append((idx[keep_left], lo[keep_left], left_hi[keep_left]))
            out.append((idx[keep_right], right_lo[keep_right], hi[keep_right]))
        pieces = out
    return pieces


def _integrate_pieces(functions: dict, pieces, size: int, fields: dict) -> dict[str, np.ndarray]:
    """sum over pieces of Gauss-Legendre integrals of f(s) into cell rows; returns {name: (size,)}."""
    x, w = np.polynomial.legendre.leggauss(GAUSS_POINTS)
    idx = np.concatenate([p[0] for p in pieces])
    lo = np.concatenate([p[1] for p in pieces])
    hi = np.concatenate([p[2] for p in pieces])
    half = 0.5 * (hi - lo)
    pts = (0.5 * (hi + lo))[:, None] + half[:, None] * x[None, :]
    weights = half[:, None] * w[None, :]
    values = {name: f(pts) for name, f in functions.items()}
    values["s"] = pts
    for name, v in values.items():
        if not np.all(np.isfinite(v)):
            bad = pts[~np.isfinite(v)][0]
            raise InputError(fields.get(name, f"params.{name}"), "<profile>", f"non-finite value at s = {bad:.6g}")
    out = {}
    for name, integrand in fields.items():
        total = np.zeros(size)
        np.add.at(total, idx, np.sum(integrand(values) * weights, axis=1) if callable(integrand)
                  else np.sum(values[integrand] * weights, axis=1))
        out[name] = total
    return out


def cell_integrals(specs: dict, nodes: int, deactivation: Deactivation, controlled_points: tuple,
                   curvature_bound: bool) -> CellIntegrals:
    """The dual-cell integrals of the consistent discretization (exact to round-off for smooth profiles).

    D_k = [s_k - l/2, s_k + l/2] ∩ [0, 1] for k = 0..N-1. I is the deactivation intervals (its
    points are null sets, they change no integral). With controlled points (paper Test 4: I is
    all of [0, 1] but the points, a null set of controls) the control acts on the dual cells of
    the points' joints instead, minus the deactivation intervals: a point control is the control
    of its joint's cell.
    """
    n = nodes
    l = 1.0 / n
    s = np.linspace(0.0, 1.0, n + 1)[:n]
    a = np.maximum(s - 0.5 * l, 0.0)
    b = s + 0.5 * l
    functions = {name: _profile_function(specs[name], f"params.{name}") for name in ("eps", "mu", "omega", "nu", "gamma")}
    whole = _integrate_pieces(functions, [(np.arange(n), a, b)], n + 1, {
        "omega": "omega", "nu": "nu", "gamma": "gamma", "compliance": lambda v: 1.0 / v["eps"]})
    intervals = [(lo, hi) for lo, hi in deactivation if hi > lo]
    if controlled_points:
        keep = np.zeros(n, dtype=bool)
        for point in controlled_points:
            k = int(round(point * n))
            if k < n:
                keep[k] = True
        pieces = [(idx[keep[idx]], lo[keep[idx]], hi[keep[idx]]) for idx, lo, hi in _subtract_intervals(a, b, intervals)]
    else:
        pieces = _subtract_intervals(a, b, intervals)
    pieces = [p for p in pieces if p[0].size] or [(np.zeros(0, dtype=int), np.zeros(0), np.zeros(0))]
    free = _integrate_pieces(functions, pieces, n + 1, {
        "omega_bar_free": lambda v: v["mu"] * v["omega"] / (v["mu"] + v["eps"]),
        "omega_bar_moment": lambda v: v["s"] * v["mu"] * v["omega"] / (v["mu"] + v["eps"]),
        "free_length": lambda v: np.ones_like(v["mu"]),
        "compliance": lambda v: 1.0 / (v["eps"] + v["mu"]) - 1.0 / v["eps"],  # where the control stiffens the arm
    })
    length = np.zeros(n + 1)
    length[:n] = b - a
    nu = whole["nu"] if curvature_bound else np.zeros(n + 1)
    return CellIntegrals(length=length, free_length=free["free_length"],
                         compliance=whole["compliance"] + free["compliance"], omega=whole["omega"],
                         omega_bar_free=free["omega_bar_free"], nu=nu, gamma=whole["gamma"],
                         omega_bar_moment=free["omega_bar_moment"])


def _spec_text(spec):
    return spec if isinstance(spec, (str, int, float)) else "<array or callable>"


def morphology_profiles(radius: ProfileSpec, *, density: float, max_force: float, elastic_constant: float,
                        nodes: int = 50) -> dict[str, np.ndarray]:
    """rho and omega from a body of radius d(s) (paper end of Sec. 2).

    rho(s) = pi rho_v d(s)^2 and omega(s) = F_max / (e d(s)); returns arrays sampled on the
    joints of an N-link arm, ready to pass to :func:`make_params`.
    """
    s = np.linspace(0.0, 1.0, nodes + 1)
    d = sample_profile(radius, s, "morphology.radius")
    if np.any(d <= 0):
        raise InputError("morphology.radius", radius, "must be > 0 on [0, 1]")
    for name, v in (("density", density), ("max_force", max_force), ("elastic_constant", elastic_constant)):
        if not v > 0:
            raise InputError(f"morphology.{name}", v, "must be > 0")
    return {"rho": np.pi * density * d**2, "omega": max_force / (elastic_constant * d)}


def stack(params_list: Sequence[ArmParams], name: str) -> np.ndarray:
    """Stack one profile of several same-N instances into a (B, N+1) array."""
    n = {p.nodes for p in params_list}
    if len(n) != 1:
        raise InputError("batch.nodes", sorted(n), "all instances of a batch need the same N")
    return np.stack([getattr(p, name) for p in params_list])
