"""The fused numba kernel against the independent numpy reference, on random maps and masks."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ensemble import kernels, masks, sphere, statistics

from .reference import reference_statistics


def random_case(seed, nside, keep, n_nu, dnu, lo, step, uneven=False):
    """Maps (3, npix), a random mask, thresholds from lo by step (each step scaled by a random
    factor in [0.2, 1.8] if uneven) and the bin width."""
    rng = np.random.default_rng(seed)
    npix = sphere.nside_to_npix(nside)
    maps = rng.standard_normal((3, npix)) * np.array([1.0, 3.0, 2.0])[:, None]
    mask = rng.random(npix) < keep
    mask[rng.integers(npix)] = True
    steps = step * (rng.uniform(0.2, 1.8, n_nu) if uneven else np.ones(n_nu))
    return maps, mask, lo + np.concatenate([[0.0], np.cumsum(steps[1:])]), dnu


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    nside=st.sampled_from([4, 8, 16]),
    keep=st.floats(0.05, 1.0),
    n_nu=st.integers(1, 40),
    dnu=st.floats(0.01, 1.5),
    lo=st.floats(-2.5, 0.5),
    step=st.floats(0.01, 0.5),
    dtype=st.sampled_from([np.float32, np.float64]),
    uneven=st.booleans(),
    tiled=st.booleans(),
)
def test_fused_kernel_equals_per_threshold_reference(seed, nside, keep, n_nu, dnu, lo, step, dtype, uneven, tiled):
    """tiled: bins as wide as their spacing (evenly tiled ones are placed by their bin coordinate)."""
    maps, mask, nu, dnu = random_case(seed, nside, keep, n_nu, step if tiled else dnu, lo, step, uneven)
    assert_equals_reference(maps.astype(dtype), mask, nu, dnu)


@pytest.mark.parametrize("nside, keep", [(128, 1.0), (128, 0.995), (256, 1.0)])
def test_long_rings_split_into_blocks_equal_reference(nside, keep):
    """Rings of 512 and 1024 pixels span several of the kernel's blocks."""
    assert 4 * nside > kernels.BLOCK
    maps, mask, nu, dnu = random_case(nside, nside, keep, 33, 0.125, -2.0, 0.125)
    assert_equals_reference(maps, mask, nu, dnu)


def assert_equals_reference(maps, mask, nu, dnu):
    footprint = masks.Footprint(mask, weights_method="uniform")
    ref = reference_statistics(maps, mask, nu, dnu, np.ones(mask.sum()))
    thresholds = statistics.Thresholds(tuple(nu), dnu)
    lam = np.linalg.eigvalsh(ref["M"])
    singular = (ref["counts"] > 0) & ~(ref["alpha"] > statistics.SINGULAR)  # a bin of one pixel: alpha = 0
    if np.any(ref["counts"] == 0) or singular.any() or not lam[0] > statistics.SINGULAR * lam[-1]:
        with pytest.raises(ValueError, match="no unmasked pixel|is not positive definite"):
            statistics.measure(maps, footprint, thresholds)
        return
    ds = statistics.measure(maps, footprint, thresholds)
    np.testing.assert_array_equal(ds.bin_pixels.values, ref["counts"])
    np.testing.assert_allclose(ds.tensor.values, ref["tensor"], rtol=1e-10, atol=0)
    np.testing.assert_allclose(ds.trace.values, ref["tensor"][:, 0] + ref["tensor"][:, 1], rtol=1e-10)
    np.testing.assert_allclose(ds.alpha.values, ref["alpha"], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ds.M.values, ref["M"], rtol=1e-10, atol=1e-10 * np.abs(ref["M"]).max())
    np.testing.assert_allclose(float(ds.D), ref["D"], rtol=1e-10)


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), nside=st.sampled_from([8, 16, 32]), n_nu=st.integers(2, 60),
       step=st.floats(0.01, 0.5), lo=st.floats(-3.0, 0.5), tiled=st.booleans(), quantised=st.booleans(),
       dtype=st.sampled_from([np.float32, np.float64]))
