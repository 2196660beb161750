"""Ensemble measurement: chunking-, scheduler- and storage-independent results; append; groups."""

import numpy as np
import pytest
import xarray as xr

from ensemble import generators, masks, pipeline, statistics, store
from ensemble.compute import Executor
from ensemble.ensembles import Generated, MapStore
from ensemble.measurement import MAX_MAPS, MeasurementSpec, labelled, measure_batch

NSIDE, LMAX, NSIM = 32, 95, 64
THRESHOLDS = statistics.Thresholds.uniform(-2, 2, 17)


def make_generator(root_seed=2026):
    return generators.GaussianSI(generators.toy_spectrum(LMAX), NSIDE, root_seed=root_seed)


@pytest.fixture(scope="module")
def footprint():
    return masks.Footprint(masks.galactic_cut(NSIDE, 12.7), name="galcut")


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    with LocalCluster(processes=True, n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as c:
        yield c


def stream(path, footprint, sims=range(NSIM), thresholds=THRESHOLDS, observed=None, executor=None, **kwargs):
    return pipeline.measure(Generated(make_generator(), sims, observed), path, MeasurementSpec(footprint, thresholds),
                            executor=executor or Executor(progress=False), **kwargs)


def values(path, group="default", names=("alpha", "D", "tensor", "M", "f")):
    ds = store.open_dataset(path, f"{group}/sims")
    return {name: ds[name].values for name in names} | {"sim": ds.sim.values, "complete": ds.complete.values}


def assert_identical(a, b):
    for name in a:
        assert np.array_equal(a[name], b[name]), name


def test_results_do_not_depend_on_chunking_or_scheduler(tmp_path, footprint, client):
    reference = None
    for label, chunk, executor in [("c8", 8, Executor(num_threads=1, progress=False)),
                                   ("c16", 16, Executor(num_threads=2, progress=False)), ("c64", 64, None),
                                   ("cluster16", 16, Executor(client, progress=False))]:
        path = tmp_path / f"{label}.zarr"
        stream(path, footprint, chunk_size=chunk, executor=executor)
        got = values(path)
        assert got["complete"].all() and np.array_equal(got["sim"], np.arange(NSIM))
        reference = reference or got
        assert_identical(reference, got)
    # an independent route: the statistics layer on the float32 maps drawn in one batch
    maps = make_generator().draw_batch(range(NSIM)).astype(np.float32)
    direct = statistics.measure(maps, footprint, THRESHOLDS)
    np.testing.assert_array_equal(reference["alpha"], direct.alpha.values)
    np.testing.assert_array_equal(reference["D"], direct.D.values)


def test_a_batch_is_measured_in_parts_as_at_once(footprint):
    """measure_batch draws and measures MAX_MAPS maps at a time: the same Dataset as one
    measurement of every map, and the template has its structure without sims."""
    spec = MeasurementSpec(footprint, THRESHOLDS)
    ids = np.arange(5, 5 + 2 * MAX_MAPS + 3)
    parts = measure_batch(ids, Generated(make_generator(), ids), spec)
    whole = spec.measure(labelled(make_generator().draw_batch(ids).astype(np.float32), ids))
    xr.testing.assert_equal(parts, whole)
    assert parts.attrs.keys() == whole.attrs.keys()
    template = spec.template(NSIDE)
    assert template.sizes["sim"] == 0 and list(template.data_vars) == list(whole.data_vars)
    for name, var in whole.variables.items():
        assert (template[name].dims, template[name].dtype) == (var.dims, var.dtype), name


def test_tasks_join_consecutive_chunks():
    """Tasks are whole consecutive chunks, up to the task size, and at least one per worker."""
    chunks = [(0, 8), (8, 16), (16, 24), (24, 32), (32, 40), (48, 56), (56, 64)]
    assert pipeline.joined_chunks(chunks, 16, 1) == [(0, 16), (16, 32), (32, 40), (48, 64)]
    assert pipeline.joined_chunks(chunks, 32, 1) == [(0, 32), (32, 40), (48, 64)]
    assert pipeline.joined_chunks(chunks, 32, 4) == [(0, 8), (8, 16), (16, 24), (24, 32), (32, 40), (48, 56),
                                                     (56, 64)]
    assert pipeline.joined_chunks([(0, 64), (64, 100)], 32, 1) == [(0, 64), (64, 100)]
    assert pipeline.joined_chunks([], 32, 2) == []


def test_stored_equals_streamed(tmp_path, footprint, client):
    maps = tmp_path / "maps.zarr"
    pipeline.simulate(Generated(make_generator(), range(NSIM)), maps, chunk_size=16,
                      executor=Executor(client, progress=False))
    pipeline.measure(MapStore(maps), tmp_path / "stored.zarr", MeasurementSpec(footprint, THRESHOLDS),
                     executor=Executor(progress=False))
    stream(tmp_path / "streamed.zarr", footprint, chunk_size=16)
    assert_identical(values(tmp_path / "stored.zarr"), values(tmp_path / "streamed.zarr"))


def test_append_resume_and_observed(tmp_path, footprint):
    path = tmp_path / "results.zarr"
    planted = generators.PlantedAnisotropy(generators.toy_spectrum(LMAX), NSIDE, 2.0, root_seed=5)
    assert len(stream(path, footprint, range(40), chunk_size=16, observed=(planted, 0))) == 3
    # interrupted: the last chunk was never marked complete
    import zarr

    zarr.open_array(path / "default" / "sims" / "complete", mode="r+")[32:40] = False
    # and a later run was killed after growing `sim`, before writing the new ids
    zarr.open_array(path / "default" / "sims" / "sim", mode="r+").resize((50,))
    again = stream(path, footprint, range(NSIM), chunk_size=16)
    assert again == [32, 48]  # only the unfinished and the new chunks
    stream(tmp_path / "once.zarr", footprint, chunk_size=16)
    assert_identical(values(tmp_path / "once.zarr"), values(path))
    obs = store.open_dataset(path, "default/observed")
    direct = statistics.measure(planted.draw(0).astype(np.float32), footprint, THRESHOLDS)
    np.testing.assert_array_equal(obs.alpha.values, direct.alpha.values)
    # the planted anisotropy is an outlier of the SI ensemble in D
    assert float(obs.D) > np.percentile(store.open_dataset(path, "default/sims").D.values, 95)


def test_other_thresholds_need_another_group(tmp_path, footprint):
    path = tmp_path / "results.zarr"
    stream(path, footprint, range(16))
    other = statistics.Thresholds.uniform(-1, 1, 9)
    with pytest.raises(store.StoreMismatch, match=r"group 'default': nu is .* but the run asks for"):
        stream(path, footprint, range(16), thresholds=other)
    full = masks.Footprint.full_sky(NSIDE)
    with pytest.raises(store.StoreMismatch, match="mask is .galcut. in the store but the run asks for .full-sky."):
        stream(path, full, range(16))
    stream(path, full, range(16), thresholds=other, group="fullsky-9")
    ds = store.open_dataset(path, "fullsky-9/sims")
    direct = statistics.measure(make_generator().draw_batch(range(16)).astype(np.float32), full, other)
    np.testing.assert_array_equal(ds.alpha.values, direct.alpha.values)
    np.testing.assert_array_equal(ds.nu.values, other.values)
