"""Readers of Planck PR3 HEALPix FITS files (layouts in /work/shared/PLANCK_FORMATS.md).

Everything returned is full-sky, RING ordered, float64, polarization in the COSMO convention
and temperatures in μK_CMB. The header is trusted and checked:

* ``ORDERING`` must be exactly ``'NESTED'`` or ``'RING'`` (anything else, including ``'NEST'``
  or a missing key, is an error); NESTED maps are reordered to RING.
* ``NSIDE`` (if present) must match the number of pixels; ``PIXTYPE`` must be ``'HEALPIX'`` and
  ``INDXSCHM`` ``'IMPLICIT'`` if present; ``FIRSTPIX``/``LASTPIX`` must span the full sky.
* ``POLCCONV``: ``'COSMO'`` is kept, ``'IAU'`` flips the sign of U; a missing key is taken as
  COSMO (Planck's and healpy's convention) with a :class:`PlanckFormatWarning`, and recorded as
  ``"COSMO (assumed)"``; any other value is an error.
* ``TUNITn``: ``K_CMB`` (×1e6) or ``uK_CMB``/``μK``; anything else is an error; a missing unit
  is an error unless the caller passes ``assume_units``.
* Columns are selected by name (case-insensitive); only when *none* of the wanted names is in
  the table are they taken by position (recorded in ``attrs["columns"]``). A table that holds
  some of the names but not all is an error.
* UNSEEN (|x| ≥ 1e30, which covers Planck's ``BAD_DATA``), NaN and inf pixels are an error that gives their count,
  unless ``allow_unseen``: then they are set to 0 and returned in ``bad``.
* A file that cannot be parsed (truncated, not FITS, no HEALPix table) raises
  :class:`FitsFormatError` naming the file and what was expected.

Component-separated maps carry their beam transfer function in a further HDU with
``INT_BEAM``/``POL_BEAM`` columns (found by its columns, not its name); it is taken to exclude
the pixel window (unconfirmed for the real files; the preparation divides by the pixel window
separately unless told otherwise).
"""

from __future__ import annotations

import re
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import ducc0
import numpy as np

from . import sphere
from .beams import gaussian_beam
from .kernels import count_invalid
from .validation import UNSEEN, bad_pixels

__all__ = [
    "FitsFormatError", "PlanckFormatWarning", "HealpixMaps", "StokesMaps", "BeamTransfer",
    "BinaryMask", "read_healpix", "healpix_nside", "read_qu", "read_component_map", "read_dust", "read_beam",
    "nest_to_ring", "ring_to_nest", "downgrade_mask", "read_mask", "FFP10Simulations", "sum_simulation",
    "unit_factor",
]

Q_NAMES = ("Q_STOKES", "Q_POLARISATION", "Q_POLARIZATION", "Q")
U_NAMES = ("U_STOKES", "U_POLARISATION", "U_POLARIZATION", "U")
I_NAMES = ("I_STOKES", "TEMPERATURE", "I", "T")

# Accepted TUNITn values (upper-cased, μ/µ spelled U) → factor to μK_CMB.
_UNITS = {"K_CMB": 1e6, "KCMB": 1e6, "K": 1e6, "UK_CMB": 1.0, "UKCMB": 1.0, "UK": 1.0}


class FitsFormatError(ValueError):
    """A FITS file that does not have the layout a reader expects (the message names it)."""


class PlanckFormatWarning(UserWarning):
    """A header value was missing and a documented default was assumed."""


def unit_factor(unit: str, where: str) -> float:
    """Factor from ``unit`` (a TUNITn value) to μK_CMB; FitsFormatError naming ``where`` if unknown."""
    key = unit.strip().upper().replace("\u039c", "U")  # μ and µ upper-case to Greek capital mu
    key = key[1:] if key.startswith("MUK") else key
    if key not in _UNITS:
        raise FitsFormatError(f"{where}: unknown unit {unit!r} (expected K_CMB, uK_CMB or μK)")
    return _UNITS[key]


