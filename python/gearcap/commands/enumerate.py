"""``gearcap enumerate CONFIG --family upper|general``: optimize and rank every gearing pattern of a family.

Streams the family from Rust chunk by chunk (memory flat in the number of patterns), optimizes each
chunk locally or on Dask (``--dask local`` starts a LocalCluster, ``--dask ADDRESS`` connects to a
scheduler), shows a progress bar, prints the ranking table and the theory check, and with ``--out``
writes every (pattern, posture) result to Parquet (pyarrow) or CSV, and to ``FILE.meta.json`` what was
computed after the sweep (the ranking within gear-ratio limits, catalog, motors). ``--out`` runs are resumable:
re-running the same command after an interruption computes only the chunks not yet written.
Exit codes: 0 ok, 1 the theory check failed, 2 bad input, 130 interrupted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


ORDER = 40

#: Seconds to sleep after each chunk is written (for tests that interrupt a run mid-way).
_DELAY_ENV = "GEARCAP_ENUMERATE_CHUNK_DELAY"


class _Progress:
    """A rich progress bar on stderr when it is a terminal; otherwise a line every ~10 %, and at least
    every `LOG_EVERY` seconds with an estimate of the time left (a log of a long sweep shows it is alive)."""

    LOG_EVERY = 60.0

    def __init__(self, total: int, enabled: bool):
        self.total, self.done, self.enabled = total, 0, enabled
        self._bar = None
        self._next = 0.1
        self._t0 = self._last = time.perf_counter()
        if enabled and sys.stderr.isatty():
            try:
                from rich.console import Console
                from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn, TimeRemainingColumn

                self._bar = Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                                     TimeElapsedColumn(), TimeRemainingColumn(), console=Console(stderr=True),
                                     transient=True)
                self._task = self._bar.add_task("patterns", total=total)
                self._bar.start()
            except ImportError:
                self._bar = None

    def advance(self, k: int) -> None:
        self.done += k
        if self._bar is not None:
            self._bar.update(self._task, advance=k)
        elif self.enabled and self.total:
            now = time.perf_counter()
            if self.done < self._next * self.total and now - self._last < self.LOG_EVERY:
                return
            el = now - self._t0
            left = el / self.done * (self.total - self.done) if self.done else float("nan")
            print(f"  {self.done}/{self.total} patterns ({100 * self.done / self.total:.3g} %, {el:.1f} s, "
                  f"about {_duration(left)} left)", file=sys.stderr, flush=True)
            self._last = now
            while self._next * self.total <= self.done:
                self._next += 0.1

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
            self._bar = None


def _duration(seconds: float) -> str:
    if not seconds == seconds:  # NaN: nothing done yet
        return "?"
    for unit, size in (("days", 86400.0), ("h", 3600.0), ("min", 60.0)):
        if seconds >= 2 * size:
            return f"{seconds / size:.3g} {unit}"
    return f"{seconds:.0f} s"


def plot_ranking(summary, directory, fmt: str = "png"):
    """Bar chart of the ranked patterns (ratio of the best A.C. to the bound of eq. 42), written to
    DIR/enumerate_ranking.FMT. Returns (path, figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary.top
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 0.45 * max(len(rows), 2) + 1.5))
    labels = [f"#{r['rank']} {r['bits']} (id {r['pattern_id']})" for r in rows]
    values = [r["ratio"] if np.isfinite(r["ratio"]) else 0.0 for r in rows]
    colors = ["tab:green" if r["attains_bound"] else "tab:blue" for r in rows]
    y = np.arange(len(rows))[::-1]
    ax.barh(y, values, color=colors)
    ax.set_yticks(y, labels, fontsize=8, family="monospace")
    ax.axvline(1.0, color="k", lw=1, ls="--")
    lo = min(values) if values else 0.0
    ax.set_xlim(max(0.0, lo - 0.1 * (1.0 - lo) - 1e-6), 1.0 + max(1e-6, 0.02 * (1.0 - lo)))
    ax.set_xlabel("best A.C. / bound (eq. 42)   (green: attains the bound)")
    ax.set_title(f"gearing patterns ranked, n = {summary.n}, {summary.patterns} patterns")
    fig.tight_layout()
    path = d / f"enumerate_ranking.{fmt}"
    fig.savefig(path)
    return path, fig


