"""HEALPix geometry and spherical-harmonic transforms (ducc0), RING ordering throughout
(:func:`nest_to_ring` and :func:`ring_to_nest` convert from and to NESTED).

Conventions: θ is colatitude, φ longitude; alms are healpy-ordered (m-major, ``m ≤ l``),
complex128 (complex64 in single-precision transforms), ``lmax == mmax``. Derivatives follow
``healpy.alm2map_der1``: ``u_;θ = ∂u/∂θ`` and ``u_;φ = (1/sinθ) ∂u/∂φ``; second derivatives
are the covariant ones in the orthonormal (e_θ, e_φ) frame: ``u_;θθ = ∂θ²u``,
``u_;φφ = ∂φ²u/sin²θ + cotθ ∂θu``, ``u_;θφ = (∂θ∂φu − cotθ ∂φu)/sinθ``.
"""

from __future__ import annotations

from functools import lru_cache

import ducc0
import numpy as np

__all__ = [
    "nside_to_npix",
    "npix_to_nside",
    "ring_info",
    "alm_size",
    "alm_ls",
    "almxfl",
    "synthesis",
    "synthesis_with_derivatives",
    "PRECISIONS",
    "second_derivatives",
    "map2alm",
    "rotate_alm",
    "pixel_vectors",
    "local_frames",
    "nest_to_ring",
    "ring_to_nest",
    "downgrade_mask",
]


def nside_to_npix(nside: int) -> int:
    """Number of pixels of a HEALPix map of resolution ``nside``."""
    return 12 * int(nside) ** 2


def npix_to_nside(npix: int) -> int:
    """Inverse of :func:`nside_to_npix`; ValueError if ``npix`` is not 12·Nside²."""
    nside = int(round(np.sqrt(npix / 12)))
    if 12 * nside * nside != npix or nside < 1 or nside & (nside - 1):
        raise ValueError(f"{npix} pixels is not a HEALPix map (12*Nside^2 with Nside a power of 2)")
    return nside


@lru_cache(maxsize=16)
def ring_info(nside: int) -> dict[str, np.ndarray]:
    """ducc0 ring geometry (theta, phi0, nphi, ringstart) of the RING-ordered grid."""
    return ducc0.healpix.Healpix_Base(int(nside), "RING").sht_info()


def alm_size(lmax: int) -> int:
    """Number of complex coefficients for ``lmax == mmax``."""
    return (lmax + 1) * (lmax + 2) // 2


@lru_cache(maxsize=16)
def alm_ls(lmax: int) -> np.ndarray:
    """The multipole l of every alm index (healpy order), int64, shape (alm_size,)."""
    return np.concatenate([np.arange(m, lmax + 1) for m in range(lmax + 1)])


def almxfl(alm: np.ndarray, fl: np.ndarray) -> np.ndarray:
    """Multiply alms ``(..., nalm)`` by a transfer function ``fl[l]`` (a new array)."""
    lmax = alm_lmax(alm.shape[-1])
    return alm * np.asarray(fl)[alm_ls(lmax)]


def alm_lmax(nalm: int) -> int:
    """lmax of an alm array of length ``nalm`` (``lmax == mmax``)."""
    lmax = int((np.sqrt(8 * nalm + 1) - 3) / 2)
    if alm_size(lmax) != nalm:
        raise ValueError(f"{nalm} coefficients is not a triangular alm array")
    return lmax


def _as_batch(alm: np.ndarray) -> tuple[np.ndarray, bool]:
    alm = np.asarray(alm)
    return (alm[None], True) if alm.ndim == 1 else (alm, False)


