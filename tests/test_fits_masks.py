"""Masks from files: FITS masks downgraded and thresholded, ``.npy`` masks, and errors naming the file."""

import pickle

import healpy as hp
import numpy as np
import pytest

from ensemble import lookalike, planck, sphere
from ensemble.healpix_fits import FitsFormatError, read_mask, write_healpix_table
from ensemble.masks import Footprint

NSIDE = 32


@pytest.fixture(scope="module")
def mask_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("masks")
    lookalike.write_lookalikes(d, nside=NSIDE, nsims=1, pipelines=("smica",), splits=False)
    return d / planck.MASK_NAME.format(nside=NSIDE)


def test_mask_downgrade_threshold_and_fsky(mask_file):
    raw = hp.read_map(mask_file, dtype=np.float64)  # healpy converts NESTED → RING
    mask = read_mask(mask_file, nside_out=8, threshold=0.75)
    np.testing.assert_allclose(mask.values, hp.ud_grade(raw, 8), rtol=1e-12)
    assert np.array_equal(mask.mask, hp.ud_grade(raw, 8) >= 0.75)
    assert mask.fsky == pytest.approx(mask.mask.mean()) and mask.attrs()["mask_threshold"] == 0.75
    full = read_mask(mask_file)
    np.testing.assert_array_equal(full.mask, raw > 0.5)
    assert full.nside == NSIDE and full.attrs()["mask_fsky_in"] == pytest.approx(raw.mean())


def test_footprint_from_fits(mask_file, tmp_path):
    raw = hp.read_map(mask_file, dtype=np.float64)
    fp = Footprint.from_fits(mask_file, 16, threshold=0.5, weights_method="uniform")
    assert fp.nside == 16 and fp.name == mask_file.name and fp.weights_method == "uniform"
    np.testing.assert_array_equal(fp.mask, hp.ud_grade(raw, 16) >= 0.5)
    assert Footprint.from_fits(mask_file, NSIDE).fsky == pytest.approx(raw.mean())
    with pytest.raises(FitsFormatError, match=rf"{mask_file.name}: cannot downgrade a mask of Nside 32 to 64"):
        Footprint.from_fits(mask_file, 64)
    with pytest.raises(FitsFormatError, match=rf"{mask_file.name} HDU 1: only 1 columns \(expected a column at "):
        Footprint.from_fits(mask_file, 16, column=3)
    with pytest.raises(FileNotFoundError, match=r"nothere\.fits: no such file"):
        Footprint.from_fits(tmp_path / "nothere.fits", 16)
    empty = write_healpix_table(tmp_path / "empty.fits", {"M": np.zeros(sphere.nside_to_npix(8))}, units=None)
    with pytest.raises(ValueError, match=r"mask 'empty\.fits': no unmasked pixel"):
        Footprint.from_fits(empty, 8)


def test_footprint_from_npy(tmp_path):
    values = lookalike.lookalike_mask(8, np.random.default_rng(0))
    for name, array in (("bool.npy", values > 0), ("float.npy", values), ("int.npy", values.astype(np.int8))):
        np.save(tmp_path / name, array)
        fp = Footprint.from_npy(tmp_path / name, 8, weights_method="uniform")
        assert fp.name == name and np.array_equal(fp.mask, values > 0) and fp.weights_method == "uniform"


@pytest.mark.parametrize("content,detail", [
    (lambda p: p.write_bytes(pickle.dumps({"mask": [1, 0]})), r"\(ValueError: .*allow_pickle"),
    (lambda p: np.save(p, np.array([{"a": 1}], dtype=object), allow_pickle=True), r"\(ValueError: .*allow_pickle"),
    (lambda p: np.save(p, np.full(768, 0.5)), r"\(dtype float64, values such as \[0\.5, 0\.5, 0\.5\]\)"),
    (lambda p: np.save(p, np.array(["a", "b"])), r"\(dtype <U1, values such as \['a', 'b'\]\)"),
    (lambda p: np.save(p, np.ones((2, 768), bool)), r"\(got ndarray of shape \(2, 768\)\)"),
])
def test_npy_that_is_not_an_array_of_booleans(tmp_path, content, detail):
    path = tmp_path / "bad.npy"
    content(path)
    with pytest.raises(ValueError, match=rf"mask file {path}: not a \.npy array of booleans or 0/1 {detail}"):
        Footprint.from_npy(path, 8)


def test_npy_of_the_wrong_size_or_missing(tmp_path):
    path = tmp_path / "small.npy"
    np.save(path, np.ones(sphere.nside_to_npix(4), bool))
    with pytest.raises(ValueError, match=rf"mask file {path}: 192 pixels, expected 12·8² = 768 \(Nside 8, RING\)"):
        Footprint.from_npy(path, 8)
    with pytest.raises(FileNotFoundError, match=r"mask file .*nothere\.npy: no such file"):
        Footprint.from_npy(tmp_path / "nothere.npy", 8)
