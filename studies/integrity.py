"""A study store's checksums: each finished shard's chunk files carry a CRC-32, checked on open,
on resume and by ``softarm study verify``.

**What is stored.** The array ``shard_checksums`` (shard, array), one chunk (row) per shard,
holds for every output array the CRC-32 (``zlib.crc32``) of the bytes of that shard's chunk
file exactly as it lies on disk, or :data:`NO_CHUNK` where zarr wrote no file (a chunk that is
all fill value, which zarr skips). The worker that writes a shard writes its arrays, then
reads the chunk files back (from the page cache) for the row, then sets the shard's
``shard_finished`` flag: a row exists for every shard finished since checksums exist. The
coordinates (written once by the driver when it creates the store) have their CRC-32s in the
group attributes (``softarm_study.checksums.coordinates``).

Why a digest per shard and not Zarr v3's ``crc32c`` codec: a codec cannot see a deleted chunk
(zarr reads a missing chunk as the fill value, and a chunk equal to the fill value is
legitimately never written), so a record of what each shard wrote is needed anyway; a codec's
mismatch surfaces as a bare ``ValueError`` inside a read, naming neither the variable nor the
shard; and a store written without the codec could only be upgraded by rewriting every chunk,
while the digest array is added beside the data. Checking compares bytes, without decoding.

**Damage.** For a finished shard and an array: ``missing`` (the row names a chunk file that is
not there), ``checksum mismatch`` (the bytes differ: overwritten, truncated, or a file where
none was written), ``no checksum`` (a finished shard without a row, e.g. written by an older
version into an upgraded store). A store without the array (written before checksums) can
only be checked by decoding (:func:`verify_store` with ``deep=True``): ``unreadable`` chunks.
"""

from __future__ import annotations

import dataclasses
import os
import zlib
from pathlib import Path

import numpy as np

from warp_softarm.errors import InputError

#: The checksum array (shard, array) int64 of a store.
CHECKSUMS = "shard_checksums"
#: A checksum entry: zarr wrote no chunk file (all fill value).
NO_CHUNK = -1
#: A checksum entry (the array's fill): no checksum recorded for this shard.
NO_CHECKSUM = -2
ALGORITHM = "crc32"
#: Threads reading and checksumming chunk files when verifying (zlib.crc32 releases the GIL on
#: large buffers, and so do file reads).
_THREADS = 4


@dataclasses.dataclass(frozen=True, order=True)
class Damage:
    """One damaged chunk: ``shard`` (None: a coordinate, written by the driver), ``variable``,
    and ``kind``: ``missing``, ``checksum mismatch``, ``unreadable`` or ``no checksum``."""

    shard: int | None
    variable: str
    kind: str

    def as_dict(self) -> dict:
        return {"shard": self.shard, "variable": self.variable, "kind": self.kind}


def describe(damage: list[Damage], limit: int = 8) -> str:
    """``shard 3: cost (missing), tip_x (checksum mismatch); coordinates: target_x (missing)``."""
    by_shard: dict = {}
    for d in sorted(damage, key=lambda d: (d.shard is None, d.shard or 0, d.variable)):
        by_shard.setdefault(d.shard, []).append(f"{d.variable} ({d.kind})")
    parts = [f"{'coordinates' if s is None else f'shard {s}'}: {', '.join(v)}" for s, v in by_shard.items()]
    more = f"; and {len(parts) - limit} more shards" if len(parts) > limit else ""
    return "; ".join(parts[:limit]) + more


class StudyDamaged(InputError):
    """A study store with missing or damaged chunks of finished shards.

    Attributes:
        damage: the :class:`Damage` found (shard, variable, kind).
        shards: the damaged shards (sorted; coordinates not included).
    """

    exit_code = 1  # a data failure, not a bad argument

    def __init__(self, out_dir, damage: list[Damage]):
        self.damage = sorted(damage, key=lambda d: (d.shard is None, d.shard or 0, d.variable))
        self.shards = sorted({d.shard for d in damage if d.shard is not None})
        n = len(self.shards)
        super().__init__("out_dir", str(out_dir),
                         f"the study store is damaged: {describe(self.damage)}. "
                         f"{n} shard{'s' if n != 1 else ''} to solve again: rerun the study into the same folder "
                         "or `softarm study verify --repair --out DIR`; open_study(DIR, damaged='nan') reads the rest")


@dataclasses.dataclass
class Verification:
    """What :func:`verify_store` found: ``damage``, whether the store has checksums
    (``checksummed``), and the shards it checked."""

    damage: list
    checksummed: bool
    checked: int

    @property
    def shards(self) -> list[int]:
        return sorted({d.shard for d in self.damage if d.shard is not None})


