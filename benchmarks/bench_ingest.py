"""Ingestion of FFP10-layout simulations into the three map stores (cmb+noise, cmb, noise).

Writes look-alike SMICA files (observed map, CMB and noise simulations, K_CMB, NESTED) at
``--nside`` into a temporary directory (deleted afterwards; with ``--data DIR``, into DIR,
kept and reused by later runs), then times, each in a fresh process on 2 threads:

* the read of each CMB and noise file (:func:`ensemble.planck.read_qu`: Q, U, as ingest reads
  them), s per file (the first read in a process also makes the cached NESTED → RING
  permutation);
* the three stores ingested in one ``ensemble ingest`` run: one task per simulation, each
  file read once and analysed once (the cmb+noise alms summed from the two parts');
* the same three stores in three runs, one store each (in one process): the CMB and noise files
  are read twice.

The stores get their observed maps in an untimed run first, so the timings are the cost of the
simulations. Prints wall and CPU time (interpreter start excluded; CPU time is the steadier on a
shared machine) and peak RSS of each: medians over ``--repeat`` runs. With ``--baseline DIR`` (a
checkout of another version, e.g. made by ``git worktree add``), every timing is made with that
version's ``ensemble`` too, interleaved with this one's on the same files, and the ratios are
printed. The files are read from the page cache when they fit in memory.

Usage: ``python benchmarks/bench_ingest.py [--nside 2048] [--nsims 2] [--repeat 1] [--data DIR]
[--baseline DIR]`` (at Nside 2048 with ``--nsims 4``: about 5 min to write 7.6 GB of files, then
about 1 min per configuration and version).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml
from machine import describe

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this version's ensemble, for the file names

READ = """
import resource, sys, time
from ensemble import planck
for path in sys.argv[1:]:
    wall, cpu = time.perf_counter(), time.process_time()
    planck.read_qu(path)
    print(time.perf_counter() - wall, time.process_time() - cpu, end=" ", file=sys.stderr)
print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, file=sys.stderr)
"""

INGEST = """
import resource, sys, time
from ensemble import cli
wall, cpu = time.perf_counter(), time.process_time()
for config in sys.argv[1:]:
    assert cli.main(["ingest", config, "--scheduler", "threads", "--quiet"]) == 0
print(time.perf_counter() - wall, time.process_time() - cpu, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6,
      file=sys.stderr)
"""

KINDS = ("cmb+noise", "cmb", "noise")
LAYOUTS = {"one run, each file read once": [KINDS], "three runs, one store each": [[k] for k in KINDS]}


def child(root: Path, code: str, *args) -> list[float]:
    """The numbers printed last on stderr by ``code`` run with ``args`` in a fresh process that
    imports ``ensemble`` from ``root``."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(root), os.environ.get("PYTHONPATH")]))}
    run = subprocess.run([sys.executable, "-c", code, *map(str, args)], capture_output=True, text=True, env=env,
                         cwd=root)  # "-c" puts the working directory first on sys.path
    if run.returncode:
        raise SystemExit(f"benchmark child ({root}) failed:\n{run.stderr}")
    return [float(x) for x in run.stderr.strip().splitlines()[-1].split()]


def write_config(path: Path, data_dir: Path, stores: dict, sims) -> Path:
    path.write_text(yaml.safe_dump({
        "source": {"name": "smica", "data_dir": str(data_dir)},
        "ingest": {"sims": sims, "preparation": {"nside_out": 128}, "stores": {k: str(v) for k, v in stores.items()}},
        "measure": {"results": str(path.with_suffix(".results.zarr"))},
    }))
    return path


def ingest(root: Path, work: Path, data: Path, groups) -> list[float]:
    """Wall time (s), CPU time (s) and peak RSS (GB) of ingesting the simulations of ``data``
    into new stores of the kinds in ``groups`` (one run per group, in one process), after an
    untimed run that stores the observed maps."""
    work.mkdir(parents=True)
    stores = [{k: work / f"{k}.zarr" for k in group} for group in groups]
    child(root, INGEST, *(write_config(work / f"observed-{i}.yaml", data, s, []) for i, s in enumerate(stores)))
    return child(root, INGEST, *(write_config(work / f"sims-{i}.yaml", data, s, "all") for i, s in enumerate(stores)))


