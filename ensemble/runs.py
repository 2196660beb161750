"""A validated run configuration (:mod:`ensemble.config`) turned into the plain objects of the
pipeline: generators, ensembles, measurement specs, prepared sources and the executor."""

from __future__ import annotations

import inspect
import warnings
from pathlib import Path

import numpy as np

from .config import GeneratorConfig, MaskConfig, MeasureConfig, RunConfig, ThresholdsConfig
from .conventions import first_ids
from .ensembles import Generated, MapStore, noise_store


def generator(cfg: GeneratorConfig):
    """The :class:`~ensemble.generators.MapGenerator` a config describes."""
    from .generators import build_generator

    return build_generator(cfg.kind, **cfg.settings())


def generated(cfg: RunConfig, sims) -> Generated:
    """Simulations ``sims`` of the run's generator, with the observed map of ``simulate.observed``."""
    observed = cfg.simulate.observed if cfg.simulate is not None else None
    sims_generator = generator(cfg.generator)  # first: an error in the shared settings names it
    obs = None if observed is None else (generator(observed.generator(cfg.generator)), observed.sim)
    return Generated(sims_generator, sims, obs,
                     describe={"fwhm_arcmin": cfg.generator.fwhm_arcmin, "pixwin": cfg.generator.pixwin})


def thresholds(cfg: ThresholdsConfig):
    from .statistics import Thresholds

    if cfg.nu is not None:
        return Thresholds(tuple(cfg.nu), cfg.dnu)
    return Thresholds.uniform(cfg.start, cfg.stop, cfg.num, cfg.dnu)


def footprint(cfg: MaskConfig, nside: int):
    """The :class:`~ensemble.masks.Footprint` of a mask config at ``nside``."""
    from . import masks

    if cfg.kind == "full-sky":
        return masks.Footprint.full_sky(nside, weights_method=cfg.weights)
    if cfg.kind == "galactic-cut":
        return masks.Footprint(masks.galactic_cut(nside, cfg.latitude_deg), weights_method=cfg.weights,
                               name=f"|b|>{cfg.latitude_deg:g}")
    if cfg.kind == "file":
        return masks.Footprint.from_npy(cfg.path, nside, weights_method=cfg.weights)
    return masks.Footprint.from_fits(cfg.path, nside, column=cfg.column, threshold=cfg.threshold,
                                     weights_method=cfg.weights)


def spec(cfg: MeasureConfig, nside: int):
    """The :class:`~ensemble.measurement.MeasurementSpec` of the measure section at ``nside``."""
    from .measurement import MeasurementSpec

    from .patches import Patches

    patches = None if cfg.patches is None else Patches(**cfg.patches.model_dump())
    return MeasurementSpec(footprint(cfg.mask, nside), thresholds(cfg.thresholds), cfg.directions_nside,
                           tuple(cfg.statistics) if cfg.statistics else None, patches)


def measured_store(cfg: RunConfig) -> Path | None:
    """The map store the measure section reads (``measure.store``, else ``simulate.store``,
    else the first store of ``ingest``), or None when it streams."""
    m = cfg.measure
    if m.source == "stream":
        return None
    if m.store is not None:
        return m.store
    if cfg.simulate is not None:
        return cfg.simulate.store
    if cfg.ingest is not None:
        return next(iter(cfg.ingest.stores.values()))
    raise ValueError("measure: source store needs measure.store (or a simulate or ingest section)")


def measured_ids(cfg: RunConfig) -> list[int] | None:
    """The sims the measure section names (``measure.sims``, or for a stream the ``simulate``
    range), or None: every sim of its map store. Inference uses the same."""
    sims = cfg.measure.sims or (cfg.simulate.sims if cfg.simulate and cfg.measure.source == "stream" else None)
    return None if sims is None else list(sims.ids())


def check_observed(cfg: RunConfig) -> None:
    """ValueError if the measure section's group has no observed map because its maps have
    none (rather than because its measurement did not finish)."""
    from . import query

    m = cfg.measure
    if "observed" in query.groups(m.results).get(m.group, ["observed"]) or measured_ensemble(cfg).observed():
        return
    path = measured_store(cfg)
    unset = " (simulate.observed is not set)" if cfg.simulate is not None and cfg.simulate.observed is None and (
        path is None or path == cfg.simulate.store) else ""
    raise ValueError(f"{f'map store {path}' if path else 'the streamed generator'} has no observed map{unset}; infer "
                     "compares an observed map with the sims")


def measured_ensemble(cfg: RunConfig):
    """The ensemble the measure section measures: a map store, or the generator streamed."""
    path, ids = measured_store(cfg), measured_ids(cfg)
    if path is not None:
        ensemble = MapStore(path, ids)
        if ids is None and cfg.simulate is not None and Path(path) == Path(cfg.simulate.store):
            beyond = np.setdiff1d(ensemble.sims, cfg.simulate.sims.ids())
            if beyond.size:  # (a smaller simulate range does not shrink the store)
                warnings.warn(f"map store {path}: measuring all its {ensemble.sims.size} sims, {beyond.size} of "
                              f"them outside simulate.sims (ids {first_ids(beyond)}); set measure.sims to measure "
                              "fewer", UserWarning, stacklevel=2)
        return ensemble
    if ids is None:
        raise ValueError("measure: source stream needs measure.sims (or a simulate section)")
    return generated(cfg, ids)


