"""``gearcap optimize`` / ``evaluate`` for a config with several postures: one design for all of them.

`posture_results` optimizes each pattern with `gearcap.optimize_over_postures` (the config's
objective and weights) and reports, per design, its score (the weighted geometric-mean A.C. for
"mean_log", the smallest A.C. for "worst", the smallest A.C./bound for "worst_ratio"), its A.C.
and ratio to the bound (eq. 42) at every posture, and what the compromise costs: each posture's
A.C. against the best design of the same pattern for that posture alone. `render_postures` prints
it. Every A.C. is re-evaluated from the reported A with eq. (14), in log space (SI robots'
determinants under- and overflow).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .capacity import log_acceleration_capacity, log_capacity_bound, reflected_inertia
from .config import Problem
from .postures import log_score, optimize_over_postures
from .report import _flags, _fmt_matrix, _fmt_num, _fmt_pattern, _footer, _motor_rows, best_design, print_table

__all__ = ["posture_results", "render_postures", "score", "SCORE_NAMES", "MAX_POSTURE_ROWS"]

#: what the score of each objective is
SCORE_NAMES = {"mean_log": "geometric-mean A.C.", "worst": "smallest A.C.", "worst_ratio": "smallest A.C./bound"}
#: rows of the per-posture table on a terminal (all postures are in --json / --out)
MAX_POSTURE_ROWS = 20


def score(log_ac, objective: str, weights=None, log_bound=None):
    """The objective of a design from its log A.C. at each posture (last axis): exp(weighted mean of
    log A.C.) for "mean_log", the smallest A.C. for "worst", the smallest A.C./bound for "worst_ratio"
    (``log_bound``: each posture's log of eq. 42)."""
    return np.exp(log_score(log_ac, objective, weights, log_bound))


def _log_ac(problem: Problem, A: np.ndarray) -> np.ndarray:
    return np.asarray(log_acceleration_capacity(problem.Mm, problem.JtWJ, problem.rotor_inertia, A, problem.w_phi), float)


def _evaluated(problem: Problem, A: np.ndarray, log_bound: np.ndarray) -> dict[str, Any]:
    """A design's numbers at every posture (eq. 14 from A) and its score."""
    lac = _log_ac(problem, A)
    return {
        "A": A.tolist(),
        "pattern": (A != 0).astype(int).tolist(),
        "M_r": np.asarray(reflected_inertia(A, problem.rotor_inertia)).tolist(),
        "score": float(score(lac, problem.objective, problem.posture_weights, log_bound)),
        "ac": np.exp(lac).tolist(),
        "log_ac": lac.tolist(),
        "ratio": np.exp(lac - log_bound).tolist(),
        "worst_posture": int(np.argmin(lac - log_bound)),
    }


def posture_results(problem: Problem, command: str, todo: list[tuple[str, np.ndarray]], optimize) -> dict[str, Any]:
    """The ``results`` section for a multi-posture problem (see the module docstring)."""
    mm, jj, rot, wp = problem.Mm, problem.JtWJ, problem.rotor_inertia, problem.w_phi
    log_bound = np.asarray(log_capacity_bound(mm, jj, rot, wp), float)
    as_built = None
    if problem.as_built is not None:
        as_built = _evaluated(problem, problem.as_built, log_bound)
    designs = []
    for lab, p in todo:
        res = optimize_over_postures(mm, jj, rot, p, weights=problem.posture_weights, objective=problem.objective, w_phi=wp,
                                thorough=True)
        d = {"label": lab, **_evaluated(problem, np.asarray(res.A, float), log_bound)}
        d["pattern"] = p.astype(int).tolist()
        # what one design for all postures costs: each posture's own optimum for this pattern
        own = optimize(mm, jj, rot, p, wp, thorough=True, errors="nan")
        own_lac = np.asarray(own.log_ac, float)
        d["own_optimum_ac"] = np.exp(own_lac).tolist()
        d["share_of_own_optimum"] = np.exp(np.asarray(d["log_ac"]) - own_lac).tolist()
        d["converged"] = bool(np.asarray(res.converged).reshape(-1)[0])
        d["iterations"] = int(np.asarray(res.iterations).reshape(-1)[0])
        d["grad_norm"] = float(np.asarray(res.grad_norm).reshape(-1)[0])
        d["status"] = int(np.asarray(res.status).reshape(-1)[0])
        designs.append(d)
    best = best_design([d["score"] for d in designs], [p for _, p in todo])
    results: dict[str, Any] = {
        "n": problem.n,
        "postures": {"count": problem.postures, "names": list(problem.posture_names), "objective": problem.objective,
                     "score": SCORE_NAMES[problem.objective],
                     "weights": None if problem.posture_weights is None else problem.posture_weights.tolist()},
        "bound": np.exp(log_bound).tolist(),
        "log_bound": log_bound.tolist(),
        "as_built": as_built,
        "designs": designs,
        "best": best,
        "search": "thorough",
    }
    if command == "evaluate":
        results["own_pattern"] = 0
        if as_built is not None and designs and as_built["score"] > 0:
            results["gain_own_pattern"] = designs[0]["score"] / as_built["score"] - 1.0
            results["gain_best_pattern"] = designs[best]["score"] / as_built["score"] - 1.0
    return results


def _rows_shown(r: dict) -> list[int]:
    """Posture rows for the terminal: all of them, or the MAX_POSTURE_ROWS where the best design is
    lowest against the bound (in posture order)."""
    K = r["postures"]["count"]
    if r["best"] is None:
        return list(range(min(K, MAX_POSTURE_ROWS)))
    if K <= MAX_POSTURE_ROWS:
        return list(range(K))
    ratio = np.asarray(r["designs"][r["best"]]["ratio"], float)
    return sorted(np.argsort(ratio, kind="stable")[:MAX_POSTURE_ROWS].tolist())


def render_postures(result: dict, console) -> None:
    """Print a multi-posture result: the designs with their scores, then a table per posture."""
    from rich.table import Table

    r = result["results"]
    post = r["postures"]
    names = post["names"]
    console.print(f"[bold]{result['name']}[/bold]  (n = {r['n']}, {post['count']} postures, objective {post['objective']}, "
                  f"gearcap {result['gearcap_version']}, {result['command']})")

    t = Table(title=f"mechanism at {post['count']} postures (matrices in --json / --out)", show_lines=True)
    t.add_column("quantity")
    t.add_column("value")
    t.add_row("postures", ", ".join(names) if len(names) <= 12 else f"{', '.join(names[:12])}, ... ({len(names)} in all)")
    t.add_row("objective", f"{post['objective']}: one design maximizing the {post['score']} over the postures")
    if post.get("weights"):
        t.add_row("weights", "  ".join(_fmt_num(v) for v in post["weights"][:12]) + (" ..." if len(post["weights"]) > 12 else ""))
    _motor_rows(t, result["inputs"])
    print_table(console, t)

    d = Table(title="designs (one structure matrix for all postures)", show_lines=True)
    for col, kw in (("design", {}), ("pattern", {"no_wrap": True}), ("structure matrix A", {"no_wrap": True}),
                    (post["score"], {"justify": "right"}), ("lowest A.C./bound (posture)", {"justify": "right"}), ("", {})):
        d.add_column(col, **kw)
    ab = r["as_built"]
    if ab is not None:
        d.add_row("as built", _fmt_pattern(ab["pattern"]), _fmt_matrix(ab["A"]), _fmt_num(ab["score"]),
                  f"{ab['ratio'][ab['worst_posture']]:.6f} ({names[ab['worst_posture']]})", "")
    for k, des in enumerate(r["designs"]):
        w = des["worst_posture"]
        d.add_row(f"optimal, {des['label']}", _fmt_pattern(des["pattern"]), _fmt_matrix(des["A"]), _fmt_num(des["score"]),
                  f"{des['ratio'][w]:.6f} ({names[w]})", "\n".join(_flags(des, k == r["best"], per_posture=True)))
    print_table(console, d)

    rows = _rows_shown(r)
    pt = Table(title="A.C./bound at each posture" + ("" if len(rows) == post["count"] else
               f" ({len(rows)} of {post['count']}: where the best design is lowest)"))
    pt.add_column("posture")
    pt.add_column("bound (eq. 42)", justify="right")
    if ab is not None:
        pt.add_column("as built", justify="right")
    for des in r["designs"]:
        pt.add_column(des["label"], justify="right")
    if r["best"] is not None:
        pt.add_column(f"best ({r['designs'][r['best']]['label']}) / its optimum for this posture alone", justify="right")
    for k in rows:
        cells = [names[k], _fmt_num(r["bound"][k])]
        if ab is not None:
            cells.append(f"{ab['ratio'][k]:.6f}")
        cells += [f"{des['ratio'][k]:.6f}" for des in r["designs"]]
        if r["best"] is not None:
            cells.append(f"{r['designs'][r['best']]['share_of_own_optimum'][k]:.6f}")
        pt.add_row(*cells)
    print_table(console, pt)
    _footer(result, console, post["score"])
