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

import importlib

# Imported on first use (PEP 562), so that ``studies.worker_server`` can be imported, and the
# worker server started, before NumPy and the rest of the package load.
_EXPORTS = {"Factor": "core", "Product": "core", "Shard": "core", "Study": "core", "Zip": "core",
            "RunReport": "execution", "run_study": "execution", "ShardStore": "store"}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
