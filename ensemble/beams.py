"""Beam transfer functions b_l (pixel windows are in :mod:`ensemble.pixwin`)."""

from __future__ import annotations

import math

import numpy as np

B0_TOLERANCE = 0.05
"""An input beam's b_0 must be within 5% of 1 (b_2 for a polarization beam that is 0 at l < 2)."""

B_MAX = 1.05
"""No input b_l may exceed 1.05: a transfer function, not a window in percent or ×100."""


def gaussian_beam(fwhm_arcmin: float, lmax: int, spin: int = 0) -> np.ndarray:
    """Gaussian beam ``(lmax+1,)``: exp(−[l(l+1) − s²] σ²/2), σ = FWHM/√(8 ln 2); as healpy's
    ``gauss_beam`` (spin 0: T column, spin 2: E/B columns)."""
    sigma = np.radians(fwhm_arcmin / 60.0) / np.sqrt(8.0 * np.log(2.0))
    ell = np.arange(lmax + 1)
    return np.exp(-0.5 * (ell * (ell + 1.0) - spin**2) * sigma**2)


def check_fwhm(value, where: str) -> float:
    """``value`` as a FWHM in arcmin (a finite number ≥ 0); ValueError naming ``where`` otherwise."""
    try:
        fwhm = float(value)
    except (TypeError, ValueError):
        fwhm = math.nan
    if isinstance(value, bool) or not 0 <= fwhm < math.inf:
        raise ValueError(f"{where}: fwhm_arcmin = {value!r}, expected a number of arcmin ≥ 0")
    return fwhm


def check_beam(bl, where: str) -> np.ndarray:
    """``bl`` as float64 ``(n,)`` if it is a beam transfer function (finite, b_0 within
    :data:`B0_TOLERANCE` of 1, no b_l above :data:`B_MAX`); ValueError naming ``where`` otherwise."""
    bl = np.asarray(bl, dtype=np.float64)
    if bl.ndim != 1 or bl.size == 0:
        raise ValueError(f"{where}: expected one b_l per l from 0, got shape {bl.shape}")
    if not np.all(np.isfinite(bl)):
        raise ValueError(f"{where}: b_l is not finite at l = {int(np.flatnonzero(~np.isfinite(bl))[0])}")
    ref = 2 if bl.size > 2 and bl[0] == bl[1] == 0 else 0
    if abs(bl[ref] - 1) > B0_TOLERANCE or bl.max() > B_MAX:
        raise ValueError(f"{where}: not a beam transfer function (b_{ref} = {bl[ref]:.4g}, max b_l = {bl.max():.4g} "
                         f"at l = {int(np.argmax(bl))}; expected b_{ref} within {B0_TOLERANCE:.0%} of 1 and every "
                         f"b_l ≤ {B_MAX})")
    return bl
