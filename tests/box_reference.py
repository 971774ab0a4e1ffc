"""Independent reference for gear ratios within limits: eq. (14) in numpy (`posture_reference.log_ac_np`)
maximized by scipy's L-BFGS-B from many random starts over the free entries of A, each magnitude in
[lo, hi], with A's sign where lo > 0 and either sign where lo = 0 (tests of `gearcap.bounded_design` and
`gearcap.select_motors`)."""

from __future__ import annotations

import numpy as np
from posture_reference import log_ac_np
from scipy.optimize import minimize


def score(Mm, J, rot, A, weights=None, w_phi=None):
    """log A.C. (one posture), or the weighted mean of log A.C. over (K, n, n) postures."""
    Mm = np.asarray(Mm, float)
    lac = log_ac_np(Mm if Mm.ndim == 3 else Mm[None], J if np.ndim(J) == 3 else np.asarray(J)[None], rot, A, w_phi)
    w = np.ones(lac.size) if weights is None else np.asarray(weights, float)
    return float(lac @ (w / w.sum()))


def _box(A, lo, hi, starts, seed):
    """The free entries as variables x and A from them: an entry with a floor (lo > 0) keeps A's sign and
    x is its magnitude, in [lo, hi]; one without (lo = 0) may take either sign and x is its signed value, in
    [-hi, hi] (the limits are on magnitudes). Also the bounds on x, the starts (A clipped, then
    log-uniform magnitudes within the limits, each entry without a floor with a random sign; an open end
    30 times beyond the other end or A's entry) and the bounds for scipy."""
    rows, cols = np.nonzero(A)
    sg = np.sign(A[rows, cols])
    l, h = lo[rows, cols], hi[rows, cols]
    either = l == 0
    top = np.where(np.isfinite(h), h, np.maximum(l, np.abs(A[rows, cols])) * 30)
    bottom = np.where(l > 0, l, np.minimum(top, np.abs(A[rows, cols])) / 30)
    rng = np.random.default_rng(seed)
    first = np.clip(np.abs(A[rows, cols]), bottom, top)
    x0s = [np.where(either, sg * first, first)]
    for _ in range(starts):
        m = np.exp(rng.uniform(np.log(bottom), np.log(top)))
        x0s.append(np.where(either, rng.choice([-1.0, 1.0], size=m.size) * m, m))
    xl, xh = np.where(either, -h, l), h

    def design(x):
        B = np.zeros_like(A)
        B[rows, cols] = np.where(either, x, sg * x)
        return B

    return design, xl, xh, x0s, [(a, b if np.isfinite(b) else None) for a, b in zip(np.where(np.isfinite(xl), xl, -np.inf), xh)]


def sign_choices(A, lo):
    """A with every choice of signs of its entries with a floor (lo > 0), up to flipping whole columns
    (which leaves A.C. unchanged): such an entry cannot pass through 0, so each choice is its own box."""
    out = []
    floored = (A != 0) & (lo > 0)
    flippable = np.argwhere(floored & (np.cumsum(floored, axis=0) > 1))
    for code in range(2 ** len(flippable)):
        B = A.copy()
        for bit, (i, j) in enumerate(flippable):
            if code >> bit & 1:
                B[i, j] = -B[i, j]
        out.append(B)
    return out


def scipy_box(Mm, J, rot, A, lo, hi, weights=None, starts=24, seed=1, w_phi=None, choices=None):
    """max of eq. (14) over A's free entries with |entry| in [lo, hi] (either sign; an entry with a floor
    keeps one sign per box, and every choice of them is searched: `sign_choices`, or the structure matrices
    ``choices`` with the signs to search; L-BFGS-B, random starts)."""
    best = -np.inf
    for As in sign_choices(np.asarray(A, float), lo) if choices is None else choices:
        design, _, _, x0s, bounds = _box(As, lo, hi, starts, seed)

        def f(m):
            v = score(Mm, J, rot, design(m), weights, w_phi)
            return -v if np.isfinite(v) else 1e300

        for x0 in x0s:
            o = minimize(f, x0, method="L-BFGS-B", bounds=bounds,
                         options=dict(ftol=1e-15, gtol=1e-11, maxiter=20000))
            best = max(best, -o.fun)
    return best


def scipy_box_maxmin(Mm, J, rot, A, lo, hi, ratio=False, starts=12, seed=1):
    """max over the same box of min_k log A.C._k (or of min_k log(A.C._k / bound_k) with ``ratio``):
    SLSQP on the epigraph form (max t s.t. log A.C._k >= t) from the clipped A and random starts, each
    polished by Nelder-Mead on the min itself (clipped into the box); every choice of signs of the
    entries with a floor (`sign_choices`)."""
    from posture_reference import log_bound_np

    Mm = np.asarray(Mm, float)
    J = np.broadcast_to(np.asarray(J, float), Mm.shape)
    shift = log_bound_np(Mm, J, rot) if ratio else 0.0
    best_v = -np.inf
    for As in sign_choices(np.asarray(A, float), lo):
        design, l, h, x0s, bounds = _box(As, lo, hi, starts, seed)

        def lac(m):
            return log_ac_np(Mm, J, rot, design(m)) - shift

        def worst(m):
            v = lac(m)
            return float(np.min(v)) if np.all(np.isfinite(v)) else -1e300

        bounds = bounds + [(None, None)]  # and t
        for x0 in x0s:
            z0 = np.append(x0, worst(x0) - 1e-3)
            cons = {"type": "ineq", "fun": lambda z: lac(z[:-1]) - z[-1]}
            r = minimize(lambda z: -z[-1], z0, method="SLSQP", bounds=bounds, constraints=[cons],
                         options={"ftol": 1e-15, "maxiter": 2000})
            m = np.clip(r.x[:-1], l, h)
            # polish the min directly (SLSQP stops at its tolerance on the epigraph), clipped into the box
            p = minimize(lambda u: -worst(np.clip(u, l, h)), m, method="Nelder-Mead",
                         options={"xatol": 1e-12, "fatol": 1e-15, "maxiter": 20000, "maxfev": 40000})
            for cand in (m, np.clip(p.x, l, h)):
                best_v = max(best_v, worst(cand))
    return best_v
