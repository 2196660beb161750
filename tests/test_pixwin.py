"""Tests of ensemble.pixwin against the official HEALPix pixel window files."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from ensemble import pixwin
from ensemble.pixwin import pixel_window

REF_DIR = Path(
    os.environ.get(
        "ENSEMBLE_HEALPY_DATA",
        Path(__file__).resolve().parents[2] / "shared/reference/healpy-data/pixel_window_functions",
    )
)
TOL = 1e-3


@pytest.fixture(autouse=True, scope="module")
def _isolated_cache(tmp_path_factory):
    """Compute for real: private disk cache and an empty in-memory cache."""
    old = os.environ.get("ENSEMBLE_CACHE")
    os.environ["ENSEMBLE_CACHE"] = str(tmp_path_factory.mktemp("ensemble_cache"))
    pixwin._computed.cache_clear()
    yield
    pixwin._computed.cache_clear()
    if old is None:
        os.environ.pop("ENSEMBLE_CACHE", None)
    else:
        os.environ["ENSEMBLE_CACHE"] = old


def _ref_file(nside: int) -> Path:
    return REF_DIR / f"pixel_window_n{nside:04d}.fits"


def _official(nside: int) -> tuple[np.ndarray, np.ndarray]:
    path = _ref_file(nside)
    if not path.is_file():
        pytest.skip(
            f"official HEALPix pixel window files were not found at {path} "
            f"(set ENSEMBLE_HEALPY_DATA to the healpy-data pixel_window_functions folder)"
        )
    from astropy.io import fits

    with fits.open(path) as hdul:
        d = hdul[1].data
        return (
            np.asarray(d["TEMPERATURE"], dtype=np.float64).ravel(),
            np.asarray(d["POLARIZATION"], dtype=np.float64).ravel(),
        )


@pytest.mark.parametrize("nside", [16, 32, 64, 128, 256, 512, 1024, 2048])
def test_matches_official(nside):
    ref_t, ref_p = _official(nside)
    lmax = 3 * nside - 1
    wt, wp = pixel_window(nside, pol=True)
    assert wt.shape == wp.shape == (lmax + 1,)
    assert wt.dtype == wp.dtype == np.float64
    assert np.abs(wt - ref_t[: lmax + 1]).max() < TOL
    assert np.abs(wp - ref_p[: lmax + 1]).max() < TOL
    # the official files are exact pixel averages for nside <= 128: much tighter there
    if nside <= 128:
        assert np.abs(wt - ref_t[: lmax + 1]).max() < 1e-6
        assert np.abs(wp - ref_p[: lmax + 1]).max() < 1e-6


@pytest.mark.parametrize("nside", [16, 64, 256])
def test_basic_properties(nside):
    wt, wp = pixel_window(nside, pol=True)
    assert abs(wt[0] - 1.0) < 1e-12
    assert wp[0] == 0.0 and wp[1] == 0.0
    assert np.all(np.diff(wt) < 0)
    assert np.all(np.diff(wp[2:]) < 0)
    assert np.all((wt > 0) & (wt <= 1))
    # pol=False returns the temperature window alone; lmax is honoured
    assert np.array_equal(pixel_window(nside), wt)
    w10 = pixel_window(nside, lmax=10)
    assert w10.shape == (11,) and np.array_equal(w10, wt[:11])


def test_returned_arrays_are_independent():
    w = pixel_window(16)
    w[:] = 0.0
    assert pixel_window(16)[0] == 1.0


def test_disk_cache_roundtrip():
    w1 = pixel_window(32, pol=True)
    pixwin._computed.cache_clear()
    files = list(Path(os.environ["ENSEMBLE_CACHE"]).glob("pixwin_*n32_*.npz"))
    assert files, "no disk cache file written"
    w2 = pixel_window(32, pol=True)
    np.testing.assert_array_equal(w1[0], w2[0])
    np.testing.assert_array_equal(w1[1], w2[1])


@pytest.mark.parametrize("nside", [16, 128])
def test_datapath_reads_official(nside):
    ref_t, ref_p = _official(nside)
    wt, wp = pixel_window(nside, lmax=4 * nside, pol=True, datapath=REF_DIR)
    np.testing.assert_array_equal(wt, ref_t)
    np.testing.assert_array_equal(wp, ref_p)
    np.testing.assert_array_equal(pixel_window(nside, datapath=str(REF_DIR)), ref_t[: 3 * nside])
    with pytest.raises(ValueError, match="pixel_window_n"):
        pixel_window(nside, lmax=4 * nside + 1, datapath=REF_DIR)


def test_datapath_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError) as exc:
        pixel_window(64, datapath=tmp_path)
    assert str(tmp_path / "pixel_window_n0064.fits") in str(exc.value)


def test_datapath_malformed_file(tmp_path):
    bad = tmp_path / "pixel_window_n0016.fits"
    bad.write_bytes(b"this is not a FITS file")
    with pytest.raises(ValueError) as exc:
        pixel_window(16, datapath=tmp_path)
    assert str(bad) in str(exc.value)


def test_bad_arguments():
    with pytest.raises(ValueError):
        pixel_window(0)
    with pytest.raises(ValueError):
        pixel_window(16, lmax=-1)
