"""The one array checker: `check_array`'s exact-dtype mode (the feature cache's writer uses it)."""

from __future__ import annotations

import numpy as np
import pytest

from m2i_sim.arrays import check_array
from m2i_sim.errors import SpecError


def test_exact_dtype_returns_the_array_itself():
    value = np.zeros((3, 2), np.float32)
    assert check_array("x", value, (None, 2), dtype="float32", exact_dtype=True, error=SpecError) is value


@pytest.mark.parametrize("value", [np.zeros((3, 2)), np.zeros((3, 2), np.float16), np.zeros((3, 2), int)])
def test_exact_dtype_rejects_another_dtype_without_converting(value):
    with pytest.raises(SpecError, match=r"^x: expected a float32 array, got dtype"):
        check_array("x", value, (None, 2), dtype="float32", exact_dtype=True, error=SpecError)


def test_exact_dtype_still_checks_the_shape():
    with pytest.raises(SpecError, match=r"^x: expected shape \(\*, 2\), got \(3, 3\)"):
        check_array("x", np.zeros((3, 3), np.float32), (None, 2), dtype="float32", exact_dtype=True, error=SpecError)