@contextmanager
def _open(path):
    """The HDU list of ``path`` (memory-mapped); truncated or unreadable files → FitsFormatError."""
    from astropy.io import fits

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            hdul = fits.open(path, memmap=True, lazy_load_hdus=False)
        except Exception as exc:  # noqa: BLE001 - re-raised naming the file
            raise FitsFormatError(f"{path}: not a readable FITS file ({type(exc).__name__}: {exc})") from exc
    problems = [str(w.message) for w in caught if re.search(r"truncat|corrupt|Header size", str(w.message))]
    try:
        if problems:
            raise FitsFormatError(f"{path}: truncated or corrupted FITS file ({problems[0]})")
        yield hdul
    finally:
        hdul.close()


def _read_column(path, table, i: int, block_bytes: int = 1 << 24) -> np.ndarray:
    """Column ``i`` of a binary table HDU as a native 1-D array, read from the file in row
    blocks (memory: the column plus one block, not the whole table as a memory map would)."""
    col = table.columns[i]
    fmt, offset = table.columns.dtype.fields[col.name][:2]
    if col.bscale not in (None, 1) or col.bzero not in (None, 0) or fmt.kind != "f":
        raw = table.data.field(i)
        return np.asarray(raw, dtype=raw.dtype.newbyteorder("=")).ravel()
    row_bytes, nrows = int(table.header["NAXIS1"]), int(table.header["NAXIS2"])
    disk = np.dtype({"names": ["v"], "formats": [fmt.newbyteorder(">")], "offsets": [offset], "itemsize": row_bytes})
    out = np.empty((nrows, *fmt.shape), dtype=fmt.base.newbyteorder("="))
    step = max(1, block_bytes // row_bytes)
    with open(path, "rb") as f:
        f.seek(table._data_offset)
        for lo in range(0, nrows, step):
            n = min(step, nrows - lo)
            buf = f.read(n * row_bytes)
            if len(buf) < n * row_bytes:
                raise EOFError(f"file ends at row {lo + len(buf) // row_bytes} of {nrows}")
            out[lo:lo + n] = np.frombuffer(buf, dtype=disk, count=n)["v"]
    return out.ravel()


def _keyword(hdul, hdu: int, key: str):
    """A header keyword from the table HDU, else from the primary header (None if absent)."""
    for h in (hdul[hdu].header, hdul[0].header):
        if key in h:
            return h[key]
    return None


def _table_index(hdul, path, hdu) -> int:
    """Index of the HEALPix binary table: ``hdu`` if given, else the first with PIXTYPE/ORDERING."""
    from astropy.io import fits

    if hdu is not None:
        if not 0 <= hdu < len(hdul) or not isinstance(hdul[hdu], fits.BinTableHDU):
            raise FitsFormatError(f"{path}: HDU {hdu} is not a binary table ({len(hdul)} HDUs)")
        return hdu
    for i, h in enumerate(hdul):
        if isinstance(h, fits.BinTableHDU) and ("ORDERING" in h.header or "PIXTYPE" in h.header):
            return i
    raise FitsFormatError(f"{path}: no HEALPix binary table (expected an HDU with PIXTYPE='HEALPIX' and ORDERING)")


def _reorder(maps: np.ndarray, scheme: str, convert: str, out: np.ndarray | None = None,
             scale: float = 1.0) -> np.ndarray:
    """Reorder ``(..., npix)`` maps (times ``scale``) into ``out``, converting pixel indices in
    blocks (bounded memory)."""
    maps = np.asarray(maps)
    npix = maps.shape[-1]
    base = ducc0.healpix.Healpix_Base(sphere.npix_to_nside(npix), scheme)
    out = np.empty_like(maps) if out is None else out
    step = 1 << 20
    for lo in range(0, npix, step):
        hi = min(lo + step, npix)
        block = maps[..., lo:hi] if scale == 1.0 else maps[..., lo:hi] * np.float64(scale)
        out[..., getattr(base, convert)(np.arange(lo, hi, dtype=np.int64))] = block
    return out


def nest_to_ring(maps: np.ndarray) -> np.ndarray:
    """NESTED → RING reordering of ``(..., npix)`` maps (ducc0's nest2ring)."""
    return _reorder(maps, "NEST", "nest2ring")


def ring_to_nest(maps: np.ndarray) -> np.ndarray:
    """RING → NESTED reordering of ``(..., npix)`` maps."""
    return _reorder(maps, "RING", "ring2nest")


@dataclass
class HealpixMaps:
    """Columns of one HEALPix table: ``maps`` ``(ncol, npix)`` float64 RING (μK if converted),
    ``bad`` (npix,) bool of the pixels that were UNSEEN (None if there were none), ``attrs``."""

    maps: np.ndarray
    nside: int
    bad: np.ndarray | None
    attrs: dict


def _select_columns(names: list[str], wanted, path, hdu) -> tuple[list[int], str]:
    """Column indices of ``wanted`` (a list of (accepted names, position)); see module doc."""
    upper = [n.upper() for n in names]
    found = [next((upper.index(n) for n in alts if n in upper), None) for alts, _ in wanted]
    if all(i is not None for i in found):
        return found, "name"
    if any(i is not None for i in found):
        missing = [alts[0] for (alts, _), i in zip(wanted, found) if i is None]
        raise FitsFormatError(f"{path} HDU {hdu}: missing column {missing[0]} (columns: {names}; "
                              f"expected one of {[a for a, _ in wanted]})")
    known = {n for alts, _ in wanted for n in alts}
    for (alts, pos) in wanted:
        if pos >= len(names):
            raise FitsFormatError(f"{path} HDU {hdu}: no column named {alts[0]} and only {len(names)} "
                                  f"columns (expected {alts[0]} at position {pos}); columns: {names}")
        if upper[pos] in known and upper[pos] not in alts:
            raise FitsFormatError(f"{path} HDU {hdu}: column {pos} is {names[pos]}, expected {alts[0]}")
    return [pos for _, pos in wanted], "position"


def read_healpix(path, wanted, *, hdu: int | None = None, convert_units: bool = True,
                 assume_units: str | None = None, allow_unseen: bool = False,
                 expect_nside: int | None = None) -> HealpixMaps:
    """Read columns of a HEALPix binary table as RING maps.

    wanted: list of ``(accepted names, fallback position)``; hdu: table index (default: the first
    HEALPix table); convert_units: scale to μK by TUNITn (False for masks); assume_units: unit
    to use where TUNITn is missing; expect_nside: error if the file's Nside differs.
    """
    with _open(path) as hdul:
        hdu = _table_index(hdul, path, hdu)
        table = hdul[hdu]
        where = f"{path} HDU {hdu}"
        names = list(table.columns.names)
        idx, how = _select_columns(names, wanted, path, hdu)
        ordering = _keyword(hdul, hdu, "ORDERING")
        if ordering is None or str(ordering).strip() not in ("NESTED", "RING"):
            raise FitsFormatError(f"{where}: keyword ORDERING = {ordering!r}, expected exactly 'NESTED' or 'RING'")
        ordering = str(ordering).strip()
        for key, ok in (("PIXTYPE", "HEALPIX"), ("INDXSCHM", "IMPLICIT")):
            value = _keyword(hdul, hdu, key)
            if value is not None and str(value).strip().upper() != ok:
                raise FitsFormatError(f"{where}: keyword {key} = {value!r}, expected {ok!r} (full-sky HEALPix map)")
        def column(i):  # in the file's precision, native byte order
            try:
                return _read_column(path, table, i)
            except Exception as exc:  # noqa: BLE001
                raise FitsFormatError(f"{where}: cannot read column {names[i]} "
                                      f"({type(exc).__name__}: {exc}); truncated file?") from exc

        first_col = column(idx[0])
        npix = first_col.size
        nside_key = _keyword(hdul, hdu, "NSIDE")
        try:
            nside = sphere.npix_to_nside(npix)
        except ValueError:
            raise FitsFormatError(f"{where}: column {names[idx[0]]} has {npix} pixels, not 12·Nside² "
                                  f"(header NSIDE = {nside_key})") from None
        if nside_key is not None and int(nside_key) != nside:
            raise FitsFormatError(f"{where}: header NSIDE = {nside_key} but the columns hold {npix} pixels (Nside {nside})")
        if expect_nside is not None and nside != int(expect_nside):
            raise FitsFormatError(f"{where}: Nside {nside}, expected {expect_nside}")
        first, last = _keyword(hdul, hdu, "FIRSTPIX"), _keyword(hdul, hdu, "LASTPIX")
        if (first is not None and int(first) != 0) or (last is not None and int(last) != npix - 1):
            raise FitsFormatError(f"{where}: FIRSTPIX/LASTPIX = {first}/{last}, expected 0/{npix - 1} (full sky)")
        factors, units = [], []
        for i in idx:
            unit = table.columns[i].unit or assume_units
            if convert_units and not unit:
                raise FitsFormatError(f"{where}: column {names[i]} has no unit (TUNIT{i + 1}); expected K_CMB or uK_CMB")
            factors.append(unit_factor(unit, f"{where} column {names[i]} (TUNIT{i + 1})") if convert_units else 1.0)
            units.append(unit)
        polcconv = _keyword(hdul, hdu, "POLCCONV")
        # one column at a time: peak memory is the output plus one column
        maps = np.empty((len(idx), npix))
        bad_any = np.zeros(npix, bool)
        for k, i in enumerate(idx):
            col = first_col if k == 0 else column(i)
            if count_invalid(col):  # UNSEEN = BAD_DATA = -1.6375e30, NaN, inf
                bad = bad_pixels(col)
                if not allow_unseen:
                    raise FitsFormatError(f"{where}: {int(bad.sum())} UNSEEN/NaN pixel(s) in column {names[i]} "
                                          f"(UNSEEN = {UNSEEN:g}); pass allow_unseen=True to mask them")
                col[bad] = 0.0
                bad_any |= bad
            if ordering == "NESTED":
                _reorder(col, "NEST", "nest2ring", out=maps[k], scale=factors[k])
            else:
                np.multiply(col, factors[k], out=maps[k], dtype=np.float64)
            del col
        first_col = None
    if ordering == "NESTED":
        bad_any = nest_to_ring(bad_any)
    attrs = {"file": str(path), "hdu": hdu, "columns": [names[i] for i in idx], "columns_by": how,
             "ordering_in": ordering, "nside_in": nside, "units_in": units,
             "units": "uK_CMB" if convert_units else (units[0] or ""), "n_unseen": int(bad_any.sum()),
             "polcconv_in": None if polcconv is None else str(polcconv).strip()}
    return HealpixMaps(maps, nside, bad_any if bad_any.any() else None, attrs)


def healpix_nside(path, hdu: int | None = None) -> int:
    """Nside of the HEALPix table in ``path`` from its header (NSIDE, else the row count)."""
    with _open(path) as hdul:
        hdu = _table_index(hdul, path, hdu)
        nside = _keyword(hdul, hdu, "NSIDE")
        if nside is None:
            header = hdul[hdu].header
            nside = sphere.npix_to_nside(int(header["NAXIS2"]) * int(re.match(r"\d*", header["TFORM1"]).group() or 1))
        return int(nside)


@dataclass(frozen=True)
class BeamTransfer:
    """Beam transfer functions ``(lmax+1,)`` of a component-separated map (from ``file``/HDU)."""

    int_beam: np.ndarray
    pol_beam: np.ndarray
    source: str


def read_beam(path) -> BeamTransfer | None:
    """The HDU with INT_BEAM and POL_BEAM columns (any extension name), or None if there is none."""
    from astropy.io import fits

    with _open(path) as hdul:
        for i, h in enumerate(hdul):
            if not isinstance(h, fits.BinTableHDU):
                continue
            upper = [n.upper() for n in h.columns.names]
            if "INT_BEAM" in upper and "POL_BEAM" in upper:
                try:
                    bt = np.array(h.data.field(upper.index("INT_BEAM")), dtype=np.float64).ravel()
                    bp = np.array(h.data.field(upper.index("POL_BEAM")), dtype=np.float64).ravel()
                except Exception as exc:  # noqa: BLE001
                    raise FitsFormatError(f"{path} HDU {i}: cannot read INT_BEAM/POL_BEAM ({exc})") from exc
                return BeamTransfer(bt, bp, f"{path} HDU {i} ({h.name})")
    return None


@dataclass
class StokesMaps:
    """Q, U (and I) ``(npix,)`` float64 μK_CMB RING COSMO; ``beam``: polarization b_l or None;
    ``bad``: pixels that were UNSEEN (set to 0) or None; ``attrs``: what was read and how."""

    q: np.ndarray
    u: np.ndarray
    nside: int
    i: np.ndarray | None = None
    beam: np.ndarray | None = None
    bad: np.ndarray | None = None
    attrs: dict = field(default_factory=dict)


def sum_simulation(parts: list[StokesMaps]) -> StokesMaps:
    """The sum of the Q, U of one simulation's parts (e.g. CMB k and noise k), each with attrs
    ``files`` and ``sim``; UNSEEN pixels of any part are UNSEEN in the sum."""
    sim = parts[0].attrs["sim"]
    files = [f for m in parts for f in m.attrs["files"]]
    if len({m.nside for m in parts}) > 1:
        raise FitsFormatError(f"simulation {sim}: Nside differs between {files} ({[m.nside for m in parts]})")
    bad = [m.bad for m in parts if m.bad is not None]

    def total(maps):  # one new array, no temporaries
        out = np.array(maps[0], dtype=np.float64)
        for m in maps[1:]:
            out += m
        return out

    return StokesMaps(total([m.q for m in parts]), total([m.u for m in parts]), parts[0].nside,
                      bad=np.logical_or.reduce(bad) if bad else None, attrs={"files": files, "sim": sim})


def _polcconv(value, where: str) -> tuple[float, str]:
    if value is None:
        warnings.warn(f"{where}: no POLCCONV keyword; assuming COSMO", PlanckFormatWarning, stacklevel=3)
        return 1.0, "COSMO (assumed)"
    if value == "COSMO":
        return 1.0, "COSMO"
    if value == "IAU":
        return -1.0, "IAU (U flipped to COSMO)"
    raise FitsFormatError(f"{where}: keyword POLCCONV = {value!r}, expected 'COSMO' or 'IAU'")


def read_qu(path, *, intensity: bool = False, hdu: int | None = None, allow_unseen: bool = False,
            assume_units: str | None = None, expect_nside: int | None = None) -> StokesMaps:
    """Q, U (and I if ``intensity``) of a HEALPix map file: by name (``Q_STOKES``,
    ``Q_POLARISATION``, …) else at positions 1, 2 (I at 0). No beam (see :func:`read_component_map`)."""
    wanted = ([(I_NAMES, 0)] if intensity else []) + [(Q_NAMES, 1), (U_NAMES, 2)]
    read = read_healpix(path, wanted, hdu=hdu, allow_unseen=allow_unseen, assume_units=assume_units,
                        expect_nside=expect_nside)
    sign, conv = _polcconv(read.attrs["polcconv_in"], f"{path} HDU {read.attrs['hdu']}")
    read.maps[-1] *= sign
    q, u = read.maps[-2], read.maps[-1]
    return StokesMaps(q, u, read.nside, i=read.maps[0] if intensity else None, bad=read.bad,
                      attrs={**read.attrs, "polcconv": conv})


def read_component_map(path, *, fwhm_arcmin: float | None = None, intensity: bool = False,
                       allow_unseen: bool = False, expect_nside: int | None = None) -> StokesMaps:
    """A component-separated map (SMICA, NILC, SEVEM, Commander; full or split) with its beam.

    beam: the ``POL_BEAM`` column of the beam HDU, or, if ``fwhm_arcmin`` is given, the spin-2
    Gaussian of that FWHM up to l = 4·Nside (which then overrides the file's beam).
    """
    maps = read_qu(path, intensity=intensity, allow_unseen=allow_unseen, expect_nside=expect_nside)
    if fwhm_arcmin is not None:
        maps.beam = gaussian_beam(float(fwhm_arcmin), 4 * maps.nside, spin=2)
        maps.attrs["beam"] = f"gaussian fwhm={float(fwhm_arcmin):g} arcmin (spin 2)"
        return maps
    beam = read_beam(path)
    if beam is None:
        raise FitsFormatError(f"{path}: no beam HDU (a table with INT_BEAM and POL_BEAM columns); "
                              "pass fwhm_arcmin to use a Gaussian beam")
    maps.beam = beam.pol_beam
    maps.attrs["beam"] = f"POL_BEAM of {beam.source}"
    return maps


def read_dust(path, *, allow_unseen: bool = False, expect_nside: int | None = None) -> StokesMaps:
    """The FFP10 353 GHz thermal dust Q, U (``Q_POLARISATION``/``U_POLARISATION`` or positions 1, 2)."""
    return read_qu(path, allow_unseen=allow_unseen, expect_nside=expect_nside)


# --- masks -----------------------------------------------------------------------------------

def downgrade_mask(values: np.ndarray, nside_out: int, ordering: str = "RING") -> np.ndarray:
    """Average a mask ``(npix_in,)`` (in ``ordering``) over the children of each Nside_out pixel;
    returns RING float64 ``(npix_out,)`` (``healpy.ud_grade`` with ``order_in`` = ordering)."""
    values = np.asarray(values, dtype=np.float64)
    nside_in = sphere.npix_to_nside(values.size)
    if nside_out > nside_in or nside_in % nside_out:
        raise ValueError(f"cannot downgrade a mask of Nside {nside_in} to {nside_out}")
    nest = values if ordering == "NESTED" else ring_to_nest(values)
    averaged = nest.reshape(sphere.nside_to_npix(nside_out), -1).mean(axis=1)
    return nest_to_ring(averaged)


@dataclass(frozen=True)
class BinaryMask:
    """A mask downgraded by averaging (``values``, RING) and thresholded: ``mask = values ≥ threshold``."""

    mask: np.ndarray
    values: np.ndarray
    threshold: float
    nside_in: int
    file: str

    @property
    def nside(self) -> int:
        return sphere.npix_to_nside(self.mask.size)

    @property
    def fsky(self) -> float:
        return float(self.mask.mean())

    def attrs(self) -> dict:
        return {"mask_file": self.file, "mask_nside_in": self.nside_in, "mask_threshold": self.threshold,
                "mask_fsky": self.fsky, "mask_fsky_in": float(self.values.mean())}

    def footprint(self, name: str | None = None, **kwargs):
        """The :class:`ensemble.masks.Footprint` of this mask."""
        from .masks import Footprint

        return Footprint(self.mask, name=name or Path(self.file).name, **kwargs)


def read_mask(path, *, nside_out: int | None = None, threshold: float = 0.5, column: int = 0,
              hdu: int | None = None) -> BinaryMask:
    """A mask file (column ``column``, ordering from the header) downgraded to ``nside_out``
    (default: its own) by averaging and thresholded at ``threshold`` (pixels with mean ≥ threshold
    are kept; the default 0.5 keeps f_sky close to the input's)."""
    read = read_healpix(path, [((), column)], hdu=hdu, convert_units=False)
    values = read.maps[0]
    nside_out = nside_out or read.nside
    values = downgrade_mask(ring_to_nest(values), nside_out, "NESTED") if nside_out != read.nside else values
    return BinaryMask(values >= threshold, values, float(threshold), read.nside, str(path))


# --- FFP10 simulations -----------------------------------------------------------------------

CMB_PATTERN = "dx12_v3_{method}_cmb_mc_{k:05d}_raw.fits"
NOISE_PATTERN = "dx12_v3_{method}_noise_mc_{k:05d}_raw.fits"


def _indices(directory: Path, pattern: str, method: str) -> dict[int, Path]:
    prefix, suffix = pattern.split("{k:05d}")
    prefix = prefix.format(method=method)
    suffix = suffix.format(method=method)
    regex = re.compile(re.escape(prefix) + r"(\d{5})" + re.escape(suffix) + "$")
    found = {}
    for p in directory.glob(f"{prefix}*{suffix}"):
        m = regex.match(p.name)
        if m:
            found[int(m.group(1))] = p
    return dict(sorted(found.items()))


class FFP10Simulations:
    """The FFP10 simulations of one pipeline in ``directory``: CMB k plus noise k.

    kind: ``"cmb+noise"`` (the paper's pairing; ids held by both), ``"cmb"`` or ``"noise"``.
    Missing indices inside the range found on disk (e.g. CMB 00970) are skipped and recorded in
    :attr:`skipped`; :meth:`read` checks that the CMB and noise maps share Nside.
    """

    def __init__(self, directory, method: str, *, kind: str = "cmb+noise", cmb_pattern: str = CMB_PATTERN,
                 noise_pattern: str = NOISE_PATTERN):
        if kind not in ("cmb+noise", "cmb", "noise"):
            raise ValueError(f"kind must be 'cmb+noise', 'cmb' or 'noise', got {kind!r}")
        self.directory, self.method, self.kind = Path(directory), method, kind
        self.patterns = {"cmb": cmb_pattern, "noise": noise_pattern}
        self.files = {part: _indices(self.directory, self.patterns[part], method) if part in kind else {}
                      for part in ("cmb", "noise")}
        parts = [p for p in ("cmb", "noise") if p in kind]
        sets = [set(self.files[p]) for p in parts]
        self.ids = np.array(sorted(set.intersection(*sets)), dtype=np.int64)
        span = set(range(max(max(s, default=-1) for s in sets) + 1))
        if kind == "cmb+noise":  # pairs exist only up to the shorter of the two sets
            span = set(range(min(max(s, default=-1) for s in sets) + 1))
        self.skipped = {p: sorted(span - set(self.files[p])) for p in parts}
        if self.ids.size == 0:
            raise FileNotFoundError(f"{self.directory}: no FFP10 {kind} simulation of {method!r} "
                                    f"(expected files like {[self.patterns[p].format(method=method, k=0) for p in parts]})")

    def paths(self, k: int) -> list[Path]:
        try:
            return [self.files[p][int(k)] for p in ("cmb", "noise") if p in self.kind]
        except KeyError:
            raise KeyError(f"{self.directory}: no {self.kind} simulation {k} of {self.method!r} "
                           f"(skipped: {self.skipped})") from None

    def read(self, k: int, allow_unseen: bool = False) -> StokesMaps:
        """Q, U of simulation ``k`` (CMB + noise summed for kind 'cmb+noise')."""
        parts = [read_qu(p, allow_unseen=allow_unseen) for p in self.paths(k)]
        for m in parts:
            m.attrs = {"files": [m.attrs["file"]], "sim": int(k)}
        return sum_simulation(parts)

    def attrs(self) -> dict:
        return {"ffp10_directory": str(self.directory), "ffp10_method": self.method, "ffp10_kind": self.kind,
                "ffp10_n": int(self.ids.size), "ffp10_skipped": {p: v for p, v in self.skipped.items()}}
