"""A plain numpy reference for the acceleration capacity, written from the paper, not from gearcap.

Eq. (14) with eq. (22):

    A.C. = sqrt(det(J^T W_x J) det(A W_phi A^T)) / det(M_m + A diag(I) A^T)

and the bound, eq. (42) (with I_m^n = prod(I), eq. 23):

    A.C. <= 2^-n sqrt(det(J^T W_x J) det(W_phi) / (prod(I) det(M_m)))

Everything is evaluated in logarithms with ``np.linalg.slogdet`` (LAPACK LU), one matrix at a time,
with no cleverness beyond that. ``det(A W A^T)`` is taken as ``det(A)^2 det(W)`` (the same number;
see ERRATA.md: the literal product squares A's conditioning).

``log_ac_rowscaled`` is a second, overflow-proof variant for absurd gear ratios: with R = diag of
A's row norms, A = R A', M_m + A D A^T = R (R^-1 M_m R^-1 + A' D A'^T) R, so
log det M = 2 sum log r_i + log det(R^-1 M_m R^-1 + A' D A'^T) and log|det A| = sum log r_i + log|det A'|.
"""

from __future__ import annotations

import numpy as np


def _logdet_spd(M: np.ndarray) -> float:
    sign, ld = np.linalg.slogdet(M)
    if sign <= 0:
        raise ValueError("reference: matrix is not positive definite")
    return float(ld)


def log_ac(Mm, JtWJ, rotor, A, w_phi=None) -> float:
    """log A.C. for one mechanism and one structure matrix (-inf for singular A)."""
    Mm = np.asarray(Mm, float)
    JtWJ = np.asarray(JtWJ, float)
    rotor = np.asarray(rotor, float)
    A = np.asarray(A, float)
    n = A.shape[0]
    w = np.ones(n) if w_phi is None else np.asarray(w_phi, float)
    sa, lda = np.linalg.slogdet(A)
    if sa == 0:
        return -np.inf
    M = Mm + A @ np.diag(rotor) @ A.T
    return 0.5 * _logdet_spd(JtWJ) + float(lda) + 0.5 * float(np.sum(np.log(w))) - _logdet_spd(M)


def log_ac_rowscaled(Mm, JtWJ, rotor, A, w_phi=None) -> float:
    """log A.C. that survives gear ratios whose squares over- or underflow (see the module docstring).

    r_i = max(max_j |a_ij| sqrt(I_j), sqrt(M_m,ii)) rounded down to a power of two, so that every entry
    of R^-1 M_m R^-1 + A' D A'^T is at most about 1 in magnitude and its diagonal is about 1 or more.
    """
    Mm = np.asarray(Mm, float)
    A = np.asarray(A, float)
    rotor = np.asarray(rotor, float)
    n = A.shape[0]
    w = np.ones(n) if w_phi is None else np.asarray(w_phi, float)
    if np.any(np.all(A == 0, axis=1)) or np.any(np.all(A == 0, axis=0)):
        return -np.inf
    r = np.maximum(np.max(np.abs(A) * np.sqrt(rotor)[None, :], axis=1), np.sqrt(np.diag(Mm)))
    r = np.ldexp(1.0, np.frexp(r)[1] - 1)  # exact power-of-two scaling
    Ap = A / r[:, None]
    sa, lda = np.linalg.slogdet(Ap)
    if sa == 0:
        return -np.inf
    lr = np.log(r)
    with np.errstate(under="ignore"):
        Mp = Mm / r[:, None] / r[None, :] + Ap @ np.diag(rotor) @ Ap.T
    ld_m = 2.0 * lr.sum() + _logdet_spd(Mp)
    ld_a = lr.sum() + float(lda)
    return 0.5 * _logdet_spd(np.asarray(JtWJ, float)) + ld_a + 0.5 * float(np.sum(np.log(w))) - ld_m


def ac(Mm, JtWJ, rotor, A, w_phi=None) -> float:
    """A.C. itself (eq. 14)."""
    return float(np.exp(log_ac(Mm, JtWJ, rotor, A, w_phi)))


