"""The `files` source, configured from YAML alone: look-alike files rewritten in another layout
(other names, RING, μK, IAU, other columns, a separate text beam file) are
ingested to the same maps as the Planck-layout originals through the built-in source."""

import numpy as np
import pytest
import yaml

from ensemble import cli, store
from ensemble.beams import gaussian_beam
from ensemble.healpix_fits import write_healpix_table
from ensemble.lookalike import write_lookalikes
from ensemble.planck import CMB_PATTERN, NOISE_PATTERN, component_map_name, read_beam, read_qu

NSIDE, NSIMS = 32, 3
PREPARATION = {"nside_out": 16, "fwhm_out_arcmin": 60.0, "niter": 3}


def rewrite(src, folder):
    """The Planck-layout file ``src`` as ``folder``: RING, μK_CMB, IAU, columns QQ, UU after a T."""
    maps = read_qu(src, intensity=True)
    write_healpix_table(folder, {"T": maps.i, "QQ": maps.q, "UU": -maps.u}, ordering="RING", units="uK_CMB",
                        polcconv="IAU")


def test_another_layout_gives_the_same_maps(tmp_path):
    planck, other = tmp_path / "planck", tmp_path / "other"
    write_lookalikes(planck, nside=NSIDE, nsims=NSIMS, pipelines=("smica",), splits=False)
    (other / "sims").mkdir(parents=True)
    observed = planck / component_map_name("smica", NSIDE)
    rewrite(observed, other / "sky.fits")
    np.savetxt(other / "beam_bl.txt", np.stack([np.arange(read_beam(observed).pol_beam.size),
                                                read_beam(observed).pol_beam], axis=1))
    for k in range(NSIMS):
        rewrite(planck / CMB_PATTERN.format(method="smica", k=k), other / "sims" / f"lensed-cmb-{k:03d}.fits")
        rewrite(planck / NOISE_PATTERN.format(method="smica", k=k), other / "sims" / f"noise_{k}.fits")
    runs = {
        "planck": {"name": "smica", "data_dir": str(planck)},
        "files": {"name": "files", "data_dir": str(other), "observed": "sky.fits",
                  "cmb": "sims/lensed-cmb-{k:03d}.fits", "noise": "sims/noise_{k}.fits", "columns": ["QQ", "UU"],
                  "units": "uK_CMB", "polcconv": "auto", "beam": {"file": "beam_bl.txt", "column": 1}},
    }
    for name, source in runs.items():
        cfg = {"source": source, "ingest": {"preparation": PREPARATION,
                                            "stores": {"cmb+noise": str(tmp_path / f"{name}-maps.zarr"),
                                                       "noise": str(tmp_path / f"{name}-noise.zarr")}}}
        (tmp_path / f"{name}.yaml").write_text(yaml.safe_dump(cfg))
        assert cli.main(["run", str(tmp_path / f"{name}.yaml"), "--quiet"]) == 0
    for kind in ("maps", "noise"):
        got, expect = (store.open_dataset(tmp_path / f"{name}-{kind}.zarr") for name in ("files", "planck"))
        assert got.sim.values.tolist() == list(range(NSIMS)) and bool(got.complete.all())
        np.testing.assert_allclose(got.maps.values, expect.maps.values, rtol=1e-4, atol=1e-4 * float(expect.maps.std()))
        np.testing.assert_allclose(got.observed.values, expect.observed.values, rtol=1e-4,
                                   atol=1e-4 * float(expect.observed.std()))
    assert store.open_dataset(tmp_path / "files-maps.zarr").observed.attrs["polcconv"] == "IAU (U flipped to COSMO)"


def test_ordering_from_the_config_overrides_a_wrong_header(tmp_path):
    from ensemble import sphere
    from ensemble.sources import get_source

    rng = np.random.default_rng(1)
    q, u = rng.standard_normal((2, 12 * 8**2))
    nested = sphere.ring_to_nest(np.stack([q, u]))
    write_healpix_table(tmp_path / "map.fits", {"Q": nested[0], "U": nested[1]}, ordering="RING", units="uK_CMB")
    source = get_source("files", data_dir=str(tmp_path), observed="map.fits", cmb="sim_{k}.fits", kind="cmb",
                        ordering="NESTED", beam={"fwhm_arcmin": 30.0})
    maps = source.observed()
    np.testing.assert_allclose(maps.q, q, rtol=1e-6)
    np.testing.assert_allclose(maps.u, u, rtol=1e-6)
    assert "the header says RING" in maps.attrs["ordering_in"]


@pytest.fixture(scope="module")
def planck_files(tmp_path_factory):
    """Nside-16 look-alikes in the Planck layout, a text beam "l b_l" and the source options reading them."""
    d = tmp_path_factory.mktemp("files")
    write_lookalikes(d, nside=16, nsims=1, pipelines=("smica",), splits=False)
    observed = component_map_name("smica", 16)
    np.savetxt(d / "lb.txt", np.stack([np.arange(65), read_beam(d / observed).pol_beam], axis=1))
    return d, {"data_dir": str(d), "observed": observed, "cmb": CMB_PATTERN.format(method="smica", k=0).replace(
        "00000", "{k:05d}"), "kind": "cmb", "beam": {"file": "lb.txt", "column": 1}}


