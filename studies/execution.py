"""Running a study's shards: in this process, on worker threads or processes, or on Dask.

Warp's CPU backend runs a kernel launch on one thread, so the shards of a study are spread
over workers, one per core by default. Two local executors:

- ``threads``: a thread per core in this process. Warp >= 1.19
  generates reentrant CPU kernels (the thread index is an argument, not a static) and calls
  them through ctypes, which releases the GIL, so shards solve in parallel; only the
  solvers' Python glue between launches is serialised. Nothing is spawned, Warp is imported
  and the kernels loaded once, and results need no pickling.
- ``processes`` (the default): a pool of worker processes: no GIL is shared, so the solvers'
  Python glue runs in parallel too (on the reach map the threads' summed solver time is
  ~10-25 % above one core's, the processes' within the host's noise), and a crashing shard is
  reported as a failed shard instead of taking the driver down. On Linux CPU workers are
  forked from a server process that imported Warp and warmed up the solver beside the
  driver's start-up (:mod:`studies.worker_server`), so each is ready at once; elsewhere (and
  CUDA workers) they are spawned.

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
import sys
import time
from typing import Callable

import numpy as np

from .core import Shard, Study
from .store import ShardStore

FAULT_ENV = "SOFTARM_STUDY_FAULT"
EXECUTORS = ("threads", "processes")
#: sys.setswitchinterval while worker threads run (seconds).
THREAD_SWITCH_INTERVAL = 5e-4
#: A parallel run hands out its last TAIL_SHARDS_PER_WORKER x workers shards in TAIL_PIECES
#: pieces each, so that the workers run out of work together instead of one waiting on the
#: other's last (possibly slowest) shard. The solvers are batch-independent (an instance's
#: result does not depend on the rows solved with it; tested), so a shard solved in pieces is
#: the same bits as solved whole; it is merged and written as one shard.
TAIL_SHARDS_PER_WORKER = 2
TAIL_PIECES = 4


@dataclasses.dataclass(frozen=True)
class ShardTask:
    """Everything a worker needs to solve one shard (picklable, no open handles)."""

    solver: str
    index: int
    rows: tuple
    seed: int
    device: str
    fault: str = ""
    piece: int = 0  # which piece of the shard ``rows`` are (see TAIL_PIECES)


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
    # Warp's and the solver's module objects (~10^5) stay for the worker's life: leaving them
    # out of the collector's full passes saves each worker a ~50 ms pause between two shards.
    import gc

    gc.freeze()


def _ready() -> bool:
    """A no-op task: submitting one per worker makes the pool spawn every worker now."""
    return True


def _quiet_warp() -> None:
    from warp_softarm.runtime import init_warp

    init_warp()


def _single_threaded_children():
    """Spawned workers inherit one BLAS/OpenMP thread each: the processes are the parallelism."""
    from .worker_server import environment, single_thread_env

    return environment(single_thread_env())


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
        executor: ``processes`` (default) or ``threads`` (see the module docstring); used when
            more than one worker runs.
        scheduler: address of a Dask distributed scheduler (``tcp://host:8786``).
        device: Warp device passed to the solver (``cpu``, ``cuda:0``).
        progress: show a tqdm progress bar (stderr).

    Returns:
        The run report and the study's shards.
    """
    if progress:
        from tqdm import tqdm
    else:  # the bar is not shown: tqdm's import (~0.02 s of the driver's start-up) is skipped
        tqdm = _NoProgress

    # Start (and warm up) the workers first: their start-up (the server's Warp import and
    # warm-up, or a spawn) then overlaps the driver's expansion of the instances.
    executor = executor or "processes"
    if executor not in EXECUTORS:
        from warp_softarm.errors import InputError

        raise InputError("--executor", executor, f"expected one of {', '.join(EXECUTORS)}")
    store.check()  # a folder holding another study is refused before any process starts
    pool, n_pool = None, 1
    if not scheduler:
        n_pool = (default_workers() if device == "cpu" else 1) if workers is None else int(workers)
        n_pool = max(1, min(n_pool, len(study)))  # the shards are not counted yet: that is the overlap
        if n_pool > 1:
            pool = (_ShardThreads if executor == "threads" else _start_pool)(n_pool, study.solver, device)
    try:
        with _CollectorPause() as pause_collector:
            return _run_study(study, store, pool, n_pool, scheduler, device, progress, tqdm, pause_collector)
    finally:
        if pool is not None:  # every result is in (or we are interrupted): no need to wait for the exits
            pool.shutdown(wait=False, cancel_futures=True)


