"""Published values (METHOD.md §3, §5): SI Planck 2018 ΛCDM E maps at Nside 128, 1° FWHM."""

import numpy as np
import pytest

from ensemble import beams, generators, inference, masks, spectra, statistics

NSIDE, LMAX, NSIM = 128, 383, 300


@pytest.fixture(scope="module")
def lcdm_maps():
    cl = spectra.planck2018_lcdm("EE", LMAX)
    gen = generators.GaussianSI(cl, NSIDE, root_seed=314, bl=beams.gaussian_beam(60.0, LMAX, spin=2))
    return gen.draw_batch(range(NSIM), dtype=np.float32)


@pytest.mark.slow
@pytest.mark.parametrize("dnu,expected", [(0.05, 0.971), (0.1, 0.978), (0.2, 0.983), (0.4, 0.987)])
def test_median_alpha_at_zero_threshold(lcdm_maps, dnu, expected):
    ds = statistics.measure(lcdm_maps, masks.Footprint.full_sky(NSIDE), statistics.Thresholds((0.0,), dnu),
                            directions_nside=None)
    median = float(np.median(ds.alpha.values))
    error = 1.2533 * float(ds.alpha.std()) / np.sqrt(NSIM)
    assert abs(median - expected) < max(0.004, 3 * error)


@pytest.mark.slow
def test_median_d_full_sky_and_weighted_cut(lcdm_maps):
    thresholds = statistics.Thresholds((0.0,), 0.2)
    full = statistics.measure(lcdm_maps, masks.Footprint.full_sky(NSIDE), thresholds, directions_nside=None)
    cut = statistics.measure(lcdm_maps, masks.Footprint(masks.galactic_cut(NSIDE, 12.7)), thresholds,
                             directions_nside=None)
    assert float(np.median(full.D)) == pytest.approx(1.02, abs=0.01)
    assert float(np.median(cut.D)) == pytest.approx(1.02, abs=0.015)


@pytest.mark.slow
def test_alpha_at_zero_threshold_follows_the_published_beta(lcdm_maps):
    """METHOD.md §6: α(0) over SI maps is Beta-distributed, a ≈ 170–180, b ≈ 3.3–3.5 (10000 maps).
    With 300 maps the fit scatters by about ±20 in a and ±0.25 in b; b/(a + b) tracks 1 − ⟨α⟩."""
    ds = statistics.measure(lcdm_maps, masks.Footprint.full_sky(NSIDE), statistics.Thresholds((0.0,), 0.2),
                            directions_nside=None)
    fit = inference.beta_fit(ds.alpha).isel(nu=0)
    assert float(fit.beta_ks_p) > 0.01
    assert 140 < float(fit.beta_a) < 240 and 2.7 < float(fit.beta_b) < 4.3
