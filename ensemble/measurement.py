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
    the threshold bins (:class:`~ensemble.statistics.Thresholds`), the HEALPix grid of
    directions of f(n) (None: no f) and the statistics (names of the table; None: its default
    selection, :func:`ensemble.statistics.select`)."""

    footprint: object
    thresholds: object
    directions_nside: int | None = 8
    statistics: tuple[str, ...] | None = None

    def __post_init__(self):
        object.__setattr__(self, "statistics", statistics.select(self.statistics))

    @property
    def fields(self) -> tuple[str, ...]:
        """The map fields the statistics read (:func:`ensemble.statistics.fields_needed`)."""
        return statistics.fields_needed(self.statistics)

    def attrs(self) -> dict:
        return {**self.footprint.attrs(), "nu": list(self.thresholds.nu), "dnu": self.thresholds.dnu,
                "directions_nside": self.directions_nside, "statistics": list(self.statistics)}

    def measure(self, maps, what: str | None = None) -> xr.Dataset:
        """:func:`ensemble.statistics.measure` of ``maps`` with this setup."""
        kwargs = {} if what is None else {"what": what}
        return statistics.measure(maps, self.footprint, self.thresholds, directions_nside=self.directions_nside,
                                  statistics=self.statistics, **kwargs)

    def check_fields(self, ensemble) -> None:
        """ValueError naming the ensemble (a map store by its path) if its maps (the ``fields``
        of its attrs; absent: :data:`~ensemble.conventions.FIELDS`) lack a field the
        statistics read."""
        held = list(ensemble.attrs().get("fields", FIELDS))
        missing = [f for f in self.fields if f not in held]
        if missing:
            users = [n for n in self.statistics if set(missing) & set(statistics.STATISTICS[n].fields)]
            name = (f"map store {ensemble.path}" if hasattr(ensemble, "path")
                    else f"the ensemble {type(ensemble).__name__}")
            raise ValueError(f"{name}: its maps hold the fields {held}, not {missing}, which {users} need; build "
                             "it with second derivatives (generator second_derivatives, preparation "
                             "second_derivatives)")

    def template(self, nside: int):
        """``template(ids)``: the lazy measurement Dataset of sims ``ids`` (its structure)."""
        npix = 12 * int(nside) ** 2
        nf = len(self.fields)

        def template(ids: np.ndarray) -> xr.Dataset:
            maps = da.zeros((ids.size, nf, npix), dtype=np.float32, chunks=(max(ids.size, 1), nf, npix))
            ds = self.measure(labelled(maps, ids))
            ds.attrs = {}
            return ds

        return template


def labelled(maps, ids) -> xr.DataArray:
    """Maps ``(n, nf, npix)`` as a DataArray with their sim ids."""
    return xr.DataArray(maps, dims=("sim", "field", PIXEL_DIM), coords={"sim": np.asarray(ids, dtype=np.int64)})


def measure_batch(ids, ensemble, spec: MeasurementSpec, dtype=np.float32) -> xr.Dataset:
    """The measurement of sims ``ids`` of ``ensemble``, drawn in ``dtype`` (float32: as stored)."""
    return spec.measure(labelled(ensemble.draw_batch(ids, dtype=dtype), ids))


def measured(ensemble, spec: MeasurementSpec, *, executor: Executor | None = None, chunk_size: int = 32,
             dtype=np.float32, label: str = "measure") -> xr.Dataset:
    """Every sim of ``ensemble`` measured in memory (maps in ``dtype``; float32 as stored), in
    the order of its ids: a Dataset with dim ``sim``."""
    executor = executor or Executor()
    ids = np.asarray(ensemble.sims, dtype=np.int64)
    batches = [ids[lo:lo + chunk_size] for lo in range(0, ids.size, chunk_size)]
    parts = list(executor.map(measure_batch, batches, executor.share(ensemble), executor.share(spec), dtype,
                              label=label, weights=[b.size for b in batches]))
    return xr.concat(parts, "sim").sel(sim=ids)
