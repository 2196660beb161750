"""Map stores through the store protocol: regeneration, append, resume after SIGKILL, repairs
and attribute mismatches."""

import os
import shutil
from functools import partial

import numpy as np
import pytest
import xarray as xr
import zarr

from ensemble import generators, pipeline, spectra, store
from ensemble.ensembles import Generated, MapStore

from .kill import run_and_kill

NSIDE, LMAX = 16, 47


def make_generator(root_seed=11, **settings):
    return spectra.gaussian_si(nside=NSIDE, fwhm_arcmin=30.0, root_seed=root_seed, **settings)


def planted():
    return spectra.planted(nside=NSIDE, fwhm_arcmin=30.0, root_seed=3, strength=1.0)


def build(path, sims, chunk_size=8, gen=None, observed=None, **kwargs):
    ensemble = Generated(gen or make_generator(), sims, observed)
    return pipeline.simulate(ensemble, path, chunk_size=chunk_size, **kwargs)


def arrays(path):
    """Every array of a store, read in full."""
    return {name: arr[...] for name, arr in zarr.open_group(path, mode="r").arrays()}


def assert_same_store(a, b):
    x, y = arrays(a), arrays(b)
    assert sorted(x) == sorted(y)
    for name in x:
        assert x[name].dtype == y[name].dtype and np.array_equal(x[name], y[name]), name


def test_store_layout_and_regeneration(tmp_path):
    path = tmp_path / "maps.zarr"
    build(path, range(64), observed=(planted(), 0))
    ds = xr.open_zarr(path, consolidated=False)
    assert ds.maps.dims == ("sim", "field", "cell_ids") and ds.maps.dtype == np.float32
    assert ds.maps.data.chunksize == (8, 3, 12 * NSIDE**2)
    assert {k: ds.cell_ids.attrs[k] for k in ("grid_name", "level", "indexing_scheme")} == {
        "grid_name": "healpix", "level": 4, "indexing_scheme": "ring"}
    assert list(ds.field.values) == ["u", "u_theta", "u_phi"]
    assert ds.attrs["root_seed"] == 11 and "software" in ds.attrs and "created" in ds.attrs
    np.testing.assert_array_equal(ds.sim.values, np.arange(64))
    # sim 37 regenerated alone equals sim 37 of the stored ensemble, bit for bit after float32
    np.testing.assert_array_equal(ds.maps.sel(sim=37).values, make_generator().draw(37).astype(np.float32))
    np.testing.assert_array_equal(ds.observed.values, planted().draw(0).astype(np.float32))
    assert ds.observed.attrs["generator"] == "PlantedAnisotropy"
    assert not list(tmp_path.glob("maps.zarr.*")), "no lock or temporary folder is left beside the store"


def test_append_equals_building_at_once(tmp_path):
    build(tmp_path / "once.zarr", range(128))
    first = build(tmp_path / "grown.zarr", range(60))  # a partial last chunk
    appended = build(tmp_path / "grown.zarr", range(60, 128))
    assert len(first) == 8 and appended == list(range(56, 128, 8))  # the partial chunk is rewritten whole
    assert_same_store(tmp_path / "once.zarr", tmp_path / "grown.zarr")
    with pytest.raises(store.StoreMismatch, match="gap"):
        build(tmp_path / "grown.zarr", range(130, 140))


def test_kill_while_growing_the_store_is_repaired(tmp_path):
    build(tmp_path / "once.zarr", range(24))
    path = tmp_path / "grown.zarr"
    build(path, range(16))
    zarr.open_array(path / "sim", mode="r+").resize((24,))  # killed while growing: only `sim` grown
    assert build(path, range(24)) == [16]
    assert_same_store(tmp_path / "once.zarr", path)


def test_a_table_killed_before_its_ids_were_written_is_completed(tmp_path):
    build(tmp_path / "once.zarr", range(24))
    path = tmp_path / "killed.zarr"
    build(path, range(24))
    group = zarr.open_group(path, mode="r+")
    for name in ("sim", "complete", "maps"):  # as created, before the ids were appended
        group[name].resize((0, *group[name].shape[1:]))
    assert build(path, range(24)) == [0, 8, 16]
    assert_same_store(tmp_path / "once.zarr", path)


