"""Independent reference for one design over K postures (tests of `optimize_over_postures` and of
configs with several postures): log A.C. is eq. (14) with eq. (22) in plain numpy (slogdet /
Cholesky, det(A W A^T) = det(A)^2 det(W) as ERRATA.md recommends), the bound is eq. (42), and the
optimisers are scipy's:
- "mean_log": BFGS multi-start over the free entries of A (analytic gradient
  d log A.C._k / dA = A^-T - 2 (M_m,k + A D A^T)^-1 A D), maximising sum_k w_k log A.C._k;
- "worst": SLSQP on the epigraph form  max t  s.t.  log A.C._k(A) >= t  for every k, from the mean_log
  optimum and random starts, then a Nelder-Mead polish of min_k log A.C._k.
The free entries are scaled by our own choice (arithmetic mean over postures of sqrt(M_m,ii), and
sqrt(I_j)), not gearcap's.
"""

from __future__ import annotations

import numpy as np
from scipy import optimize as so

LN2 = np.log(2.0)


# ---- random mechanisms ----------------------------------------------------------------------------


def random_mechanism(rng, n, K=None, rot_decades=(-3.0, -1.0)):
    """M_m (n, n) or (K, n, n) Wishart plus 0.3 I, J^T W_x J likewise plus 0.1 I, and rotor inertias of
    10^rot_decades times the trace of (the first) M_m."""
    shape = (n, n) if K is None else (K, n, n)
    X = rng.normal(size=shape)
    Mm = X @ np.swapaxes(X, -1, -2) + 0.3 * np.eye(n)
    Y = rng.normal(size=shape)
    J = Y @ np.swapaxes(Y, -1, -2) + 0.1 * np.eye(n)
    tr = np.trace(Mm if K is None else Mm[0])
    rot = 10 ** rng.uniform(*rot_decades, n) * tr
    return Mm, J, rot


# ---- numpy reference: eq. (14), eq. (42) -----------------------------------------------------------


def _logdet_spd(M):
    sign, ld = np.linalg.slogdet(M)
    assert np.all(sign > 0), "reference: not positive definite"
    return ld


def log_ac_np(Mm, JtWJ, rotor, A, w_phi=None):
    """log A.C. of one structure matrix A at each posture: Mm (K, n, n) -> (K,)."""
    Mm = np.asarray(Mm, float)
    A = np.asarray(A, float)
    rotor = np.asarray(rotor, float)
    n = A.shape[-1]
    J = np.broadcast_to(np.asarray(JtWJ, float), Mm.shape)
    w = np.ones(n) if w_phi is None else np.asarray(w_phi, float)
    sa, lda = np.linalg.slogdet(A)
    if sa == 0:
        return np.full(Mm.shape[0], -np.inf)
    M = Mm + (A * rotor) @ A.T
    return 0.5 * _logdet_spd(J) + lda + 0.5 * np.sum(np.log(w)) - _logdet_spd(M)


def log_bound_np(Mm, JtWJ, rotor, w_phi=None):
    """Eq. (42) per posture: 2^-n sqrt(det JtWJ det W_phi / (prod I det M_m))."""
    Mm = np.asarray(Mm, float)
    n = Mm.shape[-1]
    J = np.broadcast_to(np.asarray(JtWJ, float), Mm.shape)
    w = np.ones(n) if w_phi is None else np.asarray(w_phi, float)
    return -n * LN2 + 0.5 * (_logdet_spd(J) + np.sum(np.log(w)) - np.sum(np.log(rotor)) - _logdet_spd(Mm))


