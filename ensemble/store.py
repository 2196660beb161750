"""Zarr (v3) stores for map ensembles and their measurements: create, append, resume.

Map store (one group)::

    maps      (sim, field, cells) float32   chunks (chunk_size, 3, npix), uncompressed
    complete  (sim) bool                    same sim chunks; set True AFTER the chunk's maps
    observed  (field, cells) float32        optional; attrs: its generator and sim id
    sim       (sim) int64                   simulation ids (the generator's index; any unique ids)
    field     (field) str                   u, u_theta, u_phi
    cells     (cells) int64                 RING pixel ids; attrs grid_name, level, indexing_scheme
    attrs: units, nside, lmax, fwhm_arcmin, chunk_size, generator attrs, provenance

Result store: one group per measurement setup (thresholds, mask, directions), holding
``<group>/sims`` (the :func:`ensemble.statistics.measure` variables with a ``sim`` dim, plus
``complete``) and ``<group>/observed`` (the same without ``sim``).

Work is split into whole sim chunks: a chunk not marked complete is rewritten whole, so an
interrupted build rerun with the same command completes without recomputing finished chunks,
and parallel tasks never write the same chunk. Stores filled one simulation at a time by a
single writer (:func:`open_sim_writer`, :func:`append_sim`; used for prepared data
simulations) have chunks of one sim and hold complete sims only, in the order written. Reopening a store for a run whose attributes
differ is a :class:`StoreMismatch` naming the store, the attribute and both values.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import xarray as xr
import zarr

from .statistics import FIELDS

PROVENANCE_KEYS = ("software", "command", "created", "config_hash")


class StoreMismatch(ValueError):
    """A store holds data made with other settings than the run asks for."""


def check_attrs(label: str, stored: dict, expect: dict) -> None:
    """StoreMismatch unless ``stored[k] == expect[k]`` for every key of ``expect``."""
    for key, want in expect.items():
        have = stored.get(key, "<missing>")
        same = (have == want) if not isinstance(want, float) else (
            isinstance(have, (int, float)) and float(have) == want)
        if not same:
            raise StoreMismatch(f"{label}: {key} is {have!r} in the store but the run asks for {want!r}; "
                                "use another store (or group) for other settings")


def chunk_bounds(n: int, chunk: int) -> list[tuple[int, int]]:
    """``[(lo, hi), …]`` positions of the sim chunks of an array of length ``n``."""
    return [(lo, min(lo + chunk, n)) for lo in range(0, n, chunk)]


def pending_chunks(complete: np.ndarray, chunk: int) -> list[tuple[int, int]]:
    """The chunks holding at least one position not marked complete."""
    return [(lo, hi) for lo, hi in chunk_bounds(complete.size, chunk) if not complete[lo:hi].all()]


def _json(attrs: dict) -> dict:
    return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in attrs.items()}


def write_dataset(ds: xr.Dataset, path, group: str | None = None) -> None:
    """Write (replace) a Dataset as zarr v3, string coordinates as variable-length strings."""
    text = np.dtypes.StringDType()
    ds = ds.assign_coords({k: ds[k].astype(text) for k in ds.coords if ds[k].dtype.kind == "U"})
    ds.to_zarr(path, group=group, mode="w", consolidated=False, zarr_format=3)


def _fill(dtype) -> object:
    kind = np.dtype(dtype).kind
    return {"f": np.nan, "b": False, "i": 0, "u": 0}.get(kind)


def _create(group: zarr.Group, name: str, dims: tuple, data=None, *, shape=None, dtype=None, chunks=None,
            attrs=None, compressed=True) -> zarr.Array:
    """An array with xarray's dimension names; written from ``data`` if given."""
    if data is not None:
        data = np.asarray(data)
        if data.dtype.kind == "U":
            data = data.astype(object).astype(np.dtypes.StringDType())
        shape, dtype = data.shape, data.dtype
    arr = group.create_array(name, shape=shape, dtype=dtype, chunks=chunks or shape, dimension_names=dims,
                             fill_value=_fill(dtype),
                             attributes=_json(attrs or {}), **({} if compressed else {"compressors": None}))
    if data is not None:
        arr[...] = data
    return arr


def _resize_sims(group: zarr.Group, n: int) -> None:
    for arr in group.array_values():
        dims = arr.metadata.dimension_names or ()
        if dims and dims[0] == "sim" and arr.shape[0] != n:
            arr.resize((n, *arr.shape[1:]))


