"""`config check` refuses what the run would use wrongly or refuse later: an observed map that
is one of the simulations, mask keys its kind ignores, a YAML key given twice, thresholds that
are not increasing (or uniform keys beside explicit ones), infinite or NaN numbers anywhere, and
a map chunk larger than the simulations, in the config or as ``--chunk-size``; D weights by
least squares are allowed."""

import warnings

import numpy as np
import pytest
import yaml

from ensemble import cli, config, sphere, store

RUN = {
    "generator": {"kind": "gaussian-si", "nside": 16, "fwhm_arcmin": 60.0, "root_seed": 7},
    "simulate": {"store": "maps.zarr", "sims": {"start": 0, "stop": 24}, "chunk_size": 8,
                 "observed": {"kind": "planted", "root_seed": 1, "params": {"strength": 1.0}}},
    "measure": {"results": "results.zarr", "thresholds": {"start": -1.5, "stop": 1.5, "num": 7},
                "mask": {"kind": "galactic-cut", "latitude_deg": 20.0}, "directions_nside": 2},
}


def load(tmp_path, section=None, **values):
    """``RUN`` with ``values`` replacing keys of ``section`` (or without one, sections), written and loaded."""
    data = {**RUN, **values} if section is None else {**RUN, section: {**RUN[section], **values}}
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(data))
    return config.load_config(path)


def load_text(tmp_path, text):
    path = tmp_path / "run.yaml"
    path.write_text(text)
    return config.load_config(path)


def observed_run(observed, measure=None):
    return {**RUN, "simulate": {**RUN["simulate"], "observed": observed},
            "measure": {**RUN["measure"], **(measure or {})}}


@pytest.mark.parametrize("observed, measure, sim, where", [
    ({}, None, 0, "sims 0-23"),
    ({"kind": "planted", "params": {"strength": 1.0}}, None, 0, "sims 0-23"),
    ({"root_seed": 7, "sim": 23}, None, 23, "sims 0-23"),
    ({"sim": 30}, {"source": "stream", "sims": {"start": 0, "stop": 40}}, 30, "measure.sims 0-39"),
    ({"sim": 30}, {"sims": {"start": 0, "stop": 40}}, 30, "measure.sims 0-39"),
])
def test_an_observed_map_drawn_from_the_ensemble_is_refused(tmp_path, observed, measure, sim, where):
    with pytest.raises(ValueError, match=rf"\n  simulate\.observed: with root_seed 7 \(the generator's\) and sim {sim} "
                                         rf"it is drawn from simulation {sim} of the ensemble \({where}\): give "
                                         r"observed\.root_seed another seed, or an observed\.sim outside the "
                                         r"ensemble$"):
        load(tmp_path, **observed_run(observed, measure))


@pytest.mark.parametrize("observed, measure", [
    ({"root_seed": 8}, None),
    ({"sim": 24}, None),
    ({"sim": 30}, {"store": "other.zarr", "sims": {"start": 0, "stop": 40}}),  # another store's sims
])
def test_an_observed_map_outside_the_ensemble_is_accepted(tmp_path, observed, measure):
    assert load(tmp_path, **observed_run(observed, measure)).simulate.observed is not None


@pytest.mark.parametrize("mask, unused", [
    ({"path": "x.npy"}, r"mask kind full-sky does not use path \(path: kind file or fits\)"),
    ({"latitude_deg": 30}, r"mask kind full-sky does not use latitude_deg \(latitude_deg: kind galactic-cut\)"),
    ({"kind": "galactic-cut", "path": "x.npy"},
     r"mask kind galactic-cut does not use path \(path: kind file or fits\)"),
    ({"kind": "file", "path": "x.npy", "threshold": 0.9, "column": 1},
     r"mask kind file does not use column, threshold \(column: kind fits; threshold: kind fits\)"),
])
def test_a_mask_key_its_kind_does_not_use_is_refused(tmp_path, mask, unused):
    with pytest.raises(ValueError, match=rf"\n  measure\.mask: {unused}$"):
        load(tmp_path, "measure", mask=mask)


