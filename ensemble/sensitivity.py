"""The sensitivity (toy nSI) study (METHOD.md §8): an nSI map plus SI white noise at several
signal-to-noise ratios γ, each compared with SI simulations that share its power spectrum.

Without the FFP10 353 GHz dust template, :func:`synthetic_dust_alm` stands in for it: a red
Gaussian field whose structures align along Galactic latitude circles (the m-damping of
:func:`ensemble.generators.planted_anisotropy`) and whose amplitude rises towards the
Galactic plane. Both the template's E map and this one go through the same band-pass
f_l (0 below l = 35, cos² taper to 1 at l = 40) and 1° Gaussian beam.

For each γ: white noise, smoothed by the same beam (choice: the noise of a real smoothed map
is smoothed too), is scaled so that rms(dust)/rms(noise) over the mask is γ; the EE spectrum
of the noisy map is estimated with MASTER on the apodized mask; SI simulations are drawn from
it; α (Fisher and calibrated combination over ν) and D are compared by
:func:`ensemble.inference.infer`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import beams, generators, inference, powerspec, sphere, statistics
from .conventions import default_lmax
from .ensembles import Generated
from .masks import Footprint
from .measurement import MeasurementSpec, measured
from .noise import WhiteNoise
from .sphere import nest_to_ring, ring_to_nest
from .xarrays import xr


def bandpass(lmax: int, l_low: int = 35, l_high: int = 40) -> np.ndarray:
    """f_l ``(lmax+1,)``: 0 for l < l_low, cos²((π/2)(l_high − l)/(l_high − l_low)) up to
    l_high, 1 above."""
    ell = np.arange(lmax + 1, dtype=np.float64)
    taper = np.cos(0.5 * np.pi * (l_high - ell) / (l_high - l_low)) ** 2
    return np.where(ell < l_low, 0.0, np.where(ell <= l_high, taper, 1.0))


def synthetic_dust_alm(nside: int, rng: np.random.Generator, anisotropy: float = 0.1,
                       plane_contrast: float = 4.0, slope: float = -2.4) -> np.ndarray:
    """Alms ``(nalm,)`` (lmax 3·nside−1) of a dust-like nSI field: C_l ∝ l^slope, aligned
    structures (strength ``anisotropy``), amplitude × (1 + plane_contrast·exp(−|b|/10°)).

    At the default (Nside 128, 1°, quietest 60% of Nside-16 superpixels, 33 thresholds, 200 SI
    simulations): D = 1.23, 1.17, 1.10, 1.05 and Fisher α p = 2e-7, 3e-6, 3e-4, 1e-2 for
    γ = ∞, 2, 1, 0.5 (the paper's dust template: α p = 2e-4 at γ = 1, D = 1.64 without noise)."""
    lmax = default_lmax(nside)
    ell = np.arange(lmax + 1, dtype=np.float64)
    cl = np.where(ell >= 2, np.maximum(ell, 1.0) ** slope, 0.0)
    alm = generators.planted_anisotropy(generators.gaussian_alm(cl, rng), anisotropy)
    field = sphere.synthesis(alm, nside)
    latitude = np.degrees(np.arcsin(sphere.pixel_vectors(nside)[:, 2]))
    field *= 1.0 + plane_contrast * np.exp(-np.abs(latitude) / 10.0)
    return sphere.map2alm(field, lmax, niter=3)


def smooth_to_maps(alm: np.ndarray, nside: int, fwhm_arcmin: float = 60.0, band: tuple[int, int] | None = (35, 40)) -> np.ndarray:
    """Band-pass (optional) and beam the alms, then synthesise ``(3, npix)`` with derivatives."""
    lmax = sphere.alm_lmax(alm.size)
    fl = beams.gaussian_beam(fwhm_arcmin, lmax) * (bandpass(lmax, *band) if band else 1.0)
    return sphere.synthesis_with_derivatives(sphere.almxfl(alm, fl), nside)


def dust_template_maps(path, nside: int = 128, fwhm_arcmin: float = 60.0, fwhm_in_arcmin: float = 5.0,
                       band: tuple[int, int] = (35, 40)) -> np.ndarray:
    """The FFP10 353 GHz dust E map ``(3, npix)`` (μK) from its Q/U file: input beam and pixel
    window removed, band-passed, ``fwhm_arcmin`` Gaussian, Nside ``nside``."""
    from .planck import read_qu
    from .prepare import PreparationConfig, analyse_e, e_transfer, prepare_alm

    maps = read_qu(path)
    config = PreparationConfig(nside_out=nside, fwhm_out_arcmin=fwhm_arcmin)
    beam_in = beams.gaussian_beam(fwhm_in_arcmin, config.ell_max, spin=2)
    transfer = e_transfer(beam_in, maps.nside, config) * bandpass(config.ell_max, *band)
    return prepare_alm(analyse_e(maps.q, maps.u, config.ell_max, config.niter), transfer, nside)


def std_mask(field: np.ndarray, nside_coarse: int = 16, threshold: float | None = None,
             fsky: float | None = None) -> np.ndarray:
    """Bool mask ``(npix,)`` keeping the Nside-``nside_coarse`` superpixels whose std of
    ``field`` is at most ``threshold`` (map units), or the quietest fraction ``fsky``."""
    if (threshold is None) == (fsky is None):
        raise ValueError("std_mask: give exactly one of threshold or fsky")
    nested = ring_to_nest(np.asarray(field, dtype=np.float64)).reshape(sphere.nside_to_npix(nside_coarse), -1)
    std = nested.std(axis=1)
    cut = threshold if threshold is not None else np.quantile(std, fsky)
    return nest_to_ring(np.repeat(std <= cut, nested.shape[1]))


@dataclass
class SensitivityStudy:
    """An nSI map ``signal`` ``(3, npix)`` studied on ``footprint`` at each γ in ``gammas``
    (``inf``: no noise) against ``nsims`` SI simulations of the noisy map's spectrum."""

    signal: np.ndarray
    footprint: Footprint
    thresholds: statistics.Thresholds
    gammas: tuple[float, ...] = (np.inf, 2.0, 1.0, 0.5)
    nsims: int = 1000
    fwhm_arcmin: float = 60.0
    apodization_deg: float = 5.0
    root_seed: int = 0
    chunk: int = 50

    @property
    def nside(self) -> int:
        return self.footprint.nside

    def noise(self) -> np.ndarray:
        """Unit SI white noise smoothed by the beam, ``(3, npix)`` (fixed seed)."""
        return WhiteNoise(self.nside, 1.0, self.fwhm_arcmin, root_seed=self.root_seed).draw(0)

    def noisy_map(self, gamma: float, noise: np.ndarray) -> np.ndarray:
        """signal + noise scaled to rms(signal)/rms(noise) = γ over the mask."""
        if np.isinf(gamma):
            return self.signal
        pix = self.footprint.pixels
        scale = self.signal[0, pix].std() / (gamma * noise[0, pix].std())
        return self.signal + scale * noise

    def run(self, executor=None) -> xr.Dataset:
        """Dataset with dim ``gamma``: α and D inference, spectra of the noisy maps; the SI
        simulations are measured on ``executor`` (:class:`~ensemble.compute.Executor`)."""
        master = powerspec.Master(powerspec.apodize(self.footprint.mask, self.apodization_deg))
        spec = MeasurementSpec(self.footprint, self.thresholds, directions_nside=None)
        noise = self.noise()
        rows, spectra = [], []
        for gamma in self.gammas:
            noisy = self.noisy_map(gamma, noise)
            cl = np.clip(master(noisy[0]), 0.0, None)
            spectra.append(cl)
            sim_gen = generators.GaussianSI(cl, self.nside, root_seed=self.root_seed + 1, name="noisy-map spectrum")
            sims = measured(Generated(sim_gen, range(self.nsims)), spec, executor=executor, chunk_size=self.chunk,
                            dtype=np.float64, label=f"gamma={gamma:g}")
            observed = spec.measure(noisy)
            rows.append(inference.infer(observed, sims, beta=False).assign(D_sims=sims.D.drop_vars("sim")))
        out = xr.concat(rows, "gamma", coords="minimal", compat="override").assign_coords(gamma=list(self.gammas))
        out["cl"] = xr.DataArray(np.array(spectra), dims=("gamma", "ell"),
                                 attrs={"long_name": "MASTER EE spectrum of the noisy map (beam included)"})
        return out.assign_attrs(
            nsim=self.nsims, fwhm_arcmin=self.fwhm_arcmin, apodization_deg=self.apodization_deg,
            noise="white, smoothed by the same beam", **self.footprint.attrs(),
        )
