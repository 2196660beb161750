"""Timing of the fused α/D kernel against a naive numpy implementation, the same kernel with
the scalar Minkowski functionals V0–V2, the full ``measure`` call and the transforms, per
Nside-128 map (lmax 383, 1° FWHM SI Gaussian maps, 33 thresholds ν ∈ [−2, 2]) on a 78% Galactic
cut and on the full sky.

Run: ``python benchmarks/bench_kernels.py [--repeats 7]`` (about 40 s on 2 cores). Prints the
machine, the agreement of the naive implementation with the kernel, and a table of ms per map
(median and min over the repeats; three times as many for the kernel alone) with the ratio
naive/fused; the α+D and V0–V2 kernels are timed in alternation, so that both see the same load,
beside the α+D kernel of commit :data:`BASELINE` (read from git history when there is one), the
kernel against which the V0–V2 and patch statistics were given their 2× budget.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ensemble import kernels, sphere
from ensemble.beams import gaussian_beam
from ensemble.generators import GaussianSI, toy_spectrum
from ensemble.masks import Footprint, galactic_cut
from ensemble.patches import Patches
from ensemble.statistics import Thresholds, kernel_arguments, measure
from machine import describe

NSIDE = 128
LMAX = 383
FWHM_ARCMIN = 60.0
BATCH = 32
TARGET_MS = 2.0
TARGET_SPEEDUP = 20.0
TARGET_FUNCTIONALS = 2.0
BASELINE = "f060b21"  # the α+D kernel when V0–V2 and patches were asked for, at most 2× its cost


def baseline_kernels(commit: str = BASELINE):
    """``ensemble/kernels.py`` as of ``commit``, imported from git history, or None outside a git
    checkout that holds it."""
    try:
        source = subprocess.run(["git", "show", f"{commit}:ensemble/kernels.py"], cwd=Path(__file__).parent,
                                capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.gettempdir()) / "ensemble-bench" / f"kernels_{commit}.py"  # kept: numba's cache stays valid
    path.parent.mkdir(exist_ok=True)
    if not path.exists() or path.read_text() != source:
        path.write_text(source)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # (numba's cache finds its functions' module by name)
    spec.loader.exec_module(module)
    return module


def naive_tensors(u, u_theta, u_phi, pix, nu, dnu, domega, e_theta, e_phi, weights):
    """The straightforward numpy version of :func:`ensemble.kernels.fused_map_tensors` for one
    map ``(npix,)`` each: one masked pass per threshold. Returns tensor (nnu, 3), counts (nnu,),
    dtensor (6,)."""
    x = u[pix].astype(np.float64)
    mean, std = x.mean(), x.std()
    x = (x - mean) / std
    gt = u_theta[pix] / std
    gp = u_phi[pix] / std
    g = gt[:, None] * e_theta + gp[:, None] * e_phi
    m = np.einsum("p,pi,pj->ij", weights, g, g)
    dtensor = m[[0, 1, 2, 0, 0, 1], [0, 1, 2, 1, 2, 2]]
    wc = domega / (16.0 * np.pi * dnu) / np.sqrt(gt**2 + gp**2)
    half = 0.5 * dnu
    tensor = np.empty((nu.size, 3))
    counts = np.empty(nu.size, dtype=np.int64)
    for i, level in enumerate(nu):
        inbin = (x - level < half) & (x - level >= -half)
        w, t, p = wc[inbin], gt[inbin], gp[inbin]
        tensor[i] = (w * p * p).sum(), (w * t * t).sum(), (w * t * p).sum()
        counts[i] = inbin.sum()
    return tensor, counts, dtensor


def naive_args(footprint, thresholds) -> tuple:
    """The naive version's arguments after the three maps: pixel indices and frames as arrays."""
    e_theta, e_phi = (frame[footprint.pixels] for frame in sphere.local_frames(footprint.nside))
    return (footprint.pixels, thresholds.values, thresholds.dnu, footprint.pixel_area, e_theta, e_phi,
            footprint.weights)


def kernel_args(block, footprint, thresholds, functionals: int = 0) -> tuple:
    """Arguments of ``kernels.fused_batch_tensors`` exactly as ``statistics._measure_block``
    builds them from a block ``(nsim, nf, npix)``."""
    return (np.ascontiguousarray(block), *kernel_arguments(footprint, thresholds), functionals)


