"""Checks on input maps and masks that turn bad input into errors naming what was wrong."""

from __future__ import annotations

import numpy as np

from .conventions import UNSEEN
from .kernels import BAD_LIMIT, count_invalid
from .sphere import npix_to_nside


def check_nside(npix: int, what: str) -> int:
    """Nside of an array of ``npix`` pixels; ValueError naming ``what`` otherwise."""
    try:
        return npix_to_nside(npix)
    except ValueError as err:
        raise ValueError(f"{what}: {err}") from None


def bad_pixels(values: np.ndarray) -> np.ndarray:
    """Boolean mask of NaN, infinite and UNSEEN (|x| ≥ 1e30) values."""
    values = np.asarray(values)
    return ~np.isfinite(values) | (np.abs(values) >= BAD_LIMIT)


def check_finite(values: np.ndarray, what: str, axes: dict[str, np.ndarray] | None = None) -> None:
    """Raise if any value is NaN, infinite or UNSEEN.

    values: ``(..., n)``; ``axes`` (optional) names every axis with its labels, in order (e.g.
    ``{"sim": ids, "field": names, "pixel": indices}``), so that the message can say where.
    """
    values = np.asarray(values)
    rows = values.reshape(-1, values.shape[-1]) if values.ndim else values.reshape(1, 1)
    if not any(count_invalid(row) for row in rows):  # no temporaries on the common path
        return
    bad = bad_pixels(values)
    first = np.unravel_index(np.argmax(bad), bad.shape)
    value = float(values[first])
    nan = int(np.isnan(values).sum())
    unseen = int(np.isclose(values, UNSEEN, rtol=1e-4).sum())
    kinds = ", ".join(f"{n} {name}" for n, name in
                      ((nan, "NaN"), (unseen, "UNSEEN"), (int(bad.sum()) - nan - unseen, "infinite/huge")) if n)
    if axes is None:
        where, at = "", f"index {tuple(int(i) for i in first)}"
    else:
        labels = [np.asarray(v) for v in axes.values()]
        at = ", ".join(f"{name} {label[i].item()}" for name, label, i in zip(axes, labels, first))
        bad_rows = np.flatnonzero(bad.reshape(bad.shape[0], -1).any(axis=1))
        where = f" in {next(iter(axes))} {[labels[0][r].item() for r in bad_rows[:10]]}"
    raise ValueError(f"{what}: {int(bad.sum())} invalid value(s) ({kinds}){where} (first: {value} at {at}); "
                     "mask them or fix the map")