@pytest.mark.parametrize("key, value, dumped", [
    ("mask", {"kind": "fits", "path": "m.fits", "column": 1}, ["kind", "path", "column", "threshold", "weights"]),
    ("mask", {"kind": "full-sky"}, ["kind", "weights"]),
    ("thresholds", {"nu": [-1.0, 0.0, 1.0], "dnu": 0.5}, ["nu", "dnu"]),
    ("thresholds", {"num": 5}, ["start", "stop", "num", "dnu"]),
])
def test_a_dump_holds_the_keys_in_use_and_loads_back(tmp_path, key, value, dumped):
    """The resolved config (``dump_config``) is loaded again by later runs."""
    cfg = load(tmp_path, "measure", **{key: value})
    assert list(yaml.safe_load(config.dump_config(cfg))["measure"][key]) == dumped
    assert load_text(tmp_path, config.dump_config(cfg)) == cfg


@pytest.mark.parametrize("text, key, lines", [
    ("measure:\n  results: r.zarr\n  mask: {kind: galactic-cut}\n  mask: {kind: full-sky}\n", "mask", "3 and 4"),
    ("simulate:\n  store: m.zarr\n  sims: {start: 0, stop: 8}\n  chunk_size: 4\n  sims: {start: 0, stop: 4}\n",
     "sims", "3 and 5"),
    ("measure:\n  results: r.zarr\n  thresholds: {num: 5, num: 7}\n", "num", "3 and 3"),
])
def test_a_key_given_twice_is_refused(tmp_path, text, key, lines):
    with pytest.raises(ValueError, match=rf"^config .*run\.yaml: not valid YAML at line \d+, column \d+: key '{key}' "
                                         rf"given twice \(lines {lines}\)$"):
        load_text(tmp_path, text)


def test_merge_keys_may_override(tmp_path):
    text = ("simulate:\n  store: m.zarr\n  sims: &sims {start: 0, stop: 24}\n  chunk_size: 8\n"
            "measure:\n  results: r.zarr\n  sims: {<<: *sims, stop: 16}\n")
    assert load_text(tmp_path, text).measure.sims.ids() == range(16)


@pytest.mark.parametrize("thresholds, error", [
    ({"nu": [1.0, 0.0, -1.0], "dnu": 0.5}, r"measure\.thresholds: nu must be strictly increasing, "
                                           r"got \[1\.0, 0\.0, -1\.0\]"),
    ({"nu": [0.0, 0.0], "dnu": 0.5}, r"measure\.thresholds: nu must be strictly increasing"),
    ({"start": float("-inf"), "stop": 2.0, "num": 5}, r"measure\.thresholds\.start: Input should be a finite number"),
    ({"nu": [0.0, float("nan")], "dnu": 0.5}, r"measure\.thresholds\.nu\.1: Input should be a finite number"),
    ({"num": 5, "dnu": float("inf")}, r"measure\.thresholds\.dnu: Input should be a finite number"),
    ({"nu": [], "dnu": 0.5}, r"measure\.thresholds\.nu: List should have at least 1 item"),
    ({"num": 1, "dnu": 0.5}, r"measure\.thresholds: num: 1 threshold lies at start \(-2\), not between "
                             r"start and stop \(2\): give nu: \[x\] and dnu"),
    ({"nu": [0, 1], "dnu": 0.5, "num": 9, "start": 5, "stop": 1},
     r"measure\.thresholds: start, stop, num: not used with explicit nu \(give nu and dnu, or start, "
     r"stop and num\)"),
])
def test_thresholds_the_run_would_refuse_are_refused(tmp_path, thresholds, error):
    with pytest.raises(ValueError, match=rf"\n  {error}"):
        load(tmp_path, "measure", thresholds=thresholds)


def test_a_chunk_larger_than_the_simulations_is_refused(tmp_path):
    """A chunk_size given larger than the sims is refused; the default (16) is not, so that a
    store of a few sims can grow later with the same chunks."""
    error = r"chunk_size 2048 exceeds the number of sims, 24 \(sims 0-23\): give chunk_size at most 24"
    with pytest.raises(ValueError, match=rf"\n  simulate: {error}$"):
        load(tmp_path, simulate={**RUN["simulate"], "chunk_size": 2048})
    assert load(tmp_path, "simulate", chunk_size=24).simulate.chunk_size == 24
    few = {k: v for k, v in RUN["simulate"].items() if k != "chunk_size"}
    assert load(tmp_path, simulate={**few, "sims": {"start": 4, "stop": 12}}).simulate.chunk_size == 16


