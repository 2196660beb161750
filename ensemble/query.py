"""Read result stores by label: open a part, select variables, thresholds and sims, print them.

A result store ``<results>/<group>/`` holds three parts: ``sims`` (dim ``sim``),
``observed`` (no ``sim``) and, once ``ensemble infer`` has run, ``inference`` (dim
``result`` = value, median, low, high, p). Selections are by label:

- ``sim``: simulation ids, ``"3"`` (one) or ``"3:5"`` (ids 3 and 4, half-open like Python);
- ``nu``: thresholds, ``"0"`` (the nearest centre) or ``"-1:1"`` (every centre in [−1, 1]);
  the second threshold dim ``nu_`` of the correlation matrix is selected alike.

The same functions serve the command line (``ensemble query``) and notebooks.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import xarray as xr
import zarr

PARTS = ("sims", "observed", "inference")
DEFAULT_VARS = {
    "inference": ("alpha", "alpha_fisher_p", "alpha_calibrated_p", "D"),
    "sims": ("alpha", "D"),
    "observed": ("alpha", "D"),
}


def groups(path) -> dict[str, list[str]]:
    """The groups of a result store and the parts each holds: ``{group: [part, …]}``."""
    path = Path(path)
    if not (path / "zarr.json").exists():
        raise FileNotFoundError(f"result store {path}: not found (run `ensemble measure` first)")
    root = zarr.open_group(path, mode="r")
    return {name: sorted(k for k in sub.group_keys() if k in PARTS) for name, sub in root.groups()}


def resolve_group(path, group: str | None) -> str:
    """``group``, or the only group of the store; ValueError listing the groups otherwise."""
    have = groups(path)
    if group is None:
        if len(have) != 1:
            raise ValueError(f"result store {path}: holds groups {sorted(have)}; choose one with --group")
        return next(iter(have))
    if group not in have:
        raise ValueError(f"result store {path}: no group {group!r} (have: {sorted(have)})")
    return group


def open_any(path, group: str | None = None, part: str = "inference") -> xr.Dataset:
    """One part of a result group as a lazy Dataset; ValueError naming what exists."""
    if part not in PARTS:
        raise ValueError(f"part {part!r}: expected one of {PARTS}")
    group = resolve_group(path, group)
    have = groups(path)[group]
    if part not in have:
        hint = " (run `ensemble infer` first)" if part == "inference" else ""
        raise ValueError(f"result store {path} group {group!r}: no part {part!r}{hint} (have: {have})")
    return xr.open_zarr(path, group=f"{group}/{part}", consolidated=False)


def parse_range(text: str | None) -> float | slice | None:
    """``"a:b"`` → ``slice(a, b)`` (either end may be empty), ``"a"`` → ``a``, None → None."""
    if text is None:
        return None
    if ":" not in text:
        return float(text)
    lo, hi = text.split(":", 1)
    return slice(*(float(v) if v.strip() else None for v in (lo, hi)))


def _select_nu(ds, dim: str, nu):
    if dim not in ds.dims or nu is None:
        return ds
    if isinstance(nu, slice):
        return ds.sel({dim: nu})
    return ds.sel({dim: [float(nu)]}, method="nearest")


def _select_sim(ds, sim):
    if sim is None:
        return ds
    if "sim" not in ds.dims:
        raise ValueError(f"a sim selection needs the 'sims' part; these variables have dims {sorted(ds.dims)}")
    ids = ds.sim.values
    if isinstance(sim, slice):
        keep = np.ones(ids.size, bool)
        if sim.start is not None:
            keep &= ids >= sim.start
        if sim.stop is not None:
            keep &= ids < sim.stop
    else:
        keep = ids == int(sim)
    if not keep.any():
        want = ":".join("" if v is None else f"{v:g}" for v in (sim.start, sim.stop)) if isinstance(
            sim, slice) else f"{int(sim)}"
        raise ValueError(f"no simulation with id {want} (have ids {ids.min()}..{ids.max()})")
    return ds.isel(sim=np.flatnonzero(keep))


def select(ds: xr.Dataset, var=None, *, sim=None, nu=None) -> xr.Dataset:
    """Variables ``var`` (a name or a list; default by part, see :data:`DEFAULT_VARS`) of ``ds``
    at simulation ids ``sim`` and thresholds ``nu`` (numbers, slices or the strings of
    :func:`parse_range`); loaded into memory. ValueError listing the variables that exist."""
    names = [var] if isinstance(var, str) else list(var or _default_vars(ds))
    missing = [n for n in names if n not in ds.data_vars]
    if missing:
        raise ValueError(f"no variable {', '.join(map(repr, missing))} (have: {sorted(map(str, ds.data_vars))})")
    sim = parse_range(sim) if isinstance(sim, str) else sim
    nu = parse_range(nu) if isinstance(nu, str) else nu
    out = _select_sim(ds[names], sim)
    for dim in ("nu", "nu_"):
        out = _select_nu(out, dim, nu)
    return out.load()


def _default_vars(ds: xr.Dataset) -> tuple[str, ...]:
    part = "inference" if "result" in ds.dims else ("sims" if "sim" in ds.dims else "observed")
    return tuple(v for v in DEFAULT_VARS[part] if v in ds.data_vars)


def _fmt(value) -> str:
    if isinstance(value, (float, np.floating)):
        return f"{value:.6g}"
    return str(value)


def _table_of(da: xr.DataArray) -> str:
    """Columns: the shortest dim (a 1-d array longer than 8: one column); rows: every label
    combination of the other dims, labelled in the leading columns."""
    name = str(da.name)
    if da.ndim == 0:
        return f"{name} = {_fmt(da.values.item())}"
    if da.ndim == 1 and da.size > 8:
        da = da.expand_dims(variable=[name])
    col_dim = min(da.dims, key=lambda d: (da.sizes[d], -da.dims.index(d)))
    row_dims = [d for d in da.dims if d != col_dim]
    cols = [_fmt(c) for c in da[col_dim].values]
    flat = da.transpose(*row_dims, col_dim).values.reshape(-1, len(cols))
    grids = [g.ravel() for g in np.meshgrid(*[da[d].values for d in row_dims], indexing="ij")] if row_dims else []
    header = [*row_dims, *cols]
    rows = [[_fmt(g[i]) for g in grids] + [_fmt(v) for v in flat[i]] for i in range(flat.shape[0])]
    widths = [max(len(r[k]) for r in [header, *rows]) for k in range(len(header))]
    lines = ["  ".join(c.rjust(w) for c, w in zip(line, widths)) for line in [header, *rows]]
    where = f"rows {', '.join(map(str, row_dims))}; columns {col_dim}" if row_dims else f"columns {col_dim}"
    return "\n".join([f"{name}: {where}", *lines])


def to_table(obj: xr.DataArray | xr.Dataset) -> str:
    """Aligned text: scalars as ``name = value``, arrays as a table whose columns are the
    labels of the shortest dim and whose rows are labelled by the other dims."""
    if isinstance(obj, xr.DataArray):
        return _table_of(obj)
    scalars = [_table_of(obj[n]) for n in obj.data_vars if obj[n].ndim == 0]
    arrays = [_table_of(obj[n]) for n in obj.data_vars if obj[n].ndim > 0]
    return "\n\n".join([*arrays, "\n".join(scalars)] if scalars else arrays)


def jsonable(value):
    """JSON-able Python values (NaN and inf as null)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _record(da: xr.DataArray) -> dict:
    return {"dims": list(da.dims), "coords": {d: jsonable(da[d].values) for d in da.dims},
            "data": jsonable(da.values), "attrs": jsonable(dict(da.attrs))}


def to_json(obj: xr.DataArray | xr.Dataset, indent: int | None = 1) -> str:
    """JSON text: for a DataArray ``{"dims", "coords", "data", "attrs"}`` (data nested lists in
    the order of dims, coords the labels of each dim); for a Dataset ``{name: that, …}``."""
    if isinstance(obj, xr.DataArray):
        return json.dumps(_record(obj), indent=indent)
    return json.dumps({str(n): _record(obj[n]) for n in obj.data_vars}, indent=indent)
