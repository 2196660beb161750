"""The E-mode preparation of METHOD.md §1, identical for the data and every simulation.

Q, U (full sky, RING, μK) → spin-2 analysis to E_lm (``lmax`` of the target, niter Jacobi
iterations) → E_lm · f_l with ``f_l = b_out,l / (b_in,l · p_in,l)`` → E, ∂θE, ∂φE/sinθ at
``nside_out`` in one synthesis.

Choices (recorded by :meth:`PreparationConfig.attrs`):

* ``b_in``: the polarization beam of the input (the file's ``POL_BEAM`` column, or a Gaussian);
  ``p_in``: the *polarization* pixel window of ``nside_in`` (``pixel_window(pol=True)[1]``);
  the input beam is taken to exclude the pixel window (``pixwin_in=False`` if it includes it).
* ``b_out``: a Gaussian of ``fwhm_out_arcmin`` in its spin-2 form
  exp(−[l(l+1) − 4]σ²/2) (``beam_out_spin=2``), which is what ``healpy.smoothing(pol=True)``
  applies to E and what :func:`ensemble.spectra.lcdm_e_generator` uses for SI simulations; the
  scalar form (``beam_out_spin=0``) differs by exp(2σ²) − 1 = 1.1e-4 at 1°.
* ``lmax = 3·nside_out − 1``; E_l, B_l for l < 2 are zero (f_0 = f_1 = 0).
* The output pixel window is not applied (the E map is sampled at the pixel centres).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from . import sphere
from .beams import gaussian_beam
from .validation import check_finite, check_nside

__all__ = ["PreparationConfig", "e_transfer", "analyse_e", "prepare_alm", "prepare_e"]


@dataclass(frozen=True)
class PreparationConfig:
    """Every parameter of the preparation; :meth:`attrs` is recorded with the prepared maps."""

    nside_out: int = 128
    fwhm_out_arcmin: float = 60.0
    lmax: int | None = None
    niter: int = 3
    pixwin_in: bool = True
    beam_out_spin: int = 2
    nthreads: int = 1

    def __post_init__(self):
        check_nside(sphere.nside_to_npix(self.nside_out), "nside_out")
        if self.beam_out_spin not in (0, 2):
            raise ValueError(f"beam_out_spin must be 0 or 2, got {self.beam_out_spin!r}")
        if self.lmax is not None and self.lmax < 2:
            raise ValueError(f"lmax must be ≥ 2, got {self.lmax}")

    @property
    def ell_max(self) -> int:
        return int(self.lmax) if self.lmax is not None else 3 * self.nside_out - 1

    def attrs(self) -> dict:
        """Recorded attributes: ``nside``, ``lmax``, ``fwhm_arcmin`` (the store's keys) and the rest."""
        d = asdict(self)
        d.pop("nthreads")
        return {"nside": self.nside_out, "lmax": self.ell_max, "fwhm_arcmin": self.fwhm_out_arcmin,
                "field": "E", "preparation": "spin-2 map2alm, E_lm*b_out/(b_in*p_in), synthesis with derivatives",
                **{f"prep_{k}": v for k, v in d.items() if k not in ("nside_out", "fwhm_out_arcmin", "lmax")}}

    def prepare(self, q, u, beam_in, nside_in: int | None = None) -> np.ndarray:
        """:func:`prepare_e` with this configuration."""
        return prepare_e(q, u, beam_in=beam_in, nside_in=nside_in, config=self)


def e_transfer(beam_in: np.ndarray, nside_in: int, config: PreparationConfig) -> np.ndarray:
    """``f_l = b_out / (b_in · p_in)`` for 0 ≤ l ≤ lmax, zero for l < 2 ``(lmax+1,)``."""
    lmax = config.ell_max
    beam_in = np.asarray(beam_in, dtype=np.float64)
    if beam_in.ndim != 1 or beam_in.size < lmax + 1:
        raise ValueError(f"beam_in: need b_l for 0 ≤ l ≤ {lmax}, got shape {beam_in.shape}")
    den = beam_in[: lmax + 1].copy()
    if config.pixwin_in:
        from .pixwin import pixel_window

        den *= pixel_window(nside_in, lmax, pol=True)[1]
    if np.any(den[2:] <= 0) or not np.all(np.isfinite(den[2:])):
        bad = int(np.flatnonzero((den[2:] <= 0) | ~np.isfinite(den[2:]))[0]) + 2
        raise ValueError(f"beam_in × pixel window is not positive at l = {bad}: cannot deconvolve up to lmax {lmax}")
    out = np.zeros(lmax + 1)
    out[2:] = gaussian_beam(config.fwhm_out_arcmin, lmax, spin=config.beam_out_spin)[2:] / den[2:]
    return out


def analyse_e(q: np.ndarray, u: np.ndarray, lmax: int, niter: int = 3, nthreads: int = 1) -> np.ndarray:
    """E_lm ``(nalm,)`` of full-sky RING Q, U ``(npix,)`` (spin-2 analysis, ``niter`` iterations)."""
    q = np.asarray(q)
    u = np.asarray(u)
    if q.shape != u.shape or q.ndim != 1:
        raise ValueError(f"Q and U must be 1-D maps of one size, got shapes {q.shape} and {u.shape}")
    check_nside(q.size, "Q/U maps")
    qu = _stacked(q, u)
    check_finite(qu, "Q/U maps", axes={"map": ["Q", "U"], "pixel": np.arange(q.size)})
    return sphere.map2alm(qu, lmax, spin=2, niter=niter, nthreads=nthreads)[0]


def _stacked(q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``(2, npix)`` float64 Q, U: a view when u follows q in memory (as the readers return
    them), else a copy. At Nside 2048 this saves 800 MB per map."""
    if q.dtype == u.dtype == np.float64 and q.flags.c_contiguous and u.flags.c_contiguous:
        if u.__array_interface__["data"][0] == q.__array_interface__["data"][0] + q.nbytes:
            return np.lib.stride_tricks.as_strided(q, shape=(2, q.size), strides=(q.nbytes, q.itemsize),
                                                   writeable=False)
    return np.stack([q, u]).astype(np.float64, copy=False)


def prepare_alm(e_alm: np.ndarray, transfer: np.ndarray, nside_out: int, nthreads: int = 1) -> np.ndarray:
    """E, ∂θE, ∂φE/sinθ ``(3, npix_out)`` float64 of ``e_alm · transfer`` (alms truncated to the
    transfer's lmax)."""
    lmax = transfer.size - 1
    e_alm = np.asarray(e_alm, dtype=np.complex128)
    lin = sphere.alm_lmax(e_alm.size)
    if lin < lmax:
        raise ValueError(f"E_lm has lmax {lin} < the preparation lmax {lmax}")
    if lin > lmax:
        e_alm = e_alm[sphere.alm_ls(lin) <= lmax]  # m-major order: keeps m ≤ l ≤ lmax in order
    return sphere.synthesis_with_derivatives(sphere.almxfl(e_alm, transfer), nside_out, nthreads=nthreads)


def prepare_e(q, u, *, beam_in, nside_in: int | None = None, config: PreparationConfig | None = None,
              **overrides) -> np.ndarray:
    """The prepared E map ``(3, npix_out)`` float64 [E, ∂θE, ∂φE/sinθ] (units of Q/U; derivatives
    per radian) from full-sky RING Q, U ``(npix_in,)``.

    beam_in: input polarization b_l ``(≥ lmax+1,)``; nside_in: checked against the maps (default:
    from their size); config: a :class:`PreparationConfig`, or its fields as keyword ``overrides``
    (``nside_out=128, fwhm_out_arcmin=60, lmax=3·nside_out−1, niter=3, pixwin_in=True,
    beam_out_spin=2, nthreads=1``).
    """
    config = PreparationConfig(**{**(asdict(config) if config else {}), **overrides})
    npix = np.asarray(q).shape[-1]
    nside_maps = check_nside(npix, "Q map")
    if nside_in is not None and int(nside_in) != nside_maps:
        raise ValueError(f"nside_in = {nside_in} but the Q/U maps have Nside {nside_maps} ({npix} pixels)")
    alm = analyse_e(q, u, config.ell_max, niter=config.niter, nthreads=config.nthreads)
    return prepare_alm(alm, e_transfer(beam_in, nside_maps, config), config.nside_out, nthreads=config.nthreads)
