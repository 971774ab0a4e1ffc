"""Families of gearing patterns: which entries of the structure matrix A may be non-zero.

Ids and order
-------------
An n x n pattern (n <= 8) is identified by its **bit string**: its entries read row by row, entry
(0, 0) first, ``1`` for a free (non-zero) gear ratio. Its **id** is that bit string read as a binary
number (``pattern_id``; ``pattern_from_id`` inverts it), so for n = 2 the paper's gear-coupled form
``[[1, 1], [0, 1]]`` is ``"1101"``, id 13. Ids are stable: they depend on nothing but the pattern.
Every family is listed in **ascending id** order (row 0 = joint 1 varies slowest).

Families
--------
- ``"upper"``: transmission line r is routed from the base through joints 1..r-1 to joint r, so
  column r may be non-zero only in rows 1..r, and the diagonal is non-zero:
  2^(n(n-1)/2) patterns (32 768 at n = 6).
- ``"general"``: every structurally nonsingular pattern (some A with it is invertible; equivalently
  rows and columns can be perfectly matched along non-zeros, Hall's condition): 1, 7, 247, 37 823 and
  23 191 071 patterns for n = 1..5. Enumerated in Rust and streamed in chunks; n = 5 is never
  materialized at once (use `iter_pattern_chunks`).

Merging
-------
Permuting columns of A together with their rotor inertias (and W_phi) only relabels the actuators.
Only columns with *equal* rotor inertias (and equal W_phi) are therefore interchangeable for the data at
hand; pass such groups as ``interchangeable`` (`interchangeable_columns` finds them) and the family
keeps, of every set of patterns related by permuting those columns, the one with the smallest id,
with its ``multiplicity``. By default nothing is merged. Row permutations are never merged (rows are
joints), and the "upper" family is never changed by merging (no two upper patterns are related by a
column permutation).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from . import _core
from ._core import GearcapError

__all__ = [
    "FAMILIES",
    "MAX_N",
    "PatternChunk",
    "PatternFamily",
    "count_patterns",
    "enumerate_pattern_ids",
    "enumerate_patterns",
    "interchangeable_columns",
    "iter_pattern_chunks",
    "pattern_bits",
    "pattern_from_id",
    "pattern_id",
    "patterns_from_ids",
    "structurally_nonsingular",
]

FAMILIES = ("upper", "general")
#: Largest n with ids (n*n bits fit in an unsigned 64-bit integer).
MAX_N = 8
#: Largest n for the "general" family.
MAX_N_GENERAL = 6
#: `enumerate_patterns` refuses to materialize more patterns than this (stream them instead).
MATERIALIZE_LIMIT = 1 << 22
DEFAULT_CHUNK = 65536


def _check_n(n, family: str | None = None) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_N:
        raise GearcapError(f"n: expected an integer 1 <= n <= {MAX_N}; got {n!r}")
    if family == "general" and n > MAX_N_GENERAL:
        raise GearcapError(f"n: the 'general' family is enumerated for n <= {MAX_N_GENERAL}; got {n}")
    return int(n)


def _check_family(family) -> str:
    if family not in FAMILIES:
        raise GearcapError(f"family: expected one of {list(FAMILIES)}; got {family!r}")
    return family


def _check_nz(value, name: str, n: int):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise GearcapError(f"{name}: expected a non-negative integer or None; got {value!r}")
    return int(min(value, n * n))


def _check_groups(interchangeable, n: int) -> tuple[tuple[int, ...], ...]:
    if interchangeable is None:
        return ()
    groups = []
    seen: set[int] = set()
    for g in interchangeable:
        cols = tuple(sorted(int(c) for c in g))
        for c in cols:
            if not 0 <= c < n:
                raise GearcapError(f"interchangeable: column {c} is out of range 0..{n - 1}")
            if c in seen:
                raise GearcapError(f"interchangeable: column {c} is in two groups (groups must be disjoint)")
            seen.add(c)
        if len(cols) >= 2:
            groups.append(cols)
    return tuple(sorted(groups))


# ----------------------------------------------------------------------------------------------
# ids and bit strings


def _shifts(n: int) -> np.ndarray:
    return (n * n - 1 - np.arange(n * n)).astype(np.uint64)


def pattern_id(pattern):
    """The id of a pattern (bool or 0/1 array (n, n)): an int; of a stack (..., n, n): a uint64 array.

    The id is the row-major bit string of the pattern (entry (0, 0) first) read as a binary number.
    """
    p = np.asarray(pattern)
    if p.ndim < 2 or p.shape[-1] != p.shape[-2]:
        raise GearcapError(f"pattern: expected a (..., n, n) array; got shape {p.shape}")
    n = _check_n(p.shape[-1])
    if p.dtype != bool:
        if not np.all((p == 0) | (p == 1)):
            raise GearcapError("pattern: expected boolean or 0/1 entries")
        p = p != 0
    flat = p.reshape(p.shape[:-2] + (n * n,)).astype(np.uint64)
    ids = np.bitwise_or.reduce(flat << _shifts(n), axis=-1) if n * n > 0 else np.zeros(p.shape[:-2], np.uint64)
    ids = np.asarray(ids, dtype=np.uint64)
    return int(ids) if ids.ndim == 0 else ids


def _as_ids(ids, n: int) -> np.ndarray:
    """uint64 array of pattern ids of n x n patterns (checked)."""
    a = np.asarray(ids)
    if a.dtype == object:
        try:
            a = np.asarray(a, dtype=np.uint64)
        except (OverflowError, TypeError, ValueError):
            raise GearcapError(f"id: expected non-negative integers below 2^{min(n * n, 64)}; got {ids!r:.120}") from None
    if a.dtype.kind not in "iu":
        raise GearcapError(f"id: expected integers; got dtype {a.dtype}")
    if a.dtype.kind == "i" and np.any(a < 0):
        raise GearcapError("id: expected non-negative integers")
    a = a.astype(np.uint64, copy=False)
    if n * n < 64 and np.any(a >> np.uint64(n * n)):
        bad = int(a.reshape(-1)[np.flatnonzero((a >> np.uint64(n * n)).reshape(-1))[0]])
        raise GearcapError(f"id: {bad} is not the id of a {n} x {n} pattern (ids are < 2^{n * n})")
    return a


def patterns_from_ids(ids, n: int) -> np.ndarray:
    """bool array (..., n, n) of the patterns with the given ids (..., )."""
    n = _check_n(n)
    a = _as_ids(ids, n)
    bits = _unpack(a, n)
    return bits.view(bool).reshape(a.shape + (n, n))


def _unpack(a: np.ndarray, n: int) -> np.ndarray:
    """uint8 0/1 array (..., n*n): the bit strings of uint64 ids, most significant (entry (0, 0)) first."""
    be = np.ascontiguousarray(a, dtype=">u8").reshape(a.shape + (1,)).view(np.uint8)
    return np.ascontiguousarray(np.unpackbits(be, axis=-1)[..., 64 - n * n:])


def pattern_from_id(pid, n: int) -> np.ndarray:
    """The bool (n, n) pattern with id ``pid`` (or (..., n, n) for an array of ids)."""
    return patterns_from_ids(pid, n)


def pattern_bits(pattern_or_ids, n: int | None = None):
    """Bit strings: of a pattern (n, n) -> str; of a stack of patterns, or of ids with ``n`` given ->
    an array of str. The bit string is the row-major list of entries, entry (0, 0) first."""
    if n is None:
        p = np.asarray(pattern_or_ids)
        ids = pattern_id(p)
        n = p.shape[-1]
    else:
        n = _check_n(n)
        ids = _as_ids(pattern_or_ids, n)
    arr = np.asarray(ids, dtype=np.uint64)
    chars = (_unpack(arr, n) + np.uint8(ord("0"))).astype(np.uint32)  # UCS-4 code points
    s = chars.view(f"U{n * n}")[..., 0]
    return str(s) if s.ndim == 0 else s


def structurally_nonsingular(patterns) -> np.ndarray | bool:
    """Whether some A with the pattern is invertible (a perfect row/column matching), per pattern."""
    p = np.asarray(patterns)
    ids = np.atleast_1d(np.asarray(pattern_id(p), dtype=np.uint64))
    out = _core.structurally_nonsingular(p.shape[-1], np.ascontiguousarray(ids.reshape(-1)))
    out = out.reshape(p.shape[:-2])
    return bool(out) if out.ndim == 0 else out


# ----------------------------------------------------------------------------------------------
# families


def interchangeable_columns(rotor_inertia, w_phi=None) -> tuple[tuple[int, ...], ...]:
    """Groups (>= 2 columns) of columns that may be permuted without changing any A.C.: exactly equal
    rotor inertias and, if given, exactly equal W_phi weights."""
    r = np.asarray(rotor_inertia, dtype=np.float64)
    if r.ndim != 1:
        raise GearcapError(f"rotor_inertia: expected a vector (n,); got shape {r.shape}")
    w = np.ones_like(r) if w_phi is None else np.asarray(w_phi, dtype=np.float64)
    if w.shape != r.shape:
        raise GearcapError(f"w_phi: expected shape {r.shape} to match rotor_inertia; got {w.shape}")
    groups: dict[tuple[float, float], list[int]] = {}
    for j, key in enumerate(zip(r.tolist(), w.tolist())):
        groups.setdefault(key, []).append(j)
    return tuple(sorted(tuple(g) for g in groups.values() if len(g) >= 2))


@dataclass(frozen=True)
class PatternChunk:
    """One chunk of a family: ``ids`` (uint64, ascending) and their ``multiplicity``; ``index`` counts
    chunks from the family's first; ``start`` is the id the chunk was read from and ``next_start``
    the id to resume from (None after the last chunk)."""

    index: int
    ids: np.ndarray
    multiplicity: np.ndarray
    start: int
    next_start: int | None
    n: int

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def patterns(self) -> np.ndarray:
        return patterns_from_ids(self.ids, self.n)


@dataclass(frozen=True)
class PatternFamily:
    """A family of patterns (see the module docstring), with optional non-zero-count limits and
    groups of interchangeable columns. Cheap to create and to pickle; nothing is enumerated until
    asked."""

    n: int
    family: str = "upper"
    min_nonzeros: int | None = None
    max_nonzeros: int | None = None
    interchangeable: tuple[tuple[int, ...], ...] = field(default=())

    def __post_init__(self):
        fam = _check_family(self.family)
        n = _check_n(self.n, fam)
        object.__setattr__(self, "n", n)
        object.__setattr__(self, "min_nonzeros", _check_nz(self.min_nonzeros, "min_nonzeros", n))
        object.__setattr__(self, "max_nonzeros", _check_nz(self.max_nonzeros, "max_nonzeros", n))
        object.__setattr__(self, "interchangeable", _check_groups(self.interchangeable, n))

    def _args(self):
        return (self.n, self.family, self.min_nonzeros, self.max_nonzeros, [list(g) for g in self.interchangeable])

    def count(self) -> int:
        """Number of patterns (after merging), counted in Rust without materializing them."""
        return int(_core.pattern_family_count(*self._args()))

    def chunks(self, chunk: int = DEFAULT_CHUNK, *, start: int = 0) -> Iterator[PatternChunk]:
        """The family in ascending id order, ``chunk`` ids at a time (bounded memory)."""
        if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
            raise GearcapError(f"chunk: expected a positive integer; got {chunk!r}")
        pos: int | None = int(start)
        index = 0
        while pos is not None:
            ids, mult, nxt = _core.pattern_family_chunk(*self._args(), start=pos, max_count=int(chunk))
            if len(ids) == 0:
                return
            yield PatternChunk(index, ids, mult, pos, nxt, self.n)
            index += 1
            pos = nxt

    def ids(self, limit: int | None = None) -> np.ndarray:
        """All ids (uint64, ascending); raises if there are more than ``limit``."""
        limit = MATERIALIZE_LIMIT if limit is None else int(limit)
        parts, total = [], 0
        for ch in self.chunks(min(DEFAULT_CHUNK * 4, limit + 1)):
            total += len(ch)
            if total > limit:
                raise GearcapError(
                    f"the {self.family!r} family at n = {self.n} has more than {limit} patterns; "
                    "stream it with gearcap.iter_pattern_chunks (or PatternFamily.chunks) instead"
                )
            parts.append(ch.ids)
        return np.concatenate(parts) if parts else np.zeros(0, np.uint64)

    def describe(self) -> dict:
        """A JSON-able description (used to recognise a resumed run)."""
        return {
            "n": self.n,
            "family": self.family,
            "min_nonzeros": self.min_nonzeros,
            "max_nonzeros": self.max_nonzeros,
            "interchangeable": [list(g) for g in self.interchangeable],
        }


def count_patterns(n, family="upper", *, min_nonzeros=None, max_nonzeros=None, interchangeable=None) -> int:
    """Number of patterns in a family (see `enumerate_patterns`), without materializing it."""
    return PatternFamily(n, family, min_nonzeros, max_nonzeros, _check_groups(interchangeable or (), _check_n(n))).count()


def enumerate_pattern_ids(n, family="upper", *, min_nonzeros=None, max_nonzeros=None, interchangeable=None,
                          limit=None) -> np.ndarray:
    """The ids (uint64, ascending) of `enumerate_patterns`."""
    fam = PatternFamily(n, family, min_nonzeros, max_nonzeros, _check_groups(interchangeable or (), _check_n(n)))
    return fam.ids(limit)


def enumerate_patterns(n, family="upper", *, min_nonzeros=None, max_nonzeros=None, interchangeable=None,
                       limit=None) -> np.ndarray:
    """Every pattern of a family as a bool array (K, n, n), in ascending id order (see module doc).

    ``min_nonzeros`` / ``max_nonzeros`` keep patterns with that many free entries (inclusive).
    ``interchangeable``: groups of columns with equal rotor inertias (and W_phi) whose permutations
    are merged (default: none). Families larger than ``limit`` (default 2^22) raise: stream them with
    `iter_pattern_chunks`.
    """
    ids = enumerate_pattern_ids(n, family, min_nonzeros=min_nonzeros, max_nonzeros=max_nonzeros,
                                interchangeable=interchangeable, limit=limit)
    return patterns_from_ids(ids, n)


def iter_pattern_chunks(n, family="upper", *, chunk=DEFAULT_CHUNK, min_nonzeros=None, max_nonzeros=None,
                        interchangeable=None, start=0) -> Iterator[PatternChunk]:
    """Stream a family in ascending id order, ``chunk`` ids at a time, from id ``start`` (resume with a
    chunk's ``next_start``). Memory is bounded by the chunk size for any family size."""
    fam = PatternFamily(n, family, min_nonzeros, max_nonzeros, _check_groups(interchangeable or (), _check_n(n)))
    return fam.chunks(chunk, start=start)

