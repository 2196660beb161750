"""Planck PR3 files: component maps and beams, POLCCONV, FFP10 listings and sums, and the notes
that carry the readers' assumptions through worker threads (Nside 32 look-alikes)."""

import warnings
from concurrent.futures import ThreadPoolExecutor

import healpy as hp
import numpy as np
import pytest

from ensemble import lookalike, planck
from ensemble.beams import gaussian_beam
from ensemble.healpix_fits import FitsFormatError, write_healpix_table
from ensemble.planck import FFP10Simulations, PlanckFormatWarning, read_component_map, read_qu

NSIDE = 32


@pytest.fixture(scope="module")
def sky():
    """I, Q, U ``(3, npix)`` RING μK at Nside 32."""
    return lookalike.sky_iqu(NSIDE, np.random.default_rng(11))


@pytest.fixture(scope="module")
def lookalikes(tmp_path_factory):
    d = tmp_path_factory.mktemp("lookalikes")
    return d, lookalike.write_lookalikes(d, nside=NSIDE, nsims=4, missing_cmb=(2,), nnoise=3, pipelines=("smica",))


def write(path, sky, **kwargs):
    return write_healpix_table(path, dict(zip(planck.COMP_MAP_COLUMNS[:3], sky * 1e-6)), **kwargs)


def test_component_map_matches_healpy_read_map(lookalikes):
    d, files = lookalikes
    path = files["maps"][0]
    assert path.name == planck.component_map_name("smica", NSIDE)
    m = read_component_map(path, intensity=True)
    ref = hp.read_map(path, field=(0, 1, 2), dtype=np.float64)
    for ours, theirs in zip((m.i, m.q, m.u), ref):
        np.testing.assert_allclose(ours, theirs * 1e6, rtol=1e-12)
    assert m.attrs["ordering_in"] == "NESTED" and m.attrs["units"] == "uK_CMB"
    assert m.attrs["polcconv"] == "COSMO" and m.attrs["notes"] == []
    np.testing.assert_allclose(m.beam, gaussian_beam(5.0, 4 * NSIDE, 2), rtol=1e-12)


def test_polarization_convention(tmp_path, sky):
    iau = sky * np.array([1, 1, -1])[:, None]
    m = read_qu(write(tmp_path / "iau.fits", iau, polcconv="IAU"))
    cosmo = read_qu(write(tmp_path / "cosmo.fits", sky))
    np.testing.assert_array_equal(m.u, cosmo.u)
    assert m.attrs["polcconv"].startswith("IAU") and m.attrs["polcconv_in"] == "IAU"
    path = write(tmp_path / "missing.fits", sky, polcconv=None)
    with pytest.warns(PlanckFormatWarning, match=r"missing\.fits HDU 1: no POLCCONV"):
        missing = read_qu(path)
    assert missing.attrs["polcconv"] == "COSMO (assumed)" and missing.attrs["polcconv_in"] is None
    assert missing.attrs["notes"] == [f"{path} HDU 1: no POLCCONV keyword; assumed COSMO"]
    np.testing.assert_array_equal(missing.u, cosmo.u)
    with pytest.raises(FitsFormatError, match=r"odd\.fits HDU 1: keyword POLCCONV = 'HEALPIX'"):
        read_qu(write(tmp_path / "odd.fits", sky, polcconv="HEALPIX"))


