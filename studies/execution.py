"""Running a study's shards: serially, on worker threads or processes, or on a Dask cluster.

Every executor runs the same task function, :func:`run_shard`, which solves one shard and
writes it into the study's Zarr store itself (its arrays, then its ``shard_finished`` flag;
see :mod:`studies.store`), returning only its timing. The driver creates the store before
any shard runs and only counts what comes back, so results never travel through the
driver, and the store always holds complete shards whatever happens to the run.

The executors (one interface, :class:`Executor`: ``run(tasks)`` yields each task's outcome as
it finishes; ``close(cancel)``):

- ``serial``: this process, one shard after the other (``--workers 1``; on CUDA, the default).
- ``threads``: a :class:`concurrent.futures.ThreadPoolExecutor`. Warp's CPU kernels release
  the GIL, so shards solve in parallel; the solvers' Python glue shares it. The solver is
  warmed up (imports, kernel loads) once, in the driver, before the threads start, so that no
  two threads load a module.
- ``processes`` (the default): a :class:`concurrent.futures.ProcessPoolExecutor` whose workers
  are started with multiprocessing's **spawn** method on every platform: a fresh interpreter
  per worker, safe whatever the driver holds (a Warp runtime, threads, a notebook). Each
  worker ignores Ctrl-C (the driver stops the run), keeps Warp quiet and warms the solver up
  once (:attr:`studies.solvers.SolverAdapter.warm`). A crashing worker fails its shards
  instead of the driver. A worker exits as soon as its driver is gone, however it died
  (:func:`exit_with_driver`), so a killed study leaves no processes behind; the
  multiprocessing resource tracker then exits too (its pipe's last writers are gone). The
  threads executor starts no processes.
- ``dask``: ``--scheduler ADDRESS``, a Dask distributed cluster. Its workers need this
  package installed and must see ``--out`` (a shared file system): they write the shards.

Fault injection for tests (environment variable ``SOFTARM_STUDY_FAULT``, comma-separated):
    ``fail=3`` makes shard 3 raise, ``sleep=0.2`` makes every shard sleep 0.2 s first.
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from pathlib import Path
from typing import Iterator

from .core import Shard, Study
from .store import ShardWriter, StudyStore, merge_schemas

FAULT_ENV = "SOFTARM_STUDY_FAULT"
EXECUTORS = ("processes", "threads")
#: The multiprocessing start method of the worker processes (see the module docstring).
START_METHOD = "spawn"
#: Exit status of a worker process that ended because its driver was gone.
DRIVER_GONE_EXIT = 3


@dataclasses.dataclass(frozen=True)
class ShardTask:
    """Everything a worker needs to solve one shard and store it (picklable, no open handles)."""

    store: str
    inputs_hash: str
    solver: str
    index: int
    rows: tuple
    seed: int
    device: str
    fault: str = ""


def _parse_fault(text: str) -> dict:
    out = {"fail": set(), "sleep": 0.0}
    for part in filter(None, (p.strip() for p in (text or "").split(","))):
        key, _, value = part.partition("=")
        if key == "fail":
            out["fail"].update(int(x) for x in value.split("+"))
        elif key == "sleep":
            out["sleep"] = float(value)
    return out


def run_shard(task: ShardTask) -> float:
    """Solve one shard and write it into the store; returns the seconds spent in the solver."""
    import numpy as np

    from .solvers import get_solver

    fault = _parse_fault(task.fault)
    if fault["sleep"]:
        time.sleep(fault["sleep"])
    if task.index in fault["fail"]:
        raise RuntimeError(f"injected failure in shard {task.index} ({FAULT_ENV})")
    _quiet_warp()
    start = time.perf_counter()
    arrays = get_solver(task.solver).solve(list(task.rows), seed=task.seed, device=task.device)
    seconds = time.perf_counter() - start
    ShardWriter.get(task.store, task.inputs_hash).write(task.index, {k: np.asarray(v) for k, v in arrays.items()})
    return seconds


def _quiet_warp() -> None:
    from warp_softarm.runtime import init_warp

    init_warp()


#: (solver, device) pairs this process has warmed up.
_WARMED: set = set()


def warm_up(solver: str, device: str = "cpu") -> None:
    """Import the solver and load its kernels here (once per process; a failure shows again later)."""
    _quiet_warp()
    if (solver, device) in _WARMED:
        return
    from .solvers import get_solver

    warm = get_solver(solver).warm
    if warm is not None:
        try:
            warm(device)
        except Exception:  # pragma: no cover - a failing warm-up shows again in the first shard
            return
    _WARMED.add((solver, device))


def _process_init(solver: str, device: str) -> None:
    """A worker process leaves Ctrl-C to the driver (which stops the run), exits with its
    driver, and warms up."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    exit_with_driver()
    warm_up(solver, device)


