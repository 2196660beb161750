"""Noise ensembles (white, anisotropic white, scan stripes) and signal + noise sums.

Every noise generator draws a pixel map at ``nside_noise`` (μK), takes its alms by one
quadrature step (:func:`ensemble.sphere.map2alm` with ``niter=0``, so that white noise of
pixel variance σ² has exactly ⟨|a_lm|²⟩ = σ² Ω_pix up to the HEALPix quadrature error),
smooths them by the Gaussian beam (spin-2 b_l, as the E maps of the signal) and synthesizes
field and derivatives at ``nside`` (lmax 3·nside − 1).

Seeds: noise simulation ``i`` draws from ``np.random.default_rng([root_seed, i, NOISE_STREAM])``,
a stream distinct from the signal's ``[root_seed, i]``, so signal k and noise k of one root
seed are independent and each is regenerated alone.
"""

from __future__ import annotations

from functools import cached_property

import numpy as np

from . import sphere
from .beams import gaussian_beam
from .conventions import default_lmax
from .generators import MapGenerator

NOISE_STREAM = 0x6E6F6973  # "nois": the third seed word of every noise simulation


def ecliptic_frame(nside: int) -> tuple[np.ndarray, np.ndarray]:
    """Ecliptic latitude β and longitude λ (radians) of the pixels of a Galactic RING map,
    each ``(npix,)``."""
    import healpy

    vec = healpy.Rotator(coord=["G", "E"])(sphere.pixel_vectors(nside).T)
    beta = np.arcsin(np.clip(vec[2], -1.0, 1.0))
    return beta, np.arctan2(vec[1], vec[0]) % (2.0 * np.pi)


class PixelNoise(MapGenerator):
    """Base of the noise generators: subclasses implement :meth:`pixel_map`.

    nside: output resolution; rms_uK: pixel rms (μK) of the noise before smoothing, at
    ``nside_noise`` (default ``nside``); fwhm_arcmin: Gaussian beam applied to the alms.
    """

    def __init__(self, nside: int, rms_uK: float, fwhm_arcmin: float = 60.0, root_seed: int = 0,
                 nside_noise: int | None = None):
        self.nside = int(nside)
        self.nside_noise = int(nside_noise if nside_noise is not None else nside)
        sphere.npix_to_nside(sphere.nside_to_npix(self.nside_noise))  # ValueError unless a power of 2
        if not (np.isfinite(rms_uK) and rms_uK >= 0):
            raise ValueError(f"{type(self).__name__}: rms_uK must be finite and >= 0, got {rms_uK!r}")
        self.rms_uK = float(rms_uK)
        self.fwhm_arcmin = float(fwhm_arcmin)
        self.root_seed = int(root_seed)
        self.lmax = default_lmax(self.nside)
        self.lmax_noise = min(self.lmax, default_lmax(self.nside_noise))
        self.bl = gaussian_beam(self.fwhm_arcmin, self.lmax, spin=2)
        self.units = "uK"

    def rng(self, sim: int) -> np.random.Generator:
        return np.random.default_rng([self.root_seed, int(sim), NOISE_STREAM])

    @property
    def pixel_area(self) -> float:
        """Ω_pix (sr) at ``nside_noise``."""
        return 4.0 * np.pi / sphere.nside_to_npix(self.nside_noise)

    def pixel_map(self, sim: int) -> np.ndarray:
        """The noise before smoothing, μK ``(12·nside_noise²,)``."""
        raise NotImplementedError

    def alm(self, sim: int) -> np.ndarray:
        alm = sphere.map2alm(self.pixel_map(sim), self.lmax_noise, niter=0)
        if self.lmax_noise < self.lmax:  # coarser noise grid: no power above its band limit
            full = np.zeros(sphere.alm_size(self.lmax), dtype=np.complex128)
            full[sphere.alm_ls(self.lmax) <= self.lmax_noise] = alm
            alm = full
        return sphere.almxfl(alm, self.bl)


