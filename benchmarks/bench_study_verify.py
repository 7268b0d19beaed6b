"""Benchmark: the cost of verifying a study store's checksums, against reading the store.

The store is a reachability map's with the paper's four deactivation sets (N = 50, Test 4: 48)
on a G x G grid (default G = 600: 1.13M targets in the disc, 2,212 shards of 512, about 1 GB),
created with the map's own schema (``StudyStore.prepare``) and filled by ``ShardWriter`` (the
workers' writer, checksums included) with random numbers in place of solutions: solving
1.13M targets takes hours on a CPU, and the store's bytes, not their values, set the cost of
both reading and verifying. The page cache is warm (the store was just written; each timing is
the lower of ``--repeat`` runs). Printed per line: the seconds to verify every finished shard
(``studies.integrity.verify_store`` given the attributes and flags that ``open_study`` has
read already, so what verifying adds to an open: read each chunk file, CRC-32, compare), to open the
dataset, flat (``open_study(DIR, flat=True).load()``) and on the map's grid
(``open_study(DIR)``), both of which verify first, and the verification's share of each
(verify / (open - verify)).

    .venv/bin/python benchmarks/bench_study_verify.py              # grid 600
    .venv/bin/python benchmarks/bench_study_verify.py --grid 100   # quicker
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np


def build_store(out: Path, grid: int) -> tuple[int, int, int]:
    from studies.execution import study_schema
    from studies.reachability import reachability_study
    from studies.store import ShardWriter, StudyStore

    study = reachability_study(grid=grid, deactivation_sets="paper")
    shards = study.shards()
    store = StudyStore(out, study)
    schema = study_schema(study, shards)
    store.prepare(shards, schema, {"grid": grid, "region": "disc"})
    writer = ShardWriter(store.path)
    rng = np.random.default_rng(0)
    for shard in shards:
        rows = len(shard.instances)
        arrays = {}
        for name, (dtype, dims) in schema.items():
            shape = (rows, *(n for _, n in dims))
            if dtype == "f8":
                arrays[name] = rng.standard_normal(shape)
            elif dtype == "i8":
                arrays[name] = rng.integers(0, 200, shape)
            else:
                arrays[name] = rng.random(shape) < 0.5
        writer.write(shard.index, arrays)
    size = sum(f.stat().st_size for f in store.path.rglob("*") if f.is_file())
    return len(study), len(shards), size


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--grid", type=int, default=600)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--keep", type=Path, default=None,
                    help="build the store here and keep it (a store already there is timed again)")
    args = ap.parse_args()

    from studies import open_study
    from studies.integrity import verify_store

    out = args.keep or Path(tempfile.mkdtemp(prefix="bench-verify-"))
    try:
        start = time.perf_counter()
        if (out / "study.zarr").exists():  # --keep of an earlier run: time that store again
            ds = open_study(out, flat=True)
            rows, n_shards = ds.sizes["instance"], ds.attrs["n_shards"]
            size = sum(f.stat().st_size for f in (out / "study.zarr").rglob("*") if f.is_file())
            print(f"grid {ds.attrs['grid']} (kept store {out}): {rows:,} rows, {n_shards:,} shards, {size / 1e9:.2f} "
                  f"GB store; load {os.getloadavg()[0]:.1f}")
            args.grid = ds.attrs["grid"]
        else:
            rows, n_shards, size = build_store(out, args.grid)
            print(f"grid {args.grid}: {rows:,} rows, {n_shards:,} shards, {size / 1e9:.2f} GB store, written in "
                  f"{time.perf_counter() - start:.1f} s; load {os.getloadavg()[0]:.1f}")
        from studies.store import _study_attrs, finished_flags

        path = out / "study.zarr"
        meta, flags = _study_attrs(path), finished_flags(path)  # open_study reads both anyway
        verify = best(lambda: verify_store(path, flags, meta=meta), args.repeat)
        flat = best(lambda: open_study(out, flat=True).load(), args.repeat)
        on_grid = best(lambda: open_study(out), args.repeat)
        print("| grid | rows | shards | store | verify | open flat + load | share | open on the grid | share |")
        print("|---|---|---|---|---|---|---|---|---|")
        print(f"| {args.grid} | {rows:,} | {n_shards:,} | {size / 1e9:.2f} GB | {verify:.2f} s | {flat:.2f} s | "
              f"{100 * verify / (flat - verify):.1f}% | {on_grid:.2f} s | {100 * verify / (on_grid - verify):.1f}% |")
        print(f"load after: {os.getloadavg()[0]:.1f}")
    finally:
        if args.keep is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
