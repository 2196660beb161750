"""Labelled measurements: the table of statistics and the xarray layer over :mod:`ensemble.kernels`.

Input maps are a DataArray with dims ``(sim, field, cell_ids)`` or ``(field, cell_ids)``
(or an array of those shapes), ``field = [u, u_theta, u_phi]`` (field, ∂u/∂θ,
(1/sinθ)∂u/∂φ) or, with second derivatives, ``+ [u_theta_theta, u_phi_phi, u_theta_phi]``
(:data:`~ensemble.conventions.ALL_FIELDS`), RING pixels. The same call works on numpy- and
dask-backed maps (chunked along ``sim``, whole maps per chunk) and gives identical numbers.

Every measured variable is an entry of :data:`STATISTICS` (a :class:`Statistic`): one fused
kernel pass per block of maps, then each entry derives its variable, in table order, from the
kernel outputs and the entries before it. Inference, queries, figures and reports read the same
table, so a new statistic is a derivation (or a kernel) plus :func:`register`. A measurement
stores a selection of the table (:func:`select`; default: the entries marked ``default``); the
kernel computes the optional sums (V0, V2) only when a selected entry requires them.

Each block is checked after the kernel; a ValueError names the map (its ``sim`` id, or "the
observed map") and what is wrong: invalid pixels, a constant map, an empty threshold bin, a
tensor W1 or M that is not positive definite, and, as the cause of the last three, a value
that is absurd for the map.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache, partial
from typing import Callable, Mapping

import numpy as np

from . import kernels, sphere
from .conventions import ALL_FIELDS, FIELDS, PIXEL_DIM, SECOND_DERIVATIVES, cell_attrs
from .masks import Footprint
from .provenance import provenance_attrs
from .validation import check_finite
from .xarrays import xr

KERNEL_INPUTS = ("w1", "counts", "dtensor", "moments", "nu", "dnu", "pixel_area", "area", "directions", "above",
                 "curvature", "patches", "local_w1", "local_qu", "local_counts", "local_dtensor", "local_above",
                 "local_curvature")
"""What a derivation reads besides the statistics before it, per block of ``nsim`` maps:
``w1 (nsim, nnu, 3)`` the W1 components [a, b, c] of :mod:`ensemble.kernels`, ``counts
(nsim, nnu)`` unmasked pixels per threshold bin, ``dtensor (nsim, 6)`` the D tensor,
``moments (nsim, 2)`` the field's mean and std over the mask, ``nu (nnu,)`` the bin centres,
``dnu`` their width, ``pixel_area`` and ``area`` (the unmasked solid angle A), in sr; the
optional inputs, present when a measured statistic requires them: ``directions (ndir, 3)``
unit vectors (when measured with directions), ``above (nsim, nnu)`` the unmasked pixels with
rescaled value ≥ ν and ``curvature (nsim, nnu)`` ΔΩ/Δν Σ_bin κ|∇u| (sr, the V2 sums of
:func:`ensemble.kernels.fused_map_tensors`); ``patches`` (a :class:`~ensemble.patches.Layout`,
when measured with patches) and then the same sums per patch: ``local_w1 (nsim, npatch, nnu,
3)``, ``local_qu (nsim, npatch, nnu, 2)`` the traceless part of W1 in the frame transported
to the patch centre, ``local_counts``, ``local_dtensor (nsim, npatch, 6)``, ``local_above``
and ``local_curvature`` (with ``above`` and ``curvature``)."""

OPTIONAL_INPUTS = ("directions", "above", "curvature", "patches")
"""The inputs a statistic may require (:attr:`Statistic.requires`)."""

KERNEL_OUTPUTS = {"above": 1, "curvature": 2}
"""The optional kernel sums and the ``functionals`` level of
:func:`ensemble.kernels.fused_batch_tensors` that computes them."""

SIZES = {"component": 3, "i": 3, "j": 3, "xyz": 3}
"""Sizes of the fixed dims (``nu``, ``direction`` and ``patch`` follow the thresholds,
directions and patches)."""

SINGULAR = 1e-12
"""A tensor whose smallest to largest eigenvalue ratio is at most this is not positive definite."""

ABSURD = 1e3
"""A value farther than this many robust standard deviations (1.4826 × MAD) from the field's
median over the mask is absurd for the map."""


@dataclass(frozen=True)
class Statistic:
    """One measured variable.

    name: the variable; dims: its dims besides ``sim``; derive: ``derive(values) -> array
    (nsim, *dims)`` from ``values``, the :data:`KERNEL_INPUTS` and the statistics before it
    (numpy arrays with a leading sim axis); tail: the p-value tail of the inference (``"lower"``:
    a simulation below the data, ``"upper"``: above, ``"two-sided"``: as far from the middle,
    either way) or None (not inferred); fields: the map
    fields it reads; label: its axis label in figures (TeX); combine: also combine its
    per-threshold p-values (Fisher, calibrated) and correlate its thresholds; beta: also fit a
    Beta distribution per threshold (values in (0, 1]; one entry at most); requires: optional
    inputs it needs (:data:`OPTIONAL_INPUTS`): the kernel computes ``above`` and ``curvature``
    when a measured statistic requires them, ``directions`` is given by the measurement (without
    it the statistic is not measured), and so is ``patches``; sizes: sizes of dims of its own;
    default: measured unless a measurement selects the statistics (:func:`select`). A
    statistic with the dim ``patch`` is local: inferred per patch and over the whole sky
    (:func:`ensemble.inference.local_inference`).
    """

    name: str
    dims: tuple[str, ...]
    derive: Callable[[dict], np.ndarray]
    tail: str | None = None
    fields: tuple[str, ...] = FIELDS
    long_name: str = ""
    attrs: Mapping[str, str] = field(default_factory=dict)
    label: str = ""
    dtype: type = np.float64
    combine: bool = False
    beta: bool = False
    requires: tuple[str, ...] = ()
    sizes: Mapping[str, int] = field(default_factory=dict)
    default: bool = True

    def __post_init__(self):
        if self.name in KERNEL_INPUTS:
            raise ValueError(f"statistic {self.name!r}: the name of a kernel input {KERNEL_INPUTS}")
        if self.tail not in (None, "lower", "upper", "two-sided"):
            raise ValueError(f"statistic {self.name!r}: tail {self.tail!r}, expected 'lower', 'upper', 'two-sided' "
                             "or None")
        if not set(self.fields) <= set(ALL_FIELDS):
            raise ValueError(f"statistic {self.name!r}: fields {self.fields}, expected some of {ALL_FIELDS}")
        if not set(self.requires) <= set(OPTIONAL_INPUTS):
            raise ValueError(f"statistic {self.name!r}: requires {self.requires}, expected some of {OPTIONAL_INPUTS}")
        unsized = [d for d in self.dims if d not in (*SIZES, "nu", "direction", "patch", *self.sizes)]
        if unsized:
            raise ValueError(f"statistic {self.name!r}: dims {unsized} need their sizes")
        if (self.combine or self.beta) and "nu" not in self.dims:
            raise ValueError(f"statistic {self.name!r}: combining or fitting thresholds needs the dim 'nu'")
        if (self.combine or self.beta) and self.tail is None:
            raise ValueError(f"statistic {self.name!r}: combining or fitting needs a p-value tail")


STATISTICS: dict[str, Statistic] = {}
"""The measured statistics by name, in the order they are derived and stored."""


def register(stat: Statistic) -> Statistic:
    """Add ``stat`` to the end of :data:`STATISTICS`; ValueError if its name is taken or a
    second entry asks for a Beta fit."""
    if stat.name in STATISTICS:
        raise ValueError(f"statistic {stat.name!r} is already registered")
    if stat.beta and any(s.beta for s in STATISTICS.values()):
        raise ValueError(f"statistic {stat.name!r}: only one statistic has a Beta fit")
    STATISTICS[stat.name] = stat
    return stat


def inferred() -> list[Statistic]:
    """The statistics with a p-value tail, in table order."""
    return [s for s in STATISTICS.values() if s.tail is not None]


def select(names=None, patches: bool | None = False) -> tuple[str, ...]:
    """The names of a selection of statistics in table order: ``names`` (any order), or by
    default every entry marked ``default`` (the local ones, which require patches, only if
    ``patches``); ValueError naming an unknown one, a local one without ``patches``, or
    ``patches`` with no local one (``patches`` None: either is allowed)."""
    if names is None:
        return tuple(s.name for s in STATISTICS.values()
                     if s.default and (patches is not False or "patches" not in s.requires))
    unknown = [n for n in names if n not in STATISTICS]
    if unknown:
        raise ValueError(f"unknown statistics {unknown}; the table holds {list(STATISTICS)}")
    local = [n for n in names if "patches" in STATISTICS[n].requires]
    if patches is not None and local and not patches:
        raise ValueError(f"the local statistics {local} need patches (measure.patches in the config)")
    if patches and not local:
        raise ValueError(f"statistics {list(names)}: none is local, so the patches would measure nothing; add one of "
                         f"{[s.name for s in STATISTICS.values() if 'patches' in s.requires]}, or remove the patches")
    return tuple(n for n in STATISTICS if n in set(names))


def fields_needed(names) -> tuple[str, ...]:
    """The map fields the statistics ``names`` read: :data:`FIELDS`, or
    :data:`~ensemble.conventions.ALL_FIELDS` if one of them reads a second derivative."""
    read = {f for n in names for f in STATISTICS[n].fields}
    return ALL_FIELDS if read & set(SECOND_DERIVATIVES) else FIELDS


def _alpha(v):
    return kernels.alpha_from_tensor(v["w1"])


def _tensor(v):
    return v["w1"]


def _trace(v):
    return v["w1"][..., 0] + v["w1"][..., 1]


def _bin_pixels(v):
    return v["counts"]


def _d_matrix(v):
    return kernels.d_matrix(v["dtensor"])


def _d(v):
    return kernels.d_statistic(_d_matrix(v))[0]


def _axis(v):
    return kernels.d_statistic(v["M"])[1]


def _f(v):
    return kernels.directional_function(v["M"], v["directions"])


def _field_mean(v):
    return v["moments"][:, 0]


def _field_std(v):
    return v["moments"][:, 1]


def _v0(v):
    return v["above"] * (v["pixel_area"] / v["area"])


def _v1(v):
    return _trace(v) * (4.0 * np.pi / v["area"])


def _v2(v):
    return v["curvature"] / (2.0 * np.pi * v["area"])


def _patch_area(v):
    """Unmasked solid angle of every patch ``(npatch, 1)`` (sr)."""
    return (v["patches"].pixels * v["pixel_area"])[:, None]


def _alpha_local(v):
    with np.errstate(invalid="ignore", divide="ignore"):
        return kernels.alpha_from_tensor(v["local_w1"])


def _alpha_transported(v):
    trace = v["local_w1"][..., 0] + v["local_w1"][..., 1]
    root = np.hypot(v["local_qu"][..., 0], v["local_qu"][..., 1])
    with np.errstate(invalid="ignore", divide="ignore"):
        return (trace - root) / (trace + root)


def _tensor_local(v):
    return v["local_w1"]


def _d_local(v):
    frames = v["patches"].tangent_frames
    tangent = np.einsum("pia,...pij,pjb->...pab", frames, kernels.d_matrix(v["local_dtensor"]), frames)
    evals = np.linalg.eigvalsh(tangent)
    return evals[..., 1] / evals[..., 0]


def _v0_local(v):
    return v["local_above"] * v["pixel_area"] / _patch_area(v)


def _v1_local(v):
    return (v["local_w1"][..., 0] + v["local_w1"][..., 1]) * 4.0 * np.pi / _patch_area(v)


def _v2_local(v):
    return v["local_curvature"] / (2.0 * np.pi * _patch_area(v))


for _stat in (
    Statistic("alpha", ("nu",), _alpha, tail="lower", combine=True, beta=True, label=r"$\alpha$",
              long_name="alpha = Lambda1/Lambda2 of the contour Minkowski tensor W1"),
    Statistic("tensor", ("nu", "component"), _tensor, label="W1",
              long_name="W1 components [a, b, c] = [sum W u_phi^2, sum W u_theta^2, sum W u_theta u_phi]",
              attrs={"description": "W1 = [[a, -c], [-c, b]] in the (e_theta, e_phi) basis", "units": "sr^(1/2)"}),
    Statistic("trace", ("nu",), _trace, tail="lower", label=r"tr $W_1$", long_name="tr W1 (contour length functional)"),
    Statistic("bin_pixels", ("nu",), _bin_pixels, dtype=np.int64, label="pixels",
              long_name="unmasked pixels in each threshold bin"),
    Statistic("D", (), _d, tail="upper", label=r"$\mathcal{D}$", long_name="D = lambda_max / lambda_min of M"),
    Statistic("M", ("i", "j"), _d_matrix, label="M", long_name="D tensor M = sum w g g^T (rescaled field)"),
    Statistic("axis", ("xyz",), _axis, label="axis", long_name="preferred axis: eigenvector of lambda_max (headless)"),
    Statistic("f", ("direction",), _f, requires=("directions",), label=r"$f(n)$", long_name="f(n) = n^T M n"),
    Statistic("field_mean", (), _field_mean, fields=("u",), label="mean", long_name="mean over the mask"),
    Statistic("field_std", (), _field_std, fields=("u",), label="std", long_name="std over the mask"),
    Statistic("V0", ("nu",), _v0, tail="two-sided", combine=True, fields=("u",), requires=("above",), default=False,
              label=r"$V_0$", long_name="V0: unmasked area fraction with u >= nu (the bin centre)"),
    Statistic("V1", ("nu",), _v1, tail="two-sided", combine=True, default=False, label=r"$V_1$",
              long_name="V1: contour length per unit area / 4 in the bin (tr W1 * 4 pi / A)"),
    Statistic("V2", ("nu",), _v2, tail="two-sided", combine=True, fields=ALL_FIELDS, requires=("curvature",),
              default=False, label=r"$V_2$",
              long_name="V2: integrated geodesic curvature of the contours per unit area / 2 pi in the bin"),
    Statistic("alpha_local", ("patch", "nu"), _alpha_local, tail="lower", requires=("patches",),
              label=r"$\alpha$ (patch)", long_name="alpha of each patch's W1, summed in the local (e_theta, e_phi) frames"),
    Statistic("alpha_transported", ("patch", "nu"), _alpha_transported, tail="lower", requires=("patches",),
              label=r"$\alpha_\parallel$ (patch)",
              long_name="alpha of each patch's W1, every pixel's tensor parallel-transported to the patch centre"),
    Statistic("tensor_local", ("patch", "nu", "component"), _tensor_local, requires=("patches",),
              default=False, label="W1 (patch)", long_name="W1 components [a, b, c] of each patch (local frames)",
              attrs={"units": "sr^(1/2)"}),
    Statistic("D_local", ("patch",), _d_local, tail="upper", requires=("patches",), label=r"$\mathcal{D}$ (patch)",
              long_name="D of each patch: ratio of the eigenvalues of its M projected on the tangent plane at its centre"),
    Statistic("V0_local", ("patch", "nu"), _v0_local, tail="two-sided", fields=("u",), requires=("patches", "above"),
              default=False, label=r"$V_0$ (patch)", long_name="V0 of each patch (area fraction of the patch)"),
    Statistic("V1_local", ("patch", "nu"), _v1_local, tail="two-sided", requires=("patches",), default=False,
              label=r"$V_1$ (patch)", long_name="V1 of each patch (per unit area of the patch)"),
    Statistic("V2_local", ("patch", "nu"), _v2_local, tail="two-sided", fields=ALL_FIELDS,
              requires=("patches", "curvature"), default=False, label=r"$V_2$ (patch)",
              long_name="V2 of each patch (per unit area of the patch)"),
):
    register(_stat)


NU_TOLERANCE = 1e-9
"""How far beyond its ends a range of thresholds still takes one: thresholds made by
``linspace`` miss round numbers by rounding (1.2000000000000002)."""


def nu_window(lo: float | None, hi: float | None) -> slice:
    """The label slice of the thresholds in [lo, hi] (either end None: open), ends included
    within :data:`NU_TOLERANCE`."""
    return slice(None if lo is None else lo - NU_TOLERANCE, None if hi is None else hi + NU_TOLERANCE)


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


@lru_cache(maxsize=8)
def _directions(nside: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors ``(ndir, 3)`` of the HEALPix RING grid and their lon, lat (degrees),
    read-only (shared by every measurement)."""
    vec = sphere.pixel_vectors(nside)
    lat = np.degrees(np.arcsin(np.clip(vec[:, 2], -1, 1)))
    lon = np.degrees(np.arctan2(vec[:, 1], vec[:, 0])) % 360.0
    for a in (vec, lon, lat):
        a.flags.writeable = False
    return vec, lon, lat


