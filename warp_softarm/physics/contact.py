"""The object as an obstacle in the dynamics: the paper's inside term as a potential, written once.

For an object Omega with signed distance phi (negative inside; statics/grasp.py's Circle,
Rectangle, Polygon), the obstacle potential of the arm is the inside term of the grasp
functional (paper eq. contactfunctional),

    V_obs(q) = 1/(2 tau_c) int_0^1 dist(q(s), boundary)^2 chi_Omega(q(s)) ds
             ~ sum_m W_m phi(P_m)^2 [phi(P_m) < 0] / (2 tau_c),

on the static grasp's own contact quadrature (statics/grasp.contact_quadrature's W_in points:
the joints with the trapezoid weights for discretization "paper", CONTACT_GAUSS Gauss-Legendre
points per link for "consistent"): a point at fraction t of link k is P = (1-t) q_{k-1} + t q_k,
so its force -grad V(P) acts on q_k with the share t and on q_{k-1} with 1-t. Points on the base
joint q_0 are dropped (q_0 is clamped: they exert no force and add a constant to the energy).

Per point, with a = W_m / tau_c where phi < 0 (else 0) and phi Hess(phi) = h (I - n n^T)
(n = grad phi; circle h = phi/|P - c|, polygon edge h = 0, polygon vertex h = 1):

    V = a phi^2 / 2,   grad V = a phi n,   Hess V = a (n n^T + h (I - n n^T)).

V is C^1 across the boundary (phi = 0 there), piecewise C^2. Inside a polygon dist has kinks on
the medial axis (two features equally near: the bisectors of the convex corners): there V stays
continuous but its gradient jumps; we take the nearest feature found first in the edge order
(strict <), i.e. the gradient and Hessian of one smooth branch, as the static grasp does. A
trajectory crosses a kink at isolated instants; energy still converges about as h^2 there, but
irregularly (tests/test_dynamics_contact.py: 205x over 16x in h through a concave polygon, against
a clean 4x per halving on a circle). Inside is the crossing number (even-odd rule), so any
simple polygon works, concave ones included.

Objects and quadrature are uploaded per arm, batch leading (:func:`obstacle_struct`): kind,
circle (c_x, c_y, r), a padded vertex array with its count, the points' link, fraction and weight
with their count (rows 1 or B each); ``active = 0`` (no object) makes every pass a no-op, and the
force loops skip it entirely, so a run without an object is today's arithmetic bit for bit.

Optional contact damping ``damping`` (c, off by default): a viscous force on a point inside,
proportional to its depth, F_P = -c a |phi| v_P (the contact force's magnitude times c times the
velocity of the point; continuous in q, zero at the boundary). It is linear and symmetric in the
velocities, so its adjoint in v is itself applied to the adjoint row (as the arm's friction);
:func:`contact_damping_adjoint` adds its derivative in q.
"""

import types as _pytypes
from typing import Any, Sequence

import numpy as np
import warp as wp

from warp_softarm.errors import InputError
from warp_softarm.model.precision import as_precision, types_of
from warp_softarm.physics.terms import precision_factory

OBJECT_CIRCLE = 0
OBJECT_POLYGON = 1


