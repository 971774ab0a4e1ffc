"""An independent optimiser for the optimal gear ratios (issue 3), written from the paper, not from gearcap.

Maximise log A.C. over the free entries of A (eq. 14 with eq. 22):

    log A.C.(A) = const + log|det A| - log det(M_m + A diag(I) A^T)

In the scaling of our own choosing, A = S Y diag(I)^-1/2 with S = diag(sqrt(M_m,ii)), this is

    log A.C. = const' + f(Y),   f(Y) = log|det Y| - log det(C + Y Y^T),   C = S^-1 M_m S^-1,

and Y has the same pattern as A. Its gradient (derived by hand): df/dY = Y^-T - 2 (C + Y Y^T)^-1 Y.
We minimise -f with scipy BFGS from a number of random starts (random Gaussian entries on the pattern,
plus the identity on a random perfect matching of the pattern), keep the best and polish it with a few
damped Newton steps on a finite-difference Hessian of the analytic gradient (least-squares steps, so a
family of optima is fine).

Also here: pattern combinatorics (perfect matchings by brute force, the permuted-triangle test) and
random instances.
"""

from __future__ import annotations

import itertools
from functools import lru_cache

import numpy as np
from scipy import optimize as so

import reference as ref


# ---- patterns ----------------------------------------------------------------------------------


def upper_with_zeros(n: int) -> np.ndarray:
    """Upper triangle with (0, n-1) and (n-2, n-1) removed (n >= 3): fewer than n(n+1)/2 free entries."""
    P = np.triu(np.ones((n, n), bool))
    P[0, n - 1] = False
    P[n - 2, n - 1] = False
    return P


def cyclic_band(n: int) -> np.ndarray:
    """Diagonal plus the entry right of it, cyclically: P[i, i] and P[i, (i+1) % n]."""
    P = np.eye(n, dtype=bool)
    for i in range(n):
        P[i, (i + 1) % n] = True
    return P


def random_sparse(rng: np.random.Generator, n: int, density: float = 0.25) -> np.ndarray:
    """A random pattern that is structurally nonsingular: a random permutation plus random extra entries."""
    P = rng.random((n, n)) < density
    P[np.arange(n), rng.permutation(n)] = True
    return P


def named(name: str, n: int) -> np.ndarray:
    i, j = np.indices((n, n))
    return {"diagonal": i == j, "upper": i <= j, "lower": i >= j, "full": np.ones((n, n), bool),
            "cyclic": cyclic_band(n)}[name]


def perfect_matchings(P: np.ndarray) -> list[tuple[int, ...]]:
    """All permutations sigma with P[i, sigma(i)] for every row i (brute force; n <= 7)."""
    n = P.shape[0]
    return [s for s in itertools.permutations(range(n)) if all(P[i, s[i]] for i in range(n))]


def structurally_nonsingular(P: np.ndarray) -> bool:
    return len(perfect_matchings(np.asarray(P, bool))) > 0


def contains_triangle(P: np.ndarray) -> bool:
    """True if some reordering of rows and columns puts a full upper triangle inside the pattern.

    Upper triangle with rows r_1..r_n and columns c_1..c_n: row r_1 is full on all columns; deleting r_1
    and any one column c_1 leaves a triangle of size n-1 on the rest. Exhaustive search over (row set,
    column set) with memoisation.
    """
    P = np.asarray(P, bool)
    n = P.shape[0]

    @lru_cache(maxsize=None)
    def tri(rows: frozenset, cols: frozenset) -> bool:
        if not rows:
            return True
        for r in rows:
            if all(P[r, c] for c in cols):
                for c in cols:
                    if tri(rows - {r}, cols - {c}):
                        return True
        return False

    return tri(frozenset(range(n)), frozenset(range(n)))


# ---- random instances ---------------------------------------------------------------------------


def random_instance(rng: np.random.Generator, n: int):
    """(Mm, JtWJ, rotor): random SPD M_m with joints of different sizes, random SPD JtWJ, rotor inertias."""
    Mm = ref.random_spd(rng, n, scale=float(np.exp(rng.uniform(-2, 3))))
    JtWJ = ref.random_spd(rng, n, scale=float(np.exp(rng.uniform(-2, 3))))
    rotor = np.exp(rng.uniform(-4, 0, size=n))
    return Mm, JtWJ, rotor


# ---- the scaled objective -----------------------------------------------------------------------


def correlation(Mm: np.ndarray):
    s = np.sqrt(np.diag(Mm))
    return Mm / s[:, None] / s[None, :], s


