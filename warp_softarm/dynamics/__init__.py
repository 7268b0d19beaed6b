"""Time integration of batches of arms: RATTLE rollouts with exact inextensibility
(docs/dynamics.md)."""
