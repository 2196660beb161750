"""From a result store to the paper's numbers and figures.

:func:`infer_store` runs :func:`ensemble.inference.infer` (observed vs sims) on a result group
opened lazily (dask, chunked along ``sim``) and writes the inference Dataset to
``<results>/<group>/inference``; only the α, trace and D tables (``sim × nu``, small) are read,
when the graph is computed at the write. :func:`write_report` turns that group into PNG figures
and ``summary.json`` / ``summary.txt``; with a map store it adds the EE power spectra of the
data and of a subset of simulations (MASTER on the mask apodized by ``apodization_deg``).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import dask
import numpy as np
import xarray as xr

from . import inference, query, store
from .provenance import provenance_attrs

TABLES = ("alpha", "trace", "D")


def _results(path, group: str, part: str) -> xr.Dataset:
    ds = query.open_any(path, group, part)
    if part == "sims" and not bool(ds.complete.all()):
        missing = int((~ds.complete).sum())
        raise ValueError(f"result store {path} group {group!r}: {missing} sims are not measured; "
                         "rerun `ensemble measure` with the same config to complete them")
    return ds


def inference_graph(observed: xr.Dataset, sims: xr.Dataset, **options) -> "dask.delayed.Delayed":
    """:func:`ensemble.inference.infer` of the α, trace and D tables as a dask Delayed: nothing
    is read or computed before ``.compute()``. options: those of ``infer``."""
    return dask.delayed(inference.infer, pure=True)(observed[list(TABLES)], sims[list(TABLES)], **options)


def _attrs(ds: xr.Dataset, observed: xr.Dataset, source: str, options: dict, config: dict | None) -> dict:
    """The measurement's attrs with its provenance as ``results_*``, the observed map's
    differing attrs as ``observed_*``, the method choices and this run's provenance."""
    attrs = {(f"results_{k}" if k in store.PROVENANCE_KEYS else k): v for k, v in ds.attrs.items()}
    attrs.update({f"observed_{k}": v for k, v in observed.attrs.items()
                  if k not in (*store.PROVENANCE_KEYS, "complete") and ds.attrs.get(k) != v})
    opts = {k: (list(v) if isinstance(v, tuple) else v) for k, v in options.items()}
    return {**attrs, "results_store": source, **{f"infer_{k}": v for k, v in opts.items()},
            **provenance_attrs(config)}


def infer_store(results, group: str | None = None, *, estimator: str = "add-one", limits: str = "index",
                nu_range: tuple[float, float] = (-2.0, 2.0), beta: bool = True,
                config: dict | None = None) -> xr.Dataset:
    """Infer observed vs sims of ``results``/``group`` and write ``<group>/inference`` (zarr,
    replacing an earlier one atomically). Returns the stored Dataset (lazy)."""
    group = query.resolve_group(results, group)
    sims, observed = _results(results, group, "sims"), _results(results, group, "observed")
    options = {"estimator": estimator, "limits": limits, "nu_range": tuple(nu_range), "beta": beta}
    ds = inference_graph(observed, sims, **options).compute()
    ds.attrs = _attrs(ds, observed, f"{results}/{group}", options, config)
    root = Path(results) / group
    tmp = root / f".inference-tmp-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    store.write_dataset(ds, results, group=f"{group}/{tmp.name}")
    shutil.rmtree(root / "inference", ignore_errors=True)
    os.rename(tmp, root / "inference")
    return query.open_any(results, group, "inference")


def summary(result: xr.Dataset, spectra: xr.Dataset | None = None) -> dict:
    """Headline numbers of an inference Dataset (and of the spectra, if given), JSON-able."""
    d = result.D
    out = {
        "results_store": result.attrs.get("results_store"),
        "alpha_fisher_p": float(result.alpha_fisher_p),
        "alpha_calibrated_p": float(result.alpha_calibrated_p),
        "alpha_fisher_statistic": float(result.alpha_fisher_statistic),
        "D": float(d.sel(result="value")),
        "D_p": float(d.sel(result="p")),
        "D_median_sims": float(d.sel(result="median")),
        "D_68_sims": [float(d.sel(result="low")), float(d.sel(result="high"))],
        "n_sims": int(result.nsim),
        "thresholds": [float(v) for v in result.nu.values],
        "dnu": result.attrs.get("dnu"),
        "nu_range_combined": [float(result.nu_min), float(result.nu_max)],
        "pvalue_estimator": str(result.pvalue_estimator.values),
        "limits_method": str(result.limits_method.values),
        "mask": result.attrs.get("mask"),
        "fsky": result.attrs.get("fsky"),
        "nside": result.attrs.get("nside"),
        "fwhm_arcmin": result.attrs.get("fwhm_arcmin"),
        "observed_generator": result.attrs.get("observed_generator"),
        "created": result.attrs.get("created"),
        "software": result.attrs.get("software"),
    }
    if spectra is not None:
        out["spectra"] = {"n_sims": int(spectra.sizes["sim"]), "apodization_fwhm_deg": spectra.attrs.get(
            "apodization_fwhm_deg"), "fsky_w2": float(spectra.attrs["fsky_w2"]),
            "max_abs_residual": float(np.nanmax(np.abs(spectra.residual.values)))}
    return query.jsonable(out)


