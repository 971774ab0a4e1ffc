"""Gear ratios within limits: the best structure matrix whose entries' magnitudes lie in [ratio_min, ratio_max].

The unconstrained optimum can ask for ratios nobody builds: a wrist motor with a tiny rotor inertia
may want 400:1, and a motor's top speed caps the ratio at (motor speed) / (joint speed needed).
`bounded_design` takes the continuous optimum A (e.g. ``gearcap.optimize(...).A``) and maximizes log
A.C. over the free entries of A's pattern, each with a magnitude within its limits and any signs, since
within limits the best signs need not be the continuous optimum's (a box: an entry whose ratio_min is 0
in [-ratio_max, ratio_max]; an entry with a floor cannot pass through 0, so each choice of their signs,
up to flipping whole columns, is its own box: `_sign_variants`), by a projected Newton method
(Bertsekas 1982) in the solver's well-scaled variables Y = diag(s)^-1 A diag(I)^1/2, s_i =
sqrt(M_m,ii) (docs/solver.md): the entries at a limit whose gradient pushes outwards are held there,
the others take a Newton step with the Hessian of docs/solver.md ("Derivatives"), its eigenvalues made
negative where they are not (by Cholesky where the free block is safely definite, else from the free
block's eigendecomposition: `rust/src/optimize/bounded_step.rs`), and an Armijo search along the
projected path. It stops when the
projected gradient is below ``tol``: a Karush-Kuhn-Tucker point of the box problem.

The problem is not concave, so it runs from several starts and keeps the best: A clipped into the box,
every entry at the geometric middle of its interval, and ``starts`` log-uniform random points in the
box (24 by default; every second one with entries that may be 0 switched off at random, and half of
them with random signs on the entries that may change sign; seeded: the result is deterministic; the
result's columns are signed as `gearcap.optimize` signs them, largest-magnitude entry positive). Where
A already lies inside the box it is the answer (the continuous optimum is the best over a larger set),
once its gradient is checked to vanish there; any other A is a start like the others, and the result is
never below it. (24: on 400 test designs, n = 3..6, limits cutting into the optimum, with A's signs
kept 8 random starts missed the best maximum found on 1 or 2, by up to 0.17 in log A.C., and 16 none;
with the signs free as well, 16 starts missed it on 1 to 4 designs depending on which starts draw signs
(by up to 0.19), 24 on none, 32 and 64 on 1 by 0.003.)

Sign choices (`_sign_variants`): the entries with a floor pressed against it, floor >= `_PRESSED` (1/2)
times the continuous optimum's magnitude, are tried with each sign (up to column flips; the others keep
A's sign: at the continuous optimum they are well clear of their floor); every choice where there are at
most `_SIGN_VARIANTS` (1024), else every choice of the 10 entries pressed hardest. Up to `_FULL_VARIANTS`
(64) choices run every start; of more, each runs its first `_SCREEN_STARTS` (8) starts and the 64 best
over those the others. Measured (session 43): n = 5 "upper" with floors on the couplings at 1.5 times
their median (64 choices), against this solver over every choice with every start, the earlier rule (A's
signs and 7 random choices) missed the best on 14 of 30 designs, by up to 0.26 in log A.C., and a local
search over single sign flips from its best on 4; on 200 mixed designs (n = 2-5, caps, floors on
couplings and reducers, one and 3 postures, max-min too) this rule equals the same search with every
floored entry's sign varied (no `_PRESSED` filter) on all 200, at 823 runs per design against 1 439
(the earlier rule: 17 lower, by up to 0.29, at 91 runs).
Screening, simulated on the reference's runs of 60 n = 5 designs with 64 choices: keeping the 16 or 32
best after 8 starts would have missed 1 to 2 of them, by up to 0.065; so it applies only above 64.

With K postures (Mm, JtWJ of shape (K, n, n)) it maximizes the weighted mean of log A.C.
(``objective="mean_log"``), or the smallest A.C. ("worst") or A.C./bound ("worst_ratio") over the
postures: those max-min objectives are not smooth, and are maximized along a log-barrier path,
t + mu sum_k log(log A.C._k - t) over (Y, t) for mu = 1e-2 .. 1e-10, each stage the same projected
Newton iteration from the last (within K 1e-10 of the max-min), from 24 starts by default: the
max-min within a box has more maxima (measured against SLSQP on the epigraph form, n = 3, K = 4,
diagonal, upper and cyclic: with 8 starts 2 of 72 designs missed, by up to 0.33 in log A.C.; with 24,
none of 120, nor of 240 on other seeds).

Both run in Rust (`_core.bounded_newton`, `rust/src/optimize/bounded.rs`): every start of every
design on its own, in parallel over rayon's threads (results depend neither on the batch nor on the
thread count); `bounded_designs` takes B designs, of any patterns, in one call.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import _core
from ._arrays import as_float_array
from ._core import GearcapError
from .capacity import log_acceleration_capacity, log_capacity_bound
from .postures import design_inputs, posture_weights

__all__ = ["BoundedResult", "bounded_design", "bounded_designs", "parse_limits", "parse_limit_pair", "limits_spec"]

_MAX_ITER = 200


@dataclass(frozen=True)
class BoundedResult:
    """The best design found within the ratio limits, against the continuous optimum it started from.

    ``log_score``: log A.C. (one posture) or the log of the posture objective (K postures); ``log_ac``
    a float or (K,). ``at_lower`` / ``at_upper``: (n, n) bool, the entries held at a limit.
    ``grad_norm``: the projected gradient's largest entry in the scaled variables (<= tol when
    ``converged``). ``runs``: runs made (over every start and sign choice; `_sign_variants`);
    ``iterations``: Newton iterations over all runs.
    """

    A: np.ndarray
    log_score: float
    log_ac: np.ndarray | float
    log_score_continuous: float
    at_lower: np.ndarray
    at_upper: np.ndarray
    converged: bool
    grad_norm: float
    iterations: int
    runs: int

    @property
    def loss(self) -> float:
        """How much of the continuous optimum's score the limits cost (0.01 = 1 %)."""
        return float(-np.expm1(self.log_score - self.log_score_continuous))


