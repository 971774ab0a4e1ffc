"""Benchmark of gear ratios within limits and of motor selection (README, "Gear ratios within limits").

    python benches/bench_bounded.py [--designs 40] [--seed 0]

(a) `gearcap.bounded_design` on random mechanisms (n = 3 and 6; diagonal, upper, cyclic) with limits
    that cut into the optimum (caps at 30-90 % of some entries, floors above others), against scipy's
    L-BFGS-B from the same number of starts (the clipped optimum and random points in the box, eq. 14
    in numpy) in the same run: time per design, and how often / by how much either is better.
(b) `gearcap.select_motors` with 4-5 candidate motors per line and a ratio cap: combinations, limited
    solves, time, and how much the best set beats each line's largest W_phi / I.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from box_reference import scipy_box  # noqa: E402
from posture_reference import random_mechanism  # noqa: E402

import gearcap  # noqa: E402


def _limits(rng, A):
    n = A.shape[0]
    mag = np.abs(A)
    hi = np.where((rng.random((n, n)) < 0.5) & (A != 0), mag * rng.uniform(0.3, 0.9, (n, n)), np.inf)
    lo = np.where((rng.random((n, n)) < 0.3) & ~np.isfinite(hi) & (A != 0), mag * rng.uniform(1.1, 2.0, (n, n)), 0.0)
    return lo, hi


def part_a(designs: int, seed: int) -> None:
    print("(a) bounded_design against scipy L-BFGS-B (10 starts each), per design")
    print(f"{'n':>2} {'pattern':>9} {'gearcap ms':>10} {'scipy ms':>9} {'ratio':>6} {'sp better':>9} {'max sp gain':>11} "
          f"{'gc better':>9} {'max gc gain':>11}")
    for n in (3, 6):
        for pat in ("diagonal", "upper", "cyclic"):
            rng = np.random.default_rng(seed + 17 * n)
            t_gc = t_sp = 0.0
            sp_better = gc_better = 0
            sp_gain = gc_gain = 0.0
            for _ in range(designs):
                Mm, J, rot = random_mechanism(rng, n, rot_decades=(-4.0, -2.0))
                A = gearcap.optimize(Mm, J, rot, pat, thorough=True).A
                lo, hi = _limits(rng, A)
                t = time.perf_counter()
                res = gearcap.bounded_design(Mm, J, rot, A, ratio_max=hi, ratio_min=lo)
                t_gc += time.perf_counter() - t
                t = time.perf_counter()
                ref = scipy_box(Mm, J, rot, A, lo, hi, starts=9, seed=int(rng.integers(1 << 30)))
                t_sp += time.perf_counter() - t
                d = ref - res.log_score
                if d > 1e-9:
                    sp_better += 1
                    sp_gain = max(sp_gain, d)
                elif d < -1e-9:
                    gc_better += 1
                    gc_gain = max(gc_gain, -d)
            print(f"{n:>2} {pat:>9} {1e3 * t_gc / designs:>10.2f} {1e3 * t_sp / designs:>9.1f} {t_sp / t_gc:>5.1f}x "
                  f"{sp_better:>9} {sp_gain:>11.2e} {gc_better:>9} {gc_gain:>11.2e}", flush=True)


def part_b(seed: int) -> None:
    print("(b) select_motors with a ratio cap (the cap: the median optimal ratio for the middle rotor inertia)")
    print(f"{'n':>2} {'motors':>6} {'pattern':>9} {'combinations':>12} {'solves':>6} {'exhaustive':>10} {'s':>6} "
          f"{'gain over W_phi/I rule':>22}")
    rng = np.random.default_rng(seed)
    for n, k in ((3, 5), (6, 4)):
        for trial in range(2):
            Mm, J, _ = random_mechanism(rng, n)
            tr = np.trace(Mm)
            motors = [dict(name=f"m{i}", rotor_inertia=float(tr * 10 ** rng.uniform(-4, -2)),
                           torque=float(10 ** rng.uniform(-0.3, 0.3))) for i in range(k)]
            mid = float(np.median([m["rotor_inertia"] for m in motors]))
            for pat in ("diagonal", "upper"):
                A1 = gearcap.optimize(Mm, J, np.full(n, mid), pat).A
                cap = float(np.median(np.abs(A1[A1 != 0])))
                t = time.perf_counter()
                sel = gearcap.select_motors(Mm, J, pat, motors, ratio_max=cap)
                dt = time.perf_counter() - t
                print(f"{n:>2} {k:>6} {pat:>9} {sel.combinations:>12} {sel.solves:>6} {str(sel.exhaustive):>10} {dt:>6.2f} "
                      f"{100 * sel.gain_over_rule:>21.1f}%", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--designs", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print(f"gearcap {gearcap.__version__}")
    part_a(args.designs, args.seed)
    part_b(args.seed)


if __name__ == "__main__":
    main()
