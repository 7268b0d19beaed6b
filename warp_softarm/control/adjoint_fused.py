"""The fused adjoints of DynamicObjective (``adjoint="lanes"``, the default, and ``"fused"``): the
same discrete adjoint as the tape in one kernel launch per checkpoint segment
(control/kernels/fused_adjoint.py: recompute + hand-written reverse sweep; "lanes": K arms per
thread in vector lanes, "fused": one arm per thread), checked against the tape to round-off."""

from __future__ import annotations

import numpy as np
import warp as wp

from warp_softarm.control.functional import Parts


def _device_bytes(x) -> int:
    """Bytes of a device array, or of the arrays in a layout's row struct (x, y); 0 for the rest."""
    if isinstance(x, wp.array):
        return x.capacity
    return sum(getattr(x, f).capacity for f in ("x", "y") if isinstance(getattr(x, f, None), wp.array))


def _zero(rows):
    """Zero a device array or a layout's row struct (x, y)."""
    for a in ((rows,) if isinstance(rows, wp.array) else (rows.x, rows.y)):
        a.zero_()


class FusedAdjoint:
    """DynamicObjective's fused paths: their per-step pool and the gradient."""

    def _allocate_fused(self):
        S = self.segment_intervals * self.substeps
        n_seg = -(-self.n_intervals // self.segment_intervals)
        B, n1 = self.batch, self.nodes + 1
        T, dev, L = self.types, self.device, self._kf.layout
        G = L.threads(B)
        # step-major (steps, threads, N+1): the kernels work on each step's rows in place (views)
        major = dict(step_major=True)
        pool = {"Qs": L.vec_steps(G, S + 1, n1, dev, **major), "Vs": L.vec_steps(G, S + 1, n1, dev, **major),
                "TGs": L.real_steps(G, S + 1, n1, dev, **major), "LAMs": L.real_steps(G, S, n1, dev, **major),
                "MUs": L.real_steps(G, S, n1, dev, **major),
                # checkpoint slot 0: the initial state (q0, v0)
                "CPq": L.vec_steps(G, n_seg, n1, dev, first=self.q0, **major),
                "CPv": L.vec_steps(G, n_seg, n1, dev, first=self.v0, **major)}
        for name in self._FUSED_VEC_ROWS + ("adj_q", "adj_v"):
            pool[name] = L.vec_rows(G, n1, dev)
        for name in self._FUSED_REAL_ROWS:
            pool[name] = L.real_rows(G, n1, dev)
        pool["joint"] = L.joint(self.model, B)
        for name, dtype in (("jq", T.real), ("kinetic", T.real), ("jg", T.real), ("status", int), ("error", T.real)):
            pool[name] = wp.zeros(B, dtype=dtype, device=dev)
        pool["targets"] = self._wp(self.targets, T.vec2)
        pool["frame_weights"] = self._wp(self.frame_weights, T.real)
        pool["step_lo"] = wp.array(self._step_lo.astype(np.int32), dtype=int, device=dev)
        pool["step_hi"] = wp.array(self._step_hi.astype(np.int32), dtype=int, device=dev)
        pool["step_w"] = self._wp(self._step_w, T.real)
        pool["threads"], pool["n_segments"] = G, n_seg
        self._fpool = pool
        return pool

    _FUSED_VEC_ROWS = ("qa", "qb", "v", "vh", "qp", "force", "fric", "tmp", "zbar", "qbar", "qabar", "fbar", "xbar",
                       "ybar")
    _FUSED_REAL_ROWS = ("tgt", "lam", "mu", "cp", "dp", "glo", "ghi", "ulo", "uhi")

    def _gradient_fused(self, u) -> tuple[Parts, np.ndarray]:
        """The same discrete adjoint as the tape, one kernel launch per checkpoint segment (lanes
        or one arm per thread). With several segments the checkpoints and J's parts come from one
        replay_forward launch of the same step; with one, from the segment kernel's recompute."""
        from warp_softarm.errors import SimulationDiverged

        pool = self._fpool or self._allocate_fused()
        T, m, kf = self.types, self.model, self._kf
        dev, B = self.device, self.batch
        n_seg = pool["n_segments"]
        a = self.weights
        parts = None
        if n_seg > 1:
            if self._replay_u is not None and np.array_equal(self._replay_u, u):
                parts = self._replay_parts  # checkpoints of this u from the line search's replay
            else:
                parts = self._forward_replay(u, False)
                self.stats["forward_runs"] -= 1
        u_wp = self._wp(u, T.real)
        u_grad = wp.zeros(u.shape, dtype=T.real, device=dev)
        for name in ("adj_q", "adj_v"):
            _zero(pool[name])
        rows = [pool[k] for k in self._FUSED_VEC_ROWS + self._FUSED_REAL_ROWS]
        for seg in reversed(range(n_seg)):
            f0 = seg * self.segment_intervals
            K = min(self.segment_intervals, self.n_intervals - f0)
            last = f0 + K == self.n_intervals
            fw = self._segment_frame_weights(f0, K)
            wp.launch(kf.segment_adjoint, dim=pool["threads"],
                      inputs=[pool["joint"], T.real(m.link_length), m.nodes, B, u_wp, pool["step_lo"],
                              pool["step_hi"], pool["step_w"], seg, f0 * self.substeps, K * self.substeps,
                              self.substeps, T.real(self.step), self.newton_iterations, T.real(self.newton_tol),
                              self._wp(fw, T.real),
                              T.real(a.distance), T.real(a.kinetic if last else 0.0), pool["targets"],
                              pool["CPq"], pool["CPv"], pool["Qs"], pool["Vs"], pool["TGs"], pool["LAMs"], pool["MUs"],
                              *rows,
                              pool["adj_q"], pool["adj_v"], u_grad, pool["jq"], pool["kinetic"], self.obstacle,
                              self.grasp, T.real(a.grasp), pool["jg"]], device=dev)
        grad = u_grad.numpy().astype(np.float64)
        _, int_ju, grad_u = self.control_energy(u)
        if parts is None:
            int_jq = pool["jq"].numpy().astype(np.float64)
            jv_final = pool["kinetic"].numpy().astype(np.float64)
            int_jg = pool["jg"].numpy().astype(np.float64)
            parts = Parts(int_jq, int_ju, jv_final,
                          a.distance * int_jq + a.control * int_ju + a.kinetic * jv_final + a.grasp * int_jg, int_jg)
        if not (np.all(np.isfinite(grad)) and np.all(np.isfinite(parts.total_J))):
            raise SimulationDiverged("the adjoint's recompute of the rollout is not finite")
        grad = (grad + a.control * grad_u) * self.control_mask[:, None, :]
        self.taped_state_part = a.distance * parts.int_Jq + a.kinetic * parts.Jv_final + a.grasp * parts.int_Jg
        self.stats["gradient_runs"] += 1
        return parts, grad
