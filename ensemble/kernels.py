"""Numba kernels: plain arrays in, plain arrays out; no xarray, no I/O.

One fused pass over the unmasked pixels of a map accumulates, for every threshold bin, the
contour Minkowski tensor W1 (METHOD.md §3) and, in the same pass, the D tensor
M = Σ_p w_p g_p g_pᵀ (METHOD.md §5) and, when asked, the sums of the scalar Minkowski
functionals V0 and V2 (METHOD.md §10; V1 is tr W1). A pixel touches only the threshold bins it
falls in. The unmasked pixels are visited as runs of consecutive RING pixels, in blocks of at most
:data:`BLOCK` pixels: a vectorised loop computes every per-pixel term of a block, then a short
scalar loop adds the W1 terms to the pixels' bins. Sums over pixels keep one partial sum per
position in the block, so the order of the additions is fixed by the mask alone (no fast-math
reassociation; results do not depend on the CPU's vector width).

Tensor components, per threshold: ``[a, b, c] = [Σ W u_;φ², Σ W u_;θ², Σ W u_;θ u_;φ]`` with
``W = ΔΩ / (16π Δν |∇u|)``; W1 = [[a, −c], [−c, b]] in the (e_θ, e_φ) basis. D-tensor
components: ``[xx, yy, zz, xy, xz, yz]``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

TENSOR_COMPONENTS = ("a", "b", "c")

BAD_LIMIT = 1e30  # |value| at or above this (or NaN) is UNSEEN/invalid
BLOCK = 256  # pixels per vectorised block
FAR = 1e300  # bin coordinate given to pixels that enter no bin (zero gradient, invalid value)

_jit = numba.njit(nogil=True, cache=True, error_model="numpy")
_inline = numba.njit(nogil=True, cache=True, error_model="numpy", inline="always")  # typed in its caller: no compile of its own
# (not for _first_bin and _thresholds_below: inlined, the rarely taken walks made the α + D loop 2x slower)


@numba.njit(nogil=True, cache=True)
def count_invalid(values):
    """Number of NaN, infinite or UNSEEN entries of a 1-D array (no temporaries; branch-free,
    so that it vectorises: 3x faster)."""
    n = 0
    for i in range(values.size):
        n += not abs(values[i]) < BAD_LIMIT
    return n


@numba.njit(nogil=True, cache=True)
def max_deviation(values, center):
    """Index and size of the largest |x − center| of a 1-D array (no temporaries)."""
    k, worst = 0, 0.0
    for i in range(values.size):
        d = abs(values[i] - center)
        if d > worst:
            k, worst = i, d
    return k, worst


_JRLL = np.array([2, 2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 4], np.int64)  # ring-number and longitude offsets of the
_JPLL = np.array([1, 3, 5, 7, 0, 2, 4, 6, 1, 3, 5, 7], np.int64)  # 12 base pixels (HEALPix's xyf2ring)


@numba.njit(nogil=True, cache=True)
def nested_rows(nside, rows):
    """``rows[r]`` = the NESTED index of RING pixel r, for every pixel ``(12 nside²,)`` (nside a
    power of 2): each NESTED index's face and (x, y) bits, then its ring and place in the ring."""
    order = 0
    while (1 << order) < nside:
        order += 1
    npface = nside * nside
    npix = 12 * npface
    ncap = 2 * nside * (nside - 1)
    nl4 = 4 * nside
    for p in range(npix):
        face = p >> (2 * order)
        ipf = p & (npface - 1)
        ix = 0
        iy = 0
        for b in range(order):
            ix |= ((ipf >> (2 * b)) & 1) << b
            iy |= ((ipf >> (2 * b + 1)) & 1) << b
        jr = _JRLL[face] * nside - ix - iy - 1
        if jr < nside:  # north polar cap
            nr, before, shift = jr, 2 * jr * (jr - 1), 0
        elif jr > 3 * nside:  # south polar cap
            nr = nl4 - jr
            before, shift = npix - 2 * (nr + 1) * nr, 0
        else:
            nr, before, shift = nside, ncap + (jr - nside) * nl4, (jr - nside) & 1
        jp = (_JPLL[face] * nr + ix - iy + 1 + shift) // 2
        if jp > nl4:
            jp -= nl4
        elif jp < 1:
            jp += nl4
        rows[before + jp - 1] = p


