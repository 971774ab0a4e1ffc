"""Optimal gear ratios for any gearing pattern, in batches (Rust Newton solver)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from . import _core
from ._arrays import as_float_array
from ._core import GearcapError
from .patterns import pattern_array

__all__ = ["STATUS", "OptimizeResult", "optimize"]

#: Status codes of `OptimizeResult.status`.
STATUS = {
    0: "ok: converged",
    1: "max_iter: not converged within max_iter iterations",
    2: "stalled: the line search could not improve further before convergence",
    3: "invalid mechanism: Mm, JtWJ, rotor_inertia or w_phi is not valid for this instance",
    4: "invalid pattern: entries must be 0/1 or boolean",
    5: "structurally singular pattern: every A with it is singular (A.C. = 0)",
    6: "numerical failure",
}


def _scalar(x):
    return x.item() if isinstance(x, np.ndarray) and x.ndim == 0 else x


@dataclass(frozen=True)
class OptimizeResult:
    """Optimal designs, arrays of the broadcast batch shape (Python scalars for one instance).

    A is sign-canonical (largest-magnitude entry of each column positive). ``ratio`` is ac/bound;
    ``attains_bound`` is ratio >= 1 - 1e-9; ``unique`` is False where the optimum is a family
    (e.g. a dense pattern). ``grad_norm`` is the infinity norm of the gradient of log A.C. in the
    scaled gear ratios y_ij = A_ij sqrt(I_j / M_m,ii). ``status`` codes are in ``gearcap.STATUS``.
    """

    A: np.ndarray
    M_r: np.ndarray
    ac: np.ndarray
    log_ac: np.ndarray
    bound: np.ndarray
    ratio: np.ndarray
    attains_bound: np.ndarray
    unique: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    grad_norm: np.ndarray
    status: np.ndarray

    @property
    def shape(self) -> tuple:
        return np.shape(self.ac)

    def status_message(self, index=()) -> str:
        return STATUS[int(np.asarray(self.status)[index])]


def _result_from(d: dict) -> OptimizeResult:
    # every column comes from Rust in its final dtype (f64, bool, int64): no copies here
    return OptimizeResult(
        A=d["A"],
        M_r=d["M_r"],
        **{k: _scalar(d[k]) for k in ("ac", "log_ac", "bound", "ratio", "grad_norm", "converged",
                                      "attains_bound", "unique", "iterations", "status")},
    )


def _check_options(tol, max_iter, errors):
    if errors not in ("raise", "nan"):
        raise GearcapError(f"errors: expected 'raise' or 'nan'; got {errors!r}")
    try:
        tol = float(tol)
    except (TypeError, ValueError):
        raise GearcapError(f"tol: expected a float in (0, 1); got {tol!r}") from None
    if not (0.0 < tol < 1.0):
        raise GearcapError(f"tol: expected a float in (0, 1); got {tol!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or not (0 <= max_iter < 2**32):
        raise GearcapError(f"max_iter: expected an integer in [0, 2**32); got {max_iter!r}")
    return tol, int(max_iter)


def _check_thorough(thorough) -> bool:
    if not isinstance(thorough, (bool, np.bool_)):
        raise GearcapError(f"thorough: expected True or False; got {thorough!r}")
    return bool(thorough)


def _mechanism(Mm, JtWJ, rotor_inertia, w_phi):
    mm = as_float_array(Mm, "Mm", min_ndim=2, what="an (..., n, n) array")
    j = as_float_array(JtWJ, "JtWJ", min_ndim=2, what="an (..., n, n) array")
    r = as_float_array(rotor_inertia, "rotor_inertia", min_ndim=1, what="an (..., n) array")
    w = None if w_phi is None else as_float_array(w_phi, "w_phi", min_ndim=1, what="an (..., n) array")
    return mm, j, r, w


def _warn_unconverged(res: OptimizeResult) -> None:
    conv = np.asarray(res.converged)
    bad = ~conv
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        code = int(np.asarray(res.status)[first] if conv.ndim else res.status)
        warnings.warn(
            f"gearcap.optimize: {int(bad.sum())} instance(s) did not converge (first at index {first}: {STATUS[code]}); "
            "their results are the best point found",
            RuntimeWarning,
            stacklevel=3,
        )


def optimize(Mm, JtWJ, rotor_inertia, pattern, w_phi=None, *, tol=1e-12, max_iter=100, errors="raise",
             thorough=False) -> OptimizeResult:
    """Gear ratios that maximise the acceleration capacity for a gearing pattern.

    Maximises F(A) = log|det A| - log det(M_m + A diag(I) A^T) over the free entries of A by a
    globalised Newton method in well-scaled variables, from the closed-form inertia match where the
    pattern admits M_r = M_m, and from the closed-form optimum of patterns that split into two
    blocks with a full triangle each (docs/solver.md). ``pattern`` is a name ("diagonal", "upper", "lower", "full",
    "cyclic") or a 0/1 / boolean array (..., n, n); all batch dimensions broadcast.

    ``errors="raise"``: the first invalid element (bad mechanism, structurally singular pattern)
    raises `GearcapError` naming its index; instances that do not converge are returned flagged
    (``converged`` False, a RuntimeWarning). ``errors="nan"``: invalid or non-converged instances
    get NaN results and a status code; the rest of the batch is unaffected.

    ``thorough=True`` searches general patterns harder, for a designer's few instances: Newton runs
    from every rotation of every aligned start (2n on a cyclic band instead of n + 1) with the
    tight pruning radius, one instance at a time. It reaches the rare better maxima that the
    default search misses (the pinned cases in tests/test_optimize.py) at several times the cost;
    for sweeps keep the default.
    Patterns whose optimum is known in closed form (a full triangle, one entry per row and
    column) give the same result either way.
    """
    tol, max_iter = _check_options(tol, max_iter, errors)
    thorough = _check_thorough(thorough)
    mm, j, r, w = _mechanism(Mm, JtWJ, rotor_inertia, w_phi)
    p = pattern_array(pattern, mm.shape[-1])
    d = _core.optimize(mm, j, r, p, w, tol=tol, max_iter=max_iter, raise_errors=(errors == "raise"),
                       thorough=thorough)
    res = _result_from(d)
    if errors == "raise":
        _warn_unconverged(res)
    return res