def _direction_coords(nside: int) -> dict:
    """The coordinates of dim ``direction``: pixel ids (with their xdggs attributes), lon, lat
    (copies: a result's arrays are its own)."""
    vec, lon, lat = _directions(nside)
    return {"direction": ("direction", np.arange(len(vec)), cell_attrs(nside)), "lon": ("direction", lon.copy()),
            "lat": ("direction", lat.copy())}


def direction_grid(nside: int = 8) -> xr.Dataset:
    """Unit vectors of a HEALPix RING grid ``(direction, xyz)`` with lon/lat (degrees)."""
    return xr.Dataset({"vector": (("direction", "xyz"), _directions(nside)[0].copy())},
                      coords={**_direction_coords(nside), "xyz": ["x", "y", "z"]})


def as_maps(maps, names=None) -> xr.DataArray:
    """Maps as a DataArray ``(sim, field, cell_ids)`` holding the fields the statistics
    ``names`` read (:func:`fields_needed`; default selection if None), taken by label from a
    ``field`` coordinate in any order, else by position (3 fields: :data:`FIELDS`, 6:
    :data:`~ensemble.conventions.ALL_FIELDS`), and ``sim`` ids (positions where the input has
    no ``sim`` coordinate)."""
    names = select(names, patches=None)
    fields = fields_needed(names)
    expected = f"(sim, field={len(fields)}, {PIXEL_DIM}) or (field={len(fields)}, {PIXEL_DIM})"
    if not isinstance(maps, xr.DataArray):
        arr = maps if hasattr(maps, "dask") or hasattr(maps, "chunks") else np.asarray(maps)
        if arr.ndim not in (2, 3):
            raise ValueError(f"maps: expected an array {expected}, got shape {arr.shape}")
        maps = xr.DataArray(arr, dims=("sim", "field", PIXEL_DIM)[3 - arr.ndim:])
    if maps.ndim == 2:
        maps = maps.expand_dims("sim")
    if set(maps.dims) != {"sim", "field", PIXEL_DIM} or (
            "field" not in maps.coords and maps.sizes["field"] not in (len(FIELDS), len(ALL_FIELDS))):
        raise ValueError(f"maps: expected dims {expected}, got {dict(maps.sizes)}")
    maps = maps.transpose("sim", "field", PIXEL_DIM)
    held = maps.field.values.tolist() if "field" in maps.coords else list(ALL_FIELDS[:maps.sizes["field"]])
    if held != list(fields):
        missing = [f for f in fields if f not in held]
        if missing:
            users = [n for n in names if set(missing) & set(STATISTICS[n].fields)]
            raise ValueError(f"maps: no field {missing} (fields {held}); needed by {users}")
        maps = maps.assign_coords(field=held).sel(field=list(fields))
    ids = {} if "sim" in maps.coords else {"sim": np.arange(maps.sizes["sim"])}
    return maps.assign_coords(field=list(fields), **ids)