def test_a_chunk_size_option_is_checked_as_the_config_is(tmp_path, monkeypatch, capsys):
    """``--chunk-size`` larger than the sims is refused as the same key in the config is, before
    anything is written; within them it replaces the config's, and the store keeps it."""
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(RUN))
    assert cli.main(["simulate", str(path), "--chunk-size", "2048", "--quiet"]) == 2
    assert capsys.readouterr().err.splitlines()[-2:] == [
        "ensemble simulate: error: --chunk-size 2048: invalid",
        "  chunk_size 2048 exceeds the number of sims, 24 (sims 0-23): give chunk_size at most 24"]
    assert not (tmp_path / "maps.zarr").exists()
    assert cli.main(["simulate", str(path), "--chunk-size", "12", "--quiet"]) == 0
    assert store.Table(tmp_path / "maps.zarr", None).chunk == 12
    more = tmp_path / "more.yaml"  # the store keeps its chunks for the config's (8) and more sims
    more.write_text(yaml.safe_dump({**RUN, "simulate": {**RUN["simulate"], "sims": {"start": 0, "stop": 30}}}))
    assert cli.main(["simulate", str(more), "--quiet"]) == 0
    assert store.Table(tmp_path / "maps.zarr", None).chunk == 12
    assert store.Table(tmp_path / "maps.zarr", None).complete.all()


@pytest.mark.parametrize("section, key, value", [
    ("generator", "fwhm_arcmin", float("inf")),
    ("measure", "mask", {"kind": "galactic-cut", "latitude_deg": float("nan")}),
    ("infer", "nu_range", [float("-inf"), 2.0]),
    ("report", "alpha_nu", float("nan")),
])
def test_infinite_or_nan_numbers_are_refused_in_every_section(tmp_path, section, key, value):
    where = f"{section}.{key}" + (".latitude_deg" if key == "mask" else ".0" if key == "nu_range" else "")
    with pytest.raises(ValueError, match=rf"\n  {where.replace('.', '[.]')}: Input should be a finite number"):
        load(tmp_path, section, **{key: value}) if section in RUN else load(tmp_path, **{section: {key: value}})


@pytest.mark.parametrize("statistics, patches, error", [
    (["alpha", "Dee"], None, r"measure: unknown statistics \['Dee'\]; the table holds \['alpha', "),
    (["alpha", "D", "alpha_local"], None, r"measure: the local statistics \['alpha_local'\] need "
                                          r"patches \(measure\.patches in the config\)$"),
    ([], None, r"measure\.statistics: List should have at least 1 item"),
])
def test_statistics_the_measurement_would_refuse_are_refused(tmp_path, statistics, patches, error):
    with pytest.raises(ValueError, match=rf"\n  {error}"):
        load(tmp_path, "measure", statistics=statistics, **({"patches": patches} if patches else {}))
    assert load(tmp_path, "measure", statistics=["alpha_local", "D", "alpha"],
                patches={"nside": 2}).measure.statistics == ["alpha_local", "D", "alpha"]


