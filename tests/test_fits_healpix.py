"""Generic HEALPix FITS tables: header checks, column selection, units, UNSEEN, notes and clear
errors on bad files (Nside 32 look-alikes)."""

import healpy as hp
import numpy as np
import pytest

from ensemble import healpix_fits, lookalike
from ensemble.healpix_fits import FitsFormatError, read_healpix, write_healpix_table
from ensemble.planck import COMP_MAP_COLUMNS, read_qu

NSIDE = 32
IQU = COMP_MAP_COLUMNS[:3]


@pytest.fixture(scope="module")
def sky():
    """I, Q, U ``(3, npix)`` RING μK at Nside 32."""
    return lookalike.sky_iqu(NSIDE, np.random.default_rng(11))


def write(path, sky, **kwargs):
    return write_healpix_table(path, dict(zip(IQU, sky * 1e-6)), **kwargs)


def test_nested_and_ring_files_read_identically(tmp_path, sky):
    a = read_qu(write(tmp_path / "n.fits", sky, ordering="NESTED"))
    b = read_qu(write(tmp_path / "r.fits", sky, ordering="RING"))
    np.testing.assert_array_equal(a.q, b.q)
    np.testing.assert_array_equal(a.u, b.u)
    np.testing.assert_allclose(a.q, sky[1], rtol=1e-6, atol=1e-6 * np.abs(sky[1]).max())
    assert a.attrs["notes"] == [] and a.attrs["ordering_in"] == "NESTED"


def test_columns_match_healpy_read_map(tmp_path, sky):
    path = write(tmp_path / "m.fits", sky)
    ours = read_healpix(path, [((), 0), ((), 2)])
    ref = hp.read_map(path, field=(0, 2), dtype=np.float64)
    np.testing.assert_allclose(ours.maps, ref * 1e6, rtol=1e-12)
    assert ours.attrs["units"] == "uK_CMB" and ours.attrs["columns"] == ["I_STOKES", "U_STOKES"]


@pytest.mark.parametrize("ordering", ["NEST", "nested", "FOO", None])
def test_ordering_other_than_nested_or_ring_is_an_error(tmp_path, sky, ordering):
    path = write(tmp_path / "bad.fits", sky, ordering="RING", header={"ORDERING": ordering})
    with pytest.raises(FitsFormatError, match=rf"bad\.fits HDU 1: keyword ORDERING = {ordering!r}"):
        read_qu(path)