def timed(fn, repeats: int, per: int = 1) -> tuple[float, float]:
    """Median and min wall time of ``fn()`` over ``repeats`` calls, in ms per ``per`` maps."""
    return timed_together([fn], repeats, per)[0]


def timed_together(fns, repeats: int, per: int = 1) -> list[tuple[float, float]]:
    """:func:`timed` of each of ``fns``, called in turn within every repeat."""
    times = [[] for _ in fns]
    for _ in range(repeats):
        for fn, spent in zip(fns, times):
            start = time.perf_counter()
            fn()
            spent.append(time.perf_counter() - start)
    return [(1e3 * float(np.median(t)) / per, 1e3 * min(t) / per) for t in times]


def check_agreement(maps, footprint, thresholds) -> float:
    """Max relative difference (tensor and D tensor) between the naive version and the kernel
    over the maps ``(nsim, 3, npix)``; raises if the bin counts differ or it exceeds 1e-10."""
    tensor, counts, dtensor, *_ = kernels.fused_batch_tensors(*kernel_args(maps, footprint, thresholds))
    worst = 0.0
    for s, single in enumerate(maps):
        ref = naive_tensors(*single, *naive_args(footprint, thresholds))
        if not np.array_equal(ref[1], counts[s]):
            raise AssertionError(f"{footprint.name}: bin counts of sim {s} differ from the kernel's")
        for mine, theirs in ((tensor[s], ref[0]), (dtensor[s], ref[2])):
            worst = max(worst, float(np.max(np.abs(mine - theirs)) / np.max(np.abs(theirs))))
    if worst > 1e-10:
        raise AssertionError(f"{footprint.name}: naive and fused tensors differ by {worst:.2e} relative")
    return worst


