"""Physics terms of the discrete arm, each written once (paper Sec. 2.1).

Notation (docs/conventions.md section 1): l = 1/N, d_k = q_k - q_{k-1}, clamp ghost d_0 = (0, -l),
c_k = d_k x d_{k+1} (= l^2 sin theta_k on the constraint), p_k = d_k . d_{k+1}. The joint
potential of joint k (k = 0..N-1) is

    V_k = G_k/l^3 + B_k/(2 l^5) + H_k/(2 l),
    G_k = nu_k (cos alpha_k - p_k/l^2)_+^2,  B_k = eps_k c_k^2,  H_k = mu_k (sin(alpha_k u_k) - c_k/l^2)^2.

Joint N is left out: with the tip ghost d_{N+1} = d_N its c_N is identically 0, its p_N = |d_N|^2
= l^2 keeps G_N inactive, and H_N = mu_N sin^2(alpha_N u_N) does not depend on q, so V_N exerts
no force (it is only a constant in the reported energy, which we drop). Friction is the Rayleigh
function sum_k gamma_k |e_k|^2/(2 l^3) + sum_k beta_k w_k |qdot_k|^2/2, e_k = d'_{k+1} - d'_k.

Every term gives what the solvers need: its value, its first and its second derivative in its
argument (c, p; the control term also its mixed derivative in the target sin(alpha u)). The
friction terms are quadratic: their rates are linear in the velocities, which is what lets the
fused adjoint apply the (symmetric) friction stencil to adjoint rows.

The terms are generic ``@wp.func``'s, so one definition serves every path: a value argument is
one arm's scalar (or vec2 for the friction rates) or a ``wp.vec`` holding K arms' values, one per
lane (the vector-lane rollout, :mod:`.rollout_groups`), and ``jp`` is a row of the JointParams
table or its lane version (the same fields, one lane per arm). A product of two per-arm values is
:func:`times` (``*`` on one arm, ``wp.cw_mul`` lane by lane); coefficients are read from the table
only. The joint assembly (``joint_dc_dp``, ``joint_second_derivatives``, ``joint_dc_dtarget``)
is the one place that lists the joint terms: the one-arm rollout, the vector lanes, the taped
step (through Warp's autodiff), the fused adjoint (the Hessian-vector product) and the
observables all go through it, so a new joint term is one edit here plus its tests
(tests/test_model_terms.py).
"""


import functools
import types as _pytypes
from typing import Any

import warp as wp

from warp_softarm.model.precision import as_precision, types_of
from warp_softarm.physics.factory import kernel_factory


def precision_factory(build):
    """kernel_factory of a build whose first argument is a precision: strings and Precision enums
    share one build (two builds of one precision would carry two JointParams struct types)."""
    cached = kernel_factory(build)

    @functools.wraps(build)
    def factory(precision, *args):
        return cached(as_precision(precision), *args)

    factory.cache_clear = cached.cache_clear
    return factory


