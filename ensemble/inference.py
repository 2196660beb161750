"""Inference against an ensemble (METHOD.md §6): limits, p-values, combined p-values, Beta fits.

Every statistic of :data:`ensemble.statistics.STATISTICS` with a p-value tail is reduced over
the ``sim`` dim of a measurement Dataset (numpy- or dask-backed, lazily: nothing is computed
until asked) and compared with the observed map's Dataset; those marked ``combine`` are also
combined over thresholds, the one marked ``beta`` fitted.

p-values
    By the statistic's tail: ``"lower"`` (α, tr W1 at each ν), probability of a simulation
    lower than the data; ``"upper"`` (D), higher than the data; ``"two-sided"`` (V0, V1, V2:
    a deficit or an excess), min(1, 2 min(lower, upper)).
    ``"add-one"`` (default): (k + 1)/(N + 1), k = #{sims at least as extreme, ties included};
    never 0. ``"exact"``: k/N with k = #{sims strictly more extreme} (the paper's wording).
Limits
    ``"index"`` (the paper's recipe): sort the N values; the median is the value at index
    N//2, the 68% limits the values round(0.34·N) indices below and above it.
    ``"quantile"``: numpy quantiles 0.16, 0.5, 0.84 (linear interpolation).
Combination over thresholds
    Fisher's method (scipy.stats.combine_pvalues) assumes independent thresholds. The
    calibrated combined p-value pools the data and the N simulations: every member's
    per-threshold p-values are its add-one ranks among the N + 1 (the data's are its add-one
    p-values), and the data's Fisher statistic is ranked among all N + 1 members' own; under
    the null the members are exchangeable, so it holds at any N and whatever the threshold
    correlations. Both combine add-one p-values, whatever the estimator of the reported ones:
    k/N is 0 for a map beyond every simulation at one threshold, and −2 ln 0 = ∞ would tie it
    with every other such map.
Local statistics (a ``patch`` dim)
    The same per patch, and a whole-sky p calibrated on the simulations' own smallest patch
    p (:func:`local_inference`).
"""

from __future__ import annotations

from typing import Callable

import numpy as np
import scipy.stats

from . import statistics
from .conventions import first_ids
from .xarrays import xr

RESULT = ["value", "median", "low", "high", "p"]
ESTIMATORS = ("add-one", "exact")
LIMITS = ("index", "quantile")


def check_compatible(observed: xr.Dataset, sims: xr.Dataset) -> None:
    """Refuse to compare measurements with other thresholds, bin width, Nside, mask, beam or
    sky field (T, E, B)."""
    if observed.sizes.get("nu") != sims.sizes.get("nu") or not np.array_equal(observed.nu.values, sims.nu.values):
        raise ValueError(
            f"mismatched thresholds between data and simulations: data nu = {observed.nu.values.tolist()}, "
            f"simulations nu = {sims.nu.values.tolist()}"
        )
    for key in ("dnu", "nside", "mask_sha256", "d_weights", "lmax", "fwhm_arcmin", "field"):
        a, b = observed.attrs.get(key), sims.attrs.get(key)
        if a is not None and b is not None and a != b:
            raise ValueError(f"mismatched {key} between data ({a!r}) and simulations ({b!r}): refusing to compare")


def _limits_index(values: np.ndarray) -> np.ndarray:
    """(median, low, high) by the index recipe along the last axis over the finite values
    (NaN sort last): ``(..., 3)``, NaN where none is finite."""
    s = np.sort(values, axis=-1)
    n = np.sum(np.isfinite(s), axis=-1, keepdims=True) if np.isnan(s[..., -1]).any() else s.shape[-1]
    mid, half = n // 2, np.round(0.34 * np.asarray(n)).astype(np.int64)
    index = np.stack(np.broadcast_arrays(mid, np.maximum(mid - half, 0), np.minimum(mid + half, n - 1)), -1)
    if np.ndim(n) == 0:
        return s[..., index.ravel()]
    out = np.take_along_axis(s, np.maximum(index[..., 0, :], 0), axis=-1)
    return np.where(n > 0, out, np.nan)


