"""The ``files`` source: any component-separation map and its simulations, described in the
config alone (no code, no plug-in).

The observed file and the simulation patterns (``{k:05d}``-style, a CMB and a noise pattern;
relative to ``data_dir``), the HDU and the Q, U columns (names or 0-based positions), the
pixel ordering, the units and the polarisation convention (``auto``: from the header), and
the input beam: a Gaussian FWHM, a column of a FITS beam table, or a text file of b_l. The
tables are read by :func:`ensemble.healpix_fits.read_healpix`; the mask is the measure
section's (``mask: {kind: fits | file, path: ...}``)."""

from __future__ import annotations

import re
import string
from pathlib import Path
from typing import ClassVar

import numpy as np

from . import sphere
from .beams import check_beam, check_fwhm
from .conventions import digest
from .healpix_fits import healpix_nside, open_fits, read_healpix, unit_factor
from .planck import (KINDS, Q_NAMES, U_NAMES, StokesMaps, _gaussian, _gaussian_name, _polcconv, absolute, kind_parts,
                     sum_simulation)
from .sources import Source

ORDERINGS = ("auto", "RING", "NESTED")
FITS_SUFFIXES = (".fits", ".fit", ".fz", ".fits.gz")


def _pattern_regex(pattern: str) -> tuple[str, str]:
    """``(regex, glob)`` of a simulation file pattern; ValueError unless it has exactly one
    field, ``{k}`` (e.g. ``{k:05d}``)."""
    regex, glob, fields = "", "", 0
    for literal, name, _, _ in string.Formatter().parse(pattern):
        regex, glob = regex + re.escape(literal), glob + literal
        if name is not None:
            if name != "k":
                raise ValueError(f"pattern {pattern!r}: the only field is {{k}} (e.g. {{k:05d}}), got {{{name}}}")
            regex, glob, fields = regex + r"(\d+)", glob + "*", fields + 1
    if fields != 1:
        raise ValueError(f"pattern {pattern!r}: expected one field {{k}} (e.g. {{k:05d}}) for the simulation id, "
                         f"got {fields}")
    return regex, glob


def pattern_ids(directory: Path, pattern: str) -> dict[int, Path]:
    """``{k: path}`` of the files in ``directory`` matching ``pattern`` (one field ``{k...}``)."""
    regex, glob = _pattern_regex(pattern)
    found = {}
    for path in (directory / Path(pattern).parent).glob(Path(glob).name):
        match = re.fullmatch(regex, str(path.relative_to(directory)))
        if match and (directory / pattern.format(k=int(match.group(1)))) == path:
            found[int(match.group(1))] = path
    return dict(sorted(found.items()))


