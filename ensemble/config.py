"""The schema of a run configuration (pydantic models) and YAML loading; nothing else.

One YAML file describes a run: ``generator`` and ``simulate`` (a synthetic map store),
``source`` and ``ingest`` (prepared files), ``measure`` (a result group), ``infer``, ``report``
and ``compute``. Validation checks each value and names the key's path; what the values build
(generators, footprints, ensembles) is made by :mod:`ensemble.runs`. This module imports no
numerical module. See ``configs/*.yaml``.

Strings may name environment variables, ``${NAME}`` or ``${NAME:-default}`` (an unset or
empty one without a default is an error naming the key); relative paths are taken from the current
directory, or from ``base`` (:func:`load_config`). :func:`json_schema` is the schema for editors.
"""

from __future__ import annotations

import json
import os
import re
from importlib.metadata import entry_points
from pathlib import Path
from typing import Literal

import yaml
from pydantic import (BaseModel, ConfigDict, Field, ValidationError, field_validator, model_serializer,
                      model_validator)

from .conventions import GROUP_NAME, check_group_name


class _Model(BaseModel):
    """A config section: unknown keys, and infinite or NaN numbers, are refused."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


FIXED_SPECTRA = {"lcdm": "planck2018"}
"""Generator kinds whose spectrum is fixed: ``{kind: spectrum}``."""


class GeneratorConfig(_Model):
    """A seeded map generator: ``kind`` names an entry of the ``ensemble.generators`` entry
    points (``ensemble generators`` lists them); ``params`` are that generator's own keyword
    arguments (e.g. ``strength`` for ``planted``), checked when it is built."""

    kind: str = "gaussian-si"
    nside: int = Field(128, ge=1)
    lmax: int | None = Field(None, ge=2, description="default and maximum 3·nside − 1")
    fwhm_arcmin: float = Field(0.0, ge=0.0, description="Gaussian beam FWHM (arcmin); 0: no beam")
    pixwin: bool = False
    root_seed: int = Field(0, ge=0)
    spectrum: Literal["toy", "planck2018"] = "toy"
    units: str | None = Field(None, description="map units; default from the spectrum")
    params: dict = Field(default_factory=dict)

    @model_validator(mode="before")
    @classmethod
    def _fixed_spectrum(cls, data):
        """A kind of :data:`FIXED_SPECTRA` takes its spectrum (another is refused), so that an
        observed map of another kind drawn beside it (:class:`ObservedConfig`) has it too."""
        fixed = FIXED_SPECTRA.get(data.get("kind")) if isinstance(data, dict) else None
        if fixed is None:
            return data
        if data.get("spectrum", fixed) != fixed:
            raise ValueError(f"generator kind {data['kind']!r} draws the {fixed} spectrum: spectrum "
                             f"{data['spectrum']!r} is not it (leave spectrum unset)")
        return {**data, "spectrum": fixed}

    @model_validator(mode="after")
    def _check(self):
        if self.nside & (self.nside - 1):
            raise ValueError(f"nside must be a power of 2, got {self.nside}")
        if self.lmax is not None and self.lmax > 3 * self.nside - 1:
            raise ValueError(f"lmax {self.lmax} exceeds 3*nside - 1 = {3 * self.nside - 1}, the band limit of "
                             f"Nside {self.nside} maps")
        known = entry_points(group="ensemble.generators").names
        if self.kind not in known:
            raise ValueError(f"unknown generator kind {self.kind!r}; known: {sorted(known)}")
        return self

    def settings(self) -> dict:
        """The keyword arguments of the generator's factory."""
        return {"nside": self.nside, "lmax": self.lmax, "fwhm_arcmin": self.fwhm_arcmin, "pixwin": self.pixwin,
                "root_seed": self.root_seed, "spectrum": self.spectrum, "units": self.units, **self.params}


MAP_LAYOUT = ("field", "second_derivatives", "precision")
"""Generator params that make the maps what they are (T, E or B; the derivative fields; the
transforms' precision): an observed map takes the run's unless its own params set them."""


