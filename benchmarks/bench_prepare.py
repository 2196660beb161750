"""Preparation of one Nside-2048 Q/U map to the Nside-128 E map and its derivatives.

Writes a look-alike FFP10 CMB simulation file at Nside 2048 (``dx12_v3_smica_cmb_mc_00000_raw.fits``,
NESTED, K_CMB) into a temporary directory (deleted afterwards), then times, in one process:

* the file read (:func:`ensemble.planck.read_qu`: FITS columns, unit scaling, NESTED → RING);
* :func:`ensemble.prepare.prepare_e` (``nside_out=128``, 60′, lmax 383, ducc0 ``nthreads``)
  for niter = 3 (the default), 2, 1, 0, with the relative rms difference of each from niter 3;
* healpy: ``map2alm([T, Q, U], pol=True, lmax=383, iter=3)`` + the same transfer (``almxfl``)
  + ``alm2map_der1`` at Nside 128 (OpenMP threads: ``OMP_NUM_THREADS``, set to ``nthreads``).

Usage: ``python benchmarks/bench_prepare.py [--nside 2048] [--nthreads 2] [--repeat 2]``.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path


def _best(fn, repeat: int):
    """``(best wall time in s, last result)`` of ``repeat`` calls."""
    best, out = float("inf"), None
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def _rms_rel(a, b) -> float:
    import numpy as np

    return float(np.sqrt(np.mean((a - b) ** 2, axis=-1) / np.mean(b**2, axis=-1)).max())


def _peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nside", type=int, default=2048, help="Nside of the input file")
    parser.add_argument("--nthreads", type=int, default=2, help="ducc0 / OpenMP threads")
    parser.add_argument("--repeat", type=int, default=2, help="timings: best of this many runs")
    args = parser.parse_args(argv)
    os.environ["OMP_NUM_THREADS"] = str(args.nthreads)  # before healpy is imported

    import healpy as hp
    import numpy as np

    from ensemble import healpix_fits, lookalike, planck
    from ensemble.beams import gaussian_beam
    from ensemble.prepare import PreparationConfig, e_transfer, prepare_e
    from machine import describe

    print(describe())
    nside, cfg = args.nside, PreparationConfig(nside_out=128, fwhm_out_arcmin=60.0, nthreads=args.nthreads)
    lmax, fwhm_in = cfg.ell_max, 5.0
    tmp = Path(tempfile.mkdtemp(prefix="bench_prepare-"))
    try:
        start = time.perf_counter()
        rng = np.random.default_rng([2026, 1, 0])
        iqu = lookalike.sky_iqu(nside, rng, fwhm_arcmin=fwhm_in) + lookalike.white_noise(nside, rng, 40.0)
        path = healpix_fits.write_healpix_table(tmp / planck.CMB_PATTERN.format(method="smica", k=0),
                                                dict(zip(planck.COMP_MAP_COLUMNS[:3], iqu * 1e-6)))
        del iqu
        print(f"wrote {path.name} (Nside {nside}, {path.stat().st_size / 1e9:.2f} GB) in "
              f"{time.perf_counter() - start:.1f} s; {args.nthreads} threads, best of {args.repeat}")

        t_read, maps = _best(lambda: planck.read_qu(path, intensity=True), args.repeat)
        print(f"read (Q, U and I, to RING, muK):            {t_read:7.2f} s   peak RSS {_peak_gb():.2f} GB")
        beam = gaussian_beam(fwhm_in, 4 * nside, spin=2)
        reference = None
        for niter in (3, 2, 1, 0):
            c = PreparationConfig(**{**cfg.__dict__, "niter": niter})
            t, out = _best(lambda: prepare_e(maps.q, maps.u, beam_in=beam, nside_in=nside, config=c), args.repeat)
            reference = out if reference is None else reference
            diff = "" if niter == 3 else f"   rel. rms diff from niter 3: {_rms_rel(out, reference):.1e}"
            print(f"prepare_e niter={niter} (E, dE/dtheta, dE/dphi/sin): {t:7.2f} s{diff}")
            if niter == 3:
                t_prepare = t
        print(f"  peak RSS after prepare: {_peak_gb():.2f} GB")

        transfer = e_transfer(beam, nside, cfg)

        def healpy_path():
            alm = hp.map2alm([maps.i, maps.q, maps.u], lmax=lmax, iter=3, pol=True)
            return np.stack(hp.alm2map_der1(hp.almxfl(alm[1], transfer), cfg.nside_out, lmax=lmax))

        t_healpy, hp_out = _best(healpy_path, args.repeat)
        print(f"healpy map2alm(iter=3) + alm2map_der1:      {t_healpy:7.2f} s   "
              f"rel. rms diff from prepare_e: {_rms_rel(reference, hp_out):.1e}")
        print(f"speed-up over healpy: {t_healpy / t_prepare:.1f}x  (target: prepare <= 3 s, >= 3x)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
