"""`ensemble infer` and `ensemble query`: the stored inference equals `inference.infer` on the
same data, its graph is lazy, and selections by label return the right rows."""

import json
import shutil

import dask
import numpy as np
import pytest
import yaml

from ensemble import cli, inference, query, report, store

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
    return (store.open_results(results, group, "observed").load(), store.open_results(results, group, "sims").load())


def assert_same(stored, expected):
    assert set(stored.data_vars) == set(expected.data_vars)
    for name in expected.data_vars:
        assert np.array_equal(stored[name].values, expected[name].values, equal_nan=True), name
    for name in ("pvalue_estimator", "limits_method", "nsim", "nu_min", "nu_max"):
        assert stored[name].values == expected[name].values, name


def test_infer_writes_what_infer_computes(built):
    config, results = built
    stored = query.open_any(results, GROUP, "inference").load()
    assert_same(stored, inference.infer(*in_memory(results)))
    attrs = stored.attrs
    assert attrs["infer_estimator"] == "add-one" and attrs["infer_nu_range"] == [-2.0, 2.0]
    assert attrs["results_store"] == f"{results}/{GROUP}" and "config_hash" in attrs and "created" in attrs
    sims_attrs = store.open_results(results, GROUP).attrs
    assert attrs["results_created"] == sims_attrs["created"] and attrs["mask"] == sims_attrs["mask"]
    assert attrs["observed_generator"] == "PlantedAnisotropy"
    assert float(stored.alpha_calibrated_p) < 0.05  # the planted anisotropy is seen


def test_infer_options_from_the_command_line(built, tmp_path):
    _, results = built
    copy = shutil.copytree(results, tmp_path / "copy.zarr")
    assert cli.main(["infer", str(copy), "--estimator", "exact", "--nu-range", "-1", "1", "--quiet"]) == 0
    stored = query.open_any(copy, None, "inference").load()
    assert_same(stored, inference.infer(*in_memory(copy), estimator="exact", nu_range=(-1.0, 1.0)))
    assert stored.attrs["infer_estimator"] == "exact"


def refuse(*args, **kwargs):
    raise RuntimeError("computed while building the graph")


def test_inference_graph_is_lazy(built):
    _, results = built
    with dask.config.set(scheduler=refuse):
        observed = query.open_any(results, GROUP, "observed")
        sims = query.open_any(results, GROUP, "sims")
        assert sims.alpha.chunks is not None and sims.alpha.data.chunksize[0] == 20
        graph = report.inference_graph(observed, sims)
        with pytest.raises(RuntimeError, match="computed while"):
            graph.compute()  # the guard would catch any compute above
    assert_same(graph.compute(), inference.infer(*in_memory(results)))


def test_select_by_label(built):
    _, results = built
    ds = query.open_any(results, GROUP, "inference")
    row = query.select(ds, "alpha", nu="0.1")
    nearest = int(np.argmin(np.abs(ds.nu.values - 0.1)))
    assert row.nu.values.tolist() == [ds.nu.values[nearest]] == [0.0]
    assert np.array_equal(row.alpha.values[0], ds.alpha.values[nearest])
    band = query.select(ds, ["alpha", "D"], nu="-1:1")
    assert band.nu.values.tolist() == [v for v in ds.nu.values if -1 <= v <= 1]
    assert band.D.values.tolist() == ds.D.values.tolist()
    sims = query.open_any(results, GROUP, "sims")
    two = query.select(sims, "alpha", sim="3:5", nu="-0.5:0.5")
    assert two.sim.values.tolist() == [3, 4]
    assert np.array_equal(two.alpha.values, sims.alpha.sel(sim=[3, 4], nu=slice(-0.5, 0.5)).values)
    assert query.select(sims, "D", sim="7").D.values.tolist() == [float(sims.D.sel(sim=7))]


def test_query_table_and_json_by_label(built, capsys):
    _, results = built
    sims = store.open_results(results, GROUP)
    assert cli.main(["query", str(results), "--part", "sims", "--sim", "3:5", "--nu=-0.5:0.5", "--var",
                     "alpha,D", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["alpha"]["coords"]["sim"] == [3, 4] and out["alpha"]["dims"] == ["sim", "nu"]
    assert np.array_equal(out["alpha"]["data"], sims.alpha.sel(sim=[3, 4], nu=slice(-0.5, 0.5)).values)
    assert out["D"]["data"] == sims.D.sel(sim=[3, 4]).values.tolist()

    assert cli.main(["query", str(results), "--nu", "0"]) == 0  # inference part by default
    text = capsys.readouterr().out
    stored = query.open_any(results, GROUP, "inference")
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
        query.select(query.open_any(results, GROUP, "inference"), ["alpha", "nope"])
    with pytest.raises(ValueError, match=rf"no group 'other' \(have: \['{GROUP}'\]\)"):
        query.open_any(results, "other")
    with pytest.raises(ValueError, match=r"no simulation with id 100: \(have ids 0..59\)"):
        query.select(query.open_any(results, GROUP, "sims"), "D", sim="100:")
    assert cli.main(["query", str(results), "--part", "observed", "--var", "Dee"]) == 2
    err = capsys.readouterr().err
    assert "no variable 'Dee'" in err and "'alpha'" in err and "'tensor'" in err


def test_missing_inference_part_is_named(tmp_path, built):
    _, results = built
    copy = shutil.copytree(results, tmp_path / "copy.zarr", ignore=shutil.ignore_patterns("inference"))
    with pytest.raises(ValueError, match=r"no part 'inference' \(run `ensemble infer` first\) \(have: \['observed', 'sims'\]\)"):
        query.open_any(copy, GROUP, "inference")
