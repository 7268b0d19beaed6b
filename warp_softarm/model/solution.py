"""The interface every solver result shares: B instances, one row each.

``ReachSolution``, ``GraspSolution`` (statics), ``Trajectory`` (dynamics) and the control results
derive from :class:`Solution`, a mixin of dataclasses:

- ``len(sol)`` and ``sol.batch``: B, the number of instances;
- ``sol.converged``: (B,) bool, "instance i met its own success test": the static solvers' KKT
  residual <= tol at the returned start, the control's gradient or decrease test, a
  trajectory's run finished (not interrupted) with every frame finite;
- ``sol.to_dict()``: the per-instance scalars as columns, name -> (B,) array (``to_dataframe()``:
  the same as a pandas DataFrame, one row per instance); ``sol.row(i)``: instance i's scalars as
  Python numbers;
- ``sol.take(rows)``: the same kind of result holding only ``rows`` (an index, a slice, indices
  or a (B,) bool mask: ``sol.take(~sol.converged)``), every per-instance field cut along its
  batch axis, the shared ones (arclengths, grids, settings) kept.

Shapes are batch-first (the batch is axis 0) except the trajectory's time series, which lead
with the frame axis (docs/conventions.md section 4, "Shapes").
"""

from __future__ import annotations

import dataclasses

import numpy as np


class Solution:
    """Mixin of the result dataclasses (see the module docstring).

    A subclass sets ``_shared`` (names of the fields that are not per instance), ``_batch_axis``
    (where the batch sits in its per-instance arrays; 0, or 1 behind a time axis) and
    ``_batch_field`` (a per-instance array whose batch axis gives B); it may add derived scalar
    columns by overriding :meth:`_derived_scalars`.
    """

    _shared: frozenset = frozenset()
    _batch_axis: int = 0
    _batch_field: str = "converged"

    @property
    def batch(self) -> int:
        """B, the number of instances."""
        return int(np.shape(getattr(self, self._batch_field))[self._batch_axis])

    def __len__(self) -> int:
        return self.batch

    def _derived_scalars(self) -> dict:
        """Per-instance scalar columns computed from the fields (name -> (B,)); none by default."""
        return {}

    def to_dict(self) -> dict[str, np.ndarray]:
        """Per-instance scalars, name -> (B,) array: every 1-D per-instance field (in field order),
        then the derived columns of the subclass."""
        b = self.batch
        out = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name not in self._shared and isinstance(value, np.ndarray) and value.shape == (b,):
                out[f.name] = value
        out.update(self._derived_scalars())
        if "converged" not in out:
            out["converged"] = np.asarray(self.converged, dtype=bool)
        return out

    def to_dataframe(self):
        """:meth:`to_dict` as a pandas DataFrame, one row per instance (index ``instance``)."""
        import pandas as pd

        frame = pd.DataFrame(self.to_dict())
        frame.index.name = "instance"
        return frame

    def row(self, i: int) -> dict:
        """Instance i's scalars (:meth:`to_dict`) as Python numbers."""
        i = self._index(i)
        return {name: np.asarray(col)[i].item() for name, col in self.to_dict().items()}

    def _index(self, i) -> int:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"an instance index is an integer, not {type(i).__name__}")
        b = self.batch
        if not -b <= i < b:
            raise IndexError(f"instance {i} out of range for a batch of {b}")
        return int(i) % b

    def take(self, rows):
        """The same result holding only the instances ``rows`` (int, slice, indices or (B,) bool
        mask), in that order; an int keeps a batch of one."""
        b = self.batch
        rows = np.asarray(rows) if not isinstance(rows, slice) else rows
        if isinstance(rows, np.ndarray) and rows.dtype == bool and rows.shape != (b,):
            raise IndexError(f"a mask of shape {rows.shape} for a batch of {b}")
        idx = np.atleast_1d(np.arange(b)[rows])
        changes = {}
        for f in dataclasses.fields(self):
            if f.name in self._shared or not f.init:
                continue
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray) and value.ndim > self._batch_axis and value.shape[self._batch_axis] == b:
                changes[f.name] = np.take(value, idx, axis=self._batch_axis)
            elif hasattr(value, "take") and not isinstance(value, np.ndarray):
                changes[f.name] = value.take(idx)  # a nested per-instance result (e.g. control Parts)
            elif isinstance(value, (list, tuple)) and len(value) == b:
                changes[f.name] = type(value)(value[i] for i in idx)
        return dataclasses.replace(self, **changes)
