"""Zarr (v3) stores: one protocol for every step that writes simulations.

A *table* is a zarr group of variables with a leading ``sim`` dim chunked by sim, the ids
``sim``, a flag ``complete (sim)`` and variables without ``sim`` (coordinates). Map stores are
a table at the store's root (``maps (sim, field, cell_ids)`` float32 and ``observed (field,
cell_ids)``); result stores hold one group per measurement setup, with the table
``<group>/sims`` and the Datasets ``<group>/observed`` and ``<group>/inference``. Every step
writes through the same five rules:

1. **One writer.** :func:`writing` holds the lock ``<store>.lock`` (``filelock.SoftFileLock``)
   for a whole run; a second writer, on this machine or another one sharing the file system,
   fails at once with :class:`StoreLocked` naming the holder. A lock left by a killed process
   on the same host is stale and taken over.
2. **Atomic creation.** A table's template (every variable, the ids, ``complete`` False) is
   written by xarray (``to_zarr(compute=False)``) into a folder beside the store, then renamed
   into place; so are the observed and inference Datasets. A kill leaves either nothing or
   the whole group.
3. **Growing.** New ids are appended by ``to_zarr(append_dim="sim", compute=False)``.
   Reopening trims every ``sim`` array after the last complete sim, which repairs a kill in
   between (arrays of other lengths, ids never written).
4. **Chunks by position.** A task writes whole chunks (``to_zarr(region=...)``), then marks
   them complete; a rerun rewrites every chunk not marked complete, and no two tasks write
   one chunk.
5. **Provenance checked.** The attrs recorded at creation are compared on every reopening
   (:class:`StoreMismatch`), except :data:`~ensemble.conventions.PROVENANCE_KEYS`.
"""

from __future__ import annotations

import os
import shutil
import socket
from contextlib import contextmanager
from datetime import datetime, timezone
from pathlib import Path
from typing import Iterator

import numpy as np
import xarray as xr
import zarr

from .conventions import GROUP_NAME, PROVENANCE_KEYS, digest, jsonable


class StoreMismatch(ValueError):
    """A store holds data made with other settings than the run asks for."""


class StoreLocked(RuntimeError):
    """Another process is writing the store."""


def lock_path(path) -> Path:
    """The lock file of the store at ``path``: ``<path>.lock``, beside it."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


def _holder(lock: Path) -> str:
    """``pid P on host H since T`` from a lock file's marker (as far as it can be read)."""
    try:
        pid, host = (lock.read_text().splitlines() + ["?", "?"])[:2]
        since = datetime.fromtimestamp(lock.stat().st_mtime, timezone.utc).isoformat(timespec="seconds")
    except OSError:
        return "another process"
    return f"pid {pid} on host {host} since {since}"


def _check_kind(path: Path, kind: str | None) -> None:
    """ValueError if ``path`` is a file, a folder that is not a zarr store, or a store of the
    other kind (``kind``: "map", "result" or None for any)."""
    if path.is_file():
        raise ValueError(f"{path} is a file, not a store; choose another path")
    if not path.is_dir():
        return
    if not (path / "zarr.json").exists():
        if any(path.iterdir()):
            raise ValueError(f"{path} is a folder that is not a zarr store; choose another path")
        return
    is_map = (path / "maps" / "zarr.json").exists()
    if kind == "result" and is_map:
        raise ValueError(f"{path} is a map store (made by `ensemble simulate` or `ensemble ingest`), not a result "
                         "store; choose another path for the results")
    if kind == "map" and not is_map and any(p.is_dir() for p in path.iterdir()):
        raise ValueError(f"{path} is not a map store (it holds no maps); choose another path")


@contextmanager
def writing(path, kind: str | None = None) -> Iterator[None]:
    """Hold the store's write lock for the enclosed block; :class:`StoreLocked` at once if
    another live process holds it (a lock of a dead process on this host is taken over).
    kind: "map" or "result", checked against what is at ``path``. A file-system error that
    names no file is raised again naming the store."""
    from filelock import SoftFileLock, Timeout

    path = Path(path)
    _check_kind(path, kind)
    lock_file = lock_path(path)
    lock = SoftFileLock(lock_file, timeout=0)
    try:
        lock.acquire()
    except Timeout:
        raise StoreLocked(f"store {path} is being written by {_holder(lock_file)} ({socket.gethostname()} is this "
                          f"host); wait, or remove the lock {lock_file} if that process is gone") from None
    try:
        _remove_temporaries(path)
        yield
    except OSError as exc:
        if exc.filename is None and exc.errno is not None:
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    finally:
        lock.release()


