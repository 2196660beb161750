"""α and D over a whole ensemble, chunk by chunk, into a result store.

A source is a map store (:class:`StoreSource`) or a generator streamed without storing its maps
(:class:`StreamSource`); both hand out float32 maps ``(n, 3, npix)`` for positions ``lo:hi``,
so that a stored and a streamed ensemble give bit-identical results. Each chunk is one dask
task (load or draw → fused kernel → write → mark complete), so memory is bounded by the
chunks in flight and reruns only measure chunks not yet complete.
"""

from __future__ import annotations

from pathlib import Path

import dask
import numpy as np
import zarr

from . import compute, statistics, store
from .provenance import provenance_attrs


class StoreSource:
    """The maps of a map store; ``expect`` (nside, lmax, fwhm_arcmin, units) is checked."""

    def __init__(self, path, expect: dict | None = None):
        ds = store.open_map_store(path, expect)
        self.path = str(path)
        self.sims = ds.sim.values
        self.chunk = int(ds.maps.data.chunksize[0])
        self.nside = int(ds.attrs["nside"])
        self.attrs = {k: v for k, v in ds.attrs.items() if k not in (*store.PROVENANCE_KEYS, "chunk_size")}
        self._observed = "observed" in ds

    def load(self, lo: int, hi: int) -> np.ndarray:
        return zarr.open_array(Path(self.path) / "maps", mode="r")[lo:hi]

    def observed(self):
        """``(maps (3, npix) float32, attrs)`` or None."""
        if not self._observed:
            return None
        arr = zarr.open_array(Path(self.path) / "observed", mode="r")
        return arr[...], dict(arr.attrs)


class StreamSource:
    """Sims ``sims`` of ``generator`` drawn on demand and cast to float32 as a store would;
    ``observed``: optional ``(generator, sim)``; ``expect`` is recorded as in a map store."""

    def __init__(self, generator, sims, expect: dict, observed=None, chunk: int = 16):
        self.generator = generator
        self.sims = np.asarray(sims, dtype=np.int64)
        self.chunk = chunk
        self.nside = generator.nside
        self.attrs = {**store._json(generator.attrs()), **expect}
        self._observed = observed

    def load(self, lo: int, hi: int) -> np.ndarray:
        return self.generator.draw_batch(self.sims[lo:hi], dtype=np.float32)

    def observed(self):
        if self._observed is None:
            return None
        gen, sim = self._observed
        return np.asarray(gen.draw(sim), dtype=np.float32), {**store._json(gen.attrs()), "observed_sim": sim}


def _measure_chunk(source, results: str, group: str, lo: int, hi: int, footprint, thresholds,
                   directions_nside) -> int:
    ds = statistics.measure(source.load(lo, hi), footprint, thresholds, directions_nside=directions_nside)
    store.write_results(results, group, ds, lo, hi)
    return lo


def _template(source, footprint, thresholds, directions_nside, chunk):
    import dask.array as da

    npix = 12 * source.nside**2
    maps = da.zeros((source.sims.size, 3, npix), chunks=(chunk, 3, npix), dtype=np.float32)
    return statistics.measure(maps, footprint, thresholds, directions_nside=directions_nside)


def measure_ensemble(source, results, footprint, thresholds, *, group: str = "default",
                     directions_nside: int | None = 8, chunk_size: int | None = None, config: dict | None = None,
                     client=None, num_threads: int | None = None, progress: bool = True) -> list[int]:
    """Measure every sim of ``source`` not yet complete in ``results``/``group`` (and the
    observed map, if the source has one and the group has not).

    footprint: :class:`~ensemble.masks.Footprint`; thresholds:
    :class:`~ensemble.statistics.Thresholds`; chunk_size: sims per result chunk (default: the
    source's); other thresholds or masks need another group (else StoreMismatch).
    Returns the start positions of the chunks measured by this call.
    """
    results = str(results)
    chunk = chunk_size or source.chunk
    template = _template(source, footprint, thresholds, directions_nside, chunk)
    attrs = {**source.attrs, **footprint.attrs(), "nu": list(thresholds.nu), "dnu": thresholds.dnu,
             "directions_nside": directions_nside, **provenance_attrs(config)}
    pending, chunk = store.prepare_results(results, group, template, source.sims, chunk_size=chunk, attrs=attrs)
    observed = source.observed()
    if observed is not None and not store.has_observed_results(results, group):
        maps, obs_attrs = observed
        ds = statistics.measure(maps, footprint, thresholds, directions_nside=directions_nside)
        store.write_observed_results(results, group, ds.assign_attrs({**attrs, **obs_attrs}))
    src, fp = compute.share(source, client), compute.share(footprint, client)
    tasks = [dask.delayed(_measure_chunk, pure=False)(src, results, group, lo, hi, fp, thresholds, directions_nside)
             for lo, hi in pending]
    return compute.run(tasks, client, num_threads=num_threads, progress=progress)
