"""MASTER spectra and the pixel signal-to-noise γ, against theory and independent computations."""

from fractions import Fraction
from math import factorial

import dask
import dask.array as da
import healpy
import numpy as np
import pytest
import xarray as xr

from ensemble import beams, generators, masks, powerspec, sphere
from ensemble.noise import WhiteNoise
from ensemble.pixwin import pixel_window

NSIDE = 64
LMAX = 3 * NSIDE - 1
NSIM = 100
BEAM = beams.gaussian_beam(60.0, LMAX)


def white_spectrum(lmax):
    cl = np.ones(lmax + 1)
    cl[:2] = 0.0
    return cl


@pytest.fixture(scope="module")
def weight():
    return powerspec.apodize(masks.galactic_cut(NSIDE, 12.7), fwhm_deg=5.0)


@pytest.fixture(scope="module")
def toy_maps():
    """100 SI maps of the toy spectrum × 1° beam × Nside-64 pixel window, and their alms."""
    gen = generators.GaussianSI(generators.toy_spectrum(LMAX), NSIDE, root_seed=11, bl=BEAM * pixel_window(NSIDE))
    alms = np.stack([gen.alm(i) for i in range(NSIM)])
    return np.stack([sphere.synthesis(a, NSIDE) for a in alms]), alms


def test_apodized_weight_and_sky_fractions(weight):
    binary = masks.galactic_cut(NSIDE, 12.7)
    fsky = powerspec.sky_fractions(weight)
    assert 0.0 <= weight.min() and weight.max() <= 1.0
    # smoothing keeps the mean; the taper lowers mean(w²) below it
    assert fsky["fsky_w"] == pytest.approx(binary.mean(), abs=1e-4)
    assert 0.70 < fsky["fsky_w2"] < fsky["fsky_w"] - 0.01
    # far from the cut edge (> 3 FWHM) the weight is the binary mask
    b = np.degrees(np.arcsin(sphere.pixel_vectors(NSIDE)[:, 2]))
    assert np.allclose(weight[np.abs(b) > 12.7 + 15], 1.0, atol=1e-3)
    assert np.allclose(weight[np.abs(b) < 12.7 - 15], 0.0, atol=1e-6)


def test_full_sky_identity(toy_maps):
    maps, alms = toy_maps
    est = powerspec.Master(np.ones(maps.shape[-1]))
    assert np.abs(est.coupling - np.eye(LMAX + 1)).max() < 1e-10
    pcl = est.pseudo(maps[:3])
    assert np.allclose(pcl, powerspec.pseudo_cl(maps[:3]), rtol=1e-12, atol=0)
    reference = np.stack([healpy.anafast(m, lmax=LMAX, iter=3) for m in maps[:3]])
    assert np.allclose(pcl, reference, rtol=1e-8, atol=0)
    # against the spectrum of the alms themselves, where the HEALPix quadrature is accurate
    # (measured: 7e-5 for l < Nside, 5e-4 for l < 100, 1% for l < 2·Nside)
    exact = powerspec.alm_spectrum(alms[:3])
    assert np.allclose(pcl[:, 2:100], exact[:, 2:100], rtol=1e-3, atol=0)


def _wigner_000_squared(l1, l2, l3):
    """(l1 l2 l3; 0 0 0)² in exact arithmetic (Racah's closed form)."""
    big = l1 + l2 + l3
    if big % 2 or l3 < abs(l1 - l2) or l3 > l1 + l2:
        return Fraction(0)
    g = big // 2
    root = Fraction(factorial(big - 2 * l1) * factorial(big - 2 * l2) * factorial(big - 2 * l3), factorial(big + 1))
    ratio = Fraction(factorial(g), factorial(g - l1) * factorial(g - l2) * factorial(g - l3))
    return root * ratio**2


def test_coupling_matches_direct_wigner_sum():
    lmax = 20
    wl = np.random.default_rng(3).uniform(0.1, 2.0, 2 * lmax + 1)
    direct = np.zeros((lmax + 1, lmax + 1))
    for l1 in range(lmax + 1):
        for l2 in range(lmax + 1):
            s = sum((2 * l3 + 1) * wl[l3] * float(_wigner_000_squared(l1, l2, l3))
                    for l3 in range(abs(l1 - l2), l1 + l2 + 1))
            direct[l1, l2] = (2 * l2 + 1) / (4 * np.pi) * s
    assert np.abs(powerspec.coupling_matrix(wl, lmax) - direct).max() < 1e-10 * np.abs(direct).max()


def test_master_recovers_input_spectrum(toy_maps, weight):
    """Mean over 100 sims of the binned MASTER estimate equals the input within 3σ of the mean.

    Above ~2.2·Nside the HEALPix quadrature (map2alm, niter 3) loses power even on the full
    sky; there the estimate is only checked to the size of that known bias."""
    maps, _ = toy_maps
    bins = powerspec.Bins.uniform(2, LMAX, 8)
    est = powerspec.Master(weight, bins=bins, bl=BEAM, pl=pixel_window(NSIDE))
    chat = est(maps)
    truth = bins.bin(generators.toy_spectrum(LMAX))
    z = (chat.mean(0) - truth) / (chat.std(0, ddof=1) / np.sqrt(NSIM))
    lmin, lmax = np.array(bins.lmin), np.array(bins.lmax)
    accurate = (lmin >= 10) & (lmax <= 2 * NSIDE + 8)
    assert np.all(np.abs(z[accurate]) < 3.0), z[accurate]
    # the uncorrected pseudo-spectrum is off by f_sky and the beam: the test can fail
    naive = bins.bin(est.pseudo(maps).mean(0))
    assert np.all(np.abs(naive - truth)[accurate] / truth[accurate] > 0.2)
    high = lmin > 2 * NSIDE + 8
    assert np.all(np.abs(chat.mean(0)[high] / truth[high] - 1) < 0.08)


