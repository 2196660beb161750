"""Sphere tools: derivatives, transforms, frames and beams against analytic and healpy values."""

import healpy as hp
import numpy as np
import pytest

from ensemble import beams, sphere


YLM_NORMS = (np.sqrt(3 / (4 * np.pi)), np.sqrt(3 / (8 * np.pi)), 0.25 * np.sqrt(15 / (2 * np.pi)),
             0.25 * np.sqrt(7 / np.pi))
"""The normalisations of Y10, Y11, Y22, Y30 (up to their sign conventions below)."""


def analytic_field(theta, phi):
    """u = 0.7 Y10 + 2 Re(Y11) + 2 Re(0.5i Y22) − 0.3 Y30 with ∂θu and (1/sinθ)∂φu."""
    c, s = np.cos(theta), np.sin(theta)
    k10, k11, k22, k30 = YLM_NORMS
    u = 0.7 * k10 * c - 2 * k11 * s * np.cos(phi) - k22 * s**2 * np.sin(2 * phi) - 0.3 * k30 * (5 * c**3 - 3 * c)
    du_theta = -0.7 * k10 * s - 2 * k11 * c * np.cos(phi) - 2 * k22 * s * c * np.sin(2 * phi) - 0.3 * k30 * (-15 * c**2 * s + 3 * s)
    du_phi = 2 * k11 * np.sin(phi) - 2 * k22 * s * np.cos(2 * phi)
    return np.stack([u, du_theta, du_phi])


def analytic_alm(lmax: int = 10) -> np.ndarray:
    """The alms of :func:`analytic_field`."""
    alm = np.zeros(sphere.alm_size(lmax), complex)
    alm[hp.Alm.getidx(lmax, 1, 0)] = 0.7
    alm[hp.Alm.getidx(lmax, 1, 1)] = 1.0
    alm[hp.Alm.getidx(lmax, 2, 2)] = 0.5j
    alm[hp.Alm.getidx(lmax, 3, 0)] = -0.3
    return alm


def test_derivatives_match_analytic_ylm():
    nside, alm = 32, analytic_alm()
    theta, phi = hp.pix2ang(nside, np.arange(hp.nside2npix(nside)))
    np.testing.assert_allclose(sphere.synthesis_with_derivatives(alm, nside), analytic_field(theta, phi), rtol=0, atol=1e-10)


def test_derivatives_agree_with_healpy():
    nside, lmax = 64, 191
    alm = hp.synalm(1.0 / (np.arange(lmax + 1) + 10.0) ** 2, lmax=lmax, new=True)
    ours = sphere.synthesis_with_derivatives(alm, nside)
    np.testing.assert_allclose(ours, np.array(hp.alm2map_der1(alm, nside)), rtol=0, atol=1e-10 * np.abs(ours).max())


def test_batch_synthesis_equals_single_maps():
    alms = [hp.synalm(np.ones(48), lmax=47, new=True) for _ in range(3)]
    batch = sphere.synthesis_with_derivatives(np.array(alms), 16)
    for k, alm in enumerate(alms):
        np.testing.assert_array_equal(batch[k], sphere.synthesis_with_derivatives(alm, 16))


@pytest.mark.parametrize("spin", [0, 2])
def test_map2alm_agrees_with_healpy(spin):
    nside, lmax = 32, 95
    rng = np.random.default_rng(3)
    maps = rng.standard_normal((3, hp.nside2npix(nside)))
    ref = hp.map2alm(maps, lmax=lmax, iter=3, pol=True)
    if spin == 0:
        np.testing.assert_allclose(sphere.map2alm(maps[0], lmax, niter=3), ref[0], atol=1e-10)
    else:
        np.testing.assert_allclose(sphere.map2alm(maps[1:], lmax, spin=2, niter=3), ref[1:], atol=1e-10)


def test_map2alm_inverts_synthesis_of_band_limited_map():
    nside, lmax = 64, 127
    alm = hp.synalm(np.ones(lmax + 1), lmax=lmax, new=True)
    rec = sphere.map2alm(sphere.synthesis(alm, nside), lmax, niter=3)
    assert np.max(np.abs(rec - alm)) < 1e-3 * np.max(np.abs(alm))
    assert np.max(np.abs(sphere.map2alm(sphere.synthesis(alm, nside), lmax, niter=0) - alm)) > np.max(np.abs(rec - alm))


def test_local_frames_are_orthonormal_and_right_handed():
    r = sphere.pixel_vectors(16)
    e_theta, e_phi = sphere.local_frames(16)
    for a, b in [(r, e_theta), (r, e_phi), (e_theta, e_phi)]:
        np.testing.assert_allclose(np.einsum("pi,pi->p", a, b), 0, atol=1e-14)
    for v in (r, e_theta, e_phi):
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1, atol=1e-14)
    np.testing.assert_allclose(np.cross(e_theta, e_phi), r, atol=1e-14)
    np.testing.assert_allclose(r, np.array(hp.pix2vec(16, np.arange(hp.nside2npix(16)))).T, atol=1e-14)


