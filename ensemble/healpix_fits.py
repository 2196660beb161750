"""HEALPix maps in FITS binary tables (one pixel per row): reading, checking and writing.

Everything read is full-sky, RING ordered, float64 and, where converted, in μK. The header is
trusted and checked:

* ``ORDERING`` must be exactly ``'NESTED'`` or ``'RING'`` (anything else, including ``'NEST'``
  or a missing key, is an error); NESTED maps are reordered to RING. The header cannot tell a
  wrong ORDERING, the map can: :func:`ordering_ratios` measures how smooth the first column is
  in either order, and a map clearly smoother in the other order than in the header's is noted.
* ``NSIDE`` (if present) must match the number of pixels; ``PIXTYPE`` must be ``'HEALPIX'`` and
  ``INDXSCHM`` ``'IMPLICIT'`` if present; ``FIRSTPIX``/``LASTPIX`` must span the full sky.
* ``NSIDE``, ``FIRSTPIX``, ``LASTPIX`` must be integers; two wanted columns may not be equal.
* ``COORDSYS`` (if present and not blank) must be Galactic (``'GALACTIC'``, ``'GAL'``, ``'G'``):
  masks, cuts and directions are Galactic, and a map in other coordinates would be measured
  under the wrong cut.
* ``TUNITn``: ``K_CMB`` (×1e6) or ``uK_CMB``/``μK``; anything else is an error; a missing unit
  is an error unless the caller passes ``assume_units`` (``units`` overrides TUNITn). A map
  whose rms in K is outside :data:`RMS_RANGE_K` (empty, or in another unit than its label) or
  that holds an absurd outlier is an error.
* Columns are selected by name (case-insensitive); only when *none* of the wanted names is in
  the table are they taken by position (recorded in ``attrs["columns"]``), unless they are
  wanted by name only. A table that holds some of the names but not all is an error, as is a
  column that does not hold real numbers (strings, complex).
* UNSEEN (|x| ≥ 1e30, which covers ``BAD_DATA``), NaN and inf pixels are an error that gives
  their count, unless ``allow_unseen``: then they are set to 0 and returned in ``bad``.
* A file that cannot be parsed (truncated, gzip-compressed, not FITS, no HEALPix table) raises
  :class:`FitsFormatError` naming the file and what was expected.

Every assumption a reader makes (columns by position, an assumed unit, a doubtful ORDERING)
is a line naming the file in ``attrs["notes"]`` (:func:`add_note`), so that it survives reads
in worker threads or processes, where a warning would be lost.

The wanted columns are read together in one sequential pass over the table's rows (memory:
those columns, not the table); a NESTED column is gathered into RING order through a cached
permutation. The values are exactly ``float64(value on disk) × unit factor``, as astropy's
column access would give them.
"""

from __future__ import annotations

import itertools
import os
import re
import threading
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import ducc0
import numpy as np

from . import sphere
from .conventions import UNSEEN
from .kernels import BAD_LIMIT, gather_scaled, max_deviation, nested_rows
from .validation import bad_pixels

__all__ = ["FitsFormatError", "FitsFormatWarning", "HealpixMaps", "BinaryMask", "add_note", "unit_factor", "open_fits",
           "read_healpix", "healpix_nside", "read_mask", "ordering_ratios", "write_healpix_table"]

# Accepted TUNITn values (upper-cased, μ/µ spelled U) → factor to μK_CMB.
_UNITS = {"K_CMB": 1e6, "KCMB": 1e6, "K": 1e6, "UK_CMB": 1.0, "UKCMB": 1.0, "UK": 1.0}

ORDERINGS = {"RING": "RING", "NESTED": "NEST"}
"""The values of the ORDERING keyword and ducc0's names of the schemes."""

GALACTIC = ("GALACTIC", "GAL", "G", "")
"""The values of the COORDSYS keyword that are read (case-insensitive; blank: as if absent)."""

ORDERING_SAMPLE = 20_000
"""Pixels sampled by :func:`ordering_ratios`."""

ORDERING_CONTRAST = 0.75
"""The header's ORDERING is doubted when the other ordering's :func:`ordering_ratios` ratio is
below 0.75 times its own. A map whose pixels differ more the farther apart they are (smooth
fields, masks) has the lower ratio in its own ordering (look-alike skies and masks, Nside
16–2048: 0.003–0.9, against 0.2–1 read in the wrong ordering, which is below 1 for maps smooth
over several pixels). A map without structure at the pixel scale (white noise, a
noise-dominated Q) gives ≈ 1 for both and is never noted."""


