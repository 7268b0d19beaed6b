"""The taped adjoint of DynamicObjective (``adjoint="tape"``, the reference): each checkpoint
segment replayed under a ``wp.Tape`` with one state per internal step (control/kernels/taped_step.py,
the same physics ``@wp.func``'s as the rollouts), seeded with the later segment's adjoint."""

from __future__ import annotations

import numpy as np
import warp as wp


class TapedAdjoint:
    """DynamicObjective's tape path: its segment pool, the gradient and the taped step."""

    def _allocate(self):
        S = self.segment_intervals * self.substeps
        B, n1 = self.batch, self.nodes + 1
        T, dev = self.types, self.device

        def big(count, dtype=None, grad=True):
            return wp.zeros((count, B, n1), dtype=dtype or T.vec2, device=dev, requires_grad=grad)

        pool = {
            "Q": big(S + 1), "V": big(S + 1), "F": big(S + 1), "VH": big(S), "QP": big(S), "VP": big(S),
            "VH2": big(S), "LAM": big(S, T.real, False), "MU": big(S, T.real, False),
        }
        if self._damped:  # the kicks' forces with the contact damping (first, second kick)
            pool["FE1"], pool["FE2"] = big(S), big(S)
        pool["views"] = {k: [pool[k][i] for i in range(pool[k].shape[0])] for k in ("Q", "V", "F", "VH", "QP", "VP",
                                                                                   "VH2", "LAM", "MU")}
        pool["views"].update({k: [pool[k][i] for i in range(S)] for k in ("FE1", "FE2") if k in pool})
        pool["JQ"] = wp.zeros((self.segment_intervals + 1, B), dtype=T.real, device=dev, requires_grad=True)
        pool["JG"] = wp.zeros((self.segment_intervals + 1, B), dtype=T.real, device=dev, requires_grad=True)
        pool["loss"] = wp.zeros(B, dtype=T.real, device=dev, requires_grad=True)
        pool["ones"] = wp.array(np.ones(B, dtype=T.np_dtype), dtype=T.real, device=dev)
        pool["cp"] = wp.zeros((B, n1), dtype=T.real, device=dev)
        pool["dp"] = wp.zeros((B, n1), dtype=T.real, device=dev)
        pool["bar"] = wp.zeros((B, n1), dtype=T.vec2, device=dev)
        pool["targets"] = self._wp(self.targets, T.vec2)
        self._pool = pool
        return pool

    def _gradient_taped(self, u):
        """(Parts, dJ/du) by the tape (the reference the other paths are checked against)."""
        parts, cps = self.forward(u, checkpoints=True)
        pool = self._pool or self._allocate()
        T, m, k = self.types, self.model, self._k
        dev, B = self.device, self.batch
        u_wp = self._wp(u, T.real, requires_grad=True)
        a = self.weights
        adj_q = adj_v = None
        taped_total = np.zeros(B)
        for f0, q_cp, v_cp in reversed(cps):
            K = min(self.segment_intervals, self.n_intervals - f0)
            S = K * self.substeps
            last = f0 + K == self.n_intervals
            views = pool["views"]
            for name in ("Q", "V", "F", "VH", "QP", "VP", "VH2", "FE1", "FE2"):
                if name in pool:
                    pool[name].grad.zero_()
            pool["JQ"].zero_()
            pool["JQ"].grad.zero_()
            pool["JG"].zero_()
            pool["loss"].grad.zero_()
            Q, Vv, Fo = views["Q"], views["V"], views["F"]
            wp.copy(Q[0], q_cp)
            wp.copy(Vv[0], v_cp)
            fw = self._segment_frame_weights(f0, K, self.segment_intervals)
            fw_wp = self._wp(fw, T.real)
            n0 = f0 * self.substeps
            l_real, h = T.real(m.link_length), T.real(self.step)
            tape = wp.Tape()
            with tape:
                wp.launch(k.eval_conservative_forces, dim=(B, m.nodes + 1),
                          inputs=[m.joint, l_real, m.nodes, u_wp, int(self._step_lo[n0]), int(self._step_hi[n0]),
                                  T.real(self._step_w[n0]), Q[0]], outputs=[Fo[0]], device=dev)
                self._taped_obstacle(tape, Q[0], Fo[0])
                if f0 == 0:
                    wp.launch(k.tip_target_distance, dim=B, inputs=[Q[0], pool["targets"], m.nodes, 0],
                              outputs=[pool["JQ"]], device=dev)
                    self._taped_grasp(tape, pool, Q[0], 0)
                for i in range(S):
                    self._taped_step(tape, pool, i, n0 + i + 1, u_wp, l_real, h)
                    if (i + 1) % self.substeps == 0:
                        wp.launch(k.tip_target_distance, dim=B,
                                  inputs=[Q[i + 1], pool["targets"], m.nodes, (i + 1) // self.substeps],
                                  outputs=[pool["JQ"]], device=dev)
                        self._taped_grasp(tape, pool, Q[i + 1], (i + 1) // self.substeps)
                wp.launch(k.segment_loss, dim=B,
                          inputs=[m.joint, m.nodes, fw_wp, T.real(a.distance), T.real(a.kinetic if last else 0.0),
                                  pool["JQ"], Vv[S]], outputs=[pool["loss"]], device=dev)
            taped_total += pool["loss"].numpy()
            seeds = {pool["loss"]: pool["ones"]}
            if self.grasp.active != 0:
                # a_g sum_f c_f G(q(t_f)): its adjoint seeds the frames' penalties (recorded in _taped_grasp)
                taped_total += a.grasp * (fw @ pool["JG"].numpy().astype(np.float64))
                seeds[pool["JG"]] = self._wp(np.repeat(a.grasp * fw[:, None], B, axis=1), T.real)
            if adj_q is not None:
                seeds[Q[S]] = adj_q
                seeds[Vv[S]] = adj_v
            tape.backward(grads=seeds)
            adj_q, adj_v = wp.clone(Q[0].grad), wp.clone(Vv[0].grad)
            tape.launches = []  # drop the closures; the pool is reused by the next segment
        grad = u_wp.grad.numpy().astype(np.float64)
        _, _, grad_u = self.control_energy(u)
        grad = (grad + a.control * grad_u) * self.control_mask[:, None, :]
        self.taped_state_part = taped_total  # a_q int_Jq + a_v J_v(T) as the taped replay computed it
        self.stats["gradient_runs"] += 1
        return parts, grad

    def _taped_step(self, tape, pool, i, n_next, u_wp, l_real, h):
        """One RATTLE step under the tape: state i -> state i+1 (internal step index n_next)."""
        T, m, k, dev, B = self.types, self.model, self._k, self.device, self.batch
        v = pool["views"]
        Q, Vv, Fo, VH, QP, VP, VH2, LAM, MU = (v[n] for n in ("Q", "V", "F", "VH", "QP", "VP", "VH2", "LAM", "MU"))
        n1 = m.nodes + 1
        f_first = self._taped_damping(tape, v["FE1"][i], Q[i], Vv[i], Fo[i]) if self._damped else Fo[i]
        wp.launch(k.kick_drift, dim=(B, n1), inputs=[m.joint, l_real, m.nodes, h, Q[i], Vv[i], f_first],
                  outputs=[VH[i], QP[i]], device=dev)
        wp.launch(k.project_positions, dim=B,
                  inputs=[m.joint, l_real, m.nodes, h, self.newton_iterations, T.real(self.newton_tol), Q[i], QP[i], VH[i],
                          pool["cp"], pool["dp"]],
                  outputs=[Q[i + 1], VP[i], LAM[i]], device=dev, record_tape=False)
        q_i, qp_i, vh_i, q1, vp_i, lam_i = Q[i], QP[i], VH[i], Q[i + 1], VP[i], LAM[i]

        def back_positions():
            wp.launch(k.project_positions_adjoint, dim=B,
                      inputs=[m.joint, l_real, m.nodes, h, q_i, q1, lam_i, q1.grad, vp_i.grad,
                              pool["cp"], pool["dp"], pool["bar"], q_i.grad, qp_i.grad, vh_i.grad], device=dev)

        tape.record_func(back_positions, [q_i, qp_i, vh_i, q1, vp_i])
        wp.launch(k.eval_conservative_forces, dim=(B, n1),
                  inputs=[m.joint, l_real, m.nodes, u_wp, int(self._step_lo[n_next]), int(self._step_hi[n_next]),
                          T.real(self._step_w[n_next]), Q[i + 1]], outputs=[Fo[i + 1]], device=dev)
        self._taped_obstacle(tape, Q[i + 1], Fo[i + 1])
        f_second = self._taped_damping(tape, v["FE2"][i], Q[i + 1], VP[i], Fo[i + 1]) if self._damped else Fo[i + 1]
        wp.launch(k.kick, dim=(B, n1), inputs=[m.joint, l_real, m.nodes, h, VP[i], f_second], outputs=[VH2[i]],
                  device=dev)
        wp.launch(k.project_velocities, dim=B,
                  inputs=[m.joint, l_real, m.nodes, Q[i + 1], VH2[i], pool["cp"], pool["dp"]],
                  outputs=[Vv[i + 1], MU[i]], device=dev, record_tape=False)
        vh2_i, v1, mu_i = VH2[i], Vv[i + 1], MU[i]

        def back_velocities():
            wp.launch(k.project_velocities_adjoint, dim=B,
                      inputs=[m.joint, l_real, m.nodes, q1, v1, mu_i, v1.grad, pool["cp"], pool["dp"], pool["bar"],
                              q1.grad, vh2_i.grad], device=dev)

        tape.record_func(back_velocities, [q1, vh2_i, v1])

    def _taped_obstacle(self, tape, q, force):
        """force += F_obs(q) outside the tape (the polygon's nearest-feature search is a loop Warp's
        reverse mode does not replay), with its adjoint qbar += (dF_obs/dq)^T Fbar recorded
        (physics/contact.py's Hessian-vector product, the one the fused adjoints apply)."""
        if self.obstacle.active == 0:
            return
        k, ob, dev, B = self._k, self.obstacle, self.device, self.batch
        wp.launch(k.add_obstacle_forces, dim=B, inputs=[ob, q, force], device=dev, record_tape=False)

        def back_obstacle():
            wp.launch(k.obstacle_force_adjoint, dim=B, inputs=[ob, q, force.grad, q.grad], device=dev)

        tape.record_func(back_obstacle, [q, force])

    def _taped_damping(self, tape, out, q, v, force):
        """out = force + F_cd(q, v) (the contact damping a kick adds to its force) outside the tape,
        with its adjoint (Fbar += outbar, vbar += F_cd(q, outbar), qbar += d(outbar . F_cd)/dq)
        recorded; returns out, the force the kick kernel reads."""
        ct, ob, dev, B = self._k.contact, self.obstacle, self.device, self.batch
        wp.launch(ct.add_contact_damping_kernel, dim=B, inputs=[ob, q, v, force, out], device=dev, record_tape=False)

        def back_damping():
            wp.launch(ct.contact_damping_adjoint_kernel, dim=B, inputs=[ob, q, v, out.grad, force.grad, v.grad, q.grad],
                      device=dev)

        tape.record_func(back_damping, [q, v, force, out])
        return out

    def _taped_grasp(self, tape, pool, q, frame):
        """JG[frame] = G(q) (the grasp functional's state term) outside the tape, its adjoint
        qbar += JG.grad[frame] dG/dq recorded (physics/contact.py)."""
        if self.grasp.active == 0:
            return
        ct, dev, B, jg = self._k.contact, self.device, self.batch, pool["JG"]
        wp.launch(ct.grasp_penalty_kernel, dim=B, inputs=[self.grasp, q, frame, jg], device=dev, record_tape=False)

        def back_grasp():
            wp.launch(ct.grasp_penalty_adjoint_kernel, dim=B, inputs=[self.grasp, q, frame, jg.grad, q.grad],
                      device=dev)

        tape.record_func(back_grasp, [q, jg])
