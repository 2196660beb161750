"""Gaussian-field predictions used to validate the statistics (METHOD.md §4).

For an SI Gaussian field with spectrum C_l and transfer t_l (beam × pixel window),
σ0² = Σ (2l+1)/(4π) C_l t_l², σ1² = Σ (2l+1)/(4π) l(l+1) C_l t_l². The contour-length
functional per unit area, V1(ν) = (1/8) √(σ1²/(2σ0²)) exp(−ν²/2), equals tr W1 / f_sky
(W1 carries 1/(16π) = (1/4)·1/(4π): it is normalised to the whole sphere).
"""

from __future__ import annotations

import numpy as np
from scipy.special import erf


def spectral_moments(cl: np.ndarray, transfer: np.ndarray | None = None) -> tuple[float, float]:
    """(σ0², σ1²) of a field with spectrum ``cl`` ``(lmax+1,)`` and optional transfer t_l."""
    cl = np.asarray(cl, dtype=np.float64)
    ell = np.arange(cl.size)
    power = cl * (1.0 if transfer is None else np.asarray(transfer)[: cl.size] ** 2)
    weight = (2 * ell + 1) / (4 * np.pi) * power
    return float(weight.sum()), float((weight * ell * (ell + 1)).sum())


def contour_length_binned(nu: np.ndarray, dnu: float, sigma0_sq: float, sigma1_sq: float) -> np.ndarray:
    """V1 averaged over the bins [ν − Δν/2, ν + Δν/2): ``(len(nu),)``."""
    nu = np.asarray(nu, dtype=np.float64)
    amplitude = np.sqrt(sigma1_sq / (2 * sigma0_sq)) / 8.0
    mass = 0.5 * (erf((nu + dnu / 2) / np.sqrt(2)) - erf((nu - dnu / 2) / np.sqrt(2)))
    return amplitude * np.sqrt(2 * np.pi) / dnu * mass
