"""Gear ratios within limits: the best structure matrix whose entries' magnitudes lie in [ratio_min, ratio_max].

The unconstrained optimum can ask for ratios nobody builds: a wrist motor with a tiny rotor inertia
may want 400:1, and a motor's top speed caps the ratio at (motor speed) / (joint speed needed).
`bounded_design` takes the continuous optimum A (e.g. ``gearcap.optimize(...).A``) and maximizes
log A.C. over the free entries of A's pattern, each with A's sign and a magnitude within its limits
(a box), by a projected Newton method (Bertsekas 1982) in the solver's well-scaled variables
Y = diag(s)^-1 A diag(I)^1/2, s_i = sqrt(M_m,ii) (docs/solver.md): the entries at a limit whose
gradient pushes outwards are held there, the others take a Newton step with the Hessian of
docs/solver.md ("Derivatives"), its eigenvalues made negative where they are not, and an Armijo
search along the projected path. It stops when the projected gradient is below ``tol``: a
Karush-Kuhn-Tucker point of the box problem.

The problem is not concave, so it runs from several starts and keeps the best: A clipped into the
box, every entry at the geometric middle of its interval, and ``starts`` log-uniform random points
in the box (16 by default; every second one with entries that may be 0 switched off at random;
seeded: the result is deterministic). Where A already lies inside the box it is the answer (the
continuous optimum is the best over a larger set), once its gradient is checked to vanish there;
any other A is a start like the others, and the result is never below it. (16, not 8: on 400 test
designs, n = 3..6, limits cutting into the optimum, 8 random starts missed the best maximum found
on 1 or 2 depending on the draws, by up to 0.17 in log A.C.; 16 and more missed none.)

With K postures (Mm, JtWJ of shape (K, n, n)) it maximizes the weighted mean of log A.C.
(``objective="mean_log"``), or the smallest A.C. ("worst") or A.C./bound ("worst_ratio") over the
postures: those max-min objectives are not smooth, and are maximized along a log-barrier path,
t + mu sum_k log(log A.C._k - t) over (Y, t) for mu = 1e-2 .. 1e-10, each stage the same projected
Newton iteration from the last (within K 1e-10 of the max-min), from 24 starts by default: the
max-min within a box has more maxima (measured against SLSQP on the epigraph form, n = 3, K = 4,
diagonal, upper and cyclic: with 8 starts 2 of 72 designs missed, by up to 0.33 in log A.C.; with 24,
none of 120, nor of 240 on other seeds).

The mean runs in Rust (`_core.bounded_newton`, `rust/src/optimize/bounded.rs`: every start of every
design on its own, in parallel; about a millisecond per design at n <= 6), the max-min in numpy
(`_projected_newton`, every start of every design of one pattern side by side in stacked LAPACK
calls; a few hundred milliseconds per design). `bounded_designs` takes B designs, of any patterns.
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

__all__ = ["BoundedResult", "bounded_design", "bounded_designs", "parse_limits", "limits_spec"]

_MAX_ITER = 200
_ARMIJO = 1e-4


@dataclass(frozen=True)
class BoundedResult:
    """The best design found within the ratio limits, against the continuous optimum it started from.

    ``log_score``: log A.C. (one posture) or the log of the posture objective (K postures); ``log_ac``
    a float or (K,). ``at_lower`` / ``at_upper``: (n, n) bool, the entries held at a limit.
    ``grad_norm``: the projected gradient's largest entry in the scaled variables (<= tol when
    ``converged``). ``runs``: starts run; ``iterations``: Newton iterations over all runs.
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
    """The best structure matrix with A's pattern and signs whose entries' magnitudes lie within the limits.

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
    if starts is None:  # the max-min within a box has more maxima than the mean (see _maxmin)
        starts = 24 if maxmin else 16
    if ratio_max is None and ratio_min is None:
        raise GearcapError("ratio_max, ratio_min: give at least one limit (without limits use gearcap.optimize)")
    for v, nm in ((starts, "starts"), (seed, "seed")):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise GearcapError(f"{nm}: expected an integer >= 0; got {v!r}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0 < tol < 1):
        raise GearcapError(f"tol: expected a number in (0, 1); got {tol!r}")
    hi = parse_limits(ratio_max, n, "ratio_max", math.inf)
    lo = parse_limits(ratio_min, n, "ratio_min", 0.0)
    bad = np.argwhere(free.any(axis=0) & (lo > hi))
    if bad.size:
        i, j = (int(x) for x in bad[0])
        raise GearcapError(f"ratio_min: entry ({i}, {j}) is {lo[i, j]:g}, above its ratio_max {hi[i, j]:g}")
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
    # each box in y, oriented by A's signs: lower <= y <= upper (0 off the pattern)
    m_lo, m_hi = np.where(free, lo * to_y, 0.0), np.where(free, hi * to_y, 0.0)
    L = np.where(sign > 0, m_lo, -m_hi)
    U = np.where(sign > 0, m_hi, -m_lo)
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
        r0 = _core.bounded_newton(Cb[ii], list(wts), pat[ii], y0[ii, None], -free_box, free_box, max(tol, 1e-7), 1)
        stationary[ii] = r0["converged"][:, 0] & (r0["iterations"][:, 0] == 0)
    todo = np.flatnonzero(~stationary)
    R = starts + 2
    A_best = a.copy()
    conv = np.ones(B, bool)
    gnorm = np.zeros(B)
    iters = np.zeros(B, np.int64)
    if todo.size:
        Y0 = _start_points(y0[todo], L[todo], U[todo], sign[todo], free[todo], starts, seed)
        if maxmin:
            lac0 = (log_ac_of(a)[todo] - (0.0 if log_bound is None else log_bound[todo])).reshape(todo.size, -1)
            ys, fs, convs, pgs, its = _maxmin_by_pattern(Cb[todo], lac0, free[todo], y0[todo], Y0, L[todo], U[todo], tol)
        else:
            out = _core.bounded_newton(Cb[todo], list(wts), pat[todo], Y0, L[todo], U[todo], tol, _MAX_ITER)
            ys, fs, convs, pgs, its = (out[k] for k in ("y", "f", "converged", "grad_norm", "iterations"))
        for q, b in enumerate(todo):
            k = _best_run(fs[q], convs[q])
            if not math.isfinite(fs[q, k]):
                raise GearcapError(f"ratio_max, ratio_min: no start within the limits gives an invertible A (A.C. > 0)"
                                   f"{f' for design {b}' if B > 1 else ''}; widen the limits")
            A_best[b] = np.where(free[b], ys[q, k] / to_y[b], 0.0)
            conv[b], gnorm[b], iters[b] = convs[q, k], pgs[q, k], its[q].sum()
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
                                     iterations=int(iters[b]), runs=0 if stationary[b] else R))
    return results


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


def _start_points(y0, L, U, sign, free, starts: int, seed: int) -> np.ndarray:
    """(B, starts + 2, n, n) starts: A clipped into the box; every entry at the (geometric) middle of its
    interval; random log-uniform points, where every second one also switches off (sets to 0) each entry
    that may be 0 (ratio_min 0) with probability 1/2: a maximum with an entry at 0 is a sparser gearing,
    whose basin log-uniform points never reach. The random draws depend only on ``seed`` and n (the same
    for every design), so a design's starts do not depend on the batch it comes in."""
    mag_lo = np.where(sign > 0, L, -U)
    mag_hi = np.where(sign > 0, U, -L)
    # an open end: at most a factor e^3 beyond the other end (or beyond A's own entry)
    top = np.where(np.isfinite(mag_hi), mag_hi, np.maximum(mag_lo, np.abs(y0)) * math.e ** 3)
    bottom = np.where(mag_lo > 0, mag_lo, np.minimum(top, np.abs(y0)) * math.e ** -3)
    n = y0.shape[-1]
    rng = np.random.default_rng(seed)
    u = rng.random((starts, n, n))
    off = (rng.random((starts, n, n)) < 0.5) & (np.arange(starts) % 2 == 1)[:, None, None]
    open_ = free & (bottom > 0)  # an entry limited to exactly 0 stays there
    lb, lt = np.log(np.where(open_, bottom, 1.0)), np.log(np.where(open_, top, 1.0))
    rand = np.where(open_[:, None], sign[:, None] * np.exp(lb[:, None] + u[None] * (lt - lb)[:, None]), 0.0)
    rand = np.where(off[None] & (mag_lo == 0)[:, None], 0.0, rand)
    middle = np.where(free, sign * np.sqrt(bottom * top), 0.0)
    return np.concatenate([np.clip(y0, L, U)[:, None], middle[:, None], rand], axis=1)


