"""Angular power spectra of masked scalar maps (spin-0 MASTER) and the pixel signal-to-noise γ.

Conventions
-----------
- Maps are full-sky RING scalar maps (the E field), ``(npix,)`` or ``(nsim, npix)``; a
  DataArray may also carry the ``field`` dim of a map store, of which ``u`` is used.
- Weight ``w``: a float map in [0, 1]. :func:`apodize` smooths a binary mask by a Gaussian of
  FWHM 5° in harmonic space and clips to [0, 1] (the smoothed mask is not zero outside the cut;
  it equals the binary mask convolved with the beam).
- Sky fraction: :func:`sky_fractions` gives ``fsky_w = mean(w)`` and ``fsky_w2 = mean(w²)``.
  The recorded ``fsky`` is ``mean(w²)``, the normalisation of MASTER (⟨C̃_l⟩ ≈ mean(w²) C_l
  for a spectrum smooth on the mask's scale). For the 78% cut |b| > 12.7° at Nside 64 and 128
  apodized by 5°: mean(w) = 0.776 / 0.779 (smoothing preserves the mean), mean(w²) = 0.756 /
  0.758. (The 71% quoted for the Planck P78 mask is lower because that mask also has
  point-source holes, which a 5° smoothing spreads out.)
- Pseudo-spectrum C̃_l = Σ_m |a_lm|² / (2l + 1) of w·map (:func:`ensemble.sphere.map2alm`,
  ``niter`` Jacobi iterations).
- Coupling (:func:`coupling_matrix`): ⟨C̃_l1⟩ = Σ_l2 M_l1l2 C_l2 with
  M_l1l2 = (2l2 + 1)/(4π) Σ_l3 (2l3 + 1) W_l3 (l1 l2 l3; 0 0 0)², W_l the pseudo-spectrum of w.
  Exact needs W_l up to 2·lmax; W_l is measured up to 3·Nside − 1 and zero above, which for
  an apodized weight (W_l ∝ b_l² of the apodization) is below double precision.
- Estimator (:class:`Master`): K = M diag(b_l² p_l²); unbinned Ĉ = K⁻¹ C̃; binned
  Ĉ_b = (P K Q)⁻¹ P C̃ with the binning operator P_bl and the interpolation Q_lb of
  :class:`Bins` (Hivon et al. 2002). Bands starting at l = 2 leave the leakage from the
  monopole and dipole of the map into l ≥ 2 uncorrected; remove them first if present.
- Range of validity: the coupling is exact, but the HEALPix quadrature of :func:`pseudo_cl`
  (map2alm, niter 3) loses power near 3·Nside even on the full sky. Measured at Nside 64
  (toy spectrum × 1° beam × pixel window, 78% cut apodized by 5°, 100 sims, Δl = 8): the
  mean estimate is unbiased (|bias| < 1.4%, < 2.4σ of the mean) for 10 ≤ l < 138 ≈ 2.2·Nside,
  and low by 2–7% for 138 ≤ l ≤ 185.

Signal-to-noise γ = rms(CMB) / rms(noise) over the unmasked pixels, rms the standard
deviation (the mean over the unmasked pixels is removed). When only an observed sum and
half-mission maps exist, the noise is estimated by :func:`noise_from_halves`: (HM1 − HM2)/2
has no signal and, for independent halves with equal noise, the same noise variance as the
full-mission map (HM1 + HM2)/2; then rms(CMB)² = rms(sum)² − rms(noise)²
(:func:`signal_to_noise_of_sum`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import ducc0
import numpy as np

from . import sphere
from .beams import gaussian_beam
from .conventions import PIXEL_DIM, default_lmax
from .provenance import provenance_attrs
from .xarrays import xr

__all__ = [
    "apodize",
    "sky_fractions",
    "alm_spectrum",
    "pseudo_cl",
    "coupling_matrix",
    "Bins",
    "Master",
    "ensemble_spectra",
    "pixel_rms",
    "signal_to_noise",
    "signal_to_noise_of_sum",
    "noise_from_halves",
]


def apodize(mask: np.ndarray, fwhm_deg: float = 5.0, lmax: int | None = None, oversample: int = 2) -> np.ndarray:
    """Binary mask ``(npix,)`` smoothed by a Gaussian of FWHM ``fwhm_deg`` (degrees) in harmonic
    space up to ``lmax`` (default 3·Nside − 1), clipped to [0, 1]; float64 ``(npix,)``.

    The alms of the step are taken from the mask upgraded to ``oversample``·Nside, where the
    quadrature of a discontinuous map is more accurate (at Nside 64, 5°: the weight far from the
    edge is 1 to 1e-4 with ``oversample=2``, to 1e-3 with 1)."""
    import healpy  # mask preparation only: ud_grade

    mask = np.asarray(mask, dtype=np.float64)
    nside = sphere.npix_to_nside(mask.size)
    lmax = default_lmax(nside) if lmax is None else int(lmax)
    fine = healpy.ud_grade(mask, nside * int(oversample), order_in="RING", order_out="RING")
    alm = sphere.map2alm(fine, lmax, niter=3)
    smooth = sphere.synthesis(sphere.almxfl(alm, gaussian_beam(60.0 * fwhm_deg, lmax)), nside)
    return np.clip(smooth, 0.0, 1.0)


def sky_fractions(weight: np.ndarray) -> dict[str, float]:
    """``fsky_w = mean(w)`` and ``fsky_w2 = mean(w²)`` of a weight map ``(npix,)``."""
    w = np.asarray(weight, dtype=np.float64)
    return {"fsky_w": float(w.mean()), "fsky_w2": float(np.mean(w**2))}


def alm_spectrum(alm: np.ndarray) -> np.ndarray:
    """C_l = Σ_m |a_lm|² / (2l + 1) of alms ``(..., nalm)`` (healpy order) → ``(..., lmax+1)``."""
    alm = np.asarray(alm)
    lmax = sphere.alm_lmax(alm.shape[-1])
    ls = sphere.alm_ls(lmax)
    power = np.abs(alm) ** 2
    power[..., lmax + 1:] *= 2.0  # m > 0 stands for ±m
    flat = power.reshape(-1, power.shape[-1])
    out = np.stack([np.bincount(ls, weights=p, minlength=lmax + 1) for p in flat])
    return (out / (2.0 * np.arange(lmax + 1) + 1.0)).reshape(*alm.shape[:-1], lmax + 1)


def pseudo_cl(maps: np.ndarray, weight: np.ndarray | None = None, lmax: int | None = None,
              niter: int = 3, nthreads: int = 1) -> np.ndarray:
    """Pseudo-C̃_l of ``maps · weight``: maps ``(npix,)`` or ``(nsim, npix)``, weight ``(npix,)``
    (None: full sky) → ``(lmax+1,)`` or ``(nsim, lmax+1)`` in map units squared (per sr)."""
    maps = np.asarray(maps, dtype=np.float64)
    lmax = 3 * sphere.npix_to_nside(maps.shape[-1]) - 1 if lmax is None else int(lmax)
    w = 1.0 if weight is None else np.asarray(weight, dtype=np.float64)
    flat = maps.reshape(-1, maps.shape[-1])
    alm = np.stack([sphere.map2alm(m * w, lmax, niter=niter, nthreads=nthreads) for m in flat])
    return alm_spectrum(alm).reshape(*maps.shape[:-1], lmax + 1)


def coupling_matrix(mask_cl: np.ndarray, lmax: int, nthreads: int = 1) -> np.ndarray:
    """Spin-0 MASTER coupling M ``(lmax+1, lmax+1)``, rows l1 (pseudo), columns l2 (true), from
    the weight's pseudo-spectrum W_l (zero-padded or cut to 2·lmax)."""
    spec = np.zeros(2 * lmax + 1)
    w = np.asarray(mask_cl, dtype=np.float64)[: spec.size]
    spec[: w.size] = w
    out = np.empty((1, lmax + 1, lmax + 1))
    # ducc0 returns (1/4π) Σ_l3 (2l3+1) W_l3 (l1 l2 l3; 0 0 0)²: add the (2 l2 + 1)
    ducc0.misc.experimental.coupling_matrix_rect(spec[None, :], (0,), out, nthreads=nthreads)
    return out[0] * (2.0 * np.arange(lmax + 1) + 1.0)