NO_CHECKSUMS_NOTE = ("carries no checksums (written before they existed): damage can only be found by decoding "
                     "(`softarm study verify`), a deleted chunk not at all; `softarm study verify --repair --out DIR` "
                     "adds them")


class UncheckedStore(UserWarning):
    """Warned by :func:`studies.open_study` for a store written before checksums."""


def chunk_key(shard: int, ndim: int) -> str:
    """The chunk file of ``shard`` in an array chunked one shard per chunk along ``slot``
    (Zarr v3 default chunk key encoding, ``/`` separator): ``c/3`` or ``c/3/0``."""
    return "/".join(["c", str(int(shard))] + ["0"] * (ndim - 1))


def file_checksum(path: Path) -> int:
    """CRC-32 of a chunk file's bytes, :data:`NO_CHUNK` when there is no file."""
    try:
        with open(path, "rb") as fh:
            return zlib.crc32(fh.read())
    except FileNotFoundError:
        return NO_CHUNK


def shard_row(store: Path, names: list[str], ndims: list[int], shard: int) -> np.ndarray:
    """The checksum row of one shard: its chunk file's CRC-32 in each array of ``names``."""
    return np.asarray([file_checksum(Path(store) / n / chunk_key(shard, d)) for n, d in zip(names, ndims)],
                      dtype=np.int64)


def checksum_spec(meta: dict) -> dict | None:
    """The store's checksum description (``softarm_study.checksums``), None for an older store."""
    spec = meta.get("checksums")
    return spec if isinstance(spec, dict) and spec.get("algorithm") == ALGORITHM else None


def create_checksums(group, store: Path, outputs: dict, n_shards: int, coordinates: list[str]) -> dict:
    """Add the checksum array to a store (new or old) and return the attribute entry:
    ``{algorithm, array, arrays, ndims, coordinates: {name: crc}}``."""
    names = list(outputs)
    ndims = [int(group[n].ndim) for n in names]
    for n, d in zip(names, ndims):  # the chunk files this module reads are zarr's own keys
        assert group[n].metadata.encode_chunk_key((1,) + (0,) * (d - 1)) == chunk_key(1, d), n
    from zarr.codecs import BytesCodec

    group.create_array(CHECKSUMS, shape=(n_shards, max(1, len(names))), chunks=(1, max(1, len(names))),
                       dtype=np.int64, fill_value=NO_CHECKSUM, dimension_names=["shard", "checksummed_array"],
                       compressors=None, serializer=BytesCodec(endian="little"))  # what read_rows reads
    coords = {c: file_checksum(Path(store) / c / chunk_key(0, 1)) for c in coordinates}  # (slot,), one chunk
    return {"algorithm": ALGORITHM, "array": CHECKSUMS, "arrays": names, "ndims": ndims, "coordinates": coords}


def _meta(path: Path) -> dict:
    import zarr

    return dict(dict(zarr.open_group(path, mode="r").attrs)["softarm_study"])


def read_rows(path: Path, n_shards: int, width: int) -> list[list[int]]:
    """The checksum rows, read from their chunk files directly (int64 little endian, no
    compressor: the array as :func:`create_checksums` makes it; zarr's own reader takes ~0.3 ms
    a chunk, 0.7 s for a grid-600 map's 2,212 rows). A row whose file is absent, or of the wrong
    size (damaged), is all :data:`NO_CHECKSUM`: its shard is reported and solved again."""
    base = f"{path}/{CHECKSUMS}/c"
    empty = [NO_CHECKSUM] * width
    rows = []
    for k in range(n_shards):
        try:
            with open(f"{base}/{k}/0", "rb", buffering=0) as fh:
                raw = fh.read()
        except FileNotFoundError:
            rows.append(empty)
            continue
        rows.append(np.frombuffer(raw, dtype="<i8").tolist() if len(raw) == 8 * width else empty)
    return rows


