"""Sweeps: optimize the gear ratios of every pattern of a family (at every posture), chunk by chunk,
rank the patterns and check the theory.

``gearcap.sweep(Mm, JtWJ, rotor_inertia, patterns)`` returns a `Sweep`; iterating it yields one
`SweepTable` per chunk of patterns (one row per pattern and posture), and ``Sweep.summary()`` gives
the `RankingSummary`. Memory stays bounded by the chunk size for any number of patterns.

The summary checks the theory (ERRATA.md): a pattern that contains a full triangle after reordering
rows and columns always attains the bound (eq. 42). That check (`contains_full_triangle`) is written
here in numpy, independently of the Rust optimizer's own structure analysis.

`ResultStore` writes tables to a Parquet (pyarrow) or CSV file resumably: each finished chunk is a
file in ``OUT.parts/``; a re-run with the same inputs skips finished chunks, and at the end the parts
are merged in chunk order into OUT (nothing lost, nothing duplicated).
"""

from __future__ import annotations

import csv
import functools
import hashlib
import importlib
import json
import os
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np

from ._core import GearcapError
from .optimize import _check_thorough
from .enumerate import (
    FAMILIES,
    _as_ids,
    PatternChunk,
    PatternFamily,
    interchangeable_columns,
    pattern_bits,
    pattern_id,
    patterns_from_ids,
)
from .postures import OBJECTIVES  # re-exported: what postures_objective accepts

__all__ = [
    "OBJECTIVES",
    "RankingSummary",
    "ResultStore",
    "Sweep",
    "SweepTable",
    "contains_full_triangle",
    "sweep",
]

#: Rows (patterns x postures) per chunk when ``chunk`` is not given.
ROWS_PER_CHUNK = 1 << 16
FORMAT_VERSION = 1


# ----------------------------------------------------------------------------------------------
# the theory check


def contains_full_triangle(patterns) -> np.ndarray | bool:
    """Whether each bool pattern (..., n, n) contains a full (lower) triangle after reordering its
    rows and its columns (independently): rows r_1..r_n and columns c_1..c_n with entry (r_i, c_j)
    non-zero for all j <= i.

    Such an ordering is a chain of column sets C_1 < C_2 < ... < C_n (|C_i| = i) and distinct rows
    with support(r_i) >= C_i. The sets of rows containing C_i are nested, so (Hall) the rows exist iff
    #{rows containing C_i} >= n - i + 1 for every i. A dynamic programme over column subsets finds
    such a chain, vectorized over the patterns.
    """
    p = np.asarray(patterns).astype(bool)
    if p.ndim < 2 or p.shape[-1] != p.shape[-2]:
        raise GearcapError(f"patterns: expected a (..., n, n) array; got shape {p.shape}")
    n = p.shape[-1]
    batch = p.shape[:-2]
    p = p.reshape((-1, n, n))
    K = p.shape[0]
    full = 1 << n
    # (K, n): row supports, column c = bit c (a uint8 product: n <= 8 keeps every sum below 256)
    if n <= 8:
        rows = (p.reshape(K * n, n).view(np.uint8) @ (1 << np.arange(n)).astype(np.uint8)).reshape(K, n).astype(np.intp)
    else:
        rows = np.packbits(p, axis=-1, bitorder="little")[..., 0].astype(np.intp)
    if n <= 6:
        out = _triangle_bitsets(rows, n).reshape(batch)
        return bool(out) if out.ndim == 0 else out
    # cnt[C, k] = number of rows of pattern k whose support contains C: a histogram of the row
    # supports followed by a superset-sum transform (subset-major layout: each step is a row op)
    cnt = np.zeros((full, K), dtype=np.int16)
    ar = np.arange(K)
    for i in range(n):
        cnt[rows[:, i], ar] += 1
    for b in range(n):
        for c in range(full):
            if not c >> b & 1:
                cnt[c] += cnt[c | (1 << b)]
    popcount = [bin(c).count("1") for c in range(full)]
    reach = np.zeros((full, K), dtype=bool)
    for c in sorted(range(1, full), key=lambda c: popcount[c]):
        enough = cnt[c] >= n - popcount[c] + 1
        if popcount[c] == 1:
            reach[c] = enough
        else:
            prev = np.zeros(K, dtype=bool)
            for b in range(n):
                if c >> b & 1:
                    prev |= reach[c ^ (1 << b)]
            reach[c] = enough & prev
    out = reach[full - 1].reshape(batch)
    return bool(out) if out.ndim == 0 else out


@functools.lru_cache(maxsize=None)
def _subset_masks(n: int):
    """For n <= 6, the 2^n column subsets fit the bits of one uint64: SUB[s] has bit c set for
    every subset c of s; LAYER[p] every subset of p columns; NOBIT[b] every subset without b."""
    full = 1 << n
    sub = [sum(1 << c for c in range(full) if c & ~s == 0) for s in range(full)]
    layer = [sum(1 << c for c in range(full) if bin(c).count("1") == p) for p in range(n + 1)]
    nobit = [sum(1 << c for c in range(full) if not c >> b & 1) for b in range(n)]
    u = lambda v: np.array(v, dtype=np.uint64)  # noqa: E731
    return u(sub), [np.uint64(x) for x in layer], [np.uint64(x) for x in nobit]


