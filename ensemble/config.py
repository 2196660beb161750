"""Run configurations: pydantic models, YAML loading, and the generator registry.

One YAML file describes a run; ``ensemble simulate`` reads ``generator`` and ``simulate``,
``ensemble measure`` reads ``measure`` (and ``generator`` when streaming), both read
``compute``; ``ensemble infer`` and ``ensemble report`` read ``measure`` (the result store),
``infer`` and ``report`` (both optional). See ``configs/laptop.yaml`` and ``configs/cluster.yaml``.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Callable, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .prepare import PreparationConfig


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class GeneratorConfig(_Model):
    """A seeded map generator: ``kind`` names an entry of :data:`GENERATORS`; ``params`` are
    extra keyword arguments of that generator (e.g. ``strength`` for ``planted``)."""

    kind: str = "gaussian-si"
    nside: int = Field(128, ge=1)
    lmax: int | None = Field(None, ge=2, description="default 3·nside − 1")
    fwhm_arcmin: float = Field(0.0, ge=0.0, description="Gaussian beam FWHM (arcmin); 0: no beam")
    pixwin: bool = False
    root_seed: int = Field(0, ge=0)
    spectrum: Literal["toy", "planck2018"] = "toy"
    units: str | None = Field(None, description="map units; default from the spectrum")
    params: dict = Field(default_factory=dict)

    @model_validator(mode="after")
    def _check(self):
        if self.nside & (self.nside - 1):
            raise ValueError(f"nside must be a power of 2, got {self.nside}")
        if self.kind not in GENERATORS:
            raise ValueError(f"unknown generator kind {self.kind!r}; known: {sorted(GENERATORS)}")
        return self

    @property
    def ell_max(self) -> int:
        return self.lmax if self.lmax is not None else 3 * self.nside - 1

    @property
    def map_units(self) -> str:
        toy = self.spectrum == "toy" and self.kind in ("gaussian-si", "planted")
        return self.units or ("dimensionless" if toy else "uK")

    def expect(self) -> dict:
        """Attributes a map store must carry to hold this generator's maps."""
        return {"nside": self.nside, "lmax": self.ell_max, "fwhm_arcmin": self.fwhm_arcmin,
                "units": self.map_units}


class ObservedConfig(_Model):
    """The 'observed' map of a synthetic run: simulation ``sim`` of the run's generator with
    ``kind``, ``root_seed``, ``params`` replaced (Nside, lmax, beam and units are the run's)."""

    kind: str | None = None
    root_seed: int | None = None
    params: dict | None = None
    sim: int = 0

    def generator(self, run: GeneratorConfig) -> GeneratorConfig:
        update = {k: v for k, v in (("kind", self.kind), ("root_seed", self.root_seed),
                                     ("params", self.params)) if v is not None}
        return GeneratorConfig(**{**run.model_dump(), **update})


class SimRange(_Model):
    """Simulation ids ``start, start+1, …, stop−1``."""

    start: int = Field(0, ge=0)
    stop: int

    @model_validator(mode="after")
    def _check(self):
        if self.stop <= self.start:
            raise ValueError(f"sims: stop ({self.stop}) must exceed start ({self.start})")
        return self

    def ids(self) -> range:
        return range(self.start, self.stop)


class SimulateConfig(_Model):
    store: Path
    sims: SimRange
    chunk_size: int = Field(16, ge=1)
    observed: ObservedConfig | None = None


class ThresholdsConfig(_Model):
    """Either explicit centres ``nu`` or ``num`` uniform centres in [start, stop]."""

    nu: list[float] | None = None
    start: float = -2.0
    stop: float = 2.0
    num: int = Field(33, ge=1)
    dnu: float | None = None

    def build(self):
        from .statistics import Thresholds

        if self.nu is not None:
            if self.dnu is None:
                raise ValueError("thresholds: dnu is required with explicit nu")
            return Thresholds(tuple(self.nu), self.dnu)
        return Thresholds.uniform(self.start, self.stop, self.num, self.dnu)


