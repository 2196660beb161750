"""HEALPix pixel window functions, computed from the pixel shapes (no download).

Definition (HEALPix documentation "Pixel window functions"; Górski et al. 2005)
------------------------------------------------------------------------------
The window of one pixel ``p`` (solid angle Ω_p, top-hat shape) is

    W_l(p) = 4π/(2l+1) Σ_m |Ω_p⁻¹ ∫_p Y_lm dΩ|²  =  Ω_p⁻² ∫_p ∫_p P_l(x·y) dx dy

(addition theorem) and the pixel window is its average over all pixels,
``w_l² = N_pix⁻¹ Σ_p W_l(p)``.  Polarization: the official files use the same pixel
shapes with the spin-2 kernel and *no* frame rotation,

    W^P_l(p) = Ω_p⁻² ∫_p ∫_p d^l_{22}(x·y) dx dy,      w^P_0 = w^P_1 = 0,

which reproduces their POLARIZATION column to 1e-7 for Nside ≤ 128 (where it was
computed exactly).  Including the rotation between the local (e_θ, e_φ) frames of
x and y (a factor cos 2(α_x − α_y) in the integrand, the literal spin-2 average of
Q ± iU in local frames) gives a lower window, by 2.1e-3 at Nside 16, 6.5e-4 at 32,
1.9e-4 at 64, 5.6e-5 at 128 (nearly l-independent); it is available as
``_compute(..., frame=True)`` but is not what :func:`pixel_window` returns.

Note: pixels of one ring are congruent only in the equatorial belt; in the polar
caps (rings 1..Nside, including the upper halves of ring Nside) the shape varies
along the ring, so every pixel of half a quadrant is integrated there.  Using one
pixel per polar ring instead is off by ~1e-2 from the official files.

Numerical method
----------------
* HEALPix is equal-area and in the HEALPix projection plane (Calabretta & Roukema
  2007: equatorial ``x = φ, y = 3πz/8``; polar ``x = φ_c + (φ − φ_c)σ,
  y = π/4 (2 − σ)``, ``σ = √(3(1 − z))``) every pixel is a square of half-diagonal
  ``d = π/(4 Nside)`` with uniform measure.  Each pixel is split along its horizontal
  diagonal into two triangles, inside which the map to the sphere is analytic (the
  polar/equatorial transition z = 2/3 falls on the diagonal of the pixels of ring
  Nside); each triangle gets a 5 × 5 tensor Gauss–Legendre rule in
  (y, relative position along x), which stays smooth even at the pole.
* Distinct pixels: one per equatorial-belt ring (Nside+1..2 Nside) and ⌈i/2⌉ on
  polar ring i ≤ Nside (4 quadrants × 2 hemispheres × mirror symmetry), weighted by
  multiplicity; ~Nside²/4 pixels in all.
* For all node pairs of a pixel, ``t = 1 − cos β = |x − y|²/2`` (no cancellation for
  tiny β) is deposited with linear (cloud-in-cell) weights into a histogram of
  ``_NBINS`` bins on [0, 8/Nside²].  Then ``w_l² = Σ_b H_b P_l(1 − t_b)`` (and
  ``d^l_22`` for P) by the three-term recurrences.  numba kernels (nogil, cached,
  pixel loop parallel over numba threads).  Quadrature + binning error, from
  comparison with 8 × 10 nodes and 65536 bins: ≤ 6e-7 for l ≤ 4 Nside.

Accuracy against the official healpy-data files (max |Δw_l| for 0 ≤ l ≤ 3 Nside − 1)
and compute time (2 cores, numba already compiled, lmax = 4 Nside)
----------------------------------------------------------------------------------
The official files are exact pixel averages for Nside ≤ 128; for Nside > 128 their
T window is extrapolated from smaller Nside and P is taken proportional to T
(FITS HISTORY, E. Hivon 2002), which explains the ~1e-5 differences there.

    =====  =======  =======  ======
    Nside  T        P        time
    =====  =======  =======  ======
       16  4.8e-08  6.8e-08  0.03 s
       32  4.8e-08  4.9e-08  0.03 s
       64  4.8e-08  4.8e-08  0.05 s
      128  4.8e-08  4.8e-08  0.10 s
      256  7.3e-06  7.0e-06  0.25 s
      512  1.1e-05  1.0e-05  1.0 s
     1024  1.2e-05  1.2e-05  2.5 s
     2048  1.3e-05  1.3e-05  8.2 s
    =====  =======  =======  ======

(Up to l = 4 Nside the T and P differences stay below 6e-7 for Nside ≤ 128.)

If ``datapath`` is given, the windows are read from ``pixel_window_nXXXX.fits``
there instead (same layout as healpy-data: HDU 1 with TEMPERATURE, POLARIZATION).
Computed windows are cached in memory (``functools.lru_cache``) and on disk under
``$ENSEMBLE_CACHE`` (default ``~/.cache/ensemble``) as ``.npz``, written atomically
(:func:`ensemble.atomic.replacing`); disk-cache failures are ignored.
"""

