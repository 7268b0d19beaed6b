"""A simulated trajectory and its energy curves (paper Sec. 3.2); save/load as npz.

Shapes (F frames, B arms, N links), float64 on the host whatever the simulation precision:
    t (F,)               frame times, t[0] = 0, t[-1] = T (spacing dt * record_every)
    q, qdot (F, B, N+1, 2) joint positions / velocities (arm length 1)
    tip (F, B, 2)         q_N, the end effector
    sigma (F, B, N)       tension multipliers sigma_1..sigma_N (paper's sigma; > 0 pulls)
    J_q (F, B)            |q(1,t) - q*|^2
    J_u (F, B)            int u^2 ds over [0,1] \\ I (trapezoid, clipped u)
    J_v (F, B)            1/2 int rho |q_t|^2 ds (kinetic energy)
    total_energy (F, B)   J_v + potential (sum of the joint potentials V_k)
    link_error (F, B)     max_k ||d_k| - l| / l
Scalars: dt (output interval), substeps (internal steps per output interval), internal_dt,
record_every, max_constraint_error (largest relative squared-length residual |d|^2/l^2 - 1
left by the projection over the run), precision, nodes, interrupted (Ctrl-C kept a prefix).

The one exception to the package's batch-first shapes (docs/conventions.md section 4): the time
series lead with the frame axis F, the batch second. A trajectory is produced and consumed frame
by frame (the integrator writes one (B, ...) frame per output interval, the figures, recordings
and the adjoint read them by frame, and np.trapezoid(..., t, axis=0) integrates over time), so
frame-major keeps every frame contiguous. ``batch_first(name)`` gives any of them as (B, F, ...);
``take``, ``row`` and ``to_dict`` (the Solution interface) work along the batch axis 1.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from warp_softarm.model.solution import Solution

ARRAY_FIELDS = ("t", "q", "qdot", "tip", "sigma", "J_q", "J_u", "J_v", "total_energy", "link_error")
SCALAR_FIELDS = ("dt", "substeps", "internal_dt", "record_every", "max_constraint_error", "precision", "nodes",
                 "interrupted", "stable_step")


@dataclasses.dataclass
class Trajectory(Solution):
    """See the module docstring for every field's meaning and shape: (F, B, ...), frame-major, the
    package's one exception to batch-first.

    A :class:`warp_softarm.model.solution.Solution` along the batch axis 1: ``len`` (B),
    ``converged`` (per arm: the run was not interrupted and every frame is finite), ``to_dict()`` /
    ``to_dataframe()`` (tip_x, tip_y at T, int_Jq, int_Ju, Jv_final, max_link_error, converged),
    ``row(i)``, ``take(rows)`` (every arm's time series cut on axis 1; t and the settings kept).
    """

    _shared = frozenset({"t", *SCALAR_FIELDS})
    _batch_axis = 1
    _batch_field = "q"

    t: np.ndarray
    q: np.ndarray
    qdot: np.ndarray
    tip: np.ndarray
    sigma: np.ndarray
    J_q: np.ndarray
    J_u: np.ndarray
    J_v: np.ndarray
    total_energy: np.ndarray
    link_error: np.ndarray
    dt: float
    substeps: int
    internal_dt: float
    record_every: int = 1
    max_constraint_error: float = 0.0
    precision: str = "float64"
    nodes: int = 0
    interrupted: bool = False
    stable_step: dict = dataclasses.field(default_factory=dict)

    @property
    def converged(self) -> np.ndarray:
        """(B,) bool: the run finished (not interrupted by Ctrl-C) and arm b's frames are all finite."""
        finite = np.isfinite(self.q).all(axis=(0, 2, 3)) & np.isfinite(self.qdot).all(axis=(0, 2, 3))
        return finite & (not self.interrupted)

    def batch_first(self, name: str) -> np.ndarray:
        """The time series ``name`` (an array field, e.g. "tip") as (B, F, ...), a view."""
        if name not in ARRAY_FIELDS or name == "t":
            raise KeyError(f"{name!r} is not a per-arm time series of a Trajectory "
                           f"(one of {', '.join(n for n in ARRAY_FIELDS if n != 't')})")
        return np.moveaxis(getattr(self, name), 1, 0)

    def _derived_scalars(self) -> dict:
        parts = self.integrals()
        b = self.batch
        last = self.tip[-1] if self.tip.shape[0] else np.full((b, 2), np.nan)
        return {"tip_x": last[:, 0], "tip_y": last[:, 1], "int_Jq": parts["int_Jq"], "int_Ju": parts["int_Ju"],
                "Jv_final": parts["Jv_final"], "max_link_error": np.max(self.link_error, axis=0, initial=0.0),
                "converged": self.converged}

    def integrals(self, tau: float | None = None) -> dict:
        """int_0^T J_q dt, int_0^T J_u dt (trapezoid over the frames), J_v(T) and, given tau,
        total_J = 1/(2 tau) int J_q + 1/2 int J_u + J_v(T) (paper eq. dynamicfunc), per arm (B,)."""
        if self.t.size > 1:
            int_jq = np.trapezoid(self.J_q, self.t, axis=0)
            int_ju = np.trapezoid(self.J_u, self.t, axis=0)
        else:
            int_jq = np.zeros(self.batch)
            int_ju = np.zeros(self.batch)
        out = {"int_Jq": int_jq, "int_Ju": int_ju, "Jv_final": self.J_v[-1]}
        if tau is not None:
            out["total_J"] = int_jq / (2.0 * tau) + 0.5 * int_ju + self.J_v[-1]
        return out

    def arrays(self) -> dict[str, np.ndarray]:
        """The array fields (for arrays.npz)."""
        return {name: getattr(self, name) for name in ARRAY_FIELDS}

    def save(self, path) -> Path:
        """Write an npz with every array plus the scalars as JSON under ``meta``."""
        from warp_softarm.results import write_npz

        meta = {name: getattr(self, name) for name in SCALAR_FIELDS}
        path = Path(path)
        write_npz(path, {**self.arrays(), "meta": np.array(json.dumps(meta))})
        return path

    @classmethod
    def load(cls, path) -> "Trajectory":
        """Read a file written by :meth:`save`."""
        with np.load(Path(path)) as z:
            arrays = {name: z[name] for name in ARRAY_FIELDS}
            meta = json.loads(str(z["meta"]))
        return cls(**arrays, **meta)

    def truncated(self, frames: int) -> "Trajectory":
        """The first ``frames`` frames (what finished before an interruption)."""
        return dataclasses.replace(self, **{name: getattr(self, name)[:frames] for name in ARRAY_FIELDS})
