"""A study's results: one chunked, labelled Zarr store that the workers write into, shard by shard.

Layout of ``DIR`` (Zarr format 3, zarr-python >= 3.1, written with zarr directly and read
with xarray):

    DIR/study.zarr/                 the store; group attributes ``softarm_study`` (the format,
                                    inputs hash, study spec, provenance) and ``coordinates``
    DIR/study.zarr/instance         (slot,) int64: the instance held by each slot, -1 = padding
    DIR/study.zarr/<factor>         (slot,) one coordinate per factor (pairs: <factor>_x, _y;
                                    labelled factors also <factor>_label; lists/dicts as JSON)
    DIR/study.zarr/<output>         (slot, ...) one array per solver output (pairs split into
                                    <output>_x / _y; per-joint profiles (slot, s), padded with
                                    NaN to the largest N)
    DIR/study.zarr/shard_finished   (shard,) bool, one chunk per shard: written by the worker
                                    after the shard's data
    DIR/result.json                 summary and execution report (written by the CLI)
    DIR/dataset.csv                 only with ``--csv``: the scalar columns, for spreadsheets

**Slots.** Shard ``k`` owns the slots ``[k * C, (k + 1) * C)`` (``C``: the largest shard), which
are exactly one chunk of every array along ``slot``. So every worker writes whole chunks that
no other worker touches (no locks, no read-modify-write), from worker processes, threads or
Dask workers alike, and a killed worker leaves at most a shard whose flag was never set. The
instance order (the study's rows) is restored by :func:`open_study`, which drops the padding
slots and sorts by ``instance``.

**Resume.** A shard is finished when its ``shard_finished`` flag is set (the flag is written
after the shard's arrays; Zarr's local store writes each chunk by rename). Rerunning a study
with the same ``--out`` recomputes only the other shards; a store holding another study
(another inputs hash) is refused.
"""

from __future__ import annotations

import json
import platform
import sys
import threading
from pathlib import Path

import numpy as np

from warp_softarm import __version__
from warp_softarm.errors import InputError

from .core import Shard, Study, _Combination

STORE_NAME = "study.zarr"
FORMAT = "softarm-study/1"
FLAG = "shard_finished"
INSTANCE = "instance"
SLOT = "slot"


def provenance() -> dict:
    """Versions and environment recorded with the study (not part of the inputs hash)."""
    from importlib.metadata import PackageNotFoundError, version

    def _version(dist):
        try:
            return version(dist)
        except PackageNotFoundError:  # pragma: no cover - not installed as a distribution
            return None

    return {"package": "warp_softarm", "version": __version__, "warp": _version("warp-lang"),
            "zarr": _version("zarr"), "numpy": np.__version__, "python": sys.version.split()[0],
            "platform": platform.platform()}


# -- input columns ---------------------------------------------------------------------------
def _kind(vals: list):
    kinds = {type(v) for v in vals}
    if kinds == {bool}:
        return "bool"
    if kinds == {int}:
        return "int"
    if kinds <= {int, float, type(None)} and kinds != {type(None)}:
        return "float"
    if kinds == {list}:
        try:
            arr = np.asarray(vals, dtype=np.float64)  # (validated) numeric pairs: [x, y] per row
        except (TypeError, ValueError):
            return "text"
        return "pair" if arr.ndim == 2 and arr.shape[1] == 2 else "text"
    return "text"