class MaskConfig(_Model):
    kind: Literal["full-sky", "galactic-cut", "file"] = "full-sky"
    latitude_deg: float = 12.7
    path: Path | None = Field(None, description="for kind=file: a .npy bool or 0/1 RING map")
    weights: str = "exponential"

    def build(self, nside: int):
        from . import masks

        if self.kind == "full-sky":
            return masks.Footprint.full_sky(nside, weights_method=self.weights)
        if self.kind == "galactic-cut":
            return masks.Footprint(masks.galactic_cut(nside, self.latitude_deg),
                                   weights_method=self.weights, name=f"|b|>{self.latitude_deg:g}")
        if self.path is None:
            raise ValueError("mask: kind=file needs a path")
        return masks.Footprint(np.load(self.path), weights_method=self.weights, name=self.path.name)


class MeasureConfig(_Model):
    """``source: store`` measures the maps of ``store`` (default: ``simulate.store``);
    ``source: stream`` draws ``sims`` from the run's generator without storing them."""

    source: Literal["store", "stream"] = "store"
    store: Path | None = None
    sims: SimRange | None = None
    results: Path
    group: str = "default"
    thresholds: ThresholdsConfig = Field(default_factory=ThresholdsConfig)
    mask: MaskConfig = Field(default_factory=MaskConfig)
    directions_nside: int | None = 8
    chunk_size: int | None = Field(None, ge=1, description="default: the store's chunking, or 16")


class JobqueueConfig(_Model):
    cluster: str = Field("SLURMCluster", description="a class of dask_jobqueue")
    jobs: int = Field(1, ge=1)
    options: dict = Field(default_factory=dict, description="keyword arguments of the cluster class")


class ComputeConfig(_Model):
    """``scheduler``: ``threads`` (default), ``processes`` (a LocalCluster), ``jobqueue``, or a
    running scheduler's address ``tcp://host:port``."""

    scheduler: str = "threads"
    num_threads: int | None = Field(None, ge=1, description="threads scheduler; default: all cores")
    n_workers: int = Field(2, ge=1)
    threads_per_worker: int = Field(1, ge=1)
    jobqueue: JobqueueConfig | None = None

    @model_validator(mode="after")
    def _check(self):
        if self.scheduler not in ("threads", "processes", "jobqueue") and "://" not in self.scheduler:
            raise ValueError(f"scheduler must be threads, processes, jobqueue or an address such as "
                             f"tcp://host:8786, got {self.scheduler!r}")
        if self.scheduler == "jobqueue" and self.jobqueue is None:
            raise ValueError("scheduler: jobqueue needs a 'jobqueue' section (cluster, jobs, options)")
        return self


class InferConfig(_Model):
    """Method choices of :func:`ensemble.inference.infer` (see its module docs)."""

    estimator: Literal["add-one", "exact"] = "add-one"
    limits: Literal["index", "quantile"] = "index"
    nu_range: tuple[float, float] = (-2.0, 2.0)
    beta: bool = True

    @model_validator(mode="after")
    def _check(self):
        if self.nu_range[1] < self.nu_range[0]:
            raise ValueError(f"nu_range: expected (low, high), got {list(self.nu_range)}")
        return self


class ReportConfig(_Model):
    """Figures and summary of ``ensemble report``; ``out`` default: ``<results>-report/<group>``;
    ``maps``: a map store for the power spectra (default: ``measure.store`` or
    ``simulate.store``, if present)."""

    out: Path | None = None
    maps: Path | None = None
    spectra_sims: int = Field(100, ge=2, description="simulations whose MASTER spectra are shown")
    apodization_deg: float = Field(5.0, ge=0.0, description="FWHM of the mask apodization (degrees)")
    alpha_nu: float = Field(0.0, description="threshold of the α histogram")


class SourceConfig(BaseModel):
    """A map source of :mod:`ensemble.sources` (built-in or ``ensemble.sources`` plug-in) by
    ``name``; every other key is a keyword argument of its class (``data_dir``, ``sims_dir``,
    ``fwhm_arcmin``, …), checked against the class's signature."""

    model_config = ConfigDict(extra="allow", frozen=True)

    name: str

    @property
    def options(self) -> dict:
        return dict(self.model_extra or {})

    def source_class(self):
        from .sources import available_sources

        classes = available_sources()
        if self.name not in classes:
            raise ValueError(f"unknown source {self.name!r}; available: {sorted(classes)}")
        return classes[self.name]

    @model_validator(mode="after")
    def _check(self):
        import inspect

        try:
            inspect.signature(self.source_class()).bind(**self.options)
        except TypeError as exc:
            raise ValueError(f"source {self.name!r}: {exc}") from None
        return self

    def build(self, **overrides):
        """The configured :class:`~ensemble.sources.Source` (``overrides``: e.g. ``kind``)."""
        from .sources import get_source

        return get_source(self.name, **{**self.options, **overrides})


