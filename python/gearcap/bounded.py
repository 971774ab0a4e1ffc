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

It runs in numpy, every start of every design side by side (`_Boxes`: one stacked LAPACK call per
step for all runs; `bounded_designs` takes B designs of one pattern at once), a few milliseconds
per design at n <= 6; the batched Rust solver has no limits.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._arrays import as_float_array
from ._core import GearcapError
from .capacity import log_acceleration_capacity

__all__ = ["BoundedResult", "bounded_design", "bounded_designs", "parse_limits", "limits_spec"]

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
    rot = as_float_array(rotor_inertia, "rotor_inertia", min_ndim=1, what="an (n,) array")
    if rot.shape != (n,) or not np.all(np.isfinite(rot) & (rot > 0)):
        raise GearcapError(f"rotor_inertia: expected {n} finite values > 0; got {rot.tolist()}")
    w = None if w_phi is None else as_float_array(w_phi, "w_phi", min_ndim=1, what="an (n,) array")[None]
    return bounded_designs(Mm, JtWJ, rot[None], a[None], ratio_max=ratio_max, ratio_min=ratio_min, w_phi=w,
                           weights=weights, starts=starts, seed=seed, tol=tol)[0]


def bounded_designs(Mm, JtWJ, rotor_inertia, A, *, ratio_max=None, ratio_min=None, w_phi=None, weights=None,
                    starts: int = 8, seed: int = 0, tol: float = 1e-9) -> list[BoundedResult]:
    """`bounded_design` for B designs of one mechanism and one pattern at once (``rotor_inertia`` (B, n),
    ``A`` (B, n, n) with the same non-zero entries, ``w_phi`` (B, n) or None): every start of every
    design runs in one lockstep batch. Each result is what `bounded_design` gives for that design."""
    a = as_float_array(A, "A", min_ndim=3, what="a (B, n, n) stack of structure matrices")
    B, n = a.shape[0], a.shape[-1]
    if a.ndim != 3 or a.shape[1] != n or not np.all(np.isfinite(a)):
        raise GearcapError(f"A: expected (B, n, n) structure matrices of finite entries; got shape {a.shape}")
    free = a[0] != 0
    if not np.all((a != 0) == free[None]):
        raise GearcapError("A: expected the same non-zero entries in every design (one pattern)")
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
    bad = np.argwhere(free & (lo > hi))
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

    if weights is None:
        wts = np.full(K, 1.0 / K)
    else:
        wts = as_float_array(weights, "weights", min_ndim=1, what=f"({K},) posture weights")
        if wts.shape != (K,) or not np.all(np.isfinite(wts) & (wts > 0)):
            raise GearcapError(f"weights: expected {K} finite values > 0 (one per posture); got {wts.tolist()}")
        wts = wts / wts.sum()

    def score(lac: np.ndarray) -> np.ndarray:
        return lac @ wts if multi else lac

    s_cont = score(log_ac_of(a))
    if not np.all(np.isfinite(s_cont)):
        b = int(np.flatnonzero(~np.isfinite(s_cont))[0])
        raise GearcapError(f"A{[b] if B > 1 else ''}: the continuous design has no finite A.C. (a singular A): pass an "
                           "optimum from gearcap.optimize")
    mmk = np.broadcast_to(mm, (K, n, n)) if multi else mm[None]
    s = np.sqrt(np.exp(np.mean(np.log(np.einsum("kii->ki", mmk)), axis=0)))  # one scaling for every posture
    C = mmk / s[None, :, None] / s[None, None, :]
    rows, cols = np.nonzero(free)
    to_y = np.sqrt(rot)[:, cols] / s[rows]  # (B, m): y = a * to_y, entry by entry
    sign = np.where(a[:, rows, cols] < 0, -1.0, 1.0)
    # each box in y, oriented by A's signs: lower <= y <= upper
    m_lo, m_hi = lo[rows, cols] * to_y, hi[rows, cols] * to_y
    L = np.where(sign > 0, m_lo, -m_hi)
    U = np.where(sign > 0, m_hi, -m_lo)
    y0 = a[:, rows, cols] * to_y
    boxes = _Boxes(C, wts, rows, cols, n)
    Cb = np.broadcast_to(C, (B,) + C.shape)
    # a stationary point inside the box: the continuous optimum is the answer (the best over a larger set)
    inside = np.all((y0 >= L) & (y0 <= U), axis=1)
    if inside.any():
        g0 = boxes.derivatives(y0[inside], Cb[inside])[0]
        stationary = np.zeros(B, bool)
        stationary[np.flatnonzero(inside)] = np.max(np.abs(g0), axis=1) <= max(tol, 1e-7)
    else:
        stationary = np.zeros(B, bool)
    todo = np.flatnonzero(~stationary)
    starts_of = [np.array(list(_start_points(y0[b], L[b], U[b], sign[b], starts, seed))) for b in todo]
    R = starts + 2
    results: list[BoundedResult | None] = [None] * B
    A_best = a.copy()
    conv = np.ones(B, bool)
    gnorm = np.zeros(B)
    iters = np.zeros(B, np.int64)
    if todo.size:
        Y0 = np.concatenate(starts_of)
        owner = np.repeat(todo, R)
        ys, fs, convs, pgs, its = boxes.maximize(Y0, np.broadcast_to(C, (owner.size,) + C.shape), L[owner], U[owner], tol)
        for q, b in enumerate(todo):
            sl = slice(q * R, (q + 1) * R)
            k = _best_run(fs[sl], convs[sl])
            if not math.isfinite(fs[sl][k]):
                raise GearcapError(f"ratio_max, ratio_min: no start within the limits gives an invertible A (A.C. > 0)"
                                   f"{f' for design {b}' if B > 1 else ''}; widen the limits")
            A_best[b] = 0.0
            A_best[b, rows, cols] = ys[sl][k] / to_y[b]
            conv[b], gnorm[b], iters[b] = convs[sl][k], pgs[sl][k], its[sl].sum()
    lac = log_ac_of(A_best)
    sc = score(lac)
    for b in range(B):
        at_lo = np.zeros((n, n), bool)
        at_hi = np.zeros((n, n), bool)
        if not stationary[b]:
            mag = np.abs(A_best[b, rows, cols])
            at_lo[rows, cols] = (lo[rows, cols] > 0) & (mag <= lo[rows, cols] * (1 + 1e-12))
            at_hi[rows, cols] = np.isfinite(hi[rows, cols]) & (mag >= hi[rows, cols] * (1 - 1e-12))
        results[b] = BoundedResult(A=A_best[b].copy(), log_score=float(s_cont[b] if stationary[b] else sc[b]),
                                   log_ac=lac[b].copy() if multi else float(lac[b]), log_score_continuous=float(s_cont[b]),
                                   at_lower=at_lo, at_upper=at_hi, converged=bool(conv[b]), grad_norm=float(gnorm[b]),
                                   iterations=int(iters[b]), runs=0 if stationary[b] else R)
    return results  # type: ignore[return-value]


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


