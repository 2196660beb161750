"""The preparation of METHOD.md §1, identical for the data and every simulation, for T, E or B.

T from I (spin-0 analysis), E or B from Q, U (spin-2 analysis), at ``lmax`` of the target with
niter Jacobi iterations → a_lm · f_l with ``f_l = b_out,l / (b_in,l · p_in,l)`` → the map and
its derivatives at ``nside_out`` in one synthesis (:data:`~ensemble.conventions.FIELDS`, or
:data:`~ensemble.conventions.ALL_FIELDS` with ``second_derivatives``).

Choices (recorded by :meth:`PreparationConfig.attrs`):

* ``b_in``: the input beam of the field (T: the file's ``INT_BEAM`` column; E, B: its
  ``POL_BEAM``; or a Gaussian); ``p_in``: the pixel window of ``nside_in`` of the field (the
  temperature or the *polarization* window, ``pixel_window(pol=True)[0 or 1]``); the input beam
  is taken to exclude the pixel window (``pixwin_in=False`` if it includes it).
* ``b_out``: a Gaussian of ``fwhm_out_arcmin``; for E and B in its spin-2 form
  exp(−[l(l+1) − 4]σ²/2) (``beam_out_spin=2``), which is what ``healpy.smoothing(pol=True)``
  applies to E and what :func:`ensemble.spectra.lcdm_e_generator` uses for SI simulations; the
  scalar form (``beam_out_spin=0``) differs by exp(2σ²) − 1 = 1.1e-4 at 1°. T always takes
  the scalar form (as healpy smooths T).
* ``lmax = 3·nside_out − 1``; a_l for l < 2 are zero (f_0 = f_1 = 0), T included (no monopole
  or dipole).
* The output pixel window is not applied (the map is sampled at the pixel centres).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from . import sphere
from .beams import gaussian_beam
from .conventions import ALL_FIELDS, FIELDS, SKY_FIELDS
from .validation import check_finite, check_nside

__all__ = ["PreparationConfig", "transfer", "e_transfer", "check_lmax", "analyse_spin", "field_spin", "field_alm",
           "analyse", "analyse_e", "prepare_alm", "prepare_map", "prepare_e"]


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
    field: str = "E"
    second_derivatives: bool = False

    def __post_init__(self):
        check_nside(sphere.nside_to_npix(self.nside_out), "nside_out")
        if self.field not in SKY_FIELDS:
            raise ValueError(f"field must be one of {SKY_FIELDS}, got {self.field!r}")
        if self.beam_out_spin not in (0, 2):
            raise ValueError(f"beam_out_spin must be 0 or 2, got {self.beam_out_spin!r}")
        if self.lmax is not None and self.lmax < 2:
            raise ValueError(f"lmax must be ≥ 2, got {self.lmax}")

    @property
    def ell_max(self) -> int:
        return int(self.lmax) if self.lmax is not None else 3 * self.nside_out - 1

    @property
    def spin(self) -> int:
        """The spin of the analysis of :attr:`field` (:func:`field_spin`)."""
        return field_spin(self.field)

    @property
    def fields(self) -> tuple[str, ...]:
        """The map fields of the prepared maps."""
        return ALL_FIELDS if self.second_derivatives else FIELDS

    def attrs(self) -> dict:
        """Recorded attributes: ``nside``, ``lmax``, ``fwhm_arcmin`` (the store's keys), ``field``
        (T, E or B), ``fields`` (of the maps) and the rest."""
        d = asdict(self)
        d.pop("nthreads")
        return {"nside": self.nside_out, "lmax": self.ell_max, "fwhm_arcmin": self.fwhm_out_arcmin,
                "field": self.field, "fields": list(self.fields),
                "preparation": f"spin-{self.spin} map2alm, {self.field}_lm*b_out/(b_in*p_in), synthesis with derivatives",
                **{f"prep_{k}": v for k, v in d.items()
                   if k not in ("nside_out", "fwhm_out_arcmin", "lmax", "field", "second_derivatives")}}

    def prepare(self, q, u, beam_in, nside_in: int | None = None, i=None) -> np.ndarray:
        """:func:`prepare_map` with this configuration."""
        return prepare_map(i, q, u, beam_in=beam_in, nside_in=nside_in, config=self)


def transfer(beam_in: np.ndarray, nside_in: int, config: PreparationConfig, where: str = "beam_in") -> np.ndarray:
    """``f_l = b_out / (b_in · p_in)`` of ``config.field`` for 0 ≤ l ≤ lmax, zero for l < 2
    ``(lmax+1,)``; errors name the beam as ``where``."""
    lmax = config.ell_max
    check_lmax(lmax, nside_in, f"Nside-{nside_in} maps")
    beam_in = np.asarray(beam_in, dtype=np.float64)
    if beam_in.ndim != 1 or beam_in.size < lmax + 1:
        raise ValueError(f"{where}: need b_l for 0 ≤ l ≤ {lmax}, got shape {beam_in.shape}")
    den = beam_in[: lmax + 1].copy()
    temperature = config.field == "T"
    if config.pixwin_in:
        from .pixwin import pixel_window

        den *= pixel_window(nside_in, lmax, pol=True)[0 if temperature else 1]
    if np.any(den[2:] <= 0) or not np.all(np.isfinite(den[2:])):
        bad = int(np.flatnonzero((den[2:] <= 0) | ~np.isfinite(den[2:]))[0]) + 2
        raise ValueError(f"{where}: b_l × pixel window is not positive at l = {bad}: cannot deconvolve up to "
                         f"lmax {lmax}")
    out = np.zeros(lmax + 1)
    out[2:] = gaussian_beam(config.fwhm_out_arcmin, lmax, spin=0 if temperature else config.beam_out_spin)[2:] / den[2:]
    return out


def e_transfer(beam_in: np.ndarray, nside_in: int, config: PreparationConfig) -> np.ndarray:
    """:func:`transfer` of E (whatever ``config.field``)."""
    return transfer(beam_in, nside_in, replace(config, field="E"))


def check_lmax(lmax: int, nside_in: int, where: str) -> None:
    """ValueError naming ``where`` if ``lmax`` exceeds what Nside-``nside_in`` maps hold, 3·Nside − 1."""
    if lmax > 3 * nside_in - 1:
        raise ValueError(f"{where}: Nside {nside_in} holds l ≤ {3 * nside_in - 1}, but the preparation needs lmax "
                         f"{lmax} (lower nside_out or lmax, or use maps of a higher Nside)")


def analyse_spin(i, q, u, spin: int, lmax: int, niter: int = 3, nthreads: int = 1, where: str = "maps") -> np.ndarray:
    """The a_lm of full-sky RING maps ``(npix,)`` up to ``lmax`` (≤ 3·Nside − 1), ``niter``
    iterations: spin 0, T_lm ``(nalm,)`` from I; spin 2, [E_lm, B_lm] ``(2, nalm)`` from Q, U.
    The maps the spin does not use may be None; errors name them as ``where``."""
    if spin == 0:
        if i is None:
            raise ValueError("T needs the I map; read it with the source (intensity=True)")
        i = np.asarray(i, dtype=np.float64)
        if i.ndim != 1:
            raise ValueError(f"I must be a 1-D map, got shape {i.shape}")
        check_lmax(lmax, check_nside(i.size, "I map"), f"I of {where}")
        check_finite(i[None], "I map", axes={"map": ["I"], "pixel": range(i.size)})
        return sphere.map2alm(i, lmax, niter=niter, nthreads=nthreads)
    if q is None or u is None:
        raise ValueError("E and B need the Q and U maps")
    q = np.asarray(q)
    u = np.asarray(u)
    if q.shape != u.shape or q.ndim != 1:
        raise ValueError(f"Q and U must be 1-D maps of one size, got shapes {q.shape} and {u.shape}")
    check_lmax(lmax, check_nside(q.size, "Q/U maps"), f"Q/U of {where}")
    qu = _stacked(q, u)
    check_finite(qu, "Q/U maps", axes={"map": ["Q", "U"], "pixel": range(q.size)})  # labels made only on error
    return sphere.map2alm(qu, lmax, spin=2, niter=niter, nthreads=nthreads)


def field_spin(field: str) -> int:
    """The spin of the analysis that gives ``field``: 0 for T (from I), 2 for E and B (from Q, U)."""
    return 0 if field == "T" else 2


def field_alm(alms: np.ndarray, field: str) -> np.ndarray:
    """The a_lm of ``field`` (T, E or B) in the :func:`analyse_spin` of its spin."""
    return alms if field == "T" else alms[0 if field == "E" else 1]


def analyse(i, q, u, field: str, lmax: int, niter: int = 3, nthreads: int = 1) -> np.ndarray:
    """a_lm ``(nalm,)`` of ``field`` from full-sky RING maps ``(npix,)``: T from I (spin 0), E or
    B from Q, U (spin 2); ``niter`` iterations. The maps a field does not use may be None."""
    return field_alm(analyse_spin(i, q, u, field_spin(field), lmax, niter, nthreads), field)


def analyse_e(q: np.ndarray, u: np.ndarray, lmax: int, niter: int = 3, nthreads: int = 1) -> np.ndarray:
    """E_lm ``(nalm,)`` of full-sky RING Q, U ``(npix,)`` (:func:`analyse` of E)."""
    return analyse(None, q, u, "E", lmax, niter, nthreads)


def _stacked(q: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``(2, npix)`` float64 Q, U: a view when u follows q in memory (as the readers return
    them), else a copy. At Nside 2048 this saves 800 MB per map."""
    if q.dtype == u.dtype == np.float64 and q.flags.c_contiguous and u.flags.c_contiguous:
        if u.__array_interface__["data"][0] == q.__array_interface__["data"][0] + q.nbytes:
            return np.lib.stride_tricks.as_strided(q, shape=(2, q.size), strides=(q.nbytes, q.itemsize),
                                                   writeable=False)
    return np.stack([q, u]).astype(np.float64, copy=False)


def prepare_alm(alm: np.ndarray, transfer: np.ndarray, nside_out: int, nthreads: int = 1,
                second_derivatives: bool = False) -> np.ndarray:
    """The map and its derivatives ``(nf, npix_out)`` float64 (:func:`ensemble.sphere.
    synthesis_with_derivatives`: nf = 3, or 6 with ``second_derivatives``) of ``alm · transfer``
    (alms truncated to the transfer's lmax)."""
    lmax = transfer.size - 1
    alm = np.asarray(alm, dtype=np.complex128)
    lin = sphere.alm_lmax(alm.size)
    if lin < lmax:
        raise ValueError(f"the alms have lmax {lin} < the preparation lmax {lmax}")
    if lin > lmax:
        alm = alm[sphere.alm_ls(lin) <= lmax]  # m-major order: keeps m ≤ l ≤ lmax in order
    return sphere.synthesis_with_derivatives(sphere.almxfl(alm, transfer), nside_out, nthreads=nthreads,
                                             second=second_derivatives)


def prepare_map(i, q, u, *, beam_in, nside_in: int | None = None, config: PreparationConfig | None = None,
                **overrides) -> np.ndarray:
    """The prepared map ``(nf, npix_out)`` float64 of ``config.field`` [u, ∂θu, ∂φu/sinθ, and with
    ``second_derivatives`` u_;θθ, u_;φφ, u_;θφ] (units of the maps; derivatives per radian) from
    full-sky RING I (T) or Q, U (E, B) ``(npix_in,)`` (the maps the field does not use may be None).

    beam_in: the input b_l of the field ``(≥ lmax+1,)``; nside_in: checked against the maps
    (default: from their size); config: a :class:`PreparationConfig`, or its fields as keyword
    ``overrides`` (``nside_out=128, fwhm_out_arcmin=60, lmax=3·nside_out−1, niter=3,
    pixwin_in=True, beam_out_spin=2, nthreads=1, field="E", second_derivatives=False``).
    """
    config = PreparationConfig(**{**(asdict(config) if config else {}), **overrides})
    used, name = (i, "I map") if config.field == "T" else (q, "Q map")
    if used is None:
        raise ValueError(f"{config.field} needs the {name}; read it with the source"
                         + (" (intensity=True)" if config.field == "T" else ""))
    npix = np.asarray(used).shape[-1]
    nside_maps = check_nside(npix, name)
    if nside_in is not None and int(nside_in) != nside_maps:
        raise ValueError(f"nside_in = {nside_in} but the maps have Nside {nside_maps} ({npix} pixels)")
    alm = analyse(i, q, u, config.field, config.ell_max, niter=config.niter, nthreads=config.nthreads)
    return prepare_alm(alm, transfer(beam_in, nside_maps, config), config.nside_out, nthreads=config.nthreads,
                       second_derivatives=config.second_derivatives)


def prepare_e(q, u, *, beam_in, nside_in: int | None = None, config: PreparationConfig | None = None,
              **overrides) -> np.ndarray:
    """:func:`prepare_map` of E from Q, U (whatever ``config.field``)."""
    return prepare_map(None, q, u, beam_in=beam_in, nside_in=nside_in, config=config, **{**overrides, "field": "E"})