def test_a_run_without_alpha_or_d_is_refused_before_any_step(tmp_path, monkeypatch, capsys):
    """infer and the report are made of α and D: a run of other statistics stops before it
    simulates; `measure` alone measures them, and `infer` of them says what it lacks."""
    monkeypatch.chdir(tmp_path)
    data = {**RUN, "simulate": {**RUN["simulate"], "sims": {"start": 0, "stop": 8}},
            "measure": {**RUN["measure"], "statistics": ["V0", "V1"]}}
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(data))
    assert cli.main(["run", str(path), "--quiet"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "ensemble run: error: measure.statistics ['V0', 'V1']: a run infers from alpha and D; add alpha and D, or "
        "run `ensemble measure` alone"]
    assert not (tmp_path / "maps.zarr").exists()
    assert cli.main(["simulate", str(path), "--quiet"]) == 0 and cli.main(["measure", str(path), "--quiet"]) == 0
    assert cli.main(["infer", str(path), "--quiet"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "ensemble infer: error: results.zarr/default: measures ['V0', 'V1'], not ['alpha', 'D']: infer compares "
        "alpha and D (and beside them the other statistics); measure them too (measure.statistics), into another "
        "group"]


@pytest.mark.parametrize("section, params, error", [
    ("generator", {"second_derivatives": "maybe"},
     "generator 'gaussian-si': second_derivatives 'maybe': Input should be a valid boolean"),
    ("observed", {"strength": float("nan")}, "generator 'planted': strength nan: Input should be a finite number"),
    ("generator", {"field": "t"}, "field 't': expected one of ('T', 'E', 'B')"),
])
def test_generator_parameters_are_checked_by_config_check(tmp_path, capsys, section, params, error):
    """A generator's own parameters are checked and converted by their types (the maps got second
    derivatives from "false", which now reads False) when `config check` builds the generators."""
    from ensemble import runs

    converted = {**RUN, "generator": {**RUN["generator"], "params": {"second_derivatives": "false"}}}
    assert runs.generator(config.parse_config(converted, "converted").generator).attrs()["fields"] == ["u", "u_theta",
                                                                                                         "u_phi"]
    if section == "generator":
        data = {**RUN, "generator": {**RUN["generator"], "params": params}}
    else:
        data = {**RUN, "simulate": {**RUN["simulate"], "observed": {**RUN["simulate"]["observed"], "params": params}}}
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(data))
    assert cli.main(["config", "check", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("ensemble config: error: generator ") and error in err, err


def test_a_report_threshold_outside_the_measured_ones_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"\n  report\.alpha_nu 10: outside measure\.thresholds \(-1\.5\.\.1\.5\)$"):
        load(tmp_path, report={"alpha_nu": 10.0})
    assert load(tmp_path, report={"alpha_nu": 1.6}).report.alpha_nu == 1.6  # within the last bin


def test_config_check_reads_the_mask_file_and_the_scheduler_option_is_checked(tmp_path, capsys):
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump({**RUN, "measure": {**RUN["measure"], "mask": {"kind": "file",
                                                                                  "path": str(tmp_path / "no.npy")}}}))
    assert cli.main(["config", "check", str(path)]) == 2
    assert f"mask file {tmp_path / 'no.npy'}" in capsys.readouterr().err
    path.write_text(yaml.safe_dump(RUN))
    assert cli.main(["measure", str(path), "--scheduler", "thread"]) == 2
    assert capsys.readouterr().err.splitlines() == [
        "ensemble measure: error: --scheduler thread: invalid",
        "  scheduler must be threads, processes, jobqueue or an address such as tcp://host:8786, got 'thread'"]


def test_least_squares_weights_measure_a_cap_without_positive_weights(tmp_path, monkeypatch, capsys):
    """A polar cap (b > 36°) has no positive D weights: the default refuses it, least squares measure it."""
    monkeypatch.chdir(tmp_path)
    vectors = sphere.pixel_vectors(16)
    np.save(tmp_path / "cap.npy", vectors[:, 2] > np.sin(np.radians(36.0)))
    for weights, status in (("exponential", 2), ("least-squares", 0)):
        cap = {"kind": "file", "path": "cap.npy", "weights": weights}
        path = tmp_path / f"{weights}.yaml"
        path.write_text(yaml.safe_dump({**RUN, "measure": {**RUN["measure"], "source": "stream", "mask": cap,
                                                           "sims": {"start": 0, "stop": 4}, "group": weights}}))
        assert config.load_config(path).measure.mask.weights == weights
        assert cli.main(["measure", str(path), "--quiet"]) == status
    assert "use method='least-squares' (config: measure.mask.weights: least-squares)" in capsys.readouterr().err
    sims = store.open_dataset(tmp_path / "results.zarr", "least-squares/sims")
    assert sims.attrs["d_weights"] == "least-squares" and np.isfinite(sims.D.values).all()


@pytest.mark.parametrize("text, error", [
    ("", "the config has no simulate, ingest or measure section: nothing to run"),
    ("measure: {results: r.zarr}\n", "measure: source store needs measure.store (or a simulate or ingest section)"),
    ("measure: {results: r.zarr, store: m.zarr, statistics: [V1]}\n",
     "measure.statistics ['V1']: a run infers from alpha and D; add alpha and D, or run `ensemble measure` alone"),
    ("source: {name: smica, data_dir: d}\ningest: {stores: {'cmb+noise Q': m.zarr}}\n",
     "ingest.stores: key 'cmb+noise Q': expected KIND or KIND FIELD with FIELD one of ('T', 'E', 'B')"),
    ("source: {name: smica, data_dir: d}\ningest: {stores: {foo: m.zarr}}\n",
     "kind must be one of ('cmb+noise', 'cmb', 'noise'), got 'foo'"),
])
def test_config_check_refuses_what_a_run_refuses_at_once(tmp_path, capsys, text, error):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    for command in (["config", "check"], ["run"]):
        assert cli.main([*command, str(path)]) == 2
        assert capsys.readouterr().err.splitlines() == [f"ensemble {command[0]}: error: {error}"]


def test_a_simulate_range_smaller_than_its_store_is_warned_of(tmp_path, monkeypatch):
    """A stored measurement takes every sim of the store: lowering simulate.sims after the store
    was made does not shrink it, and is said; measure.sims chooses fewer."""
    from ensemble import runs

    monkeypatch.chdir(tmp_path)
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(RUN))
    assert cli.main(["simulate", str(path), "--quiet"]) == 0
    smaller = load(tmp_path, "simulate", sims={"start": 0, "stop": 20})
    with pytest.warns(UserWarning, match=r"^map store maps.zarr: measuring all its 24 sims, 4 of them outside "
                                         r"simulate.sims \(ids \[20, 21, 22, 23\]\); set measure.sims to measure fewer$"):
        assert runs.measured_ensemble(smaller).sims.size == 24
    chosen = load(tmp_path, None, simulate={**RUN["simulate"], "sims": {"start": 0, "stop": 20}},
                  measure={**RUN["measure"], "sims": {"start": 0, "stop": 20}})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert runs.measured_ensemble(chosen).sims.size == 20