def _render(summary, name: str, family: str, elapsed: float, out, catalog=None, limits=None, motors=None) -> None:
    try:
        from rich.console import Console
        from rich.table import Table
    except ImportError:
        print(summary.format())
        return
    from ..report import print_table
    from ..report_postures import SCORE_NAMES

    con = Console()
    if not con.is_terminal:
        con = Console(width=max(con.width, 150))  # files and pipes: no truncated columns
    obj = summary.postures_objective
    t = Table(title=f"{name}: {family} family, n = {summary.n}, {summary.patterns} patterns"
                    f" ({summary.weighted_patterns} before merging), {summary.postures} posture(s)"
                    + (f", one design per pattern for all of them ({obj})" if obj else ""))
    score = SCORE_NAMES.get(obj, "best A.C.")
    for col in ("rank", "pattern id", "bits", "nz", "mult", score, "A.C./bound", "bound", "triangle"):
        t.add_column(col, justify="left" if col == "bits" else "right")
    for r in summary.top:
        t.add_row(str(r["rank"]), str(r["pattern_id"]), r["bits"], str(r["nonzeros"]), str(r["multiplicity"]),
                  f"{r['score']:.6g}", f"{r['ratio']:.9f}", "yes" if r["attains_bound"] else "no",
                  "yes" if r["triangle"] else "no")
    print_table(con, t)
    if limits:
        from ..report_limits import render_limits_top

        render_limits_top(limits, SCORE_NAMES.get(obj, "A.C."), con)
    if motors:
        from ..report_motors import render_motors

        results = {"motors": motors, **({"postures": {"score": SCORE_NAMES.get(obj, "A.C.")}} if obj else {})}
        render_motors({"results": results}, con)
    if catalog:
        from ..report_catalog import render_catalog_top

        render_catalog_top(catalog, SCORE_NAMES.get(obj, "A.C."), con)
    text = summary.format().splitlines()
    for line in text[2 + len(summary.top):]:
        con.print(line, highlight=False)
    con.print(f"{elapsed:.2f} s" + (f"; results in {out}" if out else ""), highlight=False)


def cmd_enumerate(args) -> int:
    from ..config import load_config
    from ..enumerate import PatternFamily, interchangeable_columns
    from ..report_limits import POOL, POOL_MAXMIN
    from ._study import with_limits, with_objective

    problem = with_objective(load_config(args.config), args.objective)
    if args.ratio_max is not None or args.ratio_min is not None:
        problem = with_limits(problem, args.ratio_max, args.ratio_min)
    rotor, w_phi = problem.rotor_inertia, problem.w_phi
    n = problem.n
    groups = _interchangeable(problem, interchangeable_columns(rotor, w_phi)) if args.merge_symmetric else ()
    limited = problem.ratio_max is not None or problem.ratio_min is not None
    # rows the sweep keeps: with limits, the candidates of the ranking within them (see limits_ranking)
    # (the max-min objectives' limited designs take 10-200 ms each: fewer candidates by default)
    maxmin = problem.multi_posture and problem.objective not in (None, "mean_log")
    ranked = max(args.top, args.limits_pool or (POOL_MAXMIN if maxmin else POOL)) if limited else args.top
    fam = PatternFamily(n, args.family, args.min_nonzeros, args.max_nonzeros, groups)
    t0 = time.perf_counter()
    holder: list = []  # the Dask executor, once connected: it serves the sweep and the ranking within the limits
    try:
        return _sweep_and_report(args, problem, fam, ranked, limited, t0, holder)
    finally:
        for executor in holder:
            executor.close()


