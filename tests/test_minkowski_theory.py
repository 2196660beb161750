"""Ensemble means of V0, V1, V2 over SI Gaussian maps (Nside 128, 1°) against the Gaussian
predictions of METHOD.md §10, on the full sky and a 78% cut."""

import numpy as np
import pytest
import xarray as xr

from ensemble import beams, generators, masks, statistics, theory

from .conftest import FWHM_ARCMIN, LMAX, NSIDE, white_spectrum

NSIM = 100


@pytest.fixture(scope="module")
def functionals(galactic_footprint):
    """V0, V1, V2 of 100 SI maps with second derivatives, on the full sky and the 78% cut (21 bins)."""
    bl = beams.gaussian_beam(FWHM_ARCMIN, LMAX)
    gen = generators.GaussianSI(white_spectrum(LMAX), NSIDE, root_seed=77, bl=bl, second_derivatives=True)
    thresholds = statistics.Thresholds.uniform(-2, 2, 21)
    footprints = {"full": masks.Footprint.full_sky(NSIDE), "cut": galactic_footprint}
    parts = {name: [] for name in footprints}
    for start in range(0, NSIM, 20):
        ids = np.arange(start, start + 20)
        maps = xr.DataArray(gen.draw_batch(ids, dtype=np.float32), dims=("sim", "field", "cell_ids"),
                            coords={"sim": ids})
        for name, footprint in footprints.items():
            parts[name].append(statistics.measure(maps, footprint, thresholds, directions_nside=None,
                                                  statistics=("V0", "V1", "V2")))
    return {name: xr.concat(p, "sim") for name, p in parts.items()}, theory.spectral_moments(white_spectrum(LMAX), bl)


def expected(ds, moments):
    nu, dnu = ds.nu.values, ds.nu.attrs["dnu"]
    return {"V0": theory.area_fraction(nu), "V1": theory.contour_length_binned(nu, dnu, *moments),
            "V2": theory.curvature_binned(nu, dnu, *moments)}


@pytest.mark.slow
@pytest.mark.parametrize("sky", ["full", "cut"])
def test_v0_and_v1_match_gaussian_theory_to_1_percent(functionals, sky):
    results, moments = functionals
    ds, theory_values = results[sky], expected(results[sky], moments)
    for name in ("V0", "V1"):
        mean = ds[name].mean("sim").values
        error = ds[name].std("sim").values / np.sqrt(ds.sizes["sim"]) / theory_values[name]
        assert np.all(error < 0.0035), f"{name}: the check would not resolve 1%"
        np.testing.assert_array_less(np.abs(mean / theory_values[name] - 1), 0.01, err_msg=name)


@pytest.mark.slow
@pytest.mark.parametrize("sky", ["full", "cut"])
def test_v2_matches_gaussian_theory_to_2_percent_of_its_peak(functionals, sky):
    results, moments = functionals
    ds = results[sky]
    prediction = expected(ds, moments)["V2"]
    peak = np.abs(prediction).max()
    error = ds.V2.std("sim").values / np.sqrt(ds.sizes["sim"])
    assert np.all(error < 0.007 * peak), "the check would not resolve 2%"
    np.testing.assert_array_less(np.abs(ds.V2.mean("sim").values - prediction), 0.02 * peak)
    assert prediction[ds.nu.values > 0.5].min() > 0  # the sign: V2 > 0 above the mean


@pytest.mark.slow
def test_theory_detects_a_wrong_curvature_amplitude(functionals):
    """The V2 check is sharp: a 5% error in σ1²/σ0² fails it."""
    results, (s0, s1) = functionals
    ds = results["full"]
    wrong = theory.curvature_binned(ds.nu.values, ds.nu.attrs["dnu"], s0, 1.05 * s1)
    assert np.abs(ds.V2.mean("sim").values - wrong).max() > 0.02 * np.abs(wrong).max()


def test_binned_curvature_integrates_the_gaussian():
    nu = np.linspace(-3, 3, 61)
    narrow = theory.curvature_binned(nu, 1e-4, 1.0, 2.0)
    np.testing.assert_allclose(narrow, nu * np.exp(-nu**2 / 2) / (2 * np.pi) ** 1.5, rtol=1e-7, atol=1e-12)
    assert theory.area_fraction(np.array([0.0]))[0] == 0.5
