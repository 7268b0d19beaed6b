"""Static optimal reachability (paper Tests 1-4) and grasping (Tests 5-8), batched
projected Newton in Warp kernels (docs/statics.md)."""
