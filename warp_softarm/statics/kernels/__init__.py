"""Warp kernels of the static solvers."""
