"""Static optimal grasping: one Warp thread solves one (instance, start) problem.

Problem (paper eq. contactfunctional, docs/conventions.md section 3) over the controls of the
controlled joints:

    G(u) = 1/2 sum_k w_k u_k^2 + 1/(2 tau) sum_k phi(q_k)^2 (W_in_k [phi < 0] + W_out_k [phi >= 0])

phi the signed distance to the object (negative inside), W_in the trapezoid weights (the
obstacle term chi_inside), W_out the grasp weight mu0 (interval indicators times trapezoid
weights plus unit point masses). phi^2 is C^1 across the boundary (both one-sided derivatives
vanish there); only the second derivative jumps, so Newton's method sees a piecewise-C^2 cost
and the treatment is exact, without smoothing. The kinks of phi itself (medial axis) are
"min of smooth functions" kinks, which local minimizers generically avoid.

The sums run over contact points P_m (grasping.contact_quadrature: the joints for "paper",
Gauss-Legendre points along the links, interval ends and point masses at their arclength for
"consistent"); a point on link k (q_{k-1} to q_k) moves with theta_i, i <= k-1, like q_k.
Derivatives, with f_m = dG/dP_m and per-point Hessian H_m (O(M) gradient, O(N^2) Hessian):
    dG/dtheta_i = sum_{link(m)>i} (P_m - q_i) x f_m                          (suffix sums)
    d2G/dtheta_i dtheta_j = sum_{link(m)>j} [perp(P_m-q_i)^T H_m perp(P_m-q_j) - f_m.(P_m-q_j)], i <= j.
The projected Newton iteration is the skeleton of :mod:`statics_newton` (the one reach runs) with a
dense Cholesky of the free-set Hessian (:data:`KERNELS`); where it is not positive definite, the
same Levenberg-Marquardt ladder H + lam W.
"""

import warp as wp

from warp_softarm.statics.kernels.common import (CS, DIR, GRAD, GT, N_COMMON_FIELDS, QX, QY, SN, TP, TPP, U, F64_1D, F64_2D, F64_3D,
                             I32_1D, I32_2D, chain_rule, no_control, turning_derivatives, wp_struct)
from warp_softarm.physics.contact import OBJECT_CIRCLE, OBJECT_POLYGON, contact  # noqa: F401 (the object kinds)
from warp_softarm.statics.kernels.newton import projected_newton

wp.set_module_options({"enable_backward": False})

F64 = wp.float64

# Per-thread fields after the common ones (statics_common: U ... TPP, GT = dG/dtheta, SN, CS, SNT, CST, BLK; 0..15).
S0 = wp.constant(16)  # suffix sums over the contact points beyond joint j (links > j)
S1X = wp.constant(17)
S1Y = wp.constant(18)
S2XX = wp.constant(19)
S2XY = wp.constant(20)
S2YY = wp.constant(21)
PS = wp.constant(22)
FSX = wp.constant(23)
FSY = wp.constant(24)
SOL = wp.constant(25)
N_FIELDS = 26
assert N_COMMON_FIELDS == 16

_CONTACT = contact("float64")


@wp.func
def signed_distance(kind: int, cx: wp.float64, cy: wp.float64, radius: wp.float64,
                    verts: wp.array3d(dtype=wp.float64), o: int, nv: int,
                    x: wp.float64, y: wp.float64) -> wp.vec4d:
    """(phi, n_x, n_y, h): signed distance (< 0 inside), its gradient n, and h with
    phi * Hess(phi) = h (I - n n^T) (circle: h = phi/|q-c|; polygon edge: 0; vertex: 1): the one
    definition of physics/contact.py, which the dynamics' obstacle uses too."""
    phi, nx, ny, h = _CONTACT.signed_distance(kind, cx, cy, radius, verts, o, nv, x, y)
    return wp.vec4d(phi, nx, ny, h)