class _Boxes:
    """F(y) = sum_k w_k [log|det Y| - log det(C_k + Y Y^T)] on the free entries (rows, cols) of one
    pattern, for N runs at once, each with its own C (K, n, n) and box L <= y <= U: the projected Newton
    iteration runs in lockstep over the runs (numpy's stacked LAPACK calls), so that many starts and
    many designs cost a few numpy calls per iteration instead of a few per run."""

    def __init__(self, C, wts, rows, cols, n):
        self.C, self.w, self.rows, self.cols, self.n = C, wts, rows, cols, n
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
        """F at the rows of y (-inf where Y is singular)."""
        Y = self._Y(y)
        sd, ld = np.linalg.slogdet(Y)
        sm, lm = np.linalg.slogdet(C + (Y @ np.swapaxes(Y, -1, -2))[:, None])
        ok = (sd != 0) & np.isfinite(ld) & np.all(sm > 0, axis=1)
        with np.errstate(invalid="ignore"):
            return np.where(ok, ld - lm @ self.w, -np.inf)

    def derivatives(self, y, C):
        """Gradient and Hessian of F at the rows of y (docs/solver.md, "Derivatives"), posture-weighted."""
        Y = self._Y(y)
        Z = np.linalg.inv(Y)
        sl = (slice(None),)
        zcr = Z[sl + self._cr]
        H = -(zcr * np.swapaxes(zcr, -1, -2))  # -Z_jk Z_li
        Yt = np.swapaxes(Y, -1, -2)
        P = np.linalg.inv(C + (Y @ Yt)[:, None])  # (N, K, n, n)
        P = 0.5 * (P + np.swapaxes(P, -1, -2))
        R = P @ Y[:, None]
        S = Yt[:, None] @ R
        g = Z[:, self.cols, self.rows] - 2 * (R[:, :, self.rows, self.cols] * self.w[None, :, None]).sum(axis=1)
        sl2 = (slice(None), slice(None))
        Rrc = R[sl2 + self._rc]
        terms = P[sl2 + self._rr] * (self._eq - np.swapaxes(S[sl2 + self._cc], -1, -2)) - Rrc * np.swapaxes(Rrc, -1, -2)
        H -= 2 * (terms * self.w[None, :, None, None]).sum(axis=1)
        return g, 0.5 * (H + np.swapaxes(H, -1, -2))

    def maximize(self, y0, C, L, U, tol: float):
        """Projected Newton from each row of y0 (runs with C (N, K, n, n), boxes L, U (N, m)).
        Returns y, F, converged, projected-gradient norm and iterations, per run."""
        y = y0.copy()
        N = y.shape[0]
        f = self.values(y, C)
        active = np.isfinite(f)
        conv = np.zeros(N, bool)
        pg = np.full(N, np.inf)
        its = np.zeros(N, np.int64)

        def projected(yy, g, Li, Ui):
            return np.max(np.abs(np.clip(yy + g, Li, Ui) - yy), axis=1) if yy.shape[1] else np.zeros(yy.shape[0])

        for _ in range(_MAX_ITER):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            yi, fi, Ci, Li, Ui = y[idx], f[idx], C[idx], L[idx], U[idx]
            g, H = self.derivatives(yi, Ci)
            pgi = projected(yi, g, Li, Ui)
            pg[idx] = pgi
            done = pgi <= tol
            conv[idx[done]] = True
            active[idx[done]] = False
            go = ~done
            if not go.any():
                break
            idx, yi, fi, Ci, Li, Ui, g, H, pgi = idx[go], yi[go], fi[go], Ci[go], Li[go], Ui[go], g[go], H[go], pgi[go]
            eps = np.minimum(1e-3, pgi)[:, None]
            width = np.minimum(1.0, Ui - Li)
            # held: at a limit (within eps) with the gradient pointing out of the box
            held = ((yi <= Li + eps * width) & (g < 0)) | ((yi >= Ui - eps * width) & (g > 0))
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
            yt = yi.copy()
            ft = np.full(idx.size, -np.inf)
            slope = np.sum(np.where(free, g * d, 0.0), axis=1)
            for _ in range(60):
                todo = np.flatnonzero(~acc)
                if todo.size == 0:
                    break
                yt[todo] = np.clip(yi[todo] + t[todo, None] * d[todo], Li[todo], Ui[todo])
                ft[todo] = self.values(yt[todo], Ci[todo])
                gain = t[todo] * slope[todo] + np.sum(np.where(held[todo], g[todo] * (yt[todo] - yi[todo]), 0.0), axis=1)
                ok = (ft[todo] >= fi[todo] + _ARMIJO * gain) & (ft[todo] > -np.inf)
                acc[todo[ok]] = True
                t[todo[~ok]] *= 0.5
            its[idx] += 1
            tiny = np.max(np.abs(yt - yi), axis=1) <= 1e-15 * (1 + np.max(np.abs(yi), axis=1)) if yi.shape[1] else np.ones(idx.size, bool)
            y[idx[acc]], f[idx[acc]] = yt[acc], ft[acc]
            stall = ~acc | tiny
            if stall.any():
                # no measurable step: converged if the projected gradient is at rounding level
                sidx = idx[stall]
                g2, _ = self.derivatives(y[sidx], C[sidx])
                pg[sidx] = projected(y[sidx], g2, L[sidx], U[sidx])
                conv[sidx] = pg[sidx] <= max(tol, 1e-7)
                active[sidx] = False
        return y, f, conv, pg, its
