"""Sources of maps: a small base class, the prepared ensemble of a source, a synthetic source
and the entry-point registry.

A :class:`Source` hands out full-sky Q, U (and, built to read it, I) maps (RING, μK_CMB,
COSMO, as :class:`ensemble.planck.StokesMaps` with their beams): the observed map and
simulations by integer id. :meth:`Source.prepared` wraps it with a
:class:`~ensemble.prepare.PreparationConfig` into a :class:`PreparedEnsemble`, which prepares
the observed map and every simulation by the same function and is an ensemble
(:class:`ensemble.ensembles.Ensemble`: ``nside``, ``lmax``, ``sims``, ``attrs``,
``draw_batch``, ``observed``).

Sources are found through the entry-point group ``ensemble.sources`` (name → class); this
package declares its own there: ``smica``, ``nilc``, ``sevem``, ``commander``
(:class:`ensemble.planck.PlanckSource`, one class parametrised by the pipeline name) and
``synthetic`` (:class:`SyntheticSource`). See ``docs/sources.md`` for writing one in a
separate package.
"""

from __future__ import annotations

import inspect
import warnings
from importlib.metadata import entry_points
from pathlib import Path
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from .beams import gaussian_beam
from .prepare import PreparationConfig, analyse_spin, field_alm, prepare_alm, transfer
from .validation import check_nside

if TYPE_CHECKING:
    from .planck import StokesMaps

__all__ = ["ENTRY_POINT_GROUP", "Source", "PreparedEnsemble", "SyntheticSource", "available_sources", "get_source",
           "list_sources"]

ENTRY_POINT_GROUP = "ensemble.sources"
OWN_DISTRIBUTION = "ensemble"


