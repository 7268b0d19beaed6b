"""Result files (docs/conventions.md section 4): DIR/result.json and DIR/arrays.npz, written atomically.

Every write goes to a temporary file in the same folder followed by os.replace, so an
interrupted command never leaves a half-written result behind.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from warp_softarm import __version__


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


@contextlib.contextmanager
def atomic_file(path: Path, suffix: str = ".tmp"):
    """A binary file that replaces ``path`` only when the block completes (temp file + os.replace),
    so a killed run never leaves a half-written result."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_file(path) as f:
        f.write(data)


def write_json(path: Path, payload: dict) -> None:
    """Atomically write a JSON file (NaN/inf become null)."""
    text = json.dumps(_jsonable(payload), indent=2, sort_keys=False, allow_nan=False)
    atomic_write_bytes(Path(path), (text + "\n").encode())


#: Archives larger than this are written uncompressed: compressing tens of MB of float frames
#: costs seconds for little gain (np.load reads both kinds).
COMPRESS_BELOW_BYTES = 16 * 2**20


def write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """Atomically write an npz archive (np.savez_compressed when small, np.savez otherwise)."""
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    small = sum(a.nbytes for a in arrays.values()) < COMPRESS_BELOW_BYTES
    with atomic_file(path, suffix=".npz") as f:
        (np.savez_compressed if small else np.savez)(f, **arrays)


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
