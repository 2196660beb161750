"""Masks as footprints: the unmasked pixels, their local frames and their D weights."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from . import sphere
from .healpix_fits import read_mask
from .validation import check_nside
from .weights import d_weights


@dataclass(frozen=True, eq=False)
class Footprint:
    """The unmasked part of a RING-ordered HEALPix sky.

    mask: bool ``(npix,)``, True where pixels enter the sums; weights: D-weights method
    (``ensemble.weights.METHODS``); name: label recorded in results.
    """

    mask: np.ndarray
    weights_method: str = "exponential"
    name: str = "mask"

    def __post_init__(self):
        mask = np.asarray(self.mask)
        if mask.ndim != 1:
            raise ValueError(f"mask {self.name!r}: expected a 1-D HEALPix map, got shape {mask.shape}")
        check_nside(mask.size, f"mask {self.name!r}")
        if mask.dtype != bool:
            values = np.unique(mask)
            if not np.all(np.isin(values, (0, 1))):
                raise ValueError(
                    f"mask {self.name!r}: expected a binary mask (0/1 or bool), got values such as "
                    f"{values[(values != 0) & (values != 1)][:3]}; threshold it first"
                )
            mask = mask.astype(bool)
        if not mask.any():
            raise ValueError(f"mask {self.name!r}: no unmasked pixel (empty mask)")
        mask.setflags(write=False)
        object.__setattr__(self, "mask", mask)

    @classmethod
    def full_sky(cls, nside: int, **kwargs) -> "Footprint":
        """The whole sphere."""
        return cls(np.ones(sphere.nside_to_npix(nside), bool), name="full-sky", **kwargs)

    @classmethod
    def from_fits(cls, path, nside: int, *, column: int = 0, threshold: float = 0.5, hdu: int | None = None,
                  weights_method: str = "exponential") -> "Footprint":
        """The mask in column ``column`` of a HEALPix FITS file (ordering from its header),
        averaged to ``nside`` and kept where the mean is ≥ ``threshold``
        (:func:`ensemble.healpix_fits.read_mask`); named after the file."""
        mask = read_mask(path, nside_out=nside, threshold=threshold, column=column, hdu=hdu)
        return cls(mask.mask, weights_method=weights_method, name=Path(path).name)

    @classmethod
    def from_npy(cls, path, nside: int, *, weights_method: str = "exponential") -> "Footprint":
        """The mask in a ``.npy`` file: a RING array ``(12·nside²,)`` of booleans or 0/1
        (True/1: the pixel is used); named after the file."""
        path = Path(path)
        what = f"mask file {path}: not a .npy array of booleans or 0/1"
        try:
            values = np.load(path, allow_pickle=False)
        except (ValueError, OSError, EOFError) as exc:
            if isinstance(exc, FileNotFoundError):
                raise FileNotFoundError(f"mask file {path}: no such file") from None
            raise ValueError(f"{what} ({type(exc).__name__}: {exc})") from None
        if not isinstance(values, np.ndarray) or values.ndim != 1:
            raise ValueError(f"{what} (got {type(values).__name__} of shape {getattr(values, 'shape', None)})")
        if values.dtype != bool and not (values.dtype.kind in "iuf" and np.isin(values, (0, 1)).all()):
            odd = values if values.dtype.kind not in "iuf" else values[~np.isin(values, (0, 1))]
            raise ValueError(f"{what} (dtype {values.dtype}, values such as {odd[:3].tolist()})")
        if values.size != sphere.nside_to_npix(nside):
            raise ValueError(f"mask file {path}: {values.size} pixels, expected 12·{nside}² = "
                             f"{sphere.nside_to_npix(nside)} (Nside {nside}, RING)")
        return cls(values.astype(bool), weights_method=weights_method, name=path.name)

    @property
    def nside(self) -> int:
        return sphere.npix_to_nside(self.mask.size)

    @cached_property
    def pixels(self) -> np.ndarray:
        """Indices of the unmasked pixels, int64 ``(n,)``."""
        return np.flatnonzero(self.mask).astype(np.int64)

    @property
    def fsky(self) -> float:
        """Unmasked fraction of the sphere."""
        return self.pixels.size / self.mask.size

    @property
    def pixel_area(self) -> float:
        """Solid angle of one pixel (sr)."""
        return 4 * np.pi / self.mask.size

    @cached_property
    def runs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The unmasked pixels as the kernels visit them: runs of consecutive pixels within one
        ring, ``[first, stop)`` int64 ``(nrun, 2)``; cos θ and sin θ of each run's ring, float64
        ``(nrun, 2)``; cos φ and sin φ of each unmasked pixel, float64 ``(2, n)``."""
        info = sphere.ring_info(self.nside)
        ringstart = info["ringstart"].astype(np.int64)
        mask = self.mask
        first_of_ring = np.zeros(mask.size, bool)
        first_of_ring[ringstart] = True
        last_of_ring = np.roll(first_of_ring, -1)
        starts = np.flatnonzero(mask & (first_of_ring | ~np.roll(mask, 1)))
        stops = np.flatnonzero(mask & (last_of_ring | ~np.roll(mask, -1))) + 1
        theta = info["theta"][np.searchsorted(ringstart, starts, side="right") - 1]
        phi = sphere.pixel_angles(self.nside)[1][self.pixels]
        ring = np.stack([np.cos(theta), np.sin(theta)], -1)
        return np.stack([starts, stops], -1), ring, np.stack([np.cos(phi), np.sin(phi)])

    @cached_property
    def weights(self) -> np.ndarray:
        """D weights of the unmasked pixels ``(n,)``, mean 1; exactly 1 on the full sky."""
        if self.mask.all():
            return np.ones(self.pixels.size)
        return d_weights(sphere.pixel_vectors(self.nside)[self.pixels], self.weights_method)

    @cached_property
    def digest(self) -> str:
        """Short hash of the mask pixels, recorded with results."""
        return hashlib.sha256(np.packbits(self.mask).tobytes()).hexdigest()[:16]

    def attrs(self) -> dict:
        """Provenance attributes of this footprint."""
        return {
            "mask": self.name,
            "mask_sha256": self.digest,
            "fsky": self.fsky,
            "d_weights": self.weights_method,
        }


def galactic_cut(nside: int, latitude_deg: float) -> np.ndarray:
    """Bool mask ``(npix,)`` that removes |b| < ``latitude_deg`` (assuming Galactic coordinates)."""
    z = sphere.pixel_vectors(nside)[:, 2]
    return np.abs(z) >= np.sin(np.radians(latitude_deg))
