"""Benchmark of gear ratios within limits and of motor selection (README, "Gear ratios within limits").

    python benches/bench_bounded.py [--designs 40] [--seed 0]

(a) `gearcap.bounded_design` on random mechanisms (n = 3 and 6; diagonal, upper, cyclic) with limits
    that cut into the optimum (caps at 30-90 % of some entries, floors above others), against scipy's
    L-BFGS-B from the same number of starts in each of the same sign choices (the clipped optimum and
    random points in the box, eq. 14 in numpy) in the same run: time per design, and how often / by how
    much either is better.
(b) `gearcap.select_motors` with 4-5 candidate motors per line and a ratio cap, or ("upper") floors on the
    couplings at 1.5 times their median (nearly every coupling pressed against its floor, so up to 1 024
    sign choices per set): combinations, limited solves, time, and how much the best set beats each
    line's largest W_phi / I.
(c) a whole family ranked by its designs within the limits (`gearcap enumerate` with limits): patterns
    solved within the limits until no other can enter the top 10, time per pattern against scipy's, and
    how many of the top 10 within the limits are not in the unlimited top 10.
(d) the max-min objectives within limits (one design for 4 postures) against SLSQP on the epigraph
    form: time per design, and how often scipy is better by more than 1e-8 in log.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1] / "tests"))
from box_reference import scipy_box, scipy_box_maxmin  # noqa: E402
from posture_reference import random_mechanism  # noqa: E402

import gearcap  # noqa: E402


def _choices(A, lo):
    """A with the sign choices gearcap solves for its entries with a floor (`gearcap.bounded._sign_variants`:
    all of them up to 1024, else those of the 10 entries pressed hardest against their floor), so that
    scipy searches the same boxes as gearcap, no more; of more than 64 (where gearcap screens them), the
    first 64."""
    from gearcap.bounded import _press, _sign_variants

    return [np.abs(A) * s for s in _sign_variants(np.where(A < 0, -1.0, 1.0), (A != 0) & (lo > 0), _press(A, lo))[:64]]


def _limits(rng, A):
    n = A.shape[0]
    mag = np.abs(A)
    hi = np.where((rng.random((n, n)) < 0.5) & (A != 0), mag * rng.uniform(0.3, 0.9, (n, n)), np.inf)
    lo = np.where((rng.random((n, n)) < 0.3) & ~np.isfinite(hi) & (A != 0), mag * rng.uniform(1.1, 2.0, (n, n)), 0.0)
    return lo, hi


def part_a(designs: int, seed: int) -> None:
    print("(a) bounded_design against scipy L-BFGS-B (26 starts each: as many as gearcap runs), per design")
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
                ref = scipy_box(Mm, J, rot, A, lo, hi, starts=25, seed=int(rng.integers(1 << 30)), choices=_choices(A, lo))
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
    print("(b) select_motors with a ratio cap (the median optimal ratio for the middle rotor inertia), or floors on the "
          "couplings (1.5 times their median)")
    print(f"{'n':>2} {'motors':>6} {'pattern':>9} {'limit':>5} {'combinations':>12} {'solves':>6} {'exhaustive':>10} "
          f"{'s':>6} {'gain over W_phi/I rule':>22}")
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
                limits = [("cap", dict(ratio_max=float(np.median(np.abs(A1[A1 != 0])))))]
                off = ~np.eye(n, dtype=bool) & (A1 != 0)
                if off.any():
                    limits.append(("floor", dict(ratio_min=np.where(off, 1.5 * float(np.median(np.abs(A1[off]))), 0.0))))
                for name, kw in limits:
                    t = time.perf_counter()
                    sel = gearcap.select_motors(Mm, J, pat, motors, **kw)
                    dt = time.perf_counter() - t
                    print(f"{n:>2} {k:>6} {pat:>9} {name:>5} {sel.combinations:>12} {sel.solves:>6} {str(sel.exhaustive):>10} "
                          f"{dt:>6.2f} {100 * sel.gain_over_rule:>21.1f}%", flush=True)


def part_c(seed: int) -> None:
    """A whole family ranked by its designs within the limits (`gearcap enumerate` with limits)."""
    from gearcap.config import parse_config
    from gearcap.report_limits import POOL, limits_ranking
    from gearcap.sweep import sweep

    print("(c) a family ranked within the limits (coupling ratios >= a floor, reducers <= a cap), top 10")
    print(f"{'n':>2} {'family':>7} {'floor':>5} {'patterns':>8} {'sweep s':>7} {'examined':>8} {'exhaustive':>10} "
          f"{'gap %':>6} {'limits s':>8} {'ms/pattern':>10} {'new in top 10':>13} {'scipy ms/pattern':>16}")
    rng = np.random.default_rng(seed + 5)
    for n, family in ((4, "general"), (6, "upper")):
        Mm, J, rot = random_mechanism(rng, n, rot_decades=(-4.0, -2.0))
        A = gearcap.optimize(Mm, J, rot, "diagonal").A
        cap = float(np.median(np.abs(np.diag(A))))
        for floor in (1.0, 5.0):
            prob = parse_config({"name": "bench", "mechanism": {"inertia": Mm.tolist(), "jtwj": J.tolist()},
                                 "motors": {"rotor_inertia": rot.tolist()},
                                 "gearing": {"ratio_max": {"diagonal": cap, "off_diagonal": "inf"},
                                             "ratio_min": {"diagonal": 0.0, "off_diagonal": floor}}})
            t = time.perf_counter()
            summ = sweep(prob.Mm, prob.JtWJ, prob.rotor_inertia, family, prob.w_phi, top=POOL).summary()
            t_sweep = time.perf_counter() - t
            t = time.perf_counter()
            lim, _, designs = limits_ranking(prob, summ.top, 10, summ.patterns)
            t_lim = time.perf_counter() - t
            new = len({d["pattern_id"] for d in lim["designs"]} - {r["pattern_id"] for r in summ.top[:10]})
            # the baseline: scipy within the same limits for the best pattern within them (over the same sign
            # choices: up to 64 at 26 starts each, which takes scipy minutes at n = 6)
            t = time.perf_counter()
            Ad = np.asarray(designs[0]["A"])
            scipy_box(Mm, J, rot, Ad, prob.ratio_min, prob.ratio_max, starts=25, choices=_choices(Ad, prob.ratio_min))
            t_sp = time.perf_counter() - t
            print(f"{n:>2} {family:>7} {floor:>5g} {summ.patterns:>8} {t_sweep:>7.2f} {lim['examined']:>8} "
                  f"{str(lim['exhaustive']):>10} {100 * np.expm1(lim['gap'] or 0.0):>6.2f} {t_lim:>8.2f} {1e3 * t_lim / lim['examined']:>10.2f} {new:>13} "
                  f"{1e3 * t_sp:>16.0f}", flush=True)


def part_d(designs: int, seed: int) -> None:
    """The max-min objectives within limits against SLSQP on the epigraph form (n = 3, K = 4)."""
    print("(d) max-min within limits (worst, worst_ratio; n = 3, K = 4 postures) against SLSQP (8 starts)")
    print(f"{'objective':>11} {'pattern':>9} {'gearcap ms':>10} {'scipy ms':>9} {'ratio':>6} {'sp better':>9} {'max sp gain':>11}")
    for obj in ("worst", "worst_ratio"):
        for pat in ("diagonal", "upper", "cyclic"):
            rng = np.random.default_rng(seed + 300)
            t_gc = t_sp = 0.0
            better, gain = 0, 0.0
            for _ in range(designs):
                Mm, J, rot = random_mechanism(rng, 3, 4)
                A = gearcap.optimize_over_postures(Mm, J, rot, pat, objective=obj, thorough=True).A
                hi = np.where(rng.random((3, 3)) < 0.5, rng.uniform(0.3, 0.9) * np.abs(A), np.inf)
                t = time.perf_counter()
                res = gearcap.bounded_design(Mm, J, rot, A, ratio_max=hi, objective=obj)
                t_gc += time.perf_counter() - t
                t = time.perf_counter()
                ref = scipy_box_maxmin(Mm, J, rot, A, np.zeros((3, 3)), hi, ratio=(obj == "worst_ratio"), starts=8,
                                       seed=int(rng.integers(1 << 30)))
                t_sp += time.perf_counter() - t
                if ref > res.log_score + 1e-8:
                    better += 1
                    gain = max(gain, ref - res.log_score)
            print(f"{obj:>11} {pat:>9} {1e3 * t_gc / designs:>10.1f} {1e3 * t_sp / designs:>9.0f} {t_sp / t_gc:>5.1f}x "
                  f"{better:>9} {gain:>11.2e}", flush=True)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--designs", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print(f"gearcap {gearcap.__version__}")
    part_a(args.designs, args.seed)
    part_b(args.seed)
    part_c(args.seed)
    part_d(max(1, args.designs // 4), args.seed)


if __name__ == "__main__":
    main()
