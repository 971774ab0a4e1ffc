"""One set of gear ratios for many postures: the paper optimizes at one posture only."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import _core
from ._arrays import as_float_array
from ._core import GearcapError
from .optimize import _check_options, _check_thorough, _scalar
from .patterns import pattern_array

__all__ = ["PostureResult", "optimize_over_postures", "log_score", "design_inputs", "OBJECTIVES"]

#: "mean_log": the weighted geometric-mean A.C.; "worst": the smallest A.C.; "worst_ratio": the smallest
#: A.C. over its own bound (eq. 42), i.e. how close to inertia-matched the design is at its worst posture
OBJECTIVES = ("mean_log", "worst", "worst_ratio")


def log_score(log_ac, objective: str, weights=None, log_bound=None):
    """The log of a design's objective from its log A.C. at each posture (last axis): the weighted mean
    of log A.C. for "mean_log", the smallest log A.C. for "worst", the smallest log(A.C./bound) for
    "worst_ratio" (``log_bound``: each posture's log of eq. 42). In log space: SI robots' A.C. under-
    and overflows."""
    log_ac = np.asarray(log_ac, float)
    if objective == "worst":
        return np.min(log_ac, axis=-1)
    if objective == "worst_ratio":
        return np.min(log_ac - np.asarray(log_bound, float), axis=-1)
    k = log_ac.shape[-1]
    w = np.ones(k) if weights is None else as_float_array(weights, "weights", min_ndim=1, what=f"({k},) weights")
    if w.shape != (k,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:
        raise GearcapError(f"weights: expected {k} finite non-negative weights, not all zero; got {w.tolist()}")
    return log_ac @ (w / w.sum())


def design_inputs(Mm, JtWJ, objective, weights, n: int | None = None, match: str = ""):
    """Mm and JtWJ of a one-design question (catalog, limits, motors): (n, n) for one posture or (K, n, n)
    for K, checked with ``objective`` / ``weights``; returns (Mm, JtWJ, several postures?). ``n``: the size
    they must have (``match`` names what fixes it, e.g. "A"), else Mm's."""
    mm = as_float_array(Mm, "Mm", min_ndim=2, what="an (n, n) or (K, n, n) array")
    jj = as_float_array(JtWJ, "JtWJ", min_ndim=2, what="an (n, n) or (K, n, n) array")
    n = mm.shape[-1] if n is None else n
    for arr, nm in ((mm, "Mm"), (jj, "JtWJ")):
        if arr.ndim not in (2, 3) or arr.shape[-2:] != (n, n):
            raise GearcapError(f"{nm}: expected shape ({n}, {n}) or (K, {n}, {n}){f' to match {match}' if match else ''}; "
                               f"got {arr.shape}")
    multi = mm.ndim == 3 or jj.ndim == 3
    if objective not in OBJECTIVES:
        raise GearcapError(f"objective: expected one of {', '.join(OBJECTIVES)}; got {objective!r}")
    if not multi and (weights is not None or objective != "mean_log"):
        given = "weights" if weights is not None else "objective"
        raise GearcapError(f"{given}: needs several postures (Mm or JtWJ of shape (K, {n}, {n})); one posture "
                           "maximizes its A.C.")
    if weights is not None and objective != "mean_log":
        raise GearcapError(f"weights: only used by objective='mean_log' ({objective!r} maximizes the smallest value)")
    return mm, jj, multi


def posture_weights(weights, k: int) -> np.ndarray:
    """The (K,) posture weights of the mean_log objective (ones for None), each finite and > 0."""
    if weights is None:
        return np.ones(k)
    wts = as_float_array(weights, "weights", what="a (K,) array of posture weights")
    if wts.shape != (k,):
        raise GearcapError(f"weights: expected shape ({k},) to match the K = {k} postures of Mm; got {wts.shape}")
    if not np.all(np.isfinite(wts)) or not np.all(wts > 0):
        raise GearcapError("weights: expected finite values > 0")
    return wts


@dataclass(frozen=True)
class PostureResult:
    """One design per batch element, evaluated at each of its K postures.

    ``objective`` is the weighted mean of log A.C. ("mean_log"), the smallest A.C. ("worst") or the
    smallest A.C./bound ("worst_ratio");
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
    ``objective="worst"`` maximises min_k A.C._k exactly (a log-barrier path to the max-min optimum);
    ``objective="worst_ratio"`` maximises min_k A.C._k / bound_k (eq. 42), so that a posture near a
    singularity (small A.C. whatever the gearing) does not decide the design; ``objective`` is then
    that smallest ratio.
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
    if weights is not None and objective != "mean_log":
        # the max-min objective has no weights; ignoring them would answer another question than asked
        raise GearcapError(f"weights: only used by objective='mean_log' ({objective!r} maximizes the smallest value)")
    wts = posture_weights(weights, k)
    p = pattern_array(pattern, mm.shape[-1])
    shift = None
    if objective == "worst_ratio":
        j, shift = _equal_bounds(mm, j)
    d = _core.optimize_postures(
        mm, j, r, p, [float(v) for v in wts], "worst" if objective == "worst_ratio" else objective, w, tol=tol,
        max_iter=max_iter, raise_errors=(errors == "raise"), thorough=thorough,
    )
    log_ac, log_bound = d["log_ac"], d["log_bound"]
    objective_value = d["objective"]
    if shift is not None:  # back to the user's J^T W_x J: A.C. and bound move together
        log_ac, log_bound = log_ac - shift, log_bound - shift
        with np.errstate(invalid="ignore"):
            objective_value = np.exp(np.min(log_ac - log_bound, axis=-1))
    status = d["status"].astype(np.int64)
    return PostureResult(
        A=d["A"],
        objective=_scalar(objective_value),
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


def _equal_bounds(mm: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """J^T W_x J scaled per posture so that every posture of a batch element has the same bound (eq. 42),
    and the shift of log A.C. (and log bound) that the scaling causes, (..., K).

    A.C._k and its bound both scale with sqrt(det J^T W_x J_k), so their ratio does not depend on it:
    with equal bounds, the max-min of A.C. is the max-min of the ratio, which the "worst" solver finds.
    The bound's other factors (W_phi, the rotor inertias) are the same at every posture. Invalid postures
    keep a shift of 0 (the solver reports them as it would).
    """
    n = mm.shape[-1]
    jb = np.broadcast_to(j, np.broadcast_shapes(j.shape, mm.shape))
    with np.errstate(all="ignore"):
        sj, lj = np.linalg.slogdet(jb)
        sm, lm = np.linalg.slogdet(mm)
        half = 0.5 * (lj - lm)
        ok = (sj > 0) & (sm > 0) & np.isfinite(half)
        half = np.where(ok, half, 0.0)
        mean = half.sum(axis=-1, keepdims=True) / np.maximum(ok.sum(axis=-1, keepdims=True), 1)
        shift = np.where(ok, mean - half, 0.0)  # log bound_k + shift_k is the same for every valid k
    scaled = jb * np.exp(2.0 * shift / n)[..., None, None]
    return np.ascontiguousarray(scaled), shift
