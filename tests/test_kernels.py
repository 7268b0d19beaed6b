"""Kernels against a slow NumPy reference, and Warp's adjoints of the physics functions.

The conservative force kernel must equal -grad V of the NumPy potential (central differences),
the friction kernel -grad_v R (R is quadratic: central differences are exact up to round-off),
the energy kernel's potential the NumPy V, and the tape's gradient of V the force (so a taped
rollout for optimal control differentiates the same physics).
"""

import numpy as np
import pytest
import warp as wp

from warp_softarm.model.equilibrium import positions_from_turning_angles
from warp_softarm.dynamics.integrator import Rollout
from warp_softarm.physics.terms import physics
from warp_softarm.dynamics.kernels.rollout import rollout
from warp_softarm.physics.table import build_model, joint_table
from warp_softarm.model.params import make_params
from warp_softarm.dynamics.state import as_tabulated

FD_STEP = 1e-6          # central-difference step on positions (arm length 1)
FORCE_RTOL = 1e-6       # relative to max |F|: FD truncation O(h^2) and round-off
GRADCHECK_TOL = 1e-5    # adjoint vs finite differences in float64
N = 12


def numpy_potential(p, q, u):
    """Slow reference of V = sum_{k<N} G_k/l^3 + B_k/(2 l^5) + H_k/(2 l) (docs/model.md), on the
    coefficients of the joint table (either discretization)."""
    l = p.link_length
    t = joint_table(p)
    d = np.vstack([[0.0, -l], np.diff(q, axis=0)])
    a, b = d[:-1], d[1:]
    c = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    dot = np.sum(a * b, axis=1)
    k = slice(0, p.nodes)
    target = np.sin(t["alpha"][k] * np.clip(u[k], -1, 1))
    G = t["nu"][k] * np.maximum(t["cos_alpha"][k] - dot / l**2, 0.0) ** 2
    B = t["eps"][k] * c**2
    H = t["mu"][k] * (target - c / l**2) ** 2
    return np.sum(G / l**3 + B / (2 * l**5) + H / (2 * l))


def numpy_rayleigh(p, v):
    """R = sum_{k<N} gamma_k |d'_{k+1} - d'_k|^2 / (2 l^3) + (environmental) 1/2 sum beta_k w_k |v_k|^2."""
    l = p.link_length
    t = joint_table(p)
    dv = np.vstack([[0.0, 0.0], np.diff(v, axis=0)])
    e = dv[1:] - dv[:-1]
    internal = np.sum(t["gamma"][:-1] * np.sum(e**2, axis=1)) / (2 * l**3)
    env = 0.5 * np.sum(t["beta_w"] * np.sum(v**2, axis=1))
    return internal + env


def _state(p, rng):
    # turning angles up to 1.5 alpha so that the curvature-constraint penalty is active somewhere
    theta = rng.uniform(-1.5, 1.5, p.nodes + 1) * p.alpha
    theta[-1] = 0
    q = positions_from_turning_angles(theta, p.link_length)
    q[1:] += 1e-3 * rng.standard_normal(q[1:].shape)  # off the constraint manifold too
    return q


def _params():
    return make_params(N, nu="0.3*(1-0.09*s)", gamma="1e-3*(2-s)")


def _kernel_forces(p, q, u, v):
    prec = "float64"
    model = build_model(p, precision=prec)
    tab = as_tabulated(u, p.nodes)
    ro = Rollout(model, tab, q[None], targets=np.zeros((1, 2)), dt=1e-3, substeps=1)
    force = ro.force.numpy()[0]
    K = rollout(prec)
    qd = wp.array(v[None], dtype=wp.vec2d)
    fric = wp.zeros_like(ro.fric)

    @wp.kernel
    def friction_only(joint: wp.array2d(dtype=physics(prec).JointParams), qd: wp.array2d(dtype=wp.vec2d),
                      n: int, l: wp.float64, fric: wp.array2d(dtype=wp.vec2d)):
        arm = wp.tid()
        K.eval_friction_forces(joint, 0, qd, arm, n, l, fric)

    wp.launch(friction_only, dim=1, inputs=[model.joint, qd, p.nodes, wp.float64(p.link_length), fric])
    return force, fric.numpy()[0], ro


def test_conservative_forces_equal_minus_grad_potential(rng):
    p = _params()
    q = _state(p, rng)
    u = rng.uniform(-1.2, 1.2, p.nodes + 1)
    force, _, _ = _kernel_forces(p, q, u, np.zeros_like(q))
    fd = np.zeros_like(q)
    for j in range(1, p.nodes + 1):
        for c in range(2):
            qp, qm = q.copy(), q.copy()
            qp[j, c] += FD_STEP
            qm[j, c] -= FD_STEP
            fd[j, c] = -(numpy_potential(p, qp, u) - numpy_potential(p, qm, u)) / (2 * FD_STEP)
    scale = np.max(np.abs(fd))
    err = np.max(np.abs(force - fd)) / scale
    assert err < FORCE_RTOL, f"force kernel vs -grad V: relative error {err:.3g}"


