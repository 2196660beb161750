"""Map stores: regeneration, append, resume after SIGKILL, attribute mismatches."""

import os

import numpy as np
import pytest
import zarr

from ensemble import generators, store

from .kill import run_and_kill

NSIDE, LMAX = 16, 47
EXPECT = {"nside": NSIDE, "lmax": LMAX, "fwhm_arcmin": 30.0, "units": "dimensionless"}


def make_generator(root_seed=11):
    from ensemble.beams import gaussian_beam

    return generators.GaussianSI(generators.toy_spectrum(LMAX), NSIDE, root_seed=root_seed,
                                 bl=gaussian_beam(30.0, LMAX, spin=2))


def build(path, sims, chunk_size=8, **kwargs):
    return store.build_map_store(path, make_generator(), sims, expect=EXPECT, chunk_size=chunk_size,
                                 progress=False, **kwargs)


def arrays(path):
    """Every array of a store, read in full."""
    group = zarr.open_group(path, mode="r")
    return {name: arr[...] for name, arr in group.arrays()}


def assert_same_store(a, b):
    x, y = arrays(a), arrays(b)
    assert sorted(x) == sorted(y)
    for name in x:
        assert x[name].dtype == y[name].dtype and np.array_equal(x[name], y[name]), name


def test_store_layout_and_regeneration(tmp_path):
    path = tmp_path / "maps.zarr"
    obs = generators.PlantedAnisotropy(generators.toy_spectrum(LMAX), NSIDE, 1.0, root_seed=3)
    build(path, range(64), observed=(obs.draw(0), obs.attrs()))
    ds = store.open_map_store(path, EXPECT)
    assert ds.maps.dims == ("sim", "field", "cells") and ds.maps.dtype == np.float32
    assert ds.maps.data.chunksize == (8, 3, 12 * NSIDE**2)
    assert ds.cells.attrs == {"grid_name": "healpix", "level": 4, "indexing_scheme": "ring"}
    assert list(ds.field.values) == ["u", "u_theta", "u_phi"]
    assert ds.attrs["root_seed"] == 11 and "software" in ds.attrs and "created" in ds.attrs
    np.testing.assert_array_equal(ds.sim.values, np.arange(64))
    # sim 37 regenerated alone equals sim 37 of the stored ensemble, bit for bit after float32
    alone = make_generator().draw(37).astype(np.float32)
    np.testing.assert_array_equal(ds.maps.sel(sim=37).values, alone)
    np.testing.assert_array_equal(ds.observed.values, obs.draw(0).astype(np.float32))
    assert ds.observed.attrs["generator"] == "PlantedAnisotropy"


def test_append_equals_building_at_once(tmp_path):
    build(tmp_path / "once.zarr", range(128))
    first = build(tmp_path / "grown.zarr", range(60))  # a partial last chunk
    appended = build(tmp_path / "grown.zarr", range(60, 128))
    assert len(first) == 8 and appended == list(range(56, 128, 8))  # the partial chunk is rewritten whole
    assert_same_store(tmp_path / "once.zarr", tmp_path / "grown.zarr")
    with pytest.raises(store.StoreMismatch, match="gap"):
        build(tmp_path / "grown.zarr", range(130, 140))


def test_kill_while_growing_the_store_is_resumed(tmp_path):
    build(tmp_path / "once.zarr", range(24))
    path = tmp_path / "grown.zarr"
    build(path, range(16))
    store._resize_sims(zarr.open_group(path, mode="r+"), 24)  # grown, the new ids never written
    assert build(path, range(24)) == [16]
    assert_same_store(tmp_path / "once.zarr", path)


def test_arbitrary_ids_with_gaps_append_and_resume(tmp_path):
    ids = [0, 1, 2, 4, 7, 8, 9, 12, 13, 20]  # gaps, as FFP10's missing CMB 00970
    path = tmp_path / "gaps.zarr"
    build(path, ids[:6], chunk_size=4)
    complete = zarr.open_array(path / "complete", mode="r+")
    complete[4:6] = False  # an interrupted last chunk
    assert build(path, ids, chunk_size=4) == [4, 8]  # the unfinished chunk and the new one
    ds = store.open_map_store(path, EXPECT)
    np.testing.assert_array_equal(ds.sim.values, ids)
    for sim in (4, 9, 20):
        np.testing.assert_array_equal(ds.maps.sel(sim=sim).values, make_generator().draw(sim).astype(np.float32))
    assert build(path, [20, 4, 31], chunk_size=4) == [8]  # only 31 is new: appended at the end
    assert store.open_map_store(path).sim.values.tolist() == [*ids, 31]
    with pytest.raises(ValueError, match="unique; repeated: \\[3\\]"):
        build(tmp_path / "dup.zarr", [1, 3, 3])


