"""`ensemble report`: every figure as a valid PNG, the summary and tables equal to the stored
inference, the EE spectra of the sims unbiased against the input spectrum, and the mask checked."""

import json

import numpy as np
import pytest

from ensemble import beams, cli, generators, pipeline, powerspec, query, report, store
from ensemble.ensembles import Generated
from tests.test_query import GROUP, NSIDE, NSIM, build_store

PNG = b"\x89PNG\r\n\x1a\n"
FIGURES = ("alpha", "alpha_correlation", "alpha_distribution", "trace", "D", "f_map", "spectra")
TEXTS = ("summary.json", "summary.txt", "tables.txt", "report.html", "report-files.txt")
SPECTRA_SIMS = 30


@pytest.fixture(scope="module")
def reported(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("report")
    config, results = build_store(tmp)
    out = tmp / "figures"
    assert cli.main(["report", str(config), "--out", str(out), "--spectra-sims", str(SPECTRA_SIMS), "--quiet"]) == 0
    return config, results, out


def test_every_figure_is_a_png(reported):
    *_, out = reported
    for name in FIGURES:
        data = (out / f"{name}.png").read_bytes()
        assert data[:8] == PNG and len(data) > 10_000, name


def test_summary_equals_the_inference_store(reported):
    _, results, out = reported
    numbers = json.loads((out / "summary.json").read_text())
    stored = query.open_part(results, GROUP, "inference").load()  # written by `report` itself
    assert numbers["alpha_fisher_p"] == float(stored.alpha_fisher_p)
    assert numbers["alpha_calibrated_p"] == float(stored.alpha_calibrated_p)
    assert numbers["D"] == float(stored.D.sel(result="value")) and numbers["D_p"] == float(stored.D.sel(result="p"))
    assert numbers["D_median_sims"] == float(stored.D.sel(result="median"))
    assert numbers["n_sims"] == NSIM and numbers["thresholds"] == stored.nu.values.tolist()
    assert numbers["mask"] == "|b|>12.7" and numbers["fsky"] == stored.attrs["fsky"]
    assert numbers["spectra"]["n_sims"] == SPECTRA_SIMS
    text = (out / "summary.txt").read_text()
    assert f"alpha_calibrated_p      {numbers['alpha_calibrated_p']}" in text
    assert (out / "tables.txt").read_text() == report.tables(stored)


def test_tables_hold_every_inferred_statistic(reported):
    _, results, out = reported
    stored = query.open_part(results, GROUP, "inference").load()
    text = report.tables(stored)
    for name in ("alpha", "trace"):
        block = text.split(f"{name}: rows nu; columns result\n")[1].split("\n\n")[0].splitlines()
        assert block[0].split() == ["nu", "value", "median", "low", "high", "p"]
        rows = np.array([[float(v) for v in line.split()] for line in block[1:]])
        np.testing.assert_allclose(rows[:, 1:], stored[name].values, rtol=1e-5)
    assert "D: columns result" in text


def test_spectra_of_the_sims_recover_the_input_spectrum(reported):
    config, results, _ = reported
    mask = query.open_part(results, GROUP, "sims").attrs
    from ensemble import masks

    footprint = masks.Footprint(masks.galactic_cut(NSIDE, 12.7))
    assert footprint.digest == mask["mask_sha256"]
    spec = report.spectra(results.parent / "maps.zarr", footprint, nsims=SPECTRA_SIMS)
    lmax = 3 * NSIDE - 1
    theory = powerspec.Bins(tuple(spec.l_min.values), tuple(spec.l_max.values), dl=True).bin(
        generators.toy_spectrum(lmax))
    error = spec.cl_std.values / np.sqrt(SPECTRA_SIMS)
    assert np.all(np.abs(spec.cl_mean.values - theory) < 4 * error)
    assert np.allclose(spec.residual, (spec.data_cl - spec.cl_mean) / spec.cl_std)
    # without the beam removed the high bands would be far too low
    assert beams.gaussian_beam(120.0, lmax, spin=2)[int(spec.l_max[-1])] ** 2 < 0.5


def test_spectra_of_t_maps_remove_the_spin_0_beam_and_say_tt(tmp_path, monkeypatch):
    from ensemble import masks, plots, spectra

    gen = spectra.gaussian_si(nside=16, fwhm_arcmin=120.0, field="T")
    pipeline.simulate(Generated(gen, range(4), (gen, 99), describe={"fwhm_arcmin": 120.0}), tmp_path / "t.zarr")
    spins = []
    real = beams.gaussian_beam
    monkeypatch.setattr(beams, "gaussian_beam", lambda *a, spin=0: spins.append(spin) or real(*a, spin=spin))
    spec = report.spectra(tmp_path / "t.zarr", masks.Footprint.full_sky(16), nsims=4)
    assert spins == [0] and spec.attrs["field"] == "T"
    assert plots.spectra_figure(spec).get_ylabel() == "$D_\\ell^{TT}$"


def test_report_of_a_store_without_maps_or_config(reported, tmp_path, capsys):
    """Into the folder of a report of the config: the files it does not write again (its
    spectra, mask and config) are removed, a file of the user's is kept."""
    import shutil

    _, results, full = reported
    out = tmp_path / "bare"
    shutil.copytree(full, out)
    (out / "notes.txt").write_text("mine")
    (out / "mine").mkdir()
    with open(out / report.FILES, "a") as listed:  # names that are not an earlier report's files
        listed.write(f"mine\n../run.yaml\n/etc/hostname\n..\nnotes.txt\n.png\n{report.FILES}\n")
    (tmp_path / "run.yaml").write_text("kept")
    assert {"spectra.png", "mask.png", "config.yaml"} <= {p.name for p in out.iterdir()}
    assert cli.main(["report", str(results), "--out", str(out), "--quiet"]) == 0
    expect = [f"{n}.png" for n in FIGURES if n != "spectra"] + list(TEXTS) + ["notes.txt", "mine"]
    assert sorted(p.name for p in out.iterdir()) == sorted(expect) and (tmp_path / "run.yaml").exists()
    assert sorted((out / report.FILES).read_text().split()) == sorted(set(expect) - {"notes.txt", "mine", report.FILES})
    assert "spectra" not in json.loads((out / "summary.json").read_text())
    code = cli.main(["report", str(results), "--out", str(out), "--maps", str(results.parent / "maps.zarr"),
                     "--galactic-cut", "20", "--quiet"])
    assert code == 2 and "is not the mask of the results" in capsys.readouterr().err


def test_report_options_are_checked(reported, tmp_path, capsys):
    """--maps must exist and hold the observed map the results were measured from; --spectra-sims
    at least 2."""
    _, results, _ = reported
    other = tmp_path / "other.zarr"
    gen = generators.GaussianSI(generators.toy_spectrum(3 * NSIDE - 1), NSIDE, root_seed=2)
    pipeline.simulate(Generated(gen, range(4), (gen, 99)), other)
    cases = [(["--maps", str(tmp_path / "nothing.zarr")], "not found"),
             (["--maps", str(results)], "is not a map store"),
             (["--maps", str(other), "--galactic-cut", "12.7"], "holds another observed map"),
             (["--maps", str(results.parent / "maps.zarr"), "--galactic-cut", "12.7", "--spectra-sims", "1"],
              "at least 2")]
    for extra, message in cases:
        assert cli.main(["report", str(results), "--out", str(tmp_path / "r"), *extra, "--quiet"]) == 2
        assert message in capsys.readouterr().err, extra



def test_a_figure_threshold_outside_the_measured_ones_is_refused(reported, tmp_path):
    _, results, _ = reported
    with pytest.raises(ValueError, match=r"report\.alpha_nu 10: outside the thresholds of .*\(-2\.\.2\)$"):
        report.write_report(results, None, tmp_path / "r", alpha_nu=10.0)
    assert not (tmp_path / "r").exists()


def test_a_report_cut_short_by_a_full_disk_is_not_current(reported, tmp_path):
    """Every output is written whole: a write that fails (here at a file-size limit, as on a
    full disk) leaves no part of the page, the error names it, and the next report writes it."""
    import resource
    import subprocess
    import sys

    config, _, _ = reported
    out = tmp_path / "cut"

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (150_000, 150_000))  # the figures fit, the page does not

    args = ["report", str(config), "--out", str(out), "--spectra-sims", str(SPECTRA_SIMS), "--quiet"]
    proc = subprocess.run([sys.executable, "-m", "ensemble.cli", *args], preexec_fn=limit, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 2 and f"{out / 'report.html'}: File too large" in proc.stderr, proc.stderr
    assert not (out / "report.html").exists() and not list(out.glob(".*"))  # nor a temporary file
    assert cli.main(args) == 0
    assert (out / "report.html").read_text().endswith("</html>\n")


def test_spectra_of_another_map_store_are_refused(reported, tmp_path, capsys):
    """A map store of the same observed map but other simulations (another root_seed) is not
    the one the results were measured from."""
    import yaml

    config, results, _ = reported
    run = yaml.safe_load(config.read_text())
    run["generator"]["root_seed"] = 8
    run["simulate"].update(store=str(tmp_path / "other.zarr"), sims={"start": 0, "stop": 4}, chunk_size=4)
    other_config = tmp_path / "other.yaml"
    other_config.write_text(yaml.safe_dump(run))
    assert cli.main(["simulate", str(other_config), "--quiet"]) == 0
    held = store.read_attrs(results, f"{GROUP}/spectra")["created"]
    code = cli.main(["report", str(results), "--out", str(tmp_path / "r"), "--maps", str(tmp_path / "other.zarr"),
                     "--galactic-cut", "12.7", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "holds other maps than those measured" in err and "root_seed 8 in the store, 7 in the " \
        "results" in err, err
    assert store.read_attrs(results, f"{GROUP}/spectra")["created"] == held


def test_a_noise_store_of_another_nside_is_refused(reported, tmp_path):
    """γ needs noise maps at the maps' Nside: one line, not an IndexError."""
    _, results, _ = reported
    gen = generators.GaussianSI(generators.toy_spectrum(23), 8, root_seed=3)
    pipeline.simulate(Generated(gen, range(4)), tmp_path / "noise8.zarr")
    from ensemble import masks

    footprint = masks.Footprint(masks.galactic_cut(NSIDE, 12.7))
    with pytest.raises(ValueError, match=r"noise store .*noise8.zarr: Nside 8, but the maps .* are Nside 32"):
        report.spectra(results.parent / "maps.zarr", footprint, nsims=4, noise=tmp_path / "noise8.zarr")


def test_an_undefined_gamma_is_said_in_the_headline(tmp_path):
    """Noise above the data's rms leaves γ undefined (null in summary.json): the headline says
    so instead of failing after the report is written."""
    import json

    from ensemble import cli

    numbers = {"n_sims": 4, "mask": "full-sky", "fsky": 1.0, "alpha_fisher_p": 0.5, "alpha_calibrated_p": 0.5,
               "D": 1.1, "D_p": 0.4, "D_median_sims": 1.2, "gamma": None, "D_noise_median_sims": 1.05}
    (tmp_path / "summary.json").write_text(json.dumps(numbers))
    assert ", gamma undefined, noise-only median D 1.05\nreport: " in cli._headline(tmp_path)
    (tmp_path / "summary.json").write_text(json.dumps({**numbers, "V1_fisher_p": 0.01, "V1_calibrated_p": 0.02}))
    assert "sims' median 1.2), V1 Fisher p 0.01, V1 calibrated p 0.02, gamma undefined" in cli._headline(tmp_path)


def test_a_report_into_a_zarr_store_is_refused(reported, capsys):
    _, results, _ = reported
    before = sorted(p.name for p in results.iterdir())
    for out in (results, results.parent / "maps.zarr", results / GROUP):
        assert cli.main(["report", str(results), "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert f"report folder {out} is " in err and ("is a zarr store; choose another folder" in err or
                                                      "is inside the zarr store" in err)
    assert sorted(p.name for p in results.iterdir()) == before


def test_the_headline_holds_the_combined_p_of_every_statistic_combined():
    numbers = {"alpha_fisher_p": 0.3, "V1_fisher_p": 0.1, "V1_calibrated_p": 0.2, "D_local_global_p": 0.5}
    assert report._headline(numbers) == [("alpha_fisher_p", "α Fisher p"), ("V1_fisher_p", "V1 Fisher p"),
                                         ("V1_calibrated_p", "V1 calibrated p"),
                                         ("D_local_global_p", "D_local: whole-sky p")]