def kernel_arguments(footprint: Footprint, thresholds: Thresholds) -> tuple:
    """The arguments of :func:`ensemble.kernels.fused_batch_tensors` after the maps."""
    return *footprint.runs, footprint.weights, thresholds.values, thresholds.dnu, footprint.pixel_area


def _absurd(values: np.ndarray, pixels: np.ndarray) -> str | None:
    """The most extreme value of the fields ``(nf, n)`` at ``pixels`` as ``"absurd value …"``
    if it lies beyond :data:`ABSURD` robust standard deviations from its field's median, else
    None."""
    worst = (ABSURD, None)
    for name, x in zip(ALL_FIELDS, np.asarray(values, dtype=np.float64)):
        dev = np.abs(x - np.median(x))
        scale = 1.4826 * np.median(dev) or x.std()
        k = int(np.argmax(dev))
        if scale > 0 and dev[k] > worst[0] * scale:
            worst = (dev[k] / scale, f"absurd value {name} = {x[k]:.3g} at pixel {int(pixels[k])} "
                                     f"({dev[k] / scale:.2g} × the field's robust std over the mask)")
    return worst[1]


def _name(sims, k: int, single: bool, what: str | None) -> str:
    """How errors name map ``k`` of a block of maps with ids ``sims``."""
    if single:
        return what or "the observed map"
    return f"{what}, sim {sims[k]}" if what else f"sim {sims[k]}"