class Reference:
    """scipy optimisers over the free entries of A for K postures."""

    def __init__(self, Mm, JtWJ, rotor, P, weights=None):
        self.Mm = np.asarray(Mm, float)
        self.K, self.n, _ = self.Mm.shape
        self.J = np.broadcast_to(np.asarray(JtWJ, float), self.Mm.shape)
        self.rotor = np.asarray(rotor, float)
        self.P = np.asarray(P, bool)
        self.idx = np.flatnonzero(self.P)
        self.s = np.sqrt(np.mean(np.diagonal(self.Mm, axis1=1, axis2=2), axis=0))
        self.half_ldj = 0.5 * _logdet_spd(self.J)
        w = np.ones(self.K) if weights is None else np.asarray(weights, float)
        self.w = w / w.sum()

    def A(self, v):
        Y = np.zeros(self.n * self.n)
        Y[self.idx] = v
        return self.s[:, None] * Y.reshape(self.n, self.n) / np.sqrt(self.rotor)[None, :]

    def f(self, v, grad=False):
        """Per-posture log A.C. (K,) and optionally its gradient in v (K, nv); None if A is singular."""
        A = self.A(v)
        sa, lda = np.linalg.slogdet(A)
        if sa == 0 or not np.isfinite(lda):
            return None
        M = self.Mm + (A * self.rotor) @ A.T
        ldm = 2.0 * np.sum(np.log(np.diagonal(np.linalg.cholesky(M), axis1=1, axis2=2)), axis=1)
        f = self.half_ldj + lda - ldm
        if not grad:
            return f
        AD = np.broadcast_to(A * self.rotor, M.shape)
        GA = np.linalg.inv(A).T[None] - 2.0 * np.linalg.solve(M, AD)
        GY = GA * self.s[None, :, None] / np.sqrt(self.rotor)[None, None, :]
        return f, GY.reshape(self.K, -1)[:, self.idx]

    def starts(self, rng, m):
        out = []
        for k in range(m):
            Y0 = np.diag(rng.choice([-1.0, 1.0], self.n) * np.exp(rng.normal(scale=0.3, size=self.n)))
            Y0 = Y0 + (0.3 if k % 2 == 0 else 1.0) * rng.normal(size=(self.n, self.n)) * self.P
            out.append(Y0.reshape(-1)[self.idx])
        return out

    def mean_log(self, seed=0, starts=4):
        def fun(v):
            r = self.f(v, True)
            if r is None:
                return 1e300, np.zeros_like(v)
            return -(self.w @ r[0]), -(self.w @ r[1])

        best = None
        for v0 in self.starts(np.random.default_rng(seed), starts):
            r = so.minimize(fun, v0, jac=True, method="BFGS", options={"gtol": 1e-11, "maxiter": 3000})
            if best is None or r.fun < best.fun:
                best = r
        return -best.fun, best.x

    def worst(self, seed=0, starts=2, extra=()):
        nv = self.idx.size
        K = self.K

        def cons(z):
            r = self.f(z[:-1])
            return np.full(K, -1e10) if r is None else r - z[-1]

        def cons_jac(z):
            r = self.f(z[:-1], True)
            if r is None:
                return np.zeros((K, nv + 1))
            return np.hstack([r[1], -np.ones((K, 1))])

        def negmin(v):
            r = self.f(v)
            return 1e300 if r is None else -np.min(r)

        grad_t = np.zeros(nv + 1)
        grad_t[-1] = -1.0
        best, bx = -np.inf, None
        for v0 in list(extra) + self.starts(np.random.default_rng(seed + 1), starts):
            f0 = self.f(v0)
            if f0 is None:
                continue
            r = so.minimize(
                lambda z: -z[-1], np.append(v0, f0.min() - 1e-3), jac=lambda z: grad_t, method="SLSQP",
                constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                options={"ftol": 1e-15, "maxiter": 200},
            )
            val = -negmin(r.x[:-1])
            if val > best:
                best, bx = val, r.x[:-1]
        # Nelder-Mead polish of the non-smooth max-min (it can only improve on SLSQP)
        h = 1e-4 * np.maximum(np.abs(bx), 1e-2)
        simplex = np.vstack([bx] + [bx + h[i] * np.eye(nv)[i] for i in range(nv)])
        r = so.minimize(negmin, bx, method="Nelder-Mead",
                        options={"initial_simplex": simplex, "maxfev": 60 * nv, "xatol": 1e-13, "fatol": 1e-15})
        if -r.fun > best:
            best, bx = -r.fun, r.x
        return best, bx


# ---- the config tests' mechanism: a planar 3R arm (SI units) at three postures ----------------------

Q_DEG = [[30.0, 60.0, -45.0], [0.0, 90.0, 0.0], [60.0, 30.0, 30.0]]
#: a config with ``{posture}`` (the posture key and value) and ``{extra}`` (more tables) to fill in
PLANAR_3R = """
name = "3R at three postures"
[mechanism.planar]
lengths = [0.4, 0.3, 0.15]
masses = [4.0, 2.5, 1.0]
com = [0.2, 0.15, 0.06]
inertias = [0.06, 0.02, 0.003]
{posture}
outputs = ["x", "y", "phi"]
[motors]
rotor_inertia = [1.2e-4, 6.0e-5, 2.0e-5]
{extra}
"""