class FitsFormatError(ValueError):
    """A FITS file that does not have the layout a reader expects (the message names it)."""


class FitsFormatWarning(UserWarning):
    """A reader made an assumption or doubts a header (the message names the file)."""


def add_note(attrs: dict, message: str, category: type[Warning] | None = None) -> None:
    """Record ``message`` (an assumption or doubt, naming the file) in ``attrs["notes"]``, and
    warn with ``category`` if given."""
    attrs.setdefault("notes", []).append(message)
    if category is not None:
        warnings.warn(message, category, stacklevel=3)


def unit_factor(unit: str, where: str) -> float:
    """Factor from ``unit`` (a TUNITn value) to μK_CMB; FitsFormatError naming ``where`` if unknown."""
    key = unit.strip().upper().replace("\u039c", "U")  # μ and µ upper-case to Greek capital mu
    key = key[1:] if key.startswith("MUK") else key
    if key not in _UNITS:
        raise FitsFormatError(f"{where}: unknown unit {unit!r} (expected K_CMB, uK_CMB or μK)")
    return _UNITS[key]


ABSURD_INPUT = 1e6
"""A map value farther than this many robust standard deviations (1.4826 × the MAD of a
subsample) from the median is absurd: the file is corrupted."""

RMS_RANGE_K = (1e-8, 0.1)
"""The plausible rms of a Q or U map in K_CMB: Planck Q/U noise at Nside 2048 is tens of μK;
look-alike noise (40 μK·arcmin) has 9e-8 K at Nside 8, 2e-8 K at Nside 2. A map outside (0:
empty; ×1e±6: the wrong unit) is an error."""

RMS_MAX_INTENSITY_K = 1.0
"""The largest plausible rms of an intensity map in K_CMB: CMB T ~1e-4 K with mK foregrounds in
the plane; the look-alike 353 GHz dust map has 0.15 K."""


def _extremes(col: np.ndarray) -> tuple[float, float]:
    """The smallest and largest value of a column (NaN if it holds one), as float64."""
    return float(np.min(col)), float(np.max(col))