def test_notes_survive_reads_in_threads(tmp_path, sky):
    paths = [write(tmp_path / f"nopol{k}.fits", sky, polcconv=None) for k in range(4)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with ThreadPoolExecutor(2) as pool:
            read = list(pool.map(read_qu, paths))
    assert [m.attrs["notes"] for m in read] == [[f"{p} HDU 1: no POLCCONV keyword; assumed COSMO"] for p in paths]


def test_beam_hdu_found_by_columns_not_name(tmp_path, sky):
    lb = np.linspace(1, 0.5, 4 * NSIDE + 1)
    path = planck.write_component_map(tmp_path / "b.fits", sky, mask=np.ones(sky.shape[1]), beam=(lb, lb**2))
    from astropy.io import fits

    with fits.open(path, mode="update") as hdul:
        hdul[2].name = "SOMETHING"
    np.testing.assert_array_equal(read_component_map(path).beam, lb**2)
    assert planck.read_beam(path).source == f"{path} HDU 2 (SOMETHING)"
    split = planck.write_component_map(tmp_path / "hm1.fits", sky, mask=None, split=True)
    with pytest.raises(FitsFormatError, match=r"hm1\.fits: no beam HDU"):
        read_component_map(split)
    assert planck.read_beam(split) is None
    g = read_component_map(split, fwhm_arcmin=5.0)
    np.testing.assert_allclose(g.beam, gaussian_beam(5.0, 4 * NSIDE, 2))
    assert g.attrs["beam"] == "gaussian fwhm=5 arcmin (spin 2)"


def test_ffp10_listing_pairs_and_skips(lookalikes):
    d, _ = lookalikes
    sims = FFP10Simulations(d, "smica")
    assert sims.ids.tolist() == [0, 1] and sims.skipped == {"cmb": [2], "noise": []}
    assert FFP10Simulations(d, "smica", kind="cmb").ids.tolist() == [0, 1, 3]
    assert FFP10Simulations(d, "smica", kind="noise").ids.tolist() == [0, 1, 2]
    m = sims.read(1)
    cmb = hp.read_map(d / planck.CMB_PATTERN.format(method="smica", k=1), field=(1, 2), dtype=np.float64)
    noise = hp.read_map(d / planck.NOISE_PATTERN.format(method="smica", k=1), field=(1, 2), dtype=np.float64)
    np.testing.assert_allclose(m.q, (cmb[0] + noise[0]) * 1e6, rtol=1e-12)
    assert m.attrs == {"files": [str(p) for p in sims.paths(1)], "sim": 1, "notes": []}
    with pytest.raises(KeyError, match="no cmb\\+noise simulation 2"):
        sims.read(2)
    with pytest.raises(FileNotFoundError, match="no FFP10 cmb\\+noise simulation of 'nilc'"):
        FFP10Simulations(d, "nilc")
    with pytest.raises(ValueError, match="kind must be one of"):
        FFP10Simulations(d, "smica", kind="dust")


def test_sum_of_parts_keeps_every_note(tmp_path, sky):
    noise = lookalike.white_noise(NSIDE, np.random.default_rng(1), 40.0)
    cmb = write(tmp_path / planck.CMB_PATTERN.format(method="x", k=0), sky, polcconv=None)
    noise_path = write(tmp_path / planck.NOISE_PATTERN.format(method="x", k=0), noise, polcconv=None)
    with pytest.warns(PlanckFormatWarning):
        m = FFP10Simulations(tmp_path, "x").read(0)
    assert m.attrs["notes"] == [f"{p} HDU 1: no POLCCONV keyword; assumed COSMO" for p in (cmb, noise_path)]


def test_mismatched_cmb_and_noise_nside_is_an_error(tmp_path, sky):
    write(tmp_path / planck.CMB_PATTERN.format(method="x", k=0), sky)
    small = lookalike.sky_iqu(16, np.random.default_rng(0))
    write(tmp_path / planck.NOISE_PATTERN.format(method="x", k=0), small)
    with pytest.raises(FitsFormatError, match=r"simulation 0: Nside differs between .*cmb_mc_00000.*noise_mc_00000"):
        FFP10Simulations(tmp_path, "x").read(0)


def test_dust_file(lookalikes):
    _, files = lookalikes
    path = files["dust"][0]
    m = read_qu(path)
    ref = hp.read_map(path, field=(1, 2), dtype=np.float64)
    np.testing.assert_allclose(m.q, ref[0] * 1e6, rtol=1e-12)
    assert m.attrs["columns"] == ["Q_POLARISATION", "U_POLARISATION"] and m.attrs["ordering_in"] == "RING"


def test_kinds():
    assert planck.KINDS[0] == "+".join(planck.KINDS[1:])
    assert planck.kind_parts(planck.KINDS[0]) == planck.KINDS[1:]
    assert planck.PlanckSource.parts == {planck.KINDS[0]: planck.KINDS[1:]}


def test_sums_are_rows_of_one_array_and_a_single_part_is_not_copied(lookalikes):
    from ensemble.prepare import _stacked

    d, files = lookalikes
    parts = [read_qu(files[kind][0], intensity=True) for kind in ("cmb", "noise")]
    for m in parts:
        m.attrs.update(files=[m.attrs["file"]], sim=0)
    total = planck.sum_simulation(parts)
    for name in ("i", "q", "u"):
        a, b = (getattr(m, name) for m in parts)
        assert getattr(total, name).tobytes() == (a + b).tobytes()
    assert np.shares_memory(_stacked(total.q, total.u), total.q)  # prepared without a copy
    single = planck.sum_simulation(parts[:1])
    assert single.q is parts[0].q and single.u is parts[0].u and single.i is parts[0].i
    assert single.attrs == {"files": [str(files["cmb"][0])], "sim": 0, "notes": []}


@pytest.mark.parametrize("scale,nan,match", [(100.0, False, r"not a beam transfer function \(b_0 = 100"),
                                             (1.0, True, r"b_l is not finite at l = 10")])
def test_a_beam_that_is_not_a_transfer_function_is_named(tmp_path, sky, scale, nan, match):
    lb = gaussian_beam(5.0, 4 * NSIDE, spin=2) * scale
    lb[10] = np.nan if nan else lb[10]
    path = planck.write_component_map(tmp_path / "b.fits", sky, mask=np.ones(sky.shape[1]), beam=(lb, lb))
    with pytest.raises(ValueError, match=rf"INT_BEAM of .*b\.fits HDU 2 \(BEAMTF\): {match}"):
        read_component_map(path)


@pytest.mark.parametrize("fwhm", ["five", -5.0, float("nan")])
def test_a_bad_fwhm_is_refused_when_the_source_is_built(tmp_path, fwhm):
    with pytest.raises(ValueError, match=rf"source smica: fwhm_arcmin = {fwhm!r}, expected a number of arcmin ≥ 0"):
        planck.SmicaSource(tmp_path, fwhm_arcmin=fwhm)


def test_relative_and_absolute_paths_record_the_same_attrs(lookalikes, monkeypatch):
    d, _ = lookalikes
    monkeypatch.chdir(d.parent)
    relative = planck.SmicaSource(d.name, sims_dir=f"../{d.parent.name}/{d.name}").attrs()
    assert relative == planck.SmicaSource(d).attrs() and relative["observed_file"].startswith(str(d))
