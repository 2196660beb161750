"""`ensemble run`: every step of a config, the SI sky consistent and the planted one not, the
summary equal to the stored inference, Ctrl-C and a rerun equal to an uninterrupted run, a
finished run left untouched, and an invalid config refused before any work."""

import json
import signal
from importlib.resources import files

import numpy as np
import pytest
import yaml

from ensemble import cli, query

from .kill import wait_for_complete
from .test_reliability import RUN, ensemble_command, results_of, write_config


def demo_config(folder, observed: dict):
    """The embedded demo config at Nside 32 with 120 streamed sims and ``observed`` as the sky."""
    cfg = yaml.safe_load((files("ensemble.data") / "demo.yaml").read_text())
    cfg["generator"]["nside"] = 32
    cfg["simulate"].update(sims={"start": 0, "stop": 120}, observed=observed)
    cfg["measure"].update(thresholds={"start": -2.0, "stop": 2.0, "num": 17}, directions_nside=2,
                          results=str(folder / "results.zarr"))
    path = folder / "demo.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


@pytest.mark.parametrize("observed, si", [({"kind": "gaussian-si", "root_seed": 5}, True),
                                          ({"kind": "planted", "root_seed": 5, "params": {"strength": 1.0}}, False)])
def test_run_of_the_embedded_config(tmp_path, observed, si, capsys):
    assert cli.main(["run", str(demo_config(tmp_path, observed)), "--quiet"]) == 0
    out = tmp_path / "results-report" / "galcut-33"
    numbers = json.loads((out / "summary.json").read_text())
    stored = query.open_part(tmp_path / "results.zarr", "galcut-33", "inference")
    assert numbers["alpha_calibrated_p"] == float(stored.alpha_calibrated_p)
    assert numbers["D"] == float(stored.D.sel(result="value")) and numbers["n_sims"] == 120
    assert (numbers["alpha_calibrated_p"] > 0.01) if si else (numbers["alpha_calibrated_p"] < 0.01)
    assert (out / "report.html").stat().st_size > 50_000
    text = capsys.readouterr().out
    assert f"calibrated p {numbers['alpha_calibrated_p']:.4g}" in text and f"report: {out / 'report.html'}" in text


def run_config(folder):
    return write_config(folder, {**RUN, "report": {"spectra_sims": 12}})


def mtimes(folder):
    return {p: p.stat().st_mtime_ns for p in folder.rglob("*") if p.is_file()}


def test_ctrl_c_in_the_measurement_then_reruns(tmp_path):
    reference = tmp_path / "reference"
    reference.mkdir()
    assert cli.main(["run", str(run_config(reference)), "--quiet"]) == 0
    folder = tmp_path / "interrupted"
    folder.mkdir()
    config = run_config(folder)
    proc = ensemble_command("run", config, cwd=folder)
    wait_for_complete(proc, folder / "results.zarr" / "cut" / "sims", 8)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    if proc.returncode == 0:
        pytest.skip("the run finished before the interrupt")
    assert proc.returncode == 130 and "rerun the same command to resume" in err and "Traceback" not in err, err
    assert cli.main(["run", str(config), "--quiet"]) == 0
    expect = results_of(reference / "results.zarr")
    for name, values in results_of(folder / "results.zarr").items():
        assert np.array_equal(values, expect[name]), name
    for name in ("alpha", "D"):
        assert np.array_equal(query.open_part(folder / "results.zarr", "cut", "inference")[name].values,
                              query.open_part(reference / "results.zarr", "cut", "inference")[name].values)
    before = mtimes(folder)
    proc = ensemble_command("run", config, "--quiet", cwd=folder)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    steps = [line.split()[0] for line in out.splitlines()[:5]]
    assert steps == ["simulate", "measure", "infer", "spectra", "report"], out
    assert [line.split(": ")[-1] for line in out.splitlines()[:5]] == ["complete"] * 5, out
    assert mtimes(folder) == before
    reports = [folder / "results-report" / "cut", reference / "results-report" / "cut"]
    assert (reports[0] / "tables.txt").read_text() == (reports[1] / "tables.txt").read_text()
    numbers = [json.loads((r / "summary.json").read_text()) for r in reports]
    made = ("created", "results_store")
    differ = {k: (numbers[0].get(k), numbers[1].get(k)) for k in {*numbers[0], *numbers[1]} - set(made)
              if numbers[0].get(k) != numbers[1].get(k)}
    assert not differ, differ


