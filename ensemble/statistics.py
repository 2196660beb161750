"""Labelled α and D measurements: the xarray layer over :mod:`ensemble.kernels`.

Input maps are a DataArray (or array) with dims ``(sim, field, cells)`` or ``(field, cells)``,
``field = [u, u_theta, u_phi]`` (field, ∂u/∂θ, (1/sinθ)∂u/∂φ), RING pixels. The same call
works on numpy- and dask-backed maps (chunked along ``sim``, whole maps per chunk) and gives
identical numbers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import xarray as xr

from . import kernels, sphere
from .masks import Footprint
from .provenance import provenance_attrs
from .validation import check_finite

FIELDS = ("u", "u_theta", "u_phi")


@dataclass(frozen=True)
class Thresholds:
    """Threshold bins: centres ``nu`` (strictly increasing, in units of the field's std) and
    width ``dnu``; bin i is [ν_i − Δν/2, ν_i + Δν/2)."""

    nu: tuple[float, ...]
    dnu: float

    def __post_init__(self):
        nu = np.asarray(self.nu, dtype=np.float64)
        if nu.ndim != 1 or nu.size == 0 or not np.all(np.isfinite(nu)):
            raise ValueError(f"thresholds: expected a non-empty 1-D list of finite values, got {self.nu!r}")
        if np.any(np.diff(nu) <= 0):
            raise ValueError(f"thresholds: must be strictly increasing, got {nu.tolist()}")
        if not (np.isfinite(self.dnu) and self.dnu > 0):
            raise ValueError(f"thresholds: bin width dnu must be positive, got {self.dnu!r}")
        object.__setattr__(self, "nu", tuple(float(v) for v in nu))
        object.__setattr__(self, "dnu", float(self.dnu))

    @classmethod
    def uniform(cls, start: float = -2.0, stop: float = 2.0, num: int = 33, dnu: float | None = None) -> "Thresholds":
        """``num`` centres from ``start`` to ``stop``; the bin width defaults to their spacing."""
        nu = np.linspace(start, stop, num)
        return cls(tuple(nu), dnu if dnu is not None else float((stop - start) / (num - 1)))

    @property
    def values(self) -> np.ndarray:
        return np.asarray(self.nu)


def direction_grid(nside: int = 8) -> xr.Dataset:
    """Unit vectors of a HEALPix RING grid ``(direction, xyz)`` with lon/lat (degrees)."""
    vec = sphere.pixel_vectors(nside)
    lat = np.degrees(np.arcsin(np.clip(vec[:, 2], -1, 1)))
    lon = np.degrees(np.arctan2(vec[:, 1], vec[:, 0])) % 360.0
    return xr.Dataset(
        {"vector": (("direction", "xyz"), vec)},
        coords={"direction": np.arange(len(vec)), "lon": ("direction", lon), "lat": ("direction", lat),
                "xyz": ["x", "y", "z"]},
        attrs={"grid_name": "healpix", "level": int(np.log2(nside)), "indexing_scheme": "ring"},
    )


def as_maps(maps) -> xr.DataArray:
    """Normalise maps to a DataArray ``(sim, field, cells)``."""
    if not isinstance(maps, xr.DataArray):
        arr = maps if hasattr(maps, "dask") or hasattr(maps, "chunks") else np.asarray(maps)
        dims = ("sim", "field", "cells")[3 - arr.ndim:]
        maps = xr.DataArray(arr, dims=dims)
    if maps.ndim == 2:
        maps = maps.expand_dims("sim")
    if maps.dims != ("sim", "field", "cells") or maps.sizes["field"] != 3:
        raise ValueError(
            f"maps: expected dims (sim, field=3, cells) or (field=3, cells), got {dict(maps.sizes)}"
        )
    if "sim" not in maps.coords:
        maps = maps.assign_coords(sim=np.arange(maps.sizes["sim"]))
    if "field" not in maps.coords:
        maps = maps.assign_coords(field=list(FIELDS))
    return maps


def kernel_arguments(footprint: Footprint, thresholds: Thresholds) -> tuple:
    """The arguments of :func:`ensemble.kernels.fused_batch_tensors` after the maps."""
    return *footprint.runs, footprint.weights, thresholds.values, thresholds.dnu, footprint.pixel_area


def _block_tensors(block, sims, *, footprint: Footprint, thresholds: Thresholds):
    """Kernel over a block ``(nsim, 3, npix)``; raises on invalid pixels or empty bins."""
    nu = thresholds.values
    tensor, counts, dtensor, moments = kernels.fused_batch_tensors(
        np.ascontiguousarray(block), *kernel_arguments(footprint, thresholds)
    )
    bad = moments[:, 2] > 0
    if bad.any():
        check_finite(block[bad][:, :, footprint.pixels], "maps (unmasked pixels)",
                     axes={"sim": np.asarray(sims)[bad], "field": FIELDS, "pixel": footprint.pixels})
    flat = moments[:, 1] == 0
    if flat.any():
        raise ValueError(f"maps: sim {np.asarray(sims)[flat][:10].tolist()} is constant over the mask")
    empty = counts == 0
    if empty.any():
        s, i = np.argwhere(empty)[0]
        raise ValueError(
            f"thresholds: no unmasked pixel of sim {int(sims[s])} falls in the bin ν = {nu[i]:g} ± "
            f"{thresholds.dnu / 2:g} ({int(empty.sum())} empty bins in this block); thresholds are "
            "outside the field's range (in units of its std) or the mask is too small"
        )
    return tensor, counts, dtensor, moments[:, :2]


def measure(
    maps,
    footprint: Footprint,
    thresholds: Thresholds,
    *,
    directions_nside: int | None = 8,
) -> xr.Dataset:
    """α and D of every map.

    maps: see module docstring; footprint: the mask (same Nside); thresholds: ν bins;
    directions_nside: HEALPix grid for f(n) (None: no ``f``). Returns a Dataset with
    ``alpha(sim, nu)``, ``tensor(sim, nu, component)``, ``trace(sim, nu)``, ``bin_pixels``,
    ``D(sim)``, ``M(sim, i, j)``, ``axis(sim, xyz)``, ``f(sim, direction)``, ``field_mean``,
    ``field_std``; without a ``sim`` dim if the input had none.
    """
    single = not (isinstance(maps, xr.DataArray) and "sim" in maps.dims) and np.ndim(maps) == 2
    maps = as_maps(maps)
    if maps.sizes["cells"] != footprint.mask.size:
        raise ValueError(
            f"mask {footprint.name!r} has Nside {footprint.nside} ({footprint.mask.size} pixels) but the "
            f"maps have {maps.sizes['cells']} pixels"
        )
    nnu = len(thresholds.nu)
    if maps.chunks is not None:
        maps = maps.chunk({"field": -1, "cells": -1})
    tensor, counts, dtensor, moments = xr.apply_ufunc(
        _block_tensors,
        maps,
        maps.sim,
        input_core_dims=[["field", "cells"], []],
        output_core_dims=[["nu", "component"], ["nu"], ["dcomp"], ["moment"]],
        kwargs={"footprint": footprint, "thresholds": thresholds},
        dask="parallelized",
        output_dtypes=[np.float64, np.int64, np.float64, np.float64],
        dask_gufunc_kwargs={"output_sizes": {"nu": nnu, "component": 3, "dcomp": 6, "moment": 2}},
    )
    ds = _derived(tensor, counts, dtensor, moments, directions_nside)
    ds = ds.assign_coords(
        nu=("nu", thresholds.values, {"dnu": thresholds.dnu, "units": "std of the field"}),
        component=list(kernels.TENSOR_COMPONENTS),
    )
    ds.attrs = {
        **maps.attrs,
        **footprint.attrs(),
        "nside": footprint.nside,
        "dnu": thresholds.dnu,
        "n_thresholds": nnu,
        **provenance_attrs(),
    }
    return ds.isel(sim=0, drop=True) if single else ds


def _derived(tensor, counts, dtensor, moments, directions_nside) -> xr.Dataset:
    def ufunc(func, arg, core_in, core_out, sizes=None, dtypes=(np.float64,)):
        return xr.apply_ufunc(
            func, arg, input_core_dims=[core_in], output_core_dims=core_out, dask="parallelized",
            output_dtypes=list(dtypes), dask_gufunc_kwargs={"output_sizes": sizes or {}},
        )

    alpha = ufunc(kernels.alpha_from_tensor, tensor, ["component"], [[]])
    matrix = ufunc(kernels.d_matrix, dtensor, ["dcomp"], [["i", "j"]], {"i": 3, "j": 3})
    d_value, axis = ufunc(kernels.d_statistic, matrix, ["i", "j"], [[], ["xyz"]], {"xyz": 3}, (np.float64,) * 2)
    data = {
        "alpha": alpha.assign_attrs(long_name="alpha = Lambda1/Lambda2 of the contour Minkowski tensor W1"),
        "tensor": tensor.assign_attrs(
            long_name="W1 components [a, b, c] = [sum W u_phi^2, sum W u_theta^2, sum W u_theta u_phi]",
            description="W1 = [[a, -c], [-c, b]] in the (e_theta, e_phi) basis", units="sr^(1/2)"),
        "trace": (tensor.isel(component=0) + tensor.isel(component=1)).assign_attrs(long_name="tr W1 (contour length functional)"),
        "bin_pixels": counts.assign_attrs(long_name="unmasked pixels in each threshold bin"),
        "D": d_value.assign_attrs(long_name="D = lambda_max / lambda_min of M"),
        "M": matrix.assign_attrs(long_name="D tensor M = sum w g g^T (rescaled field)"),
        "axis": axis.assign_attrs(long_name="preferred axis: eigenvector of lambda_max (headless)"),
        "field_mean": moments.isel(moment=0, drop=True).assign_attrs(long_name="mean over the mask"),
        "field_std": moments.isel(moment=1, drop=True).assign_attrs(long_name="std over the mask"),
    }
    coords = {"xyz": ["x", "y", "z"], "i": ["x", "y", "z"], "j": ["x", "y", "z"]}
    if directions_nside is not None:
        grid = direction_grid(directions_nside)
        data["f"] = xr.apply_ufunc(
            kernels.directional_function, matrix, kwargs={"directions": grid.vector.values},
            input_core_dims=[["i", "j"]], output_core_dims=[["direction"]], dask="parallelized",
            output_dtypes=[np.float64], dask_gufunc_kwargs={"output_sizes": {"direction": grid.sizes["direction"]}},
        ).assign_attrs(long_name="f(n) = n^T M n", directions_nside=directions_nside)
        coords.update({k: grid[k] for k in ("direction", "lon", "lat")})
    return xr.Dataset(data, coords=coords)
