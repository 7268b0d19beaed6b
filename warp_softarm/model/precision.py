"""Floating-point precision of the dynamics, chosen in one place (STYLE.md "Batching and kernels").

Every kernel of :mod:`warp_softarm.kernels` is built for one :class:`Precision` by a cached
factory; the pair of aliases below (Warp scalar, Warp vec2, NumPy dtype) is the only place the
choice appears. The default is float64: measured on this 2-core Xeon (docs/dynamics.md, N = 50,
one core, B = 1024, the grouped kernel: 8 float32 / 4 float64 arms per thread) float32 is ~2.3x
faster (paper Test 2 for 1024 arms: 8.9 vs 20.7 CPU s; ~1.4x with one arm per thread), but its
link-length error is ~5e-6 relative instead of ~4e-14, and the energy-order
test, finite-difference gradient checks and issue 4's adjoints need float64 (docs/dynamics.md).
float32 remains available (``precision="float32"``) for large sweeps and GPUs.
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np
import warp as wp

from warp_softarm.errors import InputError


class Precision(str, enum.Enum):
    """Closed set of supported precisions."""

    FLOAT32 = "float32"
    FLOAT64 = "float64"


DEFAULT_PRECISION = Precision.FLOAT64


@dataclasses.dataclass(frozen=True)
class Types:
    """The aliases of one precision.

    Attributes:
        name: "float32" or "float64".
        real: Warp scalar type (wp.float32 / wp.float64).
        vec2: Warp 2-vector type (wp.vec2f / wp.vec2d).
        np_dtype: matching NumPy dtype.
        constraint_tol: Newton tolerance on |d_k|^2/l^2 - 1 of the position projection (at
            round-off: float32 positions of size 1 carry ~1e-7 absolute error on links of l = 0.02).
    """

    name: str
    real: type
    vec2: type
    np_dtype: type
    constraint_tol: float


_TYPES = {
    Precision.FLOAT32: Types("float32", wp.float32, wp.vec2f, np.float32, 1e-5),
    Precision.FLOAT64: Types("float64", wp.float64, wp.vec2d, np.float64, 1e-13),
}


def as_precision(value, field: str = "precision") -> Precision:
    """Precision from a string or enum (InputError naming ``field`` otherwise)."""
    if value is None:
        return DEFAULT_PRECISION
    try:
        return Precision(value.value if isinstance(value, Precision) else str(value))
    except ValueError:
        raise InputError(field, value, "expected 'float32' or 'float64'") from None


def types_of(precision) -> Types:
    """The Warp/NumPy aliases of ``precision``."""
    return _TYPES[as_precision(precision)]