class WhiteNoise(PixelNoise):
    """Homogeneous white noise: every pixel of the ``nside_noise`` map is N(0, rms_uK²)
    before smoothing. Its spectrum is N_l = rms² Ω_pix (:attr:`noise_cl`, l ≤ 3·nside_noise − 1);
    after smoothing the expected pixel rms is :attr:`smoothed_rms`."""

    def pixel_map(self, sim: int) -> np.ndarray:
        return self.rms_uK * self.rng(sim).standard_normal(sphere.nside_to_npix(self.nside_noise))

    @property
    def noise_cl(self) -> np.ndarray:
        """N_l (μK² sr) ``(lmax+1,)`` before smoothing; zero above 3·nside_noise − 1."""
        nl = np.zeros(self.lmax + 1)
        nl[: self.lmax_noise + 1] = self.rms_uK**2 * self.pixel_area
        return nl

    @property
    def smoothed_cl(self) -> np.ndarray:
        """N_l b_l² (μK² sr) ``(lmax+1,)``: the spectrum of the output maps."""
        return self.noise_cl * self.bl**2

    @property
    def smoothed_rms(self) -> float:
        """Expected pixel rms (μK) of the output field: √(Σ (2l+1)/4π N_l b_l²)."""
        ell = np.arange(self.lmax + 1)
        return float(np.sqrt(np.sum((2 * ell + 1) / (4 * np.pi) * self.smoothed_cl)))


class AnisotropicWhiteNoise(WhiteNoise):
    """White noise with per-pixel σ_p ∝ 1/√hits_p, for a scan whose circles pass through the
    ecliptic poles: hits ∝ 1/cos β (β ecliptic latitude), capped at ``hits_cap`` times the
    ecliptic-plane value (deep fields at the poles). The maps are Galactic. σ_p is normalised
    so that the sky-averaged variance is rms_uK² (:attr:`noise_cl` stays rms² Ω_pix).

    An inhomogeneous variance alone is directional for D: noise-only maps at the default cap
    have median D = 1.21 full sky, 1.24 on the 78% Galactic cut (Nside 64 and 128, 1° beam).
    """

    def __init__(self, nside: int, rms_uK: float, fwhm_arcmin: float = 60.0, root_seed: int = 0,
                 nside_noise: int | None = None, hits_cap: float = 10.0):
        super().__init__(nside, rms_uK, fwhm_arcmin, root_seed, nside_noise)
        if not hits_cap >= 1:
            raise ValueError(f"AnisotropicWhiteNoise: hits_cap must be >= 1, got {hits_cap!r}")
        self.hits_cap = float(hits_cap)

    @cached_property
    def hits(self) -> np.ndarray:
        """Relative hit counts ``(12·nside_noise²,)``, 1 on the ecliptic."""
        beta, _ = ecliptic_frame(self.nside_noise)
        return np.minimum(1.0 / np.maximum(np.cos(beta), 1e-12), self.hits_cap)

    @cached_property
    def sigma(self) -> np.ndarray:
        """Per-pixel σ (μK) before smoothing, ``(12·nside_noise²,)``; mean σ² = rms_uK²."""
        inv = 1.0 / self.hits
        return self.rms_uK * np.sqrt(inv / inv.mean())

    def pixel_map(self, sim: int) -> np.ndarray:
        return self.sigma * self.rng(sim).standard_normal(self.sigma.size)