def _check(block, sims, single: bool, what: str | None, outputs: tuple, footprint: Footprint,
           thresholds: Thresholds) -> None:
    """ValueError naming the first map of a block whose kernel ``outputs`` are not valid."""
    tensor, counts, dtensor, moments = outputs[:4]
    sims = np.asarray(sims).tolist()
    bad = moments[:, 2] > 0
    if bad.any():
        values = block[bad][:, :, footprint.pixels]
        axes = {"field": ALL_FIELDS[:block.shape[1]], "pixel": footprint.pixels}
        if single:
            check_finite(values[0], f"{_name(sims, 0, single, what)} (unmasked pixels)", axes=axes)
        check_finite(values, f"{what or 'maps'} (unmasked pixels)",
                     axes={"sim": np.asarray(sims)[bad], **axes})
    flat = np.flatnonzero(moments[:, 1] == 0)
    if flat.size:
        raise ValueError(f"{_name(sims, flat[0], single, what)} is constant over the mask"
                         + _also([_name(sims, k, single, what) for k in flat[1:11]]))
    with np.errstate(invalid="ignore", divide="ignore"):
        alpha = kernels.alpha_from_tensor(tensor)
    evals = np.linalg.eigvalsh(kernels.d_matrix(dtensor))
    bad_m = ~(evals[:, 0] > SINGULAR * evals[:, 2])
    bad_w1 = (counts > 0) & ~((alpha > SINGULAR) & (alpha <= 1.0))
    empty = counts == 0
    failed = bad_m | bad_w1.any(axis=1) | empty.any(axis=1)
    if not failed.any():
        return
    s = int(np.argmax(failed))
    nu = thresholds.values
    if bad_m[s]:
        problem = f"the D tensor M is not positive definite (eigenvalues {np.array2string(evals[s], precision=3)})"
        hint = "the map's gradients are degenerate"
    elif bad_w1[s].any():
        i = int(np.argmax(bad_w1[s]))
        problem = (f"the contour Minkowski tensor W1 is not positive definite at ν = {nu[i]:g} "
                   f"(alpha = {alpha[s, i]:.3g}, {int(counts[s, i])} pixels in the bin)")
        hint = "too few pixels in the bin, or degenerate gradients"
    else:
        i = int(np.argmax(empty[s]))
        problem = (f"no unmasked pixel falls in the threshold bin ν = {nu[i]:g} ± {thresholds.dnu / 2:g} "
                   f"({int(empty[s].sum())} of {nu.size} bins empty)")
        hint = "thresholds are outside the field's range (in units of its std) or the mask is too small"
    cause = _absurd(block[s][:, footprint.pixels], footprint.pixels)
    raise ValueError(f"{_name(sims, s, single, what)}: {problem}; {cause or hint}"
                     + _also([_name(sims, k, single, what) for k in np.flatnonzero(failed)[1:11]]))


