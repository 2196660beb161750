"""The E-mode preparation: a FITS round trip against harmonic space, ordering, beams."""

import healpy as hp
import numpy as np
import pytest

from ensemble import beams, planck, sphere
from ensemble.generators import gaussian_alm
from ensemble.pixwin import pixel_window
from ensemble.prepare import PreparationConfig, analyse_e, e_transfer, prepare_alm, prepare_e
from ensemble.spectra import planck2018_lcdm

NSIDE_IN, NSIDE_OUT, FWHM_IN = 256, 64, 5.0


def rel_rms(a, b):
    return np.sqrt(np.mean((a - b) ** 2, axis=-1) / np.mean(b**2, axis=-1))


@pytest.fixture(scope="module")
def known_sky(tmp_path_factory):
    """A known E_lm (ΛCDM EE, μK; B = 0) observed with a 5' beam and the pixel window at Nside 256,
    written as a SMICA look-alike (K_CMB, NESTED) and as a RING copy."""
    lmax = 3 * NSIDE_IN - 1
    e_true = gaussian_alm(planck2018_lcdm("EE", lmax), np.random.default_rng(7))
    b_in = beams.gaussian_beam(FWHM_IN, lmax, spin=2) * pixel_window(NSIDE_IN, lmax, pol=True)[1]
    e_obs = sphere.almxfl(e_true, b_in)
    qu = sphere.synthesis(np.stack([e_obs, np.zeros_like(e_obs)]), NSIDE_IN, spin=2)
    iqu = np.concatenate([np.zeros((1, qu.shape[1])), qu])
    mask = np.ones(qu.shape[1])
    d = tmp_path_factory.mktemp("prepare")
    paths = {order: planck.write_component_map(d / f"COM_CMB_IQU-smica_{order}.fits", iqu, mask=mask,
                                               fwhm_arcmin=FWHM_IN, ordering=order)
             for order in ("NESTED", "RING")}
    return e_true, paths


def test_round_trip_recovers_harmonic_space_preparation(known_sky):
    e_true, paths = known_sky
    maps = planck.read_component_map(paths["NESTED"])
    config = PreparationConfig(nside_out=NSIDE_OUT)
    out = config.prepare(maps.q, maps.u, maps.beam, nside_in=maps.nside)
    # the same operations in harmonic space: b_in and p_in cancel, leaving the 1° beam
    b_out = beams.gaussian_beam(60.0, config.ell_max, spin=2)
    b_out[:2] = 0.0
    direct = prepare_alm(e_true, b_out, NSIDE_OUT)
    err = rel_rms(out, direct)
    assert out.shape == (3, 12 * NSIDE_OUT**2)
    assert np.all(err < 1e-3), err


def test_nested_and_ring_files_prepare_identically(known_sky):
    _, paths = known_sky
    out = []
    for order in ("NESTED", "RING"):
        m = planck.read_component_map(paths[order])
        assert m.attrs["ordering_in"] == order
        out.append(prepare_e(m.q, m.u, beam_in=m.beam, nside_out=NSIDE_OUT))
    np.testing.assert_array_equal(out[0], out[1])


@pytest.fixture(scope="module")
def qu64():
    lmax = 191
    rng = np.random.default_rng(3)
    eb = np.stack([gaussian_alm(planck2018_lcdm("EE", lmax), rng), gaussian_alm(planck2018_lcdm("BB", lmax), rng)])
    return sphere.synthesis(eb, 64, spin=2)


def test_deconvolve_then_convolve_equals_the_ratio_once(qu64):
    q, u = qu64
    b5 = beams.gaussian_beam(FWHM_IN, 400, spin=2)
    twice = prepare_e(q, u, beam_in=b5, nside_out=32, fwhm_out_arcmin=60.0, pixwin_in=False)
    ratio = prepare_e(q, u, beam_in=np.ones(401), nside_out=32, fwhm_out_arcmin=np.sqrt(60.0**2 - FWHM_IN**2),
                      pixwin_in=False)
    np.testing.assert_allclose(twice, ratio, rtol=0, atol=1e-12 * np.abs(ratio).max())


