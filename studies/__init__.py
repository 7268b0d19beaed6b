"""Parameter studies composed from warp_softarm's solvers; no physics lives here.

    from studies import Factor, Product, Study, StudyStore, run_study, open_study
    study = Study("tau-sweep", "reach",
                  Product(Factor("tau", [1e-4, 1e-3]), Factor("target", [[0.3, -0.4], [0.5, -0.2]])),
                  fixed={"nodes": 50, "deactivation": "paper-test2"}, shard_size=256, seed=0)
    report, shards = run_study(study, StudyStore("out/tau-sweep", study))  # all cores; scheduler="tcp://..."
    ds = open_study("out/tau-sweep")          # xarray.Dataset: factors as coordinates, outputs as variables
    table = ds.drop_dims("s").to_dataframe()  # the tidy table, one row per instance
    ds = open_study("out/map")                # a reachability map: on (deactivation, y, x), NaN outside the disc

Modules: core (factors, studies, shards, inputs hash), solvers (reach, grasp, equilibrium, simulate
adapters and their output schemas), store (the Zarr store, resume, open_study, CSV export),
integrity (the store's checksums: StudyDamaged, verify_store), grid (a study's dataset on its
grid layout), execution (serial, threads, processes, Dask), reachability (the reachability-map
study, its figures and recording). See docs/studies.md.
"""

from .core import Factor, Product, Shard, Study, Zip
from .execution import RunReport, run_study
from .integrity import StudyDamaged, verify_store
from .store import StudyStore, export_csv, open_study, read_columns

__all__ = ["Factor", "Product", "Shard", "Study", "Zip", "RunReport", "run_study", "StudyStore", "export_csv",
           "open_study", "read_columns", "StudyDamaged", "verify_store"]