def exit_with_driver() -> None:
    """End this (spawned) worker process as soon as its driver is gone, however it went.

    multiprocessing gives every spawned child a pipe from its parent (the read end is
    ``multiprocessing.parent_process().sentinel``; only the parent holds the write end), so
    the pipe reads end-of-file the moment the driver exits, also after SIGKILL or an
    out-of-memory kill. A daemon thread waits on it and ends the process at once
    (``os._exit``): a shard being solved or written is dropped with its ``shard_finished``
    flag unset, so the next run solves it again. Works on Linux and macOS alike.
    """
    import multiprocessing
    import threading
    from multiprocessing.connection import wait

    parent = multiprocessing.parent_process()
    if parent is None:  # not a multiprocessing child
        return

    def watch() -> None:
        wait([parent.sentinel])
        os._exit(DRIVER_GONE_EXIT)

    threading.Thread(target=watch, name="softarm-driver-watch", daemon=True).start()


def _ready() -> bool:
    return True


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


# -- executors -------------------------------------------------------------------------------
class Executor:
    """Runs shard tasks; ``run`` yields ``(task, seconds, error)`` as each finishes.

    Attributes:
        name: ``serial``, ``threads``, ``processes`` or ``dask``.
        workers: how many tasks run at once.
    """

    name = "serial"
    workers = 1

    def run(self, tasks: list[ShardTask]) -> Iterator[tuple[ShardTask, float | None, BaseException | None]]:
        for task in tasks:
            try:
                seconds = run_shard(task)
            except Exception as exc:  # reported; the other shards go on
                yield task, None, exc
            else:
                yield task, seconds, None

    def close(self, cancel: bool = False) -> None:
        pass


class PoolExecutor(Executor):
    """Threads or worker processes of :mod:`concurrent.futures`."""

    def __init__(self, kind: str, workers: int, solver: str, device: str):
        from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor

        self.name, self.workers = kind, workers
        if kind == "threads":
            warm_up(solver, device)
            self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="softarm-shard")
        else:
            import multiprocessing

            self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context(START_METHOD),
                                             initializer=_process_init, initargs=(solver, device))
            for _ in range(workers):  # start every worker now (the pool starts one per waiting task)
                self._pool.submit(_ready)

    def run(self, tasks):
        from concurrent.futures import as_completed
        from concurrent.futures.process import BrokenProcessPool

        futures = {self._pool.submit(run_shard, t): t for t in tasks}
        for fut in as_completed(futures):
            try:
                seconds = fut.result()
            except BrokenProcessPool as exc:
                yield futures[fut], None, RuntimeError(f"worker process died: {exc}")
            except Exception as exc:
                yield futures[fut], None, exc
            else:
                yield futures[fut], seconds, None

    def close(self, cancel: bool = False) -> None:
        # Not waited for: after a complete run the idle workers exit while the driver reads the
        # store and writes its summary; cancelled, queued shards are dropped and running ones
        # finish (and are stored) in their workers. The interpreter waits for them as it exits.
        self._pool.shutdown(wait=False, cancel_futures=cancel)