def test_only_and_until_select_steps(tmp_path, capsys):
    config = run_config(tmp_path)
    assert cli.main(["run", str(config), "--only", "simulate", "--quiet"]) == 0
    assert (tmp_path / "maps.zarr").exists() and not (tmp_path / "results.zarr").exists()
    assert cli.main(["run", str(config), "--until", "nosuchstep", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "unknown step 'nosuchstep'; steps: simulate, ingest, measure, infer, spectra, report" in err
    assert cli.main(["run", str(config), "--until", "measure", "--only", "infer"]) == 2
    assert "give one of them" in capsys.readouterr().err
    stream = write_config(tmp_path, {**RUN, "measure": {**RUN["measure"], "source": "stream"}}, "stream.yaml")
    assert cli.main(["run", str(stream), "--only", "spectra"]) == 2
    assert "this config has no spectra step" in capsys.readouterr().err
    assert cli.main(["run", str(config), "--until", "ingest"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "ensemble run: error: --until ingest: this config has no ingest step (its steps: simulate, measure, infer, "
        "spectra, report)"]


def test_inference_uses_the_sims_the_config_names(tmp_path):
    """A group that holds more sims than a later config names is inferred on the named ones
    (and re-inferred when they change), not on all it holds."""
    stream = {**RUN, "simulate": {**RUN["simulate"], "sims": {"start": 0, "stop": 24}},
              "measure": {**RUN["measure"], "source": "stream"}}
    assert cli.main(["run", str(write_config(tmp_path, stream)), "--until", "infer", "--quiet"]) == 0
    fewer = {**stream, "measure": {**stream["measure"], "sims": {"start": 0, "stop": 16}}}
    assert cli.main(["run", str(write_config(tmp_path, fewer, "fewer.yaml")), "--until", "infer", "--quiet"]) == 0
    held = query.open_part(tmp_path / "results.zarr", "cut", "inference")
    sims = query.open_part(tmp_path / "results.zarr", "cut", "sims").sel(sim=range(16))
    assert int(held.nsim) == 16 and held.attrs["infer_sims"].startswith("16 ids")
    assert held.sim_id.values.tolist() == list(range(16))  # what the report's figures show
    below = (sims.alpha <= query.open_part(tmp_path / "results.zarr", "cut", "observed").alpha).sum("sim")
    np.testing.assert_allclose(held.alpha.sel(result="p").values, (below.values + 1) / 17)
    assert cli.main(["infer", str(tmp_path / "run.yaml"), "--quiet"]) == 0
    assert int(query.open_part(tmp_path / "results.zarr", "cut", "inference").nsim) == 24


def test_invalid_config_fails_before_any_work(tmp_path, capsys):
    data = {**RUN, "simulate": {**RUN["simulate"], "store": str(tmp_path / "maps.zarr")},
            "measure": {**RUN["measure"], "results": str(tmp_path / "r.zarr"), "thresholds": {"num": 0}}}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(data))
    for command in (["run", str(path)], ["config", "check", str(path)]):
        assert cli.main(command) == 2
        err = capsys.readouterr().err
        assert "measure.thresholds.num: Input should be greater than or equal to 1" in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.yaml"]
    (tmp_path / "broken.yaml").write_text("measure:\n  results: [a\n  group: x\n")
    assert cli.main(["config", "check", str(tmp_path / "broken.yaml")]) == 2
    assert "not valid YAML at line 3, column 8" in capsys.readouterr().err
    assert cli.main(["demo", str(tmp_path / "broken.yaml")]) == 2
    assert "is a file; give a folder" in capsys.readouterr().err
    store_dir = tmp_path / "a.zarr"
    store_dir.mkdir()
    (store_dir / "zarr.json").write_text('{"zarr_format": 3, "node_type": "group"}')
    for folder, said in ((store_dir, "is a zarr store; choose another folder"),
                         (store_dir / "sub", f"is inside the zarr store {store_dir}; choose a path outside it")):
        assert cli.main(["demo", str(folder)]) == 2
        assert said in capsys.readouterr().err
    assert sorted(p.name for p in store_dir.iterdir()) == ["zarr.json"]
    (tmp_path / "empty.yaml").write_text("")
    assert cli.main(["run", str(tmp_path / "empty.yaml")]) == 2
    assert "nothing to run" in capsys.readouterr().err


def test_a_refused_run_leaves_the_resolved_config_of_the_last_one(tmp_path, capsys):
    config = run_config(tmp_path)
    assert cli.main(["run", str(config), "--until", "measure", "--quiet"]) == 0
    resolved = tmp_path / "results.cut.config.yaml"
    kept = resolved.read_text()
    changed = yaml.safe_load(config.read_text())
    changed["measure"]["thresholds"]["num"] = 11
    other = tmp_path / "changed.yaml"
    other.write_text(yaml.safe_dump(changed))
    assert cli.main(["run", str(other), "--until", "measure", "--quiet"]) == 2
    assert "for other settings" in capsys.readouterr().err and resolved.read_text() == kept


def test_config_check_show_and_schema(tmp_path, capsys):
    config = run_config(tmp_path)
    assert cli.main(["config", "check", str(config)]) == 0
    assert capsys.readouterr().out.strip() == f"config {config}: valid"
    assert cli.main(["config", "show", str(config)]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["measure"]["chunk_size"] == 8
    assert cli.main(["config", "schema"]) == 0
    schema = json.loads(capsys.readouterr().out)
    assert {"generator", "measure", "ingest", "report"} <= set(schema["properties"])
    assert schema["$defs"]["MeasureConfig"]["additionalProperties"] is False


def test_progress_in_a_log_is_a_line_every_five_percent():
    import io
    import re

    from ensemble.progress import Progress

    log = io.StringIO()
    bar = Progress(200, "measure cut", stream=log)
    for _ in range(200):
        bar.update()
    lines = log.getvalue().splitlines()
    assert len(lines) == 20 and "\r" not in log.getvalue()
    for k, line in enumerate(lines, start=1):
        expect = rf"measure cut: {10 * k}/200 sims \({5 * k}%\), [0-9.e+]+ sims/s, \d+:\d\d left"
        assert re.fullmatch(expect, line), line


def test_run_with_patches_reports_where(tmp_path):
    """``measure.patches`` through the whole run: local statistics stored per patch, inferred
    per patch and over the sky, and drawn on the sky in the report."""
    path = demo_config(tmp_path, {"kind": "planted", "root_seed": 5, "params": {"strength": 1.0}})
    cfg = yaml.safe_load(path.read_text())
    cfg["measure"]["patches"] = {"nside": 1, "min_fraction": 0.5}
    path.write_text(yaml.safe_dump(cfg))
    assert cli.main(["run", str(path), "--quiet"]) == 0
    sims = query.open_part(tmp_path / "results.zarr", "galcut-33", "sims")
    assert sims.alpha_transported.dims == ("sim", "patch", "nu") and 0 < sims.sizes["patch"] < 12
    assert float(sims.patch_fraction.min()) >= 0.5  # the equatorial base pixels are mostly masked
    assert sims.attrs["patch_scheme"] == "healpix" and sims.attrs["patch_nside"] == 1
    out = tmp_path / "results-report" / "galcut-33"
    numbers = json.loads((out / "summary.json").read_text())
    stored = query.open_part(tmp_path / "results.zarr", "galcut-33", "inference")
    for name in ("alpha_local", "alpha_transported", "D_local"):
        assert numbers[f"{name}_global_p"] == float(stored[f"{name}_global_p"])
        assert (out / f"{name}_map.png").exists()
    assert numbers["alpha_transported_global_p"] < 0.05  # the planted sky is anisotropic everywhere
    page = (out / "report.html").read_text()
    assert "Per patch" in page and "whole-sky p" in page


SMALL = {**RUN, "simulate": {**RUN["simulate"], "sims": {"start": 0, "stop": 16}}}
"""The run of :data:`RUN` with 16 sims."""


def test_maps_without_an_observed_map_are_named(tmp_path, capsys):
    """Without simulate.observed the run says that the maps have no observed map (not that the
    measurement did not finish), and so do `ensemble infer` and `ensemble measure` of the config."""
    simulate = {k: v for k, v in SMALL["simulate"].items() if k != "observed"}
    config = write_config(tmp_path, {**SMALL, "simulate": simulate})
    assert cli.main(["run", str(config), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert (f"error: map store {tmp_path / 'maps.zarr'} has no observed map (simulate.observed is not set); infer "
            "compares an observed map with the sims") in err, err
    assert cli.main(["infer", str(config), "--quiet"]) == 2
    assert f"error: map store {tmp_path / 'maps.zarr'} has no observed map" in capsys.readouterr().err
    assert cli.main(["measure", str(config)]) == 0
    assert "16 sims (the maps have no observed map), measured 0 chunks" in capsys.readouterr().out


@pytest.mark.parametrize("inside", ["measure", "report"])
def test_results_and_reports_inside_a_zarr_store_are_refused(tmp_path, capsys, inside):
    maps = tmp_path / "maps.zarr"
    assert cli.main(["run", str(run_config(tmp_path)), "--only", "simulate", "--quiet"]) == 0
    before = sorted(p.name for p in maps.iterdir())
    data = ({**SMALL, "measure": {**SMALL["measure"], "results": "maps.zarr/sub.zarr"}} if inside == "measure" else
            {**SMALL, "report": {"out": str(maps / "report")}})
    assert cli.main(["run", str(write_config(tmp_path, data, "nested.yaml")), "--quiet"]) == 2
    what = {"measure": f"result store {maps / 'sub.zarr'}", "report": f"report folder {maps / 'report'}"}[inside]
    assert f"{what} is inside the zarr store {maps}; choose a path outside it" in capsys.readouterr().err
    assert sorted(p.name for p in maps.iterdir()) == before


def test_a_noise_store_of_another_nside_is_refused_before_anything_is_measured(tmp_path, capsys):
    from ensemble import generators, pipeline
    from ensemble.ensembles import Generated

    noise = tmp_path / "noise8.zarr"
    pipeline.simulate(Generated(generators.GaussianSI(generators.toy_spectrum(23), 8, root_seed=3), range(4)), noise)
    config = write_config(tmp_path, {**SMALL, "measure": {**SMALL["measure"], "noise_store": str(noise)}})
    assert cli.main(["run", str(config), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"noise store {noise}: Nside 8, but the maps ({tmp_path / 'maps.zarr'}) are Nside 32" in err, err
    assert not (tmp_path / "results.zarr").exists()


@pytest.mark.parametrize("case, error", [
    ("units", "noise store {noise}: units 'uK', but the maps ({maps}) have 'dimensionless'; give the store of these "
              "maps' noise"),
    ("no observed", "noise store {noise}: holds no observed map (the noise of the data"),
    ("the maps' own", "noise store {maps}: is the store of the maps themselves; give the store of their noise-only "
                      "simulations"),
])
def test_a_noise_store_unlike_the_maps_is_refused(tmp_path, capsys, case, error):
    """A noise store of other units, without an observed map, or the maps' own store would give
    a γ of no meaning (or an inference that cannot be made): refused before anything is measured."""
    from ensemble import generators, pipeline, store
    from ensemble.ensembles import Generated

    noise, maps = tmp_path / "noise.zarr", tmp_path / "maps.zarr"
    gen = generators.GaussianSI(generators.toy_spectrum(95), 32, root_seed=3)
    pipeline.simulate(Generated(gen, range(4), observed=None if case == "no observed" else (gen, 99)), noise)
    if case == "units":
        store.set_attrs(noise, {"units": "uK"})
    given = maps if case == "the maps' own" else noise
    config = write_config(tmp_path, {**SMALL, "measure": {**SMALL["measure"], "noise_store": str(given)}})
    assert cli.main(["run", str(config), "--quiet"]) == 2
    assert error.format(noise=noise, maps=maps) in capsys.readouterr().err
    assert not (tmp_path / "results.zarr").exists()


def test_maps_of_too_low_an_lmax_for_spectra_are_reported_without(tmp_path, capsys):
    """At lmax 4 no spectrum band fits: the report is made without spectra, saying why."""
    data = {**SMALL, "generator": {**SMALL["generator"], "lmax": 4},
            "measure": {**SMALL["measure"], "thresholds": {"start": -1.0, "stop": 1.0, "num": 5}}}
    config = write_config(tmp_path, data)
    for written in ("written", "complete"):
        assert cli.main(["run", str(config), "--quiet"]) == 0
        out = capsys.readouterr().out
        note = f"no spectra: map store {tmp_path / 'maps.zarr'} has lmax 4 at Nside 32"
        assert f"spectra   {tmp_path / 'results.zarr'}/cut/spectra: {note}" in out, out
        assert f"report.html: {written}" in out, out
    report = tmp_path / "results-report" / "cut"
    assert note in (report / "report.html").read_text() and not (report / "spectra.png").exists()
    assert "spectra" not in json.loads((report / "summary.json").read_text())
