"""Studies: expansion, sharding, identical datasets across executors, resume after a kill, failures.

Every study here is tiny (N = 10, a 8 x 8 grid, shards of 8 targets) so that the whole file
runs in well under a minute on two cores; the machinery does not depend on the size.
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

from studies.core import Factor, Product, Study, Zip
from studies.reachability import grid_targets, run_reachability_map
from warp_softarm.cli import main
from warp_softarm.errors import InputError

#: The small map every executor test runs: 2 sets x 52 disc targets, 14 shards.
SMALL = dict(grid=8, nodes=10, deactivation_sets="paper-test1;paper-test2", shard_size=8, n_starts=2)
SMALL_ARGS = ["--grid", "8", "--nodes", "10", "--deactivation-sets", "paper-test1;paper-test2",
              "--shard-size", "8", "--n-starts", "2", "--no-figures", "--no-recording", "--no-progress"]
#: Seconds a shard sleeps in the kill / interrupt tests, so the signal lands mid-study.
SLOW_SHARD = "sleep=0.4"
ROOT = Path(__file__).resolve().parents[1]


def _small(out, **kw):
    return run_reachability_map(out, **{**SMALL, "figures": False, "recording": False, "progress": False, **kw})


def assert_same_dataset(a: dict, b: dict):
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=f"column {k}")


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The small map in this process (workers=1): the dataset the other runs must reproduce."""
    out = tmp_path_factory.mktemp("reference")
    result, data = _small(out, workers=1)
    assert result["execution"]["executor"] == "serial"
    return result, data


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


# -- one dataset whatever runs it ---------------------------------------------------------------
def test_dataset_rows_inputs_and_outputs(reference):
    result, data = reference
    n = result["n_instances"]
    assert n == 2 * len(grid_targets(8))
    assert data["target"].shape == (n, 2) and data["u"].shape == (n, 11)
    for col in ("instance", "deactivation", "cost", "control_cost", "reach_error", "reached", "converged", "tip"):
        assert data[col].shape[0] == n, col
    assert data["finished"].all()
    np.testing.assert_array_equal(data["reached"], data["reach_error"] <= 1e-2)
    assert set(result["sets"]) == {"test1", "test2"}


@pytest.mark.parametrize("executor", ["threads", "processes"])
def test_same_dataset_on_several_workers(reference, tmp_path, executor):
    result, data = _small(tmp_path, workers=2, executor=executor)
    assert result["execution"]["executor"] == executor and result["execution"]["workers"] == 2
    assert_same_dataset(reference[1], data)


