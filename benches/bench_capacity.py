"""Throughput of gearcap.acceleration_capacity for one mechanism against 10^6 structure matrices.

    python benches/bench_capacity.py [--n 2 3 6] [--count 1000000] [--repeat 5]

Prints evals/s at n = 2, 3 and 6 for gearcap and for a stacked-numpy baseline measured in the same run
(det(M_m + A D A^T) and |det A| by np.linalg.det on the (N, n, n) stack, A D A^T by einsum), the ratio,
the targets of issue 2 (n = 2 >= 1e8, n = 3 >= 5e7, n = 6 >= 1.5e7 evals/s, each >= 20x the baseline)
and the memory-bandwidth ceiling of this machine (5.8e8 / 2.9e8 / 7.9e7 evals/s: reading A and writing
one float per evaluation). Best-of-several wall times. Needs an optimised build
(`maturin develop --release`; `--profile fast` is close).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

import gearcap

TARGET = {2: 1e8, 3: 5e7, 6: 1.5e7}
CEILING = {2: 5.8e8, 3: 2.9e8, 6: 7.9e7}
TARGET_RATIO = 20.0


def mechanism(n: int, rng: np.random.Generator):
    G = rng.normal(size=(n, n))
    Mm = G @ G.T + n * np.eye(n)
    Mm = 0.5 * (Mm + Mm.T) * 100.0
    H = rng.normal(size=(n, n))
    JtWJ = H @ H.T + np.eye(n)
    JtWJ = 0.5 * (JtWJ + JtWJ.T) * 300.0
    rotor = np.exp(rng.uniform(-3, -1, size=n))
    return Mm, JtWJ, rotor


def numpy_baseline(Mm, JtWJ, rotor, A):
    """Eq. (14) on the whole stack with numpy: det(M_m + A D A^T), |det A|, einsum for A D A^T."""
    M = Mm + np.einsum("nij,j,nkj->nik", A, rotor, A, optimize=False)
    return np.sqrt(np.linalg.det(JtWJ)) * np.abs(np.linalg.det(A)) / np.linalg.det(M)


def best_time(fn, repeat: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, nargs="+", default=[2, 3, 6])
    p.add_argument("--count", type=int, default=1_000_000)
    p.add_argument("--repeat", type=int, default=5, help="timings per kernel (gearcap); the baseline gets max(2, repeat // 2)")
    args = p.parse_args(argv)

    print(f"gearcap {gearcap.__version__}, numpy {np.__version__}, python {sys.version.split()[0]}")
    print(f"cpus {os.cpu_count()}, RAYON_NUM_THREADS={os.environ.get('RAYON_NUM_THREADS', '(unset)')}, "
          f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '(unset)')}")
    print(f"one mechanism, batches of N = {args.count:,} structure matrices, best of {args.repeat}\n")

    rng = np.random.default_rng(2024)
    rows = []
    ok_all = True
    for n in args.n:
        Mm, JtWJ, rotor = mechanism(n, rng)
        scale = np.sqrt(np.mean(np.diag(Mm)) / np.mean(rotor))
        A = rng.normal(size=(args.count, n, n)) * scale

        gearcap.acceleration_capacity(Mm, JtWJ, rotor, A[:1000])  # warm up the thread pool
        t_gc, ac = best_time(lambda A=A: gearcap.acceleration_capacity(Mm, JtWJ, rotor, A), args.repeat)
        t_np, base = best_time(lambda A=A: numpy_baseline(Mm, JtWJ, rotor, A), max(2, args.repeat // 2))

        # correctness: the whole batch against the numpy baseline, and a sample against slogdet
        relerr = np.abs(ac - base) / np.abs(base)
        k = rng.choice(args.count, size=200, replace=False)
        s_ld = []
        for i in k:
            la = np.linalg.slogdet(A[i])[1]
            lm = np.linalg.slogdet(Mm + A[i] @ np.diag(rotor) @ A[i].T)[1]
            s_ld.append(0.5 * np.linalg.slogdet(JtWJ)[1] + la - lm)
        s_err = np.max(np.abs(np.log(ac[k]) - np.array(s_ld)))
        cond = np.linalg.cond(A[k])
        agree = bool(np.median(relerr) < 1e-12 and s_err < 1e-8)
        ok_all &= agree

        e_gc, e_np = args.count / t_gc, args.count / t_np
        rows.append((n, e_gc, e_np, e_gc / e_np, TARGET.get(n), CEILING.get(n), np.median(relerr), np.max(relerr), s_err, np.median(cond)))
        del A, ac, base

    hdr = f"{'n':>2} {'gearcap ev/s':>13} {'numpy ev/s':>11} {'ratio':>7} {'target':>9} {'>=target':>8} {'>=20x':>6} {'ceiling':>9} {'of ceil':>7}"
    print(hdr)
    print("-" * len(hdr))
    for n, e_gc, e_np, ratio, tgt, ceil, *_ in rows:
        t_ok = "yes" if tgt and e_gc >= tgt else "NO"
        r_ok = "yes" if ratio >= TARGET_RATIO else "NO"
        tgt_s = f"{tgt:9.2e}" if tgt else f"{'-':>9}"
        ceil_s = f"{ceil:9.2e}" if ceil else f"{'-':>9}"
        frac = f"{100 * e_gc / ceil:6.1f}%" if ceil else f"{'-':>7}"
        print(f"{n:>2} {e_gc:13.3e} {e_np:11.3e} {ratio:6.1f}x {tgt_s} {t_ok:>8} {r_ok:>6} {ceil_s} {frac}")
    print("\ncorrectness (gearcap vs numpy baseline on the whole batch; log vs slogdet on 200 samples):")
    for n, *_, med, mx, s_err, cond in rows:
        print(f"  n = {n}: relative difference median {med:.1e}, max {mx:.1e} (median cond(A) {cond:.0f}); "
              f"max |log A.C. - slogdet reference| {s_err:.1e}")
    print("\nall agree" if ok_all else "\nDISAGREEMENT between gearcap and numpy")
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