def input_columns(study: Study) -> dict[str, np.ndarray]:
    """The study's factors as columns, one row per instance (the store's coordinates).

    Numbers -> float64 / int64, booleans, pairs ``[x, y]`` -> ``NAME_x`` and ``NAME_y``, anything
    else -> text (lists and dicts as JSON); a labelled factor also gives ``NAME_label``.
    Fixed inputs are constants: they are in the attributes (``fixed``), not columns.
    """
    rows = study.instances()
    f = study.factors
    labels = f.labels() if isinstance(f, _Combination) else ({f.name: (f.values, f.labels)} if f.labels else {})
    cols: dict[str, np.ndarray] = {}
    for name in study.factors.names:
        vals = [r.get(name) for r in rows]
        kind = _kind(vals)
        if kind == "bool":
            cols[name] = np.asarray(vals, dtype=bool)
        elif kind == "int":
            cols[name] = np.asarray(vals, dtype=np.int64)
        elif kind == "float":
            cols[name] = np.asarray([np.nan if v is None else v for v in vals], dtype=np.float64)
        elif kind == "pair":
            arr = np.asarray(vals, dtype=np.float64)
            cols[f"{name}_x"], cols[f"{name}_y"] = arr[:, 0], arr[:, 1]
        else:
            cols[name] = np.asarray([v if isinstance(v, str) else json.dumps(v) for v in vals], dtype=object)
        if name in labels:
            values, names = labels[name]
            lookup = {repr(v): lab for v, lab in zip(values, names)}  # canonical values: repr is their identity
            cols[f"{name}_label"] = np.asarray([lookup[repr(v)] for v in vals], dtype=object)
    return cols


# -- output schema ---------------------------------------------------------------------------
def output_arrays(schema: dict) -> dict[str, tuple]:
    """Store arrays of a solver's output schema: name -> (dtype, dims after slot, sizes, source, part).

    A trailing ``xy`` dimension is split into two arrays ``NAME_x`` / ``NAME_y`` (part 0 / 1).
    """
    out = {}
    for name, (dtype, dims) in schema.items():
        dnames = tuple(d for d, _ in dims)
        sizes = tuple(int(n) for _, n in dims)
        if dnames and dnames[-1] == "xy":
            for part, suffix in enumerate(("_x", "_y")):
                out[name + suffix] = (dtype, dnames[:-1], sizes[:-1], name, part)
        else:
            out[name] = (dtype, dnames, sizes, name, None)
    return out


def merge_schemas(schemas: list[dict]) -> dict:
    """One schema over the study's batches: per-joint widths (any non-``xy`` dimension) widen to
    the largest; the dtypes must agree."""
    merged: dict = {}
    for schema in schemas:
        for name, (dtype, dims) in schema.items():
            if name not in merged:
                merged[name] = (dtype, tuple(dims))
                continue
            dtype0, dims0 = merged[name]
            if dtype0 != dtype or [d for d, _ in dims0] != [d for d, _ in dims]:
                raise ValueError(f"solver output {name!r}: batches disagree on its type ({dtype0} {dims0} / "
                                 f"{dtype} {dims})")
            merged[name] = (dtype, tuple((d, max(a, b)) for (d, a), (_, b) in zip(dims0, dims)))
    return merged


_FILL = {"f8": np.nan, "i8": -1, "bool": False, "str": ""}
_NP = {"f8": np.float64, "i8": np.int64, "bool": bool}


def _zarr_dtype(dtype: str):
    return str if dtype == "str" else _NP[dtype]


