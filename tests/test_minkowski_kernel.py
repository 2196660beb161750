"""V0, V1, V2 of the fused kernel against an independent per-threshold numpy implementation, and
the selection of statistics: asking for them leaves every other statistic unchanged, bit for bit."""

import numpy as np
import pytest
import xarray as xr
from hypothesis import given, settings
from hypothesis import strategies as st

from ensemble import masks, sphere, statistics
from ensemble.conventions import ALL_FIELDS, FIELDS

MINKOWSKI = ("V0", "V1", "V2")


def numpy_functionals(maps, mask, nu, dnu):
    """V0, V1, V2 ``(nnu,)`` each from maps ``(6, npix)`` [u, u_θ, u_φ, u_θθ, u_φφ, u_θφ], one
    masked pass per threshold, written from METHOD.md §10."""
    u, gt, gp, h11, h22, h12 = (np.asarray(m, dtype=np.float64)[mask] for m in maps)
    std = u.std()
    x, gt, gp, h11, h22, h12 = (u - u.mean()) / std, gt / std, gp / std, h11 / std, h22 / std, h12 / std
    grad = np.hypot(gt, gp)
    domega = 4 * np.pi / mask.size
    area = mask.sum() * domega
    v0, v1, v2 = (np.zeros(len(nu)) for _ in range(3))
    for i, level in enumerate(nu):
        v0[i] = np.sum(x >= level) * domega / area
        inside = (x - level >= -dnu / 2) & (x - level < dnu / 2) & (grad > 0)
        g = grad[inside]
        kappa = (2 * gt * gp * h12 - gt**2 * h22 - gp**2 * h11)[inside] / g**2
        v1[i] = np.sum(domega * g / dnu) / (4 * area)
        v2[i] = np.sum(domega * kappa / dnu) / (2 * np.pi * area)
    return v0, v1, v2


def random_maps(seed, nside, keep):
    rng = np.random.default_rng(seed)
    npix = sphere.nside_to_npix(nside)
    maps = rng.standard_normal((6, npix)) * np.array([1.0, 3.0, 2.0, 5.0, 4.0, 3.0])[:, None] + 0.3
    mask = rng.random(npix) < keep
    mask[rng.integers(npix)] = True
    return maps, mask


def assert_functionals_equal_reference(maps, mask, nu, dnu):
    footprint = masks.Footprint(mask, weights_method="uniform")
    thresholds = statistics.Thresholds(tuple(nu), dnu)
    try:
        ds = statistics.measure(maps, footprint, thresholds, statistics=MINKOWSKI, directions_nside=None)
    except ValueError as err:  # an empty or one-pixel bin: refused, as for alpha
        assert "no unmasked pixel" in str(err) or "not positive definite" in str(err)
        return
    for name, ref in zip(MINKOWSKI, numpy_functionals(maps, mask, nu, dnu)):
        np.testing.assert_allclose(ds[name].values, ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max(), err_msg=name)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), nside=st.sampled_from([4, 8, 16]), keep=st.floats(0.2, 1.0),
       n_nu=st.integers(1, 30), dnu=st.floats(0.05, 1.0), lo=st.floats(-2.0, 0.0), step=st.floats(0.05, 0.4),
       uneven=st.booleans(), dtype=st.sampled_from([np.float32, np.float64]), tiled=st.booleans())
def test_functionals_equal_per_threshold_reference(seed, nside, keep, n_nu, dnu, lo, step, uneven, dtype, tiled):
    """tiled: bins as wide as their spacing (evenly tiled ones are placed by their bin coordinate)."""
    maps, mask = random_maps(seed, nside, keep)
    steps = step * (np.random.default_rng(seed).uniform(0.2, 1.8, n_nu) if uneven else np.ones(n_nu))
    nu = lo + np.concatenate([[0.0], np.cumsum(steps[1:])])
    assert_functionals_equal_reference(maps.astype(dtype), mask, nu, step if tiled else dnu)


@pytest.mark.parametrize("keep", [1.0, 0.8])
def test_functionals_on_long_rings_equal_reference(keep):
    maps, mask = random_maps(5, 128, keep)
    assert_functionals_equal_reference(maps, mask, np.linspace(-2, 2, 33), 0.125)


def test_v1_is_the_trace_per_unit_area():
    maps, mask = random_maps(2, 16, 0.7)
    footprint = masks.Footprint(mask)
    ds = statistics.measure(maps, footprint, statistics.Thresholds.uniform(-1, 1, 5), statistics=("V1", "trace"))
    np.testing.assert_array_equal(ds.V1.values, ds.trace.values * (4 * np.pi / (mask.sum() * footprint.pixel_area)))


def test_asking_for_the_functionals_changes_nothing_else(galactic_footprint):
    maps, _ = random_maps(3, 128, 1.0)
    thresholds = statistics.Thresholds.uniform()
    default = statistics.measure(maps[:3].astype(np.float32), galactic_footprint, thresholds)
    both = statistics.measure(maps.astype(np.float32), galactic_footprint, thresholds,
                              statistics=(*statistics.select(), *MINKOWSKI))
    assert set(default.data_vars) == set(statistics.select()) and not set(MINKOWSKI) & set(default.data_vars)
    xr.testing.assert_identical(both.drop_vars(MINKOWSKI).drop_attrs(), default.drop_attrs())


def test_second_derivatives_are_taken_by_label_and_required():
    maps, mask = random_maps(4, 8, 1.0)
    footprint, thresholds = masks.Footprint(mask), statistics.Thresholds.uniform(-1, 1, 3)
    labelled = xr.DataArray(maps, dims=("field", "cell_ids"), coords={"field": list(ALL_FIELDS)})
    reference = statistics.measure(maps, footprint, thresholds, statistics=MINKOWSKI)
    shuffled = statistics.measure(labelled.isel(field=[5, 3, 0, 4, 1, 2]), footprint, thresholds, statistics=MINKOWSKI)
    xr.testing.assert_identical(shuffled.drop_attrs(), reference.drop_attrs())
    first = statistics.measure(maps[:3], footprint, thresholds, statistics=("V0", "V1"))
    np.testing.assert_array_equal(first.V0, reference.V0)
    with pytest.raises(ValueError, match=r"no field \['u_theta_theta', 'u_phi_phi', 'u_theta_phi'\].*needed by "
                                         r"\['V2'\]"):
        statistics.measure(labelled.sel(field=list(FIELDS)), footprint, thresholds, statistics=MINKOWSKI)
    with pytest.raises(ValueError, match=r"unknown statistics \['V3'\]"):
        statistics.measure(maps, footprint, thresholds, statistics=("V3",))


def test_invalid_second_derivative_is_named():
    maps, mask = random_maps(6, 8, 1.0)
    maps[4, 17] = np.nan
    with pytest.raises(ValueError, match=r"first: nan at field u_phi_phi, pixel 17"):
        statistics.measure(maps, masks.Footprint(mask), statistics.Thresholds.uniform(-1, 1, 3), statistics=MINKOWSKI)
