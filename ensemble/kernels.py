"""Numba kernels: plain arrays in, plain arrays out; no xarray, no I/O.

One fused pass over the unmasked pixels of a map accumulates, for every threshold bin, the
contour Minkowski tensor W1 (METHOD.md §3) and, in the same pass, the D tensor
M = Σ_p w_p g_p g_pᵀ (METHOD.md §5). A pixel touches only the threshold bins it falls in.
The unmasked pixels are visited as runs of consecutive RING pixels: memory is read in order
and the local frames come from the ring's θ and a rotation recurrence in φ, not from arrays.

Tensor components, per threshold: ``[a, b, c] = [Σ W u_;φ², Σ W u_;θ², Σ W u_;θ u_;φ]`` with
``W = ΔΩ / (16π Δν |∇u|)``; W1 = [[a, −c], [−c, b]] in the (e_θ, e_φ) basis. D-tensor
components: ``[xx, yy, zz, xy, xz, yz]``.
"""

from __future__ import annotations

import numba
import numpy as np

TENSOR_COMPONENTS = ("a", "b", "c")


BAD_LIMIT = 1e30  # |value| at or above this (or NaN) is UNSEEN/invalid

# Columns of the per-run geometry: cos θ, sin θ of the ring; cos φ, sin φ of the run's first
# pixel; cos Δφ, sin Δφ of the ring's pixel spacing.
RUN_GEOMETRY = ("cos_theta", "sin_theta", "cos_phi0", "sin_phi0", "cos_dphi", "sin_dphi")


@numba.njit(nogil=True, cache=True, inline="always")
def _invalid(a, b, c):
    """True if any of the three values is NaN, infinite or UNSEEN."""
    return not (abs(a) < BAD_LIMIT and abs(b) < BAD_LIMIT and abs(c) < BAD_LIMIT)


@numba.njit(nogil=True, cache=True)
def count_invalid(values):
    """Number of NaN, infinite or UNSEEN entries of a 1-D array (no temporaries)."""
    n = 0
    for x in values:
        if not abs(x) < BAD_LIMIT:
            n += 1
    return n


@numba.njit(nogil=True, cache=True)
def masked_moments(u, runs):
    """Mean and std (ddof 0) of ``u`` over the pixel runs, in one float64 pass on values
    shifted by the first one (no cancellation for fields whose offset exceeds their std)."""
    shift = np.float64(u[runs[0, 0]])
    n = 0
    s = 0.0
    s2 = 0.0
    for r in range(runs.shape[0]):
        for p in range(runs[r, 0], runs[r, 1]):
            d = u[p] - shift
            s += d
            s2 += d * d
        n += runs[r, 1] - runs[r, 0]
    m = s / n
    return shift + m, np.sqrt(max(s2 / n - m * m, 0.0))


@numba.njit(nogil=True, cache=True)
def _first_bin(x, nu, half, guess):
    """Smallest i with ``x - nu[i] < half`` (nu increasing): the first bin that can hold x.
    Starts from ``guess`` and walks (one step or none for evenly spaced thresholds)."""
    i = min(max(guess, 0), nu.size)
    while i > 0 and x - nu[i - 1] < half:
        i -= 1
    while i < nu.size and not (x - nu[i] < half):
        i += 1
    return i


@numba.njit(nogil=True, cache=True)
def fused_map_tensors(u, u_theta, u_phi, runs, geometry, weights, nu, dnu, domega, tensor, counts, dtensor):
    """Accumulate the CMT and D tensors of one map (outputs are zeroed first).

    u, u_theta, u_phi: (npix,) field, ∂u/∂θ, (1/sinθ)∂u/∂φ (RING); runs: (nrun, 2) [first,
    stop) pixel ranges of the unmasked pixels, each within one ring; geometry: (nrun, 6)
    :data:`RUN_GEOMETRY`; weights: (n,) D weights of the unmasked pixels in run order;
    nu: (nnu,) increasing bin centres; dnu: bin width; domega: pixel solid angle (sr).
    Outputs: tensor (nnu, 3), counts (nnu,) pixels per bin, dtensor (6,).
    Returns the (mean, std) used to rescale the field and the count of NaN, infinite or UNSEEN
    values among the three maps at the unmasked pixels; if that count is not 0 or the std is 0,
    the outputs are meaningless and must be discarded.
    """
    mean, std = masked_moments(u, runs)
    half = 0.5 * dnu
    norm = domega / (16.0 * np.pi * dnu)
    nnu = nu.size
    inv_step = (nnu - 1) / (nu[-1] - nu[0]) if nnu > 1 else 0.0
    start = nu[0] + half
    tensor[:] = 0.0
    counts[:] = 0
    dtensor[:] = 0.0
    nbad = 0
    if not std > 0.0:  # constant, or NaN/inf in u: only count the invalid values
        for r in range(runs.shape[0]):
            for p in range(runs[r, 0], runs[r, 1]):
                nbad += _invalid(u[p], u_theta[p], u_phi[p])
        return mean, std, nbad
    inv_std = 1.0 / std
    mxx = myy = mzz = mxy = mxz = myz = 0.0
    k = 0
    for r in range(runs.shape[0]):
        ct, st = geometry[r, 0], geometry[r, 1]
        cp, sp = geometry[r, 2], geometry[r, 3]
        cd, sd = geometry[r, 4], geometry[r, 5]
        for p in range(runs[r, 0], runs[r, 1]):
            w = weights[k]
            k += 1
            c, s = cp, sp
            cp, sp = cp * cd - sp * sd, sp * cd + cp * sd
            if _invalid(u[p], u_theta[p], u_phi[p]):
                nbad += 1
                continue
            x = (u[p] - mean) * inv_std
            gt = u_theta[p] * inv_std
            gp = u_phi[p] * inv_std
            # g = gt e_θ + gp e_φ, e_θ = (cosθ cosφ, cosθ sinφ, −sinθ), e_φ = (−sinφ, cosφ, 0)
            gx = gt * ct * c - gp * s
            gy = gt * ct * s + gp * c
            gz = -gt * st
            mxx += w * gx * gx
            myy += w * gy * gy
            mzz += w * gz * gz
            mxy += w * gx * gy
            mxz += w * gx * gz
            myz += w * gy * gz
            g2 = gt * gt + gp * gp
            if g2 == 0.0:
                continue
            wc = norm / np.sqrt(g2)
            guess = min(max((x - start) * inv_step, -1.0), float(nnu))
            i = _first_bin(x, nu, half, int(np.floor(guess)) + 1)
            while i < nnu and x - nu[i] >= -half:
                tensor[i, 0] += wc * gp * gp
                tensor[i, 1] += wc * gt * gt
                tensor[i, 2] += wc * gt * gp
                counts[i] += 1
                i += 1
    dtensor[0], dtensor[1], dtensor[2] = mxx, myy, mzz
    dtensor[3], dtensor[4], dtensor[5] = mxy, mxz, myz
    return mean, std, nbad


@numba.njit(nogil=True, cache=True)
def fused_batch_tensors(u, u_theta, u_phi, runs, geometry, weights, nu, dnu, domega):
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
            u[s], u_theta[s], u_phi[s], runs, geometry, weights, nu, dnu, domega,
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