def _maxmin_by_pattern(C, lac0, free, y0, Y0, L, U, tol: float):
    """`_maxmin` for designs of several patterns (one numpy batch per pattern): C (T, K, n, n); lac0 (T, K)
    the given designs' per-posture log A.C. (over the bound for "worst_ratio") at y0 (T, n, n); starts
    Y0 (T, R, n, n); boxes L, U (T, n, n). Returns y (T, R, n, n) and f, converged, projected gradient,
    iterations (T, R)."""
    T, R, n = Y0.shape[0], Y0.shape[1], Y0.shape[-1]
    ys = np.zeros_like(Y0)
    fs, pgs = np.empty((T, R)), np.empty((T, R))
    convs, its = np.empty((T, R), bool), np.empty((T, R), np.int64)
    keys, group = np.unique(free.reshape(T, -1), axis=0, return_inverse=True)
    for g in range(keys.shape[0]):
        idx = np.flatnonzero(group.reshape(-1) == g)
        rows, cols = np.nonzero(keys[g].reshape(n, n))
        post = _Postures(rows, cols, n)
        # per-run offsets o_k: log A.C._k (or log A.C._k / bound_k) = F_k(y) + o_k, constant in y
        o = lac0[idx] - post.values(y0[idx][:, rows, cols], C[idx])
        owner = np.repeat(np.arange(idx.size), R)
        y, f, cv, pg, it = _maxmin(post, C[idx][owner], o[owner], Y0[idx][:, :, rows, cols].reshape(-1, rows.size),
                                   L[idx][:, rows, cols][owner], U[idx][:, rows, cols][owner], tol)
        blk = np.zeros((idx.size * R, n, n))
        blk[:, rows, cols] = y
        ys[idx] = blk.reshape(idx.size, R, n, n)
        fs[idx], convs[idx], pgs[idx], its[idx] = (v.reshape(idx.size, R) for v in (f, cv, pg, it))
    return ys, fs, convs, pgs, its