class _CollectorPause:
    """Full garbage-collector passes skip the study's rows (gc.freeze once they exist).

    A study's driver holds a row dict per instance; a full collection over 40,000 of them holds
    the GIL for ~50 ms, and the pool's feeder thread waits meanwhile: both workers were seen
    idle together for that long. Objects made later are collected as usual; everything frozen
    is unfrozen when the run ends. Left alone when the caller has frozen objects itself
    (unfreezing would undo theirs).
    """

    def __init__(self):
        import gc

        self._gc = gc
        self._mine = gc.get_freeze_count() == 0
        self._frozen = False

    def __call__(self) -> None:
        if self._mine and not self._frozen:
            self._gc.freeze()
            self._frozen = True

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        if self._frozen:
            self._gc.unfreeze()


def _run_study(study, store, pool, n_pool, scheduler, device, progress, tqdm, pause_collector=lambda: None):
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
    pause_collector()
    futures = None
    if pool is not None and tasks and not scheduler:
        # Hand the workers their shards first; study.json and instances.csv are written while they
        # compute (the driver writes every shard itself, after prepare, so the folder stays valid).
        futures = _Submission(pool, _split_tail(tasks, n_pool))
    if hasattr(pool, "wait_warm"):
        # On threads the driver's Python work competes with the warm-up for the GIL: let the
        # workers start on their kernels first, then write study.json / instances.csv meanwhile.
        pool.wait_warm()
    store.prepare()
    if futures is not None:
        futures = futures.result()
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
                _collect(pool, futures, _PieceMerger(done))
    finally:
        bar.close()
    report.computed.sort()
    return report, shards


class _Submission:
    """Submits ``pieces`` ((task, pieces of its shard) pairs) to ``pool``; ``result()`` gives
    the futures (future -> (index, piece, pieces)).

    While the pool's workers are still being started (a fork server that is importing Warp
    answers only when ready) a submission would wait for them: it is then made on a thread, so
    that the driver writes study.json and instances.csv meanwhile.
    """

    def __init__(self, pool, pieces: list[tuple[ShardTask, int]]):
        self._pool, self._pieces = pool, pieces
        self._futures, self._error, self._thread = None, None, None
        launcher = getattr(pool, "softarm_launcher", None)
        if launcher is not None and launcher.is_alive():
            import threading

            self._thread = threading.Thread(target=self._submit, name="softarm-submit", daemon=True)
            self._thread.start()
        else:
            self._submit()

    def _submit(self) -> None:
        run = getattr(self._pool, "softarm_run_shard", run_shard)
        try:
            self._futures = {self._pool.submit(run, t): (t.index, t.piece, n) for t, n in self._pieces}
        except BaseException as exc:
            self._error = exc

    def result(self) -> dict:
        if self._thread is not None:
            self._thread.join()
        if self._error is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            raise self._error
        return self._futures


class _NoProgress:
    """The part of tqdm's interface a run uses, doing nothing (``progress=False``)."""

    def __init__(self, *args, **kwargs):
        pass

    def update(self, n: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def _split_tail(tasks: list[ShardTask], workers: int) -> list[tuple[ShardTask, int]]:
    """(task, pieces of its shard) in dispatch order: the last shards split (TAIL_PIECES)."""
    out = []
    cut = len(tasks) - TAIL_SHARDS_PER_WORKER * workers
    for k, task in enumerate(tasks):
        n = 1 if k < cut else min(TAIL_PIECES, len(task.rows))
        bounds = np.linspace(0, len(task.rows), n + 1).round().astype(int)
        out += [(dataclasses.replace(task, rows=task.rows[a:b], piece=j), n)
                for j, (a, b) in enumerate(zip(bounds[:-1], bounds[1:]))]
    return out


class _PieceMerger:
    """Collects the pieces of split shards; calls ``done(index, outcome | error=)`` once per shard."""

    def __init__(self, done: Callable):
        self._done = done
        self._parts: dict[int, dict[int, tuple]] = {}
        self._failed: set[int] = set()

    def __call__(self, key, outcome=None, error: BaseException | None = None) -> None:
        index, piece, n = key
        if n == 1:
            return self._done(index, outcome, error=error)
        if index in self._failed:
            return
        if error is not None:
            self._failed.add(index)
            self._parts.pop(index, None)
            return self._done(index, error=error)
        parts = self._parts.setdefault(index, {})
        parts[piece] = outcome
        if len(parts) == n:
            del self._parts[index]
            self._done(index, _merge_pieces([parts[j] for j in range(n)]))


def _merge_pieces(outcomes: list[tuple]) -> tuple:
    """One shard's outcome from its pieces' (arrays, seconds, text), rows in order."""
    from .store import _gather

    arrays = {}
    sizes = [len(next(iter(o[0].values()))) if o[0] else 0 for o in outcomes]
    for key in outcomes[0][0]:
        values = [np.asarray(o[0][key]) for o in outcomes]
        try:
            arrays[key] = np.concatenate(values)
        except ValueError:  # pieces of different widths: widen as the dataset assembly does
            starts = np.cumsum([0] + sizes)
            arrays[key] = _gather([(np.arange(a, a + len(v)), v) for a, v in zip(starts, values)], starts[-1])
    texts = [o[2] if len(o) > 2 else None for o in outcomes]
    text = None
    if all(t is not None and tuple(t[0]) == tuple(texts[0][0]) for t in texts):
        text = (texts[0][0], [line for t in texts for line in t[1]])
    return arrays, sum(o[1] for o in outcomes), text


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
        # A thread back from a kernel waits for the GIL until the holder yields it: at most the
        # switch interval (5 ms by default, long against a shard's ~10 ms of Python glue) while
        # the driver formats files. A shorter interval for the study's duration (restored on
        # shutdown) cut the threads' summed solver time of a 40,000-solve map by ~7 %
        # (docs/studies.md).
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch, THREAD_SWITCH_INTERVAL))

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
        sys.setswitchinterval(self._switch)


