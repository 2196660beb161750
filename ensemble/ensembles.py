"""Ensembles of prepared maps: one protocol for generators, prepared sources and map stores.

Every step that reads simulations takes an :class:`Ensemble`, so "stream or store" is just
which ensemble is passed: :class:`Generated` draws seeded simulations on demand,
:class:`MapStore` reads a map store, and :class:`ensemble.sources.PreparedEnsemble` prepares a
source's files. Maps are ``(n, 3, npix)`` [u, ∂θu, ∂φu/sinθ], RING.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import zarr

from . import store
from .conventions import PROVENANCE_KEYS


@runtime_checkable
class Ensemble(Protocol):
    """What a step needs of an ensemble: its resolution, its simulation ids, the attrs that
    describe (and so must identify) its maps, the maps of any ids, and the observed map."""

    nside: int
    sims: np.ndarray

    def attrs(self) -> dict: ...

    def draw_batch(self, ids, dtype=np.float64) -> np.ndarray: ...

    def observed(self) -> tuple[np.ndarray, dict] | None: ...


class Generated:
    """Simulations ``sims`` of a seeded generator (a :class:`~ensemble.generators.MapGenerator`),
    and optionally simulation ``observed[1]`` of the generator ``observed[0]`` as the observed
    map; ``describe``: attrs recorded beside the generator's (e.g. the beam FWHM)."""

    def __init__(self, generator, sims, observed: tuple[object, int] | None = None, describe: dict | None = None):
        if observed is not None:
            _check_like(observed[0], generator)
        self.generator = generator
        self.nside = int(generator.nside)
        self.sims = store.sim_ids(sims)
        self._observed = observed
        self.describe = dict(describe or {})

    def attrs(self) -> dict:
        return {**self.generator.attrs(), **self.describe}

    def draw_batch(self, ids, dtype=np.float64) -> np.ndarray:
        return self.generator.draw_batch(ids, dtype=dtype)

    def observed(self) -> tuple[np.ndarray, dict] | None:
        if self._observed is None:
            return None
        gen, sim = self._observed
        return gen.draw(sim), {**gen.attrs(), "observed_sim": int(sim)}


def _check_like(observed, sims) -> None:
    """ValueError unless the observed map's generator draws maps of the simulations' field
    (T, E or B) and fields (with or without second derivatives) at their Nside."""
    mine, theirs = observed.attrs(), sims.attrs()
    for key in ("nside", "field", "fields"):
        if key in mine and key in theirs and mine[key] != theirs[key]:
            raise ValueError(f"the observed map's generator draws {key} {mine[key]}, the simulations' "
                             f"{theirs[key]}: the observed map must be made like the simulations "
                             "(simulate.observed.params)")