@precision_factory
def physics(precision) -> _pytypes.SimpleNamespace:
    """The physics functions and the JointParams struct for one precision (cached)."""
    T = types_of(precision)
    R, V = T.real, T.vec2
    Lanes = wp.types.vector(length=Any, dtype=R)

    @wp.struct
    class JointParams:
        """Per-joint model data of one instance (row k of a (P, N+1) array; physics/table.py fills it).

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

    # ------------------------------------------------------------ per-arm arithmetic (one arm or K lanes)

    @wp.func
    def times(a: R, x: R):
        """a x of one arm."""
        return a * x

    @wp.func
    def times(a: R, x: V):
        """A coefficient of one arm times a vec2 of that arm."""
        return a * x

    @wp.func
    def times(a: Lanes, x: Lanes):
        """a x lane by lane (lanes never mix)."""
        return wp.cw_mul(a, x)

    @wp.func
    def divide_by(x: R, s: R):
        """x / s of one arm."""
        return x / s

    @wp.func
    def divide_by(x: Lanes, s: R):
        """x / s on lanes as a product with 1/s: s is shared, so its reciprocal is hoisted out of the loops."""
        return x * (R(1.0) / s)

    @wp.func
    def positive_part(x: R):
        return wp.max(x, R(0.0))

    @wp.func
    def positive_part(x: Lanes):
        return wp.max(x, type(x)())

    @wp.func
    def is_positive(x: R):
        """1 where x > 0: the branch Warp's autodiff of wp.max(x, 0) takes (x = 0 counts as inactive)."""
        return wp.where(x > R(0.0), R(1.0), R(0.0))

    @wp.func
    def is_positive(x: Lanes):
        on = type(x)()
        for i in range(len(x)):
            if x[i] > R(0.0):
                on[i] = R(1.0)
        return on

    @wp.func
    def square_root(x: R):
        return wp.sqrt(x)

    @wp.func
    def square_root(x: Lanes):
        r = type(x)()
        for i in range(len(x)):
            r[i] = wp.sqrt(x[i])
        return r

    @wp.func
    def zero_like(x: R):
        """0 of one arm's type."""
        return R(0.0)

    @wp.func
    def zero_like(x: Lanes):
        return type(x)()

    @wp.func
    def splat(x: R, s: R):
        """The shared value s as one arm's value."""
        return s

    @wp.func
    def splat(x: Lanes, s: R):
        """The shared value s in every lane."""
        return type(x)(s)

    @wp.func
    def reciprocal(x: R):
        return R(1.0) / x

    @wp.func
    def reciprocal(x: Lanes):
        return wp.cw_div(type(x)(R(1.0)), x)

    @wp.func
    def cross_xy(ax: Any, ay: Any, bx: Any, by: Any):
        """a x b = a_x b_y - a_y b_x by components (one arm or lanes)."""
        return times(ax, by) - times(ay, bx)

    @wp.func
    def dot_xy(ax: Any, ay: Any, bx: Any, by: Any):
        return times(ax, bx) + times(ay, by)

    # ------------------------------------------------------------ geometry of one arm

    @wp.func
    def cross2(a: V, b: V) -> R:
        """a x b = a_x b_y - a_y b_x (docs/conventions.md section 1)."""
        return a[0] * b[1] - a[1] * b[0]

    @wp.func
    def clamp_ghost_link(link_length: R) -> V:
        """d_0 = q_0 - q_{-1} = (0, -l): the clamped base tangent (docs/conventions.md section 1)."""
        return V(R(0.0), -link_length)

    @wp.func
    def link_vector(q: wp.array2d(dtype=V), arm: int, k: int, link_length: R) -> V:
        """d_k = q_k - q_{k-1} for k >= 1, d_0 = (0, -l) (paper Sec. 2.1 ghost joint q_{-1})."""
        if k == 0:
            return clamp_ghost_link(link_length)
        return q[arm, k] - q[arm, k - 1]

    # ------------------------------------------------------------ control input u(s_k, t)

    @wp.func
    def control_segment(u_times: wp.array(dtype=R), t: R):
        """Index lo and weight w with u(t) = (1-w) u[lo] + w u[lo+1] (linear in t, held outside)."""
        m = u_times.shape[0]
        lo = int(0)
        w = R(0.0)
        if m > 1:
            if t >= u_times[m - 1]:
                lo = m - 2
                w = R(1.0)
            elif t > u_times[0]:
                hi = m - 1
                while hi - lo > 1:
                    mid = (lo + hi) // 2
                    if u_times[mid] <= t:
                        lo = mid
                    else:
                        hi = mid
                w = (t - u_times[lo]) / (u_times[lo + 1] - u_times[lo])
        return lo, w

    @wp.func
    def control_at(u: wp.array3d(dtype=R), ua: int, lo: int, hi: int, w: R, k: int) -> R:
        """u(s_k, t) = (1-w) u[lo] + w u[hi]; a single sample is time-constant."""
        if u.shape[1] == 1:
            return u[ua, 0, k]
        return (R(1.0) - w) * u[ua, lo, k] + w * u[ua, hi, k]

    @wp.func
    def control_target(u: R, alpha: R, u_bound: R) -> R:
        """sin(alpha_k u_k), u clipped to [-u_bound, u_bound] (docs/conventions.md section 4)."""
        return wp.sin(alpha * wp.clamp(u, -u_bound, u_bound))

    @wp.func
    def control_target_at(jp: Any, u: wp.array3d(dtype=R), ua: int, lo: int, hi: int, w: R, k: int) -> R:
        """The target of joint k at u(t) = (1-w) u[lo] + w u[hi] (jp: joint k's row of one arm)."""
        return control_target(control_at(u, ua, lo, hi, w, k), jp.alpha, jp.u_bound)

    @wp.func
    def control_target_du(u: R, alpha: R, u_bound: R) -> R:
        """d sin(alpha clip(u))/du, with the subgradient Warp's autodiff of wp.clamp takes (-b <= u < b)."""
        if u >= -u_bound and u < u_bound:
            return alpha * wp.cos(alpha * u)
        return R(0.0)

    @wp.func
    def control_target_du_is_smooth(u: R, alpha: R, u_bound: R) -> int:
        """1 where control_target_du_smooth gives control_target_du at every u between two such samples:
        |u| <= (1 - 1e-6) u_bound (strictly inside the clip, with room for the interpolation's rounding in float32)
        and |alpha u| <= 1 (cos(alpha u) >= 0.54: the square root's error below 4 ulp)."""
        if wp.abs(u) <= (R(1.0) - R(1e-6)) * u_bound and wp.abs(alpha * u) <= R(1.0):
            return 1
        return 0

    @wp.func
    def control_target_du_smooth(target: Any, alpha: Any):
        """control_target_du inside the clip from the target s = sin(alpha u) itself: alpha cos(alpha u) =
        alpha sqrt((1 - s)(1 + s)) where cos(alpha u) > 0 (control_target_du_is_smooth); one arm or lanes.

        No second libm call per lane, joint and step in the fused adjoints, which store the targets
        (fused_adjoint.next_control_interval has the measurement)."""
        one = splat(target, R(1.0))
        return times(alpha, square_root(times(one - target, one + target)))

    # ------------------------------------------------------------ bending B_k/(2 l^5), in c

    @wp.func
    def bending_potential(c: Any, jp: Any, link_length: R):
        """eps_k c_k^2 / (2 l^5) (paper Sec. 2.1)."""
        l2 = link_length * link_length
        return divide_by(times(times(R(0.5) * jp.eps, c), c), l2 * l2 * link_length)

    @wp.func
    def bending_dc(c: Any, jp: Any, link_length: R):
        """eps_k c_k / l^5."""
        l2 = link_length * link_length
        return divide_by(times(jp.eps, c), l2 * l2 * link_length)

    @wp.func
    def bending_dc2(c: Any, jp: Any, link_length: R):
        """eps_k / l^5."""
        l2 = link_length * link_length
        return divide_by(jp.eps, l2 * l2 * link_length)

    # ------------------------------------------------------------ control H_k/(2 l), in c and the target

    @wp.func
    def control_potential(c: Any, target: Any, jp: Any, link_length: R):
        """mu_k (sin(alpha_k u_k) - c_k/l^2)^2 / (2 l) (docs/conventions.md section 1)."""
        r = target - divide_by(c, link_length * link_length)
        return divide_by(times(times(R(0.5) * jp.mu, r), r), link_length)

    @wp.func
    def control_dc(c: Any, target: Any, jp: Any, link_length: R):
        """-mu_k (sin(alpha_k u_k) - c_k/l^2) / l^3 = mu_k c_k/l^5 - mu_k sin(alpha_k u_k)/l^3."""
        l2 = link_length * link_length
        # expanded: the factored form makes LLVM's SLP vectorizer split the vector-lane rollout's
        # lanes (its force pass ran 1.8x slower in float32)
        return divide_by(times(jp.mu, c), l2 * l2 * link_length) - divide_by(times(jp.mu, target), l2 * link_length)

    @wp.func
    def control_dc2(c: Any, target: Any, jp: Any, link_length: R):
        """mu_k / l^5."""
        l2 = link_length * link_length
        return divide_by(jp.mu, l2 * l2 * link_length)

    @wp.func
    def control_dc_dtarget(c: Any, target: Any, jp: Any, link_length: R):
        """-mu_k / l^3."""
        return divide_by(-jp.mu, link_length * link_length * link_length)

    # ------------------------------------------------------------ curvature-constraint penalty G_k/l^3, in p

    @wp.func
    def curvature_constraint_gap(p: Any, jp: Any, link_length: R):
        """cos alpha_k - p_k/l^2 (the penalty acts where it is > 0, |theta_k| > alpha_k)."""
        return jp.cos_alpha - divide_by(p, link_length * link_length)

    @wp.func
    def curvature_constraint_potential(p: Any, jp: Any, link_length: R):
        """nu_k (cos alpha_k - p_k/l^2)_+^2 / l^3 (paper Sec. 2.1)."""
        g = positive_part(curvature_constraint_gap(p, jp, link_length))
        return divide_by(times(times(jp.nu, g), g), link_length * link_length * link_length)

    @wp.func
    def curvature_constraint_dp(p: Any, jp: Any, link_length: R):
        """-2 nu_k (cos alpha_k - p_k/l^2)_+ / l^5."""
        l2 = link_length * link_length
        g = positive_part(curvature_constraint_gap(p, jp, link_length))
        return divide_by(times(R(-2.0) * jp.nu, g), l2 * l2 * link_length)

    @wp.func
    def curvature_constraint_dp2(p: Any, jp: Any, link_length: R):
        """2 nu_k / l^7 where the penalty is active, else 0."""
        l2 = link_length * link_length
        on = is_positive(curvature_constraint_gap(p, jp, link_length))
        return divide_by(times(R(2.0) * jp.nu, on), l2 * l2 * l2 * link_length)

    # ------------------------------------------------------------ friction (Rayleigh terms, quadratic)

    @wp.func
    def internal_friction_dissipation(e: V, jp: Any, link_length: R):
        """gamma_k |e_k|^2 / (2 l^3), e_k = d'_{k+1} - d'_k (one arm)."""
        return R(0.5) * divide_by(jp.gamma, link_length * link_length * link_length) * wp.dot(e, e)

    @wp.func
    def internal_friction_rate(e: Any, jp: Any, link_length: R):
        """gamma_k e_k / l^3 (e a vec2 of one arm, or one component in lanes); linear in e."""
        # gamma e first: gamma/l^3 first (one value used twice on lanes) scalarized the lanes' friction pass
        return divide_by(times(jp.gamma, e), link_length * link_length * link_length)

    @wp.func
    def environmental_dissipation(v: V, jp: Any):
        """beta_k w_k |qdot_k|^2 / 2 (one arm)."""
        return R(0.5) * jp.beta_w * wp.dot(v, v)

    @wp.func
    def environmental_friction(v: Any, jp: Any):
        """-beta_k w_k qdot_k (paper eq. sysintro, -beta q_t, trapezoid weight w_k); linear in v."""
        return -times(jp.beta_w, v)

    # ------------------------------------------------------------ kinetic energy (J_v, the observables and the loss)

    @wp.func
    def kinetic_energy_xy(vx: Any, vy: Any, jp: Any):
        """m_k |qdot_k|^2 / 2 by components (one arm or lanes)."""
        return times(R(0.5) * jp.mass, dot_xy(vx, vy, vx, vy))

    @wp.func
    def kinetic_energy(v: V, jp: Any):
        """m_k |qdot_k|^2 / 2 (one arm)."""
        return kinetic_energy_xy(v[0], v[1], jp)

    @wp.func
    def kinetic_energy_dv_xy(vx: Any, vy: Any, jp: Any, weight: R):
        """d(weight m_k |qdot_k|^2 / 2)/dqdot_k = (weight m_k) qdot_k (a loss's kinetic term), by components."""
        return times(weight * jp.mass, vx), times(weight * jp.mass, vy)

    @wp.func
    def kinetic_energy_dv(v: V, jp: Any, weight: R):
        """kinetic_energy_dv_xy of one arm."""
        x, y = kinetic_energy_dv_xy(v[0], v[1], jp, weight)
        return V(x, y)

    @wp.func
    def constraint_force(sigma_k: R, d_k: V, link_length: R) -> V:
        """Force of link k's tension on q_k: -sigma_k d_k / l (from -F_k/(2 l), paper Sec. 2.1)."""
        return -(sigma_k / link_length) * d_k

    # ------------------------------------------------------------ the joint assembly: V_k = sum of the terms

    @wp.func
    def joint_potential_cp(c: Any, p: Any, jp: Any, target: Any, link_length: R):
        """V_k(c, p) = G_k/l^3 + B_k/(2 l^5) + H_k/(2 l)."""
        return (curvature_constraint_potential(p, jp, link_length) + bending_potential(c, jp, link_length)
                + control_potential(c, target, jp, link_length))

    @wp.func
    def joint_dc_dp(c: Any, p: Any, jp: Any, target: Any, link_length: R):
        """(dV_k/dc, dV_k/dp)."""
        return (bending_dc(c, jp, link_length) + control_dc(c, target, jp, link_length),
                curvature_constraint_dp(p, jp, link_length))

    @wp.func
    def joint_second_derivatives(c: Any, p: Any, jp: Any, target: Any, link_length: R):
        """(d2V_k/dc2, d2V_k/dc dp, d2V_k/dp2); no term couples c and p today."""
        v_cc = bending_dc2(c, jp, link_length) + control_dc2(c, target, jp, link_length)
        v_pp = curvature_constraint_dp2(p, jp, link_length)
        return v_cc, R(0.0) * v_pp, v_pp

    @wp.func
    def joint_dc_dtarget(c: Any, p: Any, jp: Any, target: Any, link_length: R):
        """d2V_k/dc dtarget (the target sin(alpha_k u_k) enters the control term only)."""
        return control_dc_dtarget(c, target, jp, link_length)

    @wp.func
    def joint_potential(a: V, b: V, jp: JointParams, target: R, link_length: R) -> R:
        """V_k(d_k = a, d_{k+1} = b)."""
        return joint_potential_cp(cross2(a, b), wp.dot(a, b), jp, target, link_length)

    @wp.func
    def joint_gradients_from(dc: Any, dp: Any, ax: Any, ay: Any, bx: Any, by: Any):
        """dc grad c + dp grad p in (d_k = a, d_{k+1} = b), by components (c = a x b, p = a . b)."""
        # d(a x b)/da = (b_y, -b_x), d(a x b)/db = (-a_y, a_x); d(a.b)/da = b, d(a.b)/db = a.
        return (times(dc, by) + times(dp, bx), times(dp, by) - times(dc, bx),
                times(dp, ax) - times(dc, ay), times(dc, ax) + times(dp, ay))

    @wp.func
    def joint_gradients_xy(ax: Any, ay: Any, bx: Any, by: Any, jp: Any, target: Any, link_length: R):
        """(dV_k/dd_k, dV_k/dd_{k+1}) by components (one arm or lanes), through c = a x b and p = a . b."""
        dc, dp = joint_dc_dp(cross_xy(ax, ay, bx, by), dot_xy(ax, ay, bx, by), jp, target, link_length)
        return joint_gradients_from(dc, dp, ax, ay, bx, by)

    # ------------------------------------------------------------ discrete gradients (the energy-consistent step)

    @wp.func
    def curvature_constraint_secant(p0: Any, p1: Any, jp: Any, link_length: R):
        """(S, dS/dp1): S = (G(p1) - G(p0)) / (p1 - p0) of the penalty G = nu (cos alpha - p/l^2)_+^2 / l^3,
        the derivative at the mean where p1 = p0. With g = cos alpha - p/l^2 and A, B = g(p1)_+, g(p0)_+:
        S = -nu (A + B) r / l^5, r = (A - B)/(g1 - g0) in [0, 1] (1 where both are active, 0 where neither),
        dS/dp1 = nu phi'/l^7, phi' = 1 / 0 there and g1 (g1 - 2 g0)/(g1 - g0)^2 or g0^2/(g1 - g0)^2 where the
        step crosses the switch (each in [0, 1]; closed forms, no cancellation as p1 -> p0)."""
        l2 = link_length * link_length
        g1 = curvature_constraint_gap(p1, jp, link_length)
        g0 = curvature_constraint_gap(p0, jp, link_length)
        a = positive_part(g1)
        b = positive_part(g0)
        on1 = is_positive(g1)
        on0 = is_positive(g0)
        one = splat(g1, R(1.0))
        both = times(on1, on0)
        up = times(on1, one - on0)      # the step switches the penalty on
        down = times(one - on1, on0)    # ... and off
        crossing = up + down
        # g1 - g0 where the step crosses (nonzero there: the signs differ), 1 elsewhere (unused)
        delta = times(crossing, g1 - g0) + (one - crossing)
        inv = reciprocal(delta)
        r = both + times(times(up, g1), inv) - times(times(down, g0), inv)
        phi = both + times(times(up, times(g1, g1 - R(2.0) * g0)), times(inv, inv)) + times(
            times(down, times(g0, g0)), times(inv, inv))
        s = divide_by(times(times(-jp.nu, a + b), r), l2 * l2 * link_length)
        ds = divide_by(times(jp.nu, phi), l2 * l2 * l2 * link_length)
        return s, ds

    @wp.func
    def joint_discrete_gradient(c0: Any, c1: Any, p0: Any, p1: Any, jp: Any, target: Any, link_length: R):
        """(D_c, D_p, dD_c/dc1, dD_p/dp1): the discrete gradient of V_k over a step from (c0, p0) to
        (c1, p1), D_c (c1 - c0) + D_p (p1 - p0) = V_k(c1, p1) - V_k(c0, p0) exactly: dV/dc at the mean c
        (exact: the bending and control terms are quadratic in c, the target fixed over the step) and the
        penalty's secant in p. A term that is not quadratic in c needs its own secant here."""
        c_mean = R(0.5) * (c0 + c1)
        d_c, unused = joint_dc_dp(c_mean, p0, jp, target, link_length)
        v_cc, v_cp, v_pp = joint_second_derivatives(c_mean, p0, jp, target, link_length)
        d_p, d_pp = curvature_constraint_secant(p0, p1, jp, link_length)
        return d_c, d_p, R(0.5) * v_cc, d_pp

    @wp.func
    def joint_gradients(a: V, b: V, jp: JointParams, target: R, link_length: R):
        """(dV_k/dd_k, dV_k/dd_{k+1}) of one arm."""
        gax, gay, gbx, gby = joint_gradients_xy(a[0], a[1], b[0], b[1], jp, target, link_length)
        return V(gax, gay), V(gbx, gby)

    @wp.func
    def joint_hessian_product_xy(ax: Any, ay: Any, bx: Any, by: Any, abx: Any, aby: Any, bbx: Any, bby: Any,
                                 jp: Any, target: Any, link_length: R):
        """H_k (abar, bbar) = (d/dd_k, d/dd_{k+1}) of grad V_k . (abar, bbar), and d(grad V_k . (abar, bbar))/dtarget,
        by components (one arm or lanes: the fused adjoints' force adjoint).

        grad V_k = V_c grad c + V_p grad p: its derivative along (abar, bbar) is
        dV_c grad c + V_c d(grad c) + dV_p grad p + V_p d(grad p), dc = a x bbar + abar x b,
        dp = abar . b + a . bbar.
        """
        c = cross_xy(ax, ay, bx, by)
        p = dot_xy(ax, ay, bx, by)
        v_c, v_p = joint_dc_dp(c, p, jp, target, link_length)
        v_cc, v_cp, v_pp = joint_second_derivatives(c, p, jp, target, link_length)
        dc = cross_xy(ax, ay, bbx, bby) + cross_xy(abx, aby, bx, by)
        dp = dot_xy(abx, aby, bx, by) + dot_xy(ax, ay, bbx, bby)
        dv_c = times(v_cc, dc) + times(v_cp, dp)
        dv_p = times(v_cp, dc) + times(v_pp, dp)
        # d(a x b)/da = (b_y, -b_x), d(a x b)/db = (-a_y, a_x); d(a.b)/da = b, d(a.b)/db = a
        dax = times(dv_c, by) + times(v_c, bby) + times(dv_p, bx) + times(v_p, bbx)
        day = times(dv_c, -bx) + times(v_c, -bbx) + times(dv_p, by) + times(v_p, bby)
        dbx = times(dv_c, -ay) + times(v_c, -aby) + times(dv_p, ax) + times(v_p, abx)
        dby = times(dv_c, ax) + times(v_c, abx) + times(dv_p, ay) + times(v_p, aby)
        return dax, day, dbx, dby, times(joint_dc_dtarget(c, p, jp, target, link_length), dc)

    @wp.func
    def joint_hessian_product(a: V, b: V, abar: V, bbar: V, jp: JointParams, target: R, link_length: R):
        """joint_hessian_product_xy of one arm: (H_k (abar, bbar) as two vec2, the target's share)."""
        dax, day, dbx, dby, dt = joint_hessian_product_xy(a[0], a[1], b[0], b[1], abar[0], abar[1], bbar[0], bbar[1],
                                                          jp, target, link_length)
        return V(dax, day), V(dbx, dby), dt

    return _pytypes.SimpleNamespace(
        types=T, real=R, vec2=V, JointParams=JointParams,
        JointRows=wp.array2d(dtype=JointParams), Vec2Rows=wp.array2d(dtype=V), RealRows=wp.array2d(dtype=R),
        Controls=wp.array3d(dtype=R),
        times=times, square_root=square_root, zero_like=zero_like, splat=splat, divide_by=divide_by,
        reciprocal=reciprocal,
        positive_part=positive_part, is_positive=is_positive,
        cross_xy=cross_xy, dot_xy=dot_xy,
        cross2=cross2, clamp_ghost_link=clamp_ghost_link, link_vector=link_vector,
        control_segment=control_segment, control_at=control_at,
        control_target=control_target, control_target_at=control_target_at, control_target_du=control_target_du,
        control_target_du_is_smooth=control_target_du_is_smooth, control_target_du_smooth=control_target_du_smooth,
        bending_potential=bending_potential, bending_dc=bending_dc, bending_dc2=bending_dc2,
        control_potential=control_potential, control_dc=control_dc, control_dc2=control_dc2,
        control_dc_dtarget=control_dc_dtarget,
        curvature_constraint_gap=curvature_constraint_gap,
        curvature_constraint_potential=curvature_constraint_potential,
        curvature_constraint_dp=curvature_constraint_dp, curvature_constraint_dp2=curvature_constraint_dp2,
        internal_friction_dissipation=internal_friction_dissipation, internal_friction_rate=internal_friction_rate,
        environmental_dissipation=environmental_dissipation, environmental_friction=environmental_friction,
        kinetic_energy=kinetic_energy, kinetic_energy_xy=kinetic_energy_xy, kinetic_energy_dv=kinetic_energy_dv,
        kinetic_energy_dv_xy=kinetic_energy_dv_xy, constraint_force=constraint_force,
        joint_potential_cp=joint_potential_cp, joint_dc_dp=joint_dc_dp,
        joint_second_derivatives=joint_second_derivatives, joint_dc_dtarget=joint_dc_dtarget,
        joint_potential=joint_potential, joint_gradients_xy=joint_gradients_xy,
        joint_gradients_from=joint_gradients_from, curvature_constraint_secant=curvature_constraint_secant,
        joint_discrete_gradient=joint_discrete_gradient, joint_gradients=joint_gradients,
        joint_hessian_product=joint_hessian_product, joint_hessian_product_xy=joint_hessian_product_xy,
    )
