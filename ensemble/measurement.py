"""What is measured on every map (:class:`MeasurementSpec`), the measurement of a batch of
sims in bounded memory (:func:`measure_batch`) and of a whole ensemble in memory
(:func:`measured`), chunk by chunk on an executor."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import statistics
from .compute import Executor
from .conventions import FIELDS, PIXEL_DIM
from .xarrays import xr


@dataclass(frozen=True, eq=False)
class MeasurementSpec:
    """What is measured on every map: the footprint (a :class:`~ensemble.masks.Footprint`),
    the threshold bins (:class:`~ensemble.statistics.Thresholds`), the HEALPix grid of
    directions of f(n) (None: no f), the statistics (names of the table; None: its default
    selection, :func:`ensemble.statistics.select`) and the patches of the local statistics
    (a :class:`~ensemble.patches.Patches`; None: no local statistic)."""

    footprint: object
    thresholds: object
    directions_nside: int | None = 8
    statistics: tuple[str, ...] | None = None
    patches: object | None = None

    def __post_init__(self):
        object.__setattr__(self, "statistics", statistics.select(self.statistics, self.patches is not None))

    @property
    def fields(self) -> tuple[str, ...]:
        """The map fields the statistics read (:func:`ensemble.statistics.fields_needed`)."""
        return statistics.fields_needed(self.statistics)

    def attrs(self) -> dict:
        return {**self.footprint.attrs(), "nu": list(self.thresholds.nu), "dnu": self.thresholds.dnu,
                "directions_nside": self.directions_nside, "statistics": list(self.statistics),
                **(self.patches.attrs() if self.patches is not None else {})}

    def measure(self, maps, what: str | None = None) -> xr.Dataset:
        """:func:`ensemble.statistics.measure` of ``maps`` with this setup."""
        kwargs = {} if what is None else {"what": what}
        return statistics.measure(maps, self.footprint, self.thresholds, directions_nside=self.directions_nside,
                                  statistics=self.statistics, patches=self.patches, **kwargs)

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

    def template(self, nside: int) -> xr.Dataset:
        """The measurement of no maps at ``nside`` (dim ``sim`` of length 0): the structure of
        a result table (:func:`ensemble.store.open_table`)."""
        maps = np.zeros((0, len(self.fields), 12 * int(nside) ** 2), dtype=np.float32)
        ds = self.measure(labelled(maps, []))
        ds.attrs = {}
        return ds


def labelled(maps, ids) -> xr.DataArray:
    """Maps ``(n, nf, npix)`` as a DataArray with their sim ids."""
    return xr.DataArray(maps, dims=("sim", "field", PIXEL_DIM), coords={"sim": np.asarray(ids, dtype=np.int64)})


MAX_MAPS = 16
"""Maps drawn and measured at once by :func:`measure_batch`: 16 Nside-128 maps and their alms
hold about 75 MB, whatever the chunk size."""


def measure_batch(ids, ensemble, spec: MeasurementSpec, dtype=np.float32) -> xr.Dataset:
    """The measurement of sims ``ids`` of ``ensemble``, drawn in ``dtype`` (float32: as stored)
    and measured :data:`MAX_MAPS` at a time (each map is measured alone, so the numbers do
    not depend on how the sims are split)."""
    ids = np.asarray(ids, dtype=np.int64)
    parts = [spec.measure(labelled(ensemble.draw_batch(part, dtype=dtype), part))
             for part in np.split(ids, range(MAX_MAPS, ids.size, MAX_MAPS))]
    return parts[0] if len(parts) == 1 else _concat_sims(parts)


def _concat_sims(parts: list[xr.Dataset]) -> xr.Dataset:
    """Measurements of consecutive batches of sims as one; what ``xr.concat(parts, "sim")``
    gives, without aligning the other coordinates (a third of the time)."""
    first = parts[0]

    def joined(name: str) -> xr.Variable:
        return xr.Variable.concat([p.variables[name] for p in parts], "sim")

    coords = {name: joined(name) if "sim" in var.dims else var.variable for name, var in first.coords.items()}
    return xr.Dataset({name: joined(name) for name in first.data_vars}, coords=coords, attrs=first.attrs)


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