@precision_factory
def contact(precision) -> _pytypes.SimpleNamespace:
    """The obstacle struct and its functions for one precision (cached)."""
    T = types_of(precision)
    R, V = T.real, T.vec2
    # the statics' float64 guards (bit-identical there); float32 cannot hold 1e-300 / 1e300
    TINY = R(1.0e-300) if T.np_dtype == np.float64 else R(1.0e-30)
    HUGE = R(1.0e300) if T.np_dtype == np.float64 else R(1.0e30)

    @wp.struct
    class Obstacle:
        """The object of every arm (rows o = arm % kind.shape[0]) and the obstacle quadrature
        (rows r = arm % pt_count.shape[0]: point m < pt_count[r] on link pt_link[r, m] >= 1 at
        fraction pt_frac[r, m] with weight pt_w[r, m], W_in; pt_w_out[r, m], W_out (the grasp weight mu0,
        the grasp cost only: 0 in the dynamics)); inv_tau = 1/tau_c; damping = c; active = 0: none."""

        kind: wp.array(dtype=int)
        circle: wp.array2d(dtype=R)
        verts: wp.array3d(dtype=R)
        nverts: wp.array(dtype=int)
        pt_link: wp.array2d(dtype=int)
        pt_frac: wp.array2d(dtype=R)
        pt_w: wp.array2d(dtype=R)
        pt_w_out: wp.array2d(dtype=R)
        pt_count: wp.array(dtype=int)
        inv_tau: R
        damping: R
        active: int

    @wp.func
    def signed_distance(kind: int, cx: R, cy: R, radius: R, verts: wp.array3d(dtype=R), o: int, nv: int,
                        x: R, y: R):
        """(phi, n_x, n_y, h): signed distance (< 0 inside), n = grad phi, phi Hess(phi) = h (I - n n^T)
        (statics/kernels/grasp.signed_distance calls this one in float64)."""
        if kind == OBJECT_CIRCLE:
            dx = x - cx
            dy = y - cy
            d = wp.sqrt(dx * dx + dy * dy)
            if d < TINY:
                return -radius, R(1.0), R(0.0), R(0.0)
            phi = d - radius
            return phi, dx / d, dy / d, phi / d
        # polygon (counter-clockwise): nearest feature (first in edge order on a tie) + crossing number
        best = HUGE
        footx = R(0.0)
        footy = R(0.0)
        normx = R(0.0)
        normy = R(0.0)
        vertex = int(0)
        inside = int(0)
        for e in range(nv):
            ax = verts[o, e, 0]
            ay = verts[o, e, 1]
            e2 = (e + 1) % nv
            bx = verts[o, e2, 0]
            by = verts[o, e2, 1]
            ex = bx - ax
            ey = by - ay
            len2 = ex * ex + ey * ey
            s = ((x - ax) * ex + (y - ay) * ey) / len2
            is_vertex = int(0)
            if s <= R(0.0):
                s = R(0.0)
                is_vertex = 1
            if s >= R(1.0):
                s = R(1.0)
                is_vertex = 1
            cxp = ax + s * ex
            cyp = ay + s * ey
            d2 = (x - cxp) * (x - cxp) + (y - cyp) * (y - cyp)
            if d2 < best:
                best = d2
                footx = cxp
                footy = cyp
                vertex = is_vertex
                ln = wp.sqrt(len2)
                normx = ey / ln
                normy = -ex / ln
            if (ay > y) != (by > y):
                xc = ax + (y - ay) * ex / ey
                if x < xc:
                    inside = 1 - inside
        d = wp.sqrt(best)
        sign = R(1.0)
        if inside == 1:
            sign = R(-1.0)
        if d < TINY:
            return R(0.0), normx, normy, R(0.0)
        h = R(0.0)
        if vertex == 1:
            h = R(1.0)
        return sign * d, sign * (x - footx) / d, sign * (y - footy) / d, h

    @wp.func
    def object_distance(ob: Obstacle, arm: int, x: R, y: R):
        """signed_distance to arm's object."""
        o = arm % ob.kind.shape[0]
        return signed_distance(ob.kind[o], ob.circle[o, 0], ob.circle[o, 1], ob.circle[o, 2], ob.verts, o,
                               ob.nverts[o], x, y)

    @wp.func
    def inside_stiffness(phi: R, weight: R, inv_tau: R) -> R:
        """a = W / tau_c inside (phi < 0), 0 outside: chi_Omega."""
        if phi < R(0.0):
            return weight * inv_tau
        return R(0.0)

    @wp.func
    def obstacle_potential(ob: Obstacle, arm: int, x: R, y: R, weight: R) -> R:
        """W phi^2 chi_Omega / (2 tau_c) at the point (x, y)."""
        phi, nx, ny, h = object_distance(ob, arm, x, y)
        return R(0.5) * inside_stiffness(phi, weight, ob.inv_tau) * phi * phi

    @wp.func
    def obstacle_gradient(ob: Obstacle, arm: int, x: R, y: R, weight: R):
        """grad (W phi^2 chi / (2 tau_c)) = a phi n."""
        phi, nx, ny, h = object_distance(ob, arm, x, y)
        ap = inside_stiffness(phi, weight, ob.inv_tau) * phi
        return ap * nx, ap * ny

    @wp.func
    def obstacle_hessian_product(ob: Obstacle, arm: int, x: R, y: R, weight: R, bx: R, by: R):
        """Hess V b = a (n (n.b) + h (b - n (n.b)))."""
        phi, nx, ny, h = object_distance(ob, arm, x, y)
        a = inside_stiffness(phi, weight, ob.inv_tau)
        nb = nx * bx + ny * by
        return a * (nx * nb + h * (bx - nx * nb)), a * (ny * nb + h * (by - ny * nb))

    @wp.func
    def contact_damping_rate(ob: Obstacle, arm: int, x: R, y: R, weight: R) -> R:
        """c a |phi|: the viscous rate of a point inside (0 outside and at the boundary)."""
        phi, nx, ny, h = object_distance(ob, arm, x, y)
        return ob.damping * inside_stiffness(phi, weight, ob.inv_tau) * wp.abs(phi)

    @wp.func
    def contact_damping_rate_gradient(ob: Obstacle, arm: int, x: R, y: R, weight: R):
        """grad (c a |phi|) = -c a n inside (phi < 0), 0 outside."""
        phi, nx, ny, h = object_distance(ob, arm, x, y)
        ca = -ob.damping * inside_stiffness(phi, weight, ob.inv_tau)
        return ca * nx, ca * ny

    @wp.func
    def quadrature_row(ob: Obstacle, arm: int) -> int:
        return arm % ob.pt_count.shape[0]

    @wp.func
    def blend(t: R, a: R, b: R) -> R:
        """(1-t) a + t b, and b itself at t = 1 (a joint, bit for bit; statics contact_point)."""
        if t < R(1.0):
            return (R(1.0) - t) * a + t * b
        return b

    # ------------------------------------------------------------ a quadrature point on link k: P = (1-t) q_{k-1} + t q_k
    # link_point reads P from a row, link_share is a row's share at P (the transpose's input side), and
    # spread_to_link adds a point vector back to the row (q_0 is clamped: its share is dropped).

    @wp.func
    def link_point(q: wp.array2d(dtype=V), arm: int, k: int, t: R):
        """P = (1-t) q_{k-1} + t q_k of one arm, by components."""
        a = q[arm, k - 1]
        b = q[arm, k]
        return blend(t, a[0], b[0]), blend(t, a[1], b[1])

    @wp.func
    def link_share(bar: wp.array2d(dtype=V), arm: int, k: int, t: R):
        """t bar_k + (1-t) bar_{k-1} (bar_0 dropped) of one arm, by components."""
        pb = t * bar[arm, k]
        if t < R(1.0) and k >= 2:
            pb = pb + (R(1.0) - t) * bar[arm, k - 1]
        return pb[0], pb[1]

    @wp.func
    def spread_to_link(out: wp.array2d(dtype=V), arm: int, k: int, t: R, gx: R, gy: R):
        """out_k += t g, out_{k-1} += (1-t) g (out_0 untouched) of one arm."""
        out[arm, k] = out[arm, k] + V(t * gx, t * gy)
        if t < R(1.0) and k >= 2:
            out[arm, k - 1] = out[arm, k - 1] + V((R(1.0) - t) * gx, (R(1.0) - t) * gy)

    @wp.func
    def lane_value(x: Any, g: int, k: int, lane: int):
        return x[g, k][lane]

    @wp.func
    def lane_add(x: Any, g: int, k: int, lane: int, value: R):
        row = x[g, k]
        row[lane] = row[lane] + value
        x[g, k] = row

    @wp.func
    def link_point_lane(x: Any, y: Any, g: int, lane: int, k: int, t: R):
        """link_point for the arm in ``lane`` of group g (rows (G, N+1) of K-vectors)."""
        return (blend(t, lane_value(x, g, k - 1, lane), lane_value(x, g, k, lane)),
                blend(t, lane_value(y, g, k - 1, lane), lane_value(y, g, k, lane)))

    @wp.func
    def link_share_lane(x: Any, y: Any, g: int, lane: int, k: int, t: R):
        """link_share for the arm in ``lane`` of group g."""
        px = t * lane_value(x, g, k, lane)
        py = t * lane_value(y, g, k, lane)
        if t < R(1.0) and k >= 2:
            px = px + (R(1.0) - t) * lane_value(x, g, k - 1, lane)
            py = py + (R(1.0) - t) * lane_value(y, g, k - 1, lane)
        return px, py

    @wp.func
    def spread_to_link_lane(x: Any, y: Any, g: int, lane: int, k: int, t: R, gx: R, gy: R):
        """spread_to_link for the arm in ``lane`` of group g."""
        lane_add(x, g, k, lane, t * gx)
        lane_add(y, g, k, lane, t * gy)
        if t < R(1.0) and k >= 2:
            lane_add(x, g, k - 1, lane, (R(1.0) - t) * gx)
            lane_add(y, g, k - 1, lane, (R(1.0) - t) * gy)

    # ------------------------------------------------------------ per-arm passes (rows (B, N+1) of vec2)

    @wp.func
    def add_obstacle_forces(ob: Obstacle, arm: int, q: wp.array2d(dtype=V), force: wp.array2d(dtype=V)):
        """F_k -= t grad V(P), F_{k-1} -= (1-t) grad V(P) for every point P on link k (F_0 untouched)."""
        r = quadrature_row(ob, arm)
        for m in range(ob.pt_count[r]):
            k = ob.pt_link[r, m]
            t = ob.pt_frac[r, m]
            px, py = link_point(q, arm, k, t)
            gx, gy = obstacle_gradient(ob, arm, px, py, ob.pt_w[r, m])
            spread_to_link(force, arm, k, t, -gx, -gy)

    @wp.func
    def obstacle_force_adjoint(ob: Obstacle, arm: int, q: wp.array2d(dtype=V), fbar: wp.array2d(dtype=V),
                               qbar: wp.array2d(dtype=V)):
        """qbar += (dF_obs/dq)^T fbar: per point pbar = t fbar_k + (1-t) fbar_{k-1} (fbar_0 dropped:
        F_0 = 0), qbar_k -= t H pbar, qbar_{k-1} -= (1-t) H pbar (H symmetric)."""
        r = quadrature_row(ob, arm)
        for m in range(ob.pt_count[r]):
            k = ob.pt_link[r, m]
            t = ob.pt_frac[r, m]
            px, py = link_point(q, arm, k, t)
            pbx, pby = link_share(fbar, arm, k, t)
            hx, hy = obstacle_hessian_product(ob, arm, px, py, ob.pt_w[r, m], pbx, pby)
            spread_to_link(qbar, arm, k, t, -hx, -hy)

    @wp.func
    def obstacle_energy(ob: Obstacle, arm: int, q: wp.array2d(dtype=V)) -> R:
        """V_obs of one arm (the quadrature's sum)."""
        r = quadrature_row(ob, arm)
        total = R(0.0)
        for m in range(ob.pt_count[r]):
            t = ob.pt_frac[r, m]
            px, py = link_point(q, arm, ob.pt_link[r, m], t)
            total += obstacle_potential(ob, arm, px, py, ob.pt_w[r, m])
        return total

    @wp.func
    def add_contact_damping(ob: Obstacle, arm: int, q: wp.array2d(dtype=V), qd: wp.array2d(dtype=V),
                            fric: wp.array2d(dtype=V)):
        """fric_k -= t c a |phi| v_P, fric_{k-1} -= (1-t) c a |phi| v_P, v_P = (1-t) v_{k-1} + t v_k."""
        r = quadrature_row(ob, arm)
        for m in range(ob.pt_count[r]):
            k = ob.pt_link[r, m]
            t = ob.pt_frac[r, m]
            px, py = link_point(q, arm, k, t)
            vpx, vpy = link_point(qd, arm, k, t)
            rate = contact_damping_rate(ob, arm, px, py, ob.pt_w[r, m])
            spread_to_link(fric, arm, k, t, -rate * vpx, -rate * vpy)

    @wp.func
    def contact_damping_adjoint(ob: Obstacle, arm: int, q: wp.array2d(dtype=V), qd: wp.array2d(dtype=V),
                                bar: wp.array2d(dtype=V), qbar: wp.array2d(dtype=V)):
        """qbar += d(bar . F_cd(q, v))/dq: with bar . F_cd = -sum_P rate(P) (v_P . bar_P), per point
        qbar_k += t g, qbar_{k-1} += (1-t) g, g = -(v_P . bar_P) grad rate(P) (bar_0 dropped as F_0)."""
        r = quadrature_row(ob, arm)
        for m in range(ob.pt_count[r]):
            k = ob.pt_link[r, m]
            t = ob.pt_frac[r, m]
            px, py = link_point(q, arm, k, t)
            vpx, vpy = link_point(qd, arm, k, t)
            pbx, pby = link_share(bar, arm, k, t)
            gx, gy = contact_damping_rate_gradient(ob, arm, px, py, ob.pt_w[r, m])
            c = -(vpx * pbx + vpy * pby)
            spread_to_link(qbar, arm, k, t, c * gx, c * gy)

    # ------------------------------------------------------------ the grasp functional's state term (a cost, not a force)

    @wp.func
    def grasp_point_stiffness(ob: Obstacle, r: int, m: int, phi: R) -> R:
        """(W_in [phi < 0] + W_out [phi >= 0]) / tau: the grasp functional's weight at point m."""
        if phi < R(0.0):
            return ob.pt_w[r, m] * ob.inv_tau
        return ob.pt_w_out[r, m] * ob.inv_tau

    @wp.func
    def grasp_point_penalty(ob: Obstacle, arm: int, r: int, m: int, x: R, y: R) -> R:
        """phi^2 (W_in chi_in + W_out chi_out) / (2 tau) at the point (x, y) (paper eq. contactfunctional)."""
        phi, nx, ny, h = object_distance(ob, arm, x, y)
        return R(0.5) * grasp_point_stiffness(ob, r, m, phi) * phi * phi

    @wp.func
    def grasp_point_gradient(ob: Obstacle, arm: int, r: int, m: int, x: R, y: R):
        """Its gradient a phi n (C^1 across the boundary)."""
        phi, nx, ny, h = object_distance(ob, arm, x, y)
        ap = grasp_point_stiffness(ob, r, m, phi) * phi
        return ap * nx, ap * ny

    @wp.func
    def grasp_penalty(ob: Obstacle, arm: int, q: wp.array2d(dtype=V)) -> R:
        """1/(2 tau) sum_m phi(P_m)^2 (W_in chi_in + W_out chi_out) of one arm."""
        r = quadrature_row(ob, arm)
        total = R(0.0)
        for m in range(ob.pt_count[r]):
            px, py = link_point(q, arm, ob.pt_link[r, m], ob.pt_frac[r, m])
            total += grasp_point_penalty(ob, arm, r, m, px, py)
        return total

    @wp.func
    def add_grasp_penalty_gradient(ob: Obstacle, arm: int, q: wp.array2d(dtype=V), scale: R,
                                   qbar: wp.array2d(dtype=V)):
        """qbar += scale d(grasp_penalty)/dq (q_0 is clamped: its share is dropped)."""
        r = quadrature_row(ob, arm)
        for m in range(ob.pt_count[r]):
            k = ob.pt_link[r, m]
            t = ob.pt_frac[r, m]
            px, py = link_point(q, arm, k, t)
            gx, gy = grasp_point_gradient(ob, arm, r, m, px, py)
            spread_to_link(qbar, arm, k, t, scale * gx, scale * gy)

    # ------------------------------------------------------------ one lane of a group (rows (G, N+1) of K-vectors)

    @wp.func
    def add_obstacle_forces_lane(ob: Obstacle, arm: int, g: int, lane: int, qx: Any, qy: Any, fx: Any, fy: Any):
        """add_obstacle_forces for the arm in ``lane`` of group g."""
        r = quadrature_row(ob, arm)
        for m in range(ob.pt_count[r]):
            k = ob.pt_link[r, m]
            t = ob.pt_frac[r, m]
            px, py = link_point_lane(qx, qy, g, lane, k, t)
            gx, gy = obstacle_gradient(ob, arm, px, py, ob.pt_w[r, m])
            spread_to_link_lane(fx, fy, g, lane, k, t, -gx, -gy)

    @wp.func
    def add_contact_damping_lane(ob: Obstacle, arm: int, g: int, lane: int, qx: Any, qy: Any, vx: Any, vy: Any,
                                 fx: Any, fy: Any):
        """add_contact_damping for the arm in ``lane`` of group g."""
        r = quadrature_row(ob, arm)
        for m in range(ob.pt_count[r]):
            k = ob.pt_link[r, m]
            t = ob.pt_frac[r, m]
            px, py = link_point_lane(qx, qy, g, lane, k, t)
            vpx, vpy = link_point_lane(vx, vy, g, lane, k, t)
            rate = contact_damping_rate(ob, arm, px, py, ob.pt_w[r, m])
            spread_to_link_lane(fx, fy, g, lane, k, t, -rate * vpx, -rate * vpy)

    @wp.func
    def contact_damping_adjoint_lane(ob: Obstacle, arm: int, g: int, lane: int, qx: Any, qy: Any, vx: Any,
                                     vy: Any, bx: Any, by: Any, qbx: Any, qby: Any):
        """contact_damping_adjoint for the arm in ``lane`` of group g."""
        r = quadrature_row(ob, arm)
        for m in range(ob.pt_count[r]):
            k = ob.pt_link[r, m]
            t = ob.pt_frac[r, m]
            px, py = link_point_lane(qx, qy, g, lane, k, t)
            vpx, vpy = link_point_lane(vx, vy, g, lane, k, t)
            pbx, pby = link_share_lane(bx, by, g, lane, k, t)
            gx, gy = contact_damping_rate_gradient(ob, arm, px, py, ob.pt_w[r, m])
            c = -(vpx * pbx + vpy * pby)
            spread_to_link_lane(qbx, qby, g, lane, k, t, c * gx, c * gy)

    @wp.func
    def grasp_penalty_lane(ob: Obstacle, arm: int, g: int, lane: int, qx: Any, qy: Any) -> R:
        """grasp_penalty for the arm in ``lane`` of group g."""
        r = quadrature_row(ob, arm)
        total = R(0.0)
        for m in range(ob.pt_count[r]):
            px, py = link_point_lane(qx, qy, g, lane, ob.pt_link[r, m], ob.pt_frac[r, m])
            total += grasp_point_penalty(ob, arm, r, m, px, py)
        return total

    @wp.func
    def add_grasp_penalty_gradient_lane(ob: Obstacle, arm: int, g: int, lane: int, qx: Any, qy: Any, scale: R,
                                        qbx: Any, qby: Any):
        """add_grasp_penalty_gradient for the arm in ``lane`` of group g."""
        r = quadrature_row(ob, arm)
        for m in range(ob.pt_count[r]):
            k = ob.pt_link[r, m]
            t = ob.pt_frac[r, m]
            px, py = link_point_lane(qx, qy, g, lane, k, t)
            gx, gy = grasp_point_gradient(ob, arm, r, m, px, py)
            spread_to_link_lane(qbx, qby, g, lane, k, t, scale * gx, scale * gy)

    @wp.func
    def obstacle_force_adjoint_lane(ob: Obstacle, arm: int, g: int, lane: int, qx: Any, qy: Any, fbx: Any,
                                    fby: Any, qbx: Any, qby: Any):
        """obstacle_force_adjoint for the arm in ``lane`` of group g."""
        r = quadrature_row(ob, arm)
        for m in range(ob.pt_count[r]):
            k = ob.pt_link[r, m]
            t = ob.pt_frac[r, m]
            px, py = link_point_lane(qx, qy, g, lane, k, t)
            pbx, pby = link_share_lane(fbx, fby, g, lane, k, t)
            hx, hy = obstacle_hessian_product(ob, arm, px, py, ob.pt_w[r, m], pbx, pby)
            spread_to_link_lane(qbx, qby, g, lane, k, t, -hx, -hy)

    @wp.kernel(module="unique")
    def add_obstacle_forces_kernel(ob: Obstacle, q: wp.array2d(dtype=V), force: wp.array2d(dtype=V)):
        """force += F_obs(q) of every arm (the plain rollout's initial forces, the taped step)."""
        arm = wp.tid()
        add_obstacle_forces(ob, arm, q, force)

    @wp.kernel(enable_backward=False, module="unique")
    def obstacle_force_adjoint_kernel(ob: Obstacle, q: wp.array2d(dtype=V), fbar: wp.array2d(dtype=V),
                                      qbar: wp.array2d(dtype=V)):
        """qbar += (dF_obs/dq)^T fbar of every arm (the taped step's recorded adjoint)."""
        arm = wp.tid()
        obstacle_force_adjoint(ob, arm, q, fbar, qbar)

    @wp.kernel(enable_backward=False, module="unique")
    def add_contact_damping_kernel(ob: Obstacle, q: wp.array2d(dtype=V), qd: wp.array2d(dtype=V),
                                   force: wp.array2d(dtype=V), out: wp.array2d(dtype=V)):
        """out = force + F_cd(q, v) of every arm (the taped kicks' force with the contact damping)."""
        arm = wp.tid()
        for k in range(force.shape[1]):
            out[arm, k] = force[arm, k]
        add_contact_damping(ob, arm, q, qd, out)

    @wp.kernel(enable_backward=False, module="unique")
    def contact_damping_adjoint_kernel(ob: Obstacle, q: wp.array2d(dtype=V), qd: wp.array2d(dtype=V),
                                       out_bar: wp.array2d(dtype=V), force_bar: wp.array2d(dtype=V),
                                       qd_bar: wp.array2d(dtype=V), q_bar: wp.array2d(dtype=V)):
        """Adjoint of add_contact_damping_kernel: Fbar += outbar, vbar += F_cd(q, outbar) (F_cd is
        linear and symmetric in v), qbar += d(outbar . F_cd)/dq."""
        arm = wp.tid()
        for k in range(force_bar.shape[1]):
            force_bar[arm, k] = force_bar[arm, k] + out_bar[arm, k]
        add_contact_damping(ob, arm, q, out_bar, qd_bar)
        contact_damping_adjoint(ob, arm, q, qd, out_bar, q_bar)

    @wp.kernel(enable_backward=False, module="unique")
    def grasp_penalty_kernel(ob: Obstacle, q: wp.array2d(dtype=V), frame: int, out: wp.array2d(dtype=R)):
        """out[frame, arm] = the grasp functional's state term of every arm."""
        arm = wp.tid()
        out[frame, arm] = grasp_penalty(ob, arm, q)

    @wp.kernel(enable_backward=False, module="unique")
    def grasp_penalty_adjoint_kernel(ob: Obstacle, q: wp.array2d(dtype=V), frame: int, out_bar: wp.array2d(dtype=R),
                                     q_bar: wp.array2d(dtype=V)):
        """q_bar += out_bar[frame, arm] d(grasp_penalty)/dq (the taped loss's recorded adjoint)."""
        arm = wp.tid()
        add_grasp_penalty_gradient(ob, arm, q, out_bar[frame, arm], q_bar)

    @wp.kernel(enable_backward=False, module="unique")
    def obstacle_energy_kernel(ob: Obstacle, q: wp.array2d(dtype=V), out: wp.array(dtype=R)):
        """V_obs of every arm."""
        arm = wp.tid()
        out[arm] = obstacle_energy(ob, arm, q)

    @wp.kernel(enable_backward=False, module="unique")
    def obstacle_point_kernel(ob: Obstacle, arm: int, points: wp.array(dtype=V), weight: R, bar: V,
                              value_out: wp.array(dtype=R), grad_out: wp.array(dtype=V),
                              hess_out: wp.array(dtype=V)):
        """V, grad V and Hess V bar at points (tests)."""
        i = wp.tid()
        p = points[i]
        value_out[i] = obstacle_potential(ob, arm, p[0], p[1], weight)
        gx, gy = obstacle_gradient(ob, arm, p[0], p[1], weight)
        grad_out[i] = V(gx, gy)
        hx, hy = obstacle_hessian_product(ob, arm, p[0], p[1], weight, bar[0], bar[1])
        hess_out[i] = V(hx, hy)

    return _pytypes.SimpleNamespace(
        types=T, Obstacle=Obstacle, signed_distance=signed_distance, object_distance=object_distance,
        obstacle_potential=obstacle_potential, obstacle_gradient=obstacle_gradient,
        obstacle_hessian_product=obstacle_hessian_product, contact_damping_rate=contact_damping_rate,
        add_obstacle_forces=add_obstacle_forces, obstacle_force_adjoint=obstacle_force_adjoint,
        obstacle_energy=obstacle_energy, add_contact_damping=add_contact_damping,
        contact_damping_adjoint=contact_damping_adjoint, add_contact_damping_lane=add_contact_damping_lane,
        contact_damping_adjoint_lane=contact_damping_adjoint_lane,
        add_contact_damping_kernel=add_contact_damping_kernel, contact_damping_adjoint_kernel=contact_damping_adjoint_kernel,
        grasp_penalty=grasp_penalty, add_grasp_penalty_gradient=add_grasp_penalty_gradient,
        grasp_penalty_lane=grasp_penalty_lane, add_grasp_penalty_gradient_lane=add_grasp_penalty_gradient_lane,
        grasp_penalty_kernel=grasp_penalty_kernel, grasp_penalty_adjoint_kernel=grasp_penalty_adjoint_kernel,
        add_obstacle_forces_lane=add_obstacle_forces_lane, obstacle_force_adjoint_lane=obstacle_force_adjoint_lane,
        add_obstacle_forces_kernel=add_obstacle_forces_kernel,
        obstacle_force_adjoint_kernel=obstacle_force_adjoint_kernel, obstacle_energy_kernel=obstacle_energy_kernel,
        obstacle_point_kernel=obstacle_point_kernel,
        quadrature_row=quadrature_row, link_point=link_point, link_point_lane=link_point_lane,
    )