def check_group_name(group: str) -> None:
    """ValueError unless ``group`` is a plain name (:data:`ensemble.conventions.GROUP_NAME`)."""
    import re

    if not re.fullmatch(GROUP_NAME, group):
        raise ValueError(f"group {group!r}: expected a plain name (letters, digits, _ . + -, not starting with a dot)")


def remove_parts(path, group: str, parts) -> None:
    """Remove the parts ``parts`` (e.g. ``inference``) of a result group, if present."""
    for part in parts:
        shutil.rmtree(Path(path) / group / part, ignore_errors=True)


def _temporary(path: Path, name: str) -> Path:
    """A fresh folder beside the store ``path`` for building ``name`` before renaming it."""
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{name.replace('/', '-')}")
    shutil.rmtree(tmp, ignore_errors=True)
    return tmp


def _remove_temporaries(path: Path) -> None:
    """Folders left beside the store by a writer killed while creating (called with the lock)."""
    for tmp in path.parent.glob(f"{path.name}.tmp-*"):
        shutil.rmtree(tmp, ignore_errors=True)


def _differences(stored: dict, expect: dict) -> list[tuple[str, object, object]]:
    """``(key, stored, expected)`` for every key of ``expect`` but the provenance keys whose
    stored value differs."""
    out = []
    for key, want in jsonable(expect).items():
        if key in PROVENANCE_KEYS:
            continue
        have = stored.get(key, "<missing>")
        same = (have == want) if not isinstance(want, float) else (
            isinstance(have, (int, float)) and float(have) == want)
        if not same:
            out.append((key, have, want))
    return out


def same_attrs(stored: dict, expect: dict) -> bool:
    """True if ``stored`` holds every non-provenance key of ``expect`` with its value."""
    return not _differences(stored, expect)


def check_attrs(label: str, stored: dict, expect: dict) -> None:
    """StoreMismatch naming the first key of ``expect`` (but the provenance keys) whose
    stored value differs."""
    for key, have, want in _differences(stored, expect)[:1]:
        raise StoreMismatch(f"{label}: {key} is {have!r} in the store but the run asks for {want!r}; "
                            "use another store (or group) for other settings")


def chunk_bounds(n: int, chunk: int) -> list[tuple[int, int]]:
    """``[(lo, hi), …]`` positions of the sim chunks of an array of length ``n``."""
    return [(lo, min(lo + chunk, n)) for lo in range(0, n, chunk)]


def pending_chunks(complete: np.ndarray, chunk: int) -> list[tuple[int, int]]:
    """The chunks holding at least one position not marked complete."""
    return [(lo, hi) for lo, hi in chunk_bounds(complete.size, chunk) if not complete[lo:hi].all()]


def sim_ids(sims) -> np.ndarray:
    """``sims`` (a range or a sequence of ints) as unique int64 ids ``(n,)``, in their order."""
    ids = np.asarray(list(sims), dtype=np.int64).reshape(-1)
    uniq, counts = np.unique(ids, return_counts=True)
    if (counts > 1).any():
        raise ValueError(f"simulation ids must be unique; repeated: {uniq[counts > 1][:10].tolist()}")
    return ids


def _text_coords(ds: xr.Dataset) -> xr.Dataset:
    """String variables as variable-length strings (zarr v3 has no fixed-length string type)."""
    text = np.dtypes.StringDType()
    return ds.assign({k: ds[k].astype(object).astype(text) for k in ds.variables if ds[k].dtype.kind == "U"})


def write_dataset(ds: xr.Dataset, path, group: str | None = None) -> None:
    """Write a Dataset as a new zarr v3 group atomically: built beside the store, then renamed
    into ``path``/``group`` (replacing an earlier one)."""
    path = Path(path)
    final = path / group if group else path
    tmp = _temporary(path, group or "root")
    _text_coords(ds).to_zarr(tmp, mode="w", consolidated=False, zarr_format=3)
    if group:
        _require_groups(path, str(Path(group).parent))
    old = _temporary(path, f"old-{group or 'root'}") if final.exists() else None
    if old is not None:  # beside the store: removed by the next writer if a kill lands here
        os.rename(final, old)
    os.rename(tmp, final)
    if old is not None:
        shutil.rmtree(old)


