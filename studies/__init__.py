"""Parameter studies composed from warp_softarm's solvers; no physics lives here.

    from studies import Factor, Product, Zip, Study, ShardStore, run_study
    study = Study("tau-sweep", "reach",
                  Product(Factor("tau", [1e-4, 1e-3]), Factor("target", [[0.3, -0.4], [0.5, -0.2]])),
                  fixed={"nodes": 50, "deactivation": "paper-test2"}, shard_size=256, seed=0)
    store = ShardStore("out/tau-sweep", study)
    report, shards = run_study(study, store, workers=None)   # all cores; scheduler="tcp://..." for Dask
    data = store.assemble(shards, set(report.failed))        # one row per instance, inputs + outputs

Modules: core (factors, studies, shards, inputs hash), solvers (reach, grasp, equilibrium, simulate
adapters), store (output folder, resume, the tidy dataset), execution (this process, worker
processes, Dask), reachability (the reachability-map study, its figures and recording).
See docs/studies.md.
"""

from .core import Factor, Product, Shard, Study, Zip  # noqa: F401
from .execution import RunReport, run_study  # noqa: F401
from .store import ShardStore  # noqa: F401
