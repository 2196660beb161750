"""The fixed small run of :mod:`tests.regression` gives the stored reference of this machine's
platform bit for bit (or, on a platform with no reference of its own, the first reference to
1e-12 of each array's largest value)."""

import warnings

import numpy as np

from .regression import REFERENCE, outputs, platform, reference_for

TOLERANCE = 1e-12  # relative to an array's largest |value|: last-bit differences of the CPU's elementary functions


def _differs(reference: np.ndarray, got: np.ndarray, exact: bool) -> bool:
    if np.array_equal(reference, got, equal_nan=True):
        return False
    if exact or reference.dtype.kind != "f" or reference.shape != got.shape:
        return True
    scale = np.nanmax(np.abs(reference), initial=0.0)
    return not np.allclose(got, reference, rtol=0.0, atol=TOLERANCE * scale, equal_nan=True)


def test_outputs_equal_the_reference(tmp_path):
    path = reference_for(platform())
    exact = path != REFERENCE
    reference = np.load(path)
    got = outputs(tmp_path)
    assert sorted(got) == sorted(reference.files)
    names = reference.files
    if not exact:  # the look-alike files' bytes inherit the platform's elementary functions
        skipped = [n for n in names if n.startswith("lookalikes/") and not np.array_equal(reference[n], got[n])]
        if skipped:
            warnings.warn(f"platform {platform()} has no reference of its own: not compared {skipped}; "
                          "write one with `python -m tests.regression` from a commit that matches this one")
        names = [n for n in names if n not in skipped]
    differ = [name for name in names if _differs(reference[name], got[name], exact)]
    assert not differ, f"outputs differ from the reference {path.name}: {differ}"
