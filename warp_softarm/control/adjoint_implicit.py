"""The implicit integrator's paths of DynamicObjective (``integrator="implicit"``): its rollout,
the taped reference (control/kernels/implicit_taped.py) and the fused adjoint
(control/kernels/implicit_adjoint.py: the implicit function theorem through each step's solve).

With ``rtol`` (adaptive steps, issue 23 item 5) a value or gradient at u first runs u's adaptive
rollout (dynamics.implicit.ImplicitRollout, one arm per thread) and records each arm's accepted
step sequence (``schedules``), then the tape replays and differentiates the fixed-schedule map of
that sequence (the step sizes constants): the standard choice, exact for the map whose J the line
searches see. ``hold_schedules`` keeps one sequence (central differences). ``adjoint="fused"``
(the default with rtol) runs that map through the fused one-arm kernels, per arm one launch per
run of one step size (``_implicit_scheduled``); the vector lanes take the fixed step only (a
group's lanes step together)."""

from __future__ import annotations

import numpy as np
import warp as wp

from warp_softarm.control.adjoint_fused import _zero
from warp_softarm.control.functional import Parts


class ImplicitPaths:
    """DynamicObjective's implicit rollout, replay and adjoints."""

    #: with rtol: the per-arm step sequences every value and gradient uses instead of their u's own
    #: (``hold_schedules``; None: each call runs the adaptive rollout of its u)
    held_schedules = None

    def schedules(self, u, *, allow_divergence: bool = False):
        """With rtol: per arm the levels of the accepted steps of u's adaptive rollout
        (dynamics.implicit.ImplicitRollout, one arm per thread: an arm's sequence is its own alone),
        in order, step H = (dt / substeps) / 2^level, each taken as two halves. The differentiated map
        replays them. An arm the adaptive step cannot advance raises SimulationDiverged, or with
        ``allow_divergence`` gets None."""
        from warp_softarm.dynamics.implicit import ImplicitRollout

        if self.rtol is None:
            return None
        u = self.check_control(u)
        capacity = 4 * self.n_intervals * self.substeps
        while True:
            ro = ImplicitRollout(self.model, self.tabulated(u), self.q0, targets=self.targets, dt=self.dt,
                                 substeps=self.substeps, lanes=0, rtol=self.rtol, schedule_capacity=capacity,
                                 scheme=self.scheme, estimator="doubling")
            ro.state.qd.assign(self._wp(self.v0, self.types.vec2))
            ro.advance(self.n_intervals)
            status = ro._base.status.numpy()
            if status.any() and not allow_divergence:
                ro.check()
            found = ro.schedules()
            if found is not None:
                return [None if status[b] else levels for b, levels in enumerate(found)]
            capacity = int(ro.step_counts()["accepted_steps"].max())

    def hold_schedules(self, u=None, schedules=None):
        """Hold the step sequences of u's adaptive rollout (or ``schedules`` as given) for every later
        value and gradient: they are then one smooth map of u (central differences of J need that:
        a rejection that moves with u changes the map by a jump). Neither: release. Returns them."""
        self.held_schedules = None
        if schedules is None and u is not None:
            schedules = self.schedules(u)
        self.held_schedules = None if schedules is None else [np.asarray(s, dtype=np.int64) for s in schedules]
        return self.held_schedules

    def _implicit_adjoint(self):
        """The implicit integrator's rollout and adjoint (integrator="implicit"): the wp.Tape
        replay of control/kernels/implicit_taped.py, whose solves' adjoint is the implicit
        function theorem (the transposed banded solve with the converged Newton Jacobian)."""
        from warp_softarm.control.kernels.implicit_taped import ImplicitTapedRollout

        zeros = np.zeros(self.control_shape)
        return ImplicitTapedRollout(self.model, self.tabulated(zeros), self.q0, v0=self.v0, targets=self.targets,
                                    dt=self.dt, substeps=self.substeps, intervals=self.n_intervals,
                                    distance_weight=self.weights.distance, kinetic_weight=self.weights.kinetic,
                                    scheme=self.scheme)

    def _implicit_forward(self, u, *, gradient: bool = False, curves: bool = False, allow_divergence: bool = False):
        """Parts (and dJ/du, or the curves) of the implicit rollout: the same arithmetic for the
        value, the gradient and the curves."""
        ro, a = self._implicit, self.weights
        schedules, stopped = None, np.zeros(self.batch, dtype=bool)
        if self.rtol is not None:
            schedules = self.held_schedules
            if schedules is None:
                schedules = self.schedules(u, allow_divergence=allow_divergence and not gradient)
            stopped = np.array([s is None for s in schedules])
            # an arm the adaptive step cannot advance: J = inf (its replay on the fixed step's halves)
            schedules = [np.zeros(self.n_intervals * self.substeps, dtype=np.int64) if s is None else s
                         for s in schedules]
        state, grad = ro.loss_and_gradient(u, gradient=gradient,
                                           allow_divergence=(allow_divergence or stopped.any()) and not gradient,
                                           frames=curves, schedules=schedules)
        last = ro.last
        last["diverged"] = last["diverged"] | stopped
        ju_f, int_ju, grad_u = self.control_energy(u)
        int_jq, jv_final = last["int_jq"], last["jv_final"]
        total = np.where(last["diverged"], np.inf, state + a.control * int_ju)
        parts = Parts(int_jq, int_ju, jv_final, total, np.zeros(self.batch))
        self.max_constraint_error = 0.0  # the solve holds the links to constraint_tolerance
        if gradient:
            self.taped_state_part = state
            self.stats["gradient_runs"] += 1
            return parts, (grad + a.control * grad_u) * self.control_mask[:, None, :]
        self.stats["forward_runs"] += 1
        if curves:
            tip = last["tip"]
            jq = np.sum((tip - self.targets[:, None, :]) ** 2, axis=-1)
            return parts, {"t": self.frame_times.copy(), "J_q": jq, "J_u": ju_f, "J_v": last["jv"], "tip": tip}
        return parts

    _IMPLICIT_VEC_ROWS = ("q", "qd", "q_old", "v_old", "y", "vh", "force", "fric")
    _IMPLICIT_REAL_ROWS = ("lam", "target")
    _IMPLICIT_SCRATCH = ("rhs", "cp", "dp", "sigma")
    _IMPLICIT_ADJ_ROWS = ("qbar", "vbar", "vsbar", "gbar", "ybar", "dbar")

    def _allocate_implicit(self):
        """Device rows of the fused implicit adjoint (control/kernels/implicit_adjoint.py)."""
        from warp_softarm.dynamics.kernels.implicit_step import BAND_WIDTH

        S = self.segment_intervals * self.substeps
        n_seg = -(-self.n_intervals // self.segment_intervals)
        B, n1, n = self.batch, self.nodes + 1, self.nodes
        T, dev, L, k = self.types, self.device, self._ikf.layout, self._ikf
        G = L.threads(B)
        pool = {"Qs": L.vec_steps(G, S + 1, n1, dev), "Vs": L.vec_steps(G, S + 1, n1, dev),
                "LAMs": L.real_steps(G, S, n1, dev), "MUs": L.real_steps(G, S, n1, dev),
                "TGs": L.real_steps(G, S, n1, dev),
                # checkpoints: q, v, the predictor's previous velocity and the multipliers (slot 0: the start)
                "CPq": L.vec_steps(G, n_seg, n1, dev, first=self.q0), "CPv": L.vec_steps(G, n_seg, n1, dev, first=self.v0),
                "CPo": L.vec_steps(G, n_seg, n1, dev), "CPl": L.real_steps(G, n_seg, n1, dev)}
        for name in self._IMPLICIT_VEC_ROWS + self._IMPLICIT_ADJ_ROWS + ("adj_q", "adj_v"):
            pool[name] = L.vec_rows(G, n1, dev)
        for name in self._IMPLICIT_REAL_ROWS + ("cp", "dp", "sigma", "lambar", "glo", "ghi", "ulo", "uhi"):
            pool[name] = L.real_rows(G, n1, dev)
        pool["rhs"] = L.real_rows(G, 3 * n, dev)
        real = L.real
        pool["band"] = wp.zeros((G, 3 * n, BAND_WIDTH), dtype=real, device=dev)
        pool["work"] = pool["band"] if k.lanes == 0 else wp.zeros((G, 3 * n, BAND_WIDTH), dtype=real, device=dev)
        pool["joint"] = L.joint(self.model, B)
        for name, dtype in (("jq", T.real), ("kinetic", T.real), ("status", int)):
            pool[name] = wp.zeros(B, dtype=dtype, device=dev)
        pool["targets"] = self._wp(self.targets, T.vec2)
        pool["frame_weights"] = self._wp(self.frame_weights, T.real)
        pool["u_times"] = self._wp(self.control_times, T.real)
        pool["threads"], pool["n_segments"] = G, n_seg
        self._ipool = pool
        return pool

    def _implicit_settings(self):
        from warp_softarm.control.kernels.implicit_taped import TAPED_MAX_NEWTON, taped_tolerances
        from warp_softarm.dynamics.implicit import CHORD_RATE

        T = self.types
        return [*[T.real(x) for x in taped_tolerances(T, self.nodes)],
                TAPED_MAX_NEWTON, T.real(CHORD_RATE)]

    def _implicit_step_rows(self, pool):
        return ([pool[k] for k in ("q", "qd", "lam", "target", "q_old", "v_old", "y", "vh", "force", "fric",
                                   "band", "work", "rhs", "cp", "dp", "sigma")])

    def _implicit_diverged(self, status, what):
        from warp_softarm.errors import SimulationDiverged

        b = int(np.flatnonzero(status)[0])
        return SimulationDiverged(f"arm {b}: the implicit step h = {self.step:.3g} from t = {(status[b] - 1) * self.step:.6g}"
                                  f" did not converge ({what}); use a smaller dt or more substeps")

    def _implicit_replay(self, u, allow_divergence: bool) -> Parts:
        """J of the fused implicit adjoint's own rollout (one launch) and the gradient's checkpoints."""
        if self.rtol is not None:
            return self._implicit_scheduled(u, gradient=False, allow_divergence=allow_divergence)
        pool = self._ipool or self._allocate_implicit()
        self._replay_u = self._stored_u = None
        T, m = self.types, self.model
        n_seg = pool["n_segments"]
        store_from = (n_seg - 1) * self.segment_intervals * self.substeps
        wp.launch(self._ikf.replay_forward, dim=pool["threads"],
                  inputs=[pool["joint"], T.real(m.link_length), m.nodes, self.batch, self._wp(u, T.real), pool["u_times"],
                          self.n_intervals * self.substeps, self.substeps, T.real(self.step), *self._implicit_settings(),
                          pool["frame_weights"], pool["targets"],
                          int(self.segment_intervals * self.substeps if n_seg > 1 else 0), n_seg,
                          pool["CPq"], pool["CPv"], pool["CPo"], pool["CPl"], store_from, *self._implicit_storage(pool),
                          *self._implicit_step_rows(pool), pool["jq"], pool["kinetic"], pool["status"]],
                  device=self.device)
        status = pool["status"].numpy()
        int_jq = pool["jq"].numpy().astype(np.float64)
        jv_final = pool["kinetic"].numpy().astype(np.float64)
        diverged = (status != 0) | ~np.isfinite(int_jq) | ~np.isfinite(jv_final)
        if diverged.any() and not allow_divergence:
            raise self._implicit_diverged(np.where(diverged, np.maximum(status, 1), 0), "Newton solve of the replay")
        self.max_constraint_error = 0.0
        _, int_ju, _ = self.control_energy(u)
        a = self.weights
        total = a.distance * int_jq + a.control * int_ju + a.kinetic * jv_final
        self.stats["forward_runs"] += 1
        parts = Parts(int_jq, int_ju, jv_final, np.where(diverged, np.inf, total), np.zeros(self.batch))
        if not diverged.any():
            # the checkpoints and the last segment's per-step storage now hold u's rollout
            self._replay_u, self._replay_parts = u.copy(), parts
            self._stored_u, self._stored_parts = u.copy(), parts
        return parts

    def _implicit_storage(self, pool):
        return [pool[k] for k in ("Qs", "Vs", "LAMs", "MUs", "TGs")]

    def _implicit_gradient_fused(self, u) -> tuple[Parts, np.ndarray]:
        """dJ/du of the implicit rollout by control/kernels/implicit_adjoint.py, one launch per segment."""
        if self.rtol is not None:
            return self._implicit_scheduled(u, gradient=True, allow_divergence=False)
        pool = self._ipool or self._allocate_implicit()
        T, m, dev, B, a = self.types, self.model, self.device, self.batch, self.weights
        n_seg = pool["n_segments"]
        parts = None
        replayed = self._replay_u is not None and np.array_equal(self._replay_u, u)
        if replayed:
            parts = self._replay_parts  # a line search's accepted trial: its checkpoints and J
        elif n_seg > 1:
            parts = self._implicit_replay(u, False)
            self.stats["forward_runs"] -= 1
        # the last segment's steps are in the storage when a replay of u (or a one-segment gradient of
        # u) left them there: its reverse sweep then needs no recompute
        stored = self._stored_u is not None and np.array_equal(self._stored_u, u)
        if stored and parts is None:
            parts = self._stored_parts
        u_wp = self._wp(u, T.real)
        u_grad = wp.zeros(u.shape, dtype=T.real, device=dev)
        for name in ("adj_q", "adj_v"):
            _zero(pool[name])
        pool["status"].zero_()
        adj = [pool[k] for k in self._IMPLICIT_ADJ_ROWS + ("lambar", "glo", "ghi", "ulo", "uhi")]
        for seg in reversed(range(n_seg)):
            f0 = seg * self.segment_intervals
            K = min(self.segment_intervals, self.n_intervals - f0)
            last = f0 + K == self.n_intervals
            fw = self._segment_frame_weights(f0, K)
            wp.launch(self._ikf.segment_adjoint, dim=pool["threads"],
                      inputs=[pool["joint"], T.real(m.link_length), m.nodes, B, u_wp, pool["u_times"], seg,
                              0 if (last and stored) else 1, f0 * self.substeps, K * self.substeps, self.substeps,
                              T.real(self.step),
                              *self._implicit_settings(), self._wp(fw, T.real), T.real(a.distance),
                              T.real(a.kinetic if last else 0.0), pool["targets"],
                              pool["CPq"], pool["CPv"], pool["CPo"], pool["CPl"],
                              *self._implicit_storage(pool), *self._implicit_step_rows(pool), *adj, pool["adj_q"],
                              pool["adj_v"], u_grad,
                              pool["jq"], pool["kinetic"], pool["status"]], device=dev)
        # earlier segments' recomputes overwrote the storage; one segment leaves u's own steps there
        self._stored_u = None
        status = pool["status"].numpy()
        if status.any():
            raise self._implicit_diverged(status, "Newton solve of the adjoint's recompute")
        grad = u_grad.numpy().astype(np.float64)
        _, int_ju, grad_u = self.control_energy(u)
        if parts is None:
            int_jq = pool["jq"].numpy().astype(np.float64)
            jv_final = pool["kinetic"].numpy().astype(np.float64)
            parts = Parts(int_jq, int_ju, jv_final, a.distance * int_jq + a.control * int_ju + a.kinetic * jv_final,
                          np.zeros(B))
        if not (np.all(np.isfinite(grad)) and np.all(np.isfinite(parts.total_J))):
            from warp_softarm.errors import SimulationDiverged

            raise SimulationDiverged("the implicit adjoint's recompute of the rollout is not finite")
        if n_seg == 1:
            self._stored_u, self._stored_parts = u.copy(), parts
        self.taped_state_part = a.distance * parts.int_Jq + a.kinetic * parts.Jv_final
        self.stats["gradient_runs"] += 1
        return parts, (grad + a.control * grad_u) * self.control_mask[:, None, :]

    def _scheduled_pool(self, S: int):
        """A one-arm pool (B = 1, one-arm kernels) for runs of up to S steps, one checkpoint slot."""
        from warp_softarm.dynamics.kernels.implicit_step import BAND_WIDTH

        pool = getattr(self, "_spool", None)
        if pool is not None and pool["S"] >= S:
            return pool
        n1, n, T, dev, L = self.nodes + 1, self.nodes, self.types, self.device, self._ikf.layout
        pool = {"Qs": L.vec_steps(1, S + 1, n1, dev), "Vs": L.vec_steps(1, S + 1, n1, dev),
                "LAMs": L.real_steps(1, S, n1, dev), "MUs": L.real_steps(1, S, n1, dev),
                "TGs": L.real_steps(1, S, n1, dev),
                "CPq": L.vec_steps(1, 1, n1, dev), "CPv": L.vec_steps(1, 1, n1, dev),
                "CPo": L.vec_steps(1, 1, n1, dev), "CPl": L.real_steps(1, 1, n1, dev)}
        for name in self._IMPLICIT_VEC_ROWS + self._IMPLICIT_ADJ_ROWS + ("adj_q", "adj_v"):
            pool[name] = L.vec_rows(1, n1, dev)
        for name in self._IMPLICIT_REAL_ROWS + ("cp", "dp", "sigma", "lambar", "glo", "ghi", "ulo", "uhi"):
            pool[name] = L.real_rows(1, n1, dev)
        pool["rhs"] = L.real_rows(1, 3 * n, dev)
        pool["band"] = pool["work"] = wp.zeros((1, 3 * n, BAND_WIDTH), dtype=T.real, device=dev)
        for name, dtype in (("jq", T.real), ("kinetic", T.real), ("status", int)):
            pool[name] = wp.zeros(1, dtype=dtype, device=dev)
        pool["u_times"] = self._wp(self.control_times, T.real)
        pool["S"] = S
        self._spool = pool
        return pool

    def _implicit_scheduled(self, u, *, gradient: bool, allow_divergence: bool):
        """J (and dJ/du) of the fixed-schedule map of each arm's adaptive step sequence by the fused
        one-arm kernels (adjoint="fused" with rtol): per arm, the sequence's runs of one step size are
        segment_adjoint launches (substeps 1, per-step frame weights), forward in order for the
        checkpoints at the runs' starts and J, then backward in reverse order for the gradient (the
        last run's steps still in the storage). The same map as the tape's (implicit_taped.py).

        Why a Python loop over arms: each arm has its own step sequence, so arms cannot share a
        launch or a lane group. A gradient costs 3.0-3.5x its arm's adaptive forward at N = 50 and
        200 (the tape 13-39x: benchmarks/bench_adjoint_adaptive.md), and a batch costs B of them."""
        from warp_softarm.control.kernels.implicit_taped import schedule_runs
        from warp_softarm.errors import SimulationDiverged

        schedules = self.held_schedules
        if schedules is None:
            schedules = self.schedules(u, allow_divergence=allow_divergence and not gradient)
        T, m, dev, B, a, k = self.types, self.model, self.device, self.batch, self.weights, self._ikf
        n = self.nodes
        int_jq, jv_final = np.zeros(B), np.zeros(B)
        diverged = np.zeros(B, dtype=bool)
        grad = np.zeros(u.shape)
        plans = []
        for b, levels in enumerate(schedules):
            if levels is None:
                plans.append(None)
                continue
            plan, frame_steps, cuts = schedule_runs(levels, self.step, self.substeps, self.n_intervals)
            fw = np.zeros(len(plan) + 1)
            fw[frame_steps] = self.frame_weights
            plans.append(([(s0, L, plan[s0][1], plan[s0][0]) for s0, L in cuts], fw))
        S = max((r[1] for p in plans if p is not None for r in p[0]), default=1)
        pool = self._scheduled_pool(S)
        settings = self._implicit_settings()
        rows = self._implicit_step_rows(pool)
        adj = [pool[x] for x in self._IMPLICIT_ADJ_ROWS + ("lambar", "glo", "ghi", "ulo", "uhi")]
        storage = self._implicit_storage(pool)
        cps = [pool[x] for x in ("CPq", "CPv", "CPo", "CPl")]
        for b, p in enumerate(plans):
            if p is None:
                diverged[b] = True
                continue
            runs, fw = p
            pb = b % m.joint.shape[0]
            joint = m.joint[pb:pb + 1]
            u_b = self._wp(u[b:b + 1], T.real)
            tgt = self._wp(self.targets[b:b + 1], T.vec2)
            starts = []
            q, v = self.q0[b:b + 1, None], self.v0[b:b + 1, None]
            vh, lam = np.zeros_like(q), np.zeros((1, 1, n + 1))
            jq = 0.0

            def launch(r, recompute, seeds, out_grad):
                s0, L, h, t0 = runs[r]
                last = r == len(runs) - 1
                w = fw[s0:s0 + L + 1].copy()
                if s0 > 0:
                    w[0] = 0.0  # a frame at a run's start counts in the run that ends there
                wp.launch(k.segment_adjoint, dim=1,
                          inputs=[joint, T.real(m.link_length), n, 1, u_b, pool["u_times"], 0, recompute,
                                  int(round(t0 / h)), L, 1, T.real(h), *settings, self._wp(w, T.real),
                                  T.real(a.distance if seeds else 0.0), T.real(a.kinetic if (seeds and last) else 0.0),
                                  tgt, *cps, *storage, *rows, *adj, pool["adj_q"], pool["adj_v"], out_grad,
                                  pool["jq"], pool["kinetic"], pool["status"]], device=dev)

            dummy = wp.zeros(u_b.shape, dtype=T.real, device=dev)
            pool["status"].zero_()
            for r, (s0, L, h, _) in enumerate(runs):
                starts.append((q, v, vh, lam))
                for arr, x in zip(cps, (q, v, vh, lam)):
                    arr.assign(np.ascontiguousarray(x, dtype=T.np_dtype))
                for name in ("adj_q", "adj_v"):
                    pool[name].zero_()
                launch(r, 1, False, dummy)
                jq += float(pool["jq"].numpy()[0])
                Qs, Vs = pool["Qs"].numpy(), pool["Vs"].numpy()
                q, v = Qs[:, L:L + 1].copy(), Vs[:, L:L + 1].copy()
                # the predictor's mean velocity, as implicit_step.midpoint_state computes it
                vh = (1.0 / h) * (Qs[:, L:L + 1] - Qs[:, L - 1:L])
                lam = pool["LAMs"].numpy()[:, L - 1:L].copy()
            if pool["status"].numpy()[0] != 0 or not np.isfinite(jq):
                diverged[b] = True
                if gradient or not allow_divergence:
                    raise SimulationDiverged(f"arm {b}: the fused implicit replay of its adaptive step sequence did "
                                             f"not converge")
                continue
            int_jq[b] = jq
            jv_final[b] = float(pool["kinetic"].numpy()[0])
            if gradient:
                u_grad = wp.zeros(u_b.shape, dtype=T.real, device=dev)
                for name in ("adj_q", "adj_v"):
                    pool[name].zero_()
                for r in reversed(range(len(runs))):
                    if r < len(runs) - 1:
                        for arr, x in zip(cps, starts[r]):
                            arr.assign(np.ascontiguousarray(x, dtype=T.np_dtype))
                    launch(r, 0 if r == len(runs) - 1 else 1, True, u_grad)
                if pool["status"].numpy()[0] != 0:
                    raise SimulationDiverged(f"arm {b}: the fused implicit adjoint's recompute did not converge")
                grad[b] = u_grad.numpy()[0]
        _, int_ju, grad_u = self.control_energy(u)
        total = np.where(diverged, np.inf, a.distance * int_jq + a.control * int_ju + a.kinetic * jv_final)
        parts = Parts(int_jq, int_ju, jv_final, total, np.zeros(B))
        self.max_constraint_error = 0.0
        if not gradient:
            self.stats["forward_runs"] += 1
            return parts
        self.taped_state_part = a.distance * int_jq + a.kinetic * jv_final
        self.stats["gradient_runs"] += 1
        return parts, (grad + a.control * grad_u) * self.control_mask[:, None, :]