class MapStore:
    """The map store at ``path`` as an ensemble of its complete simulations (float32 maps), or
    of those among ``sims``.

    Sims recorded as failed (``failed_sims``: unreadable files, ids the source does not offer)
    are left out; any other sim not yet written is an error naming the store."""

    def __init__(self, path, sims=None):
        self.path = Path(path)
        self._absolute = self.path.absolute()  # where workers in other folders read it
        if self.path.is_file():
            raise ValueError(f"map store {self.path}: is a file, not a map store (a folder made by `ensemble "
                             "simulate` or `ensemble ingest`)")
        if not (self.path / "zarr.json").exists():
            raise FileNotFoundError(f"map store {self.path}: not found (run `ensemble simulate` or `ensemble ingest` first)")
        group = zarr.open_group(self.path, mode="r")
        if "maps" not in group:
            raise ValueError(f"{self.path} is not a map store (no 'maps' array)")
        self._attrs = dict(group.attrs)
        n = min(group["sim"].shape[0], group["complete"].shape[0])
        ids, complete = group["sim"][:n], group["complete"][:n]
        failed = {int(k) for k in self._attrs.get("failed_sims", {})}
        missing = ids[~complete & ~np.isin(ids, list(failed))]
        if missing.size:
            holder = store.lock_holder(self.path)
            advice = ("rerun the command that builds it to complete it" if holder is None else
                      f"it is being written by {holder}: wait for that run to finish (if that process is gone, "
                      "rerun the command that builds it)")
            raise ValueError(f"map store {self.path}: {missing.size} sims are not written (first: "
                             f"{missing[:5].tolist()}); {advice}")
        store.check_lost(self.path, group, ids, complete, group["complete"].chunks[0],
                         "rerun the command that built the store to write them again")
        self.positions = np.flatnonzero(complete)
        self.sims = ids[self.positions]
        self.held = (self.sims, self.positions)  # draw_batch serves every complete sim (a chunk may hold others)
        if sims is not None:  # a subset, in the store's order
            wanted = store.sim_ids(sims)
            absent = wanted[~np.isin(wanted, self.sims)]
            if absent.size:
                raise ValueError(f"map store {self.path}: does not hold sims {absent[:10].tolist()} of the run's "
                                 f"{wanted.size} (it holds {self.sims.size})")
            keep = np.isin(self.sims, wanted)
            self.positions, self.sims = self.positions[keep], self.sims[keep]
        self.failed = sorted(failed & set(ids.tolist()))
        self.nside = int(self._attrs["nside"])
        self.revised = dict(self._attrs.get("revised", {}))  # sim → times prepared again (its files changed)

    def attrs(self) -> dict:
        listing = (*self._attrs.get("listing_keys", ()), "listing_keys")  # the source's files as last ingested
        return {k: v for k, v in self._attrs.items()
                if k not in (*PROVENANCE_KEYS, *listing, "chunk_size", "failed_sims", "notes", "inputs", "revised")}

    def draw_batch(self, ids, dtype=np.float32) -> np.ndarray:
        """Maps of ``ids`` ``(n, 3, npix)`` as stored (float32), in ``dtype``."""
        pos = self._positions(np.asarray(ids, dtype=np.int64))
        maps = zarr.open_array(self._absolute / "maps", mode="r")
        if pos.size and np.array_equal(pos, np.arange(pos[0], pos[0] + pos.size)):
            out = maps[int(pos[0]):int(pos[-1]) + 1]
        else:
            out = maps.get_orthogonal_selection((pos,))
        return out.astype(dtype, copy=False)

    def _positions(self, ids: np.ndarray) -> np.ndarray:
        sims, positions = self.held
        order = np.argsort(sims)
        at = np.searchsorted(sims, ids, sorter=order)
        found = order[np.minimum(at, order.size - 1)]
        if not np.array_equal(sims[found], ids):
            raise ValueError(f"map store {self.path}: holds no sim {ids[sims[found] != ids][:5].tolist()}")
        return positions[found]

    def observed(self) -> tuple[np.ndarray, dict] | None:
        """The stored observed map and its attrs; None if the store has none, an error if its
        values are not those recorded (a write that did not finish, a lost chunk)."""
        held = store.observed_map(self.path)
        if held is None and "observed" in zarr.open_group(self.path, mode="r"):
            raise ValueError(f"map store {self.path}: its observed map does not match its recorded hash (a write "
                             "that did not finish, or a lost chunk); rerun the command that built it to rewrite it")
        return held


def noise_store(path, maps) -> MapStore:
    """The noise-only map store at ``path``, refused unless it is like the ensemble ``maps``
    whose noise it is (Nside, field, units), another store than theirs, and holds an observed
    map (the noise of the data, which the noise-only group compares with its simulations)."""
    noise = MapStore(path)
    label = getattr(maps, "path", "streamed")
    if noise.nside != maps.nside:
        raise ValueError(f"noise store {path}: Nside {noise.nside}, but the maps ({label}) are Nside {maps.nside}; "
                         f"give a noise store at Nside {maps.nside}")
    mine, theirs = noise.attrs(), maps.attrs()
    for key in ("field", "units"):
        if key in mine and key in theirs and mine[key] != theirs[key]:
            raise ValueError(f"noise store {path}: {key} {mine[key]!r}, but the maps ({label}) have {theirs[key]!r}; "
                             "give the store of these maps' noise")
    if hasattr(maps, "path") and noise.path.resolve() == Path(maps.path).resolve():
        raise ValueError(f"noise store {path}: is the store of the maps themselves; give the store of their "
                         "noise-only simulations")
    if noise.observed() is None:  # (one whose hash fails is named as such)
        raise ValueError(f"noise store {path}: holds no observed map (the noise of the data, e.g. the half-mission "
                         "half-difference), which the noise-only group compares with the simulations")
    return noise
