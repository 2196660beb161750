"""Gaussian-field predictions used to validate the statistics (METHOD.md §4 and §10).

For an SI Gaussian field with spectrum C_l and transfer t_l (beam × pixel window),
σ0² = Σ (2l+1)/(4π) C_l t_l², σ1² = Σ (2l+1)/(4π) l(l+1) C_l t_l², μ = σ1²/(2σ0²). Per unit
area of the rescaled field: V0(ν) = ½ erfc(ν/√2), the contour-length functional
V1(ν) = (1/8) √μ exp(−ν²/2), which equals tr W1 / f_sky (W1 carries 1/(16π) = (1/4)·1/(4π): it
is normalised to the whole sphere), and the boundary integral of the geodesic curvature
V2(ν) = μ ν exp(−ν²/2) / (2π)^{3/2} (the Euler characteristic per unit area minus V0/2π, by
Gauss–Bonnet). The binned estimators are bin averages of V1 and V2; V0 is taken at the bin centre.
"""

from __future__ import annotations

import numpy as np
from scipy.special import erf, erfc


def spectral_moments(cl: np.ndarray, transfer: np.ndarray | None = None) -> tuple[float, float]:
    """(σ0², σ1²) of a field with spectrum ``cl`` ``(lmax+1,)`` and optional transfer t_l."""
    cl = np.asarray(cl, dtype=np.float64)
    ell = np.arange(cl.size)
    power = cl * (1.0 if transfer is None else np.asarray(transfer)[: cl.size] ** 2)
    weight = (2 * ell + 1) / (4 * np.pi) * power
    return float(weight.sum()), float((weight * ell * (ell + 1)).sum())


def area_fraction(nu: np.ndarray) -> np.ndarray:
    """V0 at the thresholds ``nu``: ½ erfc(ν/√2), ``(len(nu),)``."""
    return 0.5 * erfc(np.asarray(nu, dtype=np.float64) / np.sqrt(2))


def contour_length_binned(nu: np.ndarray, dnu: float, sigma0_sq: float, sigma1_sq: float) -> np.ndarray:
    """V1 averaged over the bins [ν − Δν/2, ν + Δν/2): ``(len(nu),)``."""
    nu = np.asarray(nu, dtype=np.float64)
    amplitude = np.sqrt(sigma1_sq / (2 * sigma0_sq)) / 8.0
    mass = 0.5 * (erf((nu + dnu / 2) / np.sqrt(2)) - erf((nu - dnu / 2) / np.sqrt(2)))
    return amplitude * np.sqrt(2 * np.pi) / dnu * mass


def curvature_binned(nu: np.ndarray, dnu: float, sigma0_sq: float, sigma1_sq: float) -> np.ndarray:
    """V2 averaged over the bins [ν − Δν/2, ν + Δν/2): ``(len(nu),)``."""
    nu = np.asarray(nu, dtype=np.float64)
    mu = sigma1_sq / (2 * sigma0_sq)
    return mu / (2 * np.pi) ** 1.5 / dnu * (np.exp(-(nu - dnu / 2) ** 2 / 2) - np.exp(-(nu + dnu / 2) ** 2 / 2))
