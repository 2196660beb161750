"""Generic HEALPix FITS tables: header checks, column selection, units, UNSEEN, notes and clear
errors on bad files (Nside 32 look-alikes)."""

import time
from concurrent.futures import ThreadPoolExecutor

import healpy as hp
import numpy as np
import pytest

from ensemble import healpix_fits, kernels, lookalike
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


@pytest.mark.parametrize("coordsys", ["CELESTIAL", "C", "ECLIPTIC", "E", "EQUATORIAL"])
def test_a_map_in_other_than_galactic_coordinates_is_an_error(tmp_path, sky, coordsys):
    path = write(tmp_path / "eq.fits", sky, coordsys=coordsys)
    with pytest.raises(FitsFormatError, match=rf"eq\.fits HDU 1: keyword COORDSYS = {coordsys!r}, expected 'GALACTIC'"):
        read_qu(path)


@pytest.mark.parametrize("coordsys", ["GALACTIC", "G", "galactic ", "GAL", "", None])
def test_galactic_or_unstated_coordinates_are_read(tmp_path, sky, coordsys):
    a = read_qu(write(tmp_path / "g.fits", sky, coordsys=coordsys))
    np.testing.assert_allclose(a.q, sky[1], rtol=1e-6, atol=1e-6 * np.abs(sky[1]).max())


def test_a_column_copied_into_another_is_an_error(tmp_path, sky):
    copied = sky.copy()
    copied[2] = copied[1]
    path = write(tmp_path / "copy.fits", copied)
    with pytest.raises(FitsFormatError, match=r"copy\.fits HDU 1: columns Q_STOKES and U_STOKES hold the same values"):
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


def astropy_maps(path, names, factor=1e6):
    """The columns ``names`` of HDU 1 as astropy reads them, float64 × ``factor``, RING."""
    from astropy.io import fits

    from ensemble import sphere

    with fits.open(path) as hdul:
        nested = hdul[1].header["ORDERING"] == "NESTED"
        cols = [np.asarray(hdul[1].data[n], dtype=np.float64).ravel() * factor for n in names]
    return np.stack([sphere.nest_to_ring(c) if nested else c for c in cols])


def write_formats(path, sky, formats, ordering, byteorder):
    """I, Q, U in K_CMB with TFORMs ``formats`` (e.g. ``1024E``: 1024 pixels a row), from arrays
    of ``byteorder``, with a TMASK column between I and Q."""
    from astropy.io import fits

    from ensemble import sphere

    data = sphere.ring_to_nest(sky) if ordering == "NESTED" else sky
    cols = []
    for name, fmt, values in zip(IQU, formats, data * 1e-6):
        repeat = int(fmt[:-1] or 1)
        cols.append(fits.Column(name=name, format=fmt, unit="K_CMB",
                                array=values.astype(f"{byteorder}f{4 if fmt[-1] == 'E' else 8}").reshape(-1, repeat)
                                if repeat > 1 else values.astype(f"{byteorder}f{4 if fmt[-1] == 'E' else 8}")))
        if name == "I_STOKES":
            cols.append(fits.Column(name="TMASK", format=f"{fmt[:-1]}B", array=np.ones_like(cols[0].array, np.uint8)))
    table = fits.BinTableHDU.from_columns(cols)
    table.header.update({"PIXTYPE": "HEALPIX", "ORDERING": ordering, "NSIDE": NSIDE, "POLCCONV": "COSMO"})
    fits.HDUList([fits.PrimaryHDU(), table]).writeto(path)
    return path


@pytest.mark.parametrize("ordering", ["NESTED", "RING"])
@pytest.mark.parametrize("byteorder", [">", "<"])
@pytest.mark.parametrize("formats", [("E", "E", "E"), ("D", "E", "D"), ("1024E", "1024E", "1024E"),
                                     ("1024D", "1024E", "1024D")])
def test_columns_are_the_astropy_columns_bit_for_bit(tmp_path, sky, ordering, byteorder, formats):
    path = write_formats(tmp_path / "f.fits", sky, formats, ordering, byteorder)
    m = read_qu(path, intensity=True)
    expect = astropy_maps(path, IQU)
    for got, want in zip((m.i, m.q, m.u), expect):
        assert got.dtype == np.float64 and got.dtype.isnative and got.tobytes() == want.tobytes()
    mask = read_healpix(path, [(("TMASK",), 1)], convert_units=False)  # an unsigned byte column, by astropy
    assert mask.maps.tobytes() == astropy_maps(path, ["TMASK"], 1.0).tobytes()


