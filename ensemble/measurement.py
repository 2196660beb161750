"""What is measured on every map (:class:`MeasurementSpec`), and the measurement of a whole
ensemble in memory (:func:`measured`), chunk by chunk on an executor."""

from __future__ import annotations

from dataclasses import dataclass

import dask.array as da
import numpy as np
import xarray as xr

from . import statistics
from .compute import Executor
from .conventions import FIELDS, PIXEL_DIM


@dataclass(frozen=True, eq=False)
class MeasurementSpec:
    """What is measured on every map: the footprint (a :class:`~ensemble.masks.Footprint`),
    the threshold bins (:class:`~ensemble.statistics.Thresholds`) and the HEALPix grid of
    directions of f(n) (None: no f)."""

    footprint: object
    thresholds: object
    directions_nside: int | None = 8

    def attrs(self) -> dict:
        return {**self.footprint.attrs(), "nu": list(self.thresholds.nu), "dnu": self.thresholds.dnu,
                "directions_nside": self.directions_nside}

    def measure(self, maps, what: str | None = None) -> xr.Dataset:
        """:func:`ensemble.statistics.measure` of ``maps`` with this setup."""
        kwargs = {} if what is None else {"what": what}
        return statistics.measure(maps, self.footprint, self.thresholds, directions_nside=self.directions_nside,
                                  **kwargs)

    def template(self, nside: int):
        """``template(ids)``: the lazy measurement Dataset of sims ``ids`` (its structure)."""
        npix = 12 * int(nside) ** 2

        def template(ids: np.ndarray) -> xr.Dataset:
            maps = da.zeros((ids.size, len(FIELDS), npix), dtype=np.float32,
                            chunks=(max(ids.size, 1), len(FIELDS), npix))
            ds = self.measure(labelled(maps, ids))
            ds.attrs = {}
            return ds

        return template


def labelled(maps, ids) -> xr.DataArray:
    """Maps ``(n, 3, npix)`` as a DataArray with their sim ids."""
    return xr.DataArray(maps, dims=("sim", "field", PIXEL_DIM), coords={"sim": np.asarray(ids, dtype=np.int64)})


def _measure_batch(ids, ensemble, spec: MeasurementSpec, dtype) -> xr.Dataset:
    return spec.measure(labelled(ensemble.draw_batch(ids, dtype=dtype), ids))


def measured(ensemble, spec: MeasurementSpec, *, executor: Executor | None = None, chunk_size: int = 32,
             dtype=np.float32, label: str = "measure") -> xr.Dataset:
    """Every sim of ``ensemble`` measured in memory (maps in ``dtype``; float32 as stored), in
    the order of its ids: a Dataset with dim ``sim``."""
    executor = executor or Executor()
    ids = np.asarray(ensemble.sims, dtype=np.int64)
    batches = [ids[lo:lo + chunk_size] for lo in range(0, ids.size, chunk_size)]
    parts = list(executor.map(_measure_batch, batches, executor.share(ensemble), executor.share(spec), dtype,
                              label=label, weights=[b.size for b in batches]))
    return xr.concat(parts, "sim").sel(sim=ids)
