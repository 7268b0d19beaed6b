"""Rerun recordings of trajectories, static solutions and study results, behind a small interface.

:class:`Recorder` is the interface and the no-op recorder (every method does nothing), so
solvers and commands can log unconditionally; :class:`RerunRecorder` writes an ``.rrd`` file
with rerun-sdk (imported lazily: the core modules never import rerun). The recorder takes
plain NumPy arrays, not solver classes, so it serves the dynamics, the statics and the studies.

Entity layout (``NAME`` is the name given to each log call):
    world/NAME/arm/controlled     LineStrips2D per frame: links where the control acts
    world/NAME/arm/uncontrolled   LineStrips2D per frame: links inside the deactivation set
    world/NAME/tip                Points2D per frame; world/NAME/tip_trace: the whole tip path
    world/NAME/target             Points2D (static); world/NAME/object: the object outline
    curvature/NAME                BarChart of kappa over s, per frame (static for solutions)
    control/NAME                  BarChart of u over s (static solutions)
    energy/NAME/J_q, J_u, J_v     Scalars on the time line (one row per frame)
    maps/NAME/targets, reached    Points2D of a study's targets coloured by log10(cost)
Frames sit on the ``sim_time`` timeline (a duration in seconds of simulated time). Positions
are stored in model coordinates (y up, the arm hangs along -y); because Rerun's 2D views
draw +y downward, ``world`` and ``maps`` carry a static transform that flips y for display.
"""

from __future__ import annotations

import uuid
from pathlib import Path
from typing import Mapping

import numpy as np

TIMELINE = "sim_time"
CONTROLLED_COLOR = (31, 119, 180)
UNCONTROLLED_COLOR = (255, 127, 14)
TIP_COLOR = (44, 160, 44)
TARGET_COLOR = (214, 39, 40)
OBJECT_COLOR = (127, 127, 127)
ENERGY_COLORS = {"J_q": (31, 119, 180), "J_u": (255, 127, 14), "J_v": (44, 160, 44)}
_VIRIDIS = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=float)


def controlled_runs(controlled: np.ndarray) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
    """Split the links into maximal runs: (first joint, last joint) of controlled and uncontrolled runs.

    Link j joins joints j and j+1; it is uncontrolled when both of its joints are (mu = 0 there),
    so a single controlled joint (paper Test 4) still colours its two links.
    """
    controlled = np.asarray(controlled, dtype=bool)
    link_on = controlled[:-1] | controlled[1:]
    runs: dict[bool, list] = {True: [], False: []}
    start = 0
    for j in range(1, link_on.size + 1):
        if j == link_on.size or link_on[j] != link_on[start]:
            runs[bool(link_on[start])].append((start, j))  # joints start..j
            start = j
    return runs[True], runs[False]


