"""Validation of config values: one-line errors that name the file and the key path.

`_Ctx` carries the file's name (the origin) and checks tables, strings, numbers, vectors and
matrices, raising `ConfigError` (a `GearcapError`) with messages like
``robot.toml: mechanism.planar.masses: expected 3 numbers (one per link); got 2``.
"""

from __future__ import annotations

import numpy as np

from ._core import GearcapError


class ConfigError(GearcapError):
    """Bad configuration input; the message names the file and key path."""


class _Ctx:
    def __init__(self, origin: str):
        self.origin = origin

    def err(self, key: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.origin}: {key}: {msg}" if key else f"{self.origin}: {msg}")

    def table(self, parent: dict, key: str, path: str, allowed: set[str], required: bool = False) -> dict | None:
        if key not in parent:
            if required:
                raise self.err(path, "missing table")
            return None
        t = parent[key]
        if not isinstance(t, dict):
            raise self.err(path, f"expected a table; got {_tname(t)}")
        self.no_unknown(t, path, allowed)
        return t

    def no_unknown(self, t: dict, path: str, allowed: set[str]) -> None:
        for k in t:
            if k not in allowed:
                full = f"{path}.{k}" if path else k
                raise self.err(full, f"unknown key (expected one of: {', '.join(sorted(allowed))})")

    def string(self, t: dict, key: str, path: str, choices=None, default=None) -> str | None:
        if key not in t:
            return default
        v = t[key]
        if not isinstance(v, str):
            raise self.err(path, f"expected a string; got {_tname(v)}")
        if choices is not None and v not in choices:
            raise self.err(path, f"expected one of {', '.join(map(repr, choices))}; got {v!r}")
        return v

    def boolean(self, t: dict, key: str, path: str, default: bool) -> bool:
        if key not in t:
            return default
        v = t[key]
        if not isinstance(v, bool):
            raise self.err(path, f"expected true or false; got {_tname(v)}")
        return v

    def strings(self, t: dict, key: str, path: str, length: int | None = None) -> list[str] | None:
        if key not in t:
            return None
        v = t[key]
        if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
            raise self.err(path, f"expected a list of strings; got {_tname(v)}")
        if length is not None and len(v) != length:
            raise self.err(path, f"expected {length} names; got {len(v)}")
        if len(set(v)) != len(v):
            raise self.err(path, "names must be distinct")
        return list(v)

    def vector(self, t: dict, key: str, path: str, length: int | None = None, positive=False, what="") -> np.ndarray | None:
        if key not in t:
            return None
        v = t[key]
        if not isinstance(v, list) or not all(_is_num(x) for x in v) or not v:
            raise self.err(path, f"expected a non-empty list of numbers; got {_tname(v)}")
        a = np.asarray(v, dtype=float)
        if length is not None and a.shape[0] != length:
            raise self.err(path, f"expected {length} numbers{what}; got {a.shape[0]}")
        if not np.all(np.isfinite(a)):
            raise self.err(path, "expected finite numbers")
        if positive and not np.all(a > 0):
            i = int(np.argmin(a > 0))
            raise self.err(path, f"expected values > 0; entry {i} is {a[i]:g}")
        return a

    def matrix(self, t: dict, key: str, path: str, shape: tuple[int | None, int | None] = (None, None)) -> np.ndarray | None:
        if key not in t:
            return None
        return self._matrix_value(t[key], path, shape)

    def matrices(self, t: dict, key: str, path: str, shape: tuple[int | None, int | None] = (None, None)) -> np.ndarray | None:
        """One matrix (2-D) or a list of K matrices, one per posture (3-D); entry k is reported as ``path[k]``."""
        if key not in t:
            return None
        v = t[key]
        if not (isinstance(v, list) and v and isinstance(v[0], list) and v[0] and isinstance(v[0][0], list)):
            return self._matrix_value(v, path, shape)
        mats = [self._matrix_value(m, f"{path}[{k}]", shape) for k, m in enumerate(v)]
        if len({m.shape for m in mats}) != 1:
            raise self.err(path, f"the matrices differ in shape ({', '.join(str(m.shape) for m in mats)})")
        return np.stack(mats)

    def _matrix_value(self, v, path: str, shape: tuple[int | None, int | None]) -> np.ndarray:
        ok = isinstance(v, list) and v and all(isinstance(r, list) and r and all(_is_num(x) for x in r) for r in v)
        if not ok:
            raise self.err(path, f"expected a matrix (a list of rows of numbers); got {_tname(v)}")
        if len({len(r) for r in v}) != 1:
            raise self.err(path, f"rows have different lengths ({', '.join(str(len(r)) for r in v)})")
        a = np.asarray(v, dtype=float)
        rows, cols = shape
        if (rows is not None and a.shape[0] != rows) or (cols is not None and a.shape[1] != cols):
            want = f"({'m' if rows is None else rows}, {'n' if cols is None else cols})"
            raise self.err(path, f"expected shape {want}; got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise self.err(path, "expected finite numbers")
        return a

    def spd(self, a: np.ndarray, path: str, what: str) -> np.ndarray:
        n, m = a.shape
        if n != m:
            raise self.err(path, f"expected a square matrix; got shape {a.shape}")
        scale = max(float(np.max(np.abs(a))), np.finfo(float).tiny)
        if np.max(np.abs(a - a.T)) > 1e-9 * scale:
            i, j = np.unravel_index(np.argmax(np.abs(a - a.T)), a.shape)
            raise self.err(path, f"{what} must be symmetric; entry [{i}][{j}] = {a[i, j]:g} but [{j}][{i}] = {a[j, i]:g}")
        a = 0.5 * (a + a.T)
        try:
            np.linalg.cholesky(a)
        except np.linalg.LinAlgError:
            w = np.linalg.eigvalsh(a)
            raise self.err(path, f"{what} must be positive definite; smallest eigenvalue {w[0]:.3g}") from None
        if np.linalg.cond(a) > 1e14:
            raise self.err(path, f"{what} is numerically singular (condition number {np.linalg.cond(a):.2g})")
        return a

    def spd_stack(self, a: np.ndarray, path: str, what: str) -> np.ndarray:
        """`spd` for one matrix or for each of a (K, n, n) stack (entry k reported as ``path[k]``)."""
        if a.ndim == 2:
            return self.spd(a, path, what)
        return np.stack([self.spd(m, f"{path}[{k}]", what) for k, m in enumerate(a)])


def _is_num(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _tname(v) -> str:
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return f"the number {v!r}"
    if isinstance(v, str):
        return f"the string {v!r}"
    if isinstance(v, list):
        return "a list" if v else "an empty list"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__
