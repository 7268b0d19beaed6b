"""Studies as data: factors, their product or zip, instances, shards and the inputs hash.

A study is a tree of factors. A :class:`Factor` is one named input with a list of values (a
value may be a number, a string or a short list, e.g. a target ``(x, y)``); :class:`Product`
and :class:`Zip` combine factors (the Cartesian product, or element-wise for equal lengths).
Expanding a study gives its *instances*: one dict of input values per row of the dataset,
in a fixed order (the first factor of a product varies slowest). Instances are then grouped
into *shards*: rows that share every input the solver needs as one batch (everything but
the solver's per-row inputs, e.g. the target of a reach solve) are cut into chunks of at most
``shard_size`` rows, and each shard is solved by one batched solver call. The grouping and
the chunking depend only on the study, so a shard means the same rows in every run: that is
what makes resuming and the one-process / many-process / cluster runs agree.

No physics here; the solvers live in :mod:`studies.solvers`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
from typing import Any, Iterable, Sequence

import numpy as np

from warp_softarm.errors import InputError

DEFAULT_SHARD_SIZE = 512
MAX_INSTANCES = 10_000_000


def _canonical(value: Any):
    """A JSON-able, hash-stable form of a factor value (tuples -> lists, numpy -> Python)."""
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_canonical(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _canonical(v) for k, v in sorted(value.items())}
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        if not math.isfinite(v):
            raise InputError("study.factors", value, "factor values must be finite")
        return v
    if value is None or isinstance(value, str):
        return value
    raise InputError("study.factors", value, "factor values must be numbers, strings, lists or dicts")


@dataclasses.dataclass(frozen=True)
class Factor:
    """One input of a study and the values it takes.

    Attributes:
        name: input name the solver reads (e.g. ``target``, ``deactivation``, ``tau``).
        values: the values, in order; JSON-able (numbers, strings, lists).
        labels: optional short labels of the values for tables and figures (same length).
    """

    name: str
    values: tuple
    labels: tuple | None = None

    def __init__(self, name: str, values: Iterable, labels: Sequence[str] | None = None):
        if not isinstance(name, str) or not name.isidentifier():
            raise InputError("study.factors.name", name, "a factor name must be an identifier")
        vals = tuple(_canonical(v) for v in values)
        if not vals:
            raise InputError(f"study.factors.{name}", [], "a factor needs at least one value")
        if labels is not None:
            labels = tuple(str(x) for x in labels)
            if len(labels) != len(vals):
                raise InputError(f"study.factors.{name}.labels", list(labels),
                                 f"need one label per value ({len(vals)})")
        object.__setattr__(self, "name", name)
        object.__setattr__(self, "values", vals)
        object.__setattr__(self, "labels", labels)

    @property
    def names(self) -> tuple[str, ...]:
        return (self.name,)

    def __len__(self) -> int:
        return len(self.values)

    def rows(self) -> list[dict]:
        return [{self.name: v} for v in self.values]

    def spec(self) -> dict:
        out = {"factor": self.name, "values": list(self.values)}
        if self.labels is not None:
            out["labels"] = list(self.labels)
        return out


class _Combination:
    def __init__(self, *parts):
        if not parts:
            raise InputError("study.factors", [], f"{type(self).__name__} needs at least one factor")
        for p in parts:
            if not isinstance(p, (Factor, _Combination)):
                raise InputError("study.factors", p, "expected Factor, Product or Zip")
        names = [n for p in parts for n in p.names]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise InputError(f"study.factors.{dup[0]}", dup, "a factor appears twice")
        self.parts = tuple(parts)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(n for p in self.parts for n in p.names)

    def labels(self) -> dict[str, tuple]:
        out = {}
        for p in self.parts:
            if isinstance(p, Factor):
                if p.labels is not None:
                    out[p.name] = (p.values, p.labels)
            else:
                out.update(p.labels())
        return out


class Product(_Combination):
    """All combinations of the parts; the first part varies slowest."""

    def __len__(self) -> int:
        return math.prod(len(p) for p in self.parts)

    def rows(self) -> list[dict]:
        if len(self) > MAX_INSTANCES:
            raise InputError("study.factors", len(self), f"more than {MAX_INSTANCES} instances")
        out = []
        for combo in itertools.product(*(p.rows() for p in self.parts)):
            row = {}
            for r in combo:
                row.update(r)
            out.append(row)
        return out

    def spec(self) -> dict:
        return {"product": [p.spec() for p in self.parts]}


class Zip(_Combination):
    """Element-wise combination of parts of equal length (a list of instances)."""

    def __init__(self, *parts):
        super().__init__(*parts)
        lengths = [len(p) for p in self.parts]
        if len(set(lengths)) != 1:
            raise InputError(f"study.factors.{self.parts[-1].names[0]}", lengths,
                             "zipped factors need equal lengths")

    def __len__(self) -> int:
        return len(self.parts[0])

    def rows(self) -> list[dict]:
        out = []
        for combo in zip(*(p.rows() for p in self.parts)):
            row = {}
            for r in combo:
                row.update(r)
            out.append(row)
        return out

    def spec(self) -> dict:
        return {"zip": [p.spec() for p in self.parts]}


def factors_from_spec(spec) -> Factor | Product | Zip:
    """Inverse of ``.spec()``: a factor tree from its JSON form (for study files)."""
    if not isinstance(spec, dict):
        raise InputError("study.factors", spec, "expected {factor, values}, {product: [...]} or {zip: [...]}")
    if "factor" in spec:
        if "values" not in spec:
            raise InputError(f"study.factors.{spec['factor']}.values", None, "missing")
        return Factor(spec["factor"], spec["values"], spec.get("labels"))
    for key, cls in (("product", Product), ("zip", Zip)):
        if key in spec:
            parts = spec[key]
            if not isinstance(parts, list):
                raise InputError(f"study.factors.{key}", parts, "expected a list of factors")
            return cls(*(factors_from_spec(p) for p in parts))
    raise InputError("study.factors", spec, "expected {factor, values}, {product: [...]} or {zip: [...]}")


@dataclasses.dataclass(frozen=True)
class GridAxis:
    """One dimension of a study whose instances lie on a grid (see :attr:`Study.layout`).

    Attributes:
        dim: the dimension's name in the dataset (e.g. ``x``); its coordinate holds ``values``.
        column: the store column whose value places an instance on this axis (e.g. ``target_x``,
            or a factor's own name such as ``deactivation``).
        values: every point of the axis, in order, including points no instance sits on (a
            reachability map's square grid around its disc of targets).
        long_name: what the axis is, for labels (``target x``); empty: the column's name.
    """

    dim: str
    column: str
    values: tuple
    long_name: str = ""

    def __init__(self, dim: str, column: str, values: Iterable, long_name: str = ""):
        if not isinstance(dim, str) or not dim.isidentifier():
            raise InputError("study.layout.dim", dim, "a grid dimension's name must be an identifier")
        vals = tuple(_canonical(v) for v in values)
        if not vals or len(set(map(repr, vals))) != len(vals):
            raise InputError(f"study.layout.{dim}", list(vals), "a grid axis needs distinct values")
        object.__setattr__(self, "dim", dim)
        object.__setattr__(self, "column", str(column))
        object.__setattr__(self, "values", vals)
        object.__setattr__(self, "long_name", str(long_name))

    def spec(self) -> dict:
        return {"dim": self.dim, "column": self.column, "values": list(self.values), "long_name": self.long_name}


@dataclasses.dataclass(frozen=True)
class Shard:
    """A batch of instances solved by one solver call.

    Attributes:
        index: shard number (file ``shards/shard_{index:05d}.npz``).
        instances: row numbers of the dataset in this shard, shape (B,), int64, increasing.
    """

    index: int
    instances: np.ndarray

    @property
    def filename(self) -> str:
        return f"shard_{self.index:05d}.npz"


@dataclasses.dataclass
class Study:
    """A study: a solver, its factors, fixed inputs, sharding and seed.

    Attributes:
        name: study name (e.g. ``reachability-map``); recorded in the provenance.
        solver: key of :data:`studies.solvers.SOLVERS` (``reach``, ``equilibrium``).
        factors: the factor tree; its expansion gives one instance per row.
        fixed: inputs shared by every instance (a factor of the same name overrides).
        shard_size: most instances per solver call.
        seed: seed passed to every solver call (multi-start draws); part of the inputs.
        layout: the grid the instances lie on, one :class:`GridAxis` per dimension, or empty
            (a list of instances). With a layout, :func:`studies.open_study` gives the dataset on
            those dimensions (points without an instance hold NaN); ``flat=True`` keeps
            ``instance``. How the results are shown, not an input: not part of the inputs hash.
    """

    name: str
    solver: str
    factors: Factor | Product | Zip
    fixed: dict = dataclasses.field(default_factory=dict)
    shard_size: int = DEFAULT_SHARD_SIZE
    seed: int = 0
    layout: tuple = ()

    def __post_init__(self):
        from .solvers import get_solver

        self._solver = get_solver(self.solver)
        if isinstance(self.shard_size, bool) or not isinstance(self.shard_size, (int, np.integer)) \
                or self.shard_size < 1:
            raise InputError("study.shard_size", self.shard_size, "expected an integer >= 1")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise InputError("study.seed", self.seed, "expected an integer >= 0")
        self.fixed = {k: _canonical(v) for k, v in self.fixed.items()}
        self.layout = tuple(self.layout)
        if any(not isinstance(a, GridAxis) for a in self.layout):
            raise InputError("study.layout", self.layout, "expected a list of GridAxis")
        dims = [a.dim for a in self.layout]
        if len(set(dims)) != len(dims):
            raise InputError("study.layout", dims, "a grid dimension appears twice")
        names = set(self.factors.names) | set(self.fixed)
        unknown = sorted(names - set(self._solver.inputs))
        if unknown:
            raise InputError(f"study.factors.{unknown[0]}", unknown[0],
                             f"not an input of solver {self.solver!r} (inputs: {', '.join(self._solver.inputs)})")
        self._rows = None

    # -- expansion -------------------------------------------------------------------------
    def instances(self) -> list[dict]:
        """Every instance's full inputs (fixed values, then factors), in dataset order."""
        if self._rows is None:
            self._expand()
        return self._rows

    def _expand(self) -> None:
        """Rows, their batch keys, and validation: the full check once per batch key when the
        solver can check per-row inputs alone (``validate_row``), else every row in full."""
        fixed = self.fixed
        per_row = set(self._solver.per_row)
        shared = [k for k in dict.fromkeys([*fixed, *self.factors.names]) if k not in per_row]
        validate, validate_row = self._solver.validate, self._solver.validate_row
        rows, keys, seen = [], [], set()
        reprs: dict[tuple, str] = {}  # ids of the shared value objects -> their repr
        for r in self.factors.rows():
            row = {**fixed, **r}
            # repr of the shared values in a fixed order: the same grouping as the canonical JSON
            # of those inputs (values are canonical: 1, 1.0 and True stay distinct), much cheaper.
            # Rows of a product share the value objects, so the repr is cached by their ids (the
            # objects live in the rows, so an id is not reused during the expansion).
            values = tuple(map(row.get, shared))
            ids = tuple(map(id, values))
            key = reprs.get(ids)
            if key is None:
                key = reprs[ids] = repr(values)
            if validate_row is None or key not in seen:
                validate(row)
                seen.add(key)
            else:
                validate_row(row)
            rows.append(row)
            keys.append(key)
        self._rows, self._keys = rows, keys

    def __len__(self) -> int:
        return len(self.factors)

    def shards(self) -> list[Shard]:
        """Instances grouped by their batch key, then cut into chunks of ``shard_size``."""
        groups: dict[str, list[int]] = {}
        self.instances()
        for i, key in enumerate(self._keys):
            groups.setdefault(key, []).append(i)
        shards = []
        for ids in groups.values():
            for start in range(0, len(ids), self.shard_size):
                shards.append(Shard(len(shards), np.asarray(ids[start:start + self.shard_size], dtype=np.int64)))
        return shards

    # -- provenance ------------------------------------------------------------------------
    def spec(self) -> dict:
        """Everything that defines the study's results (hashed for resume)."""
        return {"name": self.name, "solver": self.solver, "factors": self.factors.spec(),
                "fixed": dict(sorted(self.fixed.items())), "shard_size": int(self.shard_size),
                "seed": int(self.seed), "solver_version": self._solver.version}

    def inputs_hash(self) -> str:
        text = json.dumps(self.spec(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @classmethod
    def from_spec(cls, spec: dict) -> "Study":
        """A study from its JSON/TOML form (``softarm study sweep --spec FILE``)."""
        if not isinstance(spec, dict):
            raise InputError("study", spec, "expected a table")
        known = {"name", "solver", "factors", "fixed", "shard_size", "seed", "solver_version"}
        extra = sorted(set(spec) - known)
        if extra:
            raise InputError(f"study.{extra[0]}", spec[extra[0]], f"unknown key (known: {', '.join(sorted(known))})")
        for key in ("solver", "factors"):
            if key not in spec:
                raise InputError(f"study.{key}", None, "missing")
        return cls(name=str(spec.get("name", "sweep")), solver=spec["solver"],
                   factors=factors_from_spec(spec["factors"]), fixed=dict(spec.get("fixed", {})),
                   shard_size=spec.get("shard_size", DEFAULT_SHARD_SIZE), seed=spec.get("seed", 0))
