"""Small synthetic files in the layouts of the Planck PR3 products (PLANCK_FORMATS.md).

:func:`write_lookalikes` writes, into one directory, at a small Nside (K_CMB, float32)::

    COM_CMB_IQU-{pipeline}_{nside:04d}_R3.00_full.fits  HDU0 empty; HDU1 'COMP-MAP' NESTED, 10 columns
        I_STOKES Q_STOKES U_STOKES TMASK PMASK I_STOKES_INP Q_STOKES_INP U_STOKES_INP TMASKINP PMASKINP;
        HDU2 'BEAMTF': INT_BEAM, POL_BEAM for l = 0..min(4·Nside, 4096) (no pixel window)
    COM_CMB_IQU-{pipeline}_{nside:04d}_R3.00_hm{1,2}.fits  I_STOKES Q_STOKES U_STOKES only, no beam HDU
    dx12_v3_{pipeline}_cmb_mc_{k:05d}_raw.fits         I_STOKES Q_STOKES U_STOKES, NESTED
    dx12_v3_{pipeline}_noise_mc_{k:05d}_raw.fits       same layout
    COM_Mask_CMB-common-Mask-Pol_{nside:04d}_R3.00.fits  one float32 column PMASK (0/1), NESTED
    COM_SimMap_thermaldust-ffp10-skyinbands-353_{nside:04d}_R3.00_full.fits
        TEMPERATURE Q_POLARISATION U_POLARISATION, RING

Map table headers (:func:`ensemble.healpix_fits.write_healpix_table`): PIXTYPE, ORDERING,
INDXSCHM, NSIDE, COORDSYS='GALACTIC', POLCCONV='COSMO', FIRSTPIX, LASTPIX, BAD_DATA, TUNITn; the
component maps by :func:`ensemble.planck.write_component_map`. The sky: Gaussian I (TT), E (EE)
and B (BB) of the Planck 2018 ΛCDM spectra (TE ignored) times a ``fwhm_arcmin`` Gaussian beam
(spin 0 for I, spin 2 for Q, U) and the pixel window, so that the preparation's deconvolution
is exact; white noise of ``noise_uk_arcmin``. CMB simulation k is one sky for every pipeline;
observed sky, noises and the mask are seeded separately (``default_rng([seed, stream, …])``).
"""

from __future__ import annotations

from pathlib import Path

import ducc0
import numpy as np

from . import sphere
from .beams import gaussian_beam
from .conventions import default_lmax
from .generators import gaussian_alm
from .healpix_fits import write_healpix_table
from .masks import galactic_cut
from .planck import (CMB_PATTERN, COMP_MAP_COLUMNS, DUST_NAME, MASK_NAME, NOISE_PATTERN, PIPELINES,
                     component_map_name, write_component_map)
from .spectra import planck2018_lcdm

__all__ = ["sky_iqu", "white_noise", "lookalike_mask", "sky_spectra", "write_lookalikes"]


def sky_spectra(lmax: int) -> dict[str, np.ndarray]:
    """C_l ``(lmax+1,)`` in μK² for TT, EE, BB (Planck 2018 ΛCDM)."""
    return {c: planck2018_lcdm(c, lmax) for c in ("TT", "EE", "BB")}


def sky_iqu(nside: int, rng: np.random.Generator, *, fwhm_arcmin: float = 5.0, pixwin: bool = True) -> np.ndarray:
    """A Gaussian CMB sky I, Q, U ``(3, npix)`` RING in μK: alms up to min(3·Nside − 1, 2500)
    drawn T, E, B in that order from ``rng``, times the beam (spin 0 for T, spin 2 for E, B) and
    the pixel window."""
    lmax = min(default_lmax(nside), 2500)
    cl = sky_spectra(lmax)
    alm = {c: gaussian_alm(cl[c], rng) for c in ("TT", "EE", "BB")}
    bt, bp = gaussian_beam(fwhm_arcmin, lmax, 0), gaussian_beam(fwhm_arcmin, lmax, 2)
    if pixwin:
        from .pixwin import pixel_window

        wt, wp = pixel_window(nside, lmax, pol=True)
        bt, bp = bt * wt, bp * wp
    t = sphere.synthesis(sphere.almxfl(alm["TT"], bt), nside)
    qu = sphere.synthesis(np.stack([sphere.almxfl(alm["EE"], bp), sphere.almxfl(alm["BB"], bp)]), nside, spin=2)
    return np.concatenate([t[None], qu])


def white_noise(nside: int, rng: np.random.Generator, noise_uk_arcmin: float, nmaps: int = 3) -> np.ndarray:
    """White noise ``(nmaps, npix)`` in μK with ``noise_uk_arcmin`` μK·arcmin (per Stokes map)."""
    pixel_arcmin = np.degrees(np.sqrt(4 * np.pi / sphere.nside_to_npix(nside))) * 60
    return rng.standard_normal((nmaps, sphere.nside_to_npix(nside))) * (noise_uk_arcmin / pixel_arcmin)


