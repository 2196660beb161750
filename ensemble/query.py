"""Read result stores by label: open a part, select variables, thresholds and sims, print them.

A result store ``<results>/<group>/`` holds three parts: ``sims`` (dim ``sim``, with the flags
``complete``), ``observed`` (no ``sim``) and, once inferred, ``inference`` (dim ``result`` =
value, median, low, high, p). Selections are by label, from numbers or the strings of the
command line (``ensemble query --sim … --nu …``):

- ``sim``: simulation ids, ``"3"`` (one) or ``"3:5"`` (ids 3 and 4, half-open like Python);
  simulations not measured yet are left out, with a note;
- ``nu``: thresholds, ``"0"`` (the nearest centre, within half a bin of the thresholds) or
  ``"-1:1"`` (every centre in [−1, 1]); the second threshold dim ``nu_`` of the correlation
  matrix is selected alike.

The default variables are the statistics with a p-value tail (:mod:`ensemble.statistics`) and,
in the inference part, their combined p-values. The same functions serve the command line and
notebooks.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import zarr

from . import statistics
from .conventions import first_ids, jsonable
from .xarrays import xr

PARTS = ("sims", "observed", "inference")


def groups(path) -> dict[str, list[str]]:
    """The groups of a result store and the parts each holds: ``{group: [part, …]}``."""
    path = Path(path)
    if not (path / "zarr.json").exists():
        raise FileNotFoundError(f"result store {path}: not found (run `ensemble measure` first)")
    root = zarr.open_group(path, mode="r")
    if "maps" in root.array_keys():
        raise ValueError(f"{path} is a map store (made by `ensemble simulate`/`ingest`), not a result store "
                         "(made by `ensemble measure`)")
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


def open_part(path, group: str | None = None, part: str = "inference") -> xr.Dataset:
    """One part of a result group as a lazy Dataset, in increasing sim id (sims appended out of
    order, after a failed file was fixed, are stored after the others); ValueError naming what
    exists."""
    if part not in PARTS:
        raise ValueError(f"part {part!r}: expected one of {PARTS}")
    group = resolve_group(path, group)
    have = groups(path)[group]
    if part not in have:
        hint = {"inference": " (run `ensemble infer` first)",
                "observed": " (rerun `ensemble measure`: it completes a measurement that did not finish, "
                             "or says that the maps measured have no observed map)"}.get(part, "")
        raise ValueError(f"result store {path} group {group!r}: no part {part!r}{hint} (have: {have})")
    ds = xr.open_zarr(path, group=f"{group}/{part}", consolidated=False)
    if "sim" in ds.indexes and not ds.indexes["sim"].is_monotonic_increasing:
        ds = ds.sortby("sim")
    return ds


def _number(piece: str, option: str, text: str, expected: str) -> float:
    """``piece`` of the option's ``text`` as a finite number; ValueError naming both otherwise."""
    try:
        number = float(piece)
    except ValueError:
        number = math.nan
    if not math.isfinite(number):
        raise ValueError(f"{option} {text}: expected {expected}")
    return number


def parse_range(text: str | None, option: str = "--nu", expected: str = "a threshold (a number) or a range a:b"):
    """``"a:b"`` → ``slice(a, b)`` (either end may be empty), ``"a"`` → ``a``, None → None;
    ValueError naming ``option`` for anything but finite numbers."""
    if text is None:
        return None
    if ":" not in text:
        return _number(text, option, text, expected)
    lo, hi = text.split(":", 1)
    return slice(*(_number(v, option, text, expected) if v.strip() else None for v in (lo, hi)))


def parse_sims(text: str | None):
    """``"3"`` → 3, ``"3:5"`` → ``slice(3, 5)`` (either end may be empty), None → None;
    ValueError naming ``--sim`` for anything but integers."""
    expected = "a simulation id (an integer) or a range a:b"
    parsed = parse_range(text, "--sim", expected)
    ends = [parsed] if not isinstance(parsed, slice) else [parsed.start, parsed.stop]
    if any(v is not None and v != int(v) for v in ends):
        raise ValueError(f"--sim {text}: expected {expected}")
    if isinstance(parsed, slice):
        return slice(*(None if v is None else int(v) for v in ends))
    return None if parsed is None else int(parsed)


def _label(value) -> str:
    """A selection as the command line writes it: ``"3:5"``, ``"0.5"``."""
    if isinstance(value, slice):
        return ":".join("" if v is None else _label(v) for v in (value.start, value.stop))
    return str(value)


def _half_bin(ds, dim: str) -> float:
    nu = ds[dim].values
    dnu = ds[dim].attrs.get("dnu", ds.attrs.get("dnu"))
    return 0.5 * float(dnu if dnu is not None else (np.diff(nu).min() if nu.size > 1 else 0.0))


def _select_nu(ds, dim: str, nu, text: str):
    if dim not in ds.dims or nu is None:
        return ds
    values = ds[dim].values
    span = f"thresholds {values.min():g}..{values.max():g}"
    if isinstance(nu, slice):
        out = ds.sel({dim: statistics.nu_window(nu.start, nu.stop)})
        if out.sizes[dim] == 0:
            ends = ", ".join("" if v is None else f"{v:g}" for v in (nu.start, nu.stop))
            raise ValueError(f"--nu {text}: no threshold in [{ends}] ({span})")
        return out
    half = _half_bin(ds, dim)
    if not values.min() - half <= nu <= values.max() + half:
        raise ValueError(f"--nu {text}: outside the {span} (the nearest is taken within half a bin, {half:g})")
    return ds.sel({dim: [float(nu)]}, method="nearest")


