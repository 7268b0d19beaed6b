"""A study's output folder: provenance, finished shards, resume, and the tidy dataset.

Layout of ``DIR``:
    study.json            the study spec, its inputs hash and provenance (written first)
    instances.csv         the inputs table, one row per instance
    shards/shard_00012.npz  outputs of one shard (rows ``instance``), written atomically
    arrays.npz            the tidy dataset: inputs and outputs, one row per instance
    dataset.csv           the same, scalar columns only (pairs split into _x, _y)

A shard file counts as finished only if it is complete (it is written by rename) and carries
the study's inputs hash, so rerunning with the same ``--out`` recomputes only what is missing,
and a different study in the same folder is refused (exit 2) instead of mixing results.
"""

from __future__ import annotations

import json
import platform
import sys
from pathlib import Path

import numpy as np

from warp_softarm import __version__
from warp_softarm.errors import InputError
from warp_softarm.results import atomic_write_bytes, write_json, write_npz

from .core import Shard, Study

HASH_KEY = "_inputs_hash"
INSTANCE_KEY = "instance"


def provenance(study: Study) -> dict:
    """Versions and environment recorded next to the spec (not part of the hash)."""
    # Warp's own version when it is imported already (a forking driver preloads it), else the
    # installed distribution's: importing warp here would cost ~0.3 s of start-up, and
    # importlib.metadata ~0.01 s.
    warp_version = getattr(getattr(sys.modules.get("warp"), "config", None), "version", None)
    if warp_version is None:
        try:
            from importlib.metadata import version

            warp_version = version("warp-lang")
        except Exception:  # pragma: no cover - not installed as a distribution
            warp_version = None
    return {"package": "warp_softarm", "version": __version__, "warp": warp_version,
            "numpy": np.__version__, "python": sys.version.split()[0], "platform": platform.platform()}


