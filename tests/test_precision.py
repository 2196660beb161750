"""Single-precision transforms: α, D and V0–V2 of the same alms within 1e-4 of double
precision; the precision is recorded in the generator's attrs, refused on append to a store of
the other precision, and set from a config's generator params."""

import numpy as np
import pytest
import xarray as xr

from ensemble import beams, config, generators, masks, pipeline, runs, statistics, store
from ensemble.compute import Executor
from ensemble.ensembles import Generated
from ensemble.store import StoreMismatch

NSIDE, LMAX = 128, 383
MEASURED = ("alpha", "D", "V0", "V1", "V2")
PER_PEAK = ("V1", "V2")
"""Compared relative to their peak over the ensemble (per unit area: their size is a convention)."""
TOLERANCE = 1e-4


def si_maps(precision: str, second_derivatives: bool = True, nside: int = NSIDE) -> generators.GaussianSI:
    """SI maps of a white spectrum (l ≥ 2) with a 1° beam; the alms do not depend on the precision."""
    lmax = 3 * nside - 1
    cl = np.ones(lmax + 1)
    cl[:2] = 0.0
    return generators.GaussianSI(cl, nside, root_seed=11, bl=beams.gaussian_beam(60.0, lmax),
                                 second_derivatives=second_derivatives, precision=precision)


def measured(precision: str, nsim: int) -> xr.Dataset:
    """MEASURED and the bin counts of sims 0..nsim−1, drawn as the stores hold them (float32),
    10 at a time, on the 78% Galactic cut at 33 thresholds in [−2, 2]."""
    gen, footprint = si_maps(precision), masks.Footprint(masks.galactic_cut(NSIDE, 12.7))
    thresholds = statistics.Thresholds.uniform(-2, 2, 33)
    return xr.concat([statistics.measure(gen.draw_batch(range(lo, min(lo + 10, nsim)), dtype=np.float32), footprint,
                                         thresholds, directions_nside=None, statistics=(*MEASURED, "bin_pixels"))
                      for lo in range(0, nsim, 10)], "sim")


@pytest.mark.parametrize("nsim", [10, pytest.param(100, marks=pytest.mark.slow)])
def test_single_precision_statistics_match_double(nsim):
    single, double = measured("single", nsim), measured("double", nsim)
    # a pixel within float32 rounding of a bin edge may change bins (as it may when double maps
    # are stored as float32): such bins are rare, differ by a pixel, and are left out below
    moved = single.bin_pixels != double.bin_pixels
    assert float(moved.mean()) < 0.01 and int(abs(single.bin_pixels - double.bin_pixels).max()) <= 2
    for name in MEASURED:
        diff = abs(single[name] - double[name])
        diff = diff.where(~moved) if "nu" in diff.dims else diff
        scale = float(abs(double[name]).max()) if name in PER_PEAK else 1.0
        assert float(diff.max()) / scale <= TOLERANCE, name


def test_precision_is_recorded_and_refused_on_append(tmp_path):
    """The precision is recorded and a store of one precision refuses maps of the other; a store
    made before the option (no precision recorded) holds double-precision maps."""
    double, single = si_maps("double", False, 16), si_maps("single", False, 16)
    assert double.attrs()["precision"] == "double" and single.attrs()["precision"] == "single"
    assert {k: v for k, v in single.attrs().items() if k != "precision"} == {
        k: v for k, v in double.attrs().items() if k != "precision"}
    executor = Executor(num_threads=1, progress=False)
    pipeline.simulate(Generated(double, range(2)), tmp_path / "maps.zarr", executor=executor)
    with pytest.raises(StoreMismatch, match="precision is 'double' in the store but the run asks for 'single'"):
        pipeline.simulate(Generated(single, range(4)), tmp_path / "maps.zarr", executor=executor)
    older = {k: v for k, v in double.attrs().items() if k != "precision"}
    store.check_attrs("an older store", older, double.attrs())
    with pytest.raises(StoreMismatch, match="precision is 'double' in the store but the run asks for 'single'"):
        store.check_attrs("an older store", older, single.attrs())
    with pytest.raises(ValueError, match=r"precision 'half', expected one of \['double', 'single'\]"):
        si_maps("half", False, 16)


@pytest.mark.parametrize("kind", ["gaussian-si", "planted", "lcdm"])
def test_precision_is_a_generator_parameter_of_a_config(kind):
    cfg = config.parse_config({"generator": {"kind": kind, "nside": 16, "params": {"precision": "single"}}}, "test")
    gen = runs.generator(cfg.generator)
    assert gen.precision == "single" and gen.draw_batch([0], dtype=np.float32).dtype == np.float32
    assert runs.generator(config.parse_config({"generator": {"kind": kind, "nside": 16}}, "test").generator
                          ).precision == "double"
    with pytest.raises(ValueError, match="precision 'half'"):
        runs.generator(config.parse_config({"generator": {"kind": kind, "nside": 16,
                                                          "params": {"precision": "half"}}}, "test").generator)