class ObservedConfig(_Model):
    """The 'observed' map of a synthetic run: simulation ``sim`` of the run's generator with
    ``kind``, ``root_seed``, ``params`` replaced (Nside, lmax, beam and units are the run's, and
    so are the :data:`MAP_LAYOUT` params unless ``params`` sets them)."""

    kind: str | None = None
    root_seed: int | None = Field(None, ge=0)
    params: dict | None = None
    sim: int = Field(0, ge=0)

    def generator(self, run: GeneratorConfig) -> GeneratorConfig:
        params = None if self.params is None else {
            **{k: run.params[k] for k in MAP_LAYOUT if k in run.params}, **self.params}
        update = {k: v for k, v in (("kind", self.kind), ("root_seed", self.root_seed),
                                     ("params", params)) if v is not None}
        base = run.model_dump(exclude={"spectrum"} if self.kind in FIXED_SPECTRA else set())  # (its own)
        return GeneratorConfig(**{**base, **update})


MAX_SIMS = 10_000_000
"""The most simulations one range may hold (their ids alone are 80 MB)."""


class SimRange(_Model):
    """Simulation ids ``start, start+1, …, stop−1``."""

    start: int = Field(0, ge=0)
    stop: int

    @model_validator(mode="after")
    def _check(self):
        if self.stop <= self.start:
            raise ValueError(f"sims: stop ({self.stop}) must exceed start ({self.start})")
        if self.stop - self.start > MAX_SIMS:
            raise ValueError(f"sims: {self.stop - self.start} simulations; at most {MAX_SIMS} in one range")
        return self

    def ids(self) -> range:
        return range(self.start, self.stop)


class SimulateConfig(_Model):
    store: Path
    sims: SimRange
    chunk_size: int = Field(16, ge=1, description="maps per chunk of the store; if given, at most the number "
                            "of sims")
    observed: ObservedConfig | None = None

    @model_validator(mode="after")
    def _check(self):
        n = len(self.sims.ids())
        if "chunk_size" in self.model_fields_set and self.chunk_size > n:  # (the default may: stores grow)
            raise ValueError(f"chunk_size {self.chunk_size} exceeds the number of sims, {n} "
                             f"(sims {self.sims.start}-{self.sims.stop - 1}): give chunk_size at most {n}")
        return self


_UNIFORM = ("start", "stop", "num")
"""The keys of uniform thresholds, not used with explicit ``nu``."""


class ThresholdsConfig(_Model):
    """Either explicit centres ``nu`` (strictly increasing, with ``dnu``) or ``num`` uniform
    centres in [start, stop] (bin width: their spacing unless ``dnu``)."""

    nu: list[float] | None = Field(None, min_length=1)
    start: float = -2.0
    stop: float = 2.0
    num: int = Field(33, ge=1)
    dnu: float | None = Field(None, gt=0.0)

    @model_validator(mode="after")
    def _check(self):
        if self.nu is not None:
            given = [k for k in _UNIFORM if k in self.model_fields_set]
            if given:
                raise ValueError(f"{', '.join(given)}: not used with explicit nu (give nu and dnu, or start, "
                                 f"stop and num)")
            if any(b <= a for a, b in zip(self.nu, self.nu[1:])):
                raise ValueError(f"nu must be strictly increasing, got {self.nu}")
            if self.dnu is None:
                raise ValueError("dnu is required with explicit nu")
        if self.nu is None and self.num == 1 and self.dnu is None:
            raise ValueError("num: 1 threshold needs dnu (the bin width cannot come from a spacing)")
        if self.nu is None and self.num == 1 and self.stop != self.start:
            raise ValueError(f"num: 1 threshold lies at start ({self.start:g}), not between start and stop "
                             f"({self.stop:g}): give nu: [x] and dnu")
        if self.nu is None and self.num > 1 and not self.stop > self.start:
            raise ValueError(f"stop ({self.stop}) must exceed start ({self.start})")
        return self

    @model_serializer(mode="wrap")
    def _dump(self, handler) -> dict:
        """The keys in use only (a dump loads back)."""
        unused = _UNIFORM if self.nu is not None else ("nu",)
        return {k: v for k, v in handler(self).items() if k not in unused}