SIM_KINDS = ("cmb+noise", "cmb", "noise")


class IngestConfig(_Model):
    """``ensemble ingest``: the observed map and simulations ``sims`` of the run's ``source``,
    prepared by ``preparation``, into one map store per kind of ``stores`` (``cmb+noise``: CMB k
    + noise k, ``cmb``, ``noise``; the kind is passed to the source unless it is cmb+noise).

    sims: ``all`` (every simulation the source offers), ``{start, stop}`` or a list of ids; ids
    the source does not offer (FFP10's CMB 00970) are left out and recorded. skip_bad_files:
    unreadable files are skipped and recorded (else the run fails listing them, after
    ingesting the readable ones). in_flight: simulations being prepared at once (default: 2 per
    worker thread)."""

    sims: Literal["all"] | SimRange | list[int] = "all"
    preparation: PreparationConfig = Field(default_factory=PreparationConfig)
    stores: dict[Literal["cmb+noise", "cmb", "noise"], Path]
    skip_bad_files: bool = False
    in_flight: int | None = Field(None, ge=1)

    @model_validator(mode="after")
    def _check(self):
        if not self.stores:
            raise ValueError("stores: give at least one of cmb+noise, cmb, noise with its path")
        if isinstance(self.sims, list) and len(set(self.sims)) != len(self.sims):
            raise ValueError(f"sims: ids must be unique, got {self.sims}")
        return self

    def ids(self, available: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(ids to ingest, requested ids the source does not offer)`` for ``available`` ids."""
        if self.sims == "all":
            return np.asarray(available, dtype=np.int64), np.zeros(0, dtype=np.int64)
        wanted = np.asarray(list(self.sims.ids() if isinstance(self.sims, SimRange) else self.sims), dtype=np.int64)
        offered = np.isin(wanted, available)
        return wanted[offered], wanted[~offered]

    def expect(self) -> dict:
        """What the stores must carry: the prepared maps' nside, lmax, fwhm_arcmin, units."""
        p = self.preparation
        return {"nside": p.nside_out, "lmax": p.ell_max, "fwhm_arcmin": p.fwhm_out_arcmin, "units": "uK"}


class RunConfig(_Model):
    """A run. With an ``ingest`` section, ``generator`` defaults to the prepared maps' Nside,
    lmax, beam and units (what ``ensemble measure`` checks a store against) and
    ``measure.store`` to the cmb+noise store."""

    generator: GeneratorConfig = Field(default_factory=GeneratorConfig)
    simulate: SimulateConfig | None = None
    measure: MeasureConfig | None = None
    source: SourceConfig | None = None
    ingest: IngestConfig | None = None
    infer: InferConfig = Field(default_factory=InferConfig)
    report: ReportConfig = Field(default_factory=ReportConfig)
    compute: ComputeConfig = Field(default_factory=ComputeConfig)


    @model_validator(mode="before")
    @classmethod
    def _ingest_defaults(cls, data):
        ingest = data.get("ingest") if isinstance(data, dict) else None
        if not isinstance(ingest, dict):
            return data
        try:
            expect = IngestConfig.model_validate(ingest).expect()
        except (ValidationError, ValueError):
            return data  # reported by the field validation
        data = dict(data)
        if "generator" not in data:
            data["generator"] = {"kind": "lcdm", "nside": expect["nside"], "lmax": expect["lmax"],
                                 "fwhm_arcmin": expect["fwhm_arcmin"], "units": expect["units"]}
        measure, stores = data.get("measure"), ingest.get("stores") or {}
        if isinstance(measure, dict) and measure.get("store") is None and "cmb+noise" in stores:
            data["measure"] = {**measure, "store": stores["cmb+noise"]}
        return data

    @model_validator(mode="after")
    def _check_ingest(self):
        if self.ingest is None:
            return self
        if self.source is None:
            raise ValueError("ingest needs a 'source' section (name and options)")
        if "kind" in self.source.options:
            raise ValueError("source.kind: with an ingest section the kinds are the keys of ingest.stores")
        have = self.generator.expect()
        want = self.ingest.expect()
        if have != want:
            raise ValueError(f"generator: {have} differs from the prepared maps {want} (ingest.preparation); "
                             "leave 'generator' out to use the latter")
        return self


def load_config(path: str | Path) -> RunConfig:
    """Read and validate a YAML run configuration; ValueError naming the file and the field."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise ValueError(f"config {path}: cannot read ({exc})") from exc
    try:
        return RunConfig.model_validate(data)
    except ValidationError as exc:
        lines = [f"  {'.'.join(map(str, e['loc'])) or '(top)'}: {e['msg']}" for e in exc.errors()]
        raise ValueError(f"config {path}: invalid\n" + "\n".join(lines)) from None


# --- generators -------------------------------------------------------------------------------

def spectrum(cfg: GeneratorConfig) -> np.ndarray:
    """C_l ``(lmax+1,)`` of the configured spectrum (toy: dimensionless, planck2018: μK²)."""
    if cfg.spectrum == "toy":
        from .generators import toy_spectrum

        return toy_spectrum(cfg.ell_max)
    return importlib.import_module("ensemble.spectra").planck2018_lcdm("EE", cfg.ell_max)


def transfer(cfg: GeneratorConfig) -> np.ndarray:
    """Beam (spin 2, as for E maps) × pixel window ``(lmax+1,)``."""
    from .beams import gaussian_beam

    bl = gaussian_beam(cfg.fwhm_arcmin, cfg.ell_max, spin=2)
    if cfg.pixwin:
        bl = bl * importlib.import_module("ensemble.pixwin").pixel_window(cfg.nside, cfg.ell_max)
    return bl


def _gaussian(cfg: GeneratorConfig, cls_name: str = "GaussianSI"):
    from . import generators

    return getattr(generators, cls_name)(spectrum(cfg), cfg.nside, root_seed=cfg.root_seed, bl=transfer(cfg),
                                         lmax=cfg.ell_max, name=cfg.spectrum, **cfg.params)


def _fixed_lmax(cfg: GeneratorConfig) -> None:
    if cfg.ell_max != 3 * cfg.nside - 1:
        raise ValueError(f"generator {cfg.kind!r}: lmax is 3*nside-1 = {3 * cfg.nside - 1}, got lmax {cfg.ell_max}")


def _lcdm(cfg: GeneratorConfig):
    _fixed_lmax(cfg)
    spectra = importlib.import_module("ensemble.spectra")
    return spectra.lcdm_e_generator(cfg.nside, cfg.fwhm_arcmin, cfg.root_seed, cfg.pixwin, **cfg.params)


def _noise(cls_name: str) -> Callable:
    """A factory for a noise generator of :mod:`ensemble.noise` (``params``: ``rms_uK``, …)."""

    def factory(cfg: GeneratorConfig):
        _fixed_lmax(cfg)
        cls = getattr(importlib.import_module("ensemble.noise"), cls_name)
        return cls(nside=cfg.nside, fwhm_arcmin=cfg.fwhm_arcmin, root_seed=cfg.root_seed, **cfg.params)

    return factory


GENERATORS: dict[str, Callable[[GeneratorConfig], object]] = {
    "gaussian-si": _gaussian,
    "planted": lambda cfg: _gaussian(cfg, "PlantedAnisotropy"),
    "lcdm": _lcdm,
    "white-noise": _noise("WhiteNoise"),
    "striped-noise": _noise("StripedNoise"),
}


def register_generator(name: str, factory: Callable[[GeneratorConfig], object]) -> None:
    """Make ``kind: name`` build ``factory(config)`` (a :class:`ensemble.generators.MapGenerator`)."""
    GENERATORS[name] = factory


def build_generator(cfg: GeneratorConfig):
    """The :class:`~ensemble.generators.MapGenerator` a config describes."""
    return GENERATORS[cfg.kind](cfg)
