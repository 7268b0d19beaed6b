"""The explicit rollout engine: velocity Verlet (RATTLE) with exact inextensibility, batched.

:class:`Rollout` holds the model, the state (advanced in place), the control and the scratch
rows of a batch of arms, and advances them with the fused kernels of
:mod:`warp_softarm.dynamics.kernels.rollout_groups` (arms in vector lanes) or
:mod:`warp_softarm.dynamics.kernels.rollout` (one arm per thread). The scheme and its step are
described in :mod:`warp_softarm.dynamics.integrator`, whose :func:`~warp_softarm.dynamics.integrator.simulate`
drives it (or :class:`warp_softarm.dynamics.implicit.ImplicitRollout`, which builds on it).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warp_softarm.errors import SimulationDiverged
from warp_softarm.dynamics.kernels.energy import energy as energy_kernels
from warp_softarm.dynamics.kernels.rollout import rollout as rollout_kernels
from warp_softarm.dynamics.kernels.rollout_groups import GroupRollout
from warp_softarm.physics.contact import contact as contact_kernels, obstacle_struct
from warp_softarm.physics.table import Model
from warp_softarm.model.precision import types_of
from warp_softarm.dynamics.state import TabulatedControl, make_state

#: Newton iterations of the position projection (per step, with an early exit at the tolerance).
MAX_NEWTON = 8
#: A link-length error above this at a frame means the run has left the constraint manifold.
LINK_ERROR_DIVERGED = 1e-3



class Rollout:
    """A plain batched rollout on the device (the engine behind :func:`simulate`).

    Holds the model, the state (advanced in place), the control and scratch rows; ``advance``
    runs one fused launch of ``intervals * substeps`` steps; ``measure`` evaluates the
    observables. Useful directly for benchmarks and for callers that manage frames themselves.
    """

    def __init__(self, model: Model, control: TabulatedControl, q0: np.ndarray, *, targets: np.ndarray,
                 dt: float, substeps: int, max_newton: int = MAX_NEWTON, lanes: int | None = None,
                 obstacle=None):
        self.model = model
        #: the Obstacle struct (physics/contact.obstacle_struct; None: no object)
        self.obstacle = obstacle
        #: arms per thread of the grouped kernel (None: rollout_groups.default_lanes; 0: the single-arm kernel)
        self.lanes = lanes
        self._groups = None
        self.types = types_of(model.precision)
        self.kernels = rollout_kernels(model.precision)
        self.energy = energy_kernels(model.precision)
        T, dev = self.types, model.device
        self.batch = B = q0.shape[0]
        n1 = model.nodes + 1
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.step = self.dt / self.substeps
        self.max_newton = int(max_newton)
        self.state = make_state(q0, None, precision=model.precision, device=dev)
        self.u_values = wp.array(np.ascontiguousarray(control.values, dtype=T.np_dtype), dtype=T.real, device=dev)
        self.u_times = wp.array(np.ascontiguousarray(control.times, dtype=T.np_dtype), dtype=T.real, device=dev)
        self.targets = wp.array(np.ascontiguousarray(targets, dtype=T.np_dtype), dtype=T.vec2, device=dev)

        def rows(dtype):
            return wp.zeros((B, n1), dtype=dtype, device=dev)

        self.force, self.fric, self.link = rows(T.vec2), rows(T.vec2), rows(T.vec2)
        self.target, self.cp, self.dp, self.sigma = rows(T.real), rows(T.real), rows(T.real), rows(T.real)
        self.status = wp.zeros(B, dtype=int, device=dev)
        self.constraint_error = wp.zeros(B, dtype=T.real, device=dev)
        self.obs = {name: wp.zeros(B, dtype=T.real, device=dev) for name in ("J_q", "J_u", "J_v", "E", "link")}
        self.tip = wp.zeros(B, dtype=T.vec2, device=dev)
        self.steps_done = 0
        self.time = 0.0
        wp.launch(self.kernels.initialize_forces, dim=B,
                  inputs=[model.joint, T.real(model.link_length), model.nodes, self.u_values, self.u_times,
                          T.real(0.0), self.state.q],
                  outputs=[self.target, self.force], device=dev)
        self.contact = contact_kernels(model.precision)
        self.obstacle_energy = wp.zeros(B, dtype=T.real, device=dev)
        if obstacle is None:
            self.obstacle = obstacle_struct(None, model.params, B, tau=1.0, precision=model.precision, device=dev)
        elif self.obstacle.active != 0:
            wp.launch(self.contact.add_obstacle_forces_kernel, dim=B, inputs=[self.obstacle, self.state.q, self.force],
                      device=dev)
        if float(self.obstacle.damping) > 0.0:
            self.lanes = 0  # contact damping is in the one-arm kernel only

    def advance(self, intervals: int = 1, tol: float | None = None) -> None:
        """Advance every arm by ``intervals`` output intervals (one launch).

        ``tol``: the position projection's Newton stops per arm below it (default the precision's
        constraint tolerance); 0 runs all ``max_newton`` iterations, which makes the end state a
        smooth function of the start state and the control at round-off (the control rollouts')."""
        T, m = self.types, self.model
        tol = self.types.constraint_tol if tol is None else float(tol)
        steps = int(intervals) * self.substeps
        if self.lanes != 0:
            if self._groups is None:
                self._groups = GroupRollout(m, self.batch, self.lanes)
            self._groups.launch(m, self.u_values, self.u_times, self.time, self.step, steps, self.steps_done,
                                tol, self.max_newton, self.state.q, self.state.qd,
                                self.force, self.target, self.sigma, self.status, self.constraint_error,
                                self.obstacle)
            self.steps_done += steps
            self.time = self.steps_done * self.step
            return
        wp.launch(self.kernels.advance_arms, dim=self.batch,
                  inputs=[m.joint, T.real(m.link_length), m.nodes, self.u_values, self.u_times,
                          T.real(self.time), T.real(self.step), steps, self.steps_done,
                          T.real(tol), self.max_newton,
                          self.state.q, self.state.qd, self.force, self.target,
                          self.fric, self.link, self.cp, self.dp],
                  outputs=[self.sigma, self.status, self.constraint_error, self.obstacle], device=m.device)
        self.steps_done += steps
        self.time = self.steps_done * self.step

    def check(self) -> None:
        """Raise SimulationDiverged if any arm was flagged by the kernel."""
        status = self.status.numpy()
        bad = np.flatnonzero(status)
        if bad.size:
            arm = int(bad[0])
            t_fail = float(status[arm]) * self.step
            err = float(self.constraint_error.numpy()[arm])
            raise SimulationDiverged(
                f"arm {arm} diverged at t = {t_fail:.6g} (internal step {self.step:.3g}): constraint residual "
                f"{err:.3g} after projection (NaN or a step beyond stability; try more substeps (substeps=..., --substeps) or a smaller dt)")

    def measure(self) -> dict[str, np.ndarray]:
        """Observables of the current state as host float64 arrays (B,) / (B, 2)."""
        T, m = self.types, self.model
        o = self.obs
        wp.launch(self.energy.measure_arms, dim=self.batch,
                  inputs=[m.joint, T.real(m.link_length), m.nodes, self.u_values, self.u_times, T.real(self.time),
                          self.targets, self.state.q, self.state.qd],
                  outputs=[self.tip, o["J_q"], o["J_u"], o["J_v"], o["E"], o["link"]], device=m.device)
        out = {name: np.asarray(a.numpy(), dtype=np.float64) for name, a in o.items()}
        out["tip"] = np.asarray(self.tip.numpy(), dtype=np.float64)
        if self.obstacle.active != 0:
            wp.launch(self.contact.obstacle_energy_kernel, dim=self.batch,
                      inputs=[self.obstacle, self.state.q], outputs=[self.obstacle_energy], device=m.device)
            out["obstacle"] = np.asarray(self.obstacle_energy.numpy(), dtype=np.float64)
        return out