class PatchesConfig(_Model):
    """Patches of the local statistics: the pixels of a HEALPix grid of ``nside`` (a
    partition), or with ``radius_deg`` discs around their centres; a patch is kept if at
    least ``min_fraction`` of its pixels is unmasked."""

    nside: int = Field(2, ge=1, description="HEALPix grid of the patches or of the disc centres (power of 2)")
    radius_deg: float | None = Field(None, gt=0.0, lt=90.0, description="disc radius; default: the grid's pixels")
    min_fraction: float = Field(0.5, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _check(self):
        if self.nside & (self.nside - 1):
            raise ValueError(f"patches nside {self.nside} is not a power of 2")
        return self


_MASK_KEYS = {"latitude_deg": ("galactic-cut",), "path": ("file", "fits"), "column": ("fits",),
              "threshold": ("fits",)}
"""The mask keys that only some kinds use."""


class MaskConfig(_Model):
    """``full-sky``; ``galactic-cut`` (|b| ≥ latitude_deg, 0 ≤ latitude_deg < 90; 0 is the
    full sky); ``file`` (a ``.npy`` bool or 0/1 RING map at the maps' Nside); ``fits`` (a
    HEALPix FITS mask, column ``column``, downgraded to the maps' Nside by averaging and kept
    where ≥ ``threshold``)."""

    kind: Literal["full-sky", "galactic-cut", "file", "fits"] = "full-sky"
    latitude_deg: float = Field(12.7, ge=0.0, lt=90.0)
    path: Path | None = None
    column: int = Field(0, ge=0)
    threshold: float = Field(0.5, gt=0.0, le=1.0)
    weights: Literal["exponential", "least-squares", "uniform"] = Field(
        "exponential", description="D weights (least-squares: for masks without positive weights)")

    @model_validator(mode="after")
    def _check(self):
        given = [k for k in self._unused() if k in self.model_fields_set]
        if given:
            raise ValueError(f"mask kind {self.kind} does not use {', '.join(given)} ("
                             + "; ".join(f"{k}: kind {' or '.join(_MASK_KEYS[k])}" for k in given) + ")")
        if self.kind in ("file", "fits") and self.path is None:
            raise ValueError(f"mask kind {self.kind} needs a path")
        return self

    def _unused(self) -> list[str]:
        return [k for k, kinds in _MASK_KEYS.items() if self.kind not in kinds]

    @model_serializer(mode="wrap")
    def _dump(self, handler) -> dict:
        """The keys of its kind only (a dump loads back)."""
        unused = self._unused()
        return {k: v for k, v in handler(self).items() if k not in unused}


class MeasureConfig(_Model):
    """``source: store`` measures the maps of ``store`` (default: ``simulate.store``, or the
    first store of ``ingest``), all of them or those of ``sims``; ``source: stream`` draws
    ``sims`` (default: the ``simulate`` range) from the run's generator without storing them."""

    source: Literal["store", "stream"] = "store"
    store: Path | None = None
    sims: SimRange | None = None
    results: Path
    group: str = Field("default", pattern=f"^{GROUP_NAME}$")
    thresholds: ThresholdsConfig = Field(default_factory=ThresholdsConfig)
    mask: MaskConfig = Field(default_factory=MaskConfig)
    directions_nside: int | None = Field(8, ge=1)
    patches: PatchesConfig | None = Field(None, description="patches of the local statistics (alpha_local, "
                                          "alpha_transported, D_local, ...); default: none")
    chunk_size: int | None = Field(None, ge=1, description="sims per result chunk; default 16")
    statistics: list[str] | None = Field(None, min_length=1, description="names of the table of statistics; "
                                         "default: alpha, trace, D (V2 needs maps with second derivatives)")
    noise_store: Path | None = Field(None, description="a noise-only map store, measured with the same settings "
                                                       "into group <group>-noise (its D against the data's)")

    @field_validator("group")
    @classmethod
    def _group(cls, group: str) -> str:
        check_group_name(group)
        return group

    @model_validator(mode="after")
    def _noise_group(self):
        if self.noise_store is not None:
            check_group_name(self.noise_group)
        return self

    @model_validator(mode="after")
    def _statistics(self):
        if self.statistics is not None:  # names the table holds; local ones only with patches
            from .statistics import select

            select(self.statistics, self.patches is not None)
        return self

    @property
    def noise_group(self) -> str:
        return f"{self.group}-noise"


class JobqueueConfig(_Model):
    """``jobs`` jobs of a dask_jobqueue ``cluster`` class; with ``adapt``, between
    ``minimum_jobs`` and ``jobs`` as the waiting tasks need (``docs/cluster.md``)."""

    cluster: str = Field("SLURMCluster", description="a class of dask_jobqueue")
    jobs: int = Field(1, ge=1)
    options: dict = Field(default_factory=dict, description="keyword arguments of the cluster class")
    adapt: bool = False
    minimum_jobs: int = Field(1, ge=1, description="with adapt: jobs kept while the step runs")

    @model_validator(mode="after")
    def _check(self):
        if self.minimum_jobs > self.jobs:
            raise ValueError(f"minimum_jobs ({self.minimum_jobs}) exceeds jobs ({self.jobs})")
        return self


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

    def settings(self) -> dict:
        """The keyword arguments of :func:`ensemble.compute.scheduler`."""
        return {"kind": self.scheduler, "num_threads": self.num_threads, "n_workers": self.n_workers,
                "threads_per_worker": self.threads_per_worker,
                "jobqueue": self.jobqueue.model_dump() if self.jobqueue else None}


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
    ``maps``: a map store for the power spectra (default: the measured store, if any)."""

    out: Path | None = None
    maps: Path | None = None
    spectra_sims: int = Field(100, ge=2, description="simulations whose MASTER spectra are shown")
    apodization_deg: float = Field(5.0, ge=0.0, description="FWHM of the mask apodization (degrees)")
    alpha_nu: float | None = Field(None, description="threshold of the α histogram; default: the measured "
                                                     "threshold nearest 0")


class SourceConfig(BaseModel):
    """A map source (``ensemble sources`` lists them) by ``name``; every other key is a keyword
    argument of its class (``data_dir``, ``sims_dir``, ``fwhm_arcmin``, …), checked when it is
    built."""

    model_config = ConfigDict(extra="allow", frozen=True)

    name: str

    @model_validator(mode="after")
    def _check(self):
        known = entry_points(group="ensemble.sources").names
        if self.name not in known:
            raise ValueError(f"unknown source {self.name!r}; known: {sorted(known)}")
        return self

    @property
    def options(self) -> dict:
        return dict(self.model_extra or {})


class PreparationSettings(_Model):
    """The fields of :class:`ensemble.prepare.PreparationConfig` (see there)."""

    nside_out: int = Field(128, ge=1)
    fwhm_out_arcmin: float = Field(60.0, ge=0.0)
    lmax: int | None = Field(None, ge=2)
    niter: int = Field(3, ge=0)
    pixwin_in: bool = True
    beam_out_spin: Literal[0, 2] = 2
    nthreads: int = Field(1, ge=1)
    field: Literal["T", "E", "B"] = Field("E", description="the field prepared (a store key 'KIND FIELD' overrides it)")
    second_derivatives: bool = Field(False, description="also store u;θθ, u;φφ, u;θφ (for V2)")

    @model_validator(mode="after")
    def _check(self):
        if self.nside_out & (self.nside_out - 1):
            raise ValueError(f"nside_out must be a power of 2, got {self.nside_out}")
        if self.lmax is not None and self.lmax > 3 * self.nside_out - 1:
            raise ValueError(f"lmax {self.lmax} exceeds 3*nside_out - 1 = {3 * self.nside_out - 1}")
        return self


class IngestConfig(_Model):
    """``ensemble ingest``: the observed map and simulations ``sims`` of the run's ``source``,
    prepared by ``preparation``, into one map store per kind of ``stores`` (for Planck sources
    ``cmb+noise``, ``cmb``, ``noise``; the kinds a source offers are checked when it is built).

    sims: ``all`` (every simulation the source offers), ``{start, stop}`` or a list of ids; ids
    the source does not offer are left out and recorded. skip_bad_files: unreadable files are
    skipped and recorded (else the run fails listing them, after ingesting the readable ones)."""

    sims: Literal["all"] | SimRange | list[int] = "all"
    preparation: PreparationSettings = Field(default_factory=PreparationSettings)
    stores: dict[str, Path]
    skip_bad_files: bool = False

    @model_validator(mode="after")
    def _check(self):
        if not self.stores:
            raise ValueError("stores: give at least one kind with its path")
        paths = [Path(p).resolve() for p in self.stores.values()]
        shared = sorted({str(p) for p in paths if paths.count(p) > 1})
        if shared:
            raise ValueError(f"stores: each kind needs a store of its own; {', '.join(shared)} is given to "
                             f"{[k for k, p in self.stores.items() if str(Path(p).resolve()) in shared]}")
        if isinstance(self.sims, list) and len(set(self.sims)) != len(self.sims):
            raise ValueError(f"sims: ids must be unique, got {self.sims}")
        return self

    def ids(self) -> list[int] | None:
        """The requested ids, or None for all."""
        if self.sims == "all":
            return None
        return list(self.sims.ids() if isinstance(self.sims, SimRange) else self.sims)


class RunConfig(_Model):
    """A run: any of its sections (see the module doc)."""

    generator: GeneratorConfig = Field(default_factory=GeneratorConfig)
    simulate: SimulateConfig | None = None
    measure: MeasureConfig | None = None
    source: SourceConfig | None = None
    ingest: IngestConfig | None = None
    infer: InferConfig = Field(default_factory=InferConfig)
    report: ReportConfig = Field(default_factory=ReportConfig)
    compute: ComputeConfig = Field(default_factory=ComputeConfig)

    @model_validator(mode="after")
    def _check_ingest(self):
        if self.ingest is not None and self.source is None:
            raise ValueError("ingest needs a 'source' section (name and options)")
        if self.source is not None and "kind" in self.source.options:
            raise ValueError("source.kind: the kinds are the keys of ingest.stores")
        return self

    @model_validator(mode="after")
    def _check_alpha_nu(self):
        """The threshold of the report's α figure lies within the measured thresholds."""
        t = self.measure.thresholds if self.measure is not None else None
        if t is not None and self.report.alpha_nu is not None:
            low, high = (min(t.nu), max(t.nu)) if t.nu is not None else (t.start, t.stop)
            half = 0.5 * (t.dnu if t.dnu is not None else (high - low) / max(t.num - 1, 1))  # (nu comes with dnu)
            if not low - half <= self.report.alpha_nu <= high + half:
                raise ValueError(f"report.alpha_nu {self.report.alpha_nu:g}: outside measure.thresholds "
                                 f"({low:g}..{high:g})")
        return self

    @model_validator(mode="after")
    def _check_observed(self):
        """The observed map must not be one of the simulations it is compared with."""
        sim = self.simulate
        if sim is None or sim.observed is None:
            return self
        seed = sim.observed.root_seed if sim.observed.root_seed is not None else self.generator.root_seed
        if seed != self.generator.root_seed:
            return self
        ranges = [("sims", sim.sims)]
        m = self.measure
        if m is not None and m.sims is not None and (m.source == "stream" or m.store in (None, sim.store)):
            ranges.append(("measure.sims", m.sims))
        for name, ids in ranges:
            if sim.observed.sim in ids.ids():
                raise ValueError(
                    f"simulate.observed: with root_seed {seed} (the generator's) and sim {sim.observed.sim} it is "
                    f"drawn from simulation {sim.observed.sim} of the ensemble ({name} {ids.start}-{ids.stop - 1}): "
                    f"give observed.root_seed another seed, or an observed.sim outside the ensemble")
        return self


_VARIABLE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def _expand(value, where: str):
    """``value`` with the environment variables of its strings substituted (recursively)."""
    if isinstance(value, dict):
        return {k: _expand(v, f"{where}.{k}" if where else str(k)) for k, v in value.items()}
    if isinstance(value, list):
        return [_expand(v, f"{where}.{i}") for i, v in enumerate(value)]
    if not isinstance(value, str):
        return value

    def substitute(match):
        name, default = match.groups()
        given = os.environ.get(name, "").strip()
        if not given and default is None:
            state = "empty" if name in os.environ else "not set"
            raise ValueError(f"  {where}: environment variable {name} is {state}")
        return given or default

    return _VARIABLE.sub(substitute, value)


def _rebased(model: BaseModel, base: Path):
    """``model`` with its relative paths (fields, dict values, nested sections) taken from ``base``."""
    def move(value):
        if isinstance(value, Path):
            return value if value.is_absolute() else base / value
        if isinstance(value, dict):
            return {k: move(v) for k, v in value.items()}
        if isinstance(value, BaseModel):
            return _rebased(value, base)
        return value

    return model.model_copy(update={name: move(getattr(model, name)) for name in type(model).model_fields})


def parse_config(data, where: str, base: str | Path | None = None) -> RunConfig:
    """Validate a mapping of sections (read from ``where``); ValueError naming ``where`` and
    the path of every key that is wrong. base: the folder of relative paths."""
    if not isinstance(data, dict):
        raise ValueError(f"config {where}: expected a mapping of sections, got {type(data).__name__}")
    cfg = _validated(RunConfig, _expand(data, ""), f"config {where}")
    return cfg if base is None else _rebased(cfg, Path(base))


def overridden(section: BaseModel, where: str, **values) -> BaseModel:
    """``section`` with ``values`` in place of its own (command-line options), checked as the
    config is; ValueError naming ``where`` (the options) and the keys that are wrong."""
    return _validated(type(section), {**section.model_dump(exclude_unset=True), **values}, where)


def _validated(model: type[BaseModel], data: dict, where: str) -> BaseModel:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        lines = [f"  {'.'.join(map(str, e['loc'])) + ': ' if e['loc'] else ''}{e['msg'].removeprefix('Value error, ')}"
                 for e in exc.errors()]
        raise ValueError(f"{where}: invalid\n" + "\n".join(lines)) from None
    except ValueError as exc:
        raise ValueError(f"{where}: invalid\n{exc}") from None


class _UniqueKeyLoader(yaml.SafeLoader):
    """A safe loader that refuses a mapping key given twice (safe_load keeps the last)."""

    def construct_mapping(self, node, deep=False):
        lines = {}
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode) or key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key, line = self.construct_object(key_node), key_node.start_mark.line + 1
            if key in lines:
                raise yaml.constructor.ConstructorError(problem=f"key {key!r} given twice (lines {lines[key]} and "
                                                        f"{line})", problem_mark=key_node.start_mark)
            lines[key] = line
        return super().construct_mapping(node, deep)


def load_config(path: str | Path, base: str | Path | None = None) -> RunConfig:
    """Read and validate a YAML run configuration; ValueError naming the file and the field.
    base: the folder relative paths are taken from (default: the current directory)."""
    path = Path(path)
    try:
        data = yaml.load(path.read_text(), Loader=_UniqueKeyLoader) or {}
    except OSError as exc:
        raise ValueError(f"config {path}: cannot read ({exc})") from exc
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ValueError(f"config {path}: not valid YAML{where}: {getattr(exc, 'problem', None) or exc}") from None
    return parse_config(data, str(path), base)


def dump_config(cfg: RunConfig) -> str:
    """The resolved configuration (every default filled in, but the mask and threshold keys not
    in use) as YAML; it loads back."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


def json_schema() -> str:
    """The JSON schema of a run configuration (for editors: yaml-language-server, VS Code)."""
    return json.dumps(RunConfig.model_json_schema(), indent=1) + "\n"
