"""``softarm study NAME``: batched parameter studies (docs/conventions.md section 4).

Studies:
    reachability-map   static optimal reach over a grid of targets x deactivation sets
    sweep              any study given as a JSON or TOML file (factors, fixed inputs, solver:
                       reach, grasp, equilibrium or simulate, the batched dynamics;
                       example: warp_softarm/examples/dynamic_sweep.toml)
    verify             check a study's store against its checksums (exit 0 intact, 1 damaged);
                       --repair solves the damaged shards again (and adds checksums to an
                       older store)

Every study shards its instances across workers (default: a worker process per core,
``--executor threads`` for threads of this process), or a Dask cluster (``--scheduler``);
the workers write each shard into the study's Zarr store, ``DIR/study.zarr`` (read it with
``studies.open_study(DIR)``, an xarray Dataset; ``--csv`` also exports dataset.csv).
Rerunning with the same ``--out`` resumes (only unfinished shards are computed; a different
study in that folder is refused with exit 2); failed shards are listed in result.json
(exit 1) and the others kept. A resume first verifies the finished shards' checksums and
solves damaged ones again (studies.integrity). Ctrl-C or SIGTERM stops a run (exit 130), keeping every
finished shard; the worker processes exit with the driver, even when it is SIGKILLed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import threading
from pathlib import Path

from warp_softarm.errors import InputError, flag_names

#: The library arguments (studies.*) that this command sets from a flag of the same name: errors
#: raised under them are re-raised naming the flag (``grid`` -> ``--grid``).
FLAGS = ("grid", "nodes", "deactivation_sets", "tau", "tolerance", "n_starts", "region", "seed", "shard_size",
         "workers", "executor", "scheduler", "device", "discretization")


def _common(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("execution")
    g.add_argument("--workers", type=int, default=None, help="workers (default: all cores; 1: this process, serially)")
    g.add_argument("--executor", default="processes", metavar="{processes,threads}",
                   help="how the workers run: worker processes, or threads of this process (Warp CPU kernels "
                        "release the GIL; the solvers' Python glue shares it)")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the shards on a Dask distributed scheduler (e.g. tcp://host:8786)")
    g.add_argument("--shard-size", type=int, default=None, help="instances per solver call (default: the study's)")
    g.add_argument("--seed", type=int, default=0, help="seed of the solvers' random starts")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.add_argument("--csv", action="store_true",
                   help="also export the tidy table (one row per instance, scalar columns) as DIR/dataset.csv")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from warp_softarm.cli import _Parser, model_parser, shared_parser

    sub = parser.add_subparsers(dest="study_name", metavar="NAME", parser_class=_Parser)
    shared = shared_parser()
    model = model_parser()
    fmt = argparse.ArgumentDefaultsHelpFormatter
    p = sub.add_parser("reachability-map", parents=[shared, model], formatter_class=fmt,
                       help="optimal reach over a grid of targets x deactivation sets",
                       description="Static optimal reach (paper eq. js) for every target of a grid covering the "
                                   "reachable disc, for each deactivation set: cost, control energy, reach error, "
                                   "reached within --tolerance; heat maps and a comparison figure.")
    p.add_argument("--grid", type=int, default=100, help="cells per axis over [-1, 1]")
    p.add_argument("--nodes", type=int, default=None,
                   help="N for every set (default: each preset's own: 50, and 48 for paper-test4)")
    p.add_argument("--deactivation-sets", default="paper",
                   help="'paper' (Tests 1-4) or ';'-separated preset names / sets like '0.35:0.65,0.8'")
    p.add_argument("--tau", type=float, default=1e-4, help="target penalty of the reach cost")
    p.add_argument("--tolerance", type=float, default=1e-2, help="reached when |q(1) - q*| <= this (arm length 1)")
    p.add_argument("--n-starts", type=int, default=4, help="solver starts per target")
    p.add_argument("--region", choices=("disc", "square"), default="disc",
                   help="targets inside the unit disc only, or the whole square")
    _common(p)
    p.set_defaults(_study=_reachability_map)

    p = sub.add_parser("sweep", parents=[shared, model], formatter_class=fmt, help="a study from a JSON/TOML file",
                       description="Run the study described by --spec: {name, solver, factors, fixed, shard_size, "
                                   "seed}; factors are {factor, values} or {product|zip: [...]}; solver reach, grasp, "
                                   "equilibrium or simulate (docs/studies.md; example: "
                                   "warp_softarm/examples/dynamic_sweep.toml).")
    p.add_argument("--spec", type=Path, required=True, help="study file (.json or .toml)")
    _common(p)
    p.set_defaults(_study=_sweep)

    p = sub.add_parser("verify", parents=[shared], formatter_class=fmt,
                       help="check a study's store (--out) against its checksums; --repair re-solves damage",
                       description="Verify every finished shard of the study in --out against its checksums and list "
                                   "each damaged shard with its variables and the kind of damage (missing, checksum "
                                   "mismatch; a store written before checksums: unreadable chunks). Exit 0 intact, 1 "
                                   "damaged. --repair solves the damaged (and unfinished) shards again, as a resume "
                                   "does, and adds checksums to an older store.")
    p.add_argument("--repair", action="store_true", help="solve the damaged shards again (and add missing checksums)")
    g = p.add_argument_group("execution (--repair)")
    g.add_argument("--workers", type=int, default=1, help="workers for the repair (1: this process)")
    g.add_argument("--executor", default="processes", metavar="{processes,threads}", help="as for a study")
    g.add_argument("--scheduler", default=None, metavar="ADDRESS", help="as for a study")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(_study=_verify, shard_size=None, seed=0)


def run(args, timer):
    study = getattr(args, "_study", None)
    if study is None:
        raise InputError("NAME", None, "name a study: reachability-map, sweep or verify")
    _check_execution(args)
    if study is _verify:  # its StudyDamaged exits 1; its only path is --out already
        with _sigterm_stops_the_run():
            return study(args, timer)
    with flag_names(*FLAGS, out_dir="--out"), _sigterm_stops_the_run():
        return study(args, timer)


@contextlib.contextmanager
def _sigterm_stops_the_run():
    """SIGTERM (a scheduler's job kill, ``kill PID``) stops the study as Ctrl-C does: queued
    shards are dropped, running ones finish and are stored, the workers exit, exit 130."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise KeyboardInterrupt("SIGTERM")

    previous = signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _check_execution(args) -> None:
    if args.workers is not None and args.workers < 1:
        raise InputError("--workers", args.workers, "expected an integer >= 1")
    if args.executor not in ("threads", "processes"):
        raise InputError("--executor", args.executor, "expected threads or processes")
    if args.shard_size is not None and args.shard_size < 1:
        raise InputError("--shard-size", args.shard_size, "expected an integer >= 1")
    if args.seed < 0:
        raise InputError("--seed", args.seed, "expected an integer >= 0")
    if args.scheduler is not None and not args.scheduler.strip():
        raise InputError("--scheduler", args.scheduler, "expected an address such as tcp://host:8786")


def _reachability_map(args, timer):
    from studies.reachability import DEFAULT_SHARD_SIZE, run_reachability_map

    with timer:
        result, data = run_reachability_map(
            args.out, grid=args.grid, nodes=args.nodes, deactivation_sets=args.deactivation_sets, tau=args.tau,
            tolerance=args.tolerance, n_starts=args.n_starts, seed=args.seed, region=args.region,
            shard_size=args.shard_size or DEFAULT_SHARD_SIZE, workers=args.workers, executor=args.executor,
            scheduler=args.scheduler,
            device=args.device, progress=not args.no_progress, figures=not args.no_figures,
            recording=not args.no_recording, csv=args.csv, discretization=args.discretization)
    return result, None  # the results are in DIR/study.zarr; main writes result.json


def load_spec(path: Path) -> dict:
    """A study file: JSON, or TOML (``.toml``)."""
    if not path.is_file():
        raise InputError("--spec", str(path), "no such file")
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            try:
                import tomllib
            except ModuleNotFoundError:  # Python 3.10
                import tomli as tomllib
            return tomllib.loads(text)
        return json.loads(text)
    except ValueError as exc:
        raise InputError("--spec", str(path), f"cannot parse: {exc}") from None


def _sweep(args, timer):
    from studies.core import Study
    from studies.execution import run_study
    from studies.store import StudyStore, export_csv, read_columns

    spec = load_spec(args.spec)
    if args.shard_size is not None:
        spec["shard_size"] = args.shard_size
    if args.seed:
        spec["seed"] = args.seed
    if args.discretization is not None:
        if not isinstance(spec.get("fixed", {}), dict):
            raise InputError("fixed", spec.get("fixed"), "expected a table of inputs")
        spec.setdefault("fixed", {})["discretization"] = args.discretization
    study = Study.from_spec(spec)
    store = StudyStore(args.out, study)
    with timer:
        report, shards = run_study(study, store, workers=args.workers, executor=args.executor,
                                   scheduler=args.scheduler, device=args.device,
                                   progress=not args.no_progress)
    if args.csv:
        export_csv(args.out, Path(args.out) / "dataset.csv")
    from warp_softarm.model.params import DEFAULT_DISCRETIZATION

    discretization = ("per instance" if "discretization" in study.factors.names
                      else study.fixed.get("discretization", DEFAULT_DISCRETIZATION))
    result = {"study": study.name, "solver": study.solver, "discretization": discretization,
              "inputs": study.spec(), "inputs_hash": store.inputs_hash,
              "n_instances": len(study), "execution": report.as_dict(), "compute_seconds": report.shard_seconds,
              "files": {"dataset": "study.zarr", "table": "dataset.csv" if args.csv else None}}
    failures = []
    if report.failed:
        failures.append(f"{len(report.failed)} of {report.n_shards} shards failed: {sorted(report.failed)}; "
                        "the others are kept, rerun with the same --out to retry")
    if store.has_output("failed"):  # solvers that report instances (simulate: a diverging arm) rather than shards
        import numpy as np

        data = read_columns(args.out, ["failed", "error"])
        bad = np.flatnonzero(data["failed"] & data["finished"])
        result["failed_instances"] = bad.tolist()
        if bad.size:
            failures.append(f"{bad.size} of {len(study)} instances failed (variables failed / error; their outputs "
                            f"are NaN), first: instance {bad[0]}: {data['error'][bad[0]]}")
    if failures:
        result["failure"] = "; ".join(failures)
    return result, None


def _verify(args, timer):
    """``softarm study verify --out DIR [--repair]``: the report on stdout, exit 1 when damaged."""
    from studies.core import Study
    from studies.execution import run_study
    from studies.integrity import StudyDamaged, unflag, upgrade, verify_store
    from studies.store import StudyStore, _check_dir, finished_flags

    path = _check_dir(args.out, "--out")

    def check(label):
        flags = finished_flags(path)
        found = verify_store(path, flags, deep=True)
        kind = "checksums (crc32)" if found.checksummed else "no checksums: chunks decoded; a deleted chunk is not seen"
        print(f"softarm study verify: {path}{label}: {flags.size} shards, {int(flags.sum())} finished, "
              f"{found.checked} checked ({kind})")
        for d in sorted(found.damage, key=lambda d: (d.shard is None, d.shard or 0, d.variable)):
            where = "coordinate" if d.shard is None else f"shard {d.shard}"
            print(f"damaged {where}: {d.variable}: {d.kind}")
        return flags, found

    flags, found = check("")
    if args.repair and (found.damage or not found.checksummed or not flags.all()):
        if any(d.shard is None for d in found.damage):
            raise StudyDamaged(path.parent, [d for d in found.damage if d.shard is None])  # not a shard's: no repair
        import zarr

        meta = dict(dict(zarr.open_group(path, mode="r").attrs)["softarm_study"])
        study = Study.from_spec(meta["inputs"])
        if study.inputs_hash() != meta["inputs_hash"]:  # pragma: no cover - a spec the package reads differently
            raise InputError("--out", str(args.out), "its study spec no longer gives the stored inputs hash; "
                                                      "rerun the study's own command to repair it")
        if not found.checksummed and found.shards:
            unflag(path, found.shards)  # unreadable chunks: solved again below
        with timer:
            report, _ = run_study(study, StudyStore(path.parent, study), workers=args.workers, executor=args.executor,
                                  scheduler=args.scheduler, device=args.device, progress=not args.no_progress)
        if report.failed:
            raise StudyDamaged(path.parent, found.damage)
        solved = sorted(set(report.computed))
        added = upgrade(path) if not found.checksummed else 0
        print(f"softarm study verify: repaired: solved {len(solved)} shards again {solved}"
              + (f"; checksums added for {added} finished shards" if added else ""))
        flags, found = check(" after the repair")
    if found.damage:
        raise StudyDamaged(path.parent, found.damage)
    if not found.checksummed:
        print(f"softarm study verify: no checksums yet; `softarm study verify --repair --out {args.out}` adds them")
    print(f"softarm study verify: intact{'' if flags.all() else f' ({int((~flags).sum())} shards not finished)'}")
    return None
