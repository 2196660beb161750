"""Numba kernels: plain arrays in, plain arrays out; no xarray, no I/O.

One fused pass over the unmasked pixels of a map accumulates, for every threshold bin, the
contour Minkowski tensor W1 (METHOD.md §3) and, in the same pass, the D tensor
M = Σ_p w_p g_p g_pᵀ (METHOD.md §5). A pixel touches only the threshold bins it falls in.

Tensor components, per threshold: ``[a, b, c] = [Σ W u_;φ², Σ W u_;θ², Σ W u_;θ u_;φ]`` with
``W = ΔΩ / (16π Δν |∇u|)``; W1 = [[a, −c], [−c, b]] in the (e_θ, e_φ) basis. D-tensor
components: ``[xx, yy, zz, xy, xz, yz]``.
"""

from __future__ import annotations

import numba
import numpy as np

TENSOR_COMPONENTS = ("a", "b", "c")
D_COMPONENTS = ("xx", "yy", "zz", "xy", "xz", "yz")


BAD_LIMIT = 1e30  # |value| at or above this (or NaN) is UNSEEN/invalid


@numba.njit(nogil=True, cache=True)
def masked_moments(u, u_theta, u_phi, pix):
    """Mean and std (ddof 0, two passes in float64) of ``u[pix]``, and the number of NaN,
    infinite or UNSEEN values among ``u, u_theta, u_phi`` at ``pix``."""
    n = pix.size
    s = 0.0
    nbad = 0
    for k in range(n):
        p = pix[k]
        s += u[p]
        if not (abs(u[p]) < BAD_LIMIT and abs(u_theta[p]) < BAD_LIMIT and abs(u_phi[p]) < BAD_LIMIT):
            nbad += 1
    mean = s / n
    s2 = 0.0
    for k in range(n):
        d = u[pix[k]] - mean
        s2 += d * d
    return mean, np.sqrt(s2 / n), nbad


@numba.njit(nogil=True, cache=True)
def _first_bin(x, nu, half):
    """Smallest i with ``x - nu[i] < half`` (nu increasing): the first bin that can hold x."""
    lo, hi = 0, nu.size
    while lo < hi:
        mid = (lo + hi) // 2
        if x - nu[mid] < half:
            hi = mid
        else:
            lo = mid + 1
    return lo


@numba.njit(nogil=True, cache=True)
def fused_map_tensors(u, u_theta, u_phi, pix, nu, dnu, domega, e_theta, e_phi, weights, tensor, counts, dtensor):
    """Accumulate the CMT and D tensors of one map (outputs are zeroed first).

    u, u_theta, u_phi: (npix,) field, ∂u/∂θ, (1/sinθ)∂u/∂φ; pix: (n,) unmasked pixel indices;
    nu: (nnu,) increasing bin centres; dnu: bin width; domega: pixel solid angle (sr);
    e_theta, e_phi: (n, 3) local frames of the unmasked pixels; weights: (n,) D weights.
    Outputs: tensor (nnu, 3), counts (nnu,) pixels per bin, dtensor (6,).
    Returns the (mean, std) used to rescale the field and the count of invalid pixels; if that
    count is not 0 the outputs are not computed.
    """
    mean, std, nbad = masked_moments(u, u_theta, u_phi, pix)
    half = 0.5 * dnu
    norm = domega / (16.0 * np.pi * dnu)
    nnu = nu.size
    tensor[:] = 0.0
    counts[:] = 0
    dtensor[:] = 0.0
    if nbad > 0 or std == 0.0:
        return mean, std, nbad
    for k in range(pix.size):
        p = pix[k]
        x = (u[p] - mean) / std
        gt = u_theta[p] / std
        gp = u_phi[p] / std
        g2 = gt * gt + gp * gp
        gx = gt * e_theta[k, 0] + gp * e_phi[k, 0]
        gy = gt * e_theta[k, 1] + gp * e_phi[k, 1]
        gz = gt * e_theta[k, 2] + gp * e_phi[k, 2]
        w = weights[k]
        dtensor[0] += w * gx * gx
        dtensor[1] += w * gy * gy
        dtensor[2] += w * gz * gz
        dtensor[3] += w * gx * gy
        dtensor[4] += w * gx * gz
        dtensor[5] += w * gy * gz
        if g2 == 0.0:
            continue
        wc = norm / np.sqrt(g2)
        i = _first_bin(x, nu, half)
        while i < nnu and x - nu[i] >= -half:
            tensor[i, 0] += wc * gp * gp
            tensor[i, 1] += wc * gt * gt
            tensor[i, 2] += wc * gt * gp
            counts[i] += 1
            i += 1
    return mean, std, nbad


@numba.njit(nogil=True, cache=True)
def fused_batch_tensors(u, u_theta, u_phi, pix, nu, dnu, domega, e_theta, e_phi, weights):
    """:func:`fused_map_tensors` over a batch of maps, each input ``(nsim, npix)``.

    Returns tensor (nsim, nnu, 3), counts (nsim, nnu), dtensor (nsim, 6) and moments
    (nsim, 3) = [mean, std, number of invalid pixels].
    """
    nsim = u.shape[0]
    tensor = np.empty((nsim, nu.size, 3))
    counts = np.empty((nsim, nu.size), dtype=np.int64)
    dtensor = np.empty((nsim, 6))
    moments = np.empty((nsim, 3))
    for s in range(nsim):
        mean, std, nbad = fused_map_tensors(
            u[s], u_theta[s], u_phi[s], pix, nu, dnu, domega, e_theta, e_phi, weights,
            tensor[s], counts[s], dtensor[s],
        )
        moments[s, 0] = mean
        moments[s, 1] = std
        moments[s, 2] = nbad
    return tensor, counts, dtensor, moments


def alpha_from_tensor(tensor: np.ndarray) -> np.ndarray:
    """α = Λ1/Λ2 ∈ (0, 1] from tensor components ``(..., 3) = [a, b, c]``."""
    a, b, c = tensor[..., 0], tensor[..., 1], tensor[..., 2]
    root = np.sqrt((a - b) ** 2 + 4.0 * c * c)
    return (a + b - root) / (a + b + root)


def d_matrix(dtensor: np.ndarray) -> np.ndarray:
    """Symmetric 3×3 matrices ``(..., 3, 3)`` from D-tensor components ``(..., 6)``."""
    xx, yy, zz, xy, xz, yz = np.moveaxis(dtensor, -1, 0)
    return np.stack(
        [np.stack([xx, xy, xz], -1), np.stack([xy, yy, yz], -1), np.stack([xz, yz, zz], -1)], -2
    )


def d_statistic(dmatrix: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """D = λmax/λmin and the preferred axis (unit eigenvector of λmax, sign fixed so that its
    first non-zero of (z, y, x) is positive) from matrices ``(..., 3, 3)``.
    Returns D ``(...)`` and axis ``(..., 3)``."""
    evals, evecs = np.linalg.eigh(dmatrix)
    axis = evecs[..., :, 2]
    key = np.where(axis[..., 2] != 0, axis[..., 2], np.where(axis[..., 1] != 0, axis[..., 1], axis[..., 0]))
    axis = axis * np.where(key < 0, -1.0, 1.0)[..., None]
    return evals[..., 2] / evals[..., 0], axis


def directional_function(dmatrix: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """f(n) = nᵀ M n for matrices ``(..., 3, 3)`` and unit vectors ``(ndir, 3)``: ``(..., ndir)``."""
    return np.einsum("di,...ij,dj->...d", directions, dmatrix, directions)
