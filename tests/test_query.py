"""`ensemble infer` and `ensemble query`: the stored inference equals `inference.infer` on the
same data, which reads only what it infers, lazily; selections by label return the right rows,
and hostile selections are one-line errors."""

import json
import re
import shutil

import dask
import dask.array as da
import numpy as np
import pytest
import xarray as xr
import yaml
import zarr

from ensemble import cli, inference, query

NSIDE, NSIM, GROUP = 32, 60, "galcut-17"


def build_store(tmp_path):
    """A map store and a result store (Nside 32, 60 SI sims, a planted-anisotropy 'observed'
    map, 17 thresholds, the 78% Galactic cut) made by `ensemble simulate` and `ensemble measure`."""
    run = {
        "generator": {"kind": "gaussian-si", "nside": NSIDE, "fwhm_arcmin": 120.0, "root_seed": 7},
        "simulate": {"store": str(tmp_path / "maps.zarr"), "sims": {"start": 0, "stop": NSIM}, "chunk_size": 20,
                     "observed": {"kind": "planted", "root_seed": 1, "params": {"strength": 1.0}}},
        "measure": {"results": str(tmp_path / "results.zarr"), "group": GROUP,
                    "thresholds": {"start": -2.0, "stop": 2.0, "num": 17},
                    "mask": {"kind": "galactic-cut", "latitude_deg": 12.7}, "directions_nside": 4},
    }
    config = tmp_path / "run.yaml"
    config.write_text(yaml.safe_dump(run))
    assert cli.main(["simulate", str(config), "--quiet"]) == 0
    assert cli.main(["measure", str(config), "--quiet"]) == 0
    return config, tmp_path / "results.zarr"


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    config, results = build_store(tmp_path_factory.mktemp("query"))
    assert cli.main(["infer", str(config), "--quiet"]) == 0
    return config, results


def in_memory(results, group=GROUP):
    return query.open_part(results, group, "observed").load(), query.open_part(results, group, "sims").load()


def assert_same(stored, expected):
    assert set(stored.data_vars) == set(expected.data_vars)
    for name in expected.data_vars:
        assert np.array_equal(stored[name].values, expected[name].values, equal_nan=True), name
    for name in ("pvalue_estimator", "limits_method", "nsim", "nu_min", "nu_max"):
        assert stored[name].values == expected[name].values, name


def test_infer_writes_what_infer_computes(built):
    config, results = built
    stored = query.open_part(results, GROUP, "inference").load()
    assert_same(stored, inference.infer(*in_memory(results)))
    attrs = stored.attrs
    assert attrs["infer_estimator"] == "add-one" and attrs["infer_nu_range"] == [-2.0, 2.0]
    assert attrs["results_store"] == f"{results}/{GROUP}" and "config_hash" in attrs and "created" in attrs
    sims_attrs = query.open_part(results, GROUP, "sims").attrs
    assert attrs["results_created"] == sims_attrs["created"] and attrs["mask"] == sims_attrs["mask"]
    assert attrs["observed_generator"] == "PlantedAnisotropy"
    assert float(stored.alpha_calibrated_p) < 0.05  # the planted anisotropy is seen


def test_infer_options_from_the_command_line(built, tmp_path):
    _, results = built
    copy = shutil.copytree(results, tmp_path / "copy.zarr")
    assert cli.main(["infer", str(copy), "--estimator", "exact", "--nu-range", "-1", "1", "--quiet"]) == 0
    stored = query.open_part(copy, None, "inference").load()
    assert_same(stored, inference.infer(*in_memory(copy), estimator="exact", nu_range=(-1.0, 1.0)))
    assert stored.attrs["infer_estimator"] == "exact"


def refuse(*args, **kwargs):
    raise RuntimeError("computed while building the graph")


def poisoned(ds, names):
    """``ds`` with the variables ``names`` replaced by dask arrays that fail when read."""
    return ds.assign({n: ds[n].copy(data=da.from_delayed(dask.delayed(refuse)(), ds[n].shape, ds[n].dtype))
                      for n in names})


def test_infer_reads_only_what_it_infers(built):
    _, results = built
    observed, sims = query.open_part(results, GROUP, "observed"), query.open_part(results, GROUP, "sims")
    assert sims.alpha.chunks is not None
    with dask.config.set(scheduler=refuse):  # all but the flags `complete`, read at once
        lazy = inference.infer(observed, sims.drop_vars("complete"), combine=False)
    assert lazy.alpha.chunks is not None
    unread = ["tensor", "M", "f", "bin_pixels", "axis", "field_mean", "field_std"]
    out = inference.infer(poisoned(observed, unread), poisoned(sims, unread))
    assert_same(out, inference.infer(*in_memory(results)))
    xr.testing.assert_identical(lazy.compute(), inference.infer(*in_memory(results), combine=False))


