"""The discrete equilibrium shared by the dynamics and the static solvers (docs/conventions.md section 1).

Under a time-constant control u the discrete arm's equilibrium minimizes, joint by joint, the
joint potential over the turning angle theta_k, which gives

    sin(theta_k) = g_k sin(a_k u_k)       (ArmParams.control_gain, ArmParams.alpha)

("paper": g = mu/(mu+eps), a = l omega; "consistent": g = 1, a = W_k, so theta_k = W_k u_k),
and theta_k = 0 where the control does not act (uncontrolled joints are straight). theta_N = 0 always (ghost
joint q_{N+1} = q_N + d_N). Positions follow by summing link directions from the clamp
q_0 = (0, 0) with the base tangent (0, -1). These NumPy functions are the reference that the
Warp kernels of :mod:`warp_softarm.statics.reach` and the dynamics' settling tests are checked against.
Shapes: leading batch axes are allowed everywhere; the joint axis is last (before the xy axis).
"""

from __future__ import annotations

import numpy as np

from warp_softarm.model.params import ArmParams

BASE_ANGLE = -0.5 * np.pi  # phi(0): the arm hangs along -y


def equilibrium_turning_angles(params: ArmParams, u: np.ndarray) -> np.ndarray:
    """theta_k = asin(g_k sin(a_k u_k)); shape of u (..., N+1), same out."""
    u = np.asarray(u, dtype=np.float64)
    if params.curvature_bound:
        u = np.clip(u, -1.0, 1.0)
    sin_theta = params.control_gain * np.sin(params.alpha * u)
    theta = np.arcsin(np.clip(sin_theta, -1.0, 1.0))
    theta = np.where(params.controlled, theta, 0.0)
    theta[..., -1] = 0.0
    return theta


def link_angles(theta: np.ndarray) -> np.ndarray:
    """Angle phi of each link d_1..d_N: phi_j = -pi/2 + sum_{i<j} theta_i; shape (..., N)."""
    return BASE_ANGLE + np.cumsum(theta[..., :-1], axis=-1)


def positions_from_turning_angles(theta: np.ndarray, link_length: float) -> np.ndarray:
    """Joint positions q_0..q_N from turning angles theta_0..theta_N; shape (..., N+1, 2)."""
    phi = link_angles(theta)
    steps = link_length * np.stack([np.cos(phi), np.sin(phi)], axis=-1)
    q = np.zeros(theta.shape + (2,))
    q[..., 1:, :] = np.cumsum(steps, axis=-2)
    return q


def turning_angles_from_positions(q: np.ndarray, link_length: float) -> np.ndarray:
    """Signed turning angles theta_k from d_k to d_{k+1} (ghosts included); shape (..., N+1)."""
    q = np.asarray(q, dtype=np.float64)
    d = np.diff(q, axis=-2)  # d_1..d_N
    ghost = np.zeros(q.shape[:-2] + (1, 2))
    ghost[..., 0, 1] = -link_length  # d_0 = q_0 - q_{-1} = (0, -l)
    d = np.concatenate([ghost, d], axis=-2)  # d_0..d_N
    a, b = d[..., :-1, :], d[..., 1:, :]
    cross = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    dot = np.sum(a * b, axis=-1)
    theta = np.zeros(q.shape[:-1])
    theta[..., :-1] = np.arctan2(cross, dot)
    return theta


def equilibrium_shape(params: ArmParams, u: np.ndarray) -> np.ndarray:
    """Joint positions of the equilibrium under the time-constant control u; (..., N+1, 2)."""
    return positions_from_turning_angles(equilibrium_turning_angles(params, u), params.link_length)


def signed_curvature(theta: np.ndarray, lengths) -> np.ndarray:
    """Discrete signed curvature kappa_k = theta_k / length_k at the joints (tends to dphi/ds).

    ``lengths``: ``ArmParams.curvature_lengths`` (l in "paper", the dual cell |D_k| in
    "consistent"), or a scalar l.
    """
    return np.asarray(theta) / np.asarray(lengths)
