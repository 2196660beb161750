"""What users run, timed beside a minimal pipeline: `ensemble measure` of Planck 2018 ΛCDM E-mode
simulations (Nside 128, lmax 383, 1°, pixel window, |b| > 12.7°, 33 thresholds, α and D),
streamed and from a map store, against the minimal reference pipeline of `minimal.py` (which
draws the maps, or reads them from the same map store) and a naive healpy + numpy loop, all
in one run and interleaved.

Every run of `ensemble measure` (into a fresh result store) and of `minimal.py` is a fresh
process on 2 threads; the cost per simulation is the difference of a large and a small run
over the difference of their sims, in wall time and in CPU time (user and system, which a
shared machine disturbs less), and the fixed cost is the small run's wall time less its sims
at that cost. Start-up is
a rerun that finds nothing to do (with its imports); the first-run compilation is a small run
with an empty NUMBA_CACHE_DIR less a warm one.

    python benchmarks/bench_ensemble.py [--nsim 576] [--small 64] [--chunks 8 16 32 64] [--repeats 3]
    python benchmarks/bench_ensemble.py --profile [--chunk 16]     # ms/sim of each stage of a task
    python benchmarks/bench_ensemble.py --memory [--memory-nsim 10000] [--chunks 8 32 64]
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import statistics as stats
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

import minimal
from machine import describe

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
VARIANTS = ("streamed", "stored", "minimal", "minimal stored")
REFERENCE = {"streamed": "minimal", "stored": "minimal stored"}


def write_config(folder: Path, source: str, nsim: int, chunk: int, store_sims: int) -> Path:
    """The run config of `ensemble measure` (``source`` stream or store) for sims 0..nsim-1."""
    data = {"generator": {"kind": "lcdm", **minimal.SPECTRUM},
            "simulate": {"store": str(folder / "maps.zarr"), "sims": {"start": 0, "stop": store_sims},
                         "chunk_size": 16, "observed": {"kind": "planted", "root_seed": 1, "params": {"strength": 1.0}}},
            "measure": {"source": source, "results": str(folder / f"{source}.zarr"), "group": "galcut-33",
                        "sims": {"start": 0, "stop": nsim}, "chunk_size": chunk,
                        "thresholds": {"start": -2.0, "stop": 2.0, "num": 33},
                        "mask": {"kind": "galactic-cut", "latitude_deg": 12.7}, "directions_nside": 8},
            "compute": {"scheduler": "threads", "num_threads": 2}}
    path = folder / f"{source}-{nsim}-{chunk}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def process(args: list[str], env: dict | None = None) -> tuple[float, float, float]:
    """Wall time (s), CPU time (s, user and system) and peak RSS (MB) of ``args`` run in a fresh
    process; an error with its stderr if it fails."""
    with tempfile.TemporaryFile("w+") as err:
        start = time.perf_counter()
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err, env=env or ENV, cwd=ROOT)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - start
        if os.waitstatus_to_exitcode(status) != 0:
            err.seek(0)
            raise RuntimeError(f"{' '.join(args)} failed:\n{err.read()}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def ensemble(*args: str) -> list[str]:
    return [sys.executable, "-m", "ensemble.cli", *args]


class Runs:
    """Fresh-process runs of the variants, on sims 0..nsim-1 in chunks of ``chunk``."""

    def __init__(self, folder: Path, store_sims: int):
        self.folder, self.store_sims = folder, store_sims

    def command(self, variant: str, nsim: int, chunk: int) -> list[str]:
        if variant.startswith("minimal"):
            store = ["--store", str(self.folder / "maps.zarr")] if variant == "minimal stored" else []
            return [sys.executable, str(ROOT / "benchmarks" / "minimal.py"), "--nsim", str(nsim), "--chunk", str(chunk),
                    *store]
        source = "stream" if variant == "streamed" else "store"
        shutil.rmtree(self.folder / f"{source}.zarr", ignore_errors=True)
        return ensemble("measure", str(write_config(self.folder, source, nsim, chunk, self.store_sims)), "--quiet")

    def time(self, variant: str, nsim: int, chunk: int, env: dict | None = None) -> np.ndarray:
        """Wall and CPU time (s) of one run."""
        return np.array(process(self.command(variant, nsim, chunk), env)[:2])


def small_sims(small: int, chunk: int) -> int:
    """Sims of the small run at ``chunk``: at least two chunks, so that both threads work in it
    too (one chunk is one task: a small run of one chunk would leave a thread idle and bias the
    cost per simulation low)."""
    return max(small, 2 * chunk)


def naive(cl: np.ndarray, footprint, thresholds, nsim: int) -> float:
    """healpy synalm + alm2map_der1, then a numpy loop over thresholds, 1 thread; ms/sim."""
    import healpy as hp

    from ensemble import sphere

    nside, lmax = minimal.NSIDE, minimal.LMAX
    pix, w = footprint.pixels, footprint.weights
    e_theta, e_phi = (e[pix] for e in sphere.local_frames(nside))
    np.random.seed(0)
    start = time.perf_counter()
    for _ in range(nsim):
        alm = hp.synalm(cl, lmax=lmax, new=True)
        u, ut, up = (m[pix] for m in hp.alm2map_der1(alm, nside, lmax=lmax))
        mean, std = u.mean(), u.std()
        x, gt, gp = (u - mean) / std, ut / std, up / std
        grad = np.hypot(gt, gp)
        for v in thresholds.values:
            sel = np.abs(x - v) < thresholds.dnu / 2
            wc = footprint.pixel_area / (16 * np.pi * thresholds.dnu) / grad[sel]
            a, b, c = (wc * gp[sel] ** 2).sum(), (wc * gt[sel] ** 2).sum(), (wc * gt[sel] * gp[sel]).sum()
            root = np.sqrt((a - b) ** 2 + 4 * c * c)
            _alpha = (a + b - root) / (a + b + root)
        g = gt[:, None] * e_theta + gp[:, None] * e_phi
        _d = np.linalg.eigvalsh((w[:, None] * g).T @ g)
    return (time.perf_counter() - start) / nsim * 1e3


def check_reference(cl, footprint, thresholds) -> float:
    """Largest |Δα| between the minimal pipeline and `statistics.measure` of the project's maps
    (8 sims): both compute the same numbers."""
    from ensemble import spectra, statistics

    alpha = minimal.Minimal(cl, footprint, thresholds).measure(range(8))[0]
    maps = spectra.lcdm(**minimal.SPECTRUM).draw_batch(range(8), dtype=np.float32)
    return float(np.abs(alpha - statistics.measure(maps, footprint, thresholds).alpha.values).max())


def startup(folder: Path, runs: Runs) -> dict[str, float]:
    """Wall time of the interpreter alone, of a rerun of `ensemble measure` that finds nothing
    to do, and the imports of that rerun (s), with the packages that take longest."""
    config = write_config(folder, "stream", 16, 16, runs.store_sims)
    shutil.rmtree(folder / "stream.zarr", ignore_errors=True)
    process(ensemble("measure", str(config), "--quiet"))
    walls = {"interpreter": [], "rerun": []}
    for _ in range(5):
        walls["interpreter"].append(process([sys.executable, "-c", "pass"])[0])
        walls["rerun"].append(process(ensemble("measure", str(config), "--quiet"))[0])
    out = subprocess.run([sys.executable, "-X", "importtime", "-m", "ensemble.cli", "measure", str(config), "--quiet"],
                         capture_output=True, text=True, env=ENV, cwd=ROOT, check=True).stderr
    rows = [(int(m[1]), int(m[2]), m[3]) for m in re.finditer(r"import time:\s+(\d+) \|\s+(\d+) \|( *\S+)", out)]
    by_package: dict[str, int] = {}
    for own, _, name in rows:
        package = name.strip().split(".")[0]
        by_package[package] = by_package.get(package, 0) + own
    top = sorted(by_package.items(), key=lambda kv: -kv[1])[:6]
    result = {k: stats.median(v) for k, v in walls.items()}
    result["imports"] = sum(total for _, total, name in rows if not name.startswith("  ")) / 1e6
    result["top"] = ", ".join(f"{k} {v / 1e6:.2f}" for k, v in top)
    return result


def timings(args) -> None:
    cl, footprint, thresholds = minimal.setup()
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        folder = Path(tmp)
        runs = Runs(folder, args.nsim)
        process(ensemble("simulate", str(write_config(folder, "store", args.nsim, 32, args.nsim)), "--quiet"))
        for variant in VARIANTS:  # warm the caches
            runs.time(variant, args.small, 32)
        print(f"minimal reference vs the project's measure, 8 sims: max |Δα| = {check_reference(cl, footprint, thresholds):.1e}")
        per_sim = {(v, c): [] for v in VARIANTS for c in args.chunks}
        small = {(v, c): [] for v in VARIANTS for c in args.chunks}
        naive_ms = []
        for _ in range(args.repeats):
            for chunk in args.chunks:
                n_small = small_sims(args.small, chunk)
                times = {(v, n): runs.time(v, n, chunk) for n in (n_small, args.nsim) for v in VARIANTS}
                for v in VARIANTS:
                    per_sim[v, chunk].append((times[v, args.nsim] - times[v, n_small]) / (args.nsim - n_small))
                    small[v, chunk].append(times[v, n_small])
            naive_ms.append(naive(cl, footprint, thresholds, args.naive_nsim))
        compile_s = []
        for _ in range(args.cold_repeats):
            with tempfile.TemporaryDirectory(dir=args.tmp) as cache:
                cold = runs.time("streamed", args.small, 32, env={**ENV, "NUMBA_CACHE_DIR": cache})
            compile_s.append((cold - runs.time("streamed", args.small, 32))[0])
        start = startup(folder, runs)
    print(f"Nside {minimal.NSIDE}, lmax {minimal.LMAX}, {len(thresholds.nu)} thresholds, mask {footprint.name} "
          f"(f_sky {footprint.fsky:.2f}); 2 threads; per sim from {args.nsim} - max({args.small}, 2 chunks) sims; "
          f"medians of {args.repeats} interleaved repeats")
    print("  chunk | wall ms/sim: streamed (minimal), ratio [CPU ratio] | stored (minimal stored), ratio [CPU ratio] "
          "| fixed wall s: streamed, stored, minimal")
    for chunk in args.chunks:
        ms = {v: np.median(per_sim[v, chunk], axis=0) * 1e3 for v in VARIANTS}
        ratio = {v: np.median(np.divide(per_sim[v, chunk], per_sim[ref, chunk]), axis=0) for v, ref in REFERENCE.items()}
        fixed = {v: stats.median(t[0] - d[0] * small_sims(args.small, chunk)
                                 for t, d in zip(small[v, chunk], per_sim[v, chunk]))
                 for v in VARIANTS}
        print(f"  {chunk:5d} | {ms['streamed'][0]:6.2f} ({ms['minimal'][0]:6.2f}), {ratio['streamed'][0]:5.3f} "
              f"[{ratio['streamed'][1]:5.3f}] | {ms['stored'][0]:5.2f} ({ms['minimal stored'][0]:5.2f}), "
              f"{ratio['stored'][0]:5.3f} [{ratio['stored'][1]:5.3f}] | "
              f"{fixed['streamed']:5.2f}, {fixed['stored']:5.2f}, {fixed['minimal']:5.2f}")
    streamed = np.median(per_sim["streamed", args.chunks[0]], axis=0)[0] * 1e3
    print(f"  naive healpy + numpy loop (1 thread): {stats.median(naive_ms):.1f} ms/sim "
          f"({stats.median(naive_ms) / streamed:.1f}x streamed measure at chunk {args.chunks[0]})")
    print(f"  start-up: interpreter {start['interpreter']:.2f} s; a rerun of `ensemble measure` with nothing to do "
          f"{start['rerun']:.2f} s, of which imports {start['imports']:.2f} s (own time by package: {start['top']})")
    print(f"  first-run compilation (empty NUMBA_CACHE_DIR, {args.small} sims streamed, chunk 32): "
          f"+{stats.median(compile_s):.1f} s over a warm run")


def profile(args) -> None:
    """ms/sim of each stage of a measure task on one thread, from the project's own functions,
    and the whole streamed step (the rest: scheduling, the observed map, store creation)."""
    from ensemble import kernels, pipeline, spectra, statistics, store
    from ensemble.compute import Executor
    from ensemble.ensembles import Generated
    from ensemble.measurement import MeasurementSpec, labelled

    cl, footprint, thresholds = minimal.setup()
    gen = spectra.lcdm(**minimal.SPECTRUM)
    spec = MeasurementSpec(footprint, thresholds)
    chunks = [np.arange(lo, lo + args.chunk) for lo in range(0, args.nsim, args.chunk)]
    stages = {"alms (numpy)": [], "draw: alms + transforms + cast": [], "kernel": [],
              "statistics.measure (kernel + xarray)": [], "write (zarr, complete flags)": [], "step": []}
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        attrs = {**Generated(gen, []).attrs(), **spec.attrs()}
        for rep in range(args.repeats + 1):  # the first repeat warms up
            path = Path(tmp) / f"r{rep}.zarr"
            table = store.open_table(path, "g/sims", lambda: spec.template(minimal.NSIDE), range(args.nsim),
                                     chunk=args.chunk, attrs=attrs, label="profile").chunks()
            times = dict.fromkeys(stages, 0.0)
            for ids in chunks:
                t0 = time.perf_counter()
                [gen.alm(s) for s in ids]
                t1 = time.perf_counter()
                maps = gen.draw_batch(ids, dtype=np.float32)
                t2 = time.perf_counter()
                kernels.fused_batch_tensors(maps, *statistics.kernel_arguments(footprint, thresholds))
                t3 = time.perf_counter()
                ds = spec.measure(labelled(maps, ids))
                t4 = time.perf_counter()
                table.write(ds, int(ids[0]), int(ids[-1]) + 1)
                t5 = time.perf_counter()
                for stage, dt in zip(stages, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                    times[stage] += dt
            t0 = time.perf_counter()
            pipeline.measure(Generated(gen, range(args.nsim)), Path(tmp) / f"s{rep}.zarr", spec, chunk_size=args.chunk,
                             executor=Executor(None, 1, progress=False))
            times["step"] = time.perf_counter() - t0
            if rep:
                for stage in stages:
                    stages[stage].append(times[stage] / args.nsim * 1e3)
    ms = {k: stats.median(v) for k, v in stages.items()}
    print(f"one thread, chunk {args.chunk}, {args.nsim} sims, medians of {args.repeats} (ms/sim):")
    for stage, value in ms.items():
        print(f"  {stage:40s} {value:7.2f}")
    print(f"  {'of which transforms + cast':40s} {ms['draw: alms + transforms + cast'] - ms['alms (numpy)']:7.2f}")
    print(f"  {'of which xarray layer':40s} {ms['statistics.measure (kernel + xarray)'] - ms['kernel']:7.2f}")
    rest = ms["step"] - ms["draw: alms + transforms + cast"] - ms["statistics.measure (kernel + xarray)"] \
        - ms["write (zarr, complete flags)"]
    print(f"  {'rest of the step (scheduling, creation)':40s} {rest:7.2f}")


def memory(args) -> None:
    """Peak RSS of `ensemble measure` streaming ``--memory-nsim`` sims per chunk size, each a
    first run (empty NUMBA_CACHE_DIR: compilation included)."""
    with tempfile.TemporaryDirectory(dir=args.tmp) as tmp:
        runs = Runs(Path(tmp), args.memory_nsim)
        print(f"`ensemble measure` streaming {args.memory_nsim} sims on 2 threads, first run (compilation included):")
        for chunk in args.chunks:
            with tempfile.TemporaryDirectory(dir=args.tmp) as cache:
                wall, _, rss = process(runs.command("streamed", args.memory_nsim, chunk),
                                       {**ENV, "NUMBA_CACHE_DIR": cache})
            print(f"  chunk {chunk:3d}: peak RSS {rss:5.0f} MB, {wall / args.memory_nsim * 1e3:.2f} ms/sim "
                  f"(the maps would be {args.memory_nsim * 3 * 12 * minimal.NSIDE**2 * 4 / 2**30:.1f} GB)", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nsim", type=int, default=576, help="sims of the large runs (and of the map store)")
    parser.add_argument("--small", type=int, default=64, help="sims of the small runs")
    parser.add_argument("--chunks", type=int, nargs="+", default=None, help="chunk sizes (default 8 16 32 64; "
                                                                                "--memory: 8 32 64)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--cold-repeats", type=int, default=1, help="first runs with an empty NUMBA_CACHE_DIR")
    parser.add_argument("--naive-nsim", type=int, default=16)
    parser.add_argument("--profile", action="store_true", help="ms/sim of each stage of a task instead")
    parser.add_argument("--chunk", type=int, default=16, help="chunk size of --profile")
    parser.add_argument("--memory", action="store_true", help="peak RSS of long streamed runs instead")
    parser.add_argument("--memory-nsim", type=int, default=10_000)
    parser.add_argument("--tmp", help="folder for the stores (default: the system's temporary folder)")
    args = parser.parse_args()
    args.chunks = args.chunks or ([8, 32, 64] if args.memory else [8, 16, 32, 64])
    print(describe())
    if args.profile:
        args.nsim = min(args.nsim, 128)
        profile(args)
    elif args.memory:
        memory(args)
    else:
        timings(args)


if __name__ == "__main__":
    main()