def test_ensemble_spectra_labels_and_residual(toy_maps):
    maps, _ = toy_maps
    bins = powerspec.Bins.uniform(10, 120, 10)
    cells = xr.DataArray(maps[:20], dims=("sim", "cell_ids"))
    ds = powerspec.ensemble_spectra(cells, masks.galactic_cut(NSIDE, 12.7), bins=bins,
                                    bl=BEAM * pixel_window(NSIDE), data=maps[20])
    assert ds.cl.dims == ("sim", "band") and ds.residual.dims == ("band",)
    assert np.array_equal(ds.l_min, bins.lmin) and np.all((ds.l_eff > ds.l_min) & (ds.l_eff < ds.l_max))
    # an independent SI map is consistent with the ensemble; a map with 1.5x the power is not
    assert np.abs(ds.residual).max() < 4.0
    loud = powerspec.ensemble_spectra(cells, masks.galactic_cut(NSIDE, 12.7), bins=bins,
                                      bl=BEAM * pixel_window(NSIDE), data=np.sqrt(1.5) * maps[20])
    assert loud.residual.mean() > 3.0
    assert ds.attrs["fsky"] == ds.attrs["fsky_w2"]


def _boom(block):
    raise AssertionError("a map block was computed while building the graph")


def test_ensemble_spectra_is_lazy(toy_maps, weight):
    maps, _ = toy_maps
    exploding = da.zeros((8, maps.shape[-1]), chunks=(4, -1)).map_blocks(_boom, dtype=np.float64)
    calls = []

    def counting_scheduler(dsk, keys, **kwargs):
        calls.append(len(dsk))
        return dask.get(dsk, keys, **kwargs)

    with dask.config.set(scheduler=counting_scheduler):
        ds = powerspec.ensemble_spectra(xr.DataArray(exploding, dims=("sim", "cell_ids")), weight, lmax=64)
    assert calls == [] and ds.cl.chunks is not None
    with pytest.raises(AssertionError, match="block was computed"):
        ds.cl_mean.compute(scheduler="sync")
    lazy = powerspec.ensemble_spectra(xr.DataArray(da.from_array(maps[:8], chunks=(3, -1)), dims=("sim", "cell_ids")),
                                      weight, lmax=64)
    eager = powerspec.ensemble_spectra(maps[:8], weight, lmax=64)
    xr.testing.assert_allclose(lazy.compute(), eager, rtol=1e-12)


@pytest.fixture(scope="module")
def cmb_and_noise():
    """40 white-spectrum × 1° CMB maps and 80 white-noise maps (1°), the noise scaled so that
    γ = 1.04: the CMB rms from its spectrum, the noise rms from 40 further noise sims (the
    noise generator's quadrature makes its rms 0.6% above ``smoothed_rms`` at Nside 64)."""
    cmb = generators.GaussianSI(white_spectrum(LMAX), NSIDE, root_seed=5, bl=BEAM)
    noise = WhiteNoise(NSIDE, rms_uK=1.0, fwhm_arcmin=60.0, root_seed=5)
    ell = np.arange(LMAX + 1)
    sigma_cmb = np.sqrt(np.sum((2 * ell + 1) / (4 * np.pi) * cmb.model_cl))
    noise_maps = np.stack([sphere.synthesis(noise.alm(i), NSIDE) for i in range(120)])
    sigma_noise = np.sqrt(np.mean(noise_maps[80:] ** 2))
    cmb_maps = np.stack([sphere.synthesis(cmb.alm(i), NSIDE) for i in range(40)])
    return cmb_maps, sigma_cmb / (1.04 * sigma_noise) * noise_maps[:80]


def test_signal_to_noise_recovers_planted_ratio(cmb_and_noise):
    cmb, noise = cmb_and_noise
    mask = masks.galactic_cut(NSIDE, 12.7)
    gamma = powerspec.signal_to_noise(cmb, noise[:40], mask)
    assert gamma.gamma.dims == ("sim",)
    assert float(gamma.gamma_median) == pytest.approx(1.04, rel=0.01)
    # a single CMB map against the noise ensemble broadcasts along sim
    assert powerspec.signal_to_noise(cmb[0], noise[:40], mask).gamma.sizes["sim"] == 40


def test_signal_to_noise_from_sum_and_half_missions(cmb_and_noise):
    cmb, noise = cmb_and_noise
    mask = masks.galactic_cut(NSIDE, 12.7)
    n1, n2 = np.sqrt(2) * noise[:40], np.sqrt(2) * noise[40:]
    hm1, hm2 = cmb + n1, cmb + n2
    estimate = powerspec.noise_from_halves(hm1, hm2)
    assert np.allclose(estimate, (n1 - n2) / 2, atol=1e-12)
    gamma = powerspec.signal_to_noise_of_sum((hm1 + hm2) / 2, estimate, mask)
    assert float(gamma.gamma_median) == pytest.approx(1.04, rel=0.01)
    # treating the sum as signal overestimates γ: the subtraction matters
    naive = powerspec.signal_to_noise((hm1 + hm2) / 2, estimate, mask)
    assert float(naive.gamma_median) > 1.3
