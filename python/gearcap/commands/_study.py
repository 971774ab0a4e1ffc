"""Shared code of ``gearcap evaluate`` and ``gearcap optimize``."""

from __future__ import annotations

import argparse

from .._core import GearcapError
from ..config import PATTERN_NAMES
from . import debug_parent


def add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pattern", action="append", metavar="NAME|FILE",
                   help=f"gearing pattern to optimize: {', '.join(PATTERN_NAMES)}, or a file with a 0/1 matrix "
                        "(repeatable; overrides [gearing] pattern)")
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of tables")
    p.add_argument("--out", metavar="FILE", help="write the result (inputs, units note, results, version) as JSON")
    p.add_argument("--plot", metavar="DIR", help="write the figures (Fig. 2b, capacity slice, acceleration ellipse) here")
    p.add_argument("--format", choices=["png", "svg"], default=None, help="figure format (default: [plot] format or png)")


def new_parser(sub, name: str, **kw) -> argparse.ArgumentParser:
    return sub.add_parser(name, parents=[debug_parent()], **kw)


def run(args, command: str) -> int:
    from ..config import load_config, paper_problem, parse_pattern
    from ..report import analyze, render, to_json, write_result

    problem = paper_problem() if args.config is None else load_config(args.config)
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


__all__ = ["add_common", "new_parser", "run", "GearcapError"]