def synthesis(alm: np.ndarray, nside: int, spin: int = 0, nthreads: int = 1) -> np.ndarray:
    """Maps from alms: spin 0 ``(nalm,) -> (npix,)``; spin 2 ``(2, nalm) [E, B] -> (2, npix) [Q, U]``."""
    alm = np.asarray(alm, dtype=np.complex128)
    lmax = alm_lmax(alm.shape[-1])
    batch = alm.reshape(1, -1) if spin == 0 else alm
    out = ducc0.sht.synthesis(alm=batch, lmax=lmax, spin=spin, nthreads=nthreads, **ring_info(nside))
    return out[0] if spin == 0 else out


@lru_cache(maxsize=8)
def _derivative_coefficients(lmax: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For alms padded to lmax + 1: the recurrence sinθ ∂θY_lm = l A_{l+1,m} Y_{l+1,m} −
    (l+1) A_{lm} Y_{l−1,m}, A_lm = √((l² − m²)/((2l−1)(2l+1))), as coefficients of a_{l−1,m}
    and a_{l+1,m}; the positions of the lmax alms in the padded layout; and i·m."""
    top = lmax + 1
    ls = alm_ls(top).astype(np.float64)
    ms = np.concatenate([np.full(top + 1 - m, m) for m in range(top + 1)]).astype(np.float64)

    def a_coef(l):
        with np.errstate(invalid="ignore", divide="ignore"):
            value = np.sqrt(np.maximum(l * l - ms * ms, 0.0) / ((2 * l - 1) * (2 * l + 1)))
        return np.where(l > ms, value, 0.0)

    from_lower = (ls - 1) * a_coef(ls)
    from_upper = -(ls + 2) * a_coef(ls + 1)
    from_upper[ls == top] = 0.0
    return from_lower, from_upper, np.flatnonzero(ls <= lmax), 1j * ms


@lru_cache(maxsize=8)
def _inverse_sin_theta(nside: int) -> np.ndarray:
    info = ring_info(nside)
    return np.repeat(1.0 / np.sin(info["theta"]), info["nphi"].astype(np.int64))


@lru_cache(maxsize=8)
def _second_derivative_coefficients(lmax: int) -> tuple[np.ndarray, np.ndarray]:
    """−l(l+1) (the Laplacian) and −√((l−1)l(l+1)(l+2)) (ð², as the E alms of a spin-2
    synthesis whose Q, U are u_;θθ − u_;φφ and 2u_;θφ) for every alm index."""
    ls = alm_ls(lmax).astype(np.float64)
    return -ls * (ls + 1), -np.sqrt(np.maximum((ls - 1) * ls * (ls + 1) * (ls + 2), 0.0))


PRECISIONS = {"double": np.complex128, "single": np.complex64}
"""The alm dtype of each transform precision; its maps are of the matching float (64 or 32)."""


def second_derivatives(alm: np.ndarray, nside: int, out: np.ndarray, nthreads: int = 1) -> None:
    """Write ``u_;θθ, u_;φφ, u_;θφ`` (per radian²) of scalar alms ``(nalm,)`` into ``out (3,
    npix)``: one scalar synthesis of the Laplacian and one spin-2 synthesis of ð²u =
    (u_;θθ − u_;φφ) + 2i u_;θφ, both at the alms' lmax and in their precision: complex128 with
    zero B alms, complex64 in ducc0's GRAD_ONLY mode (E alms only; 1.2x faster, but at Nside
    256 not the same bits as zero B alms)."""
    lmax = alm_lmax(alm.size)
    laplacian, eth2 = _second_derivative_coefficients(lmax)
    geom = ring_info(nside)
    lap = ducc0.sht.synthesis(alm=np.multiply(alm, laplacian, dtype=alm.dtype)[None], lmax=lmax, spin=0,
                              nthreads=nthreads, **geom)[0]
    e = np.multiply(alm, eth2, dtype=alm.dtype)[None]
    double = alm.dtype == np.complex128  # zero B alms: the bits of earlier versions, which GRAD_ONLY may not keep
    qu = ducc0.sht.synthesis(alm=np.concatenate([e, np.zeros_like(e)]) if double else e, lmax=lmax, spin=2,
                             mode="STANDARD" if double else "GRAD_ONLY", nthreads=nthreads, **geom)
    out[0] = 0.5 * (lap + qu[0])
    out[1] = 0.5 * (lap - qu[0])
    out[2] = 0.5 * qu[1]


def _recurrence_derivatives(alm: np.ndarray, nside: int, out: np.ndarray, scratch: np.ndarray | None,
                            padded: np.ndarray, nthreads: int) -> None:
    """u, ∂θu, (1/sinθ)∂φu of complex128 alms ``(nalm,)`` into ``out (3, npix)``: one ducc0 call
    synthesises three scalar fields at lmax + 1, u, sinθ ∂θu (alms from the recurrence) and ∂φu
    (alms i·m·a_lm), into ``out`` if float64 else into ``scratch (3, npix)`` float64; the last
    two are divided by sinθ on the way into ``out``. ``padded (3, 1, alm_size(lmax + 1))``
    complex128: scratch, zero where no alm of lmax is written."""
    lmax = alm_lmax(alm.size)
    from_lower, from_upper, positions, im = _derivative_coefficients(lmax)
    u, d_theta, d_phi = padded[:, 0]
    u[positions] = alm
    d_theta[0] = 0.0
    np.multiply(from_lower[1:], u[:-1], out=d_theta[1:])
    d_theta[:-1] += from_upper[:-1] * u[1:]
    np.multiply(im, u, out=d_phi)
    maps = out if scratch is None else scratch
    ducc0.sht.synthesis(alm=padded, lmax=lmax + 1, spin=0, nthreads=nthreads, map=maps[:, None], **ring_info(nside))
    if scratch is not None:
        out[0] = scratch[0]
    np.multiply(maps[1:], _inverse_sin_theta(nside), out=out[1:])


def _gradient_derivatives(alm: np.ndarray, nside: int, out: np.ndarray, scratch: np.ndarray | None,
                          nthreads: int) -> None:
    """u, ∂θu, (1/sinθ)∂φu of alms ``(nalm,)`` into ``out (3, npix)``: a scalar synthesis and
    ducc0's ``synthesis_deriv1`` (a spin-1 gradient synthesis) at lmax, into ``out`` if of the
    alms' precision, else into ``scratch (3, npix)`` of it and cast."""
    lmax = alm_lmax(alm.size)
    geom = ring_info(nside)
    maps = out if scratch is None else scratch
    ducc0.sht.synthesis(alm=alm[None], lmax=lmax, spin=0, nthreads=nthreads, map=maps[:1], **geom)
    ducc0.sht.synthesis_deriv1(alm=alm[None], lmax=lmax, nthreads=nthreads, map=maps[1:], **geom)
    if scratch is not None:
        out[...] = scratch