def prepared_ensembles(cfg: RunConfig) -> dict:
    """``{kind: PreparedEnsemble}`` of the ingest section: the source built for each kind
    (passed as ``kind`` to sources that take one; a source without kinds allows one store)."""
    from .prepare import PreparationConfig
    from .sources import available_sources, get_source

    classes = available_sources()
    name = cfg.source.name
    if name not in classes:
        raise ValueError(f"source: unknown source {name!r}; available: {sorted(classes)}")
    parameters = inspect.signature(classes[name]).parameters
    settings = cfg.ingest.preparation.model_dump()
    out = {}
    for key in cfg.ingest.stores:
        kind, field = _store_key(key, settings["field"])
        if "kind" not in parameters and kind != next(iter(cfg.ingest.stores)).split()[0]:
            raise ValueError(f"ingest.stores: source {name!r} has no kinds of simulation; give one kind")
        options = {**cfg.source.options, **({"kind": kind} if "kind" in parameters else {}),
                   **({"intensity": True} if field == "T" and "intensity" in parameters else {})}
        out[key] = get_source(name, **options).prepared(PreparationConfig(**{**settings, "field": field}))
    return out


def _store_key(key: str, default_field: str) -> tuple[str, str]:
    """``(kind, field)`` of a key of ``ingest.stores``: ``KIND`` (the preparation's field) or
    ``KIND FIELD`` with FIELD one of T, E, B (e.g. ``cmb+noise T``)."""
    from .conventions import SKY_FIELDS

    parts = key.split()
    if len(parts) == 2 and parts[1] in SKY_FIELDS:
        return parts[0], parts[1]
    if len(parts) == 1:
        return parts[0], default_field
    raise ValueError(f"ingest.stores: key {key!r}: expected KIND or KIND FIELD with FIELD one of {SKY_FIELDS}")


def recorded(cfg: RunConfig, *sections: str) -> dict:
    """The config sections a step depends on, as recorded (hashed) with its outputs."""
    return cfg.model_dump(mode="json", include=set(sections))


def report_dir(cfg: RunConfig) -> Path:
    """Where the report of the measure section goes: ``report.out``, else ``<results>-report/<group>``."""
    results = Path(cfg.measure.results)
    return Path(cfg.report.out or results.with_name(f"{results.stem}-report") / cfg.measure.group)


def resolved_path(cfg: RunConfig) -> Path:
    """Where a run writes its resolved config: beside its results, one per group
    (``<results>.<group>.config.yaml``), else beside its first map store
    (``<store>.config.yaml``); ValueError for a config with nothing to run."""
    if cfg.measure is not None:
        return Path(cfg.measure.results).with_name(f"{Path(cfg.measure.results).stem}.{cfg.measure.group}.config.yaml")
    if cfg.simulate is None and cfg.ingest is None:
        raise ValueError("the config has no simulate, ingest or measure section: nothing to run")
    first = cfg.simulate.store if cfg.simulate is not None else next(iter(cfg.ingest.stores.values()))
    return Path(first).with_name(f"{Path(first).stem}.config.yaml")


def check(cfg: RunConfig) -> None:
    """ValueError for what a run of ``cfg`` would refuse before its first step, found without
    running it: nothing to run, no map store to measure, statistics without those inferred, the
    source's options and the keys of ``ingest.stores`` (the sources built), a generator's own
    parameters (built here), a mask file (read at the maps' Nside when it is known)."""
    resolved_path(cfg)
    if cfg.measure is not None:
        measured_store(cfg)
        _check_inferred(cfg.measure)
    if cfg.ingest is not None:
        prepared_ensembles(cfg)  # (the sources built: their options and kinds, no file read)
    generated(cfg, [])
    if cfg.measure is not None and (cfg.simulate is not None or cfg.measure.source == "stream"):
        footprint(cfg.measure.mask, cfg.generator.nside)


def spectra_maps(cfg: RunConfig) -> Path | None:
    """The map store of the EE spectra: ``report.maps``, else the measured store (None when streamed)."""
    return cfg.report.maps or measured_store(cfg)


def _said(what: str, fn, *args, **kwargs):
    """An action that calls ``fn(*args, **kwargs)`` and says ``what``."""
    def action() -> str:
        fn(*args, **kwargs)
        return what

    return action


def _chunks(what: str, fn, *args, **kwargs):
    """An action that calls a store step and says how many chunks it wrote (None: none)."""
    def action() -> str | None:
        n = len(fn(*args, **kwargs))
        return f"{what} {n} chunks" if n else None

    return action


