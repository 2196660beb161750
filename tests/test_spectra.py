"""Spectrum files, the embedded Planck 2018 model, and the ΛCDM E-mode ensemble's power."""

from importlib import resources

import numpy as np
import pytest
from scipy import stats

from ensemble import sphere
from ensemble.beams import gaussian_beam
from ensemble.spectra import lcdm_e_generator, load_spectrum, planck2018_lcdm

EMBEDDED = resources.files("ensemble.data") / "planck2018_lcdm_cls.txt"


def dl_to_cl(ell, dl):
    return 2 * np.pi * dl / (ell * (ell + 1.0))


def test_embedded_file_round_trips():
    table = np.loadtxt(EMBEDDED)  # '#' header; columns L TT TE EE BB
    assert table[0, 0] == 2 and np.all(np.diff(table[:, 0]) == 1)
    for j, column in enumerate(["TT", "TE", "EE", "BB"], start=1):
        cl = planck2018_lcdm(column)
        assert cl.size == table[-1, 0] + 1 and np.all(cl[:2] == 0)
        np.testing.assert_allclose(cl[2:], dl_to_cl(table[:, 0], table[:, j]), rtol=1e-12)
        np.testing.assert_array_equal(load_spectrum(EMBEDDED, column=column), cl)
    assert planck2018_lcdm("ee", lmax=100).size == 101


def test_embedded_model_is_lcdm_like():
    """Features of the Planck 2018 best fit: TT first peak near l = 220 at ≈ 5700 μK², the EE
    peak near l ≈ 1000 at 40–50 μK², the reionisation bump ≈ 0.03 μK² at l = 2–4."""
    ell = np.arange(2509.0)
    dl = {c: planck2018_lcdm(c) * ell * (ell + 1) / (2 * np.pi) for c in ("TT", "EE")}
    assert 210 <= np.argmax(dl["TT"]) <= 230 and 5500 < dl["TT"].max() < 6000
    assert 950 <= np.argmax(dl["EE"][500:1500]) + 500 <= 1050 and 40 < dl["EE"][500:1500].max() < 50
    assert 0.02 < dl["EE"][2:5].max() < 0.06 and dl["EE"][10] < 0.01


@pytest.fixture
def planck_layout(tmp_path):
    """A file in the official Planck layout: uncommented header, L = 2..50, D_l in μK²."""
    ell = np.arange(2, 51)
    rng = np.random.default_rng(3)
    table = np.column_stack([ell] + [rng.uniform(1, 100, ell.size) for _ in range(5)])
    path = tmp_path / "COM_PowerSpect_CMB-test.txt"
    with path.open("w") as f:
        f.write("    L    TT         TE         EE         BB         PP\n")
        np.savetxt(f, table, fmt=["%5d"] + ["%.17e"] * 5)
    return path, table


def test_planck_layout_loads(planck_layout):
    path, table = planck_layout
    cl = load_spectrum(path, column="EE")
    assert cl.size == 51 and np.all(cl[:2] == 0)
    np.testing.assert_allclose(cl[2:], dl_to_cl(table[:, 0], table[:, 3]), rtol=1e-12)
    np.testing.assert_allclose(load_spectrum(path, "EE", units="K2"), 1e12 * cl, rtol=1e-12)
    np.testing.assert_allclose(load_spectrum(path, "EE", kind="Cl")[2:], table[:, 3], rtol=1e-12)
    np.testing.assert_array_equal(load_spectrum(path, "EE", lmin=10)[:10], 0)
    np.testing.assert_array_equal(load_spectrum(path, "EE", lmax=30), cl[:31])


def test_commented_header_with_other_column_order(tmp_path, planck_layout):
    _, table = planck_layout
    path = tmp_path / "camb.txt"
    np.savetxt(path, table[:, [0, 3, 1]], header="made by a test\nell EE TT")
    np.testing.assert_array_equal(load_spectrum(path, "TT"), load_spectrum(planck_layout[0], "TT"))


