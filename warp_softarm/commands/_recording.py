"""The Rerun recording every solver command leaves in DIR/recording.rrd (skip: --no-recording).

Large batches are capped so a recording stays a viewable size: at most MAX_ARMS instances and
about MAX_FRAMES frames per trajectory (every frame of the energy series is kept).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

MAX_ARMS = 16
MAX_FRAMES = 500


def _stride(frames: int) -> int:
    return max(1, -(-frames // MAX_FRAMES))


def record_static(out: Path, name: str, sol, *, outline=None, application_id: str = "warp_softarm") -> Path:
    """Log the first MAX_ARMS instances of a reach/grasp solution."""
    from warp_softarm.recording import open_recorder, record_solution

    path = Path(out) / "recording.rrd"
    with open_recorder(path, application_id=application_id) as rec:
        count = min(len(sol.cost), MAX_ARMS)
        for i in range(count):
            record_solution(rec, name if count == 1 else f"{name}/instance_{i}", sol, index=i, outline=outline)
    return path


def record_trajectories(out: Path, runs: dict, *, params, target=None, application_id: str = "warp_softarm",
                        outline=None) -> Path:
    """Log trajectories (name -> Trajectory-like with t, q (F, B, N+1, 2), tip, J_q, J_u, J_v); ``outline``:
    an object's outline (M, 2) drawn in every run's scene."""
    from warp_softarm.recording import open_recorder

    path = Path(out) / "recording.rrd"
    tgt = None if target is None else np.asarray(target, dtype=np.float64).reshape(-1, 2)
    with open_recorder(path, application_id=application_id) as rec:
        for name, traj in runs.items():
            q = np.asarray(traj.q)[:, :MAX_ARMS]
            arms = q.shape[1]
            energies = {key: np.asarray(getattr(traj, key))[:, :arms] for key in ("J_q", "J_u", "J_v")}
            rec.log_trajectory(name, t=np.asarray(traj.t), q=q, tip=np.asarray(traj.tip)[:, :arms],
                               controlled=params.controlled, s=params.s, energies=energies,
                               target=None if tgt is None else tgt[:arms] if len(tgt) > 1 else tgt[0],
                               outline=outline, stride=_stride(q.shape[0]))
    return path