class DaskExecutor(Executor):
    """A Dask distributed cluster at ``address``."""

    name = "dask"

    def __init__(self, address: str):
        from warp_softarm.errors import InputError

        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - a dependency
            raise InputError("scheduler", address, "dask[distributed] is not installed") from None
        try:
            self._client = Client(address, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError("scheduler", address, f"cannot connect to the Dask scheduler ({exc})") from None
        self.workers = len(self._client.scheduler_info().get("workers", {}))
        self._futures: list = []

    def run(self, tasks):
        from distributed import as_completed

        stamp = time.time_ns()
        futures = {self._client.submit(run_shard, t, pure=False, key=f"softarm-shard-{t.index:05d}-{stamp}"): t
                   for t in tasks}
        self._futures = list(futures)
        for fut in as_completed(self._futures):
            try:
                seconds = fut.result()
            except Exception as exc:
                yield futures[fut], None, exc
            else:
                yield futures[fut], seconds, None

    def close(self, cancel: bool = False) -> None:
        if cancel and self._futures:
            self._client.cancel(self._futures)
        self._client.close()


def make_executor(executor: str, workers: int, solver: str, device: str, scheduler: str | None) -> Executor:
    """The executor for a run: Dask with a scheduler, else serial for one worker, else ``executor``."""
    if scheduler:
        return DaskExecutor(scheduler)
    if workers <= 1:
        return Executor()
    return PoolExecutor(executor, workers, solver, device)


# -- running a study -------------------------------------------------------------------------
@dataclasses.dataclass
class RunReport:
    """What one run of a study did.

    Attributes:
        n_shards: shards in the study.
        resumed: shards found finished (and intact) in the store and not recomputed.
        damaged: finished shards whose chunks were missing or damaged (checksums): un-flagged
            and solved again (they are in ``computed`` too).
        computed: shards computed and written by this run.
        failed: shard index -> error message.
        shard_seconds: total seconds the workers spent in the solver (sum over shards).
        executor: ``serial``, ``threads``, ``processes`` or ``dask``; workers: how many.
    """

    n_shards: int
    resumed: list = dataclasses.field(default_factory=list)
    damaged: list = dataclasses.field(default_factory=list)
    computed: list = dataclasses.field(default_factory=list)
    failed: dict = dataclasses.field(default_factory=dict)
    shard_seconds: float = 0.0
    executor: str = "serial"
    workers: int = 1

    def as_dict(self) -> dict:
        return {"n_shards": self.n_shards, "shards_resumed": len(self.resumed), "shards_computed": len(self.computed),
                "shards_damaged": sorted(self.damaged),
                "failed_shards": sorted(self.failed), "failures": {str(k): v for k, v in sorted(self.failed.items())},
                "shard_seconds": self.shard_seconds, "executor": self.executor, "workers": self.workers}


def study_schema(study: Study, shards: list[Shard]) -> dict:
    """The study's output schema: the solver's, for the first row of every batch, merged."""
    from .solvers import get_solver

    adapter = get_solver(study.solver)
    rows = study.instances()
    seen, schemas = set(), []
    for shard in shards:
        key = study._keys[int(shard.instances[0])]
        if key not in seen:
            seen.add(key)
            schemas.append(adapter.outputs(rows[int(shard.instances[0])]))
    return merge_schemas(schemas)


def run_study(study: Study, store: StudyStore, *, workers: int | None = None, scheduler: str | None = None,
              device: str = "cpu", progress: bool = True, executor: str | None = None,
              attrs: dict | None = None) -> tuple[RunReport, list[Shard]]:
    """Compute every unfinished shard of ``study`` into ``store``.

    Args:
        workers: workers (None: all cores on the CPU, 1 on CUDA; 1: this process, serially).
            Ignored with a scheduler.
        executor: ``processes`` (default) or ``threads``; used when more than one worker runs.
        scheduler: address of a Dask distributed scheduler (``tcp://host:8786``).
        device: Warp device passed to the solver (``cpu``, ``cuda:0``).
        progress: show a tqdm progress bar (stderr).
        attrs: extra attributes of a new store (e.g. the map's grid).

    Returns:
        The run report and the study's shards.
    """
    from warp_softarm.errors import InputError

    executor = executor or "processes"
    if executor not in EXECUTORS:
        raise InputError("executor", executor, f"expected one of {', '.join(EXECUTORS)}")
    store.check()  # a folder holding another study is refused before anything runs
    n = (default_workers() if device == "cpu" else 1) if workers is None else int(workers)
    # The executor first: its workers start (and warm up) while the study is expanded and the
    # store created.
    runner = make_executor(executor, max(1, min(n, len(study))), study.solver, device, scheduler)
    cancel = True
    try:
        rows = study.instances()  # expands and validates (InputError before anything is written)
        shards = study.shards()
        store.prepare(shards, study_schema(study, shards), attrs)
        done = store.finished()
        damaged = _damaged_shards(store, done, study.name)
        done[damaged] = False
        report = RunReport(n_shards=len(shards), resumed=[s.index for s in shards if done[s.index]], damaged=damaged)
        fault = os.environ.get(FAULT_ENV, "")
        path = str(Path(store.path).resolve())
        tasks = [ShardTask(path, store.inputs_hash, study.solver, s.index, tuple(rows[i] for i in s.instances),
                           study.seed, device, fault) for s in shards if not done[s.index]]
        if tasks:
            report.executor, report.workers = runner.name, min(runner.workers, len(tasks))
            _run_tasks(runner, tasks, report, progress, len(shards), study.name)
        cancel = False
    finally:
        runner.close(cancel=cancel)
    report.computed.sort()
    return report, shards


def _damaged_shards(store: StudyStore, done, name: str) -> list[int]:
    """A resume verifies the finished shards first (:mod:`studies.integrity`): damaged ones are
    un-flagged (and so solved again), and the run says how many on stderr."""
    import sys

    from .integrity import NO_CHECKSUMS_NOTE, StudyDamaged, describe, unflag, verify_store

    if not done.any():
        return []
    check = verify_store(store.path, done)
    if not check.checksummed:
        print(f"{name}: the store {store.out_dir} {NO_CHECKSUMS_NOTE}", file=sys.stderr)
        return []
    if any(d.shard is None for d in check.damage):  # written once, with the store: no shard to solve again
        raise StudyDamaged(store.out_dir, [d for d in check.damage if d.shard is None])
    if check.shards:
        unflag(store.path, check.shards)
        n = len(check.shards)
        print(f"{name}: {n} finished shard{'s' if n != 1 else ''} damaged, solving {'them' if n != 1 else 'it'} "
              f"again: {describe(check.damage)}", file=sys.stderr)
    return check.shards


def _run_tasks(runner: Executor, tasks: list[ShardTask], report: RunReport, progress: bool, n_shards: int,
               name: str) -> None:
    bar = _progress(progress, n_shards, len(report.resumed), name)
    try:
        for task, seconds, error in runner.run(tasks):
            if error is not None:
                report.failed[task.index] = f"{type(error).__name__}: {error}"
            else:
                report.computed.append(task.index)
                report.shard_seconds += seconds
            bar.update(1)
    finally:
        bar.close()


class _NoProgress:
    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(show: bool, total: int, initial: int, name: str):
    if not show:
        return _NoProgress()
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="shard", desc=name, dynamic_ncols=True)
