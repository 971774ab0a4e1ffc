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
in the box (seeded: the result is deterministic). Where A already lies inside the box it is the
answer (the continuous optimum is the best over a larger set), once its gradient is checked to
vanish there; any other A is a start like the others. With K postures (Mm, JtWJ of shape
(K, n, n)) it maximizes the weighted mean of log A.C. (``objective="mean_log"``); the max-min
objectives are not smooth and are not supported here.

This is a per-design solver in numpy (n <= 8, a few milliseconds), for the design one builds; the
batched Rust solver has no limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._arrays import as_float_array
from ._core import GearcapError
from .capacity import log_acceleration_capacity

__all__ = ["BoundedResult", "bounded_design", "parse_limits", "limits_spec"]

_MAX_ITER = 200
_ARMIJO = 1e-4


@dataclass(frozen=True)
class BoundedResult:
    """The best design found within the ratio limits, against the continuous optimum it started from.

    ``log_score``: log A.C. (one posture) or the weighted mean of log A.C. (K postures); ``log_ac``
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


def _check_mech(Mm, JtWJ, n: int):
    mm = as_float_array(Mm, "Mm", min_ndim=2, what="an (n, n) or (K, n, n) array")
    jj = as_float_array(JtWJ, "JtWJ", min_ndim=2, what="an (n, n) or (K, n, n) array")
    for arr, nm in ((mm, "Mm"), (jj, "JtWJ")):
        if arr.ndim not in (2, 3) or arr.shape[-2:] != (n, n):
            raise GearcapError(f"{nm}: expected shape ({n}, {n}) or (K, {n}, {n}) to match A; got {arr.shape}")
    return mm, jj


def bounded_design(Mm, JtWJ, rotor_inertia, A, *, ratio_max=None, ratio_min=None, w_phi=None, weights=None,
                   starts: int = 8, seed: int = 0, tol: float = 1e-9) -> BoundedResult:
    """The best structure matrix with A's pattern and signs whose entries' magnitudes lie within the limits.

    ``ratio_max`` / ``ratio_min``: a number, ``{"diagonal": x, "off_diagonal": y}``, n numbers (one per
    joint) or an (n, n) matrix (`parse_limits`); magnitudes, inf / 0 for none. ``A``: the continuous
    optimum (its zeros stay zero). Mm, JtWJ: (n, n), or (K, n, n) for the weighted mean of log A.C.
    over K postures (``weights``). See the module docstring for the method.
    """
    a = as_float_array(A, "A", min_ndim=2, what="an (n, n) structure matrix")
    if a.ndim != 2 or a.shape[0] != a.shape[1] or not np.all(np.isfinite(a)):
        raise GearcapError(f"A: expected one (n, n) structure matrix of finite entries; got shape {a.shape}")
    n = a.shape[0]
    mm, jj = _check_mech(Mm, JtWJ, n)
    multi = mm.ndim == 3 or jj.ndim == 3
    if weights is not None and not multi:
        raise GearcapError(f"weights: needs several postures (Mm or JtWJ of shape (K, {n}, {n}))")
    if ratio_max is None and ratio_min is None:
        raise GearcapError("ratio_max, ratio_min: give at least one limit (without limits use gearcap.optimize)")
    for v, nm in ((starts, "starts"), (seed, "seed")):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise GearcapError(f"{nm}: expected an integer >= 0; got {v!r}")
    if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not (0 < tol < 1):
        raise GearcapError(f"tol: expected a number in (0, 1); got {tol!r}")
    hi = parse_limits(ratio_max, n, "ratio_max", math.inf)
    lo = parse_limits(ratio_min, n, "ratio_min", 0.0)
    free = a != 0
    bad = np.argwhere(free & (lo > hi))
    if bad.size:
        i, j = (int(x) for x in bad[0])
        raise GearcapError(f"ratio_min: entry ({i}, {j}) is {lo[i, j]:g}, above its ratio_max {hi[i, j]:g}")
    rot = as_float_array(rotor_inertia, "rotor_inertia", min_ndim=1, what="an (n,) array")
    if rot.shape != (n,) or not np.all(np.isfinite(rot) & (rot > 0)):
        raise GearcapError(f"rotor_inertia: expected {n} finite values > 0; got {rot.tolist()}")

    # validates Mm, JtWJ, w_phi as the kernels do (errors name the argument), and gives the scores
    def log_ac_of(A_: np.ndarray):
        return np.asarray(log_acceleration_capacity(mm, jj, rot, A_, w_phi), float)

    K = max(mm.shape[0] if mm.ndim == 3 else 1, jj.shape[0] if jj.ndim == 3 else 1)
    if weights is None:
        wts = np.full(K, 1.0 / K)
    else:
        wts = as_float_array(weights, "weights", min_ndim=1, what=f"({K},) posture weights")
        if wts.shape != (K,) or not np.all(np.isfinite(wts) & (wts > 0)):
            raise GearcapError(f"weights: expected {K} finite values > 0 (one per posture); got {wts.tolist()}")
        wts = wts / wts.sum()

    def score(lac) -> float:
        return float(np.dot(wts, np.atleast_1d(lac))) if multi else float(lac)

    s_cont = score(log_ac_of(a))
    if not math.isfinite(s_cont):
        raise GearcapError("A: the continuous design has no finite A.C. (a singular A): pass an optimum from gearcap.optimize")
    mmk = np.broadcast_to(mm, (K, n, n)) if multi else mm[None]
    s = np.sqrt(np.exp(np.mean(np.log(np.einsum("kii->ki", mmk)), axis=0)))  # one scaling for every posture
    C = mmk / s[None, :, None] / s[None, None, :]
    rows, cols = np.nonzero(free)
    to_y = np.sqrt(rot)[cols] / s[rows]  # y = a * to_y, entry by entry
    sign = np.where(a[rows, cols] < 0, -1.0, 1.0)
    # the box in y, oriented by A's signs: lower <= y <= upper
    m_lo, m_hi = lo[rows, cols] * to_y, hi[rows, cols] * to_y
    L = np.where(sign > 0, m_lo, -m_hi)
    U = np.where(sign > 0, m_hi, -m_lo)
    y0 = a[rows, cols] * to_y
    prob = _Box(C, wts, rows, cols, L, U, n)
    if np.all((y0 >= L) & (y0 <= U)) and np.max(np.abs(prob.derivatives(y0)[0])) <= max(tol, 1e-7):
        # a stationary point inside the box: the continuous optimum is the answer (the best over a larger set)
        lac = log_ac_of(a)
        return BoundedResult(A=a.copy(), log_score=s_cont, log_ac=lac if multi else float(lac), log_score_continuous=s_cont,
                             at_lower=np.zeros((n, n), bool), at_upper=np.zeros((n, n), bool), converged=True,
                             grad_norm=0.0, iterations=0, runs=0)
    best = None
    for y in _start_points(y0, L, U, sign, starts, seed):
        run = prob.maximize(y, tol)
        # a converged run wins over one that is not within rounding of it (as the Rust solver's runs)
        if best is None or _better(run, best):
            best = run
    assert best is not None
    if not math.isfinite(best[1]):
        raise GearcapError("ratio_max, ratio_min: no start within the limits gives an invertible A (A.C. > 0); "
                           "widen the limits")
    y, conv, gnorm = best[0], best[2], best[3]
    A_best = np.zeros((n, n))
    A_best[rows, cols] = y / to_y
    lac = log_ac_of(A_best)
    at_lo = np.zeros((n, n), bool)
    at_hi = np.zeros((n, n), bool)
    mag = np.abs(A_best[rows, cols])
    at_lo[rows, cols] = (lo[rows, cols] > 0) & (mag <= lo[rows, cols] * (1 + 1e-12))
    at_hi[rows, cols] = np.isfinite(hi[rows, cols]) & (mag >= hi[rows, cols] * (1 - 1e-12))
    return BoundedResult(A=A_best, log_score=score(lac), log_ac=lac if multi else float(lac), log_score_continuous=s_cont,
                         at_lower=at_lo, at_upper=at_hi, converged=bool(conv), grad_norm=float(gnorm),
                         iterations=sum(r[4] for r in prob.runs), runs=len(prob.runs))


def _better(run, best) -> bool:
    f, fb = run[1], best[1]
    close = abs(f - fb) <= 1e-10 * (1 + abs(fb))
    if close:
        return run[2] and not best[2]
    return f > fb


def _start_points(y0, L, U, sign, starts: int, seed: int):
    """A clipped into the box; every entry at the (geometric) middle of its interval; random log-uniform points."""
    yield np.clip(y0, L, U)
    mag_lo = np.where(sign > 0, L, -U)
    mag_hi = np.where(sign > 0, U, -L)
    # an open end: at most a factor e^3 beyond the other end (or beyond A's own entry)
    top = np.where(np.isfinite(mag_hi), mag_hi, np.maximum(mag_lo, np.abs(y0)) * math.e ** 3)
    bottom = np.where(mag_lo > 0, mag_lo, np.minimum(top, np.abs(y0)) * math.e ** -3)
    yield sign * np.sqrt(bottom * top)
    rng = np.random.default_rng(seed)
    open_ = bottom > 0  # an entry limited to exactly 0 stays there
    lb, lt = np.log(np.where(open_, bottom, 1.0)), np.log(np.where(open_, top, 1.0))
    for _ in range(starts):
        yield np.where(open_, sign * np.exp(rng.uniform(lb, lt)), 0.0)


class _Box:
    """F(y) = sum_k w_k [log|det Y| - log det(C_k + Y Y^T)] on the free entries, maximized over L <= y <= U."""

    def __init__(self, C, wts, rows, cols, L, U, n):
        self.C, self.w, self.rows, self.cols, self.L, self.U, self.n = C, wts, rows, cols, L, U, n
        self.runs: list = []

    def _Y(self, y):
        Y = np.zeros((self.n, self.n))
        Y[self.rows, self.cols] = y
        return Y

    def value(self, y) -> float:
        Y = self._Y(y)
        sd, ld = np.linalg.slogdet(Y)
        if sd == 0 or not np.isfinite(ld):
            return -math.inf
        M = self.C + (Y @ Y.T)[None]
        sm, lm = np.linalg.slogdet(M)
        if np.any(sm <= 0):
            return -math.inf
        return float(ld - np.dot(self.w, lm))

    def derivatives(self, y):
        """Gradient and Hessian of F in y (docs/solver.md, "Derivatives"), posture-weighted."""
        Y = self._Y(y)
        Z = np.linalg.inv(Y)
        r, c = self.rows, self.cols
        g = Z[c, r].copy()
        H = -(Z[np.ix_(c, r)] * Z[np.ix_(c, r)].T)  # -Z_jk Z_li with (i, j) = a, (k, l) = b
        eq = (c[:, None] == c[None, :]).astype(float)
        for wk, Ck in zip(self.w, self.C):
            P = np.linalg.inv(Ck + Y @ Y.T)
            P = 0.5 * (P + P.T)
            R = P @ Y
            S = Y.T @ R
            g -= 2 * wk * R[r, c]
            Prr = P[np.ix_(r, r)]
            H -= 2 * wk * (Prr * (eq - S[np.ix_(c, c)].T) - R[np.ix_(r, c)] * R[np.ix_(r, c)].T)
        return g, 0.5 * (H + H.T)

    def maximize(self, y, tol: float):
        """Projected Newton from y: (y, F, converged, projected-gradient norm, iterations)."""
        L, U = self.L, self.U
        f = self.value(y)
        it, conv, pg = 0, False, math.inf
        while it < _MAX_ITER and math.isfinite(f):
            g, H = self.derivatives(y)
            # projected gradient of the maximization: a step along g clipped into the box
            pg = float(np.max(np.abs(np.clip(y + g, L, U) - y))) if y.size else 0.0
            if pg <= tol:
                conv = True
                break
            eps = min(1e-3, pg)
            width = U - L
            # held: at a limit (within eps) with the gradient pointing out of the box
            held = ((y <= L + eps * np.minimum(1, width)) & (g < 0)) | ((y >= U - eps * np.minimum(1, width)) & (g > 0))
            fr = ~held
            d = np.zeros_like(y)
            if fr.any():
                w, V = np.linalg.eigh(-H[np.ix_(fr, fr)])
                w = np.maximum(np.abs(w), 1e-8 * max(1.0, float(np.max(np.abs(w)))))
                d[fr] = V @ ((V.T @ g[fr]) / w)
            d[held] = g[held]
            t, accepted = 1.0, False
            for _ in range(60):
                yt = np.clip(y + t * d, L, U)
                ft = self.value(yt)
                # Bertsekas' Armijo rule along the projection arc
                gain = t * float(g[fr] @ d[fr]) + float(g[held] @ (yt[held] - y[held]))
                if ft >= f + _ARMIJO * gain and ft > -math.inf:
                    accepted = True
                    break
                t *= 0.5
            it += 1
            if not accepted or np.max(np.abs(yt - y)) <= 1e-15 * (1 + np.max(np.abs(y))):
                # no measurable step: converged if the projected gradient is at rounding level
                if accepted:
                    y, f = yt, ft
                g, _ = self.derivatives(y)
                pg = float(np.max(np.abs(np.clip(y + g, L, U) - y)))
                conv = pg <= max(tol, 1e-7)
                break
            y, f = yt, ft
        run = (y, f, conv, pg, it)
        self.runs.append(run)
        return run
