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
2. **Atomic creation.** A table's template (every variable and coordinate, no sims) is
   written by xarray into a folder beside the store, then renamed into place; so are the
   observed and inference Datasets. A kill leaves either nothing or the whole group, to which
   the run's ids are then appended (rule 3).
3. **Growing.** New ids are appended by growing every ``sim`` array (zarr ``resize``).
   Reopening trims every ``sim`` array after the last complete sim, which repairs a kill in
   between (arrays of other lengths, ids never written).
4. **Chunks by position.** A task writes whole chunks (zarr, by position), then marks them
   complete; a rerun rewrites every chunk not marked complete, and no two tasks write one
   chunk.
5. **Provenance checked.** The attrs recorded at creation are compared on every reopening
   (:class:`StoreMismatch`), except :data:`~ensemble.conventions.PROVENANCE_KEYS`.
"""

from __future__ import annotations

import os
import shutil
import socket
import time
import uuid
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from functools import lru_cache
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import zarr

from .conventions import ADDED_ATTRS, PROVENANCE_KEYS, digest, first_ids, jsonable
from .xarrays import xr


class StoreMismatch(ValueError):
    """A store holds data made with other settings than the run asks for."""


class StoreLocked(RuntimeError):
    """Another process is writing the store."""


def lock_path(path) -> Path:
    """The lock file of the store at ``path``: ``<path>.lock``, beside it."""
    path = Path(path)
    return path.with_name(path.name + ".lock")


def _marker(lock: Path) -> tuple[str, str]:
    """``(pid, host)`` of a lock file's marker ("?" for what it lacks); OSError if unreadable."""
    pid, host = (lock.read_text().splitlines() + ["?", "?"])[:2]
    return pid, host


def _holder(lock: Path) -> str:
    """``pid P on host H since T`` from a lock file's marker (as far as it can be read)."""
    try:
        pid, host = _marker(lock)
        since = datetime.fromtimestamp(lock.stat().st_mtime, timezone.utc).isoformat(timespec="seconds")
    except OSError:
        return "another process"
    if (pid, host) == ("?", "?"):
        return f"a process that has not yet recorded itself in the lock (since {since})"
    return f"pid {pid} on host {host} since {since}"


def lock_holder(path) -> str | None:
    """Who holds the write lock of the store at ``path`` (:func:`_holder`), or None if no lock
    file exists (a lock of a dead writer is reported too: only a writer can tell it is stale)."""
    lock = lock_path(path)
    return _holder(lock) if lock.exists() else None


EXITING_WAIT = 10.0
"""Seconds a writer waits for a lock holder of this host that was killed and is still exiting
(a zombie, not yet reaped: it writes nothing more, but its pid still looks alive)."""


EMPTY_MARKER_AGE = 2.0
"""Seconds after which an empty lock marker is stale: a writer writes its pid into the marker
as soon as it creates it, so one that stays empty was killed in between."""


def _empty_marker(lock: Path) -> os.stat_result | None:
    """The stat of the lock's marker if it is empty (None if it holds a record or is gone)."""
    try:
        marker = os.lstat(lock)
    except OSError:
        return None
    return marker if marker.st_size == 0 else None


def _break_empty_marker(lock: Path, marker: os.stat_result) -> None:
    """Remove the empty marker ``marker`` of ``lock``, unless another writer replaced it since:
    it is moved aside (atomic), and put back if what was moved is not that marker."""
    aside = lock.with_name(f"{lock.name}.stale-{os.getpid()}-{uuid.uuid4().hex}")
    try:
        os.rename(lock, aside)
    except FileNotFoundError:
        return
    moved = os.lstat(aside)
    if (moved.st_ino, moved.st_dev) != (marker.st_ino, marker.st_dev):
        try:
            os.link(aside, lock)  # a live writer's marker: back in place (unless a third one took the path)
        except FileExistsError:
            pass
    os.unlink(aside)


def _exiting(lock: Path) -> bool:
    """True if the lock's marker names a process of this host that has exited but is not yet
    reaped."""
    import psutil

    try:
        pid, host = _marker(lock)
        return host == socket.gethostname() and psutil.Process(int(pid)).status() == psutil.STATUS_ZOMBIE
    except (OSError, ValueError, psutil.Error):
        return False


