"""Exact symmetries: HEALPix pixel permutations leave α unchanged; rotations leave D unchanged."""

import healpy as hp
import numpy as np
import pytest

from scipy.spatial.transform import Rotation

from ensemble import masks, sphere, statistics
from ensemble.generators import gaussian_alm

NSIDE = 64


def permutation(nside, transform):
    """Destination pixel of every pixel under (θ, φ) -> transform(θ, φ); checked to be a bijection."""
    theta, phi = hp.pix2ang(nside, np.arange(hp.nside2npix(nside)))
    dest = hp.ang2pix(nside, *transform(theta, phi))
    assert np.array_equal(np.sort(dest), np.arange(dest.size))
    return dest


SYMMETRIES = {
    "phi+pi/2": (lambda t, p: (t, p + np.pi / 2), 1.0),
    "theta->pi-theta": (lambda t, p: (np.pi - t, p), -1.0),
}


@pytest.fixture(scope="module")
def field():
    lmax = 3 * NSIDE - 1
    alm = gaussian_alm(np.exp(-np.arange(lmax + 1) / 40.0), np.random.default_rng(11))
    return alm, sphere.synthesis_with_derivatives(alm, NSIDE)


@pytest.mark.parametrize("name", list(SYMMETRIES))
def test_alpha_and_d_invariant_under_pixel_permutations(field, name):
    transform, theta_sign = SYMMETRIES[name]
    _, maps = field
    dest = permutation(NSIDE, transform)
    moved = np.empty_like(maps)
    moved[:, dest] = maps * np.array([1.0, theta_sign, 1.0])[:, None]
    rng = np.random.default_rng(5)
    mask = rng.random(maps.shape[1]) < 0.8
    moved_mask = np.empty_like(mask)
    moved_mask[dest] = mask
    thresholds = statistics.Thresholds.uniform(-2, 2, 17)
    before = statistics.measure(maps, masks.Footprint(mask), thresholds)
    after = statistics.measure(moved, masks.Footprint(moved_mask), thresholds)
    np.testing.assert_allclose(after.alpha, before.alpha, rtol=1e-11)
    np.testing.assert_allclose(after.trace, before.trace, rtol=1e-11)
    np.testing.assert_allclose(after.D, before.D, rtol=1e-9)


def test_alpha_is_frame_dependent_under_general_rotation(field):
    """The (e_θ, e_φ) sums are not rotation invariant (METHOD.md §3): a general rotation changes α."""
    alm, maps = field
    rotated = sphere.synthesis_with_derivatives(sphere.rotate_alm(alm, 0.3, 1.1, -0.7), NSIDE)
    thresholds = statistics.Thresholds.uniform(-2, 2, 17)
    full = masks.Footprint.full_sky(NSIDE)
    delta = statistics.measure(rotated, full, thresholds).alpha - statistics.measure(maps, full, thresholds).alpha
    assert float(np.abs(delta).max()) > 1e-3


def rotation_matrix(psi, theta, phi):
    """Active ZYZ rotation R = Rz(φ) Ry(θ) Rz(ψ), as ducc0's rotate_alm."""
    return Rotation.from_euler("ZYZ", [phi, theta, psi]).as_matrix()


@pytest.mark.parametrize("angles", [(0.3, 1.1, -0.7), (2.0, 0.4, 1.3), (0.0, np.pi / 2, 0.0)])
def test_d_invariant_under_alm_rotation_on_full_sky(si_generator, angles):
    alm = si_generator.alm(3)
    full = masks.Footprint.full_sky(si_generator.nside)
    thresholds = statistics.Thresholds.uniform(-1, 1, 3)
    before = statistics.measure(si_generator.draw(3), full, thresholds)
    rotated = sphere.synthesis_with_derivatives(sphere.rotate_alm(alm, *angles), si_generator.nside)
    after = statistics.measure(rotated, full, thresholds)
    assert abs(float(after.D) - float(before.D)) < 1e-4
    rot = rotation_matrix(*angles)
    expected = rot @ before.M.values @ rot.T
    np.testing.assert_allclose(after.M.values, expected, rtol=0, atol=1e-4 * np.abs(expected).max())