def _sweep_and_report(args, problem, fam, ranked: int, limited: bool, t0: float, holder: list) -> int:
    """The sweep (locally or on Dask; the executor goes into ``holder`` for the caller to close), its
    results file, then `_after_sweep`."""
    from ..sweep import ResultStore, sweep

    Mm, JtWJ, rotor, w_phi = problem.Mm, problem.JtWJ, problem.rotor_inertia, problem.w_phi
    executor = store = None
    bar = None
    try:
        if args.dask:
            from ..distributed import connect

            executor = connect(args.dask, n_workers=args.workers)
            holder.append(executor)
        total = fam.count()
        bar = _Progress(total, not args.no_progress and not args.json)
        # several postures in the config: one design per pattern for all of them (its objective and weights)
        run = sweep(Mm, JtWJ, rotor, fam, w_phi, postures_objective=problem.objective, weights=problem.posture_weights,
                    chunk=args.chunk, top=ranked, executor=executor, progress=bar.advance, thorough=args.thorough)
        delay = float(os.environ.get(_DELAY_ENV, "0") or 0)
        if args.out:
            out = Path(args.out)
            if out.suffix.lower() in (".parquet", ".pq"):
                from ..sweep import _have_pyarrow

                if not _have_pyarrow():
                    out = out.with_suffix(".csv")
                    print(f"gearcap: pyarrow is not installed; writing CSV to {out} instead", file=sys.stderr)
            store = ResultStore(out, run.manifest(), overwrite=args.overwrite)
            if store.complete:
                summary = store.summary(top=ranked, weights=problem.posture_weights)
            else:
                run.skip = frozenset(store.done())
                for table in run:
                    store.write(table)
                    if delay:
                        time.sleep(delay)
                summary = store.finalize(run.chunks_total, top=ranked, weights=problem.posture_weights)
        else:
            out = None
            summary = run.summary()
    except KeyboardInterrupt:
        if bar:
            bar.close()
        print("gearcap: interrupted" + ("; re-run the same command to resume" if args.out else ""), file=sys.stderr)
        return 130
    finally:
        if bar:
            bar.close()
    return _after_sweep(args, problem, summary, fam, out, store, executor, limited, t0)


def _after_sweep(args, problem, summary, fam, out, store, executor, limited: bool, t0: float) -> int:
    """What ``gearcap enumerate`` computes from the sweep's ranking (within limits, on ``executor``'s workers
    when there is one; the catalog; the motors), then the report."""
    n, name = problem.n, problem.name
    catalog = limits = motors = None
    if limited:  # the candidates for the ranking within the limits: more than the unlimited ranking shows
        pool, summary = summary.top, dataclasses.replace(summary, top=summary.top[:args.top])
    if (limited or problem.catalog is not None or problem.motor_candidates is not None) and summary.top:
        from ..family_limits import family_union
        from ..report_catalog import catalog_top, rank_again, top_designs
        from ..report_limits import limited_designs, limits_ranking

        rows = summary.top
        if limited:
            # the best patterns within the limits (not only the unlimited ranking's top ones); a catalog and
            # the motors then start from their designs within the limits
            union, core = family_union(args.family, n)
            limits, rows, top = limits_ranking(problem, pool, args.top, summary.patterns, union, core, executor)
            designs = limited_designs(limits, top)
        else:
            top = designs = top_designs(problem, rows)  # the top patterns again, with the thorough search
        if problem.catalog is not None:
            catalog = catalog_top(problem, rows, designs)
        if problem.motor_candidates is not None:
            from ..report_motors import motor_results

            # the configured motors' score: the ranking's (with limits, motor_results takes the limited design's)
            scored = [{**d, "score": row["score"]} for d, row in zip(top, rows)]
            motors = rank_again(motor_results(problem, scored, limits), rows)
    if store is not None:  # the results file's meta then holds the ranking within the limits, the catalog, the motors
        store.record_studies({k: v for k, v in (("limits", limits), ("catalog", catalog), ("motors", motors)) if v is not None})
    elapsed = time.perf_counter() - t0
    if args.plot:
        path, _ = plot_ranking(summary, args.plot)
        if not args.json:
            print(f"ranking chart: {path}")
    if args.json:
        print(json.dumps({"config": str(args.config), "name": name, "family": fam.describe(),
                          "out": None if out is None else str(out), "seconds": elapsed, "summary": summary.to_dict(),
                          "catalog": catalog, "limits": limits, "motors": motors},
                         indent=1))
    else:
        _render(summary, name, args.family, elapsed, out, catalog, limits, motors)
    if summary.theory_ok is False:
        print(f"gearcap: the theory check failed for {summary.theory_violation_count} pattern(s)", file=sys.stderr)
        return 1
    return 0