def lookalike_mask(nside: int, rng: np.random.Generator, latitude_deg: float = 12.0, nholes: int = 30,
                   hole_deg: float = 2.0) -> np.ndarray:
    """A 0/1 RING mask ``(npix,)``: |b| > latitude_deg minus ``nholes`` random discs ("sources")."""
    mask = galactic_cut(nside, latitude_deg).astype(np.float64)
    base = ducc0.healpix.Healpix_Base(nside, "RING")
    z = rng.uniform(-1, 1, nholes)
    phi = rng.uniform(0, 2 * np.pi, nholes)
    for zi, p in zip(z, phi):
        ranges = base.query_disc(np.array([np.arccos(zi), p]), np.radians(hole_deg))
        for lo, hi in ranges:
            mask[lo:hi] = 0.0
    return mask


def write_lookalikes(outdir, nside: int = 256, nsims: int = 4, seed: int = 0, *, nnoise: int | None = None,
                     pipelines=PIPELINES, fwhm_arcmin: float = 5.0, noise_uk_arcmin: float = 40.0,
                     missing_cmb=(), splits: bool = True) -> dict[str, list[Path]]:
    """Write the look-alike files (layout in the module docstring) into ``outdir``.

    nsims: CMB simulations 0..nsims−1 except ``missing_cmb`` (as FFP10's 00970); nnoise: noise
    simulations (default nsims); returns ``{kind: [paths]}`` for kinds ``maps``, ``cmb``,
    ``noise``, ``mask``, ``dust``. ValueError for an Nside that is not a power of 2 or fewer
    than one simulation.
    """
    outdir = Path(outdir)
    nnoise = nsims if nnoise is None else nnoise
    if not (isinstance(nside, int) and nside >= 1 and nside & (nside - 1) == 0):
        raise ValueError(f"look-alikes: nside must be a power of 2, got {nside!r}")
    if nsims < 1 or nnoise < 0:
        raise ValueError(f"look-alikes: need nsims ≥ 1 and nnoise ≥ 0, got {nsims} and {nnoise}")
    written: dict[str, list[Path]] = {k: [] for k in ("maps", "cmb", "noise", "mask", "dust")}
    mask = lookalike_mask(nside, np.random.default_rng([seed, 4]))
    written["mask"].append(write_healpix_table(outdir / MASK_NAME.format(nside=nside), {"PMASK": mask},
                                               units=None, polcconv=None))
    sky = sky_iqu(nside, np.random.default_rng([seed, 0]), fwhm_arcmin=fwhm_arcmin)
    cmb = {k: sky_iqu(nside, np.random.default_rng([seed, 1, k]), fwhm_arcmin=fwhm_arcmin)
           for k in range(nsims) if k not in set(missing_cmb)}
    for p, pipeline in enumerate(pipelines):
        halves = [white_noise(nside, np.random.default_rng([seed, 3, p, h]), noise_uk_arcmin * np.sqrt(2))
                  for h in (0, 1)]
        full = sky + 0.5 * (halves[0] + halves[1])
        written["maps"].append(write_component_map(outdir / component_map_name(pipeline, nside), full, mask=mask,
                                                   fwhm_arcmin=fwhm_arcmin))
        for h, half in enumerate(halves if splits else []):
            written["maps"].append(write_component_map(outdir / component_map_name(pipeline, nside, f"hm{h + 1}"),
                                                       sky + half, mask=mask, split=True))
        for k, iqu in cmb.items():
            path = outdir / CMB_PATTERN.format(method=pipeline, k=k)
            written["cmb"].append(write_healpix_table(path, dict(zip(COMP_MAP_COLUMNS[:3], iqu * 1e-6))))
        for k in range(nnoise):
            noise = white_noise(nside, np.random.default_rng([seed, 2, p, k]), noise_uk_arcmin)
            path = outdir / NOISE_PATTERN.format(method=pipeline, k=k)
            written["noise"].append(write_healpix_table(path, dict(zip(COMP_MAP_COLUMNS[:3], noise * 1e-6))))
    written["dust"].append(_write_dust(outdir / DUST_NAME.format(nside=nside), nside, np.random.default_rng([seed, 5])))
    return written


def _write_dust(path: Path, nside: int, rng: np.random.Generator) -> Path:
    """Toy 353 GHz dust: a red Gaussian Q/U (C_l ∝ l^−2.4) modulated by 1/(|sin b| + 0.05)."""
    lmax = default_lmax(nside)
    ell = np.arange(lmax + 1, dtype=np.float64)
    cl = np.where(ell >= 2, (np.maximum(ell, 1) / 80.0) ** -2.4, 0.0) * 1e4
    eb = np.stack([gaussian_alm(cl, rng), gaussian_alm(0.5 * cl, rng)])
    t = sphere.synthesis(gaussian_alm(10 * cl, rng), nside)
    qu = sphere.synthesis(eb, nside, spin=2)
    profile = 1.0 / (np.abs(sphere.pixel_vectors(nside)[:, 2]) + 0.05)
    cols = {"TEMPERATURE": t * profile, "Q_POLARISATION": qu[0] * profile, "U_POLARISATION": qu[1] * profile}
    return write_healpix_table(path, {k: v * 1e-6 for k, v in cols.items()}, ordering="RING")