def _map_tasks(cfg: RunConfig, executor) -> list:
    """simulate (unless the measurement streams) and ingest."""
    from . import pipeline
    from .pipeline import Task

    out = []
    if cfg.simulate is not None and (cfg.measure is None or cfg.measure.source == "store"):
        sim = cfg.simulate
        out.append(Task("simulate", str(sim.store), lambda: _chunks(
            "wrote", pipeline.simulate, generated(cfg, sim.sims.ids()), sim.store, chunk_size=sim.chunk_size,
            executor=executor, config=recorded(cfg, "generator", "simulate"))()))
    if cfg.ingest is not None:
        ing = cfg.ingest

        def ingest() -> str | None:
            done = pipeline.ingest(prepared_ensembles(cfg), ing.stores, ing.ids(), skip_bad_files=ing.skip_bad_files,
                                   executor=executor, config=recorded(cfg, "source", "ingest"))
            n = sum(len(r.prepared) for r in done)
            return f"prepared {n} sims" if n else None

        out.append(Task("ingest", ", ".join(map(str, ing.stores.values())), ingest))
    return out


def _check_inferred(m: MeasureConfig) -> None:
    """ValueError if ``measure.statistics`` lacks one of those a run infers from."""
    from .pipeline import INFERRED

    lacking = [name for name in INFERRED if m.statistics is not None and name not in m.statistics]
    if lacking:
        raise ValueError(f"measure.statistics {m.statistics}: a run infers from {' and '.join(INFERRED)}; "
                         f"add {' and '.join(lacking)}, or run `ensemble measure` alone")


def _result_tasks(cfg: RunConfig, executor) -> list:
    """measure and infer of the group and of the noise-only group; the spectra; the report."""
    from . import pipeline
    from . import report as reports
    from .config import dump_config
    from .pipeline import Task

    m, rep, out = cfg.measure, cfg.report, []
    _check_inferred(m)
    ensembles = {m.group: lambda: measured_ensemble(cfg)}
    if m.noise_store is not None:
        ensembles[m.noise_group] = lambda: noise_store(m.noise_store, measured_ensemble(cfg))
    for group, ensemble in ensembles.items():
        def measure(group=group, ensemble=ensemble) -> str | None:
            ens = ensemble()
            if m.noise_store is not None and group == m.group:  # refused before any group is measured
                ensembles[m.noise_group]()
            return _chunks("measured", pipeline.measure, ens, m.results, spec(m, ens.nside), group=group,
                           chunk_size=m.chunk_size, executor=executor, config=recorded(cfg, "generator", "measure"))()

        out.append(Task("measure", f"{m.results}/{group}", measure))
    options = {**cfg.infer.model_dump(), "sims": measured_ids(cfg)}
    for group in ensembles:
        chosen = options if group == m.group else {**options, "sims": None}

        def infer(group=group, chosen=chosen) -> str:
            if group == m.group:
                check_observed(cfg)
            pipeline.infer(m.results, group, **chosen, config=recorded(cfg, "generator", "measure", "infer"))
            return "inferred"

        out.append(Task("infer", f"{m.results}/{group}", infer,
                        lambda group=group, chosen=chosen: pipeline.inference_current(m.results, group, chosen)))
    maps = spectra_maps(cfg)

    def mask():
        return footprint(m.mask, MapStore(maps).nside if maps is not None else cfg.generator.nside)

    spectra = {"nsims": rep.spectra_sims, "apodization_deg": rep.apodization_deg, "noise": m.noise_store}

    def compute_spectra() -> str:
        done = pipeline.spectra(m.results, m.group, maps, mask(), **spectra)
        return "computed" if done is not None else reports.spectra_skipped(maps)

    if maps is not None:
        out.append(Task("spectra", f"{m.results}/{m.group}/spectra", compute_spectra,
                        lambda: pipeline.spectra_current(m.results, m.group, maps, mask(), **spectra)))
    where = (m.results, m.group, report_dir(cfg))
    shown = {"maps": maps, "spectra_sims": rep.spectra_sims, "apodization_deg": rep.apodization_deg,
             "noise": m.noise_store, "noise_group": m.noise_group if m.noise_store is not None else None,
             "config_text": dump_config(cfg)}
    out.append(Task("report", str(report_dir(cfg) / "report.html"),
                    lambda: _said("written", pipeline.report, *where, footprint=mask(), alpha_nu=rep.alpha_nu,
                                  infer_options=options, **shown)(),
                    lambda: pipeline.report_current(*where, footprint=mask(), **shown)))
    return out


def tasks(cfg: RunConfig, executor) -> list:
    """The :class:`~ensemble.pipeline.Task` list of a whole run of ``cfg`` on ``executor``, in
    the order of :data:`~ensemble.pipeline.STEPS`. Objects that need the outputs of earlier
    steps (map stores, masks at their Nside) are built when their task runs."""
    return _map_tasks(cfg, executor) + (_result_tasks(cfg, executor) if cfg.measure is not None else [])