def _triangle_bitsets(rows: np.ndarray, n: int) -> np.ndarray:
    """`contains_full_triangle`'s programme for n <= 6 with the subsets as the bits of a uint64
    per pattern: about 100 whole-array operations instead of one per subset."""
    sub, layer, nobit = _subset_masks(n)
    K = rows.shape[0]
    m = sub[rows]  # (K, n): the subsets each row's support contains
    # at_least[t]: the subsets contained in at least t of the rows (t = 0..n)
    at_least = [np.full(K, np.uint64((1 << (1 << n)) - 1))]  # every subset
    at_least += [np.zeros(K, np.uint64) for _ in range(n)]
    for i in range(n):
        for t in range(i + 1, 0, -1):
            at_least[t] |= at_least[t - 1] & m[:, i]
    # enough rows for a subset of p columns: n - p + 1 (the rows for the later, larger sets)
    enough = np.zeros(K, np.uint64)
    for p in range(1, n + 1):
        enough |= layer[p] & at_least[n - p + 1]
    # reachable: a chain of subsets, one column more each, every one with enough rows
    reach = enough & layer[1]
    for p in range(2, n + 1):
        grown = np.zeros(K, np.uint64)
        for b in range(n):
            grown |= (reach & nobit[b]) << np.uint64(1 << b)
        reach |= grown & layer[p] & enough
    return (reach >> np.uint64((1 << n) - 1)) & np.uint64(1) == 1


# ----------------------------------------------------------------------------------------------
# the problem and one chunk


@dataclass(frozen=True)
class _Problem:
    Mm: np.ndarray  # (P, n, n)
    JtWJ: np.ndarray  # (P, n, n)
    rotor_inertia: np.ndarray  # (n,)
    w_phi: np.ndarray | None  # (n,)
    objective: str | None
    weights: np.ndarray | None  # (P,)
    tol: float
    max_iter: int
    thorough: bool = False

    @property
    def n(self) -> int:
        return self.Mm.shape[-1]

    @property
    def postures(self) -> int:
        return self.Mm.shape[0]

    def fingerprint(self) -> str:
        h = hashlib.sha256()
        for a in (self.Mm, self.JtWJ, self.rotor_inertia, self.w_phi, self.weights):
            if a is None:
                h.update(b"none")
            else:
                h.update(str(a.shape).encode())
                h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
        # the thorough search only where it is on: default sweeps keep the fingerprints (and so the
        # resumable result files) they had before it existed
        h.update(repr((self.objective, self.tol, self.max_iter) + ((True,) if self.thorough else ())).encode())
        return h.hexdigest()


def _columns(n: int, objective: str | None) -> list[tuple[str, str]]:
    """The table schema: (column name, numpy dtype string)."""
    cols = [
        ("chunk", "int64"),
        ("pattern_id", "uint64"),
        ("bits", "str"),
        ("nonzeros", "int64"),
        ("multiplicity", "int64"),
        ("triangle", "bool"),
        ("posture", "int64"),
        ("ac", "float64"),
        ("log_ac", "float64"),
        ("bound", "float64"),
        ("ratio", "float64"),
        ("attains_bound", "bool"),
        ("converged", "bool"),
        ("status", "int64"),
    ]
    if objective is None:
        cols.append(("unique", "bool"))
    else:
        cols.append(("objective", "float64"))
    cols += [(f"a_{i}_{j}", "float64") for i in range(n) for j in range(n)]
    return cols


@dataclass
class SweepTable:
    """One chunk of sweep results, column-oriented: ``columns[name]`` is a numpy array with one entry
    per row; rows are (pattern, posture) pairs, pattern-major (all postures of the chunk's first
    pattern, then the next). Columns: chunk, pattern_id, bits, nonzeros, multiplicity, triangle (contains
    a full triangle after reordering), posture, ac, log_ac, bound, ratio (ac / bound), attains_bound,
    converged, status, unique (or objective, for one design over all postures), and the optimal A as
    a_i_j."""

    chunk: int
    n: int
    postures: int
    objective: str | None
    columns: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(self.columns["pattern_id"])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    @property
    def patterns(self) -> int:
        return len(self) // max(self.postures, 1)

    @property
    def A(self) -> np.ndarray:
        """The optimal structure matrices, (rows, n, n)."""
        n = self.n
        return np.stack([self.columns[f"a_{i}_{j}"] for i in range(n) for j in range(n)], axis=-1).reshape(-1, n, n)

    def to_arrow(self):
        import pyarrow as pa

        return pa.table({k: pa.array(np.ascontiguousarray(v)) for k, v in self.columns.items()})

    def equals(self, other: "SweepTable") -> bool:
        """Bit-identical (NaN equal to NaN)."""
        if self.columns.keys() != other.columns.keys() or self.chunk != other.chunk:
            return False
        for k, a in self.columns.items():
            b = other.columns[k]
            if a.shape != b.shape:
                return False
            if a.dtype.kind == "f":
                if not np.array_equal(a.view(np.uint64), b.astype(np.float64).view(np.uint64)):
                    if not np.array_equal(a, b, equal_nan=True):
                        return False
            elif not np.array_equal(a, b):
                return False
        return True


def _optimize_fn():
    # the module, not the function `gearcap.optimize` that shadows its name on the package
    return importlib.import_module(__package__ + ".optimize").optimize


def _over_postures_fn():
    """`gearcap.optimize_over_postures`, wherever the optimizer keeps it."""
    for name in (".optimize", ".postures"):
        try:
            f = getattr(importlib.import_module(__package__ + name), "optimize_over_postures", None)
        except ImportError:
            f = None
        if f is not None:
            return f
    f = getattr(importlib.import_module(__package__), "optimize_over_postures", None)
    if f is None:
        raise GearcapError("postures_objective: this gearcap build has no optimize_over_postures")
    return f


