"""Cost per simulation of generating and measuring SI maps (Nside 128, lmax 383, 33 thresholds,
α and D, |b| > 12.7° mask), streamed into a result store, against a naive healpy + numpy loop
and against the transforms alone; and the peak memory of a long streamed run.

    python benchmarks/bench_ensemble.py [--nsim 256] [--memory-nsim 2000]
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
import tracemalloc
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ensemble import generators, masks, sphere, statistics
from ensemble import pipeline as ensemble_pipeline
from ensemble.compute import Executor
from ensemble.ensembles import Generated
from ensemble.measurement import MeasurementSpec
from machine import describe

NSIDE, LMAX, CHUNK = 128, 383, 16


def setup():
    gen = generators.GaussianSI(generators.toy_spectrum(LMAX), NSIDE, root_seed=1, lmax=LMAX)
    footprint = masks.Footprint(masks.galactic_cut(NSIDE, 12.7), name="|b|>12.7")
    _ = footprint.weights, footprint.pixels
    return gen, footprint, statistics.Thresholds.uniform(-2, 2, 33)


def naive(gen, footprint, thresholds, nsim: int) -> float:
    """healpy synalm + alm2map_der1, then a numpy loop over thresholds; ms/sim."""
    import healpy as hp

    pix, w = footprint.pixels, footprint.weights
    e_theta, e_phi = (e[pix] for e in sphere.local_frames(NSIDE))
    nu, dnu = thresholds.values, thresholds.dnu
    np.random.seed(0)
    start = time.perf_counter()
    for _ in range(nsim):
        alm = hp.synalm(gen.model_cl, lmax=LMAX, new=True)
        u, ut, up = (m[pix] for m in hp.alm2map_der1(alm, NSIDE, lmax=LMAX))
        mean, std = u.mean(), u.std()
        x, gt, gp = (u - mean) / std, ut / std, up / std
        grad = np.hypot(gt, gp)
        for v in nu:
            sel = np.abs(x - v) < dnu / 2
            wc = footprint.pixel_area / (16 * np.pi * dnu) / grad[sel]
            a, b, c = (wc * gp[sel] ** 2).sum(), (wc * gt[sel] ** 2).sum(), (wc * gt[sel] * gp[sel]).sum()
            root = np.sqrt((a - b) ** 2 + 4 * c * c)
            _alpha = (a + b - root) / (a + b + root)
        g = gt[:, None] * e_theta + gp[:, None] * e_phi
        evals = np.linalg.eigvalsh((w[:, None] * g).T @ g)
        _d = evals[-1] / evals[0]
    return (time.perf_counter() - start) / nsim * 1e3


def transforms(gen, nsim: int, threads: int) -> float:
    """Alms + synthesis of field and derivatives only, chunks on ``threads`` threads; ms/sim."""
    chunks = [range(lo, min(lo + CHUNK, nsim)) for lo in range(0, nsim, CHUNK)]
    start = time.perf_counter()
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(lambda sims: gen.draw_batch(sims, dtype=np.float32), chunks))
    return (time.perf_counter() - start) / nsim * 1e3


def pipeline(gen, footprint, thresholds, nsim: int, client=None, threads: int = 2) -> float:
    """Streamed generate → measure → result store; ms/sim."""
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        ensemble_pipeline.measure(Generated(gen, range(nsim)), f"{tmp}/r.zarr", MeasurementSpec(footprint, thresholds),
                                  chunk_size=CHUNK, executor=Executor(client, threads, progress=False))
        return (time.perf_counter() - start) / nsim * 1e3


def peak_memory(nsim: int) -> tuple[float, float, float]:
    """Peak RSS (MB), peak traced allocations (MB) and ms/sim of a fresh process streaming
    ``nsim`` sims on 2 threads."""
    out = subprocess.run([sys.executable, __file__, "--child", str(nsim)], capture_output=True, text=True, check=True)
    rss, traced, ms = out.stdout.split()
    return float(rss), float(traced), float(ms)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--nsim", type=int, default=256, help="sims for the timings")
    parser.add_argument("--naive-nsim", type=int, default=16)
    parser.add_argument("--memory-nsim", type=int, default=2000, help="sims for the peak-memory run (e.g. 10000)")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    gen, footprint, thresholds = setup()
    if args.child:
        tracemalloc.start()
        ms = pipeline(gen, footprint, thresholds, args.child)
        print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, tracemalloc.get_traced_memory()[1] / 2**20, ms)
        return
    print(describe())
    pipeline(gen, footprint, thresholds, 2 * CHUNK)  # compile and warm caches
    rows = {
        "naive healpy + numpy loop (1 thread)": naive(gen, footprint, thresholds, args.naive_nsim),
        "transforms alone (1 thread)": transforms(gen, args.nsim // 2, 1),
        "transforms alone (2 threads)": transforms(gen, args.nsim, 2),
        "streaming pipeline, threads (2)": pipeline(gen, footprint, thresholds, args.nsim),
    }
    from distributed import Client, LocalCluster

    with LocalCluster(processes=True, n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        pipeline(gen, footprint, thresholds, 4 * CHUNK, client=client)
        rows["streaming pipeline, LocalCluster (2 processes)"] = pipeline(gen, footprint, thresholds, args.nsim,
                                                                          client=client)
    print(f"Nside {NSIDE}, lmax {LMAX}, {len(thresholds.nu)} thresholds, mask {footprint.name} "
          f"(f_sky {footprint.fsky:.2f}), chunk {CHUNK}, {args.nsim} sims")
    for name, ms in rows.items():
        print(f"  {name:48s} {ms:7.2f} ms/sim")
    threads = rows["streaming pipeline, threads (2)"]
    print(f"  naive / pipeline (threads)                       {rows['naive healpy + numpy loop (1 thread)'] / threads:7.2f}x")
    print(f"  pipeline (threads) / transforms alone (2 threads) {threads / rows['transforms alone (2 threads)']:6.2f}x")
    rss, traced, ms = peak_memory(args.memory_nsim)
    print(f"  streaming {args.memory_nsim} sims: peak RSS {rss:.0f} MB, peak allocations {traced:.0f} MB ({ms:.2f} ms/sim under tracemalloc; "
          f"the maps alone would be {args.memory_nsim * 3 * 12 * NSIDE**2 * 4 / 2**20:.0f} MB)")


if __name__ == "__main__":
    main()
