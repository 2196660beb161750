"""The JSON schema of configs for editors (`configs/ensemble-config.schema.json`) is the one
the pydantic models give, and every example config validates."""

from pathlib import Path

import pytest

from ensemble import config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_committed_schema_is_current():
    assert (CONFIGS / "ensemble-config.schema.json").read_text() == config.json_schema(), \
        "regenerate it: ensemble config schema > configs/ensemble-config.schema.json"


@pytest.mark.parametrize("path", sorted(CONFIGS.glob("*.yaml")), ids=lambda p: p.name)
def test_every_config_validates(path, monkeypatch):
    monkeypatch.setenv("PLANCK_PR3", "/data/pr3")
    monkeypatch.setenv("PLANCK_FFP10", "/data/ffp10")
    cfg = config.load_config(path)
    assert cfg.measure is not None and "${" not in config.dump_config(cfg)