def test_component_map_columns_and_a_scaled_column_are_the_astropy_columns(tmp_path, sky, lookalike_map):
    m = read_qu(lookalike_map, intensity=True)  # 3 of 10 columns
    assert np.stack([m.i, m.q, m.u]).tobytes() == astropy_maps(lookalike_map, IQU).tobytes()
    from astropy.io import fits

    ints = fits.Column(name="Q_STOKES", format="J", unit="K_CMB", array=np.round(sky[1] * 1e6).astype(np.int32))
    table = fits.BinTableHDU.from_columns([ints, fits.Column(name="U_STOKES", format="E", unit="K_CMB",
                                                             array=(sky[2] * 1e-6).astype(np.float32))])
    table.header.update({"PIXTYPE": "HEALPIX", "ORDERING": "RING", "POLCCONV": "COSMO"})
    fits.HDUList([fits.PrimaryHDU(), table]).writeto(tmp_path / "scaled.fits")
    fits.setval(tmp_path / "scaled.fits", "TSCAL1", value=1e-12, ext=1)  # integers of 1e-12 K
    s = read_qu(tmp_path / "scaled.fits")
    assert np.stack([s.q, s.u]).tobytes() == astropy_maps(tmp_path / "scaled.fits", IQU[1:]).tobytes()


@pytest.fixture(scope="module")
def lookalike_map(tmp_path_factory):
    from ensemble import planck

    d = tmp_path_factory.mktemp("map")
    return planck.write_component_map(d / "map.fits", lookalike.sky_iqu(NSIDE, np.random.default_rng(2)),
                                      mask=np.ones(12 * NSIDE**2))


@pytest.mark.parametrize("block_bytes", [1, 100, 12 * 1000, 1 << 24])
def test_columns_read_in_blocks_of_rows_equal_one_read(lookalike_map, block_bytes):
    from astropy.io import fits

    with fits.open(lookalike_map) as hdul:
        expect = [np.array(hdul[1].data.field(i)) for i in (2, 0, 7)]
        got = healpix_fits._read_columns(lookalike_map, hdul[1], [2, 0, 7], block_bytes=block_bytes)
    for g, e in zip(got, expect):
        assert g.dtype.isnative and g.tobytes() == e.astype(e.dtype.newbyteorder("=")).tobytes()


@pytest.mark.parametrize("nside", [1, 2, 4, NSIDE])
def test_nested_rows_of_ring_pixels(nside):
    rows = healpix_fits._nested_rows(nside)
    np.testing.assert_array_equal(rows, hp.ring2nest(nside, np.arange(12 * nside**2)))
    assert rows.dtype == np.int32 and not rows.flags.writeable and healpix_fits._nested_rows(nside) is rows
    wide = np.empty(12 * nside**2, np.int64)  # (the type above Nside 8192)
    healpix_fits.nested_rows(nside, wide)
    np.testing.assert_array_equal(wide, rows)
    with pytest.raises(ValueError, match="Nside 24: NESTED maps need a power of 2"):
        healpix_fits._nested_rows(24)


def test_threads_reading_at_once_make_the_permutation_once(monkeypatch):
    healpix_fits._make_nested_rows.cache_clear()
    made = []

    def slow(nside, rows):
        made.append(nside)
        time.sleep(0.05)  # the other threads ask meanwhile
        kernels.nested_rows(nside, rows)

    monkeypatch.setattr(healpix_fits, "nested_rows", slow)
    with ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda _: healpix_fits._nested_rows(16), range(4)))
    healpix_fits._make_nested_rows.cache_clear()  # not kept with the patched kernel
    assert made == [16] and all(g is got[0] for g in got)
    np.testing.assert_array_equal(got[0], hp.ring2nest(16, np.arange(12 * 16**2)))


@pytest.mark.parametrize("dtype", [np.float32, np.float64, np.int16, np.uint8])
@pytest.mark.parametrize("ordering", ["NESTED", "RING"])
def test_a_column_to_ring_is_its_values_times_the_factor_exactly(dtype, ordering):
    values = (np.random.default_rng(1).standard_normal(12 * NSIDE**2) * 100).astype(dtype)
    out = np.empty(values.size)
    healpix_fits._to_ring(values, ordering, out, 1e6)
    ring = values[hp.ring2nest(NSIDE, np.arange(values.size))] if ordering == "NESTED" else values
    assert out.tobytes() == (ring.astype(np.float64) * 1e6).tobytes()


