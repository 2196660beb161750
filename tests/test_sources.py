"""Map sources: built-ins on look-alike files, the entry-point registry and a plug-in package."""

import sys
import tomllib
from pathlib import Path

import healpy as hp
import numpy as np
import pytest

from ensemble import ensembles, lookalike, planck, sources, statistics, theory
from ensemble.beams import gaussian_beam
from ensemble.healpix_fits import write_healpix_table
from ensemble.masks import Footprint
from ensemble.prepare import PreparationConfig, prepare_e

NSIDE = 64
PLUGIN_DIR = Path(__file__).parent / "plugin_example"
PLUGIN_MODULE = "ensemble_example_source"


@pytest.fixture(scope="module")
def datadir(tmp_path_factory):
    d = tmp_path_factory.mktemp("planck")
    lookalike.write_lookalikes(d, nside=NSIDE, nsims=3, missing_cmb=(1,), pipelines=("smica", "toy"), splits=False)
    return d


@pytest.fixture
def plugin(tmp_path, monkeypatch):
    """Install tests/plugin_example as a distribution: a dist-info whose entry_points.txt is the
    package's ``[project.entry-points]`` table, on sys.path with the package."""
    meta = tomllib.loads((PLUGIN_DIR / "pyproject.toml").read_text())["project"]
    dist = tmp_path / f"{meta['name'].replace('-', '_')}-{meta['version']}.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {meta['name']}\nVersion: {meta['version']}\n")
    lines = [line for group, eps in meta["entry-points"].items()
             for line in (f"[{group}]", *(f"{k} = {v}" for k, v in eps.items()))]
    (dist / "entry_points.txt").write_text("\n".join(lines) + "\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.syspath_prepend(str(PLUGIN_DIR))
    monkeypatch.delitem(sys.modules, PLUGIN_MODULE, raising=False)
    yield dist
    sys.modules.pop(PLUGIN_MODULE, None)


def test_builtins_are_registered():
    names = [row[0] for row in sources.list_sources()]
    assert {"smica", "nilc", "sevem", "commander", "synthetic"} <= set(names)
    rows = {row[0]: row for row in sources.list_sources()}
    assert rows["smica"][1] == "ensemble.planck" and "SMICA" in rows["smica"][2]
    assert rows["synthetic"][1] == "ensemble.sources"
    assert sources.get_source("nilc").pipeline == "nilc"
    with pytest.raises(KeyError, match="unknown source 'nope'; available: .*smica"):
        sources.get_source("nope")
    with pytest.raises(ValueError, match=r"^source 'smica': unknown colour \(its options: \['allow_unseen', "):
        sources.get_source("smica", colour="blue")
    with pytest.raises(ValueError, match=r"^source 'files': missing beam \(required\); unknown colour \(its options"):
        sources.get_source("files", data_dir=".", observed="a.fits", cmb="c{k}.fits", colour="blue")


def test_smica_simulation_is_cmb_plus_noise_prepared_like_the_data(datadir):
    src = sources.get_source("smica", data_dir=datadir)
    assert src.simulation_ids().tolist() == [0, 2]
    ens = src.prepared(PreparationConfig(nside_out=32))
    # independent path: healpy reads the two files, the file's beam is used for the sims
    qu = sum(hp.read_map(datadir / f"dx12_v3_smica_{kind}_mc_00002_raw.fits", field=(1, 2), dtype=np.float64)
             for kind in ("cmb", "noise")) * 1e6
    beam = planck.read_beam(datadir / planck.component_map_name("smica", NSIDE)).pol_beam
    expect = prepare_e(qu[0], qu[1], beam_in=beam, nside_out=32)
    attrs = ens.attrs()
    np.testing.assert_allclose(ens.draw(2), expect, rtol=1e-10, atol=1e-12 * np.abs(expect).max())
    assert ens.draw_batch([0, 2]).shape == (2, 3, 12 * 32**2)
    assert ens.attrs() == attrs and attrs["nside"] == 32 and attrs["units"] == "uK"
    assert attrs["beam"].startswith("POL_BEAM") and attrs["sim_kind"] == "cmb+noise"
    assert src.listing()["ffp10_skipped"] == {"cmb": [1], "noise": []} and src.listing()["ffp10_n"] == 2


def test_prepared_ensemble_is_an_ensemble(datadir):
    src = sources.get_source("smica", data_dir=datadir, kind="noise")
    ens = src.prepared(PreparationConfig(nside_out=16, fwhm_out_arcmin=120.0))
    assert isinstance(ens, ensembles.Ensemble) and ens.source is src
    assert (ens.nside, ens.lmax) == (16, 47) and ens.sims.dtype == np.int64 and ens.sims.tolist() == [0, 1, 2]
    batch = ens.draw_batch(np.array([2, 0]), dtype=np.float32)
    assert batch.shape == (2, 3, 12 * 16**2) and batch.dtype == np.float32
    np.testing.assert_array_equal(batch[1], ens.draw(0).astype(np.float32))
    maps, attrs = ens.observed()
    assert maps.shape == (3, 12 * 16**2) and maps.dtype == np.float64
    assert attrs["file"] == str(src.observed_path()) and attrs["polcconv"] == "COSMO" and attrs["notes"] == []
    assert attrs["beam"].startswith("POL_BEAM") and attrs["ordering_in"] == "NESTED"
    np.testing.assert_array_equal(maps, ens.prepare(src.observed()))


def test_simulation_nside_must_match_the_data(tmp_path, datadir):
    for f in datadir.glob("COM_CMB_IQU-smica*"):
        (tmp_path / f.name).symlink_to(f)
    sky = lookalike.sky_iqu(32, np.random.default_rng(0)) * 1e-6
    for kind in ("cmb", "noise"):
        write_healpix_table(tmp_path / f"dx12_v3_smica_{kind}_mc_00000_raw.fits",
                            dict(zip(planck.COMP_MAP_COLUMNS[:3], sky)))
    with pytest.raises(ValueError, match="simulation 0 .* has Nside 32 but the observed map .*smica.* has Nside 64"):
        sources.get_source("smica", data_dir=tmp_path).simulation(0)


def test_synthetic_source_matches_gaussian_theory():
    src = sources.get_source("synthetic", nside=64, nsims=8, noise_uk_arcmin=0.0)
    config = PreparationConfig(nside_out=32)
    ens = src.prepared(config)
    maps = ens.draw_batch(range(8))
    np.testing.assert_array_equal(maps[3], ens.draw(3))  # a sim does not depend on the others
    cl = lookalike.sky_spectra(config.ell_max)["EE"]
    sigma0_sq, sigma1_sq = theory.spectral_moments(cl, gaussian_beam(60.0, config.ell_max, spin=2))
    assert np.mean(maps[:, 0].var(axis=1)) / sigma0_sq == pytest.approx(1.0, abs=0.08)
    grad = maps[:, 1] ** 2 + maps[:, 2] ** 2
    assert np.mean(grad.mean(axis=1)) / sigma1_sq == pytest.approx(1.0, abs=0.08)


def test_plugin_is_discovered_through_the_entry_point_group_and_measured(plugin, datadir):
    assert PLUGIN_MODULE not in sys.modules
    found = sources.available_sources()
    assert "toy-pipeline" in found and found["toy-pipeline"].__module__ == PLUGIN_MODULE
    assert ("toy-pipeline", PLUGIN_MODULE, found["toy-pipeline"].description) in sources.list_sources()
    src = sources.get_source("toy-pipeline", data_dir=datadir)
    config = PreparationConfig(nside_out=32)
    observed, attrs = src.prepared(config).observed()
    direct = planck.read_component_map(datadir / planck.component_map_name("toy", NSIDE))
    np.testing.assert_array_equal(observed, config.prepare(direct.q, direct.u, direct.beam))
    assert attrs["file"] == str(datadir / planck.component_map_name("toy", NSIDE))
    footprint = Footprint.from_fits(datadir / planck.MASK_NAME.format(nside=NSIDE), 32)
    ds = statistics.measure(observed, footprint, statistics.Thresholds.uniform(-2, 2, 9))
    assert np.all((ds.alpha > 0) & (ds.alpha <= 1)) and float(ds.D) >= 1
    assert src.simulation_ids().tolist() == [0, 2]


def test_plugin_is_absent_without_its_distribution():
    assert "toy-pipeline" not in sources.available_sources()


def test_broken_plugins_are_skipped_with_a_warning(tmp_path, monkeypatch):
    dist = tmp_path / "broken-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: broken\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        "[ensemble.sources]\nmissing = no_such_module_xyz:Source\nnotasource = json:JSONDecoder\n"
        "smica = ensemble.sources:SyntheticSource\nnilc = ensemble.planck:NilcSource\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.warns(RuntimeWarning) as caught:
        found = sources.available_sources()
    messages = " ".join(str(w.message) for w in caught)
    assert "'missing'" in messages and "'notasource'" in messages and "name is taken" in messages
    assert "'nilc'" not in messages  # the built-in's own entry point is not a clash
    assert found["smica"] is planck.SmicaSource and "missing" not in found and "notasource" not in found
