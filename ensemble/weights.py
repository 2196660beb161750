"""Pixel weights for the D statistic that cancel the false directionality of a mask.

For an SI field ⟨(n·g_p)²⟩ ∝ 1 − (n·r_p)², so the weights must satisfy Σ_p w_p r_p r_pᵀ ∝ I:
five linear conditions Σ_p w_p Q_p = 0 with Q_p = (x²−z², y²−z², xy, xz, yz) (METHOD.md §5).

- ``"exponential"`` (default): w_p = exp(λ·Q_p), always positive. λ minimises the convex
  function Σ_p exp(λ·Q_p), whose gradient is Σ_p w_p Q_p; solved by damped Newton steps.
  Positive weights exist only if 0 lies inside the convex hull of the Q_p; otherwise the
  minimisation diverges and :class:`WeightsError` is raised.
- ``"least-squares"``: the weights closest to uniform, w = 1 + Q a (may be negative).
- ``"uniform"``: w = 1 (no correction).

The weights are normalised to mean 1. The full sky needs no correction (w = 1 by definition;
HEALPix pixel centres satisfy Σ r rᵀ = N/3 · I to 2e-6 relative at Nside 128), which
:class:`ensemble.masks.Footprint` applies.
"""

from __future__ import annotations

import numpy as np

METHODS = ("exponential", "least-squares", "uniform")


class WeightsError(ValueError):
    """No valid D weights exist for the given mask."""


def quadrupole_basis(vectors: np.ndarray) -> np.ndarray:
    """Q_p = (x²−z², y²−z², xy, xz, yz) for unit vectors ``(n, 3)``: ``(n, 5)``."""
    x, y, z = vectors.T
    return np.stack([x * x - z * z, y * y - z * z, x * y, x * z, y * z], axis=-1)


def d_weights(vectors: np.ndarray, method: str = "exponential", tol: float = 1e-12, max_iter: int = 100) -> np.ndarray:
    """Weights ``(n,)`` (mean 1) for unmasked pixels with unit vectors ``(n, 3)``."""
    if method not in METHODS:
        raise ValueError(f"unknown D-weights method {method!r}; expected one of {METHODS}")
    n = vectors.shape[0]
    if method == "uniform":
        return np.ones(n)
    q = quadrupole_basis(vectors)
    hessian = q.T @ q / n
    if np.linalg.cond(hessian) > 1e10:
        raise WeightsError(
            f"no valid D weights for this mask ({n} pixels): their directions do not constrain "
            "the five conditions Σ w r rᵀ ∝ I"
        )
    if method == "least-squares":
        w = 1.0 - q @ np.linalg.solve(hessian, q.mean(axis=0))
        return w / w.mean()
    return _exponential_weights(q, tol, max_iter)


def _exponential_weights(q: np.ndarray, tol: float, max_iter: int) -> np.ndarray:
    lam = np.zeros(q.shape[1])

    def objective(lam):
        with np.errstate(over="ignore", divide="ignore"):
            return np.log(np.mean(np.exp(q @ lam)))

    value = objective(lam)
    for _ in range(max_iter):
        with np.errstate(over="ignore"):
            w = np.exp(q @ lam)
        w /= w.mean()
        grad = q.T @ w / w.size
        if np.max(np.abs(grad)) < tol:
            return w
        hessian = (q * w[:, None]).T @ q / w.size - np.outer(grad, grad)
        try:
            step = np.linalg.solve(hessian, grad)
        except np.linalg.LinAlgError:
            break
        t = 1.0
        while t > 1e-8:
            trial = objective(lam - t * step)
            if trial <= value - 0.25 * t * grad @ step:
                break
            t *= 0.5
        lam -= t * step
        value = trial
        if not np.isfinite(value) or np.max(np.abs(lam)) > 1e3:
            break
    raise WeightsError(
        f"no positive D weights exist for this mask ({q.shape[0]} pixels): Newton iteration on "
        "w = exp(λ·Q) did not converge (the mask's pixels do not surround the origin in Q space); "
        "use method='least-squares' (config: measure.mask.weights: least-squares) or a larger mask"
    )
