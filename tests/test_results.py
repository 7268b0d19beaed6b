"""Result files: the npz writer is np.savez's archive, written without copies."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest

from warp_softarm.results import read_results, savez_stored, write_npz, write_results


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


def test_savez_stored_writes_the_archive_np_savez_writes():
    arrays = _arrays()
    ours, numpys = io.BytesIO(), io.BytesIO()
    savez_stored(ours, arrays)
    np.savez(numpys, **arrays)
    a, b = zipfile.ZipFile(ours), zipfile.ZipFile(numpys)
    assert a.testzip() is None  # every member's CRC checks
    assert a.namelist() == b.namelist()
    for x, y in zip(a.infolist(), b.infolist()):
        assert (x.CRC, x.file_size, x.compress_type, x.extra) == (y.CRC, y.file_size, y.compress_type, y.extra)
        assert a.read(x.filename) == b.read(y.filename), x.filename
    ours.seek(0)
    with np.load(ours, allow_pickle=True) as z:
        for k, v in arrays.items():
            np.testing.assert_array_equal(z[k], v, err_msg=k)


@pytest.mark.parametrize("compress", [False, True])
def test_write_npz_round_trips_and_leaves_no_temporary_file(tmp_path, compress):
    arrays = {k: v for k, v in _arrays().items() if k != "objects"}
    write_npz(tmp_path / "a.npz", arrays, compress=compress, fsync=True)
    assert [p.name for p in tmp_path.iterdir()] == ["a.npz"]
    with np.load(tmp_path / "a.npz") as z:
        assert sorted(z.files) == sorted(arrays)
        for k, v in arrays.items():
            np.testing.assert_array_equal(z[k], v, err_msg=k)
    kind = {zipfile.ZIP_DEFLATED} if compress else {zipfile.ZIP_STORED}
    assert {i.compress_type for i in zipfile.ZipFile(tmp_path / "a.npz").infolist()} == kind


def test_write_results_and_read_them_back(tmp_path):
    arrays = {"cost": np.array([0.5, np.nan]), "tip": np.zeros((2, 2))}
    write_results(tmp_path, {"value": 1.5, "bad": float("nan")}, arrays)
    result, back = read_results(tmp_path)
    assert result["value"] == 1.5 and result["bad"] is None and result["package"] == "warp_softarm"
    np.testing.assert_array_equal(back["cost"], arrays["cost"])
