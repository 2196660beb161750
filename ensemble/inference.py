"""Inference against an ensemble (METHOD.md §6): limits, p-values, combined p-values, Beta fits.

Every reduction runs over the ``sim`` dim of a measurement Dataset (numpy- or dask-backed,
lazily: nothing is computed until asked) and compares it with the observed map's Dataset.

p-values
    α at each ν: probability of a simulation lower than the data; D: higher than the data.
    ``"add-one"`` (default): (k + 1)/(N + 1), k = #{sims at least as extreme, ties included};
    never 0. ``"exact"``: k/N with k = #{sims strictly more extreme} (the paper's wording).
Limits
    ``"index"`` (the paper's recipe): sort the N values; the median is the value at index
    N//2, the 68% limits the values round(0.34·N) indices below and above it.
    ``"quantile"``: numpy quantiles 0.16, 0.5, 0.84 (linear interpolation).
Combination over thresholds
    Fisher's method (scipy.stats.combine_pvalues) assumes independent thresholds. The
    calibrated combined p-value ranks the data's Fisher statistic among the simulations' own
    Fisher statistics, each simulation's per-threshold p-values computed against the other
    N − 1 simulations with the same estimator; it holds whatever the threshold correlations.
"""

from __future__ import annotations

import numpy as np
import scipy.stats
import xarray as xr

RESULT = ["value", "median", "low", "high", "p"]
ESTIMATORS = ("add-one", "exact")
LIMITS = ("index", "quantile")


def check_compatible(observed: xr.Dataset, sims: xr.Dataset) -> None:
    """Refuse to compare measurements with other thresholds, bin width, Nside or mask."""
    if observed.sizes.get("nu") != sims.sizes.get("nu") or not np.array_equal(observed.nu.values, sims.nu.values):
        raise ValueError(
            f"mismatched thresholds between data and simulations: data nu = {observed.nu.values.tolist()}, "
            f"simulations nu = {sims.nu.values.tolist()}"
        )
    for key in ("dnu", "nside", "mask_sha256", "d_weights", "lmax", "fwhm_arcmin"):
        a, b = observed.attrs.get(key), sims.attrs.get(key)
        if a is not None and b is not None and a != b:
            raise ValueError(f"mismatched {key} between data ({a!r}) and simulations ({b!r}): refusing to compare")


def _limits_index(values: np.ndarray) -> np.ndarray:
    """(median, low, high) by the index recipe along the last axis: ``(..., 3)``."""
    s = np.sort(values, axis=-1)
    n = s.shape[-1]
    mid, half = n // 2, int(round(0.34 * n))
    return np.stack([s[..., mid], s[..., max(mid - half, 0)], s[..., min(mid + half, n - 1)]], -1)


def _limits_quantile(values: np.ndarray) -> np.ndarray:
    return np.moveaxis(np.quantile(values, [0.5, 0.16, 0.84], axis=-1), 0, -1)


def _p_lower(observed: np.ndarray, sims: np.ndarray, estimator: str) -> np.ndarray:
    """p of a simulation below the data, along the last axis of ``sims``."""
    observed = observed[..., None]
    n = sims.shape[-1]
    if estimator == "add-one":
        return (np.sum(sims <= observed, axis=-1) + 1.0) / (n + 1.0)
    return np.sum(sims < observed, axis=-1) / n


def _reduce(observed: xr.DataArray, sims: xr.DataArray, *, tail: str, estimator: str, limits: str) -> xr.DataArray:
    """``(..., result)`` with value, median, low, high and p of one variable."""
    sign = 1.0 if tail == "lower" else -1.0

    def block(obs, sim):
        lims = (_limits_index if limits == "index" else _limits_quantile)(sim)
        p = _p_lower(sign * obs, sign * sim, estimator)
        return np.concatenate([obs[..., None], lims, p[..., None]], axis=-1)

    sims = sims.chunk({"sim": -1}) if sims.chunks is not None else sims
    out = xr.apply_ufunc(
        block, observed, sims, input_core_dims=[[], ["sim"]], output_core_dims=[["result"]],
        dask="parallelized", output_dtypes=[np.float64], dask_gufunc_kwargs={"output_sizes": {"result": 5}},
    )
    return out.assign_coords(result=RESULT)


def _loo_fisher(alpha_sims: np.ndarray, estimator: str) -> np.ndarray:
    """Fisher statistic −2 Σ ln p of every simulation against the others: ``(nsim,)``.

    alpha_sims: ``(nsim, nnu)``; p per threshold with the same estimator over N − 1 others."""
    n = alpha_sims.shape[0]
    if estimator == "add-one":
        at_most = scipy.stats.rankdata(alpha_sims, axis=0, method="max")  # includes itself
        p = at_most / n
    else:
        below = scipy.stats.rankdata(alpha_sims, axis=0, method="min") - 1
        p = below / (n - 1)
    with np.errstate(divide="ignore"):
        return -2.0 * np.log(p).sum(axis=1)


