"""Reduced coordinates of the arm's state: link angles and their rates.

The clamp holds q_0 = (0, 0); link k (1..N) has the direction t(phi_k) = (cos phi_k, sin phi_k)
and length l, so

    q_k = sum_{j<=k} l t(phi_j),      qdot_k = sum_{j<=k} l omega_j t(phi_j)^perp,   t^perp = (-sin, cos),

is an exactly inextensible state with velocities tangent to the constraints for every (phi, omega)
in R^2N. The inverse reads them off a full state: phi_k = atan2(d_k), omega_k = d_k x ddot_k / |d_k|^2
(d_k = q_k - q_{k-1}). A state produced by the RATTLE rollouts satisfies the constraints to
round-off, so ``full_state(reduced_state(q, v))`` returns it to ~1e-13.

The multiple-shooting transcription (control/shooting.py) uses them as the interval states, so
that every iterate is a state of the arm; restriction of a plant's state to a coarser planning
arm can use them too.
"""

from __future__ import annotations

import numpy as np


def wrap_angle(a):
    """a mod 2 pi in (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=np.float64), 2.0 * np.pi)


def reduced_state(q, v) -> tuple[np.ndarray, np.ndarray]:
    """(phi, omega), each (..., N), of a full state q, v (..., N+1, 2)."""
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    d = np.diff(q, axis=-2)
    dd = np.diff(v, axis=-2)
    phi = np.arctan2(d[..., 1], d[..., 0])
    omega = (d[..., 0] * dd[..., 1] - d[..., 1] * dd[..., 0]) / np.sum(d * d, axis=-1)
    return phi, omega


def full_state(phi, omega, link_length: float) -> tuple[np.ndarray, np.ndarray]:
    """(q, v), each (..., N+1, 2), of link angles and rates (..., N); q_0 = (0, 0), qdot_0 = 0."""
    phi = np.asarray(phi, dtype=np.float64)
    omega = np.asarray(omega, dtype=np.float64)
    c, s = np.cos(phi), np.sin(phi)
    shape = phi.shape[:-1] + (phi.shape[-1] + 1, 2)
    q = np.zeros(shape)
    v = np.zeros(shape)
    q[..., 1:, 0] = np.cumsum(link_length * c, axis=-1)
    q[..., 1:, 1] = np.cumsum(link_length * s, axis=-1)
    v[..., 1:, 0] = np.cumsum(-link_length * omega * s, axis=-1)
    v[..., 1:, 1] = np.cumsum(link_length * omega * c, axis=-1)
    return q, v


def state_vector(phi, omega) -> np.ndarray:
    """(phi, omega) stacked as one vector (..., 2N): the shooting intervals' state."""
    return np.concatenate([np.asarray(phi), np.asarray(omega)], axis=-1)


def split_state(s) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`state_vector`."""
    s = np.asarray(s, dtype=np.float64)
    n = s.shape[-1] // 2
    return s[..., :n], s[..., n:]


def state_difference(a, b) -> np.ndarray:
    """a - b of two state vectors (..., 2N), the angles' difference wrapped to (-pi, pi]."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    n = a.shape[-1] // 2
    d = a - b
    d[..., :n] = wrap_angle(d[..., :n])
    return d
