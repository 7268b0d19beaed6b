"""Result files: written atomically, read back as written."""

from __future__ import annotations

import numpy as np
import pytest

from warp_softarm.results import atomic_file, read_results, write_npz, write_results


def _arrays():
    rng = np.random.default_rng(3)
    return {
        "profile": rng.standard_normal((37, 11)),
        "flags": rng.random(37) < 0.5,
        "labels": np.array(["paper-test1", "paper-test4", "I=0.35:0.65"] * 12 + ["x"]),
        "hash": np.array("3f2a9c0d11e5b7a4"),
        "scalar": np.float64(2.5),
        "empty": np.zeros((0, 3)),
        "fortran": np.asfortranarray(rng.standard_normal((4, 5))),
        "strided": np.arange(20, dtype=np.int64)[::3],
        "objects": np.array([{"a": 1}, None], dtype=object),
        "int32": np.arange(6, dtype=np.int32).reshape(2, 3),
    }


def test_write_npz_round_trips_and_leaves_no_temporary_file(tmp_path):
    arrays = {k: v for k, v in _arrays().items() if k != "objects"}
    write_npz(tmp_path / "a.npz", arrays)
    assert [p.name for p in tmp_path.iterdir()] == ["a.npz"]
    with np.load(tmp_path / "a.npz") as z:
        assert sorted(z.files) == sorted(arrays)
        for k, v in arrays.items():
            np.testing.assert_array_equal(z[k], v, err_msg=k)


def test_interrupted_write_keeps_the_old_file(tmp_path):
    write_npz(tmp_path / "a.npz", {"x": np.arange(3)})

    class Boom:
        def __array__(self, *args, **kwargs):
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        with atomic_file(tmp_path / "a.npz", suffix=".npz") as f:
            f.write(b"partial")
            np.asarray(Boom())
    assert [p.name for p in tmp_path.iterdir()] == ["a.npz"]
    with np.load(tmp_path / "a.npz") as z:
        np.testing.assert_array_equal(z["x"], np.arange(3))


def test_write_results_and_read_them_back(tmp_path):
    arrays = {"cost": np.array([0.5, np.nan]), "tip": np.zeros((2, 2))}
    write_results(tmp_path, {"value": 1.5, "bad": float("nan")}, arrays)
    result, back = read_results(tmp_path)
    assert result["value"] == 1.5 and result["bad"] is None and result["package"] == "warp_softarm"
    np.testing.assert_array_equal(back["cost"], arrays["cost"])
