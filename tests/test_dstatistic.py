"""The D statistic: eigenvalues against the directional function, masks and weights."""

import numpy as np
import pytest

from ensemble import masks, sphere, statistics, weights
from ensemble.kernels import d_statistic


def test_eigenvalue_d_equals_extremes_of_f_on_fine_grid(si_generator, galactic_footprint):
    maps = si_generator.draw_batch(range(4))
    ds = statistics.measure(maps, galactic_footprint, statistics.Thresholds.uniform(-1, 1, 3), directions_nside=32)
    ratio = ds.f.max("direction") / ds.f.min("direction")
    np.testing.assert_allclose(ratio, ds.D, rtol=1e-4)
    # the axis is where f peaks
    peak = ds.f.argmax("direction").values
    grid = statistics.direction_grid(32).vector.values
    cosines = np.abs(np.einsum("si,si->s", grid[peak], ds.axis.values))
    assert np.all(cosines > np.cos(np.radians(3.0)))


def test_d_of_known_matrix():
    matrix = np.diag([1.0, 2.0, 5.0])
    d, axis = d_statistic(matrix)
    assert d == pytest.approx(5.0)
    np.testing.assert_allclose(axis, [0, 0, 1])


def test_weights_remove_false_directionality_of_the_mask(si_measurements):
    results, _ = si_measurements
    full, cut, unweighted = (np.median(results[k].D.values) for k in ("full", "cut", "cut_unweighted"))
    assert 1.0 < full < 1.05
    assert abs(cut - full) < 0.02
    assert unweighted > full + 0.15  # the 78% Galactic cut alone gives D ≈ 1.23


@pytest.mark.parametrize("method", ["exponential", "least-squares"])
def test_weights_satisfy_isotropy_conditions(method):
    vec = sphere.pixel_vectors(32)
    rng = np.random.default_rng(0)
    keep = masks.galactic_cut(32, 15.0) & (rng.random(vec.shape[0]) < 0.9)
    w = weights.d_weights(vec[keep], method)
    second = (vec[keep] * w[:, None]).T @ vec[keep] / w.sum()
    np.testing.assert_allclose(second, np.eye(3) / 3, atol=1e-10)
    assert w.mean() == pytest.approx(1.0)
    if method == "exponential":
        assert w.min() > 0


def test_full_sky_weights_are_one():
    np.testing.assert_array_equal(masks.Footprint.full_sky(16).weights, 1.0)


def test_mask_without_valid_weights_is_an_error():
    vec = sphere.pixel_vectors(16)
    cap = vec[:, 2] > 0.9
    with pytest.raises(weights.WeightsError, match="no positive D weights"):
        weights.d_weights(vec[cap])
    ring = np.abs(vec[:, 2]) < 0.05
    with pytest.raises(weights.WeightsError, match="no"):
        weights.d_weights(vec[ring][:3], "least-squares")
