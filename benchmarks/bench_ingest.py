"""Ingestion of FFP10-layout simulations into the three map stores (cmb+noise, cmb, noise).

Writes look-alike SMICA files (observed map, CMB and noise simulations, K_CMB, NESTED) at
``--nside`` into a temporary directory (deleted afterwards), then times, each in a fresh
process on 2 threads:

* the three stores ingested in one ``ensemble ingest`` run: one task per simulation, each
  file read once (the cmb+noise maps summed from the two parts as read);
* the same three stores in three runs, one store each (in one process): the CMB and noise files
  are read twice.

The stores get their observed maps in an untimed run first, so the timings are the cost of the
simulations. Prints wall time (interpreter start excluded) and peak RSS of each, and the ratio.

Usage: ``python benchmarks/bench_ingest.py [--nside 2048] [--nsims 2]`` (at Nside 2048 with
``--nsims 4``: about 4 min to write 7.6 GB of files, then 1–2 min per configuration).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml
from machine import describe

CHILD = """
import resource, sys, time
from ensemble import cli
start = time.perf_counter()
for config in sys.argv[1:]:
    assert cli.main(["ingest", config, "--scheduler", "threads", "--quiet"]) == 0
print(time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6, file=sys.stderr)
"""


def ingest(*configs: Path) -> tuple[float, float]:
    """Wall time (s, interpreter start excluded) and peak RSS (GB) of ``ensemble ingest`` on
    each config in turn, in one fresh process."""
    run = subprocess.run([sys.executable, "-c", CHILD, *map(str, configs)], capture_output=True, text=True)
    if run.returncode:
        raise SystemExit(f"ensemble ingest failed:\n{run.stderr}")
    seconds, peak = run.stderr.split()[-2:]
    return float(seconds), float(peak)


def write_config(path: Path, data_dir: Path, stores: dict, sims) -> Path:
    path.write_text(yaml.safe_dump({
        "source": {"name": "smica", "data_dir": str(data_dir)},
        "ingest": {"sims": sims, "preparation": {"nside_out": 128}, "stores": {k: str(v) for k, v in stores.items()}},
        "measure": {"results": str(path.with_suffix(".results.zarr"))},
    }))
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nside", type=int, default=2048, help="Nside of the files")
    parser.add_argument("--nsims", type=int, default=2, help="CMB and noise simulations")
    args = parser.parse_args()
    print(describe())
    with tempfile.TemporaryDirectory() as tmp:
        tmp, data = Path(tmp), Path(tmp) / "data"
        start = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import sys; from ensemble import lookalike; lookalike.write_lookalikes("
                        f"sys.argv[1], nside={args.nside}, nsims={args.nsims}, pipelines=('smica',), splits=False)",
                        str(data)], check=True)  # in a child: its memory must not count in the runs' peak RSS
        print(f"wrote the files (Nside {args.nside}, {args.nsims} CMB + {args.nsims} noise) in "
              f"{time.perf_counter() - start:.0f} s")
        kinds = ("cmb+noise", "cmb", "noise")
        timings = {}
        for name, groups in (("three runs, one store each", [[k] for k in kinds]), ("one run, each file read once", [kinds])):
            stores = [{k: tmp / name.split(",")[0] / f"{k}.zarr" for k in group} for group in groups]
            ingest(*(write_config(tmp / f"observed-{i}.yaml", data, s, []) for i, s in enumerate(stores)))
            timings[name] = ingest(*(write_config(tmp / f"sims-{i}.yaml", data, s, "all") for i, s in enumerate(stores)))
    print(f"three stores, {args.nsims} sims each (observed maps stored beforehand), 2 threads:")
    for name, (seconds, peak) in timings.items():
        print(f"  {name:<34} {seconds:7.1f} s  ({seconds / args.nsims:5.1f} s/sim)   peak RSS {peak:.2f} GB")
    apart, once = timings["three runs, one store each"][0], timings["one run, each file read once"][0]
    print(f"  three runs / one run               {apart / once:7.2f}x")


if __name__ == "__main__":
    main()
