"""Patches of the sky for local statistics: which unmasked pixels each patch sums, and the
parallel transport of every pixel's frame to its patch centre (METHOD.md §10).

A scheme is the pixels of a coarse HEALPix grid (a partition of the sphere) or discs of a
given radius around the coarse pixels' centres or around given centres. For each unmasked
pixel p of a patch with centre c, β is the angle from the local e_θ(p) to e_θ(c) carried to p
along the great circle from c (parallel transport keeps angles to the geodesic, so β is the
difference of the geodesic's angles from e_θ at p and at c); a tensor's traceless part in the
transported frame is its local one times e^{−2iβ}.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import ducc0
import numpy as np

from . import sphere
from .validation import check_nside


@dataclass(frozen=True)
class Patches:
    """A patch scheme.

    nside: the coarse HEALPix grid (RING) whose pixels are the patches (``radius_deg`` None)
    or whose pixel centres are the disc centres; radius_deg: disc radius (degrees, < 90);
    centres: explicit disc centres ``((lon, lat), …)`` in degrees instead of the grid (needs
    ``radius_deg``); min_fraction: a patch is kept if at least this fraction of its pixels is
    unmasked.
    """

    nside: int = 2
    radius_deg: float | None = None
    centres: tuple[tuple[float, float], ...] | None = None
    min_fraction: float = 0.5

    def __post_init__(self):
        check_nside(12 * int(self.nside) ** 2, "patches")
        if self.radius_deg is not None and not 0 < self.radius_deg < 90:
            raise ValueError(f"patches: disc radius {self.radius_deg!r} degrees, expected in (0, 90)")
        if self.centres is not None:
            if self.radius_deg is None:
                raise ValueError("patches: explicit centres need a disc radius (radius_deg)")
            centres = np.asarray(self.centres, dtype=np.float64)
            if centres.ndim != 2 or centres.shape[1] != 2 or centres.shape[0] == 0 or not np.isfinite(centres).all():
                raise ValueError(f"patches: centres must be a non-empty list of (lon, lat) degrees, got {self.centres!r}")
            if np.any(np.abs(centres[:, 1]) > 90):
                raise ValueError(f"patches: centre latitudes must lie in [-90, 90], got {centres[:, 1].tolist()}")
            object.__setattr__(self, "centres", tuple((float(a), float(b)) for a, b in centres))
        if not 0 <= self.min_fraction <= 1:
            raise ValueError(f"patches: min_fraction {self.min_fraction!r}, expected in [0, 1]")

    @property
    def kind(self) -> str:
        return "healpix" if self.radius_deg is None else "discs"

    def attrs(self) -> dict:
        """What the scheme is, recorded with results."""
        out = {"patch_scheme": self.kind, "patch_nside": int(self.nside), "patch_min_fraction": self.min_fraction}
        if self.radius_deg is not None:
            out["patch_radius_deg"] = self.radius_deg
        if self.centres is not None:
            out["patch_centres"] = [list(c) for c in self.centres]
        return out

    def centre_vectors(self) -> np.ndarray:
        """Unit vectors of all the scheme's centres, ``(ncentre, 3)``."""
        if self.centres is None:
            return sphere.pixel_vectors(self.nside)
        lon, lat = np.radians(np.asarray(self.centres)).T
        return np.stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)], -1)

    def layout(self, footprint) -> "Layout":
        """The membership of ``footprint``'s unmasked pixels (cached per footprint)."""
        cache = footprint.__dict__.setdefault("_patch_layouts", {})
        if self not in cache:
            cache[self] = Layout.build(self, footprint)
        return cache[self]