def test_an_observed_map_beside_lcdm_sims_has_their_spectrum(tmp_path):
    """kind lcdm draws the Planck 2018 spectrum: an observed map of another kind (planted) drawn
    beside it takes that spectrum, not the toy default; another spectrum for lcdm is refused."""
    from ensemble import runs

    generator = {"kind": "lcdm", "nside": 16, "fwhm_arcmin": 120.0, "root_seed": 7}
    cfg = load(tmp_path, None, generator=generator)
    assert cfg.generator.spectrum == "planck2018"
    sims, observed = runs.generator(cfg.generator), runs.generator(cfg.simulate.observed.generator(cfg.generator))
    assert observed.attrs()["generator"] == "PlantedAnisotropy"
    assert observed.attrs()["model_cl_sha256"] == sims.attrs()["model_cl_sha256"]
    with pytest.raises(ValueError, match=r"generator kind 'lcdm' draws the planck2018 spectrum: spectrum "
                                                 r"'toy' is not it \(leave spectrum unset\)"):
        load(tmp_path, None, generator={**generator, "spectrum": "toy"})
    beside = load(tmp_path, "simulate", observed={"kind": "lcdm", "root_seed": 99})  # toy sims, an lcdm observed map
    assert beside.simulate.observed.generator(beside.generator).spectrum == "planck2018"


def test_patches_without_a_local_statistic_are_refused(tmp_path):
    """measure.patches with statistics of which none is local would measure nothing per patch
    (the group then said patch_nside 2 over no local variable)."""
    with pytest.raises(ValueError, match=r"measure: statistics \['alpha', 'D', 'V1'\]: none is "
                                         r"local, so the patches would measure nothing; add one of \['alpha_local'"):
        load(tmp_path, "measure", statistics=["alpha", "D", "V1"], patches={"nside": 2})
    assert load(tmp_path, "measure", statistics=["alpha", "D", "D_local"], patches={"nside": 2}).measure.patches