def test_select_by_label(built):
    _, results = built
    ds = query.open_part(results, GROUP, "inference")
    row = query.select(ds, "alpha", nu="0.1")
    nearest = int(np.argmin(np.abs(ds.nu.values - 0.1)))
    assert row.nu.values.tolist() == [ds.nu.values[nearest]] == [0.0]
    assert np.array_equal(row.alpha.values[0], ds.alpha.values[nearest])
    band = query.select(ds, ["alpha", "D"], nu="-1:1")
    assert band.nu.values.tolist() == [v for v in ds.nu.values if -1 <= v <= 1]
    assert band.D.values.tolist() == ds.D.values.tolist()
    sims = query.open_part(results, GROUP, "sims")
    two = query.select(sims, "alpha", sim="3:5", nu="-0.5:0.5")
    assert two.sim.values.tolist() == [3, 4]
    assert np.array_equal(two.alpha.values, sims.alpha.sel(sim=[3, 4], nu=slice(-0.5, 0.5)).values)
    assert query.select(sims, "D", sim="7").D.values.tolist() == [float(sims.D.sel(sim=7))]


def test_query_table_and_json_by_label(built, capsys):
    _, results = built
    sims = query.open_part(results, GROUP, "sims")
    assert cli.main(["query", str(results), "--part", "sims", "--sim", "3:5", "--nu=-0.5:0.5", "--var",
                     "alpha,D", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["alpha"]["coords"]["sim"] == [3, 4] and out["alpha"]["dims"] == ["sim", "nu"]
    assert np.array_equal(out["alpha"]["data"], sims.alpha.sel(sim=[3, 4], nu=slice(-0.5, 0.5)).values)
    assert out["D"]["data"] == sims.D.sel(sim=[3, 4]).values.tolist()

    assert cli.main(["query", str(results), "--nu", "0"]) == 0  # inference part by default
    text = capsys.readouterr().out
    stored = query.open_part(results, GROUP, "inference")
    rows = {line.split()[0]: float(line.split()[1]) for line in text.split("alpha:")[1].split("\n\n")[0].splitlines()[2:]}
    expect = stored.alpha.sel(nu=0.0)
    assert list(rows) == stored.result.values.tolist()
    assert np.allclose([rows[r] for r in rows], [float(expect.sel(result=r)) for r in rows], rtol=1e-5, atol=0)
    assert f"alpha_calibrated_p = {float(stored.alpha_calibrated_p):.6g}" in text
    d_line = text.split("D: columns result")[1].splitlines()[2]
    assert np.allclose([float(v) for v in d_line.split()], stored.D.values, rtol=1e-5, atol=0)


def test_unknown_names_list_what_exists(built, capsys):
    _, results = built
    with pytest.raises(ValueError, match=r"no variable 'nope' \(have: \['D', 'alpha', 'alpha_calibrated_p'"):
        query.select(query.open_part(results, GROUP, "inference"), ["alpha", "nope"])
    with pytest.raises(ValueError, match=rf"no group 'other' \(have: \['{GROUP}'\]\)"):
        query.open_part(results, "other")
    with pytest.raises(ValueError, match=r"no simulation with id 100: \(have ids 0..59\)"):
        query.select(query.open_part(results, GROUP, "sims"), "D", sim="100:")
    assert cli.main(["query", str(results), "--part", "observed", "--var", "Dee"]) == 2
    err = capsys.readouterr().err
    assert "no variable 'Dee'" in err and "'alpha'" in err and "'tensor'" in err


def test_missing_inference_part_is_named(tmp_path, built):
    _, results = built
    copy = shutil.copytree(results, tmp_path / "copy.zarr", ignore=shutil.ignore_patterns("inference"))
    with pytest.raises(ValueError, match=r"no part 'inference' \(run `ensemble infer` first\) \(have: \['observed', 'sims'\]\)"):
        query.open_part(copy, GROUP, "inference")


@pytest.mark.parametrize("option,text,message", [
    ("sim", "1.7", "--sim 1.7: expected a simulation id (an integer) or a range a:b"),
    ("sim", "abc", "--sim abc: expected a simulation id (an integer) or a range a:b"),
    ("sim", "3:x", "--sim 3:x: expected a simulation id (an integer) or a range a:b"),
    ("nu", "50", "--nu 50: outside the thresholds -2..2 (the nearest is taken within half a bin, 0.125)"),
    ("nu", "5:9", "--nu 5:9: no threshold in [5, 9] (thresholds -2..2)"),
    ("nu", "nan", "--nu nan: expected a threshold (a number) or a range a:b"),
    ("nu", "inf", "--nu inf: expected a threshold (a number) or a range a:b"),
])
def test_hostile_selections_are_named(built, option, text, message):
    _, results = built
    sims = query.open_part(results, GROUP, "sims")
    with pytest.raises(ValueError) as err:
        query.select(sims, "alpha", **{option: text})
    assert str(err.value) == message


def test_a_threshold_for_variables_without_thresholds_is_refused(built):
    _, results = built
    with pytest.raises(ValueError, match=r"^--nu 9: none of the variables \['D'\] has thresholds \(dim nu\)$"):
        query.select(query.open_part(results, GROUP, "sims"), "D", nu="9")


def test_nearest_threshold_within_half_a_bin(built):
    _, results = built
    ds = query.open_part(results, GROUP, "inference")
    assert query.select(ds, "alpha", nu="2.12").nu.values.tolist() == [2.0]
    assert query.select(ds, "alpha", nu=-2.1).nu.values.tolist() == [-2.0]


def test_a_map_store_is_not_a_result_store(built):
    config, _ = built
    maps = config.parent / "maps.zarr"
    message = f"{maps} is a map store (made by `ensemble simulate`/`ingest`), not a result store"
    for call in (lambda: query.groups(maps), lambda: query.open_part(maps, None, "sims")):
        with pytest.raises(ValueError, match=re.escape(message)):
            call()


def test_unmeasured_sims_are_left_out_with_a_note(built, tmp_path, capsys):
    _, results = built
    copy = shutil.copytree(results, tmp_path / "partial.zarr")
    zarr.open_group(copy / GROUP / "sims", mode="r+")["complete"][55:] = False
    sims = query.open_part(copy, GROUP, "sims")
    out = query.select(sims, "D")
    assert out.sim.values.tolist() == list(range(55))
    note = "5 of 60 simulations are not measured yet and are left out (ids [55, 56, 57, 58, 59])"
    assert out.attrs["note"] == note
    assert query.to_table(out).startswith(f"note: {note}\n")
    assert json.loads(query.to_json(out))["D"]["attrs"]["note"] == note
    assert "note" not in query.select(sims, "D", sim="3:5").attrs
    with pytest.raises(ValueError, match=r"^no measured simulation with id 58 \(not measured yet; rerun"):
        query.select(sims, "D", sim="58")
    with pytest.raises(ValueError, match=r"5 of 60 simulations are not measured yet \(ids \[55, 56, 57, 58, 59\]\)"):
        inference.infer(query.open_part(copy, GROUP, "observed"), sims)
    assert cli.main(["query", str(copy), "--part", "sims", "--var", "D"]) == 0
    assert capsys.readouterr().out.startswith(f"note: {note}")


def test_sims_appended_out_of_order_are_read_in_id_order(tmp_path, capsys):
    """A group grown by ranges (here 0-3, then 0-3 and 8-9, then 0-9) stores its sims in the
    order they came: parts are read in id order, queried so, and inferred as a group measured in
    order (bit for bit)."""
    from ensemble import generators, masks, pipeline, statistics
    from ensemble.ensembles import Generated
    from ensemble.measurement import MeasurementSpec

    gen = generators.GaussianSI(generators.toy_spectrum(47), 16, root_seed=3)
    spec = MeasurementSpec(masks.Footprint.full_sky(16), statistics.Thresholds.uniform(-1, 1, 5), directions_nside=1)
    for ids in (range(4), [0, 1, 2, 3, 8, 9], range(10)):
        pipeline.measure(Generated(gen, ids, (gen, 99)), tmp_path / "grown.zarr", spec, chunk_size=2)
    pipeline.measure(Generated(gen, range(10), (gen, 99)), tmp_path / "straight.zarr", spec, chunk_size=2)
    assert zarr.open_group(tmp_path / "grown.zarr", mode="r")["default/sims/sim"][:].tolist() == \
        [0, 1, 2, 3, 8, 9, 4, 5, 6, 7]
    assert query.open_part(tmp_path / "grown.zarr", "default", "sims").sim.values.tolist() == list(range(10))
    assert cli.main(["query", str(tmp_path / "grown.zarr"), "--part", "sims", "--var", "D", "--sim", "3:8"]) == 0
    assert capsys.readouterr().out.splitlines()[1].split() == ["3", "4", "5", "6", "7"]
    grown, straight = (pipeline.infer(tmp_path / f"{name}.zarr", "default").load() for name in ("grown", "straight"))
    for name in ("alpha_fisher_p", "alpha_calibrated_p", "D"):
        np.testing.assert_array_equal(grown[name].values, straight[name].values, err_msg=name)
