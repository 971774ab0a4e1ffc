"""``gearcap optimize`` / ``evaluate`` with gear-ratio limits: each optimal design within [ratio_min, ratio_max].

`limit_results` turns every optimal design of a result into the best design whose gear ratios lie
within the config's limits (`gearcap.bounded_design`: A.C. for one posture, the config's posture
objective for several) and says which entries sit at a limit and what the
limits cost against the unlimited optimum. `render_limits` prints the table.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._core import GearcapError
from .bounded import bounded_design, limits_spec
from .config import Problem
from .report import _fmt_matrix, _fmt_num, _fmt_pattern
from .report_catalog import best_scored, rank_again, scored_design

__all__ = ["limit_results", "render_limits", "limits_top", "limited_designs", "render_limits_top"]


def limit_results(problem: Problem, designs: list[dict[str, Any]], log_bound) -> dict[str, Any]:
    """The limits section of a result: one entry per design of ``designs`` (same order)."""
    multi = problem.multi_posture
    out = []
    for des in designs:
        A = np.asarray(des["A"], float)
        try:
            objective = (problem.objective or "mean_log") if multi else "mean_log"
            res = bounded_design(problem.Mm, problem.JtWJ, problem.rotor_inertia, A, ratio_max=problem.ratio_max,
                                 ratio_min=problem.ratio_min, w_phi=problem.w_phi, objective=objective,
                                 weights=problem.posture_weights if objective == "mean_log" else None)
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
    up = [f"({i}, {j})" for i, j in zip(*np.nonzero(np.asarray(d["at_upper"])))]
    lo = [f"({i}, {j})" for i, j in zip(*np.nonzero(np.asarray(d["at_lower"])))]
    parts = ([f"max: {' '.join(up)}"] if up else []) + ([f"min: {' '.join(lo)}"] if lo else [])
    return "\n".join(parts) or "none"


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
                    ("entries at a limit", {}), ("", {})):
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
    console.print(t)


def limits_top(problem: Problem, top: list[dict[str, Any]], designs: list[dict[str, Any]]) -> dict[str, Any]:
    """The limits section for ``gearcap enumerate``: the ranked patterns of ``top``, optimized again
    (``designs``, from `report_catalog.top_designs`), within the ratio limits; ``order`` ranks them by
    the limited designs."""
    from .capacity import log_capacity_bound

    out = limit_results(problem, designs,
                        log_capacity_bound(problem.Mm, problem.JtWJ, problem.rotor_inertia, problem.w_phi))
    return rank_again(out, top)


def limited_designs(section: dict[str, Any], designs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """``designs`` with each A replaced by its design within the limits (kept where that failed)."""
    return [des if d.get("error") else {**des, "A": d["A"]} for des, d in zip(designs, section["designs"])]


def render_limits_top(lim: dict[str, Any], score_name: str, console) -> None:
    """The ranked patterns again, by their designs within the ratio limits."""
    from rich.table import Table

    t = Table(title=f"the top patterns within the ratio limits (max {_describe(lim['ratio_max'])}; min "
                    f"{_describe(lim['ratio_min'])}), ranked by their limited designs", show_lines=True)
    for col, kw in (("limited rank", {"justify": "right"}), ("rank", {"justify": "right"}), ("pattern id", {"justify": "right"}),
                    ("bits", {}), ("structure matrix A", {"no_wrap": True}), (score_name, {"justify": "right"}),
                    ("vs unlimited", {"justify": "right"}), ("entries at a limit", {})):
        t.add_column(col, **kw)
    for pos, k in enumerate(lim["order"]):
        d = lim["designs"][k]
        if d.get("error"):
            t.add_row(str(pos + 1), str(d["rank"]), str(d["pattern_id"]), d["bits"], "", "", "", f"[red]{d['error']}[/red]")
            continue
        t.add_row(str(pos + 1), str(d["rank"]), str(d["pattern_id"]), d["bits"], _fmt_matrix(d["A"]), _fmt_num(d["score"]),
                  f"{-100 * d['loss']:+.3f} %", _held(d))
    console.print(t)
