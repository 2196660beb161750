"""The labelled layer: numpy and dask inputs give identical numbers, dims and coordinates; maps
are taken by label; hostile values are errors that name the map and what is wrong."""

import dask.array as da
import numpy as np
import pytest
import xarray as xr

from ensemble import masks, sphere, statistics
from ensemble.conventions import FIELDS, PIXEL_DIM


@pytest.fixture(scope="module")
def batch(si_generator):
    maps = si_generator.draw_batch(range(12)).astype(np.float32)
    return xr.DataArray(maps, dims=("sim", "field", PIXEL_DIM), coords={"sim": np.arange(100, 112)})


@pytest.mark.parametrize("chunk", [1, 5, 12])
def test_dask_equals_numpy(batch, galactic_footprint, chunk):
    """The same numbers, coordinates and attrs: the maps' attrs go to the dataset, not to its
    statistics (α has no units of the maps)."""
    thresholds = statistics.Thresholds.uniform()
    maps = batch.assign_attrs(units="K_CMB")
    eager = statistics.measure(maps, galactic_footprint, thresholds)
    lazy = statistics.measure(maps.chunk({"sim": chunk}), galactic_footprint, thresholds)
    assert lazy.alpha.chunks is not None
    xr.testing.assert_identical(lazy.compute().drop_attrs(deep=False), eager.drop_attrs(deep=False))
    assert eager.attrs["units"] == "K_CMB" and "units" not in eager.alpha.attrs
    assert eager.tensor.attrs["units"] == "sr^(1/2)"
    assert {k: v for k, v in lazy.attrs.items() if k != "created"} == {
        k: v for k, v in eager.attrs.items() if k != "created"}


def test_layout_and_labels(batch, galactic_footprint):
    ds = statistics.measure(batch, galactic_footprint, statistics.Thresholds.uniform())
    assert ds.alpha.dims == ("sim", "nu")
    assert ds.tensor.dims == ("sim", "nu", "component")
    assert ds.M.dims == ("sim", "i", "j") and ds.axis.dims == ("sim", "xyz")
    assert ds.f.dims == ("sim", "direction") and ds.sizes["direction"] == 768
    assert list(ds.sim.values) == list(range(100, 112))
    assert ds.nu.attrs["dnu"] == pytest.approx(0.125)
    assert ds.attrs["fsky"] == pytest.approx(galactic_footprint.fsky)
    assert float(ds.alpha.sel(sim=105, nu=0.01, method="nearest")) == float(ds.alpha.isel(sim=5, nu=16))
    assert np.all((ds.alpha > 0) & (ds.alpha <= 1))
    np.testing.assert_allclose(np.linalg.norm(ds.axis, axis=-1), 1.0)


def test_single_map_has_no_sim_dim(batch, galactic_footprint):
    one = statistics.measure(batch.isel(sim=3).values, galactic_footprint, statistics.Thresholds.uniform())
    many = statistics.measure(batch, galactic_footprint, statistics.Thresholds.uniform())
    assert "sim" not in one.dims
    np.testing.assert_array_equal(one.alpha, many.alpha.isel(sim=3))


def test_fields_are_taken_by_label(batch, galactic_footprint):
    thresholds = statistics.Thresholds.uniform(-2, 2, 9)
    reference = statistics.measure(batch, galactic_footprint, thresholds, directions_nside=None)
    shuffled = batch.assign_coords(field=list(FIELDS)).isel(field=[2, 0, 1]).transpose(PIXEL_DIM, "sim", "field")
    again = statistics.measure(shuffled, galactic_footprint, thresholds, directions_nside=None)
    xr.testing.assert_identical(again.drop_attrs(), reference.drop_attrs())
    with pytest.raises(ValueError, match=r"no field \['u_phi'\].*needed by \['alpha'"):
        statistics.measure(batch.assign_coords(field=["u", "u_theta", "v"]), galactic_footprint, thresholds)
    with pytest.raises(ValueError, match=rf"expected dims \(sim, field=3, {PIXEL_DIM}\)"):
        statistics.measure(batch.rename({PIXEL_DIM: "cells"}), galactic_footprint, thresholds)


NSIDE = 16
IDS = np.arange(20, 24)


@pytest.fixture
def small():
    """Four unit-variance white-noise maps at Nside 16, with sim ids 20..23, and a full sky."""
    maps = np.random.default_rng(1).standard_normal((4, 3, sphere.nside_to_npix(NSIDE)))
    return maps, masks.Footprint.full_sky(NSIDE), statistics.Thresholds.uniform(-1, 1, 5)


def labelled(maps, chunk=None):
    da = xr.DataArray(maps, dims=("sim", "field", PIXEL_DIM), coords={"sim": IDS})
    return da if chunk is None else da.chunk({"sim": chunk})


