"""The dynamic problem's definitions: the weights and parts of J, the control grid and the step.

    J(u) = a_q int_0^T |q(1,t) - q*|^2 dt + a_u int_0^T int_{[0,1]\\I} u^2 ds dt + a_v J_v(T) (+ a_g int G dt),

``Weights`` (a_q, a_u, a_v, a_g), ``Parts`` (the terms per instance), the control grid's default
spacing (``CONTROL_DT``, :func:`default_control_dt`) and the control rollouts' internal step
(:func:`control_substeps`). :class:`warp_softarm.control.adjoint.DynamicObjective` evaluates J and
its gradient from them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from warp_softarm.physics.table import estimate_stable_step

#: Default spacing of the control time grid (s): u(s, t) is linear in t between samples this far
#: apart. On the output grid (1 ms) the optimizer of the paper's dynamic Test 2 whips the arm into
#: motions the stability-limited step does not resolve (kinetic energy up to 29 against 2.8; J =
#: 190 at 13 internal steps per ms but 558 at 26) and its gradient is rough (|dJ/du| ~ 1e39).
#: With 10 ms samples J changes by 0.06% when the step is halved, but L-BFGS crawls: 50 ms samples
#: (a 10 Hz control bandwidth, above the arm's slow physics of a few Hz) reach far lower J in the
#: same iterations on Test 2 (J = 72.1 after 30, 55.8 after 100, against 160.1 and 116.6 with 10 ms;
#: 25 ms: 106.4 and 65.5; 100 ms: 79.6 and 70.6) and on a second target (0.5, -0.5: 103.8 against
#: 220.6 after 60); halving the step then moves J by 0.025% (docs/control.md).
CONTROL_DT = 0.05


#: Internal step of the control rollouts as a fraction of the explicit stability limit. The optimizer
#: drives the arm where the limit itself (simulate's choice) makes J depend on the step: on the
#: paper's dynamic Test 2 a u^d optimized at the limit (12 substeps) has J = 160.78 there and 161.81
#: at 24 after 30 iterations (0.6%), 137.46 against 141.44 after 100 (2.9%); optimized at half the
#: limit (24), J = 160.06 there and 160.18 at 48 (0.07%). docs/control.md.
CONTROL_STEP_SAFETY = 0.5


def control_substeps(dt: float, params) -> int:
    """Internal steps per output interval of a control rollout: h <= CONTROL_STEP_SAFETY x the limit."""
    limit = estimate_stable_step(params).stable_step
    return max(1, int(math.ceil(dt / (CONTROL_STEP_SAFETY * limit) - 1e-9)))


def default_control_dt(T: float, dt: float) -> float:
    """The largest multiple of dt that is at most CONTROL_DT and divides T (at least dt)."""
    n = int(round(T / dt))
    ratio = max(1, min(n, int(CONTROL_DT / dt + 1e-9)))
    while n % ratio:
        ratio -= 1
    return ratio * dt


@dataclasses.dataclass(frozen=True)
class Weights:
    """Weights of the terms: a_q (tip-target distance), a_u (control), a_v (final kinetic) and a_g
    (the grasp functional's state term integrated in time, dynamic grasping; 0 otherwise)."""

    distance: float
    control: float = 0.5
    kinetic: float = 1.0
    grasp: float = 0.0

    @classmethod
    def paper(cls, tau: float) -> "Weights":
        return cls(distance=1.0 / (2.0 * tau))


@dataclasses.dataclass
class Parts:
    """Per-arm values (B,): int_Jq = int |q(1,t)-q*|^2 dt, int_Ju = int int u^2 ds dt,
    Jv_final = J_v(T), int_Jg = int G(q(t)) dt (G = 1/(2 tau) int dist^2 (chi_in + mu0 chi_out) ds,
    dynamic grasping; zeros otherwise); total_J = a_q int_Jq + a_u int_Ju + a_v Jv_final + a_g int_Jg."""

    int_Jq: np.ndarray
    int_Ju: np.ndarray
    Jv_final: np.ndarray
    total_J: np.ndarray
    int_Jg: np.ndarray = None

    def __post_init__(self):
        if self.int_Jg is None:
            self.int_Jg = np.zeros_like(np.asarray(self.total_J, dtype=np.float64))

    def row(self, i: int) -> dict:
        return {k: float(getattr(self, k)[i]) for k in ("int_Jq", "int_Ju", "Jv_final", "total_J")}

    def take(self, rows) -> "Parts":
        return Parts(*(getattr(self, f.name)[rows] for f in dataclasses.fields(self)))


def _segment_weights(times: np.ndarray, t: np.ndarray):
    """lo, hi, w of linear interpolation u(t) = (1-w) u[lo] + w u[hi] (held outside the grid),
    the rule of dynamics/kernels/rollout.py control_segment."""
    m = times.size
    if m == 1:
        z = np.zeros(t.shape, dtype=np.int64)
        return z, z, np.zeros(t.shape)
    lo = np.clip(np.searchsorted(times, t, side="right") - 1, 0, m - 2)
    w = np.clip((t - times[lo]) / (times[lo + 1] - times[lo]), 0.0, 1.0)
    return lo, lo + 1, w
