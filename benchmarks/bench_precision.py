"""Double- against single-precision transforms: ms per Nside-128 map (lmax 383, 1° FWHM SI
maps, nthreads=1) of ``sphere.synthesis_with_derivatives`` in both precisions, of the
alternative double path (a scalar plus ducc0's ``synthesis_deriv1`` at lmax, not bit-identical
to the default), of the bare ducc0 calls of both paths, and of draw + measure per simulation
(78% Galactic cut, 33 thresholds in [−2, 2]); then the largest differences of α, D and V0–V2
between the two precisions on the same alms.

Run: ``python benchmarks/bench_precision.py [--repeats 25] [--nsim 32]`` (about 35 s on 2
cores). Every row of a table is timed in alternation with the others (medians and mins over the
repeats), so the ratios compare like with like on a noisy machine.
"""

from __future__ import annotations

import argparse
import time

import ducc0
import numpy as np
import xarray as xr

from bench_kernels import timed_together
from ensemble import masks, sphere, statistics
from ensemble.beams import gaussian_beam
from ensemble.conventions import FIELDS
from ensemble.ensembles import Generated
from ensemble.generators import GaussianSI, toy_spectrum
from ensemble.measurement import MeasurementSpec, measure_batch
from machine import describe

NSIDE, LMAX, CHUNK, BATCH = 128, 383, 16, 8
NPIX = 12 * NSIDE**2
MEASURED = ("alpha", "D", "V0", "V1", "V2")


def generator(precision: str, second: bool = False) -> GaussianSI:
    return GaussianSI(toy_spectrum(LMAX), NSIDE, root_seed=1, bl=gaussian_beam(60.0, LMAX), lmax=LMAX,
                      second_derivatives=second, precision=precision)


def gradient_double(alms: np.ndarray, dtype=np.float64) -> np.ndarray:
    """The double-precision maps ``(nsim, 3, npix)`` in ``dtype`` of the alternative path, as
    ``synthesis_with_derivatives`` would write them with it."""
    out = np.empty((len(alms), 3, NPIX), dtype=dtype)
    scratch = None if out.dtype == np.float64 else np.empty((3, NPIX))
    for i, a in enumerate(alms):
        sphere._gradient_derivatives(a, NSIDE, out[i], scratch, 1)
    return out


def bare_calls(alm: np.ndarray) -> dict:
    """The ducc0 calls alone of each path on ready alms and maps (no padding, copies or 1/sinθ)."""
    geom = sphere.ring_info(NSIDE)
    padded = np.zeros((3, 1, sphere.alm_size(LMAX + 1)), dtype=np.complex128)
    padded[:, 0, sphere._derivative_coefficients(LMAX)[2]] = alm
    maps = np.empty((3, 1, NPIX))
    one = alm[None]

    def gradient():
        ducc0.sht.synthesis(alm=one, lmax=LMAX, spin=0, map=maps[0], **geom)
        ducc0.sht.synthesis_deriv1(alm=one, lmax=LMAX, map=maps[1:, 0], **geom)

    return {"ducc0: 3 scalar at lmax+1": lambda: ducc0.sht.synthesis(alm=padded, lmax=LMAX + 1, spin=0, map=maps,
                                                                     **geom),
            "ducc0: scalar + deriv1": gradient}


def transform_table(repeats: int) -> list[tuple]:
    """Rows (name, batch, median, min) of ms per map, nthreads=1, maps written as float32."""
    alms = np.stack([generator("double").alm(s) for s in range(BATCH)])
    swd = sphere.synthesis_with_derivatives
    fns = {}
    for n in (1, BATCH):
        a = alms[:n]
        fns[("double (default: 3 scalar at lmax+1)", n)] = lambda a=a: swd(a, NSIDE, dtype=np.float32)
        fns[("double, scalar + deriv1", n)] = lambda a=a: gradient_double(a, np.float32)
        fns[("single (scalar + deriv1)", n)] = lambda a=a: swd(a, NSIDE, dtype=np.float32, precision="single")
    fns[("double + second derivatives", 1)] = lambda: swd(alms[:1], NSIDE, dtype=np.float32, second=True)
    fns[("single + second derivatives", 1)] = lambda: swd(alms[:1], NSIDE, dtype=np.float32, second=True,
                                                          precision="single")
    fns.update({(name, 1): fn for name, fn in bare_calls(alms[0]).items()})
    for fn in fns.values():
        fn()
    timed = timed_together(list(fns.values()), repeats)
    return [(name, n, med / n, low / n) for (name, n), (med, low) in zip(fns, timed)]