def _limits_quantile(values: np.ndarray) -> np.ndarray:
    quantile = np.nanquantile if np.isnan(values).any() else np.quantile
    return np.moveaxis(quantile(values, [0.5, 0.16, 0.84], axis=-1), 0, -1)


def _p_lower(observed: np.ndarray, sims: np.ndarray, estimator: str) -> np.ndarray:
    """p of a simulation below the data, along the last axis of ``sims``, among the finite
    simulations; NaN where the data is NaN."""
    n = np.sum(~np.isnan(sims), axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        if estimator == "add-one":
            p = (np.sum(sims <= observed[..., None], axis=-1) + 1.0) / (n + 1.0)
        else:
            p = np.sum(sims < observed[..., None], axis=-1) / n
    return np.where(np.isnan(observed), np.nan, p)


SIGN = {"lower": 1.0, "upper": -1.0}
"""The sign that makes a one-sided tail a lower one."""


def _in_tail(p_lower: Callable[[float], np.ndarray], tail: str) -> np.ndarray:
    """The p in ``tail`` from ``p_lower(sign)``, the p of a lower value among the values times
    ``sign``: one-sided, that of the tail's sign; two-sided, min(1, 2 min(lower, upper))."""
    if tail == "two-sided":
        return np.minimum(1.0, 2.0 * np.minimum(p_lower(1.0), p_lower(-1.0)))
    return p_lower(SIGN[tail])


def _p_tail(observed: np.ndarray, sims: np.ndarray, tail: str, estimator: str) -> np.ndarray:
    """p in the statistic's ``tail`` (:func:`_p_lower` of the signed values)."""
    return _in_tail(lambda sign: _p_lower(sign * observed, sign * sims, estimator), tail)


def _reduce(observed: xr.DataArray, sims: xr.DataArray, *, tail: str, estimator: str, limits: str) -> xr.DataArray:
    """``(..., result)`` with value, median, low, high and p of one variable."""

    def block(obs, sim):
        lims = (_limits_index if limits == "index" else _limits_quantile)(sim)
        p = _p_tail(obs, sim, tail, estimator)
        return np.concatenate([obs[..., None], lims, p[..., None]], axis=-1)

    sims = sims.chunk({"sim": -1}) if sims.chunks is not None else sims
    out = xr.apply_ufunc(
        block, observed, sims, input_core_dims=[[], ["sim"]], output_core_dims=[["result"]],
        dask="parallelized", output_dtypes=[np.float64], dask_gufunc_kwargs={"output_sizes": {"result": 5}},
    )
    return out.assign_coords(result=RESULT)


def _pooled_p(values: np.ndarray, tail: str) -> np.ndarray:
    """p in ``tail`` of every member of a pooled ensemble against the others, along axis 0 of
    ``values (n, ...)``: (#{others at least as extreme} + 1) / n, ties counted against it
    (two-sided: min(1, 2 min(lower, upper)))."""
    return _in_tail(lambda sign: scipy.stats.rankdata(sign * values, axis=0, method="max") / values.shape[0], tail)


def _patch_statistics(pooled: np.ndarray, finite: np.ndarray, tail: str) -> np.ndarray:
    """The statistic ``(n, npatch)`` of every member of a pooled ensemble in every patch
    (larger: more extreme), from ``pooled (n, npatch[, nnu])`` and ``finite (npatch[, nnu])``,
    where every member is finite: the value signed by its one-sided ``tail`` (two-sided: minus
    its p), or the Fisher statistic of the finite thresholds (each threshold's p the rank of the
    value in ``tail``)."""
    if pooled.ndim == 2:
        return -_pooled_p(pooled, tail) if tail == "two-sided" else -SIGN[tail] * pooled
    p = _pooled_p(np.where(finite, pooled, 0.0), tail)
    return -2.0 * np.where(finite, np.log(p), 0.0).sum(axis=-1)


def local_inference(observed: xr.DataArray, sims: xr.DataArray, *, tail: str = "lower",
                    nu_range: tuple[float, float] = (-2.0, 2.0)) -> xr.Dataset:
    """p-values per patch and the calibrated whole-sky p of a local statistic.

    observed ``(patch[, nu])``, sims ``(sim, patch[, nu])``. The data and the N simulations are
    pooled and treated alike, so that under the null the data's numbers are distributed as any
    simulation's. In every patch a statistic ranks the members: with ``nu``, the Fisher
    statistic over the thresholds of ``nu_range`` finite for every member (each threshold's p
    the rank of the value), else the value. A patch's p is the rank of the data's statistic
    ((k + 1)/(N + 1), k simulations at least as extreme). The whole-sky ("anywhere on the
    sky") p ranks the data's smallest nominal patch p, Φ(−z) of the statistic standardised over
    the members (which, unlike a rank, does not saturate at 1/(N + 1)), among every member's
    smallest: the look-elsewhere effect is calibrated by the ensemble. Returns
    ``patch_p(patch)``, ``global_p``, ``global_patch`` (the patch of the smallest nominal p)
    and, with ``nu``, ``patch_thresholds(patch)`` (thresholds combined).
    """
    if "nu" in observed.dims:
        window = statistics.nu_window(*nu_range)
        observed, sims = observed.sel(nu=window), sims.sel(nu=window)
    pooled = np.concatenate([np.asarray(observed.transpose("patch", ...).values, np.float64)[None],
                             np.asarray(sims.transpose("sim", "patch", ...).values, np.float64)])
    finite = np.isfinite(pooled).all(axis=0)
    used = finite.any(axis=-1) if finite.ndim == 2 else finite
    if not used.any():
        raise ValueError(f"{observed.name}: no patch has a finite value in the data and every simulation (patches "
                         "of too few pixels for every threshold bin: measure with larger patches, a lower "
                         "patches.nside or a larger radius_deg, into another group)")
    n = pooled.shape[0]
    stat = _patch_statistics(pooled, finite, tail)
    patch_p = np.where(used, np.sum(stat >= stat[0], axis=0) / n, np.nan)
    spread = stat.std(axis=0)
    z = np.where(used & (spread > 0), (stat - stat.mean(axis=0)) / np.where(spread > 0, spread, 1.0), -np.inf)
    largest = z.max(axis=1)
    global_p = np.sum(largest >= largest[0]) / n
    out = xr.Dataset(
        {"patch_p": ("patch", patch_p, {"long_name": "p of each patch against the simulations (thresholds combined)"}),
         "global_p": ((), global_p, {"long_name": "whole-sky p: the smallest nominal patch p, calibrated on the "
                                                  "simulations' own smallest"}),
         "global_patch": ((), observed.patch.values[int(np.argmax(z[0]))],
                          {"long_name": "the patch of the smallest nominal p"})},
        coords={"patch": observed.patch.values},
    )
    if finite.ndim == 2:
        out["patch_thresholds"] = ("patch", finite.sum(axis=-1), {"long_name": "thresholds combined"})
    return out


def combine_thresholds(observed: xr.DataArray, sims: xr.DataArray, *, tail: str = "lower") -> xr.Dataset:
    """Fisher and calibrated combined p-values over the ``nu`` of the inputs (scalars).

    observed ``(nu)``, sims ``(sim, nu)``: computed eagerly (small). The data and the N
    simulations are pooled and treated alike: each member's p per threshold is its add-one
    rank among the N + 1 ((#{others at least as extreme} + 1)/(N + 1), the data's add-one
    p-value), its Fisher statistic −2 Σ ln p, and the calibrated p the rank of the data's
    Fisher statistic among all N + 1 (valid at any N and any correlation between thresholds:
    under the null the members are exchangeable)."""
    pooled = np.concatenate([np.asarray(observed.transpose("nu").values, np.float64)[None],
                             np.asarray(sims.transpose("sim", "nu").values, np.float64)])
    bad = ~np.isfinite(pooled).all(axis=1)
    if bad.any():
        which = ", ".join(filter(None, ("the data" if bad[0] else "", f"sims {first_ids(sims.sim.values[bad[1:]])}"
                                        if bad[1:].any() else "")))
        raise ValueError(f"{sims.name}: cannot combine thresholds with non-finite values (in {which}): empty "
                         "threshold bins? narrow the nu range (infer.nu_range)")
    p = _pooled_p(pooled, tail)
    fisher = -2.0 * np.log(p).sum(axis=1)
    fisher_p = float(scipy.stats.combine_pvalues(p[0], method="fisher").pvalue)
    calibrated = np.sum(fisher >= fisher[0]) / fisher.size
    sims_fisher_p = scipy.stats.chi2.sf(fisher[1:], 2 * pooled.shape[1])
    ks = scipy.stats.kstest(sims_fisher_p, "uniform")
    return xr.Dataset(
        {
            "fisher_p": ((), fisher_p, {"long_name": "Fisher-combined p-value (assumes independent thresholds)"}),
            "calibrated_p": ((), calibrated, {
                "long_name": "rank of the Fisher statistic among the data's and the simulations' own"}),
            "fisher_statistic": ((), float(fisher[0])),
            "fisher_ks": ((), float(ks.statistic), {
                "long_name": "KS distance from uniform of the simulations' own Fisher p-values",
                "ks_pvalue": float(ks.pvalue)}),
        },
        attrs={"nu_combined": sims.nu.values.tolist()},
    )


def threshold_correlation(sims: xr.DataArray) -> xr.DataArray:
    """Correlation matrix ``(nu, nu_)`` of a statistic between thresholds, over simulations
    (NaN for one simulation)."""
    values = np.asarray(sims.transpose("sim", "nu").values, dtype=np.float64)
    nu = sims.nu.values
    matrix = np.corrcoef(values, rowvar=False) if values.shape[0] > 1 else np.full((nu.size, nu.size), np.nan)
    return xr.DataArray(np.atleast_2d(matrix), dims=("nu", "nu_"), coords={"nu": nu, "nu_": nu.copy()},
                        attrs={"long_name": "correlation between thresholds over the simulations"})


BETA_MIN_SIMS = 5
"""Fewer simulations than this get no Beta fit (NaN parameters): the likelihood has no
usable maximum for one or two values."""


def beta_parameters(values: np.ndarray) -> tuple[float, float]:
    """Maximum-likelihood Beta (a, b) on [0, 1] of ``values (n,)``; NaN for fewer than
    :data:`BETA_MIN_SIMS` values, values outside (0, 1) or all equal."""
    values = np.asarray(values, dtype=np.float64)
    if values.size < BETA_MIN_SIMS or not np.all((values > 0) & (values < 1)) or np.ptp(values) == 0:
        return np.nan, np.nan
    a, b, _, _ = scipy.stats.beta.fit(values, floc=0.0, fscale=1.0)
    return a, b


def beta_fit(sims: xr.DataArray) -> xr.Dataset:
    """Beta-distribution fit of α at each threshold (support [0, 1], maximum likelihood):
    parameters a, b and the Kolmogorov–Smirnov distance and p-value (optimistic: fitted); NaN
    where :func:`beta_parameters` gives none."""
    values = np.asarray(sims.transpose("nu", "sim").values, dtype=np.float64)
    rows = []
    for v in values:
        a, b = beta_parameters(v)
        ks = scipy.stats.kstest(v, "beta", args=(a, b)) if np.isfinite(a) else None
        rows.append((a, b, ks.statistic if ks else np.nan, ks.pvalue if ks else np.nan))
    a, b, ks_d, ks_p = np.array(rows).T
    return xr.Dataset(
        {"beta_a": ("nu", a), "beta_b": ("nu", b), "beta_ks": ("nu", ks_d), "beta_ks_p": ("nu", ks_p)},
        coords={"nu": sims.nu.values},
    )


def require_complete(sims: xr.Dataset) -> None:
    """ValueError unless every simulation of ``sims`` is measured (its ``complete`` flags, if any)."""
    if "complete" not in sims.data_vars:
        return
    done = np.asarray(sims.complete.values, dtype=bool)
    if not done.all():
        ids = sims.sim.values[~done]
        raise ValueError(f"{ids.size} of {done.size} simulations are not measured yet (ids {first_ids(ids)}); "
                         "rerun `ensemble measure` with the same config to complete them")


def _inferred(observed: xr.Dataset, sims: xr.Dataset) -> list:
    """The statistics with a p-value tail held by both Datasets; ValueError for one held by only one."""
    stats = []
    for stat in statistics.inferred():
        held = [stat.name in ds.data_vars for ds in (observed, sims)]
        if held == [True, True]:
            stats.append(stat)
        elif any(held):
            where = "simulations" if held[1] else "observed map"
            raise ValueError(f"{stat.name!r} is measured for the {where} only: measure both alike")
    if not stats:
        raise ValueError(f"no statistic to infer: the measurements hold none of "
                         f"{[s.name for s in statistics.inferred()]}")
    return stats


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

    observed, sims: measurements (:func:`ensemble.statistics.measure`, or the ``observed`` and
    ``sims`` parts of a result store, opened lazily: only the statistics inferred are read, and
    every simulation must be ``complete``). Returns, for every statistic with a p-value tail,
    ``<name>(..., result)`` with result = [value, median, low, high, p] (``alpha(nu, result)``,
    ``trace(nu, result)``, ``D(result)``); if ``combine``, for those marked ``combine`` the
    combined p-values over ``nu_range`` (``alpha_fisher_p``, ``alpha_calibrated_p``,
    ``alpha_fisher_statistic``, ``alpha_fisher_ks``), the threshold correlation matrix
    ``alpha_correlation(nu, nu_)`` and, if ``beta``, the Beta fits per threshold (``beta_a``,
    ``beta_b``, ``beta_ks``, ``beta_ks_p``); for local statistics (dim ``patch``), the p per
    patch and the whole-sky p (:func:`local_inference`: ``alpha_local_patch_p(patch)``,
    ``alpha_local_global_p``, ``alpha_local_global_patch``, …). Scalar coordinates record the method choices.
    Lazy where the inputs are dask-backed (but for the flags ``complete``, read at once) unless
    ``combine``, which loads the (small) tables.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"p-value estimator {estimator!r}: expected one of {ESTIMATORS}")
    if limits not in LIMITS:
        raise ValueError(f"limits {limits!r}: expected one of {LIMITS}")
    check_compatible(observed, sims)
    require_complete(sims)
    stats = _inferred(observed, sims)
    names = [s.name for s in stats]
    observed, sims = observed[names], sims[names]
    if combine:
        observed, sims = observed.compute(), sims.compute()
    opts = {"estimator": estimator, "limits": limits}
    out = xr.Dataset({s.name: _reduce(observed[s.name], sims[s.name], tail=s.tail, **opts) for s in stats})
    out = out.assign_coords(
        pvalue_estimator=estimator, limits_method=limits, nsim=sims.sizes["sim"],
        nu_min=float(nu_range[0]), nu_max=float(nu_range[1]),
    ).assign_attrs({**sims.attrs, **{f"p_tail_{s.name}": s.tail for s in stats}})
    if not combine:
        return out
    sel = {"nu": statistics.nu_window(*nu_range)}
    for stat in (s for s in stats if s.combine):  # of add-one p-values (module doc)
        parts = combine_thresholds(observed[stat.name].sel(sel), sims[stat.name].sel(sel), tail=stat.tail)
        out = out.merge(parts.rename({k: f"{stat.name}_{k}" for k in parts.data_vars}))
        out[f"{stat.name}_correlation"] = threshold_correlation(sims[stat.name])
    for stat in (s for s in stats if s.beta and beta):
        out = out.merge(beta_fit(sims[stat.name]), join="left")
    for stat in (s for s in stats if "patch" in s.dims):
        parts = local_inference(observed[stat.name], sims[stat.name], tail=stat.tail, nu_range=nu_range)
        out = out.merge(parts.rename({k: f"{stat.name}_{k}" for k in parts.data_vars}))
    return out
