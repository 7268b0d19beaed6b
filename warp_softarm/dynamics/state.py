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