def _also(names: list[str]) -> str:
    return f" (also {', '.join(names)})" if names else ""


def _measure_block(block, sims, *, footprint: Footprint, thresholds: Thresholds, context: dict,
                   sums: tuple[str, ...], stats: tuple[Statistic, ...], measured: tuple[str, ...],
                   what: str | None, single: bool) -> tuple:
    """The kernel over a block ``(nsim, nf, npix)`` with the optional ``sums``
    (:data:`KERNEL_OUTPUTS`), checked; every statistic of ``stats`` derived, those named in
    ``measured`` returned (the one array if only one)."""
    level = max((KERNEL_OUTPUTS[k] for k in sums), default=0)
    outputs = kernels.fused_batch_tensors(np.ascontiguousarray(block), *kernel_arguments(footprint, thresholds),
                                          level, context.get("patches"))
    _check(block, sims, single, what, outputs, footprint, thresholds)
    tensor, counts, dtensor, moments, above, curvature, local = outputs
    optional = {"above": above, "curvature": curvature}
    values = {"w1": tensor, "counts": counts, "dtensor": dtensor, "moments": moments[:, :2], **context,
              **{k: optional[k] for k in sums}}
    if local is not None:
        ltensor, lqu, lcounts, ldtensor, labove, lcurvature = local
        values.update(local_w1=ltensor, local_qu=lqu, local_counts=lcounts, local_dtensor=ldtensor,
                      **{f"local_{k}": {"above": labove, "curvature": lcurvature}[k] for k in sums})
    for stat in stats:
        values[stat.name] = np.asarray(stat.derive(values), dtype=stat.dtype)
    out = tuple(values[name] for name in measured)
    return out if len(out) > 1 else out[0]  # one output is one array for apply_ufunc


