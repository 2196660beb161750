"""The Planck PR3 products and FFP10 simulations (layouts in /work/shared/PLANCK_FORMATS.md):
file names, column names, POLCCONV, beams, and the sources of the four pipelines.

Everything read is a :class:`StokesMaps`: full-sky Q, U (and I), RING, float64, μK_CMB, in the
COSMO convention. The tables are read by :func:`ensemble.healpix_fits.read_healpix` (ORDERING,
NSIDE, units and UNSEEN checks); on top of it:

* ``POLCCONV``: ``'COSMO'`` is kept, ``'IAU'`` flips the sign of U; a missing key is taken as
  COSMO (Planck's and healpy's convention), recorded as ``"COSMO (assumed)"`` and in
  ``attrs["notes"]``; any other value is an error.
* Component-separated maps carry their beam transfer function in a further HDU with
  ``INT_BEAM``/``POL_BEAM`` columns (found by its columns, not its name); it is taken to exclude
  the pixel window (unconfirmed for the real files; the preparation divides by the pixel window
  separately unless told otherwise).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np

from . import sphere
from .beams import check_beam, check_fwhm, gaussian_beam
from .healpix_fits import (FitsFormatError, FitsFormatWarning, add_note, healpix_nside, open_fits,
                           read_healpix, write_healpix_table)
from .sources import Source

__all__ = [
    "KINDS", "PIPELINES", "COMP_MAP_COLUMNS", "CMB_PATTERN", "NOISE_PATTERN", "MASK_NAME", "DUST_NAME",
    "PlanckFormatWarning", "StokesMaps", "BeamTransfer", "component_map_name", "read_qu", "read_component_map",
    "read_beam", "common_nside", "sum_simulation", "FFP10Simulations", "write_component_map", "PlanckSource", "SmicaSource",
    "NilcSource", "SevemSource", "CommanderSource",
]

KINDS = ("cmb+noise", "cmb", "noise")
"""The kinds of FFP10 simulation: CMB k + noise k (the paper's pairing), CMB only, noise only.
A kind with ``+`` is the sum of the kinds it names."""

PIPELINES = ("smica", "nilc", "sevem", "commander")

Q_NAMES = ("Q_STOKES", "Q_POLARISATION", "Q_POLARIZATION", "Q")
U_NAMES = ("U_STOKES", "U_POLARISATION", "U_POLARIZATION", "U")
I_NAMES = ("I_STOKES", "TEMPERATURE", "I", "T")
COMP_MAP_COLUMNS = ("I_STOKES", "Q_STOKES", "U_STOKES", "TMASK", "PMASK",
                    "I_STOKES_INP", "Q_STOKES_INP", "U_STOKES_INP", "TMASKINP", "PMASKINP")
"""The columns of the ``COMP-MAP`` table of a full-mission component-separated map (splits:
the first three)."""

COMPONENT_MAP = "COM_CMB_IQU-{pipeline}_{nside}_{release}_{split}.fits"
CMB_PATTERN = "dx12_v3_{method}_cmb_mc_{k:05d}_raw.fits"
NOISE_PATTERN = "dx12_v3_{method}_noise_mc_{k:05d}_raw.fits"
MASK_NAME = "COM_Mask_CMB-common-Mask-Pol_{nside:04d}_R3.00.fits"
DUST_NAME = "COM_SimMap_thermaldust-ffp10-skyinbands-353_{nside:04d}_R3.00_full.fits"


class PlanckFormatWarning(FitsFormatWarning):
    """A Planck header value was missing and a documented default was assumed."""


def component_map_name(pipeline: str, nside: int, split: str = "full", release: str = "R3.00") -> str:
    """The file name of a component-separated map, e.g. ``COM_CMB_IQU-smica_2048_R3.00_full.fits``."""
    return COMPONENT_MAP.format(pipeline=pipeline, nside=f"{nside:04d}", release=release, split=split)


def absolute(path) -> Path:
    """``path`` made absolute and normalised (symbolic links kept), as recorded in attrs."""
    return Path(os.path.abspath(path))


def kind_parts(kind: str) -> tuple[str, ...]:
    """The kinds a simulation kind sums (``"cmb+noise"`` → ``("cmb", "noise")``)."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    return tuple(kind.split("+"))


@dataclass
class StokesMaps:
    """Q, U (and I) ``(npix,)`` float64 μK_CMB RING COSMO; ``beam``: polarization b_l or None;
    ``i_beam``: intensity b_l or None; ``bad``: pixels that were UNSEEN (set to 0) or None;
    ``attrs``: what was read and how, with ``notes`` (list of str: the readers' assumptions and
    doubts, each naming its file)."""

    q: np.ndarray
    u: np.ndarray
    nside: int
    i: np.ndarray | None = None
    beam: np.ndarray | None = None
    bad: np.ndarray | None = None
    attrs: dict = field(default_factory=dict)
    i_beam: np.ndarray | None = None


def _polcconv(value: str | None, where: str, attrs: dict) -> float:
    """The sign applied to U for the POLCCONV ``value``; records ``attrs["polcconv"]``."""
    if value is None:
        attrs["polcconv"] = "COSMO (assumed)"
        add_note(attrs, f"{where}: no POLCCONV keyword; assumed COSMO", PlanckFormatWarning)
        return 1.0
    if value == "COSMO":
        attrs["polcconv"] = "COSMO"
        return 1.0
    if value == "IAU":
        attrs["polcconv"] = "IAU (U flipped to COSMO)"
        return -1.0
    raise FitsFormatError(f"{where}: keyword POLCCONV = {value!r}, expected 'COSMO' or 'IAU'")


def read_qu(path, *, intensity: bool = False, hdu: int | None = None, allow_unseen: bool = False,
            assume_units: str | None = None, expect_nside: int | None = None) -> StokesMaps:
    """Q, U (and I if ``intensity``) of a HEALPix map file: by name (``Q_STOKES``,
    ``Q_POLARISATION``, …) else at positions 1, 2 (I at 0). No beam (see :func:`read_component_map`)."""
    wanted = ([(I_NAMES, 0)] if intensity else []) + [(Q_NAMES, 1), (U_NAMES, 2)]
    read = read_healpix(path, wanted, hdu=hdu, allow_unseen=allow_unseen, assume_units=assume_units,
                        expect_nside=expect_nside, keywords=("POLCCONV",), intensity=(0,) if intensity else ())
    polcconv = read.keywords["POLCCONV"]
    read.attrs["polcconv_in"] = None if polcconv is None else str(polcconv).strip()
    read.maps[-1] *= _polcconv(read.attrs["polcconv_in"], f"{path} HDU {read.attrs['hdu']}", read.attrs)
    return StokesMaps(read.maps[-2], read.maps[-1], read.nside, i=read.maps[0] if intensity else None,
                      bad=read.bad, attrs=read.attrs)


@dataclass(frozen=True)
class BeamTransfer:
    """Beam transfer functions ``(lmax+1,)`` of a component-separated map (from ``file``/HDU)."""

    int_beam: np.ndarray
    pol_beam: np.ndarray
    source: str


def read_beam(path) -> BeamTransfer | None:
    """The HDU with INT_BEAM and POL_BEAM columns (any extension name), or None if there is none;
    each column checked by :func:`ensemble.beams.check_beam`."""
    from astropy.io import fits

    with open_fits(path) as hdul:
        for i, h in enumerate(hdul):
            if not isinstance(h, fits.BinTableHDU):
                continue
            upper = [n.upper() for n in h.columns.names]
            if "INT_BEAM" in upper and "POL_BEAM" in upper:
                try:
                    bt, bp = (np.array(h.data.field(upper.index(c)), dtype=np.float64).ravel()
                              for c in ("INT_BEAM", "POL_BEAM"))
                except Exception as exc:  # noqa: BLE001
                    raise FitsFormatError(f"{path} HDU {i}: cannot read INT_BEAM/POL_BEAM ({exc})") from exc
                where = f"{path} HDU {i} ({h.name})"
                return BeamTransfer(check_beam(bt, f"INT_BEAM of {where}"), check_beam(bp, f"POL_BEAM of {where}"),
                                    where)
    return None


def _gaussian(fwhm_arcmin: float, nside: int, spin: int = 2) -> np.ndarray:
    """The Gaussian b_l ``(4·nside + 1,)`` that replaces a file's beam (spin 2: polarization,
    0: intensity), checked by :func:`ensemble.beams.check_beam`."""
    fwhm = check_fwhm(fwhm_arcmin, "gaussian beam")
    return check_beam(gaussian_beam(fwhm, 4 * nside, spin=spin), _gaussian_name(fwhm, spin))


def _gaussian_name(fwhm_arcmin: float, spin: int = 2) -> str:
    return f"gaussian fwhm={float(fwhm_arcmin):g} arcmin (spin {spin})"


def read_component_map(path, *, fwhm_arcmin: float | None = None, intensity: bool = False,
                       allow_unseen: bool = False, expect_nside: int | None = None) -> StokesMaps:
    """A component-separated map (SMICA, NILC, SEVEM, Commander; full or split) with its beam.

    beam: the ``POL_BEAM`` column of the beam HDU, or, if ``fwhm_arcmin`` is given, the spin-2
    Gaussian of that FWHM up to l = 4·Nside (which then overrides the file's beam); i_beam:
    likewise ``INT_BEAM`` or the spin-0 Gaussian.
    """
    maps = read_qu(path, intensity=intensity, allow_unseen=allow_unseen, expect_nside=expect_nside)
    if fwhm_arcmin is not None:
        maps.beam, maps.attrs["beam"] = _gaussian(fwhm_arcmin, maps.nside), _gaussian_name(fwhm_arcmin)
        maps.i_beam = _gaussian(fwhm_arcmin, maps.nside, spin=0)
        return maps
    beam = read_beam(path)
    if beam is None:
        raise FitsFormatError(f"{path}: no beam HDU (a table with INT_BEAM and POL_BEAM columns); "
                              "pass fwhm_arcmin to use a Gaussian beam")
    maps.beam, maps.i_beam = beam.pol_beam, beam.int_beam
    maps.attrs["beam"] = f"POL_BEAM of {beam.source}"
    return maps


def common_nside(parts: list[StokesMaps]) -> int:
    """The Nside of one simulation's parts (each with attrs ``files`` and ``sim``); a
    FitsFormatError naming the files if they differ."""
    if len({m.nside for m in parts}) > 1:
        files = [f for m in parts for f in m.attrs["files"]]
        raise FitsFormatError(f"simulation {parts[0].attrs['sim']}: Nside differs between {files} "
                              f"({[m.nside for m in parts]})")
    return parts[0].nside


def sum_simulation(parts: list[StokesMaps]) -> StokesMaps:
    """The sum of the Q, U (and I, if every part has it) of one simulation's parts (e.g. CMB k
    and noise k), each with attrs ``files`` and ``sim``; UNSEEN pixels of any part are UNSEEN in
    the sum; the parts' notes are concatenated. The sums are rows of one new array, U after Q,
    as the readers return them (the preparation then stacks Q, U without a copy); a single
    part keeps its arrays."""
    common_nside(parts)
    sim = parts[0].attrs["sim"]
    files = [f for m in parts for f in m.attrs["files"]]
    bad = [m.bad for m in parts if m.bad is not None]
    attrs = {"files": files, "sim": sim, "notes": [n for m in parts for n in m.attrs.get("notes", [])]}
    if len(parts) == 1:
        return StokesMaps(parts[0].q, parts[0].u, parts[0].nside, i=parts[0].i, bad=parts[0].bad, attrs=attrs)
    intensity = all(m.i is not None for m in parts)
    stokes = (["i"] if intensity else []) + ["q", "u"]
    sums = np.empty((len(stokes), parts[0].q.size))
    for row, name in zip(sums, stokes):  # no temporaries
        np.copyto(row, getattr(parts[0], name))
        for m in parts[1:]:
            row += getattr(m, name)
    return StokesMaps(sums[-2], sums[-1], parts[0].nside, i=sums[0] if intensity else None,
                      bad=np.logical_or.reduce(bad) if bad else None, attrs=attrs)


def _indices(directory: Path, pattern: str, method: str) -> dict[int, Path]:
    prefix, suffix = (part.format(method=method) for part in pattern.split("{k:05d}"))
    regex = re.compile(re.escape(prefix) + r"(\d{5})" + re.escape(suffix) + "$")
    found = {}
    for p in directory.glob(f"{prefix}*{suffix}"):
        m = regex.match(p.name)
        if m:
            found[int(m.group(1))] = p
    return dict(sorted(found.items()))


class FFP10Simulations:
    """The FFP10 simulations of one pipeline in ``directory``: CMB k, noise k, or their sum.

    kind: one of :data:`KINDS` (``"cmb+noise"``: ids held by both). Missing indices inside the
    range found on disk (e.g. CMB 00970) are skipped and recorded in :attr:`skipped`;
    :meth:`read` checks that the CMB and noise maps share Nside.
    """

    def __init__(self, directory, method: str, *, kind: str = KINDS[0], cmb_pattern: str = CMB_PATTERN,
                 noise_pattern: str = NOISE_PATTERN):
        self.parts = kind_parts(kind)
        self.directory, self.method, self.kind = Path(directory), method, kind
        self.patterns = {"cmb": cmb_pattern, "noise": noise_pattern}
        self.files = {part: _indices(self.directory, self.patterns[part], method) for part in self.parts}
        sets = [set(self.files[p]) for p in self.parts]
        self.ids = np.array(sorted(set.intersection(*sets)), dtype=np.int64)
        span = set(range(min(max(s, default=-1) for s in sets) + 1))  # pairs exist up to the shorter set
        self.skipped = {p: sorted(span - set(self.files[p])) for p in self.parts}
        if self.ids.size == 0:
            raise FileNotFoundError(f"{self.directory}: no FFP10 {kind} simulation of {method!r} (expected files "
                                    f"like {[self.patterns[p].format(method=method, k=0) for p in self.parts]})")

    def paths(self, k: int) -> list[Path]:
        try:
            return [self.files[p][int(k)] for p in self.parts]
        except KeyError:
            raise KeyError(f"{self.directory}: no {self.kind} simulation {k} of {self.method!r} "
                           f"(skipped: {self.skipped})") from None

    def read(self, k: int, allow_unseen: bool = False, intensity: bool = False) -> StokesMaps:
        """Q, U (and I if ``intensity``) of simulation ``k`` (CMB + noise summed for kind 'cmb+noise')."""
        parts = [read_qu(p, allow_unseen=allow_unseen, intensity=intensity) for p in self.paths(k)]
        for m in parts:
            m.attrs.update(files=[m.attrs["file"]], sim=int(k))
        return sum_simulation(parts)

    def attrs(self) -> dict:
        return {"ffp10_directory": str(self.directory), "ffp10_method": self.method, "ffp10_kind": self.kind,
                "ffp10_n": int(self.ids.size), "ffp10_skipped": dict(self.skipped)}


def write_component_map(path, iqu: np.ndarray, *, mask: np.ndarray | None, fwhm_arcmin: float = 5.0,
                        split: bool = False, beam: tuple[np.ndarray, np.ndarray] | None = None, **kwargs) -> Path:
    """A ``COMP-MAP`` file from RING μK maps ``iqu (3, npix)`` (written in K_CMB) and a 0/1 ``mask``
    (TMASK, PMASK and their ``INP`` copies), with HDU 2 ``BEAMTF``: ``beam`` = (INT_BEAM,
    POL_BEAM), default Gaussians of ``fwhm_arcmin`` for l = 0..min(4·Nside, 4096). ``split``: the
    3-column half-mission layout without beam HDU. ``kwargs`` go to
    :func:`ensemble.healpix_fits.write_healpix_table` (e.g. ``ordering``, ``polcconv``, ``header``)."""
    from astropy.io import fits

    k = np.asarray(iqu) * 1e-6
    kwargs.setdefault("extname", "COMP-MAP")
    if split:
        return write_healpix_table(path, dict(zip(COMP_MAP_COLUMNS[:3], k)), **kwargs)
    if beam is None:
        lbeam = min(4 * sphere.npix_to_nside(k.shape[-1]), 4096)
        beam = (gaussian_beam(fwhm_arcmin, lbeam, 0), gaussian_beam(fwhm_arcmin, lbeam, 2))
    cols = dict(zip(COMP_MAP_COLUMNS, [*k, mask, mask, *k, mask, mask]))
    kwargs.setdefault("units", ["K_CMB"] * 3 + [""] * 2 + ["K_CMB"] * 3 + [""] * 2)
    table = fits.BinTableHDU.from_columns(
        [fits.Column(name=name, format="D", array=np.asarray(b, dtype=np.float64))
         for name, b in zip(("INT_BEAM", "POL_BEAM"), beam)], name="BEAMTF")
    return write_healpix_table(path, cols, hdus=[table], **kwargs)


class PlanckSource(Source):
    """A Planck PR3 component-separation pipeline: the observed map
    ``COM_CMB_IQU-{pipeline}_*_R3.0*_{split}.fits`` in ``data_dir`` (highest release if several;
    or ``observed_file``) and the FFP10 simulations in ``sims_dir`` (default ``data_dir``).

    kind: one of :data:`KINDS`; fwhm_arcmin: use a Gaussian beam instead of the file's
    ``POL_BEAM`` and ``INT_BEAM`` (needed for splits without beam HDU); the simulations use the
    observed map's beam. allow_unseen: UNSEEN pixels are set to 0 instead of an error.
    intensity: also read I (for T maps; each file is still read once).
    """

    pipeline: ClassVar[str] = ""
    parts: ClassVar[dict[str, tuple[str, ...]]] = {k: kind_parts(k) for k in KINDS if "+" in k}
    observed_glob: ClassVar[str] = COMPONENT_MAP.format(pipeline="{pipeline}", nside="*", release="R3.0*",
                                                        split="{split}")

    def __init__(self, data_dir=".", *, sims_dir=None, observed_file=None, split: str = "full",
                 kind: str = KINDS[0], fwhm_arcmin: float | None = None, allow_unseen: bool = False,
                 intensity: bool = False):
        kind_parts(kind)
        self.intensity = intensity
        self.data_dir = absolute(data_dir)
        self.sims_dir = absolute(sims_dir) if sims_dir is not None else self.data_dir
        self.observed_file = absolute(observed_file) if observed_file is not None else None
        if fwhm_arcmin is not None:
            fwhm_arcmin = check_fwhm(fwhm_arcmin, f"source {self.name}")
        self.split, self.kind, self.fwhm_arcmin, self.allow_unseen = split, kind, fwhm_arcmin, allow_unseen
        self._observed = self._ffp10 = self._nside = None

    def observed_path(self) -> Path:
        if self.observed_file is not None:
            return self.observed_file
        pattern = self.observed_glob.format(pipeline=self.pipeline, split=self.split)
        found = sorted(self.data_dir.glob(pattern))
        if not found:
            raise FileNotFoundError(f"{self.data_dir}: no {self.name} map matching {pattern}")
        return found[-1]

    def observed(self) -> StokesMaps:
        if self._observed is None:
            self._observed = read_component_map(self.observed_path(), fwhm_arcmin=self.fwhm_arcmin,
                                                allow_unseen=self.allow_unseen, intensity=self.intensity)
        return self._observed

    @property
    def ffp10(self) -> FFP10Simulations:
        if self._ffp10 is None:
            self._ffp10 = FFP10Simulations(self.sims_dir, self.pipeline, kind=self.kind)
        return self._ffp10

    def simulation_ids(self) -> np.ndarray:
        return self.ffp10.ids

    def _observed_nside(self) -> int:
        if self._nside is None:
            self._nside = healpix_nside(self.observed_path())
        return self._nside

    def simulation(self, sim: int) -> StokesMaps:
        maps = self.ffp10.read(sim, allow_unseen=self.allow_unseen, intensity=self.intensity)
        if maps.nside != self._observed_nside():
            raise ValueError(f"simulation {sim} ({maps.attrs['files']}) has Nside {maps.nside} but the observed "
                             f"map {self.observed_path()} has Nside {self._observed_nside()}")
        return maps

    def simulation_files(self, sim: int) -> list[Path]:
        return self.ffp10.paths(sim)

    def simulation_beam(self) -> np.ndarray:
        """The observed map's beam, read from its beam HDU alone (or the Gaussian of ``fwhm_arcmin``)."""
        if self.fwhm_arcmin is not None:
            return _gaussian(self.fwhm_arcmin, self._observed_nside())
        if self._observed is not None:
            return self._observed.beam
        return self._file_beam().pol_beam

    def simulation_intensity_beam(self) -> np.ndarray:
        """The observed map's intensity beam (``INT_BEAM``, or the spin-0 Gaussian of ``fwhm_arcmin``)."""
        if self.fwhm_arcmin is not None:
            return _gaussian(self.fwhm_arcmin, self._observed_nside(), spin=0)
        if self._observed is not None:
            return self._observed.i_beam
        return self._file_beam().int_beam

    def _file_beam(self) -> BeamTransfer:
        beam = read_beam(self.observed_path())
        if beam is None:
            raise ValueError(f"{self.observed_path()}: no beam HDU for the simulations; set fwhm_arcmin")
        return beam

    def __getstate__(self):
        """Pickled without the cached observed maps (workers read what they need)."""
        return {**self.__dict__, "_observed": None}

    def listing(self) -> dict:
        """The FFP10 files found: :meth:`FFP10Simulations.attrs` (directory, count, skipped ids)."""
        return self.ffp10.attrs()

    def attrs(self) -> dict:
        """What sets the maps: pipeline, split, kind, files and beam."""
        path = self.observed_path()
        beam = f"POL_BEAM of {path}" if self.fwhm_arcmin is None else _gaussian_name(self.fwhm_arcmin)
        return {**super().attrs(), "pipeline": self.pipeline, "split": self.split, "sim_kind": self.kind,
                "observed_file": str(path), "sims_dir": str(self.sims_dir), "beam": beam,
                "allow_unseen": self.allow_unseen}


def _pipeline_source(pipeline: str, label: str) -> type[PlanckSource]:
    name = f"{pipeline.capitalize()}Source"
    return type(name, (PlanckSource,), {
        "name": pipeline, "pipeline": pipeline, "__module__": __name__, "__qualname__": name,
        "description": f"Planck PR3 {label} CMB map and its FFP10 simulations",
        "__doc__": f"The {label} pipeline (:class:`PlanckSource` with pipeline {pipeline!r})."})


SmicaSource, NilcSource, SevemSource, CommanderSource = (
    _pipeline_source(p, label) for p, label in zip(PIPELINES, ("SMICA", "NILC", "SEVEM", "Commander")))