def test_transfer_divides_by_beam_and_polarization_pixel_window():
    config = PreparationConfig(nside_out=32)
    b5 = beams.gaussian_beam(FWHM_IN, config.ell_max, spin=2)
    f = e_transfer(b5, 64, config)
    pw = pixel_window(64, config.ell_max, pol=True)[1]
    np.testing.assert_allclose((f * b5 * pw)[2:], beams.gaussian_beam(60.0, config.ell_max, spin=2)[2:], rtol=1e-12)
    assert f[0] == f[1] == 0.0


def test_output_beam_matches_healpy_smoothing_of_e(qu64):
    """The recorded choice: E is smoothed as healpy.smoothing(pol=True) smooths it (spin-2 b_l)."""
    lmax = 95
    e, b = sphere.map2alm(qu64, lmax, spin=2)
    hp_e = hp.smoothalm([np.zeros_like(e), e, b], fwhm=np.radians(1.0), pol=True, inplace=False)[1]
    ours = sphere.almxfl(e, beams.gaussian_beam(60.0, lmax, spin=PreparationConfig().beam_out_spin))
    np.testing.assert_allclose(ours, hp_e, rtol=1e-12, atol=1e-14 * np.abs(hp_e).max())
    scalar = sphere.almxfl(e, beams.gaussian_beam(60.0, lmax, spin=0))
    assert np.abs(scalar - hp_e).max() > 1e-6 * np.abs(hp_e).max()  # the two forms are distinguishable


def test_analysis_matches_healpy_map2alm_pol(qu64):
    q, u = qu64
    ours = analyse_e(q, u, 95)
    theirs = hp.map2alm([np.zeros_like(q), q, u], lmax=95, iter=3, pol=True)[1]
    np.testing.assert_allclose(ours, theirs, atol=1e-9 * np.abs(theirs).max())


def test_config_attrs_record_every_parameter():
    config = PreparationConfig(nside_out=64, fwhm_out_arcmin=30.0, niter=2, pixwin_in=False, beam_out_spin=0)
    attrs = config.attrs()
    assert attrs["nside"] == 64 and attrs["lmax"] == 191 and attrs["fwhm_arcmin"] == 30.0
    assert attrs["prep_niter"] == 2 and attrs["prep_pixwin_in"] is False and attrs["prep_beam_out_spin"] == 0


def test_bad_inputs_are_errors(qu64):
    q, u = qu64
    with pytest.raises(ValueError, match="nside_in = 128"):
        prepare_e(q, u, beam_in=np.ones(400), nside_in=128, nside_out=32)
    with pytest.raises(ValueError, match="need b_l"):
        prepare_e(q, u, beam_in=np.ones(10), nside_out=32)
    bad = q.copy()
    bad[5] = hp.UNSEEN
    with pytest.raises(ValueError, match=r"Q/U maps: 1 invalid value\(s\) \(1 UNSEEN\) in map \['Q'\] "
                                         r"\(first: .* at map Q, pixel 5\)"):
        prepare_e(bad, u, beam_in=np.ones(400), nside_out=32)
    with pytest.raises(ValueError, match="beam_out_spin"):
        PreparationConfig(beam_out_spin=1)


def test_an_lmax_above_what_the_input_nside_holds_is_refused():
    """Nside-16 maps to Nside 32 (lmax 95 > 47): the cause is named, not the beam's length."""
    from ensemble.sources import SyntheticSource

    ens = SyntheticSource(nside=16, nsims=1).prepared(PreparationConfig(nside_out=32))
    with pytest.raises(ValueError, match=r"simulation 0 \(maps\): Nside 16 holds l ≤ 47, but the preparation needs "
                                         r"lmax 95"):
        ens.draw(0)
    q, u = np.random.default_rng(0).standard_normal((2, sphere.nside_to_npix(16)))
    with pytest.raises(ValueError, match=r"Nside 16 holds l ≤ 47, but the preparation needs lmax 95"):
        prepare_e(q, u, beam_in=np.ones(96), nside_out=32)