def combine_thresholds(
    observed: xr.DataArray, sims: xr.DataArray, p_observed: xr.DataArray, *, estimator: str = "add-one",
) -> xr.Dataset:
    """Fisher and calibrated combined p-values over the ``nu`` of the inputs (scalars).

    observed ``(nu)``, sims ``(sim, nu)``, p_observed ``(nu)``: computed eagerly (small)."""
    sims_np = np.asarray(sims.transpose("sim", "nu").values, dtype=np.float64)
    p_obs = np.asarray(p_observed.values, dtype=np.float64)
    fisher_obs = float(-2.0 * np.log(p_obs).sum()) if np.all(p_obs > 0) else np.inf
    fisher_p = float(scipy.stats.combine_pvalues(p_obs, method="fisher").pvalue)
    fisher_sims = _loo_fisher(sims_np, estimator)
    n = fisher_sims.size
    calibrated = (np.sum(fisher_sims >= fisher_obs) + 1.0) / (n + 1.0)
    k = sims_np.shape[1]
    sims_fisher_p = scipy.stats.chi2.sf(fisher_sims, 2 * k)
    ks = scipy.stats.kstest(sims_fisher_p, "uniform")
    return xr.Dataset(
        {
            "fisher_p": ((), fisher_p, {"long_name": "Fisher-combined p-value (assumes independent thresholds)"}),
            "calibrated_p": ((), calibrated, {
                "long_name": "combined p-value calibrated on the simulations' own Fisher statistics"}),
            "fisher_statistic": ((), fisher_obs),
            "fisher_ks": ((), float(ks.statistic), {
                "long_name": "KS distance from uniform of the simulations' own Fisher p-values",
                "ks_pvalue": float(ks.pvalue)}),
        },
        attrs={"nu_combined": sims.nu.values.tolist()},
    )


def threshold_correlation(sims: xr.DataArray) -> xr.DataArray:
    """Correlation matrix ``(nu, nu_)`` of a statistic between thresholds, over simulations."""
    values = np.asarray(sims.transpose("sim", "nu").values, dtype=np.float64)
    nu = sims.nu.values
    return xr.DataArray(np.atleast_2d(np.corrcoef(values, rowvar=False)), dims=("nu", "nu_"), coords={"nu": nu, "nu_": nu.copy()},
                        attrs={"long_name": "correlation between thresholds over the simulations"})


def beta_fit(sims: xr.DataArray) -> xr.Dataset:
    """Beta-distribution fit of α at each threshold (support [0, 1], maximum likelihood):
    parameters a, b and the Kolmogorov–Smirnov distance and p-value (optimistic: fitted)."""
    values = np.asarray(sims.transpose("nu", "sim").values, dtype=np.float64)
    rows = []
    for v in values:
        a, b, _, _ = scipy.stats.beta.fit(v, floc=0.0, fscale=1.0)
        ks = scipy.stats.kstest(v, "beta", args=(a, b))
        rows.append((a, b, ks.statistic, ks.pvalue))
    a, b, ks_d, ks_p = np.array(rows).T
    return xr.Dataset(
        {"beta_a": ("nu", a), "beta_b": ("nu", b), "beta_ks": ("nu", ks_d), "beta_ks_p": ("nu", ks_p)},
        coords={"nu": sims.nu.values},
    )


def infer(
    observed: xr.Dataset,
    sims: xr.Dataset,
    *,
    estimator: str = "add-one",
    limits: str = "index",
    nu_range: tuple[float, float] = (-2.0, 2.0),
    combine: bool = True,
    beta: bool = True,
) -> xr.Dataset:
    """The paper's numbers for one observed map against an ensemble.

    Returns ``alpha(nu, result)``, ``trace(nu, result)``, ``D(result)`` with result =
    [value, median, low, high, p]; if ``combine``, the combined α p-values over ``nu_range``
    (``alpha_fisher_p``, ``alpha_calibrated_p``), the threshold correlation matrix
    ``alpha_correlation(nu, nu_)`` and, if ``beta``, Beta fits per threshold. Scalar
    coordinates record the method choices. Lazy where the inputs are dask-backed unless
    ``combine``, which needs the (small) α table in memory.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"p-value estimator {estimator!r}: expected one of {ESTIMATORS}")
    if limits not in LIMITS:
        raise ValueError(f"limits {limits!r}: expected one of {LIMITS}")
    check_compatible(observed, sims)
    opts = {"estimator": estimator, "limits": limits}
    out = xr.Dataset(
        {
            "alpha": _reduce(observed.alpha, sims.alpha, tail="lower", **opts),
            "trace": _reduce(observed.trace, sims.trace, tail="lower", **opts),
            "D": _reduce(observed.D, sims.D, tail="upper", **opts),
        }
    )
    out = out.assign_coords(
        pvalue_estimator=estimator, limits_method=limits, nsim=sims.sizes["sim"],
        nu_min=float(nu_range[0]), nu_max=float(nu_range[1]),
    ).assign_attrs({**sims.attrs, "p_tail_alpha": "lower", "p_tail_D": "upper"})
    if not combine:
        return out
    sel = {"nu": slice(*nu_range)}
    parts = combine_thresholds(
        observed.alpha.sel(sel), sims.alpha.sel(sel), out.alpha.sel(result="p").sel(sel), estimator=estimator
    )
    out = out.merge(parts.rename({k: f"alpha_{k}" for k in parts.data_vars}))
    out["alpha_correlation"] = threshold_correlation(sims.alpha)
    if beta:
        out = out.merge(beta_fit(sims.alpha), join="left")
    return out
