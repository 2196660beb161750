"""Sources of maps: a small base class, the entry-point registry and the built-in sources.

A :class:`Source` hands out full-sky Q, U maps (RING, μK_CMB, COSMO, as
:class:`ensemble.readers.StokesMaps` with their beam): the observed map and simulations by
integer id. :meth:`Source.prepared` wraps it with a
:class:`~ensemble.prepare.PreparationConfig` into a :class:`PreparedEnsemble`, which prepares
the observed map and every simulation by the same function and has the interface of a
:class:`~ensemble.generators.MapGenerator` (``nside``, ``lmax``, ``draw``, ``draw_batch``,
``attrs``).

Sources are found through the entry-point group ``ensemble.sources`` (name → class), after
the built-ins ``smica``, ``nilc``, ``sevem``, ``commander`` (:class:`PlanckSource`, one class
parametrised by the pipeline name) and ``synthetic`` (:class:`SyntheticSource`). See
``docs/sources.md`` for writing one in a separate package.
"""

from __future__ import annotations

import warnings
from importlib.metadata import entry_points
from pathlib import Path
from typing import ClassVar, Iterator

import numpy as np

from .beams import gaussian_beam
from .prepare import PreparationConfig, prepare_e
from .readers import FFP10Simulations, StokesMaps, healpix_nside, read_beam, read_component_map

__all__ = ["ENTRY_POINT_GROUP", "Source", "PreparedEnsemble", "PlanckSource", "SmicaSource", "NilcSource",
           "SevemSource", "CommanderSource", "SyntheticSource", "available_sources", "get_source", "list_sources"]

ENTRY_POINT_GROUP = "ensemble.sources"


