"""``gearcap optimize`` / ``evaluate`` with a gear-ratio catalog: each optimal design made buildable.

`catalog_results` turns every optimal design of a result into the best design whose gear ratios are
catalog values (`gearcap.catalog.catalog_design`, the same objective as the designs: A.C. for one
posture, the config's objective for several) and compares it with the continuous optimum and with
rounding each ratio to its nearest catalog value. `render_catalog` prints the table.
`catalog_top` / `render_catalog_top` do the same for the best patterns of ``gearcap enumerate`` and
rank them again by their catalog designs (the best pattern with exact ratios need not be the best
one with the ratios one can buy).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._core import GearcapError
from .catalog import catalog_design, catalog_spec
from .config import Problem
from .report import _fmt_matrix, _fmt_num, _fmt_pattern, best_design, print_table

__all__ = ["catalog_results", "render_catalog", "catalog_top", "render_catalog_top", "top_designs", "rank_again", "scored_design", "best_scored"]


def catalog_results(problem: Problem, designs: list[dict[str, Any]], log_bound) -> dict[str, Any]:
    """The catalog section of a result: one entry per design of ``designs`` (same order)."""
    multi = problem.multi_posture
    objective = problem.objective or "mean_log"
    catalog = _within_limits(problem)
    out = []
    for des in designs:
        A = np.asarray(des["A"], float)
        if des.get("error"):  # e.g. no design within the ratio limits
            out.append({"label": des["label"], "pattern": des["pattern"], "error": des["error"], "score": None})
            continue
        try:
            res = catalog_design(problem.Mm, problem.JtWJ, problem.rotor_inertia, A, catalog, problem.w_phi,
                                 objective=objective, weights=problem.posture_weights, neighbors=problem.catalog_neighbors)
        except GearcapError as exc:  # e.g. every candidate A singular: reported on its row, the rest stands
            out.append({"label": des["label"], "pattern": des["pattern"], "error": str(exc), "score": None})
            continue
        out.append({
            **scored_design(des, res, log_bound, multi),
            "nearest": {"A": res.A_nearest.tolist(), "score": float(np.exp(res.log_score_nearest))},
            "gain_over_nearest": res.gain_over_nearest,
            "search": res.search,
            "candidates": list(res.candidates),
            "evaluated": res.evaluated,
        })
    return {"ratios": catalog_spec(problem.catalog), "neighbors": problem.catalog_neighbors, "designs": out,
            "best": best_scored(out)}


def scored_design(des: dict[str, Any], res, log_bound, multi: bool) -> dict[str, Any]:
    """The keys a derived design (a `CatalogResult` or `BoundedResult` ``res`` made from the result design
    ``des``) shares in a result: label, pattern, A, score and log_score, ac and ratio (per posture with
    several), continuous_score and loss."""
    lac = np.asarray(res.log_ac, float)
    ratio = np.exp(lac - np.asarray(log_bound, float))
    return {
        "label": des["label"],
        "pattern": des["pattern"],
        "A": res.A.tolist(),
        "score": float(np.exp(res.log_score)),
        "log_score": res.log_score,
        "ac": np.exp(lac).tolist() if multi else float(np.exp(lac)),
        "ratio": ratio.tolist() if multi else float(ratio),
        "continuous_score": float(np.exp(res.log_score_continuous)),
        "loss": res.loss,
    }


def best_scored(designs: list[dict[str, Any]]) -> int | None:
    """`best_design` over derived designs whose rows may be errors (score None)."""
    if all(d["score"] is None for d in designs):
        return None
    return best_design([np.nan if d["score"] is None else d["score"] for d in designs], [np.asarray(d["pattern"]) for d in designs])


def _within_limits(problem: Problem):
    """The catalog, without the ratios outside [ratio_min, ratio_max] (per entry) when the config has limits."""
    if problem.ratio_max is None and problem.ratio_min is None:
        return problem.catalog
    n = problem.n
    hi = np.full((n, n), np.inf) if problem.ratio_max is None else problem.ratio_max
    lo = np.zeros((n, n)) if problem.ratio_min is None else problem.ratio_min
    return [[c[(c >= lo[i, j]) & (c <= hi[i, j])] for j, c in enumerate(row)] for i, row in enumerate(problem.catalog)]


def _describe(spec) -> str:
    """A catalog (`catalog_spec` form) in a table title."""
    def nums(v):
        return ", ".join(_fmt_num(x) for x in v) or "none"

    if isinstance(spec, dict):
        return f"diagonal {nums(spec.get('diagonal', []))}; off the diagonal {nums(spec.get('off_diagonal', []))}"
    if spec and isinstance(spec[0], list):
        return "one list per joint" if not (spec[0] and isinstance(spec[0][0], list)) else "one list per entry"
    return nums(spec)


def render_catalog(result: dict, console) -> None:
    """The catalog designs against their continuous optima and the nearest rounding."""
    from rich.table import Table

    cat = result["results"].get("catalog")
    if not cat:
        return
    multi = "postures" in result["results"]
    what = result["results"]["postures"]["score"] if multi else "A.C."
    shown = _describe(cat["ratios"])
    per = "all" if cat["neighbors"] is None else f"{cat['neighbors']} on each side of the optimum"
    t = Table(title=f"designs with catalog ratios ({shown}; tried: {per})", show_lines=True)
    for col, kw in (("design", {}), ("pattern", {"no_wrap": True}), ("structure matrix A", {"no_wrap": True}),
                    (what, {"justify": "right"}),
                    ("vs continuous\n" + ("lowest A.C./bound" if multi else "A.C./bound"), {"justify": "right"}),
                    ("nearest rounding", {"justify": "right"}), ("search", {}), ("", {})):
        t.add_column(col, **kw)
    for k, des in enumerate(cat["designs"]):
        if des.get("error"):
            t.add_row(f"catalog, {des['label']}", _fmt_pattern(des["pattern"]), "", "", "", "", "", f"[red]{des['error']}[/red]")
            continue
        near = des["nearest"]
        t.add_row(f"catalog, {des['label']}", _fmt_pattern(des["pattern"]), _fmt_matrix(des["A"]), _fmt_num(des["score"]),
                  f"{-100 * des['loss']:+.3f} %\n{np.min(des['ratio']):.6f}",
                  f"{_fmt_num(near['score'])}\n({100 * des['gain_over_nearest']:+.3f} % by searching)",
                  f"{des['search']}\n{des['evaluated']} designs", "[bold green]best[/bold green]" if k == cat["best"] else "")
    print_table(console, t)


def top_designs(problem: Problem, top: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each ranked pattern of ``top`` (rows of `RankingSummary.top`) optimized again with the thorough
    search (one design for all postures when there are several), as result designs (label, pattern, A)."""
    from .enumerate import pattern_from_id
    from .optimize import optimize
    from .postures import optimize_over_postures

    mm, jj, rot, wp = problem.Mm, problem.JtWJ, problem.rotor_inertia, problem.w_phi
    if not top:
        return []
    # one batch: the thorough search solves every instance on its own, so the results are those of one by one
    Ps = np.stack([pattern_from_id(row["pattern_id"], problem.n) for row in top])
    if problem.multi_posture:
        res = optimize_over_postures(mm, jj, rot, Ps, weights=problem.posture_weights, objective=problem.objective,
                                     w_phi=wp, thorough=True)
    else:
        res = optimize(mm, jj, rot, Ps, wp, thorough=True)
    As = np.asarray(res.A, float).reshape(len(top), problem.n, problem.n)
    return [{"label": f"rank {row['rank']} (id {row['pattern_id']})", "pattern": P.astype(int).tolist(), "A": A.tolist()}
            for row, P, A in zip(top, Ps, As)]


