"""Per-arm observables of a state: tip, the paper's energy curves, total energy, link error.

One thread per arm (a reduction along the chain). J_q*(t) = |q(1,t) - q*|^2,
J_u(t) = int u^2 ds (trapezoid weights, zero where mu = 0: no cost where the control has no
effect), J_v(t) = 1/2 int rho |q_t|^2 ds = 1/2 sum m_k |qdot_k|^2 (the kinetic energy, since
m_k = rho_k w_k), total mechanical energy E = J_v + sum_{k<N} V_k (paper Sec. 2.1, 3.2).
"""


import types as _pytypes

import warp as wp

from warp_softarm.physics.terms import physics, precision_factory


@precision_factory
def energy(precision) -> _pytypes.SimpleNamespace:
    """Build (once per precision) the observables kernel."""
    P = physics(precision)
    R, V = P.real, P.vec2

    @wp.func
    def tip_target_distance(tip: V, target: V) -> R:
        """J_q*(t) = |q(1,t) - q*|^2 (paper Sec. 3.2)."""
        d = tip - target
        return wp.dot(d, d)

    @wp.kernel(module="unique")
    def measure_arms(
        # model
        joint: P.JointRows, link_length: R, nodes: int,
        # control
        u: P.Controls, u_times: wp.array(dtype=R), t: R,
        # task
        targets: wp.array(dtype=V),
        # state in
        q: P.Vec2Rows, qd: P.Vec2Rows,
        # out
        tip_out: wp.array(dtype=V), jq_out: wp.array(dtype=R), ju_out: wp.array(dtype=R),
        jv_out: wp.array(dtype=R), energy_out: wp.array(dtype=R), link_error_out: wp.array(dtype=R),
    ):
        """Tip, J_q*, J_u, J_v, E = J_v + V and max_k ||d_k| - l| / l of every arm at time t."""
        arm = wp.tid()
        pa = arm % joint.shape[0]
        ua = arm % u.shape[0]
        n = nodes
        lo, w = P.control_segment(u_times, t)
        kinetic = R(0.0)
        potential = R(0.0)
        control_energy = R(0.0)
        link_error = R(0.0)
        a = P.clamp_ghost_link(link_length)
        for k in range(n + 1):
            jp = joint[pa, k]
            kinetic += P.kinetic_energy(qd[arm, k], jp)
            uk = wp.clamp(P.control_at(u, ua, lo, lo + 1, w, k), -jp.u_bound, jp.u_bound)
            control_energy += jp.u_weight * uk * uk
            if k < n:
                b = q[arm, k + 1] - q[arm, k]
                potential += P.joint_potential(a, b, jp, P.control_target(uk, jp.alpha, jp.u_bound), link_length)
                link_error = wp.max(link_error, wp.abs(wp.length(b) - link_length) / link_length)
                a = b
        tip = q[arm, n]
        tip_out[arm] = tip
        jq_out[arm] = tip_target_distance(tip, targets[arm % targets.shape[0]])
        ju_out[arm] = control_energy
        jv_out[arm] = kinetic
        energy_out[arm] = kinetic + potential
        link_error_out[arm] = link_error

    return _pytypes.SimpleNamespace(tip_target_distance=tip_target_distance, measure_arms=measure_arms)