def _require_groups(path: Path, group: str) -> None:
    """The root group at ``path`` and ``group`` inside it (metadata only; idempotent)."""
    root = zarr.open_group(path, mode="a", zarr_format=3)
    if group not in ("", "."):
        root.require_group(group)


# --- tables -------------------------------------------------------------------------------------

def _encoding(template: xr.Dataset, chunk: int) -> dict:
    """Chunks of ``chunk`` sims for every sim variable; no compression of maps (float32 noise)."""
    enc = {}
    for name, var in template.variables.items():
        if var.dims and var.dims[0] == "sim":
            enc[name] = {"chunks": (chunk, *var.shape[1:])}
            if var.dtype == np.float32 and var.ndim == 3:
                enc[name]["compressors"] = None
    return enc


def _sim_arrays(group: zarr.Group) -> list[zarr.Array]:
    return [a for _, a in group.arrays() if (a.metadata.dimension_names or ("",))[0] == "sim"]


def _trim(group: zarr.Group) -> None:
    """Cut every ``sim`` array after the last complete sim (see the module doc, rule 3)."""
    arrays = _sim_arrays(group)
    n = min(a.shape[0] for a in arrays)
    done = np.flatnonzero(group["complete"][:n])
    keep = int(done[-1]) + 1 if done.size else 0
    for arr in arrays:
        if arr.shape[0] != keep:
            arr.resize((keep, *arr.shape[1:]))


class Table:
    """An open table of simulations (see the module doc) in the store ``path`` (group ``group``,
    or the root): ids ``sims`` by position, ``complete`` flags and the chunk size."""

    def __init__(self, path, group: str | None):
        self.path, self.group = Path(path), group
        node = zarr.open_group(self.path, mode="r", path=group or "", zarr_format=3)
        self.sims = node["sim"][:]
        self.complete = node["complete"][:]
        self.chunk = int(node["complete"].chunks[0])

    def pending(self) -> list[tuple[int, int]]:
        return pending_chunks(self.complete, self.chunk)


def write_chunk(path, group: str | None, ds: xr.Dataset, lo: int, hi: int) -> None:
    """Write the ``sim`` variables of ``ds`` at positions ``lo:hi`` of a table, then mark them
    complete (what a task does; the run's writer holds the lock)."""
    keep = [n for n, v in ds.data_vars.items() if v.dims and v.dims[0] == "sim"]
    data = ds[keep].drop_vars([c for c in ds.coords]).transpose("sim", ...)
    region = {"sim": slice(lo, hi)}
    data.to_zarr(path, group=group, region=region, consolidated=False, zarr_format=3)
    flags = xr.Dataset({"complete": ("sim", np.ones(hi - lo, bool))})
    flags.to_zarr(path, group=group, region=region, consolidated=False, zarr_format=3)


def open_table(path, group: str | None, template, sims, *, chunk: int, attrs: dict, label: str) -> Table:
    """Create or reopen the table of ``sims`` in the store ``path`` (group ``group``) for a
    writer holding the lock (:func:`writing`).

    template: ``template(ids) -> xr.Dataset`` with dim ``sim`` = ids (lazy: only its structure
    is written) holding every variable of the table but ``complete``; attrs: what the table
    holds, recorded on creation and checked on reopening; chunk: sims per chunk (an existing
    table keeps its own). Ids of ``sims`` not yet held are appended in their order.
    """
    path = Path(path)
    ids = sim_ids(sims)
    node = path / group if group else path
    attrs = jsonable(attrs)
    if not (node / "zarr.json").exists():
        ds = template(ids)
        ds = ds.assign(complete=("sim", np.zeros(ids.size, bool), {"long_name": "this sim is written"}))
        ds = _text_coords(ds).assign_attrs(attrs)
        tmp = _temporary(path, group or "root")
        ds.to_zarr(tmp, mode="w", compute=False, consolidated=False, zarr_format=3, encoding=_encoding(ds, chunk))
        if group:
            _require_groups(path, str(Path(group).parent))
        os.rename(tmp, node)
    group_node = zarr.open_group(path, mode="r+", path=group or "", zarr_format=3)
    _trim(group_node)
    try:
        check_attrs(label, dict(group_node.attrs), attrs)
    except StoreMismatch:
        if group is None or group_node["complete"][:].any():
            raise
        shutil.rmtree(node)  # nothing measured with the other settings yet: replaced
        return open_table(path, group, template, sims, chunk=chunk, attrs=attrs, label=label)
    held = group_node["sim"][:]
    new = ids[~np.isin(ids, held)]
    if new.size:  # xarray rewrites the group's attrs from the Dataset's: keep them
        ds = template(new).drop_vars(lambda d: [n for n, v in d.variables.items() if "sim" not in v.dims])
        ds = ds.assign(complete=("sim", np.zeros(new.size, bool))).assign_attrs(dict(group_node.attrs))
        ds.to_zarr(path, group=group, mode="a", append_dim="sim", compute=False, consolidated=False, zarr_format=3)
    return Table(path, group)