def colormap(values: np.ndarray, vmin: float | None = None, vmax: float | None = None) -> np.ndarray:
    """Viridis-like RGB colours (uint8, shape (n, 3)) of values; NaN -> grey."""
    v = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(v)
    lo = np.nanmin(v[finite]) if vmin is None and finite.any() else (vmin or 0.0)
    hi = np.nanmax(v[finite]) if vmax is None and finite.any() else (vmax if vmax is not None else 1.0)
    x = np.clip((v - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0)
    x = np.where(finite, x, 0.0) * (len(_VIRIDIS) - 1)
    i = np.minimum(np.floor(x).astype(int), len(_VIRIDIS) - 2)
    f = (x - i)[:, None]
    rgb = (1 - f) * _VIRIDIS[i] + f * _VIRIDIS[i + 1]
    rgb[~finite] = 160
    return rgb.astype(np.uint8)


class Recorder:
    """The recorder interface; this base class records nothing (the no-op recorder)."""

    enabled = False
    path: Path | None = None

    def log_trajectory(self, name: str, *, t: np.ndarray, q: np.ndarray, controlled: np.ndarray | None = None,
                       tip: np.ndarray | None = None, kappa: np.ndarray | None = None, s: np.ndarray | None = None,
                       energies: Mapping[str, np.ndarray] | None = None, target=None,
                       outline: np.ndarray | None = None, stride: int = 1) -> None:
        """Log a trajectory.

        Args:
            name: entity name (e.g. ``simulate`` or ``control/dynamic``).
            t: output times, shape (F,), seconds.
            q: joint positions, shape (F, N+1, 2) or (F, B, N+1, 2) (one entity per arm: NAME/arm_b).
            controlled: joints where the control acts, shape (N+1,) bool (default: all).
            tip: tip positions (F, 2) or (F, B, 2) (default q[..., -1, :]).
            kappa: curvature at the joints, (F, N+1) or (F, B, N+1).
            s: joint arclengths (N+1,) (default linspace(0, 1, N+1)).
            energies: name -> (F,) or (F, B) series, e.g. {"J_q": ..., "J_u": ..., "J_v": ...}.
            target: target point (2,), or (B, 2).
            outline: object outline polyline (M, 2), closed by the recorder.
            stride: log every ``stride``-th frame of the arm and curvature (energies: all frames).
        """

    def log_static(self, name: str, *, q: np.ndarray, controlled: np.ndarray | None = None,
                   kappa: np.ndarray | None = None, u: np.ndarray | None = None, s: np.ndarray | None = None,
                   target=None, outline: np.ndarray | None = None) -> None:
        """Log a static solution: q (N+1, 2), kappa and u (N+1,), target (2,), outline (M, 2)."""

    def log_map(self, name: str, *, targets: np.ndarray, values: np.ndarray, reached: np.ndarray | None = None,
                cell_size: float = 0.02, log_scale: bool = True) -> None:
        """Log a study map: targets (n, 2) coloured by values (n,) (log10 if log_scale), reached (n,) bool."""

    def close(self) -> None:
        """Finish the file (flush and close the stream)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


NullRecorder = Recorder


class RerunRecorder(Recorder):
    """Writes everything logged to an ``.rrd`` file (rerun-sdk >= 0.24; checked with 0.41).

    Args:
        path: the ``.rrd`` file to write (folders are created).
        application_id: Rerun application id (groups recordings in the viewer).
        recording_id: id of this recording (default: a fresh UUID).
    """

    enabled = True

    def __init__(self, path, *, application_id: str = "warp_softarm", recording_id: str | None = None):
        import rerun as rr

        self._rr = rr
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._rec = rr.RecordingStream(application_id, recording_id=recording_id or str(uuid.uuid4()),
                                       send_properties=False)
        self._rec.set_log_time_enabled(False)  # wall-clock stamps would make files differ run to run
        self._rec.save(str(self.path))
        flip = rr.Transform3D(mat3x3=[[1, 0, 0], [0, -1, 0], [0, 0, 1]])
        self._rec.log("world", flip, static=True)
        self._rec.log("maps", flip, static=True)
        self._closed = False

    # -- helpers ---------------------------------------------------------------------------
    def _arm(self, base: str, q: np.ndarray, on_runs, off_runs, *, static: bool) -> None:
        rr = self._rr
        if on_runs:
            self._rec.log(f"{base}/arm/controlled", rr.LineStrips2D([q[a:b + 1] for a, b in on_runs],
                                                                    colors=CONTROLLED_COLOR, radii=0.008),
                          static=static)
        if off_runs:
            self._rec.log(f"{base}/arm/uncontrolled", rr.LineStrips2D([q[a:b + 1] for a, b in off_runs],
                                                                      colors=UNCONTROLLED_COLOR, radii=0.008),
                          static=static)

    def _scene(self, base: str, target, outline) -> None:
        rr = self._rr
        if target is not None:
            pts = np.asarray(target, dtype=np.float64).reshape(-1, 2)
            self._rec.log(f"{base}/target", rr.Points2D(pts, colors=TARGET_COLOR, radii=0.015), static=True)
        if outline is not None:
            poly = np.asarray(outline, dtype=np.float64).reshape(-1, 2)
            poly = np.concatenate([poly, poly[:1]])
            self._rec.log(f"{base}/object", rr.LineStrips2D([poly], colors=OBJECT_COLOR, radii=0.004), static=True)

    # -- the interface ---------------------------------------------------------------------
    def log_trajectory(self, name, *, t, q, controlled=None, tip=None, kappa=None, s=None, energies=None,
                       target=None, outline=None, stride=1):
        rr = self._rr
        t = np.asarray(t, dtype=np.float64)
        q = np.asarray(q, dtype=np.float64)
        if q.ndim == 3:
            q = q[:, None]
            tip = None if tip is None else np.asarray(tip)[:, None]
            kappa = None if kappa is None else np.asarray(kappa)[:, None]
            energies = None if energies is None else {k: np.asarray(v)[:, None] for k, v in energies.items()}
        if q.ndim != 4 or q.shape[-1] != 2 or q.shape[0] != t.shape[0]:
            raise ValueError(f"q must be (F, N+1, 2) or (F, B, N+1, 2) with F = len(t); got {q.shape}")
        n_frames, n_arms, n_joints = q.shape[:3]
        controlled = np.ones(n_joints, bool) if controlled is None else np.asarray(controlled, bool)
        s = np.linspace(0.0, 1.0, n_joints) if s is None else np.asarray(s, dtype=np.float64)
        tip = q[:, :, -1, :] if tip is None else np.asarray(tip, dtype=np.float64)
        on_runs, off_runs = controlled_runs(controlled)
        frames = np.arange(0, n_frames, max(1, int(stride)))
        if frames[-1] != n_frames - 1:
            frames = np.append(frames, n_frames - 1)
        targets = None if target is None else np.broadcast_to(np.asarray(target, float).reshape(-1, 2), (n_arms, 2))
        self._scene(f"world/{name}", None, outline)
        times = [rr.TimeColumn(TIMELINE, duration=t[frames])]
        for b in range(n_arms):
            base = name if n_arms == 1 else f"{name}/arm_{b}"
            if targets is not None:
                self._scene(f"world/{base}", targets[b], None)
            self._rec.log(f"world/{base}/tip_trace", rr.LineStrips2D([tip[:, b]], colors=TIP_COLOR, radii=0.003),
                          static=True)
            # One chunk per entity (send_columns) instead of one log call per frame: ~10x faster.
            for part, runs, color in (("controlled", on_runs, CONTROLLED_COLOR),
                                      ("uncontrolled", off_runs, UNCONTROLLED_COLOR)):
                if not runs:
                    continue
                path = f"world/{base}/arm/{part}"
                self._rec.log(path, rr.LineStrips2D.from_fields(colors=color, radii=0.008), static=True)
                strips = [q[f, b, a:e + 1] for f in frames for a, e in runs]
                self._rec.send_columns(path, indexes=times, strict=True,
                                       columns=rr.LineStrips2D.columns(strips=strips).partition([len(runs)] * len(frames)))
            self._rec.log(f"world/{base}/tip", rr.Points2D.from_fields(colors=TIP_COLOR, radii=0.012), static=True)
            self._rec.send_columns(f"world/{base}/tip", indexes=times, strict=True,
                                   columns=rr.Points2D.columns(positions=tip[frames, b]).partition([1] * len(frames)))
            if kappa is not None:  # BarChart has no columnar form for 2D data: one log per frame
                for f in frames:
                    self._rec.set_time(TIMELINE, duration=float(t[f]))
                    self._rec.log(f"curvature/{base}", rr.BarChart(np.asarray(kappa[f, b], dtype=np.float64),
                                                                   abscissa=s))
            for key, series in (energies or {}).items():
                values = np.asarray(series, dtype=np.float64)[:, b]
                self._rec.log(f"energy/{base}/{key}", rr.SeriesLines(colors=ENERGY_COLORS.get(key, (90, 90, 90)),
                                                                     names=key), static=True)
                self._rec.send_columns(f"energy/{base}/{key}", indexes=[rr.TimeColumn(TIMELINE, duration=t)],
                                       columns=rr.Scalars.columns(scalars=values), strict=True)
        self._rec.reset_time()

    def log_static(self, name, *, q, controlled=None, kappa=None, u=None, s=None, target=None, outline=None):
        rr = self._rr
        q = np.asarray(q, dtype=np.float64)
        controlled = np.ones(q.shape[0], bool) if controlled is None else np.asarray(controlled, bool)
        s = np.linspace(0.0, 1.0, q.shape[0]) if s is None else np.asarray(s, dtype=np.float64)
        on_runs, off_runs = controlled_runs(controlled)
        self._arm(f"world/{name}", q, on_runs, off_runs, static=True)
        self._rec.log(f"world/{name}/tip", rr.Points2D(q[-1][None], colors=TIP_COLOR, radii=0.012), static=True)
        self._scene(f"world/{name}", target, outline)
        if kappa is not None:
            self._rec.log(f"curvature/{name}", rr.BarChart(np.asarray(kappa, dtype=np.float64), abscissa=s),
                          static=True)
        if u is not None:
            self._rec.log(f"control/{name}", rr.BarChart(np.asarray(u, dtype=np.float64), abscissa=s), static=True)

    def log_map(self, name, *, targets, values, reached=None, cell_size=0.02, log_scale=True):
        rr = self._rr
        targets = np.asarray(targets, dtype=np.float64).reshape(-1, 2)
        values = np.asarray(values, dtype=np.float64)
        shown = np.log10(np.where(values > 0, values, np.nan)) if log_scale else values
        labels = [f"{v:.3g}" for v in values]
        self._rec.log(f"maps/{name}/targets", rr.Points2D(targets, colors=colormap(shown), radii=0.5 * cell_size,
                                                          labels=labels, show_labels=False), static=True)
        if reached is not None:
            reached = np.asarray(reached, dtype=bool)
            self._rec.log(f"maps/{name}/reached", rr.Points2D(targets[reached], colors=(255, 255, 255),
                                                              radii=0.15 * cell_size), static=True)
        circle = np.stack([np.cos(np.linspace(0, 2 * np.pi, 129)), np.sin(np.linspace(0, 2 * np.pi, 129))], -1)
        self._rec.log(f"maps/{name}/disc", rr.LineStrips2D([circle], colors=OBJECT_COLOR, radii=0.003), static=True)

    def close(self):
        if not self._closed:
            self._rec.flush()
            self._rec.disconnect()
            self._closed = True


def open_recorder(path=None, **kwargs) -> Recorder:
    """A RerunRecorder writing ``path``, or the no-op Recorder when ``path`` is None."""
    return Recorder() if path is None else RerunRecorder(path, **kwargs)


def read_recording(path) -> dict[str, dict]:
    """Summarize an ``.rrd`` file: entity path -> {rows, frames, static, timelines, components, times}.

    ``rows`` counts the logged rows of the entity (static ones included); ``times`` holds the
    distinct ``sim_time`` values in seconds and ``frames`` their number (0 for static entities).
    Paths are given without the leading slash. Used by the tests and by
    ``softarm view --summary``.
    """
    from rerun.chunk import RrdReader

    path = Path(path)
    out: dict[str, dict] = {}
    for chunk in RrdReader(str(path)).stream():
        entity = chunk.entity_path.lstrip("/")
        if entity.startswith("__"):
            continue
        batch = chunk.to_record_batch()
        info = out.setdefault(entity, {"rows": 0, "static": True, "timelines": set(), "components": set(),
                                       "times": []})
        info["rows"] += chunk.num_rows
        info["static"] = info["static"] and chunk.is_static
        info["timelines"].update(chunk.timeline_names)
        info["components"].update(n for n in batch.schema.names if ":" in n)
        if TIMELINE in batch.schema.names:
            info["times"].extend(np.asarray(batch.column(TIMELINE).cast("int64").to_numpy(zero_copy_only=False))
                                 * 1e-9)
    for info in out.values():
        info["timelines"] = sorted(info["timelines"])
        info["components"] = sorted(info["components"])
        info["times"] = sorted(set(info["times"]))
        info["frames"] = len(info["times"])
    return out


def record_trajectory(recorder: Recorder, name: str, trajectory, *, params=None, target=None, outline=None,
                      stride: int = 1) -> None:
    """Log a simulated trajectory (anything with t, q, tip, J_q, J_u, J_v arrays, e.g.
    :class:`warp_softarm.dynamics.trajectory.Trajectory`): arm, tip, curvature from the joint angles,
    energies J_q*, J_u, J_v; ``params`` (an ArmParams) gives the controlled joints and s."""
    if not recorder.enabled:
        return
    from warp_softarm.model.equilibrium import turning_angles_from_positions

    q = np.asarray(trajectory.q, dtype=np.float64)
    n = q.shape[-2] - 1
    kappa = turning_angles_from_positions(q, 1.0 / n) * n
    energies = {key: np.asarray(getattr(trajectory, key)) for key in ("J_q", "J_u", "J_v")
                if getattr(trajectory, key, None) is not None}
    recorder.log_trajectory(name, t=trajectory.t, q=q, tip=getattr(trajectory, "tip", None), kappa=kappa,
                            s=None if params is None else params.s,
                            controlled=None if params is None else params.controlled, energies=energies,
                            target=target, outline=outline, stride=stride)


def record_solution(recorder: Recorder, name: str, solution, *, index: int = 0, params=None, outline=None) -> None:
    """Log instance ``index`` of a static solution (anything with q, kappa, u and target arrays
    with a leading batch axis, e.g. :class:`warp_softarm.statics.reach.ReachSolution`)."""
    if not recorder.enabled:
        return
    pick = lambda key: None if getattr(solution, key, None) is None else np.asarray(getattr(solution, key))[index]  # noqa: E731
    controlled = pick("controlled")
    if controlled is None and params is not None:
        controlled = params.controlled
    recorder.log_static(name, q=pick("q"), kappa=pick("kappa"), u=pick("u"), controlled=controlled,
                        s=None if params is None else params.s, target=pick("target"), outline=outline)
