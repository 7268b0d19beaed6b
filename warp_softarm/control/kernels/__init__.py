"""Warp kernels of the adjoints: taped per-step kernels and the fused reverse sweep."""