class _Postures:
    """F_k(y) = log|det Y| - log det(C_k + Y Y^T) at each posture k, on the free entries (rows, cols) of
    one pattern, for N points at once (each with its own C (K, n, n)); values, gradients and Hessians
    (docs/solver.md, "Derivatives") from numpy's stacked LAPACK calls."""

    def __init__(self, rows, cols, n):
        self.rows, self.cols, self.n = rows, cols, n
        r, c = rows, cols
        # index grids of the Hessian's terms (entry (a, b): free entries a = (i, j), b = (k, l))
        self._cr, self._rr, self._cc, self._rc = (c[:, None], r[None, :]), (r[:, None], r[None, :]), \
            (c[:, None], c[None, :]), (r[:, None], c[None, :])
        self._eq = (c[:, None] == c[None, :]).astype(float)

    def _Y(self, y):
        Y = np.zeros((y.shape[0], self.n, self.n))
        Y[:, self.rows, self.cols] = y
        return Y

    def values(self, y, C):
        """(N, K) F_k (-inf where Y is singular)."""
        Y = self._Y(y)
        sd, ld = np.linalg.slogdet(Y)
        sm, lm = np.linalg.slogdet(C + (Y @ np.swapaxes(Y, -1, -2))[:, None])
        ok = (sd != 0) & np.isfinite(ld) & np.all(sm > 0, axis=1)
        with np.errstate(invalid="ignore"):
            return np.where(ok[:, None], ld[:, None] - lm, -np.inf)

    def derivatives(self, y, C):
        """(N, K, m) gradients and (N, K, m, m) Hessians of F_k."""
        Y = self._Y(y)
        Z = np.linalg.inv(Y)
        zcr = Z[(slice(None),) + self._cr]
        Yt = np.swapaxes(Y, -1, -2)
        P = np.linalg.inv(C + (Y @ Yt)[:, None])  # (N, K, n, n)
        P = 0.5 * (P + np.swapaxes(P, -1, -2))
        R = P @ Y[:, None]
        S = Yt[:, None] @ R
        g = Z[:, self.cols, self.rows][:, None] - 2 * R[:, :, self.rows, self.cols]
        sl2 = (slice(None), slice(None))
        Rrc = R[sl2 + self._rc]
        terms = P[sl2 + self._rr] * (self._eq - np.swapaxes(S[sl2 + self._cc], -1, -2)) - Rrc * np.swapaxes(Rrc, -1, -2)
        H = -(zcr * np.swapaxes(zcr, -1, -2))[:, None] - 2 * terms  # -Z_jk Z_li - 2 (...)
        return g, 0.5 * (H + np.swapaxes(H, -1, -2))


