"""Batched time integration of the discrete arm: velocity Verlet with exact inextensibility.

Scheme (RATTLE, second order, symplectic without friction). With M the lumped masses
(physics/table.py), F the conservative force -dV/dq (physics/terms.py), F_f the friction force
(environmental -beta w qdot and the internal Rayleigh term, explicit), G the Jacobian of the
link constraints |d_k|^2 = l^2, one step of size h reads

    v+   = v_n + h/2 M^-1 (F(q_n) + F_f(v_n) - G(q_n)^T lambda)
    q_n+1 = q_n + h v+                      with lambda such that |d_k(q_n+1)| = l exactly
    v_n+1 = v+ + h/2 M^-1 (F(q_n+1) + F_f(v+) - G(q_n+1)^T mu)   with G(q_n+1) v_n+1 = 0.

lambda solves a nonlinear system by Newton's method, each iteration one tridiagonal (Thomas)
solve along the chain; mu is one tridiagonal solve. sigma_k = -2 l mu_k / h is the tension
multiplier reported at t_n+1. With beta = gamma = 0 the energy error is O(h^2).

Step size: the user gives the output interval dt (the paper's 1e-3). The internal step
h = dt / substeps is the largest that is at most STEP_SAFETY times the explicit stability limit
2/omega_max of the stiffness estimate in :func:`warp_softarm.physics.table.estimate_stable_step`
(bending, control and curvature-constraint stiffness 16 k_eff / (l^3 m) near the base, damped
by the explicit friction); the chosen step and its reason are returned in
``Trajectory.stable_step``. Divergence (NaN, or a constraint residual the Newton projection
cannot remove, the symptom of an exploding step) raises :class:`SimulationDiverged` naming the
arm and the time.

The engines: :class:`warp_softarm.dynamics.explicit.Rollout` (this scheme; re-exported here) and
:class:`warp_softarm.dynamics.implicit.ImplicitRollout` (built on it); :func:`simulate` picks one.
Plain rollouts run the grouped kernel of :mod:`warp_softarm.dynamics.kernels.rollout_groups`: one thread per
group of K arms in vector lanes (the passes of :mod:`warp_softarm.dynamics.kernels.rollout`, whose one-arm-per-thread
kernel the adjoint uses and ``Rollout(lanes=0)`` selects), every substep of ``record_every`` output
intervals in one launch. Public API::

    simulate(params, control, *, T, dt, targets=None, initial_kappa=None, precision="float64",
             device="cpu", substeps=None, record_every=1, progress=False, integrator="explicit",
             rtol=None) -> Trajectory

``integrator="implicit"`` runs :mod:`warp_softarm.dynamics.implicit` instead (midpoint-force
RATTLE, Newton on a banded system per step, the step set by accuracy:
:func:`warp_softarm.physics.table.estimate_accurate_step`); the default stays "explicit"
(docs/dynamics.md: faster and more accurate at the paper's N = 50, and the scheme the control
adjoints differentiate).

``params``: ArmParams or a list (P = 1 or B instances, same N). ``control``: number, (N+1,),
(B, N+1) time-constant, or :class:`TabulatedControl`. ``targets``: (2,) or (B, 2) (default the
paper's q*). ``initial_kappa``: curvature of the initial rest shape, (N+1,) or (B, N+1).
The batch size B is the largest leading dimension among params, control, targets, initial_kappa
(each 1 or B). Ctrl-C returns the frames finished so far with ``interrupted=True``.

``obstacle``: one or B statics objects (Circle, Rectangle, Polygon) that the arm cannot enter:
the grasp functional's inside term dist^2 chi / (2 obstacle_tau) as a potential
(physics/contact.py, default tau the paper's 1e-4), with optional contact damping
``obstacle_friction``; ``Trajectory.obstacle_energy`` holds its energy per frame. Both
integrators take an obstacle; contact damping (obstacle_friction > 0) is the explicit one's only.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from warp_softarm.errors import InputError, SimulationDiverged
from warp_softarm.physics.contact import obstacle_struct
from warp_softarm.physics.table import build_model, choose_substeps, estimate_accurate_step, estimate_stable_step
from warp_softarm.model.params import ArmParams
from warp_softarm.model.precision import as_precision
from warp_softarm.model.presets import PAPER_TARGET
from warp_softarm.dynamics.state import TabulatedControl, as_tabulated, initial_positions
from warp_softarm.dynamics.trajectory import Trajectory
from warp_softarm.dynamics.explicit import LINK_ERROR_DIVERGED, MAX_NEWTON, Rollout  # noqa: F401
from warp_softarm.dynamics.implicit import MAX_NEWTON as IMPLICIT_NEWTON, SCHEMES, ImplicitRollout

#: The implicit step's default scheme (docs/dynamics.md): the midpoint rule, which the implicit
#: adjoints differentiate.
DEFAULT_SCHEME = "midpoint"

__all__ = ["simulate", "TabulatedControl", "Rollout", "INTEGRATORS", "DEFAULT_INTEGRATOR", "check_integrator", "check_rtol",
           "check_scheme"]

#: The time integrators (docs/dynamics.md): RATTLE with the stability step, or the midpoint-force
#: implicit RATTLE of dynamics/implicit.py with the accuracy step.
INTEGRATORS = ("explicit", "implicit")
DEFAULT_INTEGRATOR = "explicit"
def _batch_size(*dims: int, fields: Sequence[str]) -> int:
    b = max(dims)
    for d, f in zip(dims, fields):
        if d not in (1, b):
            raise InputError(f, d, f"leading (batch) dimension must be 1 or B = {b}")
    return b


def check_integrator(value, field: str = "integrator") -> str:
    """The integrator's name (InputError naming ``field`` otherwise)."""
    if value not in INTEGRATORS:
        raise InputError(field, value, f"expected one of {', '.join(repr(i) for i in INTEGRATORS)}")
    return value


