"""warp_softarm: batched simulation and optimal control of planar soft manipulators.

The model is the discrete hyper-redundant arm of Cacace, Lai, Loreti, "Optimal reachability
and grasping for a soft manipulator" (Sec. 2.1), with the conventions of CONVENTIONS.md.
Core modules import neither matplotlib nor rerun at module level.
"""

__version__ = "0.1.0"

from .errors import InputError, NotConverged, SimulationDiverged, SoftArmError  # noqa: F401


def __getattr__(name: str):
    # ArmParams and make_params load NumPy: imported on first use (PEP 562), so that the CLI
    # starts (and can start a study's worker server) before NumPy has loaded.
    if name in ("ArmParams", "make_params"):
        from . import params

        return getattr(params, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