def ensure_files(data: Path, nside: int, nsims: int) -> list[Path]:
    """The CMB and noise files of the look-alikes in ``data``, written first if missing."""
    from ensemble import planck

    files = [data / pattern.format(method="smica", k=k) for k in range(nsims)
             for pattern in (planck.CMB_PATTERN, planck.NOISE_PATTERN)]
    observed = data / planck.component_map_name("smica", nside)
    if not (observed.is_file() and all(f.is_file() for f in files)):
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import sys; from ensemble import lookalike; lookalike.write_lookalikes("
                        f"sys.argv[1], nside={nside}, nsims={nsims}, pipelines=('smica',), splits=False)",
                        str(data)], check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})  # its memory not counted
        print(f"wrote the files (Nside {nside}, {nsims} CMB + {nsims} noise) in {time.perf_counter() - start:.0f} s")
    return files


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nside", type=int, default=2048, help="Nside of the files")
    parser.add_argument("--nsims", type=int, default=2, help="CMB and noise simulations")
    parser.add_argument("--repeat", type=int, default=1, help="runs of each timing (medians)")
    parser.add_argument("--data", type=Path, help="directory of the look-alike files (kept; reused if complete)")
    parser.add_argument("--baseline", type=Path, help="a checkout of another version to time beside this one")
    args = parser.parse_args()
    print(describe())
    versions = {"this": ROOT, **({"baseline": args.baseline.resolve()} if args.baseline else {})}
    reads = {v: [] for v in versions}
    timings = {(layout, v): [] for layout in LAYOUTS for v in versions}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        data = (args.data or tmp / "data").resolve()
        files = ensure_files(data, args.nside, args.nsims)
        for rep in range(args.repeat):
            for version, root in versions.items():
                reads[version].append(child(root, READ, *files))
            for layout, groups in LAYOUTS.items():
                for version, root in versions.items():
                    work = tmp / f"{rep}-{version}-{layout.split(',')[0].replace(' ', '-')}"
                    timings[layout, version].append(ingest(root, work, data, groups))
    rows = {}  # (what, version) → (wall s, CPU s, peak RSS GB), per file or per simulation
    for version, runs in reads.items():
        wall, cpu = ([t for run in runs for t in run[j:-1:2]] for j in (0, 1))
        rows["read Q, U of one file", version] = (statistics.median(wall), statistics.median(cpu),
                                                  max(run[-1] for run in runs))
    for (layout, version), runs in timings.items():
        rows[layout, version] = (*(statistics.median(run[j] for run in runs) / args.nsims for j in (0, 1)),
                                 max(run[2] for run in runs))
    print(f"Nside {args.nside}, {args.nsims} CMB and noise sims, 2 threads, medians of {args.repeat} runs "
          "(reading: of every file; first read in a process: "
          + ", ".join(f"{v} {runs[0][0]:.2f} s" for v, runs in reads.items()) + "):")
    for (what, version), (wall, cpu, peak) in rows.items():
        unit = "file" if what.startswith("read") else "sim"
        print(f"  {what:<30} {version:<9} {wall:6.2f} s/{unit}  CPU {cpu:6.2f} s/{unit}   peak RSS {peak:.2f} GB")
    for version in versions:
        once, apart = (rows[layout, version][0] for layout in LAYOUTS)
        print(f"  three runs / one run ({version}): {apart / once:.2f}x")
    if args.baseline:
        for what in dict.fromkeys(w for w, _ in rows):
            (wall, cpu, _), (base_wall, base_cpu, _) = rows[what, "this"], rows[what, "baseline"]
            print(f"  baseline / this, {what}: {base_wall / wall:.2f}x (CPU {base_cpu / cpu:.2f}x)")

if __name__ == "__main__":
    main()