def _summary_text(numbers: dict) -> str:
    rows = [(k, json.dumps(v) if isinstance(v, (list, dict)) else str(v)) for k, v in numbers.items()]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows) + "\n"


def _bands(nside: int, lmax: int):
    """D_l bands of width ≈ Nside/8 from l = 2 covering every l up to ``lmax`` (the last one
    wider), so that no power is left out of the MASTER model."""
    from .powerspec import Bins

    width = max(4, nside // 8)
    starts = np.arange(2, lmax - width + 2, width)
    return Bins(tuple(starts), (*(starts[1:] - 1), lmax), dl=True)


def spectra(maps_path, mask, *, nsims: int = 100, apodization_deg: float = 5.0) -> xr.Dataset:
    """MASTER EE spectra (D_l bands) of the first ``nsims`` sims and of the observed map of a
    map store, on ``mask`` (Footprint or bool ``(npix,)``) apodized by ``apodization_deg``.
    The beam (spin 2, the store's ``fwhm_arcmin``) is removed; the bands cover l ≤ lmax and
    those up to 2·Nside are returned, where the estimator is unbiased (see
    :mod:`ensemble.powerspec`)."""
    from .beams import gaussian_beam
    from .powerspec import ensemble_spectra

    ds = store.open_map_store(maps_path)
    if "observed" not in ds:
        raise ValueError(f"map store {maps_path}: no observed map to compare with the simulations")
    nside, lmax = int(ds.attrs["nside"]), int(ds.attrs["lmax"])
    bl = gaussian_beam(float(ds.attrs.get("fwhm_arcmin", 0.0)), lmax, spin=2)
    out = ensemble_spectra(ds.maps.isel(sim=slice(0, nsims)), mask, lmax=lmax, bins=_bands(nside, lmax), bl=bl,
                           fwhm_deg=apodization_deg, data=ds.observed)
    out = out.isel(band=out.l_max.values <= 2 * nside).compute()
    return out.assign_attrs(units=ds.maps.attrs.get("units", ""), maps=str(maps_path))


def _check_mask(footprint, result: xr.Dataset) -> None:
    digest = result.attrs.get("mask_sha256")
    if digest is not None and footprint.digest != digest:
        raise ValueError(f"mask for the spectra ({footprint.name}, {footprint.digest}) is not the mask of the "
                         f"results ({result.attrs.get('mask')}, {digest})")


def write_report(results, group: str | None, out, *, maps=None, footprint=None, spectra_sims: int = 100,
                 apodization_deg: float = 5.0, alpha_nu: float = 0.0) -> list[Path]:
    """PNG figures and ``summary.json`` / ``summary.txt`` of ``results``/``group`` in ``out``.

    Needs ``<group>/inference`` (see :func:`infer_store`). maps: a map store for the power
    spectra (skipped if None); footprint: its mask (default: full sky), which must be the
    results' mask. Returns the paths written."""
    from . import plots
    from .masks import Footprint

    group = query.resolve_group(results, group)
    result = query.open_any(results, group, "inference").load()
    sims = _results(results, group, "sims")[["alpha", "D"]].load()
    out = Path(out)
    figures = {
        "alpha": plots.alpha_figure(result),
        "D": plots.d_figure(result, sims),
        "alpha_distribution": plots.alpha_distribution_figure(sims, alpha_nu),
        "correlation": plots.correlation_figure(result),
    }
    spec = None
    if maps is not None:
        footprint = footprint or Footprint.full_sky(int(result.attrs["nside"]))
        _check_mask(footprint, result)
        spec = spectra(maps, footprint, nsims=spectra_sims, apodization_deg=apodization_deg)
        figures["spectra"] = plots.spectra_figure(spec)
    if footprint is not None:
        title = f"mask {footprint.name}: f_sky = {footprint.fsky:.3f}"
        figures["mask"] = plots.sky_figure({title: footprint.mask.astype(np.float64)}, ncol=1)
    written = [plots.save(ax, out / f"{name}.png") for name, ax in figures.items()]
    numbers = summary(result, spec)
    (out / "summary.json").write_text(json.dumps(numbers, indent=1) + "\n")
    (out / "summary.txt").write_text(_summary_text(numbers))
    return [*written, out / "summary.json", out / "summary.txt"]
