"""Beam transfer functions b_l (pixel windows are in :mod:`ensemble.pixwin`)."""

from __future__ import annotations

import numpy as np


def gaussian_beam(fwhm_arcmin: float, lmax: int, spin: int = 0) -> np.ndarray:
    """Gaussian beam ``(lmax+1,)``: exp(−[l(l+1) − s²] σ²/2), σ = FWHM/√(8 ln 2); as healpy's
    ``gauss_beam`` (spin 0: T column, spin 2: E/B columns)."""
    sigma = np.radians(fwhm_arcmin / 60.0) / np.sqrt(8.0 * np.log(2.0))
    ell = np.arange(lmax + 1)
    return np.exp(-0.5 * (ell * (ell + 1.0) - spin**2) * sigma**2)