GraspData = wp_struct(
    "GraspData", """The grasp problem's rows: the objects (obj_*, leading dim 1 or B) and the contact
    quadrature (pt_*, leading dim 1 or B): point m < pt_count[r] of row r lies on link
    pt_link[r, m] (ascending; 0 = the base joint q_0) at the fraction pt_frac[r, m] in (0, 1] from
    q_{k-1} to q_k (1: the joint q_k), with the weights pt_w_in (obstacle, phi < 0) and
    pt_w_out (grasp weight mu0, phi >= 0).""", __name__,
    obj_kind=I32_1D, obj_circle=F64_2D, obj_verts=F64_3D, obj_nverts=I32_1D,
    pt_link=I32_2D, pt_frac=F64_2D, pt_w_in=F64_2D, pt_w_out=F64_2D, pt_count=I32_1D)


@wp.func
def object_distance(data: GraspData, b: int, x: wp.float64, y: wp.float64) -> wp.vec4d:
    """signed_distance to instance b's object."""
    o = b % data.obj_kind.shape[0]
    return signed_distance(data.obj_kind[o], data.obj_circle[o, 0], data.obj_circle[o, 1], data.obj_circle[o, 2],
                           data.obj_verts, o, data.obj_nverts[o], x, y)


@wp.func
def contact_point(work: wp.array3d(dtype=wp.float64), t: int, fqx: int, fqy: int, link: int,
                  frac: wp.float64) -> wp.vec2d:
    """The point at ``frac`` along link ``link`` (q_link itself, bit for bit, at frac = 1 or link 0)."""
    x = work[t, fqx, link]
    y = work[t, fqy, link]
    if link > 0 and frac < F64(1.0):
        x = (F64(1.0) - frac) * work[t, fqx, link - 1] + frac * x
        y = (F64(1.0) - frac) * work[t, fqy, link - 1] + frac * y
    return wp.vec2d(x, y)


@wp.func
def contact_weight(data: GraspData, r: int, m: int, phi: wp.float64) -> wp.float64:
    """W_out (grasp weight) outside the object, W_in (obstacle) inside."""
    if phi < F64(0.0):
        return data.pt_w_in[r, m]
    return data.pt_w_out[r, m]


@wp.func
def grasp_penalty(data: GraspData, b: int, n: int, inv_tau: wp.float64, work: wp.array3d(dtype=wp.float64), t: int,
                  fqx: int, fqy: int) -> wp.float64:
    """1/(2 tau) sum_m W_m phi(P_m)^2 over the contact points (paper eq. contactfunctional)."""
    r = b % data.pt_count.shape[0]
    total = F64(0.0)
    for m in range(data.pt_count[r]):
        pt = contact_point(work, t, fqx, fqy, data.pt_link[r, m], data.pt_frac[r, m])
        phi = object_distance(data, b, pt[0], pt[1])[0]
        total = total + F64(0.5) * inv_tau * contact_weight(data, r, m, phi) * phi * phi
    return total


