"""Device arrays of the arm parameters and the stable-step rule.

:class:`Model` holds one row of :class:`JointParams` per joint for P instances, shape (P, N+1);
P is 1 (shared by the whole batch) or B (one row per instance), and kernels read row
``arm % P`` (STYLE.md, MuJoCo Warp convention).

Mass lumping (a decision the paper leaves open): m_k = rho_k w_k with trapezoid weights
w_0 = w_N = l/2, w_k = l otherwise. The kinetic energy sum 1/2 m_k |qdot_k|^2 is then the
trapezoid rule of 1/2 int rho |q_t|^2 ds (second order), and the tip joint carries half a
cell; the base joint is clamped, its mass never enters. Environmental friction uses the same
weights (beta_k w_k). The paper's m_k = l rho_k at the tip would add lrho_N/2 of spurious tip
mass, a first-order error.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import numpy as np
import warp as wp

from warp_softarm.errors import InputError
from warp_softarm.physics.terms import physics
from warp_softarm.model.params import ArmParams
from warp_softarm.model.precision import Precision, as_precision, types_of

#: Velocity Verlet on an undamped oscillator is stable for h omega < 2. The estimate below counts
#: the curvature-constraint penalty as if it were active everywhere, which makes it a lower bound
#: of the measured limit (paper parameters, violent controls u = +-1, sin 6s, steps: the first
#: unstable step is 1.34x, 1.34x, 1.21x the estimate at N = 25, 50, 100; docs/dynamics.md), so
#: the estimate is used as it is.
STEP_SAFETY = 1.0
#: Largest eigenvalue of the squared second-difference operator (D2^T D2) on a chain.
_STENCIL_EIGEN = 16.0


@dataclasses.dataclass
class Model:
    """Parameters of a batch on the device.

    Attributes:
        params: the P ArmParams (P = 1 or B).
        precision: the Precision of the arrays.
        nodes: N (links); all instances share it.
        link_length: l = 1/N (arm length 1).
        joint: (P, N+1) array of JointParams (see physics/terms.py).
        device: Warp device string.
    """

    params: list
    precision: Precision
    nodes: int
    link_length: float
    joint: wp.array
    device: str


def joint_table(params: ArmParams) -> dict[str, np.ndarray]:
    """The JointParams fields of one instance as float64 arrays of shape (N+1,).

    Both discretizations fill the same table from :attr:`ArmParams.coefficients`; every kernel
    path reads its coefficients from it.
    """
    c = params.coefficients
    w = c.mass_weight
    mass = params.rho * w
    inv_mass = 1.0 / mass
    inv_mass[0] = 0.0  # the clamp q_0 = (0, 0) never moves
    return {
        "inv_mass": inv_mass,
        "mass": mass,
        "eps": c.bending,
        "mu": c.control_stiffness,
        "nu": c.constraint,
        "alpha": c.control_angle,
        "cos_alpha": np.cos(c.max_angle),
        "beta_w": params.beta * w,
        "gamma": c.internal_friction,
        "u_weight": c.control_weight,
        "u_bound": np.full(params.nodes + 1, 1.0 if params.curvature_bound else 1e30),
    }


def build_model(params: ArmParams | Sequence[ArmParams], *, precision="float64", device: str = "cpu") -> Model:
    """Upload the parameters of one instance or of a batch (same N) as a (P, N+1) struct array."""
    plist = [params] if isinstance(params, ArmParams) else list(params)
    if not plist:
        raise InputError("params", params, "need at least one ArmParams")
    for p in plist:
        if not isinstance(p, ArmParams):
            raise InputError("params", type(p).__name__, "expected ArmParams")
    nodes = {p.nodes for p in plist}
    if len(nodes) != 1:
        raise InputError("batch.nodes", sorted(nodes), "all instances of a batch need the same N")
    prec = as_precision(precision)
    P = physics(prec)
    dtype = P.JointParams.numpy_dtype()
    n = plist[0].nodes
    table = np.zeros((len(plist), n + 1), dtype=dtype)
    for i, p in enumerate(plist):
        for name, values in joint_table(p).items():
            table[name][i] = values
    joint = wp.array(table, dtype=P.JointParams, device=device)
    return Model(params=plist, precision=prec, nodes=n, link_length=1.0 / n, joint=joint, device=device)


@dataclasses.dataclass(frozen=True)
class StepEstimate:
    """The stable internal step and why.

    Attributes:
        omega_max: largest natural frequency estimate (1/time), sqrt(16 k_eff / (l^3 m)).
        damping_ratio: zeta of the fastest mode from beta and gamma (explicit friction).
        stable_step: velocity Verlet limit 2/omega (sqrt(1+zeta^2) - zeta).
        step: chosen h = STEP_SAFETY * stable_step (before rounding to the output interval).
        limiting_joint: the joint index where the estimate is largest.
    """

    omega_max: float
    damping_ratio: float
    stable_step: float
    step: float
    limiting_joint: int

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def estimate_stable_step(params: ArmParams | Sequence[ArmParams]) -> StepEstimate:
    """Stiffness estimate of the discrete arm (linearized about the straight/controlled shape).

    A joint's turning angle theta_k ~ (second difference of the transverse displacement)/l, so
    the bending, control and (active) curvature-constraint terms give a stiffness
    16 k_eff,k / l^3 on the transverse displacement of a joint of mass m_k, with
    k_eff = eps + mu + 2 nu sin^2(alpha) / l^2 (the last term only matters where the
    curvature bound is reached, kept to be safe). The internal friction gamma/l^3 and beta
    are treated explicitly and lower the limit through the damping ratio.
    """
    plist = [params] if isinstance(params, ArmParams) else list(params)
    best = None
    for p in plist:
        l = p.link_length
        t = joint_table(p)
        c = p.coefficients
        k_eff = c.bending + c.control_stiffness + 2.0 * c.constraint * np.sin(c.max_angle) ** 2 / l**2
        # a joint's stencil spans its neighbours: take the stiffest of k-1, k, k+1
        k_win, g_win = _window_max(k_eff), _window_max(c.internal_friction)
        inv_m = t["inv_mass"][1:]
        omega2 = _STENCIL_EIGEN * k_win[1:] / l**3 * inv_m
        rate = _STENCIL_EIGEN * g_win[1:] / l**3 * inv_m + t["beta_w"][1:] * inv_m
        j = int(np.argmax(omega2))
        omega = math.sqrt(float(omega2[j]))
        zeta = float(np.max(rate)) / (2.0 * omega)
        h = 2.0 / omega * (math.sqrt(1.0 + zeta**2) - zeta)
        if best is None or h < best.stable_step:
            best = StepEstimate(omega, zeta, h, STEP_SAFETY * h, j + 1)
    return best


def _window_max(x: np.ndarray) -> np.ndarray:
    """max(x_{k-1}, x_k, x_{k+1}) without wrapping around the ends."""
    y = x.copy()
    y[1:] = np.maximum(y[1:], x[:-1])
    y[:-1] = np.maximum(y[:-1], x[1:])
    return y


def choose_substeps(dt: float, estimate: "StepEstimate | AccurateStep") -> int:
    """Internal steps per output interval: ceil(dt / h_chosen) (either integrator's rule)."""
    return max(1, int(math.ceil(dt / estimate.step - 1e-9)))


def numpy_dtype(precision) -> type:
    """The NumPy dtype of ``precision``."""
    return types_of(precision).np_dtype


#: Roots beta_m L of 1 + cos b cosh b = 0: the clamped-free beam's modes omega_m = beta_m^2 sqrt(EI/rho).
CANTILEVER_ROOTS = (1.8751040687, 4.6940911330, 7.8547574382)
#: The implicit step resolves the cantilever's first RESOLVED_MODES modes ...
RESOLVED_MODES = 3
#: ... to this relative frequency error: the midpoint/trapezoid rule turns omega into
#: omega (1 - (omega h)^2/12 + ...) and keeps amplitudes, so (omega_3 h)^2 / 12 <= PHASE_TOL.
PHASE_TOL = 1e-3


@dataclasses.dataclass(frozen=True)
class AccurateStep:
    """The implicit integrator's internal step, chosen for accuracy (not stability).

    Attributes:
        omega_resolved: frequency of the highest mode resolved (cantilever mode RESOLVED_MODES with
            the stiffest EI and the lightest rho of the arm: an upper bound of the true one).
        phase_tol: the relative frequency error allowed on that mode.
        step: h = sqrt(12 phase_tol) / omega_resolved (before rounding to the output interval).
        stiffest_mode: the explicit scheme's omega_max (what the implicit one does not resolve).
    """

    omega_resolved: float
    phase_tol: float
    step: float
    stiffest_mode: float

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def estimate_accurate_step(params: ArmParams | Sequence[ArmParams], phase_tol: float = PHASE_TOL) -> AccurateStep:
    """The accuracy rule of the implicit integrator (docs/dynamics.md): resolve the slow modes.

    The continuum's mode m has omega_m = beta_m^2 sqrt(EI/rho) whatever N, so the step does not
    shrink as l -> 0 (cost O(N) per simulated second). EI is the joint's bending + control
    stiffness (the cell stiffness in "consistent"; its base half cell, which doubles it, is left
    out), taken at its largest, and rho at its smallest, which overestimates omega_m. Modes above
    omega_resolved (the stiff bending/control modes near the base, the tension waves, an active
    curvature penalty) are not resolved: the scheme keeps their amplitude and lowers their
    frequency to below pi/h.
    """
    plist = [params] if isinstance(params, ArmParams) else list(params)
    omega = 0.0
    for p in plist:
        c = p.coefficients
        ei = float(np.max((c.bending + c.control_stiffness)[1:]))
        rho = float(np.min(p.rho))
        omega = max(omega, CANTILEVER_ROOTS[RESOLVED_MODES - 1] ** 2 * math.sqrt(max(ei, 1e-300) / rho))
    h = math.sqrt(12.0 * phase_tol) / omega
    return AccurateStep(omega, float(phase_tol), h, estimate_stable_step(plist).omega_max)