@pytest.mark.parametrize("spin,column", [(0, 0), (2, 1)])
def test_gaussian_beam_matches_healpy(spin, column):
    ours = beams.gaussian_beam(60.0, 383, spin=spin)
    np.testing.assert_allclose(ours, hp.gauss_beam(np.radians(1.0), 383, pol=True)[:, column], rtol=1e-12)


def test_nside_validation():
    assert sphere.npix_to_nside(12 * 64**2) == 64
    with pytest.raises(ValueError, match="not a HEALPix map"):
        sphere.npix_to_nside(1000)


def test_nest_ring_reorder_matches_healpy():
    x = np.random.default_rng(0).standard_normal((2, sphere.nside_to_npix(16)))
    np.testing.assert_array_equal(sphere.nest_to_ring(x), hp.reorder(x, n2r=True))
    np.testing.assert_array_equal(sphere.ring_to_nest(x), hp.reorder(x, r2n=True))
    out = np.empty_like(x[0])
    np.testing.assert_array_equal(sphere.nest_to_ring(x[0].astype(np.float32), out=out, scale=2.0),
                                  2.0 * hp.reorder(x[0].astype(np.float32), n2r=True))


def test_downgrade_mask_matches_ud_grade():
    mask = (np.random.default_rng(1).random(sphere.nside_to_npix(16)) > 0.3).astype(float)
    np.testing.assert_allclose(sphere.downgrade_mask(mask, 4), hp.ud_grade(mask, 4), rtol=1e-12)
    nested = hp.reorder(mask, r2n=True)
    np.testing.assert_allclose(sphere.downgrade_mask(nested, 4, "NESTED"), hp.ud_grade(mask, 4), rtol=1e-12)
    with pytest.raises(ValueError, match="cannot downgrade a mask of Nside 16 to 32"):
        sphere.downgrade_mask(mask, 32)


def analytic_second_derivatives(theta, phi):
    """u_;θθ, u_;φφ, u_;θφ of :func:`analytic_field` (covariant, orthonormal (e_θ, e_φ) frame)."""
    c, s = np.cos(theta), np.sin(theta)
    k10, k11, k22, k30 = YLM_NORMS
    u_t = analytic_field(theta, phi)[1]
    u_p = s * analytic_field(theta, phi)[2]  # ∂u/∂φ
    u_tt = -0.7 * k10 * c + 2 * k11 * s * np.cos(phi) - 2 * k22 * np.cos(2 * theta) * np.sin(2 * phi) \
        - 0.3 * k30 * (30 * c * s**2 - 15 * c**3 + 3 * c)
    u_pp = 2 * k11 * s * np.cos(phi) + 4 * k22 * s**2 * np.sin(2 * phi)
    u_tp = 2 * k11 * c * np.sin(phi) - 4 * k22 * s * c * np.cos(2 * phi)
    return np.stack([u_tt, u_pp / s**2 + c / s * u_t, (u_tp - c / s * u_p) / s])


def test_second_derivatives_match_analytic_ylm():
    nside, alm = 32, analytic_alm()
    theta, phi = hp.pix2ang(nside, np.arange(hp.nside2npix(nside)))
    maps = sphere.synthesis_with_derivatives(alm, nside, second=True)
    np.testing.assert_allclose(maps[3:], analytic_second_derivatives(theta, phi), rtol=0, atol=1e-8)
    np.testing.assert_array_equal(maps[:3], sphere.synthesis_with_derivatives(alm, nside))


def test_laplacian_of_second_derivatives_is_minus_l_l_plus_1():
    nside, lmax = 64, 191
    alm = hp.synalm(1.0 / (np.arange(lmax + 1) + 10.0) ** 2, lmax=lmax, new=True)
    maps = sphere.synthesis_with_derivatives(alm[None], nside, second=True)[0]
    laplacian = sphere.synthesis(sphere.almxfl(alm, -np.arange(lmax + 1) * (np.arange(lmax + 1) + 1.0)), nside)
    np.testing.assert_allclose(maps[3] + maps[4], laplacian, rtol=0, atol=1e-10 * np.abs(laplacian).max())


def test_single_precision_derivatives_agree_with_double():
    nside, lmax = 32, 95
    alms = np.array([hp.synalm(1.0 / (np.arange(lmax + 1) + 10.0) ** 2, lmax=lmax, new=True) for _ in range(2)])
    double = sphere.synthesis_with_derivatives(alms, nside, second=True)
    single = sphere.synthesis_with_derivatives(alms, nside, dtype=np.float32, second=True, precision="single")
    assert single.dtype == np.float32
    assert np.all(np.abs(single - double).max(axis=(0, 2)) < 1e-6 * np.abs(double).max(axis=(0, 2)))  # each field
    np.testing.assert_array_equal(single[1], sphere.synthesis_with_derivatives(alms[1], nside, dtype=np.float32,
                                                                               second=True, precision="single"))
    np.testing.assert_array_equal(sphere.synthesis_with_derivatives(alms, nside, second=True, precision="single"),
                                  single)  # float64 output: the float32 maps, cast
    with pytest.raises(ValueError, match="precision 'half'"):
        sphere.synthesis_with_derivatives(alms, nside, precision="half")