def synthesis_with_derivatives(
    alm: np.ndarray, nside: int, nthreads: int = 1, dtype=np.float64, second: bool = False,
    precision: str = "double",
) -> np.ndarray:
    """Field and first (and, if ``second``, second) derivatives from scalar alms.

    alm: ``(nalm,)`` or ``(nsim, nalm)``; returns ``(nf, npix)`` or ``(nsim, nf, npix)`` holding
    ``u, ∂u/∂θ, (1/sinθ) ∂u/∂φ`` (per radian; nf = 3) and, if ``second``, ``u_;θθ, u_;φφ,
    u_;θφ`` (nf = 6, :func:`second_derivatives`) in ``dtype``, written map by map (in place when
    ``dtype`` is the precision's float). precision (:data:`PRECISIONS`): ``"double"``:
    complex128 alms, three scalar transforms at lmax + 1 (:func:`_recurrence_derivatives`; the
    bits of earlier versions); ``"single"``: complex64 alms and float32 transforms, a scalar
    plus a spin-1 gradient transform at lmax (:func:`_gradient_derivatives`). Measured at Nside
    128, lmax 383, one thread, medians of one run (``benchmarks/bench_precision.py``): double
    19 ms per map, as fast as a scalar plus ``synthesis_deriv1`` at lmax in double (20 ms; the
    bare ducc0 calls 16.7 against 19.2 ms), which would also change the bits (by 6e-13
    relative); single 16.5 ms (1.16x), 1.29x with second derivatives.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: expected one of {list(PRECISIONS)}")
    alm, unbatched = _as_batch(np.asarray(alm, dtype=PRECISIONS[precision]))
    npix = nside_to_npix(nside)
    out = np.empty((alm.shape[0], 6 if second else 3, npix), dtype=dtype)
    real = np.finfo(alm.dtype).dtype
    scratch = None if out.dtype == real else np.empty((3, npix), dtype=real)
    padded = np.zeros((3, 1, alm_size(alm_lmax(alm.shape[-1]) + 1)), alm.dtype) if precision == "double" else None
    for i, a in enumerate(alm):
        if padded is not None:
            _recurrence_derivatives(a, nside, out[i, :3], scratch, padded, nthreads)
        else:
            _gradient_derivatives(a, nside, out[i, :3], scratch, nthreads)
        if second:
            second_derivatives(a, nside, out[i, 3:], nthreads=nthreads)
    return out[0] if unbatched else out


def map2alm(maps: np.ndarray, lmax: int, spin: int = 0, niter: int = 3, nthreads: int = 1) -> np.ndarray:
    """Alms of a full-sky RING map by quadrature plus ``niter`` Jacobi iterations (as healpy).

    spin 0: ``(npix,) -> (nalm,)``; spin 2: ``(2, npix) [Q, U] -> (2, nalm) [E, B]``.
    The adjoint synthesis and the iterations share one array of Legendre coefficients, and the
    iterations work on them: on rings with more than 2·lmax + 1 pixels
    the ring FFT round trip is exactly nphi times the identity, so only the polar rings are
    transformed again (at Nside 2048, lmax 383: 6x faster than full round trips, same result
    to 1e-15).
    """
    maps = np.asarray(maps, dtype=np.float64)
    maps2 = maps.reshape(1, -1) if spin == 0 else maps
    nside = npix_to_nside(maps2.shape[-1])
    geom = ring_info(nside)
    weight = 4 * np.pi / maps2.shape[-1]
    leg = ducc0.sht.map2leg(map=maps2, mmax=lmax, nthreads=nthreads,
                            **{k: v for k, v in geom.items() if k != "theta"})  # (100 MB at Nside 2048)
    b = ducc0.sht.leg2alm(leg=leg, lmax=lmax, spin=spin, theta=geom["theta"], nthreads=nthreads)  # (the adjoint)
    b *= weight
    alm = b.copy()
    nphi = geom["nphi"]
    fft = np.flatnonzero(nphi < 2 * lmax + 2)
    fft_geom = {"nphi": nphi[fft], "phi0": geom["phi0"][fft],
                "ringstart": np.concatenate([[0], np.cumsum(nphi[fft])[:-1]]).astype(np.uint64)}
    for _ in range(niter):  # in place, in the same buffer
        leg = ducc0.sht.alm2leg(alm=alm, lmax=lmax, spin=spin, theta=geom["theta"], nthreads=nthreads, leg=leg)
        if fft.size:
            rings = ducc0.sht.leg2map(leg=np.ascontiguousarray(leg[:, fft]), nthreads=nthreads, **fft_geom)
        leg *= nphi.astype(np.float64)[None, :, None]
        if fft.size:
            leg[:, fft] = ducc0.sht.map2leg(map=rings, mmax=lmax, nthreads=nthreads, **fft_geom)
        leg *= weight
        alm += b - ducc0.sht.leg2alm(leg=leg, lmax=lmax, spin=spin, theta=geom["theta"], nthreads=nthreads)
    return alm[0] if spin == 0 else alm


def rotate_alm(alm: np.ndarray, psi: float, theta: float, phi: float, nthreads: int = 1) -> np.ndarray:
    """Rotate scalar alms ``(nalm,)`` by the ZYZ Euler angles (radians); returns a new array."""
    alm = np.asarray(alm, dtype=np.complex128)
    return ducc0.sht.rotate_alm(alm=alm, lmax=alm_lmax(alm.size), psi=psi, theta=theta, phi=phi, nthreads=nthreads)


@lru_cache(maxsize=16)
def pixel_angles(nside: int) -> tuple[np.ndarray, np.ndarray]:
    """Colatitude θ and longitude φ (rad) of the RING pixel centres, each float64 ``(npix,)``."""
    base = ducc0.healpix.Healpix_Base(int(nside), "RING")
    ang = base.pix2ang(np.arange(nside_to_npix(nside)))
    return ang[:, 0], ang[:, 1]


def pixel_vectors(nside: int) -> np.ndarray:
    """Unit vectors of the pixel centres, float64 ``(npix, 3)``."""
    theta, phi = pixel_angles(nside)
    st = np.sin(theta)
    return np.stack([st * np.cos(phi), st * np.sin(phi), np.cos(theta)], axis=-1)


def local_frames(nside: int) -> tuple[np.ndarray, np.ndarray]:
    """Local unit vectors ``e_θ, e_φ`` at the pixel centres, each float64 ``(npix, 3)``."""
    theta, phi = pixel_angles(nside)
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    e_theta = np.stack([ct * cp, ct * sp, -st], axis=-1)
    e_phi = np.stack([-sp, cp, np.zeros_like(phi)], axis=-1)
    return e_theta, e_phi


def _reorder(maps: np.ndarray, scheme: str, convert: str, out: np.ndarray | None = None,
             scale: float = 1.0) -> np.ndarray:
    """Reorder ``(..., npix)`` maps (times ``scale``) into ``out``, converting pixel indices in
    blocks of 2^20 (bounded memory); ``convert`` is ducc0's ``nest2ring`` or ``ring2nest``."""
    maps = np.asarray(maps)
    npix = maps.shape[-1]
    base = ducc0.healpix.Healpix_Base(npix_to_nside(npix), scheme)
    out = np.empty_like(maps) if out is None else out
    step = 1 << 20
    for lo in range(0, npix, step):
        hi = min(lo + step, npix)
        block = maps[..., lo:hi] if scale == 1.0 else maps[..., lo:hi] * np.float64(scale)
        out[..., getattr(base, convert)(np.arange(lo, hi, dtype=np.int64))] = block
    return out