class _MaxMinBarrier:
    """The log-barrier form of max_y min_k (F_k(y) + o_k): over z = (y, t),
    Phi = t + mu sum_k log(F_k(y) + o_k - t); its maximizer tends to the max-min optimum as mu -> 0
    (within K mu in the objective). ``o`` (N, K): each run's per-posture offsets."""

    def __init__(self, post: _Postures, C, o):
        self.post, self.C, self.o = post, C, o
        self.mu = 1.0

    def values(self, z, idx):
        F = self.post.values(z[:, :-1], self.C[idx]) + self.o[idx]
        gap = F - z[:, -1:]
        ok = np.all(gap > 0, axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(ok, z[:, -1] + self.mu * np.sum(np.log(np.where(gap > 0, gap, 1.0)), axis=1), -np.inf)

    def derivatives(self, z, idx):
        y, t = z[:, :-1], z[:, -1]
        C = self.C[idx]
        F = self.post.values(y, C) + self.o[idx]
        g, H = self.post.derivatives(y, C)
        inv = 1.0 / (F - t[:, None])  # (N, K), positive on the feasible side
        mu = self.mu
        N, m = y.shape
        G = np.empty((N, m + 1))
        G[:, :m] = mu * np.einsum("nk,nkm->nm", inv, g)
        G[:, m] = 1.0 - mu * inv.sum(axis=1)
        HH = np.empty((N, m + 1, m + 1))
        HH[:, :m, :m] = mu * (np.einsum("nk,nkab->nab", inv, H) - np.einsum("nk,nka,nkb->nab", inv ** 2, g, g))
        HH[:, :m, m] = HH[:, m, :m] = mu * np.einsum("nk,nkm->nm", inv ** 2, g)
        HH[:, m, m] = -mu * (inv ** 2).sum(axis=1)
        return G, HH


def _maxmin(post: _Postures, C, o, y0, L, U, tol: float):
    """max_y min_k (F_k(y) + o_k) within the boxes, by the barrier path mu = 1e-2, 1e-3, .., 1e-10, each
    stage a projected Newton run from the last: y, min_k (F_k + o_k), converged, projected gradient, iterations."""
    N, m = y0.shape
    obj = _MaxMinBarrier(post, C, o)
    F0 = post.values(y0, C) + o
    z = np.concatenate([y0, (np.min(F0, axis=1) - 1.0)[:, None]], axis=1)
    Lz = np.concatenate([L, np.full((N, 1), -np.inf)], axis=1)
    Uz = np.concatenate([U, np.full((N, 1), np.inf)], axis=1)
    its = np.zeros(N, np.int64)
    ok = np.all(np.isfinite(F0), axis=1)
    conv = np.zeros(N, bool)
    pg = np.full(N, np.inf)
    # from 1e-2: a first stage at 1e-1 smooths the max-min so much that runs leave their starts' basins (on
    # 120 test designs with 24 starts: 1 maximum missed against SLSQP from 1e-1, none from 1e-2); down to
    # 1e-10: within K 1e-10 of the max-min
    for mu in 10.0 ** -np.arange(2, 11):
        obj.mu = mu
        zi, _, conv_i, pg_i, it_i = _projected_newton(obj, z[ok], Lz[ok], Uz[ok], tol, np.flatnonzero(ok))
        z[ok], its[ok] = zi, its[ok] + it_i
        conv[ok], pg[ok] = conv_i, pg_i
    y, t = z[:, :-1], z[:, -1]
    F = post.values(y, C) + o
    f = np.where(ok, np.min(F, axis=1), -np.inf)
    # Converged: judged on the max-min's own optimality condition, not the last barrier stage's gradient
    # (at mu = 1e-10 that is rounding: s_k = F_k - t carries F's absolute error). The barrier's
    # multipliers lambda_k = mu / s_k, normalised to sum 1, weight the postures' gradients; at a max-min
    # optimum their weighted gradient is stationary within the box. Tolerance 1e-5 (scaled variables):
    # on 120 test designs that matched SLSQP's max-min to 1e-8 in log, the residual was at most 1.7e-6
    # (median 2e-8); a residual r costs about r^2 / curvature in log A.C.
    if ok.any():
        g, _ = post.derivatives(y[ok], C[ok])
        lam = 1.0 / np.maximum(F[ok] - t[ok, None], 1e-300)
        lam /= lam.sum(axis=1, keepdims=True)
        gl = np.einsum("nk,nkm->nm", lam, g)
        yk = y[ok]
        pg[ok] = np.max(np.abs(np.clip(yk + gl, L[ok], U[ok]) - yk), axis=1) if yk.shape[1] else 0.0
        conv[ok] = pg[ok] <= max(tol, 1e-5)
    return y, f, conv, pg, its


def _projected_newton(obj, z0, L, U, tol: float, runs=None):
    """Projected Newton (Bertsekas 1982) maximizing ``obj`` from each row of z0 within the boxes L, U, all
    runs in lockstep (``runs``: the rows' indices in obj's per-run data, default 0..N-1). Returns z, the
    objective, converged, projected-gradient norm and iterations, per run."""
    z = z0.copy()
    N = z.shape[0]
    runs = np.arange(N) if runs is None else np.asarray(runs)
    f = obj.values(z, runs)
    active = np.isfinite(f)
    conv = np.zeros(N, bool)
    pg = np.full(N, np.inf)
    its = np.zeros(N, np.int64)

    def projected(zz, g, Li, Ui):
        return np.max(np.abs(np.clip(zz + g, Li, Ui) - zz), axis=1) if zz.shape[1] else np.zeros(zz.shape[0])

    for _ in range(_MAX_ITER):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        zi, fi, Li, Ui = z[idx], f[idx], L[idx], U[idx]
        g, H = obj.derivatives(zi, runs[idx])
        pgi = projected(zi, g, Li, Ui)
        pg[idx] = pgi
        done = pgi <= tol
        conv[idx[done]] = True
        active[idx[done]] = False
        go = ~done
        if not go.any():
            break
        idx, zi, fi, Li, Ui, g, H, pgi = idx[go], zi[go], fi[go], Li[go], Ui[go], g[go], H[go], pgi[go]
        eps = np.minimum(1e-3, pgi)[:, None]
        with np.errstate(invalid="ignore"):
            width = np.minimum(1.0, Ui - Li)
        # held: at a limit (within eps) with the gradient pointing out of the box
        held = ((zi <= Li + eps * width) & (g < 0)) | ((zi >= Ui - eps * width) & (g > 0))
        free = ~held
        # Newton on the free entries: -H with the held rows and columns replaced by the identity (its
        # eigenvalues made positive: the modified Hessian), the held entries moved along the gradient
        Hm = -H * (free[:, :, None] & free[:, None, :])
        m = Hm.shape[1]
        Hm[:, np.arange(m), np.arange(m)] += held
        ev, V = np.linalg.eigh(Hm)
        ev = np.maximum(np.abs(ev), 1e-8 * np.maximum(1.0, np.max(np.abs(ev), axis=1, keepdims=True)))
        gf = np.where(free, g, 0.0)
        d = (V @ (((np.swapaxes(V, -1, -2) @ gf[:, :, None])[:, :, 0] / ev)[:, :, None]))[:, :, 0]
        d = np.where(held, g, d)
        # Armijo along the projection arc (Bertsekas), every run its own step
        t = np.ones(idx.size)
        acc = np.zeros(idx.size, bool)
        zt = zi.copy()
        ft = np.full(idx.size, -np.inf)
        slope = np.sum(np.where(free, g * d, 0.0), axis=1)
        for _ in range(60):
            todo = np.flatnonzero(~acc)
            if todo.size == 0:
                break
            zt[todo] = np.clip(zi[todo] + t[todo, None] * d[todo], Li[todo], Ui[todo])
            ft[todo] = obj.values(zt[todo], runs[idx[todo]])
            gain = t[todo] * slope[todo] + np.sum(np.where(held[todo], g[todo] * (zt[todo] - zi[todo]), 0.0), axis=1)
            ok = (ft[todo] >= fi[todo] + _ARMIJO * gain) & (ft[todo] > -np.inf)
            acc[todo[ok]] = True
            t[todo[~ok]] *= 0.5
        its[idx] += 1
        tiny = np.max(np.abs(zt - zi), axis=1) <= 1e-15 * (1 + np.max(np.abs(zi), axis=1)) if zi.shape[1] else np.ones(idx.size, bool)
        z[idx[acc]], f[idx[acc]] = zt[acc], ft[acc]
        stall = ~acc | tiny
        if stall.any():
            # no measurable step: converged if the projected gradient is at rounding level
            sidx = idx[stall]
            g2, _ = obj.derivatives(z[sidx], runs[sidx])
            pg[sidx] = projected(z[sidx], g2, L[sidx], U[sidx])
            conv[sidx] = pg[sidx] <= max(tol, 1e-7)
            active[sidx] = False
    return z, f, conv, pg, its
