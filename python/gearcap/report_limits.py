"""``gearcap optimize`` / ``evaluate`` with gear-ratio limits: each optimal design within [ratio_min, ratio_max].

`limit_results` turns every optimal design of a result into the best design whose gear ratios lie
within the config's limits (`gearcap.bounded_design`: A.C. for one posture, the config's posture
objective for several) and says which entries sit at a limit and what the
limits cost against the unlimited optimum. `render_limits` prints the table.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ._core import GearcapError
from .bounded import bounded_design, bounded_designs, limits_spec
from .config import Problem
from .report import _fmt_matrix, _fmt_num, _fmt_pattern, print_table
from .report_catalog import best_scored, rank_again, scored_design, top_designs

__all__ = ["limit_results", "render_limits", "limits_ranking", "limited_designs", "render_limits_top", "POOL", "POOL_MAXMIN",
           "POOL_BATCH"]

#: how many of a family's best patterns (by unlimited score) `gearcap enumerate` keeps as candidates for
#: its ranking within the limits (the mean: about 1 ms per pattern at n = 6; the max-min objectives'
#: barrier path: 0.01-0.2 s, so fewer), and how many it solves within the limits at a time
POOL = 2000
POOL_MAXMIN = 64
POOL_BATCH = 64


def limit_results(problem: Problem, designs: list[dict[str, Any]], log_bound) -> dict[str, Any]:
    """The limits section of a result: one entry per design of ``designs`` (same order)."""
    multi = problem.multi_posture
    objective = (problem.objective or "mean_log") if multi else "mean_log"
    kw = dict(ratio_max=problem.ratio_max, ratio_min=problem.ratio_min, objective=objective,
              weights=problem.posture_weights if objective == "mean_log" else None)
    As = [np.asarray(des["A"], float) for des in designs]
    try:  # all designs in one batch (each result as on its own); one that fails is retried alone to name it
        B, n = len(As), problem.n
        rot = np.broadcast_to(problem.rotor_inertia, (B, n))
        wp = None if problem.w_phi is None else np.broadcast_to(problem.w_phi, (B, n))
        found = bounded_designs(problem.Mm, problem.JtWJ, rot, np.stack(As), w_phi=wp, **kw) if As else []
    except GearcapError:
        found = [None] * len(As)
    out = []
    for des, A, res in zip(designs, As, found):
        try:
            if res is None:
                res = bounded_design(problem.Mm, problem.JtWJ, problem.rotor_inertia, A, w_phi=problem.w_phi, **kw)
        except GearcapError as exc:  # reported on its row; the rest stands
            out.append({"label": des["label"], "pattern": des["pattern"], "error": str(exc), "score": None})
            continue
        out.append({
            **scored_design(des, res, log_bound, multi),
            "at_upper": res.at_upper.astype(int).tolist(),
            "at_lower": res.at_lower.astype(int).tolist(),
            "converged": res.converged,
            "grad_norm": res.grad_norm,
            "runs": res.runs,
            "iterations": res.iterations,
        })
    return {
        "ratio_max": None if problem.ratio_max is None else limits_spec(problem.ratio_max),
        "ratio_min": None if problem.ratio_min is None else limits_spec(problem.ratio_min),
        "designs": out,
        "best": best_scored(out),
    }


def _describe(spec) -> str:
    if spec is None:
        return "none"
    if isinstance(spec, dict):
        return f"diagonal {_fmt_num(float(spec['diagonal']))}, off the diagonal {_fmt_num(float(spec['off_diagonal']))}"
    if isinstance(spec, list):
        return "per joint" if not isinstance(spec[0], list) else "per entry"
    return _fmt_num(float(spec))


def _held(d: dict) -> str:
    """The pattern as a grid (as in the pattern column) with the entries held at a limit marked: ^ at
    its ratio_max, v at its ratio_min, x inside, . not in the pattern (a list of (i, j) pairs wrapped
    over several lines and was hard to read against the matrix beside it)."""
    up, lo = np.asarray(d["at_upper"], bool), np.asarray(d["at_lower"], bool)
    free = np.asarray(d["pattern"], bool)
    grid = np.where(up, "^", np.where(lo, "v", np.where(free, "x", ".")))
    return "\n".join(" ".join(row) for row in grid)


_HELD = "at a limit\n(^ max, v min)"


def render_limits(result: dict, console) -> None:
    """The designs within the ratio limits against their unlimited optima."""
    from rich.table import Table

    lim = result["results"].get("limits")
    if not lim:
        return
    multi = "postures" in result["results"]
    what = result["results"]["postures"]["score"] if multi else "A.C."
    t = Table(title=f"gear ratios within limits (max {_describe(lim['ratio_max'])}; min {_describe(lim['ratio_min'])})",
              show_lines=True)
    for col, kw in (("design", {}), ("pattern", {"no_wrap": True}), ("structure matrix A", {"no_wrap": True}),
                    (what, {"justify": "right"}),
                    ("vs unlimited\n" + ("lowest A.C./bound" if multi else "A.C./bound"), {"justify": "right"}),
                    (_HELD, {"no_wrap": True}), ("", {})):
        t.add_column(col, **kw)
    for k, d in enumerate(lim["designs"]):
        if d.get("error"):
            t.add_row(f"limited, {d['label']}", _fmt_pattern(d["pattern"]), "", "", "", "", f"[red]{d['error']}[/red]")
            continue
        flag = "[bold green]best[/bold green]" if k == lim["best"] else ""
        if not d["converged"]:
            flag += "\n[yellow]not converged[/yellow]"
        t.add_row(f"limited, {d['label']}", _fmt_pattern(d["pattern"]), _fmt_matrix(d["A"]), _fmt_num(d["score"]),
                  f"{-100 * d['loss']:+.3f} %\n{np.min(d['ratio']):.6f}", _held(d), flag)
    print_table(console, t)


def _superset_bound(problem: Problem, union: np.ndarray | None, core: np.ndarray | None, rows, limited, log_bound):
    """The limited score of ``union`` (every pattern of the family is a subset of it), where it bounds every
    pattern's limited score: where no entry a pattern may lack (``union`` outside ``core``, the entries
    every pattern has) has a floor, a pattern's box is the union's box with those entries held at 0, a
    subset (the signs are free in both). None where it does not bound them. Solved once, unless the union
    was examined already; at least the best limited score examined (a subset's design is the union's too)."""
    from .enumerate import pattern_id

    if union is None:
        return None
    lo = np.zeros((problem.n, problem.n)) if problem.ratio_min is None else np.asarray(problem.ratio_min, float)
    if np.any(lo[union & ~core] > 0):
        return None
    uid = pattern_id(union.astype(bool))
    got = [d["log_score"] for r, d in zip(rows, limited) if r["pattern_id"] == uid and d.get("score") is not None]
    if not got:
        found = limit_results(problem, top_designs(problem, [{"rank": 0, "pattern_id": uid}]), log_bound)["designs"]
        got = [d["log_score"] for d in found if d.get("score") is not None]
        if not got:
            return None
    best = max((d["log_score"] for d in limited if d.get("score") is not None), default=-np.inf)
    return max(got[0], best)


def _solve_batch(problem: Problem, index: int, rows: list[dict[str, Any]], log_bound):
    """One batch of `limits_ranking`'s candidates: their thorough designs and their designs within the
    limits. A plain function of its arguments, so that a Dask worker computes what this process would
    (``index``, the batch's position, names its task)."""
    found = top_designs(problem, rows)
    return found, limit_results(problem, found, log_bound)["designs"]


def limits_ranking(problem: Problem, pool: list[dict[str, Any]], top: int, patterns: int,
                   union: np.ndarray | None = None, core: np.ndarray | None = None, executor=None):
    """The limits section of ``gearcap enumerate``: the ``top`` best patterns of a family by their designs
    within the ratio limits. ``pool``: the family's best rows by unlimited score (`RankingSummary.top`,
    best first; ``patterns``: the family's size, so that a pool that holds every pattern is known to).

    A pattern's limited score is at most its unlimited one (the limits only take designs away), so the
    patterns are examined best-unlimited first, `POOL_BATCH` at a time (each optimized again with the
    thorough search, then within the limits), until the ``top``-th best limited score is at least the
    next pattern's unlimited score: no pattern not examined can enter the ranking, which is then
    exhaustive (relative to the optima found). ``union``, ``core``: (n, n) bool, the entries of the
    family's patterns together and those in every one; where the entries a pattern may lack have no floor,
    the union's own limited score bounds every pattern's too (`_superset_bound`), and the ranking is also
    exhaustive once the ``top``-th is at least that (the unlimited score bounds little where many patterns
    attain eq. (42), e.g. the upper family at n = 6). Otherwise (the pool ran out first) ``gap`` bounds, in
    log A.C., what a pattern not examined could have above the ``top``-th (the smaller of the two bounds).
    ``executor`` (a `gearcap.distributed.DaskExecutor`): the batches run on its workers, a few ahead of
    the one awaited; they are taken in order and the same stopping test is applied, so the result is the
    one computed here (batches solved ahead past the stop are dropped). Returns the section (its designs
    in limited order, at most ``top``), their ranking rows and their unlimited designs."""
    from .capacity import log_capacity_bound
    from .sweep import LocalExecutor

    log_bound = log_capacity_bound(problem.Mm, problem.JtWJ, problem.rotor_inertia, problem.w_phi)
    batches = ((k, pool[start:start + POOL_BATCH], log_bound) for k, start in enumerate(range(0, len(pool), POOL_BATCH)))
    results = (executor or LocalExecutor()).map(_solve_batch, problem, batches)
    try:
        examined, exhaustive, gap, cap, rows, designs, limited = _rank(problem, pool, top, patterns, union, core,
                                                                       results, log_bound)
    finally:
        results.close()  # (batches still in flight on a cluster are cancelled)
    return _section(problem, pool, top, patterns, examined, exhaustive, gap, cap, rows, designs, limited)


def _rank(problem, pool, top, patterns, union, core, results, log_bound):
    """`limits_ranking`'s loop: batches taken from ``results`` in order until the stopping test holds."""
    rows, designs, limited = [], [], []
    examined, exhaustive, gap = 0, False, None
    cap, capped = None, False  # the union's bound (`_superset_bound`), asked for once the top is full

    def log_unlimited(row) -> float:
        with np.errstate(divide="ignore", invalid="ignore"):
            return float(np.log(row["score"]))  # -inf or NaN where no design at all

    while True:
        got = sorted((d["log_score"] for d in limited if d.get("score") is not None), reverse=True)
        kth = got[top - 1] if len(got) >= top else -np.inf
        if np.isfinite(kth):
            if not capped:
                cap, capped = _superset_bound(problem, union, core, rows, limited, log_bound), True
            elif cap is not None:
                cap = max(cap, got[0])
        if examined >= len(pool) and len(pool) >= patterns:
            exhaustive = True  # every pattern examined
            break
        # what a pattern not examined can score within the limits: at most its unlimited score, which is at
        # most the next row's (or, past the pool, its last row's), and at most the union's limited score
        rest = log_unlimited(pool[examined] if examined < len(pool) else pool[-1]) if pool else -np.inf
        if cap is not None:
            rest = min(rest, cap)
        if not rest > kth:  # also where the rest failed (score 0 or NaN)
            exhaustive = True
            break
        if examined >= len(pool):  # the candidates ran out first
            gap = max(0.0, rest - kth) if np.isfinite(kth) else None
            break
        batch = pool[examined:examined + POOL_BATCH]
        found, lim = next(results)
        limited += lim
        rows += batch
        designs += found
        examined += len(batch)
    return examined, exhaustive, gap, cap, rows, designs, limited


def _section(problem, pool, top, patterns, examined, exhaustive, gap, cap, rows, designs, limited):
    """`limits_ranking`'s result from what `_rank` examined."""
    section = rank_again({"designs": limited}, rows)
    keep = section["order"][:top]
    return ({
        "ratio_max": None if problem.ratio_max is None else limits_spec(problem.ratio_max),
        "ratio_min": None if problem.ratio_min is None else limits_spec(problem.ratio_min),
        "designs": [limited[k] for k in keep],
        "order": list(range(len(keep))),
        "best": 0 if keep and limited[keep[0]].get("score") is not None else None,
        "examined": examined,
        "patterns": patterns,
        "exhaustive": exhaustive,
        "gap": gap,
        # the union's limited score where it bounds the patterns' (`_superset_bound`), else None
        "union_score": None if cap is None else float(np.exp(cap)),
    }, [rows[k] for k in keep], [designs[k] for k in keep])


def limited_designs(section: dict[str, Any], designs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``designs`` with each A replaced by its design within the limits (kept where that failed)."""
    return [des if d.get("error") else {**des, "A": d["A"]} for des, d in zip(designs, section["designs"])]


def render_limits_top(lim: dict[str, Any], score_name: str, console) -> None:
    """The ranked patterns again, by their designs within the ratio limits."""
    from rich.table import Table

    t = Table(title=f"the top patterns within the ratio limits (max {_describe(lim['ratio_max'])}; min "
                    f"{_describe(lim['ratio_min'])}), ranked by their limited designs", show_lines=True)
    # (no bits column: the matrix shows the pattern, and 36 bits at n = 6 pushed the scores off the table)
    for col, kw in (("limited\nrank", {"justify": "right"}), ("rank", {"justify": "right"}), ("pattern id", {"justify": "right"}),
                    ("structure matrix A", {"no_wrap": True}), (score_name, {"justify": "right"}),
                    ("vs unlimited", {"justify": "right"}), (_HELD, {"no_wrap": True})):
        t.add_column(col, **kw)
    for pos, k in enumerate(lim["order"]):
        d = lim["designs"][k]
        if d.get("error"):
            t.add_row(str(pos + 1), str(d["rank"]), str(d["pattern_id"]), _fmt_pattern(d["pattern"]), "", "",
                      f"[red]{d['error']}[/red]")
            continue
        t.add_row(str(pos + 1), str(d["rank"]), str(d["pattern_id"]), _fmt_matrix(d["A"]), _fmt_num(d["score"]),
                  f"{-100 * d['loss']:+.3f} %", _held(d))
    print_table(console, t)
    if "examined" in lim:
        union = lim.get("union_score")
        why = f"each pattern's unlimited {score_name} bounds its limited one" + (
            f", and so does the limited {score_name} of the family's union of entries, {_fmt_num(union)}, where no "
            "entry a pattern may lack has a floor" if union is not None else "")
        how = (f"no other pattern can rank among them ({why})"
               if lim["exhaustive"] else
               f"not exhaustive: a pattern not examined could lie up to {100 * math.expm1(lim['gap'] or math.inf):.3g} % "
               f"above the last one shown ({why}; --limits-pool {lim['patterns']} examines every pattern)")
        console.print(f"{lim['examined']} of {lim['patterns']} patterns solved within the limits, best unlimited first; {how}",
                      highlight=False)