def _drop_unfinished_tail(group: zarr.Group) -> None:
    """Trim every ``sim`` array of a reopened store after its last complete sim. A writer grows
    the store, then writes the new ids, then the data; a kill in between leaves arrays of other
    lengths or ids never written, and only ever after the last complete sim."""
    complete = group["complete"][:]
    done = np.flatnonzero(complete[: min(complete.size, group["sim"].shape[0])])
    _resize_sims(group, int(done[-1]) + 1 if done.size else 0)


# --- map stores -------------------------------------------------------------------------------

def _cells(npix: int) -> np.ndarray:
    return np.arange(npix, dtype=np.int64)


def _cells_attrs(nside: int) -> dict:
    return {"grid_name": "healpix", "level": int(np.log2(nside)), "indexing_scheme": "ring"}


def _create_map_store(path: Path, chunk_size: int, npix: int, nside: int, attrs: dict) -> None:
    """Create an empty store atomically (built beside ``path``, then renamed)."""
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    group = zarr.open_group(tmp, mode="w", attributes=_json(attrs))
    _create(group, "maps", ("sim", "field", "cells"), shape=(0, 3, npix), dtype=np.float32,
            chunks=(chunk_size, 3, npix), attrs={"units": attrs["units"],
                                                   "long_name": "field, d/dtheta, (1/sin theta) d/dphi"},
            compressed=False)
    _create(group, "complete", ("sim",), shape=(0,), dtype=bool, chunks=(chunk_size,),
            attrs={"long_name": "maps of this sim are written"})
    _create(group, "sim", ("sim",), shape=(0,), dtype=np.int64, chunks=(chunk_size,))
    _create(group, "field", ("field",), list(FIELDS))
    _create(group, "cells", ("cells",), _cells(npix), attrs=_cells_attrs(nside))
    os.rename(tmp, path)


def write_observed_map(group: zarr.Group, observed: np.ndarray, attrs: dict, label: str) -> None:
    """Write the observed map ``(3, npix)`` (float32) with ``attrs``; if the store has one, check its attrs."""
    if "observed" in group:
        check_attrs(f"{label} (observed map)", dict(group["observed"].attrs), attrs)
        return
    arr = _create(group, "observed", ("field", "cells"), shape=observed.shape, dtype=np.float32,
                  attrs={**attrs, "units": group.attrs["units"]}, compressed=False)
    arr[...] = np.asarray(observed, dtype=np.float32)


def _simulate_chunk(path: str, generator, ids: np.ndarray, lo: int) -> int:
    """Draw sims ``ids`` (positions ``lo…``), write their maps, then mark them complete."""
    hi = lo + len(ids)
    maps = generator.draw_batch(ids, dtype=np.float32)
    group = zarr.open_group(path, mode="r+")
    group["maps"][lo:hi] = maps
    group["complete"][lo:hi] = True
    return lo


def sim_ids(sims) -> np.ndarray:
    """``sims`` (a range or a sequence of ints) as unique int64 ids ``(n,)``, in their order."""
    ids = np.asarray(list(sims), dtype=np.int64).reshape(-1)
    uniq, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        raise ValueError(f"simulation ids must be unique; repeated: {uniq[counts > 1][:10].tolist()}")
    return ids


def _new_ids(label: str, held: np.ndarray, sims) -> np.ndarray:
    """The ids of ``sims`` not yet in the store, in their order; a range must continue a
    contiguous store without a gap (as ``simulate`` appends)."""
    ids = sim_ids(sims)
    contiguous = held.size and np.array_equal(held, np.arange(held[0], held[0] + held.size))
    if isinstance(sims, range) and contiguous and not held[0] <= sims.start <= held[-1] + 1:
        raise StoreMismatch(f"{label}: holds sims {held[0]}..{held[-1]}; the run's sims "
                            f"{sims.start}..{sims.stop - 1} would leave a gap or start before them")
    return ids[~np.isin(ids, held)]


