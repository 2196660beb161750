"""Bad input gives clear errors that name what was wrong; nothing silently yields NaN α."""

import numpy as np
import pytest

from ensemble import masks, sphere, statistics
from ensemble.conventions import UNSEEN

NSIDE = 16


@pytest.fixture
def maps():
    rng = np.random.default_rng(0)
    return rng.standard_normal((3, sphere.nside_to_npix(NSIDE)))


@pytest.fixture
def thresholds():
    return statistics.Thresholds.uniform(-1, 1, 5)


@pytest.mark.parametrize("value,kind", [(np.nan, "NaN"), (UNSEEN, "UNSEEN"), (np.inf, "infinite")])
@pytest.mark.parametrize("field", [0, 1, 2])
def test_invalid_pixel_inside_mask(maps, thresholds, value, kind, field):
    maps[field, 100] = value
    name = statistics.FIELDS[field]
    with pytest.raises(ValueError, match=rf"the observed map \(unmasked pixels\): 1 invalid .*\(1 {kind}.* at field {name}, pixel 100\)"):
        statistics.measure(maps, masks.Footprint.full_sky(NSIDE), thresholds)


def test_invalid_pixel_outside_mask_is_ignored(maps, thresholds):
    mask = np.ones(maps.shape[1], bool)
    mask[100] = False
    reference = statistics.measure(maps, masks.Footprint(mask), thresholds)
    maps[:, 100] = UNSEEN
    result = statistics.measure(maps, masks.Footprint(mask), thresholds)
    np.testing.assert_array_equal(result.alpha, reference.alpha)


def test_invalid_simulation_is_named(thresholds):
    rng = np.random.default_rng(1)
    batch = rng.standard_normal((4, 3, sphere.nside_to_npix(NSIDE)))
    batch[2, 0, 7] = np.nan
    with pytest.raises(ValueError, match=r"sim \[2\]"):
        statistics.measure(batch, masks.Footprint.full_sky(NSIDE), thresholds)


def test_mask_of_another_nside(maps, thresholds):
    with pytest.raises(ValueError, match="Nside 32"):
        statistics.measure(maps, masks.Footprint.full_sky(32), thresholds)


def test_empty_mask():
    with pytest.raises(ValueError, match="empty mask"):
        masks.Footprint(np.zeros(sphere.nside_to_npix(NSIDE), bool))


def test_mask_not_healpix_or_not_binary():
    with pytest.raises(ValueError, match="HEALPix"):
        masks.Footprint(np.ones(1000, bool))
    with pytest.raises(ValueError, match="binary"):
        masks.Footprint(np.full(sphere.nside_to_npix(NSIDE), 0.5))


def test_thresholds_outside_the_field_range(maps):
    with pytest.raises(ValueError, match="outside the field's range"):
        statistics.measure(maps, masks.Footprint.full_sky(NSIDE), statistics.Thresholds((0.0, 9.0), 0.1))


@pytest.mark.parametrize("nu", [(0.0, 0.0), (1.0, 0.5), (0.0, np.nan)])
def test_non_increasing_or_non_finite_thresholds(nu):
    with pytest.raises(ValueError, match="thresholds"):
        statistics.Thresholds(nu, 0.1)


def test_bad_bin_width():
    with pytest.raises(ValueError, match="dnu"):
        statistics.Thresholds((0.0,), 0.0)


def test_constant_map(thresholds):
    flat = np.ones((3, sphere.nside_to_npix(NSIDE)))
    with pytest.raises(ValueError, match="constant"):
        statistics.measure(flat, masks.Footprint.full_sky(NSIDE), thresholds)


def test_wrong_map_shape(thresholds):
    with pytest.raises(ValueError, match="field=3"):
        statistics.measure(np.zeros((2, sphere.nside_to_npix(NSIDE))), masks.Footprint.full_sky(NSIDE), thresholds)


@pytest.mark.parametrize("args,match", [(["--nside", "0"], "nside must be a power of 2, got 0"),
                                        (["--nsims", "-2"], "need nsims ≥ 1"),
                                        (["--pipelines", "foo"], r"--pipelines: unknown \['foo'\]")])
def test_bad_lookalike_arguments_are_one_line(tmp_path, capsys, args, match):
    import re

    from ensemble import cli

    assert cli.main(["lookalikes", str(tmp_path / "out"), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search(match, err), err
    assert not (tmp_path / "out").exists()