@numba.njit(nogil=True, cache=True)
def gather_scaled(values, rows, factor, out):
    """``out[i] = float64(values[rows[i]]) * factor`` for every i (a reordering and a unit
    conversion in one pass; ``rows`` in range)."""
    for i in range(out.size):
        out[i] = np.float64(values[rows[i]]) * factor


@_inline
def masked_moments(u, runs, s, s2):
    """Mean and std (ddof 0) of ``u`` over the pixel runs ``(nrun, 2)``, in one float64 pass
    on values shifted by the first one (no cancellation for fields whose offset exceeds their
    std), with the partial sums in ``s, s2 (BLOCK,)``."""
    shift = np.float64(u[runs[0, 0]])
    for j in range(BLOCK):
        s[j] = s2[j] = 0.0
    n = 0
    for r in range(runs.shape[0]):
        stop = runs[r, 1]
        n += stop - runs[r, 0]
        for first in range(runs[r, 0], stop, BLOCK):
            block = u[first:min(first + BLOCK, stop)]
            for j in range(block.size):
                d = block[j] - shift
                s[j] += d
                s2[j] += d * d
    m = _total(s) / n
    return shift + m, math.sqrt(max(_total(s2) / n - m * m, 0.0))


@numba.njit(nogil=True, cache=True, inline="always")
def _total(values):
    """Σ values in order (as ``ndarray.sum`` in numba, without compiling its generic form)."""
    total = 0.0
    for j in range(values.size):
        total += values[j]
    return total


@_jit
def _first_bin(x, nu, half, guess):
    """Smallest i with ``x - nu[i] < half`` (nu increasing): the first bin that can hold x.
    Starts from ``guess`` and walks."""
    i = min(max(guess, 0), nu.size)
    while i > 0 and x - nu[i - 1] < half:
        i -= 1
    while i < nu.size and not (x - nu[i] < half):
        i += 1
    return i


@_jit
def _thresholds_below(x, nu, guess):
    """The number of thresholds ν_i ≤ x (nu increasing), walking from ``guess`` in [0, nnu]."""
    n = guess
    while n > 0 and nu[n - 1] > x:
        n -= 1
    while n < nu.size and nu[n] <= x:
        n += 1
    return n


MARGIN = 1e-9  # bins: a pixel this far from the edges and the centre of its bin is placed by its bin coordinate alone


@numba.njit(nogil=True, cache=True, inline="always")
def _evenly_tiled(nu, dnu):
    """Whether bins of centres ``nu`` (increasing) and width dnu tile an interval evenly, to
    1e-12 of a bin: then a pixel :data:`MARGIN` away from the edges and the centre of the bin
    its coordinate points to lies in that bin and in no other, on the side of the centre that
    the coordinate says (the rounding of the coordinate and of ν is below 1e-12 of a bin)."""
    if nu.size < 2:
        return False
    step = (nu[-1] - nu[0]) / (nu.size - 1)
    tiled = abs(dnu - step) <= 1e-12 * step
    for i in range(nu.size):
        tiled &= abs(nu[i] - (nu[0] + i * step)) <= 1e-12 * step
    return tiled


@numba.njit(nogil=True, cache=True, inline="always")
def _above(below, above):
    """above[i] = Σ_{k > i} below[k]: the pixels with at least i + 1 thresholds ≤ x, for
    ``below (nnu + 1,)`` and ``above (nnu,)``."""
    n = 0
    for i in range(above.size - 1, -1, -1):
        n += below[i + 1]
        above[i] = n


@numba.njit(nogil=True, cache=True, inline="always")
def _column_total(values, c):
    """Σ values[:, c] in order."""
    total = 0.0
    for p in range(values.shape[0]):
        total += values[p, c]
    return total


@numba.njit(nogil=True, cache=True, inline="always")
def _plus(total, d, j):
    """The 6-tuple ``total`` plus the D terms ``d[:, j]`` of pixel j."""
    return (total[0] + d[0, j], total[1] + d[1, j], total[2] + d[2, j], total[3] + d[3, j], total[4] + d[4, j],
            total[5] + d[5, j])


@numba.njit(nogil=True, cache=True, inline="always")
def _flush(ld, p, total):
    """ld[p] += the 6-tuple ``total``."""
    for c in range(6):
        ld[p, c] += total[c]