def main(repeats: int) -> None:
    print(describe())
    print(f"maps: Nside {NSIDE}, lmax {LMAX}, {FWHM_ARCMIN / 60:g} deg FWHM SI Gaussian (toy spectrum); "
          f"33 thresholds in [-2, 2]; {repeats} repeats, ms per map (median / min)\n")
    generator = GaussianSI(toy_spectrum(LMAX), NSIDE, root_seed=1, bl=gaussian_beam(FWHM_ARCMIN, LMAX), lmax=LMAX)
    second = GaussianSI(toy_spectrum(LMAX), NSIDE, root_seed=1, bl=gaussian_beam(FWHM_ARCMIN, LMAX), lmax=LMAX,
                        second_derivatives=True)
    maps64 = second.draw_batch(range(BATCH))
    maps = {"float64": maps64, "float32": maps64.astype(np.float32)}
    thresholds = Thresholds.uniform(-2, 2, 33)
    footprints = [Footprint(galactic_cut(NSIDE, 12.7), name="galactic-cut-12.7"), Footprint.full_sky(NSIDE)]

    baseline = baseline_kernels()
    print(f"baseline: the alpha+D kernel of {BASELINE}" if baseline else
          f"baseline: the alpha+D kernel of {BASELINE} is not in this checkout's git history; not timed")
    rows = []
    for footprint in footprints:
        label = f"{footprint.name} (fsky {footprint.fsky:.2f})"
        for dtype, block in maps.items():
            first = np.ascontiguousarray(block[:, :3])
            diff = check_agreement(first[:4], footprint, thresholds)
            print(f"naive vs fused, {label}, {dtype}: max relative difference {diff:.1e} (bin counts equal)")
            for level in (0, 2):  # JIT warm-up
                kernels.fused_batch_tensors(*kernel_args(block[:1], footprint, thresholds, level))
            layout = Patches(nside=2, min_fraction=0.0).layout(footprint)  # 48 patches
            for level in (0, 2):
                kernels.fused_batch_tensors(*kernel_args(block[:1], footprint, thresholds, level), layout)
            if baseline:
                baseline.fused_batch_tensors(*kernel_args(first[:1], footprint, thresholds)[:-1])
            fused, functionals, local, local_functionals, base = {}, {}, {}, {}, {}
            for n in (1, BATCH):
                plain, full_args = kernel_args(first[:n], footprint, thresholds), kernel_args(block[:n], footprint,
                                                                                             thresholds, 2)
                calls = [lambda: kernels.fused_batch_tensors(*plain), lambda: kernels.fused_batch_tensors(*full_args),
                         lambda: kernels.fused_batch_tensors(*plain, layout),
                         lambda: kernels.fused_batch_tensors(*full_args, layout)]
                if baseline:
                    calls.append(lambda: baseline.fused_batch_tensors(*plain[:-1]))
                fused[n], functionals[n], local[n], local_functionals[n], *base[n] = timed_together(
                    calls, 3 * repeats, n)  # ~1 ms calls
            single_args = (*first[0], *naive_args(footprint, thresholds))
            naive = timed(lambda: naive_tensors(*single_args), repeats)
            measure(first[:1], footprint, thresholds)
            full = timed(lambda: measure(first, footprint, thresholds), repeats, BATCH)
            for name, n, (med, low) in (("fused kernel", 1, fused[1]), ("fused kernel", BATCH, fused[BATCH]),
                                        ("fused kernel + V0-V2", 1, functionals[1]),
                                        ("fused kernel + V0-V2", BATCH, functionals[BATCH]),
                                        ("  + 48 patches", 1, local[1]), ("  + 48 patches", BATCH, local[BATCH]),
                                        ("  + V0-V2 + 48 patches", 1, local_functionals[1]),
                                        ("  + V0-V2 + 48 patches", BATCH, local_functionals[BATCH]),
                                        *((f"alpha+D kernel of {BASELINE}", n, base[n][0]) for n in base if baseline),
                                        ("measure (xarray)", BATCH, full), ("naive numpy", 1, naive)):
                rows.append((name, label, dtype, n, med, low, naive[0] / med))

    alm = generator.alm(0)
    synth, synth2 = timed_together([lambda: sphere.synthesis_with_derivatives(alm, NSIDE, nthreads=1),
                                    lambda: sphere.synthesis_with_derivatives(alm, NSIDE, nthreads=1, second=True)],
                                   repeats)
    rows.append(("synthesis_with_derivatives", "full sky", "float64", 1, *synth, None))
    rows.append(("  with second derivatives", "full sky", "float64", 1, *synth2, None))

    header = f"{'step':<28}{'footprint':<30}{'dtype':<9}{'batch':>6}{'median':>10}{'min':>10}{'naive/this':>12}"
    print("\n" + header + "\n" + "-" * len(header))
    for name, label, dtype, n, med, low, ratio in rows:
        speedup = "" if ratio is None else f"{ratio:.1f}x"
        print(f"{name:<28}{label:<30}{dtype:<9}{n:>6}{med:>10.3f}{low:>10.3f}{speedup:>12}")

    kernel_rows = [r for r in rows if r[0] == "fused kernel"]
    worst_ms = max(r[4] for r in kernel_rows)
    worst_speedup = min(r[6] for r in kernel_rows)
    print(f"\ntarget fused kernel <= {TARGET_MS:g} ms per map: worst median {worst_ms:.2f} ms -> "
          f"{'met' if worst_ms <= TARGET_MS else 'MISSED'}")
    print(f"target fused kernel >= {TARGET_SPEEDUP:g}x faster than naive numpy: worst {worst_speedup:.1f}x -> "
          f"{'met' if worst_speedup >= TARGET_SPEEDUP else 'MISSED'}")
    references = [("fused kernel", "the alpha+D kernel")]
    if baseline:
        references.insert(0, (f"alpha+D kernel of {BASELINE}", f"the alpha+D kernel of {BASELINE}"))
    for reference, said in references:
        for name in ("fused kernel + V0-V2", "  + 48 patches", "  + V0-V2 + 48 patches"):
            pairs = [(a[5], b[5]) for a in rows if a[0] == reference for b in rows if b[0] == name and b[1:4] == a[1:4]]
            worst_cost = max(b / a for a, b in pairs)
            print(f"target {name.strip()} <= {TARGET_FUNCTIONALS:g}x {said} (same footprint, dtype, batch; min "
                  f"times, timed in alternation): worst {worst_cost:.2f}x -> "
                  f"{'met' if worst_cost <= TARGET_FUNCTIONALS else 'MISSED'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=7, help="timed calls per measurement (default 7)")
    main(parser.parse_args().repeats)