def parse_limits(v, n: int, name: str, default: float) -> np.ndarray:
    """Ratio limits as an (n, n) array: one number for every entry; ``{"diagonal": x, "off_diagonal": y}``
    (a missing key: ``default``); n numbers, one per row of A (joint); or an n x n matrix."""
    if v is None:
        return np.full((n, n), default)
    if isinstance(v, dict):
        unknown = set(v) - {"diagonal", "off_diagonal"}
        if unknown or not v:
            raise GearcapError(f"{name}: a table of limits takes the keys diagonal and off_diagonal; got "
                               f"{', '.join(map(str, v)) or 'none'}")
        d, o = (_limit(v.get(k, default), f"{name}.{k}") for k in ("diagonal", "off_diagonal"))
        return np.where(np.eye(n, dtype=bool), d, o)
    if isinstance(v, bool) or (not isinstance(v, str) and np.asarray(v).dtype == bool):
        raise GearcapError(f"{name}: expected gear-ratio limits (numbers >= 0, inf for none); got booleans")
    a = as_float_array(v, name, what="a number, n numbers (one per joint) or an (n, n) matrix of gear-ratio limits")
    if a.ndim == 0:
        return np.full((n, n), _limit(float(a), name))
    if a.shape == (n,):
        out = np.repeat(a[:, None], n, axis=1)
    elif a.shape == (n, n):
        out = a.copy()
    else:
        raise GearcapError(f"{name}: expected a number, {n} numbers (one per joint) or a ({n}, {n}) matrix; got shape {a.shape}")
    bad = np.argwhere(~(out >= 0) | np.isnan(out))
    if bad.size:
        i, j = (int(x) for x in bad[0])
        raise GearcapError(f"{name}: expected gear-ratio limits >= 0 (magnitudes; inf for none); entry ({i}, {j}) is {out[i, j]!r}")
    return out