def _select_sim(ds, sim, text: str):
    """``ds`` at the measured simulations of ``sim`` (all if None), with a note in its attrs
    when some are not measured yet."""
    if sim is not None and "sim" not in ds.dims:
        raise ValueError(f"a sim selection needs the 'sims' part; these variables have dims {sorted(ds.dims)}")
    if "sim" not in ds.dims:
        return ds
    ids = ds.sim.values
    keep = np.ones(ids.size, bool)
    if isinstance(sim, slice):
        if sim.start is not None:
            keep &= ids >= sim.start
        if sim.stop is not None:
            keep &= ids < sim.stop
    elif sim is not None:
        keep = ids == sim
    if not keep.any():
        raise ValueError(f"no simulation with id {text} (have ids {ids.min()}..{ids.max()})")
    pending = keep & ~np.asarray(ds.complete.values, bool) if "complete" in ds.data_vars else np.zeros_like(keep)
    if pending[keep].all():
        where = f" with id {text}" if text else ""
        raise ValueError(f"no measured simulation{where} (not measured yet; rerun `ensemble measure` to complete "
                         "the store)")
    out = ds.isel(sim=np.flatnonzero(keep & ~pending))
    if pending.any():
        missing = ids[pending]
        out.attrs["note"] = (f"{missing.size} of {int(keep.sum())} simulations are not measured yet and are left out "
                             f"(ids {first_ids(missing)})")
    return out


def default_vars(ds: xr.Dataset) -> list[str]:
    """The statistics with a p-value tail held by ``ds`` and, for an inference Dataset, their
    combined p-values; of the local statistics only, for an inference Dataset, the whole-sky
    and per-patch p."""
    names = []
    for stat in statistics.inferred():
        if "patch" in stat.dims:  # a table per patch and threshold is asked for by name
            names += [f"{stat.name}_global_p", f"{stat.name}_patch_p"] if "result" in ds.dims else []
            continue
        names.append(stat.name)
        if stat.combine and "result" in ds.dims:
            names += [f"{stat.name}_fisher_p", f"{stat.name}_calibrated_p"]
    return [n for n in names if n in ds.data_vars]


def select(ds: xr.Dataset, var=None, *, sim=None, nu=None) -> xr.Dataset:
    """Variables ``var`` (a name or a list; default :func:`default_vars`) of ``ds`` at
    simulation ids ``sim`` and thresholds ``nu`` (numbers, slices or the strings of the module
    docs); loaded into memory, without the simulations not measured yet (see the ``note`` in
    the attrs). ValueError naming the variables, ids or thresholds that exist."""
    names = [var] if isinstance(var, str) else list(var or default_vars(ds))
    missing = [n for n in names if n not in ds.data_vars]
    if missing:
        raise ValueError(f"no variable {', '.join(map(repr, missing))} (have: {sorted(map(str, ds.data_vars))})")
    sim_text, nu_text = (None if v is None else _label(v) for v in (sim, nu))
    sim, nu = parse_sims(sim_text), parse_range(nu_text)
    keep = [*names, "complete"] if "complete" in ds.data_vars and "complete" not in names else names
    out = _select_sim(ds[keep], sim, sim_text)[names]
    if nu_text is not None and not any(dim in out.dims for dim in ("nu", "nu_")):
        raise ValueError(f"--nu {nu_text}: none of the variables {names} has thresholds (dim nu)")
    for dim in ("nu", "nu_"):
        out = _select_nu(out, dim, nu, nu_text)
    return out.load()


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
    labels of the shortest dim and whose rows are labelled by the other dims; a Dataset's
    ``note`` first."""
    if isinstance(obj, xr.DataArray):
        return _table_of(obj)
    note = [f"note: {obj.attrs['note']}"] if "note" in obj.attrs else []
    scalars = [_table_of(obj[n]) for n in obj.data_vars if obj[n].ndim == 0]
    arrays = [_table_of(obj[n]) for n in obj.data_vars if obj[n].ndim > 0]
    return "\n\n".join([*note, *arrays, "\n".join(scalars)] if scalars else [*note, *arrays])


def _record(da: xr.DataArray, note: str | None = None) -> dict:
    attrs = {**da.attrs, **({"note": note} if note and "sim" in da.dims else {})}
    return {"dims": list(da.dims), "coords": {d: jsonable(da[d].values) for d in da.dims},
            "data": jsonable(da.values), "attrs": jsonable(attrs)}


def to_json(obj: xr.DataArray | xr.Dataset, indent: int | None = 1) -> str:
    """JSON text: for a DataArray ``{"dims", "coords", "data", "attrs"}`` (data nested lists in
    the order of dims, coords the labels of each dim); for a Dataset ``{name: that, …}`` (a
    Dataset's ``note`` in the attrs of its variables with a ``sim`` dim)."""
    if isinstance(obj, xr.DataArray):
        return json.dumps(_record(obj), indent=indent, allow_nan=False)
    note = obj.attrs.get("note")
    return json.dumps({str(n): _record(obj[n], note) for n in obj.data_vars}, indent=indent, allow_nan=False)
