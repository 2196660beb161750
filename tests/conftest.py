"""Shared fixtures: seeded SI Gaussian ensembles at Nside 128 with 1° FWHM, measured once."""

import numpy as np
import pytest
import xarray as xr

from ensemble import beams, generators, masks, statistics

NSIDE = 128
LMAX = 3 * NSIDE - 1
FWHM_ARCMIN = 60.0


def white_spectrum(lmax: int) -> np.ndarray:
    """C_l = 1 for l ≥ 2: with a 1° beam, the most independent structures per map."""
    cl = np.ones(lmax + 1)
    cl[:2] = 0.0
    return cl


@pytest.fixture(scope="session")
def si_generator():
    bl = beams.gaussian_beam(FWHM_ARCMIN, LMAX)
    return generators.GaussianSI(white_spectrum(LMAX), NSIDE, root_seed=20261213, bl=bl)


@pytest.fixture(scope="session")
def galactic_footprint():
    return masks.Footprint(masks.galactic_cut(NSIDE, 12.7), name="|b|>12.7")


@pytest.fixture(scope="session")
def si_measurements(si_generator, galactic_footprint):
    """120 SI maps measured on the full sky, the 78% cut with weights and without."""
    thresholds = statistics.Thresholds.uniform(-2, 2, 21)
    footprints = {
        "full": masks.Footprint.full_sky(NSIDE),
        "cut": galactic_footprint,
        "cut_unweighted": masks.Footprint(galactic_footprint.mask, weights_method="uniform"),
    }
    parts = {name: [] for name in footprints}
    for start in range(0, 120, 20):
        maps = si_generator.draw_batch(range(start, start + 20))
        maps = xr.DataArray(maps, dims=("sim", "field", "cell_ids"), coords={"sim": np.arange(start, start + 20)})
        for name, footprint in footprints.items():
            parts[name].append(statistics.measure(maps, footprint, thresholds, directions_nside=None))
    return {name: xr.concat(p, "sim") for name, p in parts.items()}, footprints