def check_rtol(value, integrator: str, field: str = "rtol") -> float | None:
    """The adaptive implicit step's tolerance: None, or a positive finite number with the implicit
    integrator (InputError naming ``field`` otherwise)."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not math.isfinite(value) or value <= 0:
        raise InputError(field, value, "must be a positive number")
    if integrator != "implicit":
        raise InputError(field, value, "adaptive steps are the implicit integrator's (integrator = \"implicit\")")
    return float(value)


def check_scheme(value, integrator: str, field: str = "scheme") -> str | None:
    """The implicit step's scheme: None (the default, "midpoint" with the implicit integrator) or one of
    dynamics.implicit.SCHEMES with the implicit integrator (InputError naming ``field`` otherwise)."""
    if value is None:
        return DEFAULT_SCHEME if integrator == "implicit" else None
    if value not in SCHEMES:
        raise InputError(field, value, f"expected one of {', '.join(repr(s) for s in SCHEMES)}")
    if integrator != "implicit":
        raise InputError(field, value, "the scheme is the implicit integrator's (integrator = \"implicit\")")
    return value


def simulate(params: ArmParams | Sequence[ArmParams], control, *, T: float, dt: float, targets=None,
             initial_kappa=None, precision="float64", device: str = "cpu", substeps: int | None = None,
             record_every: int = 1, progress: bool = False, max_newton: int | None = None,
             integrator: str = DEFAULT_INTEGRATOR, obstacle=None, obstacle_tau: float | None = None,
             obstacle_friction: float = 0.0, rtol: float | None = None, scheme: str | None = None,
             estimator: str | None = None) -> Trajectory:
    """Simulate a batch of arms from rest; see the module docstring for arguments and scheme.

    ``integrator``: "explicit" (RATTLE, step set by stability) or "implicit"
    (:mod:`warp_softarm.dynamics.implicit`, step set by accuracy). ``rtol`` (implicit only): adaptive
    steps, each step's local error estimate at most rtol times the arm's length (None: the fixed
    step dt/substeps; dynamics.implicit.DEFAULT_RTOL is the measured recommendation);
    ``Trajectory.stable_step`` then also holds rtol and, summed over the arms, accepted_steps and
    rejected_steps, and the smallest and largest accepted step min_step, max_step. ``scheme``
    (implicit only): "midpoint" (the default) or "energy", the energy-consistent step
    (dynamics/implicit.py); ``Trajectory.stable_step["scheme"]`` records it. ``estimator`` (with rtol):
    the adaptive steps' error estimate, "doubling" or "local" (dynamics.implicit.default_estimator:
    doubling for the midpoint rule, local for the energy-consistent step), recorded with rtol.
    """
    integrator = check_integrator(integrator)
    rtol = check_rtol(rtol, integrator)
    scheme = check_scheme(scheme, integrator)
    if estimator is not None and rtol is None:
        raise InputError("estimator", estimator, "the error estimate of adaptive steps: give rtol too")
    prec = as_precision(precision)
    plist = [params] if isinstance(params, ArmParams) else list(params)
    if not plist:
        raise InputError("params", params, "need at least one ArmParams")
    nodes = plist[0].nodes
    for name, v in (("T", T), ("dt", dt)):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.floating)) or not math.isfinite(v) or v <= 0:
            raise InputError(name, v, "must be a positive number")
    n_intervals = int(round(T / dt))
    if n_intervals < 1 or abs(n_intervals * dt - T) > 1e-6 * dt:
        raise InputError("dt", dt, f"T = {T} must be a whole number of output intervals dt")
    if isinstance(record_every, bool) or not isinstance(record_every, (int, np.integer)) or record_every < 1:
        raise InputError("record_every", record_every, "must be a positive integer")
    tab = as_tabulated(control, nodes)
    tgt = np.asarray(PAPER_TARGET if targets is None else targets, dtype=np.float64)
    if tgt.ndim == 1:
        tgt = tgt[None]
    if tgt.ndim != 2 or tgt.shape[1] != 2 or not np.all(np.isfinite(tgt)):
        raise InputError("target", tgt.tolist(), "expected [x, y] or a list of [x, y]")
    kdim = 1 if initial_kappa is None or np.ndim(initial_kappa) < 2 else np.shape(initial_kappa)[0]
    B = _batch_size(len(plist), tab.values.shape[0], tgt.shape[0], kdim,
                    fields=("params", "control", "target", "initial.kappa"))
    estimate = estimate_stable_step(plist) if integrator == "explicit" else estimate_accurate_step(plist)
    if substeps is None:
        substeps = choose_substeps(dt, estimate)
    elif isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise InputError("substeps", substeps, "must be a positive integer")
    model = build_model(plist, precision=prec, device=device)
    q0 = initial_positions(plist[0], B, initial_kappa)
    ob = None
    if obstacle is not None:
        if integrator != "explicit" and obstacle_friction:
            raise InputError("obstacle_friction", obstacle_friction,
                             "contact damping is in the explicit integrator only (the implicit step takes an "
                             "obstacle without it: obstacle_friction = 0)")
        from warp_softarm.model.presets import PAPER_TAU

        ob = obstacle_struct(obstacle, plist, B, tau=PAPER_TAU if obstacle_tau is None else obstacle_tau,
                             damping=obstacle_friction, precision=prec, device=device)
    if integrator == "explicit":
        ro = Rollout(model, tab, q0, targets=tgt, dt=dt, substeps=int(substeps),
                     max_newton=MAX_NEWTON if max_newton is None else max_newton, obstacle=ob)
        reason = (f"velocity Verlet limit 2/omega_max = {estimate.stable_step:.3g} (omega_max = {estimate.omega_max:.4g} "
                  f"at joint {estimate.limiting_joint}, damping ratio {estimate.damping_ratio:.2g}); "
                  f"h = dt/substeps = {float(dt) / int(substeps):.3g} <= {estimate.step:.3g} (safety factor)")
    else:
        ro = ImplicitRollout(model, tab, q0, targets=tgt, dt=dt, substeps=int(substeps),
                             max_newton=IMPLICIT_NEWTON if max_newton is None else max_newton, rtol=rtol,
                             obstacle=ob, scheme=scheme, estimator=estimator)
        reason = (f"accuracy: (omega_3 h)^2/12 <= {estimate.phase_tol:.3g} on the cantilever's third mode "
                  f"omega_3 <= {estimate.omega_resolved:.4g}; h = dt/substeps = {float(dt) / int(substeps):.3g} "
                  f"<= {estimate.step:.3g}; modes up to omega_max = {estimate.stiffest_mode:.4g} are not resolved "
                  f"(kept in amplitude, frequency lowered)")
        if rtol is not None:
            reason = (f"adaptive: local error estimate <= rtol = {rtol:.3g} times the arm's length, step halvings of "
                      f"h = dt/substeps = {float(dt) / int(substeps):.3g} (the largest) down to "
                      f"{float(dt) / int(substeps) / 2 ** (ro.max_level - 1):.3g}; the largest from " + reason)

    frame_intervals = list(range(0, n_intervals, record_every)) + [n_intervals]
    F = len(frame_intervals)
    n1 = nodes + 1
    traj = Trajectory(
        t=np.array(frame_intervals, dtype=np.float64) * dt,
        q=np.zeros((F, B, n1, 2)), qdot=np.zeros((F, B, n1, 2)), tip=np.zeros((F, B, 2)),
        sigma=np.zeros((F, B, nodes)), J_q=np.zeros((F, B)), J_u=np.zeros((F, B)), J_v=np.zeros((F, B)),
        total_energy=np.zeros((F, B)), link_error=np.zeros((F, B)),
        dt=float(dt), substeps=int(substeps), internal_dt=float(dt) / int(substeps), record_every=int(record_every),
        precision=prec.value, nodes=nodes,
        stable_step={**estimate.as_dict(), "integrator": integrator, "reason": reason,
                     **({} if scheme is None else {"scheme": scheme})},
    )

    def record(f: int) -> None:
        obs = ro.measure()
        q, qd = ro.state.numpy()
        traj.q[f], traj.qdot[f] = q, qd
        traj.sigma[f] = np.asarray(ro.sigma.numpy(), dtype=np.float64)[:, 1:]
        traj.tip[f] = obs["tip"]
        traj.J_q[f], traj.J_u[f], traj.J_v[f] = obs["J_q"], obs["J_u"], obs["J_v"]
        traj.total_energy[f], traj.link_error[f] = obs["E"], obs["link"]
        if "obstacle" in obs:
            traj.obstacle_energy[f] = obs["obstacle"]
        bad = ~np.isfinite(obs["E"]) | (obs["link"] > LINK_ERROR_DIVERGED)
        if np.any(bad):
            arm = int(np.flatnonzero(bad)[0])
            raise SimulationDiverged(f"arm {arm} diverged by t = {traj.t[f]:.6g}: energy {obs['E'][arm]:.3g}, "
                                     f"link-length error {obs['link'][arm]:.3g}")

    if ob is not None:
        traj.obstacle_energy = np.zeros((F, B))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_intervals, unit="dt", desc="simulate", leave=False)
    done = 0
    try:
        record(0)
        for f in range(1, F):
            chunk = frame_intervals[f] - frame_intervals[f - 1]
            ro.advance(chunk)
            ro.check()
            record(f)
            done = f
            if bar is not None:
                bar.update(chunk)
    except KeyboardInterrupt:
        traj = traj.truncated(done + 1)
        traj.interrupted = True
    finally:
        if bar is not None:
            bar.close()
    traj.max_constraint_error = float(np.max(ro.constraint_error.numpy()))
    if rtol is not None:
        counts = ro.step_counts()
        traj.stable_step.update(rtol=rtol, estimator=ro.estimator, accepted_steps=int(counts["accepted_steps"].sum()),
                                rejected_steps=int(counts["rejected_steps"].sum()),
                                min_step=float(counts["min_step"].min()), max_step=float(counts["max_step"].max()))
    return traj
