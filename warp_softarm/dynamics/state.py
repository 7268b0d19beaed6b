"""States and controls of a batch.

State: positions ``q`` and velocities ``qd``, Warp arrays (B, N+1) of vec2 (arm length 1,
time unit of the model), joint 0 is the clamp at the origin. Controls: u on the joints, either
time-constant, shape (N+1,) or (B, N+1), or :class:`TabulatedControl`, samples on a time grid,
linear in t between samples and held constant outside it. On the device a control is
``u_values`` (Bu, M, N+1) and ``u_times`` (M,), M = 1 for a time-constant control; Bu = 1 or B
and kernels read row ``arm % Bu``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import warp as wp

from warp_softarm.model.equilibrium import positions_from_turning_angles
from warp_softarm.errors import InputError
from warp_softarm.model.params import ArmParams
from warp_softarm.model.precision import types_of


@dataclasses.dataclass
class TabulatedControl:
    """u(s_k, t) on a time grid.

    Attributes:
        times: sample times, strictly increasing, shape (M,).
        values: u at the samples, shape (M, N+1) (shared) or (B, M, N+1) (per instance).
    """

    times: np.ndarray
    values: np.ndarray

    def __post_init__(self):
        self.times = np.asarray(self.times, dtype=np.float64)
        self.values = np.asarray(self.values, dtype=np.float64)
        if self.times.ndim != 1 or self.times.size < 1:
            raise InputError("control.times", self.times.shape, "expected a 1-D array of sample times")
        if np.any(np.diff(self.times) <= 0):
            raise InputError("control.times", "...", "sample times must be strictly increasing")
        if self.values.ndim == 2:
            self.values = self.values[None]
        if self.values.ndim != 3 or self.values.shape[1] != self.times.size:
            raise InputError("control.values", self.values.shape, "expected (M, N+1) or (B, M, N+1)")
        if not np.all(np.isfinite(self.values)):
            raise InputError("control.values", "...", "non-finite control value")

    def at(self, t) -> np.ndarray:
        """u at times t (any shape) -> shape t.shape + (Bu, N+1), linear interpolation."""
        t = np.asarray(t, dtype=np.float64)
        if self.times.size == 1:
            return np.broadcast_to(self.values[:, 0], t.shape + self.values[:, 0].shape).copy()
        idx = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, self.times.size - 2)
        w = np.clip((t - self.times[idx]) / (self.times[idx + 1] - self.times[idx]), 0.0, 1.0)
        lo = np.moveaxis(self.values[:, idx], 0, -2)
        hi = np.moveaxis(self.values[:, idx + 1], 0, -2)
        return (1.0 - w)[..., None, None] * lo + w[..., None, None] * hi


def as_tabulated(control, nodes: int) -> TabulatedControl:
    """Normalize a control (number, (N+1,), (B, N+1) or TabulatedControl) to TabulatedControl."""
    if isinstance(control, TabulatedControl):
        tab = control
    else:
        u = np.asarray(control, dtype=np.float64)
        if u.ndim == 0:
            u = np.full(nodes + 1, float(u))
        if u.ndim == 1:
            u = u[None]
        if u.ndim != 2:
            raise InputError("control", u.shape, "expected (N+1,), (B, N+1) or a TabulatedControl")
        tab = TabulatedControl(np.zeros(1), u[:, None, :])
    if tab.values.shape[-1] != nodes + 1:
        raise InputError("control", tab.values.shape, f"the joint axis must have N+1 = {nodes + 1} values")
    return tab


@dataclasses.dataclass
class ArmState:
    """Positions and velocities of a batch.

    Attributes:
        q: (B, N+1) vec2 joint positions; q[:, 0] = (0, 0).
        qd: (B, N+1) vec2 joint velocities; qd[:, 0] = 0.
    """

    q: wp.array
    qd: wp.array

    def numpy(self) -> tuple[np.ndarray, np.ndarray]:
        """(q, qd) as (B, N+1, 2) float64 arrays."""
        return (np.asarray(self.q.numpy(), dtype=np.float64).reshape(self.q.shape + (2,)),
                np.asarray(self.qd.numpy(), dtype=np.float64).reshape(self.qd.shape + (2,)))


def initial_positions(params: ArmParams, batch: int, initial_kappa=None) -> np.ndarray:
    """Rest shape from an initial curvature profile kappa(s_k): theta_k = length_k kappa_k, theta_N = 0
    (length_k = ``params.curvature_lengths``: l, or the dual cell |D_k| in "consistent").

    ``initial_kappa`` is None (straight, hanging along -y), an array (N+1,) or (B, N+1).
    Returns (B, N+1, 2) float64.
    """
    n = params.nodes
    if initial_kappa is None:
        kappa = np.zeros((1, n + 1))
    else:
        kappa = np.asarray(initial_kappa, dtype=np.float64)
        if kappa.ndim == 1:
            kappa = kappa[None]
        if kappa.ndim != 2 or kappa.shape[1] != n + 1:
            raise InputError("initial.kappa", kappa.shape, f"expected (N+1,) or (B, N+1) with N+1 = {n + 1}")
        if kappa.shape[0] not in (1, batch):
            raise InputError("initial.kappa", kappa.shape, f"leading dimension must be 1 or B = {batch}")
        if not np.all(np.isfinite(kappa)):
            raise InputError("initial.kappa", "...", "non-finite value")
    theta = params.curvature_lengths * kappa
    theta[:, -1] = 0.0
    q = positions_from_turning_angles(theta, params.link_length)
    return np.broadcast_to(q, (batch, n + 1, 2)).copy()


def make_state(q: np.ndarray, qd: np.ndarray | None, *, precision="float64", device: str = "cpu") -> ArmState:
    """Upload (B, N+1, 2) positions (and velocities, default zero) as an ArmState."""
    T = types_of(precision)
    q = np.ascontiguousarray(q, dtype=T.np_dtype)
    qd = np.zeros_like(q) if qd is None else np.ascontiguousarray(qd, dtype=T.np_dtype)
    return ArmState(q=wp.array(q, dtype=T.vec2, device=device), qd=wp.array(qd, dtype=T.vec2, device=device))


# ------------------------------------------------------------------ grid transfer (MPC's coarse plan)
#: control_transfer: a source joint acts when its free cell |D_k \ I| exceeds this fraction of l.
ACTING_CELL_FRACTION = 1e-9


def _link_overlaps(n: int, nodes: int) -> np.ndarray:
    """(nodes, n): the fraction of coarse link J = [J/nodes, (J+1)/nodes] that fine link j covers."""
    a = np.arange(n + 1) / n
    A = np.arange(nodes + 1) / nodes
    lo = np.maximum(A[:-1, None], a[None, :-1])
    hi = np.minimum(A[1:, None], a[None, 1:])
    return np.clip(hi - lo, 0.0, None) * nodes


def restrict_state(q: np.ndarray, v: np.ndarray, nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """A state (q, v) of an N-link arm, (..., N+1, 2), on an arm of ``nodes`` links (same length 1).

    The restriction of MPC's coarse plan (control/mpc.py): the plant's measured state on the
    planning arm. From the N links' angles phi_j (unwrapped along the arm) and angular rates
    w_j = d_j x (v_{j+1} - v_j) / l^2:

    * the new link angles Phi_J are phi interpolated linearly, as a function of the links'
      mid-arclengths (j + 1/2) / N, at the new links' mid-arclengths (a second-order rule; exact
      where two midpoints coincide): under a static control the consistent discretization's link
      angle is the continuum angle at the link's midpoint, so a fine equilibrium restricts to
      the coarse one up to the controls' O(L^2) cell-quadrature difference;
    * the new rates Omega_J are the means of w over the new links (each fine link weighted by
      the length it shares with the new one; second order too): a mean, not a sample, so the
      fine arm's fast short-wave motion, which the coarse arm cannot carry, is averaged out
      instead of aliased onto a few coarse links (sampled rates made the N = 50 plant's loop
      with a 10-link plan unstable, docs/control.md);

    then the positions and velocities are rebuilt link by link,

        Q_0 = V_0 = 0,  Q_{J+1} = Q_J + L e(Phi_J),  V_{J+1} = V_J + L Omega_J e(Phi_J)^perp,

    so every new link has exactly length L = 1/nodes and G(Q) V = 0 holds exactly (the velocities
    are tangent to the inextensibility constraints). ``nodes`` = N gives (q, v) back to round-off.
    Tested: tests/test_mpc.py (second order in ``nodes``; exact constraints; the identity).
    """
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    n = q.shape[-2] - 1
    if isinstance(nodes, bool) or not isinstance(nodes, (int, np.integer)) or not 1 <= nodes:
        raise InputError("nodes", nodes, "expected a positive integer number of links")
    d = np.diff(q, axis=-2)
    dv = np.diff(v, axis=-2)
    l2 = np.sum(d * d, axis=-1)
    phi = np.unwrap(np.arctan2(d[..., 1], d[..., 0]), axis=-1)
    rate = (d[..., 0] * dv[..., 1] - d[..., 1] * dv[..., 0]) / l2
    m_fine = (np.arange(n) + 0.5) / n
    m_coarse = (np.arange(nodes) + 0.5) / nodes
    # linear interpolation in s as one matrix (np.interp's rule, constant beyond the end links)
    weights = np.stack([np.interp(m_coarse, m_fine, e) for e in np.eye(n)], axis=-1)  # (nodes, n)
    Phi = phi @ weights.T
    Omega = rate @ _link_overlaps(n, nodes).T
    L = 1.0 / nodes
    e = np.stack([np.cos(Phi), np.sin(Phi)], axis=-1)
    e_perp = np.stack([-np.sin(Phi), np.cos(Phi)], axis=-1)
    shape = q.shape[:-2] + (nodes + 1, 2)
    Q, V = np.zeros(shape), np.zeros(shape)
    Q[..., 1:, :] = np.cumsum(L * e, axis=-2)
    V[..., 1:, :] = np.cumsum((L * Omega)[..., None] * e_perp, axis=-2)
    return Q, V


def control_transfer(source: ArmParams, target: ArmParams) -> np.ndarray:
    """The linear map of a control on ``source``'s joints to ``target``'s, (N_t+1, N_s+1): u_t = M @ u_s.

    Each controlled target joint takes the piecewise-linear interpolant of the source's controls
    at the points where they act (``ArmParams.control_centroids``), within the segment of
    [0, 1] \\ I that holds it: controls on the other side of a deactivated interval, and the
    meaningless values of uncontrolled joints, never enter (mixing them in would be first order).
    Beyond the segment's first and last source centroid the nearest value is held (the joints
    there turn the arm by O(l) in all, so positions stay second order). Uncontrolled target joints
    get 0. A convex combination: |u_t| <= max |u_s|, the curvature bound is kept. MPC prolongs the
    coarse plan to the plant with it (and carries the plant's control to the plan the other way).
    """
    if source.discretization != target.discretization:
        raise InputError("discretization", target.discretization, f"the two arms differ ({source.discretization})")
    if source.controlled_points or target.controlled_points:
        raise InputError("params.controlled_points", source.controlled_points or target.controlled_points,
                         "a control on isolated points has no grid transfer (plan on the plant's grid)")
    cs, ct = source.control_centroids, target.control_centroids
    # a source joint whose free cell is a round-off sliver (a cell edge on an end of I: W_k ~ 1e-17)
    # is controlled in name only: its u moves nothing, so its value is arbitrary and must not enter
    acts = source.controlled & (source.control_weights > ACTING_CELL_FRACTION * source.link_length)
    on_s, on_t = np.flatnonzero(acts), np.flatnonzero(target.controlled)
    if on_s.size == 0:
        return np.zeros((target.nodes + 1, source.nodes + 1))
    # the segments of [0, 1] \ I: a point's segment is the number of deactivated intervals below it
    ends = sorted(b for a, b in source.deactivation if b > a)
    seg_s = np.searchsorted(ends, cs[on_s], side="right")
    seg_t = np.searchsorted(ends, ct[on_t], side="right")
    M = np.zeros((target.nodes + 1, source.nodes + 1))
    for seg in np.unique(seg_t):
        rows = on_t[seg_t == seg]
        cols = on_s[seg_s == seg]
        if cols.size == 0:  # no source control in this segment (a cell wider than the segment): the nearest one
            cols = on_s[[int(np.argmin(np.abs(cs[on_s] - np.mean(ct[rows]))))]]
        order = np.argsort(cs[cols])
        cols = cols[order]
        for j, c in enumerate(cols):
            basis = np.zeros(cols.size)
            basis[j] = 1.0
            M[rows, c] = np.interp(ct[rows], cs[cols], basis)
    return M
