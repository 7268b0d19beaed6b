"""Studies: expansion, sharding, the labelled store (open_study), the same dataset from every
executor (serial, threads, processes, Dask LocalCluster, a Dask scheduler and workers started as
separate processes), resume after a kill, Ctrl-C, failing shards, bad input.

Every study here is tiny (N = 10, a 8 x 8 grid, shards of 8 targets) so that the whole file
runs in a few minutes on two cores; the machinery does not depend on the size.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import xarray as xr

from studies import open_study
from studies.core import Factor, Product, Study, Zip
from studies.reachability import grid_targets, run_reachability_map
from studies.store import STORE_NAME, export_csv, finished_flags, tidy_table
from warp_softarm.cli import main
from warp_softarm.errors import InputError

#: The small map every executor test runs: 2 sets x 52 disc targets, 14 shards.
SETS = ("paper-test1", "paper-test2")
SMALL = dict(grid=8, nodes=10, deactivation_sets=";".join(SETS), shard_size=8, n_starts=2)
SMALL_ARGS = ["--grid", "8", "--nodes", "10", "--deactivation-sets", ";".join(SETS),
              "--shard-size", "8", "--n-starts", "2", "--no-figures", "--no-recording", "--no-progress"]
#: Seconds a shard sleeps in the kill / interrupt tests, so the signal lands mid-study.
SLOW_SHARD = "sleep=0.4"
ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def _small(out, **kw):
    return run_reachability_map(out, **{**SMALL, "figures": False, "recording": False, "progress": False, **kw})


def assert_same_dataset(a: xr.Dataset, b: xr.Dataset):
    xr.testing.assert_identical(a, b)


def assert_matches_solver(ds: xr.Dataset):
    """Every row of a map equals statics.solve_reach called directly for that set's targets."""
    from warp_softarm.model.presets import get_preset, params_from_preset
    from warp_softarm.statics.reach import solve_reach

    assert ds.sizes["instance"] == len(SETS) * len(grid_targets(8))
    for name in SETS:
        rows = ds.isel(instance=np.flatnonzero(ds.deactivation.values == name))
        targets = np.stack([rows.target_x.values, rows.target_y.values], axis=-1)
        params = params_from_preset(get_preset(name), nodes=10, discretization=ds.attrs["discretization"])
        sol = solve_reach(params, targets, tau=1e-4, n_starts=2, seed=ds.attrs["seed"], tol=1e-6,
                          max_iterations=200)
        for key in ("cost", "control_cost", "distance_cost", "reach_error", "kkt_residual"):
            np.testing.assert_array_equal(rows[key].values, np.asarray(getattr(sol, key)), err_msg=f"{name} {key}")
        np.testing.assert_array_equal(rows.tip_x.values, np.asarray(sol.tip)[:, 0])
        np.testing.assert_array_equal(rows.tip_y.values, np.asarray(sol.tip)[:, 1])
        np.testing.assert_array_equal(rows.u.values, np.asarray(sol.u))
        np.testing.assert_array_equal(rows.kappa.values, np.asarray(sol.kappa))
        np.testing.assert_array_equal(rows.converged.values, np.asarray(sol.converged).astype(bool))
        np.testing.assert_array_equal(rows.reached.values, np.asarray(sol.reach_error) <= 1e-2)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The small map in this process (workers=1): the dataset the other runs must reproduce
    (result, flat dataset, its folder: copy it before changing it)."""
    out = tmp_path_factory.mktemp("reference")
    result, _ = _small(out, workers=1)
    assert result["execution"]["executor"] == "serial"
    return result, open_study(out, flat=True).load(), out


# -- expansion and sharding -------------------------------------------------------------------
def test_product_and_zip_expand_in_order():
    f = Product(Zip(Factor("control", [0.1, 0.2, 0.3]), Factor("target", [[0, -1], [0.1, -0.9], [0.2, -0.8]])),
                Factor("deactivation", ["paper-test1", "0.35:0.65"]))
    rows = f.rows()
    assert len(rows) == len(f) == 6
    assert rows[0] == {"control": 0.1, "target": [0, -1], "deactivation": "paper-test1"}
    assert rows[1]["deactivation"] == "0.35:0.65" and rows[2]["control"] == 0.2  # last factor fastest
    with pytest.raises(InputError, match="study.factors.target"):
        Zip(Factor("control", [0.1, 0.2]), Factor("target", [[0, -1]]))
    with pytest.raises(InputError, match="study.factors.control"):
        Product(Factor("control", [0.1]), Factor("control", [0.2]))


def test_shards_group_by_batch_inputs_and_cover_every_instance():
    targets = grid_targets(6).tolist()
    study = Study("t", "reach", Product(Factor("tau", [1e-4, 1e-3]), Factor("target", targets)),
                  fixed={"nodes": 10}, shard_size=7)
    shards = study.shards()
    ids = np.concatenate([s.instances for s in shards])
    assert sorted(ids.tolist()) == list(range(len(study)))
    rows = study.instances()
    for s in shards:  # one tau per shard: it is a batch-wide solver argument
        assert len({rows[i]["tau"] for i in s.instances}) == 1 and len(s.instances) <= 7
    assert [s.instances.tolist() for s in study.shards()] == [s.instances.tolist() for s in shards]


def test_inputs_hash_changes_with_any_input():
    def make(**kw):
        return Study("t", "reach", Factor("target", [[0.3, -0.4]]), **kw)

    assert make().inputs_hash() == make().inputs_hash()
    assert make().inputs_hash() != make(seed=1).inputs_hash()
    assert make().inputs_hash() != make(fixed={"tau": 1e-3}).inputs_hash()
    assert make().inputs_hash() != make(shard_size=3).inputs_hash()


# -- the labelled dataset ------------------------------------------------------------------------
def test_open_study_is_a_labelled_dataset_equal_to_the_solver(reference):
    result, ds, _ = reference
    n = result["n_instances"]
    assert dict(ds.sizes) == {"instance": n, "s": 11}
    for coord in ("deactivation", "deactivation_label", "target_x", "target_y"):
        assert coord in ds.coords and ds[coord].dims == ("instance",)
    assert ds.u.dims == ds.kappa.dims == ("instance", "s")
    assert set(ds.deactivation_label.values) == {"test1", "test2"}
    for key in ("study", "solver", "seed", "discretization", "package_version", "inputs", "fixed", "provenance",
                "inputs_hash"):
        assert key in ds.attrs, key
    from warp_softarm import __version__
    from warp_softarm.model.params import DEFAULT_DISCRETIZATION

    assert ds.attrs["package_version"] == __version__ and ds.attrs["seed"] == 0
    assert ds.attrs["discretization"] == DEFAULT_DISCRETIZATION and ds.attrs["grid"] == 8
    assert ds.attrs["fixed"]["nodes"] == 10 and ds.attrs["inputs"]["factors"]["product"][0]["factor"] == "deactivation"
    assert_matches_solver(ds)

    table = ds.drop_dims("s").to_dataframe()  # the tidy table: one row per instance
    assert len(table) == n and {"deactivation", "target_x", "cost", "reached", "tip_y"} <= set(table.columns)
    assert set(result["sets"]) == {"test1", "test2"}


def test_a_map_opens_on_its_grid_and_each_point_is_its_target_solved_alone(tmp_path):
    """Issue 25: a grid-24 map (one set, N = 10) opens on (deactivation, y, x[, s]) with NaN
    outside the disc; a point of ds.cost is solve_reach of that target alone (batch of one)."""
    from warp_softarm.model.presets import get_preset, params_from_preset
    from warp_softarm.statics.reach import solve_reach

    grid, name = 24, "paper-test2"
    result, _ = _small(tmp_path, workers=1, grid=grid, deactivation_sets=name, shard_size=512)
    ds = open_study(tmp_path)
    axis = -1.0 + (np.arange(grid) + 0.5) * 2.0 / grid
    assert ds.cost.dims == ("deactivation", "y", "x") and ds.u.dims == ds.kappa.dims == ("deactivation", "y", "x", "s")
    assert dict(ds.sizes) == {"deactivation": 1, "y": grid, "x": grid, "s": 11}
    np.testing.assert_allclose(ds.x.values, axis, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ds.y.values, axis, rtol=0, atol=1e-15)
    np.testing.assert_allclose(ds.s.values, np.arange(11) / 10, rtol=0, atol=1e-15)  # the joints' arclengths
    assert ds.deactivation.values.tolist() == [name] and ds.deactivation_label.dims == ("deactivation",)

    outside = np.hypot(*np.meshgrid(axis, axis)) > 1.0  # (y, x)
    assert outside.sum() == grid * grid - result["n_instances"] > 0
    for key in ("cost", "reach_error", "reached", "converged"):
        missing = np.isnan(ds[key].values[0])
        np.testing.assert_array_equal(missing, outside, err_msg=key)
    assert int(np.isnan(ds.u.values[0]).all(axis=-1).sum()) == outside.sum()
    assert float(ds.reached.mean(["x", "y"]).sel(deactivation=name)) == result["sets"]["test2"]["reached_fraction"]

    flat = open_study(tmp_path, flat=True)  # the flat form: one row per instance
    assert flat.cost.dims == ("instance",) and flat.sizes["instance"] == result["n_instances"]
    np.testing.assert_array_equal(ds.cost.values[0][~outside], flat.cost.values)  # rows are row-major (y, x)

    params = params_from_preset(get_preset(name), nodes=10, discretization=ds.attrs["discretization"])
    for iy, ix in ((3, 12), (12, 21), (20, 5)):
        x, y = ds.x.values[ix], ds.y.values[iy]
        point = ds.sel(deactivation=name, x=x, y=y)
        alone = solve_reach(params, np.array([[x, y]]), tau=1e-4, n_starts=2, seed=ds.attrs["seed"], tol=1e-6,
                            max_iterations=200)
        assert float(point.cost) == alone.cost[0] and float(point.reach_error) == alone.reach_error[0]
        np.testing.assert_array_equal(point.u.values, alone.u[0])
        assert [float(point.tip_x), float(point.tip_y)] == alone.tip[0].tolist()


def test_paper_discretization_is_recorded_in_the_attrs(tmp_path):
    _small(tmp_path, workers=1, deactivation_sets="paper-test1", grid=4, discretization="paper")
    ds = open_study(tmp_path)
    assert ds.attrs["discretization"] == "paper" and ds.attrs["fixed"]["discretization"] == "paper"


def test_csv_export_is_the_tidy_table(reference, tmp_path):
    import pandas as pd

    assert main(["study", "reachability-map", *SMALL_ARGS, "--workers", "1", "--csv", "--out", str(tmp_path)]) == 0
    csv = pd.read_csv(tmp_path / "dataset.csv", index_col="instance")
    table = tidy_table(reference[1])
    assert list(csv.columns[:len(table.columns)]) == list(table.columns)
    np.testing.assert_array_equal(csv["cost"].to_numpy(), table["cost"].to_numpy())
    assert (csv["deactivation"] == table["deactivation"]).all()
    assert csv["finished"].all()
    export_csv(tmp_path, tmp_path / "again.csv")
    assert (tmp_path / "again.csv").read_bytes() == (tmp_path / "dataset.csv").read_bytes()


def test_open_study_bad_input_is_an_input_error(tmp_path):
    import zarr

    with pytest.raises(InputError, match="out_dir.*no such folder"):
        open_study(tmp_path / "missing")
    with pytest.raises(InputError, match="out_dir.*not a study"):
        open_study(tmp_path)  # an empty folder
    zarr.open_group(tmp_path / "other" / STORE_NAME, mode="w", attributes={"title": "not ours"})
    with pytest.raises(InputError, match="out_dir.*not a study"):
        open_study(tmp_path / "other")
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="out_dir"):
        open_study(tmp_path / "file")


# -- one dataset whatever runs it ---------------------------------------------------------------
@pytest.mark.parametrize("executor", ["threads", "processes"])
def test_same_dataset_on_several_workers(reference, tmp_path, executor):
    result, _ = _small(tmp_path, workers=2, executor=executor)
    assert result["execution"]["executor"] == executor and result["execution"]["workers"] == 2
    assert_same_dataset(reference[1], open_study(tmp_path, flat=True))


def test_worker_processes_from_the_cli_give_the_same_dataset_and_only_json_on_stdout(reference, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "warp_softarm.cli", "study", "reachability-map", *SMALL_ARGS,
                           "--workers", "2", "--json", "--out", str(tmp_path)], env=ENV, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout)  # the workers' Warp start-up messages stay off stdout
    assert result["execution"]["executor"] == "processes" and result["execution"]["workers"] == 2
    assert result["files"]["dataset"] == STORE_NAME
    assert_same_dataset(reference[1], open_study(tmp_path, flat=True))


def test_a_bad_executor_is_refused(tmp_path, capsys):
    with pytest.raises(InputError, match="^invalid executor = 'fibres'"):  # the library names its argument
        _small(tmp_path / "bad", workers=2, executor="fibres")
    assert main(["study", "reachability-map", *SMALL_ARGS, "--executor", "fibres", "--out", str(tmp_path / "x")]) == 2
    assert "--executor" in capsys.readouterr().err


def test_same_dataset_on_a_local_dask_cluster(reference, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  host="127.0.0.1") as cluster:
        result, _ = _small(tmp_path, scheduler=cluster.scheduler_address)
    assert result["execution"]["executor"] == "dask" and result["execution"]["workers"] == 2
    assert_same_dataset(reference[1], open_study(tmp_path, flat=True))


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=15)


def test_same_dataset_from_a_dask_scheduler_and_workers_in_their_own_processes(reference, tmp_path):
    """`dask scheduler` and `dask worker` started as commands (127.0.0.1 only), as on a cluster;
    the CLI connects with --scheduler and the workers write the shards into the store."""
    pytest.importorskip("distributed")
    dask = Path(sys.executable).with_name("dask")
    if not dask.exists():
        pytest.skip("no dask command next to this Python")
    info = tmp_path / "scheduler.json"
    logs = [open(tmp_path / f"{name}.log", "w") for name in ("scheduler", "worker")]
    procs = []
    try:
        procs.append(subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0",
                                       "--no-dashboard", "--scheduler-file", str(info)], env=ENV,
                                      stdout=logs[0], stderr=subprocess.STDOUT, cwd=tmp_path))
        deadline = time.time() + 90
        while not (info.exists() and info.stat().st_size) and time.time() < deadline:
            assert procs[0].poll() is None, (tmp_path / "scheduler.log").read_text()[-2000:]
            time.sleep(0.1)
        address = json.loads(info.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        procs.append(subprocess.Popen([str(dask), "worker", address, "--nworkers", "2", "--nthreads", "1",
                                       "--host", "127.0.0.1", "--no-dashboard", "--local-directory",
                                       str(tmp_path / "dask-worker")], env=ENV, stdout=logs[1],
                                      stderr=subprocess.STDOUT, cwd=tmp_path))
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=120)
        out = tmp_path / "map"
        code = main(["study", "reachability-map", *SMALL_ARGS, "--scheduler", address, "--out", str(out)])
        assert code == 0
        result = json.loads((out / "result.json").read_text())
        assert result["execution"]["executor"] == "dask" and result["execution"]["workers"] == 2
        ds = open_study(out, flat=True)
        assert_same_dataset(reference[1], ds)
        assert_matches_solver(ds)
    finally:
        for proc in reversed(procs):
            _stop(proc)
        for log in logs:
            log.close()


# -- interruption, resume, failures -------------------------------------------------------------
#: The CLI with Python's own Ctrl-C handler even when this process ignores SIGINT (as a shell's
#: background job does, and its children inherit): the interrupt tests then test the CLI.
_CLI_WITH_CTRL_C = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
                    "sys.argv[0] = 'softarm'; runpy.run_module('warp_softarm.cli', run_name='__main__')")


def _spawn_cli(out: Path, fault: str, workers: int = 1, executor: str = "processes", log=subprocess.PIPE):
    return subprocess.Popen([sys.executable, "-c", _CLI_WITH_CTRL_C, "study", "reachability-map", *SMALL_ARGS,
                             "--workers", str(workers), "--executor", executor, "--out", str(out)],
                            env={**ENV, "SOFTARM_STUDY_FAULT": fault},
                            stdout=log, stderr=log, start_new_session=True)


def _wait_for_shards(out: Path, proc, count: int, timeout: float = 120.0) -> None:
    deadline = time.time() + timeout
    store = out / STORE_NAME
    while time.time() < deadline:
        if store.exists() and finished_flags(store).sum() >= count:
            return
        if proc.poll() is not None:
            pytest.fail(f"study ended before {count} shards: {(proc.communicate()[1] or b'').decode()[-2000:]}")
        time.sleep(0.05)
    pytest.fail("no shards finished in time")


def _chunk_times(out: Path) -> dict:
    return {p.name: p.stat().st_mtime_ns for p in (out / STORE_NAME / "cost" / "c").iterdir()}


def _processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, state) of every process (``ps``: Linux and macOS)."""
    out = subprocess.run(["ps", "-A", "-o", "pid=,ppid=,stat="], capture_output=True, text=True, check=True).stdout
    return {int(pid): (int(ppid), stat) for pid, ppid, stat in (line.split()[:3] for line in out.splitlines())}


