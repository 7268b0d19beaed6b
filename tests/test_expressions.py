import math

import numpy as np
import pytest

from warp_softarm.errors import InputError
from warp_softarm.model.expressions import parse_expression
from warp_softarm.model.params import PAPER_PROFILES


def test_paper_profiles_evaluate_like_numpy():
    s = np.linspace(0, 1, 101)
    mu = parse_expression(PAPER_PROFILES["mu"], "mu")(s)
    with np.errstate(all="ignore"):
        ref = (1 - s) * np.exp(-0.1 * s**2 / (1 - s**2))
    ref[-1] = 0.0
    np.testing.assert_allclose(mu, ref, rtol=1e-15, atol=0)
    omega = parse_expression(PAPER_PROFILES["omega"], "omega")(s)
    np.testing.assert_allclose(omega, 4 * math.pi * (1 + s**2), rtol=1e-15)


def test_functions_and_time():
    e = parse_expression("where(t < 0.5, min(s, 0.3), max(heaviside(s - 0.5), sqrt(abs(-4))))", "control.u")
    assert e(0.2, 0.1) == pytest.approx(0.2)
    assert e(0.9, 0.1) == pytest.approx(0.3)
    assert e(0.2, 0.9) == pytest.approx(2.0)


@pytest.mark.parametrize(
    "text",
    [
        "__import__('os').system('echo pwned')",
        "open('x')",
        "s.__class__",
        "[s for s in range(3)]",
        "lambda: 1",
        "'abc'",
        "s[0]",
        "exp(s, 2)",
        "x + 1",
        "(lambda: 0)()",
        "s if s else 1",
        "2 ** 10000000",
    ],
)
def test_rejects_everything_outside_the_grammar(text):
    with pytest.raises(InputError) as info:
        parse_expression(text, "params.eps")(np.linspace(0, 1, 5))
    assert "params.eps" in str(info.value)


def test_malformed_expression_names_field():
    with pytest.raises(InputError, match="control.u"):
        parse_expression("1 +* s", "control.u")