def _limit(x, where: str) -> float:
    if isinstance(x, str) and x.strip().lower() in ("inf", "+inf", "infinity"):
        return math.inf  # how result files (JSON) store "no limit"
    if isinstance(x, bool) or not isinstance(x, (int, float, np.integer, np.floating)) or not x >= 0:
        raise GearcapError(f"{where}: expected a gear-ratio limit >= 0 (a magnitude; inf for none); got {x!r}")
    return float(x)


def parse_limit_pair(ratio_max, ratio_min, n: int, entries: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(hi, lo): both limits as (n, n) arrays (`parse_limits`; inf and 0 where not given), checked for
    ratio_min <= ratio_max on ``entries`` ((n, n) bool; every entry when None)."""
    hi = parse_limits(ratio_max, n, "ratio_max", math.inf)
    lo = parse_limits(ratio_min, n, "ratio_min", 0.0)
    bad = np.argwhere((lo > hi) if entries is None else (entries & (lo > hi)))
    if bad.size:
        i, j = (int(x) for x in bad[0])
        raise GearcapError(f"ratio_min: entry ({i}, {j}) is {lo[i, j]:g}, above its ratio_max {hi[i, j]:g}")
    return hi, lo


def limits_spec(lim: np.ndarray):
    """The most compact of `parse_limits`' forms that gives ``lim`` (for result files and configs; inf as "inf")."""
    n = lim.shape[0]
    f = lambda x: float(x) if math.isfinite(x) else "inf"  # noqa: E731  (TOML and JSON have no inf literal in common)
    off = lim[~np.eye(n, dtype=bool)]
    d = np.diag(lim)
    if np.all(lim == lim[0, 0]):
        return f(lim[0, 0])
    if np.all(d == d[0]) and (off.size == 0 or np.all(off == off[0])):
        return {"diagonal": f(d[0]), "off_diagonal": f(off[0])}
    if np.all(lim == lim[:, :1]):
        return [f(x) for x in lim[:, 0]]
    return [[f(x) for x in row] for row in lim]


def bounded_design(Mm, JtWJ, rotor_inertia, A, *, ratio_max=None, ratio_min=None, w_phi=None, objective="mean_log",
                   weights=None, starts: int | None = None, seed: int = 0, tol: float = 1e-9) -> BoundedResult:
    """The best structure matrix with A's pattern whose entries' magnitudes lie within the limits, with any
    signs (entries without a floor may pass through 0; those with one pressed against it are tried in
    each sign choice, `_sign_variants`).

    ``ratio_max`` / ``ratio_min``: a number, ``{"diagonal": x, "off_diagonal": y}``, n numbers (one per
    joint) or an (n, n) matrix (`parse_limits`); magnitudes, inf / 0 for none. ``A``: the continuous
    optimum (its zeros stay zero). Mm, JtWJ: (n, n), or (K, n, n) for one design over K postures with
    ``objective`` ("mean_log" with ``weights``, "worst", "worst_ratio") as in
    `gearcap.optimize_over_postures`. See the module docstring for the method.
    """
    a = as_float_array(A, "A", min_ndim=2, what="an (n, n) structure matrix")
    if a.ndim != 2 or a.shape[0] != a.shape[1] or not np.all(np.isfinite(a)):
        raise GearcapError(f"A: expected one (n, n) structure matrix of finite entries; got shape {a.shape}")
    n = a.shape[0]
    rot = as_float_array(rotor_inertia, "rotor_inertia", min_ndim=1, what="an (n,) array")
    if rot.shape != (n,) or not np.all(np.isfinite(rot) & (rot > 0)):
        raise GearcapError(f"rotor_inertia: expected {n} finite values > 0; got {rot.tolist()}")
    w = None if w_phi is None else as_float_array(w_phi, "w_phi", min_ndim=1, what="an (n,) array")[None]
    return bounded_designs(Mm, JtWJ, rot[None], a[None], ratio_max=ratio_max, ratio_min=ratio_min, w_phi=w,
                           objective=objective, weights=weights, starts=starts, seed=seed, tol=tol)[0]


def bounded_designs(Mm, JtWJ, rotor_inertia, A, *, ratio_max=None, ratio_min=None, w_phi=None, objective="mean_log",
                    weights=None, starts: int | None = None, seed: int = 0, tol: float = 1e-9) -> list[BoundedResult]:
    """`bounded_design` for B designs of one mechanism at once (``rotor_inertia`` (B, n), ``A`` (B, n, n),
    each with its own pattern, ``w_phi`` (B, n) or None): every start of every design runs in one batch.
    Each result is what `bounded_design` gives for that design, bit for bit."""
    a = as_float_array(A, "A", min_ndim=3, what="a (B, n, n) stack of structure matrices")
    B, n = a.shape[0], a.shape[-1]
    if a.ndim != 3 or a.shape[1] != n or not np.all(np.isfinite(a)):
        raise GearcapError(f"A: expected (B, n, n) structure matrices of finite entries; got shape {a.shape}")
    free = a != 0  # (B, n, n): each design's pattern
    mm, jj, multi = design_inputs(Mm, JtWJ, objective, weights, n, "A")
    maxmin = objective != "mean_log"
    if starts is None:  # the max-min within a box has more maxima than the mean (module docstring)
        starts = 24
    if ratio_max is None and ratio_min is None:
        raise GearcapError("ratio_max, ratio_min: give at least one limit (without limits use gearcap.optimize)")
    for v, nm in ((starts, "starts"), (seed, "seed")):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise GearcapError(f"{nm}: expected an integer >= 0; got {v!r}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0 < tol < 1):
        raise GearcapError(f"tol: expected a number in (0, 1); got {tol!r}")
    hi, lo = parse_limit_pair(ratio_max, ratio_min, n, free.any(axis=0))
    rot = as_float_array(rotor_inertia, "rotor_inertia", min_ndim=2, what="a (B, n) array")
    if rot.shape != (B, n) or not np.all(np.isfinite(rot) & (rot > 0)):
        raise GearcapError(f"rotor_inertia: expected ({B}, {n}) finite values > 0; got shape {rot.shape}")
    wp = None if w_phi is None else as_float_array(w_phi, "w_phi", min_ndim=2, what="a (B, n) array")
    K = max(mm.shape[0] if mm.ndim == 3 else 1, jj.shape[0] if jj.ndim == 3 else 1)

    # validates Mm, JtWJ, w_phi as the kernels do (errors name the argument), and gives the scores
    def log_ac_of(A_: np.ndarray) -> np.ndarray:
        if multi:
            return np.asarray(log_acceleration_capacity(mm, jj, rot[:, None], A_[:, None], None if wp is None else wp[:, None]), float)
        return np.asarray(log_acceleration_capacity(mm, jj, rot, A_, wp), float)

    wts = posture_weights(weights, K)
    wts = wts / wts.sum()

    log_bound = None
    if objective == "worst_ratio":
        log_bound = np.asarray(log_capacity_bound(mm, jj, rot[:, None], None if wp is None else wp[:, None]), float)

    def score(lac: np.ndarray) -> np.ndarray:
        if maxmin:
            return np.min(lac - (0.0 if log_bound is None else log_bound), axis=-1)
        return lac @ wts if multi else lac

    s_cont = score(log_ac_of(a))
    if not np.all(np.isfinite(s_cont)):
        b = int(np.flatnonzero(~np.isfinite(s_cont))[0])
        raise GearcapError(f"A{[b] if B > 1 else ''}: the continuous design has no finite A.C. (a singular A): pass an "
                           "optimum from gearcap.optimize")
    mmk = np.broadcast_to(mm, (K, n, n)) if multi else mm[None]
    s = np.sqrt(np.exp(np.mean(np.log(np.einsum("kii->ki", mmk)), axis=0)))  # one scaling for every posture
    C = mmk / s[None, :, None] / s[None, None, :]
    to_y = np.sqrt(rot)[:, None, :] / s[None, :, None]  # (B, n, n): y = a * to_y, entry by entry
    sign = np.where(a < 0, -1.0, 1.0)
    # each box in y: lower <= y <= upper (0 off the pattern). An entry that may be 0 (ratio_min 0) may take
    # either sign, [-max, max]: the limits are on magnitudes, and within them the best signs need not be the
    # continuous optimum's (scipy over the signed box found up to 0.37 more log A.C. on cyclic bands and
    # some upper patterns, n = 3-4, cap at the 60 % quantile of |A|). One with a floor has A's sign here;
    # its other sign is another box (`_sign_variants`).
    m_lo, m_hi = np.where(free, lo * to_y, 0.0), np.where(free, hi * to_y, 0.0)
    either = free & (lo == 0)
    L, U = _signed_box(sign, either, m_lo, m_hi)
    y0 = a * to_y
    inside = np.all((y0 >= L) & (y0 <= U), axis=(1, 2))
    Cb = np.ascontiguousarray(np.broadcast_to(C, (B,) + C.shape))
    pat = free.astype(float)
    stationary = np.zeros(B, bool)
    if inside.any() and not maxmin:
        # a stationary point inside the box: the continuous optimum is the answer (the best over a larger set)
        ii = np.flatnonzero(inside)
        # the plain gradient (an unbounded box: its projection is the gradient itself) vanishes at y0
        free_box = np.full((ii.size, n, n), np.inf)
        r0 = _core.bounded_newton(Cb[ii], list(wts), pat[ii], y0[ii, None], -free_box, free_box, tol=max(tol, 1e-7),
                                  max_iter=1)
        stationary[ii] = r0["converged"][:, 0] & (r0["iterations"][:, 0] == 0)
    todo = np.flatnonzero(~stationary)
    A_best = a.copy()
    conv = np.ones(B, bool)
    gnorm = np.zeros(B)
    iters = np.zeros(B, np.int64)
    runs = np.zeros(B, np.int64)
    if todo.size:
        offsets = None
        if maxmin:
            # per-design offsets o_k: log A.C._k (or log A.C._k / bound_k) = F_k(y) + o_k, constant in y
            lac0 = (log_ac_of(a)[todo] - (0.0 if log_bound is None else log_bound[todo])).reshape(todo.size, -1)
            Yg = y0[todo]
            YYt = (Yg @ np.swapaxes(Yg, -1, -2))[:, None]
            F0 = np.linalg.slogdet(Yg)[1][:, None] - np.linalg.slogdet(Cb[todo] + YYt)[1]
            offsets = np.zeros((B, lac0.shape[1]))
            offsets[todo] = lac0 - F0

        def solve(owner, sg, cols):
            """The starts ``cols`` of each (design ``owner[v]``, signs ``sg[v]``) box: y, f, converged,
            grad_norm, iterations, each (V, S, ...); `_CHUNK` boxes at a time (memory: a batch of designs
            with 1024 sign choices each)."""
            parts = [solve_part(owner[i:i + _CHUNK], sg[i:i + _CHUNK], cols) for i in range(0, owner.size, _CHUNK)]
            return [np.concatenate([p[k] for p in parts]) for k in range(5)]

        def solve_part(owner, sg, cols):
            flipped = sg != sign[owner]
            Lv, Uv = _signed_box(sg, either[owner], m_lo[owner], m_hi[owner])
            Y0 = _start_points(np.where(flipped, -y0[owner], y0[owner]), Lv, Uv, m_lo[owner], m_hi[owner], sg,
                               free[owner], either[owner], starts, seed)[:, cols]
            off = None if offsets is None else np.ascontiguousarray(offsets[owner])
            out = _core.bounded_newton(Cb[owner], list(wts), pat[owner], np.ascontiguousarray(Y0), Lv, Uv, off, tol=tol,
                                       max_iter=_MAX_ITER)
            return [out[k] for k in ("y", "f", "converged", "grad_norm", "iterations")]

        # each design once per sign variant of its entries with a floor (`_sign_variants`), every variant
        # its own box and the same starts with its signs. Where a design has more than `_FULL_VARIANTS`,
        # every variant runs its first `_SCREEN_STARTS` starts and the `_FULL_VARIANTS` best variants the
        # others (a variant's best run over its first starts ranks the variants well, module docstring)
        variants = _design_variants(a, lo, todo)
        counts = np.array([len(v) for v in variants])
        owner = np.repeat(todo, counts)
        sg = np.concatenate(variants)
        total = starts + 2
        screen = np.repeat(_screened(counts, total), counts)
        best = _Best(B, n, conv, gnorm, iters, runs)
        if not screen.all():
            best.take(owner[~screen], solve(owner[~screen], sg[~screen], slice(None)))
        if screen.any():
            rows = np.flatnonzero(screen)
            first = solve(owner[rows], sg[rows], slice(0, _SCREEN_STARTS))
            best.take(owner[rows], first)
            top = np.max(first[1], axis=1)  # each variant's best over its first starts
            pos = np.split(np.arange(rows.size), np.flatnonzero(np.diff(owner[rows])) + 1)  # per design
            keep = np.sort(np.concatenate([p[np.argsort(-top[p], kind="stable")[:_FULL_VARIANTS]] for p in pos]))
            keep = rows[keep]
            best.take(owner[keep], solve(owner[keep], sg[keep], slice(_SCREEN_STARTS, None)))
        best_f, best_y = best.f, best.y
        for b in todo:
            if not math.isfinite(best_f[b]):
                raise GearcapError(f"ratio_max, ratio_min: no start within the limits gives an invertible A (A.C. > 0)"
                                   f"{f' for design {b}' if B > 1 else ''}; widen the limits")
            A_best[b] = _canonical_columns(np.where(free[b], best_y[b] / to_y[b], 0.0))
    lac = log_ac_of(A_best)
    sc = score(lac)
    # never below a given design that already lies within the limits (the barrier path ends within K mu of it)
    keep = inside & ~stationary & (s_cont >= sc)
    if keep.any():
        A_best[keep] = a[keep]
        lac = log_ac_of(A_best)
        sc = score(lac)
    results = []
    for b in range(B):
        at_lo = np.zeros((n, n), bool)
        at_hi = np.zeros((n, n), bool)
        if not stationary[b]:
            mag = np.abs(A_best[b])
            at_lo = free[b] & (lo > 0) & (mag <= lo * (1 + 1e-12))
            at_hi = free[b] & np.isfinite(hi) & (mag >= hi * (1 - 1e-12))
        results.append(BoundedResult(A=A_best[b].copy(), log_score=float(sc[b]),
                                     log_ac=lac[b].copy() if multi else float(lac[b]), log_score_continuous=float(s_cont[b]),
                                     at_lower=at_lo, at_upper=at_hi, converged=bool(conv[b]), grad_norm=float(gnorm[b]),
                                     iterations=int(iters[b]), runs=int(runs[b])))
    return results


class _Best:
    """Each design's best run so far, over batches of runs taken in order (`_best_run`: an earlier run
    wins ties), with its converged flag and grad_norm, and the runs and iterations counted; ``conv``,
    ``gnorm``, ``iters``, ``runs``: the (B,) arrays it writes to."""

    def __init__(self, B: int, n: int, conv, gnorm, iters, runs):
        self.f = np.full(B, -np.inf)
        self.y = np.zeros((B, n, n))
        self.seen = np.zeros(B, bool)
        self.conv, self.gnorm, self.iters, self.runs = conv, gnorm, iters, runs

    def take(self, owner: np.ndarray, res) -> None:
        """``res``: y, f, converged, grad_norm, iterations of runs (V, S, ...), variant v of design owner[v]."""
        ys, fs, cs, pgs, its = res
        for rows in np.split(np.arange(owner.size), np.flatnonzero(np.diff(owner)) + 1):
            if rows.size == 0:
                continue
            b, S = owner[rows[0]], fs.shape[1]
            f, c = fs[rows].ravel(), cs[rows].ravel()
            if self.seen[b]:  # the incumbent first: a new run must beat it
                f, c = np.concatenate([[self.f[b]], f]), np.concatenate([[self.conv[b]], c])
            k = _best_run(f, c) - int(self.seen[b])
            self.iters[b] += its[rows].sum()
            self.runs[b] += fs[rows].size
            if k >= 0:
                v, r = rows[k // S], k % S
                self.f[b], self.y[b], self.conv[b], self.gnorm[b] = fs[v, r], ys[v, r], cs[v, r], pgs[v, r]
            self.seen[b] = True


def _best_run(f: np.ndarray, conv: np.ndarray) -> int:
    """The best of the runs, in start order: a higher F wins, except that a converged run wins over one that
    is not within rounding of it (1e-10 relative; as among the Rust solver's runs)."""
    best = 0
    for k in range(1, f.size):
        fb = f[best]
        if math.isfinite(fb) and math.isfinite(f[k]) and abs(f[k] - fb) <= 1e-10 * (1 + abs(fb)):
            if conv[k] and not conv[best]:
                best = k
        elif f[k] > fb:
            best = k
    return best


def _signed_box(sign, either, m_lo, m_hi):
    """(lower, upper) in y: [-max, max] where an entry may take either sign, else the magnitudes' interval
    on the side of ``sign``."""
    return (np.where(either, -m_hi, np.where(sign > 0, m_lo, -m_hi)),
            np.where(either, m_hi, np.where(sign > 0, m_hi, -m_lo)))


#: at most this many sign variants of a design's entries with a floor (all of them where there are no more)
_SIGN_VARIANTS = 1024
#: up to this many sign variants run every start; of more, each runs its first `_SCREEN_STARTS` starts,
#: and this many of them, the best over those, the others
_FULL_VARIANTS = 64
_SCREEN_STARTS = 8
#: an entry's sign is varied where its floor is at least this fraction of the continuous optimum's magnitude
_PRESSED = 0.5
#: sign-choice boxes solved per call of the kernel
_CHUNK = 2048


def _press(A: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """How hard each entry's floor presses on it: floor / the continuous optimum's magnitude (0 off the pattern)."""
    return lo / np.where(A != 0, np.abs(A), 1.0)


def _sign_variants(sign: np.ndarray, floored: np.ndarray, press: np.ndarray) -> np.ndarray:
    """(V, n, n) sign matrices: A's signs first, then those with some entries with a floor flipped. Such an
    entry cannot pass through 0 on its way to the other sign (its magnitude is at least the floor), so
    each sign choice is its own box, and a floor above the optimum's magnitude can make another choice
    the better one. ``press``: floor / the continuous optimum's magnitude; the entries with press >=
    `_PRESSED` are varied; all 2^m choices where 2^m <= `_SIGN_VARIANTS`, else those of the
    log2(`_SIGN_VARIANTS`) entries pressed hardest (the first in row-major order on ties), the others
    keeping A's signs (module docstring: measured)."""
    varied = floored & (press >= _PRESSED)
    # flipping a whole column changes nothing: where every entry of a column with a floor is varied, its
    # first keeps its sign; else those that are not varied hold the column's sign
    anchor = varied & (np.cumsum(varied, axis=0) == 1) & np.all(varied == floored, axis=0)[None, :]
    idx = np.flatnonzero((varied & ~anchor).ravel())
    if idx.size == 0:
        return sign[None].copy()
    most = int(math.log2(_SIGN_VARIANTS))
    if idx.size > most:
        idx = np.sort(idx[np.argsort(-press.ravel()[idx], kind="stable")[:most]])
    m = idx.size
    bits = (np.arange(2 ** m)[:, None] >> np.arange(m)[None]) & 1 == 1
    out = np.repeat(sign.reshape(1, -1), bits.shape[0], axis=0)
    out[:, idx] = np.where(bits, -out[:, idx], out[:, idx])
    return out.reshape(-1, *sign.shape)


def planned_runs(A: np.ndarray, lo: np.ndarray, starts: int = 24) -> np.ndarray:
    """(B,) the runs `bounded_designs` makes for each design of ``A`` (B, n, n) with the floors ``lo`` ((n, n),
    as `parse_limits` gives them) and ``starts``, where its continuous optimum does not already solve the
    box: ``starts`` + 2 per sign choice (`_sign_variants`), or, of more than `_FULL_VARIANTS` choices,
    `_SCREEN_STARTS` each and the rest for `_FULL_VARIANTS` of them. For callers that size their batches."""
    a = np.asarray(A, float)
    counts = np.array([len(v) for v in _design_variants(a, lo, range(a.shape[0]))])
    total = starts + 2
    return np.where(_screened(counts, total), counts * _SCREEN_STARTS + _FULL_VARIANTS * (total - _SCREEN_STARTS),
                    counts * total)


def _design_variants(a: np.ndarray, lo: np.ndarray, designs) -> list[np.ndarray]:
    """The sign variants (`_sign_variants`) of each of ``designs`` (indices into ``a``, (B, n, n)) with the
    floors ``lo``."""
    sign, floored, press = np.where(a < 0, -1.0, 1.0), (a != 0) & (lo > 0), _press(a, lo)
    return [_sign_variants(sign[b], floored[b], press[b]) for b in designs]


def _screened(counts: np.ndarray, total: int) -> np.ndarray:
    """Where a design's ``counts`` sign variants are screened (each its first `_SCREEN_STARTS` of ``total``
    starts, the `_FULL_VARIANTS` best the others) rather than all run with every start."""
    return (counts > _FULL_VARIANTS) & (total > _SCREEN_STARTS)


def _canonical_columns(A: np.ndarray) -> np.ndarray:
    """A with each column's sign flipped where its largest-magnitude entry is negative (as `gearcap.optimize`
    reports A): A.C. does not change, and the limits are on magnitudes, so the design stays within them."""
    n = A.shape[0]
    big = A[np.argmax(np.abs(A), axis=0), np.arange(n)]
    return A * np.where(big < 0, -1.0, 1.0)[None, :]


def _start_points(y0, L, U, m_lo, m_hi, sign, free, either, starts: int, seed: int) -> np.ndarray:
    """(B, starts + 2, n, n) starts: A clipped into the box; every entry at the (geometric) middle of its
    magnitudes' interval with A's sign; random log-uniform magnitudes, where every second start also
    switches off (sets to 0) each entry that may be 0 (ratio_min 0) with probability 1/2 (a maximum with an
    entry at 0 is a sparser gearing, whose basin log-uniform points never reach), and every other pair of
    random starts gives each entry that may take either sign (``either``) a random sign. ``L``, ``U``: the box in y;
    ``m_lo``, ``m_hi``: the magnitudes' limits in y. The random draws depend only on ``seed`` and n (the
    same for every design), so a design's starts do not depend on the batch it comes in."""
    # an open end: at most a factor e^3 beyond the other end (or beyond A's own entry)
    top = np.where(np.isfinite(m_hi), m_hi, np.maximum(m_lo, np.abs(y0)) * math.e ** 3)
    bottom = np.where(m_lo > 0, m_lo, np.minimum(top, np.abs(y0)) * math.e ** -3)
    n = y0.shape[-1]
    rng = np.random.default_rng(seed)
    u = rng.random((starts, n, n))
    off = (rng.random((starts, n, n)) < 0.5) & (np.arange(starts) % 2 == 1)[:, None, None]
    # half the random starts (k mod 4 in 2, 3: with and without entries off) draw random signs, the other
    # half keep A's: with every start's signs random, one of the 400 test designs lost the best maximum
    flip = np.where((rng.random((starts, n, n)) < 0.5) & (np.arange(starts) % 4 >= 2)[:, None, None], -1.0, 1.0)
    sgn = np.where(either[:, None], flip[None] * sign[:, None], sign[:, None])  # (B, starts, n, n)
    open_ = free & (bottom > 0)  # an entry limited to exactly 0 stays there
    lb, lt = np.log(np.where(open_, bottom, 1.0)), np.log(np.where(open_, top, 1.0))
    rand = np.where(open_[:, None], sgn * np.exp(lb[:, None] + u[None] * (lt - lb)[:, None]), 0.0)
    rand = np.where(off[None] & (m_lo == 0)[:, None], 0.0, rand)
    middle = np.where(free, sign * np.sqrt(bottom * top), 0.0)
    return np.concatenate([np.clip(y0, L, U)[:, None], middle[:, None], rand], axis=1)