#: Gauss-Legendre points per link of the inside term in "consistent" (statics/grasp.CONTACT_GAUSS;
#: tests/test_dynamics_contact.py checks that inside_quadrature is contact_quadrature's W_in part).
CONTACT_GAUSS = 3


def inside_quadrature(params) -> dict:
    """The inside term's points of one arm: link k >= 1, fraction t in (0, 1], weight W_in.

    "paper": the joints k = 1..N (fraction 1) with the trapezoid weights; "consistent":
    CONTACT_GAUSS Gauss-Legendre points per link with weights l w_g: the W_in points of the static
    grasp's statics/grasp.contact_quadrature without the base joint (q_0 is clamped)."""
    n = params.nodes
    if getattr(params, "discretization", "paper") == "paper":
        return {"link": np.arange(1, n + 1, dtype=np.int32), "frac": np.ones(n),
                "w_in": np.asarray(params.quadrature_weights, dtype=np.float64)[1:], "w_out": np.zeros(n)}
    l = 1.0 / n
    x, wg = np.polynomial.legendre.leggauss(CONTACT_GAUSS)
    tg, wg = 0.5 * (x + 1.0), 0.5 * wg
    link = np.repeat(np.arange(1, n + 1, dtype=np.int32), CONTACT_GAUSS)
    return {"link": link, "frac": np.tile(tg, n), "w_in": np.tile(l * wg, n), "w_out": np.zeros(n * CONTACT_GAUSS)}


