"""The type checks every input's validation shares (``connav.errors.is_int``, ``is_number``)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from connav.errors import is_int, is_number


@given(st.integers())
def test_every_python_int_is_an_int_and_a_number(v: int) -> None:
    assert is_int(v) and is_int(v, numpy=True) and is_number(v)


@given(st.floats(allow_nan=True, allow_infinity=True))
def test_no_float_is_an_int_and_every_float_is_a_number(v: float) -> None:
    # Finiteness is the caller's check: is_number says only "int or float".
    assert not is_int(v) and not is_int(v, numpy=True) and is_number(v)


@pytest.mark.parametrize("v", [True, False, np.bool_(True), np.bool_(False)])
def test_a_bool_is_neither(v: object) -> None:
    assert not is_int(v) and not is_int(v, numpy=True)
    assert not is_number(True) and not is_number(False)


@pytest.mark.parametrize("v", [np.int64(3), np.int32(-1), np.uint8(7)])
def test_numpy_integers_count_only_when_asked(v: object) -> None:
    assert not is_int(v)
    assert is_int(v, numpy=True)


@pytest.mark.parametrize("v", [None, "3", b"3", 3j, [3], (3,), np.array(3), np.float32(1.0)])
def test_other_values_are_neither_ints(v: object) -> None:
    assert not is_int(v) and not is_int(v, numpy=True)


def test_numpy_float64_is_a_number_and_float32_is_not() -> None:
    # float64 subclasses float; float32 does not (callers convert arrays themselves).
    assert is_number(np.float64(0.5)) and not is_number(np.float32(0.5))
    assert not is_number("0.5") and not is_number(None)