class ShardStore:
    """Finished shards of one study in one folder.

    Args:
        out_dir: the study's output folder.
        study: the study; its inputs hash guards the folder.
    """

    def __init__(self, out_dir: Path, study: Study):
        self.out_dir = Path(out_dir)
        self.study = study
        self.inputs_hash = study.inputs_hash()
        self.shard_dir = self.out_dir / "shards"
        self._written: dict[int, dict[str, np.ndarray]] = {}  # shards written by this run, kept for assemble
        self._input_lines: list[str] | None = None  # instances.csv rows, reused by dataset.csv
        self._text: dict[int, tuple] = {}  # shard -> (output column names, CSV lines) formatted by its worker
        self._blocks: dict[int, tuple] = {}  # shard -> (output column names, its dataset.csv rows as bytes)
        self._assembled: list[tuple[int, np.ndarray]] = []  # (shard, rows) of the last assemble
        self._finished: np.ndarray | None = None  # its ``finished`` column
        self._live = _LiveColumns(len(study))  # numeric outputs of this run's shards, filled as they come

    def prepare(self) -> None:
        """Create the folder, or check that it holds this same study (InputError otherwise)."""
        meta_path = self.check()
        self.shard_dir.mkdir(parents=True, exist_ok=True)
        if not meta_path.exists():
            lines = self._inputs_csv_lines()  # expands and validates: a bad study leaves no study.json
            write_json(meta_path, {"inputs_hash": self.inputs_hash, "study": self.study.spec(),
                                   "n_instances": len(self.study), "provenance": provenance(self.study)},
                       indent_depth=3)  # the factor values (thousands of targets) on one line each
            atomic_write_bytes(self.out_dir / "instances.csv", _join_lines(lines))

    def check(self) -> Path:
        """InputError unless the folder is new or holds this same study; returns study.json's path."""
        meta_path = self.out_dir / "study.json"
        if meta_path.exists():
            try:
                meta = json.loads(meta_path.read_text())
            except (OSError, json.JSONDecodeError):
                raise InputError("--out", str(self.out_dir), "study.json is unreadable; use another folder") from None
            if meta.get("inputs_hash") != self.inputs_hash:
                raise InputError("--out", str(self.out_dir),
                                 f"holds a different study (inputs hash {meta.get('inputs_hash')}, this study "
                                 f"{self.inputs_hash}); use another folder or delete it to start over")
        elif self.shard_dir.exists() and any(self.shard_dir.glob("shard_*.npz")):
            raise InputError("--out", str(self.out_dir), "holds shards but no study.json; use another folder")
        return meta_path

    def _inputs_csv_lines(self) -> list[str]:
        if self._input_lines is None:
            self._input_lines = _csv_lines(scalar_table(self.input_columns()))
        return self._input_lines

    def path(self, shard: Shard | int) -> Path:
        index = shard.index if isinstance(shard, Shard) else int(shard)
        return self.shard_dir / f"shard_{index:05d}.npz"

    def is_finished(self, shard: Shard) -> bool:
        p = self.path(shard)
        if not p.exists():
            return False
        try:
            with np.load(p) as z:
                return str(z[HASH_KEY]) == self.inputs_hash and np.array_equal(z[INSTANCE_KEY], shard.instances)
        except Exception:  # a foreign or damaged file is recomputed
            return False

    def write(self, shard: Shard, arrays: dict[str, np.ndarray], text: tuple | None = None) -> None:
        """Write a finished shard atomically; ``text``: its worker's :func:`shard_csv_text`."""
        for k, v in arrays.items():
            if np.shape(v)[:1] != (len(shard.instances),):
                raise ValueError(f"solver output {k!r} has shape {np.shape(v)}, expected ({len(shard.instances)}, ...)")
        # Uncompressed: solver outputs are float data zlib barely shrinks, and it would cost
        # the driver more time than the workers spend on a small shard.
        payload = {**arrays, INSTANCE_KEY: shard.instances, HASH_KEY: np.array(self.inputs_hash)}
        write_npz(self.path(shard), payload, compress=False, fsync=True)
        self._written[shard.index] = {k: np.asarray(v) for k, v in arrays.items()}
        self._live.add(shard.index, shard.instances, self._written[shard.index])
        if text is not None and len(text[1]) == len(shard.instances):
            self._text[shard.index] = text
            if self._input_lines is not None:
                # this shard's dataset.csv rows, joined now while the workers compute, so that
                # writing dataset.csv after the last shard is one join of the shards' bytes
                head = self._input_lines
                rows = [head[i + 1] + ",true," + line for i, line in zip(shard.instances.tolist(), text[1])]
                self._blocks[shard.index] = (tuple(text[0]), _join_lines(rows))

    def read(self, shard: Shard) -> dict[str, np.ndarray]:
        if shard.index in self._written:  # written by this run: no need to load it back
            return self._written[shard.index]
        with np.load(self.path(shard)) as z:
            return {k: z[k] for k in z.files if k not in (HASH_KEY, INSTANCE_KEY)}

    # -- the dataset ----------------------------------------------------------------------
    def input_columns(self) -> dict[str, np.ndarray]:
        """Inputs as columns: numbers -> float/int, booleans, pairs -> (n, 2), others -> text."""
        if getattr(self, "_inputs", None) is not None:
            return dict(self._inputs)
        rows = self.study.instances()
        names: list[str] = []
        for r in rows:
            for k in r:
                if k not in names:
                    names.append(k)
        cols = {INSTANCE_KEY: np.arange(len(rows), dtype=np.int64)}
        for name in names:
            vals = [r.get(name) for r in rows]
            cols[name] = _column(vals)
        self._inputs = cols
        return dict(cols)

    def assemble(self, shards: list[Shard], failed: set[int]) -> dict[str, np.ndarray]:
        """The tidy dataset: input columns, then outputs; rows of unfinished shards are NaN / -1 / False."""
        n = len(self.study)
        data = self.input_columns()
        parts: dict[str, list] = {}  # output -> [(rows, values)] in shard order
        finished = np.zeros(n, dtype=bool)
        assembled = []
        live = self._live
        use_live = all(shard.index in live.shards for shard in shards
                       if shard.index not in failed and self.path(shard).exists())
        for shard in shards:
            if shard.index in failed or not self.path(shard).exists():
                continue
            for k, v in self.read(shard).items():
                if not (use_live and k in live.columns):
                    parts.setdefault(k, []).append((shard.instances, v))
            finished[shard.instances] = True
            assembled.append((shard.index, shard.instances))
        outputs = {k: _gather(items, n) for k, items in parts.items()}
        if use_live and assembled:
            # the shards of this run, assembled as they were written: only the rows of shards
            # not in the dataset (failed, not computed) are filled now; columns in the order
            # they first appear in the shards, as gathered
            outputs.update(live.finish(finished))
            order = dict.fromkeys(k for index, _ in assembled for k in self._written[index])
            outputs = {k: outputs[k] for k in order}
        data["finished"] = finished
        self._assembled, self._finished = assembled, finished
        for k, v in outputs.items():
            data.setdefault(k, v)
        return data

    def _dataset_csv_bytes(self, table: dict[str, np.ndarray]) -> bytes | None:
        """dataset.csv from the rows joined as the shards were written (:meth:`write`), when the
        last assemble finished every row with such shards, each a contiguous run of instances,
        and their columns are the table's outputs (``finished`` first); None otherwise."""
        names = list(table)
        if not names or names[0] != "finished" or table["finished"] is not self._finished \
                or not self._assembled or not self._finished.all():
            return None
        runs = sorted(((rows[0], rows, index) for index, rows in self._assembled if len(rows)), key=lambda t: t[0])
        start, blocks = 0, []
        for first, rows, index in runs:
            block = self._blocks.get(index)
            if block is None or block[0] != tuple(names[1:]) or first != start \
                    or rows[-1] != start + len(rows) - 1 or (len(rows) > 2 and not (np.diff(rows) == 1).all()):
                return None
            blocks.append(block[1])
            start += len(rows)
        if start != len(self.study):
            return None
        header = self._input_lines[0] + "," + ",".join(names) + "\n"
        return b"".join([header.encode(), *blocks])

    def _output_lines(self, table: dict[str, np.ndarray]) -> list[str] | None:
        """dataset.csv text of the output columns (``finished`` first) of the last assemble, from
        the lines the workers formatted; rows they did not format (resumed, failed shards) are
        formatted here. None when the columns are not the workers' (the caller formats all)."""
        names = list(table)
        if not self._text or not names or names[0] != "finished" or table["finished"] is not self._finished:
            return None
        n = len(self.study)
        rows: list = [None] * n
        covered = np.zeros(n, dtype=bool)
        for index, instances in self._assembled:
            text = self._text.get(index)
            if text is None or list(text[0]) != names[1:]:
                continue
            for i, line in zip(instances.tolist(), text[1]):
                rows[i] = "true," + line
            covered[instances] = True
        if not covered.any():
            return None
        rest = np.flatnonzero(~covered)
        if rest.size:
            for i, line in zip(rest.tolist(), _csv_lines({k: np.asarray(v)[rest] for k, v in table.items()})[1:]):
                rows[i] = line
        return [",".join(names)] + rows


