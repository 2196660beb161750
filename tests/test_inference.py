"""Inference: hand counts, calibration on SI maps, power against a planted anisotropy, laziness."""

import warnings

import dask
import numpy as np
import pytest
import scipy.stats
import xarray as xr

from ensemble import beams, generators, inference, masks, query, statistics


def table(alpha, d, sims=True):
    alpha = np.asarray(alpha, float)
    dims = ("sim", "nu") if sims else ("nu",)
    ds = xr.Dataset({"alpha": (dims, alpha), "trace": (dims, alpha * 2), "D": (dims[:-1], np.asarray(d, float))},
                    coords={"nu": np.linspace(-1, 1, alpha.shape[-1])})
    return ds.assign_attrs(dnu=0.5, nside=16)


def test_index_limits_and_p_values_by_hand():
    sims = table(np.array([[5, 1, 4, 2, 3, 9, 7, 8, 6, 0]]).T * 0.1, [1.0, 1.3, 1.1, 1.1, 1.2, 1.0, 1.4, 1.1, 1.5, 1.05])
    obs = table([0.4], 1.1, sims=False)
    out = inference.infer(obs, sims, combine=False)
    # sorted 0..9; N = 10: median index 5, 0.34*10 -> 3 indices each side
    np.testing.assert_allclose(out.alpha.sel(result=["value", "median", "low", "high"]).values[0], [0.4, 0.5, 0.2, 0.8])
    # sims <= 0.4: {0, .1, .2, .3, .4} = 5 -> (5 + 1)/11
    assert float(out.alpha.sel(result="p")[0]) == pytest.approx(6 / 11)
    # D: sims >= 1.1 (ties included): 1.3, 1.1, 1.1, 1.2, 1.4, 1.1, 1.5 = 7 -> 8/11
    assert float(out.D.sel(result="p")) == pytest.approx(8 / 11)
    exact = inference.infer(obs, sims, estimator="exact", combine=False)
    assert float(exact.alpha.sel(result="p")[0]) == pytest.approx(4 / 10)  # strictly below
    assert float(exact.D.sel(result="p")) == pytest.approx(4 / 10)  # strictly above: 1.3, 1.2, 1.4, 1.5
    quant = inference.infer(obs, sims, limits="quantile", combine=False)
    np.testing.assert_allclose(quant.alpha.sel(result=["median", "low", "high"]).values[0],
                               np.quantile(np.arange(10) * 0.1, [0.5, 0.16, 0.84]))


def test_mismatched_thresholds_are_refused():
    sims = table(np.random.default_rng(0).random((5, 3)), np.ones(5))
    obs = table([0.5, 0.5, 0.5, 0.5], 1.0, sims=False)
    with pytest.raises(ValueError, match="mismatched thresholds"):
        inference.infer(obs, sims)
    obs = table([0.5, 0.5, 0.5], 1.0, sims=False).assign_attrs(dnu=0.25)
    with pytest.raises(ValueError, match="mismatched dnu"):
        inference.infer(obs, sims)


@pytest.fixture(scope="module")
def small_ensemble():
    """600 SI maps at Nside 32 (3° beam), 21 thresholds on a 78% cut."""
    nside, lmax = 32, 95
    gen = generators.GaussianSI(np.ones(lmax + 1), nside, root_seed=7, bl=beams.gaussian_beam(180.0, lmax))
    footprint = masks.Footprint(masks.galactic_cut(nside, 12.7))
    thresholds = statistics.Thresholds.uniform(-2, 2, 21)
    return statistics.measure(gen.draw_batch(range(600)), footprint, thresholds, directions_nside=None).compute()