from __future__ import annotations

import math
import os
from functools import lru_cache
from pathlib import Path

import numba
import numpy as np

from . import atomic
from .conventions import default_lmax

__all__ = ["pixel_window"]

# Quadrature / binning parameters (see module docstring for the convergence check).
_NY = 5  # Gauss-Legendre nodes along y in each half-pixel triangle
_NX = 5  # Gauss-Legendre nodes along x at each y
_NBINS = 32768  # histogram bins in t = 1 - cos(beta)
_CACHE_VERSION = 2


# --------------------------------------------------------------------------------------
# numba kernels
# --------------------------------------------------------------------------------------
@numba.njit(nogil=True, cache=True)
def _pixel_nodes(nside, ring, xc, gy, wy, gx, wx, pos, eth, eph, wts):
    """Quadrature nodes of the pixel of north ring ``ring`` (1..2*nside) centred at
    projection-plane abscissa ``xc`` (first quadrant, 0 < xc < pi/2 for polar rings).

    Fills unit vectors ``pos``, frames ``eth`` (e_theta), ``eph`` (e_phi) and
    normalised weights ``wts`` (sum 1).
    """
    d = math.pi / (4.0 * nside)
    yc = 0.5 * math.pi - ring * d
    ny = gy.shape[0]
    nx = gx.shape[0]
    k = 0
    tot = 0.0
    for half in range(2):
        # lower half: y in [yc - d, yc]; upper half: y in [yc, yc + d]
        ylo = yc - d if half == 0 else yc
        polar = ylo >= 0.25 * math.pi - 1e-12
        for a in range(ny):
            y = ylo + 0.5 * d * (1.0 + gy[a])
            hw = d - abs(y - yc)  # half width in x
            if polar:
                sig = 2.0 - 4.0 * y / math.pi
                z = 1.0 - sig * sig / 3.0
                st = sig * math.sqrt((2.0 - sig * sig / 3.0) / 3.0)
            else:
                sig = 1.0
                z = 8.0 * y / (3.0 * math.pi)
                st = math.sqrt((1.0 - z) * (1.0 + z))
            for b in range(nx):
                x = xc + hw * gx[b]
                if polar:
                    phi = 0.25 * math.pi + (x - 0.25 * math.pi) / sig
                else:
                    phi = x
                cp = math.cos(phi)
                sp = math.sin(phi)
                pos[k, 0] = st * cp
                pos[k, 1] = st * sp
                pos[k, 2] = z
                eth[k, 0] = z * cp
                eth[k, 1] = z * sp
                eth[k, 2] = -st
                eph[k, 0] = -sp
                eph[k, 1] = cp
                eph[k, 2] = 0.0
                w = 0.5 * d * wy[a] * hw * wx[b]
                wts[k] = w
                tot += w
                k += 1
    for i in range(k):
        wts[i] /= tot


@numba.njit(nogil=True, cache=True)
def _accumulate(nside, rings, xcs, mults, lo, hi, gy, wy, gx, wx, h, ht, hp, frame):
    """Deposit the node pairs of pixels lo..hi-1 into histograms ht, hp (bin width h).

    Returns False if a pair fell outside the histogram range.
    """
    n = 2 * gy.shape[0] * gx.shape[0]
    pos = np.empty((n, 3))
    eth = np.empty((n, 3))
    eph = np.empty((n, 3))
    wts = np.empty(n)
    nb = ht.shape[0] - 1
    for q in range(lo, hi):
        _pixel_nodes(nside, rings[q], xcs[q], gy, wy, gx, wx, pos, eth, eph, wts)
        fac = mults[q]
        for i in range(n):
            wi = wts[i] * fac
            ht[0] += wi * wts[i]
            hp[0] += wi * wts[i]
            for j in range(i + 1, n):
                dx = pos[j, 0] - pos[i, 0]
                dy = pos[j, 1] - pos[i, 1]
                dz = pos[j, 2] - pos[i, 2]
                t = 0.5 * (dx * dx + dy * dy + dz * dz)
                w = 2.0 * wi * wts[j]
                u = t / h
                ib = int(u)
                if ib >= nb:
                    return False
                f = u - ib
                ht[ib] += w * (1.0 - f)
                ht[ib + 1] += w * f
                if frame:
                    # geodesic direction at i (towards j) and at j (away from i) in
                    # the local (e_theta, e_phi) frames; c = c_i * conj(c_j),
                    # cos 2(alpha_i - alpha_j) = Re(c^2) / |c|^2
                    a1 = dx * eth[i, 0] + dy * eth[i, 1] + dz * eth[i, 2]
                    b1 = dx * eph[i, 0] + dy * eph[i, 1] + dz * eph[i, 2]
                    a2 = dx * eth[j, 0] + dy * eth[j, 1] + dz * eth[j, 2]
                    b2 = dx * eph[j, 0] + dy * eph[j, 1] + dz * eph[j, 2]
                    cr = a1 * a2 + b1 * b2
                    ci = b1 * a2 - a1 * b2
                    cc = cr * cr + ci * ci
                    w = w * ((cr * cr - ci * ci) / cc if cc > 0.0 else 1.0)
                hp[ib] += w * (1.0 - f)
                hp[ib + 1] += w * f
    return True


