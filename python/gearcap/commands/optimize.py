"""``gearcap optimize [CONFIG]``: the optimal gear ratios for one or more gearing patterns."""

from __future__ import annotations

from ._study import add_common, new_parser, run

ORDER = 30


def register(sub) -> None:
    p = new_parser(sub, "optimize", help="optimal gear ratios for gearing patterns (no CONFIG: the paper's 2-DOF arm)",
                   description="Find the gear ratios that maximize the acceleration capacity for each pattern. "
                               "With several postures in CONFIG: one design for all of them, by [postures] objective. "
                               "Without CONFIG, runs the paper's 2-DOF arm (Section VII).")
    p.add_argument("config", nargs="?", metavar="CONFIG", help="TOML config (or a result JSON written by --out)")
    add_common(p)
    p.set_defaults(func=lambda args: run(args, "optimize"))
