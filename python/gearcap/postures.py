"""One set of gear ratios for many postures: the paper optimizes at one posture only."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _core
from ._arrays import as_float_array
from ._core import GearcapError
from .optimize import _check_options, _check_thorough, _scalar
from .patterns import pattern_array

__all__ = ["PostureResult", "optimize_over_postures"]

OBJECTIVES = ("mean_log", "worst")


@dataclass(frozen=True)
class PostureResult:
    """One design per batch element, evaluated at each of its K postures.

    ``objective`` is the weighted mean of log A.C. ("mean_log") or the smallest A.C. ("worst");
    ``ac``, ``log_ac``, ``bound`` and ``ratio`` (each posture's A.C. over its own bound, eq. 42)
    have a trailing posture axis K; ``worst_posture`` is the index of the posture with the least A.C.
    """

    A: np.ndarray
    objective: np.ndarray
    ac: np.ndarray
    log_ac: np.ndarray
    bound: np.ndarray
    ratio: np.ndarray
    worst_posture: np.ndarray
    converged: np.ndarray
    iterations: np.ndarray
    grad_norm: np.ndarray
    status: np.ndarray


def optimize_over_postures(
    Mm,
    JtWJ,
    rotor_inertia,
    pattern,
    weights=None,
    objective="mean_log",
    w_phi=None,
    *,
    tol=1e-12,
    max_iter=100,
    errors="raise",
    thorough=False,
) -> PostureResult:
    """The structure matrix that is best over K postures at once.

    Mm and JtWJ are (K, n, n) or (..., K, n, n) (JtWJ may also be one (n, n) for all postures);
    rotor_inertia (..., n), pattern a name or (..., n, n), weights (K,) positive (default equal; mean_log only).
    ``objective="mean_log"`` maximises sum_k w_k log A.C._k (the geometric-mean capacity);
    ``objective="worst"`` maximises min_k A.C._k exactly (a log-barrier path to the max-min optimum).
    ``thorough=True`` also starts from each posture's thorough single-posture optimum
    (`gearcap.optimize`'s ``thorough``), after the default ones: never below the default.
    """
    tol, max_iter = _check_options(tol, max_iter, errors)
    thorough = _check_thorough(thorough)
    if objective not in OBJECTIVES:
        raise GearcapError(f"objective: expected one of {OBJECTIVES}; got {objective!r}")
    mm = as_float_array(Mm, "Mm", min_ndim=3, what="a (..., K, n, n) stack of postures")
    j = as_float_array(JtWJ, "JtWJ", min_ndim=2, what="a (..., K, n, n) stack or one (n, n) matrix")
    if j.ndim == 2:
        j = j[None]
    r = as_float_array(rotor_inertia, "rotor_inertia", min_ndim=1, what="an (..., n) array")
    w = None if w_phi is None else as_float_array(w_phi, "w_phi", min_ndim=1, what="an (..., n) array")
    k = mm.shape[-3]
    if weights is not None and objective == "worst":
        # the max-min objective has no weights; ignoring them would answer another question than asked
        raise GearcapError("weights: only used by objective='mean_log' ('worst' maximizes the smallest A.C.)")
    if weights is None:
        wts = np.ones(k)
    else:
        wts = as_float_array(weights, "weights", what="a (K,) array of posture weights")
        if wts.shape != (k,):
            raise GearcapError(f"weights: expected shape ({k},) to match the K = {k} postures of Mm; got {wts.shape}")
        if not np.all(np.isfinite(wts)) or not np.all(wts > 0):
            raise GearcapError("weights: expected finite values > 0")
    p = pattern_array(pattern, mm.shape[-1])
    d = _core.optimize_postures(
        mm, j, r, p, [float(v) for v in wts], objective, w, tol=tol, max_iter=max_iter, raise_errors=(errors == "raise"),
        thorough=thorough,
    )
    log_ac, log_bound = d["log_ac"], d["log_bound"]
    status = d["status"].astype(np.int64)
    return PostureResult(
        A=d["A"],
        objective=_scalar(d["objective"]),
        ac=np.exp(log_ac),
        log_ac=log_ac,
        bound=np.exp(log_bound),
        ratio=np.exp(log_ac - log_bound),
        worst_posture=_scalar(np.argmin(np.where(np.isnan(log_ac), np.inf, log_ac), axis=-1)),
        converged=_scalar(status == 0),
        iterations=_scalar(d["iterations"].astype(np.int64)),
        grad_norm=_scalar(d["grad_norm"]),
        status=_scalar(status),
    )
