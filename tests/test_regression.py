"""The fixed small run of :mod:`tests.regression` gives the stored reference, bit for bit."""

import numpy as np

from .regression import REFERENCE, outputs


def test_outputs_equal_the_reference(tmp_path):
    reference = np.load(REFERENCE)
    got = outputs(tmp_path)
    assert sorted(got) == sorted(reference.files)
    differ = [name for name in reference.files if not np.array_equal(reference[name], got[name], equal_nan=True)]
    assert not differ, f"outputs differ from the reference: {differ}"