# -- the store -------------------------------------------------------------------------------
class StudyStore:
    """The Zarr store of one study in ``out_dir`` (see the module docstring).

    Args:
        out_dir: the study's output folder (the store is ``out_dir / "study.zarr"``).
        study: the study; its inputs hash guards the store.
    """

    def __init__(self, out_dir, study: Study):
        self.out_dir = Path(out_dir)
        self.path = self.out_dir / STORE_NAME
        self.study = study
        self.inputs_hash = study.inputs_hash()

    def check(self) -> None:
        """InputError unless the folder is new or holds this same study."""
        if (self.out_dir / "study.json").exists() or (self.out_dir / "shards").exists():
            raise InputError("out_dir", str(self.out_dir), "holds a study of the older npz layout (study.json, "
                                                          "shards/); use another folder or delete it")
        if not self.path.exists():
            return
        meta = _study_attrs(self.path)
        if meta is None:
            raise InputError("out_dir", str(self.out_dir), f"{STORE_NAME} is not a softarm study store; "
                                                          "use another folder")
        if meta.get("inputs_hash") != self.inputs_hash:
            raise InputError("out_dir", str(self.out_dir),
                             f"holds a different study (inputs hash {meta.get('inputs_hash')}, this study "
                             f"{self.inputs_hash}); use another folder or delete it to start over")

    def prepare(self, shards: list[Shard], schema: dict, attrs: dict | None = None) -> None:
        """Create the store (arrays, coordinates, unset flags), or check that it holds this study."""
        import zarr

        self.check()
        if self.path.exists():
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        chunk = max(1, max((len(s.instances) for s in shards), default=1))
        n_slots = chunk * len(shards)
        slot_of = np.full(n_slots, -1, dtype=np.int64)
        for s in shards:
            slot_of[s.index * chunk:s.index * chunk + len(s.instances)] = s.instances
        valid = slot_of >= 0
        inputs = input_columns(self.study)
        arrays = output_arrays(schema)
        clash = sorted((set(inputs) | {INSTANCE, FLAG, "finished"}) & set(arrays))
        if clash:
            raise ValueError(f"solver output {clash[0]!r} has the name of an input or store array")
        spec = self.study.spec()
        fixed = spec["fixed"]
        disc = ("per instance" if "discretization" in self.study.factors.names
                else fixed.get("discretization"))
        if disc is None:
            from warp_softarm.model.params import DEFAULT_DISCRETIZATION

            disc = DEFAULT_DISCRETIZATION
        meta = {"format": FORMAT, "inputs_hash": self.inputs_hash, "study": self.study.name,
                "solver": self.study.solver, "seed": int(self.study.seed), "shard_size": int(self.study.shard_size),
                "discretization": disc, "package_version": __version__, "n_instances": len(self.study),
                "n_shards": len(shards), "slots_per_shard": chunk, "inputs": spec, "fixed": fixed,
                "provenance": provenance(), "outputs": {k: [v[0], v[3], v[4]] for k, v in arrays.items()},
                **({"layout": [a.spec() for a in self.study.layout]} if self.study.layout else {}),
                **(attrs or {})}
        # Created under a temporary name and renamed: a store exists only complete.
        tmp = self.out_dir / f".{STORE_NAME}.tmp"
        if tmp.exists():
            import shutil

            shutil.rmtree(tmp)
        group = zarr.open_group(tmp, mode="w", zarr_format=3)

        def create(name, dtype, dims, sizes, rows):
            # outputs: one chunk per shard (its worker's); coordinates: written once, one chunk
            return group.create_array(name, shape=(n_slots, *sizes), chunks=(rows, *sizes), dtype=_zarr_dtype(dtype),
                                      fill_value=_FILL[dtype], dimension_names=[SLOT, *dims], compressors=None)

        create(INSTANCE, "i8", (), (), n_slots)[:] = slot_of
        for name, col in inputs.items():
            dtype = {"b": "bool", "i": "i8", "f": "f8"}.get(col.dtype.kind, "str")
            full = np.full(n_slots, _FILL[dtype], dtype=object if dtype == "str" else col.dtype)
            full[valid] = col[slot_of[valid]]
            create(name, dtype, (), (), n_slots)[:] = full.astype(str) if dtype == "str" else full
        for name, (dtype, dims, sizes, _, _) in arrays.items():
            create(name, dtype, dims, sizes, chunk)
        from zarr.codecs import BytesCodec

        group.create_array(FLAG, shape=(len(shards),), chunks=(1,), dtype=bool, fill_value=False,
                           dimension_names=["shard"], compressors=None, serializer=BytesCodec())  # finished_flags
        from .integrity import create_checksums

        meta["checksums"] = create_checksums(group, tmp, arrays, len(shards), [INSTANCE, *inputs])
        # the attributes last: the spec (every factor value) makes the group's metadata large,
        # and zarr rereads it for each array created in the group
        group.update_attributes({"softarm_study": meta, "coordinates": [INSTANCE, *inputs]})
        tmp.rename(self.path)

    def has_output(self, name: str) -> bool:
        """Whether the store has an output array ``name``."""
        meta = _study_attrs(self.path)
        return meta is not None and name in meta.get("outputs", {})

    def finished(self) -> np.ndarray:
        """(n_shards,) bool: the shards whose flag is set."""
        return finished_flags(self.path)