@dataclass(frozen=True)
class Bins:
    """Bandpowers: band b holds ``lmin[b] ≤ l ≤ lmax[b]`` (inclusive). ``dl=False`` averages
    C_l flatly (P_bl = 1/n_b, Q_lb = 1); ``dl=True`` averages D_l = l(l+1)C_l/2π
    (P_bl = l(l+1)/(2π n_b), Q_lb = 2π/(l(l+1)))."""

    lmin: tuple[int, ...]
    lmax: tuple[int, ...]
    dl: bool = False

    def __post_init__(self):
        lo, hi = np.asarray(self.lmin), np.asarray(self.lmax)
        if lo.shape != hi.shape or lo.ndim != 1 or lo.size == 0:
            raise ValueError(f"bins: lmin and lmax must be equal-length non-empty lists, got {self.lmin}, {self.lmax}")
        if np.any(hi < lo) or np.any(lo[1:] <= hi[:-1]) or lo[0] < (2 if self.dl else 0):
            raise ValueError(f"bins: bands must be ordered, non-overlapping, lmin ≤ lmax (l ≥ 2 for D_l), "
                             f"got {list(zip(lo.tolist(), hi.tolist()))}")
        object.__setattr__(self, "lmin", tuple(int(v) for v in lo))
        object.__setattr__(self, "lmax", tuple(int(v) for v in hi))

    @classmethod
    def uniform(cls, lmin: int, lmax: int, delta: int, dl: bool = False) -> "Bins":
        """Bands of width ``delta`` from ``lmin``; the last band ends at or before ``lmax``."""
        starts = np.arange(lmin, lmax - delta + 2, delta)
        return cls(tuple(starts), tuple(starts + delta - 1), dl)

    @property
    def size(self) -> int:
        return len(self.lmin)

    def _shape(self, ell: np.ndarray) -> np.ndarray:
        return ell * (ell + 1.0) / (2 * np.pi) if self.dl else np.ones_like(ell)

    def p_matrix(self, lmax: int) -> np.ndarray:
        """Binning operator P ``(nband, lmax+1)``."""
        if self.lmax[-1] > lmax:
            raise ValueError(f"bins reach l = {self.lmax[-1]} beyond the spectrum's lmax {lmax}")
        ell = np.arange(lmax + 1, dtype=np.float64)
        p = np.zeros((self.size, lmax + 1))
        for b, (lo, hi) in enumerate(zip(self.lmin, self.lmax)):
            p[b, lo: hi + 1] = self._shape(ell[lo: hi + 1]) / (hi - lo + 1)
        return p

    def q_matrix(self, lmax: int) -> np.ndarray:
        """Interpolation Q ``(lmax+1, nband)``: the spectrum assumed inside each band."""
        ell = np.arange(lmax + 1, dtype=np.float64)
        q = np.zeros((lmax + 1, self.size))
        for b, (lo, hi) in enumerate(zip(self.lmin, self.lmax)):
            q[lo: hi + 1, b] = 1.0 / self._shape(ell[lo: hi + 1])
        return q

    def bin(self, cl: np.ndarray) -> np.ndarray:
        """Bandpowers P·C_l of a spectrum ``(..., lmax+1)`` → ``(..., nband)``."""
        cl = np.asarray(cl, dtype=np.float64)
        return cl @ self.p_matrix(cl.shape[-1] - 1).T

    def l_eff(self) -> np.ndarray:
        """P-weighted mean multipole of each band ``(nband,)``."""
        p = self.p_matrix(self.lmax[-1])
        return p @ np.arange(self.lmax[-1] + 1) / p.sum(axis=1)