def _solve_chunk(problem: _Problem, index: int, ids: np.ndarray, mult: np.ndarray) -> SweepTable:
    """Optimize every pattern of one chunk at every posture (or one design over all postures)."""
    n, P = problem.n, problem.postures
    ids = np.asarray(ids, dtype=np.uint64)
    K = len(ids)
    pats = patterns_from_ids(ids, n)
    cols: dict[str, np.ndarray] = {}
    if problem.objective is None:
        res = _optimize_fn()(
            problem.Mm[None], problem.JtWJ[None], problem.rotor_inertia, pats[:, None], problem.w_phi,
            tol=problem.tol, max_iter=problem.max_iter, errors="nan", thorough=problem.thorough,
        )
        A = np.asarray(res.A).reshape(K, P, n, n)
        per_row = {
            "ac": res.ac, "log_ac": res.log_ac, "bound": res.bound, "ratio": res.ratio,
            "attains_bound": res.attains_bound, "converged": res.converged, "status": res.status,
            "unique": res.unique,
        }
    else:
        res = _over_postures_fn()(
            problem.Mm, problem.JtWJ, problem.rotor_inertia, pats, weights=problem.weights,
            objective=problem.objective, w_phi=problem.w_phi, tol=problem.tol, max_iter=problem.max_iter,
            errors="nan", thorough=problem.thorough,
        )
        A = np.broadcast_to(np.asarray(res.A).reshape(K, 1, n, n), (K, P, n, n))
        ac = np.asarray(res.ac, dtype=np.float64).reshape(K, P)
        ratio = np.asarray(res.ratio, dtype=np.float64).reshape(K, P)
        rep = lambda x: np.broadcast_to(np.asarray(x).reshape(K, 1), (K, P))  # noqa: E731
        with np.errstate(divide="ignore", invalid="ignore"):
            log_ac = np.log(ac)
        per_row = {
            "ac": ac, "log_ac": log_ac, "bound": res.bound, "ratio": ratio,
            "attains_bound": ratio >= 1.0 - 1e-9, "converged": rep(res.converged), "status": rep(res.status),
            "objective": rep(res.objective),
        }
    rows = K * P
    cols["chunk"] = np.full(rows, index, dtype=np.int64)
    # one posture: the arrays made here are the columns (no repeat); the caller's ids and
    # multiplicities are copied, so that a table never aliases them
    rep = (lambda x: x) if P == 1 else (lambda x: np.repeat(x, P))  # noqa: E731
    cols["pattern_id"] = rep(np.array(ids, dtype=np.uint64))
    cols["bits"] = rep(np.atleast_1d(pattern_bits(ids, n))) if K else np.zeros(0, f"U{n * n}")
    cols["nonzeros"] = rep(pats.reshape(K, -1).sum(axis=1, dtype=np.int64))
    cols["multiplicity"] = rep(np.array(mult, dtype=np.int64))
    cols["triangle"] = rep(np.atleast_1d(contains_full_triangle(pats))) if K else np.zeros(0, bool)
    cols["posture"] = np.tile(np.arange(P, dtype=np.int64), K)
    for name, dt in _columns(n, problem.objective):
        if name in per_row:
            # a view of the result's column where dtype and layout already fit, else one copy
            cols[name] = np.ascontiguousarray(np.broadcast_to(np.asarray(per_row[name]), (K, P)).reshape(rows), dtype=dt)
    # strided views into the result's A (no transposing copy on the hot path; writers copy them
    # to contiguous columns when a file needs it)
    Af = np.asarray(A, dtype=np.float64).reshape(rows, n * n)
    for i in range(n):
        for j in range(n):
            cols[f"a_{i}_{j}"] = Af[:, i * n + j]
    ordered = {name: cols[name] for name, _ in _columns(n, problem.objective)}
    return SweepTable(index, n, P, problem.objective, ordered)


# ----------------------------------------------------------------------------------------------
# ranking


@dataclass
class RankingSummary:
    """What a sweep found. Patterns are scored by their geometric-mean A.C. over the postures
    (``postures_objective`` None or "mean_log", weighted), their worst A.C. ("worst") or their worst
    A.C./bound ("worst_ratio", then the score is that ratio); ties go to
    the smaller id. ``top`` lists the best; ``theory_ok`` says whether every pattern containing a full
    triangle after reordering attained the bound (None when not checked: one design over several
    postures need not attain it at each)."""

    n: int
    postures: int
    postures_objective: str | None
    patterns: int = 0
    weighted_patterns: int = 0
    failed: int = 0
    attaining: int = 0
    attaining_weighted: int = 0
    attaining_ids: list[int] = field(default_factory=list)
    triangle: int = 0
    triangle_attaining: int = 0
    attaining_without_triangle: int = 0
    theory_checked: bool = True
    theory_violations: list[int] = field(default_factory=list)
    theory_violation_count: int = 0
    top: list[dict[str, Any]] = field(default_factory=list)
    best_by_nonzeros: dict[int, dict[str, Any]] = field(default_factory=dict)
    fewest_nonzeros_attaining: dict[str, Any] | None = None

    @property
    def theory_ok(self) -> bool | None:
        return (self.theory_violation_count == 0) if self.theory_checked else None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["theory_ok"] = self.theory_ok
        d["best_by_nonzeros"] = {str(k): v for k, v in sorted(self.best_by_nonzeros.items())}
        return d

    def format(self) -> str:
        """A plain-text report: the ranking table and the theory check."""
        lines = []
        what = {None: "geometric-mean A.C." if self.postures > 1 else "A.C.",
                "mean_log": "weighted geometric-mean A.C. (one design)", "worst": "worst A.C. (one design)",
                "worst_ratio": "worst A.C./bound (one design)"}[
            self.postures_objective]
        lines.append(f"{self.patterns} patterns ({self.weighted_patterns} before merging), n = {self.n}, "
                     f"{self.postures} posture(s); ranked by {what}")
        w = max(self.n * self.n, 4)
        lines.append(f"{'rank':>4}  {'pattern id':>12}  {'bits':<{w}}  {'nz':>3}  {'mult':>4}  {'score':>12}  {'ratio':>12}  bound  tri")
        for r in self.top:
            lines.append(
                f"{r['rank']:>4}  {r['pattern_id']:>12}  {r['bits']:<{w}}  {r['nonzeros']:>3}  {r['multiplicity']:>4}  "
                f"{r['score']:>12.6g}  {r['ratio']:>12.9f}  {'yes' if r['attains_bound'] else 'no':>5}  "
                f"{'yes' if r['triangle'] else 'no':>3}"
            )
        lines.append(f"attain the bound: {self.attaining} patterns ({self.attaining_weighted} before merging)")
        if self.fewest_nonzeros_attaining:
            f = self.fewest_nonzeros_attaining
            lines.append(f"fewest non-zeros attaining the bound: {f['nonzeros']} (pattern {f['pattern_id']} {f['bits']})")
        if self.failed:
            lines.append(f"not converged / invalid: {self.failed} patterns")
        if self.theory_checked:
            verdict = "holds" if self.theory_ok else f"VIOLATED by {self.theory_violation_count} pattern(s): {self.theory_violations[:10]}"
            lines.append(f"theory (a full triangle after reordering attains the bound): {self.triangle} patterns contain one, "
                         f"{self.triangle_attaining} attain; {verdict}; {self.attaining_without_triangle} attain without one")
        else:
            lines.append("theory check: not applicable to one design over several postures")
        return "\n".join(lines)