class Source:
    """A map source. Subclasses set ``name`` and ``description`` and implement :meth:`observed`,
    :meth:`simulation_ids` and :meth:`simulation`; their ``__init__`` keyword arguments are the
    source's configuration (what :func:`get_source` passes on)."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    parts: ClassVar[dict[str, tuple[str, ...]]] = {}
    """Kinds of simulation that are the sum of other kinds, e.g. ``{"cmb+noise": ("cmb",
    "noise")}``, the source being built with ``kind=...``: when those kinds are ingested too,
    each part is read and analysed once for all of them, and the sum's alms are the sum of the
    parts' (:func:`ensemble.pipeline.ingest`; alone, a sum kind reads its parts and adds their
    maps, :func:`ensemble.planck.sum_simulation`)."""

    def observed(self) -> StokesMaps:
        """The observed Q, U with their polarization beam ``beam``."""
        raise NotImplementedError

    def simulation_ids(self) -> np.ndarray:
        """Ids of the available simulations, int64 ``(n,)``."""
        raise NotImplementedError

    def simulation(self, sim: int) -> StokesMaps:
        """Q, U of simulation ``sim`` (``beam`` may be None: then :meth:`simulation_beam` applies)."""
        raise NotImplementedError

    def simulation_files(self, sim: int) -> list[Path]:
        """The files simulation ``sim`` is read from: ingest records their size and time and
        prepares the sim again when one changes (default: none known, never redone)."""
        return []

    def simulation_beam(self) -> np.ndarray:
        """Polarization b_l of the simulations (default: the observed map's)."""
        return self.observed().beam

    def simulation_intensity_beam(self) -> np.ndarray:
        """Intensity b_l of the simulations (default: the observed map's ``i_beam``)."""
        return self.observed().i_beam

    def attrs(self) -> dict:
        """What sets the maps (the same for every call): the source's name and configuration."""
        return {"source": self.name}

    def listing(self) -> dict:
        """What the source holds (e.g. the ids found on disk): recorded with the maps, not
        part of what identifies them."""
        return {}

    def prepared(self, config: PreparationConfig | None = None) -> "PreparedEnsemble":
        return PreparedEnsemble(self, config or PreparationConfig())


class PreparedEnsemble:
    """Prepared maps ``(nf, npix_out)`` of ``config.field`` (T, E or B) [u, ∂θu, ∂φu/sinθ, …]
    (μK, per radian) of a source's observed map and simulations, all prepared with one config
    from their :meth:`analysis` (as :func:`ensemble.prepare.prepare_map`).

    An ensemble (:class:`ensemble.ensembles.Ensemble`): ``nside``, ``lmax``, ``sims`` (the
    source's simulation ids), :meth:`attrs`, :meth:`draw_batch`, :meth:`observed`. Ensembles
    of one source and kind with other fields (T, E, B) share each read in
    :func:`ensemble.pipeline.ingest`."""

    units: ClassVar[str] = "uK"

    def __init__(self, source: Source, config: PreparationConfig):
        self.source, self.config = source, config
        self.nside, self.lmax = config.nside_out, config.ell_max
        self._sim_beam = None

    @property
    def kind(self) -> str | None:
        """The kind of simulation the source reads (its ``kind``, e.g. ``"cmb+noise"``), or None."""
        return getattr(self.source, "kind", None)

    @property
    def sims(self) -> np.ndarray:
        """The source's simulation ids, int64 ``(n,)``."""
        return np.asarray(self.source.simulation_ids(), dtype=np.int64)

    def attrs(self) -> dict:
        """What sets the prepared maps: the source's attrs, the preparation's and the units."""
        return {**self.source.attrs(), **self.config.attrs(), "units": self.units}

    @property
    def analysis_key(self) -> tuple[int, int, int]:
        """(spin, lmax, niter): ensembles of equal keys start from the same :meth:`analysis` of a map."""
        return self.config.spin, self.config.ell_max, self.config.niter

    def analysis(self, maps: StokesMaps) -> np.ndarray:
        """The alms that the preparation of ``maps`` starts from (:func:`ensemble.prepare.analyse_spin`
        of the field's spin: T, or E and B)."""
        c = self.config
        used = maps.i if c.spin == 0 else maps.q
        if used is not None and check_nside(np.asarray(used).size, "the maps") != maps.nside:
            raise ValueError(f"maps of Nside {maps.nside} hold {np.asarray(used).size} pixels")
        return analyse_spin(maps.i, maps.q, maps.u, c.spin, c.ell_max, c.niter, c.nthreads, where=_maps_name(maps))

    def prepare(self, maps: StokesMaps, alms: np.ndarray | None = None) -> np.ndarray:
        """The prepared map ``(nf, npix_out)`` of ``maps`` read from the source (their beam of
        the field, else the simulations'); alms: their :meth:`analysis`, if made already."""
        beam, name = (maps.i_beam, None) if self.config.field == "T" else (maps.beam, maps.attrs.get("beam"))
        return self.prepare_analysis(self.analysis(maps) if alms is None else alms, maps.nside, beam, name)

    def prepare_analysis(self, alms: np.ndarray, nside_in: int, beam: np.ndarray | None = None,
                         beam_name: str | None = None) -> np.ndarray:
        """The prepared map ``(nf, npix_out)`` from the :meth:`analysis` ``alms`` of
        Nside-``nside_in`` maps of beam ``beam`` named ``beam_name`` (None: the simulations')."""
        c = self.config
        beam, beam_name = (beam, beam_name or "beam_in") if beam is not None else self._sim_beams()
        return prepare_alm(field_alm(alms, c.field), transfer(beam, nside_in, c, beam_name), c.nside_out,
                           nthreads=c.nthreads, second_derivatives=c.second_derivatives)

    def _sim_beams(self) -> tuple[np.ndarray, str]:
        """The simulations' beam of the field and its name (E, B: the source's ``beam`` attr), read once."""
        if self._sim_beam is None:
            self._sim_beam = ((self.source.simulation_intensity_beam(), f"the intensity beam of {self.source.name}")
                              if self.config.field == "T" else
                              (self.source.simulation_beam(), self.source.attrs().get("beam", "beam_in")))
        return self._sim_beam

    def observed(self) -> tuple[np.ndarray, dict]:
        """The prepared observed map ``(nf, npix_out)`` float64 and the attrs of what was read
        (file, beam, polcconv, …, and ``notes``: the readers' assumptions and doubts)."""
        maps = self.source.observed()
        return self.prepare(maps), {**maps.attrs, "notes": list(maps.attrs.get("notes", []))}

    def draw(self, sim: int) -> np.ndarray:
        """The prepared simulation ``sim`` ``(nf, npix_out)`` float64."""
        return self.prepare(self.source.simulation(int(sim)))

    def draw_batch(self, ids, dtype=np.float64) -> np.ndarray:
        """Prepared simulations ``(len(ids), nf, npix_out)`` in ``dtype``, written into one array."""
        ids = list(ids)
        out = np.empty((len(ids), len(self.config.fields), 12 * self.nside**2), dtype=dtype)
        for k, sim in enumerate(ids):
            out[k] = self.draw(sim)
        return out


def _maps_name(maps: StokesMaps) -> str:
    """The files of ``maps`` (and their simulation id) as errors name them."""
    files = maps.attrs.get("files") or ([maps.attrs["file"]] if "file" in maps.attrs else [])
    name = ", ".join(map(str, files)) or "maps"
    return name if maps.attrs.get("sim") is None else f"simulation {maps.attrs['sim']} ({name})"


class SyntheticSource(Source):
    """Gaussian ΛCDM skies with a Gaussian beam and white noise from the project's generators
    (:func:`ensemble.lookalike.sky_iqu`, :func:`~ensemble.lookalike.white_noise`), at
    ``nside``; simulation k: sky ``default_rng([root_seed, 1, k])`` + noise
    ``default_rng([root_seed, 2, 0, k])`` (Q, U; I: ``[root_seed, 2, 0, k, 1]``); observed:
    streams 0 and 3. intensity: also hand out I."""

    name = "synthetic"
    description = "Gaussian LCDM I/Q/U skies + white noise from the project's generators"

    def __init__(self, nside: int = 256, nsims: int = 100, root_seed: int = 0, fwhm_arcmin: float = 5.0,
                 noise_uk_arcmin: float = 40.0, intensity: bool = False):
        self.nside, self.nsims, self.root_seed = int(nside), int(nsims), int(root_seed)
        self.fwhm_arcmin, self.noise_uk_arcmin = float(fwhm_arcmin), float(noise_uk_arcmin)
        self.intensity = intensity
        self.beam = gaussian_beam(self.fwhm_arcmin, 4 * self.nside, spin=2)
        self.i_beam = gaussian_beam(self.fwhm_arcmin, 4 * self.nside, spin=0)

    def _maps(self, sky_seed, noise_seed, sim) -> StokesMaps:
        from .lookalike import sky_iqu, white_noise
        from .planck import StokesMaps

        rng = np.random.default_rng
        sky = sky_iqu(self.nside, rng([self.root_seed, *sky_seed]), fwhm_arcmin=self.fwhm_arcmin)
        qu = sky[1:] + white_noise(self.nside, rng([self.root_seed, *noise_seed]), self.noise_uk_arcmin, nmaps=2)
        i = (sky[0] + white_noise(self.nside, rng([self.root_seed, *noise_seed, 1]), self.noise_uk_arcmin, nmaps=1)[0]
             if self.intensity else None)
        return StokesMaps(qu[0], qu[1], self.nside, i=i, beam=self.beam, i_beam=self.i_beam, attrs={"sim": sim})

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


def available_sources() -> dict[str, type[Source]]:
    """``{name: class}`` of the entry points of group ``ensemble.sources``, this package's first.

    A plug-in that fails to load, is not a :class:`Source` subclass, or reuses a taken name is
    skipped with a warning naming it."""
    found: dict[str, type[Source]] = {}
    points = entry_points(group=ENTRY_POINT_GROUP)
    for ep in sorted(points, key=lambda ep: getattr(ep.dist, "name", None) != OWN_DISTRIBUTION):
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
    params = inspect.signature(sources[name]).parameters
    required = [p for p, v in params.items() if v.default is inspect.Parameter.empty
                and v.kind in (v.KEYWORD_ONLY, v.POSITIONAL_OR_KEYWORD) and p not in config]
    unknown = [k for k in config if k not in params] if not any(v.kind == v.VAR_KEYWORD for v in params.values()) else []
    if required or unknown:
        said = [f"missing {', '.join(required)} (required)"] * bool(required) + [
            f"unknown {', '.join(unknown)}"] * bool(unknown)
        raise ValueError(f"source {name!r}: {'; '.join(said)} (its options: {sorted(params)})")
    try:
        return sources[name](**config)
    except TypeError as exc:
        raise ValueError(f"source {name!r}: bad configuration {sorted(config)}: {exc}") from exc


def list_sources() -> list[tuple[str, str, str]]:
    """Rows ``(name, module, description)`` of every available source, sorted by name."""
    return [(name, cls.__module__, cls.description) for name, cls in sorted(available_sources().items())]
