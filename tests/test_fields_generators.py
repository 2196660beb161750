"""Generators of T, E and B maps, with and without second derivatives, through map stores and
measurements; V2 asked of maps without second derivatives is refused, naming the store."""

import numpy as np
import pytest
import xarray as xr
import yaml

from ensemble import beams, masks, pipeline, spectra, statistics, store, theory
from ensemble.compute import Executor
from ensemble.conventions import ALL_FIELDS, FIELDS
from ensemble.ensembles import Generated, MapStore
from ensemble.measurement import MeasurementSpec

NSIDE = 32


@pytest.mark.parametrize("field, spin", [("T", 0), ("E", 2), ("B", 2)])
def test_lcdm_maps_have_the_variance_of_their_spectrum(field, spin):
    gen = spectra.lcdm_e_generator(NSIDE, fwhm_arcmin=120.0, root_seed=3, field=field)
    lmax = 3 * NSIDE - 1
    sigma0_sq, _ = theory.spectral_moments(spectra.planck2018_lcdm(field * 2, lmax),
                                           beams.gaussian_beam(120.0, lmax, spin=spin))
    maps = gen.draw_batch(range(40))
    assert np.mean(maps[:, 0].var(axis=1)) / sigma0_sq == pytest.approx(1.0, abs=0.05)
    assert gen.attrs()["field"] == field and gen.attrs()["fields"] == list(FIELDS)


def test_second_derivatives_leave_the_first_fields_unchanged():
    plain = spectra.gaussian_si(nside=NSIDE, fwhm_arcmin=60.0, root_seed=4)
    second = spectra.gaussian_si(nside=NSIDE, fwhm_arcmin=60.0, root_seed=4, second_derivatives=True)
    maps = second.draw_batch([1, 2], dtype=np.float32)
    assert maps.shape == (2, 6, 12 * NSIDE**2) and second.attrs()["fields"] == list(ALL_FIELDS)
    np.testing.assert_array_equal(maps[:, :3], plain.draw_batch([1, 2], dtype=np.float32))
    np.testing.assert_array_equal(second.draw(2), second.draw_batch([2])[0])
    with pytest.raises(ValueError, match="field 'Q'"):
        spectra.gaussian_si(nside=NSIDE, field="Q")


def test_stored_second_derivatives_are_measured_like_streamed_ones(tmp_path):
    gen = spectra.planted(nside=NSIDE, fwhm_arcmin=90.0, root_seed=5, strength=0.5, second_derivatives=True)
    executor = Executor(num_threads=2, progress=False)
    pipeline.simulate(Generated(gen, range(6)), tmp_path / "maps.zarr", chunk_size=4, executor=executor)
    stored = MapStore(tmp_path / "maps.zarr")
    assert stored.attrs()["fields"] == list(ALL_FIELDS) and stored.attrs()["field"] == "E"
    assert xr.open_zarr(tmp_path / "maps.zarr", consolidated=False).field.values.tolist() == list(ALL_FIELDS)
    spec = MeasurementSpec(masks.Footprint(masks.galactic_cut(NSIDE, 20.0)),
                           statistics.Thresholds.uniform(-1.5, 1.5, 7), directions_nside=None,
                           statistics=("alpha", "V0", "V1", "V2"))
    pipeline.measure(stored, tmp_path / "results.zarr", spec, group="v", executor=executor)
    measured = store.open_dataset(tmp_path / "results.zarr", "v/sims").load()
    assert measured.attrs["statistics"] == ["alpha", "V0", "V1", "V2"] and set(measured.data_vars) == {
        "alpha", "V0", "V1", "V2", "complete"}
    streamed = spec.measure(statistics.as_maps(gen.draw_batch(range(6), dtype=np.float32), spec.statistics))
    for name in spec.statistics:
        np.testing.assert_array_equal(measured[name].values, streamed[name].values)
    default = MeasurementSpec(spec.footprint, spec.thresholds, directions_nside=None)
    pipeline.measure(stored, tmp_path / "results.zarr", default, group="d", executor=executor)
    held = set(store.open_dataset(tmp_path / "results.zarr", "d/sims").data_vars)
    assert held == {*statistics.select(), "complete"} - {"f"}


