"""FITS readers: header checks, conversions and clear errors on bad files (Nside 32–64 look-alikes)."""

import healpy as hp
import numpy as np
import pytest

from ensemble import lookalike, readers, sphere
from ensemble.beams import gaussian_beam
from ensemble.readers import FitsFormatError, PlanckFormatWarning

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
    kwargs.setdefault("extname", "xtension")
    return lookalike.write_healpix_table(path, dict(zip(("I_STOKES", "Q_STOKES", "U_STOKES"), sky * 1e-6)), **kwargs)


def test_component_map_matches_healpy_read_map(lookalikes):
    d, files = lookalikes
    path = files["maps"][0]
    m = readers.read_component_map(path, intensity=True)
    ref = hp.read_map(path, field=(0, 1, 2), dtype=np.float64)
    for ours, theirs in zip((m.i, m.q, m.u), ref):
        np.testing.assert_allclose(ours, theirs * 1e6, rtol=1e-12)
    assert m.attrs["ordering_in"] == "NESTED" and m.attrs["units"] == "uK_CMB"
    np.testing.assert_allclose(m.beam, gaussian_beam(5.0, 4 * NSIDE, 2), rtol=1e-12)


def test_nested_and_ring_files_read_identically(tmp_path, sky):
    a = readers.read_qu(write(tmp_path / "n.fits", sky, ordering="NESTED"))
    b = readers.read_qu(write(tmp_path / "r.fits", sky, ordering="RING"))
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_allclose(a.q, sky[1], rtol=1e-6, atol=1e-6 * np.abs(sky[1]).max())


@pytest.mark.parametrize("ordering", ["NEST", "nested", "FOO", None])
def test_ordering_other_than_nested_or_ring_is_an_error(tmp_path, sky, ordering):
    path = write(tmp_path / "bad.fits", sky, ordering="RING", header={"ORDERING": ordering})
    with pytest.raises(FitsFormatError, match=rf"bad\.fits HDU 1: keyword ORDERING = {ordering!r}"):
        readers.read_qu(path)


