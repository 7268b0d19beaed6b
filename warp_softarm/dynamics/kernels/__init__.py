"""Warp kernels of the dynamics: the rollouts and the chain solves of their projections."""