def _frame(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """e_θ and e_φ at unit vectors ``(n, 3)`` (the poles get the frame of φ = 0)."""
    x, y, z = vectors.T
    rho = np.hypot(x, y)
    cp, sp = np.where(rho > 0, x / np.where(rho > 0, rho, 1), 1.0), np.where(rho > 0, y / np.where(rho > 0, rho, 1), 0.0)
    return np.stack([z * cp, z * sp, -rho], -1), np.stack([-sp, cp, np.zeros_like(z)], -1)


def transport_rotation(pixels: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(cos 2β, sin 2β) ``(2, n)`` for pixel and centre unit vectors ``(n, 3)`` each: β is the
    angle (from e_θ towards e_φ) at the pixel of the centre's e_θ parallel-transported to it
    along their great circle; 0 where they coincide."""
    e_theta_p, e_phi_p = _frame(pixels)
    e_theta_c, e_phi_c = _frame(centres)
    cos_d = np.einsum("ij,ij->i", pixels, centres)[:, None]
    at_centre = pixels - cos_d * centres  # direction of the geodesic at c, towards p
    at_pixel = cos_d * pixels - centres  # its direction at p, away from c
    z_c = np.einsum("ij,ij->i", at_centre, e_theta_c) + 1j * np.einsum("ij,ij->i", at_centre, e_phi_c)
    z_p = np.einsum("ij,ij->i", at_pixel, e_theta_p) + 1j * np.einsum("ij,ij->i", at_pixel, e_phi_p)
    turn = z_p * np.conj(z_c)
    size = np.abs(turn)
    tiny = size <= 1e-24
    turn = np.where(tiny, 1.0, turn / np.where(tiny, 1.0, size))
    turn2 = turn * turn
    return np.stack([turn2.real, turn2.imag])


@dataclass(frozen=True, eq=False)
class Layout:
    """The patches of a scheme on a footprint, as the kernel visits them
    (:func:`ensemble.kernels.fused_map_tensors`): ``groups`` of disjoint patches, each
    ``(patch (n,), rotation (2, n), members)`` with the index in ``members`` of every unmasked
    pixel's patch (``members.size`` for a pixel in none of the group), the (cos 2β, sin 2β) of
    its transport to that patch's centre (:func:`transport_rotation`) and the patches of the
    group (indices of the kept patches). A partition is one group; overlapping discs take as
    many kernel passes as groups. ``ids`` are the kept patches (coarse pixel or centre index),
    ``centres (npatch, 3)`` their centres' unit vectors and ``lon``/``lat`` (degrees),
    ``pixels`` their unmasked pixel counts and ``fraction`` of their pixels unmasked."""

    scheme: Patches
    groups: tuple
    ids: np.ndarray
    centres: np.ndarray
    lon: np.ndarray
    lat: np.ndarray
    pixels: np.ndarray
    fraction: np.ndarray

    @property
    def size(self) -> int:
        return self.ids.size

    @cached_property
    def tangent_frames(self) -> np.ndarray:
        """(e_θ, e_φ) at every centre, ``(npatch, 3, 2)``."""
        return np.stack(_frame(self.centres), -1)

    @classmethod
    def build(cls, scheme: Patches, footprint) -> "Layout":
        vectors = sphere.pixel_vectors(footprint.nside)
        centres = scheme.centre_vectors()
        if scheme.radius_deg is None:
            if scheme.nside > footprint.nside:
                raise ValueError(f"patches: Nside {scheme.nside} is finer than the maps' Nside {footprint.nside}")
            coarse = ducc0.healpix.Healpix_Base(int(scheme.nside), "RING").vec2pix(vectors)
            total = np.bincount(coarse, minlength=centres.shape[0])
            members = [np.flatnonzero(coarse[footprint.pixels] == i) for i in range(centres.shape[0])]
        else:
            base = ducc0.healpix.Healpix_Base(int(footprint.nside), "RING")
            lat = np.arcsin(np.clip(centres[:, 2], -1, 1))
            lon = np.arctan2(centres[:, 1], centres[:, 0])
            position = np.full(footprint.mask.size, -1)
            position[footprint.pixels] = np.arange(footprint.pixels.size)
            members, total = [], []
            for t, f in zip(lat, lon):
                disc = np.concatenate([np.arange(a, b) for a, b in  # (no pixel centre in a disc under a pixel)
                                       base.query_disc(np.array([np.pi / 2 - t, f]), np.radians(scheme.radius_deg))]
                                      or [np.zeros(0, np.int64)])
                total.append(disc.size)
                members.append(position[disc][position[disc] >= 0])
            total = np.array(total)
        if not np.any(total):
            size = np.degrees(np.sqrt(4 * np.pi / footprint.mask.size))
            raise ValueError(f"patches: discs of radius {scheme.radius_deg:g}° hold no pixel centre at Nside "
                             f"{footprint.nside} (pixels of {size:.2g}°); give a larger radius_deg")
        unmasked = np.array([m.size for m in members])
        fraction = unmasked / np.maximum(total, 1)
        kept = np.flatnonzero((unmasked > 0) & (fraction >= scheme.min_fraction))
        if kept.size == 0:
            raise ValueError(f"patches: no patch has at least {scheme.min_fraction:.0%} of its pixels unmasked "
                             f"(mask {footprint.name!r}); lower patches.min_fraction")
        groups, taken = [], []  # greedily: each patch joins the first group it does not overlap
        for index, patch in enumerate(kept):
            pixels = members[patch]
            g = next((g for g, used in enumerate(taken) if not used[pixels].any()), len(groups))
            if g == len(groups):
                groups.append([])
                taken.append(np.zeros(footprint.pixels.size, bool))
            groups[g].append(index)
            taken[g][pixels] = True
        built = []
        for group in groups:
            group = np.array(group)
            patch_of = np.full(footprint.pixels.size, group.size, np.int64)
            rotation = np.stack([np.ones(footprint.pixels.size), np.zeros(footprint.pixels.size)])
            for slot, index in enumerate(group):
                pixels = members[kept[index]]
                patch_of[pixels] = slot
                rotation[:, pixels] = transport_rotation(vectors[footprint.pixels[pixels]],
                                                         np.broadcast_to(centres[kept[index]], (pixels.size, 3)))
            built.append((patch_of, np.ascontiguousarray(rotation), group))
        lat_deg = np.degrees(np.arcsin(np.clip(centres[kept, 2], -1, 1)))
        lon_deg = np.degrees(np.arctan2(centres[kept, 1], centres[kept, 0])) % 360.0
        return cls(scheme, tuple(built), kept, centres[kept], lon_deg, lat_deg, unmasked[kept], fraction[kept])