def rank_again(section: dict[str, Any], top: list[dict[str, Any]]) -> dict[str, Any]:
    """``section`` (a catalog or limits section over the ``top`` patterns) with each design's rank, id and
    bits, and ``order``: by score (in log space); ties (1e-9) to fewer gear ratios, then the continuous rank."""
    for des, row in zip(section["designs"], top):
        des["rank"], des["pattern_id"], des["bits"] = row["rank"], row["pattern_id"], row["bits"]
    key = [(np.inf if d["score"] is None else -round(d["log_score"] * 1e9), int(np.count_nonzero(d["pattern"])), d["rank"])
           for d in section["designs"]]
    section["order"] = sorted(range(len(key)), key=lambda k: key[k])
    return section


def catalog_top(problem: Problem, top: list[dict[str, Any]], designs: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """The catalog section for ``gearcap enumerate``: each ranked pattern of ``top`` optimized again
    (`top_designs`, or ``designs`` when given: e.g. the designs within the ratio limits), then made of
    catalog ratios; ``order`` ranks them by the catalog designs."""
    from .capacity import log_capacity_bound

    if designs is None:
        designs = top_designs(problem, top)
    out = catalog_results(problem, designs, log_capacity_bound(problem.Mm, problem.JtWJ, problem.rotor_inertia, problem.w_phi))
    return rank_again(out, top)


def render_catalog_top(cat: dict[str, Any], score_name: str, console) -> None:
    """The ranked patterns again, by their catalog designs."""
    from rich.table import Table

    shown = _describe(cat["ratios"])
    t = Table(title=f"the top patterns with catalog ratios ({shown}), ranked by their catalog designs", show_lines=True)
    # (no bits column: the matrix shows the pattern; see render_limits_top)
    for col, kw in (("catalog\nrank", {"justify": "right"}), ("rank", {"justify": "right"}), ("pattern id", {"justify": "right"}),
                    ("structure matrix A", {"no_wrap": True}), (score_name, {"justify": "right"}),
                    ("vs continuous", {"justify": "right"}), ("vs nearest\nrounding", {"justify": "right"}), ("search", {})):
        t.add_column(col, **kw)
    for pos, k in enumerate(cat["order"]):
        d = cat["designs"][k]
        if d.get("error"):
            t.add_row(str(pos + 1), str(d["rank"]), str(d["pattern_id"]), _fmt_pattern(d["pattern"]), "", "", "",
                      f"[red]{d['error']}[/red]")
            continue
        t.add_row(str(pos + 1), str(d["rank"]), str(d["pattern_id"]), _fmt_matrix(d["A"]), _fmt_num(d["score"]),
                  f"{-100 * d['loss']:+.3f} %", f"{100 * d['gain_over_nearest']:+.3f} %", d["search"])
    print_table(console, t)