class Source:
    """A map source. Subclasses set ``name`` and ``description`` and implement :meth:`observed`,
    :meth:`simulation_ids` and :meth:`simulation`; their ``__init__`` keyword arguments are the
    source's configuration (what :func:`get_source` passes on)."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    parts: ClassVar[dict[str, tuple[str, ...]]] = {}
    """Kinds of simulation that are the sum of other kinds, e.g. ``{"cmb+noise": ("cmb",
    "noise")}``, the source being built with ``kind=...``: when those kinds are ingested too,
    each part is read once for all of them (:func:`ensemble.readers.sum_simulation`)."""

    def observed(self) -> StokesMaps:
        """The observed Q, U with their polarization beam ``beam``."""
        raise NotImplementedError

    def simulation_ids(self) -> np.ndarray:
        """Ids of the available simulations, int64 ``(n,)``."""
        raise NotImplementedError

    def simulation(self, sim: int) -> StokesMaps:
        """Q, U of simulation ``sim`` (``beam`` may be None: then :meth:`simulation_beam` applies)."""
        raise NotImplementedError

    def simulation_beam(self) -> np.ndarray:
        """Polarization b_l of the simulations (default: the observed map's)."""
        return self.observed().beam

    def simulations(self, sims=None) -> Iterator[tuple[int, StokesMaps]]:
        """``(sim id, maps)`` for ``sims`` (default: all available)."""
        for sim in self.simulation_ids() if sims is None else sims:
            yield int(sim), self.simulation(int(sim))

    def attrs(self) -> dict:
        return {"source": self.name}

    def prepared(self, config: PreparationConfig | None = None) -> "PreparedEnsemble":
        return PreparedEnsemble(self, config or PreparationConfig())


class PreparedEnsemble:
    """Prepared E maps ``(3, npix_out)`` [E, ∂θE, ∂φE/sinθ] (μK, per radian) of a source's
    observed map and simulations, all through :func:`ensemble.prepare.prepare_e` with one config."""

    def __init__(self, source: Source, config: PreparationConfig):
        self.source, self.config = source, config
        self.nside, self.lmax = config.nside_out, config.ell_max
        self._sim_beam = None

    def prepare(self, maps: StokesMaps) -> np.ndarray:
        """The prepared map of ``maps`` read from the source (their beam, else the simulations')."""
        if maps.beam is None and self._sim_beam is None:
            self._sim_beam = self.source.simulation_beam()
        return prepare_e(maps.q, maps.u, beam_in=self._sim_beam if maps.beam is None else maps.beam,
                         nside_in=maps.nside, config=self.config)

    def observed(self) -> np.ndarray:
        return self.prepare(self.source.observed())

    def draw(self, sim: int) -> np.ndarray:
        return self.prepare(self.source.simulation(int(sim)))

    def draw_batch(self, sims, dtype=np.float64) -> np.ndarray:
        """Prepared maps ``(len(sims), 3, npix_out)`` in ``dtype``, written into one array."""
        sims = list(sims)
        out = np.empty((len(sims), 3, 12 * self.nside**2), dtype=dtype)
        for k, sim in enumerate(sims):
            out[k] = self.draw(sim)
        return out

    @property
    def sims(self) -> np.ndarray:
        return self.source.simulation_ids()

    def expect(self) -> dict:
        """What a map store of these maps must carry (nside, lmax, fwhm_arcmin, units)."""
        return {"nside": self.nside, "lmax": self.lmax, "fwhm_arcmin": self.config.fwhm_out_arcmin, "units": "uK"}

    def attrs(self) -> dict:
        return {**self.source.attrs(), **self.config.attrs(), "units": "uK"}


class PlanckSource(Source):
    """A Planck PR3 component-separation pipeline: the observed map
    ``COM_CMB_IQU-{pipeline}_*_R3.0*_{split}.fits`` in ``data_dir`` (highest release if several;
    or ``observed_file``) and the FFP10 simulations in ``sims_dir`` (default ``data_dir``).

    kind: ``cmb+noise`` (CMB k + noise k), ``cmb`` or ``noise``; fwhm_arcmin: use a Gaussian beam
    instead of the file's ``POL_BEAM`` (needed for splits without beam HDU); the simulations use
    the observed map's beam. allow_unseen: UNSEEN pixels are set to 0 instead of an error.
    """

    pipeline: ClassVar[str] = ""
    parts: ClassVar[dict[str, tuple[str, ...]]] = {"cmb+noise": ("cmb", "noise")}
    observed_glob: ClassVar[str] = "COM_CMB_IQU-{pipeline}_*_R3.0*_{split}.fits"

    def __init__(self, data_dir=".", *, sims_dir=None, observed_file=None, split: str = "full",
                 kind: str = "cmb+noise", fwhm_arcmin: float | None = None, allow_unseen: bool = False):
        self.data_dir = Path(data_dir)
        self.sims_dir = Path(sims_dir) if sims_dir is not None else self.data_dir
        self.observed_file = Path(observed_file) if observed_file is not None else None
        self.split, self.kind, self.fwhm_arcmin, self.allow_unseen = split, kind, fwhm_arcmin, allow_unseen
        self._observed = self._ffp10 = self._nside = None

    def observed_path(self) -> Path:
        if self.observed_file is not None:
            return self.observed_file
        pattern = self.observed_glob.format(pipeline=self.pipeline, split=self.split)
        found = sorted(self.data_dir.glob(pattern))
        if not found:
            raise FileNotFoundError(f"{self.data_dir}: no {self.name} map matching {pattern}")
        return found[-1]

    def observed(self) -> StokesMaps:
        if self._observed is None:
            self._observed = read_component_map(self.observed_path(), fwhm_arcmin=self.fwhm_arcmin,
                                                allow_unseen=self.allow_unseen)
        return self._observed

    @property
    def ffp10(self) -> FFP10Simulations:
        if self._ffp10 is None:
            self._ffp10 = FFP10Simulations(self.sims_dir, self.pipeline, kind=self.kind)
        return self._ffp10

    def simulation_ids(self) -> np.ndarray:
        return self.ffp10.ids

    def simulation(self, sim: int) -> StokesMaps:
        maps = self.ffp10.read(sim, allow_unseen=self.allow_unseen)
        if self._nside is None:
            self._nside = healpix_nside(self.observed_path())
        if maps.nside != self._nside:
            raise ValueError(f"simulation {sim} ({maps.attrs['files']}) has Nside {maps.nside} but the observed "
                             f"map {self.observed_path()} has Nside {self._nside}")
        return maps

    def simulation_beam(self) -> np.ndarray:
        """The observed map's beam, read from its beam HDU alone (or the Gaussian of ``fwhm_arcmin``)."""
        if self._observed is not None or self.fwhm_arcmin is not None:
            return self.observed().beam if self.fwhm_arcmin is None else gaussian_beam(
                float(self.fwhm_arcmin), 4 * healpix_nside(self.observed_path()), spin=2)
        beam = read_beam(self.observed_path())
        if beam is None:
            raise ValueError(f"{self.observed_path()}: no beam HDU for the simulations; set fwhm_arcmin")
        return beam.pol_beam

    def __getstate__(self):
        """Pickled without the cached observed maps (workers read what they need)."""
        return {**self.__dict__, "_observed": None}

    def attrs(self) -> dict:
        """Pipeline, files and beam; the FFP10 listing once the simulations have been used."""
        path = self.observed_path()
        beam = f"POL_BEAM of {path}" if self.fwhm_arcmin is None else f"gaussian fwhm={self.fwhm_arcmin:g} arcmin (spin 2)"
        attrs = {**super().attrs(), "pipeline": self.pipeline, "split": self.split, "sim_kind": self.kind,
                 "observed_file": str(path), "beam": beam}
        return {**attrs, **(self._ffp10.attrs() if self._ffp10 is not None else {})}


def _pipeline_source(pipeline: str, label: str) -> type[PlanckSource]:
    name = f"{pipeline.capitalize()}Source"
    return type(name, (PlanckSource,), {
        "name": pipeline, "pipeline": pipeline, "__module__": __name__, "__qualname__": name,
        "description": f"Planck PR3 {label} CMB map and its FFP10 simulations",
        "__doc__": f"The {label} pipeline (:class:`PlanckSource` with pipeline {pipeline!r})."})


SmicaSource = _pipeline_source("smica", "SMICA")
NilcSource = _pipeline_source("nilc", "NILC")
SevemSource = _pipeline_source("sevem", "SEVEM")
CommanderSource = _pipeline_source("commander", "Commander")


class SyntheticSource(Source):
    """Gaussian ΛCDM skies with a Gaussian beam and white noise from the project's generators
    (:func:`ensemble.lookalike.sky_iqu`, :func:`~ensemble.lookalike.white_noise`), at
    ``nside``; simulation k: sky ``default_rng([root_seed, 1, k])`` + noise
    ``default_rng([root_seed, 2, 0, k])``; observed: streams 0 and 3."""

    name = "synthetic"
    description = "Gaussian LCDM Q/U skies + white noise from the project's generators"

    def __init__(self, nside: int = 256, nsims: int = 100, root_seed: int = 0, fwhm_arcmin: float = 5.0,
                 noise_uk_arcmin: float = 40.0):
        self.nside, self.nsims, self.root_seed = int(nside), int(nsims), int(root_seed)
        self.fwhm_arcmin, self.noise_uk_arcmin = float(fwhm_arcmin), float(noise_uk_arcmin)
        self.beam = gaussian_beam(self.fwhm_arcmin, 4 * self.nside, spin=2)

    def _maps(self, sky_seed, noise_seed, sim) -> StokesMaps:
        from .lookalike import sky_iqu, white_noise

        rng = np.random.default_rng
        qu = (sky_iqu(self.nside, rng([self.root_seed, *sky_seed]), fwhm_arcmin=self.fwhm_arcmin)[1:]
              + white_noise(self.nside, rng([self.root_seed, *noise_seed]), self.noise_uk_arcmin, nmaps=2))
        return StokesMaps(qu[0], qu[1], self.nside, beam=self.beam, attrs={"sim": sim})

    def observed(self) -> StokesMaps:
        return self._maps((0,), (3,), None)

    def simulation_ids(self) -> np.ndarray:
        return np.arange(self.nsims, dtype=np.int64)

    def simulation(self, sim: int) -> StokesMaps:
        if not 0 <= sim < self.nsims:
            raise KeyError(f"synthetic source: simulation {sim} outside 0..{self.nsims - 1}")
        return self._maps((1, sim), (2, 0, sim), int(sim))

    def attrs(self) -> dict:
        return {**super().attrs(), "nside_in": self.nside, "root_seed": self.root_seed,
                "fwhm_in_arcmin": self.fwhm_arcmin, "noise_uk_arcmin": self.noise_uk_arcmin}


BUILTIN_SOURCES: dict[str, type[Source]] = {
    cls.name: cls for cls in (SmicaSource, NilcSource, SevemSource, CommanderSource, SyntheticSource)}


def available_sources() -> dict[str, type[Source]]:
    """``{name: class}``: the built-ins, then the entry points of group ``ensemble.sources``.

    A plug-in that fails to load, is not a :class:`Source` subclass, or reuses a taken name is
    skipped with a warning naming it."""
    found = dict(BUILTIN_SOURCES)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        try:
            cls = ep.load()
        except Exception as exc:  # noqa: BLE001 - a broken plug-in must not break the others
            warnings.warn(f"source plug-in {ep.name!r} ({ep.value}) failed to load: {exc}", RuntimeWarning, stacklevel=2)
            continue
        if found.get(ep.name) is cls:
            continue
        if not (isinstance(cls, type) and issubclass(cls, Source)):
            warnings.warn(f"source plug-in {ep.name!r} ({ep.value}) is not a subclass of ensemble.sources.Source",
                          RuntimeWarning, stacklevel=2)
        elif ep.name in found:
            warnings.warn(f"source plug-in {ep.name!r} ({ep.value}) ignored: the name is taken by "
                          f"{found[ep.name].__module__}.{found[ep.name].__qualname__}", RuntimeWarning, stacklevel=2)
        else:
            found[ep.name] = cls
    return found


def get_source(name: str, **config) -> Source:
    """The source registered as ``name``, configured by its keyword arguments."""
    sources = available_sources()
    if name not in sources:
        raise KeyError(f"unknown source {name!r}; available: {sorted(sources)}")
    try:
        return sources[name](**config)
    except TypeError as exc:
        raise ValueError(f"source {name!r}: bad configuration {sorted(config)}: {exc}") from exc


def list_sources() -> list[tuple[str, str, str]]:
    """Rows ``(name, module, description)`` of every available source, sorted by name."""
    return [(name, cls.__module__, cls.description) for name, cls in sorted(available_sources().items())]