#: (solver, device) pairs this process has warmed up (a forked worker inherits its server's).
_WARMED: set = set()


def _warm_here(solver: str, device: str) -> None:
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


def _start_pool(n: int, solver: str, device: str):
    """A pool of ``n`` worker processes, every one started and warming up (not waited for).

    From a fork server the workers are started on a thread (``pool.softarm_launcher``): the
    server answers once it has imported Warp and warmed up, and the driver goes on meanwhile.
    """
    from concurrent.futures import ProcessPoolExecutor

    context = _process_context(solver, device)
    with _single_threaded_children():
        pool = ProcessPoolExecutor(max_workers=n, mp_context=context,
                                   initializer=_worker_init, initargs=(solver, device))
        _widen_pipes(pool)
        if context.get_start_method() == "forkserver":
            import threading

            pool.softarm_launcher = threading.Thread(target=_launch_workers, args=(pool, n),
                                                     name="softarm-launch", daemon=True)
            pool.softarm_launcher.start()
        else:
            _launch_workers(pool, n)
    return pool


def _launch_workers(pool, n: int) -> None:
    """Start the pool's ``n`` workers now (it starts one per submitted task while none is idle)."""
    try:
        for _ in range(n):
            pool.submit(_ready)
    except Exception:  # a pool shut down meanwhile (an interrupt); a broken one shows in the shards
        pass


#: Capacity asked for the pool's pipes (Linux; the default 64 KiB is less than one shard's
#: result, ~0.5 MB on the reach map). The default /proc/sys/fs/pipe-max-size allows 1 MiB.
PIPE_BYTES = 1 << 20


def _widen_pipes(pool) -> None:
    """Let a worker write a whole result into the pipe and go on to its next shard.

    With a 64 KiB pipe a worker's result (pickled, ~0.5 MB) goes across in eight chunks, each
    waiting for the driver's reader thread, which waits for the GIL whenever the driver's main
    thread writes a shard (up to the 5 ms switch interval per chunk). A wider pipe takes the
    result at once. Best effort: the pool's queues are private attributes, and other systems
    or a smaller pipe-max-size keep the default.
    """
    try:
        import fcntl

        for queue in (pool._result_queue, pool._call_queue):
            for end in ("_reader", "_writer"):
                conn = getattr(queue, end, None)
                if conn is not None:
                    fcntl.fcntl(conn.fileno(), fcntl.F_SETPIPE_SZ, PIPE_BYTES)
                    break  # one end sizes the pipe
    except Exception:  # pragma: no cover - not Linux, or a limit: the default capacity
        pass


def _process_context(solver: str, device: str):
    """Where the worker processes come from.

    ``forkserver`` on Linux for CPU workers: multiprocessing's fork server, a fresh interpreter
    started by :func:`studies.worker_server.start_worker_server` (the CLI starts it before it
    builds the study, at the latest it starts here) that imports Warp and warms up for
    ``solver`` once, beside the driver, and forks every worker from there: a worker is ready in
    ~10 ms instead of importing Warp (~0.25 s) and loading the kernels itself. The server is a
    process of its own, so a Warp runtime or other threads in the driver (pytest, a notebook,
    ``softarm paper``) do not stand in the way (a fork of the driver itself would not be safe
    then: Warp's runtime does not survive a fork).
    ``spawn`` otherwise (another system, CUDA workers: each initializes its own runtime).
    """
    import multiprocessing

    from .worker_server import start_worker_server

    try:
        if start_worker_server(solver, device):
            return multiprocessing.get_context("forkserver")
    except OSError:  # no server (no socket in the temporary folder, a process limit): spawned workers
        pass
    return multiprocessing.get_context("spawn")


def _collect(pool, futures: dict, done: Callable) -> None:
    """Hand each finished task of ``futures`` (future -> its key) to ``done`` as it arrives."""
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