def test_a_large_table_is_created_in_few_files(tmp_path):
    """Creating the table of 100,000 sims writes its ids in two files and no flag or data."""
    path = tmp_path / "large.zarr"
    table = store.open_table(path, None, partial(store.map_template, NSIDE, "uK"), range(100_000), chunk=8, attrs={},
                             label="large")
    assert table.sims.size == 100_000 and not table.complete.any() and len(table.pending()) == 12_500
    chunks = {name: [p for p in (path / name).rglob("*") if p.is_file() and p.name != "zarr.json"]
              for name in ("sim", "complete", "maps")}
    assert [len(chunks[name]) for name in ("sim", "complete", "maps")] == [2, 0, 0], chunks


def test_a_store_rebuilt_at_its_path_is_written_with_its_own_layout(tmp_path):
    """A run's tasks open the table's arrays once; the next run at the same path, in the same
    process, opens its own."""
    path = tmp_path / "maps.zarr"
    build(path, range(16), chunk_size=8)
    shutil.rmtree(path)
    build(path, range(12), chunk_size=4)
    build(tmp_path / "once.zarr", range(12), chunk_size=4)
    assert_same_store(tmp_path / "once.zarr", path)
    assert zarr.open_array(path / "maps").chunks[0] == 4


def test_chunks_are_written_in_the_stored_order_of_dims(tmp_path):
    path = tmp_path / "maps.zarr"
    table = store.open_table(path, None, partial(store.map_template, NSIDE, "uK"), range(16), chunk=8, attrs={},
                             label="maps")
    maps = np.random.default_rng(0).standard_normal((8, 3, 12 * NSIDE**2)).astype(np.float32)
    transposed = xr.Dataset({"maps": (("cell_ids", "sim", "field"), maps.transpose(2, 0, 1))})
    table.chunks().write(transposed, 8, 16)
    np.testing.assert_array_equal(zarr.open_array(path / "maps")[8:], maps)
    assert store.Table(path, None).complete.tolist() == [False] * 8 + [True] * 8


def test_arbitrary_ids_with_gaps_append_and_resume(tmp_path):
    ids = [0, 1, 2, 4, 7, 8, 9, 12, 13, 20]  # gaps, as FFP10's missing CMB 00970
    path = tmp_path / "gaps.zarr"
    build(path, ids[:6], chunk_size=4)
    zarr.open_array(path / "complete", mode="r+")[4:6] = False  # an interrupted last chunk
    assert build(path, ids, chunk_size=4) == [4, 8]  # the unfinished chunk and the new one
    ds = MapStore(path)
    np.testing.assert_array_equal(ds.sims, ids)
    for sim in (4, 9, 20):
        np.testing.assert_array_equal(ds.draw_batch([sim])[0], make_generator().draw(sim).astype(np.float32))
    assert build(path, [20, 4, 31], chunk_size=4) == [8]  # only 31 is new: appended at the end
    assert MapStore(path).sims.tolist() == [*ids, 31]
    with pytest.raises(ValueError, match="unique; repeated: \\[3\\]"):
        build(tmp_path / "dup.zarr", [1, 3, 3])


@pytest.mark.parametrize("settings, key", [({"fwhm_arcmin": 60.0}, "model_cl_sha256"),
                                           ({"pixwin": True}, "model_cl_sha256"),
                                           ({"root_seed": 12}, "root_seed"),
                                           ({"spectrum": "planck2018"}, "model_cl_sha256")])
def test_every_parameter_of_the_maps_is_checked_on_append(tmp_path, settings, key):
    """Appending maps made with another parameter is refused, whichever the parameter: the
    check comes from the generator's own attributes (a pixel window changes tr W1 by 13%)."""
    path = tmp_path / "maps.zarr"
    build(path, range(8))
    other = spectra.gaussian_si(nside=NSIDE, **{"fwhm_arcmin": 30.0, "root_seed": 11, **settings})
    with pytest.raises(store.StoreMismatch, match=rf"map store {path}: {key}( \(.*\))? is .* in the store but the run"):
        build(path, range(16), gen=other)
    assert zarr.open_group(path)["sim"].shape == (8,), "nothing appended"


def test_a_changed_hash_names_the_settings_it_stands_for(tmp_path):
    path = tmp_path / "maps.zarr"
    build(path, range(8))
    with pytest.raises(store.StoreMismatch, match=r"model_cl_sha256 \(the spectrum of the maps, .*fwhm_arcmin"):
        build(path, range(8), gen=spectra.gaussian_si(nside=NSIDE, fwhm_arcmin=45.0, root_seed=11))


