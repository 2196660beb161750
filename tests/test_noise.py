"""Noise ensembles: reproducibility, pixel and smoothed rms against N_l, hit-pattern variance,
directional stripes (D), and signal + noise sums."""

import healpy
import numpy as np
import pytest

from ensemble import sphere
from ensemble.generators import GaussianSI, toy_spectrum
from ensemble.masks import Footprint, galactic_cut
from ensemble.noise import AnisotropicWhiteNoise, StripedNoise, SumGenerator, WhiteNoise
from ensemble.spectra import lcdm_e_generator
from ensemble.statistics import Thresholds, measure

GENERATORS = {
    "white": lambda seed: WhiteNoise(16, 5.0, root_seed=seed),
    "anisotropic": lambda seed: AnisotropicWhiteNoise(16, 5.0, root_seed=seed),
    "striped": lambda seed: StripedNoise(16, 5.0, root_seed=seed),
    "sum": lambda seed: SumGenerator(lcdm_e_generator(16, root_seed=seed), WhiteNoise(16, 5.0, root_seed=seed)),
}


@pytest.mark.parametrize("name", GENERATORS)
def test_each_simulation_regenerates_alone(name):
    gen = GENERATORS[name](3)
    maps = gen.draw_batch(range(64))
    assert maps.shape == (64, 3, sphere.nside_to_npix(16)) and maps.dtype == np.float64
    np.testing.assert_array_equal(gen.draw(37), maps[37])
    assert not np.allclose(GENERATORS[name](4).draw(37), maps[37])
    assert not np.allclose(maps[36], maps[37])


def test_white_noise_rms_before_and_after_smoothing():
    for nside, nside_noise in [(32, None), (32, 64)]:
        gen = WhiteNoise(nside, 7.0, fwhm_arcmin=60, nside_noise=nside_noise)
        raw = np.stack([gen.pixel_map(s) for s in range(8)])
        assert raw.shape[1] == sphere.nside_to_npix(nside_noise or nside)
        assert abs(raw.std() / 7.0 - 1) < 5 / np.sqrt(2 * raw.size)
        # N_l = σ² Ω_pix, the theory value of the output rms, against the maps
        ell = np.arange(gen.lmax + 1)
        omega = 4 * np.pi / raw.shape[1]
        beam = np.exp(-0.5 * ell * (ell + 1.0) * np.radians(1.0) ** 2 / (8 * np.log(2)))
        expected = np.sqrt(np.sum((2 * ell + 1) / (4 * np.pi) * 49.0 * omega * beam**2))
        assert abs(gen.smoothed_rms / expected - 1) < 1e-3
        smoothed = np.stack([gen.draw(s)[0] for s in range(8)])
        assert abs(smoothed.std() / gen.smoothed_rms - 1) < 0.03


def test_anisotropic_noise_follows_hits():
    nside = 32
    gen = AnisotropicWhiteNoise(nside, 7.0, hits_cap=10.0)
    raw = np.stack([gen.pixel_map(s) for s in range(20)])
    assert abs(np.sqrt(np.mean(raw**2)) / 7.0 - 1) < 0.02
    # deep fields at the ecliptic poles (Galactic l = 96.38°, b = 29.81°), 1 on the ecliptic
    pole = healpy.ang2pix(nside, 96.38, 29.81, lonlat=True)
    assert gen.hits[pole] == 10.0 and gen.hits.min() == pytest.approx(1.0, abs=1e-3)
    local_var = healpy.ud_grade(np.mean(raw**2, axis=0), 4)
    inv_hits = healpy.ud_grade(1.0 / gen.hits, 4)
    assert np.corrcoef(local_var, inv_hits)[0, 1] > 0.8
    smoothed = np.stack([gen.draw(s)[0] for s in range(8)])
    assert abs(smoothed.std() / gen.smoothed_rms - 1) < 0.05


def test_striped_noise_is_directional_along_ecliptic():
    """Median D of 20 noise-only maps far above SI, and the direction of least gradient power
    is the ecliptic pole (the stripes run along ecliptic meridians)."""
    nside, nsim = 64, 20
    thresholds = Thresholds.uniform(-2, 2, 21)
    striped = StripedNoise(nside, 10.0, stripe_rms_uK=8.0).draw_batch(range(nsim))
    si = GaussianSI(toy_spectrum(3 * nside - 1), nside, root_seed=1).draw_batch(range(nsim))
    pole = np.array(healpy.ang2vec(96.38, 29.81, lonlat=True))
    for footprint in (Footprint.full_sky(nside), Footprint(galactic_cut(nside, 12.7), name="galactic-cut")):
        d_si = measure(si, footprint, thresholds, directions_nside=None).D.values
        res = measure(striped, footprint, thresholds, directions_nside=None)
        d_striped = np.median(res.D.values)
        assert d_striped > 1.15 and d_striped > np.median(d_si) + 10 * np.std(d_si), (d_striped, d_si)
        weakest = np.linalg.eigh(res.M.values)[1][:, :, 0]
        assert np.median(np.abs(weakest @ pole)) > 0.9


def test_sum_pairs_signal_and_noise_of_the_same_index():
    signal = lcdm_e_generator(16, root_seed=2)
    noise = StripedNoise(16, 3.0, root_seed=2)
    total = SumGenerator(signal, noise, noise_scale=0.5)
    np.testing.assert_allclose(total.draw(5), signal.draw(5) + 0.5 * noise.draw(5), rtol=1e-12, atol=1e-12)
    attrs = total.attrs()
    assert attrs["signal_generator"] == "GaussianSI" and attrs["noise_generator"] == "StripedNoise"
    assert attrs["noise_scale"] == 0.5 and attrs["noise_stripe_rms_uK"] == 1.5
    # independent streams: signal and noise power add
    s, n = signal.draw_batch(range(40))[:, 0], noise.draw_batch(range(40))[:, 0]
    both = SumGenerator(signal, noise).draw_batch(range(40))[:, 0]
    ratio = both.var() / (s.var() + n.var())
    assert abs(ratio - 1) < 0.05
    with pytest.raises(ValueError, match="nside 16.*nside 32"):
        SumGenerator(signal, WhiteNoise(32, 1.0))