def build_map_store(path, generator, sims, *, expect: dict, chunk_size: int = 16, observed=None,
                    config: dict | None = None, client=None, num_threads: int | None = None,
                    progress: bool = True) -> list[int]:
    """Create, append to or resume the map store at ``path`` so that it holds ``sims``.

    generator: a :class:`~ensemble.generators.MapGenerator`; sims: a range or a sequence of
    unique ids (ids not yet held are appended in their order; a range must continue a
    contiguous store without a gap); expect: ``nside, lmax, fwhm_arcmin, units``
    recorded on creation and checked on reopening; chunk_size: sims per chunk (fixed at
    creation); observed: optional ``(maps (3, npix), attrs)``; client: a distributed Client or
    None (threads). Returns the start positions of the chunks written by this call.
    """
    from . import compute
    from .provenance import provenance_attrs

    path = Path(path)
    gen_attrs = _json(generator.attrs())
    label = f"map store {path}"
    if not path.exists():
        npix = 12 * generator.nside**2
        _create_map_store(path, chunk_size, npix, generator.nside,
                          {**gen_attrs, **expect, "chunk_size": chunk_size, **provenance_attrs(config)})
    group = zarr.open_group(path, mode="r+")
    check_attrs(label, dict(group.attrs), {**gen_attrs, **expect})
    _drop_unfinished_tail(group)
    held = group["sim"][:]
    new = _new_ids(label, held, sims)
    if new.size:
        _resize_sims(group, held.size + new.size)
        group["sim"][held.size:] = new
        held = np.concatenate([held, new])
    if observed is not None:
        write_observed_map(group, *observed, label)
    chunk = int(group["maps"].chunks[0])
    todo = pending_chunks(group["complete"][:], chunk)
    from dask import delayed

    tasks = [delayed(_simulate_chunk, pure=False)(str(path), generator, held[lo:hi], lo) for lo, hi in todo]
    return compute.run(tasks, client, num_threads=num_threads, progress=progress)


def open_sim_writer(path, nside: int, attrs: dict, *, expect: dict, config: dict | None = None) -> zarr.Group:
    """The map store at ``path`` opened for :func:`append_sim` (created with chunks of one sim).

    attrs: the maps' description (source, preparation), checked with ``expect`` on reopening;
    a sim left unfinished at the end by an interrupted writer is dropped."""
    from .provenance import provenance_attrs

    path = Path(path)
    label = f"map store {path}"
    attrs = _json(attrs)
    if not path.exists():
        _create_map_store(path, 1, 12 * nside**2, nside, {**attrs, **expect, "chunk_size": 1,
                                                          **provenance_attrs(config)})
    group = zarr.open_group(path, mode="r+")
    check_attrs(label, dict(group.attrs), {**attrs, **expect})
    complete = group["complete"][:]
    if (~complete[:-1] & complete[1:]).any():  # an unfinished sim followed by a finished one
        raise StoreMismatch(f"{label}: unfinished sims before finished ones; not written by one writer")
    _drop_unfinished_tail(group)
    return group


def append_sim(group: zarr.Group, sim: int, maps: np.ndarray) -> int:
    """Append simulation ``sim`` (maps ``(3, npix)``, cast to float32) to a store opened by
    :func:`open_sim_writer`: it is marked complete after its maps are written. Returns its position."""
    pos = group["sim"].shape[0]
    _resize_sims(group, pos + 1)
    group["sim"][pos] = int(sim)
    group["maps"][pos] = np.asarray(maps, dtype=np.float32)
    group["complete"][pos] = True
    return pos


def open_map_store(path, expect: dict | None = None, *, require_complete: bool = True) -> xr.Dataset:
    """The store as a lazy Dataset (``maps`` dask-backed, chunked along ``sim``); checks
    ``expect`` (e.g. ``nside, lmax, fwhm_arcmin, units``) and, by default, that every sim is
    written."""
    path = Path(path)
    if not (path / "zarr.json").exists():
        raise FileNotFoundError(f"map store {path}: not found (run `ensemble simulate` first)")
    ds = xr.open_zarr(path, consolidated=False)
    check_attrs(f"map store {path}", ds.attrs, expect or {})
    if require_complete and not bool(ds.complete.all()):
        missing = ds.sim.values[~ds.complete.values]
        raise ValueError(f"map store {path}: {missing.size} sims are not written (first: {missing[:5].tolist()}); "
                         "rerun `ensemble simulate` with the same config to complete it")
    return ds


# --- result stores ----------------------------------------------------------------------------

def _coords_attr(ds: xr.Dataset, name: str) -> dict:
    var = ds[name]
    extra = [c for c in ds.coords if c not in ds.dims and set(ds[c].dims) <= set(var.dims)]
    return {"coordinates": " ".join(extra)} if extra else {}


