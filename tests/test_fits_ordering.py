"""The plausibility check of ORDERING: look-alike files whose header names the other ordering
are noted and warned of, correct files and white noise are not, through every reader."""

import warnings

import numpy as np
import pytest

from ensemble import lookalike, planck, sphere
from ensemble.healpix_fits import FitsFormatWarning, ordering_ratios, read_mask, write_healpix_table
from ensemble.prepare import PreparationConfig

NSIDE = 32
SMOOTH_FWHM = 300.0  # arcmin: Q, U smooth over a few Nside-32 pixels


def write(path, iqu, ordering, claimed):
    """``iqu`` written in ``ordering`` with ORDERING = ``claimed`` in the header."""
    return write_healpix_table(path, dict(zip(planck.COMP_MAP_COLUMNS[:3], iqu * 1e-6)), ordering=ordering,
                               header={"ORDERING": claimed})


@pytest.fixture(scope="module")
def smooth():
    return lookalike.sky_iqu(NSIDE, np.random.default_rng(5), fwhm_arcmin=SMOOTH_FWHM)


def test_ratios_tell_the_orderings_apart_and_not_white_noise(smooth):
    ring = ordering_ratios(smooth[1])
    nest = ordering_ratios(sphere.ring_to_nest(smooth[1]))
    assert ring["RING"] < 0.3 < 0.6 < ring["NESTED"]
    assert nest["NESTED"] < 0.3 < 0.6 < nest["RING"]
    white = ordering_ratios(np.random.default_rng(0).standard_normal(sphere.nside_to_npix(64)))
    assert white == pytest.approx({"RING": 1.0, "NESTED": 1.0}, abs=0.03)
    assert np.isnan(ordering_ratios(np.ones(sphere.nside_to_npix(8)))["RING"])


@pytest.mark.parametrize("ordering,claimed", [("NESTED", "RING"), ("RING", "NESTED")])
def test_a_flipped_header_is_noted_and_warned_of(tmp_path, smooth, ordering, claimed):
    path = write(tmp_path / "flipped.fits", smooth, ordering, claimed)
    with pytest.warns(FitsFormatWarning, match=rf"flipped\.fits HDU 1: header ORDERING = '{claimed}'.*"
                                               rf"probably {ordering}; fix its ORDERING"):
        maps = planck.read_qu(path)
    check = maps.attrs["ordering_check"]
    assert check["r_claimed"] > 0.6 and check["r_other"] < 0.5 * check["r_claimed"]
    assert len(maps.attrs["notes"]) == 1 and str(path) in maps.attrs["notes"][0]
    assert f"r = {check['r_claimed']:.2f}" in maps.attrs["notes"][0]


@pytest.mark.parametrize("ordering,claimed", [("NESTED", "RING"), ("RING", "NESTED")])
def test_a_mask_with_a_flipped_header_is_warned_of(tmp_path, ordering, claimed):
    mask = lookalike.lookalike_mask(64, np.random.default_rng(4), nholes=5)
    path = write_healpix_table(tmp_path / "mask.fits", {"PMASK": mask}, units=None, ordering=ordering,
                               header={"ORDERING": claimed})
    with pytest.warns(FitsFormatWarning, match=rf"mask\.fits HDU 1: header ORDERING = '{claimed}'"):
        read_mask(path)


def test_the_intensity_column_is_checked_when_read_first(tmp_path):
    """At Nside 32 with a 5' beam, Q is white at the pixel scale (no verdict), I is not."""
    sky = lookalike.sky_iqu(NSIDE, np.random.default_rng(6))
    path = write(tmp_path / "flipped.fits", sky, "NESTED", "RING")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert planck.read_qu(path).attrs["notes"] == []
    with pytest.warns(FitsFormatWarning, match="header ORDERING = 'RING'"):
        assert len(planck.read_qu(path, intensity=True).attrs["notes"]) == 1


def test_correct_files_and_white_noise_are_quiet(tmp_path, smooth):
    files = lookalike.write_lookalikes(tmp_path / "default", nside=NSIDE, nsims=2, pipelines=("smica",))
    noise = lookalike.white_noise(NSIDE, np.random.default_rng(2), 40.0)
    extra = [write(tmp_path / f"{name}-{o}.fits", maps, o, o) for name, maps in (("smooth", smooth), ("noise", noise))
             for o in ("NESTED", "RING")]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for path in [*files["maps"], *files["cmb"], *files["noise"], *files["dust"], *extra]:
            for intensity in (False, True):
                assert planck.read_qu(path, intensity=intensity).attrs["notes"] == [], path
        mask = read_mask(files["mask"][0])
    assert mask.fsky > 0.5
    assert planck.read_qu(extra[0]).attrs["ordering_check"]["r_claimed"] < 0.3
    white = planck.read_qu(extra[2]).attrs["ordering_check"]
    assert white["r_claimed"] == pytest.approx(1, abs=0.05) and white["r_other"] == pytest.approx(1, abs=0.05)


def test_the_note_reaches_the_simulation_and_the_prepared_observed_map(tmp_path):
    """Look-alikes smooth enough for a verdict on Q, one CMB simulation and the observed map
    rewritten with the other ORDERING in the header: the notes travel with the maps."""
    d = tmp_path / "lookalikes"
    files = lookalike.write_lookalikes(d, nside=NSIDE, nsims=2, pipelines=("smica",), fwhm_arcmin=SMOOTH_FWHM,
                                       noise_uk_arcmin=0.0, splits=False)
    from astropy.io import fits

    flipped = [files["cmb"][1], files["maps"][0]]
    for path in flipped:
        fits.setval(path, "ORDERING", value="RING", ext=1)
    source = planck.SmicaSource(d, kind="cmb")  # the noise maps are empty (refused)
    ens = source.prepared(PreparationConfig(nside_out=16, fwhm_out_arcmin=SMOOTH_FWHM))
    with pytest.warns(FitsFormatWarning) as caught:
        sim = source.simulation(1)
        _, attrs = ens.observed()
    assert len(caught) == 2
    assert [n.split(" HDU")[0] for n in sim.attrs["notes"]] == [str(flipped[0])]
    assert [n.split(" HDU")[0] for n in attrs["notes"]] == [str(flipped[1])]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert source.simulation(0).attrs["notes"] == []