def _score_key(score):
    """Scores equal to 1e-9 relative are ties (like ``attains_bound``): compare log(score) rounded."""
    with np.errstate(divide="ignore", invalid="ignore"):
        q = np.round(np.log(np.asarray(score, dtype=np.float64)) * 1e9)
    return np.where(np.isfinite(q), q, -np.inf)


def _rank_order(score, nonzeros, ids):
    """Best first: higher score (to 1e-9 relative), then fewer non-zeros (simpler gearing), then id."""
    return np.lexsort((ids, nonzeros, -_score_key(score)))


class _Ranker:
    """Streaming accumulator of a `RankingSummary` (bounded memory)."""

    LIST_CAP = 1000

    def __init__(self, n: int, postures: int, objective: str | None, weights: np.ndarray | None, top: int = 10):
        self.s = RankingSummary(n, postures, objective, theory_checked=(objective is None or postures == 1))
        if isinstance(top, bool) or not isinstance(top, (int, np.integer)) or top < 0:
            raise GearcapError(f"top: expected a non-negative integer (how many patterns to list); got {top!r}")
        self.top_k = int(top)
        self.w = None if weights is None else np.asarray(weights, np.float64) / np.sum(weights)
        self._top: dict[str, np.ndarray] | None = None

    def update(self, t: SweepTable) -> None:
        K, P = t.patterns, t.postures
        if K == 0:
            return
        c = t.columns
        first = slice(None, None, P)
        pid = c["pattern_id"][first]
        nz = c["nonzeros"][first]
        mult = c["multiplicity"][first]
        tri = c["triangle"][first]
        ac = c["ac"].reshape(K, P)
        ratio = c["ratio"].reshape(K, P)
        ok = (c["status"].reshape(K, P) == 0).all(axis=1)
        attains = c["attains_bound"].reshape(K, P).all(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.s.postures_objective == "worst":
                score, pr = ac.min(axis=1), ratio.min(axis=1)
            elif self.s.postures_objective == "worst_ratio":
                score = pr = ratio.min(axis=1)
            else:
                w = np.full(P, 1.0 / P) if self.w is None else self.w
                score, pr = np.exp(np.log(ac) @ w), np.exp(np.log(ratio) @ w)
        score = np.where(np.isfinite(score), score, -np.inf)
        s = self.s
        s.patterns += K
        s.weighted_patterns += int(mult.sum())
        s.failed += int((~ok).sum())
        s.attaining += int(attains.sum())
        s.attaining_weighted += int(mult[attains].sum())
        room = self.LIST_CAP - len(s.attaining_ids)
        if room > 0:
            s.attaining_ids += [int(x) for x in pid[attains][:room]]
        s.triangle += int(tri.sum())
        s.triangle_attaining += int((tri & attains).sum())
        s.attaining_without_triangle += int((attains & ~tri).sum())
        if s.theory_checked:
            bad = tri & ~attains
            s.theory_violation_count += int(bad.sum())
            room = self.LIST_CAP - len(s.theory_violations)
            if room > 0:
                s.theory_violations += [int(x) for x in pid[bad][:room]]
        bits = c["bits"][first]
        key = _score_key(score)
        # the best pattern of each non-zero count: the highest key of each count, then among the
        # patterns that have it (few) one sort by (nonzeros, -score, id)
        gmax = np.full(int(nz.max()) + 1, -np.inf)
        np.maximum.at(gmax, nz, key)
        cand = np.flatnonzero(key == gmax[nz])
        order = cand[np.lexsort((pid[cand], -key[cand], nz[cand]))]
        heads = order[np.r_[True, nz[order][1:] != nz[order][:-1]]]
        for best in heads:
            k = int(nz[best])
            cur = s.best_by_nonzeros.get(k)
            if cur is None or (key[best], -int(pid[best])) > (_score_key(cur["score"]), -cur["pattern_id"]):
                s.best_by_nonzeros[k] = self._row(best, pid, bits, nz, mult, score, pr, attains, tri, ok)
        att = np.flatnonzero(attains)
        if len(att):
            a = att[np.lexsort((pid[att], nz[att]))[0]]
            f = s.fewest_nonzeros_attaining
            if f is None or (int(nz[a]), int(pid[a])) < (f["nonzeros"], f["pattern_id"]):
                s.fewest_nonzeros_attaining = self._row(a, pid, bits, nz, mult, score, pr, attains, tri, ok)
        if self.top_k:
            new = {"pattern_id": pid, "bits": bits, "nonzeros": nz, "multiplicity": mult, "score": score,
                   "ratio": pr, "attains_bound": attains, "triangle": tri, "converged": ok}
            if self._top is not None:
                new = {k: np.concatenate([self._top[k], v]) for k, v in new.items()}
            # only patterns scoring at least the top_k-th best key can rank: sort those alone
            key = _score_key(new["score"])
            m = len(key)
            cand = np.arange(m)
            if m > 4 * self.top_k:
                thr = np.partition(key, m - self.top_k)[m - self.top_k]
                cand = np.flatnonzero(key >= thr)
            order = cand[_rank_order(new["score"][cand], new["nonzeros"][cand], new["pattern_id"][cand])][: self.top_k]
            self._top = {k: v[order] for k, v in new.items()}

    @staticmethod
    def _row(i, pid, bits, nz, mult, score, ratio, attains, tri, ok) -> dict[str, Any]:
        return {"pattern_id": int(pid[i]), "bits": str(bits[i]), "nonzeros": int(nz[i]), "multiplicity": int(mult[i]),
                "score": float(score[i]), "ratio": float(ratio[i]), "attains_bound": bool(attains[i]),
                "triangle": bool(tri[i]), "converged": bool(ok[i])}

    def summary(self) -> RankingSummary:
        s = self.s
        s.top = []
        if self._top is not None:
            t = self._top
            for r in range(len(t["pattern_id"])):
                row = self._row(r, t["pattern_id"], t["bits"], t["nonzeros"], t["multiplicity"], t["score"],
                                t["ratio"], t["attains_bound"], t["triangle"], t["converged"])
                s.top.append({"rank": r + 1, **row})
        return s


# ----------------------------------------------------------------------------------------------
# the sweep


def _mechanism(Mm, JtWJ, rotor_inertia, w_phi, weights, objective, tol, max_iter, thorough=False) -> _Problem:
    mm = np.asarray(Mm, dtype=np.float64)
    j = np.asarray(JtWJ, dtype=np.float64)
    if mm.ndim not in (2, 3) or mm.shape[-1] != mm.shape[-2]:
        raise GearcapError(f"Mm: expected (n, n) or (postures, n, n); got shape {mm.shape}")
    n = mm.shape[-1]
    if j.ndim not in (2, 3) or j.shape[-2:] != (n, n):
        raise GearcapError(f"JtWJ: expected (n, n) or (postures, n, n) with n = {n}; got shape {j.shape}")
    P = max(mm.shape[0] if mm.ndim == 3 else 1, j.shape[0] if j.ndim == 3 else 1)
    try:
        mm = np.ascontiguousarray(np.broadcast_to(mm.reshape((-1, n, n)), (P, n, n)))
        j = np.ascontiguousarray(np.broadcast_to(j.reshape((-1, n, n)), (P, n, n)))
    except ValueError:
        raise GearcapError(f"Mm {np.shape(Mm)} and JtWJ {np.shape(JtWJ)}: posture counts differ") from None
    r = np.ascontiguousarray(rotor_inertia, dtype=np.float64)
    if r.shape != (n,):
        raise GearcapError(f"rotor_inertia: expected shape ({n},); got {r.shape}")
    w = None if w_phi is None else np.ascontiguousarray(w_phi, dtype=np.float64)
    if w is not None and w.shape != (n,):
        raise GearcapError(f"w_phi: expected shape ({n},); got {w.shape}")
    if objective is not None and objective not in OBJECTIVES:
        raise GearcapError(f"postures_objective: expected None or one of {list(OBJECTIVES)}; got {objective!r}")
    wt = None
    if weights is not None and objective in ("worst", "worst_ratio"):
        raise GearcapError(f"weights: only used by postures_objective='mean_log' or None ({objective!r} maximizes the smallest value)")
    if weights is not None:
        wt = np.ascontiguousarray(weights, dtype=np.float64)
        if wt.shape != (P,) or not np.all(wt >= 0) or not wt.sum() > 0:
            raise GearcapError(f"weights: expected {P} non-negative weights (one per posture), not all zero; got {wt.shape}")
        if objective == "mean_log" and not np.all(wt > 0):
            raise GearcapError("weights: postures_objective='mean_log' needs every posture weight > 0")
    return _Problem(mm, j, r, w, objective, wt, float(tol), int(max_iter), _check_thorough(thorough))


class _IdChunks:
    """An explicit list of pattern ids, in the order given, as chunks."""

    def __init__(self, ids: np.ndarray, n: int, chunk: int):
        self.ids, self.n, self.chunk = ids, n, chunk

    def __iter__(self) -> Iterator[PatternChunk]:
        for k, s in enumerate(range(0, len(self.ids), self.chunk)):
            part = self.ids[s: s + self.chunk]
            nxt = s + self.chunk if s + self.chunk < len(self.ids) else None
            yield PatternChunk(k, part, np.ones(len(part), np.uint64), s, nxt, self.n)


def _source(patterns, problem: _Problem, chunk: int, merge_symmetric: bool):
    """(chunks iterable, number of patterns, JSON-able description)."""
    n = problem.n
    if isinstance(patterns, str):
        if patterns not in FAMILIES:
            raise GearcapError(f"patterns: expected a family name {list(FAMILIES)}, a PatternFamily, ids or "
                               f"a bool (K, n, n) array; got {patterns!r}")
        groups = interchangeable_columns(problem.rotor_inertia, problem.w_phi) if merge_symmetric else ()
        patterns = PatternFamily(n, patterns, interchangeable=groups)
    if isinstance(patterns, PatternFamily):
        if patterns.n != n:
            raise GearcapError(f"patterns: the family is for n = {patterns.n}; the mechanism has n = {n}")
        allowed = {c: g for g in interchangeable_columns(problem.rotor_inertia, problem.w_phi) for c in g}
        for g in patterns.interchangeable:
            if any(allowed.get(c) != allowed.get(g[0]) or c not in allowed for c in g):
                raise GearcapError(f"patterns: columns {list(g)} are merged but their rotor inertias (or w_phi) "
                                   "differ; only columns with equal rotor inertias are interchangeable")
        return patterns.chunks(chunk), patterns.count(), {"family": patterns.describe()}
    a = np.asarray(patterns)
    if a.ndim == 1 and a.dtype.kind in "iuO":
        ids = np.ascontiguousarray(_as_ids(a, n))
    elif a.ndim in (2, 3) and a.shape[-2:] == (n, n):
        ids = np.atleast_1d(np.asarray(pattern_id(a.reshape((-1, n, n))), dtype=np.uint64))
    else:
        raise GearcapError(f"patterns: expected a family name, a PatternFamily, a 1-D array of ids or a bool "
                           f"(K, {n}, {n}) array; got shape {a.shape}")
    h = hashlib.sha256(np.ascontiguousarray(ids).tobytes()).hexdigest()
    return _IdChunks(ids, n, chunk), len(ids), {"ids_sha256": h, "count": len(ids)}


class LocalExecutor:
    """Runs chunks one after the other in this process (the Rust optimizer parallelizes each chunk)."""

    def map(self, fn: Callable, problem: _Problem, items: Iterable[tuple]) -> Iterator[SweepTable]:
        for item in items:
            yield fn(problem, *item)


def _chunk_indices(skip) -> frozenset[int]:
    """``skip`` as a set of chunk indices (non-negative integers)."""

    def index(k) -> bool:
        return not isinstance(k, bool) and isinstance(k, (int, np.integer)) and k >= 0

    if not isinstance(skip, (str, bytes)):
        try:
            ks = list(skip)
        except TypeError:
            ks = None
        if ks is not None and all(index(k) for k in ks):
            return frozenset(int(k) for k in ks)
    raise GearcapError(f"skip: expected an iterable of chunk indices (non-negative integers); got {skip!r}")


class Sweep:
    """A sweep in progress: iterate for one `SweepTable` per chunk (in chunk order), then
    `summary()`. Chunks whose index is in ``skip`` are not computed (a resumed run)."""

    def __init__(self, problem: _Problem, patterns, *, chunk: int, merge_symmetric: bool, top: int,
                 executor=None, skip: Iterable[int] = (), progress: Callable[[int], None] | None = None):
        self.problem = problem
        self.chunk = chunk
        self._chunks, self.total_patterns, self.source = _source(patterns, problem, chunk, merge_symmetric)
        self.executor = executor or LocalExecutor()
        self.skip = _chunk_indices(skip)
        self.progress = progress
        self.top = top
        self._ranker = _Ranker(problem.n, problem.postures, problem.objective, problem.weights, top)
        self._iterated = False
        self.chunks_total: int | None = None
        self._done = False

    def manifest(self) -> dict[str, Any]:
        """What identifies this sweep's results (a resumed run must match it)."""
        from . import __version__

        p = self.problem
        return {
            "format": FORMAT_VERSION,
            "gearcap": __version__,
            "n": p.n,
            "postures": p.postures,
            "postures_objective": p.objective,
            "chunk": self.chunk,
            "patterns": self.source,
            "inputs_sha256": p.fingerprint(),
            "columns": [c for c, _ in _columns(p.n, p.objective)],
        }

    def _items(self):
        count = 0
        for ch in self._chunks:
            count += 1
            if ch.index in self.skip:
                if self.progress:
                    self.progress(len(ch))
                continue
            yield (ch.index, ch.ids, ch.multiplicity)
        self.chunks_total = count

    def __iter__(self) -> Iterator[SweepTable]:
        if self._iterated:
            raise GearcapError("a Sweep can be iterated once; call gearcap.sweep again")
        self._iterated = True
        for table in self.executor.map(_solve_chunk, self.problem, self._items()):
            self._ranker.update(table)
            if self.progress:
                self.progress(table.patterns)
            yield table
        self._done = True

    def summary(self) -> RankingSummary:
        """The ranking of every chunk computed (consumes the chunks not yet iterated)."""
        if not self._iterated:
            for _ in self:
                pass
        elif not self._done:
            raise GearcapError("summary(): the sweep was not iterated to the end")
        return self._ranker.summary()


def _default_chunk(postures: int) -> int:
    return max(1, ROWS_PER_CHUNK // max(postures, 1))


def sweep(Mm, JtWJ, rotor_inertia, patterns, w_phi=None, *, postures_objective=None, weights=None, chunk=None,
          merge_symmetric=False, top=10, tol=1e-12, max_iter=100, thorough=False, executor=None, skip=(),
          progress=None) -> Sweep:
    """Optimize the gear ratios of every pattern and rank the patterns, chunk by chunk.

    ``Mm``, ``JtWJ``: (n, n) for one posture or (P, n, n) for P postures; ``rotor_inertia``,
    ``w_phi``: (n,). ``patterns``: a family name ("upper", "general"), a `PatternFamily`, a 1-D array
    of pattern ids, or a bool/0-1 array (K, n, n). With ``postures_objective=None`` every pattern is
    optimized at every posture; with "mean_log", "worst" or "worst_ratio" one design per pattern is
    optimized over all postures (`gearcap.optimize_over_postures`, ``weights`` per posture). ``merge_symmetric`` merges,
    in a named family, patterns related by permuting columns whose rotor inertias (and W_phi) are
    equal. ``chunk``: patterns per chunk (default 65536 rows / postures).

    Returns a `Sweep`: iterate it for one `SweepTable` per chunk, then call ``summary()`` for the
    `RankingSummary` (the ``top`` best patterns, which attain the bound, and the theory check).
    ``executor`` runs chunks elsewhere (see `gearcap.distributed`); ``skip`` lists chunk indices not to
    compute; ``progress(k)`` is called as k more patterns are done. ``thorough``: each pattern by
    `gearcap.optimize`'s thorough search (several times slower; for small families). ``tol`` and
    ``max_iter`` go to whichever solver runs (`gearcap.optimize` or `gearcap.optimize_over_postures`).
    """
    problem = _mechanism(Mm, JtWJ, rotor_inertia, w_phi, weights, postures_objective, tol, max_iter, thorough)
    if chunk is None:
        chunk = _default_chunk(problem.postures)
    if isinstance(chunk, bool) or not isinstance(chunk, (int, np.integer)) or chunk < 1:
        raise GearcapError(f"chunk: expected a positive integer; got {chunk!r}")
    return Sweep(problem, patterns, chunk=int(chunk), merge_symmetric=bool(merge_symmetric), top=top,
                 executor=executor, skip=skip, progress=progress)


# ----------------------------------------------------------------------------------------------
# resumable result files


def _have_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError:
        return False
    return True


def _fsync_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _csv_rows(table: SweepTable):
    names = list(table.columns)
    strs = []
    for k in names:
        v = table.columns[k]
        strs.append(v.astype(str) if v.dtype.kind != "U" else v)
    return names, zip(*[s.tolist() for s in strs])


def _table_from_strings(chunk: int, n: int, postures: int, objective, columns: dict[str, list[str]]) -> SweepTable:
    out = {}
    for name, dt in _columns(n, objective):
        vals = columns[name]
        if dt == "bool":
            out[name] = np.array([v == "True" for v in vals], dtype=bool)
        elif dt == "str":
            out[name] = np.array(vals, dtype=f"U{n * n}")
        elif dt == "uint64":
            out[name] = np.array([int(v) for v in vals], dtype=np.uint64)
        else:
            out[name] = np.array(vals, dtype=dt)
    return SweepTable(chunk, n, postures, objective, out)


def _table_from_arrow(chunk: int, n: int, postures: int, objective, t) -> SweepTable:
    out = {}
    for name, dt in _columns(n, objective):
        col = t.column(name).to_numpy(zero_copy_only=False)
        out[name] = col.astype(f"U{n * n}") if dt == "str" else col.astype(dt)
    return SweepTable(chunk, n, postures, objective, out)


class ResultStore:
    """A resumable results file (``.parquet`` through pyarrow, or ``.csv``).

    While a sweep runs, each finished chunk is written atomically to ``OUT.parts/chunk-NNNNNNNN.EXT``
    beside ``OUT.parts/manifest.json`` (the sweep's identity: inputs hash, family, chunk size...). A
    re-run with the same manifest skips the chunks already there; a different manifest is an error
    (``overwrite=True`` starts afresh). `finalize` merges the parts in chunk order into OUT, writes
    ``OUT.meta.json`` (manifest and summary) and removes the parts. Memory stays bounded by one chunk.
    """

    def __init__(self, out, manifest: dict[str, Any], *, overwrite: bool = False):
        self.out = Path(out)
        suffix = self.out.suffix.lower()
        if suffix in (".parquet", ".pq"):
            if not _have_pyarrow():
                raise GearcapError(f"{out}: writing Parquet needs pyarrow (pip install 'gearcap[distributed]'); "
                                   "or use --out FILE.csv")
            self.format = "parquet"
        elif suffix == ".csv":
            self.format = "csv"
        else:
            raise GearcapError(f"{out}: expected a .parquet or .csv file name")
        self.manifest = json.loads(json.dumps(manifest))
        self.parts = self.out.with_name(self.out.name + ".parts")
        self.meta = self.out.with_name(self.out.name + ".meta.json")
        self.complete = False
        if overwrite:
            self._remove_all()
        if self.parts.is_dir():
            try:
                old = json.loads((self.parts / "manifest.json").read_text())
            except (OSError, json.JSONDecodeError):
                old = None
            if old != self.manifest:
                raise GearcapError(f"{self.parts}: holds partial results of a different sweep (other inputs, family or "
                                   "chunk size); re-run with the same options, or pass --overwrite")
            for tmp in self.parts.glob("*.tmp-*"):
                tmp.unlink(missing_ok=True)
        elif self.out.exists():
            try:
                meta = json.loads(self.meta.read_text())
            except (OSError, json.JSONDecodeError):
                meta = None
            if not meta or meta.get("manifest") != self.manifest or not meta.get("complete"):
                raise GearcapError(f"{self.out}: exists and is not the result of this sweep; pass --overwrite to replace it")
            self.complete = True
        else:
            self.parts.mkdir(parents=True)
            _fsync_write(self.parts / "manifest.json", json.dumps(self.manifest, indent=1).encode())

    def _remove_all(self):
        shutil.rmtree(self.parts, ignore_errors=True)
        for p in (self.out, self.meta):
            p.unlink(missing_ok=True)

    def _part(self, index: int) -> Path:
        return self.parts / f"chunk-{index:08d}.{self.format}"

    def done(self) -> set[int]:
        """Indices of the chunks already written."""
        if self.complete:
            return set()
        out = set()
        for p in self.parts.glob(f"chunk-*.{self.format}"):
            try:
                out.add(int(p.name.split("-")[1].split(".")[0]))
            except ValueError:
                pass
        return out

    def write(self, table: SweepTable) -> None:
        """Write one chunk atomically (a kill leaves either the whole chunk or nothing)."""
        path = self._part(table.chunk)
        tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
        if self.format == "parquet":
            import pyarrow.parquet as pq

            pq.write_table(table.to_arrow(), tmp)
        else:
            names, rows = _csv_rows(table)
            with open(tmp, "w", newline="") as f:
                w = csv.writer(f)
                w.writerow(names)
                w.writerows(rows)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)

    def _read_part(self, path: Path, index: int) -> SweepTable:
        m = self.manifest
        if self.format == "parquet":
            import pyarrow.parquet as pq

            return _table_from_arrow(index, m["n"], m["postures"], m["postures_objective"], pq.read_table(path))
        with open(path, newline="") as f:
            r = csv.reader(f)
            names = next(r)
            cols: dict[str, list[str]] = {k: [] for k in names}
            for row in r:
                for k, v in zip(names, row):
                    cols[k].append(v)
        return _table_from_strings(index, m["n"], m["postures"], m["postures_objective"], cols)

    def finalize(self, chunks_total: int, *, top: int = 10, weights=None) -> RankingSummary:
        """Merge the parts (which must be exactly chunks 0..chunks_total-1) into OUT, streaming, and
        return the ranking summary of the whole file."""
        if self.complete:
            return self.summary(top=top, weights=weights)
        have = self.done()
        if have != set(range(chunks_total)):
            missing = sorted(set(range(chunks_total)) - have)[:5]
            raise GearcapError(f"{self.parts}: chunks missing ({missing}...); re-run to complete them")
        m = self.manifest
        ranker = _Ranker(m["n"], m["postures"], m["postures_objective"], weights, top)
        tmp = self.out.with_name(self.out.name + f".tmp-{os.getpid()}")
        writer = None
        try:
            if self.format == "parquet":
                import pyarrow.parquet as pq

                for k in range(chunks_total):
                    t = self._read_part(self._part(k), k)
                    ranker.update(t)
                    at = t.to_arrow()
                    if writer is None:
                        writer = pq.ParquetWriter(tmp, at.schema)
                    writer.write_table(at, row_group_size=max(len(at), 1))
                if writer is None:  # an empty sweep still writes a valid (empty) file
                    empty = SweepTable(0, m["n"], m["postures"], m["postures_objective"],
                                       {c: np.zeros(0, dtype=(f"U{m['n'] ** 2}" if d == "str" else d))
                                        for c, d in _columns(m["n"], m["postures_objective"])})
                    pq.write_table(empty.to_arrow(), tmp)
                else:
                    writer.close()
                    writer = None
            else:
                with open(tmp, "w", newline="") as f:
                    w = csv.writer(f)
                    w.writerow([c for c, _ in _columns(m["n"], m["postures_objective"])])
                    for k in range(chunks_total):
                        t = self._read_part(self._part(k), k)
                        ranker.update(t)
                        w.writerows(_csv_rows(t)[1])
            with open(tmp, "rb+") as f:
                os.fsync(f.fileno())
        finally:
            if writer is not None:
                writer.close()
        summary = ranker.summary()
        meta = {"complete": True, "manifest": self.manifest, "chunks": chunks_total, "summary": summary.to_dict()}
        os.replace(tmp, self.out)
        _fsync_write(self.meta, json.dumps(meta, indent=1).encode())
        shutil.rmtree(self.parts, ignore_errors=True)
        self.complete = True
        return summary

    def record_studies(self, studies: dict[str, Any]) -> None:
        """Write what was computed from the finished file after the sweep (``gearcap enumerate``'s ranking
        within gear-ratio limits, its catalog and motor sections) into ``OUT.meta.json`` under "studies",
        replacing an earlier run's: the file then holds the answer the command printed, not only the
        unlimited sweep (those sections are not part of the sweep's identity, so a re-run with other limits
        reuses the results file and records its own)."""
        if not self.complete:
            raise GearcapError(f"{self.out}: not complete yet")
        meta = json.loads(self.meta.read_text())
        meta["studies"] = json.loads(json.dumps(studies))
        _fsync_write(self.meta, json.dumps(meta, indent=1).encode())

    def tables(self) -> Iterator[SweepTable]:
        """The finished file's tables, one chunk at a time (bounded memory)."""
        if not self.complete:
            raise GearcapError(f"{self.out}: not complete yet")
        m = self.manifest
        if self.format == "parquet":
            import pyarrow.parquet as pq

            f = pq.ParquetFile(self.out)
            for g in range(f.num_row_groups):
                t = f.read_row_group(g)
                if t.num_rows:
                    k = int(t.column("chunk")[0].as_py())
                    yield _table_from_arrow(k, m["n"], m["postures"], m["postures_objective"], t)
            return
        with open(self.out, newline="") as fh:
            r = csv.reader(fh)
            names = next(r)
            ci = names.index("chunk")
            cur, cols = None, None
            for row in r:
                if row[ci] != cur:
                    if cols is not None:
                        yield _table_from_strings(int(cur), m["n"], m["postures"], m["postures_objective"], cols)
                    cur, cols = row[ci], {k: [] for k in names}
                for k, v in zip(names, row):
                    cols[k].append(v)
            if cols is not None:
                yield _table_from_strings(int(cur), m["n"], m["postures"], m["postures_objective"], cols)

    def summary(self, *, top: int = 10, weights=None) -> RankingSummary:
        """The ranking summary of the finished file (streamed)."""
        m = self.manifest
        ranker = _Ranker(m["n"], m["postures"], m["postures_objective"], weights, top)
        for t in self.tables():
            ranker.update(t)
        return ranker.summary()

