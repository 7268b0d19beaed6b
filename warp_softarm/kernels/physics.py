"""Physics terms of the discrete arm as small ``@wp.func``'s, one per term (paper Sec. 2.1).

Everything here is pure (no array writes) and generic in the precision: :func:`physics` builds
the functions once per :class:`~warp_softarm.precision.Precision` (closures over the scalar and
vec2 aliases) and caches them. The fused rollout kernel (:mod:`.rollout`) and the per-step
kernels of a taped rollout (:mod:`.step`) are both built from these functions, so a gradient
of a taped rollout differentiates exactly the physics the plain rollout integrates.

Notation (CONVENTIONS section 1): l = 1/N, d_k = q_k - q_{k-1}, clamp ghost d_0 = (0, -l),
c_k = d_k x d_{k+1} (= l^2 sin theta_k on the constraint), p_k = d_k . d_{k+1}. The joint
potential of joint k (k = 0..N-1) is

    V_k = G_k/l^3 + B_k/(2 l^5) + H_k/(2 l),
    G_k = nu_k (cos alpha_k - p_k/l^2)_+^2,  B_k = eps_k c_k^2,  H_k = mu_k (sin(alpha_k u_k) - c_k/l^2)^2.

Joint N is left out: with the tip ghost d_{N+1} = d_N its c_N is identically 0, its p_N = |d_N|^2
= l^2 keeps G_N inactive, and H_N = mu_N sin^2(alpha_N u_N) does not depend on q, so V_N exerts
no force (it is only a constant in the reported energy, which we drop).
"""


import types as _pytypes

import warp as wp

from ..precision import as_precision, types_of
from .factory import kernel_factory


def physics(precision):
    """Cached per Precision (strings and enums share one build)."""
    return _physics(as_precision(precision))


