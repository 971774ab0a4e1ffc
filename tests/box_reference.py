"""Independent reference for gear ratios within limits: eq. (14) in numpy (`posture_reference.log_ac_np`)
maximized by scipy's L-BFGS-B from many random starts over the free entries of A, with A's signs and
each magnitude in [lo, hi] (tests of `gearcap.bounded_design` and `gearcap.select_motors`)."""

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


def scipy_box(Mm, J, rot, A, lo, hi, weights=None, starts=24, seed=1, w_phi=None):
    """max of eq. (14) over A's free entries with A's signs and |entry| in [lo, hi] (L-BFGS-B, random starts)."""
    rows, cols = np.nonzero(A)
    sg = np.sign(A[rows, cols])
    l, h = lo[rows, cols], hi[rows, cols]
    top = np.where(np.isfinite(h), h, np.maximum(l, np.abs(A[rows, cols])) * 30)
    bottom = np.where(l > 0, l, np.minimum(top, np.abs(A[rows, cols])) / 30)
    rng = np.random.default_rng(seed)

    def f(m):
        B = np.zeros_like(A)
        B[rows, cols] = sg * m
        v = score(Mm, J, rot, B, weights, w_phi)
        return -v if np.isfinite(v) else 1e300

    best = None
    x0s = [np.clip(np.abs(A[rows, cols]), bottom, top)] + [np.exp(rng.uniform(np.log(bottom), np.log(top))) for _ in range(starts)]
    for x0 in x0s:
        o = minimize(f, x0, method="L-BFGS-B", bounds=list(zip(l, np.where(np.isfinite(h), h, None))),
                     options=dict(ftol=1e-15, gtol=1e-11, maxiter=20000))
        if best is None or o.fun < best.fun:
            best = o
    return -best.fun
