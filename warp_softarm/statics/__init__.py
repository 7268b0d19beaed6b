"""Static optimal reachability (paper Tests 1-4) and grasping (Tests 5-8), batched
projected Newton in Warp kernels (docs/statics.md)."""

from warp_softarm.statics.reach import ReachSolution, StaticSolution, solve_reach  # noqa: F401
from warp_softarm.statics.grasp import Circle, GraspSolution, GraspWeight, Polygon, Rectangle, solve_grasp  # noqa: F401