@numba.njit(nogil=True, cache=True, inline="always")
def _add_d(ld, patch, d, m):
    """Add the D terms ``d (6, BLOCK)`` of the first m pixels of a block to the rows ``patch``
    of ``ld (npatch, 6)``, summing runs of one patch in registers."""
    zero = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    p, total = patch[0], zero
    for j in range(m):
        if patch[j] != p:
            _flush(ld, p, total)
            p, total = patch[j], zero
        total = _plus(total, d, j)
    _flush(ld, p, total)


def workspace(nnu: int, npatch: int = 1) -> tuple:
    """Arrays of one call of :func:`fused_map_tensors` (overwritten) for nnu thresholds and
    npatch rows of sums (1 without patches; with them, the patches of ``local`` and the row of
    the pixels of none): the threshold table ``(nnu + 3,)``, ``below (npatch, nnu + 1)`` int64,
    the pixels with exactly k thresholds ≤ x, and ``ld (npatch, 6)``, the D sums per patch.
    Made here because in the kernel every ndim and dtype of ``np.empty`` (and every
    ``ndarray.fill``) compiles code of its own: with them, the first compile took 2.9 s against
    2.6 s."""
    return np.empty(nnu + 3), np.empty((npatch, nnu + 1), np.int64), np.empty((npatch, 6))