def _children(pid: int) -> list[int]:
    return [p for p, (ppid, stat) in _processes().items() if ppid == pid and not stat.startswith("Z")]


def _assert_no_orphans(pids: list[int], within: float = 10.0) -> None:
    """Every process of ``pids`` ends within ``within`` seconds (zombies count as ended); any
    left are killed, so that a failing test leaves nothing behind."""
    deadline = time.time() + within
    while True:
        table = _processes()
        alive = [p for p in pids if p in table and not table[p][1].startswith("Z")]
        if not alive or time.time() > deadline:
            break
        time.sleep(0.1)
    for p in alive:
        os.kill(p, signal.SIGKILL)
    assert not alive, f"worker processes {alive} outlived their driver by {within} s"


def _kill_driver_mid_run(out: Path, sig: int):
    """A two-worker study, ``sig`` to its driver alone once 2 shards are stored; returns the
    driver (ended) and its child processes (the workers and the resource tracker)."""
    log_path = out.parent / f"{out.name}-driver.log"  # a file: orphans would hold a pipe open
    with open(log_path, "wb") as log:
        proc = _spawn_cli(out, SLOW_SHARD, workers=2, log=log)
    children, commands = [], {}
    try:
        _wait_for_shards(out, proc, 2)
        children = _children(proc.pid)
        commands = dict(line.strip().split(" ", 1) for line in subprocess.run(
            ["ps", "-ww", "-o", "pid=,args=", "-p", ",".join(map(str, children))], capture_output=True, text=True,
            check=True).stdout.splitlines())
        os.kill(proc.pid, sig)
        proc.wait(timeout=60)
    finally:
        _stop(proc)
    # the two workers and multiprocessing's resource tracker: none may outlive the driver
    kinds = [("multiprocessing.resource_tracker" in cmd, "multiprocessing.spawn" in cmd) for cmd in commands.values()]
    assert kinds.count((False, True)) == 2 and kinds.count((True, False)) == 1, commands
    return proc, log_path.read_text(errors="replace"), children