class FilesSource(Source):
    """A source configured by its files (see the module doc).

    observed: the observed file; cmb, noise: patterns of the simulation files (kind
    ``cmb+noise`` sums CMB k and noise k); hdu: the table (default: the first HEALPix table);
    columns: Q and U (names or positions; default Q_STOKES/U_STOKES… else positions 1, 2);
    ordering: ``auto`` (the header's ORDERING) or the true ordering when the header is wrong;
    units: ``auto`` (TUNITn) or the unit of the values (``K_CMB``, ``uK_CMB``, …); polcconv:
    ``auto`` (POLCCONV, COSMO if absent), ``COSMO`` or ``IAU``; beam: ``{fwhm_arcmin: x}``,
    ``{file: beam.fits, column: POL_BEAM, hdu: 1}`` or ``{file: bl.txt, column: 1}`` (text,
    one row per l from 0; ``column`` is needed if the file or HDU has more than one). The
    configuration and the beam file are checked when the source is built."""

    name = "files"
    description = "any HEALPix Q/U files and simulation patterns, described in the config"
    parts: ClassVar[dict[str, tuple[str, ...]]] = {k: kind_parts(k) for k in KINDS if "+" in k}

    def __init__(self, observed, cmb: str | None = None, noise: str | None = None, *, data_dir=".",
                 kind: str = KINDS[0], hdu: int | None = None, columns=("Q", "U"), ordering: str = "auto",
                 units: str = "auto", polcconv: str = "auto", beam: dict, allow_unseen: bool = False):
        self.parts_read = kind_parts(kind)
        self.patterns = {"cmb": cmb, "noise": noise}
        missing = [p for p in self.parts_read if self.patterns[p] is None]
        if missing:
            raise ValueError(f"files source: kind {kind!r} needs the pattern(s) {missing}")
        if ordering not in ORDERINGS or polcconv not in ("auto", "COSMO", "IAU"):
            raise ValueError(f"files source: ordering must be one of {ORDERINGS} and polcconv auto, COSMO or IAU "
                             f"(got {ordering!r}, {polcconv!r})")
        keys = set(beam) if isinstance(beam, dict) else set()
        if not (keys == {"fwhm_arcmin"} or {"file"} <= keys <= {"file", "column", "hdu"}):
            raise ValueError(f"files source: beam must be {{fwhm_arcmin: x}} or {{file, column, hdu}}, got {beam}")
        for part in self.parts_read:
            _pattern_regex(self.patterns[part])
        columns = list(columns)
        if not (len(columns) == 2 and (all(isinstance(c, str) for c in columns)
                                       or all(_position(c) for c in columns))):
            raise ValueError(f"files source: columns must be [Q, U], two names or two 0-based positions, got {columns}")
        if not (hdu is None or _position(hdu)):
            raise ValueError(f"files source: hdu must be a 0-based HDU index, got {hdu!r}")
        if units != "auto":
            unit_factor(units, "files source: units")
        self.data_dir = absolute(data_dir)
        self.observed_file = absolute(self.data_dir / observed)
        self.kind, self.hdu, self.columns = kind, hdu, columns
        self.ordering, self.units, self.polcconv, self.beam_spec = ordering, units, polcconv, dict(beam)
        self.allow_unseen = allow_unseen
        self._files = None
        if "fwhm_arcmin" in beam:
            check_fwhm(beam["fwhm_arcmin"], "files source: beam")
            self._file_beam = None
        else:
            self._file_beam = self._read_beam_file()

    def _wanted(self) -> list:
        """Q, U as wanted by :func:`ensemble.healpix_fits.read_healpix`: the names Q, U stand for
        the Planck names (else positions 1, 2); other names must be in the file."""
        names = {"Q": Q_NAMES, "U": U_NAMES}
        return [((), c) if isinstance(c, int) else (names[c], pos) if c in names else ((c.upper(),), None)
                for c, pos in zip(self.columns, (1, 2))]

    def read(self, path: Path) -> StokesMaps:
        """Q, U of one file in μK, RING, COSMO, by the configured columns, ordering, units, convention."""
        read = read_healpix(path, self._wanted(), hdu=self.hdu, units=None if self.units == "auto" else self.units,
                            allow_unseen=self.allow_unseen, keywords=("POLCCONV",))
        maps, attrs = read.maps, read.attrs
        if self.ordering != "auto" and self.ordering != attrs["ordering_in"]:
            reorder = sphere.nest_to_ring if self.ordering == "NESTED" else sphere.ring_to_nest
            maps = np.stack([reorder(m) for m in maps])
            attrs["ordering_in"] = f"{self.ordering} (the config's; the header says {attrs['ordering_in']})"
        header = read.keywords["POLCCONV"]
        convention = (None if header is None else str(header).strip()) if self.polcconv == "auto" else self.polcconv
        maps[1] *= _polcconv(convention, f"{path} HDU {attrs['hdu']}", attrs)
        return StokesMaps(maps[0], maps[1], read.nside, bad=read.bad, attrs=attrs)

    def _beam_name(self) -> str:
        spec = self.beam_spec
        if "fwhm_arcmin" in spec:
            return _gaussian_name(spec["fwhm_arcmin"])
        path = absolute(self.data_dir / spec["file"])
        where = f"{path} HDU {spec.get('hdu', 1)}" if path.name.lower().endswith(FITS_SUFFIXES) else path
        return f"column {spec.get('column', 0)} of {where}"

    def _read_beam_file(self) -> np.ndarray:
        """The b_l of the beam file (a FITS table or text, one row per l from 0), checked by
        :func:`ensemble.beams.check_beam`; ValueError naming the file, HDU and column."""
        spec = self.beam_spec
        path, hdu = absolute(self.data_dir / spec["file"]), spec.get("hdu", 1)
        if not path.name.lower().endswith(FITS_SUFFIXES):
            try:
                rows = np.loadtxt(path, ndmin=2)
            except ValueError as exc:
                raise ValueError(f"{path}: not a text beam file of numbers ({exc})") from None
            return check_beam(rows[:, _beam_column(spec, list(range(rows.shape[1])), path)], self._beam_name())
        from astropy.io import fits

        with open_fits(path, gzipped=True) as hdul:
            if not (_position(hdu) and hdu < len(hdul) and isinstance(hdul[hdu], fits.BinTableHDU)):
                raise ValueError(f"{path}: beam HDU {hdu!r} is not a table (the file has {len(hdul)} HDUs)")
            column = _beam_column(spec, hdul[hdu].columns.names, f"{path} HDU {hdu}")
            return check_beam(np.array(hdul[hdu].data.field(column), dtype=np.float64).ravel(), self._beam_name())

    def _beam(self, nside: int | None = None) -> np.ndarray:
        """The beam: the file's, or the Gaussian up to l = 4·``nside`` (default: the observed file's)."""
        if self._file_beam is not None:
            return self._file_beam
        return _gaussian(self.beam_spec["fwhm_arcmin"], nside or healpix_nside(self.observed_file, self.hdu))

    def observed(self) -> StokesMaps:
        maps = self.read(self.observed_file)
        maps.beam, maps.attrs["beam"] = self._beam(maps.nside), self._beam_name()
        return maps

    @property
    def files(self) -> dict[str, dict[int, Path]]:
        if self._files is None:
            files = {p: pattern_ids(self.data_dir, self.patterns[p]) for p in self.parts_read}
            for part, found in files.items():
                same = [k for k, path in found.items() if absolute(path) == self.observed_file]
                if same:
                    raise ValueError(f"files source: the {part} pattern {self.patterns[part]!r} matches the observed "
                                     f"file {self.observed_file} (as simulation {same[0]}); make the patterns "
                                     "match the simulations only")
            self._files = files
        return self._files

    def simulation_ids(self) -> np.ndarray:
        ids = set.intersection(*(set(f) for f in self.files.values()))
        if not ids:
            raise FileNotFoundError(f"{self.data_dir}: no {self.kind} simulation files like "
                                    f"{[self.patterns[p] for p in self.parts_read]}")
        return np.array(sorted(ids), dtype=np.int64)

    def simulation_files(self, sim: int) -> list[Path]:
        return [self.files[part][sim] for part in self.parts_read if sim in self.files[part]]

    def simulation(self, sim: int) -> StokesMaps:
        parts = []
        for part in self.parts_read:
            if sim not in self.files[part]:
                raise KeyError(f"{self.data_dir}: no {part} file of simulation {sim} ({self.patterns[part]})")
            maps = self.read(self.files[part][sim])
            maps.attrs.update(files=[maps.attrs["file"]], sim=int(sim))
            parts.append(maps)
        return sum_simulation(parts)

    def simulation_beam(self) -> np.ndarray:
        return self._beam()

    def listing(self) -> dict:
        return {f"files_{p}_n": len(f) for p, f in self.files.items()}

    def attrs(self) -> dict:
        return {**super().attrs(), "sim_kind": self.kind, "observed_file": str(self.observed_file),
                "patterns": [str(self.data_dir / self.patterns[p]) for p in self.parts_read], "hdu": self.hdu,
                "columns": self.columns, "ordering": self.ordering, "units_in": self.units,
                "polcconv": self.polcconv, "beam": self._beam_name(), "allow_unseen": self.allow_unseen,
                **({} if self._file_beam is None else {"beam_sha256": digest(self._file_beam)})}


def _position(value) -> bool:
    """Whether ``value`` is a 0-based index (an int ≥ 0, not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def _beam_column(spec: dict, names: list, where) -> int:
    """The index of the beam ``column`` of ``spec`` (a name or a position) among ``names``; the
    only column if it is not given. ValueError naming ``where`` otherwise."""
    column = spec.get("column")
    if column is None:
        if len(names) == 1:
            return 0
        raise ValueError(f"{where}: {len(names)} columns and no beam column; give beam.column (0-based position"
                         f"{' or name' if isinstance(names[0], str) else ''} of b_l)")
    upper = [str(n).upper() for n in names]
    if _position(column) and column < len(names):
        return column
    if isinstance(column, str) and column.upper() in upper and isinstance(names[0], str):
        return upper.index(column.upper())
    raise ValueError(f"{where}: no beam column {column!r} (columns: {names})")