def nest_to_ring(maps: np.ndarray, out: np.ndarray | None = None, scale: float = 1.0) -> np.ndarray:
    """NESTED → RING reordering of ``(..., npix)`` maps, times ``scale``, into ``out`` (default:
    a new array of the input's dtype)."""
    return _reorder(maps, "NEST", "nest2ring", out, scale)


def ring_to_nest(maps: np.ndarray) -> np.ndarray:
    """RING → NESTED reordering of ``(..., npix)`` maps (a new array)."""
    return _reorder(maps, "RING", "ring2nest")


def downgrade_mask(values: np.ndarray, nside_out: int, ordering: str = "RING") -> np.ndarray:
    """Average a mask ``(npix_in,)`` (in ``ordering``, ``"RING"`` or ``"NESTED"``) over the
    children of each Nside_out pixel; returns RING float64 ``(npix_out,)`` (``healpy.ud_grade``
    with ``order_in`` = ordering)."""
    values = np.asarray(values, dtype=np.float64)
    nside_in = npix_to_nside(values.size)
    if nside_out > nside_in or nside_in % nside_out:
        raise ValueError(f"cannot downgrade a mask of Nside {nside_in} to {nside_out}")
    nest = values if ordering == "NESTED" else ring_to_nest(values)
    return nest_to_ring(nest.reshape(nside_to_npix(nside_out), -1).mean(axis=1))
