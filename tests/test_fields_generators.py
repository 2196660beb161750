"""Generators of T, E and B maps, with and without second derivatives, through map stores and
measurements; V2 asked of maps without second derivatives is refused, naming the store."""

import numpy as np
import pytest
import xarray as xr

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