@numba.njit(nogil=True, cache=True, parallel=True)
def _pair_histograms(nside, rings, xcs, mults, gy, wy, gx, wx, h, nbins, frame, nchunk):
    """Sum of :func:`_accumulate` over all pixels, in ``nchunk`` parallel chunks."""
    npx = rings.shape[0]
    hts = np.zeros((nchunk, nbins + 1))
    hps = np.zeros((nchunk, nbins + 1))
    ok = np.ones(nchunk, dtype=np.bool_)
    for c in numba.prange(nchunk):
        lo = (npx * c) // nchunk
        hi = (npx * (c + 1)) // nchunk
        ok[c] = _accumulate(nside, rings, xcs, mults, lo, hi, gy, wy, gx, wx, h, hts[c], hps[c], frame)
    return hts.sum(axis=0), hps.sum(axis=0), ok.all()


@numba.njit(nogil=True, cache=True)
def _legendre_sums(ht, hp, h, lmax):
    """w2T[l] = sum_b ht[b] P_l(1 - b h),  w2P[l] = sum_b hp[b] d^l_22(1 - b h)."""
    w2t = np.zeros(lmax + 1)
    w2p = np.zeros(lmax + 1)
    for b in range(ht.shape[0]):
        x = 1.0 - b * h
        wt = ht[b]
        if wt != 0.0:
            p0 = 1.0
            w2t[0] += wt
            if lmax >= 1:
                p1 = x
                w2t[1] += wt * p1
                for ell in range(1, lmax):
                    p2 = ((2 * ell + 1) * x * p1 - ell * p0) / (ell + 1)
                    w2t[ell + 1] += wt * p2
                    p0 = p1
                    p1 = p2
        wp = hp[b]
        if wp != 0.0 and lmax >= 2:
            dm = 0.0
            d = 0.25 * (1.0 + x) * (1.0 + x)
            w2p[2] += wp * d
            for ell in range(2, lmax):
                dn = ((2 * ell + 1) * (x - 4.0 / (ell * (ell + 1))) * d - (ell * ell - 4.0) / ell * dm) * (
                    (ell + 1.0) / ((ell + 1.0) ** 2 - 4.0)
                )
                w2p[ell + 1] += wp * dn
                dm = d
                d = dn
    return w2t, w2p


# --------------------------------------------------------------------------------------
# computation + caches
# --------------------------------------------------------------------------------------
def _gauss(n: int) -> tuple[np.ndarray, np.ndarray]:
    x, w = np.polynomial.legendre.leggauss(n)
    return np.ascontiguousarray(x), np.ascontiguousarray(w)


