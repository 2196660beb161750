"""The import graph: the config schema loads no numerical module."""

import subprocess
import sys


def test_config_loads_neither_numba_nor_ducc0():
    code = ("import sys, ensemble.config, ensemble.conventions; "
            "print(sorted(m for m in ('numba', 'ducc0', 'healpy', 'xarray', 'zarr') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_the_project_imports_xarray_through_its_module():
    """Every module gets xarray from ``ensemble.xarrays``, so that its lazy check for dask
    arrays is in place before any xarray object is made."""
    from pathlib import Path

    import ensemble

    direct = [p.name for p in Path(ensemble.__file__).parent.glob("*.py")
              if p.name != "xarrays.py" and ("import xarray" in p.read_text() or "from xarray" in p.read_text())]
    assert direct == []


MEASURE_THEN_DASK = """
import sys, tempfile
import numpy as np
from ensemble import generators, kernels, masks, pipeline, statistics
from ensemble.compute import Executor
from ensemble.ensembles import Generated
from ensemble.measurement import MeasurementSpec
spec = MeasurementSpec(masks.Footprint.full_sky(16), statistics.Thresholds.uniform(-1, 1, 5), directions_nside=2)
spec.template(16)
print(len(kernels.fused_map_tensors.signatures))
gen = generators.GaussianSI(generators.toy_spectrum(47), 16, root_seed=1)
with tempfile.TemporaryDirectory() as tmp:
    pipeline.measure(Generated(gen, range(4), (gen, 99)), tmp + "/r.zarr", spec, executor=Executor(None, 2, progress=False))
print("dask.array" in sys.modules)
import dask.array as da
from ensemble.xarrays import xr
lazy = xr.DataArray(da.zeros(4, chunks=2))
masked = xr.DataArray(da.ma.masked_array(da.arange(4.0, chunks=2), mask=[True, False, False, True]))
print(lazy.chunks, masked.values.tolist())
"""


def test_a_measure_imports_no_dask_array_and_dask_arrays_are_still_recognised():
    """A streamed measure loads no kernel for its table's template and never imports
    dask.array; once imported, xarray sees dask arrays (lazy, and masked values as NaN)."""
    out = subprocess.run([sys.executable, "-c", MEASURE_THEN_DASK], capture_output=True, text=True, check=True)
    assert out.stdout.split("\n")[:3] == ["0", "False", "((2, 2),) [nan, 1.0, 2.0, nan]"]