class _LiveColumns:
    """Numeric output columns filled as each shard is written, so that assembling the dataset
    after the last shard is only filling the rows no shard gave (NaN / -1 / False, as
    :func:`_gather`). A column whose shards disagree in kind, rank or trailing shape is dropped
    from here and gathered at the end as before; profiles of several widths (several N) widen
    to the widest, the narrower rows padded with the fill, as :func:`_gather` does."""

    def __init__(self, n: int):
        self.n = n
        self.columns: dict[str, np.ndarray] = {}
        self.shards: set[int] = set()
        self._dropped: set[str] = set()
        self._fill: dict[str, np.ndarray] = {}

    def add(self, index: int, rows: np.ndarray, arrays: dict[str, np.ndarray]) -> None:
        for k, v in arrays.items():
            if k in self._dropped:
                continue
            if v.dtype.kind not in "biuf" or v.ndim < 1:
                self._drop(k)
                continue
            col = self.columns.get(k)
            if col is None:
                fill = _empty(v[:1, :1] if v.ndim >= 2 else v[:1], 1)[0]
                col = self.columns[k] = np.empty((self.n,) + v.shape[1:], dtype=fill.dtype)
                self._fill[k] = fill
            elif (col.dtype.kind == "b") != (v.dtype.kind == "b") or (col.dtype.kind == "f") != (v.dtype.kind == "f") \
                    or col.ndim != v.ndim or col.shape[2:] != v.shape[2:]:
                self._drop(k)
                continue
            if v.ndim >= 2 and v.shape[1] != col.shape[1]:
                if v.shape[1] > col.shape[1]:  # a wider profile: widen (every row padded, then overwritten)
                    wider = np.empty((self.n, v.shape[1]) + col.shape[2:], dtype=col.dtype)
                    wider[:, :col.shape[1]] = col
                    wider[:, col.shape[1]:] = self._fill[k]
                    col = self.columns[k] = wider
                col[rows, :v.shape[1]] = v
                col[rows, v.shape[1]:] = self._fill[k]
            else:
                col[rows] = v
        self.shards.add(index)

    def _drop(self, k: str) -> None:
        self._dropped.add(k)
        self.columns.pop(k, None)

    def finish(self, covered: np.ndarray) -> dict[str, np.ndarray]:
        missing = ~covered
        if missing.any():
            for k, col in self.columns.items():
                col[missing] = self._fill[k]
        return dict(self.columns)