def _create_results(group: zarr.Group, template: xr.Dataset, chunk: int) -> None:
    for name, var in template.variables.items():
        if name == "sim":
            continue
        attrs = {**var.attrs, **(_coords_attr(template, name) if name in template.data_vars else {})}
        if "sim" in var.dims:
            shape = (0, *var.shape[1:])
            _create(group, name, var.dims, shape=shape, dtype=var.dtype, chunks=(chunk, *var.shape[1:]), attrs=attrs)
        else:
            _create(group, name, var.dims, var.values, attrs=attrs)
    _create(group, "sim", ("sim",), shape=(0,), dtype=np.int64, chunks=(chunk,))
    _create(group, "complete", ("sim",), shape=(0,), dtype=bool, chunks=(chunk,),
            attrs={"long_name": "results of this sim are written"})


def prepare_results(path, group: str, template: xr.Dataset, sims: np.ndarray, *, chunk_size: int,
                    attrs: dict) -> tuple[list[tuple[int, int]], int]:
    """Create or extend ``<group>/sims`` of the result store at ``path`` for ``sims``.

    template: a (lazy) measurement Dataset with a ``sim`` dim (its structure is used, not its
    values); attrs: the setup (source, thresholds, mask, directions) and provenance; an
    existing group must match every non-provenance key. Returns the pending chunks
    ``[(lo, hi), …]`` and the chunk size (an existing group keeps its own)."""
    label = f"result store {path} group {group!r}"
    root = zarr.open_group(path, mode="a")
    if f"{group}/sims" not in root:
        sub = root.require_group(group).create_group("sims", attributes=_json(attrs))
        _create_results(sub, template.transpose("sim", ...), chunk_size)
    sub = root[f"{group}/sims"]
    check_attrs(label, dict(sub.attrs), {k: v for k, v in _json(attrs).items() if k not in PROVENANCE_KEYS})
    _drop_unfinished_tail(sub)
    held = sub["sim"][:]
    if held.size > sims.size or not np.array_equal(held, sims[: held.size]):
        raise StoreMismatch(f"{label}: holds sims {held[:3].tolist()}…{held[-3:].tolist()} ({held.size}), "
                            f"which are not the first of the run's {sims.size} sims")
    if sims.size > held.size:
        _resize_sims(sub, sims.size)
        sub["sim"][held.size:] = sims[held.size:]
    chunk = int(sub["complete"].chunks[0])
    return pending_chunks(sub["complete"][:], chunk), chunk


def write_results(path, group: str, ds: xr.Dataset, lo: int, hi: int) -> None:
    """Write the measurement ``ds`` (sims at positions ``lo:hi``), then mark them complete."""
    sub = zarr.open_group(path, mode="r+")[f"{group}/sims"]
    for name, var in ds.data_vars.items():
        sub[name][lo:hi] = var.transpose("sim", ...).values
    sub["complete"][lo:hi] = True


def write_observed_results(path, group: str, ds: xr.Dataset) -> None:
    """Write the observed map's measurement (no ``sim`` dim) to ``<group>/observed``."""
    root = zarr.open_group(path, mode="r+")
    if f"{group}/observed" in root:
        del root[f"{group}/observed"]
    sub = root[group].create_group("observed", attributes=_json(ds.attrs))
    for name, var in ds.variables.items():
        attrs = {**var.attrs, **(_coords_attr(ds, name) if name in ds.data_vars else {})}
        _create(sub, name, var.dims, var.values, attrs=attrs)
    sub.attrs["complete"] = True


def has_observed_results(path, group: str) -> bool:
    """True once ``<group>/observed`` is completely written."""
    root = zarr.open_group(path, mode="r")
    return f"{group}/observed" in root and bool(root[f"{group}/observed"].attrs.get("complete"))


def open_results(path, group: str = "default", part: str = "sims") -> xr.Dataset:
    """A result group as a lazy Dataset: ``part="sims"`` (dim ``sim``) or ``"observed"``."""
    root = zarr.open_group(path, mode="r")
    if f"{group}/{part}" not in root:
        raise FileNotFoundError(f"result store {path}: no group {group}/{part} (have: {sorted(root.group_keys())})")
    return xr.open_zarr(path, group=f"{group}/{part}", consolidated=False)