def _pixel_list(nside: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Representative pixels (north ring, projection abscissa, weight = multiplicity/Npix).

    Equatorial-belt rings nside+1..2*nside: all pixels congruent, one per ring.
    Polar rings 1..nside (ring nside straddles z = 2/3): shapes vary along the ring;
    the 4 quadrants, the two hemispheres and the mirror symmetry inside a quadrant
    leave ceil(i/2) distinct pixels on ring i.
    """
    d = np.pi / (4.0 * nside)
    rings, xcs, mults = [], [], []
    for i in range(1, nside + 1):
        k = np.arange((i + 1) // 2)
        rings.append(np.full(k.size, i))
        xcs.append(np.pi / 4 - (i - 1) * d + 2 * d * k)
        mults.append(np.where(2 * k == i - 1, 8.0, 16.0))
    i = np.arange(nside + 1, 2 * nside + 1)
    rings.append(i)
    xcs.append(d * (2 - (i - nside + 1) % 2))
    mults.append(np.where(i < 2 * nside, 8.0 * nside, 4.0 * nside))
    rings, xcs, mults = (np.concatenate(a) for a in (rings, xcs, mults))
    return rings.astype(np.int64), xcs.astype(np.float64), mults / (12.0 * nside * nside)


def _compute(nside: int, lmax: int, ny: int = _NY, nx: int = _NX, nbins: int = _NBINS, frame: bool = False):
    """Uncached computation of (w_T, w_P) for 0 <= l <= lmax."""
    gy, wy = _gauss(ny)
    gx, wx = _gauss(nx)
    rings, xcs, mults = _pixel_list(nside)
    trange = 8.0 / nside**2  # > any pixel's (1 - cos diameter); doubled if not
    while True:
        h = trange / nbins
        nchunk = 4 * numba.get_num_threads()
        ht, hp, ok = _pair_histograms(nside, rings, xcs, mults, gy, wy, gx, wx, h, nbins, frame, nchunk)
        if ok:
            break
        trange *= 2.0
    w2t, w2p = _legendre_sums(ht, hp, h, lmax)
    wt = np.sqrt(np.clip(w2t, 0.0, None))
    wp = np.sqrt(np.clip(w2p, 0.0, None))
    wt[0] = 1.0  # exact (sum of normalised weights up to rounding)
    return wt, wp


def _cache_dir() -> Path:
    env = os.environ.get("ENSEMBLE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "ensemble"


def _disk_load(path: Path, lmax: int):
    try:
        with np.load(path) as f:
            wt, wp = f["T"], f["P"]
        if wt.shape == wp.shape and wt.shape[0] >= lmax + 1:
            return wt, wp
    except Exception:
        pass
    return None


def _disk_save(path: Path, wt: np.ndarray, wp: np.ndarray) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic.replacing(path) as f:
            np.savez(f, T=wt, P=wp)
    except OSError:
        pass


@lru_cache(maxsize=32)
def _computed(nside: int, lmax: int) -> tuple[np.ndarray, np.ndarray]:
    # Compute (and store) at least up to 4*nside so that later calls with other lmax hit.
    lcomp = max(lmax, 4 * nside)
    path = _cache_dir() / f"pixwin_v{_CACHE_VERSION}_n{nside}_ny{_NY}_nx{_NX}_b{_NBINS}.npz"
    res = _disk_load(path, lcomp)
    if res is None:
        res = _compute(nside, lcomp)
        _disk_save(path, *res)
    wt, wp = (np.array(a[: lmax + 1], dtype=np.float64) for a in res)
    wt.flags.writeable = False
    wp.flags.writeable = False
    return wt, wp


def _read_official(nside: int, lmax: int, datapath) -> tuple[np.ndarray, np.ndarray]:
    from astropy.io import fits

    path = Path(datapath) / f"pixel_window_n{nside:04d}.fits"
    if not path.is_file():
        raise FileNotFoundError(
            f"pixel window file {path} not found (expected the healpy-data file "
            f"pixel_window_n{nside:04d}.fits in datapath={str(datapath)!r})"
        )
    try:
        with fits.open(path, memmap=False) as hdul:
            data = hdul[1].data
            wt = np.asarray(data["TEMPERATURE"], dtype=np.float64).ravel()
            wp = np.asarray(data["POLARIZATION"], dtype=np.float64).ravel()
    except Exception as exc:  # noqa: BLE001 - re-raised with the file named
        raise ValueError(
            f"malformed pixel window file {path}: expected HDU 1 to be a binary table "
            f"with TEMPERATURE and POLARIZATION columns ({type(exc).__name__}: {exc})"
        ) from exc
    if wt.size < lmax + 1 or wp.size < lmax + 1:
        raise ValueError(f"pixel window file {path} has {wt.size} multipoles, need lmax={lmax} (>= {lmax + 1} rows)")
    return wt[: lmax + 1].copy(), wp[: lmax + 1].copy()


def pixel_window(
    nside: int,
    lmax: int | None = None,
    pol: bool = False,
    datapath: str | os.PathLike | None = None,
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """HEALPix pixel window ``w_l``, ``0 ≤ l ≤ lmax`` (default ``3*nside - 1``).

    Returns a float64 array of shape ``(lmax+1,)``, or ``(w_T, w_P)`` if ``pol``
    (like ``healpy.pixwin``).  With ``datapath`` the windows are read from the
    official ``pixel_window_nXXXX.fits`` in that folder (FileNotFoundError /
    ValueError naming the file if missing / malformed); otherwise they are computed
    from the pixel shapes (see module docstring), with no network access.
    """
    if isinstance(nside, bool) or int(nside) != nside or int(nside) < 1:
        raise ValueError(f"nside must be a positive integer, got {nside!r}")
    nside = int(nside)
    if lmax is None:
        lmax = default_lmax(nside)
    if isinstance(lmax, bool) or int(lmax) != lmax or int(lmax) < 0:
        raise ValueError(f"lmax must be a non-negative integer, got {lmax!r}")
    lmax = int(lmax)
    if datapath is not None:
        wt, wp = _read_official(nside, lmax, datapath)
    else:
        wt, wp = (a.copy() for a in _computed(nside, lmax))
    return (wt, wp) if pol else wt