@pytest.mark.parametrize("ordering", ["NESTED", "RING"])
def test_an_absurd_value_is_named_by_its_row(tmp_path, sky, ordering):
    spiked = sky.copy()
    spiked[2, 77] = 1e26  # μK: 1e20 in the file (K_CMB)
    path = write(tmp_path / "a.fits", spiked, ordering=ordering)
    row = hp.ring2nest(NSIDE, 77) if ordering == "NESTED" else 77
    with pytest.raises(FitsFormatError, match=rf"a\.fits HDU 1 column U_STOKES: absurd value 1e\+20 at row {row} "):
        read_qu(path)
    spiked[2, 77] = sky[2].max() * 1e3  # far out, but not absurd
    read_qu(write(tmp_path / "b.fits", spiked, ordering=ordering))


@pytest.mark.parametrize("values,unit", [(1e-6, "uK_CMB"), (1.0, "K_CMB"), (0.0, "K_CMB")])
def test_an_implausible_rms_is_an_error(tmp_path, sky, values, unit):
    """K values labelled μK (rms 1e-12 K), μK values labelled K (1e6 K) and an empty map."""
    path = write_healpix_table(tmp_path / "a.fits", dict(zip(IQU, sky * values)), units=unit)
    rms = "0" if values == 0 else r"[0-9.e+-]+"
    with pytest.raises(FitsFormatError, match=rf"a\.fits HDU 1 column Q_STOKES: rms {rms} K \(read as {unit}\), "
                                              r"expected 1e-08–0.1 K"):
        read_qu(path)


@pytest.mark.parametrize("fmt,dtype", [("8A", str), ("C", np.complex64)])
def test_a_column_of_strings_or_complex_numbers_is_an_error(tmp_path, sky, fmt, dtype):
    from astropy.io import fits

    path = write(tmp_path / "s.fits", sky)
    with fits.open(path) as hdul:
        t = hdul[1]
        cols = [fits.Column(name=c.name, unit=c.unit, format=fmt if c.name == "Q_STOKES" else c.format,
                            array=np.asarray(t.data[c.name]).astype(dtype) if c.name == "Q_STOKES" else t.data[c.name])
                for c in t.columns]
        table = fits.BinTableHDU.from_columns(cols, header=t.header)
    fits.HDUList([fits.PrimaryHDU(), table]).writeto(path, overwrite=True)
    with pytest.raises(FitsFormatError, match=rf"s\.fits HDU 1: column Q_STOKES has format '{fmt}', expected real"):
        read_qu(path)


@pytest.mark.parametrize("key,value", [("NSIDE", "abc"), ("FIRSTPIX", "zero"), ("LASTPIX", "end")])
def test_a_non_integer_keyword_is_named(tmp_path, sky, key, value):
    path = write(tmp_path / "k.fits", sky, header={key: value})
    with pytest.raises(FitsFormatError, match=rf"k\.fits HDU 1: keyword {key} = '{value}', expected an integer"):
        read_qu(path)
    if key == "NSIDE":
        with pytest.raises(FitsFormatError, match=r"k\.fits HDU 1: keyword NSIDE = 'abc'"):
            healpix_fits.healpix_nside(path)


def test_a_gzipped_file_is_named_as_such(tmp_path, sky):
    import gzip

    path = write(tmp_path / "z.fits", sky)
    for name in ("z.fits", "z.fits.gz"):
        (tmp_path / name).write_bytes(gzip.compress(path.read_bytes()) if name == "z.fits" else
                                      gzip.compress(write(tmp_path / "y.fits", sky).read_bytes()))
        with pytest.raises(FitsFormatError, match=rf"{name}: gzip-compressed; decompress it \(gunzip\) first"):
            read_qu(tmp_path / name)


def test_truncated_file_gives_no_astropy_warning(tmp_path, sky):
    import warnings

    data = write(tmp_path / "t.fits", sky).read_bytes()
    for cut in (len(data) // 2, 3000):
        (tmp_path / "cut.fits").write_bytes(data[:cut])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            with pytest.raises(FitsFormatError, match=r"cut\.fits: truncated or corrupted FITS file"):
                read_qu(tmp_path / "cut.fits")
        assert [str(w.message) for w in caught] == []
