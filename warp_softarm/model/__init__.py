"""The arm's inputs: profiles, deactivation sets, presets, precisions, the discrete
equilibrium (docs/model.md). Imports nothing of the other layers."""

from warp_softarm.model.params import (DISCRETIZATIONS, PAPER_PROFILES, ArmParams, JointCoefficients,  # noqa: F401
                                       make_params, morphology_profiles)
from warp_softarm.model.presets import PRESETS, get_preset, params_from_preset  # noqa: F401
