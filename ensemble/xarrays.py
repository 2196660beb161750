"""xarray as the project imports it (``from .xarrays import xr``), with its check for dask
arrays made lazy.

xarray asks of the data of every new variable whether it is a dask array, and its first answer
imports ``dask.array`` (0.25 s, with scipy.fft and scipy.sparse). No object is a dask array
before ``dask.array`` is imported, so here the check answers with no type until then, and with
``dask.array.Array`` from then on (xarray asks each time; code that kept an earlier answer
would keep the empty one). An xarray without this record of duck-array modules keeps its own
check."""

from __future__ import annotations

import importlib
import sys

import xarray as xr

try:
    from xarray.namedarray import pycompat
except ImportError:  # (another layout of xarray's internals: its own check)
    pycompat = None


class _LazyDask:
    """xarray's record of the dask module (its ``DuckArrayModule``), looked up when asked for."""

    available = True

    @property
    def module(self):
        return importlib.import_module("dask")

    @property
    def version(self):
        return pycompat.Version(self.module.__version__)

    @property
    def type(self) -> tuple[type, ...]:
        array = sys.modules.get("dask.array")
        return (array.Array,) if hasattr(array, "Array") else ()


if isinstance(getattr(pycompat, "_cached_duck_array_modules", None), dict):
    pycompat._cached_duck_array_modules.setdefault("dask", _LazyDask())

__all__ = ["xr"]