@_jit
def fused_map_tensors(work, maps, runs, ring, azimuth, weights, nu, dnu, domega, tensor, counts, dtensor, moments,
                      above=None, second=None, curvature=None, local=None):
    """Accumulate the CMT and D tensors of each map of a batch (outputs are overwritten) and,
    when asked, the scalar Minkowski sums, over the whole footprint or, with ``local``, per patch.

    work: :func:`workspace` (its npatch that of ``local``, else 1); maps: (nsim, nf, npix) [u,
    ∂u/∂θ, (1/sinθ)∂u/∂φ, …] (RING); runs: (nrun, 2) [first, stop) pixel ranges of the unmasked
    pixels, each within one ring, in increasing order; ring: (nrun, 2) cos θ, sin θ of each run's
    ring; azimuth: (2, n) cos φ, sin φ of the unmasked pixels; weights: (n,) their D weights; nu:
    (nnu,) increasing bin centres; dnu: bin width; domega: pixel solid angle (sr). Outputs, per map:
    tensor (nsim, nnu, 3), counts (nsim, nnu) pixels per bin, dtensor (nsim, 6), moments (nsim, 3):
    the (mean, std) used to rescale the field and the count of NaN, infinite or UNSEEN values among
    the maps at the unmasked pixels (if that count is not 0 or the std is 0, the map's outputs are
    meaningless and must be discarded); above (nsim, nnu) int64 or None: the unmasked pixels with
    rescaled value x ≥ ν_i; second: None or the maps themselves, with fields 3-5 [u_;θθ, u_;φφ,
    u_;θφ], and curvature (nsim, nnu) or None: ``ΔΩ/Δν Σ_bin κ|∇x|``, κ|∇x| = (2 x_;θ x_;φ x_;θφ −
    x_;θ² x_;φφ − x_;φ² x_;θθ)/|∇x|². local: None or disjoint patches ``(patch (n,), rotation
    (2, n), ltensor (nsim, npatch, nnu, 3), lqu (nsim, npatch, nnu, 2), lcounts (nsim, npatch, nnu),
    ldtensor (nsim, npatch, 6), labove (nsim, npatch, nnu), lcurvature (nsim, npatch, nnu))``: the
    patch of every unmasked pixel (each pixel in one), the (cos 2β, sin 2β) of its transport to the
    patch centre (:mod:`ensemble.patches`), and the outputs above per patch, with lqu the traceless
    part (a − b, −2c) of W1 rotated by −2β (in the transported frame); labove and lcurvature only
    with above and curvature. The global outputs are then the sums over the patches. Each optional
    output is compiled in only when given (numba prunes the branches on None); the loop over the
    maps is compiled in, so that a batch is one call.

    The bin of a pixel is guessed from its rescaled value x (its bin coordinate). On bins that
    tile an interval evenly (:func:`_evenly_tiled`), a pixel whose coordinate lies
    :data:`MARGIN` away from the edges and the centre of the bin is placed by it; any other
    pixel is checked against ν exactly as the bin reads (``-Δν/2 <= x - ν_i < Δν/2``), and one
    whose guess is wrong or that may lie in more than one bin (rounding at an edge, uneven or
    overlapping bins) walks the thresholds. The count of thresholds ν_i ≤ x comes from the same
    placement, or starts from the guess and walks.
    """
    half = 0.5 * dnu
    nnu = nu.size
    inv_step = (nnu - 1) / (nu[-1] - nu[0]) if nnu > 1 else 0.0
    start = nu[0] + half
    padded, below, ld = work  # padded[i + 1] = nu[i], -inf before the first, +inf after the last
    padded[0] = -np.inf
    for i in range(nnu):  # (element loops: an array assignment would compile numba's shape errors)
        padded[i + 1] = nu[i]
    padded[nnu + 1] = np.inf
    padded[nnu + 2] = np.inf
    # the per-pixel terms of a block, as rows of one array: LLVM then sees them at fixed distances
    # and the vectorised loop needs no run-time overlap checks between them (once per block, they
    # took 10% of the kernel with V0–V2 and patches; made here, so that LLVM knows their shape);
    # rows 12-13: the partial sums of the moments
    scratch = np.empty((14, BLOCK))
    places = np.empty((2, BLOCK), np.uint64)
    xs, ta, tb, tc, values, tk = scratch[0], scratch[1], scratch[2], scratch[3], scratch[4], scratch[5]
    d = scratch[6:12]  # D terms: partial sums per block position, or (local) the block's own terms
    guess = places[0]  # unsigned indices: no negative-index wraparound code
    side = places[1]  # 1 or 2: x lies in bin guess, below or above its centre; 0: check (uint64, as guess)
    tiled = _evenly_tiled(nu, dnu)
    last = nnu - 1.0
    dxx, dyy, dzz, dxy, dxz, dyz = d[0], d[1], d[2], d[3], d[4], d[5]
    npatch = below.shape[0]
    # per patch (one without local) and bin: the three W1 sums, the pixel count, the transported
    # traceless part (local) and Σ κ|∇u|, in rows of one 64-byte line (made here: a row length LLVM
    # knows); the last row of each patch takes pixels in no bin
    sums = np.empty((npatch, nnu + 1, 8))
    p, q, uq, nbelow = np.uint64(0), 0.0, 0.0, np.uint64(0)
    one, two, spare = np.uint64(1), np.uint64(2), np.uint64(nnu)
    if local is not None:
        patch_of, cos_2b, sin_2b = local[0], local[1][0], local[1][1]
    cos_phi, sin_phi = azimuth[0], azimuth[1]
    for sim in range(maps.shape[0]):
        u, u_theta, u_phi = maps[sim, 0], maps[sim, 1], maps[sim, 2]
        if second is not None:
            u11, u22, u12 = second[sim, 3], second[sim, 4], second[sim, 5]
        mean, std = masked_moments(u, runs, scratch[12], scratch[13])
        inv_std = 1.0 / std
        for t in range(npatch):  # zeroed element by element: each ndarray.fill compiles its own code
            for i in range(nnu + 1):
                below[t, i] = 0
                for c in range(8):
                    sums[t, i, c] = 0.0
            for c in range(6):
                ld[t, c] = 0.0
        for c in range(6):
            for j in range(BLOCK):
                d[c, j] = 0.0
        nbad = 0
        k = 0  # index of the block's first pixel among the unmasked ones
        for r in range(runs.shape[0]):
            ct, st = ring[r, 0], ring[r, 1]
            stop = runs[r, 1]
            for first in range(runs[r, 0], stop, BLOCK):
                m = min(BLOCK, stop - first)
                # unsigned offsets of the block's map pixels and unmasked pixels: no views of the
                # block (two atomic reference counts each) and no negative-index code (no vectors)
                at, kat = np.uint64(first), np.uint64(k)
                for j in range(m):
                    jm, jk = at + np.uint64(j), kat + np.uint64(j)
                    x = np.float64(u[jm])
                    gt = np.float64(u_theta[jm])
                    gp = np.float64(u_phi[jm])
                    nbad += not (abs(x) < BAD_LIMIT and abs(gt) < BAD_LIMIT and abs(gp) < BAD_LIMIT)
                    # D tensor: g = gt e_θ + gp e_φ, e_θ = (cosθ cosφ, cosθ sinφ, −sinθ),
                    # e_φ = (−sinφ, cosφ, 0)
                    c, s, w = cos_phi[jk], sin_phi[jk], weights[jk]
                    gx = gt * ct * c - gp * s
                    gy = gt * ct * s + gp * c
                    gz = -gt * st
                    wx, wy = w * gx, w * gy
                    if local is None:
                        dxx[j] += wx * gx
                        dyy[j] += wy * gy
                        dzz[j] += w * gz * gz
                        dxy[j] += wx * gy
                        dxz[j] += wx * gz
                        dyz[j] += wy * gz
                    else:  # this pixel's terms, added per patch below
                        dxx[j] = wx * gx
                        dyy[j] = wy * gy
                        dzz[j] = w * gz * gz
                        dxy[j] = wx * gy
                        dxz[j] = wx * gz
                        dyz[j] = wy * gz
                    # W1 terms, |∇u|^-1 (gp², gt², gt gp), and the bin coordinate
                    g2 = gt * gt + gp * gp
                    inv = 1.0 / math.sqrt(g2)
                    ta[j] = inv * gp * gp
                    tb[j] = inv * gt * gt
                    tc[j] = inv * gt * gp
                    x = (x - mean) * inv_std
                    if above is not None:
                        values[j] = x
                    if second is not None:
                        h11 = np.float64(u11[jm])
                        h22 = np.float64(u22[jm])
                        h12 = np.float64(u12[jm])
                        nbad += not (abs(h11) < BAD_LIMIT and abs(h22) < BAD_LIMIT and abs(h12) < BAD_LIMIT)
                        tk[j] = (2.0 * gt * gp * h12 - gt * gt * h22 - gp * gp * h11) * (inv * inv)
                    x = x if (g2 > 0.0 and abs(x) < FAR) else FAR
                    xs[j] = x
                    y = min(max((x - start) * inv_step, -1.0), float(nnu))  # bin coordinate
                    floor = math.floor(y)
                    guess[j] = min(max(floor + 1, 0), nnu)
                    f = abs(y - floor - 0.5)
                    sure = tiled & (y < last) & (f > MARGIN) & (f < 0.5 - MARGIN)
                    side[j] = (1 + (y - floor > 0.5)) if sure else 0
                for j in range(m):
                    x, i = xs[j], guess[j]
                    if local is not None:
                        jk = kat + np.uint64(j)
                        p = np.uint64(patch_of[jk])
                        re, im = ta[j] - tb[j], -2.0 * tc[j]  # e^{-2iβ} ((a − b) − 2ic)
                        c2, s2 = cos_2b[jk], sin_2b[jk]
                        q, uq = re * c2 + im * s2, im * c2 - re * s2
                    if side[j]:  # x lies in bin i, away from its edges and centre
                        row, rows = i, one
                        if above is not None:
                            nbelow = i + side[j] - one
                    elif x - padded[i] >= half and x - padded[i + one] < half and x - padded[i + two] < -half:
                        # the guess is right and x lies in bin i or in none (the spare last row)
                        row, rows = (i if x - padded[i + one] >= -half else spare), one
                        if above is not None:  # ν_(i-1) < x < ν_(i+1): i or i + 1 thresholds are ≤ x
                            nbelow = (i + np.uint64(x >= padded[i + one]) if values[j] == x else
                                      np.uint64(_thresholds_below(values[j], nu, np.int64(i))))
                    else:  # the bins that hold x, from the first that can
                        row = np.uint64(_first_bin(x, nu, half, np.int64(i)))
                        rows = np.uint64(0)
                        while row + rows < spare and x - nu[row + rows] >= -half:
                            rows += one
                        if above is not None:
                            nbelow = np.uint64(_thresholds_below(values[j], nu, np.int64(i)))
                    for b in range(row, row + rows):
                        sums[p, b, 0] += ta[j]
                        sums[p, b, 1] += tb[j]
                        sums[p, b, 2] += tc[j]
                        sums[p, b, 3] += 1.0
                        if local is not None:  # the transported traceless part
                            sums[p, b, 4] += q
                            sums[p, b, 5] += uq
                        if curvature is not None:
                            sums[p, b, 6] += tk[j]
                    if above is not None:
                        below[p, nbelow] += 1
                if local is not None:  # D per patch: consecutive pixels mostly share one
                    _add_d(ld, patch_of[k:k + m], d, m)
                k += m
        norm = domega / (16.0 * np.pi * dnu) * inv_std
        knorm = domega / dnu * inv_std
        if local is not None:  # per patch; the global sums are the patches' sums
            ltensor, lqu, lcounts = local[2][sim], local[3][sim], local[4][sim]
            ldtensor, labove, lcurvature = local[5][sim], local[6][sim], local[7][sim]
            for t in range(npatch):
                for i in range(nnu):
                    for c in range(3):
                        ltensor[t, i, c] = norm * sums[t, i, c]
                    lqu[t, i, 0] = norm * sums[t, i, 4]
                    lqu[t, i, 1] = norm * sums[t, i, 5]
                    lcounts[t, i] = int(sums[t, i, 3])
                for c in range(6):
                    ldtensor[t, c] = ld[t, c] * inv_std * inv_std
                if above is not None:
                    _above(below[t], labove[t])
                if curvature is not None:
                    for i in range(nnu):
                        lcurvature[t, i] = knorm * sums[t, i, 6]
            for t in range(1, npatch):
                for i in range(nnu + 1):
                    for c in (0, 1, 2, 3, 6):
                        sums[0, i, c] += sums[t, i, c]
                    below[0, i] += below[t, i]
        for i in range(nnu):
            for c in range(3):
                tensor[sim, i, c] = norm * sums[0, i, c]
            counts[sim, i] = int(sums[0, i, 3])
        for c in range(6):
            total = _total(d[c]) if local is None else _column_total(ld, c)
            dtensor[sim, c] = total * inv_std * inv_std
        if above is not None:
            _above(below[0], above[sim])
        if curvature is not None:
            for i in range(nnu):
                curvature[sim, i] = knorm * sums[0, i, 6]
        moments[sim, 0] = mean
        moments[sim, 1] = std
        moments[sim, 2] = nbad


