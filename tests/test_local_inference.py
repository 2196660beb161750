"""Inference of the local statistics: an anisotropy planted in one 20° disc (same C_l) is found in
the right patch with a small calibrated whole-sky p, and the whole-sky p of SI maps is uniform."""

import healpy as hp
import numpy as np
import pytest
import scipy.stats
import xarray as xr

from ensemble import beams, generators, inference, masks, patches, sphere, statistics

NSIDE, LMAX, FWHM = 128, 383, 60.0
CENTRE = (60.0, 45.0)  # lon, lat (degrees) of the planted disc
SCHEME = patches.Patches(nside=4)
LOCAL = ("alpha_local", "alpha_transported", "D_local")


@pytest.fixture(scope="module")
def setup():
    gen = generators.GaussianSI(generators.toy_spectrum(LMAX), NSIDE, root_seed=11, lmax=LMAX,
                                bl=beams.gaussian_beam(FWHM, LMAX))
    footprint = masks.Footprint(masks.galactic_cut(NSIDE, 12.7))
    thresholds = statistics.Thresholds.uniform(-2, 2, 9)
    sims = statistics.measure(gen.draw_batch(range(1000, 1200), dtype=np.float32), footprint, thresholds,
                              patches=SCHEME, statistics=LOCAL)
    return gen, footprint, thresholds, sims


def planted_in_disc(gen, sim: int, strength: float, radius_deg: float = 20.0) -> np.ndarray:
    """Maps ``(3, npix)`` of an SI sky whose structures inside a ``radius_deg`` disc around
    CENTRE are stretched along latitude circles (the planted anisotropy of the same C_l,
    blended in with a 5° taper so that the variance stays that of the SI sky)."""
    u_si = sphere.synthesis(gen.alm(sim), NSIDE)
    u_planted = sphere.synthesis(generators.planted_anisotropy(gen.alm(sim + 1), strength), NSIDE)
    centre = hp.ang2vec(CENTRE[0], CENTRE[1], lonlat=True)
    distance = np.degrees(np.arccos(np.clip(sphere.pixel_vectors(NSIDE) @ centre, -1, 1)))
    w = np.clip((radius_deg - distance) / 5.0, 0.0, 1.0)
    w = np.sin(0.5 * np.pi * w)
    blended = w * u_planted + np.sqrt(1 - w**2) * u_si
    return sphere.synthesis_with_derivatives(sphere.map2alm(blended, LMAX), NSIDE)


def test_an_anisotropy_planted_in_one_disc_is_found_there(setup):
    gen, footprint, thresholds, sims = setup
    observed = statistics.measure(planted_in_disc(gen, 0, strength=3.0).astype(np.float32), footprint, thresholds,
                                  patches=SCHEME, statistics=LOCAL)
    result = inference.infer(observed, sims, beta=False)
    home = hp.ang2pix(SCHEME.nside, *CENTRE, lonlat=True)
    near = {home, *hp.get_all_neighbours(SCHEME.nside, home).tolist()}
    for name in ("alpha_local", "alpha_transported"):
        found = int(result[f"{name}_global_patch"])
        print(name, "whole-sky p", float(result[f"{name}_global_p"]), "patch", found, "planted in", home)
        assert found in near
        assert float(result[f"{name}_global_p"]) < 0.01


@pytest.mark.slow
def test_the_whole_sky_p_of_si_maps_is_uniform(setup):
    """200 SI maps, each against its own ensemble: 150 maps drawn from a pool of 399 other SI
    maps (a fixed ensemble shared by every trial would make the trials' p-values dependent)."""
    gen, footprint, thresholds, sims = setup
    more = statistics.measure(gen.draw_batch(range(200), dtype=np.float32), footprint, thresholds,
                              patches=SCHEME, statistics=LOCAL)
    pool = xr.concat([more, sims], "sim")
    rng = np.random.default_rng(12)
    for name in LOCAL:
        values = pool[name].load()
        p = []
        for k in range(200):
            others = rng.choice(np.delete(np.arange(pool.sizes["sim"]), k), 150, replace=False)
            result = inference.local_inference(values.isel(sim=k), values.isel(sim=others),
                                               tail=statistics.STATISTICS[name].tail)
            p.append(float(result.global_p))
        p = np.array(p)
        ks = scipy.stats.kstest(p, "uniform")
        print(name, "KS p", ks.pvalue, "fraction at most 0.05", np.mean(p <= 0.05))
        assert ks.pvalue > 0.01
        assert np.mean(p <= 0.05) < 0.1


def test_a_patch_no_simulation_fills_is_left_out():
    rng = np.random.default_rng(0)
    sims = rng.normal(size=(50, 4, 3))
    sims[7, 2, :] = np.nan  # one simulation has an empty bin everywhere in patch 2
    da = xr.DataArray(sims, dims=("sim", "patch", "nu"), coords={"patch": [3, 5, 8, 9], "nu": [-1.0, 0.0, 1.0]},
                      name="alpha_local")
    out = inference.local_inference(da.isel(sim=0), da.isel(sim=slice(1, None)))
    assert np.isnan(out.patch_p.sel(patch=8)) and out.patch_thresholds.sel(patch=8) == 0
    assert np.isfinite(out.patch_p.drop_sel(patch=8)).all() and 0 < float(out.global_p) <= 1