class Master:
    """Spin-0 MASTER estimator for a fixed weight, lmax, binning and transfer function.

    weight: ``(npix,)`` float in [0, 1] (e.g. :func:`apodize`); lmax: default 3·Nside − 1;
    bins: :class:`Bins` or None (one value per l, 0 ≤ l ≤ lmax); bl, pl: beam and pixel window
    ``(≥ lmax+1,)``, default 1. Calling it on maps ``(npix,)`` / ``(nsim, npix)`` returns Ĉ
    ``(..., nout)`` (nout = lmax+1 or nband).
    """

    def __init__(self, weight: np.ndarray, lmax: int | None = None, bins: Bins | None = None,
                 bl: np.ndarray | None = None, pl: np.ndarray | None = None, niter: int = 3,
                 nthreads: int = 1):
        self.weight = np.asarray(weight, dtype=np.float64)
        self.nside = sphere.npix_to_nside(self.weight.size)
        self.lmax = default_lmax(self.nside) if lmax is None else int(lmax)
        self.bins, self.niter, self.nthreads = bins, int(niter), int(nthreads)
        n = self.lmax + 1
        ones = np.ones(n)
        self.transfer = (ones if bl is None else np.asarray(bl, float)[:n]) * (ones if pl is None else np.asarray(pl, float)[:n])
        if self.transfer.size < n:
            raise ValueError(f"beam / pixel window shorter than lmax + 1 = {n}")

    @cached_property
    def mask_cl(self) -> np.ndarray:
        """W_l of the weight, ``(3·Nside,)``. A constant weight c has exactly W_l = 4π c² δ_l0
        (the iterated quadrature would leave an error of 1e-6 in W_0)."""
        if np.ptp(self.weight) == 0:
            wl = np.zeros(3 * self.nside)
            wl[0] = 4 * np.pi * self.weight[0] ** 2
            return wl
        return pseudo_cl(self.weight, lmax=default_lmax(self.nside), niter=self.niter)

    @cached_property
    def coupling(self) -> np.ndarray:
        """M ``(lmax+1, lmax+1)``."""
        return coupling_matrix(self.mask_cl, self.lmax, self.nthreads)

    @cached_property
    def decoupling(self) -> np.ndarray:
        """The linear map C̃ → Ĉ, ``(nout, lmax+1)``."""
        kernel = self.coupling * self.transfer**2
        if self.bins is None:
            return np.linalg.inv(kernel)
        p, q = self.bins.p_matrix(self.lmax), self.bins.q_matrix(self.lmax)
        return np.linalg.solve(p @ kernel @ q, p)

    @property
    def dim(self) -> str:
        return "ell" if self.bins is None else "band"

    @property
    def nout(self) -> int:
        return self.lmax + 1 if self.bins is None else self.bins.size

    def coords(self) -> dict:
        """Coordinates of the output dim: ``ell``, or ``band`` with l_min, l_max, l_eff."""
        if self.bins is None:
            return {"ell": np.arange(self.lmax + 1)}
        return {"band": np.arange(self.bins.size), "l_min": ("band", np.array(self.bins.lmin)),
                "l_max": ("band", np.array(self.bins.lmax)), "l_eff": ("band", self.bins.l_eff())}

    def attrs(self) -> dict:
        return {"nside": self.nside, "lmax": self.lmax, "fsky": sky_fractions(self.weight)["fsky_w2"],
                **sky_fractions(self.weight), "niter": self.niter,
                "binning": "none" if self.bins is None else ("D_l" if self.bins.dl else "C_l")}

    def pseudo(self, maps: np.ndarray) -> np.ndarray:
        """C̃_l of the weighted maps ``(..., lmax+1)``."""
        return pseudo_cl(maps, self.weight, self.lmax, self.niter, self.nthreads)

    def decouple(self, pcl: np.ndarray) -> np.ndarray:
        """Ĉ from pseudo-spectra ``(..., lmax+1)`` → ``(..., nout)``."""
        return np.asarray(pcl) @ self.decoupling.T

    def __call__(self, maps: np.ndarray) -> np.ndarray:
        return self.decouple(self.pseudo(maps))


