"""The labelled layer: numpy and dask inputs give identical numbers, dims and coordinates."""

import dask.array as da
import numpy as np
import pytest
import xarray as xr

from ensemble import masks, statistics


@pytest.fixture(scope="module")
def batch(si_generator):
    maps = si_generator.draw_batch(range(12)).astype(np.float32)
    return xr.DataArray(maps, dims=("sim", "field", "cells"), coords={"sim": np.arange(100, 112)})


@pytest.mark.parametrize("chunk", [1, 5, 12])
def test_dask_equals_numpy(batch, galactic_footprint, chunk):
    thresholds = statistics.Thresholds.uniform()
    eager = statistics.measure(batch, galactic_footprint, thresholds)
    lazy = statistics.measure(batch.chunk({"sim": chunk}), galactic_footprint, thresholds)
    assert lazy.alpha.chunks is not None
    xr.testing.assert_identical(lazy.compute().drop_attrs(), eager.drop_attrs())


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
