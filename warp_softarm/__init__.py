"""warp_softarm: batched simulation and optimal control of planar soft manipulators.

The model is the discrete hyper-redundant arm of Cacace, Lai, Loreti, "Optimal reachability
and grasping for a soft manipulator" (Sec. 2.1), in two discretizations (docs/model.md). The
package is laid out by the paper's problems, each with its kernels beside it; imports run one
way, model -> physics -> dynamics / statics -> control (studies and the CLI compose them):

- ``warp_softarm.model``: parameters (``make_params``, ``ArmParams``), presets, the equilibrium;
- ``warp_softarm.physics``: the energy terms (one definition) and the device table;
- ``warp_softarm.dynamics``: ``simulate``, ``Rollout``, ``Trajectory``;
- ``warp_softarm.statics``: ``solve_reach``, ``solve_grasp``, the objects;
- ``warp_softarm.control``: ``DynamicObjective``, ``optimize_control``, ``compare_static_dynamic``.

Every result (``ReachSolution``, ``GraspSolution``, ``Trajectory``, the control results) is a
:class:`Solution`: ``len``, ``converged``, ``to_dict()`` / ``to_dataframe()`` of the per-instance
scalars, ``row(i)``, ``take(rows)``; arrays are batch-first, except a trajectory's time series
(frames first, docs/conventions.md section 4).

The names below are re-exported here for notebooks (``import warp_softarm as ws``). Core
modules import neither matplotlib nor rerun at module level.
"""

__version__ = "0.1.0"

from warp_softarm.errors import InputError, NotConverged, SimulationDiverged, SoftArmError  # noqa: F401
from warp_softarm.model import ArmParams, get_preset, make_params, params_from_preset  # noqa: F401
from warp_softarm.model.solution import Solution  # noqa: F401
from warp_softarm.dynamics import Rollout, TabulatedControl, Trajectory, simulate  # noqa: F401
from warp_softarm.statics import (Circle, GraspSolution, GraspWeight, Polygon, ReachSolution,  # noqa: F401
                                  Rectangle, solve_grasp, solve_reach)
from warp_softarm.control import (ControlResult, DynamicObjective, Weights, compare_static_dynamic,  # noqa: F401
                                  optimize_control)
