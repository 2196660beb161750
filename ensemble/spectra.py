"""Angular power spectra from text files, the embedded Planck 2018 ΛCDM model, and the ΛCDM
T, E and B generators built from it.

File layout read by :func:`load_spectrum`: whitespace-separated columns, one row per
multipole, the first column the multipole ``L`` (consecutive integers). Column names come
from a header line, either uncommented (the official Planck ``COM_PowerSpect_CMB-*.txt``
files: ``L TT TE EE BB PP``) or the last ``#`` comment line before the data (as written by
``numpy.savetxt``).
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path

import numpy as np

from .beams import gaussian_beam
from .conventions import SKY_FIELDS
from .generators import GaussianSI, PlantedAnisotropy, toy_spectrum

UNITS = {"uK2": 1.0, "K2": 1e12}
KINDS = ("Dl", "Cl")
PLANCK2018_FILE = "planck2018_lcdm_cls.txt"


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_table(path: Path) -> tuple[list[str], np.ndarray]:
    """Column names and the numeric rows ``(nrow, ncol)`` of a spectrum file."""
    names: list[str] = []
    rows: list[list[float]] = []
    for line in path.read_text().splitlines():
        text = line.strip()
        if not text:
            continue
        if text.startswith("#"):
            if not rows:
                names = text.lstrip("#").split()
            continue
        tokens = text.split()
        if all(_is_number(t) for t in tokens):
            rows.append([float(t) for t in tokens])
        elif not rows:
            names = tokens
        else:
            raise ValueError(f"{path}: non-numeric data line {line!r}")
    if not rows:
        raise ValueError(f"{path}: no data rows")
    if len({len(r) for r in rows}) != 1:
        raise ValueError(f"{path}: rows have different numbers of columns")
    table = np.array(rows)
    if len(names) != table.shape[1]:
        raise ValueError(
            f"{path}: no header naming the {table.shape[1]} columns (last header line found: {names})"
        )
    return names, table


def load_spectrum(
    path,
    column: str = "EE",
    kind: str = "Dl",
    units: str = "uK2",
    lmin: int = 0,
    lmax: int | None = None,
) -> np.ndarray:
    """C_l in μK², ``(lmax+1,)`` indexed from l = 0, from column ``column`` of ``path``.

    kind: ``"Dl"`` if the column holds l(l+1)C_l/2π, ``"Cl"`` if C_l; units: ``"uK2"`` or
    ``"K2"``. Multipoles below the first row and below ``lmin`` are zero (so is l = 0 for D_l);
    ``lmax`` (default: the last row) truncates, and must not exceed the file's.
    """
    path = Path(path)
    if units not in UNITS:
        raise ValueError(f"{path}: column {column!r}: unknown units {units!r} (expected one of {list(UNITS)})")
    if kind not in KINDS:
        raise ValueError(f"{path}: column {column!r}: unknown kind {kind!r} (expected one of {list(KINDS)})")
    names, table = _read_table(path)
    lookup = {n.upper(): i for i, n in enumerate(names)}
    if column.upper() not in lookup:
        raise KeyError(f"{path}: no column {column!r} (columns: {names})")
    ell = table[:, 0]
    if np.any(ell != np.round(ell)) or ell[0] < 0:
        raise ValueError(f"{path}: column {names[0]!r} (multipole) must hold non-negative integers")
    if np.any(np.diff(ell) <= 0):
        raise ValueError(f"{path}: column {names[0]!r} (multipole) is not increasing")
    if np.any(np.diff(ell) != 1):
        raise ValueError(f"{path}: column {names[0]!r} (multipole) has gaps; one row per l is required")
    last = int(ell[-1])
    lmax = last if lmax is None else int(lmax)
    if lmax > last:
        raise ValueError(f"{path}: column {column!r} ends at l = {last}, below the requested lmax {lmax}")
    values = table[:, lookup[column.upper()]] * UNITS[units]
    cl = np.zeros(last + 1)
    cl[int(ell[0]):] = values
    if kind == "Dl":
        ls = np.arange(last + 1, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            cl = np.where(ls > 0, 2.0 * np.pi * cl / (ls * (ls + 1.0)), 0.0)
    cl[: max(int(lmin), 0)] = 0.0
    return cl[: lmax + 1]


@lru_cache(maxsize=8)
def _planck2018(column: str) -> np.ndarray:
    with resources.as_file(resources.files("ensemble.data") / PLANCK2018_FILE) as path:
        return load_spectrum(path, column=column, kind="Dl", units="uK2")


def planck2018_lcdm(column: str = "EE", lmax: int | None = None) -> np.ndarray:
    """Lensed C_l in μK² ``(lmax+1,)`` (default lmax 2508) of the Planck 2018 best-fit ΛCDM
    model (column TT, TE, EE or BB), from the embedded file made by
    :mod:`ensemble.data.make_planck2018_cls`."""
    cl = _planck2018(column.upper())
    if lmax is not None and lmax > cl.size - 1:
        raise ValueError(f"{PLANCK2018_FILE}: column {column!r} ends at l = {cl.size - 1}, below lmax {lmax}")
    return cl[: None if lmax is None else lmax + 1].copy()


def lcdm_e_generator(nside: int = 128, fwhm_arcmin: float = 60.0, root_seed: int = 0,
                     pixwin: bool = False, field: str = "E", second_derivatives: bool = False,
                     precision: str = "double") -> GaussianSI:
    """SI Gaussian maps (μK) of the Planck 2018 ΛCDM spectrum of ``field`` (T: TT, E: EE, B: BB),
    smoothed by a Gaussian beam (spin 0 for T, spin 2 for E and B, as the preparation smooths
    them) and, if ``pixwin``, by the scalar pixel window of ``nside`` (the map is a scalar field
    sampled on that grid); lmax 3·nside − 1; ``second_derivatives``: also u_;θθ, u_;φφ, u_;θφ;
    ``precision``: of the transforms (:class:`~ensemble.generators.GaussianSI`)."""
    lmax = 3 * int(nside) - 1
    bl = gaussian_beam(fwhm_arcmin, lmax, spin=beam_spin(field))
    if pixwin:
        from .pixwin import pixel_window

        bl = bl * pixel_window(nside, lmax)
    name = f"planck2018-lcdm-{field * 2} fwhm={fwhm_arcmin:g}' pixwin={bool(pixwin)}"
    return GaussianSI(planck2018_lcdm(field * 2, lmax), nside, root_seed=root_seed, bl=bl, name=name, units="uK",
                      field=field, second_derivatives=second_derivatives, precision=precision)


def beam_spin(field: str) -> int:
    """The spin of the Gaussian beam of a map of ``field``: 0 for T, 2 for E and B."""
    return 0 if field == "T" else 2


def _spectrum_and_transfer(nside: int, lmax: int | None, fwhm_arcmin: float, pixwin: bool, spectrum: str,
                           field: str):
    """C_l of ``spectrum`` (toy: dimensionless, planck2018: μK², the ``field`` column), the
    transfer (beam of :func:`beam_spin` × pixel window) and the default units, for lmax
    (default 3·nside − 1)."""
    lmax = 3 * int(nside) - 1 if lmax is None else int(lmax)
    if spectrum not in ("toy", "planck2018"):
        raise ValueError(f"spectrum {spectrum!r}: expected toy or planck2018")
    if field not in SKY_FIELDS:
        raise ValueError(f"field {field!r}: expected one of {SKY_FIELDS}")
    if spectrum == "toy":
        cl, units = toy_spectrum(lmax), "dimensionless"
    else:
        cl, units = planck2018_lcdm(field * 2, lmax), "uK"
    bl = gaussian_beam(fwhm_arcmin, lmax, spin=beam_spin(field))
    if pixwin:
        from .pixwin import pixel_window

        bl = bl * pixel_window(nside, lmax)
    return cl, bl, lmax, units


def gaussian_si(*, nside: int, lmax: int | None = None, fwhm_arcmin: float = 0.0, pixwin: bool = False,
                root_seed: int = 0, spectrum: str = "toy", units: str | None = None, field: str = "E",
                second_derivatives: bool = False, precision: str = "double") -> GaussianSI:
    """The ``gaussian-si`` generator of the registry: SI maps of the toy spectrum or the Planck
    2018 spectrum of ``field`` (T, E or B); ``precision``: ``"double"`` or ``"single"``
    transforms (:class:`~ensemble.generators.GaussianSI`; in a config, ``params: {precision:
    single}``)."""
    cl, bl, lmax, default_units = _spectrum_and_transfer(nside, lmax, fwhm_arcmin, pixwin, spectrum, field)
    return GaussianSI(cl, nside, root_seed=root_seed, bl=bl, lmax=lmax, name=spectrum, units=units or default_units,
                      field=field, second_derivatives=second_derivatives, precision=precision)


def planted(*, nside: int, lmax: int | None = None, fwhm_arcmin: float = 0.0, pixwin: bool = False,
            root_seed: int = 0, spectrum: str = "toy", units: str | None = None,
            strength: float = 1.0, field: str = "E", second_derivatives: bool = False,
            precision: str = "double") -> PlantedAnisotropy:
    """The ``planted`` generator of the registry: :func:`gaussian_si` maps with a planted
    anisotropy of ``strength`` (same C_l)."""
    cl, bl, lmax, default_units = _spectrum_and_transfer(nside, lmax, fwhm_arcmin, pixwin, spectrum, field)
    return PlantedAnisotropy(cl, nside, strength, root_seed=root_seed, bl=bl, lmax=lmax, name=spectrum,
                             units=units or default_units, field=field, second_derivatives=second_derivatives,
                             precision=precision)


def lcdm(*, nside: int, lmax: int | None = None, fwhm_arcmin: float = 60.0, pixwin: bool = False,
         root_seed: int = 0, spectrum: str = "planck2018", units: str | None = None, field: str = "E",
         second_derivatives: bool = False, precision: str = "double") -> GaussianSI:
    """The ``lcdm`` generator of the registry: :func:`lcdm_e_generator` (lmax 3·nside − 1)."""
    if lmax is not None and lmax != 3 * int(nside) - 1:
        raise ValueError(f"generator 'lcdm': lmax is 3*nside-1 = {3 * int(nside) - 1}, got lmax {lmax}")
    return lcdm_e_generator(nside, fwhm_arcmin, root_seed, pixwin, field, second_derivatives, precision)