def draw_measure(nsim: int, repeats: int) -> tuple[list[tuple], dict]:
    """Rows (statistics, precision, median, min) of ms per sim of drawing and measuring chunks
    of CHUNK sims on one thread (the four cells in turn for every chunk), and the measurements
    with V0–V2 of sims 0..nsim−1 in each precision."""
    footprint = masks.Footprint(masks.galactic_cut(NSIDE, 12.7), name="|b|>12.7")
    thresholds = statistics.Thresholds.uniform(-2, 2, 33)
    specs = {"alpha + D (default)": MeasurementSpec(footprint, thresholds),
             "alpha, D, V0-V2": MeasurementSpec(footprint, thresholds, None, (*MEASURED, "bin_pixels"))}
    chunks = [np.arange(lo, min(lo + CHUNK, nsim)) for lo in range(0, nsim, CHUNK)]
    cells = {(label, p): (Generated(generator(p, spec.fields != FIELDS), range(nsim)), spec)
             for label, spec in specs.items() for p in ("double", "single")}
    for ensemble, spec in cells.values():
        measure_batch(chunks[0][:1], ensemble, spec)  # JIT warm-up
    times = {key: [] for key in cells}
    kept = {"double": [], "single": []}
    for repeat in range(repeats):
        for ids in chunks:
            for (label, p), (ensemble, spec) in cells.items():
                start = time.perf_counter()
                ds = measure_batch(ids, ensemble, spec)
                times[label, p].append((time.perf_counter() - start) * 1e3 / ids.size)
                if repeat == 0 and "V2" in spec.statistics:
                    kept[p].append(ds)
    rows = [(label, p, float(np.median(t)), min(t)) for (label, p), t in times.items()]
    return rows, {p: xr.concat(parts, "sim") for p, parts in kept.items()}


def differences(double, single) -> tuple[int, int, list[tuple]]:
    """The (sim, nu) bins whose pixel counts differ, of how many, and rows (statistic, max |Δ|
    over all bins, over the bins of equal counts, peak |value| in double)."""
    moved = single.bin_pixels != double.bin_pixels
    rows = []
    for name in MEASURED:
        diff = abs(single[name] - double[name])
        kept = diff.where(~moved) if "nu" in diff.dims else diff
        rows.append((name, float(diff.max()), float(kept.max()), float(abs(double[name]).max())))
    return int(moved.sum()), int(moved.size), rows


BASELINES = {"double, scalar + deriv1": "double (default: 3 scalar at lmax+1)",
             "single (scalar + deriv1)": "double (default: 3 scalar at lmax+1)",
             "single + second derivatives": "double + second derivatives",
             "ducc0: scalar + deriv1": "ducc0: 3 scalar at lmax+1"}
"""The row each row is compared with (same batch), by medians."""


def main(repeats: int, nsim: int) -> None:
    print(describe())
    print(f"maps: Nside {NSIDE}, lmax {LMAX}, 1 deg FWHM SI Gaussian (toy spectrum), nthreads=1, written as float32; "
          f"{repeats} repeats, interleaved; ms per map\n")
    header = f"{'synthesis of u and derivatives':<40}{'batch':>6}{'median':>10}{'min':>10}{'  vs':<40}"
    print(header + "\n" + "-" * len(header))
    rows = transform_table(repeats)
    medians = {(name, n): med for name, n, med, _ in rows}
    for name, n, med, low in rows:
        base = BASELINES.get(name)
        versus = f"  {medians[base, n] / med:.2f}x faster than {base}" if base else ""
        print(f"{name:<40}{n:>6}{med:>10.2f}{low:>10.2f}{versus}")
    alms = np.stack([generator("double").alm(s) for s in range(2)])
    ref = sphere.synthesis_with_derivatives(alms, NSIDE)
    for name, maps in (("double, scalar + deriv1", gradient_double(alms)),
                       ("single", sphere.synthesis_with_derivatives(alms, NSIDE, precision="single"))):
        worst = np.abs(maps - ref).max(axis=(0, 2)) / np.abs(ref).max(axis=(0, 2))
        print(f"{name} vs default: max |difference| / max |value| of u, u_theta, u_phi: "
              + ", ".join(f"{w:.1e}" for w in worst))

    rows, kept = draw_measure(nsim, max(1, repeats // 8))
    header = f"\n{'draw + measure, one thread':<30}{'precision':<11}{'median':>10}{'min':>10}{'double/this':>13}"
    print(header + "\n" + "-" * (len(header) - 1))
    for label, p, med, low in rows:
        base = next(m for lab, q, m, _ in rows if lab == label and q == "double")
        print(f"{label:<30}{p:<11}{med:>10.2f}{low:>10.2f}{base / med:>12.2f}x")

    moved, bins, rows = differences(kept["double"], kept["single"])
    print(f"\nsingle vs double, sims 0..{nsim - 1} (same alms, maps as float32): {moved} of {bins} (sim, nu) bins "
          "hold different pixel counts; max |difference|:")
    for name, everywhere, equal, peak in rows:
        print(f"  {name:<6} all bins {everywhere:.2e} ({everywhere / peak:.1e} of the peak {peak:.3g}); "
              f"bins of equal counts {equal:.2e} ({equal / peak:.1e} of the peak)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=25, help="timed calls per transform (default 25)")
    parser.add_argument("--nsim", type=int, default=32, help="sims drawn and measured per precision (default 32)")
    args = parser.parse_args()
    main(args.repeats, args.nsim)
