"""Simulation configs: presets, overrides, batches, and every bad input named (InputError)."""

import numpy as np
import pytest

from warp_softarm.config import setup_from_config
from warp_softarm.errors import InputError


def test_preset_defaults():
    s = setup_from_config({"preset": "paper-dynamic", "control": {"u": "0.3"}})
    assert s.T == 2.0 and s.dt == 1e-3 and s.batch == 1 and len(s.params) == 1
    assert s.params[0].nodes == 50
    np.testing.assert_allclose(s.control.values, 0.3)
    np.testing.assert_allclose(s.targets, [[0.3563, -0.4423]])


def test_overrides_and_deactivation():
    s = setup_from_config({"nodes": 20, "params": {"eps": "0.2", "deactivate": [[0.35, 0.65]]}})
    p = s.params[0]
    np.testing.assert_allclose(p.eps, 0.2)
    assert np.all(p.mu[(p.s >= 0.35) & (p.s <= 0.65)] == 0)


def test_time_dependent_control_is_tabulated_on_the_output_grid():
    s = setup_from_config({"nodes": 10, "T": 0.1, "dt": 0.01, "control": {"u": "s*t"}})
    assert s.control.times.shape == (11,)
    np.testing.assert_allclose(s.control.values[0, -1], np.linspace(0, 1, 11) * 0.1)


def test_batch_copies_and_lists():
    s = setup_from_config({"nodes": 10, "batch": {"copies": 4}})
    assert s.batch == 4 and len(s.params) == 1
    s = setup_from_config({"nodes": 10, "batch": {"control.u": ["0.2", "0.4"], "target": [[0, -1], [0.5, -0.5]],
                                                  "params.beta": ["1", "2"]}})
    assert s.batch == 2 and len(s.params) == 2 and s.control.values.shape == (2, 1, 11)
    np.testing.assert_allclose(s.params[1].beta, 2.0)


@pytest.mark.parametrize("cfg, field", [
    ({"bogus": 1}, "bogus"),
    ({"params": {"epsilon": "1"}}, "params.epsilon"),
    ({"control": {"u": "0.2 +"}}, "control.u"),
    ({"control": {"u": "__import__('os')"}}, "control.u"),
    ({"control": {"u": "s.real"}}, "control.u"),
    ({"T": -1.0}, "T"),
    ({"nodes": 2}, "nodes"),
    ({"nodes": 2.5}, "nodes"),
    ({"dt": 0.3, "T": 1.0}, "dt"),
    ({"preset": "nope"}, "preset"),
    ({"batch": {"control.u": ["0.1"], "target": [[0, 0], [1, 1]]}}, "batch"),
    ({"batch": {"params.mu": "0.1"}}, "batch.params.mu"),
    ({"params": {"rho": "-1"}}, "params.rho"),
    ({"initial": {"kappa": "sin(s"}}, "initial.kappa"),
    ({"precision": "float16"}, "precision"),
])
def test_bad_configs_name_the_field(cfg, field):
    with pytest.raises(InputError) as info:
        setup_from_config(cfg)
    assert info.value.field == field, str(info.value)


def test_integrator_key_and_override():
    assert setup_from_config({"nodes": 10}).integrator == "explicit"
    s = setup_from_config({"nodes": 10, "integrator": "implicit"})
    assert s.integrator == "implicit" and s.echo["integrator"] == "implicit"
    assert setup_from_config({"nodes": 10, "integrator": "implicit"}, integrator="explicit").integrator == "explicit"
    for cfg, override, field in (({"integrator": "rk4"}, None, "integrator"), ({}, "euler", "--integrator")):
        with pytest.raises(InputError) as info:
            setup_from_config({"nodes": 10, **cfg}, integrator=override)
        assert info.value.field == field, str(info.value)
