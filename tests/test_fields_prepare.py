"""T, E and B prepared alike from files with known alms: T from I (spin 0, INT_BEAM, the
temperature pixel window), B from Q/U; sources hand out I when asked; ingest fills T, E and B
stores reading every file once."""

import collections
import shutil

import numpy as np
import pytest
import xarray as xr

from ensemble import beams, lookalike, pipeline, planck, sources, sphere
from ensemble.compute import Executor
from ensemble.conventions import ALL_FIELDS, FIELDS
from ensemble.generators import gaussian_alm
from ensemble.pixwin import pixel_window
from ensemble.prepare import PreparationConfig, prepare_alm
from ensemble.spectra import planck2018_lcdm

NSIDE_IN, NSIDE_OUT, FWHM_IN = 256, 64, 5.0


def rel_rms(a, b):
    return np.sqrt(np.mean((a - b) ** 2, axis=-1) / np.mean(b**2, axis=-1))


@pytest.fixture(scope="module")
def known_sky(tmp_path_factory):
    """Known T, E, B alms (ΛCDM, μK) observed with 5' beams (spin 0 for T, 2 for E, B) and the
    pixel windows at Nside 256, written as SMICA look-alikes (K_CMB, NESTED): the whole sky, and
    the same T and B with E = 0."""
    lmax = 3 * NSIDE_IN - 1
    rng = np.random.default_rng(11)
    alm = {f: gaussian_alm(planck2018_lcdm(f * 2, lmax), rng) for f in "TEB"}
    window_t, window_p = pixel_window(NSIDE_IN, lmax, pol=True)
    bt = beams.gaussian_beam(FWHM_IN, lmax, spin=0) * window_t
    bp = beams.gaussian_beam(FWHM_IN, lmax, spin=2) * window_p
    i = sphere.synthesis(sphere.almxfl(alm["T"], bt), NSIDE_IN)
    directory = tmp_path_factory.mktemp("fields")
    paths = {}
    for name, e in (("sky", alm["E"]), ("no-e", np.zeros_like(alm["E"]))):
        qu = sphere.synthesis(np.stack([sphere.almxfl(e, bp), sphere.almxfl(alm["B"], bp)]), NSIDE_IN, spin=2)
        paths[name] = planck.write_component_map(directory / f"COM_CMB_IQU-{name}_0256_R3.00_full.fits",
                                                 np.concatenate([i[None], qu]), mask=np.ones(i.size),
                                                 fwhm_arcmin=FWHM_IN)
    return alm, paths


def recovery_error(alm, path, field) -> np.ndarray:
    """Relative rms error, per map field, of ``field`` prepared from the file ``path`` against the
    same operations in harmonic space (b_in and p_in cancel, leaving the 1° beam)."""
    maps = planck.read_component_map(path, intensity=True)
    config = PreparationConfig(nside_out=NSIDE_OUT, field=field, second_derivatives=True)
    out = config.prepare(maps.q, maps.u, maps.i_beam if field == "T" else maps.beam, nside_in=maps.nside, i=maps.i)
    b_out = beams.gaussian_beam(60.0, config.ell_max, spin=0 if field == "T" else 2)
    b_out[:2] = 0.0
    assert out.shape == (len(ALL_FIELDS), 12 * NSIDE_OUT**2)
    assert config.attrs()["field"] == field and config.attrs()["fields"] == list(ALL_FIELDS)
    return rel_rms(out, prepare_alm(alm[field], b_out, NSIDE_OUT, second_derivatives=True))


@pytest.mark.parametrize("field, sky", [("T", "sky"), ("E", "sky"), ("B", "no-e")])
def test_fields_are_recovered_from_the_file(known_sky, field, sky):
    alm, paths = known_sky
    err = recovery_error(alm, paths[sky], field)
    assert np.all(err < 1e-3), err


def test_b_beside_e_carries_the_pixelisation_leakage(known_sky):
    """With E present, E → B leakage of the Nside-256 analysis (≈1e-4 of E) is ≈0.7% of B."""
    alm, paths = known_sky
    err = recovery_error(alm, paths["sky"], "B")
    assert np.all(err < 1e-2) and np.all(err > 1e-3), err


def test_temperature_needs_the_intensity_map(known_sky):
    _, paths = known_sky
    maps = planck.read_component_map(paths["sky"])
    assert maps.i is None and maps.i_beam is not None
    with pytest.raises(ValueError, match=r"T needs the I map; read it with the source \(intensity=True\)"):
        PreparationConfig(nside_out=NSIDE_OUT, field="T").prepare(maps.q, maps.u, maps.i_beam, i=maps.i)
    with pytest.raises(ValueError, match="field must be one of"):
        PreparationConfig(field="Q")


