"""``gearcap paper``: the paper's Table 1 recomputed."""

from __future__ import annotations

import json

from . import debug_parent

ORDER = 10


def _fmt_matrix(A) -> str:
    return "[" + "; ".join(" ".join(f"{v:11.6f}" for v in row) for row in A) + "]"


def cmd_paper(args) -> int:
    from ..paper import table1

    rows = table1(method=args.method)
    if args.json:
        print(json.dumps({"examples": rows}, indent=2))
        return 0
    print("Chen & Tsai, Section VII: Mm of eq. (57), J^T J from J of eq. (58), I = (0.088, 0.1) kg cm^2")
    for k, r in enumerate(rows, 1):
        print(f"\nexample {k}: {r['name']}")
        print(f"  A  (gearcap)  {_fmt_matrix(r['A'])}")
        print(f"  A  (printed)  {_fmt_matrix(r['printed_A'])}")
        print(f"  A.C. gearcap {r['ac']:.7f}   printed {r['printed_ac']}")
        print(f"  bound (42)   {r['bound']:.7f}   ratio A.C./bound {r['ratio']:.9f}")
        if r["note"]:
            print(f"  note: {r['note']}")
    gain = rows[1]["ac"] / rows[0]["ac"] - 1.0
    print(f"\nthe gear-coupled design beats the individual drive by {100 * gain:.3f} %")
    return 0


def register(sub) -> None:
    pp = sub.add_parser("paper", help="recompute the paper's Table 1", parents=[debug_parent()])
    pp.add_argument("--json", action="store_true", help="machine-readable output")
    pp.add_argument("--method", choices=["closed_form", "optimize"], default="closed_form")
    pp.set_defaults(func=cmd_paper)