def open_dataset(path, group: str | None = None) -> xr.Dataset:
    """A group of a store as a lazy Dataset (dask-backed, chunked as stored)."""
    return xr.open_zarr(path, group=group, consolidated=False)


# --- map stores ---------------------------------------------------------------------------------

def map_template(nside: int, units: str, fields=None):
    """``template(ids)`` of a map store: ``maps (sim, field, cell_ids)`` float32 of ``fields``
    (default :data:`~ensemble.conventions.FIELDS`: [u, ∂θu, ∂φu/sinθ]; or
    :data:`~ensemble.conventions.ALL_FIELDS`, with the second derivatives) (lazy), the fields
    and the RING pixel ids with their xdggs attributes."""
    import dask.array as da

    from .conventions import FIELDS, PIXEL_DIM, cell_attrs

    npix = 12 * int(nside) ** 2
    fields = list(FIELDS if fields is None else fields)
    long_name = "field, d/dtheta, (1/sin theta) d/dphi" + (
        "; covariant d2/dtheta2, d2/dphi2, d2/dtheta dphi" if len(fields) > len(FIELDS) else "")

    def template(ids: np.ndarray) -> xr.Dataset:
        maps = da.zeros((ids.size, len(fields), npix), dtype=np.float32, chunks=(max(ids.size, 1), len(fields), npix))
        return xr.Dataset(
            {"maps": (("sim", "field", PIXEL_DIM), maps, {"units": units, "long_name": long_name})},
            coords={"sim": ids, "field": fields,
                    PIXEL_DIM: (PIXEL_DIM, np.arange(npix, dtype=np.int64), cell_attrs(nside))})

    return template


def write_observed_map(path, maps: np.ndarray, attrs: dict) -> str:
    """Write (or replace) the observed map ``(3, npix)`` of a map store as float32 with
    ``attrs`` and its content hash ``observed_sha256``; returns the hash."""
    from .conventions import PIXEL_DIM

    values = np.asarray(maps, dtype=np.float32)
    sha = digest(values)
    group_attrs = dict(zarr.open_group(path, mode="r").attrs)  # xarray rewrites them: keep them
    var = xr.Variable(("field", PIXEL_DIM), values,
                      {**jsonable(attrs), "units": group_attrs.get("units", ""), "observed_sha256": sha})
    exists = "observed" in zarr.open_group(path, mode="r")
    xr.Dataset({"observed": var}, attrs=group_attrs).to_zarr(
        path, mode="a", consolidated=False, zarr_format=3, encoding={} if exists else {"observed": {"compressors": None}})
    return sha


def observed_map(path) -> tuple[np.ndarray, dict] | None:
    """``(observed map (3, npix) float32, attrs)`` of a map store, or None if it has none or
    the stored values are not those recorded (a write that did not finish, a lost chunk)."""
    group = zarr.open_group(path, mode="r")
    if "observed" not in group:
        return None
    arr = group["observed"]
    values, attrs = arr[...], dict(arr.attrs)
    if attrs.get("observed_sha256") != digest(values):
        return None
    return values, attrs


def read_attrs(path, group: str | None = None) -> dict:
    """The attrs of a group of a store."""
    return dict(zarr.open_group(path, mode="r", path=group or "").attrs)


def set_attrs(path, attrs: dict, group: str | None = None) -> None:
    """Update the attrs of a group of a store (by its writer, holding the lock)."""
    zarr.open_group(path, mode="r+", path=group or "").attrs.update(jsonable(attrs))