def test_v2_of_maps_without_second_derivatives_is_refused(tmp_path):
    gen = spectra.gaussian_si(nside=NSIDE, fwhm_arcmin=90.0, root_seed=6)
    pipeline.simulate(Generated(gen, range(2)), tmp_path / "maps.zarr", executor=Executor(progress=False))
    spec = MeasurementSpec(masks.Footprint.full_sky(NSIDE), statistics.Thresholds.uniform(-1, 1, 5),
                           statistics=("V0", "V2"))
    with pytest.raises(ValueError, match=rf"map store {tmp_path / 'maps.zarr'}: its maps hold the fields "
                                         r"\['u', 'u_theta', 'u_phi'\], not \['u_theta_theta', 'u_phi_phi', "
                                         r"'u_theta_phi'\], which \['V2'\] need"):
        pipeline.measure(MapStore(tmp_path / "maps.zarr"), tmp_path / "results.zarr", spec)
    with pytest.raises(ValueError, match=r"the ensemble Generated: its maps hold the fields"):
        pipeline.measure(Generated(gen, range(2)), tmp_path / "results.zarr", spec)


def test_the_observed_map_is_made_like_the_simulations(tmp_path, capsys):
    """An observed map whose params do not say otherwise takes the run's field, derivatives and
    precision: with second derivatives its map store opens and measures V2 (the observed map
    had 3 fields beside 6, and xarray could not open the store); an observed map that does say
    otherwise is refused before anything is written."""
    from ensemble import cli

    cfg = {"generator": {"kind": "gaussian-si", "nside": NSIDE, "fwhm_arcmin": 90.0, "root_seed": 4,
                         "params": {"second_derivatives": True}},
           "simulate": {"store": str(tmp_path / "maps.zarr"), "sims": {"start": 0, "stop": 6}, "chunk_size": 4,
                        "observed": {"kind": "planted", "root_seed": 1, "params": {"strength": 1.0}}},
           "measure": {"results": str(tmp_path / "results.zarr"), "group": "v", "statistics": ["alpha", "V2"],
                       "thresholds": {"start": -1.5, "stop": 1.5, "num": 7}, "directions_nside": None,
                       "mask": {"kind": "galactic-cut", "latitude_deg": 20.0}},
           "compute": {"num_threads": 2}}
    path = tmp_path / "run.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert cli.main(["simulate", str(path), "--quiet"]) == 0
    maps = xr.open_zarr(tmp_path / "maps.zarr", consolidated=False)
    assert maps.observed.shape == (len(ALL_FIELDS), 12 * NSIDE**2)
    assert cli.main(["measure", str(path), "--quiet"]) == 0
    assert np.isfinite(store.open_dataset(tmp_path / "results.zarr", "v/observed").V2.values).all()

    cfg["simulate"] = {**cfg["simulate"], "store": str(tmp_path / "other.zarr"),
                       "observed": {"kind": "planted", "root_seed": 1,
                                    "params": {"strength": 1.0, "second_derivatives": False}}}
    path.write_text(yaml.safe_dump(cfg))
    with pytest.raises(ValueError, match=r"the observed map's generator draws fields \['u', 'u_theta', 'u_phi'\], "
                                         r"the simulations' \['u', .*'u_theta_phi'\]"):
        Generated(spectra.gaussian_si(nside=NSIDE, second_derivatives=True), range(2),
                  observed=(spectra.planted(nside=NSIDE), 0))
    assert cli.main(["simulate", str(path), "--quiet"]) == 2
    assert "the observed map's generator draws fields" in capsys.readouterr().err
    assert not (tmp_path / "other.zarr").exists()