def measure(
    maps,
    footprint: Footprint,
    thresholds: Thresholds,
    *,
    directions_nside: int | None = 8,
    what: str | None = None,
    statistics=None,
    patches=None,
) -> xr.Dataset:
    """The statistics ``statistics`` of :data:`STATISTICS` (names; default :func:`select`) of
    every map.

    maps: see module docstring; footprint: the mask (same Nside); thresholds: ν bins;
    directions_nside: HEALPix grid for f(n) (None: no ``f``); what: how errors name the maps
    (default: "the observed map" for one map; "sim <id>" for the maps of a batch, prefixed by
    ``what`` if given); patches: a :class:`~ensemble.patches.Patches` scheme for the local
    statistics (None: none measured). Returns a Dataset with, by default, ``alpha(sim, nu)``,
    ``tensor(sim, nu, component)``, ``trace(sim, nu)``, ``bin_pixels``, ``D(sim)``, ``M(sim, i,
    j)``, ``axis(sim, xyz)``, ``f(sim, direction)``, ``field_mean``, ``field_std``, with patches
    ``alpha_local(sim, patch, nu)``, ``alpha_transported(sim, patch, nu)``, ``D_local(sim,
    patch)``, and any registered default statistic (``V0``, ``V1``, ``V2``, ``V0_local``, …
    when selected); without a ``sim`` dim if the input had none.
    """
    single = np.ndim(maps) == 2
    names = select(statistics, patches is not None)
    maps = as_maps(maps, names)
    if maps.sizes[PIXEL_DIM] != footprint.mask.size:
        raise ValueError(
            f"mask {footprint.name!r} has Nside {footprint.nside} ({footprint.mask.size} pixels) but the "
            f"maps have {maps.sizes[PIXEL_DIM]} pixels"
        )
    context = {"nu": thresholds.values, "dnu": thresholds.dnu, "pixel_area": footprint.pixel_area,
               "area": footprint.pixels.size * footprint.pixel_area}
    coords = {"nu": ("nu", thresholds.values, {"dnu": thresholds.dnu, "units": "std of the field"}),
              "component": list(kernels.TENSOR_COMPONENTS), "xyz": ["x", "y", "z"], "i": ["x", "y", "z"],
              "j": ["x", "y", "z"]}
    sizes = {**SIZES, "nu": len(thresholds.nu)}
    if directions_nside is not None:
        context["directions"] = _directions(directions_nside)[0]
        sizes["direction"] = context["directions"].shape[0]
        coords.update(_direction_coords(directions_nside))
    if patches is not None:
        layout = context["patches"] = patches.layout(footprint)
        sizes["patch"] = layout.size
        coords.update(patch=("patch", layout.ids, {"long_name": "patch (coarse pixel or centre index)"}),
                      patch_lon=("patch", layout.lon), patch_lat=("patch", layout.lat),
                      patch_pixels=("patch", layout.pixels), patch_fraction=("patch", layout.fraction))
    sums = tuple(k for k in KERNEL_OUTPUTS if any(k in STATISTICS[n].requires for n in names))
    derived = tuple(s for s in STATISTICS.values() if set(s.requires) <= {*context, *sums})
    stats = tuple(s for s in derived if s.name in names)
    if not stats:  # a selection of f alone, without directions
        raise ValueError(f"nothing to measure: the statistics {list(names)} need directions (directions_nside is "
                         "None; measure.directions_nside in the config)")
    block = partial(_measure_block, footprint=footprint, thresholds=thresholds, context=context, sums=sums,
                    stats=derived, measured=tuple(s.name for s in stats), what=what, single=single)
    if maps.chunks is None:  # numpy: the kernel at once (apply_ufunc's objects took 2/3 of the kernel's time)
        values = block(maps.values, maps.sim.values)
    else:
        outputs = xr.apply_ufunc(
            block,
            maps.chunk({"field": -1, PIXEL_DIM: -1}),
            maps.sim,
            input_core_dims=[["field", PIXEL_DIM], []],
            output_core_dims=[list(s.dims) for s in stats],
            dask="parallelized",
            output_dtypes=[s.dtype for s in stats],
            dask_gufunc_kwargs={"output_sizes": {d: {**sizes, **s.sizes}[d] for s in stats for d in s.dims}},
        )
        values = tuple(out.data for out in (outputs if isinstance(outputs, tuple) else (outputs,)))
    values = values if isinstance(values, tuple) else (values,)  # one statistic: one array
    dims = {d for s in stats for d in s.dims}
    ds = xr.Dataset(
        {s.name: (("sim", *s.dims), v, {"long_name": s.long_name, **s.attrs}) for s, v in zip(stats, values)},
        coords={**{k: c.variable for k, c in maps.coords.items() if set(c.dims) <= {"sim"}},
                **{k: c for k, c in coords.items() if (c[0] if isinstance(c, tuple) else k) in dims}},
    )
    ds.attrs = {
        **maps.attrs,
        **footprint.attrs(),
        **(patches.attrs() if patches is not None else {}),
        "nside": footprint.nside,
        "dnu": thresholds.dnu,
        "n_thresholds": len(thresholds.nu),
        **provenance_attrs(),
    }
    return ds.isel(sim=0, drop=True) if single else ds