def _check_plausible(col: np.ndarray, lo: float, hi: float, unit: str, to_kelvin: float, rms_max: float,
                     where: str) -> None:
    """FitsFormatError if a column (in ``unit``, × ``to_kelvin`` in K) has an rms below
    ``RMS_RANGE_K[0]`` or above ``rms_max`` or a value beyond :data:`ABSURD_INPUT` robust
    standard deviations (both from 10⁵ pixels; the largest deviation is that of the extremes
    ``lo``, ``hi`` of :func:`_extremes`, so the column is scanned again only to name the row)."""
    sample = np.asarray(col[:: max(1, col.size // 100_000)], dtype=np.float64)
    center = float(np.median(sample))
    scale = 1.4826 * float(np.median(np.abs(sample - center)))
    if scale > 0 and max(hi - center, center - lo) > ABSURD_INPUT * scale:
        row, dev = max_deviation(col, center)
        raise FitsFormatError(f"{where}: absurd value {col[row]:.3g} at row {row} ({dev / scale:.2g} × the "
                              "column's robust std); a corrupted file?")
    rms = float(np.sqrt(np.mean(sample**2))) * to_kelvin
    if not RMS_RANGE_K[0] <= rms <= rms_max:
        raise FitsFormatError(f"{where}: rms {rms:.3g} K (read as {unit}), expected {RMS_RANGE_K[0]:g}–"
                              f"{rms_max:g} K: an empty map, or values in another unit?")


GZIP_MAGIC = b"\x1f\x8b"


@contextmanager
def open_fits(path, gzipped: bool = False):
    """The HDU list of ``path`` (memory-mapped); truncated or unreadable files → FitsFormatError.

    A file shorter than its headers declare is truncated; this is checked from the HDUs' data
    offsets and sizes (and a partial block after the last HDU, a truncated header), not from
    astropy's warnings, whose capture is not safe in threads (its warnings of a truncated file
    or header are silenced: the error says it). A gzip-compressed
    file is an error (maps are read from the file's bytes) unless ``gzipped`` (small tables that
    astropy decompresses, such as beams)."""
    from astropy.io import fits

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    with open(path, "rb") as f:
        compressed = f.read(2) == GZIP_MAGIC
    if compressed and not gzipped:
        raise FitsFormatError(f"{path}: gzip-compressed; decompress it (gunzip) first")
    try:
        with warnings.catch_warnings():  # only adds filters: harmless if threads interleave
            for message in ("File may have been truncated", "Error validating header"):
                warnings.filterwarnings("ignore", message=message)
            hdul = fits.open(path, memmap=not compressed, lazy_load_hdus=False)
    except Exception as exc:  # noqa: BLE001 - re-raised naming the file
        raise FitsFormatError(f"{path}: not a readable FITS file ({type(exc).__name__}: {exc})") from exc
    try:
        declared = max(h._data_offset + h._data_size for h in hdul)
        size = path.stat().st_size
        if not compressed and (size < declared or (size > declared and size % 2880)):
            raise FitsFormatError(f"{path}: truncated or corrupted FITS file ({size} bytes, its headers declare "
                                  f"{declared})")
        yield hdul
    finally:
        hdul.close()


def _read_columns(path, table, idx, block_bytes: int = 1 << 24) -> list[np.ndarray]:
    """Columns ``idx`` of a binary table HDU as native 1-D arrays in the file's precision.

    Unscaled float columns (TFORMn ``E``, ``D`` or vectors such as ``1024E``) are read together
    in one sequential pass over the rows, ``block_bytes`` at a time (memory: the columns plus
    one block, not a memory map of the whole table); scaled (TSCALn/TZEROn) or non-float
    columns through astropy."""
    cols, fields = table.columns, table.columns.dtype.fields
    out, direct = [], {}
    for k, i in enumerate(idx):
        fmt, offset = fields[cols[i].name][:2]
        if cols[i].bscale not in (None, 1) or cols[i].bzero not in (None, 0) or fmt.kind != "f":
            values = table.data.field(i)
            out.append(np.array(values, dtype=values.dtype.newbyteorder("=")))  # a copy: the map is closed
        else:
            direct[k] = fmt, offset
            out.append(None)
    if direct:
        row_bytes, nrows = int(table.header["NAXIS1"]), int(table.header["NAXIS2"])
        disk = np.dtype({"names": [f"c{k}" for k in direct], "itemsize": row_bytes,  # the rows on disk
                         "formats": [fmt.newbyteorder(">") for fmt, _ in direct.values()],
                         "offsets": [offset for _, offset in direct.values()]})
        for k, (fmt, _) in direct.items():
            out[k] = np.empty((nrows, *fmt.shape), dtype=fmt.base.newbyteorder("="))
        step = max(1, block_bytes // row_bytes)
        buf = np.empty(min(step, nrows) * row_bytes, np.uint8)
        with open(path, "rb") as f:
            if hasattr(os, "posix_fadvise"):  # a longer read-ahead
                os.posix_fadvise(f.fileno(), table._data_offset, nrows * row_bytes, os.POSIX_FADV_SEQUENTIAL)
            f.seek(table._data_offset)
            for lo in range(0, nrows, step):
                n = min(step, nrows - lo)
                got = f.readinto(buf[: n * row_bytes])
                if got < n * row_bytes:
                    raise EOFError(f"file ends at row {lo + got // row_bytes} of {nrows}")
                rows = buf[: n * row_bytes].view(disk)
                for k in direct:
                    out[k][lo:lo + n] = rows[f"c{k}"]
    return [a.ravel() for a in out]


def _nested_rows(nside: int) -> np.ndarray:
    """The row of a NESTED table that holds each RING pixel, ``(npix,)`` int32 (int64 above
    Nside 8192); cached (at Nside 2048: 200 MB, made in 0.5 s), and made once when threads
    read at once."""
    with _NESTED_ROWS_LOCK:
        return _make_nested_rows(nside)


_NESTED_ROWS_LOCK = threading.Lock()


@lru_cache(maxsize=2)
def _make_nested_rows(nside: int) -> np.ndarray:
    if nside < 1 or nside & (nside - 1):
        raise ValueError(f"Nside {nside}: NESTED maps need a power of 2")
    npix = sphere.nside_to_npix(nside)
    rows = np.empty(npix, np.int32 if npix <= np.iinfo(np.int32).max else np.int64)
    nested_rows(nside, rows)
    rows.flags.writeable = False
    return rows


def _to_ring(rows: np.ndarray, ordering: str, out: np.ndarray, factor: float = 1.0) -> np.ndarray:
    """A column's ``rows`` ``(npix,)`` (in the file's ``ordering``) times ``factor`` as a RING
    map in ``out`` (float64 ``(npix,)``): values ``float64(row) * factor``, exactly. A NESTED
    column is gathered through :func:`_nested_rows`."""
    if ordering == "RING":
        return np.multiply(rows, factor, out=out, dtype=out.dtype)
    gather_scaled(rows, _nested_rows(sphere.npix_to_nside(rows.size)), float(factor), out)
    return out


def _keyword(hdul, hdu: int, key: str):
    """A header keyword from the table HDU, else from the primary header (None if absent)."""
    for h in (hdul[hdu].header, hdul[0].header):
        if key in h:
            return h[key]
    return None


def _int_keyword(hdul, hdu: int, key: str, where: str) -> int | None:
    """An integer header keyword (:func:`_keyword`; None if absent); FitsFormatError naming
    ``where`` and the keyword if it is not an integer."""
    value = _keyword(hdul, hdu, key)
    if value is None:
        return None
    try:
        return int(str(value).strip())
    except ValueError:
        raise FitsFormatError(f"{where}: keyword {key} = {value!r}, expected an integer") from None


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


@dataclass
class HealpixMaps:
    """Columns of one HEALPix table: ``maps`` ``(ncol, npix)`` float64 RING (μK if converted),
    ``bad`` (npix,) bool of the pixels that were UNSEEN (None if there were none), ``attrs``
    (what was read and how, with ``notes``), ``keywords``: the header values asked for."""

    maps: np.ndarray
    nside: int
    bad: np.ndarray | None
    attrs: dict
    keywords: dict = field(default_factory=dict)


def _select_columns(names: list[str], wanted, where: str) -> tuple[list[int], str]:
    """Column indices of ``wanted`` (a list of (accepted names, position); position None: by
    name only); see module doc."""
    upper = [n.upper() for n in names]
    found = [next((upper.index(n) for n in alts if n in upper), None) for alts, _ in wanted]
    if all(i is not None for i in found):
        return found, "name"
    if any(i is not None for i in found):
        missing = [alts[0] for (alts, _), i in zip(wanted, found) if i is None]
        raise FitsFormatError(f"{where}: missing column {missing[0]} (columns: {names}; "
                              f"expected one of {[a for a, _ in wanted]})")
    known = {n for alts, _ in wanted for n in alts}
    for (alts, pos) in wanted:
        if pos is None:
            raise FitsFormatError(f"{where}: no column {alts[0]} (columns: {names})")
        if pos >= len(names):
            named = f"no column named {alts[0]} and " if alts else ""
            raise FitsFormatError(f"{where}: {named}only {len(names)} columns (expected "
                                  f"{alts[0] if alts else 'a column'} at position {pos}); columns: {names}")
        if upper[pos] in known and upper[pos] not in alts:
            raise FitsFormatError(f"{where}: column {pos} is {names[pos]}, expected {alts[0]}")
    return [pos for _, pos in wanted], "position"


def ordering_ratios(values: np.ndarray, nsample: int = ORDERING_SAMPLE) -> dict[str, float]:
    """How smooth a map's rows ``(npix,)`` are when read as RING and as NESTED.

    For each ordering, r = std(x_p − x_q) / (√2 std x) over the diagonal neighbours q of
    ``nsample`` pixels p in that ordering (neighbours in the next ring), keeping only the
    pairs that the *other* ordering puts more than 4 pixels apart (rows close in the file are
    close in both orderings and cannot tell them apart). A map that is smooth at the pixel
    scale gives r ≪ 1 in its own ordering and ≈ 1 in the other; a map without structure at
    the pixel scale (white noise) gives ≈ 1 in both. Returns ``{"RING": r, "NESTED": r}``
    (NaN for a constant map).
    """
    x = np.asarray(values)
    npix = x.size
    nside = sphere.npix_to_nside(npix)
    rows = np.arange(npix) if npix <= nsample else np.random.default_rng(0).integers(0, npix, nsample)
    bases = {name: ducc0.healpix.Healpix_Base(nside, scheme) for name, scheme in ORDERINGS.items()}
    far = np.cos(4 * np.sqrt(4 * np.pi / npix))
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.sqrt(2) * np.std(x[rows], dtype=np.float64)
        out = {}
        for name, other in zip(ORDERINGS, reversed(ORDERINGS)):
            q = bases[name].neighbors(rows)[:, ::2].ravel()
            p = np.repeat(rows, 4)
            keep = np.einsum("ij,ij->i", bases[other].pix2vec(p), bases[other].pix2vec(q)) < far
            diff = x[p[keep]].astype(np.float64) - x[q[keep]]
            out[name] = float(np.std(diff) / scale)
    return out


def _check_ordering(column: np.ndarray, ordering: str, where: str, attrs: dict) -> None:
    """Record the :func:`ordering_ratios` of ``column`` (the rows as in the file) in
    ``attrs["ordering_check"]`` and note a header ORDERING that the map contradicts."""
    ratios = ordering_ratios(column)
    other = next(o for o in ORDERINGS if o != ordering)
    claimed, alternative = ratios[ordering], ratios[other]
    attrs["ordering_check"] = {"r_claimed": None if np.isnan(claimed) else round(claimed, 4),
                               "r_other": None if np.isnan(alternative) else round(alternative, 4)}
    if alternative < ORDERING_CONTRAST * claimed:
        add_note(attrs, f"{where}: header ORDERING = {ordering!r}, but column {attrs['columns'][0]} is "
                        f"smoother read as {other} (neighbour ratio r = {alternative:.2f}) than as {ordering} "
                        f"(r = {claimed:.2f}; r ≈ 1: no structure at the pixel scale): the file is probably {other}; "
                        f"fix its ORDERING keyword (e.g. astropy.io.fits.setval(file, 'ORDERING', value={other!r}, ext={attrs['hdu']}))",
                 FitsFormatWarning)


def read_healpix(path, wanted, *, hdu: int | None = None, convert_units: bool = True,
                 assume_units: str | None = None, units: str | None = None, allow_unseen: bool = False,
                 expect_nside: int | None = None, keywords=(), intensity: tuple[int, ...] = ()) -> HealpixMaps:
    """Read columns of a HEALPix binary table as RING maps.

    wanted: list of ``(accepted names, fallback position or None)``; hdu: table index (default:
    the first HEALPix table); convert_units: scale to μK by TUNITn (False for masks);
    assume_units: unit to use where TUNITn is missing; units: the values' unit, overriding
    TUNITn; expect_nside: error if the file's Nside differs; intensity: the indices in ``wanted``
    of intensity columns (rms up to :data:`RMS_MAX_INTENSITY_K`; others: :data:`RMS_RANGE_K`); keywords:
    header keywords returned in ``keywords`` (from the table, else the primary header; None if absent).
    """
    with open_fits(path) as hdul:
        hdu = _table_index(hdul, path, hdu)
        table = hdul[hdu]
        where = f"{path} HDU {hdu}"
        names = list(table.columns.names)
        idx, how = _select_columns(names, wanted, where)
        attrs = {"file": str(path), "hdu": hdu, "columns": [names[i] for i in idx], "columns_by": how, "notes": []}
        if how == "position" and any(alts for alts, _ in wanted):
            add_note(attrs, f"{where}: no column named {'/'.join(alts[0] for alts, _ in wanted)}; took columns "
                            f"{[pos for _, pos in wanted]} ({', '.join(attrs['columns'])}) by position")
        ordering = _keyword(hdul, hdu, "ORDERING")
        if ordering is None or str(ordering).strip() not in ORDERINGS:
            raise FitsFormatError(f"{where}: keyword ORDERING = {ordering!r}, expected exactly 'NESTED' or 'RING'")
        ordering = str(ordering).strip()
        for key, ok in (("PIXTYPE", "HEALPIX"), ("INDXSCHM", "IMPLICIT")):
            value = _keyword(hdul, hdu, key)
            if value is not None and str(value).strip().upper() != ok:
                raise FitsFormatError(f"{where}: keyword {key} = {value!r}, expected {ok!r} (full-sky HEALPix map)")
        coordsys = _keyword(hdul, hdu, "COORDSYS")
        if coordsys is not None and str(coordsys).strip().upper() not in GALACTIC:
            raise FitsFormatError(f"{where}: keyword COORDSYS = {coordsys!r}, expected 'GALACTIC' (masks and "
                                  "directions are Galactic: rotate the map to Galactic coordinates first)")

        factors, units_in = [], []
        for i in idx:
            kind = table.columns.dtype.fields[names[i]][0].base.kind
            if kind not in "biuf":
                raise FitsFormatError(f"{where}: column {names[i]} has format {table.columns[i].format!r}, "
                                      "expected real numbers")
            unit = units or table.columns[i].unit
            if not unit and assume_units and convert_units:
                add_note(attrs, f"{where}: column {names[i]} has no unit (TUNIT{i + 1}); assumed {assume_units}")
            unit = unit or assume_units
            if convert_units and not unit:
                raise FitsFormatError(f"{where}: column {names[i]} has no unit (TUNIT{i + 1}); expected K_CMB or uK_CMB")
            what = "the given unit" if units else f"TUNIT{i + 1}"
            factors.append(unit_factor(unit, f"{where} column {names[i]} ({what})") if convert_units else 1.0)
            units_in.append(unit)
        try:  # in the file's precision and ordering, native byte order
            cols = _read_columns(path, table, idx)
        except Exception as exc:  # noqa: BLE001
            raise FitsFormatError(f"{where}: cannot read column(s) {', '.join(attrs['columns'])} "
                                  f"({type(exc).__name__}: {exc}); truncated file?") from exc
        npix = cols[0].size
        nside_key = _int_keyword(hdul, hdu, "NSIDE", where)
        try:
            nside = sphere.npix_to_nside(npix)
        except ValueError:
            raise FitsFormatError(f"{where}: column {names[idx[0]]} has {npix} pixels, not 12·Nside² "
                                  f"(header NSIDE = {nside_key})") from None
        if any(c.size != npix for c in cols):
            raise FitsFormatError(f"{where}: columns {attrs['columns']} hold {[c.size for c in cols]} values, "
                                  "expected one pixel each per row")
        if nside_key is not None and nside_key != nside:
            raise FitsFormatError(f"{where}: header NSIDE = {nside_key} but the columns hold {npix} pixels (Nside {nside})")
        if expect_nside is not None and nside != int(expect_nside):
            raise FitsFormatError(f"{where}: Nside {nside}, expected {expect_nside}")
        first, last = (_int_keyword(hdul, hdu, key, where) for key in ("FIRSTPIX", "LASTPIX"))
        if first not in (None, 0) or last not in (None, npix - 1):
            raise FitsFormatError(f"{where}: FIRSTPIX/LASTPIX = {first}/{last}, expected 0/{npix - 1} (full sky)")
        found = {key: _keyword(hdul, hdu, key) for key in keywords}
    # one column at a time into the output, each freed once converted
    maps = np.empty((len(idx), npix))
    bad_any = None
    for k, i in enumerate(idx):
        col, cols[k] = cols[k], None
        lo, hi = _extremes(col)
        if not -BAD_LIMIT < lo <= hi < BAD_LIMIT:  # UNSEEN = BAD_DATA = -1.6375e30, NaN, inf
            bad = bad_pixels(col)
            if not allow_unseen:
                raise FitsFormatError(f"{where}: {int(bad.sum())} UNSEEN/NaN pixel(s) in column {names[i]} "
                                      f"(UNSEEN = {UNSEEN:g}); pass allow_unseen=True to mask them")
            col[bad] = 0.0
            bad_any = bad if bad_any is None else bad_any | bad
            lo, hi = _extremes(col)
        if convert_units:
            rms_max = RMS_MAX_INTENSITY_K if k in intensity else RMS_RANGE_K[1]
            _check_plausible(col, lo, hi, units_in[k], factors[k] * 1e-6, rms_max, f"{where} column {names[i]}")
        if k == 0:
            _check_ordering(col, ordering, where, attrs)
        _to_ring(col, ordering, maps[k], factors[k])
        del col
    for a, b in itertools.combinations(range(len(idx)), 2):
        if np.array_equal(maps[a], maps[b]):
            raise FitsFormatError(f"{where}: columns {names[idx[a]]} and {names[idx[b]]} hold the same values "
                                  "(one copied into the other?), expected different maps")
    if bad_any is not None and ordering == "NESTED":
        bad_any = bad_any[_nested_rows(nside)]
    attrs.update({"ordering_in": ordering, "nside_in": nside, "units_in": units_in,
                  "units": "uK_CMB" if convert_units else (units_in[0] or ""),
                  "n_unseen": 0 if bad_any is None else int(bad_any.sum())})
    return HealpixMaps(maps, nside, bad_any, attrs, found)


def healpix_nside(path, hdu: int | None = None) -> int:
    """Nside of the HEALPix table in ``path`` from its header (NSIDE, else the row count)."""
    with open_fits(path) as hdul:
        hdu = _table_index(hdul, path, hdu)
        nside = _int_keyword(hdul, hdu, "NSIDE", f"{path} HDU {hdu}")
        if nside is None:
            header = hdul[hdu].header
            nside = sphere.npix_to_nside(int(header["NAXIS2"]) * int(re.match(r"\d*", header["TFORM1"]).group() or 1))
        return nside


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


def read_mask(path, *, nside_out: int | None = None, threshold: float = 0.5, column: int = 0,
              hdu: int | None = None) -> BinaryMask:
    """A mask file (column ``column``, ordering from the header) downgraded to ``nside_out``
    (default: its own) by averaging and thresholded at ``threshold`` (pixels with mean ≥ threshold
    are kept; the default 0.5 keeps f_sky close to the input's)."""
    read = read_healpix(path, [((), column)], hdu=hdu, convert_units=False)
    values = read.maps[0]
    nside_out = nside_out or read.nside
    if nside_out != read.nside:
        try:
            values = sphere.downgrade_mask(sphere.ring_to_nest(values), nside_out, "NESTED")
        except ValueError as exc:
            raise FitsFormatError(f"{path}: {exc}") from None
    return BinaryMask(values >= threshold, values, float(threshold), read.nside, str(path))


def write_healpix_table(path, columns: dict, *, ordering: str = "NESTED", units="K_CMB", extname: str = "xtension",
                        coordsys: str | None = "GALACTIC", polcconv: str | None = "COSMO", header: dict | None = None,
                        hdus=(), dtype=np.float32) -> Path:
    """Write RING maps ``{name: (npix,)}`` as a HEALPix binary table (one pixel per row) after
    an empty primary HDU, with the keywords HEALPix writes (PIXTYPE, ORDERING, INDXSCHM, NSIDE,
    COORDSYS, POLCCONV, FIRSTPIX, LASTPIX, BAD_DATA).

    ordering: the ORDERING keyword; the data are reordered to NESTED when it is ``'NESTED'`` and
    written as given otherwise. units: one TUNIT for all columns, a list, or None (no TUNIT).
    coordsys, polcconv: None omits the keyword. header: extra/overriding keywords (None values
    delete). hdus: further HDUs written after the table.
    """
    from astropy.io import fits

    names = list(columns)
    data = np.stack([np.asarray(columns[n], dtype=np.float64) for n in names])
    npix = data.shape[-1]
    if ordering == "NESTED":
        data = sphere.ring_to_nest(data)
    units = [units] * len(names) if units is None or isinstance(units, str) else list(units)
    cols = [fits.Column(name=n, format="E" if np.dtype(dtype) == np.float32 else "D", unit=unit,
                        array=data[k].astype(dtype)) for k, (n, unit) in enumerate(zip(names, units))]
    table = fits.BinTableHDU.from_columns(cols, name=extname)
    keys = {"PIXTYPE": "HEALPIX", "ORDERING": ordering, "INDXSCHM": "IMPLICIT",
            "NSIDE": sphere.npix_to_nside(npix), "COORDSYS": coordsys, "POLCCONV": polcconv,
            "FIRSTPIX": 0, "LASTPIX": npix - 1, "BAD_DATA": UNSEEN, **(header or {})}
    for key, value in keys.items():
        if value is not None:
            table.header[key] = value
        elif key in table.header:
            del table.header[key]
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fits.HDUList([fits.PrimaryHDU(), table, *hdus]).writeto(path, overwrite=True)
    return path