def test_killed_study_resumes_recomputing_only_unfinished_shards(reference, tmp_path):
    _, _, workers = _kill_driver_mid_run(tmp_path, signal.SIGKILL)  # no chance to clean up
    _assert_no_orphans(workers)
    flags = finished_flags(tmp_path / STORE_NAME)
    assert 2 <= flags.sum() < reference[0]["execution"]["n_shards"]
    assert not (tmp_path / "result.json").exists()
    with pytest.raises(InputError, match=rf"{flags.sum()} of {flags.size} shards finished"):
        open_study(tmp_path)
    partial = open_study(tmp_path, allow_incomplete=True, flat=True)
    assert partial.finished.sum() == 8 * flags.sum() and np.isnan(partial.cost.values[~partial.finished.values]).all()
    before = _chunk_times(tmp_path)

    result, _ = _small(tmp_path, workers=1)
    ex = result["execution"]
    assert ex["shards_resumed"] == flags.sum()
    assert ex["shards_computed"] == ex["n_shards"] - flags.sum()
    after = _chunk_times(tmp_path)
    kept = [str(i) for i in np.flatnonzero(flags)]
    assert all(after[k] == before[k] for k in kept), "a finished shard was rewritten"
    ds = open_study(tmp_path, flat=True)
    assert_same_dataset(reference[1], ds)
    assert_matches_solver(ds)


