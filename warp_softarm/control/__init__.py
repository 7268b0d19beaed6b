"""Dynamic optimal control: the dynamic functional, its adjoint gradients and the
optimizers (docs/control.md)."""
