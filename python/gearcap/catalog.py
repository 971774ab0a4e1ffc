"""Gear ratios from a catalog: the best structure matrix whose free entries are ratios one can buy.

`gearcap.optimize` gives each free entry of A a real number; gearboxes come in discrete ratios (say
30, 50, 80, 100, 120, 160). Rounding each entry to its nearest catalog ratio is not the best choice
in general: the entries interact through det(M_m + A diag(I) A^T) in eq. (14), so rounding one entry
up can call for rounding another down. `catalog_design` takes the continuous optimum and, for each
free entry, the catalog ratios nearest its magnitude in log scale (ratios are multiplicative;
``neighbors`` below and as many above, or the whole catalog), signed like the optimum's entry, and
evaluates A.C. (eq. 14, in log space, on the Rust kernel in batches) for

- every combination of those candidates when there are at most ``max_combinations`` of them (by
  default 2 x 10^6 / K for K postures: each combination costs K evaluations of eq. 14)
  (``search == "exhaustive"``: the best design over the candidate set, exactly), else
- a local search from the nearest rounding (and from rounding every ratio down, and up): entry by
  entry, every candidate of that entry with the others held, then every pair of entries with all
  their candidate combinations, until no change of one or two entries improves (``search ==
  "local"``: a local optimum over one- and two-entry changes, never worse than the nearest rounding).

With K postures (Mm and JtWJ of shape (K, n, n)) the design maximizes the objective of
`gearcap.optimize_over_postures` (``"mean_log"``, ``"worst"`` or ``"worst_ratio"``) instead of A.C.
Ties go to the earlier combination (candidates in ascending magnitude, the first free entry in
row-major order varying slowest), so results are deterministic.

Where the pattern has a continuous family of optima (``unique == False``, e.g. "full"), the search
runs around the member of the family it is given; other members can round differently.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ._arrays import as_float_array
from ._core import GearcapError
from .capacity import log_acceleration_capacity, log_capacity_bound
from .postures import design_inputs, log_score

__all__ = ["CatalogResult", "catalog_design", "parse_catalog", "catalog_spec"]

#: combinations evaluated per kernel call, at most (bounded memory: 2^16 6 x 6 matrices are 19 MB)
_CHUNK = 1 << 16
#: evaluations of eq. (14) an exhaustive search may take by default (about 0.3 s at n = 6)
_EVALUATIONS = 2_000_000
#: the local search stops after this many passes over the entries even if it still improves
_MAX_PASSES = 100


@dataclass(frozen=True)
class CatalogResult:
    """The best catalog design found, the nearest rounding and the continuous optimum, compared.

    ``log_score`` is log A.C. for one posture, else the log of the objective over the postures;
    ``log_ac`` is log A.C. (one posture: a float; K postures: (K,)). ``*_nearest`` are the same for
    the entry-by-entry nearest rounding, ``*_continuous`` for the ``A`` given. ``evaluated`` counts the
    designs whose A.C. was computed.
    """

    A: np.ndarray
    log_score: float
    log_ac: np.ndarray | float
    A_nearest: np.ndarray
    log_score_nearest: float
    log_score_continuous: float
    search: str
    candidates: tuple[int, ...]
    evaluated: int

    @property
    def loss(self) -> float:
        """How much of the continuous optimum's score the catalog design gives up (0.01 = 1 %)."""
        return float(-np.expm1(self.log_score - self.log_score_continuous))

    @property
    def gain_over_nearest(self) -> float:
        """The catalog design's score over the nearest rounding's, minus 1."""
        return float(np.expm1(self.log_score - self.log_score_nearest))


def _is_seq(x) -> bool:
    return isinstance(x, (list, tuple, np.ndarray))


def _ratios(c, where: str, allow_empty: bool = False) -> np.ndarray:
    """One catalog list: sorted distinct positive finite ratios."""
    a = as_float_array(c, where, min_ndim=1, what="a sequence of positive gear ratios")
    if a.ndim != 1 or (a.size == 0 and not allow_empty):
        raise GearcapError(f"{where}: expected a non-empty sequence of positive gear ratios; got shape {a.shape}")
    bad = np.flatnonzero(~(np.isfinite(a) & (a > 0)))
    if bad.size:
        raise GearcapError(f"{where}: expected positive finite gear ratios (magnitudes: signs come from the "
                           f"continuous optimum); entry {int(bad[0])} is {float(a[bad[0]])!r}")
    return np.unique(a)