@wp.func
def grasp_gradient(gain: wp.array2d(dtype=wp.float64), alpha: wp.array2d(dtype=wp.float64),
                   weight: wp.array2d(dtype=wp.float64), p: int, n: int, data: GraspData, b: int,
                   inv_tau: wp.float64, lo: wp.float64, hi: wp.float64,
                   work: wp.array3d(dtype=wp.float64), t: int) -> wp.vec2d:
    """Suffix sums over the contact points (a point on link k moves with theta_i, i <= k-1, like
    q_k), dG/dtheta_j = Q_j - q_j x F_j and dG/du = w u + theta' dG/dtheta; returns (KKT residual,
    max |theta'|). The point forces f = dG/dP and Hessians H = a n n^T + a h (I - n n^T) are
    formed on the fly (phi Hess(phi) = h (I - n n^T), signed_distance)."""
    r = b % data.pt_count.shape[0]
    s0 = F64(0.0)
    s1x = F64(0.0)
    s1y = F64(0.0)
    s2xx = F64(0.0)
    s2xy = F64(0.0)
    s2yy = F64(0.0)
    ps = F64(0.0)
    fsx = F64(0.0)
    fsy = F64(0.0)
    qs = F64(0.0)
    m = data.pt_count[r] - 1
    for jj in range(n + 1):
        j = n - jj
        qx = work[t, QX, j]
        qy = work[t, QY, j]
        work[t, S0, j] = s0
        work[t, S1X, j] = s1x
        work[t, S1Y, j] = s1y
        work[t, S2XX, j] = s2xx
        work[t, S2XY, j] = s2xy
        work[t, S2YY, j] = s2yy
        work[t, PS, j] = ps
        work[t, FSX, j] = fsx
        work[t, FSY, j] = fsy
        work[t, GT, j] = qs - (qx * fsy - qy * fsx)
        # the points of link j join the suffix: Ht = P^T H P = HB n n^T + HA (I - n n^T)
        while m >= 0:
            link = data.pt_link[r, m]
            if link != j:
                break
            pt = contact_point(work, t, QX, QY, link, data.pt_frac[r, m])
            px = pt[0]
            py = pt[1]
            sd = object_distance(data, b, px, py)
            phi = sd[0]
            a = inv_tau * contact_weight(data, r, m, phi)
            nx = sd[1]
            ny = sd[2]
            fx = a * phi * nx
            fy = a * phi * ny
            ha = a
            hb = a * sd[3]
            hxx = hb * nx * nx + ha * (F64(1.0) - nx * nx)
            hxy = (hb - ha) * nx * ny
            hyy = hb * ny * ny + ha * (F64(1.0) - ny * ny)
            hqx = hxx * px + hxy * py
            hqy = hxy * px + hyy * py
            s0 = s0 + px * hqx + py * hqy
            s1x = s1x + hqx
            s1y = s1y + hqy
            s2xx = s2xx + hxx
            s2xy = s2xy + hxy
            s2yy = s2yy + hyy
            ps = ps + fx * px + fy * py
            fsx = fsx + fx
            fsy = fsy + fy
            qs = qs + (px * fy - py * fx)
            m = m - 1
    acc = wp.vec2d(F64(0.0), F64(0.0))
    for k in range(n + 1):
        w = weight[p, k]
        if k == n or w == F64(0.0):
            no_control(work, t, k)
        else:
            uk = work[t, U, k]
            td = turning_derivatives(gain[p, k], alpha[p, k], uk, work[t, SN, k], work[t, CS, k])
            acc = chain_rule(work, t, k, w, uk, td, work[t, GT, k], lo, hi, acc)
    return acc


@wp.func
def grasp_diagonal(data: GraspData, b: int, n: int, inv_tau: wp.float64, work: wp.array3d(dtype=wp.float64), t: int,
                   k: int) -> wp.float64:
    """Active and near-tip joints step -g/w (the L2 gradient step)."""
    return F64(0.0)


@wp.func
def grasp_theta_hessian(work: wp.array3d(dtype=wp.float64), t: int, i: int, j: int) -> wp.float64:
    """d2G/dtheta_i dtheta_j for i <= j from the suffix sums at j."""
    qix = work[t, QX, i]
    qiy = work[t, QY, i]
    qjx = work[t, QX, j]
    qjy = work[t, QY, j]
    val = work[t, S0, j] - ((qix + qjx) * work[t, S1X, j] + (qiy + qjy) * work[t, S1Y, j])
    val = val + qix * (work[t, S2XX, j] * qjx + work[t, S2XY, j] * qjy)
    val = val + qiy * (work[t, S2XY, j] * qjx + work[t, S2YY, j] * qjy)
    val = val - work[t, PS, j] + work[t, FSX, j] * qjx + work[t, FSY, j] * qjy
    return val