def _study_attrs(path: Path) -> dict | None:
    import zarr

    try:
        group = zarr.open_group(path, mode="r")
        meta = dict(group.attrs).get("softarm_study")
    except Exception:
        return None
    return meta if isinstance(meta, dict) and meta.get("format") == FORMAT else None


def finished_flags(path: Path) -> np.ndarray:
    """(n_shards,) bool: the ``shard_finished`` flags, read from their chunk files directly (one
    byte each, no compressor; zarr's reader takes ~0.3 ms a chunk). A flag's file is absent
    while unset (zarr writes no chunk equal to the fill value, False); one that is not a single
    byte (damaged) reads as unset, so its shard is solved again."""
    import zarr

    n = int(zarr.open_array(Path(path) / FLAG, mode="r").shape[0])
    base = f"{path}/{FLAG}/c"
    out = np.zeros(n, dtype=bool)
    for k in range(n):
        try:
            with open(f"{base}/{k}", "rb", buffering=0) as fh:
                out[k] = fh.read() == b"\x01"
        except FileNotFoundError:
            pass
    return out


# -- writing a shard (in the worker) ---------------------------------------------------------
class ShardWriter:
    """Writes solved shards into a study store (one per worker process and store, cached)."""

    _cache: dict = {}
    _lock = threading.Lock()

    def __init__(self, path: Path):
        import zarr

        self.path = Path(path)
        self.group = zarr.open_group(self.path, mode="r+")
        meta = dict(self.group.attrs)["softarm_study"]
        self.chunk = int(meta["slots_per_shard"])
        self.outputs = {k: tuple(v) for k, v in meta["outputs"].items()}
        self.arrays = {k: self.group[k] for k in self.outputs}
        self.flags = self.group[FLAG]
        from .integrity import checksum_spec

        self.checksum_spec = checksum_spec(meta)
        self.checksums = self.group[self.checksum_spec["array"]] if self.checksum_spec else None

    @classmethod
    def forget(cls, path) -> None:
        """Drop this process's cached writers of the store at ``path`` (its layout changed)."""
        with cls._lock:
            for key in [k for k in cls._cache if k[0] == str(path)]:
                del cls._cache[key]

    @classmethod
    def get(cls, path, inputs_hash: str) -> "ShardWriter":
        key = (str(path), inputs_hash)
        with cls._lock:
            writer = cls._cache.get(key)
            if writer is None:
                writer = cls._cache[key] = ShardWriter(path)
            return writer

    def write(self, index: int, results: dict[str, np.ndarray]) -> None:
        """The shard's outputs (one row per instance), padded to whole chunks, then its flag."""
        sources = {name: (src, part) for name, (_, src, part) in self.outputs.items()}
        missing = sorted({s for s, _ in sources.values()} - set(results))
        extra = sorted(set(results) - {s for s, _ in sources.values()})
        if missing or extra:
            raise ValueError(f"solver outputs {missing or extra} do not match the study's schema "
                             f"({'missing' if missing else 'not declared'})")
        rows = None
        start = index * self.chunk
        for name, arr in self.arrays.items():
            dtype, src, part = self.outputs[name]
            v = np.asarray(results[src])
            if part is not None:
                if v.shape[-1:] != (2,):
                    raise ValueError(f"solver output {src!r} has shape {v.shape}, expected (..., 2)")
                v = v[..., part]
            rows = len(v) if rows is None else rows
            if len(v) != rows or v.ndim != arr.ndim or any(a > b for a, b in zip(v.shape[1:], arr.shape[1:])):
                raise ValueError(f"solver output {src!r} has shape {v.shape}, expected ({rows}, ...) within "
                                 f"{arr.shape[1:]}")
            if rows > self.chunk:
                raise ValueError(f"shard {index} has {rows} rows, more than its {self.chunk} slots")
            block = np.full((self.chunk, *arr.shape[1:]), _FILL[dtype], dtype=object if dtype == "str" else _NP[dtype])
            block[(slice(0, rows), *(slice(0, n) for n in v.shape[1:]))] = v
            arr[start:start + self.chunk] = block.astype(str) if dtype == "str" else block
        if self.checksums is not None:  # the chunk files as written (read back from the page cache), then the flag
            from .integrity import shard_row

            self.checksums[index] = shard_row(self.path, self.checksum_spec["arrays"], self.checksum_spec["ndims"],
                                              index)
        self.flags[index] = True


