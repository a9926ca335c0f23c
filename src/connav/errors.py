"""The one exception type that the command line turns into a single clear error line, and
the type checks that the validation of every input shares."""

from __future__ import annotations

from typing import Any, Literal, TypeGuard, overload

import numpy as np


class ConnavError(Exception):
    """Bad input from a user, a file or the network: the message names what is wrong."""


@overload
def is_int(value: object, *, numpy: Literal[False] = ...) -> TypeGuard[int]: ...
@overload
def is_int(value: object, *, numpy: Literal[True]) -> TypeGuard[int | np.integer[Any]]: ...
def is_int(value: object, *, numpy: bool = False) -> bool:
    """Whether ``value`` is an integer — not a bool, which Python counts as one (``True``
    is not a count of 1). ``numpy``: numpy's integer scalars count too."""
    if isinstance(value, bool | np.bool_):
        return False
    return isinstance(value, int | np.integer) if numpy else isinstance(value, int)


def is_number(value: object) -> TypeGuard[int | float]:
    """Whether ``value`` is an int or a float (numpy's float64 is one), not a bool."""
    return not isinstance(value, bool) and isinstance(value, int | float)