def test_lost_observed_map_is_rewritten_and_another_one_refused(tmp_path):
    path = tmp_path / "maps.zarr"
    build(path, range(8), observed=(planted(), 0))
    expect = arrays(path)["observed"]
    for chunk in (path / "observed" / "c").rglob("*"):
        if chunk.is_file():
            chunk.unlink()  # the chunk was lost: reads as NaN
    assert np.isnan(arrays(path)["observed"]).all()
    build(path, range(8), observed=(planted(), 0))
    np.testing.assert_array_equal(arrays(path)["observed"], expect)
    observed = zarr.open_array(path / "observed", mode="r+")
    observed.attrs.put({k: v for k, v in observed.attrs.items() if k != "observed_sha256"})  # a write cut short
    build(path, range(8), observed=(planted(), 0))
    assert store.observed_map(path) is not None and zarr.open_array(path / "observed").compressors == ()
    assert "_FillValue" in observed.attrs and not [k for k in store.observed_map(path)[1] if k.startswith("_")]
    with pytest.raises(store.StoreMismatch, match="another observed map"):
        build(path, range(8), observed=(planted(), 1))


def test_a_map_store_holding_nothing_yet_is_replaced_by_a_run_of_other_settings(tmp_path):
    """A first run that failed before writing anything (an observed file without a beam) does
    not tie the store to its settings; once it holds an observed map, other settings are refused."""
    path = tmp_path / "maps.zarr"
    template = partial(store.map_template, NSIDE, "K")

    def reopen(beam):
        return store.open_table(path, None, template, range(4), chunk=1, attrs={"beam": beam}, label="map store")

    with store.writing(path):
        reopen("none given")
        assert reopen("5 arcmin").sims.tolist() == [0, 1, 2, 3]
        assert zarr.open_group(path).attrs["beam"] == "5 arcmin"
        store.write_observed_map(path, np.zeros((3, 12 * NSIDE**2)), {})
        with pytest.raises(store.StoreMismatch, match="beam"):
            reopen("60 arcmin")


def test_a_map_store_still_being_written_is_named_as_such(tmp_path):
    path = tmp_path / "maps.zarr"
    template = partial(store.map_template, NSIDE, "K")
    with store.writing(path):
        store.open_table(path, None, template, range(4), chunk=1, attrs={}, label="map store")
        with pytest.raises(ValueError, match=r"4 sims are not written .* being written by pid \d+ on host"):
            MapStore(path)
    with pytest.raises(ValueError, match="rerun the command that builds it"):
        MapStore(path)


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
from ensemble.compute import Executor
test_store.build({path!r}, range(128), gen=gen, executor=Executor(num_threads=2, progress=False))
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
    written = build(path, range(128))  # the killed writer's lock is stale: taken over
    assert sorted(written) == pending  # finished chunks are not recomputed
    build(tmp_path / "once.zarr", range(128))
    assert_same_store(tmp_path / "once.zarr", path)


def test_generator_attrs_record_every_parameter():
    gen = spectra.planted(nside=NSIDE, fwhm_arcmin=30.0, root_seed=3, strength=0.5)
    attrs = gen.attrs()
    assert attrs["generator"] == "PlantedAnisotropy" and attrs["anisotropy_strength"] == 0.5
    assert {"nside", "lmax", "root_seed", "spectrum", "units", "model_cl_sha256"} <= set(attrs)
    assert generators.build_generator("planted", nside=NSIDE, fwhm_arcmin=30.0, root_seed=3,
                                      strength=0.5).attrs() == attrs
    with pytest.raises(ValueError, match=r"generator 'planted': .*strenght.*its parameters: .*strength"):
        generators.build_generator("planted", nside=NSIDE, strenght=0.5)
    with pytest.raises(ValueError, match="unknown generator kind 'nope'"):
        generators.build_generator("nope", nside=NSIDE)


def test_a_map_store_path_that_is_a_file_or_missing_is_named(tmp_path):
    (tmp_path / "maps.zarr").write_text("not a store")
    with pytest.raises(ValueError, match=rf"map store {tmp_path / 'maps.zarr'}: is a file, not a map store"):
        MapStore(tmp_path / "maps.zarr")
    with pytest.raises(FileNotFoundError, match=rf"map store {tmp_path / 'none.zarr'}: not found"):
        MapStore(tmp_path / "none.zarr")