def test_truncated_file_is_an_error(tmp_path, sky):
    path = write(tmp_path / "t.fits", sky)
    data = path.read_bytes()
    for cut in (len(data) // 2, 3000):
        (tmp_path / "cut.fits").write_bytes(data[:cut])
        with pytest.raises(FitsFormatError, match=r"cut\.fits.*(truncated|not a readable|no HEALPix)"):
            read_qu(tmp_path / "cut.fits")


def test_missing_column_is_an_error(tmp_path, sky):
    path = write_healpix_table(tmp_path / "m.fits", {"I_STOKES": sky[0], "U_STOKES": sky[2]})
    with pytest.raises(FitsFormatError, match=r"m\.fits HDU 1: missing column Q_STOKES"):
        read_qu(path)


def test_unnamed_columns_are_taken_by_position_and_noted(tmp_path, sky):
    path = write_healpix_table(tmp_path / "p.fits", dict(zip(("C0", "C1", "C2"), sky * 1e-6)))
    m = read_qu(path)
    assert m.attrs["columns_by"] == "position" and m.attrs["columns"] == ["C1", "C2"]
    assert m.attrs["notes"] == [f"{path} HDU 1: no column named Q_STOKES/U_STOKES; took columns [1, 2] (C1, C2) "
                                "by position"]
    np.testing.assert_allclose(m.u, sky[2], rtol=1e-6, atol=1e-6 * np.abs(sky[2]).max())
    short = write_healpix_table(tmp_path / "s.fits", {"C0": sky[0]})
    with pytest.raises(FitsFormatError, match=r"s\.fits HDU 1: no column named Q_STOKES and only 1 columns"):
        read_qu(short)


def test_wrong_nside_is_an_error(tmp_path, sky):
    path = write(tmp_path / "w.fits", sky, header={"NSIDE": 64})
    with pytest.raises(FitsFormatError, match=r"w\.fits HDU 1: header NSIDE = 64 but the columns hold 12288"):
        read_qu(path)
    with pytest.raises(FitsFormatError, match=r"Nside 32, expected 64"):
        read_qu(write(tmp_path / "ok.fits", sky), expect_nside=64)
    from astropy.io import fits

    cols = [fits.Column(name=n, format="E", unit="K_CMB", array=np.zeros(1000, np.float32)) for n in ("Q_STOKES", "U_STOKES")]
    table = fits.BinTableHDU.from_columns(cols)
    table.header["ORDERING"] = "RING"
    fits.HDUList([fits.PrimaryHDU(), table]).writeto(tmp_path / "n.fits")
    with pytest.raises(FitsFormatError, match=r"n\.fits HDU 1: column Q_STOKES has 1000 pixels, not 12"):
        read_qu(tmp_path / "n.fits")


def test_unseen_pixels_are_an_error_or_masked(tmp_path, sky):
    bad = sky.copy()
    idx = np.array([3, 100, 5000, 7000, 12287])
    bad[1, idx] = hp.UNSEEN * 1e6  # written ×1e-6 → exactly UNSEEN in K_CMB
    bad[2, idx[:2]] = np.nan
    path = write(tmp_path / "u.fits", bad)
    with pytest.raises(FitsFormatError, match=r"u\.fits HDU 1: 5 UNSEEN/NaN pixel\(s\) in column Q_STOKES"):
        read_qu(path)
    m = read_qu(path, allow_unseen=True)
    assert np.array_equal(np.flatnonzero(m.bad), idx) and m.attrs["n_unseen"] == 5
    assert np.all(m.q[idx] == 0) and np.all(np.isfinite(m.u))
    keep = np.setdiff1d(np.arange(m.q.size), idx)
    np.testing.assert_allclose(m.q[keep], sky[1, keep], rtol=1e-6, atol=1e-6 * np.abs(sky[1]).max())


def test_units(tmp_path, sky):
    k = read_qu(write(tmp_path / "k.fits", sky))
    uk = write_healpix_table(tmp_path / "uk.fits", dict(zip(IQU, sky)), units="uK_CMB")
    np.testing.assert_allclose(read_qu(uk).q, k.q, rtol=1e-6)
    path = write_healpix_table(tmp_path / "x.fits", dict(zip(IQU, sky)), units="MJy/sr")
    with pytest.raises(FitsFormatError, match=r"x\.fits HDU 1 column Q_STOKES \(TUNIT2\): unknown unit 'MJy/sr'"):
        read_qu(path)
    nounit = write(tmp_path / "none.fits", sky, units=None)
    with pytest.raises(FitsFormatError, match=r"none\.fits HDU 1: column Q_STOKES has no unit"):
        read_qu(nounit)
    assumed = read_qu(nounit, assume_units="K_CMB")
    np.testing.assert_allclose(assumed.q, k.q)
    assert assumed.attrs["notes"] == [f"{nounit} HDU 1: column {c} has no unit (TUNIT{i}); assumed K_CMB"
                                      for c, i in (("Q_STOKES", 2), ("U_STOKES", 3))]


def test_not_a_healpix_file(tmp_path):
    (tmp_path / "junk.fits").write_bytes(b"not a fits file" * 300)
    with pytest.raises(FitsFormatError, match=r"junk\.fits"):
        read_qu(tmp_path / "junk.fits")
    from astropy.io import fits

    fits.PrimaryHDU(np.zeros(10)).writeto(tmp_path / "image.fits")
    with pytest.raises(FitsFormatError, match=r"image\.fits: no HEALPix binary table"):
        read_qu(tmp_path / "image.fits")
    with pytest.raises(FileNotFoundError, match=r"nothere\.fits: no such file"):
        read_qu(tmp_path / "nothere.fits")


def test_nside_from_the_header_or_the_rows(tmp_path, sky):
    assert healpix_fits.healpix_nside(write(tmp_path / "a.fits", sky)) == NSIDE
    assert healpix_fits.healpix_nside(write(tmp_path / "b.fits", sky, header={"NSIDE": None})) == NSIDE


def test_writer_header_and_further_hdus(tmp_path, sky):
    from astropy.io import fits

    extra = fits.BinTableHDU.from_columns([fits.Column(name="X", format="D", array=np.arange(3.0))], name="EXTRA")
    path = write(tmp_path / "w.fits", sky, ordering="RING", polcconv=None, coordsys=None, header={"OBJECT": "test"},
                 hdus=[extra])
    with fits.open(path) as hdul:
        header = hdul[1].header
        assert [h.name for h in hdul] == ["PRIMARY", "XTENSION", "EXTRA"]
        assert header["ORDERING"] == "RING" and header["NSIDE"] == NSIDE and header["OBJECT"] == "test"
        assert "POLCCONV" not in header and "COORDSYS" not in header and header["BAD_DATA"] == hp.UNSEEN
        np.testing.assert_array_equal(hdul[1].data["Q_STOKES"], (sky[1] * 1e-6).astype(np.float32))