def test_single_writer_store_drops_an_unfinished_last_sim(tmp_path):
    path = tmp_path / "one.zarr"
    maps = make_generator().draw_batch([5, 9, 2], dtype=np.float32)
    group = store.open_sim_writer(path, NSIDE, {"generator": "test"}, expect=EXPECT)
    assert [store.append_sim(group, s, m) for s, m in zip([5, 9], maps)] == [0, 1]
    store._resize_sims(group, 3)  # a writer killed after growing the store, before the maps
    group = store.open_sim_writer(path, NSIDE, {"generator": "test"}, expect=EXPECT)
    assert group["sim"].shape == (2,)
    group["sim"].resize((3,))  # killed while growing: `sim` grown, `complete` and `maps` not
    group = store.open_sim_writer(path, NSIDE, {"generator": "test"}, expect=EXPECT)
    assert {name: arr.shape[0] for name, arr in group.arrays() if name not in ("cells", "field")} == {
        "sim": 2, "maps": 2, "complete": 2}
    store.append_sim(group, 2, maps[2])
    ds = store.open_map_store(path, EXPECT)
    assert ds.sim.values.tolist() == [5, 9, 2] and ds.maps.data.chunksize[0] == 1
    np.testing.assert_array_equal(ds.maps.values, maps)
    with pytest.raises(store.StoreMismatch, match="generator is 'test' in the store"):
        store.open_sim_writer(path, NSIDE, {"generator": "other"}, expect=EXPECT)
    zarr.open_array(path / "complete", mode="r+")[1] = False
    with pytest.raises(store.StoreMismatch, match="unfinished sims before finished ones"):
        store.open_sim_writer(path, NSIDE, {"generator": "test"}, expect=EXPECT)


@pytest.mark.parametrize("key, value", [("nside", 32), ("lmax", 40), ("fwhm_arcmin", 60.0), ("units", "uK")])
def test_mismatched_attributes_are_errors(tmp_path, key, value):
    path = tmp_path / "maps.zarr"
    build(path, range(8))
    want = {**EXPECT, key: value}
    with pytest.raises(store.StoreMismatch) as err:
        store.open_map_store(path, want)
    message = str(err.value)
    assert str(path) in message and key in message and repr(EXPECT[key]) in message and repr(value) in message
    with pytest.raises(store.StoreMismatch, match=key):
        store.build_map_store(path, make_generator(), range(16), expect=want, progress=False)


def test_other_generator_seed_is_an_error(tmp_path):
    path = tmp_path / "maps.zarr"
    build(path, range(8))
    with pytest.raises(store.StoreMismatch, match="root_seed is 11 in the store but the run asks for 12"):
        store.build_map_store(path, make_generator(12), range(16), expect=EXPECT, progress=False)


SLOW_BUILD = """
import sys, time
sys.path.insert(0, {root!r})
from tests import test_store

gen = test_store.make_generator()
draw_batch = gen.draw_batch


def slow(sims, **kwargs):
    time.sleep(0.15)
    return draw_batch(sims, **kwargs)


gen.draw_batch = slow
test_store.store.build_map_store({path!r}, gen, range(128), expect=test_store.EXPECT, chunk_size=8,
                                 num_threads=2, progress=False)
"""


def test_resume_after_sigkill(tmp_path):
    path = tmp_path / "maps.zarr"
    script = SLOW_BUILD.format(root=os.path.dirname(os.path.dirname(__file__)), path=str(path))
    run_and_kill(script, path, complete_at_least=40)
    complete = zarr.open_array(path / "complete", mode="r")[:]
    assert 40 <= complete.sum() < 128, "the kill must land mid-build"
    pending = [lo for lo, _ in store.pending_chunks(complete, 8)]
    # tear an unfinished chunk by hand: a rerun must rewrite it whole
    zarr.open_array(path / "maps", mode="r+")[pending[0]:pending[0] + 3] = 7.0
    written = build(path, range(128))
    assert sorted(written) == pending  # finished chunks are not recomputed
    build(tmp_path / "once.zarr", range(128))
    assert_same_store(tmp_path / "once.zarr", path)
