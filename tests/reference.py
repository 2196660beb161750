"""A plain numpy reference for α, the W1 tensor and the D tensor: one masked pass per threshold,
frames from healpy, written from METHOD.md independently of the numba kernels."""

import healpy as hp
import numpy as np


def reference_statistics(maps, mask, nu, dnu, weights):
    """maps (3, npix); mask bool (npix,); weights (n_unmasked,). Returns tensor (nnu, 3), counts,
    alpha (nnu,), M (3, 3), D."""
    u, u_theta, u_phi = (np.asarray(m, dtype=np.float64)[mask] for m in maps)
    mean, std = u.mean(), u.std()
    x, gt, gp = (u - mean) / std, u_theta / std, u_phi / std
    grad = np.hypot(gt, gp)
    npix = mask.size
    area = 4 * np.pi / npix
    tensor = np.zeros((len(nu), 3))
    counts = np.zeros(len(nu), int)
    for i, level in enumerate(nu):
        d = x - level
        inside = (d >= -dnu / 2) & (d < dnu / 2) & (grad > 0)
        w = area / (16 * np.pi * dnu * grad[inside])
        tensor[i] = [np.sum(w * gp[inside] ** 2), np.sum(w * gt[inside] ** 2), np.sum(w * gt[inside] * gp[inside])]
        counts[i] = inside.sum()
    alpha = np.empty(len(nu))
    for i, (a, b, c) in enumerate(tensor):
        lam = np.linalg.eigvalsh(np.array([[a, -c], [-c, b]]))
        alpha[i] = lam[0] / lam[1] if counts[i] else np.nan
    theta, phi = hp.pix2ang(hp.npix2nside(npix), np.flatnonzero(mask))
    e_theta = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), -np.sin(theta)], -1)
    e_phi = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], -1)
    g = gt[:, None] * e_theta + gp[:, None] * e_phi
    big_m = (weights[:, None] * g).T @ g
    lam = np.linalg.eigvalsh(big_m)
    return {"tensor": tensor, "counts": counts, "alpha": alpha, "M": big_m, "D": lam[-1] / lam[0]}
