"""`configs/planck_pr3_*.yaml`, the paper's analysis on the real files, each run end to end by
`ensemble run` on small look-alike files (the data paths from the environment), scaled down."""

import json
from pathlib import Path

import pytest
import yaml

from ensemble import cli, config, query
from ensemble.lookalike import write_lookalikes
from ensemble.planck import MASK_NAME, PIPELINES

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def lookalike_data(folder: Path, pipelines=PIPELINES) -> Path:
    """Look-alike files of ``pipelines`` at Nside 32 (4 sims), the mask also under its Nside-2048 name."""
    data = folder / "data"
    write_lookalikes(data, nside=32, nsims=4, pipelines=pipelines, splits=False)
    (data / MASK_NAME.format(nside=2048)).symlink_to(data / MASK_NAME.format(nside=32))
    return data


def scaled_run(pipeline: str, folder: Path, monkeypatch) -> Path:
    """``configs/planck_pr3_<pipeline>.yaml`` at Nside 16 with 9 thresholds on threads, run in ``folder``."""
    cfg = yaml.safe_load((CONFIGS / f"planck_pr3_{pipeline}.yaml").read_text())
    cfg["ingest"]["preparation"]["nside_out"] = 16
    cfg["measure"].update(thresholds={"start": -2.0, "stop": 2.0, "num": 9}, directions_nside=2, chunk_size=2)
    cfg["report"]["spectra_sims"] = 4
    cfg["compute"] = {"scheduler": "threads"}
    path = folder / "run.yaml"
    path.write_text(yaml.safe_dump(cfg))
    monkeypatch.chdir(folder)
    assert cli.main(["run", str(path), "--quiet"]) == 0
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return lookalike_data(tmp_path_factory.mktemp("planck"))


@pytest.mark.parametrize("pipeline", PIPELINES)
def test_config_runs_end_to_end_on_lookalikes(pipeline, data, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PLANCK_PR3", str(data))
    monkeypatch.setenv("PLANCK_FFP10", str(data))
    run = scaled_run(pipeline, tmp_path, monkeypatch)
    out = capsys.readouterr().out
    cfg = config.load_config(run)
    results, group = cfg.measure.results, cfg.measure.group
    assert set(query.groups(results)) == {group, f"{group}-noise"}
    numbers = json.loads((Path(f"{pipeline}-results-report") / group / "summary.json").read_text())
    stored = query.open_part(results, group, "inference")
    assert numbers["alpha_calibrated_p"] == float(stored.alpha_calibrated_p) and numbers["n_sims"] == 4
    assert numbers["gamma"] > 0 and "D_noise_median_sims" in numbers
    assert f"report: {pipeline}-results-report/{group}/report.html" in out
    assert config.load_config(f"{pipeline}-results.{group}.config.yaml") == cfg  # the resolved config


def test_unset_data_variable_is_named(monkeypatch, capsys):
    monkeypatch.delenv("PLANCK_PR3", raising=False)
    assert cli.main(["config", "check", str(CONFIGS / "planck_pr3_smica.yaml")]) == 2
    err = capsys.readouterr().err
    assert "source.data_dir: environment variable PLANCK_PR3 is not set" in err


@pytest.mark.parametrize("value", ["", " "])
def test_empty_data_variable_is_named(monkeypatch, capsys, value):
    monkeypatch.setenv("PLANCK_PR3", value)
    monkeypatch.setenv("PLANCK_FFP10", "/data/ffp10")
    assert cli.main(["config", "check", str(CONFIGS / "planck_pr3_smica.yaml")]) == 2
    assert "source.data_dir: environment variable PLANCK_PR3 is empty" in capsys.readouterr().err