def _scalar_maps(maps) -> xr.DataArray:
    """Maps as a DataArray ``(..., cell_ids)``; the ``u`` field of a ``(sim, field, cell_ids)`` store."""
    if not isinstance(maps, xr.DataArray):
        arr = maps if hasattr(maps, "chunks") else np.asarray(maps)
        maps = xr.DataArray(arr, dims=("sim", PIXEL_DIM)[2 - arr.ndim:])
    if "field" in maps.dims:
        maps = maps.isel(field=0, drop=True)
    if maps.dims[-1] != PIXEL_DIM or maps.ndim > 2:
        raise ValueError(f"maps: expected dims (sim, cell_ids) or (cell_ids,), got {dict(maps.sizes)}")
    return maps


def _weight(mask, fwhm_deg: float | None) -> tuple[np.ndarray, dict]:
    """A bool/0-1 mask apodized by ``fwhm_deg`` (None or 0: used as is); a float weight as is."""
    mask = np.asarray(getattr(mask, "mask", mask))
    if mask.dtype == bool or np.all(np.isin(mask, (0, 1))):
        if fwhm_deg:
            return apodize(mask, fwhm_deg), {"apodization_fwhm_deg": float(fwhm_deg)}
        return mask.astype(np.float64), {"apodization_fwhm_deg": 0.0}
    return mask.astype(np.float64), {"apodization_fwhm_deg": "given weight"}


def _spectra(maps: xr.DataArray, estimator: Master) -> xr.DataArray:
    if maps.chunks is not None:
        maps = maps.chunk({PIXEL_DIM: -1})
    return xr.apply_ufunc(
        estimator, maps, input_core_dims=[[PIXEL_DIM]], output_core_dims=[[estimator.dim]],
        dask="parallelized", output_dtypes=[np.float64],
        dask_gufunc_kwargs={"output_sizes": {estimator.dim: estimator.nout}},
    )


