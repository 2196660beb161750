"""The project's conventions in one place: map fields, dims, the HEALPix pixel coordinate,
UNSEEN, provenance keys and JSON-able attribute values. Imports numpy only."""

from __future__ import annotations

import hashlib
import math

import numpy as np

FIELDS = ("u", "u_theta", "u_phi")
"""The fields of a prepared map: u, ∂u/∂θ, (1/sinθ) ∂u/∂φ (per radian)."""

SECOND_DERIVATIVES = ("u_theta_theta", "u_phi_phi", "u_theta_phi")
"""The covariant second derivatives u_;θθ, u_;φφ, u_;θφ in the (e_θ, e_φ) frame (per radian²)."""

ALL_FIELDS = FIELDS + SECOND_DERIVATIVES
"""The fields of a map with second derivatives; a map holds :data:`FIELDS` or these, in this order."""

SKY_FIELDS = ("T", "E", "B")
"""What a map is of (its ``field`` attribute): temperature, E or B modes."""

PIXEL_DIM = "cell_ids"
"""The pixel dim (RING pixel ids), named as xdggs expects."""

UNSEEN = -1.6375e30
"""HEALPix's value of a missing pixel (Planck's ``BAD_DATA``)."""

GROUP_NAME = r"[A-Za-z0-9_+-][A-Za-z0-9_.+-]{0,99}"
"""A result group's name: up to 100 letters, digits and ``_ . + -``, not starting with a dot
(and none of :data:`RESERVED_GROUPS`)."""

RESERVED_GROUPS = ("maps", "observed", "sim", "complete", "field", "cell_ids", "zarr.json")
"""Names a result group cannot take: what a map store or a zarr group holds at its root."""


def first_ids(ids, n: int = 10) -> str:
    """The first ``n`` of ``ids`` as a list for a message, then ``, …`` if there are more."""
    ids = [int(i) for i in ids]
    return f"{ids[:n]}{', …' if len(ids) > n else ''}"


def check_group_name(group: str) -> None:
    """ValueError unless ``group`` is a plain name (:data:`GROUP_NAME`) that is not reserved."""
    import re

    if not re.fullmatch(GROUP_NAME, group):
        raise ValueError(f"group {group!r}: expected a plain name (up to 100 letters, digits, _ . + -, not starting "
                         "with a dot)")
    if group.lower() in RESERVED_GROUPS:  # (file systems that ignore case)
        raise ValueError(f"group {group!r}: a reserved name (what a store holds at its root: "
                         f"{', '.join(RESERVED_GROUPS)}); choose another")

PROVENANCE_KEYS = ("software", "command", "created", "config_hash")
"""Attributes that say how and when something was made, not what it holds: never compared."""

ADDED_ATTRS = {"precision": "double"}
"""Attributes recorded since a later version, with the value that a store made before holds."""


def default_lmax(nside: int) -> int:
    """The band limit of a map of resolution ``nside``: 3·nside − 1."""
    return 3 * int(nside) - 1


def cell_attrs(nside: int) -> dict:
    """xdggs attributes of the pixel coordinate of a RING map of resolution ``nside``."""
    return {"grid_name": "healpix", "level": int(np.log2(nside)), "indexing_scheme": "ring"}


def digest(values: np.ndarray) -> str:
    """Short sha256 of an array's bytes: the identity of a map or a spectrum."""
    return hashlib.sha256(np.ascontiguousarray(values).tobytes()).hexdigest()[:16]


def jsonable(value):
    """``value`` as JSON-able Python (numpy scalars and arrays as Python; NaN and inf as None)."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