def test_sigterm_stops_the_study_like_ctrl_c_and_leaves_no_worker(reference, tmp_path):
    proc, err, workers = _kill_driver_mid_run(tmp_path, signal.SIGTERM)
    _assert_no_orphans(workers)
    assert proc.returncode == 130 and "interrupted" in err, err[-2000:]
    kept = int(finished_flags(tmp_path / STORE_NAME).sum())
    result, _ = _small(tmp_path, workers=1)
    assert result["execution"]["shards_resumed"] == kept
    assert_same_dataset(reference[1], open_study(tmp_path, flat=True))


@pytest.mark.parametrize("workers, executor", [(1, "processes"), (2, "threads"), (2, "processes")])
def test_ctrl_c_keeps_finished_shards_and_exits_130(reference, tmp_path, workers, executor):
    proc = _spawn_cli(tmp_path, SLOW_SHARD, workers, executor)
    try:
        _wait_for_shards(tmp_path, proc, 1)
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        _stop(proc)
    assert proc.returncode == 130, err.decode()[-2000:]
    assert "interrupted" in err.decode()
    kept = int(finished_flags(tmp_path / STORE_NAME).sum())
    assert kept >= 1
    result, _ = _small(tmp_path, workers=1)
    assert result["execution"]["shards_resumed"] == kept
    assert_same_dataset(reference[1], open_study(tmp_path, flat=True))


