"""``gearcap optimize`` / ``evaluate`` with candidate motors: the best motor for each line, per pattern.

`motor_results` runs `gearcap.select_motors` for each design's pattern (within the ratio limits when
the config has them; the config's posture objective with several postures) and compares the best
motors with the configured ones ([motors] rotor_inertia, w_phi) and with each line's largest
W_phi / I. `render_motors` prints the table.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ._core import GearcapError
from .config import Problem
from .motors import select_motors
from .report import _fmt_matrix, _fmt_num, _fmt_pattern, print_table
from .report_catalog import best_scored

__all__ = ["motor_results", "render_motors"]

#: combinations listed per pattern in the result (the table shows the best)
TOP = 5


def motor_results(problem: Problem, designs: list[dict[str, Any]], limits: dict[str, Any] | None) -> dict[str, Any]:
    """The motors section of a result: one entry per design of ``designs`` (same order); ``limits`` is the
    result's limits section (the configured motors' designs within the limits), if any."""
    cands = problem.motor_candidates
    out = []
    for k, des in enumerate(designs):
        P = np.asarray(des["pattern"], bool)
        try:
            sel = select_motors(problem.Mm, problem.JtWJ, P, cands, allowed=problem.motor_allowed,
                                ratio_max=problem.ratio_max, ratio_min=problem.ratio_min,
                                objective=problem.objective or "mean_log", weights=problem.posture_weights, top=TOP)
        except GearcapError as exc:
            out.append({"label": des["label"], "pattern": des["pattern"], "error": str(exc), "score": None})
            continue
        configured = des.get("score", des.get("ac"))
        if limits is not None:
            lim = limits["designs"][k]
            configured = lim["score"]
        score = float(np.exp(sel.log_score[0]))
        out.append({
            "label": des["label"],
            "pattern": des["pattern"],
            "motors": list(sel.best),
            "A": sel.A[0].tolist(),
            "score": score,
            "log_score": float(sel.log_score[0]),
            "unlimited_score": float(np.exp(sel.log_score_unlimited[0])),
            "rule": [cands[i].name for i in sel.rule],
            "rule_score": float(np.exp(sel.log_score_rule)),
            "gain_over_rule": sel.gain_over_rule,
            "configured_score": configured,
            "gain_over_configured": None if not configured else score / configured - 1.0,
            "top": [{"motors": list(names), "score": float(np.exp(s))} for names, s in zip(sel.names, sel.log_score)],
            "combinations": sel.combinations,
            "solves": sel.solves,
            "exhaustive": sel.exhaustive,
            "gap": sel.gap,
        })
    return {
        "candidates": [m.spec() for m in cands],
        "allowed": problem.motor_allowed,
        "limited": problem.ratio_max is not None or problem.ratio_min is not None,
        "designs": out,
        "best": best_scored(out),
    }


def render_motors(result: dict, console) -> None:
    """The best motors per pattern against the configured motors and the W_phi / I rule."""
    from rich.table import Table

    mot = result["results"].get("motors")
    if not mot:
        return
    multi = "postures" in result["results"]
    what = result["results"]["postures"]["score"] if multi else "A.C."
    names = ", ".join(m["name"] for m in mot["candidates"])
    t = Table(title=f"motors from the candidates ({names})" + (" within the ratio limits" if mot["limited"] else
                                                               "; with free ratios each line takes its largest W_phi / I"),
              show_lines=True)
    for col, kw in (("design", {}), ("pattern", {"no_wrap": True}), ("motors (line by line)", {}),
                    ("structure matrix A", {"no_wrap": True}), (what, {"justify": "right"}),
                    ("vs configured\nmotors", {"justify": "right"}), ("largest W_phi / I\nper line", {"justify": "right"}),
                    ("search", {}), ("", {})):
        t.add_column(col, **kw)
    for k, d in enumerate(mot["designs"]):
        if d.get("error"):
            t.add_row(f"motors, {d['label']}", _fmt_pattern(d["pattern"]), "", "", "", "", "", "", f"[red]{d['error']}[/red]")
            continue
        vs = "" if d["gain_over_configured"] is None else f"{100 * d['gain_over_configured']:+.3f} %"
        search = f"{d['combinations']} sets" + (f"\n{d['solves']} solved" if mot["limited"] else "")
        if not d["exhaustive"]:
            search += f"\n[yellow]stopped: up to {100 * np.expm1(d['gap']):.2g} % better unsolved[/yellow]"
        t.add_row(f"motors, {d['label']}", _fmt_pattern(d["pattern"]), "\n".join(d["motors"]), _fmt_matrix(d["A"]),
                  _fmt_num(d["score"]), vs, f"{', '.join(d['rule'])}\n{_fmt_num(d['rule_score'])}\n"
                  f"({100 * d['gain_over_rule']:+.3f} % by choosing)", search,
                  "[bold green]best[/bold green]" if k == mot["best"] else "")
    print_table(console, t)