@pytest.mark.parametrize("change,match", [
    ({"cmb": "dx12_v3_smica_cmb_mc_00000_raw.fits"}, r"pattern '.*00000_raw\.fits': expected one field \{k\}"),
    ({"columns": ["Q_STOKES"]}, r"columns must be \[Q, U\], two names or two 0-based positions, got \['Q_STOKES'\]"),
    ({"beam": {"file": "lb.txt"}}, r"lb\.txt: 2 columns and no beam column; give beam\.column"),
    ({"beam": {"file": "lb.txt", "column": 5}}, r"lb\.txt: no beam column 5 \(columns: \[0, 1\]\)"),
    ({"beam": {"file": "lb.txt", "column": 0}}, r"column 0 of .*lb\.txt: not a beam transfer function \(b_0 = 0"),
    ({"beam": {"file": "COM_CMB_IQU-smica_0016_R3.00_full.fits", "hdu": 5, "column": "POL_BEAM"}},
     r"smica_0016_R3\.00_full\.fits: beam HDU 5 is not a table \(the file has 3 HDUs\)"),
    ({"beam": {"file": "COM_CMB_IQU-smica_0016_R3.00_full.fits", "hdu": 2, "column": "PBEAM"}},
     r"full\.fits HDU 2: no beam column 'PBEAM' \(columns: \['INT_BEAM', 'POL_BEAM'\]\)"),
    ({"beam": {"fwhm_arcmin": "five"}}, r"files source: beam: fwhm_arcmin = 'five', expected a number"),
    ({"beam": {"fwhm_arcmin": -5}}, r"files source: beam: fwhm_arcmin = -5, expected a number"),
])
def test_config_mistakes_are_refused_when_the_source_is_built(planck_files, change, match):
    from ensemble.sources import get_source

    with pytest.raises(ValueError, match=match):
        get_source("files", **{**planck_files[1], **change})


def test_a_pattern_matching_the_observed_file_is_refused(planck_files):
    """The observed file taken for a simulation would be measured as one of the ensemble."""
    from ensemble.sources import get_source

    source = get_source("files", **{**planck_files[1], "cmb": "COM_CMB_IQU-smica_00{k}_R3.00_full.fits"})
    with pytest.raises(ValueError, match=r"files source: the cmb pattern 'COM_CMB_IQU-smica_00\{k\}_R3\.00_full\.fits' "
                                         r"matches the observed file .*smica_0016_R3\.00_full\.fits \(as simulation "
                                         r"16\); make the patterns match the simulations only"):
        source.simulation_ids()


def test_named_columns_must_be_in_the_file(planck_files):
    from ensemble.healpix_fits import FitsFormatError
    from ensemble.sources import get_source

    source = get_source("files", **{**planck_files[1], "columns": ["QQ", "UU"]})
    with pytest.raises(FitsFormatError, match=r"cmb_mc_00000_raw\.fits HDU 1: no column QQ \(columns: "):
        source.simulation(0)


def test_a_short_beam_or_a_low_input_nside_is_named(planck_files):
    from ensemble.prepare import PreparationConfig
    from ensemble.sources import get_source

    d, options = planck_files
    np.savetxt(d / "short.txt", read_beam(d / options["observed"]).pol_beam[:20])
    short = get_source("files", **{**options, "beam": {"file": "short.txt"}}).prepared(PreparationConfig(nside_out=8))
    with pytest.raises(ValueError, match=r"column 0 of .*short\.txt: need b_l for 0 ≤ l ≤ 23, got shape \(20,\)"):
        short.observed()
    with pytest.raises(ValueError, match=r"cmb_mc_00000_raw\.fits\): Nside 16 holds l ≤ 47, but the preparation "
                                         r"needs lmax 95"):
        get_source("files", **options).prepared(PreparationConfig(nside_out=32)).draw(0)


def test_relative_and_absolute_paths_record_the_same_attrs(planck_files, monkeypatch):
    from ensemble.sources import get_source

    d, options = planck_files
    monkeypatch.chdir(d.parent)
    relative = get_source("files", **{**options, "data_dir": d.name, "beam": {"file": f"../{d.name}/lb.txt",
                                                                               "column": 1}}).attrs()
    assert relative == get_source("files", **options).attrs()


def test_a_changed_beam_file_changes_the_attrs_checked_against_a_store(planck_files, tmp_path):
    """The beam file is recorded by its b_l too: rewritten between two ingests (5' then 30'),
    the store's check refuses it instead of mixing maps made with two beams."""
    from ensemble.sources import get_source

    d, options = planck_files
    beam = tmp_path / "beam.txt"
    np.savetxt(beam, read_beam(d / options["observed"]).pol_beam)
    before = get_source("files", **{**options, "beam": {"file": str(beam)}}).attrs()
    np.savetxt(beam, gaussian_beam(30.0, 64, spin=2))
    after = get_source("files", **{**options, "beam": {"file": str(beam)}}).attrs()
    assert before["beam"] == after["beam"] and before["beam_sha256"] != after["beam_sha256"]
