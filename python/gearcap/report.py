"""Run the analyses behind ``gearcap evaluate`` / ``gearcap optimize`` and present them.

`analyze(problem, ...)` returns a plain, JSON-ready dict (the same one ``--json`` prints and ``--out``
writes, with the inputs, a units note and the gearcap version); `render(result)` prints it as rich
tables; `write_result` / `read_result` write and re-read result files. A result file's ``inputs``
section is a valid config, so ``gearcap optimize result.json`` re-runs it.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from . import __version__
from ._core import GearcapError
from .capacity import acceleration_capacity, capacity_bound, log_capacity_bound, reflected_inertia
from .config import DEFAULT_PATTERNS, Problem
from .patterns import named_pattern

__all__ = ["analyze", "render", "to_json", "write_result", "read_result", "units_note", "get_optimizer", "best_design", "RESULT_FORMAT"]

#: Version of the result-file layout (bumped on incompatible changes): the newest this gearcap reads.
#: 1: one posture; 2: several postures (per-posture lists where 1 has numbers). A one-posture result is
#: still written as format 1, so gearcap versions that predate several postures keep reading it.
RESULT_FORMAT = 2


def get_optimizer():
    """`gearcap.optimize` (the Newton solver of the optimizer issue)."""
    import gearcap

    f = getattr(gearcap, "optimize", None)
    if f is not None and not callable(f):  # the submodule, not re-exported
        f = getattr(f, "optimize", None)
    if f is None:
        try:
            from .optimize import optimize as f  # type: ignore
        except ImportError:
            raise GearcapError("this gearcap build has no optimizer (gearcap.optimize); only 'gearcap paper' works") from None
    return f


def units_note(problem: Problem) -> str:
    u = problem.units
    parts = [f"{k}: {u[k]}" for k in ("inertia", "length", "angle") if u.get(k)]
    given = f" ({'; '.join(parts)})" if parts else ""
    extra = f" {u['note']}" if u.get("note") else ""
    return (f"gearcap is unit-agnostic: A.C. and its bound are in the units implied by the inputs{given}; "
            "A.C./bound is dimensionless and gear ratios are pure numbers." + extra)


def _f(x) -> float | None:
    x = float(np.asarray(x).reshape(-1)[0]) if np.ndim(x) else float(x)
    return x if math.isfinite(x) else None


def _b(x) -> bool:
    return bool(np.asarray(x).reshape(-1)[0]) if np.ndim(x) else bool(x)


def _design(problem: Problem, label: str, pattern: np.ndarray, res, bound: float) -> dict[str, Any]:
    A = np.asarray(res.A, float).reshape(problem.n, problem.n)
    # A.C. re-evaluated from A with eq. (14): the reported number is the one this A achieves
    ac = float(acceleration_capacity(problem.Mm, problem.JtWJ, problem.rotor_inertia, A, problem.w_phi))
    d = {
        "label": label,
        "pattern": pattern.astype(int).tolist(),
        "A": A.tolist(),
        "M_r": np.asarray(reflected_inertia(A, problem.rotor_inertia)).tolist(),
        "ac": ac,
        "ratio": ac / bound,
    }
    for key, conv in (("log_ac", _f), ("attains_bound", _b), ("unique", _b), ("converged", _b),
                      ("iterations", lambda v: int(np.asarray(v).reshape(-1)[0])), ("grad_norm", _f), ("status", None)):
        v = getattr(res, key, None)
        if v is None:
            continue
        if conv is None:
            v = np.asarray(v).reshape(-1)[0]
            v = v.item() if hasattr(v, "item") else v
            d[key] = v if isinstance(v, (int, str)) else str(v)
        else:
            d[key] = conv(v)
    return d


def _same(p: np.ndarray, q: np.ndarray) -> bool:
    return p.shape == q.shape and bool(np.all(p == q))


def analyze(problem: Problem, command: str = "optimize", patterns: list[tuple[str, np.ndarray]] | None = None) -> dict[str, Any]:
    """Evaluate and/or optimize ``problem``; returns the JSON-ready result dict.

    ``command="optimize"``: optimize each pattern (``patterns``, else the config's, else the four named
    patterns). ``command="evaluate"``: needs an as-built A; reports its A.C. and ratio to the bound, the
    best A.C. for its own pattern, and the best over its own and the named patterns.
    """
    if patterns:
        # the patterns studied are the inputs: a result file re-runs what was run (--pattern too)
        problem = dataclasses.replace(problem, patterns=list(patterns))
    n = problem.n
    if command == "evaluate":
        if problem.as_built is None:
            raise GearcapError("evaluate needs an as-built structure matrix: [gearing] as_built, or a URDF with <transmission> elements")
        todo = [("as-built pattern", problem.as_built != 0)]
        for name in DEFAULT_PATTERNS:
            p = named_pattern(name, n)
            if not any(_same(p, q) for _, q in todo):
                todo.append((name, p))
        for lab, p in problem.patterns:
            if not any(_same(p, q) for _, q in todo):
                todo.append((lab, p))
    else:
        todo = list(problem.patterns or [(name, named_pattern(name, n)) for name in DEFAULT_PATTERNS])
    optimize = get_optimizer()
    if problem.multi_posture:
        from .report_postures import posture_results

        results = posture_results(problem, command, todo, optimize)
    else:
        results = _one_posture_results(problem, command, todo, optimize)
    limited = results["designs"]
    if problem.ratio_max is not None or problem.ratio_min is not None:
        from .report_limits import limit_results, limited_designs

        results["limits"] = limit_results(problem, results["designs"], results["log_bound"])
        # with limits, the catalog rounds the design within them (and offers only ratios within them)
        limited = limited_designs(results["limits"], results["designs"])
    if problem.catalog is not None:
        from .report_catalog import catalog_results

        results["catalog"] = catalog_results(problem, limited, results["log_bound"])
    if problem.motor_candidates is not None:
        from .report_motors import motor_results

        results["motors"] = motor_results(problem, results["designs"], results.get("limits"))
    return {
        "gearcap_version": __version__,
        "format": 2 if problem.multi_posture else 1,
        "command": command,
        "name": problem.name,
        "units_note": units_note(problem),
        "inputs": problem.inputs(),
        "source": _jsonable(problem.source),
        "notes": list(problem.notes),
        "results": results,
    }


def _one_posture_results(problem: Problem, command: str, todo: list[tuple[str, np.ndarray]], optimize) -> dict[str, Any]:
    mm, jj, rot, wp = problem.Mm, problem.JtWJ, problem.rotor_inertia, problem.w_phi
    bound = float(capacity_bound(mm, jj, rot, wp))
    log_bound = float(log_capacity_bound(mm, jj, rot, wp))
    as_built = None
    if problem.as_built is not None:
        A = problem.as_built
        ac = float(acceleration_capacity(mm, jj, rot, A, wp))
        as_built = {"A": A.tolist(), "pattern": (A != 0).astype(int).tolist(), "M_r": np.asarray(reflected_inertia(A, rot)).tolist(),
                    "ac": ac, "ratio": ac / bound}
    designs = []
    for lab, p in todo:
        # one mechanism and a handful of patterns: the thorough search costs microseconds here and
        # reaches the rare better maxima that the default (built for sweeps) misses
        res = optimize(mm, jj, rot, p, wp, thorough=True)
        designs.append(_design(problem, lab, p, res, bound))
    best = best_design([d["ac"] for d in designs], [p for _, p in todo])
    results: dict[str, Any] = {"n": problem.n, "bound": bound, "log_bound": log_bound, "as_built": as_built, "designs": designs,
                               "best": best, "search": "thorough"}
    if command == "evaluate":
        results["own_pattern"] = 0
        if as_built is not None and designs:
            results["gain_own_pattern"] = designs[0]["ac"] / as_built["ac"] - 1.0 if as_built["ac"] > 0 else None
            results["gain_best_pattern"] = designs[best]["ac"] / as_built["ac"] - 1.0 if as_built["ac"] > 0 else None
    return results


def best_design(values, patterns) -> int | None:
    """Index of the best design: the largest value; designs within 1e-9 (relative) of it are ties, won by
    fewer free gear ratios, then by the earlier one (upper, lower and full all attain the bound; the
    simplest gearing that does is the one to build)."""
    if not values:
        return None
    v = np.asarray(values, float)
    top = np.nanmax(v)
    tied = [k for k in range(len(v)) if v[k] >= top * (1 - 1e-9)]
    return min(tied, key=lambda k: (int(np.count_nonzero(patterns[k])), k))


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, Path):
        return str(x)
    return x


def to_json(result: dict) -> str:
    return json.dumps(_jsonable(result), indent=2, allow_nan=False)


def write_result(result: dict, path: str | Path) -> Path:
    p = Path(path)
    try:
        if p.parent and not p.parent.exists():
            p.parent.mkdir(parents=True)
        p.write_text(to_json(result) + "\n")
    except OSError as exc:
        raise GearcapError(f"--out {path}: cannot write ({exc.strerror})") from None
    return p


def read_result(path: str | Path) -> dict:
    """Re-read a result file written by ``--out``; arrays stay nested lists (``np.asarray`` them)."""
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise GearcapError(f"{path}: no such file") from None
    except json.JSONDecodeError as exc:
        raise GearcapError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or not {"gearcap_version", "inputs", "results"} <= set(doc):
        raise GearcapError(f"{path}: not a gearcap result file (needs gearcap_version, inputs, results)")
    if doc.get("format", 1) > RESULT_FORMAT:
        raise GearcapError(f"{path}: result format {doc['format']} is newer than this gearcap understands ({RESULT_FORMAT})")
    return doc


# ----------------------------------------------------------------------------------------------
# terminal output


def _fmt_num(v: float) -> str:
    if v == 0:
        return "0"
    a = abs(v)
    if 1e-3 <= a < 1e6:
        return f"{v:.6g}"
    return f"{v:.4e}"


def _fmt_matrix(M) -> str:
    M = np.asarray(M, float)
    cells = [[_fmt_num(v) for v in row] for row in M]
    w = max(len(c) for row in cells for c in row)
    return "\n".join("[ " + "  ".join(c.rjust(w) for c in row) + " ]" for row in cells)


def print_table(console, table) -> None:
    """Print a rich table without dropping a character (a 6-DOF structure matrix beside the scores is
    wider than a terminal, and rich had cut the scores to "1.2915e..."): every column folds what does not
    fit onto the next line instead of cutting it. To a file or a pipe, every column is also at least as
    wide as its longest word, and a matrix or a pattern grid (no_wrap) as its longest line, and the
    table may be wider than the console's width (rich's layout shrinks columns below their words when
    the table is too wide: "1.0518e+0" over "9")."""
    from rich.measure import Measurement

    for col in table.columns:
        col.overflow = "fold"
    if console.is_terminal:
        console.print(table)
        return
    wide = console.options.update(width=10_000)
    for col in table.columns:
        cells = [col.header, *col.cells]
        need = [Measurement.get(console, wide, c).maximum if col.no_wrap else Measurement.get(console, wide, c).minimum
                for c in cells]
        col.min_width = max([col.min_width or 0] + need)  # (rich adds the padding to it)
    width = console.width
    console.width = max(width, Measurement.get(console, wide, table).minimum)  # (print's width= cannot exceed it)
    try:
        console.print(table, crop=False)  # the columns' minimum widths win over the console's width
    finally:
        console.width = width


def _fmt_pattern(P) -> str:
    return "\n".join(" ".join("x" if v else "." for v in row) for row in np.asarray(P))


def _flags(des: dict, best: bool, per_posture: bool = False) -> list[str]:
    """The remarks column of a design's row."""
    flags = []
    if des.get("attains_bound"):
        flags.append("attains bound (M_r = M_m)")
    if per_posture and min(des["ratio"]) >= 1 - 1e-9:
        flags.append("attains the bound at every posture")
    if des.get("unique") is False:
        flags.append("one of a family of optima")
    if des.get("converged") is False:
        flags.append("[red]not converged[/red]")
    if best:
        flags.append("[bold green]best[/bold green]")
    return flags