@pytest.mark.parametrize("chunk", [None, 2])
def test_absurd_derivative_is_named(small, chunk):
    maps, footprint, thresholds = small
    maps[1, 1, 700] = 1e20  # sim 21, u_theta; D came out as -3e16 and alpha ~1e-16, stored
    with pytest.raises(ValueError, match=r"^sim 21: the D tensor M is not positive definite \(eigenvalues .*\); absurd "
                                         r"value u_theta = 1e\+20 at pixel 700 \(1e\+20 × the field's robust std"):
        statistics.measure(labelled(maps, chunk), footprint, thresholds).compute()


@pytest.mark.parametrize("chunk", [None, 2])
def test_absurd_field_value_is_named(small, chunk):
    maps, footprint, thresholds = small
    maps[1, 0, 33] = 1e20  # sim 21, u: every pixel but one in the central bin
    with pytest.raises(ValueError, match=r"^sim 21: no unmasked pixel falls in the threshold bin ν = -1 ± 0.25 "
                                         r"\(4 of 5 bins empty\); absurd value u = 1e\+20 at pixel 33") as err:
        statistics.measure(labelled(maps, chunk), footprint, thresholds).compute()
    assert "outside the field's range" not in str(err.value)


def test_singular_contour_tensor_is_refused(small):
    maps, footprint, _ = small
    one = maps[2]
    x = (one[0] - one[0].mean()) / one[0].std()
    top = np.sort(x)[-2:]
    dnu = 0.5 * (top[1] - top[0])  # the bin at the largest value holds that pixel alone
    thresholds = statistics.Thresholds((0.0, float(top[1])), dnu)
    with pytest.raises(ValueError, match=r"^the observed map: the contour Minkowski tensor W1 is not positive "
                                         r"definite at ν = .* \(alpha = .*, 1 pixels in the bin\); too few pixels"):
        statistics.measure(one, footprint, thresholds)


def test_errors_name_the_observed_map_or_the_label(small):
    maps, footprint, thresholds = small
    one = maps[0].copy()
    one[0, 100] = np.nan
    with pytest.raises(ValueError, match=r"^the observed map \(unmasked pixels\): 1 invalid value\(s\) \(1 NaN\) "
                                         r"in field \['u'\] \(first: nan at field u, pixel 100\)"):
        statistics.measure(one, footprint, thresholds)
    with pytest.raises(ValueError, match=r"^the SMICA map: no unmasked pixel falls in the threshold bin ν = 9"):
        statistics.measure(maps[0], footprint, statistics.Thresholds((0.0, 9.0), 0.1), what="the SMICA map")
    with pytest.raises(ValueError, match=r"^the observed map is constant over the mask"):
        statistics.measure(np.ones_like(maps[0]), footprint, thresholds)


@pytest.mark.parametrize("chunk", [None, 2, 3])
def test_errors_name_sim_ids_not_positions(small, chunk):
    maps, footprint, thresholds = small
    nan = maps.copy()
    nan[1, 2, 7] = np.nan
    with pytest.raises(ValueError, match=r"in sim \[21\] \(first: nan at sim 21, field u_phi, pixel 7\)"):
        statistics.measure(labelled(nan, chunk), footprint, thresholds).compute()
    clipped = maps.copy()
    clipped[2, 0] = np.clip(clipped[2, 0], -2.5, 2.5)  # sim 22 alone has no pixel in [2.75, 3.25)
    with pytest.raises(ValueError, match=r"^sim 22: no unmasked pixel falls in the threshold bin ν = 3 ± 0.25 "
                                         r"\(1 of 2 bins empty\); thresholds are outside the field's range"):
        statistics.measure(labelled(clipped, chunk), footprint, statistics.Thresholds((0.0, 3.0), 0.5)).compute()
    with pytest.raises(ValueError, match=r"^store X, sim 22 is constant over the mask"):
        flat = maps.copy()
        flat[2] = 1.0
        statistics.measure(labelled(flat, chunk), footprint, thresholds, what="store X").compute()


def test_results_own_their_direction_coordinates(small):
    """The direction grid is computed once per Nside, but each result holds its own lon and lat:
    editing one changes neither the next measurement nor its f(n)."""
    maps, footprint, thresholds = small
    first = statistics.measure(maps, footprint, thresholds, directions_nside=2)
    first.lon.values += 180.0
    grid = statistics.direction_grid(2)
    grid.vector.values[:] = 0.0
    again = statistics.measure(maps, footprint, thresholds, directions_nside=2)
    np.testing.assert_allclose(again.lon.values, (first.lon.values - 180.0))
    xr.testing.assert_identical(again.f, first.f.assign_coords(lon=again.lon))
    assert not np.shares_memory(again.lat.values, first.lat.values)


def test_without_directions_f_is_left_out(small):
    """Without directions f(n) is not measured (as in the default selection); a selection of f
    alone is an error that says why, not an IndexError."""
    maps, footprint, thresholds = small
    with pytest.raises(ValueError, match=r"nothing to measure: the statistics \['f'\] need directions"):
        statistics.measure(maps, footprint, thresholds, directions_nside=None, statistics=["f"])
    for names in (None, ["alpha", "f"]):
        ds = statistics.measure(maps, footprint, thresholds, directions_nside=None, statistics=names)
        assert "f" not in ds and "direction" not in ds.dims and "alpha" in ds