def ac_direct(Mm, JtWJ, rotor, A, w_phi=None) -> float:
    """Eq. (14) literally, with det(A W A^T) and np.linalg.det: only for small, tame cases."""
    A = np.asarray(A, float)
    n = A.shape[0]
    w = np.ones(n) if w_phi is None else np.asarray(w_phi, float)
    num = np.linalg.det(JtWJ) * np.linalg.det(A @ np.diag(w) @ A.T)
    return float(np.sqrt(num) / np.linalg.det(Mm + A @ np.diag(rotor) @ A.T))


def log_bound(Mm, JtWJ, rotor, w_phi=None) -> float:
    """log of eq. (42)."""
    rotor = np.asarray(rotor, float)
    n = rotor.shape[0]
    w = np.ones(n) if w_phi is None else np.asarray(w_phi, float)
    return (
        -n * np.log(2.0)
        + 0.5 * (_logdet_spd(np.asarray(JtWJ, float)) + float(np.sum(np.log(w))))
        - 0.5 * (float(np.sum(np.log(rotor))) + _logdet_spd(np.asarray(Mm, float)))
    )


def bound(Mm, JtWJ, rotor, w_phi=None) -> float:
    return float(np.exp(log_bound(Mm, JtWJ, rotor, w_phi)))


def batch(fn, out_shape, Mm, JtWJ, rotor, A=None, w_phi=None):
    """Applies a per-item reference function over numpy-broadcast batches, with an explicit loop."""
    out = np.empty(out_shape)
    Mm, JtWJ, rotor = (np.asarray(x, float) for x in (Mm, JtWJ, rotor))
    w = None if w_phi is None else np.asarray(w_phi, float)
    for idx in np.ndindex(*out_shape):

        def pick(x, core):
            if x is None:
                return None
            b = x.shape[: x.ndim - core]
            sub = idx[len(idx) - len(b):] if b else ()
            sub = tuple(0 if s == 1 else i for s, i in zip(b, sub))
            return x[sub]

        args = [pick(Mm, 2), pick(JtWJ, 2), pick(rotor, 1)]
        if A is not None:
            args.append(pick(np.asarray(A, float), 2))
        out[idx] = fn(*args, w_phi=pick(w, 1))
    return out


# --- random mechanisms ----------------------------------------------------------------------

def random_spd(rng: np.random.Generator, n: int, scale: float = 1.0, cond_floor: float = 0.1) -> np.ndarray:
    G = rng.normal(size=(n, n))
    M = G @ G.T + cond_floor * n * np.eye(n)
    d = np.exp(rng.uniform(-1.0, 1.0, size=n))  # a diagonal scaling: joints of different sizes
    M = d[:, None] * M * d[None, :]
    M = 0.5 * (M + M.T)
    return scale * M


def random_mechanism(rng: np.random.Generator, n: int):
    Mm = random_spd(rng, n, scale=float(np.exp(rng.uniform(-2, 3))))
    JtWJ = random_spd(rng, n, scale=float(np.exp(rng.uniform(-2, 3))))
    rotor = np.exp(rng.uniform(-4, 0, size=n))
    w = np.exp(rng.uniform(-1, 1, size=n))
    return Mm, JtWJ, rotor, w


def optimal_A(Mm: np.ndarray, rotor: np.ndarray, kind: str = "reverse_cholesky", rng=None) -> np.ndarray:
    """A structure matrix with A diag(I) A^T = M_m exactly in exact arithmetic (the bound's equality case).

    reverse_cholesky: the upper-triangular U with U U^T = M_m (the paper's eq. 54 generalised),
    cholesky: the lower-triangular factor, orthogonal: L Q for a random orthogonal Q.
    Each column j is divided by sqrt(I_j).
    """
    n = Mm.shape[0]
    if kind == "cholesky":
        F = np.linalg.cholesky(Mm)
    elif kind == "reverse_cholesky":
        P = np.eye(n)[::-1]
        F = P @ np.linalg.cholesky(P @ Mm @ P) @ P
    elif kind == "orthogonal":
        Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
        F = np.linalg.cholesky(Mm) @ Q
    else:
        raise ValueError(kind)
    return F / np.sqrt(rotor)[None, :]