def f_and_grad(Y: np.ndarray, C: np.ndarray):
    """f(Y) = log|det Y| - log det(C + Y Y^T) and df/dY (-inf and None where Y is singular)."""
    sign, lda = np.linalg.slogdet(Y)
    if sign == 0 or not np.isfinite(lda):
        return -np.inf, None
    M = C + Y @ Y.T
    L = np.linalg.cholesky(M)
    ldm = 2.0 * np.sum(np.log(np.diag(L)))
    G = np.linalg.inv(Y).T - 2.0 * np.linalg.solve(M, Y)
    return float(lda - ldm), G


def A_from_Y(Y, s, rotor):
    return s[:, None] * Y / np.sqrt(rotor)[None, :]


def Y_from_A(A, s, rotor):
    return A / s[:, None] * np.sqrt(rotor)[None, :]


def log_ac_A(Mm, JtWJ, rotor, A, w_phi=None) -> float:
    """log A.C. of a structure matrix, by tests/reference.py (row-scaled variant: safe for any scale)."""
    return ref.log_ac_rowscaled(Mm, JtWJ, rotor, A, w_phi)


def multistart(Mm, rotor, P, *, starts: int = 12, seed: int = 0, polish: bool = True):
    """Best A over `starts` BFGS runs on the free entries of P. Returns (A, f_best, all local f values)."""
    P = np.asarray(P, bool)
    n = P.shape[0]
    C, s = correlation(np.asarray(Mm, float))
    idx = np.flatnonzero(P)
    rng = np.random.default_rng(seed)
    matchings = perfect_matchings(P)

    def unpack(v):
        Y = np.zeros(n * n)
        Y[idx] = v
        return Y.reshape(n, n)

    def fun(v):
        f, G = f_and_grad(unpack(v), C)
        if G is None:
            return 1e300, np.zeros_like(v)
        return -f, -G.reshape(-1)[idx]

    values, best = [], None
    for k in range(starts):
        if k % 3 == 0:  # identity-like on a random perfect matching, random signs and sizes
            sig = matchings[rng.integers(len(matchings))]
            Y0 = np.zeros((n, n))
            Y0[np.arange(n), sig] = rng.choice([-1.0, 1.0], n) * np.exp(rng.normal(scale=0.5, size=n))
            Y0 += 0.3 * rng.normal(size=(n, n)) * P
        else:
            Y0 = rng.normal(size=(n, n)) * P
        r = so.minimize(fun, Y0.reshape(-1)[idx], jac=True, method="BFGS", options={"gtol": 1e-11, "maxiter": 5000})
        values.append(-r.fun)
        if best is None or r.fun < best.fun:
            best = r
    v = best.x.copy()
    if polish:
        v = _newton_polish(fun, v)
    Y = unpack(v)
    return A_from_Y(Y, s, np.asarray(rotor, float)), -fun(v)[0], np.array(values)


def _newton_polish(fun, v, steps: int = 6, h: float = 1e-6):
    """Damped Newton on a central-difference Hessian of the analytic gradient; least-squares steps."""
    m = v.size
    fv, gv = fun(v)
    for _ in range(steps):
        H = np.empty((m, m))
        for k in range(m):
            e = np.zeros(m)
            e[k] = h
            H[:, k] = (fun(v + e)[1] - fun(v - e)[1]) / (2 * h)
        H = 0.5 * (H + H.T)
        step = -np.linalg.lstsq(H, gv, rcond=1e-10)[0]
        t = 1.0
        while t > 1e-4:
            fn, gn = fun(v + t * step)
            if fn <= fv:
                break
            t *= 0.5
        else:
            break
        v, fv, gv = v + t * step, fn, gn
        if np.max(np.abs(gv)) < 1e-14:
            break
    return v


def grad_fd(Mm, rotor, A, P, h: float = 1e-5) -> np.ndarray:
    """Central finite-difference gradient of F(A) = log|det A| - log det(M_m + A D A^T) on the pattern,
    in scaled gear ratios y_ij = A_ij sqrt(I_j / M_m,ii) (steps relative to the natural size of each entry)."""
    Mm = np.asarray(Mm, float)
    rotor = np.asarray(rotor, float)
    scale = np.sqrt(np.diag(Mm))[:, None] / np.sqrt(rotor)[None, :]  # dA_ij = scale_ij dy_ij

    def F(A):
        sa, la = np.linalg.slogdet(A)
        sm, lm = np.linalg.slogdet(Mm + (A * rotor[None, :]) @ A.T)
        return la - lm

    g = np.zeros_like(A)
    for i, j in zip(*np.nonzero(P)):
        E = np.zeros_like(A)
        E[i, j] = h * scale[i, j]
        g[i, j] = (F(A + E) - F(A - E)) / (2 * h)
    return g