def render(result: dict, console=None) -> None:
    """Print a result dict as rich tables."""
    from rich.console import Console
    from rich.table import Table

    if console is None:
        import sys

        console = Console(width=None if sys.stdout.isatty() else 160)
    r = result["results"]
    if "postures" in r:
        from .report_postures import render_postures

        render_postures(result, console)
        return
    inp = result["inputs"]
    mech = inp["mechanism"]
    console.print(f"[bold]{result['name']}[/bold]  (n = {r['n']}, gearcap {result['gearcap_version']}, {result['command']})")

    t = Table(title="mechanism at its posture", show_lines=True)
    t.add_column("quantity")
    t.add_column("value", no_wrap=True)
    t.add_row("M_m (link inertia)", _fmt_matrix(mech["inertia"]))
    if "jacobian" in mech:
        t.add_row("J (Jacobian)" + (f"\nrows: {', '.join(mech['outputs'])}" if mech.get("outputs") else ""), _fmt_matrix(mech["jacobian"]))
    else:
        t.add_row("J^T W_x J", _fmt_matrix(mech["jtwj"]))
    _motor_rows(t, inp)
    print_table(console, t)

    d = Table(title="designs", show_lines=True)
    for col, kw in (("design", {}), ("pattern", {"no_wrap": True}), ("structure matrix A", {"no_wrap": True}), ("A.C.", {"justify": "right"}),
                    ("A.C./bound", {"justify": "right"}), ("", {})):
        d.add_column(col, **kw)
    if r["as_built"] is not None:
        ab = r["as_built"]
        d.add_row("as built", _fmt_pattern(ab["pattern"]), _fmt_matrix(ab["A"]), _fmt_num(ab["ac"]), f"{ab['ratio']:.6f}", "")
    for k, des in enumerate(r["designs"]):
        name = f"optimal, {des['label']}"
        d.add_row(name, _fmt_pattern(des["pattern"]), _fmt_matrix(des["A"]), _fmt_num(des["ac"]), f"{des['ratio']:.6f}",
                  "\n".join(_flags(des, k == r["best"])))
    print_table(console, d)
    console.print(f"bound of eq. (42): [bold]{_fmt_num(r['bound'])}[/bold]")
    _footer(result, console, "A.C.")


