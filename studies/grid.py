"""A study's dataset on its natural axes: the grid view and the joints' arclengths.

Both take the flat dataset :func:`studies.open_study` reads (dimension ``instance``) and return
a new one; the store is not touched. :func:`grid_view` puts the instances of a study with a
layout (:attr:`studies.core.Study.layout`, e.g. a reachability map: deactivation x y x x) on
the layout's dimensions; :func:`with_arclength` gives the per-joint dimension ``s`` the joints'
arclengths s_j = j / N as its coordinate.
"""

from __future__ import annotations

import math

import numpy as np

INSTANCE = "instance"
JOINTS = "s"


def layout_of(ds) -> list[dict]:
    """The layout recorded with a study (``ds.attrs["layout"]``), a list of axis specs, or []."""
    return list(ds.attrs.get("layout") or [])


def _positions(column: np.ndarray, values: list, name: str) -> np.ndarray:
    """Index of each entry of ``column`` in the axis ``values`` (exact: the store holds the values
    the layout was built from)."""
    lookup = {v: i for i, v in enumerate(values)}
    try:
        return np.fromiter((lookup[v] for v in column.tolist()), dtype=np.int64, count=len(column))
    except KeyError as exc:
        raise ValueError(f"study layout: {name} = {exc.args[0]!r} of an instance is not on its grid axis") from None


def _fill_dtype(dtype: np.dtype) -> tuple[np.dtype, object]:
    """The dtype and fill of a variable on a grid with points that hold no instance."""
    if dtype.kind == "f":
        return dtype, np.nan
    if dtype.kind in "biu":
        return np.dtype(np.float64), np.nan  # booleans become 1.0 / 0.0: means over the grid stay fractions
    return np.dtype(object), np.nan


def grid_view(ds, layout: list[dict] | None = None):
    """``ds`` (flat, from :func:`studies.open_study` with ``flat=True``) on its layout's dimensions.

    Every variable along ``instance`` gets the layout's dimensions in its place (for a
    reachability map: ``(deactivation, y, x)``, then its own, e.g. ``s``). Grid points that hold
    no instance (a map's targets outside the disc) are NaN, and then booleans and integers are
    float64 (1.0 / 0.0 / NaN), so ``ds.reached.mean(["x", "y"])`` is the fraction of the
    instances. ``instance`` becomes a coordinate on the grid (-1 where none). The columns that
    place an instance on an axis (``target_x``, ``target_y``) are the dimensions' coordinates;
    another coordinate that depends on one axis only (``deactivation_label``) is laid along it.

    Args:
        ds: a flat study dataset.
        layout: the axis specs (``GridAxis.spec()``); default: ``ds.attrs["layout"]``.

    Raises:
        ValueError: the study has no layout, an instance is not on the grid, or two instances
            sit on one grid point.
    """
    import xarray as xr

    axes = list(layout) if layout is not None else layout_of(ds)
    if not axes:
        raise ValueError("study has no grid layout: its dataset stays along 'instance'")
    if INSTANCE not in ds.dims:
        raise ValueError("grid_view expects a flat study dataset (dimension 'instance'); open it with flat=True")
    dims = tuple(a["dim"] for a in axes)
    shape = tuple(len(a["values"]) for a in axes)
    points = math.prod(shape)
    pos = [_positions(np.asarray(ds[a["column"]].values), list(a["values"]), a["column"]) for a in axes]
    flat = np.ravel_multi_index(pos, shape) if pos else np.zeros(ds.sizes[INSTANCE], dtype=np.int64)
    if flat.size and np.bincount(flat, minlength=points).max() > 1:
        raise ValueError(f"study layout: two instances on one grid point of {dims}")
    holes = flat.size < points

    def scatter(var):
        data = np.asarray(var.values)
        dtype, fill = _fill_dtype(data.dtype) if holes else (data.dtype, None)
        out = np.empty((points, *data.shape[1:]), dtype=dtype)
        if holes:
            out[...] = fill
        out[flat] = data
        return out.reshape(*shape, *data.shape[1:])

    def along_one_axis(var):
        """(k, values) when ``var`` (dims instance, ...) is a function of axis k alone, else None."""
        data = np.asarray(var.values)
        for k, p in enumerate(pos):
            first = np.full(shape[k], -1, dtype=np.int64)
            at, rows = np.unique(p, return_index=True)
            first[at] = rows  # the first instance at each point of axis k
            taken = first[p]
            same = data == data[taken]
            if data.dtype.kind == "f":
                same |= np.isnan(data) & np.isnan(data[taken])
            if np.all(same):
                have = first >= 0
                dtype, fill = _fill_dtype(data.dtype) if not have.all() else (data.dtype, None)
                out = np.empty((shape[k], *data.shape[1:]), dtype=dtype)
                if fill is not None:
                    out[...] = fill
                out[have] = data[first[have]]
                return k, out
        return None

    placed = {a["column"] for a in axes}
    coords = {a["dim"]: xr.Variable(a["dim"], np.asarray(a["values"], dtype=object if isinstance(a["values"][0], str)
                                                          else None),
                                    {"long_name": a.get("long_name") or a["column"]})
              for a in axes}
    index = np.full(points, -1, dtype=np.int64)
    index[flat] = np.asarray(ds[INSTANCE].values)
    coords[INSTANCE] = xr.Variable(dims, index.reshape(shape), {"long_name": "instance (-1: no instance here)"})
    for name, var in ds.coords.items():
        if name in coords or name in placed or name == INSTANCE:
            continue
        if INSTANCE not in var.dims:
            coords[name] = var.variable
            continue
        rest = var.dims[1:]
        one = along_one_axis(var)
        if one is not None:
            coords[name] = xr.Variable((dims[one[0]], *rest), one[1], var.attrs)
        else:
            coords[name] = xr.Variable((*dims, *rest), scatter(var), var.attrs)
    data_vars = {}
    for name, var in ds.data_vars.items():
        if var.dims[:1] == (INSTANCE,):
            data_vars[name] = xr.Variable((*dims, *var.dims[1:]), scatter(var), var.attrs)
        else:
            data_vars[name] = var.variable
    return xr.Dataset(data_vars, coords=coords, attrs=dict(ds.attrs))


