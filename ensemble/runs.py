"""A validated run configuration (:mod:`ensemble.config`) turned into the plain objects of the
pipeline: generators, ensembles, measurement specs, prepared sources and the executor."""

from __future__ import annotations

import inspect
from pathlib import Path

from .config import GeneratorConfig, MaskConfig, MeasureConfig, RunConfig, ThresholdsConfig
from .ensembles import Generated, MapStore


def generator(cfg: GeneratorConfig):
    """The :class:`~ensemble.generators.MapGenerator` a config describes."""
    from .generators import build_generator

    return build_generator(cfg.kind, **cfg.settings())


def generated(cfg: RunConfig, sims) -> Generated:
    """Simulations ``sims`` of the run's generator, with the observed map of ``simulate.observed``."""
    observed = cfg.simulate.observed if cfg.simulate is not None else None
    obs = None if observed is None else (generator(observed.generator(cfg.generator)), observed.sim)
    return Generated(generator(cfg.generator), sims, obs,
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
    """The :class:`~ensemble.pipeline.MeasurementSpec` of the measure section at ``nside``."""
    from .pipeline import MeasurementSpec

    return MeasurementSpec(footprint(cfg.mask, nside), thresholds(cfg.thresholds), cfg.directions_nside)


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


def measured_ensemble(cfg: RunConfig):
    """The ensemble the measure section measures: a map store, or the generator streamed."""
    path = measured_store(cfg)
    if path is not None:
        return MapStore(path)
    sims = cfg.measure.sims or (cfg.simulate.sims if cfg.simulate else None)
    if sims is None:
        raise ValueError("measure: source stream needs measure.sims (or a simulate section)")
    return generated(cfg, sims.ids())


def prepared_ensembles(cfg: RunConfig) -> dict:
    """``{kind: PreparedEnsemble}`` of the ingest section: the source built for each kind
    (passed as ``kind`` to sources that take one; a source without kinds allows one store)."""
    from .prepare import PreparationConfig
    from .sources import available_sources, get_source

    classes = available_sources()
    name = cfg.source.name
    if name not in classes:
        raise ValueError(f"source: unknown source {name!r}; available: {sorted(classes)}")
    takes_kind = "kind" in inspect.signature(classes[name]).parameters
    kinds = list(cfg.ingest.stores)
    if not takes_kind and len(kinds) > 1:
        raise ValueError(f"ingest.stores: source {name!r} has no kinds of simulation; give one store")
    preparation = PreparationConfig(**cfg.ingest.preparation.model_dump())
    return {kind: get_source(name, **cfg.source.options, **({"kind": kind} if takes_kind else {}))
            .prepared(preparation) for kind in kinds}


def recorded(cfg: RunConfig, *sections: str) -> dict:
    """The config sections a step depends on, as recorded (hashed) with its outputs."""
    return cfg.model_dump(mode="json", include=set(sections))
