"""Checks on input maps and masks that turn bad input into errors naming what was wrong."""

from __future__ import annotations

import numpy as np

from .kernels import count_invalid
from .sphere import npix_to_nside

UNSEEN = -1.6375e30


def check_nside(npix: int, what: str) -> int:
    """Nside of an array of ``npix`` pixels; ValueError naming ``what`` otherwise."""
    try:
        return npix_to_nside(npix)
    except ValueError as err:
        raise ValueError(f"{what}: {err}") from None


def bad_pixels(values: np.ndarray) -> np.ndarray:
    """Boolean mask of NaN, infinite and UNSEEN (|x| ≥ 1e30) values."""
    values = np.asarray(values)
    return ~np.isfinite(values) | (np.abs(values) >= 1e30)


def check_finite(values: np.ndarray, what: str, labels=None) -> None:
    """Raise if any value is NaN, infinite or UNSEEN.

    values: ``(..., n)``; ``labels`` (optional) names the leading index, e.g. simulation ids.
    """
    values = np.asarray(values)
    rows = values.reshape(-1, values.shape[-1]) if values.ndim else values.reshape(1, 1)
    if not any(count_invalid(row) for row in rows):  # no temporaries on the common path
        return
    bad = bad_pixels(values)
    first = np.unravel_index(np.argmax(bad), bad.shape)
    value = values[first]
    kind = "NaN" if np.isnan(value) else "UNSEEN" if np.isclose(value, UNSEEN, rtol=1e-4) else "infinite/huge"
    where = ""
    if labels is not None and bad.ndim > 1:
        rows = np.unique(np.nonzero(bad.reshape(bad.shape[0], -1).any(axis=1))[0])
        where = f" in sim {[int(np.asarray(labels)[r]) for r in rows[:10]]}"
    raise ValueError(
        f"{what}: {int(bad.sum())} {kind} value(s) among the unmasked pixels{where} "
        f"(first: {value!r} at index {tuple(int(i) for i in first)}); mask them or fix the map"
    )
