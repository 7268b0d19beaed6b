"""warp_softarm: batched simulation and optimal control of planar soft manipulators.

The model is the discrete hyper-redundant arm of Cacace, Lai, Loreti, "Optimal reachability
and grasping for a soft manipulator" (Sec. 2.1), with the conventions of CONVENTIONS.md.
Core modules import neither matplotlib nor rerun at module level.
"""

__version__ = "0.1.0"

from warp_softarm.errors import InputError, NotConverged, SimulationDiverged, SoftArmError  # noqa: F401
from warp_softarm.model.params import ArmParams, make_params  # noqa: F401
