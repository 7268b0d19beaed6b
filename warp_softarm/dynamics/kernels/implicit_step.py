"""The implicit (midpoint-force RATTLE) step: Newton on a banded KKT system, one arm per thread or
K arms per thread in vector lanes.

Scheme (see :mod:`warp_softarm.dynamics.implicit` for why): with y = (q_n + x)/2 the midpoint,
vh = (x - q_n)/h the mean velocity, F = -dV/dq (physics/terms.py), F_f(v) = -D v the friction
(linear in v), r = links of q_n, the new positions x = q_n+1 and the scaled multipliers
Lambda = h^2 lambda / 2 solve

    x_j - q_j - h v_j - h^2/(2 m_j) (F_j(y) + F_f,j(vh)) + w_j (Lambda_j r_j - Lambda_j+1 r_j+1) = 0
    (|x_k - x_k-1|^2 - l^2) / 2 = 0                                           (k = 1..N)

then v* = 2 vh - v_n + w G(q_n)^T Lambda / h and the velocity projection G(q_n+1) v_n+1 = 0 (the
explicit integrator's tridiagonal solve, chain_solves.project_velocities). Unknowns ordered
(x_j, y_j, Lambda_j), j = 1..N: the Jacobian is banded with half bandwidth 7 (the joint term V_k
couples nodes k-1..k+1, a link couples nodes k-1, k), factored by banded LU without pivoting
(its leading blocks are KKT matrices of the first joints with full-rank constraints, nonsingular
while the mass term keeps the node block positive definite).

The energy-consistent scheme (``implicit_kernels(..., scheme="energy")``, :data:`SCHEMES`) is the
same system with the joint terms' discrete gradient times grad c, grad p at y for F(y)
(``discrete_gradient_forces``), the impulse on the midpoint links ybar_k = (r_k + d_k(x))/2 for
r_k (``impulse_link``), and v* = 2 vh - v_n; its Jacobian adds the derivatives of both
(``joint_step_blocks``, ``assemble_step_jacobian``). Everything else (the solve, the halving,
adaptive steps, the layouts) is shared.

One definition, two layouts (as control/kernels/fused_adjoint.py): the step and the launch body
are written once (:func:`implicit_kernels`) against a layout (:func:`implicit_layout`). One arm
per thread (lanes = 0): rows [arm, ...] of per-arm arrays, (B, 3N, 15) bands, the passes of
dynamics/kernels/rollout.py. K arms per thread (8 float32 / 4 float64, rollout_groups.LANES):
a group's rows of K-vectors (x and y separate, rollout_groups.LaneRows), (G, 3N, 15) bands of
K-vectors, the joint table in lanes and the force and friction passes of
dynamics/kernels/rollout_groups.py; the band factor and solve, the residual, the Jacobian and
the projections then run K independent arms in SIMD lanes. A per-arm value (a step size, a
residual, a Newton count, a flag) is one scalar or one K-vector: every decision of the Newton
solve (converged, failed, refactor the Jacobian) and of the step halving is per lane, taken
with the masks below, and a lane that has stopped (converged, failed, waiting for its group's
other lanes to finish a halved step, or stopped for good) keeps its rows (``select``), so an arm
does exactly the arithmetic it does alone: a batch integrates every arm bit for bit as that arm
alone in any group (the last group is padded with copies of the last arm, never written back).

Not in physics/terms.py and therefore here: the Hessian of a joint term in its two links from its
(c, p) derivatives (``joint_hessian_blocks``, mirrors ``joint_gradients_xy`` /
``joint_hessian_product_xy``), and the friction matrix D (mirrors ``internal_friction_rate`` /
``environmental_friction``, whose coefficients it reads by evaluating them at a unit rate).
"""


import types as _pytypes
from typing import Any

import warp as wp

from warp_softarm.dynamics.kernels.chain_solves import chain_solves
from warp_softarm.dynamics.kernels.rollout import rollout
from warp_softarm.dynamics.kernels.rollout_groups import rollout_groups
from warp_softarm.physics.contact import contact
from warp_softarm.physics.terms import physics, precision_factory

#: Half bandwidth of the Jacobian in the ordering (x_j, y_j, Lambda_j): the joint term couples
#: x_j-1 .. x_j+1 (3 * 2 + 1 = 7 rows apart), a link couples Lambda_k with x_k-1 (5 apart).
BAND = wp.constant(7)
assert BAND == 7, "band_factor and band_solve hold the band's seven off-diagonals in named locals"
BAND_WIDTH = 15
#: The implicit schemes (implicit_kernels' ``scheme``; docs/dynamics.md): "midpoint", the forces at
#: the midpoint y; "energy", the energy-consistent step. The energy-consistent step's force does
#: exactly the work V(q_n) - V(q_n+1) over a step (c, p are bilinear in the links, so
#: grad c(y) . (x - q_n) = c(x) - c(q_n)), its constraint impulse on the midpoint links none
#: (|d_k(x)| = |d_k(q_n)| = l), so the step's energy changes by the friction's and the control's
#: work and the velocity projection's loss only: the midpoint rule's image of the fast growth where
#: the curvature penalty is active (a real rate sigma h > 2 maps to mu < -1: a growing Nyquist
#: oscillation, issue 23) cannot grow.
SCHEMES = ("midpoint", "energy")
#: The adaptive steps' error estimates (implicit_kernels' ``estimator``): "doubling", one step H
#: against two of H/2 from the same start, the halves kept (three solves per accepted step; the
#: map the adaptive adjoints replay); "local", one solve per step, err = H^2 |A - A_prev| / 12 with
#: A = (v_n+1 - v_n)/H the step's mean acceleration and A_prev the last accepted step's: the
#: trapezoidal rule's local error H^3 q_ttt / 12, q_ttt from the divided difference of A.
ESTIMATORS = ("doubling", "local")
#: Adaptive steps (advance_adaptive): a step doubles where its error estimate is at most this
#: fraction of the tolerance (doubling multiplies a local error ~H^3 by 8: 0.5 of it next) ...
GROW_ERR = wp.constant(0.0625)
#: Newton iterations of the position projection after a step's solve (project_step_positions: from the
#: solve's newton_tol to round-off, one or two)
PROJECTION_ITERATIONS = wp.constant(4)
#: advance_local with the energy-consistent step: a step accepted at the same size in at most this
#: many Newton solves and one factorization makes the next one extrapolate its predictor
#: (implicit_substep_contact's ``extrapolate``; N = 200, issue 23's controls at rtol 3e-5: 4.1 -> 3.3
#: and 5.2 -> 4.7 solves a step, the step sequence unchanged or 0.6% longer; docs/dynamics.md)
SMOOTH_SOLVES = wp.constant(5)
#: ... and a rejected step shrinks until the estimate, scaled by H^3, is below this fraction.
SAFETY_CUBED = wp.constant(0.5)


@precision_factory
def lane_masks(precision) -> _pytypes.SimpleNamespace:
    """Per-arm flags and choices on one arm (a scalar) or K lanes (a K-vector): 1 = on, 0 = off."""
    P = physics(precision)
    R = P.real
    Lanes = wp.types.vector(length=Any, dtype=R)

    @wp.func
    def select(mask: R, a: R, b: R):
        """a where mask is on, else b (exactly: no arithmetic on the other)."""
        return wp.where(mask != R(0.0), a, b)

    @wp.func
    def select(mask: Lanes, a: Lanes, b: Lanes):
        out = type(a)()
        for k in range(len(a)):
            out[k] = wp.where(mask[k] != R(0.0), a[k], b[k])
        return out

    @wp.func
    def any_on(x: R) -> int:
        """1 where x != 0 (a flag on, an entry nonzero) in any lane."""
        if x != R(0.0):
            return 1
        return 0

    @wp.func
    def any_on(x: Lanes) -> int:
        for k in range(len(x)):
            if x[k] != R(0.0):
                return 1
        return 0

    @wp.func
    def at_most(x: R, bound: R):
        """x <= bound (NaN: off)."""
        return wp.where(x <= bound, R(1.0), R(0.0))

    @wp.func
    def at_most(x: Lanes, bound: R):
        out = type(x)()
        for k in range(len(x)):
            out[k] = wp.where(x[k] <= bound, R(1.0), R(0.0))
        return out

    @wp.func
    def below(x: R, bound: R):
        """x < bound (NaN: off)."""
        return wp.where(x < bound, R(1.0), R(0.0))

    @wp.func
    def below(x: Lanes, bound: R):
        out = type(x)()
        for k in range(len(x)):
            out[k] = wp.where(x[k] < bound, R(1.0), R(0.0))
        return out

    @wp.func
    def exceeds(x: R, y: R):
        """x > y (both per arm)."""
        return wp.where(x > y, R(1.0), R(0.0))

    @wp.func
    def exceeds(x: Lanes, y: Lanes):
        out = type(x)()
        for k in range(len(x)):
            out[k] = wp.where(x[k] > y[k], R(1.0), R(0.0))
        return out

    @wp.func
    def lane_value(x: R, k: int) -> R:
        """Lane k's value (one arm: the value)."""
        return x

    @wp.func
    def lane_value(x: Lanes, k: int) -> R:
        return x[k]

    @wp.func
    def with_lane(x: R, k: int, v: R):
        """x with lane k set to v (one arm: v)."""
        return v

    @wp.func
    def with_lane(x: Lanes, k: int, v: R):
        out = type(x)()
        for m in range(len(x)):
            out[m] = wp.where(m == k, v, x[m])
        return out

    return _pytypes.SimpleNamespace(select=select, any_on=any_on, at_most=at_most, below=below, exceeds=exceeds,
                                    lane_value=lane_value, with_lane=with_lane)