@wp.func
def grasp_cholesky_solve(hess: wp.array3d(dtype=wp.float64), chol: wp.array3d(dtype=wp.float64),
                         weight: wp.array2d(dtype=wp.float64), p: int, work: wp.array3d(dtype=wp.float64),
                         free_index: wp.array2d(dtype=wp.int32), t: int, n_free: int, shift: wp.float64,
                         scale: wp.float64) -> int:
    """Cholesky of H + shift W on the free set (W = diag(w)) and the step -(H + shift W)^{-1} g into
    work[t, DIR]; returns 0 (nothing written) if a pivot is not > 1e-14 scale."""
    for j in range(n_free):
        acc = hess[t, j, j] + shift * weight[p, free_index[t, j]]
        for k in range(j):
            acc = acc - chol[t, j, k] * chol[t, j, k]
        if not (acc > F64(1.0e-14) * scale):
            return 0
        ljj = wp.sqrt(acc)
        chol[t, j, j] = ljj
        for i in range(j + 1, n_free):
            acc2 = hess[t, i, j]
            for k in range(j):
                acc2 = acc2 - chol[t, i, k] * chol[t, j, k]
            chol[t, i, j] = acc2 / ljj
    # forward / back substitution of L L^T d = -g
    for m in range(n_free):
        acc = -work[t, GRAD, free_index[t, m]]
        for k in range(m):
            acc = acc - chol[t, m, k] * work[t, SOL, k]
        work[t, SOL, m] = acc / chol[t, m, m]
    for mm in range(n_free):
        m = n_free - 1 - mm
        acc = work[t, SOL, m]
        for k in range(m + 1, n_free):
            acc = acc - chol[t, k, m] * work[t, SOL, k]
        work[t, SOL, m] = acc / chol[t, m, m]
    for m in range(n_free):
        work[t, DIR, free_index[t, m]] = work[t, SOL, m]
    return 1


@wp.func
def grasp_prepare(weight: wp.array2d(dtype=wp.float64), p: int, n: int, data: GraspData, b: int,
                  inv_tau: wp.float64, work: wp.array3d(dtype=wp.float64), free_index: wp.array2d(dtype=wp.int32),
                  t: int, n_free: int, hess: wp.array3d(dtype=wp.float64),
                  chol: wp.array3d(dtype=wp.float64)) -> wp.float64:
    """The dense exact Hessian of G on the free set into hess[t] (O(n_free^2) from the suffix sums);
    returns the mean |diagonal| (the scale of the Cholesky pivot test)."""
    scale = F64(0.0)
    for m in range(n_free):
        i = free_index[t, m]
        tpi = work[t, TP, i]
        for mm in range(m, n_free):
            j = free_index[t, mm]
            h = tpi * work[t, TP, j] * grasp_theta_hessian(work, t, i, j)
            if mm == m:
                h = h + weight[p, i] + work[t, TPP, i] * work[t, GT, i]
                scale = scale + wp.abs(h)
            hess[t, m, mm] = h
            hess[t, mm, m] = h
    if n_free > 0:
        scale = scale / F64(n_free)
    return scale


@wp.func
def grasp_direction(weight: wp.array2d(dtype=wp.float64), p: int, n: int, data: GraspData, b: int,
                    inv_tau: wp.float64, work: wp.array3d(dtype=wp.float64), free_index: wp.array2d(dtype=wp.int32),
                    t: int, n_free: int, exact: int, shift: wp.float64, prep: wp.float64,
                    hess: wp.array3d(dtype=wp.float64), chol: wp.array3d(dtype=wp.float64)) -> int:
    """Newton step -(H + shift W)^{-1} g on the free set (dense Cholesky); no Gauss-Newton model (exact = 0: 0)."""
    if n_free == 0:
        return 1
    if exact == 0:
        return 0
    return grasp_cholesky_solve(hess, chol, weight, p, work, free_index, t, n_free, shift, prep)


KERNELS = projected_newton(GraspData, grasp_penalty, grasp_gradient, grasp_diagonal, grasp_prepare, grasp_direction)


@wp.kernel
def grasp_min_distance_kernel(data: GraspData, q: wp.array3d(dtype=wp.float64),
                              min_distance_out: wp.array(dtype=wp.float64)):
    """min_k phi(q_k) over the joints per instance."""
    t = wp.tid()
    dmin = F64(1.0e300)
    for k in range(q.shape[1]):
        dmin = wp.min(dmin, object_distance(data, t, q[t, k, 0], q[t, k, 1])[0])
    min_distance_out[t] = dmin