def object_arrays(objects: Sequence, field: str = "obstacle"):
    """(kind, circle (c_x, c_y, r), padded vertices, vertex count) of objects with the statics'
    interface: a circle has ``center`` and ``radius``, a polygon ``vertices()`` (counter-clockwise)."""
    kinds, circ, polys = [], [], []
    for o in objects:
        if hasattr(o, "radius") and hasattr(o, "center"):
            kinds.append(OBJECT_CIRCLE)
            circ.append([*o.center, o.radius])
            polys.append(np.zeros((0, 2)))
        elif callable(getattr(o, "vertices", None)):
            kinds.append(OBJECT_POLYGON)
            circ.append([0.0, 0.0, 0.0])
            polys.append(np.asarray(o.vertices(), dtype=np.float64))
        else:
            raise InputError(field, type(o).__name__, "expected a Circle, Rectangle or Polygon (statics.grasp)")
    nv = np.array([len(v) for v in polys], dtype=np.int32)
    verts = np.zeros((len(objects), max(1, int(nv.max())), 2))
    for i, v in enumerate(polys):
        verts[i, : len(v)] = v
    return np.array(kinds, dtype=np.int32), np.array(circ, dtype=np.float64), verts, nv


def obstacle_struct(obstacle, params: Sequence, batch: int, *, tau: float, damping: float = 0.0,
                    precision="float64", device: str = "cpu", field: str = "obstacle", quadratures=None):
    """The Obstacle struct of one or B objects (None: no object, every pass a no-op) on the arms
    ``params`` (1 or B ArmParams: their discretization picks the quadrature, :func:`inside_quadrature`).

    ``quadratures`` (rows 1 or B of dicts link, frac, w_in, w_out): other points instead, e.g. the
    grasp functional's (statics/grasp.contact_quadrature with a grasp weight; grasp_penalty)."""
    K = contact(as_precision(precision))
    T = K.types
    ob = K.Obstacle()
    for name, v in (("obstacle_tau", tau),):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not np.isfinite(v) or v <= 0:
            raise InputError(name, v, "must be a positive number")
    if isinstance(damping, bool) or not isinstance(damping, (int, float, np.floating)) or not np.isfinite(damping) \
            or damping < 0:
        raise InputError("obstacle_friction", damping, "must be a number >= 0")
    dt = T.np_dtype

    def arr(x, dtype=None):
        return wp.array(np.ascontiguousarray(x, dtype=dt if dtype is None else np.int32),
                        dtype=T.real if dtype is None else int, device=device)

    if obstacle is None:
        ob.kind, ob.nverts, ob.pt_count = arr([0], int), arr([0], int), arr([0], int)
        ob.circle = arr(np.zeros((1, 3)))
        ob.verts = wp.zeros((1, 1, 2), dtype=T.real, device=device)
        ob.pt_link = arr(np.zeros((1, 1)), int)
        ob.pt_frac, ob.pt_w, ob.pt_w_out = arr(np.ones((1, 1))), arr(np.zeros((1, 1))), arr(np.zeros((1, 1)))
        ob.inv_tau, ob.damping, ob.active = T.real(1.0 / tau), T.real(0.0), 0
        return ob
    objs = [obstacle] if not isinstance(obstacle, (list, tuple)) else list(obstacle)
    if len(objs) not in (1, batch):
        raise InputError(field, len(objs), f"expected one object or B = {batch}")
    kinds, circ, verts, nv = object_arrays(objs, field)
    if quadratures is None:
        quadratures = [inside_quadrature(p) for p in params]
    quads = []
    for qd in quadratures:
        # q_0 is clamped: its points exert no force and add a constant to a cost
        keep = ((qd["w_in"] > 0) | (qd["w_out"] > 0)) & (qd["link"] >= 1)
        quads.append({k: np.asarray(qd[k])[keep] for k in ("link", "frac", "w_in", "w_out")})
    m = max(1, max(len(q["link"]) for q in quads))
    link = np.ones((len(quads), m), dtype=np.int32)
    frac, w, w_out = np.ones((len(quads), m)), np.zeros((len(quads), m)), np.zeros((len(quads), m))
    for i, q in enumerate(quads):
        c = len(q["link"])
        link[i, :c], frac[i, :c], w[i, :c], w_out[i, :c] = q["link"], q["frac"], q["w_in"], q["w_out"]
    ob.kind, ob.nverts = arr(kinds, int), arr(nv, int)
    ob.circle = arr(circ)
    ob.verts = wp.array(np.ascontiguousarray(verts, dtype=dt), dtype=T.real, device=device)
    ob.pt_link, ob.pt_frac, ob.pt_w, ob.pt_w_out = arr(link, int), arr(frac), arr(w), arr(w_out)
    ob.pt_count = arr([len(q["link"]) for q in quads], int)
    ob.inv_tau, ob.damping, ob.active = T.real(1.0 / tau), T.real(damping), 1
    return ob