# -- reading ---------------------------------------------------------------------------------
def _check_dir(out_dir, field: str, with_meta: bool = False):
    if isinstance(out_dir, (str, Path)):
        out_dir = Path(out_dir)
    else:
        raise InputError(field, out_dir, "expected a study's output folder (a path)")
    if out_dir.name == STORE_NAME:
        out_dir = out_dir.parent
    if not out_dir.is_dir():
        raise InputError(field, str(out_dir), "no such folder")
    path = out_dir / STORE_NAME
    meta = _study_attrs(path)
    if meta is None:
        raise InputError(field, str(out_dir), f"not a study: no {STORE_NAME} store written by a softarm study "
                                               "(studies.run_study, softarm study) in it")
    return (path, meta) if with_meta else path


def _finished_or_raise(path: Path, field: str, allow_incomplete: bool) -> np.ndarray:
    flags = finished_flags(path)
    if not allow_incomplete and not flags.all():
        raise InputError(field, str(path.parent),
                         f"the study is not finished: {int(flags.sum())} of {flags.size} shards finished "
                         "(still running, interrupted or failed shards); run it again into the same folder to finish "
                         "it, or pass allow_incomplete=True")
    return flags


def read_columns(out_dir, names=None, *, allow_incomplete: bool = True) -> dict[str, np.ndarray]:
    """Arrays of a study's store in instance order, with NumPy only (no xarray): ``names``
    (default: every array), plus ``finished`` (bool per instance). Text comes back as ``str``.
    The finished shards of those arrays are verified first (:class:`studies.integrity.StudyDamaged`)."""
    import zarr

    from .integrity import CHECKSUMS, StudyDamaged, verify_store

    path = _check_dir(out_dir, "out_dir")
    flags = _finished_or_raise(path, "out_dir", allow_incomplete)
    group = zarr.open_group(path, mode="r")
    meta = dict(group.attrs)["softarm_study"]
    if names is None:
        names = [k for k in group.array_keys() if k not in (INSTANCE, FLAG, CHECKSUMS)]
    check = verify_store(path, flags, [INSTANCE, *names], meta=meta)
    if check.damage:
        raise StudyDamaged(path.parent, check.damage)
    slot_of = np.asarray(group[INSTANCE][:])
    slots = np.flatnonzero(slot_of >= 0)
    slots = slots[np.argsort(slot_of[slots], kind="stable")]
    out = {}
    for name in names:
        a = np.asarray(group[name][:])[slots]
        out[name] = a.astype(object).astype(str) if a.dtype.kind in "OT" else a
    out["finished"] = flags[slots // int(meta["slots_per_shard"])]
    return out


def open_study(out_dir, *, allow_incomplete: bool = False, flat: bool = False, damaged: str = "raise"):
    """A study's results as an :class:`xarray.Dataset`.

    A study with a grid layout (:attr:`studies.core.Study.layout`; a reachability map:
    ``(deactivation, y, x)``) comes on the grid's dimensions, NaN where no instance is (a map's
    targets outside the disc), booleans and integers then as float64
    (:func:`studies.grid.grid_view`; loaded into memory). Otherwise, or with ``flat=True``, the
    dimension is ``instance`` (the study's rows, in its order; lazily loaded), with the factors
    as coordinates along it (pairs as ``NAME_x`` / ``NAME_y``, labelled factors also
    ``NAME_label``). Per-joint profiles (``u``, ``kappa``) have the dimension ``s``, padded with
    NaN beyond a row's N + 1 joints (``resolved_nodes`` gives N); its coordinate is the joints'
    arclength j / N when every row has the same N, else the joint index, with the
    per-row arclengths in ``arclength`` (:func:`studies.grid.with_arclength`). A solver's own
    dimensions follow (``sample`` for a dynamic sweep's tip trajectory). Attributes: the
    study's name, solver, seed, discretization, package version, its full spec (``inputs``),
    fixed inputs, provenance, inputs hash and ``layout``.

    ``ds.drop_dims("s").to_dataframe()`` is the tidy table (of a flat dataset: one row per instance).

    Args:
        out_dir: the study's output folder (``--out``), or its ``study.zarr``.
        allow_incomplete: open a study whose shards are not all finished; their rows hold the
            fill (NaN, -1, False, "") and the variable ``finished`` says which rows are real.
        flat: keep the ``instance`` dimension for a study with a grid layout too.
        damaged: ``"raise"`` (default): a missing or damaged chunk of a finished shard raises
            :class:`studies.integrity.StudyDamaged`; ``"nan"``: read what is intact, the damaged
            variables' rows of those shards NaN (booleans and integers then float64), listed in
            ``ds.attrs["damaged"]`` (shard, variable, kind) and ``ds.attrs["damaged_instances"]``.

    Every finished shard is verified against its checksums first (:mod:`studies.integrity`); a
    store written before checksums opens unverified with an :class:`~studies.integrity.UncheckedStore`
    warning (``softarm study verify --repair`` adds them).

    Raises:
        InputError (field ``out_dir``): no such folder, not a study, or (unless
        ``allow_incomplete``) a study not finished yet, saying how many shards are.
        StudyDamaged (an InputError, field ``out_dir``): damage, naming each variable and shard
            (with ``damaged="nan"`` too for a damaged coordinate, which no row can stand in for).
    """
    import warnings

    import xarray as xr

    from .integrity import NO_CHECKSUMS_NOTE, StudyDamaged, UncheckedStore, verify_store

    if damaged not in ("raise", "nan"):
        raise InputError("damaged", damaged, "expected 'raise' or 'nan'")
    path, meta = _check_dir(out_dir, "out_dir", with_meta=True)
    flags = _finished_or_raise(path, "out_dir", allow_incomplete)
    check = verify_store(path, flags, meta=meta)
    fatal = check.damage if damaged == "raise" else [d for d in check.damage if d.shard is None]
    if fatal:
        raise StudyDamaged(path.parent, fatal)
    if not check.checksummed:
        warnings.warn(f"study store {path.parent} {NO_CHECKSUMS_NOTE}", UncheckedStore, stacklevel=2)
    ds = xr.open_zarr(path, consolidated=False, chunks=None, zarr_format=3)
    meta = dict(ds.attrs["softarm_study"])
    chunk = int(meta["slots_per_shard"])
    for name in sorted({d.variable for d in check.damage}):  # before anything reads the damaged chunks
        var = ds[name]
        ds[name] = xr.Variable(var.dims, _read_intact(path / name, chunk, [d.shard for d in check.damage
                                                                           if d.variable == name]), var.attrs)
    coords = [c for c in ds.attrs.get("coordinates", []) if c in ds.variables]
    slot_of = np.asarray(ds[INSTANCE].values)
    slots = np.flatnonzero(slot_of >= 0)
    slots = slots[np.argsort(slot_of[slots], kind="stable")]
    ds = ds.drop_vars(FLAG).isel({SLOT: slots}).set_coords(coords)
    ds = ds.swap_dims({SLOT: INSTANCE})
    # variable-length strings (NumPy's StringDType) -> Python str objects, as xarray and pandas use
    text = [name for name, var in ds.variables.items() if var.dtype.kind == "T"]
    ds = ds.assign({k: ds[k].astype(object) for k in text if k not in ds.coords})
    ds = ds.assign_coords({k: ds[k].astype(object) for k in text if k in ds.coords})
    # in the study's order: the factors, then the solver's outputs as the schema lists them
    outputs = [k for k in meta.get("outputs", {}) if k in ds.data_vars]
    ds = xr.Dataset({k: ds.variables[k] for k in outputs},
                    coords={k: ds.variables[k] for k in [INSTANCE, *coords] if k in ds.variables})
    if allow_incomplete:
        ds["finished"] = (INSTANCE, flags[slots // int(meta["slots_per_shard"])])
    meta.pop("format", None)
    meta.pop("outputs", None)
    meta.pop("slots_per_shard", None)
    meta["checksums"] = "crc32 of every shard's chunks" if check.checksummed else "none"
    if check.damage:
        meta["damaged"] = [d.as_dict() for d in check.damage]
        bad = np.isin(np.arange(slot_of.size) // chunk, check.shards) & (slot_of >= 0)
        meta["damaged_instances"] = np.sort(slot_of[bad]).tolist()
    ds.attrs = meta
    from .grid import grid_view, with_arclength

    ds = with_arclength(ds)
    return ds if flat or not meta.get("layout") else grid_view(ds)


def _read_intact(path: Path, chunk: int, bad_shards) -> np.ndarray:
    """An array of the store read shard by shard, skipping ``bad_shards`` (their rows NaN)."""
    import zarr

    arr = zarr.open_array(path, mode="r")
    kind = np.dtype(arr.dtype).kind if not isinstance(arr.dtype, str) else "T"
    dtype = np.float64 if kind in "biuf" else object
    out = np.full(arr.shape, np.nan, dtype=dtype)
    bad = set(int(b) for b in bad_shards)
    for k in range(arr.shape[0] // chunk):
        if k not in bad:
            block = np.asarray(arr[k * chunk:(k + 1) * chunk])
            out[k * chunk:(k + 1) * chunk] = block.astype(object) if dtype is object else block
    return out


def tidy_table(ds):
    """The one-row-per-instance table (a pandas DataFrame) of a dataset from :func:`open_study`:
    every variable along ``instance`` alone (profiles and other extra dimensions left out). Of a
    dataset on a grid: one row per grid point that holds an instance, indexed by ``instance``,
    with the grid's coordinates as columns."""
    from .grid import layout_of

    grid = [a["dim"] for a in layout_of(ds)] if INSTANCE not in ds.dims else []
    keep = grid or [INSTANCE]
    extra = [d for d in ds.dims if d not in keep]
    flat = ds.drop_dims(extra) if extra else ds
    if grid:
        table = flat.to_dataframe().reset_index()
        table = table[table[INSTANCE] >= 0].set_index(INSTANCE).sort_index()
        return table[grid + [k for k in flat.coords if k not in grid and k != INSTANCE] + list(flat.data_vars)]
    columns = [k for k in flat.coords if k != INSTANCE] + list(flat.data_vars)
    return flat.to_dataframe()[columns]


def export_csv(source, path) -> Path:
    """Write the tidy table of a study (its folder, or a dataset from :func:`open_study`) as CSV.

    For spreadsheets: one row per instance, the factors then the scalar outputs. Written to a
    temporary file and renamed. Returns the path.
    """
    import os
    import tempfile

    ds = open_study(source, allow_incomplete=True, flat=True) if isinstance(source, (str, Path)) else source
    table = tidy_table(ds)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", newline="") as f:
            table.to_csv(f)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path