def _gather(items: list, n: int) -> np.ndarray:
    """One output column over all ``n`` rows from its shards' (rows, values); missing rows NaN / -1 / False.

    Shards of one width fill a single uninitialised array (each row written once); mixed widths
    (a wider profile, larger N) widen as they come, as they always did.
    """
    first = items[0][1]
    if all(v.shape[1:] == first.shape[1:] for _, v in items):
        fill = _empty(first[:1], 1)
        dest = np.empty((n,) + first.shape[1:], dtype=fill.dtype)
        covered = np.zeros(n, dtype=bool)
        for rows, v in items:
            dest[rows] = v
            covered[rows] = True
        if not covered.all():
            dest[~covered] = fill[0]
        return dest
    if all(v.ndim == first.ndim >= 2 and v.shape[2:] == first.shape[2:] and v.dtype == first.dtype
           for _, v in items):
        # Profiles of several N (the paper sets: N = 50 and 48): one array at the widest, each
        # element written once (the narrower rows padded with the fill).
        fill = _empty(first[:1, :1], 1)
        width = max(v.shape[1] for _, v in items)
        dest = np.empty((n, width) + first.shape[2:], dtype=fill.dtype)
        covered = np.zeros(n, dtype=bool)
        for rows, v in items:
            dest[rows, :v.shape[1]] = v
            if v.shape[1] < width:
                dest[rows, v.shape[1]:] = fill[0, 0]
            covered[rows] = True
        if not covered.all():
            dest[~covered] = fill[0, 0]
        return dest
    dest = _empty(first, n)
    for rows, v in items:
        if v.ndim >= 2 and v.shape[1] > dest.shape[1]:  # a wider profile (larger N): widen
            wider = _empty(v, n)
            wider[:, :dest.shape[1]] = dest
            dest = wider
        if v.ndim >= 2:
            dest[rows, :v.shape[1]] = v
        else:
            dest[rows] = v
    return dest