def test_a_chunk_of_fill_values_is_written_and_not_taken_for_lost(tmp_path):
    """A chunk whose values all equal the fill value (NaN, 0) is written all the same, so that a
    chunk file missing is always a lost chunk (zarr skips such chunks by default)."""
    path = tmp_path / "t.zarr"

    def template():
        return xr.Dataset({"x": (("sim", "k"), np.zeros((0, 3))), "n": ("sim", np.zeros(0, np.int64))},
                          coords={"sim": np.zeros(0, np.int64)})

    with store.writing(path, kind="result"):
        chunks = store.open_table(path, "g/sims", template, range(4), chunk=2, attrs={}, label="t").chunks()
        chunks.write(xr.Dataset({"x": (("sim", "k"), np.full((2, 3), np.nan)), "n": ("sim", np.zeros(2, np.int64))}),
                     0, 2)
        chunks.write(xr.Dataset({"x": (("sim", "k"), np.ones((2, 3))), "n": ("sim", np.ones(2, np.int64))}), 2, 4)
    assert (path / "g" / "sims" / "x" / "c" / "0" / "0").is_file() and store.Table(path, "g/sims").lost() == {}
    (path / "g" / "sims" / "n" / "c" / "1").unlink()
    assert store.Table(path, "g/sims").lost() == {1: ["n"]}


def test_what_workers_get_names_stores_by_absolute_paths(tmp_path, monkeypatch):
    """A config's relative store paths are the client's: the chunk writers and map reads that
    go to workers (which run in other folders) hold them absolute."""
    monkeypatch.chdir(tmp_path)
    gen = generators.GaussianSI(generators.toy_spectrum(23), 8, root_seed=3)
    pipeline.simulate(Generated(gen, range(4), (gen, 99)), "maps.zarr")
    maps, chunks = MapStore("maps.zarr"), store.Table("maps.zarr", None).chunks()
    (tmp_path / "elsewhere").mkdir()
    monkeypatch.chdir(tmp_path / "elsewhere")
    assert chunks.path == str(tmp_path / "maps.zarr") and str(maps.path) == "maps.zarr"
    np.testing.assert_array_equal(maps.draw_batch([1]), gen.draw_batch([1], dtype=np.float32))


def test_a_new_group_is_written_as_xarray_writes_it(tmp_path):
    """Groups made in memory and written one file per key hold the files, byte for byte, of
    xarray's own zarr write, with encodings, text coordinates and attrs."""
    ds = xr.Dataset({"a": (("sim", "nu"), np.arange(6.0).reshape(2, 3), {"units": "1"}),
                     "n": ("sim", np.array([3, 4]))},
                    coords={"sim": [5, 7], "component": ("component", np.array(["a", "b"]))}, attrs={"k": [1, 2]})
    ds = store._text_coords(ds)
    encoding = {"a": {"chunks": (1, 3)}}
    uneven = ds.assign(n=ds.n.chunk({"sim": 2})).assign(a=ds.a.chunk({"sim": 1}))  # (no Dataset.chunks)
    for name, data in (("numpy", ds), ("dask", ds.chunk({"sim": 1})), ("uneven", uneven)):
        store._write_new(data, tmp_path / name, encoding=encoding)
        data.to_zarr(tmp_path / f"{name}-xarray", mode="w", consolidated=False, zarr_format=3, encoding=encoding)
        theirs = tmp_path / f"{name}-xarray"
        files = sorted(p.relative_to(theirs) for p in theirs.rglob("*") if p.is_file())
        assert len(files) > 5
        assert sorted(p.relative_to(tmp_path / name) for p in (tmp_path / name).rglob("*") if p.is_file()) == files
        assert all((tmp_path / name / f).read_bytes() == (theirs / f).read_bytes() for f in files), name


def test_a_new_group_of_dask_data_computed_by_worker_processes_is_written(tmp_path):
    """Dask-backed data computed on a cluster's worker processes reach the files (in memory,
    the workers would fill their own copies of the store)."""
    from distributed import Client, LocalCluster

    ds = xr.Dataset({"a": ("sim", np.arange(4.0))}).chunk({"sim": 2})
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster):
        store._write_new(ds, tmp_path / "new")
    assert np.array_equal(xr.open_zarr(tmp_path / "new", consolidated=False).a.values, np.arange(4.0))
