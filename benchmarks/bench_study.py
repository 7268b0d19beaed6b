"""Benchmark: a reachability map on one core, on all cores, and on a local Dask cluster.

Default: a 100 x 100 target grid over the whole square [-1, 1]^2 (``--region square``: 10,000
targets, so 40,000 solves with the paper's four deactivation sets) at N = 50 (Test 4: 48, its
preset). Each run is a fresh ``softarm study reachability-map`` process into a fresh folder,
so the wall time includes interpreter start-up, Warp initialization, spawning the workers and
writing the study's Zarr store (the kernel cache is warm: a first run compiles once). The Dask
run connects to a LocalCluster of two worker processes started beforehand; its start-up is
reported separately. The machine's load (``os.getloadavg``) is printed before and after:
quote it with the numbers.

    .venv/bin/python benchmarks/bench_study.py                 # the 40,000-solve map
    .venv/bin/python benchmarks/bench_study.py --grid 300 --region disc --repeat 1 --no-dask --no-threads
                                                               # ~280,000 solves
    .venv/bin/python benchmarks/bench_study.py --grid 40       # quicker
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def run_cli(out: Path, args: argparse.Namespace, extra: list[str]) -> tuple[float, dict]:
    cmd = [sys.executable, "-m", "warp_softarm.cli", "study", "reachability-map", "--grid", str(args.grid),
           "--region", args.region, "--no-figures", "--no-recording", "--no-progress", "--out", str(out), *extra]
    if args.nodes:
        cmd += ["--nodes", str(args.nodes)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    start = time.perf_counter()
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        sys.exit(f"failed ({proc.returncode}): {' '.join(cmd)}\n{proc.stderr[-3000:]}")
    return wall, json.loads((out / "result.json").read_text())


def main() -> None:
    from studies.execution import default_workers

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grid", type=int, default=100)
    ap.add_argument("--nodes", type=int, default=None, help="N for every set (default: the presets' 50 / 48)")
    ap.add_argument("--region", choices=("square", "disc"), default="square")
    ap.add_argument("--workers", type=int, default=default_workers(), help="'all cores' (default: this machine's)")
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument("--no-threads", action="store_true", help="skip the worker-threads configuration")
    ap.add_argument("--repeat", type=int, default=3, help="rounds (each runs every configuration once)")
    args = ap.parse_args()

    configs = [("1 core (in-process)", ["--workers", "1"]),
               (f"{args.workers} worker threads", ["--workers", str(args.workers), "--executor", "threads"]),
               (f"{args.workers} worker processes", ["--workers", str(args.workers), "--executor", "processes"])]
    if args.no_threads:
        del configs[1]
    runs: dict[str, list] = {label: [] for label, _ in configs}
    load_before = os.getloadavg()[0]
    startup = None
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        run_cli(tmp / "warmup", argparse.Namespace(**{**vars(args), "grid": 4}), ["--workers", "1"])  # kernel cache
        for r in range(args.repeat):  # rounds: every configuration once per round, so drifts hit all alike
            for k, (label, extra) in enumerate(configs):
                runs[label].append(run_cli(tmp / f"round{r}-config{k}", args, extra))
        if not args.no_dask:
            from distributed import LocalCluster

            label = "Dask LocalCluster, 2 workers"
            t0 = time.perf_counter()
            with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
                startup = time.perf_counter() - t0
                runs[label] = [run_cli(tmp / f"dask-{r}", args, ["--scheduler", cluster.scheduler_address])
                               for r in range(args.repeat)]

    first = runs[configs[0][0]]
    res0 = first[0][1]
    solves = res0["n_instances"]
    print(f"\nreachability map: grid {args.grid} x {args.grid} ({args.region}), "
          f"{len(res0['inputs']['deactivation_sets'])} deactivation sets, {solves} solves, "
          f"N = {args.nodes or '50 (Test 4: 48)'}, {res0['execution']['n_shards']} shards, "
          f"cpu cores = {default_workers()}, {args.repeat} round(s)\n")
    print(f"| {'run':32s} | {'wall s best':>11s} | {'wall s median':>13s} | {'solver s':>8s} | {'overhead s':>10s} | "
          f"{'solves/s':>8s} | {'speed-up best':>13s} | {'speed-up median':>15s} | {'efficiency':>10s} |")
    print(f"|{'-' * 34}|{'-' * 13}|{'-' * 15}|{'-' * 10}|{'-' * 12}|{'-' * 10}|{'-' * 15}|{'-' * 17}|{'-' * 12}|")
    base_best = min(w for w, _ in first)
    for label, items in runs.items():
        walls = [w for w, _ in items]
        best = min(walls)
        res = items[walls.index(best)][1]
        workers = res["execution"]["workers"] or 1
        overhead = float(np.median([w - r["compute_seconds"] / (r["execution"]["workers"] or 1) for w, r in items]))
        # per-round ratios against the same round's one-core run (the Dask runs: against the median)
        if len(items) == len(first) and label != "Dask LocalCluster, 2 workers":
            ratios = [a[0] / b[0] for a, b in zip(first, items)]
        else:
            ratios = [float(np.median([w for w, _ in first])) / w for w in walls]
        speed = base_best / best
        print(f"| {label:32s} | {best:11.2f} | {np.median(walls):13.2f} | {res['compute_seconds']:8.2f} | "
              f"{overhead:10.2f} | {solves / best:8.0f} | {speed:12.2f}x | {np.median(ratios):14.2f}x | "
              f"{100 * speed / workers:9.0f}% |")
    if len(configs) > 1 and args.repeat > 1:
        print("\nper round: one-core wall s / each configuration's wall s (speed-up)")
        for r in range(args.repeat):
            cells = [f"{first[r][0]:.2f}"] + [f"{runs[label][r][0]:.2f} ({first[r][0] / runs[label][r][0]:.2f}x)"
                                              for label, _ in configs[1:]]
            print(f"  round {r + 1}: " + " | ".join(cells))
        ratios = [first[r][0] / runs[configs[-1][0]][r][0] for r in range(args.repeat)]
        print(f"  {configs[-1][0]}: speed-up quartiles {np.percentile(ratios, 25):.2f} / {np.median(ratios):.2f} / "
              f"{np.percentile(ratios, 75):.2f}x, {sum(x >= 1.7 for x in ratios)} of {len(ratios)} rounds >= 1.7x")
    if startup is not None:
        print(f"\n(Dask cluster start-up, not in the wall time above: {startup:.2f} s)")
    print(f"load average (1 min) before / after: {load_before:.2f} / {os.getloadavg()[0]:.2f} "
          "(anything else running on the machine skews the numbers)")
    print("wall s: the whole command, start-up included; solver s: time inside the solver summed over shards (best\n"
          "run); overhead s: wall - solver s / workers (start-up, expansion, writing, waiting on the last shard), the\n"
          "median over rounds: the serial part, less sensitive than the wall time to the host's varying speed;\n"
          "speed-up median: the median over rounds of (that round's one-core wall) / (this run's wall).")


if __name__ == "__main__":
    main()
