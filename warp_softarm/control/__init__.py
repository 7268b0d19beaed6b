"""Dynamic optimal control: the dynamic functional, its adjoint gradients and the
optimizers (docs/control.md)."""

from warp_softarm.control.adjoint import DynamicObjective, Weights  # noqa: F401
from warp_softarm.control.optimize import ControlResult, compare_static_dynamic, optimize_control  # noqa: F401
