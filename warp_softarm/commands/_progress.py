"""Numbers in the progress lines the commands print to stderr (result.json keeps full precision).

One instance: a plain number at :data:`DIGITS` significant digits (``J = 74.3523``). A batch:
the worst and the best over its instances (``J worst 74.3523 best 60.1187``); the line says
how many instances it covers (:func:`batch_size`).
"""

from __future__ import annotations

import numpy as np

#: Significant digits of a number in a progress line.
DIGITS = 6


def number(value) -> str:
    """``value`` at :data:`DIGITS` significant digits (``74.3523``, ``0.0148486``, ``1.5e-09``)."""
    return f"{float(value):.{DIGITS}g}"


def batch_size(values, noun: str) -> str:
    """``" (8 arms)"`` for a batch of 8, ``""`` for one instance (the line reads as before)."""
    n = np.size(values)
    return "" if n == 1 else f" ({n} {noun}s)"


def values(name: str, data, *, worst: str = "max") -> str:
    """``NAME = v`` for one instance, else ``NAME worst W best B`` (``worst="max"``: larger is
    worse, as for costs and residuals; ``"min"``: smaller is worse). A NaN (a diverged
    instance) is the worst; the best is over the others."""
    a = np.asarray(data, dtype=np.float64).ravel()
    if a.size == 1:
        return f"{name} = {number(a[0])}"
    finite = a[~np.isnan(a)]
    if finite.size < a.size:
        bad = float("nan")
    else:
        bad = finite.max() if worst == "max" else finite.min()
    good = (finite.min() if worst == "max" else finite.max()) if finite.size else float("nan")
    return f"{name} worst {number(bad)} best {number(good)}"


def counts(name: str, data) -> str:
    """``NAME = 12`` for one instance, else ``NAME 3-12`` (the smallest to the largest count)."""
    a = np.asarray(data).ravel()
    if a.size == 1:
        return f"{name} = {int(a[0])}"
    return f"{name} {int(a.min())}-{int(a.max())}"