@precision_factory
def implicit_layout(precision, lanes: int) -> _pytypes.SimpleNamespace:
    """Where the implicit step's rows live and which passes evaluate forces and friction on them:
    one arm per thread (lanes = 0, dynamics/kernels/rollout.py) or K = lanes arms per thread
    (dynamics/kernels/rollout_groups.py)."""
    P = physics(precision)
    R = P.real
    CT = contact(precision)
    if lanes == 0:
        RO = rollout(precision)

        @wp.func
        def arm_of(i: int, lane: int, batch: int) -> int:
            return i

        @wp.func
        def owns(i: int, lane: int, batch: int) -> int:
            return 1

        @wp.func
        def control_targets(joint: P.JointRows, pa: int, i: int, batch: int, u: P.Controls,
                            u_times: wp.array(dtype=R), t: R, active: R, n: int, target: P.RealRows):
            """target_k = sin(alpha_k clip(u(s_k, t))) (where active)."""
            if active != R(0.0):
                RO.eval_control_targets(joint, pa, u, u_times, i % u.shape[0], t, i, n, target)

        @wp.func
        def conservative_forces(joint: P.JointRows, pa: int, i: int, y: P.Vec2Rows, target: P.RealRows, n: int,
                                link_length: R, out: P.Vec2Rows):
            RO.eval_conservative_forces(joint, pa, y, target, i, n, link_length, out)

        @wp.func
        def friction_forces(joint: P.JointRows, pa: int, i: int, v: P.Vec2Rows, n: int, link_length: R,
                            out: P.Vec2Rows):
            RO.eval_friction_forces(joint, pa, v, i, n, link_length, out)

        @wp.func
        def obstacle_forces(ob: CT.Obstacle, i: int, batch: int, y: P.Vec2Rows, out: P.Vec2Rows):
            """out += F_obs(y) (physics/contact.add_obstacle_forces)."""
            CT.add_obstacle_forces(ob, i, y, out)

        @wp.func
        def obstacle_jacobian(ob: CT.Obstacle, joint: P.JointRows, pa: int, i: int, batch: int, step: R,
                              y: P.Vec2Rows, band: wp.array3d(dtype=R)):
            """J += h^2/(4 m_a) c_a c_b Hess V(P) on the node blocks (a, b) of every point P on link k
            (c_k = t, c_k-1 = 1 - t: the force's weights; node 0 is clamped, not an unknown)."""
            r = CT.quadrature_row(ob, i)
            quarter_h2 = R(0.25) * step * step
            for m in range(ob.pt_count[r]):
                k = ob.pt_link[r, m]
                t = ob.pt_frac[r, m]
                w = ob.pt_w[r, m]
                px, py = CT.link_point(y, i, k, t)
                # Hess V e_x = (H_xx, H_yx), Hess V e_y = (H_xy, H_yy): the potential's own product
                hxx, hyx = CT.obstacle_hessian_product(ob, i, px, py, w, R(1.0), R(0.0))
                hxy, hyy = CT.obstacle_hessian_product(ob, i, px, py, w, R(0.0), R(1.0))
                if hxx != R(0.0) or hxy != R(0.0) or hyx != R(0.0) or hyy != R(0.0):
                    for aa in range(2):
                        na = k - 1 + aa
                        ca = t
                        if aa == 0:
                            ca = R(1.0) - t
                        if na >= 1 and ca != R(0.0):
                            sa = quarter_h2 * joint[pa, na].inv_mass * ca
                            for bb in range(2):
                                nb = k - 1 + bb
                                cb = t
                                if bb == 0:
                                    cb = R(1.0) - t
                                if nb >= 1 and cb != R(0.0):
                                    f = sa * cb
                                    r0 = 3 * (na - 1)
                                    c0 = 3 * (nb - 1)
                                    band[i, r0, c0 - r0 + BAND] = band[i, r0, c0 - r0 + BAND] + f * hxx
                                    band[i, r0, c0 + 1 - r0 + BAND] = band[i, r0, c0 + 1 - r0 + BAND] + f * hxy
                                    band[i, r0 + 1, c0 - r0 - 1 + BAND] = band[i, r0 + 1, c0 - r0 - 1 + BAND] + f * hyx
                                    band[i, r0 + 1, c0 - r0 + BAND] = band[i, r0 + 1, c0 - r0 + BAND] + f * hyy

        return _pytypes.SimpleNamespace(
            lanes=1, Joint=P.JointRows, Rows=P.Vec2Rows, Reals=P.RealRows, Band=wp.array3d(dtype=R),
            arm_of=arm_of, owns=owns, control_targets=control_targets, conservative_forces=conservative_forces,
            friction_forces=friction_forces, obstacle_forces=obstacle_forces, obstacle_jacobian=obstacle_jacobian,
            contact=CT)

    K = int(lanes)
    RG = rollout_groups(precision, K)
    RL, Rows, LaneRows, GJRows = RG.real_lanes, RG.Rows, RG.LaneRows, RG.GJRows

    @wp.func
    def arm_of(g: int, lane: int, batch: int) -> int:
        """The arm in lane ``lane`` of group g (the padding lanes copy the last arm)."""
        return RG.lane_arm(g, lane, batch)

    @wp.func
    def owns(g: int, lane: int, batch: int) -> int:
        """1 where lane ``lane`` of group g is an arm of the batch (not padding)."""
        if g * K + lane < batch:
            return 1
        return 0

    @wp.func
    def control_targets(gj: GJRows, g: int, i: int, batch: int, u: P.Controls, u_times: wp.array(dtype=R),
                        t: RL, active: RL, n: int, tgt: Rows):
        """target_k = sin(alpha_k clip(u(s_k, t))) lane by lane, each lane at its own time (where active)."""
        for lane in range(wp.static(K)):
            if active[lane] != R(0.0):
                lo, w = P.control_segment(u_times, t[lane])
                ua = RG.lane_arm(g, lane, batch) % u.shape[0]
                for k in range(n):
                    jp = gj[g, k]
                    row = tgt[g, k]
                    row[lane] = P.control_target(P.control_at(u, ua, lo, lo + 1, w, k), jp.alpha[lane],
                                                 jp.u_bound[lane])
                    tgt[g, k] = row

    @wp.func
    def conservative_forces(gj: GJRows, g: int, i: int, y: LaneRows, tgt: Rows, n: int, link_length: R,
                            out: LaneRows):
        RG.eval_conservative_forces(gj, g, y.x, y.y, tgt, n, link_length, out.x, out.y)

    @wp.func
    def friction_forces(gj: GJRows, g: int, i: int, v: LaneRows, n: int, link_length: R, out: LaneRows):
        RG.eval_friction_forces(gj, g, v.x, v.y, n, link_length, out.x, out.y)

    @wp.func
    def obstacle_forces(ob: CT.Obstacle, g: int, batch: int, y: LaneRows, out: LaneRows):
        """out += F_obs(y) lane by lane (rollout_groups.add_obstacle_forces)."""
        RG.add_obstacle_forces(ob, g, batch, y.x, y.y, out.x, out.y)

    @wp.func
    def band_add_lane(band: wp.array3d(dtype=RL), g: int, row: int, col: int, lane: int, value: R):
        v = band[g, row, col - row + BAND]
        v[lane] = v[lane] + value
        band[g, row, col - row + BAND] = v

    @wp.func
    def obstacle_jacobian(ob: CT.Obstacle, gj: GJRows, g: int, i: int, batch: int, step: RL, y: LaneRows,
                          band: wp.array3d(dtype=RL)):
        """The one-arm layout's obstacle_jacobian lane by lane (each lane its arm's object and points)."""
        for lane in range(wp.static(K)):
            arm = RG.lane_arm(g, lane, batch)
            r = CT.quadrature_row(ob, arm)
            h = step[lane]
            quarter_h2 = R(0.25) * h * h
            for m in range(ob.pt_count[r]):
                k = ob.pt_link[r, m]
                t = ob.pt_frac[r, m]
                w = ob.pt_w[r, m]
                px, py = CT.link_point_lane(y.x, y.y, g, lane, k, t)
                hxx, hyx = CT.obstacle_hessian_product(ob, arm, px, py, w, R(1.0), R(0.0))
                hxy, hyy = CT.obstacle_hessian_product(ob, arm, px, py, w, R(0.0), R(1.0))
                if hxx != R(0.0) or hxy != R(0.0) or hyx != R(0.0) or hyy != R(0.0):
                    for aa in range(2):
                        na = k - 1 + aa
                        ca = t
                        if aa == 0:
                            ca = R(1.0) - t
                        if na >= 1 and ca != R(0.0):
                            sa = quarter_h2 * gj[g, na].inv_mass[lane] * ca
                            for bb in range(2):
                                nb = k - 1 + bb
                                cb = t
                                if bb == 0:
                                    cb = R(1.0) - t
                                if nb >= 1 and cb != R(0.0):
                                    f = sa * cb
                                    r0 = 3 * (na - 1)
                                    c0 = 3 * (nb - 1)
                                    band_add_lane(band, g, r0, c0, lane, f * hxx)
                                    band_add_lane(band, g, r0, c0 + 1, lane, f * hxy)
                                    band_add_lane(band, g, r0 + 1, c0, lane, f * hyx)
                                    band_add_lane(band, g, r0 + 1, c0 + 1, lane, f * hyy)

    return _pytypes.SimpleNamespace(
        lanes=K, Joint=GJRows, Rows=LaneRows, Reals=Rows, Band=wp.array3d(dtype=RL), real_lanes=RL,
        arm_of=arm_of, owns=owns, control_targets=control_targets, conservative_forces=conservative_forces,
        friction_forces=friction_forces, obstacle_forces=obstacle_forces, obstacle_jacobian=obstacle_jacobian,
        contact=CT, groups=RG)