class StripedNoise(WhiteNoise):
    """White noise (rms_uK per pixel) plus scan stripes: constant offsets along the scan
    circles, which are great circles through the ecliptic poles (ring k covers ecliptic
    longitudes λ and λ + π, ``n_rings`` rings over 180°). The offsets form a periodic 1/f^slope
    sequence over the rings with rms ``stripe_rms_uK``, so the stripes run along ecliptic
    meridians, the gradients point along ecliptic longitude and noise-only maps are
    directional (D ≫ 1).

    Strength: ``stripe_rms_uK`` (default 0.5·rms_uK). The white part's smoothed rms falls as
    1/nside_noise while the mostly large-scale stripes do not, so at a fixed ratio D grows
    with resolution. Measured, 20 sims, 1° beam, slope 1, n_rings = 4·nside_noise, median D
    (full sky / 78% Galactic cut): defaults at Nside 128: 1.34 / 1.33, at Nside 64:
    1.16 / 1.15; stripe_rms_uK = 0.7·rms_uK at Nside 64: 1.28 / 1.27 (SI ΛCDM: 1.02 / 1.02
    at Nside 128, 1.02 / 1.03 at 64; scatter 0.01).
    """

    def __init__(self, nside: int, rms_uK: float, fwhm_arcmin: float = 60.0, root_seed: int = 0,
                 nside_noise: int | None = None, stripe_rms_uK: float | None = None, slope: float = 1.0,
                 n_rings: int | None = None):
        super().__init__(nside, rms_uK, fwhm_arcmin, root_seed, nside_noise)
        self.stripe_rms_uK = float(0.5 * self.rms_uK if stripe_rms_uK is None else stripe_rms_uK)
        self.slope = float(slope)
        self.n_rings = int(n_rings if n_rings is not None else 4 * self.nside_noise)
        if self.n_rings < 4 or self.stripe_rms_uK < 0:
            raise ValueError(f"StripedNoise: need n_rings >= 4 and stripe_rms_uK >= 0, got "
                             f"{self.n_rings}, {self.stripe_rms_uK}")
        k = np.arange(self.n_rings // 2 + 1, dtype=np.float64)
        amp = np.where(k > 0, np.maximum(k, 1.0) ** (-self.slope / 2.0), 0.0)
        amp[-1] = 0.0 if self.n_rings % 2 == 0 else amp[-1]  # no Nyquist term: real offsets
        # rms of irfft(amp·z) with z complex N(0, 1): 2 √(Σ amp²) / n_rings
        self._offset_amp = amp * self.stripe_rms_uK * self.n_rings / (2.0 * np.sqrt(np.sum(amp**2)))

    @cached_property
    def ring_index(self) -> np.ndarray:
        """Scan ring of every pixel, int ``(12·nside_noise²,)`` in [0, n_rings)."""
        _, lam = ecliptic_frame(self.nside_noise)
        return np.floor((lam % np.pi) / np.pi * self.n_rings).astype(np.int64) % self.n_rings

    def offsets(self, rng: np.random.Generator) -> np.ndarray:
        """Offsets of the scan rings (μK) ``(n_rings,)``, a periodic 1/f^slope sequence."""
        z = rng.standard_normal((2, self._offset_amp.size))
        return np.fft.irfft(self._offset_amp * (z[0] + 1j * z[1]), n=self.n_rings)

    def pixel_map(self, sim: int) -> np.ndarray:
        rng = self.rng(sim)
        white = self.rms_uK * rng.standard_normal(sphere.nside_to_npix(self.nside_noise))
        return white + self.offsets(rng)[self.ring_index]


class SumGenerator(MapGenerator):
    """Simulation i = signal sim i + noise_scale × noise sim i (CMB k paired with noise k),
    transformed in the signal's precision. Both generators must share nside and lmax."""

    def __init__(self, signal: MapGenerator, noise: MapGenerator, noise_scale: float = 1.0):
        if (signal.nside, signal.lmax) != (noise.nside, noise.lmax):
            raise ValueError(
                f"SumGenerator: signal has nside {signal.nside}, lmax {signal.lmax} but noise has "
                f"nside {noise.nside}, lmax {noise.lmax}"
            )
        self.signal, self.noise = signal, noise
        self.noise_scale = float(noise_scale)
        self.nside, self.lmax, self.root_seed = signal.nside, signal.lmax, signal.root_seed
        self.precision = signal.precision

    def alm(self, sim: int) -> np.ndarray:
        return self.signal.alm(sim) + self.noise_scale * self.noise.alm(sim)


def _fixed_lmax(kind: str, nside: int, lmax: int | None) -> None:
    if lmax is not None and lmax != default_lmax(nside):
        raise ValueError(f"generator {kind!r}: lmax is 3*nside-1 = {default_lmax(nside)}, got lmax {lmax}")


def white_noise(*, nside: int, lmax: int | None = None, fwhm_arcmin: float = 60.0, pixwin: bool = False,
                root_seed: int = 0, spectrum: str = "toy", units: str | None = None, rms_uK: float = 1.0,
                nside_noise: int | None = None) -> WhiteNoise:
    """The ``white-noise`` generator of the registry (lmax 3·nside − 1; spectrum, units and
    pixwin do not apply)."""
    _fixed_lmax("white-noise", nside, lmax)
    return WhiteNoise(nside, rms_uK, fwhm_arcmin, root_seed, nside_noise)


def striped_noise(*, nside: int, lmax: int | None = None, fwhm_arcmin: float = 60.0, pixwin: bool = False,
                  root_seed: int = 0, spectrum: str = "toy", units: str | None = None, rms_uK: float = 1.0,
                  nside_noise: int | None = None, stripe_rms_uK: float | None = None, slope: float = 1.0,
                  n_rings: int | None = None) -> StripedNoise:
    """The ``striped-noise`` generator of the registry (see :func:`white_noise`)."""
    _fixed_lmax("striped-noise", nside, lmax)
    return StripedNoise(nside, rms_uK, fwhm_arcmin, root_seed, nside_noise, stripe_rms_uK, slope, n_rings)