def test_placement_equals_exact_comparisons(seed, nside, n_nu, step, lo, tiled, quantised, dtype):
    """Bin counts and thresholds below each pixel, from the kernel's own rescaled values, equal
    the exact comparisons: on tiled bins (placed by the bin coordinate) or narrower ones, on
    values quantised to eighths (exact ties with edges and centres) or not."""
    rng = np.random.default_rng(seed)
    npix = sphere.nside_to_npix(nside)
    maps = rng.standard_normal((1, 3, npix)) * np.array([1.0, 3.0, 2.0])[:, None] + rng.normal(0.0, 3.0)
    if quantised:
        maps[0, 0] = np.round(maps[0, 0] * 8) / 8
    maps = maps.astype(dtype)
    mask = rng.random(npix) < 0.8
    mask[0] = True
    nu, dnu = lo + step * np.arange(n_nu), step if tiled else 0.7 * step
    footprint = masks.Footprint(mask, weights_method="uniform")
    args = statistics.kernel_arguments(footprint, statistics.Thresholds(tuple(nu), dnu))
    _, counts, _, moments, above, *_ = kernels.fused_batch_tensors(maps, *args, 1)
    u, gt, gp = (np.asarray(m, np.float64)[footprint.pixels] for m in maps[0])
    x = (u - moments[0, 0]) * (1.0 / moments[0, 1])  # as the kernel rescales
    offset = x[:, None] - nu
    inside = (offset >= -dnu / 2) & (offset < dnu / 2) & (np.hypot(gt, gp) > 0)[:, None]
    np.testing.assert_array_equal(counts[0], inside.sum(axis=0))
    np.testing.assert_array_equal(above[0], np.sum(x[:, None] >= nu, axis=0))


@pytest.mark.parametrize("functionals", [0, 1])
def test_pixels_at_bin_edges_and_centres_are_placed_exactly(functionals):
    """On even bins most pixels are placed by their bin coordinate alone; pixels within 1e-12 to
    1e-8 of a bin (and 1-2 ulp) of the edges and centres must still land in the bins, and count
    among the thresholds below them, that the exact comparisons say."""
    nside, nu = 64, np.linspace(-2.0, 2.0, 33)
    dnu = nu[1] - nu[0]
    assert kernels._evenly_tiled(nu, dnu) and not kernels._evenly_tiled(nu, 0.99 * dnu)
    rng = np.random.default_rng(5)
    maps = rng.standard_normal((1, 3, sphere.nside_to_npix(nside)))
    marks = np.concatenate([nu - dnu / 2, nu, nu + dnu / 2])  # every edge and centre
    nudges = dnu * np.array([0.0, 1e-12, -1e-12, 1e-10, -1e-10, 1e-9, -1e-9, 2e-9, -2e-9, 1e-8, -1e-8])
    near = (marks[:, None] + nudges).ravel()
    near = np.concatenate([near, *(np.nextafter(near, s * np.inf) for s in (1, -1)),
                           np.nextafter(np.nextafter(near, np.inf), np.inf)])
    at = rng.choice(maps.shape[-1], near.size, replace=False)
    footprint = masks.Footprint.full_sky(nside)
    args = statistics.kernel_arguments(footprint, statistics.Thresholds(tuple(nu), dnu))
    for _ in range(25):  # the map's mean and std move with the placed values: converge to them
        moments = kernels.fused_batch_tensors(maps, *args, functionals)[3][0]
        maps[0, 0, at] = moments[0] + near * moments[1]
    _, counts, _, moments, above, *_ = kernels.fused_batch_tensors(maps, *args, functionals)
    x = (maps[0, 0] - moments[0, 0]) * (1.0 / moments[0, 1])  # as the kernel rescales
    assert np.sum(np.abs(x[at] - near) < 1e-13) > 0.9 * near.size
    offset = x[:, None] - nu
    np.testing.assert_array_equal(counts[0], np.sum((offset >= -dnu / 2) & (offset < dnu / 2), axis=0))
    if functionals:
        np.testing.assert_array_equal(above[0], np.sum(x[:, None] >= nu, axis=0))


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), method=st.sampled_from(["exponential", "least-squares"]))
def test_weighted_d_tensor_equals_reference(seed, method):
    maps, _, nu, dnu = random_case(seed, 16, 1.0, 5, 0.5, -1.0, 0.5)
    footprint = masks.Footprint(masks.galactic_cut(16, 20.0), weights_method=method)
    ref = reference_statistics(maps, footprint.mask, nu, dnu, footprint.weights)
    ds = statistics.measure(maps, footprint, statistics.Thresholds(tuple(nu), dnu))
    np.testing.assert_allclose(ds.M.values, ref["M"], rtol=1e-10)
    np.testing.assert_allclose(float(ds.D), ref["D"], rtol=1e-10)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_invalid_values_are_counted_as_bad_pixels_finds_them(dtype):
    from ensemble.validation import bad_pixels

    values = np.random.default_rng(3).standard_normal(1001).astype(dtype)
    values[[0, 17, 300, 301, 998, 1000]] = [np.nan, np.inf, -np.inf, -1.6375e30, 1e30, -1e30]
    values[500] = 9.9e29  # large, but valid
    assert kernels.count_invalid(values) == int(bad_pixels(values).sum()) == 6
    assert kernels.count_invalid(values[:0]) == 0