@precision_factory
def implicit_kernels(precision, lanes: int, scheme: str = "midpoint",
                     estimator: str = "doubling") -> _pytypes.SimpleNamespace:
    """The implicit step and its launch, one arm per thread (lanes = 0) or K = lanes arms per thread.

    ``scheme``: "midpoint" (the forces and the constraint impulse of the module docstring) or
    "energy" (the energy-consistent step, :data:`SCHEMES`): the same residual with the joint terms'
    discrete gradient (physics/terms.joint_discrete_gradient) times grad c, grad p at y instead of
    their gradient at y, the constraint impulse on the midpoint links G(y) instead of G(q_n), and
    v* = 2 vh - v_n before the velocity projection."""
    if scheme not in SCHEMES:
        raise ValueError(f"scheme {scheme!r}: one of {', '.join(SCHEMES)}")
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator {estimator!r}: one of {', '.join(ESTIMATORS)}")
    ENERGY = scheme == "energy"
    LOCAL = estimator == "local"
    P = physics(precision)
    R, V = P.real, P.vec2
    C = chain_solves(precision)
    L = implicit_layout(precision, lanes)
    CT = L.contact
    M = lane_masks(precision)
    KL = L.lanes
    get_xy, set_xy, link_xy = C.get_xy, C.set_xy, C.link_xy
    times, dot_xy, cross_xy, splat, zero_like = P.times, P.dot_xy, P.cross_xy, P.splat, P.zero_like
    divide_by, reciprocal = P.divide_by, P.reciprocal
    select, any_on, at_most, below, exceeds = M.select, M.any_on, M.at_most, M.below, M.exceeds
    lane_value, with_lane = M.lane_value, M.with_lane

    @wp.func
    def band_add(band: Any, i: int, row: int, col: int, value: Any):
        """J[row, col] += value in band storage (column offset col - row + BAND)."""
        band[i, row, col - row + BAND] = band[i, row, col - row + BAND] + value

    @wp.func
    def hessian_entry(v_cc: Any, v_cp: Any, v_pp: Any, gc_r: Any, gp_r: Any, gc_s: Any, gp_s: Any):
        """(V_cc gc gc^T + V_cp (gc gp^T + gp gc^T) + V_pp gp gp^T)[r, s]."""
        return (times(v_cc, times(gc_r, gc_s)) + times(v_cp, times(gc_r, gp_s) + times(gp_r, gc_s))
                + times(v_pp, times(gp_r, gp_s)))

    @wp.func
    def joint_jacobian_blocks(ax: Any, ay: Any, bx: Any, by: Any, sx: Any, sy: Any, tx: Any, ty: Any,
                              v_c: Any, v_p: Any, v_cc: Any, v_cp: Any, v_pp: Any):
        """The 4x4 matrix V_cc gc gc'^T + V_cp (gc gp'^T + gp gc'^T) + V_pp gp gp'^T + V_c c'' + V_p p'' in
        (d_k, d_k+1), gc, gp = grad c, grad p at the links (a, b), gc', gp' at (s, t), as 2x2 blocks
        aa, ab, ba, bb, each (xx, xy, yx, yy). The midpoint step's Hessian H(y) is (a, b) = (s, t) = the links
        of y with V's derivatives there (symmetric: ba = ab^T); the energy-consistent step's dF/dx takes
        gc', gp' at x and its discrete gradient's derivatives (joint_step_blocks)."""
        # gc = (b_y, -b_x, -a_y, a_x), gp = (b_x, b_y, a_x, a_y); gc' = (t_y, -t_x, -s_y, s_x), gp' = (t_x, t_y, s_x, s_y)
        aa_xx = hessian_entry(v_cc, v_cp, v_pp, by, bx, ty, tx)
        aa_xy = hessian_entry(v_cc, v_cp, v_pp, by, bx, -tx, ty)
        aa_yx = hessian_entry(v_cc, v_cp, v_pp, -bx, by, ty, tx)
        aa_yy = hessian_entry(v_cc, v_cp, v_pp, -bx, by, -tx, ty)
        # c = a_x b_y - a_y b_x and p = a . b are bilinear: constant second derivatives in the ab, ba blocks
        ab_xx = hessian_entry(v_cc, v_cp, v_pp, by, bx, -sy, sx) + v_p
        ab_xy = hessian_entry(v_cc, v_cp, v_pp, by, bx, sx, sy) + v_c
        ab_yx = hessian_entry(v_cc, v_cp, v_pp, -bx, by, -sy, sx) - v_c
        ab_yy = hessian_entry(v_cc, v_cp, v_pp, -bx, by, sx, sy) + v_p
        ba_xx = hessian_entry(v_cc, v_cp, v_pp, -ay, ax, ty, tx) + v_p
        ba_xy = hessian_entry(v_cc, v_cp, v_pp, -ay, ax, -tx, ty) - v_c
        ba_yx = hessian_entry(v_cc, v_cp, v_pp, ax, ay, ty, tx) + v_c
        ba_yy = hessian_entry(v_cc, v_cp, v_pp, ax, ay, -tx, ty) + v_p
        bb_xx = hessian_entry(v_cc, v_cp, v_pp, -ay, ax, -sy, sx)
        bb_xy = hessian_entry(v_cc, v_cp, v_pp, -ay, ax, sx, sy)
        bb_yx = hessian_entry(v_cc, v_cp, v_pp, ax, ay, -sy, sx)
        bb_yy = hessian_entry(v_cc, v_cp, v_pp, ax, ay, sx, sy)
        return (aa_xx, aa_xy, aa_yx, aa_yy, ab_xx, ab_xy, ab_yx, ab_yy, ba_xx, ba_xy, ba_yx, ba_yy,
                bb_xx, bb_xy, bb_yx, bb_yy)

    @wp.func
    def joint_hessian_blocks(ax: Any, ay: Any, bx: Any, by: Any, jp: Any, target: Any, link_length: R):
        """d2 V_k / d(d_k = a, d_k+1 = b)^2 (joint_jacobian_blocks at one pair of links)."""
        c = cross_xy(ax, ay, bx, by)
        p = dot_xy(ax, ay, bx, by)
        v_c, v_p = P.joint_dc_dp(c, p, jp, target, link_length)
        v_cc, v_cp, v_pp = P.joint_second_derivatives(c, p, jp, target, link_length)
        return joint_jacobian_blocks(ax, ay, bx, by, ax, ay, bx, by, v_c, v_p, v_cc, v_cp, v_pp)

    @wp.func
    def joint_step_blocks(ax: Any, ay: Any, bx: Any, by: Any, ox: Any, oy: Any, px: Any, py: Any,
                          sx: Any, sy: Any, tx: Any, ty: Any, jp: Any, target: Any, link_length: R):
        """The joint's -2 dF/dx blocks (the Jacobian's h^2/(4m) factor convention) over the step from the links
        (o, p) of q_n to (s, t) of x, (a, b) those of y. Midpoint: H(y). Energy-consistent,
        F = -(D_c grad c(y) + D_p grad p(y)): 2 (dD_c/dc1 gc(y) gc(x)^T + dD_p/dp1 gp(y) gp(x)^T) + D_c c'' + D_p p''
        with (D_c, D_p) the discrete gradient (physics/terms.joint_discrete_gradient): not symmetric."""
        if wp.static(ENERGY):
            d_c, d_p, d_cc, d_pp = P.joint_discrete_gradient(cross_xy(ox, oy, px, py), cross_xy(sx, sy, tx, ty),
                                                             dot_xy(ox, oy, px, py), dot_xy(sx, sy, tx, ty), jp,
                                                             target, link_length)
            return joint_jacobian_blocks(ax, ay, bx, by, sx, sy, tx, ty, d_c, d_p, R(2.0) * d_cc, R(0.0) * d_cc,
                                         R(2.0) * d_pp)
        else:
            return joint_hessian_blocks(ax, ay, bx, by, jp, target, link_length)

    @wp.func
    def link_incidence(i: int):
        """How node k-1+i enters (d_k, d_k+1): (-1, 0), (1, -1) or (0, 1)."""
        if i == 0:
            return R(-1.0), R(0.0)
        if i == 1:
            return R(1.0), R(-1.0)
        return R(0.0), R(1.0)

    @wp.func
    def incident(ea_i: R, eb_i: R, ea_j: R, eb_j: R, aa: Any, ab: Any, ba: Any, bb: Any):
        """An entry of node block (i, j) of E H E^T from the same entry of H's blocks (E: link_incidence)."""
        return (ea_i * ea_j) * aa + (ea_i * eb_j) * ab + (eb_i * ea_j) * ba + (eb_i * eb_j) * bb

    @wp.func
    def assemble_jacobian(joint: Any, pa: int, i: int, n: int, step: Any, link_length: R,
                          q_old: Any, y: Any, x: Any, target: Any, band: Any):
        """J = d(residual)/d(x, Lambda): I + h^2/(4 m) H(y) + h/(2 m) D on the node rows, the link columns
        w_j r_j, -w_j r_j+1 (r: links of q_n) and the constraint rows d_k(x) . (dx_k - dx_k-1)."""
        zero = zero_like(joint[pa, 0].inv_mass)
        one = splat(zero, R(1.0))
        rows = 3 * n
        for r in range(rows):
            for c in range(BAND_WIDTH):
                band[i, r, c] = zero
        ax = zero  # d_0 = (0, -l), the clamp ghost, of y, q_n and x
        ay = splat(zero, -link_length)
        ox = ax
        oy = ay
        sx = ax
        sy = ay
        for k in range(n):
            bx, by = link_xy(y, i, k + 1)
            px, py = link_xy(q_old, i, k + 1)
            tx, ty = link_xy(x, i, k + 1)
            jp = joint[pa, k]
            (aa_xx, aa_xy, aa_yx, aa_yy, ab_xx, ab_xy, ab_yx, ab_yy, ba_xx, ba_xy, ba_yx, ba_yy,
             bb_xx, bb_xy, bb_yx, bb_yy) = joint_step_blocks(ax, ay, bx, by, ox, oy, px, py, sx, sy, tx, ty, jp,
                                                             target[i, k], link_length)
            # Rayleigh R_k = g_k |e_k|^2 / 2, e_k = v_k+1 - 2 v_k + v_k-1 (v_0 = v_-1 = 0): D += g_k s s^T
            g_k = P.internal_friction_rate(one, jp, link_length)
            for ii in range(3):
                ni = k - 1 + ii
                if ni >= 1:
                    w_i = joint[pa, ni].inv_mass
                    s_h = times(times(R(0.25) * step, step), w_i)
                    s_d = times(R(0.5) * step, w_i)
                    ea_i, eb_i = link_incidence(ii)
                    si = R(1.0)
                    if ii == 1:
                        si = R(-2.0)
                    for jj in range(3):
                        nj = k - 1 + jj
                        if nj >= 1:
                            ea_j, eb_j = link_incidence(jj)
                            sj = R(1.0)
                            if jj == 1:
                                sj = R(-2.0)
                            fr = (si * sj) * times(s_d, g_k)
                            r0 = 3 * (ni - 1)
                            c0 = 3 * (nj - 1)
                            band_add(band, i, r0, c0,
                                     times(s_h, incident(ea_i, eb_i, ea_j, eb_j, aa_xx, ab_xx, ba_xx, bb_xx)) + fr)
                            band_add(band, i, r0, c0 + 1,
                                     times(s_h, incident(ea_i, eb_i, ea_j, eb_j, aa_xy, ab_xy, ba_xy, bb_xy)))
                            band_add(band, i, r0 + 1, c0,
                                     times(s_h, incident(ea_i, eb_i, ea_j, eb_j, aa_yx, ab_yx, ba_yx, bb_yx)))
                            band_add(band, i, r0 + 1, c0 + 1,
                                     times(s_h, incident(ea_i, eb_i, ea_j, eb_j, aa_yy, ab_yy, ba_yy, bb_yy)) + fr)
            ax = bx
            ay = by
            ox = px
            oy = py
            sx = tx
            sy = ty
        for j in range(1, n + 1):
            jp = joint[pa, j]
            w_j = jp.inv_mass
            # mass and environmental friction -F_f = beta_w v (diagonal)
            diag = one - times(times(R(0.5) * step, w_j), P.environmental_friction(one, jp))
            # the constraint impulse's links: q_n's (midpoint), y's (energy-consistent; its derivative in x,
            # the multipliers' geometric term, is added by assemble_step_jacobian)
            rx, ry = link_xy(q_old, i, j)
            if wp.static(ENERGY):
                rx, ry = link_xy(y, i, j)
            dx, dy = link_xy(x, i, j)
            row = 3 * (j - 1)
            band_add(band, i, row, row, diag)
            band_add(band, i, row + 1, row + 1, diag)
            band_add(band, i, row, row + 2, times(w_j, rx))
            band_add(band, i, row + 1, row + 2, times(w_j, ry))
            band_add(band, i, row + 2, row, dx)
            band_add(band, i, row + 2, row + 1, dy)
            if j < n:
                nx, ny = link_xy(q_old, i, j + 1)
                if wp.static(ENERGY):
                    nx, ny = link_xy(y, i, j + 1)
                band_add(band, i, row, row + 5, -times(w_j, nx))
                band_add(band, i, row + 1, row + 5, -times(w_j, ny))
            if j >= 2:
                band_add(band, i, row + 2, row - 3, -dx)
                band_add(band, i, row + 2, row - 2, -dy)

    @wp.func
    def assemble_jacobian_contact(ob: CT.Obstacle, batch: int, joint: Any, pa: int, i: int, n: int, step: Any,
                                  link_length: R, q_old: Any, y: Any, x: Any, target: Any, band: Any):
        """assemble_jacobian plus the obstacle's h^2/(4 m) Hess V_obs(y) (L.obstacle_jacobian: per
        point a 4x4 block on the link's two nodes, inside the band; active = 0: nothing added)."""
        assemble_jacobian(joint, pa, i, n, step, link_length, q_old, y, x, target, band)
        if ob.active != 0:
            L.obstacle_jacobian(ob, joint, pa, i, batch, step, y, band)

    @wp.func
    def assemble_step_jacobian(ob: CT.Obstacle, batch: int, joint: Any, pa: int, i: int, n: int, step: Any,
                               link_length: R, q_old: Any, y: Any, x: Any, lam: Any, target: Any, band: Any):
        """The Newton Jacobian of the step's residual (step_residual_at): assemble_jacobian_contact, and for
        the energy-consistent step the derivative of its impulse w_j (Lambda_j ybar_j - Lambda_j+1 ybar_j+1)
        in x (ybar_k = (d_k(q_n) + d_k(x))/2): w_j/2 ((Lambda_j + Lambda_j+1) I at node j, -Lambda_j I at j-1,
        -Lambda_j+1 I at j+1)."""
        assemble_jacobian_contact(ob, batch, joint, pa, i, n, step, link_length, q_old, y, x, target, band)
        if wp.static(ENERGY):
            zero = zero_like(joint[pa, 0].inv_mass)
            for j in range(1, n + 1):
                half_w = R(0.5) * joint[pa, j].inv_mass
                lam_j = lam[i, j]
                lam_next = zero
                if j < n:
                    lam_next = lam[i, j + 1]
                row = 3 * (j - 1)
                own = times(half_w, lam_j + lam_next)
                band_add(band, i, row, row, own)
                band_add(band, i, row + 1, row + 1, own)
                if j >= 2:
                    band_add(band, i, row, row - 3, -times(half_w, lam_j))
                    band_add(band, i, row + 1, row - 2, -times(half_w, lam_j))
                if j < n:
                    band_add(band, i, row, row + 3, -times(half_w, lam_next))
                    band_add(band, i, row + 1, row + 4, -times(half_w, lam_next))

    @wp.func
    def band_factor(band: Any, i: int, rows: int):
        """In-place LU without pivoting of the banded J (L below the diagonal, unit diagonal implied).
        Returns the smallest |pivot| (a breakdown shows as 0 or NaN). The loops over the band run over
        its constant width, which Warp unrolls: 4.0-4.8x faster than loops bounded at the matrix's end,
        the same arithmetic (benchmarks/bench_band_kernels.md); the updates past the last column touch
        only the band's unused corner, which nothing reads. The pivot row's seven entries are held in
        locals (the row updates' stores would otherwise reload them: 1.3x, bench_band_kernels.md)."""
        smallest = splat(band[i, 0, BAND], R(1.0e300))
        for r0 in range(rows):
            piv = band[i, r0, BAND]
            smallest = wp.min(smallest, wp.abs(piv))
            inv = reciprocal(piv)
            u1 = band[i, r0, BAND + 1]
            u2 = band[i, r0, BAND + 2]
            u3 = band[i, r0, BAND + 3]
            u4 = band[i, r0, BAND + 4]
            u5 = band[i, r0, BAND + 5]
            u6 = band[i, r0, BAND + 6]
            u7 = band[i, r0, BAND + 7]
            for dr in range(1, wp.static(BAND + 1)):
                r = r0 + dr
                if r < rows:
                    f = times(band[i, r, BAND - dr], inv)
                    band[i, r, BAND - dr] = f
                    if any_on(f) != 0:  # structural zeros of the band skip the row update
                        band[i, r, BAND + 1 - dr] = band[i, r, BAND + 1 - dr] - times(f, u1)
                        band[i, r, BAND + 2 - dr] = band[i, r, BAND + 2 - dr] - times(f, u2)
                        band[i, r, BAND + 3 - dr] = band[i, r, BAND + 3 - dr] - times(f, u3)
                        band[i, r, BAND + 4 - dr] = band[i, r, BAND + 4 - dr] - times(f, u4)
                        band[i, r, BAND + 5 - dr] = band[i, r, BAND + 5 - dr] - times(f, u5)
                        band[i, r, BAND + 6 - dr] = band[i, r, BAND + 6 - dr] - times(f, u6)
                        band[i, r, BAND + 7 - dr] = band[i, r, BAND + 7 - dr] - times(f, u7)
        return smallest

    @wp.func
    def empty_window(like: Any):
        """The seven solved entries a band substitution holds in locals (band_solve), all 0."""
        z = zero_like(like)
        return z, z, z, z, z, z, z

    @wp.func
    def slide_window(s: Any, w1: Any, w2: Any, w3: Any, w4: Any, w5: Any, w6: Any):
        """The window after solving s: s is one row back/ahead, w1..w6 one further."""
        return s, w1, w2, w3, w4, w5, w6

    @wp.func
    def band_solve(band: Any, i: int, rows: int, rhs: Any):
        """rhs <- J^-1 rhs with the factors of band_factor (forward then back substitution), the last
        seven solved entries held in locals w1..w7 (w_k the entry k rows back/ahead) instead of reloaded
        from rhs (1.6x, and 2.1-2.4x before from the unrolled width: bench_band_kernels.md); the same
        arithmetic in the same order as the loop over the width."""
        w1, w2, w3, w4, w5, w6, w7 = empty_window(rhs[i, 0])
        for r in range(rows):
            s = rhs[i, r]
            if r >= 7:
                s = s - times(band[i, r, BAND - 7], w7)
            if r >= 6:
                s = s - times(band[i, r, BAND - 6], w6)
            if r >= 5:
                s = s - times(band[i, r, BAND - 5], w5)
            if r >= 4:
                s = s - times(band[i, r, BAND - 4], w4)
            if r >= 3:
                s = s - times(band[i, r, BAND - 3], w3)
            if r >= 2:
                s = s - times(band[i, r, BAND - 2], w2)
            if r >= 1:
                s = s - times(band[i, r, BAND - 1], w1)
            rhs[i, r] = s
            w1, w2, w3, w4, w5, w6, w7 = slide_window(s, w1, w2, w3, w4, w5, w6)
        for rr in range(rows):
            r = rows - 1 - rr
            s = rhs[i, r]
            if rr >= 1:
                s = s - times(band[i, r, BAND + 1], w1)
            if rr >= 2:
                s = s - times(band[i, r, BAND + 2], w2)
            if rr >= 3:
                s = s - times(band[i, r, BAND + 3], w3)
            if rr >= 4:
                s = s - times(band[i, r, BAND + 4], w4)
            if rr >= 5:
                s = s - times(band[i, r, BAND + 5], w5)
            if rr >= 6:
                s = s - times(band[i, r, BAND + 6], w6)
            if rr >= 7:
                s = s - times(band[i, r, BAND + 7], w7)
            s = times(s, reciprocal(band[i, r, BAND]))
            rhs[i, r] = s
            w1, w2, w3, w4, w5, w6, w7 = slide_window(s, w1, w2, w3, w4, w5, w6)

    @wp.func
    def band_solve_transposed(band: Any, i: int, rows: int, rhs: Any):
        """rhs <- J^-T rhs with J = L U from band_factor: U^T z = rhs (forward), L^T xi = z (backward); the
        adjoints' solve (control/kernels/implicit_adjoint.py, implicit_taped.py), the last seven solved
        entries in locals as band_solve's."""
        w1, w2, w3, w4, w5, w6, w7 = empty_window(rhs[i, 0])
        for r in range(rows):
            s = rhs[i, r]
            if r >= 7:
                s = s - times(band[i, r - 7, BAND + 7], w7)
            if r >= 6:
                s = s - times(band[i, r - 6, BAND + 6], w6)
            if r >= 5:
                s = s - times(band[i, r - 5, BAND + 5], w5)
            if r >= 4:
                s = s - times(band[i, r - 4, BAND + 4], w4)
            if r >= 3:
                s = s - times(band[i, r - 3, BAND + 3], w3)
            if r >= 2:
                s = s - times(band[i, r - 2, BAND + 2], w2)
            if r >= 1:
                s = s - times(band[i, r - 1, BAND + 1], w1)
            s = times(s, reciprocal(band[i, r, BAND]))
            rhs[i, r] = s
            w1, w2, w3, w4, w5, w6, w7 = slide_window(s, w1, w2, w3, w4, w5, w6)
        w1, w2, w3, w4, w5, w6, w7 = empty_window(rhs[i, 0])
        for rr in range(rows):
            r = rows - 1 - rr
            s = rhs[i, r]
            if rr >= 1:
                s = s - times(band[i, r + 1, BAND - 1], w1)
            if rr >= 2:
                s = s - times(band[i, r + 2, BAND - 2], w2)
            if rr >= 3:
                s = s - times(band[i, r + 3, BAND - 3], w3)
            if rr >= 4:
                s = s - times(band[i, r + 4, BAND - 4], w4)
            if rr >= 5:
                s = s - times(band[i, r + 5, BAND - 5], w5)
            if rr >= 6:
                s = s - times(band[i, r + 6, BAND - 6], w6)
            if rr >= 7:
                s = s - times(band[i, r + 7, BAND - 7], w7)
            rhs[i, r] = s
            w1, w2, w3, w4, w5, w6, w7 = slide_window(s, w1, w2, w3, w4, w5, w6)

    @wp.func
    def midpoint_state(i: int, n: int, step: Any, q_old: Any, x: Any, y_out: Any, vh_out: Any):
        """y = (q_n + x)/2 and vh = (x - q_n)/h."""
        inv_step = reciprocal(step)
        for k in range(n + 1):
            ox, oy = get_xy(q_old, i, k)
            xx, xy = get_xy(x, i, k)
            set_xy(y_out, i, k, R(0.5) * (ox + xx), R(0.5) * (oy + xy))
            set_xy(vh_out, i, k, times(inv_step, xx - ox), times(inv_step, xy - oy))

    @wp.func
    def impulse_link(i: int, k: int, q_old: Any, x: Any):
        """The link the constraint impulse acts along: d_k(q_n) (midpoint), (d_k(q_n) + d_k(x))/2 (energy)."""
        rx, ry = link_xy(q_old, i, k)
        if wp.static(ENERGY):
            sx, sy = link_xy(x, i, k)
            rx = R(0.5) * (rx + sx)
            ry = R(0.5) * (ry + sy)
        return rx, ry

    @wp.func
    def joint_constraint_impulse(joint: Any, pa: int, i: int, j: int, n: int, q_old: Any, x: Any, lam: Any,
                                 zero: Any):
        """(W G^T Lambda)_j = w_j (Lambda_j d_j - Lambda_{j+1} d_{j+1}), d the impulse_link (no link beyond the tip)."""
        rx, ry = impulse_link(i, j, q_old, x)
        rnx = zero
        rny = zero
        lam_next = zero
        if j < n:
            rnx, rny = impulse_link(i, j + 1, q_old, x)
            lam_next = lam[i, j + 1]
        w_j = joint[pa, j].inv_mass
        return (C.constraint_impulse(w_j, lam[i, j], rx, lam_next, rnx),
                C.constraint_impulse(w_j, lam[i, j], ry, lam_next, rny))

    @wp.func
    def step_residual(joint: Any, pa: int, i: int, n: int, step: Any, link_length: R, q_old: Any, v_old: Any,
                      x: Any, lam: Any, force: Any, fric: Any, rhs_out: Any):
        """rhs = -(residual) of the step equations (module docstring); returns max_k |C_k| / l^2 at x."""
        zero = zero_like(joint[pa, 0].inv_mass)
        l2 = link_length * link_length
        half_h2 = R(0.5) * times(step, step)
        worst = zero
        for j in range(1, n + 1):
            hw = times(half_h2, joint[pa, j].inv_mass)
            xx, xy = get_xy(x, i, j)
            ox, oy = get_xy(q_old, i, j)
            vx, vy = get_xy(v_old, i, j)
            fx, fy = get_xy(force, i, j)
            ffx, ffy = get_xy(fric, i, j)
            ix, iy = joint_constraint_impulse(joint, pa, i, j, n, q_old, x, lam, zero)
            res_x = xx - ox - times(step, vx) - times(hw, fx + ffx) + ix
            res_y = xy - oy - times(step, vy) - times(hw, fy + ffy) + iy
            dx, dy = link_xy(x, i, j)
            cj = dot_xy(dx, dy, dx, dy) - splat(zero, l2)
            worst = wp.max(worst, wp.abs(cj))
            rhs_out[i, 3 * (j - 1)] = -res_x
            rhs_out[i, 3 * (j - 1) + 1] = -res_y
            rhs_out[i, 3 * (j - 1) + 2] = R(-0.5) * cj
        return divide_by(worst, l2)

    @wp.func
    def add_xy(q: Any, i: int, k: int, x: Any, y: Any):
        ox, oy = get_xy(q, i, k)
        set_xy(q, i, k, ox + x, oy + y)

    @wp.func
    def discrete_gradient_forces(joint: Any, pa: int, i: int, n: int, q_old: Any, x: Any, y: Any, target: Any,
                                 link_length: R, out: Any):
        """F_j = -(D_c grad c(y) + D_p grad p(y)) summed over the joints at node j (the energy-consistent step's
        conservative force; (D_c, D_p) = physics/terms.joint_discrete_gradient from q_n to x)."""
        zero = zero_like(joint[pa, 0].inv_mass)
        for k in range(n + 1):
            set_xy(out, i, k, zero, zero)
        ax = zero  # d_0 = (0, -l), the clamp ghost, of y, q_n and x
        ay = splat(zero, -link_length)
        ox = ax
        oy = ay
        sx = ax
        sy = ay
        for k in range(n):
            bx, by = link_xy(y, i, k + 1)
            px, py = link_xy(q_old, i, k + 1)
            tx, ty = link_xy(x, i, k + 1)
            d_c, d_p, d_cc, d_pp = P.joint_discrete_gradient(cross_xy(ox, oy, px, py), cross_xy(sx, sy, tx, ty),
                                                             dot_xy(ox, oy, px, py), dot_xy(sx, sy, tx, ty),
                                                             joint[pa, k], target[i, k], link_length)
            gax, gay, gbx, gby = P.joint_gradients_from(d_c, d_p, ax, ay, bx, by)
            # d_k = q_k - q_k-1 (the ghost at k = 0), d_k+1 = q_k+1 - q_k
            if k >= 1:
                add_xy(out, i, k, gbx - gax, gby - gay)
            if k >= 2:
                add_xy(out, i, k - 1, gax, gay)
            add_xy(out, i, k + 1, -gbx, -gby)
            ax = bx
            ay = by
            ox = px
            oy = py
            sx = tx
            sy = ty

    @wp.func
    def step_residual_at(ob: CT.Obstacle, joint: Any, pa: int, i: int, batch: int, n: int, step: Any,
                         link_length: R, q_old: Any, v_old: Any, x: Any, lam: Any, target: Any, y: Any, vh: Any,
                         force: Any, fric: Any, rhs_out: Any):
        """y, vh, the forces at (q_n, x) of the scheme, with the object's F_obs(y), and rhs = -(residual)
        (step_residual); returns max_k |C_k| / l^2 at x."""
        midpoint_state(i, n, step, q_old, x, y, vh)
        if wp.static(ENERGY):
            discrete_gradient_forces(joint, pa, i, n, q_old, x, y, target, link_length, force)
        else:
            L.conservative_forces(joint, pa, i, y, target, n, link_length, force)
        if ob.active != 0:
            L.obstacle_forces(ob, i, batch, y, force)
        L.friction_forces(joint, pa, i, vh, n, link_length, fric)
        return step_residual(joint, pa, i, n, step, link_length, q_old, v_old, x, lam, force, fric, rhs_out)

    @wp.func
    def newton_update(going: Any, i: int, n: int, link_length: R, delta: Any, x: Any, lam: Any):
        """x_j += dx_j, Lambda_j += dLambda_j where ``going``; returns max_j |dx_j| / l."""
        worst = zero_like(going)
        for j in range(1, n + 1):
            dx = delta[i, 3 * (j - 1)]
            dy = delta[i, 3 * (j - 1) + 1]
            xx, xy = get_xy(x, i, j)
            set_xy(x, i, j, select(going, xx + dx, xx), select(going, xy + dy, xy))
            lam[i, j] = select(going, lam[i, j] + delta[i, 3 * (j - 1) + 2], lam[i, j])
            worst = wp.max(worst, wp.max(wp.abs(dx), wp.abs(dy)))
        return divide_by(worst, link_length)

    @wp.func
    def project_step_positions(mask: Any, joint: Any, pa: int, i: int, n: int, link_length: R, tol: R, q_old: Any,
                               x: Any, lam: Any, cp: Any, dp: Any, mult: Any):
        """x += W G(q_n)^T mu with |d_k(x)|^2 = l^2 to ``tol`` (Newton on the links, tridiagonal, at most
        PROJECTION_ITERATIONS) and Lambda -= mu, where ``mask``: Newton stops at newton_tol, this puts the
        constraints at round-off, and the step's position rows keep their residual (x + W G^T Lambda is
        unchanged). A lane outside ``mask`` gets exactly 0 (the masked sweep); returns max |C|/l^2 at x."""
        zero = zero_like(mask)
        one = splat(zero, R(1.0))
        worst = C.link_residual(x, i, n, link_length, zero)
        for it in range(PROJECTION_ITERATIONS):
            act = times(mask, one - at_most(worst, tol))
            if any_on(act) == 0:
                break
            C.constraint_sweep(joint, pa, i, n, x, q_old, R(2.0), 1, link_length, q_old, R(0.0), 0, act, cp, dp)
            C.apply_impulses(joint, pa, i, n, q_old, cp, dp, R(1.0), 1, x, x, R(1.0), 0, mult)
            for k in range(1, n + 1):
                lam[i, k] = select(act, lam[i, k] - mult[i, k], lam[i, k])
            worst = C.link_residual(x, i, n, link_length, zero)
        return worst

    @wp.func
    def keep_rows(mask: Any, i: int, n: int, src: Any, dst: Any):
        """dst = src where mask (a row of vec2)."""
        for k in range(n + 1):
            sx, sy = get_xy(src, i, k)
            dx, dy = get_xy(dst, i, k)
            set_xy(dst, i, k, select(mask, sx, dx), select(mask, sy, dy))

    @wp.func
    def keep_factors(mask: Any, i: int, rows: int, src: Any, dst: Any):
        """dst = src where mask (a band)."""
        for r in range(rows):
            for c in range(BAND_WIDTH):
                dst[i, r, c] = select(mask, src[i, r, c], dst[i, r, c])

    @wp.func
    def implicit_substep_contact(ob: CT.Obstacle, joint: Any, pa: int, i: int, batch: int, n: int, u: P.Controls,
                         u_times: wp.array(dtype=R), t_mid: Any, step: Any, active: Any, extrapolate: Any,
                         link_length: R,
                         constraint_tol: R, newton_tol: R, max_newton: int, chord_rate: R,
                         q: Any, qd: Any, lam: Any, target: Any, q_old: Any, v_old: Any, y: Any, vh: Any,
                         force: Any, fric: Any, band: Any, work: Any, rhs: Any, cp: Any, dp: Any, sigma_out: Any):
        """One step of size h from (q, qd) in place where ``active`` (Newton from q_n + h vh_n-1/2, or where
        ``extrapolate`` from q_n + h (2 v_n - vh_n-1/2)); returns (converged, max |C|/l^2,
        last update / l, Newton iterations, factorizations). On failure q_old, v_old hold the start
        of the step (q_n, v_n); an inactive arm keeps every row but the scratch. With an object
        (ob.active) F(y) gains F_obs(y) and the Jacobian its Hessian (no contact damping here)."""
        zero = zero_like(active)
        one = splat(zero, R(1.0))
        rows = 3 * n
        inv_step = reciprocal(step)
        if u.shape[1] > 1:
            L.control_targets(joint, pa, i, batch, u, u_times, t_mid, active, n, target)
        for k in range(n + 1):
            # predictor: q_n + h vh_n-1/2, the last step's mean velocity (v_old holds it between steps;
            # 2 q_n - q_n-1 at a constant step; 0 from rest and after a failed step), with the last
            # step's multipliers as the start (kept in dp to restart from if the solve fails). Not an
            # extrapolation of v_n: the midpoint rule leaves the stiff modes it does not resolve
            # oscillating near the step's Nyquist frequency (v_n-1 ~ -v_n) with a mean velocity ~ 0, and
            # q + h (3 v_n - v_n-1)/2 ~ q + 2 h v_n starts Newton 0.2-0.5 l away in exactly those modes,
            # where the step's Jacobian is indefinite (issue 23, docs/dynamics.md)
            vx, vy = get_xy(qd, i, k)
            hx, hy = get_xy(v_old, i, k)
            qx, qy = get_xy(q, i, k)
            set_xy(q_old, i, k, qx, qy)
            px = qx + times(step, hx)
            py = qy + times(step, hy)
            # where ``extrapolate``: 2 (q_n + h v_n) - P0 = q_n + h (2 v_n - vh_n-1/2)
            ex = R(2.0) * (qx + times(step, vx)) - px
            ey = R(2.0) * (qy + times(step, vy)) - py
            set_xy(q, i, k, select(active, select(extrapolate, ex, px), qx),
                   select(active, select(extrapolate, ey, py), qy))
            set_xy(v_old, i, k, select(active, vx, hx), select(active, vy, hy))
            dp[i, k] = lam[i, k]
        it = zero
        factors = zero
        dx = splat(zero, R(1.0e30))
        est = dx
        cres = zero
        ok = zero
        refresh = one
        going = active
        while any_on(going) != 0:
            cres = select(going, step_residual_at(ob, joint, pa, i, batch, n, step, link_length, q_old, v_old, q,
                                                  lam, target, y, vh, force, fric, rhs), cres)
            # out of iterations, or a residual that has left the basin
            going = going - times(going, wp.max(one - below(it, R(max_newton)), one - below(cres, R(1.0e3))))
            if any_on(going) == 0:
                break
            need = times(going, refresh)
            if any_on(need) != 0:
                piv = zero
                if any_on(going - need) == 0:
                    # every arm still iterating refactors: in place
                    assemble_step_jacobian(ob, batch, joint, pa, i, n, step, link_length, q_old, y, q, lam, target,
                                           band)
                    piv = band_factor(band, i, rows)
                else:
                    # the others keep their factors
                    assemble_step_jacobian(ob, batch, joint, pa, i, n, step, link_length, q_old, y, q, lam, target,
                                           work)
                    piv = band_factor(work, i, rows)
                    keep_factors(need, i, rows, work, band)
                factors = factors + need
                refresh = refresh - need
                going = going - times(need, one - exceeds(piv, zero))
                if any_on(going) == 0:
                    break
            band_solve(band, i, rows, rhs)
            dx_new = newton_update(going, i, n, link_length, rhs, q, lam)
            goes_on = going - times(going, one - below(dx_new, R(1.0e3)))
            # chord iteration while it contracts fast; a fresh Jacobian when it slows down
            refresh = select(goes_on, wp.max(refresh, exceeds(dx_new, chord_rate * dx)), refresh)
            rate = wp.min(times(dx_new, reciprocal(dx)), splat(zero, R(0.5)))
            tail = select(below(dx, R(1.0e29)), times(times(rate, reciprocal(one - rate)), dx_new), dx_new)
            est = select(going, tail, est)
            dx = select(going, dx_new, dx)
            it = it + goes_on
            converged = times(goes_on, at_most(est, newton_tol))
            ok = ok + converged
            going = goes_on - converged
        failed = active - ok
        if any_on(failed) != 0:
            # a failed solve restarts from the step's first multipliers, not from its last iterate's
            for k in range(n + 1):
                lam[i, k] = select(failed, dp[i, k], lam[i, k])
        if any_on(ok) != 0:
            # the constraints to round-off (Newton stopped at its update tolerance), vh and y at the projected x
            cres = select(ok, project_step_positions(ok, joint, pa, i, n, link_length, constraint_tol, q_old, q, lam,
                                                     cp, dp, rhs), cres)
            midpoint_state(i, n, step, q_old, q, y, vh)
            # v* = 2 vh - v_n + w G(q_n)^T Lambda / h (into force, free now), then G(q_n+1) v_n+1 = 0. The
            # energy-consistent step keeps v* = 2 vh - v_n: its kinetic energy balances the step's work exactly,
            # and the projection can only lower it
            for j in range(1, n + 1):
                hx, hy = get_xy(vh, i, j)
                ox, oy = get_xy(v_old, i, j)
                if wp.static(ENERGY):
                    set_xy(force, i, j, R(2.0) * hx - ox, R(2.0) * hy - oy)
                else:
                    ix, iy = joint_constraint_impulse(joint, pa, i, j, n, q_old, q, lam, zero)
                    set_xy(force, i, j, R(2.0) * hx - ox + times(inv_step, ix), R(2.0) * hy - oy + times(inv_step, iy))
            # the multipliers mu into rhs (free now), sigma = -2 l mu / h
            C.project_velocities(joint, pa, i, n, q, force, cp, dp, R(1.0), force, rhs)
            keep_rows(ok, i, n, force, qd)
            # the next step's predictor velocity: this step's mean velocity
            keep_rows(ok, i, n, vh, v_old)
            scale = (R(-2.0) * link_length) * inv_step
            for k in range(n + 1):
                sigma_out[i, k] = select(ok, times(scale, rhs[i, k]), sigma_out[i, k])
        return ok, cres, dx, it, factors

    @wp.func
    def implicit_substep(joint: Any, pa: int, i: int, batch: int, n: int, u: P.Controls,
                         u_times: wp.array(dtype=R), t_mid: Any, step: Any, active: Any, link_length: R,
                         constraint_tol: R, newton_tol: R, max_newton: int, chord_rate: R,
                         q: Any, qd: Any, lam: Any, target: Any, q_old: Any, v_old: Any, y: Any, vh: Any,
                         force: Any, fric: Any, band: Any, work: Any, rhs: Any, cp: Any, dp: Any, sigma_out: Any):
        """implicit_substep_contact without an object (the adjoints' step: they refuse obstacles)."""
        return implicit_substep_contact(CT.Obstacle(), joint, pa, i, batch, n, u, u_times, t_mid, step, active,
                                        zero_like(active), link_length, constraint_tol, newton_tol, max_newton,
                                        chord_rate, q, qd, lam, target, q_old, v_old, y, vh, force, fric, band, work,
                                        rhs, cp, dp, sigma_out)

    @wp.func
    def advance_implicit(ob: CT.Obstacle, joint: Any, pa: int, i: int, batch: int, n: int, link_length: R, u: P.Controls,
                         u_times: wp.array(dtype=R),
                         t_start: R, step: R, steps: int, step_offset: int, constraint_tol: R, newton_tol: R,
                         max_newton: int, chord_rate: R, max_halvings: int,
                         q: Any, qd: Any, lam: Any, target: Any, q_old: Any, v_old: Any, y: Any, vh: Any,
                         force: Any, fric: Any, band: Any, work: Any, rhs: Any, cp: Any, dp: Any, sigma_out: Any,
                         status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R),
                         newton_out: wp.array(dtype=int), factor_out: wp.array(dtype=int),
                         halvings_out: wp.array(dtype=int)):
        """``steps`` implicit steps of size h of the thread's arms (one, or a group's K lanes).

        Newton: the Jacobian is assembled and factored at the first iteration of a step and reused
        (a chord iteration) while each update is below ``chord_rate`` times the previous one, refreshed
        at the iterate where the contraction was slower; converged when the iterate's estimated error
        rho/(1 - rho) |dx| (rho = |dx_k|/|dx_k-1|, at most 0.5; |dx| after the first update) is below
        newton_tol l, then projected onto the constraints to max |C_k|/l^2 <= constraint_tol
        (project_step_positions). A step whose Newton solve fails (max_newton
        iterations, a zero/NaN pivot) is redone from its start as two of half the size, down to
        h / 2^max_halvings (halvings_out counts the redone steps), coarsening again where aligned;
        below that the arm stops: status = its global step + 1. Iterations, factorizations and the
        halving are each arm's own (per lane), so a batch integrates every arm as it would alone.
        """
        zero = zero_like(joint[pa, 0].inv_mass)
        alive = zero
        worst = zero
        for lane in range(wp.static(KL)):
            arm = L.arm_of(i, lane, batch)
            if status_out[arm] == 0:
                alive = with_lane(alive, lane, R(1.0))
            worst = with_lane(worst, lane, constraint_error_out[arm])
        newton = zero
        factors = zero
        halvings = zero
        if any_on(alive) != 0:
            if u.shape[1] == 1:
                L.control_targets(joint, pa, i, batch, u, u_times, splat(zero, t_start), alive, n, target)
            ticks_per_step = int(1) << max_halvings
            for s in range(steps):
                t_i = t_start + R(s) * step
                ticks = zero
                level = zero
                active = alive
                while any_on(active) != 0:
                    h = splat(zero, step)
                    t_mid = zero
                    for lane in range(wp.static(KL)):
                        lv = int(lane_value(level, lane))
                        span = ticks_per_step >> lv
                        h = with_lane(h, lane, step / R(int(1) << lv))
                        t_mid = with_lane(t_mid, lane, t_i + step * (lane_value(ticks, lane) + R(0.5) * R(span))
                                          / R(ticks_per_step))
                    ok, cres, dx, it, nf = implicit_substep_contact(
                        ob, joint, pa, i, batch, n, u, u_times, t_mid, h, active, zero, link_length, constraint_tol,
                        newton_tol, max_newton, chord_rate, q, qd, lam, target, q_old, v_old, y, vh, force, fric, band,
                        work, rhs, cp, dp, sigma_out)
                    newton = newton + it
                    factors = factors + nf
                    failed = active - ok
                    if any_on(failed) != 0:
                        # back to the start of the failed step (q_n, v_n), half the step
                        keep_rows(failed, i, n, q_old, q)
                        keep_rows(failed, i, n, v_old, qd)
                        # the retry's predictor: q_n (its mean velocity is unknown)
                        for k in range(n + 1):
                            ox, oy = get_xy(v_old, i, k)
                            set_xy(v_old, i, k, select(failed, zero, ox), select(failed, zero, oy))
                        halvings = halvings + failed
                    for lane in range(wp.static(KL)):
                        if lane_value(active, lane) != R(0.0):
                            lv = int(lane_value(level, lane))
                            span = ticks_per_step >> lv
                            if lane_value(ok, lane) != R(0.0):
                                worst = with_lane(worst, lane, wp.max(lane_value(worst, lane), lane_value(cres, lane)))
                                tk = int(lane_value(ticks, lane)) + span
                                ticks = with_lane(ticks, lane, R(tk))
                                if lv > 0 and tk % (2 * span) == 0:
                                    level = with_lane(level, lane, R(lv - 1))
                            else:
                                level = with_lane(level, lane, R(lv + 1))
                                if lv + 1 > max_halvings:
                                    alive = with_lane(alive, lane, R(0.0))
                                    if L.owns(i, lane, batch) != 0:
                                        arm = L.arm_of(i, lane, batch)
                                        status_out[arm] = step_offset + s + 1
                                        constraint_error_out[arm] = wp.max(lane_value(cres, lane), lane_value(dx, lane))
                    active = times(alive, below(ticks, R(ticks_per_step)))
                if any_on(alive) == 0:
                    break
        for lane in range(wp.static(KL)):
            if L.owns(i, lane, batch) != 0:
                arm = L.arm_of(i, lane, batch)
                if lane_value(alive, lane) != R(0.0):
                    constraint_error_out[arm] = lane_value(worst, lane)
                newton_out[arm] = newton_out[arm] + int(lane_value(newton, lane))
                factor_out[arm] = factor_out[arm] + int(lane_value(factors, lane))
                halvings_out[arm] = halvings_out[arm] + int(lane_value(halvings, lane))

    @wp.func
    def keep_reals(mask: Any, i: int, n: int, src: Any, dst: Any):
        """dst = src where mask (a row of reals)."""
        for k in range(n + 1):
            dst[i, k] = select(mask, src[i, k], dst[i, k])

    @wp.func
    def load_adaptive_lanes(zero: Any, i: int, batch: int, status_out: wp.array(dtype=int),
                            constraint_error_out: wp.array(dtype=R), level_io: wp.array(dtype=int),
                            hmin_out: wp.array(dtype=R), hmax_out: wp.array(dtype=R)):
        """Both estimators' per-arm state at a launch's start, one lane per arm: (alive, worst
        constraint error, level, smallest and largest accepted step)."""
        alive = zero
        worst = zero
        level = zero
        hmin = zero
        hmax = zero
        for lane in range(wp.static(KL)):
            arm = L.arm_of(i, lane, batch)
            if status_out[arm] == 0:
                alive = with_lane(alive, lane, R(1.0))
            worst = with_lane(worst, lane, constraint_error_out[arm])
            level = with_lane(level, lane, R(level_io[arm]))
            hmin = with_lane(hmin, lane, hmin_out[arm])
            hmax = with_lane(hmax, lane, hmax_out[arm])
        return alive, worst, level, hmin, hmax

    @wp.func
    def store_adaptive_lanes(i: int, batch: int, alive: Any, worst: Any, level: Any, newton: Any, factors: Any,
                             accepted: Any, rejected: Any, hmin: Any, hmax: Any,
                             constraint_error_out: wp.array(dtype=R), level_io: wp.array(dtype=int),
                             newton_out: wp.array(dtype=int), factor_out: wp.array(dtype=int),
                             accepted_out: wp.array(dtype=int), rejected_out: wp.array(dtype=int),
                             hmin_out: wp.array(dtype=R), hmax_out: wp.array(dtype=R)):
        """load_adaptive_lanes' state and the launch's counts back to the arms each thread owns."""
        for lane in range(wp.static(KL)):
            if L.owns(i, lane, batch) != 0:
                arm = L.arm_of(i, lane, batch)
                if lane_value(alive, lane) != R(0.0):
                    constraint_error_out[arm] = lane_value(worst, lane)
                level_io[arm] = int(lane_value(level, lane))
                newton_out[arm] = newton_out[arm] + int(lane_value(newton, lane))
                factor_out[arm] = factor_out[arm] + int(lane_value(factors, lane))
                accepted_out[arm] = accepted_out[arm] + int(lane_value(accepted, lane))
                rejected_out[arm] = rejected_out[arm] + int(lane_value(rejected, lane))
                hmin_out[arm] = lane_value(hmin, lane)
                hmax_out[arm] = lane_value(hmax, lane)

    @wp.func
    def advance_local(ob: CT.Obstacle, joint: Any, pa: int, i: int, batch: int, n: int, link_length: R, u: P.Controls,
                      u_times: wp.array(dtype=R),
                      t_start: R, step: R, steps: int, step_offset: int, constraint_tol: R, newton_tol: R,
                      max_newton: int, chord_rate: R, max_level: int, rtol: R,
                      q: Any, qd: Any, lam: Any, target: Any, q_old: Any, v_old: Any, y: Any, vh: Any,
                      force: Any, fric: Any, band: Any, work: Any, rhs: Any, cp: Any, dp: Any, sigma_out: Any,
                      s_q: Any, s_v: Any, s_vh: Any, s_lam: Any, b_q: Any, b_v: Any,
                      level_io: wp.array(dtype=int),
                      status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R),
                      newton_out: wp.array(dtype=int), factor_out: wp.array(dtype=int),
                      accepted_out: wp.array(dtype=int), rejected_out: wp.array(dtype=int),
                      hmin_out: wp.array(dtype=R), hmax_out: wp.array(dtype=R),
                      fail_time_out: wp.array(dtype=R), reason_out: wp.array(dtype=int),
                      schedule_out: wp.array2d(dtype=int)):
        """advance_doubling's contract with the "local" estimate (ESTIMATORS): one solve per step H,
        err = H^2 max_j |A_j - A_prev,j|_inf / 12 / (rtol N l), A = (v_n+1 - v_n)/H, A_prev the last
        accepted step's (b_v, carried between launches; 0 at the start: from rest the acceleration
        before t = 0 is 0); b_q is scratch. An accepted level is one step of H (not two halves), down
        to the floor H = step / 2^max_level."""
        zero = zero_like(joint[pa, 0].inv_mass)
        alive, worst, level, hmin, hmax = load_adaptive_lanes(zero, i, batch, status_out, constraint_error_out,
                                                              level_io, hmin_out, hmax_out)
        newton = zero
        factors = zero
        accepted = zero
        rejected = zero
        inv_tol = R(1.0) / (rtol * R(n) * link_length)
        if any_on(alive) != 0:
            if u.shape[1] == 1:
                L.control_targets(joint, pa, i, batch, u, u_times, splat(zero, t_start), alive, n, target)
            tps = int(1) << max_level
            smooth = zero
            for s in range(steps):
                t_i = t_start + R(s) * step
                ticks = zero
                active = alive
                while any_on(active) != 0:
                    h = splat(zero, step)
                    t_mid = zero
                    for lane in range(wp.static(KL)):
                        lv = int(lane_value(level, lane))
                        h = with_lane(h, lane, step / R(int(1) << lv))
                        t_mid = with_lane(t_mid, lane, t_i + step * (lane_value(ticks, lane) + R(0.5) * R(tps >> lv))
                                          / R(tps))
                    keep_rows(active, i, n, q, s_q)
                    keep_rows(active, i, n, qd, s_v)
                    keep_rows(active, i, n, v_old, s_vh)
                    keep_reals(active, i, n, lam, s_lam)
                    ok, cres, dx, it, nf = implicit_substep_contact(
                        ob, joint, pa, i, batch, n, u, u_times, t_mid, h, active, smooth, link_length, constraint_tol,
                        newton_tol, max_newton, chord_rate, q, qd, lam, target, q_old, v_old, y, vh, force, fric, band,
                        work, rhs, cp, dp, sigma_out)
                    newton = newton + it
                    factors = factors + nf
                    failed = active - ok
                    err = zero
                    if any_on(ok) != 0:
                        # A = (v_n+1 - v_n)/H into b_q; err from its change since the last accepted step
                        inv_h = reciprocal(h)
                        for j in range(1, n + 1):
                            vx, vy = get_xy(qd, i, j)
                            ox, oy = get_xy(s_v, i, j)
                            px, py = get_xy(b_v, i, j)
                            ax = times(inv_h, vx - ox)
                            ay = times(inv_h, vy - oy)
                            set_xy(b_q, i, j, ax, ay)
                            err = wp.max(err, wp.max(wp.abs(ax - px), wp.abs(ay - py)))
                        err = times(ok, times(times(h, h), err)) * (inv_tol / R(12.0))
                    if any_on(failed) != 0:
                        # a failed Newton solve: the retry starts from q_n (as the fixed step's halving)
                        for k in range(n + 1):
                            ox, oy = get_xy(s_vh, i, k)
                            set_xy(s_vh, i, k, select(failed, zero, ox), select(failed, zero, oy))
                    back = zero
                    took = zero
                    for lane in range(wp.static(KL)):
                        if lane_value(active, lane) != R(0.0):
                            lv = int(lane_value(level, lane))
                            span = tps >> lv
                            hh = step / R(int(1) << lv)
                            new_lv = lv
                            why = 0
                            e = lane_value(err, lane)
                            if lane_value(ok, lane) == R(0.0):
                                why = 1
                                new_lv = lv + 1
                            elif e <= R(1.0):
                                took = with_lane(took, lane, R(1.0))
                                worst = with_lane(worst, lane, wp.max(lane_value(worst, lane), lane_value(cres, lane)))
                                if L.owns(i, lane, batch) != 0:
                                    arm = L.arm_of(i, lane, batch)
                                    slot = accepted_out[arm] + int(lane_value(accepted, lane))
                                    if slot < schedule_out.shape[1]:
                                        schedule_out[arm, slot] = lv
                                accepted = with_lane(accepted, lane, lane_value(accepted, lane) + R(1.0))
                                if lane_value(hmax, lane) == R(0.0):
                                    hmin = with_lane(hmin, lane, hh)
                                hmin = with_lane(hmin, lane, wp.min(lane_value(hmin, lane), hh))
                                hmax = with_lane(hmax, lane, wp.max(lane_value(hmax, lane), hh))
                                itk = int(lane_value(ticks, lane)) + span
                                ticks = with_lane(ticks, lane, R(itk))
                                if lv > 0 and e <= R(GROW_ERR) and itk % (2 * span) == 0:
                                    new_lv = lv - 1
                            else:
                                why = 2
                                # err ~ H^3: the level that brings it to SAFETY^3 of the tolerance
                                up = int(1)
                                while up < 8 and e > R(SAFETY_CUBED) * wp.pow(R(8.0), R(up)):
                                    up = up + 1
                                new_lv = lv + up
                            if why != 0:
                                rejected = with_lane(rejected, lane, lane_value(rejected, lane) + R(1.0))
                                back = with_lane(back, lane, R(1.0))
                                # a jump of several levels stops at the floor, which is tried before giving up
                                if new_lv > max_level and lv < max_level:
                                    new_lv = max_level
                                if new_lv > max_level:
                                    alive = with_lane(alive, lane, R(0.0))
                                    if L.owns(i, lane, batch) != 0:
                                        arm = L.arm_of(i, lane, batch)
                                        status_out[arm] = step_offset + s + 1
                                        fail_time_out[arm] = t_i + step * lane_value(ticks, lane) / R(tps)
                                        reason_out[arm] = why
                                        if why == 1:
                                            constraint_error_out[arm] = wp.max(lane_value(cres, lane), lane_value(dx, lane))
                                        else:
                                            constraint_error_out[arm] = e
                                    new_lv = max_level
                            level = with_lane(level, lane, R(new_lv))
                            if wp.static(ENERGY):
                                # the next step extrapolates its predictor after an easy step of the same size
                                calm = R(0.0)
                                if why == 0 and new_lv == lv and lane_value(it, lane) <= R(SMOOTH_SOLVES) \
                                        and lane_value(nf, lane) <= R(1.0):
                                    calm = R(1.0)
                                smooth = with_lane(smooth, lane, calm)
                    if any_on(took) != 0:
                        keep_rows(took, i, n, b_q, b_v)
                    if any_on(back) != 0:
                        keep_rows(back, i, n, s_q, q)
                        keep_rows(back, i, n, s_v, qd)
                        keep_rows(back, i, n, s_vh, v_old)
                        keep_reals(back, i, n, s_lam, lam)
                    active = times(alive, below(ticks, R(tps)))
                if any_on(alive) == 0:
                    break
        store_adaptive_lanes(i, batch, alive, worst, level, newton, factors, accepted, rejected, hmin, hmax,
                             constraint_error_out, level_io, newton_out, factor_out, accepted_out, rejected_out,
                             hmin_out, hmax_out)

    @wp.func
    def advance_doubling(ob: CT.Obstacle, joint: Any, pa: int, i: int, batch: int, n: int, link_length: R, u: P.Controls,
                         u_times: wp.array(dtype=R),
                         t_start: R, step: R, steps: int, step_offset: int, constraint_tol: R, newton_tol: R,
                         max_newton: int, chord_rate: R, max_level: int, rtol: R,
                         q: Any, qd: Any, lam: Any, target: Any, q_old: Any, v_old: Any, y: Any, vh: Any,
                         force: Any, fric: Any, band: Any, work: Any, rhs: Any, cp: Any, dp: Any, sigma_out: Any,
                         s_q: Any, s_v: Any, s_vh: Any, s_lam: Any, b_q: Any, b_v: Any,
                         level_io: wp.array(dtype=int),
                         status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R),
                         newton_out: wp.array(dtype=int), factor_out: wp.array(dtype=int),
                         accepted_out: wp.array(dtype=int), rejected_out: wp.array(dtype=int),
                         hmin_out: wp.array(dtype=R), hmax_out: wp.array(dtype=R),
                         fail_time_out: wp.array(dtype=R), reason_out: wp.array(dtype=int),
                         schedule_out: wp.array2d(dtype=int)):
        """``steps`` output sub-intervals of size ``step`` (= h_max) with error-controlled steps (issue 23).

        Step doubling: a step H = step / 2^level is taken once whole and once as two halves from the
        same start; the halves are kept, err = max_j max(|dq_j|, H |dv_j|) / 3 / (rtol N l) (the
        Richardson estimate of the halves' local error, order 2). err <= 1: accepted, and the level
        goes down one (H doubles) where err <= GROW_ERR and the step's end is aligned to 2H; err > 1
        or a Newton failure: rejected, back to the start, the level up by what err^(1/3) asks (one at
        least), to the floor max_level - 1 at most (H = step / 2^(max_level-1), its halves step /
        2^max_level). A step rejected at the floor stops the arm:
        status = its global step + 1, fail_time_out the time, reason_out 1 (Newton failed) or 2
        (error above tolerance). The level is per arm (per lane) and carried between launches in
        level_io, so a batch integrates every arm as it would alone. The accepted steps' levels are
        recorded in order: schedule_out[arm, a] = the level of the arm's a-th accepted step since the
        start (a = accepted_out + those of this launch), where a < schedule_out.shape[1] (width 0: none
        recorded); the differentiated map replays that sequence (control/kernels/implicit_taped.py).
        """
        zero = zero_like(joint[pa, 0].inv_mass)
        alive, worst, level, hmin, hmax = load_adaptive_lanes(zero, i, batch, status_out, constraint_error_out,
                                                              level_io, hmin_out, hmax_out)
        newton = zero
        factors = zero
        accepted = zero
        rejected = zero
        inv_tol = R(1.0) / (rtol * R(n) * link_length)
        if any_on(alive) != 0:
            if u.shape[1] == 1:
                L.control_targets(joint, pa, i, batch, u, u_times, splat(zero, t_start), alive, n, target)
            tps = int(1) << max_level
            for s in range(steps):
                t_i = t_start + R(s) * step
                ticks = zero
                phase = zero
                active = alive
                while any_on(active) != 0:
                    h = splat(zero, step)
                    t_mid = zero
                    start = zero
                    for lane in range(wp.static(KL)):
                        lv = int(lane_value(level, lane))
                        ph = int(lane_value(phase, lane))
                        tk = lane_value(ticks, lane)
                        fspan = R(tps >> lv)
                        hh = step / R(int(1) << lv)
                        tm = tk + R(0.5) * fspan
                        if ph == 0:
                            if lane_value(active, lane) != R(0.0):
                                start = with_lane(start, lane, R(1.0))
                        else:
                            hh = R(0.5) * hh
                            tm = tk + R(0.25) * fspan
                            if ph == 2:
                                tm = tk + R(0.75) * fspan
                        h = with_lane(h, lane, hh)
                        t_mid = with_lane(t_mid, lane, t_i + step * tm / R(tps))
                    if any_on(start) != 0:
                        keep_rows(start, i, n, q, s_q)
                        keep_rows(start, i, n, qd, s_v)
                        keep_rows(start, i, n, v_old, s_vh)
                        keep_reals(start, i, n, lam, s_lam)
                    ok, cres, dx, it, nf = implicit_substep_contact(
                        ob, joint, pa, i, batch, n, u, u_times, t_mid, h, active, zero, link_length, constraint_tol,
                        newton_tol, max_newton, chord_rate, q, qd, lam, target, q_old, v_old, y, vh, force, fric, band,
                        work, rhs, cp, dp, sigma_out)
                    newton = newton + it
                    factors = factors + nf
                    failed = active - ok
                    # the whole step done: keep it, back to the start for the halves
                    whole = zero
                    # the halves done: their error against the whole step
                    halves = zero
                    for lane in range(wp.static(KL)):
                        if lane_value(ok, lane) != R(0.0):
                            ph = int(lane_value(phase, lane))
                            if ph == 0:
                                whole = with_lane(whole, lane, R(1.0))
                            if ph == 2:
                                halves = with_lane(halves, lane, R(1.0))
                    err = zero
                    if any_on(halves) != 0:
                        for j in range(1, n + 1):
                            ax, ay = get_xy(q, i, j)
                            bx, by = get_xy(b_q, i, j)
                            vx, vy = get_xy(qd, i, j)
                            wx, wy = get_xy(b_v, i, j)
                            e_q = wp.max(wp.abs(ax - bx), wp.abs(ay - by))
                            e_v = times(wp.max(wp.abs(vx - wx), wp.abs(vy - wy)), R(2.0) * h)
                            err = wp.max(err, wp.max(e_q, e_v))
                        err = times(halves, err) * (inv_tol / R(3.0))
                    if any_on(whole) != 0:
                        keep_rows(whole, i, n, q, b_q)
                        keep_rows(whole, i, n, qd, b_v)
                    if any_on(failed) != 0:
                        # a failed Newton solve: the retries start from q_n (as the fixed step's halving)
                        for k in range(n + 1):
                            ox, oy = get_xy(s_vh, i, k)
                            set_xy(s_vh, i, k, select(failed, zero, ox), select(failed, zero, oy))
                    # back to the start: after the whole step, a failure, or rejected halves
                    back = zero
                    for lane in range(wp.static(KL)):
                        if lane_value(active, lane) != R(0.0):
                            lv = int(lane_value(level, lane))
                            ph = int(lane_value(phase, lane))
                            span = tps >> lv
                            hh = step / R(int(1) << lv)
                            new_lv = lv
                            why = 0
                            if lane_value(ok, lane) == R(0.0):
                                why = 1
                                new_lv = lv + 1
                            elif ph < 2:
                                phase = with_lane(phase, lane, R(ph + 1))
                                if ph == 0:
                                    back = with_lane(back, lane, R(1.0))
                            else:
                                e = lane_value(err, lane)
                                if e <= R(1.0):
                                    # accepted
                                    worst = with_lane(worst, lane, wp.max(lane_value(worst, lane), lane_value(cres, lane)))
                                    if L.owns(i, lane, batch) != 0:
                                        arm = L.arm_of(i, lane, batch)
                                        slot = accepted_out[arm] + int(lane_value(accepted, lane))
                                        if slot < schedule_out.shape[1]:
                                            schedule_out[arm, slot] = lv
                                    accepted = with_lane(accepted, lane, lane_value(accepted, lane) + R(1.0))
                                    if lane_value(hmax, lane) == R(0.0):
                                        hmin = with_lane(hmin, lane, hh)
                                    hmin = with_lane(hmin, lane, wp.min(lane_value(hmin, lane), hh))
                                    hmax = with_lane(hmax, lane, wp.max(lane_value(hmax, lane), hh))
                                    itk = int(lane_value(ticks, lane)) + span
                                    ticks = with_lane(ticks, lane, R(itk))
                                    phase = with_lane(phase, lane, R(0.0))
                                    if lv > 0 and e <= R(GROW_ERR) and itk % (2 * span) == 0:
                                        new_lv = lv - 1
                                else:
                                    why = 2
                                    # err ~ H^3: the level that brings it to SAFETY^3 of the tolerance
                                    up = int(1)
                                    while up < 8 and e > R(SAFETY_CUBED) * wp.pow(R(8.0), R(up)):
                                        up = up + 1
                                    new_lv = lv + up
                            if why != 0:
                                rejected = with_lane(rejected, lane, lane_value(rejected, lane) + R(1.0))
                                phase = with_lane(phase, lane, R(0.0))
                                back = with_lane(back, lane, R(1.0))
                                # a jump of several levels stops at the floor, which is tried before giving up
                                if new_lv > max_level - 1 and lv < max_level - 1:
                                    new_lv = max_level - 1
                                if new_lv >= max_level:
                                    # rejected at the floor: the halves would be below step / 2^max_level
                                    alive = with_lane(alive, lane, R(0.0))
                                    if L.owns(i, lane, batch) != 0:
                                        arm = L.arm_of(i, lane, batch)
                                        status_out[arm] = step_offset + s + 1
                                        fail_time_out[arm] = t_i + step * lane_value(ticks, lane) / R(tps)
                                        reason_out[arm] = why
                                        if why == 1:
                                            constraint_error_out[arm] = wp.max(lane_value(cres, lane), lane_value(dx, lane))
                                        else:
                                            constraint_error_out[arm] = lane_value(err, lane)
                                    new_lv = max_level - 1
                            level = with_lane(level, lane, R(new_lv))
                    if any_on(back) != 0:
                        keep_rows(back, i, n, s_q, q)
                        keep_rows(back, i, n, s_v, qd)
                        keep_rows(back, i, n, s_vh, v_old)
                        keep_reals(back, i, n, s_lam, lam)
                    active = times(alive, below(ticks, R(tps)))
                if any_on(alive) == 0:
                    break
        store_adaptive_lanes(i, batch, alive, worst, level, newton, factors, accepted, rejected, hmin, hmax,
                             constraint_error_out, level_io, newton_out, factor_out, accepted_out, rejected_out,
                             hmin_out, hmax_out)

    @wp.func
    def advance_adaptive(ob: CT.Obstacle, joint: Any, pa: int, i: int, batch: int, n: int, link_length: R, u: P.Controls,
                         u_times: wp.array(dtype=R),
                         t_start: R, step: R, steps: int, step_offset: int, constraint_tol: R, newton_tol: R,
                         max_newton: int, chord_rate: R, max_level: int, rtol: R,
                         q: Any, qd: Any, lam: Any, target: Any, q_old: Any, v_old: Any, y: Any, vh: Any,
                         force: Any, fric: Any, band: Any, work: Any, rhs: Any, cp: Any, dp: Any, sigma_out: Any,
                         s_q: Any, s_v: Any, s_vh: Any, s_lam: Any, b_q: Any, b_v: Any,
                         level_io: wp.array(dtype=int),
                         status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R),
                         newton_out: wp.array(dtype=int), factor_out: wp.array(dtype=int),
                         accepted_out: wp.array(dtype=int), rejected_out: wp.array(dtype=int),
                         hmin_out: wp.array(dtype=R), hmax_out: wp.array(dtype=R),
                         fail_time_out: wp.array(dtype=R), reason_out: wp.array(dtype=int),
                         schedule_out: wp.array2d(dtype=int)):
        """Error-controlled steps with the kernels' estimator (ESTIMATORS): advance_doubling or advance_local."""
        if wp.static(LOCAL):
            advance_local(ob, joint, pa, i, batch, n, link_length, u, u_times, t_start, step, steps, step_offset,
                          constraint_tol, newton_tol, max_newton, chord_rate, max_level, rtol, q, qd, lam, target,
                          q_old, v_old, y, vh, force, fric, band, work, rhs, cp, dp, sigma_out, s_q, s_v, s_vh, s_lam,
                          b_q, b_v, level_io, status_out, constraint_error_out, newton_out, factor_out, accepted_out,
                          rejected_out, hmin_out, hmax_out, fail_time_out, reason_out, schedule_out)
        else:
            advance_doubling(ob, joint, pa, i, batch, n, link_length, u, u_times, t_start, step, steps, step_offset,
                             constraint_tol, newton_tol, max_newton, chord_rate, max_level, rtol, q, qd, lam, target,
                             q_old, v_old, y, vh, force, fric, band, work, rhs, cp, dp, sigma_out, s_q, s_v, s_vh,
                             s_lam, b_q, b_v, level_io, status_out, constraint_error_out, newton_out, factor_out,
                             accepted_out, rejected_out, hmin_out, hmax_out, fail_time_out, reason_out, schedule_out)

    names = dict(physics=P, layout=L, Band=L.Band, joint_hessian_blocks=joint_hessian_blocks,
                 assemble_jacobian=assemble_jacobian, assemble_jacobian_contact=assemble_jacobian_contact,
                 band_factor=band_factor, band_solve=band_solve, band_solve_transposed=band_solve_transposed,
                 midpoint_state=midpoint_state, step_residual=step_residual, step_residual_at=step_residual_at,
                 assemble_step_jacobian=assemble_step_jacobian, discrete_gradient_forces=discrete_gradient_forces,
                 scheme=scheme, implicit_substep=implicit_substep,
                 implicit_substep_contact=implicit_substep_contact, contact=CT,
                 advance_implicit=advance_implicit, advance_adaptive=advance_adaptive)

    if lanes == 0:
        @wp.kernel(module="unique")
        def advance_arms_implicit(
            joint: P.JointRows, link_length: R, nodes: int,
            u: P.Controls, u_times: wp.array(dtype=R),
            t_start: R, step: R, steps: int, step_offset: int, constraint_tol: R, newton_tol: R, max_newton: int,
            chord_rate: R, max_halvings: int,
            q: P.Vec2Rows, qd: P.Vec2Rows, lam: P.RealRows, target: P.RealRows,
            q_old: P.Vec2Rows, v_old: P.Vec2Rows, y: P.Vec2Rows, vh: P.Vec2Rows, force: P.Vec2Rows,
            fric: P.Vec2Rows, band: wp.array3d(dtype=R), rhs: P.RealRows, cp: P.RealRows, dp: P.RealRows,
            obstacle: CT.Obstacle,
            sigma_out: P.RealRows, status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R),
            newton_out: wp.array(dtype=int), factor_out: wp.array(dtype=int), halvings_out: wp.array(dtype=int),
        ):
            """advance_implicit of every arm, one thread per arm (one arm never needs a second band), with the
            object ``obstacle`` (physics/contact.obstacle_struct; the taped rollout passes an inactive one)."""
            arm = wp.tid()
            advance_implicit(obstacle, joint, arm % joint.shape[0], arm, q.shape[0], nodes, link_length, u, u_times,
                             t_start, step, steps, step_offset, constraint_tol, newton_tol, max_newton, chord_rate,
                             max_halvings, q, qd, lam, target, q_old, v_old, y, vh, force, fric, band, band, rhs, cp,
                             dp, sigma_out, status_out, constraint_error_out, newton_out, factor_out, halvings_out)

        names["advance_arms_implicit"] = advance_arms_implicit
        @wp.kernel(module="unique")
        def advance_arms_adaptive(
            joint: P.JointRows, link_length: R, nodes: int,
            u: P.Controls, u_times: wp.array(dtype=R),
            t_start: R, step: R, steps: int, step_offset: int, constraint_tol: R, newton_tol: R, max_newton: int,
            chord_rate: R, max_level: int, rtol: R,
            q: P.Vec2Rows, qd: P.Vec2Rows, lam: P.RealRows, target: P.RealRows,
            q_old: P.Vec2Rows, v_old: P.Vec2Rows, y: P.Vec2Rows, vh: P.Vec2Rows, force: P.Vec2Rows,
            fric: P.Vec2Rows, band: wp.array3d(dtype=R), rhs: P.RealRows, cp: P.RealRows, dp: P.RealRows,
            s_q: P.Vec2Rows, s_v: P.Vec2Rows, s_vh: P.Vec2Rows, s_lam: P.RealRows, b_q: P.Vec2Rows, b_v: P.Vec2Rows,
            level_io: wp.array(dtype=int), obstacle: CT.Obstacle,
            sigma_out: P.RealRows, status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R),
            newton_out: wp.array(dtype=int), factor_out: wp.array(dtype=int),
            accepted_out: wp.array(dtype=int), rejected_out: wp.array(dtype=int),
            hmin_out: wp.array(dtype=R), hmax_out: wp.array(dtype=R),
            fail_time_out: wp.array(dtype=R), reason_out: wp.array(dtype=int), schedule_out: wp.array2d(dtype=int),
        ):
            """advance_adaptive of every arm, one thread per arm."""
            arm = wp.tid()
            advance_adaptive(obstacle, joint, arm % joint.shape[0], arm, q.shape[0], nodes, link_length, u, u_times, t_start,
                             step, steps, step_offset, constraint_tol, newton_tol, max_newton, chord_rate, max_level,
                             rtol, q, qd, lam, target, q_old, v_old, y, vh, force, fric, band, band, rhs, cp, dp,
                             sigma_out, s_q, s_v, s_vh, s_lam, b_q, b_v, level_io, status_out, constraint_error_out,
                             newton_out, factor_out, accepted_out, rejected_out, hmin_out, hmax_out, fail_time_out,
                             reason_out, schedule_out)

        names["advance_arms_adaptive"] = advance_arms_adaptive
        return _pytypes.SimpleNamespace(**names)

    K = L.lanes
    RL = L.real_lanes
    Rows, LaneRows = L.Reals, L.groups.LaneRows

    @wp.func
    def load_lanes(src: wp.array2d(dtype=V), g: int, batch: int, n: int, dst: LaneRows):
        """The group's arms' rows of src (B, N+1) into lane rows."""
        for k in range(n + 1):
            x = RL()
            y = RL()
            for lane in range(wp.static(K)):
                v = src[L.arm_of(g, lane, batch), k]
                x[lane] = v[0]
                y[lane] = v[1]
            dst.x[g, k] = x
            dst.y[g, k] = y

    @wp.func
    def store_lanes(src: LaneRows, g: int, batch: int, n: int, dst: wp.array2d(dtype=V)):
        """Lane rows back into the arms' rows of dst (B, N+1), padding left out."""
        for lane in range(wp.static(K)):
            if L.owns(g, lane, batch) != 0:
                arm = g * K + lane
                for k in range(n + 1):
                    dst[arm, k] = V(src.x[g, k][lane], src.y[g, k][lane])

    @wp.func
    def store_reals(src: Rows, g: int, batch: int, n: int, dst: wp.array2d(dtype=R)):
        for lane in range(wp.static(K)):
            if L.owns(g, lane, batch) != 0:
                arm = g * K + lane
                for k in range(n + 1):
                    dst[arm, k] = src[g, k][lane]

    @wp.kernel(module="unique")
    def advance_groups_implicit(
        # model (the joint table in lanes), batch
        gj: L.Joint, link_length: R, nodes: int, batch: int,
        # control
        u: P.Controls, u_times: wp.array(dtype=R),
        # integration
        t_start: R, step: R, steps: int, step_offset: int, constraint_tol: R, newton_tol: R, max_newton: int,
        chord_rate: R, max_halvings: int,
        # the arms' state (read at the start, written at the end with sigma and the targets)
        q_arms: wp.array2d(dtype=V), qd_arms: wp.array2d(dtype=V), target_arms: wp.array2d(dtype=R),
        sigma_arms: wp.array2d(dtype=R),
        # group rows: the state, the multipliers and vh_n-1/2 (v_old, kept between launches), scratch
        q: LaneRows, qd: LaneRows, lam: Rows, target: Rows, q_old: LaneRows, v_old: LaneRows, y: LaneRows,
        vh: LaneRows, force: LaneRows, fric: LaneRows, band: L.Band, work: L.Band, rhs: Rows, cp: Rows, dp: Rows,
        sigma: Rows, obstacle: CT.Obstacle,
        # out
        status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R), newton_out: wp.array(dtype=int),
        factor_out: wp.array(dtype=int), halvings_out: wp.array(dtype=int),
    ):
        """advance_implicit of the K arms g*K .. g*K+K-1 (one thread per group)."""
        g = wp.tid()
        n = nodes
        load_lanes(q_arms, g, batch, n, q)
        load_lanes(qd_arms, g, batch, n, qd)
        advance_implicit(obstacle, gj, g, g, batch, n, link_length, u, u_times, t_start, step, steps, step_offset, constraint_tol, newton_tol,
                         max_newton, chord_rate, max_halvings, q, qd, lam, target, q_old, v_old, y, vh, force, fric,
                         band, work, rhs, cp, dp, sigma, status_out, constraint_error_out, newton_out, factor_out,
                         halvings_out)
        store_lanes(q, g, batch, n, q_arms)
        store_lanes(qd, g, batch, n, qd_arms)
        store_reals(sigma, g, batch, n, sigma_arms)
        store_reals(target, g, batch, n, target_arms)

    @wp.kernel(module="unique")
    def advance_groups_adaptive(
        gj: L.Joint, link_length: R, nodes: int, batch: int,
        u: P.Controls, u_times: wp.array(dtype=R),
        t_start: R, step: R, steps: int, step_offset: int, constraint_tol: R, newton_tol: R, max_newton: int,
        chord_rate: R, max_level: int, rtol: R,
        q_arms: wp.array2d(dtype=V), qd_arms: wp.array2d(dtype=V), target_arms: wp.array2d(dtype=R),
        sigma_arms: wp.array2d(dtype=R),
        q: LaneRows, qd: LaneRows, lam: Rows, target: Rows, q_old: LaneRows, v_old: LaneRows, y: LaneRows,
        vh: LaneRows, force: LaneRows, fric: LaneRows, band: L.Band, work: L.Band, rhs: Rows, cp: Rows, dp: Rows,
        sigma: Rows, s_q: LaneRows, s_v: LaneRows, s_vh: LaneRows, s_lam: Rows, b_q: LaneRows, b_v: LaneRows,
        level_io: wp.array(dtype=int), obstacle: CT.Obstacle,
        status_out: wp.array(dtype=int), constraint_error_out: wp.array(dtype=R), newton_out: wp.array(dtype=int),
        factor_out: wp.array(dtype=int), accepted_out: wp.array(dtype=int), rejected_out: wp.array(dtype=int),
        hmin_out: wp.array(dtype=R), hmax_out: wp.array(dtype=R), fail_time_out: wp.array(dtype=R),
        reason_out: wp.array(dtype=int), schedule_out: wp.array2d(dtype=int),
    ):
        """advance_adaptive of the K arms g*K .. g*K+K-1 (one thread per group)."""
        g = wp.tid()
        n = nodes
        load_lanes(q_arms, g, batch, n, q)
        load_lanes(qd_arms, g, batch, n, qd)
        advance_adaptive(obstacle, gj, g, g, batch, n, link_length, u, u_times, t_start, step, steps, step_offset,
                         constraint_tol, newton_tol, max_newton, chord_rate, max_level, rtol, q, qd, lam, target,
                         q_old, v_old, y, vh, force, fric, band, work, rhs, cp, dp, sigma, s_q, s_v, s_vh, s_lam,
                         b_q, b_v, level_io, status_out, constraint_error_out, newton_out, factor_out, accepted_out,
                         rejected_out, hmin_out, hmax_out, fail_time_out, reason_out, schedule_out)
        store_lanes(q, g, batch, n, q_arms)
        store_lanes(qd, g, batch, n, qd_arms)
        store_reals(sigma, g, batch, n, sigma_arms)
        store_reals(target, g, batch, n, target_arms)

    names.update(advance_groups_implicit=advance_groups_implicit,
                 advance_groups_adaptive=advance_groups_adaptive, lanes=K, real_lanes=RL, LaneRows=LaneRows)
    return _pytypes.SimpleNamespace(**names)


def implicit_step(precision) -> _pytypes.SimpleNamespace:
    """The one-arm-per-thread kernels (``advance_arms_implicit``; the taped rollout's step)."""
    return implicit_kernels(precision, 0)