def with_arclength(ds):
    """``ds`` with the joints' arclengths s_j = j / N as the coordinate of its ``s`` dimension.

    N is each row's ``resolved_nodes`` (rows of unfinished shards, N = -1, are ignored). When
    every row has the same N, ``s`` is indexed by the arclengths (``ds.u.sel(s=0.5)``); when the
    rows differ (the paper's Test 4 runs N = 48, Tests 1-3 N = 50), ``s`` keeps the joint index
    and the coordinate ``arclength`` gives s_j = j / N per row (NaN past the row's N + 1 joints).
    """
    if JOINTS not in ds.dims:
        return ds
    size = ds.sizes[JOINTS]
    nodes = np.asarray(ds["resolved_nodes"].values) if "resolved_nodes" in ds.variables else np.array([], int)
    known = np.unique(nodes[nodes >= 1])
    if known.size == 1 and int(known[0]) + 1 == size:
        ds = ds.assign_coords({JOINTS: np.linspace(0.0, 1.0, size)})
        ds[JOINTS].attrs["long_name"] = "arclength s (joint j at s = j / N, arm length 1)"
        return ds
    ds = ds.assign_coords({JOINTS: np.arange(size)})
    ds[JOINTS].attrs["long_name"] = "joint index j (arclength in the coordinate 'arclength')"
    if known.size:
        j = np.arange(size, dtype=np.float64)
        rows = np.full((known.size + 1, size), np.nan)  # one row per N (and a NaN row for unfinished ones)
        for i, n in enumerate(known):
            rows[i, :int(n) + 1] = j[:int(n) + 1] / n
        which = np.where(nodes >= 1, np.searchsorted(known, nodes), known.size)
        ds = ds.assign_coords(arclength=((*ds["resolved_nodes"].dims, JOINTS), rows[which]))
        ds["arclength"].attrs["long_name"] = "arclength s_j = j / N of the row's joint j (NaN past its N + 1 joints)"
    return ds