def check_outside_stores(path, label: str) -> None:
    """ValueError if ``path`` (``label``: what it is, e.g. "result store") is inside a zarr
    store (a parent folder holding ``zarr.json`` or ``.zgroup``): zarr would take what is
    written there for a broken part of that store."""
    for parent in Path(path).absolute().parents:
        if (parent / "zarr.json").exists() or (parent / ".zgroup").exists():
            raise ValueError(f"{label} {path} is inside the zarr store {parent}; choose a path outside it")


def check_folder(path, label: str) -> None:
    """ValueError if the folder ``path`` (``label``: what it is, e.g. "report folder") is a
    zarr store or inside one (:func:`check_outside_stores`)."""
    if (Path(path) / "zarr.json").exists() or (Path(path) / ".zgroup").exists():
        raise ValueError(f"{label} {path} is a zarr store; choose another folder")
    check_outside_stores(path, label)


def _check_kind(path: Path, kind: str | None) -> None:
    """ValueError if ``path`` is a file, a folder that is not a zarr store, a store of the
    other kind (``kind``: "map", "result" or None for any), or inside another zarr store."""
    check_outside_stores(path, {"map": "map store", "result": "result store"}.get(kind, "store"))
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
    another live process holds it (a lock of a dead process on this host is taken over, once
    it is reaped if it is still exiting: :data:`EXITING_WAIT`; so is an empty one, left by a
    writer killed as it created it, once it is :data:`EMPTY_MARKER_AGE` old).
    kind: "map" or "result", checked against what is at ``path``. A file-system error that
    names no file is raised again naming the store."""
    from filelock import SoftFileLock, Timeout

    path = Path(path)
    _check_kind(path, kind)
    lock_file = lock_path(path)
    lock = SoftFileLock(lock_file, timeout=0)
    deadline = time.monotonic() + EXITING_WAIT
    while True:  # a killed holder still exiting is waited for; its lock is then stale, and taken over
        try:
            lock.acquire()
            break
        except Timeout:
            empty = _empty_marker(lock_file)
            if empty is not None and time.time() - empty.st_mtime >= EMPTY_MARKER_AGE:
                _break_empty_marker(lock_file, empty)
                continue
            if not ((empty is not None or _exiting(lock_file)) and time.monotonic() < deadline):
                raise StoreLocked(f"store {path} is being written by {_holder(lock_file)} ({socket.gethostname()} "
                                  f"is this host); wait, or remove the lock {lock_file} if that process is gone"
                                  ) from None
            time.sleep(0.1)
    try:
        _remove_temporaries(path)
        yield
    except OSError as exc:
        if exc.filename is None and exc.errno is not None:
            raise OSError(exc.errno, exc.strerror, str(path)) from exc
        raise
    finally:
        lock.release()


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


def differences(stored: dict, expect: dict) -> list[tuple[str, object, object]]:
    """``(key, stored, expected)`` for every key of ``expect`` but the provenance keys whose
    stored value (for a key a store may predate, :data:`~ensemble.conventions.ADDED_ATTRS`)
    differs."""
    out = []
    for key, want in jsonable(expect).items():
        if key in PROVENANCE_KEYS:
            continue
        have = stored.get(key, ADDED_ATTRS.get(key, "<missing>"))
        same = (have == want) if not isinstance(want, float) else (
            isinstance(have, (int, float)) and float(have) == want)
        if not same:
            out.append((key, have, want))
    return out


def same_attrs(stored: dict, expect: dict) -> bool:
    """True if ``stored`` holds every non-provenance key of ``expect`` with its value."""
    return not differences(stored, expect)


HASHED = {"model_cl": "the spectrum of the maps, with their beam and pixel window: the generator's spectrum, "
                      "fwhm_arcmin, pixwin or lmax",
          "mask": "the mask's pixels",
          "beam": "the b_l of the beam file: it changed since the store was made"}
"""What the hash ``<key>_sha256`` of a setting stands for, for the user who changed it."""


def check_attrs(label: str, stored: dict, expect: dict) -> None:
    """StoreMismatch naming the first key of ``expect`` (but the provenance keys) whose
    stored value differs (and, for a hash, the settings it stands for)."""
    for key, have, want in differences(stored, expect)[:1]:
        hint = HASHED.get(key.removesuffix("_sha256")) if key.endswith("_sha256") else None
        raise StoreMismatch(f"{label}: {key}{f' ({hint})' if hint else ''} is {have!r} in the store but the run asks "
                            f"for {want!r}; use another store (or group) for other settings")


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
    _write_new(_text_coords(ds), tmp)
    if group:
        _require_groups(path, str(Path(group).parent))
    old = _temporary(path, f"old-{group or 'root'}") if final.exists() else None
    if old is not None:  # beside the store: removed by the next writer if a kill lands here
        os.rename(final, old)
    os.rename(tmp, final)
    if old is not None:
        shutil.rmtree(old)


def _write_new(ds: xr.Dataset, folder: Path, **kwargs) -> None:
    """xarray's zarr v3 write of a small Dataset into the new folder ``folder``: made in memory,
    then written one file per key (zarr's own writes take three trips to its I/O thread per
    array: 90 against 45 ms for the 18 arrays of an observed measurement). Dask-backed data,
    which the scheduler's workers would write, go to the folder directly."""
    if any(v.chunks is not None for v in ds.variables.values()):
        ds.to_zarr(folder, mode="w", consolidated=False, zarr_format=3, **kwargs)
        return
    keys = {}
    ds.to_zarr(zarr.storage.MemoryStore(keys), mode="w", consolidated=False, zarr_format=3, **kwargs)
    for key, buffer in keys.items():
        file = folder / key
        file.parent.mkdir(parents=True, exist_ok=True)
        file.write_bytes(buffer.to_bytes())