def fused_batch_tensors(maps, runs, ring, azimuth, weights, nu, dnu, domega, functionals=0, patches=None):
    """:func:`fused_map_tensors` over a batch ``maps (nsim, nf, npix)`` = [u, u_;θ, u_;φ, …] per
    map (C-contiguous, so that every map is read as contiguous rows). functionals: 0, the
    tensors alone; 1, also the V0 sums; 2, also the V2 sums (nf = 6: [u, u_;θ, u_;φ, u_;θθ,
    u_;φφ, u_;θφ]). patches: None or a :class:`ensemble.patches.Layout`, whose groups of
    disjoint patches are each summed in one pass (the first pass gives the global sums too).
    Only the kernel variant asked for is compiled, and none for a batch of no maps (whose
    outputs are empty: a result table's template loads no kernel).

    Returns tensor (nsim, nnu, 3), counts (nsim, nnu), dtensor (nsim, 6), moments
    (nsim, 3) = [mean, std, number of invalid pixels], above (nsim, nnu) int64 and curvature
    (nsim, nnu) (see :func:`fused_map_tensors`; zero where not asked for), and None or, per
    patch, ``(tensor (nsim, npatch, nnu, 3), qu (nsim, npatch, nnu, 2), counts, dtensor (nsim,
    npatch, 6), above, curvature)``.
    """
    nsim, nnu = maps.shape[0], nu.size
    outputs = (np.empty((nsim, nnu, 3)), np.empty((nsim, nnu), dtype=np.int64), np.empty((nsim, 6)),
               np.empty((nsim, 3)), np.zeros((nsim, nnu), dtype=np.int64), np.zeros((nsim, nnu)))
    tensor, counts, dtensor, moments, above, curvature = outputs
    targets = (tensor, counts, dtensor, moments, above if functionals >= 1 else None,
               maps if functionals >= 2 else None, curvature if functionals >= 2 else None)
    args = (maps, runs, ring, azimuth, weights, nu, dnu, domega)
    shapes = ((nnu, 3, np.float64), (nnu, 2, np.float64), (nnu, np.int64), (6, np.float64), (nnu, np.int64),
              (nnu, np.float64))
    local = None if patches is None else tuple(np.zeros((nsim, patches.size, *shape[:-1]), shape[-1])
                                                for shape in shapes)
    if nsim == 0:
        return *outputs, local
    if patches is None:
        fused_map_tensors(workspace(nnu), *args, *targets, None)
        return *outputs, None
    for g, (patch_of, rotation, members) in enumerate(patches.groups):
        part = tuple(np.zeros((nsim, members.size + 1, *o.shape[2:]), o.dtype) for o in local)  # + the pixels of none
        if g > 0:  # the global sums of the first group stand
            targets = tuple(o if o is None or o is maps else np.empty_like(o) for o in targets)
        fused_map_tensors(workspace(nnu, members.size + 1), *args, *targets, (patch_of, rotation, *part))
        for o, p in zip(local, part):
            o[:, members] = p[:, :members.size]
    return *outputs, local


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
