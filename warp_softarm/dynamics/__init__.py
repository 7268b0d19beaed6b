"""Time integration of batches of arms: RATTLE rollouts with exact inextensibility
(docs/dynamics.md)."""

from warp_softarm.dynamics.integrator import Rollout, simulate  # noqa: F401
from warp_softarm.dynamics.state import TabulatedControl  # noqa: F401
from warp_softarm.dynamics.trajectory import Trajectory  # noqa: F401