def parse_catalog(catalog, n: int, name: str = "catalog") -> list[list[np.ndarray]]:
    """The ratios available for each entry of A, as an n x n grid of sorted arrays of distinct positive
    ratios. ``catalog`` is one of:

    - one sequence of ratios for every entry;
    - ``{"diagonal": [...], "off_diagonal": [...]}``: reducers on the diagonal, coupling ratios off it
      (a missing key: no ratios there);
    - n sequences, one per row of A (joint);
    - n sequences of n sequences, one per entry (an empty one where the pattern has a zero).
    """
    if isinstance(catalog, dict):
        unknown = set(catalog) - {"diagonal", "off_diagonal"}
        if unknown or not catalog:
            raise GearcapError(f"{name}: a table of catalogs takes the keys diagonal and off_diagonal; got "
                               f"{', '.join(map(str, catalog)) or 'none'}")
        d = _ratios(catalog.get("diagonal", []), f"{name}.diagonal", allow_empty=True)
        o = _ratios(catalog.get("off_diagonal", []), f"{name}.off_diagonal", allow_empty=True)
        return [[d if i == j else o for j in range(n)] for i in range(n)]
    nested = (isinstance(catalog, np.ndarray) and catalog.ndim >= 2) or (
        isinstance(catalog, (list, tuple)) and len(catalog) > 0 and all(_is_seq(c) for c in catalog))
    if not nested:
        one = _ratios(catalog, name)
        return [[one] * n for _ in range(n)]
    if len(catalog) != n:
        raise GearcapError(f"{name}: expected one sequence of ratios for every entry, or {n} sequences (one per row "
                           f"of A), or {n} x {n} (one per entry); got {len(catalog)} sequences")
    if all(len(r) > 0 and all(_is_seq(c) for c in r) for r in catalog):  # one per entry
        grid = []
        for i, r in enumerate(catalog):
            if len(r) != n:
                raise GearcapError(f"{name}[{i}]: expected {n} sequences (one per entry of row {i}); got {len(r)}")
            grid.append([_ratios(c, f"{name}[{i}][{j}]", allow_empty=True) for j, c in enumerate(r)])
        return grid
    return [[_ratios(r, f"{name}[{i}]")] * n for i, r in enumerate(catalog)]


def catalog_spec(grid: list[list[np.ndarray]]):
    """The most compact of `parse_catalog`'s forms that gives ``grid`` (for result files and configs)."""
    n = len(grid)
    cells = [(i, j) for i in range(n) for j in range(n)]
    same = lambda group: all(np.array_equal(grid[i][j], grid[group[0][0]][group[0][1]]) for i, j in group)  # noqa: E731
    if same(cells):
        return grid[0][0].tolist()
    diag = [(i, i) for i in range(n)]
    off = [c for c in cells if c[0] != c[1]]
    if same(diag) and same(off):
        return {"diagonal": grid[0][0].tolist(), "off_diagonal": grid[0][1].tolist()}
    if all(same([(i, j) for j in range(n)]) for i in range(n)):
        return [grid[i][0].tolist() for i in range(n)]
    return [[grid[i][j].tolist() for j in range(n)] for i in range(n)]


def _candidates(cat: np.ndarray, value: float, neighbors: int | None) -> np.ndarray:
    """The catalog ratios nearest |value| in log scale (``neighbors`` below it and as many at or above
    it; all of them for None), ascending, with value's sign."""
    if neighbors is None:
        c = cat
    else:
        k = int(np.searchsorted(cat, abs(value)))
        c = cat[max(0, k - neighbors):k + neighbors]
    return np.copysign(c, value)


def _nearest(cand: np.ndarray, value: float) -> int:
    """Index of the candidate nearest ``value`` in log scale (the smaller one on a tie)."""
    d = np.abs(np.log(np.abs(cand)) - np.log(abs(value)))
    return int(np.argmin(d))