@kernel_factory
def _physics(precision) -> _pytypes.SimpleNamespace:
    """The physics functions and the JointParams struct for one precision (cached)."""
    T = types_of(precision)
    R, V = T.real, T.vec2

    @wp.struct
    class JointParams:
        """Per-joint model data of one instance (row k of a (P, N+1) array; model.py fills it).

        inv_mass: 1/m_k (0 at the clamp k = 0); mass: m_k = rho_k w_k (trapezoid w_k);
        eps, mu, nu: bending, control and curvature-constraint penalties; alpha = l omega_k;
        cos_alpha = cos(alpha_k); beta_w = beta_k w_k (environmental friction per joint);
        gamma: internal friction; u_weight: weight of u_k^2 in J_u (trapezoid, 0 where mu = 0);
        u_bound: |u| is clipped to this (1, or 1e30 when the curvature bound is dropped).
        """

        inv_mass: R
        mass: R
        eps: R
        mu: R
        nu: R
        alpha: R
        cos_alpha: R
        beta_w: R
        gamma: R
        u_weight: R
        u_bound: R

    @wp.func
    def cross2(a: V, b: V) -> R:
        """a x b = a_x b_y - a_y b_x (CONVENTIONS section 1)."""
        return a[0] * b[1] - a[1] * b[0]

    @wp.func
    def clamp_ghost_link(link_length: R) -> V:
        """d_0 = q_0 - q_{-1} = (0, -l): the clamped base tangent (CONVENTIONS section 1)."""
        return V(R(0.0), -link_length)

    @wp.func
    def link_vector(q: wp.array2d(dtype=V), arm: int, k: int, link_length: R) -> V:
        """d_k = q_k - q_{k-1} for k >= 1, d_0 = (0, -l) (paper Sec. 2.1 ghost joint q_{-1})."""
        if k == 0:
            return V(R(0.0), -link_length)
        return q[arm, k] - q[arm, k - 1]

    @wp.func
    def control_target(u: R, alpha: R, u_bound: R) -> R:
        """sin(alpha_k u_k), u clipped to [-u_bound, u_bound] (CONVENTIONS section 4)."""
        return wp.sin(alpha * wp.clamp(u, -u_bound, u_bound))

    @wp.func
    def bending_potential(c: R, eps: R, link_length: R) -> R:
        """B_k/(2 l^5) = eps_k (d_k x d_{k+1})^2 / (2 l^5) (paper Sec. 2.1)."""
        l2 = link_length * link_length
        return R(0.5) * eps * c * c / (l2 * l2 * link_length)

    @wp.func
    def bending_dc(c: R, eps: R, link_length: R) -> R:
        """d/dc_k of B_k/(2 l^5) = eps_k c_k / l^5."""
        l2 = link_length * link_length
        return eps * c / (l2 * l2 * link_length)

    @wp.func
    def control_potential(c: R, mu: R, target: R, link_length: R) -> R:
        """H_k/(2 l) = mu_k (sin(alpha_k u_k) - c_k/l^2)^2 / (2 l) (CONVENTIONS section 1)."""
        r = target - c / (link_length * link_length)
        return R(0.5) * mu * r * r / link_length

    @wp.func
    def control_dc(c: R, mu: R, target: R, link_length: R) -> R:
        """d/dc_k of H_k/(2 l) = -mu_k (sin(alpha_k u_k) - c_k/l^2) / l^3."""
        l2 = link_length * link_length
        return -mu * (target - c / l2) / (l2 * link_length)

    @wp.func
    def curvature_constraint_potential(p: R, nu: R, cos_alpha: R, link_length: R) -> R:
        """G_k/l^3 = nu_k (cos alpha_k - d_k.d_{k+1}/l^2)_+^2 / l^3 (paper Sec. 2.1)."""
        l2 = link_length * link_length
        g = wp.max(cos_alpha - p / l2, R(0.0))
        return nu * g * g / (l2 * link_length)

    @wp.func
    def curvature_constraint_dp(p: R, nu: R, cos_alpha: R, link_length: R) -> R:
        """d/dp_k of G_k/l^3 = -2 nu_k (cos alpha_k - p_k/l^2)_+ / l^5."""
        l2 = link_length * link_length
        g = wp.max(cos_alpha - p / l2, R(0.0))
        return R(-2.0) * nu * g / (l2 * l2 * link_length)

    @wp.func
    def joint_potential(a: V, b: V, jp: JointParams, target: R, link_length: R) -> R:
        """V_k(d_k = a, d_{k+1} = b) = G_k/l^3 + B_k/(2 l^5) + H_k/(2 l)."""
        c = cross2(a, b)
        p = wp.dot(a, b)
        return (curvature_constraint_potential(p, jp.nu, jp.cos_alpha, link_length)
                + bending_potential(c, jp.eps, link_length)
                + control_potential(c, jp.mu, target, link_length))

    @wp.func
    def joint_gradients(a: V, b: V, jp: JointParams, target: R, link_length: R):
        """(dV_k/dd_k, dV_k/dd_{k+1}) by the chain rule through c = a x b and p = a . b."""
        c = cross2(a, b)
        p = wp.dot(a, b)
        dc = bending_dc(c, jp.eps, link_length) + control_dc(c, jp.mu, target, link_length)
        dp = curvature_constraint_dp(p, jp.nu, jp.cos_alpha, link_length)
        # d(a x b)/da = (b_y, -b_x), d(a x b)/db = (-a_y, a_x); d(a.b)/da = b, d(a.b)/db = a.
        ga = V(dc * b[1] + dp * b[0], -dc * b[0] + dp * b[1])
        gb = V(-dc * a[1] + dp * a[0], dc * a[0] + dp * a[1])
        return ga, gb

    @wp.func
    def internal_friction_rate(e: V, gamma: R, link_length: R) -> V:
        """dR/de_k = gamma_k e_k / l^3; R = sum_k gamma_k |e_k|^2/(2 l^3), e_k = d'_{k+1} - d'_k."""
        return e * (gamma / (link_length * link_length * link_length))

    @wp.func
    def environmental_friction(v: V, beta_w: R) -> V:
        """-beta_k w_k qdot_k (paper eq. sysintro, -beta q_t, trapezoid weight w_k)."""
        return -beta_w * v

    @wp.func
    def constraint_force(sigma_k: R, d_k: V, link_length: R) -> V:
        """Force of link k's tension on q_k: -sigma_k d_k / l (from -F_k/(2 l), paper Sec. 2.1)."""
        return -(sigma_k / link_length) * d_k

    return _pytypes.SimpleNamespace(
        types=T, real=R, vec2=V, JointParams=JointParams,
        cross2=cross2, clamp_ghost_link=clamp_ghost_link, link_vector=link_vector,
        control_target=control_target,
        bending_potential=bending_potential, bending_dc=bending_dc,
        control_potential=control_potential, control_dc=control_dc,
        curvature_constraint_potential=curvature_constraint_potential,
        curvature_constraint_dp=curvature_constraint_dp,
        joint_potential=joint_potential, joint_gradients=joint_gradients,
        internal_friction_rate=internal_friction_rate, environmental_friction=environmental_friction,
        constraint_force=constraint_force,
    )