def test_p_values_are_calibrated_for_si_observations(small_ensemble):
    """Each of 200 SI maps against the other 599 (exchangeable, so p must be uniform)."""
    p_nu, p_d, p_cal, p_fisher = [], [], [], []
    for r in range(200):
        obs = small_ensemble.isel(sim=r)
        sims = small_ensemble.drop_isel(sim=r)
        out = inference.infer(obs, sims, beta=False)
        p_nu.append(out.alpha.sel(result="p").values)
        p_d.append(float(out.D.sel(result="p")))
        p_cal.append(float(out.alpha_calibrated_p))
        p_fisher.append(float(out.alpha_fisher_p))
    p_nu = np.array(p_nu)
    per_threshold = [scipy.stats.kstest(p, "uniform").pvalue for p in p_nu.T]
    assert min(per_threshold) > 0.01 / len(per_threshold)  # Bonferroni over thresholds
    assert scipy.stats.kstest(p_d, "uniform").pvalue > 0.01
    assert scipy.stats.kstest(p_cal, "uniform").pvalue > 0.01
    # Fisher's p assumes independent thresholds; the calibrated one is closer to uniform, and the
    # deviation reported from the simulations alone matches the one seen over repetitions
    fisher_ks = scipy.stats.kstest(p_fisher, "uniform").statistic
    assert scipy.stats.kstest(p_cal, "uniform").statistic < fisher_ks
    assert abs(float(out.alpha_fisher_ks) - fisher_ks) < 0.1


def test_planted_anisotropy_is_significant(si_measurements, si_generator, galactic_footprint):
    sims = si_measurements[0]["cut"]
    planted = generators.PlantedAnisotropy(si_generator.model_cl, si_generator.nside, strength=0.3, root_seed=5)
    thresholds = statistics.Thresholds(tuple(sims.nu.values), sims.nu.attrs["dnu"])
    obs = statistics.measure(planted.draw(0), galactic_footprint, thresholds, directions_nside=None)
    out = inference.infer(obs, sims)
    assert float(out.alpha_fisher_p) < 0.01
    assert float(out.alpha_calibrated_p) < 0.01
    assert float(out.D.sel(result="p")) < 0.01


def test_beta_fit_recovers_parameters():
    rng = np.random.default_rng(3)
    values = rng.beta(175.0, 3.4, size=(4000, 2))
    fit = inference.beta_fit(xr.DataArray(values, dims=("sim", "nu"), coords={"nu": [0.0, 1.0]}))
    np.testing.assert_allclose(fit.beta_a, 175.0, rtol=0.1)
    np.testing.assert_allclose(fit.beta_b, 3.4, rtol=0.1)
    assert np.all(fit.beta_ks_p > 0.01)
    wrong = inference.beta_fit(xr.DataArray(rng.uniform(0.9, 1.0, (4000, 1)), dims=("sim", "nu"), coords={"nu": [0.0]}))
    assert float(wrong.beta_ks_p[0]) < 1e-3


def test_reduction_is_lazy(small_ensemble):
    def refuse(*args, **kwargs):
        raise AssertionError("computed at graph construction")

    sims = small_ensemble.chunk({"sim": 100})
    obs = small_ensemble.isel(sim=0)
    with dask.config.set(scheduler=refuse):
        out = inference.infer(obs, sims, combine=False)
    assert out.alpha.chunks is not None
    eager = inference.infer(obs, small_ensemble, combine=False)
    xr.testing.assert_identical(out.compute(), eager)


def test_a_range_of_thresholds_takes_its_ends_made_by_linspace():
    """np.linspace(-2, 2, 11) gives 1.2000000000000002 and -1.2: nu_range (-1.2, 1.2) combines
    all seven thresholds of [-1.2, 1.2], and so does the query --nu -1.2:1.2."""
    rng = np.random.default_rng(3)
    nu = np.linspace(-2, 2, 11)
    assert nu[8] != 1.2
    sims, obs = table(rng.uniform(0, 1, (20, 11)), rng.uniform(1, 2, 20)), table(rng.uniform(0, 1, 11), 1.5, sims=False)
    sims, obs = sims.assign_coords(nu=nu), obs.assign_coords(nu=nu)
    out = inference.infer(obs, sims, nu_range=(-1.2, 1.2), beta=False)
    expect = inference.combine_thresholds(obs.alpha.isel(nu=slice(2, 9)), sims.alpha.isel(nu=slice(2, 9)))
    assert float(out.alpha_fisher_p) == float(expect.fisher_p)
    assert query._select_nu(sims, "nu", query.parse_range("-1.2:1.2"), "-1.2:1.2").sizes["nu"] == 7