def catalog_design(Mm, JtWJ, rotor_inertia, A, catalog, w_phi=None, *, objective="mean_log", weights=None,
                   neighbors: int | None = 2, max_combinations: int | None = None) -> CatalogResult:
    """The best structure matrix with A's pattern and signs whose non-zero entries are catalog ratios.

    ``A`` (n, n) is the continuous optimum (e.g. ``gearcap.optimize(...).A``); its zeros stay zero.
    ``catalog``: positive ratios for every entry; ``{"diagonal": [...], "off_diagonal": [...]}``; n
    sequences (row i: the ratios available for joint i); or n x n sequences (`parse_catalog`).
    ``neighbors``: catalog ratios tried on each side of each entry's optimum (None: all).
    Mm, JtWJ: (n, n) for one posture, or (K, n, n) with ``objective`` / ``weights`` as in
    `gearcap.optimize_over_postures`. See the module docstring for the search.
    """
    a = as_float_array(A, "A", min_ndim=2, what="an (n, n) structure matrix")
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise GearcapError(f"A: expected one (n, n) structure matrix; got shape {a.shape}")
    n = a.shape[0]
    if not np.all(np.isfinite(a)):
        raise GearcapError("A: expected finite entries")
    mm, jj, multi = design_inputs(Mm, JtWJ, objective, weights, n, "A")
    if neighbors is not None and (isinstance(neighbors, bool) or not isinstance(neighbors, (int, np.integer)) or neighbors < 1):
        raise GearcapError(f"neighbors: expected a positive integer (catalog ratios per side) or None (all); got {neighbors!r}")
    if max_combinations is None:
        postures = max(mm.shape[0] if mm.ndim == 3 else 1, jj.shape[0] if jj.ndim == 3 else 1)
        max_combinations = max(1, _EVALUATIONS // postures)
    elif isinstance(max_combinations, bool) or not isinstance(max_combinations, (int, np.integer)) or max_combinations < 1:
        raise GearcapError(f"max_combinations: expected a positive integer or None (2 x 10^6 / postures); "
                           f"got {max_combinations!r}")
    cats = parse_catalog(catalog, n)
    rows, cols = np.nonzero(a)  # the free entries, row-major
    if rows.size == 0:
        raise GearcapError("A: all entries are zero (A.C. = 0 for every catalog choice)")
    for i, j in zip(rows, cols):
        if cats[i][j].size == 0:
            raise GearcapError(f"catalog: no ratios for entry ({i}, {j}), which is non-zero in A")
    free = _Free(a, rows, cols, [_candidates(cats[i][j], a[i, j], neighbors) for i, j in zip(rows, cols)])
    counts = tuple(len(c) for c in free.cand)

    log_bound = None
    if multi and objective == "worst_ratio":
        log_bound = np.asarray(log_capacity_bound(mm, jj, rotor_inertia, w_phi), float)

    def scores(batch: np.ndarray) -> np.ndarray:
        """log score of each (m, n, n) design."""
        lac = np.asarray(log_acceleration_capacity(mm, jj, rotor_inertia, batch[:, None] if multi else batch, w_phi), float)
        return log_score(lac, objective, weights, log_bound) if multi else lac

    nearest = [_nearest(c, v) for c, v in zip(free.cand, free.values)]
    s_cont = float(scores(a[None])[0])
    s_near = float(scores(free.batch(nearest, 1))[0])
    if not np.isfinite(s_cont):
        raise GearcapError("A: the continuous design has no finite A.C. (a singular A): pass an optimum from gearcap.optimize")

    total = int(np.prod(np.asarray(counts, dtype=object)))
    if total <= max_combinations:
        best_idx, best_s = _exhaustive(free, counts, scores)
        search, evaluated = "exhaustive", total
    else:
        best_idx, best_s, evaluated = None, -np.inf, 0
        for start in _starts(free, nearest):
            s0 = s_near if start == nearest else float(scores(free.batch(start, 1))[0])
            idx, s, ev = _local_search(free, start, s0, scores)
            evaluated += ev + 1
            if best_idx is None or s > best_s:
                best_idx, best_s = idx, s
        search = "local"
    if not np.isfinite(best_s):
        raise GearcapError(f"catalog: no combination of the candidate ratios gives an invertible A ({search} search over "
                           f"{evaluated} designs); widen the catalog or neighbors")
    A_best = free.batch(best_idx, 1)[0]
    lac = np.asarray(log_acceleration_capacity(mm, jj, rotor_inertia, A_best, w_phi), float)
    return CatalogResult(A=A_best, log_score=float(best_s), log_ac=lac if multi else float(lac), A_nearest=free.batch(nearest, 1)[0],
                         log_score_nearest=s_near, log_score_continuous=s_cont, search=search, candidates=counts,
                         evaluated=int(evaluated) + 2)


@dataclass(frozen=True)
class _Free:
    """The free entries of the continuous design ``a`` (at ``rows``, ``cols``, row-major) and each one's
    catalog candidates."""

    a: np.ndarray
    rows: np.ndarray
    cols: np.ndarray
    cand: list[np.ndarray]

    @property
    def values(self) -> np.ndarray:
        return self.a[self.rows, self.cols]

    def batch(self, idx, size: int) -> np.ndarray:
        """``size`` copies of the design with candidate ``idx[e]`` at free entry e."""
        out = np.broadcast_to(self.a, (size, *self.a.shape)).copy()
        out[:, self.rows, self.cols] = [c[k] for c, k in zip(self.cand, idx)]
        return out


def _exhaustive(free: _Free, counts, scores):
    """Every combination, the first best wins. The last free entries whose combinations fit in a chunk
    form an inner block built once; each chunk is that block with the outer entries set (a copy and a
    few scalar writes, not a mixed-radix decode of every design)."""
    cand, rows, cols = free.cand, free.rows, free.cols
    inner, size = len(cand), 1
    while inner > 0 and size * counts[inner - 1] <= max(_CHUNK, counts[-1]):
        inner -= 1
        size *= counts[inner]
    block = np.broadcast_to(free.a, (size, *free.a.shape)).copy()
    digits = np.unravel_index(np.arange(size), counts[inner:])
    block[:, rows[inner:], cols[inner:]] = np.stack([c[d] for c, d in zip(cand[inner:], digits)], axis=1)
    best_s, best_k = -np.inf, 0
    for o, outer in enumerate(itertools.product(*(range(c) for c in counts[:inner]))):
        batch = block.copy()
        for e, d in enumerate(outer):
            batch[:, rows[e], cols[e]] = cand[e][d]
        s = scores(batch)
        s = np.where(np.isnan(s), -np.inf, s)
        k = int(np.argmax(s))
        if s[k] > best_s:
            best_s, best_k = float(s[k]), o * size + k
    return [int(d) for d in np.unravel_index(best_k, counts)], best_s


def _starts(free: _Free, nearest) -> list[list[int]]:
    """Starts of the local search: the nearest rounding, then every ratio rounded down, then every ratio
    rounded up (to the catalog ratio just below / at or above the continuous one, where there is one):
    on 60 random 4 x 4 designs the three starts missed the exhaustive optimum once (by 0.46 % of A.C.),
    the nearest rounding alone five times (by up to 2 %)."""
    out = [list(nearest)]
    for down in (True, False):
        st = []
        for c, v, k in zip(free.cand, free.values, nearest):
            mag, x = np.abs(c), abs(v)
            side = np.flatnonzero(mag < x if down else mag >= x)
            st.append(int(side[-1] if down else side[0]) if side.size else k)
        if st not in out:
            out.append(st)
    return out


def _local_search(free: _Free, start, s_start, scores):
    """Local search from ``start``: best-candidate moves of one entry at a time (row-major order) until a
    pass changes nothing, then of every pair of entries at once (all their candidate combinations, in
    one batch per pair) - a pair move escapes where two entries must change together, e.g. to keep a
    determinant from cancelling - and back to single moves after any gain, until neither improves."""
    cand, rows, cols = free.cand, free.rows, free.cols
    idx = list(start)
    best_s, evaluated = s_start, 0

    def move(entries, picks) -> bool:
        """Score the designs with candidates ``picks[:, m]`` at ``entries`` (the others held) and move to
        the best if it gains beyond rounding."""
        nonlocal best_s, evaluated
        batch = free.batch(idx, picks.shape[1])
        for e, p in zip(entries, picks):
            batch[:, rows[e], cols[e]] = cand[e][p]
        evaluated += picks.shape[1]
        s = scores(batch)
        s = np.where(np.isnan(s), -np.inf, s)
        m = int(np.argmax(s))
        # a strict gain beyond rounding (the same design re-evaluated gives the same bits, but a pass
        # must not chase 1-ulp differences between different designs forever); from a singular design
        # (-inf) any finite value is a gain
        bar = best_s + 1e-14 * max(1.0, abs(best_s)) if np.isfinite(best_s) else best_s
        if s[m] > bar and any(idx[e] != p[m] for e, p in zip(entries, picks)):
            for e, p in zip(entries, picks):
                idx[e] = int(p[m])
            best_s = float(s[m])
            return True
        return False

    for _ in range(_MAX_PASSES):
        moved = False
        for e in range(len(cand)):
            moved |= move([e], np.arange(len(cand[e]))[None])
        if moved:
            continue
        for e, f in itertools.combinations(range(len(cand)), 2):
            ke, kf = np.meshgrid(np.arange(len(cand[e])), np.arange(len(cand[f])), indexing="ij")
            moved |= move([e, f], np.stack([ke.ravel(), kf.ravel()]))
        if not moved:
            break
    return idx, best_s, evaluated
