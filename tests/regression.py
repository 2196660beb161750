"""The regression reference: the outputs of a small fixed run through the command line.

simulate → measure (store and stream) → infer of a planted-anisotropy ensemble, and
lookalikes → ingest → measure → infer of look-alike Planck files. :func:`outputs` returns
every number as ``{name: array}``; ``test_regression.py`` compares them bit for bit with the
reference of this machine's :func:`platform`. ``tests/data/regression.npz`` was written on an
AVX-512 machine before the workflow layer was redesigned; numpy's vectorised sin, cos, exp and
the BLAS differ in the last bits between CPU families (the D statistic and its weights inherit
them), so ``python -m tests.regression`` writes ``tests/data/regression-<platform>.npz``: the
same run on another family, which must be made from a commit that matched the first reference.
A change that alters the reference of its platform alters results.
"""

import hashlib
import sys
from pathlib import Path

import numpy as np
import xarray as xr
import yaml

DATA = Path(__file__).with_name("data")
REFERENCE = DATA / "regression.npz"

SYNTHETIC = {
    "generator": {"kind": "planted", "nside": 16, "fwhm_arcmin": 60.0, "root_seed": 3, "params": {"strength": 0.5}},
    "simulate": {"store": "maps.zarr", "sims": {"start": 0, "stop": 40}, "chunk_size": 8,
                 "observed": {"root_seed": 99, "sim": 4}},
    "measure": {"results": "results.zarr", "group": "cut", "thresholds": {"start": -1.5, "stop": 1.5, "num": 7},
                "mask": {"kind": "galactic-cut", "latitude_deg": 20.0}, "directions_nside": 2, "chunk_size": 16},
}
STREAMED = {**SYNTHETIC, "measure": {**SYNTHETIC["measure"], "source": "stream", "group": "streamed"}}
LOOKALIKE = {
    "source": {"name": "smica", "data_dir": "lookalikes"},
    "ingest": {"preparation": {"nside_out": 16, "fwhm_out_arcmin": 90.0},
               "stores": {"cmb+noise": "ingested.zarr", "noise": "noise.zarr"}},
    "measure": {"results": "ingested-results.zarr", "group": "cut", "chunk_size": 4,
                "thresholds": {"start": -1.5, "stop": 1.5, "num": 7},
                "mask": {"kind": "galactic-cut", "latitude_deg": 20.0}, "directions_nside": 2},
}
RESULT_VARS = ("alpha", "tensor", "bin_pixels", "D", "M", "axis", "f", "field_mean", "field_std")
INFERENCE_VARS = ("alpha", "trace", "D", "alpha_fisher_p", "alpha_calibrated_p", "alpha_correlation", "beta_a",
                  "beta_b")


def platform() -> str:
    """16 hex digits identifying the CPU-dependent numerics of this machine: numpy's sin, cos,
    exp, log, arccos and a BLAS matrix product on fixed inputs. Machines that agree on it
    give the same bits."""
    x = np.linspace(-10.0, 10.0, 4097)
    a = np.sin(x[:, None] * np.arange(1, 9))
    parts = (np.sin(x), np.cos(x), np.exp(x), np.log(x + 11.0), np.arccos(x / 10.0), a @ x[:8], a.T @ a)
    return hashlib.sha256(b"".join(np.ascontiguousarray(p).tobytes() for p in parts)).hexdigest()[:16]


def reference_for(name: str) -> Path:
    """The reference of platform ``name``, or the first one (:data:`REFERENCE`) if it has none."""
    keyed = DATA / f"regression-{name}.npz"
    return keyed if keyed.exists() else REFERENCE


def _digest(values: np.ndarray) -> np.ndarray:
    """sha256 of an array's bytes, as an array of 32 uint8 (maps are too large to keep)."""
    return np.frombuffer(hashlib.sha256(np.ascontiguousarray(values).tobytes()).digest(), dtype=np.uint8)


def _results(prefix: str, path: Path, group: str) -> dict:
    out = {}
    for part, names in (("sims", RESULT_VARS), ("observed", RESULT_VARS), ("inference", INFERENCE_VARS)):
        ds = xr.open_zarr(path, group=f"{group}/{part}", consolidated=False)
        for name in names:
            out[f"{prefix}/{part}/{name}"] = np.asarray(ds[name].values)
    return out


def _maps(prefix: str, path: Path) -> dict:
    ds = xr.open_zarr(path, consolidated=False)
    return {f"{prefix}/sim": ds.sim.values, f"{prefix}/maps": _digest(ds.maps.values.astype(np.float32)),
            f"{prefix}/observed": _digest(ds.observed.values.astype(np.float32))}


def outputs(workdir: Path) -> dict[str, np.ndarray]:
    """Run the fixed configs in ``workdir`` (through ``ensemble.cli.main``) and collect the numbers."""
    import os

    from ensemble import cli

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    here = os.getcwd()
    os.chdir(workdir)
    try:
        configs = {}
        for name, data in (("synthetic", SYNTHETIC), ("streamed", STREAMED), ("lookalike", LOOKALIKE)):
            configs[name] = workdir / f"{name}.yaml"
            configs[name].write_text(yaml.safe_dump(data))
        steps = [["simulate", configs["synthetic"]], ["measure", configs["synthetic"]],
                 ["infer", configs["synthetic"]], ["measure", configs["streamed"]], ["infer", configs["streamed"]],
                 ["lookalikes", "lookalikes", "--nside", "32", "--nsims", "6", "--missing-cmb", "2"],
                 ["ingest", configs["lookalike"]], ["measure", configs["lookalike"]], ["infer", configs["lookalike"]]]
        for step in steps:
            code = cli.main([*map(str, step), "--quiet"] if step[0] not in ("lookalikes",) else list(map(str, step)))
            if code != 0:
                raise RuntimeError(f"ensemble {' '.join(map(str, step))} exited with {code}")
        out = {**_maps("synthetic/maps", workdir / "maps.zarr"), **_maps("lookalike/maps", workdir / "ingested.zarr"),
               **_maps("lookalike/noise", workdir / "noise.zarr")}
        out.update(_results("synthetic", workdir / "results.zarr", "cut"))
        out.update(_results("streamed", workdir / "results.zarr", "streamed"))
        out.update(_results("lookalike", workdir / "ingested-results.zarr", "cut"))
        for path in sorted((workdir / "lookalikes").glob("*.fits")):
            out[f"lookalikes/{path.name}"] = _digest(np.frombuffer(path.read_bytes()[2880:], dtype=np.uint8))
        return out
    finally:
        os.chdir(here)


if __name__ == "__main__":
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        numbers = outputs(Path(tmp))
    path = DATA / f"regression-{platform()}.npz"
    np.savez_compressed(path, **numbers)
    print(f"{path}: {len(numbers)} arrays", file=sys.stderr)