def test_friction_forces_equal_minus_grad_rayleigh(rng):
    p = _params()
    q = _state(p, rng)
    v = rng.standard_normal(q.shape)
    v[0] = 0
    _, fric, _ = _kernel_forces(p, q, np.zeros(p.nodes + 1), v)
    fd = np.zeros_like(v)
    for j in range(1, p.nodes + 1):
        for c in range(2):
            vp, vm = v.copy(), v.copy()
            vp[j, c] += FD_STEP
            vm[j, c] -= FD_STEP
            fd[j, c] = -(numpy_rayleigh(p, vp) - numpy_rayleigh(p, vm)) / (2 * FD_STEP)
    err = np.max(np.abs(fric - fd)) / np.max(np.abs(fd))
    assert err < FORCE_RTOL, f"friction kernel vs -grad R: relative error {err:.3g}"


def test_energy_kernel_matches_numpy(rng):
    p = _params()
    q = _state(p, rng)
    u = rng.uniform(-0.9, 0.9, p.nodes + 1)
    _, _, ro = _kernel_forces(p, q, u, np.zeros_like(q))
    obs = ro.measure()
    ref = numpy_potential(p, q, u)
    assert obs["E"][0] == pytest.approx(ref, rel=1e-12)
    assert obs["J_u"][0] == pytest.approx(np.sum(p.control_weights * u**2), rel=1e-12)


def test_tape_gradient_of_potential_is_minus_force(rng):
    """d/dq of the summed joint potentials by wp.Tape equals -F from the force kernel."""
    prec = "float64"
    P = physics(prec)
    p = _params()
    q = _state(p, rng)
    u = rng.uniform(-0.9, 0.9, p.nodes + 1)
    force, _, _ = _kernel_forces(p, q, u, np.zeros_like(q))
    model = build_model(p, precision=prec)
    target = np.sin(p.alpha * np.clip(u, -1, 1))

    @wp.kernel
    def potential_sum(joint: wp.array2d(dtype=P.JointParams), q: wp.array2d(dtype=wp.vec2d),
                      target: wp.array2d(dtype=wp.float64), l: wp.float64, out: wp.array(dtype=wp.float64)):
        arm, k = wp.tid()
        a = P.link_vector(q, arm, k, l)
        b = P.link_vector(q, arm, k + 1, l)
        wp.atomic_add(out, arm, P.joint_potential(a, b, joint[0, k], target[arm, k], l))

    qa = wp.array(q[None], dtype=wp.vec2d, requires_grad=True)
    ta = wp.array(target[None], dtype=wp.float64)
    out = wp.zeros(1, dtype=wp.float64, requires_grad=True)
    tape = wp.Tape()
    with tape:
        wp.launch(potential_sum, dim=(1, p.nodes), inputs=[model.joint, qa, ta, wp.float64(p.link_length)],
                  outputs=[out])
    tape.backward(grads={out: wp.array([1.0], dtype=wp.float64)})
    grad = qa.grad.numpy()[0]
    err = np.max(np.abs(grad[1:] + force[1:])) / np.max(np.abs(force))
    assert err < 1e-12, f"tape gradient vs force: {err:.3g}"


def test_gradcheck_joint_potential(rng):
    """warp.autograd.gradcheck of the joint potential at a random non-trivial state."""
    from warp.autograd import gradcheck

    prec = "float64"
    P = physics(prec)
    p = _params()
    table = joint_table(p)
    model = build_model(p, precision=prec)
    q = _state(p, rng)

    @wp.kernel
    def joint_potentials(joint: wp.array2d(dtype=P.JointParams), q: wp.array2d(dtype=wp.vec2d),
                         target: wp.array(dtype=wp.float64), l: wp.float64, out: wp.array2d(dtype=wp.float64)):
        arm, k = wp.tid()
        a = P.link_vector(q, arm, k, l)
        b = P.link_vector(q, arm, k + 1, l)
        out[arm, k] = P.joint_potential(a, b, joint[0, k], target[k], l)

    qa = wp.array(q[None], dtype=wp.vec2d, requires_grad=True)
    target = wp.array(np.sin(table["alpha"] * 0.5), dtype=wp.float64, requires_grad=True)
    out = wp.zeros((1, p.nodes), dtype=wp.float64, requires_grad=True)
    ok = gradcheck(joint_potentials, dim=(1, p.nodes), inputs=[model.joint, qa, target, wp.float64(p.link_length)],
                   outputs=[out], eps=1e-7, atol=GRADCHECK_TOL, rtol=GRADCHECK_TOL, raise_exception=False,
                   show_summary=False, input_output_mask=[("q", "out"), ("target", "out")])
    assert ok


def test_precisions_agree(rng):
    """float32 and float64 kernels give the same forces to float32 round-off."""
    p = _params()
    q = _state(p, rng)
    u = rng.uniform(-0.9, 0.9, p.nodes + 1)
    f64, _, _ = _kernel_forces(p, q, u, np.zeros_like(q))
    model = build_model(p, precision="float32")
    ro = Rollout(model, as_tabulated(u, p.nodes), q[None], targets=np.zeros((1, 2)), dt=1e-3, substeps=1)
    f32 = ro.force.numpy()[0]
    # forces ~ eps/l^4 * angle: relative error of the float32 cross products ~ 1e-7 / l
    assert np.max(np.abs(f32 - f64)) / np.max(np.abs(f64)) < 1e-4
