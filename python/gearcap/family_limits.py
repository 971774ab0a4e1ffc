"""A whole family of gearing patterns ranked by their designs within gear-ratio limits, from Python.

`rank_within_limits` is what ``gearcap enumerate`` prints with ``--ratio-max`` / ``--ratio-min``: the
family is swept without limits (`gearcap.sweep`), its best ``pool`` patterns are kept as candidates, and
`report_limits.limits_ranking` solves them within the limits best-unlimited first until no pattern left
can enter the ``top`` (a pattern's limited score is at most its unlimited one, and, where no entry a
pattern may lack has a floor, at most the limited score of the family's union of entries).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._arrays import as_float_array
from ._core import GearcapError
from .bounded import parse_limit_pair
from .enumerate import PatternFamily

__all__ = ["rank_within_limits", "family_union"]

_OBJECTIVES = ("mean_log", "worst", "worst_ratio")


def family_union(family: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(union, core): (n, n) bool, the entries of a named family's patterns together, and those in every
    one of them (the upper family: the upper triangle, and its diagonal; the general family: every entry,
    and none)."""
    if family == "upper":
        return np.triu(np.ones((n, n), bool)), np.eye(n, dtype=bool)
    return np.ones((n, n), bool), np.zeros((n, n), bool)


def rank_within_limits(Mm, JtWJ, rotor_inertia, family: str = "upper", *, ratio_max=None, ratio_min=None, w_phi=None,
                       objective: str | None = None, weights=None, top: int = 10, pool: int | None = None,
                       min_nonzeros: int | None = None, max_nonzeros: int | None = None, executor=None) -> dict[str, Any]:
    """The ``top`` best patterns of ``family`` ("upper" or "general", or a `PatternFamily`) by their designs
    within the limits.

    ``Mm``, ``JtWJ``: (n, n) for one posture, or (K, n, n) for one design over K postures with ``objective``
    ("mean_log" with ``weights``, "worst", "worst_ratio"). ``ratio_max`` / ``ratio_min``: as in
    `gearcap.bounded_design` (at least one). ``pool``: how many of the best patterns by unlimited score may
    be solved within the limits (default 2000; 64 for the max-min objectives). ``executor``: a
    `gearcap.distributed.DaskExecutor` for the sweep and the limited solves (the result is the local one).

    Returns a dict: ``designs`` (best first: each with ``pattern_id``, ``bits``, ``rank`` in the unlimited
    ranking, ``pattern``, ``A`` within the limits, ``score`` and ``log_score``, ``loss`` against the
    pattern's unlimited optimum, ``at_upper`` / ``at_lower``, ...), ``examined`` (patterns solved within the
    limits), ``patterns`` (the family's size), ``exhaustive`` (no pattern not examined can enter),
    ``gap`` (else: how much above the last design, in log score, one could lie) and ``union_score``.
    """
    from .config import Problem
    from .report_limits import POOL, POOL_MAXMIN, limits_ranking
    from .sweep import sweep

    mm = as_float_array(Mm, "Mm", min_ndim=2, what="an (n, n) or (K, n, n) link inertia matrix")
    jj = as_float_array(JtWJ, "JtWJ", min_ndim=2, what="an (n, n) or (K, n, n) matrix J^T W_x J")
    rot = as_float_array(rotor_inertia, "rotor_inertia", min_ndim=1, what="an (n,) array")
    n = int(mm.shape[-1])
    if objective is None and (mm.ndim != 2 or jj.ndim != 2):
        raise GearcapError("objective: several postures (Mm or JtWJ of shape (K, n, n)) need one of "
                           f"{', '.join(_OBJECTIVES)}; got None")
    if objective is not None and objective not in _OBJECTIVES:
        raise GearcapError(f"objective: expected one of {', '.join(_OBJECTIVES)} or None; got {objective!r}")
    if objective is not None:
        K = max(mm.shape[0] if mm.ndim == 3 else 1, jj.shape[0] if jj.ndim == 3 else 1)
        mm, jj = np.broadcast_to(mm, (K, n, n)).copy(), np.broadcast_to(jj, (K, n, n)).copy()
    if ratio_max is None and ratio_min is None:
        raise GearcapError("ratio_max, ratio_min: give at least one limit (without limits use gearcap.sweep)")
    hi, lo = parse_limit_pair(ratio_max, ratio_min, n)
    for v, name in ((top, "top"), (pool, "pool")):
        if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1):
            raise GearcapError(f"{name}: expected a positive integer; got {v!r}")
    fam = family if isinstance(family, PatternFamily) else PatternFamily(n, family, min_nonzeros, max_nonzeros)
    if fam.n != n:
        raise GearcapError(f"family: a family of n = {fam.n} for a mechanism of n = {n}")
    wp = None if w_phi is None else as_float_array(w_phi, "w_phi", min_ndim=1, what="an (n,) array")
    wts = None if weights is None else as_float_array(weights, "weights", min_ndim=1, what="a (K,) array")
    problem = Problem(name="", Mm=mm, JtWJ=jj, rotor_inertia=rot, w_phi=wp, objective=objective, posture_weights=wts,
                      ratio_max=None if ratio_max is None else hi, ratio_min=None if ratio_min is None else lo)
    maxmin = objective not in (None, "mean_log")
    kept = max(int(top), int(pool) if pool is not None else (POOL_MAXMIN if maxmin else POOL))
    summary = sweep(mm, jj, rot, fam, wp, postures_objective=objective, weights=wts, top=kept,
                    executor=executor).summary()
    union, core = family_union(fam.family, n)
    section, _, _ = limits_ranking(problem, summary.top, int(top), summary.patterns, union, core, executor)
    return section