def _interchangeable(problem, groups) -> tuple[tuple[int, ...], ...]:
    """``groups`` (columns with equal rotor inertias and W_phi) split where the rest of the study tells the
    columns apart: the ratio limits' columns (permuting columns j and k moves entry (i, j) to (i, k), under
    the other column's limits; with {diagonal, off_diagonal} limits no two columns agree) and the motors
    allowed per line. Merged patterns then have the same designs within the limits and the same motors."""
    keys = []
    for j in range(problem.n):
        keys.append((None if problem.ratio_max is None else tuple(np.asarray(problem.ratio_max, float)[:, j]),
                     None if problem.ratio_min is None else tuple(np.asarray(problem.ratio_min, float)[:, j]),
                     None if problem.motor_allowed is None else tuple(problem.motor_allowed[j])))
    out = []
    for g in groups:
        parts: dict = {}
        for j in g:
            parts.setdefault(keys[j], []).append(j)
        out += [tuple(p) for p in parts.values() if len(p) >= 2]
    return tuple(sorted(out))


def _int_at_least(lo: int, what: str):
    """An argparse type: an integer >= lo, with an error that says so (not the function's name)."""

    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            v = None
        if v is None or v < lo:
            raise argparse.ArgumentTypeError(f"expected {what}; got {s!r}")
        return v

    return parse


_positive = _int_at_least(1, "a positive integer")
_nonneg = _int_at_least(0, "a non-negative integer")


def register(sub) -> None:
    from . import debug_parent
    from ._study import add_limits, add_objective

    p = sub.add_parser("enumerate", parents=[debug_parent()],
                       help="optimize and rank every gearing pattern of a family",
                       description="Optimize the gear ratios of every pattern of a family (streamed in chunks) and rank "
                                   "the patterns by their best acceleration capacity; checks that every pattern "
                                   "containing a full triangle after reordering attains the bound (eq. 42).")
    p.add_argument("config", help="TOML config (see README)")
    p.add_argument("--family", choices=["upper", "general"], default="upper",
                   help="upper: 2^(n(n-1)/2) line-routed patterns; general: every structurally nonsingular pattern")
    p.add_argument("--top", type=_nonneg, default=10, metavar="K", help="rows of the ranking table (default 10)")
    p.add_argument("--out", metavar="FILE", help="results file, .parquet (pyarrow) or .csv; resumable")
    p.add_argument("--dask", metavar="local|ADDRESS", help="run chunks on Dask: 'local' starts a LocalCluster, "
                                                           "an address (tcp://host:8786) connects to a scheduler")
    p.add_argument("--workers", type=_positive, default=None, metavar="N", help="workers of --dask local")
    p.add_argument("--plot", metavar="DIR", help="write the pattern-ranking bar chart to DIR")
    p.add_argument("--chunk", type=_positive, default=None, metavar="N", help="patterns per chunk (work unit)")
    p.add_argument("--min-nonzeros", type=_nonneg, default=None, metavar="K")
    p.add_argument("--max-nonzeros", type=_nonneg, default=None, metavar="K")
    p.add_argument("--merge-symmetric", action="store_true",
                   help="merge patterns related by permuting columns with equal rotor inertias (and W_phi)")
    add_objective(p)
    add_limits(p)
    p.add_argument("--limits-pool", type=_positive, default=None, metavar="N",
                   help="with ratio limits: how many of the best patterns (by unlimited score) may be solved within the "
                        "limits to rank the family by its limited designs (default 2000; 64 for the max-min objectives; the table "
                        "says whether that sufficed)")
    p.add_argument("--thorough", action="store_true",
                   help="gearcap.optimize's thorough search for every pattern (several times slower; small families)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file or partial run")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_enumerate)