@pytest.mark.parametrize("executor", ["threads", "processes"])
def test_failing_shard_is_reported_and_the_others_kept(reference, tmp_path, monkeypatch, executor):
    monkeypatch.setenv("SOFTARM_STUDY_FAULT", "fail=1+3")
    code = main(["study", "reachability-map", *SMALL_ARGS, "--workers", "2", "--executor", executor,
                 "--out", str(tmp_path)])
    assert code == 1
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["execution"]["failed_shards"] == [1, 3]
    assert "injected failure" in result["execution"]["failures"]["1"]
    n = result["execution"]["n_shards"]
    with pytest.raises(InputError, match=f"not finished: {n - 2} of {n} shards finished"):
        open_study(tmp_path)
    partial = open_study(tmp_path, allow_incomplete=True, flat=True)
    assert (~partial.finished.values).sum() == 16 and np.isnan(partial.cost.values[~partial.finished.values]).all()

    monkeypatch.delenv("SOFTARM_STUDY_FAULT")
    assert main(["study", "reachability-map", *SMALL_ARGS, "--workers", "1", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["execution"]["shards_computed"] == 2 and result["execution"]["failed_shards"] == []
    assert_same_dataset(reference[1], open_study(tmp_path, flat=True))


# -- a damaged store: checksums, verification, repair ----------------------------------------------
def _copy_store(reference, dest: Path) -> Path:
    import shutil

    shutil.copytree(reference[2] / STORE_NAME, dest / STORE_NAME)  # copy2: the chunks keep their mtimes
    return dest / STORE_NAME


def _damage(chunk: Path, how: str) -> None:
    if how == "deleted":
        chunk.unlink()
    elif how == "random bytes":
        chunk.write_bytes(np.random.default_rng(0).bytes(100))
    else:  # truncated
        chunk.write_bytes(chunk.read_bytes()[:chunk.stat().st_size // 2])


def _damaged_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("damaged")]


#: The damage a disk, a partial copy or a careless rsync does, to one finished shard's chunk each
#: (shard 7 is the second set's first: u is (slot, s), its chunk c/7/0).
DAMAGE = [("deleted", "cost", 3, "missing"), ("random bytes", "tip_x", 5, "checksum mismatch"),
          ("truncated", "u", 7, "checksum mismatch")]


@pytest.mark.parametrize("how, name, shard, kind", DAMAGE)
def test_a_damaged_chunk_is_named_listed_by_verify_and_its_shard_alone_solved_again(reference, tmp_path, capsys,
                                                                                    how, name, shard, kind):
    from studies.integrity import StudyDamaged

    store = _copy_store(reference, tmp_path)
    _damage(store / name / "c" / str(shard) / ("0" if name == "u" else ""), how)
    with pytest.raises(StudyDamaged, match=rf"shard {shard}: {name} \({kind}\)") as info:
        open_study(tmp_path)
    assert isinstance(info.value, InputError) and info.value.field == "out_dir"
    assert [(d.shard, d.variable, d.kind) for d in info.value.damage] == [(shard, name, kind)]
    with pytest.raises(StudyDamaged, match=rf"shard {shard}: {name}"):
        export_csv(tmp_path, tmp_path / "table.csv")  # every reader verifies
    capsys.readouterr()
    assert main(["study", "verify", "--out", str(tmp_path)]) == 1
    assert _damaged_lines(capsys.readouterr().out) == [f"damaged shard {shard}: {name}: {kind}"]

    ref = reference[1]
    part = open_study(tmp_path, damaged="nan", flat=True)  # the intact rest, the damaged rows NaN
    rows = np.isin(part.instance.values, Study.from_spec(part.attrs["inputs"]).shards()[shard].instances)
    assert part.attrs["damaged"] == [{"shard": shard, "variable": name, "kind": kind}]
    assert part.attrs["damaged_instances"] == part.instance.values[rows].tolist() and rows.sum() == 8
    assert np.isnan(part[name].values[rows]).all()
    np.testing.assert_array_equal(part[name].values[~rows], ref[name].values[~rows])
    for other in ("cost", "tip_x", "u", "reached"):
        if other != name:
            np.testing.assert_array_equal(part[other].values, ref[other].values)

    before = _chunk_times(tmp_path)
    result, _ = _small(tmp_path, workers=1)  # the resume verifies first
    ex = result["execution"]
    assert ex["shards_damaged"] == [shard] and ex["shards_computed"] == 1 and ex["shards_resumed"] == ex["n_shards"] - 1
    assert "1 finished shard damaged" in capsys.readouterr().err
    after = _chunk_times(tmp_path)
    assert all(after[k] == t for k, t in before.items() if k != str(shard)), "an intact shard was rewritten"
    assert_same_dataset(ref, open_study(tmp_path, flat=True))
    assert main(["study", "verify", "--out", str(tmp_path)]) == 0
    assert _damaged_lines(capsys.readouterr().out) == []


def test_a_store_without_checksums_opens_with_a_note_and_verify_repair_adds_them(reference, tmp_path, capsys):
    import warnings

    import zarr

    from studies.integrity import CHECKSUMS, StudyDamaged, UncheckedStore

    store = _copy_store(reference, tmp_path)
    import shutil

    shutil.rmtree(store / CHECKSUMS)  # what a store written before checksums lacks: the array and its entry
    group = zarr.open_group(store, mode="r+")
    meta = dict(group.attrs)["softarm_study"]
    del meta["checksums"]
    group.update_attributes({"softarm_study": meta})

    with pytest.warns(UncheckedStore, match="no checksums"):
        old = open_study(tmp_path, flat=True)
    xr.testing.assert_equal(reference[1], old)  # the data as before; attrs say "checksums: none"
    assert old.attrs["checksums"] == "none"
    _damage(store / "tip_x" / "c" / "5", "random bytes")  # found by decoding; a deleted chunk would not be
    assert main(["study", "verify", "--out", str(tmp_path)]) == 1
    assert _damaged_lines(capsys.readouterr().out) == ["damaged shard 5: tip_x: unreadable"]

    assert main(["study", "verify", "--repair", "--no-progress", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "solved 1 shards again [5]" in out and "checksums added for 14 finished shards" in out
    with warnings.catch_warnings():
        warnings.simplefilter("error", UncheckedStore)
        assert_same_dataset(reference[1], open_study(tmp_path, flat=True))
    (store / "cost" / "c" / "2").unlink()  # upgraded: now a deleted chunk is caught too
    with pytest.raises(StudyDamaged, match=r"shard 2: cost \(missing\)"):
        open_study(tmp_path)


# -- bad inputs: exit 2 naming the field ----------------------------------------------------------
@pytest.mark.parametrize("extra, field", [
    (["--grid", "1"], "--grid"),
    (["--deactivation-sets", "paper-test9"], "--deactivation-sets"),
    (["--deactivation-sets", "0.7:0.2"], "--deactivation-sets"),
    (["--tolerance", "-1"], "--tolerance"),
    (["--tau", "0"], "--tau"),
    (["--workers", "0"], "--workers"),
    (["--nodes", "2"], "--nodes"),
    (["--shard-size", "0"], "--shard-size"),
])
def test_bad_study_inputs_exit_2_naming_the_field(tmp_path, capsys, extra, field):
    code = main(["study", "reachability-map", *SMALL_ARGS, *extra, "--out", str(tmp_path)])
    assert code == 2
    assert field in capsys.readouterr().err
    assert not (tmp_path / STORE_NAME).exists()


@pytest.mark.parametrize("kw, field", [
    ({"grid": 1}, "grid"), ({"deactivation_sets": "0.7:0.2"}, "deactivation_sets"), ({"tolerance": -1}, "tolerance"),
    ({"tau": 0}, "tau"), ({"nodes": 2}, "nodes"), ({"n_starts": 0}, "n_starts"), ({"region": "moon"}, "region"),
])
def test_bad_library_inputs_name_the_argument_not_the_flag(tmp_path, kw, field):
    with pytest.raises(InputError) as info:
        _small(tmp_path, **kw)
    assert info.value.field == field and "--" not in str(info.value)


def test_a_different_study_in_the_same_folder_is_refused(tmp_path, capsys):
    assert main(["study", "reachability-map", *SMALL_ARGS, "--workers", "1", "--out", str(tmp_path)]) == 0
    code = main(["study", "reachability-map", *SMALL_ARGS, "--tau", "1e-3", "--workers", "1", "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert "--out" in err and "different study" in err
    old = tmp_path / "old"
    (old / "shards").mkdir(parents=True)
    assert main(["study", "reachability-map", *SMALL_ARGS, "--workers", "1", "--out", str(old)]) == 2
    assert "older npz layout" in capsys.readouterr().err


def test_sweep_from_a_spec_file(tmp_path, capsys):
    spec = {"name": "controls", "solver": "equilibrium", "shard_size": 4, "fixed": {"nodes": 12},
            "factors": {"product": [{"factor": "deactivation", "values": ["paper-test1", "0.35:0.65"]},
                                    {"zip": [{"factor": "control", "values": [0.0, 0.3, "0.6*s", "1-s", 0.9]},
                                             {"factor": "target", "values": [[0.3, -0.4]] * 5}]}]}}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "out"
    assert main(["study", "sweep", "--spec", str(path), "--workers", "1", "--no-progress", "--csv",
                 "--out", str(out)]) == 0
    ds = open_study(out)
    assert ds.sizes["instance"] == 10 and ds.u.shape == (10, 13) and ds.attrs["solver"] == "equilibrium"
    np.testing.assert_allclose([ds.tip_x[0], ds.tip_y[0]], [0.0, -1.0], atol=1e-12)  # u = 0: hangs straight
    assert list(ds.deactivation.values[:5]) == ["paper-test1"] * 5
    assert list(ds.control.values[:3]) == ["0.0", "0.3", "0.6*s"]  # a mixed factor is text
    header = (out / "dataset.csv").read_text().splitlines()[0].split(",")
    assert {"instance", "control", "target_x", "tip_y", "reach_error"} <= set(header)

    spec["factors"]["product"][0]["factor"] = "bogus"
    path.write_text(json.dumps(spec))
    assert main(["study", "sweep", "--spec", str(path), "--out", str(tmp_path / "bad")]) == 2
    assert "study.factors.bogus" in capsys.readouterr().err


def test_reachability_map_figures_and_recording(tmp_path):
    from warp_softarm.recording import read_recording

    result, _ = run_reachability_map(tmp_path, **{**SMALL, "progress": False}, workers=1)
    for name in result["figures"]:
        assert (tmp_path / name).stat().st_size > 5000
    assert "figures/reachability_comparison.png" in result["figures"]
    entities = read_recording(tmp_path / result["recording"])
    for label in ("test1", "test2"):
        assert entities[f"maps/{label}/targets"]["static"]
        assert entities[f"maps/{label}/targets"]["rows"] == 1
        assert f"maps/{label}/reached" in entities


def test_grasp_sweep_over_objects(tmp_path):
    from studies import StudyStore, run_study

    objects = [{"type": "circle", "center": [0.3563, -0.4423], "radius": r} for r in (0.08, 0.1, 0.12)]
    study = Study("objects", "grasp", Factor("object", objects), fixed={"nodes": 16, "n_starts": 2}, shard_size=2)
    report, _ = run_study(study, StudyStore(tmp_path / "one", study), workers=1, progress=False)
    assert report.as_dict()["shards_computed"] == 2 and not report.failed
    ds = open_study(tmp_path / "one")
    assert ds.object.dtype == object and '"radius": 0.1' in ds.object.values[1]
    assert np.all(np.isfinite(ds.cost)) and ds.min_signed_distance.shape == (3,)
    with pytest.raises(InputError, match="study.object"):
        Study("bad", "grasp", Factor("object", [{"type": "blob"}])).instances()
    for executor in ("threads", "processes"):  # the grasp kernels from two workers
        report, _ = run_study(study, StudyStore(tmp_path / executor, study), workers=2, executor=executor,
                              progress=False)
        assert report.executor == executor
        assert_same_dataset(ds, open_study(tmp_path / executor))


# -- dynamic sweeps (the simulate adapter) --------------------------------------------------------
#: A small dynamic sweep: 2 arms (deactivation x omega scaling) x 3 controls (constant, in s, in t,
#: and a list of N+1 values) x 2 targets, N = 8, T = 0.2; shards of 5 so one batch spans shards.
DYNAMIC_SPEC = {
    "name": "dyn", "solver": "simulate", "shard_size": 5,
    "fixed": {"nodes": 8, "T": 0.2, "dt": 0.01, "tip_samples": 4, "settle_tol": 1e-2},
    "factors": {"product": [
        {"zip": [{"factor": "deactivation", "values": ["paper-test1", "0.35:0.65"]},
                 {"factor": "omega_scale", "values": [1.0, 0.5]}]},
        {"factor": "control", "values": ["0.3", "0.5*s", "0.6*sin(pi*t/0.2)*s", [0.1] * 9]},
        {"factor": "target", "values": [[0.3563, -0.4423], [0.5, -0.3]]},
    ]},
}


def _dynamic_sweep(tmp_path, name, workers, spec=DYNAMIC_SPEC, executor="processes"):
    path = tmp_path / f"{name}.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / name
    code = main(["study", "sweep", "--spec", str(path), "--workers", str(workers), "--executor", executor,
                 "--no-progress", "--out", str(out)])
    return code, json.loads((out / "result.json").read_text()), open_study(out, allow_incomplete=True).load()


def test_dynamic_sweep_same_in_one_and_two_processes_and_equal_to_direct_simulate(tmp_path):
    from studies.solvers import simulate_instance_inputs
    from warp_softarm.dynamics.integrator import simulate

    code1, res1, one = _dynamic_sweep(tmp_path, "one", 1)
    code2, res2, two = _dynamic_sweep(tmp_path, "two", 2)
    code3, res3, three = _dynamic_sweep(tmp_path, "three", 2, executor="threads")
    assert code1 == code2 == code3 == 0
    assert res1["execution"]["executor"] == "serial" and res2["execution"]["executor"] == "processes"
    assert res3["execution"]["executor"] == "threads"
    assert_same_dataset(one, two)
    assert_same_dataset(one, three)
    n = 2 * 4 * 2
    assert one.tip_final_x.shape == (n,) and one.tip_trajectory_x.dims == ("instance", "sample")
    assert one.tip_trajectory_y.shape == (n, 4)
    assert one.finished.all() and not one.failed.any()
    np.testing.assert_allclose(one.tip_t.values[0], [0.0, 0.07, 0.13, 0.2])  # frames nearest 4 even samples

    # every row is the direct simulate call of that instance alone (B = 1): batch independence
    study_rows = [{**DYNAMIC_SPEC["fixed"], "deactivation": d, "omega_scale": w, "control": c, "target": t}
                  for d, w in zip(["paper-test1", "0.35:0.65"], [1.0, 0.5])
                  for c in DYNAMIC_SPEC["factors"]["product"][1]["values"]
                  for t in DYNAMIC_SPEC["factors"]["product"][2]["values"]]
    for i, row in enumerate(study_rows):
        args = simulate_instance_inputs(row)
        tau = args.pop("tau")
        traj = simulate(args.pop("params"), args.pop("control"), **args)
        integ = traj.integrals(tau)
        np.testing.assert_array_equal([one.tip_final_x[i], one.tip_final_y[i]], traj.tip[-1, 0], err_msg=f"row {i}")
        for k in ("int_Jq", "int_Ju", "Jv_final", "total_J"):
            assert one[k].values[i] == integ[k][0], (i, k)
        assert one.max_constraint_error.values[i] == traj.link_error[:, 0].max()
        speed = np.linalg.norm(traj.qdot[-1, 0], axis=-1).max()
        assert one.max_speed_final.values[i] == speed and one.settled.values[i] == (speed <= 1e-2)
        np.testing.assert_array_equal([one.tip_trajectory_x.values[i, -1], one.tip_trajectory_y.values[i, -1]],
                                      traj.tip[-1, 0])
    # the controls act: a bent arm is not where the straight one hangs, targets only change J_q
    assert np.all(np.abs(one.tip_final_x.values) > 1e-3)
    assert one.tip_final_x.values[0] == one.tip_final_x.values[1]
    assert one.int_Jq.values[0] != one.int_Jq.values[1]


def test_dynamic_sweep_reports_a_diverging_instance(tmp_path):
    # an absurdly curled initial shape (kappa = 1e8 s) blows up at the paper model's stable step
    # (the consistent model's stiffer base cell takes a smaller step and survives it); its batch
    # mates do not
    spec = {"name": "div", "solver": "simulate", "shard_size": 8,
            "fixed": {"nodes": 8, "T": 0.05, "dt": 0.01, "control": 0.2, "discretization": "paper"},
            "factors": {"factor": "initial_kappa", "values": [0, "1e8*s", 0.5]}}
    code, result, data = _dynamic_sweep(tmp_path, "div", 1, spec)
    assert code == 1 and "1 of 3 instances failed" in result["failure"]
    assert result["failed_instances"] == [1]
    assert data.failed.values.tolist() == [False, True, False] and data.finished.all()
    assert "this instance diverged" in data.error.values[1] and np.isnan(data.total_J.values[1])
    assert np.isfinite(data.total_J.values[[0, 2]]).all() and data.error.values[0] == ""
    assert data.attrs["discretization"] == "paper"
    from studies.solvers import simulate_instance_inputs
    from warp_softarm.dynamics.integrator import simulate

    args = simulate_instance_inputs({**spec["fixed"], "initial_kappa": 0.5})  # the survivors are unchanged
    tau = args.pop("tau")
    assert data.total_J.values[2] == simulate(args.pop("params"), args.pop("control"), **args).integrals(tau)["total_J"][0]


def test_dynamic_sweep_bad_inputs_exit_2(tmp_path, capsys):
    for j, (bad, field) in enumerate((({"control": "import os"}, "study.control"), ({"T": 0.25, "dt": 0.1}, "study.dt"),
                       ({"precision": "float16"}, "study.precision"), ({"beta_scale": -1}, "study.beta_scale"))):
        spec = {"name": "bad", "solver": "simulate", "fixed": {"nodes": 8, "T": 0.1, "dt": 0.01, **bad},
                "factors": {"factor": "target", "values": [[0.3, -0.4]]}}
        if "control" not in bad:
            spec["fixed"]["control"] = 0.1
        path = tmp_path / "bad.json"
        path.write_text(json.dumps(spec))
        assert main(["study", "sweep", "--spec", str(path), "--out", str(tmp_path / f"bad{j}")]) == 2, bad
        assert field in capsys.readouterr().err
        assert not (tmp_path / f"bad{j}" / STORE_NAME).exists()  # nothing written for a bad study


def test_dynamic_example_spec_parses():
    from importlib.resources import files

    from warp_softarm.commands.study import load_spec

    spec = load_spec(Path(str(files("warp_softarm") / "examples" / "dynamic_sweep.toml")))
    study = Study.from_spec(spec)
    assert study.solver == "simulate" and len(study) == 32 and len(study.shards()) == 4


def test_kernel_factories_build_each_specialization_once_across_threads():
    """Threads that miss a factory's cache together get the same build (the thread executor's
    dynamic sweeps launch the rollout kernels of warp_softarm.kernels from several threads; two
    builds of one specialization made Warp refuse a launch: kernel and struct of different builds)."""
    import threading

    from warp_softarm.physics.factory import kernel_factory

    builds = []

    @kernel_factory
    def slow_factory(precision):
        time.sleep(0.05)  # long enough for every thread to miss the cache without the lock
        builds.append(precision)
        return object()

    barrier, got = threading.Barrier(4), []

    def call():
        barrier.wait()
        got.append(slow_factory("float32"))

    threads = [threading.Thread(target=call) for _ in range(4)]
    [t.start() for t in threads]
    [t.join() for t in threads]
    assert builds == ["float32"] and len(got) == 4 and all(g is got[0] for g in got)
