"""Shared code of ``gearcap evaluate`` and ``gearcap optimize``."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from .._core import GearcapError
from ..config import OBJECTIVES, PATTERN_NAMES
from . import debug_parent


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pattern", action="append", metavar="NAME|FILE",
                   help=f"gearing pattern to optimize: {', '.join(PATTERN_NAMES)}, or a file with a 0/1 matrix "
                        "(repeatable; overrides [gearing] pattern)")
    add_objective(p)
    p.add_argument("--catalog", metavar="R1,R2,...",
                   help="gear ratios one can buy, e.g. 30,50,80,100: also report, for each design, the best structure "
                        "matrix with these ratios (overrides [gearing] catalog)")
    add_limits(p)
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of tables")
    p.add_argument("--out", metavar="FILE", help="write the result (inputs, units note, results, version) as JSON")
    p.add_argument("--plot", metavar="DIR", help="write the figures here (Fig. 2b, capacity slice, acceleration ellipse; with several "
                                                         "postures: A.C./bound per posture, the score's capacity slice and the ellipse at the worst posture)")
    p.add_argument("--format", choices=["png", "svg"], default=None, help="figure format (default: [plot] format or png)")


def add_limits(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ratio-max", metavar="R[,R2,...]",
                   help="largest gear ratio one can build (one number, or one per joint): also report, for each design, the "
                        "best structure matrix within the limits (overrides [gearing] ratio_max)")
    p.add_argument("--ratio-min", metavar="R[,R2,...]",
                   help="smallest gear ratio (one number, or one per joint; overrides [gearing] ratio_min)")


def add_objective(p: argparse.ArgumentParser) -> None:
    p.add_argument("--objective", choices=OBJECTIVES, default=None,
                   help="for a config with several postures: one design maximizing the geometric-mean A.C. (mean_log), "
                        "the smallest A.C. (worst) or the smallest A.C./bound (worst_ratio) over them "
                        "(overrides [postures] objective)")


def with_objective(problem, objective: str | None):
    """``problem`` with ``--objective`` applied (it needs several postures; all but mean_log drop the weights, with a note)."""
    if objective is None:
        return problem
    if not problem.multi_posture:
        raise GearcapError("--objective: needs a config with several postures (postures_deg / postures_rad, or "
                           "mechanism.inertia as a list of matrices)")
    notes = list(problem.notes)
    weights = problem.posture_weights
    if objective != "mean_log" and weights is not None:
        notes.append(f"--objective {objective} ignores postures.weights (it maximizes the smallest value)")
        weights = None
    return dataclasses.replace(problem, objective=objective, posture_weights=weights, notes=notes)


def with_catalog(problem, text: str):
    """``problem`` with ``--catalog R1,R2,...`` (comma- or space-separated positive ratios)."""
    from ..catalog import parse_catalog

    parts = [t for t in text.replace(",", " ").split() if t]
    try:
        values = [float(t) for t in parts]
    except ValueError:
        raise GearcapError(f"--catalog: expected positive gear ratios separated by commas, e.g. 30,50,80,100; got {text!r}") from None
    if not values:
        raise GearcapError("--catalog: expected positive gear ratios separated by commas, e.g. 30,50,80,100; got none")
    catalog = parse_catalog(values, problem.n, "--catalog")
    return dataclasses.replace(problem, catalog=catalog)


def with_limits(problem, ratio_max: str | None, ratio_min: str | None):
    """``problem`` with ``--ratio-max`` / ``--ratio-min`` (one number, or one per joint, comma-separated)."""
    from ..bounded import parse_limits

    out = {}
    for flag, text, default in (("--ratio-max", ratio_max, np.inf), ("--ratio-min", ratio_min, 0.0)):
        if text is None:
            continue
        parts = [t for t in text.replace(",", " ").split() if t]
        try:
            values = [float(t) for t in parts]
        except ValueError:
            values = []
        if len(values) not in (1, problem.n):
            raise GearcapError(f"{flag}: expected one gear ratio or {problem.n} (one per joint), comma-separated, "
                               f"e.g. 160 or {','.join(['100'] * problem.n)}; got {text!r}")
        out[flag[2:].replace("-", "_")] = parse_limits(values[0] if len(values) == 1 else values, problem.n, flag, default)
    hi = out.get("ratio_max", problem.ratio_max)
    lo = out.get("ratio_min", problem.ratio_min)
    if hi is not None and lo is not None and np.any(lo > hi):
        raise GearcapError("--ratio-min: above the largest ratio allowed (--ratio-max or [gearing] ratio_max) for some entry")
    return dataclasses.replace(problem, ratio_max=hi, ratio_min=lo)


def new_parser(sub, name: str, **kw) -> argparse.ArgumentParser:
    return sub.add_parser(name, parents=[debug_parent()], **kw)


def run(args, command: str) -> int:
    from ..config import load_config, paper_problem, parse_pattern
    from ..report import analyze, render, to_json, write_result

    problem = with_objective(paper_problem() if args.config is None else load_config(args.config), args.objective)
    if args.catalog is not None:
        problem = with_catalog(problem, args.catalog)
    if args.ratio_max is not None or args.ratio_min is not None:
        problem = with_limits(problem, args.ratio_max, args.ratio_min)
    patterns = None
    if args.pattern:
        patterns = [parse_pattern(s, problem.n, "--pattern", "--pattern") for s in args.pattern]
    result = analyze(problem, command, patterns)
    if args.out:
        write_result(result, args.out)
    if args.plot:
        from ..plots import write_plots

        paths = write_plots(problem, result, args.plot, args.format)
    else:
        paths = []
    if args.json:
        print(to_json(result))
    else:
        render(result)
        if args.out:
            print(f"wrote {args.out}")
        for p in paths:
            print(f"wrote {p}")
    return 0


__all__ = ["add_common", "add_limits", "add_objective", "with_objective", "with_catalog", "with_limits", "new_parser", "run", "GearcapError"]
