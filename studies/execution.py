"""Running a study's shards: in this process, on worker threads or processes, or on Dask.

Warp's CPU backend runs a kernel launch on one thread, so the shards of a study are spread
over workers, one per core by default. Two local executors:

- ``threads`` (the default on the CPU): a thread per core in this process. Warp >= 1.19
  generates reentrant CPU kernels (the thread index is an argument, not a static) and calls
  them through ctypes, which releases the GIL, so shards solve in parallel; only the
  solvers' Python glue between launches is serialised. Nothing is spawned, Warp is imported
  and the kernels loaded once, and results need no pickling.
- ``processes``: a pool of spawned worker processes (``spawn``, never ``fork``: Warp holds
  native state that does not survive a fork), for solvers whose Python part dominates or
  where a crashing shard must not take the driver down (it is reported as a failed shard).

With ``scheduler=ADDRESS`` the same shard function runs on a Dask distributed cluster. In every
mode the workers only compute: the driver writes each finished shard atomically as it
arrives, so the folder always holds complete shards, a failing shard is recorded without
losing the others, and an interrupt (Ctrl-C, a kill) loses nothing already written.

Fault injection for tests (environment variable ``SOFTARM_STUDY_FAULT``, comma-separated):
    ``fail=3`` makes shard 3 raise, ``sleep=0.2`` makes every shard sleep 0.2 s first.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import time
from typing import Callable

import numpy as np

from .core import Shard, Study
from .store import ShardStore

FAULT_ENV = "SOFTARM_STUDY_FAULT"
EXECUTORS = ("threads", "processes")
_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclasses.dataclass(frozen=True)
class ShardTask:
    """Everything a worker needs to solve one shard (picklable, no open handles)."""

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


def run_shard(task: ShardTask) -> tuple[dict[str, np.ndarray], float, tuple | None]:
    """Solve one shard; returns its output arrays, the seconds spent in the solver, and the
    shard's dataset.csv text (:func:`studies.store.shard_csv_text`: the output columns' header
    and one line per row, formatted here so that the driver only places them)."""
    from .solvers import get_solver
    from .store import shard_csv_text

    fault = _parse_fault(task.fault)
    if fault["sleep"]:
        time.sleep(fault["sleep"])
    if task.index in fault["fail"]:
        raise RuntimeError(f"injected failure in shard {task.index} ({FAULT_ENV})")
    _quiet_warp()
    start = time.perf_counter()
    arrays = get_solver(task.solver).solve(list(task.rows), seed=task.seed, device=task.device)
    seconds = time.perf_counter() - start
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    return arrays, seconds, shard_csv_text(arrays)


def _worker_init(solver: str | None = None, device: str = "cpu") -> None:
    """Pool workers leave Ctrl-C to the driver (which stops the pool), keep Warp quiet, and warm up.

    The warm-up (the solver's imports and kernel loads, see ``SolverAdapter.warm``) runs while
    the driver is still expanding the study and writing instances.csv, so the first shard does
    not pay for it.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if solver is None:
        _quiet_warp()
    else:
        _warm_here(solver, device)


def _ready() -> bool:
    """A no-op task: submitting one per worker makes the pool spawn every worker now."""
    return True


def _quiet_warp() -> None:
    import warp as wp

    wp.config.quiet = True
    wp.init()


@contextlib.contextmanager
def _single_threaded_children():
    """Spawned workers inherit one BLAS/OpenMP thread each: the processes are the parallelism."""
    saved = {k: os.environ.get(k) for k in _THREAD_ENV}
    for k in _THREAD_ENV:
        os.environ.setdefault(k, "1")
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def default_workers() -> int:
    """All cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@dataclasses.dataclass
class RunReport:
    """What one run of a study did.

    Attributes:
        n_shards: shards in the study.
        resumed: shards found finished in the folder and not recomputed.
        computed: shards computed and written by this run.
        failed: shard index -> error message.
        shard_seconds: total seconds the workers spent in the solver (sum over shards).
        executor: ``serial``, ``processes`` or ``dask``; workers: how many.
    """

    n_shards: int
    resumed: list = dataclasses.field(default_factory=list)
    computed: list = dataclasses.field(default_factory=list)
    failed: dict = dataclasses.field(default_factory=dict)
    shard_seconds: float = 0.0
    executor: str = "serial"
    workers: int = 1

    def as_dict(self) -> dict:
        return {"n_shards": self.n_shards, "shards_resumed": len(self.resumed), "shards_computed": len(self.computed),
                "failed_shards": sorted(self.failed), "failures": {str(k): v for k, v in sorted(self.failed.items())},
                "shard_seconds": self.shard_seconds, "executor": self.executor, "workers": self.workers}


def run_study(study: Study, store: ShardStore, *, workers: int | None = None, scheduler: str | None = None,
              device: str = "cpu", progress: bool = True,
              executor: str | None = None) -> tuple[RunReport, list[Shard]]:
    """Compute every unfinished shard of ``study`` into ``store``.

    Args:
        workers: workers (None: all cores on the CPU, 1 on CUDA; 1: this process, serially).
            Ignored with a scheduler.
        executor: ``threads`` (default) or ``processes`` (see the module docstring); used when
            more than one worker runs.
        scheduler: address of a Dask distributed scheduler (``tcp://host:8786``).
        device: Warp device passed to the solver (``cpu``, ``cuda:0``).
        progress: show a tqdm progress bar (stderr).

    Returns:
        The run report and the study's shards.
    """
    from tqdm import tqdm

    # Start (and warm up) the worker processes first: spawning them, importing Warp and loading
    # the kernels then overlaps the driver's expansion of the instances and instances.csv.
    executor = executor or "threads"
    if executor not in EXECUTORS:
        from warp_softarm.errors import InputError

        raise InputError("--executor", executor, f"expected one of {', '.join(EXECUTORS)}")
    store.check()  # a folder holding another study is refused before any process starts
    pool, n_pool = None, 1
    if not scheduler:
        n_pool = (default_workers() if device == "cpu" else 1) if workers is None else int(workers)
        n_pool = max(1, min(n_pool, len(study)))  # the shards are not counted yet: that is the overlap
        if n_pool > 1:
            pool = (_start_threads if executor == "threads" else _start_pool)(n_pool, study.solver, device)
    try:
        return _run_study(study, store, pool, n_pool, scheduler, device, progress, tqdm)
    finally:
        if pool is not None:  # every result is in (or we are interrupted): no need to wait for the exits
            pool.shutdown(wait=False, cancel_futures=True)


def _run_study(study, store, pool, n_pool, scheduler, device, progress, tqdm):
    rows = study.instances()  # expands and validates (InputError before anything is written)
    shards = study.shards()
    fresh = not (store.out_dir / "study.json").exists()  # check() passed: a fresh folder holds no shards
    report = RunReport(n_shards=len(shards))
    todo = []
    for shard in shards:
        (report.resumed if not fresh and store.is_finished(shard) else todo).append(shard)
    report.resumed = [s.index for s in report.resumed]
    fault = os.environ.get(FAULT_ENV, "")
    tasks = [ShardTask(study.solver, s.index, tuple(rows[i] for i in s.instances), study.seed, device, fault)
             for s in todo]
    futures = None
    if pool is not None and tasks and not scheduler:
        # Hand the workers their shards first; study.json and instances.csv are written while they
        # compute (the driver writes every shard itself, after prepare, so the folder stays valid).
        try:
            futures = {pool.submit(getattr(pool, "softarm_run_shard", run_shard), t): t.index for t in tasks}
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
    if hasattr(pool, "wait_warm"):
        # On threads the driver's Python work competes with the warm-up for the GIL: let the
        # workers start on their kernels first, then write study.json / instances.csv meanwhile.
        pool.wait_warm()
    store.prepare()
    by_index = {s.index: s for s in shards}
    bar = tqdm(total=len(shards), initial=len(report.resumed), unit="shard", desc=study.name,
               disable=not progress, dynamic_ncols=True)

    def done(index: int, outcome=None, error: BaseException | None = None) -> None:
        if error is not None:
            report.failed[index] = f"{type(error).__name__}: {error}"
        else:
            arrays, seconds, *text = outcome
            store.write(by_index[index], arrays, text=text[0] if text else None)
            report.computed.append(index)
            report.shard_seconds += seconds
        bar.update(1)

    try:
        if not tasks:
            pass
        elif scheduler:
            report.executor, report.workers = "dask", 0
            report.workers = _run_dask(tasks, scheduler, done)
        else:
            # On CUDA one process drives the device (the batch is the parallelism there).
            n = max(1, min(n_pool, len(tasks)))
            report.workers = n
            if pool is None:
                report.executor = "serial"
                for task in tasks:
                    try:
                        outcome = run_shard(task)
                    except Exception as exc:  # reported, the other shards go on
                        done(task.index, error=exc)
                    else:
                        done(task.index, outcome)
            else:
                report.executor = getattr(pool, "softarm_executor", "processes")
                _collect(pool, futures, done)
    finally:
        bar.close()
    report.computed.sort()
    return report, shards


class _ShardThreads:
    """``n`` worker threads of this process; the first shard of each waits for one warm-up.

    The warm-up (the solver's imports and kernel loads) runs on a worker thread while the
    driver expands the study, once for all threads, so that no two threads load a module.
    """

    softarm_executor = "threads"

    def __init__(self, n: int, solver: str, device: str):
        from concurrent.futures import ThreadPoolExecutor

        self._pool = ThreadPoolExecutor(max_workers=n, thread_name_prefix="softarm-shard")
        self._warm = self._pool.submit(_warm_here, solver, device)

    def wait_warm(self) -> None:
        with contextlib.suppress(Exception):
            self._warm.result()

    def softarm_run_shard(self, task: ShardTask):
        self._warm.result()
        return run_shard(task)

    def submit(self, fn, *args):
        return self._pool.submit(fn, *args)

    def shutdown(self, wait: bool = True, cancel_futures: bool = False) -> None:
        # Running shards cannot be stopped from outside a thread; they end (and are dropped)
        # before the interpreter exits. Queued ones are cancelled.
        self._pool.shutdown(wait=wait, cancel_futures=cancel_futures)


def _warm_here(solver: str, device: str) -> None:
    _quiet_warp()
    from .solvers import get_solver

    warm = get_solver(solver).warm
    if warm is not None:
        try:
            warm(device)
        except Exception:  # pragma: no cover - a failing warm-up shows again in the first shard
            pass


def _start_threads(n: int, solver: str, device: str) -> _ShardThreads:
    return _ShardThreads(n, solver, device)


def _start_pool(n: int, solver: str, device: str):
    """A spawn-context pool of ``n`` workers, every one started and warming up (not waited for)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with _single_threaded_children():
        pool = ProcessPoolExecutor(max_workers=n, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_worker_init, initargs=(solver, device))
        for _ in range(n):  # the pool spawns a worker per submitted task while none is idle
            pool.submit(_ready)
    return pool


def _collect(pool, futures: dict, done: Callable) -> None:
    """Hand each finished shard of ``futures`` (future -> shard index) to ``done`` as it arrives."""
    from concurrent.futures import as_completed
    from concurrent.futures.process import BrokenProcessPool

    try:
        for fut in as_completed(futures):
            try:
                outcome = fut.result()
            except BrokenProcessPool as exc:
                done(futures[fut], error=RuntimeError(f"worker process died: {exc}"))
            except Exception as exc:
                done(futures[fut], error=exc)
            else:
                done(futures[fut], outcome)
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise


def _run_dask(tasks: list[ShardTask], address: str, done: Callable) -> int:
    try:
        from distributed import Client, as_completed
    except ImportError:  # pragma: no cover - a dependency
        from warp_softarm.errors import InputError

        raise InputError("--scheduler", address, "dask[distributed] is not installed") from None
    from warp_softarm.errors import InputError

    try:
        client = Client(address, timeout="10s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise InputError("--scheduler", address, f"cannot connect to the Dask scheduler ({exc})") from None
    try:
        n_workers = len(client.scheduler_info().get("workers", {}))
        futures = {client.submit(run_shard, t, pure=False, key=f"softarm-shard-{t.index:05d}-{time.time_ns()}"):
                   t.index for t in tasks}
        try:
            for fut in as_completed(list(futures)):
                try:
                    outcome = fut.result()
                except Exception as exc:
                    done(futures[fut], error=exc)
                else:
                    done(futures[fut], outcome)
        except BaseException:
            client.cancel(list(futures))
            raise
    finally:
        client.close()
    return n_workers
