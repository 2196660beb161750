"""Figures of the paper from inference and measurement Datasets (matplotlib, Agg backend)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import scipy.stats  # noqa: E402
import xarray as xr  # noqa: E402


def alpha_figure(result: xr.Dataset, ax=None, label: str = "data"):
    """α of the observed map (points) against the simulations' median and 68% limits (crosses)."""
    ax = ax or plt.subplots(figsize=(6, 4))[1]
    a = result.alpha
    nu = a.nu.values
    med, low, high = (a.sel(result=k).values for k in ("median", "low", "high"))
    ax.errorbar(nu, med, yerr=[med - low, high - med], fmt="x", color="tab:blue", capsize=2,
                label=f"simulations: median, 68% ({int(result.nsim)})")
    ax.plot(nu, a.sel(result="value"), "o", color="k", ms=4, label=label)
    ax.set_xlabel(r"$\nu$")
    ax.set_ylabel(r"$\alpha$")
    title = []
    if "alpha_fisher_p" in result:
        title.append(f"Fisher p = {float(result.alpha_fisher_p):.3g}")
    if "alpha_calibrated_p" in result:
        title.append(f"calibrated p = {float(result.alpha_calibrated_p):.3g}")
    ax.set_title(", ".join(title), fontsize=9)
    ax.legend(fontsize=8)
    return ax


def d_figure(result: xr.Dataset, sims: xr.Dataset, ax=None, label: str = "data"):
    """Histogram of D over the simulations with the observed D as a dashed line."""
    ax = ax or plt.subplots(figsize=(6, 4))[1]
    ax.hist(np.asarray(sims.D.values), bins=30, color="tab:blue", alpha=0.7, label="simulations")
    ax.axvline(float(result.D.sel(result="value")), color="k", ls="--",
               label=f"{label}: D = {float(result.D.sel(result='value')):.3f}, p = {float(result.D.sel(result='p')):.3g}")
    ax.set_xlabel(r"$\mathcal{D}$")
    ax.set_ylabel("simulations")
    ax.legend(fontsize=8)
    return ax