@pytest.fixture(scope="module")
def datadir(tmp_path_factory):
    d = tmp_path_factory.mktemp("lookalikes")
    lookalike.write_lookalikes(d, nside=32, nsims=3, pipelines=("smica",), splits=False)
    return d


def test_source_hands_out_intensity_with_its_beam(datadir):
    src = sources.get_source("smica", data_dir=datadir, intensity=True)
    sim, observed = src.simulation(1), src.observed()
    assert sim.i is not None and sim.i_beam is None and observed.i is not None
    beam = planck.read_beam(src.observed_path())
    np.testing.assert_array_equal(src.simulation_intensity_beam(), beam.int_beam)
    np.testing.assert_array_equal(observed.i_beam, beam.int_beam)
    cmb, noise = (planck.read_qu(p, intensity=True) for p in src.ffp10.paths(1))
    np.testing.assert_array_equal(sim.i, cmb.i + noise.i)
    config = PreparationConfig(nside_out=16, field="T")
    expect = config.prepare(None, None, beam.int_beam, i=cmb.i + noise.i)
    np.testing.assert_array_equal(src.prepared(config).draw(1), expect)
    gaussian = sources.get_source("smica", data_dir=datadir, intensity=True, fwhm_arcmin=5.0)
    np.testing.assert_allclose(gaussian.simulation_intensity_beam(), beams.gaussian_beam(5.0, 128, spin=0))


def test_synthetic_source_keeps_its_polarization_with_intensity():
    plain = sources.get_source("synthetic", nside=32, nsims=2)
    both = sources.get_source("synthetic", nside=32, nsims=2, intensity=True)
    np.testing.assert_array_equal(plain.simulation(1).q, both.simulation(1).q)
    t = both.prepared(PreparationConfig(nside_out=16, field="T")).draw(1)
    assert t.shape == (3, 12 * 16**2) and np.isfinite(t).all()


def test_ingest_fills_t_e_b_stores_reading_each_file_once(datadir, tmp_path, monkeypatch):
    reads = collections.Counter()
    read_qu = planck.read_qu

    def counted(path, **kwargs):
        reads[str(path)] += 1
        return read_qu(path, **kwargs)

    monkeypatch.setattr(planck, "read_qu", counted)
    ensembles, stores = {}, {}
    for kind in ("cmb+noise", "cmb", "noise"):
        src = sources.get_source("smica", data_dir=datadir, kind=kind, intensity=True)
        for field in "TEB":
            key = kind if field == "E" else f"{kind} {field}"
            ensembles[key] = src.prepared(PreparationConfig(nside_out=16, field=field))
            stores[key] = tmp_path / f"{kind}-{field}.zarr"
    pipeline.ingest(ensembles, stores, executor=Executor(num_threads=1, progress=False))
    sims = [r for r in reads if "_mc_" in r]
    assert len(sims) == 6 and all(reads[r] == 1 for r in sims), reads
    for key, path in stores.items():
        ds = xr.open_zarr(path, consolidated=False)
        assert ds.attrs["field"] == ensembles[key].config.field and ds.attrs["fields"] == list(FIELDS)
        assert ds.attrs["sim_kind"] == ensembles[key].kind
        assert not any("times the observed map's" in n for notes in ds.attrs["notes"].values() for n in notes), key
        np.testing.assert_array_equal(ds.maps.sel(sim=2).values, ensembles[key].draw(2).astype(np.float32))


def test_a_temperature_noise_map_read_1000_times_too_strong_is_noted(datadir, tmp_path):
    """T noise is a few thousandths of the data's rms: read 1000 times too strong (mK as K) it
    is still below the 30x bound of signal maps, but above the noise maps' 3x."""
    from astropy.io import fits

    data = tmp_path / "data"
    shutil.copytree(datadir, data)
    with fits.open(data / planck.NOISE_PATTERN.format(method="smica", k=1), mode="update") as hdul:
        hdul[1].data["I_STOKES"] *= 1000
    src = sources.get_source("smica", data_dir=data, kind="noise", intensity=True)
    ensemble = src.prepared(PreparationConfig(nside_out=16, field="T"))
    with pytest.warns(pipeline.IngestWarning, match=r"sim 1 \(noise\): the rms of its prepared map is"):
        pipeline.ingest({"noise": ensemble}, {"noise": tmp_path / "noise-T.zarr"},
                        executor=Executor(num_threads=1, progress=False))
    notes = xr.open_zarr(tmp_path / "noise-T.zarr", consolidated=False).attrs["notes"]
    assert list(notes) == ["1"]