def _column(vals: list) -> np.ndarray:
    """One input column: bool, int64, float64 (None -> NaN), (n, k) float for numeric lists, else text."""
    kinds = {type(v) for v in vals}
    if kinds == {bool}:
        return np.asarray(vals, dtype=bool)
    if kinds == {int}:
        return np.asarray(vals, dtype=np.int64)
    if kinds <= {int, float, type(None)} and kinds != {type(None)}:
        return np.asarray([np.nan if v is None else v for v in vals], dtype=np.float64)
    if kinds == {list}:
        try:
            arr = np.asarray(vals, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is not None and arr.ndim == 2:
            return arr
    return np.asarray([v if isinstance(v, str) else json.dumps(v) for v in vals], dtype=str)


def _empty(v: np.ndarray, n: int) -> np.ndarray:
    shape = (n,) + v.shape[1:]
    if v.dtype == bool:
        return np.zeros(shape, dtype=bool)
    if np.issubdtype(v.dtype, np.integer):
        return np.full(shape, -1, dtype=np.int64)
    if np.issubdtype(v.dtype, np.floating):
        return np.full(shape, np.nan, dtype=np.float64)
    return np.full(shape, "", dtype=v.dtype)


def scalar_table(data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Columns of a dataset fit for a CSV: 1-D arrays, pairs split into ``_x`` and ``_y``."""
    out = {}
    for k, v in data.items():
        v = np.asarray(v)
        if v.ndim == 1:
            out[k] = v
        elif v.ndim == 2 and v.shape[1] == 2:
            out[f"{k}_x"], out[f"{k}_y"] = v[:, 0], v[:, 1]
    return out


def _csv_bytes(columns: dict[str, np.ndarray], _unused=None) -> bytes:
    """CSV text of the scalar columns; one %-format per row (fast: no per-cell Python calls)."""
    return _join_lines(_csv_lines(scalar_table(columns)))


def _join_lines(lines: list[str]) -> bytes:
    return ("\n".join(lines) + "\n").encode() if lines else b""


def _csv_lines(table: dict[str, np.ndarray]) -> list[str]:
    """Header and rows of a CSV of 1-D columns."""
    names = list(table)
    if not names:
        return []
    cols, specs = [], []
    for k in names:
        v = np.asarray(table[k])
        if v.dtype == bool:
            cols.append(np.where(v, "true", "false").tolist())
            specs.append("%s")
        elif np.issubdtype(v.dtype, np.integer):
            cols.append(v.tolist())
            specs.append("%d")
        elif np.issubdtype(v.dtype, np.floating):
            cols.append(v.tolist())
            specs.append("%r")  # shortest repr that round-trips
        else:
            quoted: dict[str, str] = {}  # text columns repeat few values (a factor's)
            cols.append([quoted[x] if x in quoted else quoted.setdefault(x, _quote(x)) for x in v.tolist()])
            specs.append("%s")
    fmt = ",".join(specs)
    return [",".join(names)] + [fmt % row for row in zip(*cols)]


def shard_csv_text(arrays: dict[str, np.ndarray]) -> tuple | None:
    """A shard's output columns as dataset.csv text, formatted in its worker: (column names, one
    line per row), the same text as the driver's for the assembled rows (numbers are widened to
    int64 / float64 as :meth:`ShardStore.assemble` does). None when a column is text (the driver
    formats those, with the dataset's common width)."""
    norm = {}
    for k, v in arrays.items():
        v = np.asarray(v)
        if v.dtype == bool:
            norm[k] = v
        elif np.issubdtype(v.dtype, np.integer):
            norm[k] = v.astype(np.int64, copy=False)
        elif np.issubdtype(v.dtype, np.floating):
            norm[k] = v.astype(np.float64, copy=False)
        else:
            return None
    table = scalar_table(norm)
    if not table:
        return None
    return tuple(table), _csv_lines(table)[1:]


def _quote(x: str) -> str:
    return '"' + x.replace('"', '""') + '"' if any(c in x for c in ',"\n') else x


def write_dataset_csv(path: Path, data: dict[str, np.ndarray], store: "ShardStore | None" = None) -> None:
    """Atomically write the scalar columns of a dataset as CSV.

    With the ``store`` that assembled ``data``, the input columns' text is taken from the
    instances.csv rows it already formatted (the same bytes), and only the outputs are formatted.
    """
    inputs = getattr(store, "_inputs", None) if store is not None else None
    names = list(data)
    if inputs is not None and names[:len(inputs)] == list(inputs) and all(data[k] is inputs[k] for k in inputs):
        table = scalar_table({k: data[k] for k in names[len(inputs):]})
        blob = store._dataset_csv_bytes(table)
        if blob is not None:
            atomic_write_bytes(Path(path), blob)
            return
        head = store._inputs_csv_lines()
        tail = store._output_lines(table) or _csv_lines(table)
        lines = head if not tail else [a + "," + b for a, b in zip(head, tail)]
    else:
        lines = _csv_lines(scalar_table(data))
    atomic_write_bytes(Path(path), _join_lines(lines))