def alpha_distribution_figure(sims: xr.Dataset, nu: float = 0.0, ax=None):
    """Histogram of α at threshold ``nu`` over the simulations with the fitted Beta density."""
    ax = ax or plt.subplots(figsize=(6, 4))[1]
    values = np.asarray(sims.alpha.sel(nu=nu, method="nearest").values)
    a, b, _, _ = scipy.stats.beta.fit(values, floc=0.0, fscale=1.0)
    ax.hist(values, bins=int(np.clip(values.size // 5, 10, 40)), density=True, color="tab:blue", alpha=0.7,
            label=f"{values.size} simulations")
    x = np.linspace(values.min(), values.max(), 300)
    ax.plot(x, scipy.stats.beta.pdf(x, a, b), "k", label=f"Beta(a={a:.1f}, b={b:.2f})")
    ax.set_xlabel(rf"$\alpha(\nu={float(sims.nu.sel(nu=nu, method='nearest')):.2f})$")
    ax.set_ylabel("probability density")
    ax.legend(fontsize=8)
    return ax


def correlation_figure(result: xr.Dataset, ax=None):
    """Correlation matrix of α between thresholds over the simulations (``alpha_correlation``)."""
    ax = ax or plt.subplots(figsize=(5.2, 4.4))[1]
    corr = result.alpha_correlation
    nu, dnu = corr.nu.values, float(np.diff(corr.nu.values).mean()) if corr.sizes["nu"] > 1 else 1.0
    extent = (nu[0] - dnu / 2, nu[-1] + dnu / 2, nu[-1] + dnu / 2, nu[0] - dnu / 2)
    image = ax.imshow(corr.values, cmap="RdBu_r", vmin=-1, vmax=1, extent=extent)
    ax.figure.colorbar(image, ax=ax, label=r"correlation of $\alpha$")
    ax.set_xlabel(r"$\nu$")
    ax.set_ylabel(r"$\nu$")
    ax.set_title(f"{int(result.nsim)} simulations", fontsize=9)
    return ax


def spectra_figure(spectra: xr.Dataset, label: str = "data"):
    """EE bandpowers D_l of the data and the simulations' mean ± 1σ (top) and the residual
    (data − mean)/σ (bottom) from :func:`ensemble.powerspec.ensemble_spectra` with D_l bins."""
    _, (top, bottom) = plt.subplots(2, 1, figsize=(6, 5.5), sharex=True, height_ratios=(2.2, 1))
    ell = spectra.l_eff.values
    mean, std = spectra.cl_mean.values, spectra.cl_std.values
    top.fill_between(ell, mean - std, mean + std, color="tab:blue", alpha=0.3, lw=0)
    top.plot(ell, mean, color="tab:blue", label=f"simulations: mean, 1$\\sigma$ ({spectra.sizes['sim']})")
    top.plot(ell, spectra.data_cl.values, "o", color="k", ms=3, label=label)
    units = spectra.attrs.get("units", "")
    top.set_ylabel(r"$D_\ell^{EE}$" + (f" [{units}$^2$]" if units and units != "dimensionless" else ""))
    top.set_title(f"MASTER, {spectra.attrs.get('apodization_fwhm_deg', 0):g}° apodized mask, "
                  f"$f_{{sky}}$ = {spectra.attrs['fsky_w2']:.3f}", fontsize=9)
    top.legend(fontsize=8)
    bottom.axhline(0, color="0.5", lw=0.8)
    bottom.plot(ell, spectra.residual.values, "o-", color="k", ms=3, lw=0.8)
    bottom.set_xlabel(r"$\ell$")
    bottom.set_ylabel(r"(data $-$ mean)/$\sigma$")
    return top


def sensitivity_figures(study: xr.Dataset) -> dict:
    """The toy-nSI figures: α per γ (one panel each), D of the noisy maps against the SI
    simulations' histograms, and the noisy maps' spectra. Returns ``{name: axes}``."""
    gammas = study.gamma.values
    ncol = 2
    nrow = int(np.ceil(len(gammas) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(10, 3.6 * nrow), squeeze=False)
    for ax, gamma in zip(axes.flat, gammas):
        alpha_figure(study.sel(gamma=gamma), ax=ax, label="nSI map + noise")
        name = "no noise" if np.isinf(gamma) else rf"$\gamma$ = {gamma:g}"
        ax.set_title(f"{name}: {ax.get_title()}", fontsize=9)
    for ax in axes.flat[len(gammas):]:
        ax.set_visible(False)
    d_ax = plt.subplots(figsize=(6, 4))[1]
    for k, gamma in enumerate(gammas):
        color = f"C{k}"
        name = "no noise" if np.isinf(gamma) else rf"$\gamma$ = {gamma:g}"
        d_ax.hist(study.D_sims.sel(gamma=gamma).values, bins=30, color=color, alpha=0.4)
        value, p = (float(study.D.sel(gamma=gamma, result=r)) for r in ("value", "p"))
        d_ax.axvline(value, color=color, ls="--", label=f"{name}: D = {value:.3f}, p = {p:.3g}")
    d_ax.set_xlabel(r"$\mathcal{D}$")
    d_ax.set_ylabel("SI simulations")
    d_ax.legend(fontsize=8)
    cl_ax = plt.subplots(figsize=(6, 4))[1]
    ell = np.arange(study.sizes["ell"])
    for k, gamma in enumerate(gammas):
        cl = study.cl.sel(gamma=gamma).values
        cl_ax.semilogy(ell[2:], (ell * (ell + 1) * cl / (2 * np.pi))[2:], color=f"C{k}",
                       label="no noise" if np.isinf(gamma) else rf"$\gamma$ = {gamma:g}")
    cl_ax.set_xlabel(r"$\ell$")
    cl_ax.set_ylabel(r"$\ell(\ell+1)C_\ell/2\pi$ (map units$^2$)")
    cl_ax.legend(fontsize=8)
    return {"sensitivity_alpha": axes.flat[0], "sensitivity_D": d_ax, "sensitivity_spectra": cl_ax}


def sky_figure(maps: dict, mask: np.ndarray | None = None, ncol: int = 2, unit: str = ""):
    """Mollweide views of RING maps ``{title: (npix,)}`` (masked pixels grey), ``ncol`` per row.
    Returns the axes of the first panel."""
    import healpy as hp

    nrow = int(np.ceil(len(maps) / ncol))
    fig = plt.figure(figsize=(5 * ncol, 3.5 * nrow))
    for k, (title, values) in enumerate(maps.items()):
        shown = np.where(mask, values, hp.UNSEEN) if mask is not None else values
        hp.mollview(shown, fig=fig.number, sub=(nrow, ncol, k + 1), title=title, unit=unit, cbar=True,
                    badcolor="lightgrey", notext=True)
    return fig.axes[0]


def save(ax, path: str | Path) -> Path:
    """Write the figure holding ``ax`` to ``path`` (PNG or PDF) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = ax.figure
    if all(a.get_subplotspec() is not None for a in fig.axes):  # not the healpy Mollweide views
        fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