def test_one_simulation_is_inferred_without_a_beta_fit_or_warnings():
    """With N = 1 the p-values are 1/2 or 1, the combinations rank two members, and the Beta
    fit and the correlations are NaN (the likelihood has no maximum), with no warning."""
    sims, obs = table([[0.5, 0.6, 0.7]], [1.2]), table([0.4, 0.6, 0.8], 1.1, sims=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = inference.infer(obs, sims)
    np.testing.assert_array_equal(out.alpha.sel(result="p").values, [0.5, 1.0, 1.0])
    assert float(out.D.sel(result="p")) == 1.0 and float(out.alpha_calibrated_p) in (0.5, 1.0)
    assert np.isnan(out.beta_a).all() and np.isnan(out.alpha_correlation).all()


def test_combination_of_non_finite_values_is_refused():
    sims = xr.DataArray([[1.0, np.nan], [2.0, 3.0]], dims=("sim", "nu"), coords={"nu": [0.0, 1.0]}, name="alpha")
    sims = sims.assign_coords(sim=[7, 8])
    with pytest.raises(ValueError, match=r"alpha: cannot combine thresholds with non-finite values \(in sims \[7\]\)"):
        inference.combine_thresholds(sims.isel(sim=1, drop=True), sims)
    with pytest.raises(ValueError, match=r"non-finite values \(in the data, sims \[7\]\): empty threshold bins"):
        inference.combine_thresholds(sims.isel(sim=0, drop=True), sims)


def test_calibration_uses_the_statistic_tail():
    """The data and the simulations are ranked pooled, in the statistic's tail: for simulations
    1, 2, 3, 3 and the data 1.5 (at two identical thresholds) the add-one p-values of (data,
    sims) are 2/5, 1/5, 3/5, 1, 1 below and 4/5, 1, 3/5, 2/5, 2/5 above, so the data's Fisher
    statistic is the 2nd largest of the five below and the 4th above."""
    sims = xr.DataArray(np.repeat([[1.0], [2.0], [3.0], [3.0]], 2, axis=1), dims=("sim", "nu"),
                        coords={"nu": [0.0, 1.0]})
    observed = xr.full_like(sims.isel(sim=0, drop=True), 1.5)
    upper = inference.combine_thresholds(observed, sims, tail="upper")
    lower = inference.combine_thresholds(observed, sims, tail="lower")
    assert float(lower.fisher_statistic) == pytest.approx(-4 * np.log(0.4))
    assert float(upper.fisher_statistic) == pytest.approx(-4 * np.log(0.8))
    assert float(lower.calibrated_p) == pytest.approx(2 / 5) and float(upper.calibrated_p) == pytest.approx(4 / 5)


def test_a_two_sided_tail_finds_an_excess_and_a_deficit():
    """V0-V2 are two-sided: data beyond every one of 99 simulations, above or below, at 5
    thresholds has p = 2/100 at each, the smallest combined p, and the lowest local p; data at
    the simulations' middle has p = 1. Those of a lower tail miss the excess (p = 1)."""
    from ensemble import statistics

    assert all(statistics.STATISTICS[n].tail == "two-sided" for n in ("V0", "V1", "V2", "V1_local"))
    rng = np.random.default_rng(3)
    nu = np.linspace(-1, 1, 5)
    sims = xr.DataArray(rng.normal(size=(99, 5)), dims=("sim", "nu"), coords={"sim": np.arange(99), "nu": nu})
    for shift, p in ((8.0, 0.02), (-8.0, 0.02), (None, 1.0)):
        values = np.full(5, shift) if shift is not None else np.median(sims.values, axis=0)
        observed = xr.DataArray(values, dims="nu", coords={"nu": nu})
        reduced = inference._reduce(observed, sims, tail="two-sided", estimator="add-one", limits="index")
        np.testing.assert_allclose(reduced.sel(result="p"), p)
        combined = inference.combine_thresholds(observed, sims, tail="two-sided")
        assert (float(combined.calibrated_p) == 0.01) == (shift is not None)
    excess = xr.DataArray(np.full(5, 8.0), dims="nu", coords={"nu": nu})
    lower = inference._reduce(excess, sims, tail="lower", estimator="add-one", limits="index")
    assert (lower.sel(result="p") == 1.0).all()
    local_sims = sims.expand_dims(patch=[0, 1, 2]).transpose("sim", "patch", "nu").copy()
    local_observed = xr.concat([sims.isel(sim=0), excess, -excess], "patch").assign_coords(patch=[0, 1, 2])
    local = inference.local_inference(local_observed, local_sims, tail="two-sided", nu_range=(-1, 1))
    assert local.patch_p.values[1:].tolist() == [0.01, 0.01] and local.patch_p.values[0] > 0.01


@pytest.mark.parametrize("nsim, nnu", [(3, 5), (5, 9)])
def test_calibrated_p_is_valid_for_few_simulations(nsim, nnu):
    """Under the null (data and simulations drawn alike, correlated thresholds) the calibrated
    p is at most nominal at every level j/(N + 1), within 3 standard errors of 3000 trials (the
    data's add-one p against the simulations' leave-one-out p gave 0.610 at 0.5 for N = 3)."""
    rng = np.random.default_rng(8)
    nu = np.arange(nnu, dtype=float)
    p = []
    for _ in range(3000):
        x = rng.normal(size=(nsim + 1, nnu)) + 0.5 * rng.normal(size=(nsim + 1, 1))
        sims = xr.DataArray(x[1:], dims=("sim", "nu"), coords={"nu": nu})
        p.append(float(inference.combine_thresholds(xr.DataArray(x[0], dims="nu", coords={"nu": nu}), sims)
                       .calibrated_p))
    p = np.array(p)
    for j in range(1, nsim + 1):
        level = j / (nsim + 1)
        seen = np.mean(p <= level + 1e-12)
        assert seen <= level + 3 * np.sqrt(level * (1 - level) / p.size), (j, seen)


def test_combination_of_a_map_beyond_every_simulation_with_the_exact_estimator():
    """The exact k/N is 0 where the data lies beyond every simulation, so the combinations rank
    add-one p-values whatever the estimator: a map below all 40 simulations at every threshold
    gets the smallest calibrated p, 1/41 (−2 ln 0 = ∞ tied it with every simulation that is
    the lowest at some threshold, 0.41 in a hostile-user run), and no warning."""
    rng = np.random.default_rng(5)
    sims = table(rng.normal(0.5, 0.05, (40, 9)), rng.normal(1.1, 0.02, 40))
    obs = table(np.full(9, 0.1), 1.1, sims=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        exact = inference.infer(obs, sims, estimator="exact", beta=False, nu_range=(-1.0, 1.0))
    add_one = inference.infer(obs, sims, beta=False, nu_range=(-1.0, 1.0))
    assert np.all(exact.alpha.sel(result="p").values == 0.0)  # the reported p-values stay exact
    assert float(exact.alpha_calibrated_p) == pytest.approx(1 / 41)
    for name in ("alpha_calibrated_p", "alpha_fisher_p", "alpha_fisher_statistic", "alpha_fisher_ks"):
        assert float(exact[name]) == float(add_one[name]), name
