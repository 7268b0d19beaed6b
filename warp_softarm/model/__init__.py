"""The arm's inputs: profiles, deactivation sets, presets, precisions, the discrete
equilibrium (docs/model.md). Imports nothing of the other layers."""
