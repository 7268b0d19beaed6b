"""Result files (CONVENTIONS section 4): DIR/result.json and DIR/arrays.npz, written atomically.

Every write goes to a temporary file in the same folder followed by os.replace, so an
interrupted command never leaves a half-written result behind.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__


def _jsonable(value: Any):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, (np.bool_,)):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, Path):
        return str(value)
    return value


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (temp file + os.replace)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, payload: dict, *, indent_depth: int | None = None) -> None:
    """Atomically write a JSON file (NaN/inf become null).

    ``indent_depth``: indent only the dicts of the first that many levels and write what lies
    below on one line each (a study.json with 10,000 targets: 0.059 -> 0.042 s, and one line
    per factor instead of one per number).
    """
    value = _jsonable(payload)
    if indent_depth is None:
        text = json.dumps(value, indent=2, sort_keys=False, allow_nan=False)
    else:
        text = _dumps_shallow(value, indent_depth, 0)
    atomic_write_bytes(Path(path), (text + "\n").encode())


def _dumps_shallow(value, depth: int, level: int) -> str:
    if depth <= 0 or not isinstance(value, dict) or not value:
        return json.dumps(value, allow_nan=False, separators=(", ", ": "))
    pad = "  " * (level + 1)
    items = [f"{pad}{json.dumps(str(k))}: {_dumps_shallow(v, depth - 1, level + 1)}" for k, v in value.items()]
    return "{\n" + ",\n".join(items) + "\n" + "  " * level + "}"


#: Archives larger than this are written uncompressed: compressing a study's tens of MB of
#: float rows costs seconds of serial time for little gain (np.load reads both kinds).
COMPRESS_BELOW_BYTES = 16 * 2**20


def write_npz(path: Path, arrays: dict[str, np.ndarray], *, compress: bool | None = None,
              fsync: bool = False) -> None:
    """Atomically write an npz archive (compressed when small, unless ``compress`` says)."""
    path = Path(path)
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    if compress is None:
        compress = sum(a.nbytes for a in arrays.values()) < COMPRESS_BELOW_BYTES
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".npz")
    try:
        with os.fdopen(fd, "wb") as f:
            if compress:
                np.savez_compressed(f, **arrays)
            else:
                savez_stored(f, arrays)
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def savez_stored(file, arrays: dict[str, np.ndarray]) -> None:
    """``np.savez(file, **arrays)`` without its copies: the same archive (members ``NAME.npy``,
    stored, zip64), each member written as its .npy header followed by the array's own buffer.

    np.savez copies every array in chunks (``tobytes``) before zipfile checksums and writes
    them; here zipfile checksums and writes the buffer itself, and both release the GIL on
    large buffers, so an archive written on a thread runs beside the caller's Python work (a
    study's 40 MB arrays.npz: 0.08-0.18 s -> 0.03-0.1 s). Object arrays and arrays that are not
    C-contiguous go through numpy's own writer.
    """
    import zipfile

    from numpy.lib import format as npy

    with zipfile.ZipFile(file, mode="w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, value in arrays.items():
            a = np.asanyarray(value)
            with zf.open(f"{name}.npy", "w", force_zip64=True) as member:
                if a.dtype.hasobject or not a.flags.c_contiguous or type(a) is not np.ndarray:
                    npy.write_array(member, a, allow_pickle=True)
                    continue
                header = npy.header_data_from_array_1_0(a)
                try:
                    npy.write_array_header_1_0(member, header)
                except ValueError:  # a header over 64 KiB (a huge structured dtype): as numpy does
                    npy.write_array_header_2_0(member, header)
                if a.nbytes:
                    member.write(memoryview(a.reshape(-1).view(np.uint8)))


def write_results(out_dir: Path, result: dict, arrays: dict[str, np.ndarray] | None = None) -> Path:
    """Write DIR/result.json (with the package version) and DIR/arrays.npz."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if arrays is not None:
        write_npz(out_dir / "arrays.npz", arrays)
    payload = {"package": "warp_softarm", "version": __version__, **result}
    write_json(out_dir / "result.json", payload)
    return out_dir / "result.json"


def read_results(out_dir: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """Load result.json and arrays.npz of a finished command."""
    out_dir = Path(out_dir)
    result = json.loads((out_dir / "result.json").read_text())
    arrays = {}
    if (out_dir / "arrays.npz").exists():
        with np.load(out_dir / "arrays.npz") as z:
            arrays = {k: z[k] for k in z.files}
    return result, arrays
