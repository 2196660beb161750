"""A planted anisotropy with an SI power spectrum is detected by α and by D."""

import numpy as np

from ensemble import generators, sphere, statistics


def test_planted_anisotropy_is_detected(si_generator, galactic_footprint):
    thresholds = statistics.Thresholds.uniform(-2, 2, 21)
    planted = generators.PlantedAnisotropy(
        si_generator.model_cl, si_generator.nside, strength=1.0, root_seed=99)
    si = statistics.measure(si_generator.draw_batch(range(30)), galactic_footprint, thresholds)
    nsi = statistics.measure(planted.draw(0), galactic_footprint, thresholds)
    lowest_si = si.alpha.min("sim")
    assert np.all(nsi.alpha < lowest_si)
    assert float(nsi.alpha.mean()) < float(si.alpha.mean()) - 10 * float(si.alpha.mean("nu").std())
    assert float(nsi.D) > float(si.D.max()) + 10 * float(si.D.std())


def test_planted_anisotropy_keeps_the_power_spectrum():
    lmax, nsim = 95, 300
    cl = generators.toy_spectrum(lmax)
    ls, ms = sphere.alm_ls(lmax), generators.ms_of_alm(lmax)
    rng = np.random.default_rng(1)
    spectra = np.zeros((nsim, lmax + 1))
    for k in range(nsim):
        alm = generators.planted_anisotropy(generators.gaussian_alm(cl, rng), 2.0)
        np.add.at(spectra[k], ls, np.where(ms > 0, 2, 1) * np.abs(alm) ** 2)
    spectra /= 2 * np.arange(lmax + 1) + 1
    z = (spectra.mean(0) - cl)[2:] / (spectra.std(0)[2:] / np.sqrt(nsim))
    assert np.all(np.abs(z) < 4.5)
    assert np.mean(z**2) < 1.5
