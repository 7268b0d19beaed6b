"""Arm parameters: the seven profiles sampled on the joints, the deactivation set, validation.

Profiles (paper Tables 4 and 5, CONVENTIONS section 2) are given as expression strings in s,
numbers, callables of an array s, or arrays of length N+1, and sampled at the joints
s_k = k l, l = 1/N, k = 0..N. The deactivation set I (closed intervals and points) zeroes mu
there (paper Remark "Deactivated controls"); where mu = 0 the control has no effect and no cost.

Every array attribute of :class:`ArmParams` has shape (N+1,), dtype float64, arm length 1.
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Callable, Sequence, Union

import numpy as np

from .errors import InputError
from .expressions import parse_expression

ProfileSpec = Union[str, float, int, Callable, Sequence[float], np.ndarray]
Deactivation = tuple  # tuple of (a, b) intervals; a point is (a, a)

PROFILE_NAMES = ("eps", "mu", "omega", "rho", "nu", "beta", "gamma")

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

    @property
    def link_length(self) -> float:
        """l = 1/N (arm length 1)."""
        return 1.0 / self.nodes

    @property
    def alpha(self) -> np.ndarray:
        """Maximal joint turning angle alpha_k = l*omega_k (paper Sec. 2.1), shape (N+1,)."""
        return self.link_length * self.omega

    @property
    def controlled(self) -> np.ndarray:
        """Boolean mask of joints where the control acts (mu_k > 0), shape (N+1,)."""
        return self.mu > 0.0

    @property
    def omega_bar(self) -> np.ndarray:
        """Equilibrium curvature gain omega_bar = mu*omega/(mu+eps) (paper eq. reducedstationary)."""
        return self.mu * self.omega / (self.mu + self.eps)

    @property
    def control_gain(self) -> np.ndarray:
        """mu/(mu+eps): at equilibrium sin(theta_k) = control_gain_k * sin(alpha_k u_k)."""
        return self.mu / (self.mu + self.eps)

    @property
    def quadrature_weights(self) -> np.ndarray:
        """Trapezoid weights of int_0^1 f ds on the joints (l/2 at both ends), shape (N+1,)."""
        w = np.full(self.nodes + 1, self.link_length)
        w[0] *= 0.5
        w[-1] *= 0.5
        return w

    @property
    def control_weights(self) -> np.ndarray:
        """Weights of 1/2 int_{[0,1]\\I} u^2 ds: trapezoid weights, zero where mu = 0."""
        return np.where(self.controlled, self.quadrature_weights, 0.0)

    def with_profiles(self, **changes) -> "ArmParams":
        """A copy with some sampled arrays replaced (shapes are checked)."""
        for name, value in changes.items():
            if name in PROFILE_NAMES and np.shape(value) != (self.nodes + 1,):
                raise InputError(f"params.{name}", np.shape(value), f"expected shape ({self.nodes + 1},)")
        return dataclasses.replace(self, **changes)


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


def deactivation_mask(deactivation: Deactivation, s: np.ndarray, *, field: str = "params.deactivate") -> np.ndarray:
    """Joints inside the closed set I; an off-grid point is snapped to the nearest joint (warns)."""
    n = s.size - 1
    mask = np.zeros(s.size, dtype=bool)
    tol = 1e-9
    for a, b in deactivation:
        if b - a > tol:
            mask |= (s >= a - tol) & (s <= b + tol)
        else:
            k = int(round(a * n))
            if abs(k / n - a) > tol:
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
) -> ArmParams:
    """Sample the profiles on N+1 joints and apply the deactivation set.

    Args:
        nodes: number of links N (>= 3).
        eps, mu, omega, rho, nu, beta, gamma: profiles (expression in s, number, callable, array).
        deactivate: the set I where mu = 0 (see :func:`parse_deactivation`).
        controlled_points: alternatively, the only joints where mu is kept (paper Test 4:
            "all but the points 0, 0.25, 0.5, 0.75"); combined with ``deactivate`` by union of I.
        curvature_bound: if False, |u| <= 1 is not imposed and nu = 0 (CONVENTIONS section 3).
    """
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
    mask = deactivation_mask(deactivation, s)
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
    return ArmParams(nodes=n, s=s, deactivation=deactivation, controlled_points=points,
                     curvature_bound=bool(curvature_bound), **sampled)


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
