"""Named gearing patterns: which entries of the structure matrix A may be non-zero."""

from __future__ import annotations

import numpy as np

from ._arrays import as_float_array
from ._core import GearcapError

__all__ = ["PATTERN_NAMES", "named_pattern", "pattern_array"]

#: Names accepted wherever a pattern is expected.
PATTERN_NAMES = {
    "diagonal": "individual joint drive: line r drives joint r only",
    "upper": "line r passes joints 1..r-1 on its way to joint r (the paper's gear-coupled form)",
    "lower": "line r drives joint r and every joint after it",
    "full": "every line may drive every joint (a whole family of optima)",
    "cyclic": "diagonal plus the next joint, cyclically (a band with wrap-around)",
}


def named_pattern(name: str, n: int) -> np.ndarray:
    """The bool (n, n) pattern called ``name`` (see ``PATTERN_NAMES``)."""
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise GearcapError(f"n: expected a positive integer; got {n!r}")
    eye = np.eye(n, dtype=bool)
    if name == "diagonal":
        return eye
    if name == "upper":
        return np.triu(np.ones((n, n), dtype=bool))
    if name == "lower":
        return np.tril(np.ones((n, n), dtype=bool))
    if name == "full":
        return np.ones((n, n), dtype=bool)
    if name == "cyclic":
        return eye | np.roll(eye, 1, axis=1)
    raise GearcapError(f"pattern: expected one of {sorted(PATTERN_NAMES)} or a 0/1 (n, n) array; got {name!r}")


def pattern_array(pattern, n: int, name: str = "pattern") -> np.ndarray:
    """A float64 0/1 array of shape (..., n, n) from a name or an array-like (bool or 0/1); ``n`` is
    the size of Mm (the argument named when it is not a positive size, as the kernels name it)."""
    if n < 1:
        raise GearcapError(f"Mm: expected n >= 1; got n = {n}")
    if isinstance(pattern, str):
        return named_pattern(pattern, n).astype(np.float64)
    p = as_float_array(pattern, name, min_ndim=2, what="a 0/1 or boolean (..., n, n) array or a pattern name")
    return p