def _motor_rows(t, inp: dict) -> None:
    """The mechanism table's rows for the motors and the joint names."""
    rot_names = inp["motors"].get("names")
    t.add_row("rotor inertia I" + (f"\n{', '.join(rot_names)}" if rot_names else ""),
              "  ".join(_fmt_num(v) for v in inp["motors"]["rotor_inertia"]))
    if inp["motors"].get("w_phi"):
        t.add_row("W_phi", "  ".join(_fmt_num(v) for v in inp["motors"]["w_phi"]))
    if inp["mechanism"].get("joints"):
        t.add_row("joints (rows of A)", ", ".join(inp["mechanism"]["joints"]))


def _footer(result: dict, console, what: str) -> None:
    """The catalog designs, the gains of re-choosing (``what``: the quantity compared), the notes and the
    units note."""
    r = result["results"]
    if r.get("catalog"):
        from .report_catalog import render_catalog

        render_catalog(result, console)
    if r.get("limits"):
        from .report_limits import render_limits

        render_limits(result, console)
    if r.get("motors"):
        from .report_motors import render_motors

        render_motors(result, console)
    if r.get("gain_own_pattern") is not None:
        console.print(f"re-choosing the gear ratios of the as-built pattern: {what} {100 * r['gain_own_pattern']:+.3f} %; "
                      f"best pattern ({r['designs'][r['best']]['label']}): {100 * r['gain_best_pattern']:+.3f} %")
    for note in result.get("notes", []):
        console.print(f"note: {note}")
    console.print(f"[dim]{result['units_note']}[/dim]")