def _require_groups(path: Path, group: str) -> None:
    """The root group at ``path`` and ``group`` inside it (metadata only; idempotent)."""
    root = zarr.open_group(path, mode="a", zarr_format=3)
    if group not in ("", "."):
        root.require_group(group)


# --- tables -------------------------------------------------------------------------------------

IDS_CHUNK = 1 << 16
"""Ids per chunk of a table's ``sim`` array: written by the run's writer alone, so in few files."""


def _encoding(template: xr.Dataset, chunk: int) -> dict:
    """Chunks of ``chunk`` sims for every sim variable but the ids, uncompressed: maps and
    measurements are noise-like floats, beside small integer counts (zstd saves a fifth of a
    result chunk's bytes and costs a third of its write)."""
    enc = {}
    for name, var in template.variables.items():
        if var.dims and var.dims[0] == "sim":
            enc[name] = {"chunks": (IDS_CHUNK, *var.shape[1:])} if name == "sim" else {
                "chunks": (chunk, *var.shape[1:]), "compressors": None}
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


def lost_chunks(folder: Path, node: zarr.Group, complete: np.ndarray, chunk: int) -> dict[int, list[str]]:
    """The sim chunks marked complete (any sim of them) whose file is missing or of another
    size in some array of the table ``node`` (in ``folder``), with those arrays' names: a
    chunk file deleted, or a copy of the store taken while it was written. The other dims are
    in one chunk; the size is known for an array stored uncompressed."""
    lost: dict[int, list[str]] = {}
    indices = np.unique(np.flatnonzero(complete) // chunk)
    for arr in (a for a in _sim_arrays(node) if a.basename not in ("sim", "complete")):
        raw = [type(c).__name__ for c in arr.metadata.codecs] == ["BytesCodec"]
        size = int(np.prod(arr.chunks)) * arr.dtype.itemsize if raw else None
        tail = (0,) * (arr.ndim - 1)
        for index in indices:
            file = folder / arr.basename / arr.metadata.chunk_key_encoding.encode_chunk_key((int(index), *tail))
            try:
                bad = size is not None and file.stat().st_size != size
            except FileNotFoundError:
                bad = True
            if bad:
                lost.setdefault(int(index), []).append(arr.basename)
    return dict(sorted(lost.items()))


def lost_sims(lost: dict[int, list[str]], sims: np.ndarray, chunk: int) -> np.ndarray:
    """The ids (of ``sims``, by position) of the chunks ``lost`` (:func:`lost_chunks`)."""
    return np.concatenate([sims[i * chunk:(i + 1) * chunk] for i in sorted(lost)] or [sims[:0]])


def describe_lost(lost: dict[int, list[str]], sims: np.ndarray, chunk: int) -> str:
    """``N sims (ids …; arrays …)`` of the chunks ``lost`` (:func:`lost_chunks`)."""
    ids = lost_sims(lost, sims, chunk)
    names = sorted({name for names in lost.values() for name in names})
    return f"{ids.size} sims (ids {first_ids(ids)}; arrays {', '.join(names)})"


def check_lost(folder: Path, node: zarr.Group, sims: np.ndarray, complete: np.ndarray, chunk: int,
               advice: str) -> None:
    """ValueError naming the sims of the table ``node`` whose complete chunks lost files
    (:func:`lost_chunks`), and ``advice``."""
    lost = lost_chunks(folder, node, complete, chunk)
    if lost:
        raise ValueError(f"store {folder}: the files of {describe_lost(lost, sims, chunk)} are missing or truncated; "
                         f"{advice}")


class LostChunksWarning(UserWarning):
    """Chunks marked complete whose files are missing or truncated: they are written again."""


def _open_table_group(path: Path, group: str | None, mode: str) -> zarr.Group:
    """The zarr group of a table; ValueError naming the store if a folder of it is not read as
    an array or a group (its ``zarr.json`` lost) or it lacks ``sim`` or ``complete``."""
    folder = path / group if group else path
    node = zarr.open_group(path, mode=mode, path=group or "", zarr_format=3)
    with warnings.catch_warnings():  # zarr warns of each folder it cannot read: named below
        warnings.simplefilter("ignore")
        known = {name for name, _ in node.members()}
    broken = sorted({p.name for p in folder.iterdir() if p.is_dir() and p.name not in known
                     and not p.name.startswith(".") and p.name != "observed"} |  # (the observed map: its hash)
                    {name for name in ("sim", "complete") if name not in known})
    if broken:
        raise ValueError(f"store {folder}: the metadata of the arrays {broken} is missing ({folder / broken[0]}"
                         "/zarr.json): the store is damaged; delete it (or this group) and rerun the command that "
                         "made it")
    return node


class Table:
    """An open table of simulations (see the module doc) in the store ``path`` (group ``group``,
    or the root): ids ``sims`` by position, ``complete`` flags and the chunk size. A table
    missing an array's metadata is an error naming it."""

    def __init__(self, path, group: str | None):
        self.path, self.group = Path(path), group
        node = _open_table_group(self.path, group, "r")
        self.sims = node["sim"][:]
        self.complete = node["complete"][:]
        self.chunk = int(node["complete"].chunks[0])
        self._node, self._folder = node, self.path / group if group else self.path

    def lost(self) -> dict[int, list[str]]:
        """:func:`lost_chunks` of this table."""
        return lost_chunks(self._folder, self._node, self.complete, self.chunk)

    def check_lost(self, advice: str) -> None:
        """:func:`check_lost` of this table."""
        check_lost(self._folder, self._node, self.sims, self.complete, self.chunk, advice)

    def pending(self) -> list[tuple[int, int]]:
        return pending_chunks(self.complete, self.chunk)

    def chunks(self) -> Chunks:
        """How the tasks of a run write this table's chunks."""
        return Chunks(str(self.path.absolute()), self.group or "")  # (absolute: workers run in other folders)


@dataclass(frozen=True)
class Chunks:
    """What the tasks of one run get to write whole chunks of a table (picklable). zarr writes
    a chunk's arrays concurrently, each in the order of dims it is stored in, then its
    complete flags; each process opens the table's arrays once per run, since their metadata
    does not change while the run's writer holds the lock (xarray's region writes open, check
    and encode the whole group for every chunk: 3x the time)."""

    path: str
    group: str
    run: str = field(default_factory=lambda: uuid.uuid4().hex)

    def write(self, ds: xr.Dataset, lo: int, hi: int) -> None:
        """Write the ``sim`` variables of ``ds`` at positions ``lo:hi``, then mark them complete."""
        from zarr.core.sync import sync

        data = {name: var.variable for name, var in ds.data_vars.items() if "sim" in var.dims}
        sync(_write_region(_arrays(self), data, lo, hi))


@lru_cache(maxsize=8)
def _arrays(chunks: Chunks) -> dict:
    """The zarr arrays of the table of ``chunks`` (``AsyncArray`` by name), opened once per run."""
    from zarr.api.asynchronous import open_group
    from zarr.core.sync import sync

    async def opened() -> dict:  # every chunk written, even one all of the fill value: a chunk file is a promise
        node = await open_group(store=chunks.path, mode="r+", path=chunks.group, zarr_format=3)
        return {name: arr.with_config({"write_empty_chunks": True}) async for name, arr in node.arrays()}

    return sync(opened())


async def _write_region(arrays: dict, data: dict[str, xr.Variable], lo: int, hi: int) -> None:
    """:meth:`Chunks.write` on zarr's event loop; every write has ended when it raises."""
    import asyncio

    async def put(name: str, var: xr.Variable) -> None:
        arr = arrays[name]
        await arr.setitem(slice(lo, hi), var.transpose(*arr.metadata.dimension_names).values)

    done = await asyncio.gather(*(put(name, var) for name, var in data.items()), return_exceptions=True)
    for error in done:
        if isinstance(error, BaseException):
            raise error
    await arrays["complete"].setitem(slice(lo, hi), np.ones(hi - lo, bool))


def _extend(node: zarr.Group, ids: np.ndarray) -> None:
    """Append ``ids`` to the table ``node``: every ``sim`` array grown and the ids written (no
    data). The new ``complete`` flags read False: the chunks past the old end hold none (zarr's
    fill value), the rest of the last old chunk is written. A kill in between leaves arrays of
    other lengths or ids not written, which :func:`_trim` repairs."""
    n = node["sim"].shape[0]
    for arr in _sim_arrays(node):
        arr.resize((n + ids.size, *arr.shape[1:]))
    node["sim"][n:] = ids
    flags = node["complete"]
    chunk = flags.chunks[0]
    flags[n:min(-(-n // chunk) * chunk, n + ids.size)] = False


def open_table(path, group: str | None, template: Callable[[], xr.Dataset], sims, *, chunk: int, attrs: dict,
               label: str) -> Table:
    """Create or reopen the table of ``sims`` in the store ``path`` (group ``group``) for a
    writer holding the lock (:func:`writing`).

    template: called when the table is created, a Dataset of no sims (dim ``sim`` of length
    0) holding every variable of the table but ``complete``, whose structure and coordinates
    xarray writes (the table is created empty); attrs: what the table holds, recorded on
    creation and checked on reopening; chunk: sims per chunk (an existing table keeps its
    own). Ids of ``sims`` not yet held are appended in their order (zarr grows the ``sim``
    arrays). A table of other attrs is replaced if it holds no sim and no observed map yet,
    else refused (:class:`StoreMismatch`).
    """
    path = Path(path)
    ids = sim_ids(sims)
    node = path / group if group else path
    attrs = jsonable(attrs)
    if not (node / "zarr.json").exists():
        ds = template().assign(complete=("sim", np.zeros(0, bool), {"long_name": "this sim is written"}))
        ds = _text_coords(ds).assign_attrs(attrs)
        tmp = _temporary(path, group or "root")
        _write_new(ds, tmp, encoding=_encoding(ds, chunk))
        if group:
            _require_groups(path, str(Path(group).parent))
        os.rename(tmp, node)
    group_node = _open_table_group(path, group, "r+")
    _trim(group_node)
    try:
        check_attrs(label, dict(group_node.attrs), attrs)
    except StoreMismatch:
        if group_node["complete"][:].any() or "observed" in group_node:
            raise
        shutil.rmtree(node)  # nothing written with the other settings yet: replaced
        return open_table(path, group, template, sims, chunk=chunk, attrs=attrs, label=label)
    new = ids[~np.isin(ids, group_node["sim"][:])]
    if new.size:
        _extend(group_node, new)
    table = Table(path, group)
    lost = table.lost()
    if lost:  # written again by this run
        warnings.warn(f"{label}: the files of {describe_lost(lost, table.sims, table.chunk)} are missing or "
                      "truncated though marked complete; writing them again", LostChunksWarning, stacklevel=2)
        table = unmark(path, group, lost_sims(lost, table.sims, table.chunk))
    return table


def open_dataset(path, group: str | None = None) -> xr.Dataset:
    """A group of a store as a lazy Dataset (dask-backed, chunked as stored)."""
    return xr.open_zarr(path, group=group, consolidated=False)


# --- map stores ---------------------------------------------------------------------------------

def map_template(nside: int, units: str, fields=None) -> xr.Dataset:
    """The template of a map store (:func:`open_table`): ``maps (sim, field, cell_ids)``
    float32 of ``fields`` (default :data:`~ensemble.conventions.FIELDS`: [u, ∂θu, ∂φu/sinθ];
    or :data:`~ensemble.conventions.ALL_FIELDS`, with the second derivatives) for no sims, the
    fields and the RING pixel ids with their xdggs attributes."""
    from .conventions import FIELDS, PIXEL_DIM, cell_attrs

    npix = 12 * int(nside) ** 2
    fields = list(FIELDS if fields is None else fields)
    long_name = "field, d/dtheta, (1/sin theta) d/dphi" + (
        "; covariant d2/dtheta2, d2/dphi2, d2/dtheta dphi" if len(fields) > len(FIELDS) else "")
    maps = np.zeros((0, len(fields), npix), dtype=np.float32)
    return xr.Dataset(
        {"maps": (("sim", "field", PIXEL_DIM), maps, {"units": units, "long_name": long_name})},
        coords={"sim": np.zeros(0, np.int64), "field": fields,
                PIXEL_DIM: (PIXEL_DIM, np.arange(npix, dtype=np.int64), cell_attrs(nside))})


def write_observed_map(path, maps: np.ndarray, attrs: dict) -> str:
    """Write (or replace) the observed map ``(3, npix)`` of a map store as float32 with
    ``attrs`` and its content hash ``observed_sha256``; returns the hash. An earlier one is
    removed first: xarray would keep its attrs (those of a write that did not finish)."""
    from .conventions import PIXEL_DIM

    values = np.asarray(maps, dtype=np.float32)
    sha = digest(values)
    group = zarr.open_group(path, mode="r+")
    group_attrs = dict(group.attrs)  # xarray rewrites them: keep them
    if "observed" in group:
        del group["observed"]
    var = xr.Variable(("field", PIXEL_DIM), values,
                      {**jsonable(attrs), "units": group_attrs.get("units", ""), "observed_sha256": sha})
    xr.Dataset({"observed": var}, attrs=group_attrs).to_zarr(
        path, mode="a", consolidated=False, zarr_format=3, encoding={"observed": {"compressors": None}})
    return sha


def observed_map(path) -> tuple[np.ndarray, dict] | None:
    """``(observed map (3, npix) float32, attrs)`` of a map store, or None if it has none or
    the stored values are not those recorded (a write that did not finish, a lost chunk)."""
    group = zarr.open_group(path, mode="r")
    if "observed" not in group:
        return None
    arr = group["observed"]
    values = arr[...]
    attrs = {k: v for k, v in arr.attrs.items() if not k.startswith("_")}  # (not xarray's encoding: _FillValue)
    if attrs.get("observed_sha256") != digest(values):
        return None
    return values, attrs


def unmark(path, group: str | None, ids) -> Table:
    """Mark the sims ``ids`` of a table not written (by its writer, holding the lock), so that
    they are written again; the table reopened."""
    node = zarr.open_group(path, mode="r+", path=group or "")
    positions = np.flatnonzero(np.isin(node["sim"][:], np.asarray(ids, dtype=np.int64)))
    flags = node["complete"]
    flags.set_coordinate_selection(positions, np.zeros(positions.size, bool))
    return Table(path, group)


def read_attrs(path, group: str | None = None) -> dict:
    """The attrs of a group of a store."""
    return dict(zarr.open_group(path, mode="r", path=group or "").attrs)


def set_attrs(path, attrs: dict, group: str | None = None) -> None:
    """Update the attrs of a group of a store (by its writer, holding the lock)."""
    zarr.open_group(path, mode="r+", path=group or "").attrs.update(jsonable(attrs))