def test_errors_name_file_and_column(tmp_path, planck_layout):
    path, table = planck_layout
    with pytest.raises(KeyError, match=r"COM_PowerSpect_CMB-test\.txt.*'XX'"):
        load_spectrum(path, column="XX")
    with pytest.raises(ValueError, match=r"COM_PowerSpect_CMB-test\.txt.*'EE'.*units 'mK'"):
        load_spectrum(path, column="EE", units="mK")
    with pytest.raises(ValueError, match="lmax"):
        load_spectrum(path, column="EE", lmax=60)
    bad = tmp_path / "decreasing.txt"
    np.savetxt(bad, table[::-1], header="L TT TE EE BB PP")
    with pytest.raises(ValueError, match=r"decreasing\.txt.*not increasing"):
        load_spectrum(bad)
    gaps = tmp_path / "gaps.txt"
    np.savetxt(gaps, table[::2], header="L TT TE EE BB PP")
    with pytest.raises(ValueError, match=r"gaps\.txt.*gaps"):
        load_spectrum(gaps)
    headless = tmp_path / "headless.txt"
    np.savetxt(headless, table)
    with pytest.raises(ValueError, match=r"headless\.txt.*header"):
        load_spectrum(headless)


def test_generator_regenerates_each_simulation():
    gen = lcdm_e_generator(nside=16, root_seed=5)
    np.testing.assert_array_equal(gen.draw(37), gen.draw_batch(range(64))[37])
    assert not np.allclose(gen.draw(37), lcdm_e_generator(nside=16, root_seed=6).draw(37))


@pytest.fixture(scope="module")
def si_power():
    """Mean power of 100 ΛCDM maps (Nside 64, 1° beam, pixel window) from their alms and from
    the u maps (map2alm, iter 3), with the independent model C_l b_l² p_l², l ≤ 191."""
    from ensemble.pixwin import pixel_window

    nside, nsim = 64, 100
    lmax = 3 * nside - 1
    gen = lcdm_e_generator(nside=nside, root_seed=11, pixwin=True)
    model = planck2018_lcdm("EE", lmax) * (gaussian_beam(60, lmax, spin=2) * pixel_window(nside, lmax)) ** 2
    ls = sphere.alm_ls(lmax)
    weight = np.full(ls.size, 2.0)
    weight[: lmax + 1] = 1.0  # m = 0 once, m > 0 twice

    def power(alm):
        return np.bincount(ls, weight * np.abs(alm) ** 2, minlength=lmax + 1) / (2 * np.arange(lmax + 1) + 1)

    from_alm = sum(power(gen.alm(sim)) for sim in range(nsim)) / nsim
    from_map = sum(power(sphere.map2alm(gen.draw(sim)[0], lmax)) for sim in range(nsim)) / nsim
    return {"alm": from_alm, "map": from_map}, model, nsim


# HEALPix quadrature (map2alm) loses a few % of the power above l ≈ 2·Nside: maps are checked to 128
@pytest.mark.parametrize("source, lmax", [("alm", 191), ("map", 128)])
def test_mean_power_of_si_ensemble_matches_model(si_power, source, lmax):
    """Per-l z-scores, σ_l = C_l √(2/(2l+1)) / √N, summed in Δl = 10 bins from l = 2:
    every |z| < 4 and the χ² of the bins has p > 0.001."""
    powers, model, nsim = si_power
    ell = np.arange(2, lmax + 1)
    diff = (powers[source] - model)[ell]
    sigma = model[ell] * np.sqrt(2.0 / (2 * ell + 1)) / np.sqrt(nsim)
    bins = (ell - 2) // 10
    z = np.bincount(bins, diff) / np.sqrt(np.bincount(bins, sigma**2))
    assert np.all(np.abs(z) < 4), z
    assert stats.chi2.sf(np.sum(z**2), z.size) > 1e-3
