"""From an inferred result group to the paper's figures and headline numbers.

:func:`write_report` turns ``<results>/<group>`` (its ``inference`` and ``sims`` parts) into PNG
figures, ``summary.json`` / ``summary.txt`` (:func:`summary`) and ``tables.txt``
(:func:`tables`); with a map store it adds the EE power spectra of the data and of a subset of
simulations (:func:`spectra`: MASTER on the mask apodized by ``apodization_deg``). Figures and
numbers follow the table of statistics (:data:`ensemble.statistics.STATISTICS`): every
statistic with a p-value tail gets its figure and its rows.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import xarray as xr

from . import inference, query, sphere, statistics, store
from .conventions import default_lmax, jsonable


def summary(result: xr.Dataset, spectra: xr.Dataset | None = None) -> dict:
    """Headline numbers of an inference Dataset (and of the spectra, if given), JSON-able: for
    every statistic with a p-value tail, its combined p-values (``<name>_fisher_p``,
    ``<name>_calibrated_p``, ``<name>_fisher_statistic``) if combined over thresholds, and for
    a scalar one the data's value, p, the simulations' median and 68% limits (``D``, ``D_p``,
    ``D_median_sims``, ``D_68_sims``)."""
    out = {"results_store": result.attrs.get("results_store")}
    for stat in (s for s in statistics.inferred() if s.name in result.data_vars):
        name, values = stat.name, result[stat.name]
        for key in ("fisher_p", "calibrated_p", "fisher_statistic"):
            if f"{name}_{key}" in result:
                out[f"{name}_{key}"] = float(result[f"{name}_{key}"])
        if values.dims == ("result",):
            out[name] = float(values.sel(result="value"))
            out[f"{name}_p"] = float(values.sel(result="p"))
            out[f"{name}_median_sims"] = float(values.sel(result="median"))
            out[f"{name}_68_sims"] = [float(values.sel(result="low")), float(values.sel(result="high"))]
    out.update({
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
    })
    if spectra is not None:
        out["spectra"] = {"n_sims": int(spectra.sizes["sim"]), "apodization_fwhm_deg": spectra.attrs.get(
            "apodization_fwhm_deg"), "fsky_w2": float(spectra.attrs["fsky_w2"]),
            "max_abs_residual": float(np.nanmax(np.abs(spectra.residual.values)))}
    return jsonable(out)


def _summary_text(numbers: dict) -> str:
    rows = [(k, json.dumps(v) if isinstance(v, (list, dict)) else str(v)) for k, v in numbers.items()]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k.ljust(width)}  {v}" for k, v in rows) + "\n"


def tables(result: xr.Dataset) -> str:
    """Every statistic with a p-value tail of an inference Dataset as aligned text: the data's
    value, the simulations' median and 68% limits and the p-value, per threshold."""
    names = [s.name for s in statistics.inferred() if s.name in result.data_vars]
    return query.to_table(result[names]) + "\n"


def _bands(nside: int, lmax: int):
    """D_l bands of width ≈ Nside/8 from l = 2 covering every l up to ``lmax`` (the last one
    wider), so that no power is left out of the MASTER model."""
    from .powerspec import Bins

    width = max(4, nside // 8)
    starts = np.arange(2, lmax - width + 2, width)
    return Bins(tuple(starts), (*(starts[1:] - 1), lmax), dl=True)


def spectra(maps_path, mask, *, nsims: int = 100, apodization_deg: float = 5.0) -> xr.Dataset:
    """MASTER EE spectra (D_l bands) of the first ``nsims`` complete sims and of the observed
    map of a map store, on ``mask`` (Footprint or bool ``(npix,)``) apodized by
    ``apodization_deg``. The beam (spin 2, the store's ``fwhm_arcmin``) is removed; the bands
    cover l ≤ lmax and those up to 2·Nside are returned, where the estimator is unbiased (see
    :mod:`ensemble.powerspec`)."""
    from .beams import gaussian_beam
    from .powerspec import ensemble_spectra

    observed = store.observed_map(maps_path)
    if observed is None:
        raise ValueError(f"map store {maps_path}: no observed map to compare with the simulations")
    ds = store.open_dataset(maps_path)
    nside = sphere.npix_to_nside(ds.maps.shape[-1])
    lmax = int(ds.attrs.get("lmax") or default_lmax(nside))
    bl = gaussian_beam(float(ds.attrs.get("fwhm_arcmin", 0.0)), lmax, spin=2)
    sims = ds.maps.isel(sim=np.flatnonzero(ds.complete.values)[:nsims])
    data = xr.DataArray(observed[0], dims=ds.maps.dims[1:])
    out = ensemble_spectra(sims, mask, lmax=lmax, bins=_bands(nside, lmax), bl=bl, fwhm_deg=apodization_deg,
                           data=data)
    out = out.isel(band=out.l_max.values <= 2 * nside).compute()
    return out.assign_attrs(units=ds.maps.attrs.get("units", ""), maps=str(maps_path))


def _check_mask(footprint, result: xr.Dataset) -> None:
    digest = result.attrs.get("mask_sha256")
    if digest is not None and footprint.digest != digest:
        raise ValueError(f"mask for the spectra ({footprint.name}, {footprint.digest}) is not the mask of the "
                         f"results ({result.attrs.get('mask')}, {digest})")


def _figures(result: xr.Dataset, sims: xr.Dataset, alpha_nu: float) -> dict:
    """``{name: axes}``: per statistic with a p-value tail, ``<name>`` (per threshold against
    the simulations' limits, or a scalar's histogram), ``<name>_correlation`` if combined over
    thresholds and ``<name>_distribution`` (at ν = ``alpha_nu``) if Beta-fitted."""
    from . import plots

    figures = {}
    for stat in (s for s in statistics.inferred() if s.name in result.data_vars):
        name = stat.name
        if "nu" in stat.dims:
            figures[name] = plots.threshold_figure(result, name)
        else:
            figures[name] = plots.histogram_figure(result, sims, name)
        if f"{name}_correlation" in result:
            figures[f"{name}_correlation"] = plots.correlation_figure(result, name)
        if stat.beta:
            figures[f"{name}_distribution"] = plots.distribution_figure(sims, name, alpha_nu)
    return figures


def write_report(results, group: str | None, out, *, maps=None, footprint=None, spectra_sims: int = 100,
                 apodization_deg: float = 5.0, alpha_nu: float = 0.0) -> list[Path]:
    """PNG figures, ``summary.json`` / ``summary.txt`` and ``tables.txt`` of
    ``results``/``group`` in ``out``.

    Needs ``<group>/inference`` and every sim measured. maps: a map store for the power
    spectra (skipped if None); footprint: its mask (default: full sky), which must be the
    results' mask; alpha_nu: the threshold of the Beta-fit figure. Returns the paths written."""
    from . import plots
    from .masks import Footprint

    group = query.resolve_group(results, group)
    result = query.open_part(results, group, "inference").load()
    sims = query.open_part(results, group, "sims")
    inference.require_complete(sims)
    sims = sims[[s.name for s in statistics.inferred() if s.name in sims.data_vars]].load()
    out = Path(out)
    figures = _figures(result, sims, alpha_nu)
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
    texts = {"summary.json": json.dumps(numbers, indent=1) + "\n", "summary.txt": _summary_text(numbers),
             "tables.txt": tables(result)}
    for name, text in texts.items():
        (out / name).write_text(text)
    return [*written, *(out / name for name in texts)]
