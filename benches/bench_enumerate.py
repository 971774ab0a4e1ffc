"""Benchmark: enumerate, optimize and rank whole families of gearing patterns (issue 5).

    python benches/bench_enumerate.py [--quick] [--json]

1. the n = 6 "upper" family (32 768 patterns) at one posture, end to end (enumeration in Rust,
   optimization, tables, triangle check, ranking): best of several runs;
2. the n = 4 "general" family (37 823 patterns) at 100 postures (3.8 million optimizations);
3. the same work by a per-pattern scipy loop (BFGS on log A.C. over the free entries, one start) on a
   sample of patterns, extrapolated, for the speed-up ratio.
Figures: patterns x postures per second. Target for 1: <= 0.2 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
from scipy import optimize as so

import gearcap
from gearcap.enumerate import PatternFamily, patterns_from_ids
from gearcap.sweep import sweep


def mechanism(n, seed, postures=None):
    rng = np.random.default_rng(seed)
    shape = () if postures is None else (postures,)
    X = rng.normal(size=shape + (n, n))
    Mm = X @ np.swapaxes(X, -1, -2) + n * np.eye(n)
    J = rng.normal(size=shape + (n, n))
    return Mm, np.swapaxes(J, -1, -2) @ J, rng.uniform(0.5, 2.0, n)


def run_sweep(Mm, JtJ, I, family, **kw):
    s = sweep(Mm, JtJ, I, family, **kw)
    rows = 0
    for t in s:
        rows += len(t)
    return rows, s.summary()


def scipy_one(Mm, I, pattern, rng):
    """One pattern at one posture by scipy BFGS (the per-case baseline)."""
    n = len(Mm)
    idx = np.flatnonzero(pattern.reshape(-1))

    def f(x):
        A = np.zeros(n * n)
        A[idx] = x
        A = A.reshape(n, n)
        sign, ld = np.linalg.slogdet(A)
        if sign == 0:
            return 1e6, np.zeros_like(x)
        M = Mm + (A * I) @ A.T
        g = np.linalg.inv(A).T - 2 * np.linalg.solve(M, A * I)
        return -(ld - np.linalg.slogdet(M)[1]), -g.reshape(-1)[idx]

    x0 = (np.eye(n) * np.sqrt(np.diag(Mm) / I)[None, :]).reshape(-1)[idx] + 0.1 * rng.normal(size=len(idx))
    return so.minimize(f, x0, jac=True, method="BFGS", options={"gtol": 1e-9})


def scipy_rate(Mm, I, ids, n, sample, seed=0):
    rng = np.random.default_rng(seed)
    pick = rng.choice(len(ids), min(sample, len(ids)), replace=False)
    P = patterns_from_ids(ids[pick], n)
    t = time.perf_counter()
    for p in P:
        scipy_one(Mm, I, p, rng)
    return len(P) / (time.perf_counter() - t)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 postures instead of 100, fewer repeats")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = {"cores": os.cpu_count(), "rayon_threads": os.environ.get("RAYON_NUM_THREADS", "all")}

    # 1. n = 6 upper, one posture, end to end
    Mm, JtJ, I = mechanism(6, 0)
    run_sweep(Mm, JtJ, I, "upper")  # warm-up
    times = []
    for _ in range(3 if args.quick else 7):
        t = time.perf_counter()
        rows, summ = run_sweep(Mm, JtJ, I, "upper")
        times.append(time.perf_counter() - t)
    best = min(times)
    assert rows == 32768 and summ.theory_ok
    ids6 = PatternFamily(6, "upper").ids()
    sp6 = scipy_rate(Mm, I, ids6, 6, 20 if args.quick else 60)
    out["upper_n6"] = {"patterns": rows, "seconds_best": best, "seconds_median": float(np.median(times)),
                       "per_second": rows / best, "scipy_per_second": sp6, "speedup": rows / best / sp6,
                       "target_seconds": 0.2}

    # 2. n = 4 general at 100 postures
    P = 10 if args.quick else 100
    Mm4, JtJ4, I4 = mechanism(4, 1, postures=P)
    t = time.perf_counter()
    rows4, summ4 = run_sweep(Mm4, JtJ4, I4, "general")
    dt = time.perf_counter() - t
    ids4 = PatternFamily(4, "general").ids()
    sp4 = scipy_rate(Mm4[0], I4, ids4, 4, 20 if args.quick else 60)
    out["general_n4"] = {"patterns": len(ids4), "postures": P, "rows": rows4, "seconds": dt,
                         "per_second": rows4 / dt, "scipy_per_second": sp4, "speedup": rows4 / dt / sp4,
                         "theory_ok": summ4.theory_ok}

    if args.json:
        print(json.dumps(out, indent=1))
        return
    u, g = out["upper_n6"], out["general_n4"]
    print(f"gearcap {gearcap.__version__}, {out['cores']} cores (RAYON_NUM_THREADS={out['rayon_threads']})")
    print(f"n = 6 upper, 32768 patterns x 1 posture, end to end: best {u['seconds_best']:.3f} s "
          f"(median {u['seconds_median']:.3f} s; target <= 0.2 s) = {u['per_second']:.3g} patterns/s; "
          f"scipy per pattern {u['scipy_per_second']:.3g}/s; ratio {u['speedup']:.0f}x")
    print(f"n = 4 general, {g['patterns']} patterns x {g['postures']} postures = {g['rows']} optimizations: "
          f"{g['seconds']:.2f} s = {g['per_second']:.3g} patterns*postures/s; scipy per case "
          f"{g['scipy_per_second']:.3g}/s; ratio {g['speedup']:.0f}x")


if __name__ == "__main__":
    main()