def test_worker_processes_from_the_cli_give_the_same_dataset(reference, tmp_path):
    """The CLI starts the workers' fork server before it builds the study; the dataset is the
    in-process one."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "warp_softarm.cli", "study", "reachability-map", *SMALL_ARGS,
                           "--workers", "2", "--executor", "processes", "--out", str(tmp_path)], env=env,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    with np.load(tmp_path / "arrays.npz") as z:
        assert_same_dataset(reference[1], {k: z[k] for k in z.files})


def _worker_facts():
    from studies import execution

    return (os.getppid(), sorted(execution._WARMED), "warp" in sys.modules,
            os.environ.get("CUDA_VISIBLE_DEVICES"), os.environ.get("SOFTARM_WORKER_WARM"))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the fork server is used on Linux")
def test_worker_processes_are_forked_warm_from_the_server_even_where_warp_runs():
    """Warp is initialized in this process (a fork of it would not be safe): the workers come
    from the server, which has imported Warp and warmed up for the solver before forking them."""
    import warp as wp

    from studies.execution import _process_context, _start_pool

    wp.init()
    before = dict(os.environ)
    assert _process_context("reach", "cpu").get_start_method() == "forkserver"
    assert dict(os.environ) == before  # the server's variables were set for its start only
    assert _process_context("reach", "cuda:0").get_start_method() == "spawn"
    pool = _start_pool(2, "reach", "cpu")
    try:
        facts = [pool.submit(_worker_facts).result(timeout=120) for _ in range(4)]
    finally:
        pool.shutdown(wait=True)
    for parent, warmed, warp_loaded, cuda_devices, warm_spec in facts:
        assert parent != os.getpid()  # forked by the server, not by this process
        assert ["reach", "cpu"] in [list(w) for w in warmed] and warp_loaded
        assert cuda_devices == "" and warm_spec is None  # CPU workers; the server's variable is gone


@pytest.mark.parametrize("argv, started", [
    (["reachability-map", "--grid", "4"], [("reach", "cpu")]),
    (["reachability-map", "--workers", "2", "--device", "cpu"], [("reach", "cpu")]),
    (["reachability-map", "--workers", "1"], []),
    (["reachability-map", "--executor", "threads"], []),
    (["reachability-map", "--scheduler", "tcp://x:1"], []),
    (["sweep", "--spec", "s.toml"], []),
    ([], []),
])
def test_the_cli_starts_the_worker_server_early_only_for_a_map_on_worker_processes(monkeypatch, argv, started):
    from studies import worker_server

    from warp_softarm.commands import study as study_command

    calls = []
    monkeypatch.setattr(worker_server, "start_worker_server", lambda solver, device="cpu": calls.append((solver, device)))
    study_command.early_start(argv)
    assert calls == started


def test_processes_are_the_default_executor_and_a_bad_one_is_refused(tmp_path, capsys):
    result, _ = _small(tmp_path / "default", workers=2)
    assert result["execution"]["executor"] == "processes"
    with pytest.raises(InputError, match="--executor"):
        _small(tmp_path / "bad", workers=2, executor="fibres")
    assert main(["study", "reachability-map", *SMALL_ARGS, "--executor", "fibres", "--out", str(tmp_path / "x")]) == 2
    assert "--executor" in capsys.readouterr().err


def test_same_dataset_on_a_local_dask_cluster(reference, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        result, data = _small(tmp_path, scheduler=cluster.scheduler_address)
    assert result["execution"]["executor"] == "dask" and result["execution"]["workers"] == 2
    assert_same_dataset(reference[1], data)


# -- interruption, resume, failures -------------------------------------------------------------
def _spawn_cli(out: Path, fault: str, workers: int = 1, executor: str = "processes"):
    env = {**os.environ, "SOFTARM_STUDY_FAULT": fault, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen([sys.executable, "-m", "warp_softarm.cli", "study", "reachability-map", *SMALL_ARGS,
                             "--workers", str(workers), "--executor", executor, "--out", str(out)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)


def _wait_for_shards(out: Path, proc, count: int, timeout: float = 60.0) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if len(list((out / "shards").glob("shard_*.npz"))) >= count:
            return
        if proc.poll() is not None:
            pytest.fail(f"study ended before {count} shards: {proc.communicate()[1].decode()[-2000:]}")
        time.sleep(0.02)
    pytest.fail("no shards appeared")


def test_killed_study_resumes_recomputing_only_unfinished_shards(reference, tmp_path):
    proc = _spawn_cli(tmp_path, SLOW_SHARD)
    _wait_for_shards(tmp_path, proc, 2)
    os.killpg(proc.pid, signal.SIGKILL)  # no chance to clean up
    proc.wait()
    before = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "shards").glob("shard_*.npz")}
    assert 2 <= len(before) < reference[0]["execution"]["n_shards"]
    assert not (tmp_path / "result.json").exists()

    result, data = _small(tmp_path, workers=1)
    ex = result["execution"]
    assert ex["shards_resumed"] == len(before)
    assert ex["shards_computed"] == ex["n_shards"] - len(before)
    after = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "shards").glob("shard_*.npz")}
    assert all(after[k] == v for k, v in before.items()), "a finished shard was rewritten"
    assert_same_dataset(reference[1], data)


@pytest.mark.parametrize("workers, executor", [(1, "threads"), (2, "threads"), (2, "processes")])
def test_ctrl_c_keeps_finished_shards_and_exits_130(reference, tmp_path, workers, executor):
    proc = _spawn_cli(tmp_path, SLOW_SHARD, workers, executor)
    _wait_for_shards(tmp_path, proc, 1)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()[-2000:]
    kept = len(list((tmp_path / "shards").glob("shard_*.npz")))
    assert kept >= 1
    result, data = _small(tmp_path, workers=1)
    assert result["execution"]["shards_resumed"] == kept
    assert_same_dataset(reference[1], data)


@pytest.mark.parametrize("executor", ["threads", "processes"])
def test_failing_shard_is_reported_and_the_others_kept(reference, tmp_path, monkeypatch, capsys, executor):
    monkeypatch.setenv("SOFTARM_STUDY_FAULT", "fail=1+3")
    code = main(["study", "reachability-map", *SMALL_ARGS, "--workers", "2", "--executor", executor,
                 "--out", str(tmp_path)])
    assert code == 1
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["execution"]["failed_shards"] == [1, 3]
    assert "injected failure" in result["execution"]["failures"]["1"]
    n = result["execution"]["n_shards"]
    assert len(list((tmp_path / "shards").glob("shard_*.npz"))) == n - 2
    with np.load(tmp_path / "arrays.npz") as z:
        assert (~z["finished"]).sum() == 16 and np.isnan(z["cost"][~z["finished"]]).all()

    monkeypatch.delenv("SOFTARM_STUDY_FAULT")
    assert main(["study", "reachability-map", *SMALL_ARGS, "--workers", "1", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["execution"]["shards_computed"] == 2 and result["execution"]["failed_shards"] == []
    with np.load(tmp_path / "arrays.npz") as z:
        assert_same_dataset(reference[1], {k: z[k] for k in z.files})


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


def test_a_different_study_in_the_same_folder_is_refused(tmp_path, capsys):
    assert main(["study", "reachability-map", *SMALL_ARGS, "--workers", "1", "--out", str(tmp_path)]) == 0
    code = main(["study", "reachability-map", *SMALL_ARGS, "--tau", "1e-3", "--workers", "1", "--out", str(tmp_path)])
    assert code == 2
    err = capsys.readouterr().err
    assert "--out" in err and "different study" in err


def test_sweep_from_a_spec_file(tmp_path, capsys):
    spec = {"name": "controls", "solver": "equilibrium", "shard_size": 4, "fixed": {"nodes": 12},
            "factors": {"product": [{"factor": "deactivation", "values": ["paper-test1", "0.35:0.65"]},
                                    {"zip": [{"factor": "control", "values": [0.0, 0.3, "0.6*s", "1-s", 0.9]},
                                             {"factor": "target", "values": [[0.3, -0.4]] * 5}]}]}}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(spec))
    out = tmp_path / "out"
    assert main(["study", "sweep", "--spec", str(path), "--workers", "1", "--no-progress", "--out", str(out)]) == 0
    with np.load(out / "arrays.npz") as z:
        assert z["tip"].shape == (10, 2) and z["u"].shape == (10, 13)
        np.testing.assert_allclose(z["tip"][0], [0.0, -1.0], atol=1e-12)  # u = 0: the arm hangs straight
        assert list(z["deactivation"][:5]) == ["paper-test1"] * 5
    header = (out / "dataset.csv").read_text().splitlines()[0].split(",")
    assert {"instance", "control", "target_x", "tip_y", "reach_error"} <= set(header)

    spec["factors"]["product"][0]["factor"] = "bogus"
    path.write_text(json.dumps(spec))
    assert main(["study", "sweep", "--spec", str(path), "--out", str(tmp_path / "bad")]) == 2
    assert "study.factors.bogus" in capsys.readouterr().err


def test_reachability_map_figures_and_recording(tmp_path):
    from warp_softarm.recording import read_recording

    result, data = run_reachability_map(tmp_path, **{**SMALL, "progress": False}, workers=1)
    for name in result["figures"]:
        assert (tmp_path / name).stat().st_size > 5000
    assert "figures/reachability_comparison.png" in result["figures"]
    entities = read_recording(tmp_path / result["recording"])
    for label in ("test1", "test2"):
        assert entities[f"maps/{label}/targets"]["static"]
        assert entities[f"maps/{label}/targets"]["rows"] == 1
        assert f"maps/{label}/reached" in entities


def test_grasp_sweep_over_objects(tmp_path):
    from studies import ShardStore, run_study

    objects = [{"type": "circle", "center": [0.3563, -0.4423], "radius": r} for r in (0.08, 0.1, 0.12)]
    study = Study("objects", "grasp", Factor("object", objects), fixed={"nodes": 16, "n_starts": 2}, shard_size=2)
    store = ShardStore(tmp_path, study)
    report, shards = run_study(study, store, workers=1, progress=False)
    data = store.assemble(shards, set(report.failed))
    assert report.as_dict()["shards_computed"] == 2 and data["finished"].all()
    assert data["object"].dtype.kind == "U" and '"radius": 0.1' in data["object"][1]
    assert np.all(np.isfinite(data["cost"])) and data["min_signed_distance"].shape == (3,)
    with pytest.raises(InputError, match="study.object"):
        Study("bad", "grasp", Factor("object", [{"type": "blob"}])).instances()
    for executor in ("threads", "processes"):  # the grasp kernels from two workers, shards in pieces
        store = ShardStore(tmp_path / executor, study)
        report, shards = run_study(study, store, workers=2, executor=executor, progress=False)
        assert report.executor == executor
        assert_same_dataset(data, store.assemble(shards, set(report.failed)))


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
    with np.load(out / "arrays.npz") as z:
        return code, json.loads((out / "result.json").read_text()), {k: z[k] for k in z.files}


def test_dynamic_sweep_same_in_one_and_two_processes_and_equal_to_direct_simulate(tmp_path):
    from studies.solvers import simulate_instance_inputs
    from warp_softarm.integrator import simulate

    code1, res1, one = _dynamic_sweep(tmp_path, "one", 1)
    code2, res2, two = _dynamic_sweep(tmp_path, "two", 2)
    code3, res3, three = _dynamic_sweep(tmp_path, "three", 2, executor="threads")
    assert code1 == code2 == code3 == 0
    assert res1["execution"]["executor"] == "serial" and res2["execution"]["executor"] == "processes"
    assert res3["execution"]["executor"] == "threads"
    assert_same_dataset(one, two)
    assert_same_dataset(one, three)
    n = 2 * 4 * 2
    assert one["tip_final"].shape == (n, 2) and one["tip_trajectory"].shape == (n, 4, 2)
    assert one["finished"].all() and not one["failed"].any()
    np.testing.assert_allclose(one["tip_t"][0], [0.0, 0.07, 0.13, 0.2])  # frames nearest 4 even samples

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
        np.testing.assert_array_equal(one["tip_final"][i], traj.tip[-1, 0], err_msg=f"row {i}")
        for k in ("int_Jq", "int_Ju", "Jv_final", "total_J"):
            assert one[k][i] == integ[k][0], (i, k)
        assert one["max_constraint_error"][i] == traj.link_error[:, 0].max()
        speed = np.linalg.norm(traj.qdot[-1, 0], axis=-1).max()
        assert one["max_speed_final"][i] == speed and one["settled"][i] == (speed <= 1e-2)
        np.testing.assert_array_equal(one["tip_trajectory"][i, -1], traj.tip[-1, 0])
    # the controls act: a bent arm is not where the straight one hangs, targets only change J_q
    assert np.all(np.abs(one["tip_final"][:, 0]) > 1e-3)
    np.testing.assert_array_equal(one["tip_final"][0], one["tip_final"][1])
    assert one["int_Jq"][0] != one["int_Jq"][1]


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
    assert data["failed"].tolist() == [False, True, False] and data["finished"].all()
    assert "this instance diverged" in data["error"][1] and np.isnan(data["total_J"][1])
    assert np.isfinite(data["total_J"][[0, 2]]).all() and data["error"][0] == ""
    from studies.solvers import simulate_instance_inputs
    from warp_softarm.integrator import simulate

    args = simulate_instance_inputs({**spec["fixed"], "initial_kappa": 0.5})  # the survivors are unchanged
    tau = args.pop("tau")
    assert data["total_J"][2] == simulate(args.pop("params"), args.pop("control"), **args).integrals(tau)["total_J"][0]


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
        assert not (tmp_path / f"bad{j}" / "study.json").exists()  # nothing written for a bad study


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

    from warp_softarm.kernels.factory import kernel_factory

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


# -- the driver's bookkeeping -------------------------------------------------------------------
def test_dataset_csv_joined_per_shard_is_the_csv_formatted_whole(tmp_path):
    """dataset.csv from the rows joined as each shard was written is byte for byte the CSV a
    resumed run (every shard read back, nothing joined) and a from-scratch formatting write."""
    from studies.execution import run_study
    from studies.reachability import reachability_study
    from studies.store import ShardStore, scalar_table, write_dataset_csv

    study = reachability_study(**SMALL)
    store = ShardStore(tmp_path, study)
    report, shards = run_study(study, store, workers=1, progress=False)
    data = store.assemble(shards, set())
    table = {k: v for k, v in data.items() if k not in ("u", "kappa")}
    outputs = scalar_table({k: table[k] for k in list(table)[len(store.input_columns()):]})
    assert store._dataset_csv_bytes(outputs) is not None  # the joined rows are used
    write_dataset_csv(tmp_path / "joined.csv", table, store)

    resumed = ShardStore(tmp_path, study)  # a rerun: every shard finished, read from disk
    data2 = resumed.assemble(shards, set())
    table2 = {k: v for k, v in data2.items() if k not in ("u", "kappa")}
    assert resumed._dataset_csv_bytes(scalar_table(table2)) is None
    write_dataset_csv(tmp_path / "resumed.csv", table2, resumed)
    write_dataset_csv(tmp_path / "whole.csv", table)  # no store: every cell formatted here
    joined = (tmp_path / "joined.csv").read_bytes()
    assert joined == (tmp_path / "resumed.csv").read_bytes() == (tmp_path / "whole.csv").read_bytes()
    assert joined.count(b"\n") == len(study) + 1

    # a failed shard: the blocks of the others are not enough, every row is formatted
    store._text.clear()
    data3 = store.assemble(shards, {shards[1].index})
    table3 = {k: v for k, v in data3.items() if k not in ("u", "kappa")}
    outputs3 = scalar_table({k: table3[k] for k in list(table3)[len(store.input_columns()):]})
    assert store._dataset_csv_bytes(outputs3) is None
    write_dataset_csv(tmp_path / "failed.csv", table3, store)
    lines = (tmp_path / "failed.csv").read_text().splitlines()
    header = lines[0].split(",")
    col = header.index("finished")
    for i in range(len(study)):
        missing = i in set(shards[1].instances.tolist())
        assert lines[i + 1].split(",")[col] == ("false" if missing else "true")
        assert (lines[i + 1] == joined.decode().splitlines()[i + 1]) != missing


def test_the_collector_is_unfrozen_after_a_run_and_a_callers_freeze_kept(tmp_path):
    import gc

    gc.unfreeze()
    _small(tmp_path / "a", workers=1)
    assert gc.get_freeze_count() == 0  # the run froze its rows and unfroze them
    gc.freeze()
    try:
        frozen = gc.get_freeze_count()
        _small(tmp_path / "b", workers=1)
        # left alone: not unfrozen (0), not frozen further (more); frozen objects may be freed
        assert frozen - 100 < gc.get_freeze_count() <= frozen
    finally:
        gc.unfreeze()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="pipe capacity is a Linux setting")
def test_worker_pool_pipes_hold_a_whole_shard_result():
    import fcntl

    from studies.execution import PIPE_BYTES, _start_pool

    pool = _start_pool(2, "reach", "cpu")
    try:
        capacity = fcntl.fcntl(pool._result_queue._reader.fileno(), fcntl.F_GETPIPE_SZ)
        assert capacity >= min(PIPE_BYTES, int(Path("/proc/sys/fs/pipe-max-size").read_text()))
        assert capacity > 64 * 1024
    finally:
        pool.shutdown(wait=True)


def test_json_output_of_a_study_with_worker_processes_is_only_json(tmp_path):
    """stdout of ``--json`` holds the result alone: the workers' Warp start-up messages (LOG_INFO
    on stdout in Warp >= 1.19, where ``config.quiet`` no longer exists) are off."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run([sys.executable, "-m", "warp_softarm.cli", "study", "reachability-map", *SMALL_ARGS,
                           "--workers", "2", "--json", "--out", str(tmp_path)], env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(proc.stdout)
    assert result["execution"]["workers"] == 2 and "Warp" not in proc.stdout
