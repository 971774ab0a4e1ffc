"""``gearcap evaluate CONFIG``: an as-built design against the bound and the best designs."""

from __future__ import annotations

from ._study import add_common, new_parser, run

ORDER = 20


def register(sub) -> None:
    p = new_parser(sub, "evaluate", help="as-built A.C., the bound, and the best A.C. for its own and the best pattern",
                   description="Evaluate the as-built structure matrix ([gearing] as_built or URDF transmissions): "
                               "its A.C., the bound of eq. (42), the best A.C. for its own pattern and the best pattern. "
                               "With several postures in CONFIG: one design for all of them, by [postures] objective.")
    p.add_argument("config", metavar="CONFIG", help="TOML config (or a result JSON written by --out)")
    add_common(p)
    p.set_defaults(func=lambda args: run(args, "evaluate"))
