"""The import graph: the config schema loads no numerical module."""

import subprocess
import sys


def test_config_loads_neither_numba_nor_ducc0():
    code = ("import sys, ensemble.config, ensemble.conventions; "
            "print(sorted(m for m in ('numba', 'ducc0', 'healpy', 'xarray', 'zarr') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