def ensemble_spectra(maps, mask, *, lmax: int | None = None, bins: Bins | None = None,
                     bl: np.ndarray | None = None, pl: np.ndarray | None = None,
                     fwhm_deg: float | None = 5.0, data=None, niter: int = 3) -> xr.Dataset:
    """MASTER spectra of an ensemble, lazily if ``maps`` is dask-backed.

    maps: ``(sim, cell_ids)`` (or a map store's ``(sim, field, cell_ids)``, field ``u`` used), numpy or
    dask; mask: bool mask / Footprint (apodized by ``fwhm_deg``) or a float weight; data: an
    optional observed map ``(cell_ids,)``. Returns ``cl(sim, ell|band)``, ``cl_mean``, ``cl_std``
    (1σ scatter over sims, ddof = 1) and, with data, ``data_cl`` and
    ``residual = (data_cl − cl_mean)/cl_std``.
    """
    maps = _scalar_maps(maps)
    if "sim" not in maps.coords:
        maps = maps.assign_coords(sim=np.arange(maps.sizes["sim"]))
    weight, apod = _weight(mask, fwhm_deg)
    if weight.size != maps.sizes[PIXEL_DIM]:
        raise ValueError(f"mask has {weight.size} pixels but the maps have {maps.sizes[PIXEL_DIM]}")
    estimator = Master(weight, lmax, bins, bl, pl, niter)
    cl = _spectra(maps, estimator)
    ds = xr.Dataset({"cl": cl.assign_attrs(long_name="MASTER spectrum (beam and pixel window removed)")})
    ds["cl_mean"] = cl.mean("sim").assign_attrs(long_name="mean over sims")
    ds["cl_std"] = cl.std("sim", ddof=1).assign_attrs(long_name="1 sigma scatter over sims")
    if data is not None:
        ds["data_cl"] = _spectra(_scalar_maps(data), estimator).assign_attrs(long_name="MASTER spectrum of the data")
        ds["residual"] = ((ds["data_cl"] - ds["cl_mean"]) / ds["cl_std"]).assign_attrs(units="std over sims")
    ds = ds.assign_coords(estimator.coords())
    ds.attrs = {**maps.attrs, **estimator.attrs(), **apod, **provenance_attrs()}
    return ds


def pixel_rms(maps, mask) -> xr.DataArray:
    """Standard deviation over the unmasked pixels (mean removed): maps ``(..., cell_ids)`` → ``(...)``."""
    maps = _scalar_maps(maps)
    pixels = np.flatnonzero(np.asarray(getattr(mask, "mask", mask), dtype=bool))
    return maps.isel(**{PIXEL_DIM: pixels}).std(PIXEL_DIM)


def _gamma(signal_rms: xr.DataArray, noise_rms: xr.DataArray, attrs: dict) -> xr.Dataset:
    gamma = signal_rms / noise_rms
    ds = xr.Dataset({"gamma": gamma.assign_attrs(long_name="rms(CMB) / rms(noise) over the mask"),
                     "rms_cmb": signal_rms, "rms_noise": noise_rms})
    ds["gamma_median"] = gamma.median("sim") if "sim" in gamma.dims else gamma
    ds.attrs = attrs
    return ds


def signal_to_noise(cmb, noise, mask) -> xr.Dataset:
    """γ = rms(cmb)/rms(noise) over ``mask``: cmb and noise ``(cell_ids,)`` or ``(sim, cell_ids)``
    (paired by sim, or broadcast). Returns ``gamma``, ``rms_cmb``, ``rms_noise`` (per sim if
    any input has sims) and ``gamma_median`` (median over sims)."""
    return _gamma(pixel_rms(cmb, mask), pixel_rms(noise, mask), {"rms": "std over unmasked pixels, mean removed"})


def signal_to_noise_of_sum(total, noise, mask) -> xr.Dataset:
    """γ from a signal + noise map and a noise estimate (e.g. :func:`noise_from_halves`):
    rms(CMB) = √(rms(total)² − rms(noise)²), same shapes and outputs as :func:`signal_to_noise`."""
    total_rms, noise_rms = pixel_rms(total, mask), pixel_rms(noise, mask)
    signal_rms = np.sqrt(total_rms**2 - noise_rms**2)
    return _gamma(signal_rms, noise_rms, {"rms": "std over unmasked pixels, mean removed; "
                                                 "rms_cmb^2 = rms_total^2 - rms_noise^2"})


def noise_from_halves(hm1, hm2):
    """Noise estimate (HM1 − HM2)/2 of the full-mission map (HM1 + HM2)/2: the signal cancels
    and, for independent halves of equal noise, the noise variance is that of the full map.
    Arrays or DataArrays of any (equal) shape."""
    return (hm1 - hm2) / 2
