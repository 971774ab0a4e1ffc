"""Turning user input into the float64 arrays the Rust core reads, with errors that name the argument."""

from __future__ import annotations

import numpy as np

from ._core import GearcapError


def as_float_array(x, name: str, *, min_ndim: int = 0, what: str = "an array of real numbers") -> np.ndarray:
    """Convert ``x`` to a C-contiguous float64 array (copying only when needed)."""
    if x is None:
        raise GearcapError(f"{name}: expected {what}; got None")
    try:
        arr = np.asarray(x)
    except Exception as exc:  # ragged lists and the like
        raise GearcapError(f"{name}: expected {what}; could not convert ({exc})") from None
    if np.iscomplexobj(arr):
        raise GearcapError(f"{name}: expected real numbers; got complex dtype {arr.dtype}")
    if arr.dtype != np.float64:
        try:
            arr = arr.astype(np.float64)
        except (TypeError, ValueError) as exc:
            raise GearcapError(f"{name}: expected {what}; could not convert dtype {arr.dtype} to float ({exc})") from None
    if arr.ndim < min_ndim:
        raise GearcapError(f"{name}: expected {what} with at least {min_ndim} dimensions; got shape {arr.shape}")
    # np.ascontiguousarray would turn a 0-d array into shape (1,)
    return np.asarray(arr, order="C")


def scalar_or_array(a: np.ndarray):
    """0-d results come back as Python floats, like numpy reductions."""
    return float(a) if a.ndim == 0 else a