def verify_store(path, flags: np.ndarray | None = None, names=None, *, deep: bool = False,
                 meta: dict | None = None) -> Verification:
    """Check every finished shard of the store at ``path`` (``.../study.zarr``).

    Args:
        flags: the finished flags (default: read them); only finished shards are checked.
        names: check only these arrays (default: every output and coordinate).
        deep: for a store without checksums, decode every chunk of the finished shards
            (``unreadable`` damage); with checksums this changes nothing.
        meta: the store's ``softarm_study`` attributes, when the caller has read them already
            (a map's spec lists every target: ~1 s to parse for grid 600).

    Returns:
        A :class:`Verification` (an empty ``damage`` list: intact).
    """
    from .store import finished_flags

    path = Path(path)
    meta = _meta(path) if meta is None else meta
    flags = finished_flags(path) if flags is None else np.asarray(flags, dtype=bool)
    shards = np.flatnonzero(flags)
    spec = checksum_spec(meta)
    wanted = None if names is None else set(names)
    damage: list[Damage] = []
    if spec is None:
        if deep:
            damage = _decode_check(path, meta, shards, wanted)
        return Verification(damage, False, int(shards.size))
    for name, crc in spec.get("coordinates", {}).items():
        if wanted is not None and name not in wanted:
            continue
        got = file_checksum(path / name / chunk_key(0, 1))  # coordinates: (slot,), one chunk
        if got != crc:
            damage.append(Damage(None, name, "missing" if got == NO_CHUNK else "checksum mismatch"))
    cols = [(j, n, d) for j, (n, d) in enumerate(zip(spec["arrays"], spec["ndims"])) if wanted is None or n in wanted]
    if not cols or not shards.size:
        return Verification(damage, True, int(shards.size))
    rows = read_rows(path, flags.size, len(spec["arrays"]))
    prefix = str(path)
    tails = {d: "/0" * (d - 1) for _, _, d in cols}

    def check(batch):  # plain strings and lists: ~40 us a chunk file, most of it the read and the CRC
        out = []
        for k in batch:
            row = rows[k]
            for j, n, d in cols:
                want = row[j]
                if want == NO_CHECKSUM:
                    out.append(Damage(k, n, "no checksum"))
                    continue
                try:
                    with open(f"{prefix}/{n}/c/{k}{tails[d]}", "rb", buffering=0) as fh:
                        got = zlib.crc32(fh.read())
                except FileNotFoundError:
                    got = NO_CHUNK
                if got != want:
                    out.append(Damage(k, n, "missing" if got == NO_CHUNK else "checksum mismatch"))
        return out

    ks = [int(k) for k in shards]
    threads = min(_THREADS, os.cpu_count() or 1) if len(ks) * len(cols) > 256 else 1
    if threads > 1:  # a few long batches: the reads and CRCs overlap, the pool's overhead does not add up
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=threads) as pool:
            found = [d for part in pool.map(check, [ks[i::threads] for i in range(threads)]) for d in part]
    else:
        found = check(ks)
    damage += [d for d in found if d is not None]
    return Verification(damage, True, int(shards.size))


def _decode_check(path: Path, meta: dict, shards: np.ndarray, wanted) -> list[Damage]:
    """A store without checksums: decode each finished shard's chunk of every output."""
    import zarr

    chunk = int(meta["slots_per_shard"])
    out = []
    for name in meta.get("outputs", {}):
        if wanted is not None and name not in wanted:
            continue
        arr = zarr.open_array(path / name, mode="r")
        for k in shards:
            try:
                arr[int(k) * chunk:(int(k) + 1) * chunk]
            except Exception:  # zarr's decode errors (ValueError, ...) are the damage
                out.append(Damage(int(k), name, "unreadable"))
    return out


def unflag(path, shards) -> None:
    """Mark ``shards`` unfinished (a resume solves them again), their checksum rows cleared."""
    import zarr

    path = Path(path)
    flags = zarr.open_array(path / "shard_finished", mode="r+")
    spec = checksum_spec(_meta(path))
    table = zarr.open_array(path / spec["array"], mode="r+") if spec else None
    for k in sorted({int(s) for s in shards}):
        flags[k] = False
        if table is not None:
            table[k] = np.full(table.shape[1], NO_CHECKSUM, dtype=np.int64)


def upgrade(path) -> int:
    """Add checksums to a store written before them: the current bytes of every finished shard
    (check it first: ``verify_store(path, deep=True)``). Returns the shards checksummed."""
    import zarr

    from .store import ShardWriter, finished_flags

    path = Path(path)
    group = zarr.open_group(path, mode="r+")
    meta = dict(dict(group.attrs)["softarm_study"])
    if checksum_spec(meta) is not None:
        return 0
    flags = finished_flags(path)
    coordinates = [c for c in dict(group.attrs).get("coordinates", []) if c in group]
    spec = create_checksums(group, path, meta["outputs"], flags.size, coordinates)
    table = group[CHECKSUMS]
    for k in np.flatnonzero(flags):
        table[int(k)] = shard_row(path, spec["arrays"], spec["ndims"], int(k))
    meta["checksums"] = spec
    group.update_attributes({"softarm_study": meta})
    ShardWriter.forget(path)  # a cached writer of this process knew the store without checksums
    return int(flags.sum())