def test_truncated_file_is_an_error(tmp_path, sky):
    path = write(tmp_path / "t.fits", sky)
    data = path.read_bytes()
    for cut in (len(data) // 2, 3000):
        (tmp_path / "cut.fits").write_bytes(data[:cut])
        with pytest.raises(FitsFormatError, match=r"cut\.fits.*(truncated|not a readable|no HEALPix)"):
            readers.read_qu(tmp_path / "cut.fits")


def test_missing_column_is_an_error(tmp_path, sky):
    path = lookalike.write_healpix_table(tmp_path / "m.fits", {"I_STOKES": sky[0], "U_STOKES": sky[2]})
    with pytest.raises(FitsFormatError, match=r"m\.fits HDU 1: missing column Q_STOKES"):
        readers.read_qu(path)


def test_unnamed_columns_are_taken_by_position(tmp_path, sky):
    path = lookalike.write_healpix_table(tmp_path / "p.fits", dict(zip(("C0", "C1", "C2"), sky * 1e-6)))
    m = readers.read_qu(path)
    assert m.attrs["columns_by"] == "position" and m.attrs["columns"] == ["C1", "C2"]
    np.testing.assert_allclose(m.u, sky[2], rtol=1e-6, atol=1e-6 * np.abs(sky[2]).max())
    short = lookalike.write_healpix_table(tmp_path / "s.fits", {"C0": sky[0]})
    with pytest.raises(FitsFormatError, match=r"s\.fits HDU 1: no column named Q_STOKES and only 1 columns"):
        readers.read_qu(short)


def test_wrong_nside_is_an_error(tmp_path, sky):
    path = write(tmp_path / "w.fits", sky, header={"NSIDE": 64})
    with pytest.raises(FitsFormatError, match=r"w\.fits HDU 1: header NSIDE = 64 but the columns hold 12288"):
        readers.read_qu(path)
    with pytest.raises(FitsFormatError, match=r"Nside 32, expected 64"):
        readers.read_qu(write(tmp_path / "ok.fits", sky), expect_nside=64)
    from astropy.io import fits

    cols = [fits.Column(name=n, format="E", unit="K_CMB", array=np.zeros(1000, np.float32)) for n in ("Q_STOKES", "U_STOKES")]
    table = fits.BinTableHDU.from_columns(cols)
    table.header["ORDERING"] = "RING"
    fits.HDUList([fits.PrimaryHDU(), table]).writeto(tmp_path / "n.fits")
    with pytest.raises(FitsFormatError, match=r"n\.fits HDU 1: column Q_STOKES has 1000 pixels, not 12"):
        readers.read_qu(tmp_path / "n.fits")


def test_unseen_pixels_are_an_error_or_masked(tmp_path, sky):
    bad = sky.copy()
    idx = np.array([3, 100, 5000, 7000, 12287])
    bad[1, idx] = hp.UNSEEN * 1e6  # written ×1e-6 → exactly UNSEEN in K_CMB
    bad[2, idx[:2]] = np.nan
    path = write(tmp_path / "u.fits", bad)
    with pytest.raises(FitsFormatError, match=r"u\.fits HDU 1: 5 UNSEEN/NaN pixel\(s\) in column Q_STOKES"):
        readers.read_qu(path)
    m = readers.read_qu(path, allow_unseen=True)
    assert np.array_equal(np.flatnonzero(m.bad), idx) and m.attrs["n_unseen"] == 5
    assert np.all(m.q[idx] == 0) and np.all(np.isfinite(m.u))
    keep = np.setdiff1d(np.arange(m.q.size), idx)
    np.testing.assert_allclose(m.q[keep], sky[1, keep], rtol=1e-6, atol=1e-6 * np.abs(sky[1]).max())


def test_units(tmp_path, sky):
    k = readers.read_qu(write(tmp_path / "k.fits", sky))
    uk = lookalike.write_healpix_table(tmp_path / "uk.fits", dict(zip(("I_STOKES", "Q_STOKES", "U_STOKES"), sky)),
                                       units="uK_CMB")
    np.testing.assert_allclose(readers.read_qu(uk).q, k.q, rtol=1e-6)
    path = lookalike.write_healpix_table(tmp_path / "x.fits", dict(zip(("I_STOKES", "Q_STOKES", "U_STOKES"), sky)),
                                         units="MJy/sr")
    with pytest.raises(FitsFormatError, match=r"x\.fits HDU 1 column Q_STOKES \(TUNIT2\): unknown unit 'MJy/sr'"):
        readers.read_qu(path)
    nounit = write(tmp_path / "none.fits", sky, units=None)
    with pytest.raises(FitsFormatError, match=r"none\.fits HDU 1: column Q_STOKES has no unit"):
        readers.read_qu(nounit)
    np.testing.assert_allclose(readers.read_qu(nounit, assume_units="K_CMB").q, k.q)


def test_polarization_convention(tmp_path, sky):
    iau = sky * np.array([1, 1, -1])[:, None]
    m = readers.read_qu(write(tmp_path / "iau.fits", iau, polcconv="IAU"))
    cosmo = readers.read_qu(write(tmp_path / "cosmo.fits", sky))
    np.testing.assert_array_equal(m.u, cosmo.u)
    assert m.attrs["polcconv"].startswith("IAU")
    with pytest.warns(PlanckFormatWarning, match=r"missing\.fits HDU 1: no POLCCONV"):
        missing = readers.read_qu(write(tmp_path / "missing.fits", sky, polcconv=None))
    assert missing.attrs["polcconv"] == "COSMO (assumed)"
    np.testing.assert_array_equal(missing.u, cosmo.u)
    with pytest.raises(FitsFormatError, match=r"odd\.fits HDU 1: keyword POLCCONV = 'HEALPIX'"):
        readers.read_qu(write(tmp_path / "odd.fits", sky, polcconv="HEALPIX"))


def test_beam_hdu_found_by_columns_not_name(tmp_path, sky):
    lb = np.linspace(1, 0.5, 4 * NSIDE + 1)
    path = lookalike.write_component_map(tmp_path / "b.fits", sky, mask=np.ones(sky.shape[1]), beam=(lb, lb**2))
    from astropy.io import fits

    with fits.open(path, mode="update") as hdul:
        hdul[2].name = "SOMETHING"
    np.testing.assert_array_equal(readers.read_component_map(path).beam, lb**2)
    split = lookalike.write_component_map(tmp_path / "hm1.fits", sky, mask=None, split=True)
    with pytest.raises(FitsFormatError, match=r"hm1\.fits: no beam HDU"):
        readers.read_component_map(split)
    g = readers.read_component_map(split, fwhm_arcmin=5.0)
    np.testing.assert_allclose(g.beam, gaussian_beam(5.0, 4 * NSIDE, 2))


def test_ffp10_listing_pairs_and_skips(lookalikes):
    d, _ = lookalikes
    sims = readers.FFP10Simulations(d, "smica")
    assert sims.ids.tolist() == [0, 1] and sims.skipped == {"cmb": [2], "noise": []}
    assert readers.FFP10Simulations(d, "smica", kind="cmb").ids.tolist() == [0, 1, 3]
    assert readers.FFP10Simulations(d, "smica", kind="noise").ids.tolist() == [0, 1, 2]
    m = sims.read(1)
    cmb = hp.read_map(d / "dx12_v3_smica_cmb_mc_00001_raw.fits", field=(1, 2), dtype=np.float64)
    noise = hp.read_map(d / "dx12_v3_smica_noise_mc_00001_raw.fits", field=(1, 2), dtype=np.float64)
    np.testing.assert_allclose(m.q, (cmb[0] + noise[0]) * 1e6, rtol=1e-12)
    with pytest.raises(KeyError, match="no cmb\\+noise simulation 2"):
        sims.read(2)
    with pytest.raises(FileNotFoundError, match="no FFP10 cmb\\+noise simulation of 'nilc'"):
        readers.FFP10Simulations(d, "nilc")


def test_mismatched_cmb_and_noise_nside_is_an_error(tmp_path, sky):
    write(tmp_path / readers.CMB_PATTERN.format(method="x", k=0), sky)
    small = lookalike.sky_iqu(16, np.random.default_rng(0))
    write(tmp_path / readers.NOISE_PATTERN.format(method="x", k=0), small)
    with pytest.raises(FitsFormatError, match=r"simulation 0: Nside differs between .*cmb_mc_00000.*noise_mc_00000"):
        readers.FFP10Simulations(tmp_path, "x").read(0)


def test_mask_downgrade_threshold_and_fsky(lookalikes):
    d, files = lookalikes
    path = files["mask"][0]
    raw = hp.read_map(path, dtype=np.float64)  # healpy converts NESTED → RING
    mask = readers.read_mask(path, nside_out=8, threshold=0.75)
    np.testing.assert_allclose(mask.values, hp.ud_grade(raw, 8), rtol=1e-12)
    assert np.array_equal(mask.mask, hp.ud_grade(raw, 8) >= 0.75)
    assert mask.fsky == pytest.approx(mask.mask.mean()) and mask.attrs()["mask_threshold"] == 0.75
    full = readers.read_mask(path)
    np.testing.assert_array_equal(full.mask, raw > 0.5)
    assert full.footprint().fsky == pytest.approx(raw.mean())
    nest = readers.downgrade_mask(hp.reorder(raw, r2n=True), 8, "NESTED")
    np.testing.assert_allclose(nest, mask.values, rtol=1e-12)


def test_dust_reader(lookalikes):
    _, files = lookalikes
    path = files["dust"][0]
    m = readers.read_dust(path)
    ref = hp.read_map(path, field=(1, 2), dtype=np.float64)
    np.testing.assert_allclose(m.q, ref[0] * 1e6, rtol=1e-12)
    assert m.attrs["columns"] == ["Q_POLARISATION", "U_POLARISATION"] and m.attrs["ordering_in"] == "RING"


def test_not_a_healpix_file(tmp_path):
    (tmp_path / "junk.fits").write_bytes(b"not a fits file" * 300)
    with pytest.raises(FitsFormatError, match=r"junk\.fits"):
        readers.read_qu(tmp_path / "junk.fits")
    from astropy.io import fits

    fits.PrimaryHDU(np.zeros(10)).writeto(tmp_path / "image.fits")
    with pytest.raises(FitsFormatError, match=r"image\.fits: no HEALPix binary table"):
        readers.read_qu(tmp_path / "image.fits")


def test_nest_ring_reorder_matches_healpy():
    x = np.random.default_rng(0).standard_normal(sphere.nside_to_npix(16))
    np.testing.assert_array_equal(readers.nest_to_ring(x), hp.reorder(x, n2r=True))
    np.testing.assert_array_equal(readers.ring_to_nest(x), hp.reorder(x, r2n=True))
