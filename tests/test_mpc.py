"""Closed-loop model predictive control (issue 13 part 3): the planner's initial state, the plant,
its disturbances, MPC against the open-loop optimum, ``softarm mpc``.

Small sizes (N = 10, T <= 0.6) keep these fast; nothing here is timed.
"""

import numpy as np
import pytest

#: as tests/test_control.py: tape vs central differences, fused/lanes vs tape
FD_STEP = 1e-5
FD_RTOL = 1e-6
ADJOINT_RTOL = 1e-10


def _params(nodes=10):
    from warp_softarm.model.presets import get_preset, params_from_preset

    pr = get_preset("paper-dynamic-test2")
    pr["nodes"] = nodes
    return params_from_preset(pr)


@pytest.fixture(scope="module")
def moving_state():
    """A state in motion (q, v on the constraint manifold) after 40 ms under a bending control."""
    from warp_softarm.dynamics.integrator import simulate

    p = _params()
    u = np.where(p.controlled, 0.8, 0.0)
    tr = simulate(p, u, T=0.04, dt=2e-3)
    q, v = tr.q[-1], tr.qdot[-1]
    assert np.max(np.abs(v)) > 0.1  # really moving
    return p, q, v


def test_initial_state_gradient_matches_tape_and_central_differences(moving_state):
    """DynamicObjective(initial_state=(q, v)) with v != 0: every path starts there; the lanes and
    fused gradients equal the tape's to 1e-10, the tape's equals central differences to 1e-6."""
    from warp_softarm.control.adjoint import DynamicObjective

    p, q, v = moving_state
    kw = dict(T=0.03, dt=2e-3, control_dt=6e-3, substeps=2, initial_state=(q, v))
    targets = np.array([[0.3563, -0.4423], [0.2, -0.8]])
    tape = DynamicObjective(p, targets, segment_intervals=4, adjoint="tape", **kw)
    rng = np.random.default_rng(3)
    u = 0.6 * rng.uniform(-1, 1, size=tape.control_shape) * tape.control_mask[:, None, :]
    parts, g_tape = tape.gradient(u)
    scale = np.max(np.abs(g_tape))
    for adjoint, seg in (("fused", 4), ("lanes", None)):
        other = DynamicObjective(p, targets, segment_intervals=seg, adjoint=adjoint, **kw)
        p_o, g_o = other.gradient(u)
        assert np.max(np.abs(g_o - g_tape)) <= ADJOINT_RTOL * scale, adjoint
        np.testing.assert_allclose(p_o.total_J, parts.total_J, rtol=1e-9)
        np.testing.assert_allclose(other.forward(u).total_J, parts.total_J, rtol=1e-9)
    for trial in range(2):
        d = rng.normal(size=u.shape) * tape.control_mask[:, None, :]
        fd = (tape.forward(u + FD_STEP * d).total_J - tape.forward(u - FD_STEP * d).total_J) / (2 * FD_STEP)
        an = np.sum(g_tape * d, axis=(1, 2))
        rel = np.abs(fd - an) / np.abs(an)
        assert np.all(rel < FD_RTOL), f"trial {trial}: tape {an}, central differences {fd}, rel {rel}"
    # the velocity matters: from rest at the same q the functional is another one
    rest = DynamicObjective(p, targets, adjoint="tape", **{**kw, "initial_state": (q, np.zeros_like(v))})
    assert np.all(np.abs(rest.forward(u).total_J - parts.total_J) > 1e-3 * np.abs(parts.total_J))
