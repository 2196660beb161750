"""Figures of the paper from inference and measurement Datasets.

Figures are :class:`matplotlib.figure.Figure` objects drawn without pyplot, so no backend
(and no display) is needed; :func:`save` writes them. Labels come from the table of
statistics (:data:`ensemble.statistics.STATISTICS`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.stats
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure

from . import inference
from .conventions import UNSEEN
from .statistics import STATISTICS
from .xarrays import xr


def _axes(figsize=(6, 4)):
    return Figure(figsize=figsize, layout="constrained").subplots()


def _label(name: str) -> str:
    stat = STATISTICS.get(name)
    return stat.label if stat is not None and stat.label else name


def threshold_figure(result: xr.Dataset, name: str = "alpha", ax=None, label: str = "data"):
    """A statistic per threshold of the observed map (points) against the simulations' median
    and 68% limits (crosses); its combined p-values, if inferred, in the title."""
    ax = ax or _axes()
    values = result[name]
    nu = values.nu.values
    med, low, high = (values.sel(result=k).values for k in ("median", "low", "high"))
    ax.errorbar(nu, med, yerr=[med - low, high - med], fmt="x", color="tab:blue", capsize=2,
                label=f"simulations: median, 68% ({int(result.nsim)})")
    ax.plot(nu, values.sel(result="value"), "o", color="k", ms=4, label=label)
    ax.set_xlabel(r"$\nu$")
    ax.set_ylabel(_label(name))
    title = [f"{what} p = {float(result[f'{name}_{key}']):.3g}" for what, key in
             (("Fisher", "fisher_p"), ("calibrated", "calibrated_p")) if f"{name}_{key}" in result]
    ax.set_title(", ".join(title), fontsize=9)
    ax.legend(fontsize=8)
    return ax


def histogram_figure(result: xr.Dataset, sims: xr.Dataset, name: str = "D", ax=None, label: str = "data"):
    """Histogram of a scalar statistic over the simulations with the observed value dashed."""
    ax = ax or _axes()
    value, p = (float(result[name].sel(result=r)) for r in ("value", "p"))
    ax.hist(np.asarray(sims[name].values), bins=30, color="tab:blue", alpha=0.7, label="simulations")
    ax.axvline(value, color="k", ls="--", label=f"{label}: {name} = {value:.3f}, p = {p:.3g}")
    ax.set_xlabel(_label(name))
    ax.set_ylabel("simulations")
    ax.legend(fontsize=8)
    return ax


def distribution_figure(sims: xr.Dataset, name: str = "alpha", nu: float = 0.0, ax=None):
    """Histogram of a statistic at threshold ``nu`` over the simulations with the fitted Beta
    density."""
    ax = ax or _axes()
    at = sims[name].sel(nu=nu, method="nearest")
    values = np.asarray(at.values)
    a, b = inference.beta_parameters(values)
    ax.hist(values, bins=int(np.clip(values.size // 5, 10, 40)), density=True, color="tab:blue", alpha=0.7,
            label=f"{values.size} simulations")
    if np.isfinite(a):
        x = np.linspace(values.min(), values.max(), 300)
        ax.plot(x, scipy.stats.beta.pdf(x, a, b), "k", label=f"Beta(a={a:.1f}, b={b:.2f})")
    ax.set_xlabel(f"{_label(name)} at " + rf"$\nu$ = {float(at.nu):.2f}")
    ax.set_ylabel("probability density")
    ax.legend(fontsize=8)
    return ax


def correlation_figure(result: xr.Dataset, name: str = "alpha", ax=None):
    """Correlation matrix of a statistic between thresholds over the simulations
    (``<name>_correlation``)."""
    ax = ax or _axes((5.2, 4.4))
    corr = result[f"{name}_correlation"]
    nu, dnu = corr.nu.values, float(np.diff(corr.nu.values).mean()) if corr.sizes["nu"] > 1 else 1.0
    extent = (nu[0] - dnu / 2, nu[-1] + dnu / 2, nu[-1] + dnu / 2, nu[0] - dnu / 2)
    image = ax.imshow(corr.values, cmap="RdBu_r", vmin=-1, vmax=1, extent=extent)
    ax.figure.colorbar(image, ax=ax, label=f"correlation of {_label(name)}")
    ax.set_xlabel(r"$\nu$")
    ax.set_ylabel(r"$\nu$")
    ax.set_title(f"{int(result.nsim)} simulations", fontsize=9)
    return ax


def spectra_figure(spectra: xr.Dataset, label: str = "data"):
    """Bandpowers D_l (of the maps' field) of the data and the simulations' mean ± 1σ (top) and the residual
    (data − mean)/σ (bottom) from :func:`ensemble.powerspec.ensemble_spectra` with D_l bins."""
    fig = Figure(figsize=(6, 5.5), layout="constrained")
    top, bottom = fig.subplots(2, 1, sharex=True, height_ratios=(2.2, 1))
    ell = spectra.l_eff.values
    mean, std = spectra.cl_mean.values, spectra.cl_std.values
    top.fill_between(ell, mean - std, mean + std, color="tab:blue", alpha=0.3, lw=0)
    top.plot(ell, mean, color="tab:blue", label=f"simulations: mean, 1$\\sigma$ ({spectra.sizes['sim']})")
    top.plot(ell, spectra.data_cl.values, "o", color="k", ms=3, label=label)
    units = spectra.attrs.get("units", "")
    field = 2 * spectra.attrs.get("field", "E")
    top.set_ylabel(rf"$D_\ell^{{{field}}}$" + (f" [{units}$^2$]" if units and units != "dimensionless" else ""))
    top.set_title(f"MASTER, {spectra.attrs.get('apodization_fwhm_deg', 0):g}° apodized mask, "
                  f"$f_{{sky}}$ = {spectra.attrs['fsky_w2']:.3f}", fontsize=9)
    top.legend(fontsize=8)
    bottom.axhline(0, color="0.5", lw=0.8)
    bottom.plot(ell, spectra.residual.values, "o-", color="k", ms=3, lw=0.8)
    bottom.set_xlabel(r"$\ell$")
    bottom.set_ylabel(r"(data $-$ mean)/$\sigma$")
    return top


def _gamma_name(gamma: float) -> str:
    return "no noise" if np.isinf(gamma) else rf"$\gamma$ = {gamma:g}"


def sensitivity_figures(study: xr.Dataset) -> dict:
    """The toy-nSI figures: α per γ (one panel each), D of the noisy maps against the SI
    simulations' histograms, and the noisy maps' spectra. Returns ``{name: axes}``."""
    gammas = study.gamma.values
    ncol = 2
    nrow = int(np.ceil(len(gammas) / ncol))
    axes = Figure(figsize=(10, 3.6 * nrow), layout="constrained").subplots(nrow, ncol, squeeze=False)
    for ax, gamma in zip(axes.flat, gammas):
        threshold_figure(study.sel(gamma=gamma), "alpha", ax=ax, label="nSI map + noise")
        ax.set_title(f"{_gamma_name(gamma)}: {ax.get_title()}", fontsize=9)
    for ax in axes.flat[len(gammas):]:
        ax.set_visible(False)
    d_ax = _axes()
    for k, gamma in enumerate(gammas):
        color = f"C{k}"
        d_ax.hist(study.D_sims.sel(gamma=gamma).values, bins=30, color=color, alpha=0.4)
        value, p = (float(study.D.sel(gamma=gamma, result=r)) for r in ("value", "p"))
        d_ax.axvline(value, color=color, ls="--", label=f"{_gamma_name(gamma)}: D = {value:.3f}, p = {p:.3g}")
    d_ax.set_xlabel(_label("D"))
    d_ax.set_ylabel("SI simulations")
    d_ax.legend(fontsize=8)
    cl_ax = _axes()
    ell = np.arange(study.sizes["ell"])
    for k, gamma in enumerate(gammas):
        cl = study.cl.sel(gamma=gamma).values
        cl_ax.semilogy(ell[2:], (ell * (ell + 1) * cl / (2 * np.pi))[2:], color=f"C{k}", label=_gamma_name(gamma))
    cl_ax.set_xlabel(r"$\ell$")
    cl_ax.set_ylabel(r"$\ell(\ell+1)C_\ell/2\pi$ (map units$^2$)")
    cl_ax.legend(fontsize=8)
    return {"sensitivity_alpha": axes.flat[0], "sensitivity_D": d_ax, "sensitivity_spectra": cl_ax}


def sky_figure(maps: dict, mask: np.ndarray | None = None, ncol: int = 2, unit: str = "", xsize: int = 800):
    """Mollweide views of RING maps ``{title: (npix,)}`` (masked and UNSEEN pixels grey),
    ``ncol`` per row, ``xsize`` image pixels wide each. Returns the axes of the first panel."""
    import healpy as hp

    nrow = int(np.ceil(len(maps) / ncol))
    fig = Figure(figsize=(5 * ncol, 3.2 * nrow), layout="constrained")
    axes = fig.subplots(nrow, ncol, squeeze=False)
    projector = hp.projector.MollweideProj(xsize=xsize)
    grey = ListedColormap(["lightgrey"])
    for ax, (title, values) in zip(axes.flat, maps.items()):
        values = np.asarray(values, dtype=np.float64)
        nside = hp.npix2nside(values.size)
        image = projector.projmap(values, lambda x, y, z: hp.vec2pix(nside, x, y, z))
        seen = np.isfinite(image) & (image != UNSEEN)
        if mask is not None:
            seen &= projector.projmap(np.asarray(mask, np.float64), lambda x, y, z: hp.vec2pix(nside, x, y, z)) > 0
        extent = projector.get_extent()
        ax.imshow(np.where(np.isfinite(image) & ~seen, 1.0, np.nan), cmap=grey, extent=extent, origin="lower")
        shown = ax.imshow(np.where(seen, image, np.nan), extent=extent, origin="lower")
        fig.colorbar(shown, ax=ax, orientation="horizontal", shrink=0.6, label=unit)
        ax.set_title(title, fontsize=9)
        ax.set_axis_off()
    for ax in axes.flat[len(maps):]:
        ax.set_visible(False)
    return axes.flat[0]


def patch_map(values, patch_ids, nside: int) -> np.ndarray:
    """A RING map ``(12·nside²,)`` of per-patch ``values`` at the coarse pixels ``patch_ids``
    (UNSEEN elsewhere)."""
    out = np.full(12 * int(nside) ** 2, UNSEEN)
    out[np.asarray(patch_ids)] = np.asarray(values, dtype=np.float64)
    return out


def local_figure(result: xr.Dataset, name: str = "alpha_local", nu: float = 0.0):
    """Mollweide maps of a local statistic of the data (at the threshold nearest ``nu``) and of
    log10 of its p per patch, the whole-sky p in the title; None for patches around explicit
    centres (no grid to draw them on)."""
    if "patch_centres" in result.attrs or f"{name}_patch_p" not in result:
        return None
    nside = int(result.attrs["patch_nside"])
    value = result[name].sel(result="value")
    where = ""
    if "nu" in value.dims:
        value = value.sel(nu=nu, method="nearest")
        where = f" at ν = {float(value.nu):g}"
    ids = result.patch.values
    title = (f"{_label(name)}: whole-sky p = {float(result[f'{name}_global_p']):.3g} "
             f"(smallest in patch {int(result[f'{name}_global_patch'])})")
    return sky_figure({f"{_label(name)} of the data{where}": patch_map(value.values, ids, nside),
                       title: patch_map(np.log10(result[f"{name}_patch_p"].values), ids, nside)},
                      ncol=1, unit="value / log10 p")


def save(ax, path: str | Path) -> Path:
    """Write the figure holding ``ax`` to ``path`` (PNG or PDF), whole (:mod:`ensemble.atomic`)."""
    from .atomic import replacing

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with replacing(path) as f:
        ax.figure.savefig(f, format=path.suffix.lstrip("."), dpi=120)
    return path
