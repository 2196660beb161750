"""The statistics against Gaussian-field theory (METHOD.md §4)."""

import numpy as np
import pytest

from ensemble import beams, theory

from .conftest import FWHM_ARCMIN, LMAX, white_spectrum


@pytest.mark.parametrize("sky", ["full", "cut"])
def test_contour_length_matches_gaussian_theory(si_measurements, sky):
    results, footprints = si_measurements
    ds = results[sky]
    s0, s1 = theory.spectral_moments(white_spectrum(LMAX), beams.gaussian_beam(FWHM_ARCMIN, LMAX))
    expected = theory.contour_length_binned(ds.nu.values, ds.nu.attrs["dnu"], s0, s1)
    ratio = ds.trace.mean("sim").values / footprints[sky].fsky / expected
    error = ds.trace.std("sim").values / np.sqrt(ds.sizes["sim"]) / footprints[sky].fsky / expected
    assert np.all(error < 0.0035), "the check would not resolve 1%"
    np.testing.assert_array_less(np.abs(ratio - 1), 0.01)


@pytest.mark.parametrize("sky", ["full", "cut"])
def test_mean_tensor_is_isotropic(si_measurements, sky):
    mean = si_measurements[0][sky].tensor.mean("sim")
    a, b, c = (mean.sel(component=k).values for k in "abc")
    np.testing.assert_array_less(np.abs(a / b - 1), 0.01)
    np.testing.assert_array_less(np.abs(c / (a + b)), 0.005)


def test_theory_detects_a_wrong_spectrum(si_measurements):
    """The contour-length check is sharp: a 2% error in σ1/σ0 fails it."""
    ds = si_measurements[0]["full"]
    s0, s1 = theory.spectral_moments(white_spectrum(LMAX), beams.gaussian_beam(FWHM_ARCMIN * 1.02, LMAX))
    expected = theory.contour_length_binned(ds.nu.values, ds.nu.attrs["dnu"], s0, s1)
    assert np.median(np.abs(ds.trace.mean("sim").values / expected - 1)) > 0.01


def test_binned_theory_integrates_the_gaussian():
    """V1_bin tends to V1 for narrow bins and sums to ∫ V1 dν over adjacent bins."""
    nu = np.linspace(-3, 3, 61)
    amplitude = np.sqrt(2.0 / 2) / 8
    narrow = theory.contour_length_binned(nu, 1e-4, 1.0, 2.0)
    np.testing.assert_allclose(narrow, amplitude * np.exp(-nu**2 / 2), rtol=1e-8)
    wide = theory.contour_length_binned(nu, 0.1, 1.0, 2.0)
    assert np.isclose(wide.sum() * 0.1, amplitude * np.sqrt(2 * np.pi), rtol=1e-2)
