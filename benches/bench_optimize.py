"""Throughput of gearcap.optimize on batches of random instances, against baselines measured in the same run.

    python benches/bench_optimize.py [--quick] [--count 100000] [--scipy-cases 200] [--repeat 3] [--min-time 1]

For each case (one pattern per run: diagonal n = 2, 3, 6; upper-with-zeros and cyclic band n = 3, 6; and,
without a target, the bidiagonal pattern at n = 3, whose solve takes the Newton path) it builds
`count` random instances (random SPD M_m and J^T W J, random rotor inertias), times gearcap.optimize on the whole
batch (the best of at least `repeat` calls, and of as many more as fit in `min_time` seconds), and measures
in the same run

  (a) for the diagonal pattern, a batched-numpy Newton baseline: Newton in u = log x, x_i = I_i g_ii^2 / M_m,ii,
      on G(u) = 0.5 sum u - log det(C + diag e^u) (C the correlation matrix of M_m), vectorised over the
      batch with np.linalg.solve on stacked (N, n, n) arrays, to the same tolerance (|dG/du|_inf <= tol);
  (b) scipy.optimize.minimize (BFGS, analytic gradient, started at the 1-DOF inertia match) per case on a
      sample of `scipy_cases` instances;

each timed the same way (the numpy baseline: at least `repeat - 1` calls; scipy: at least two passes over
the sample, the best pass), and prints solves/s, the ratios, the targets of issue 3 and the agreement of gearcap's log A.C. with the
baselines on the sample (gearcap must agree to 1e-9 and scipy must never be better by more than 1e-9).
`--quick` uses 10^4 instances, 50 scipy cases and a 0.2 s window (too few instances for the second thread
to pay off: its figures are not comparable with the targets). Needs an optimised build (`maturin develop --release`).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from scipy import optimize as so

import gearcap

TARGET = {("diagonal", 2): 5e7, ("diagonal", 3): 1e7, ("diagonal", 6): 1e6,
          ("upper_zeros", 3): 2e6, ("upper_zeros", 6): 1e5, ("cyclic", 3): 2e6, ("cyclic", 6): 1e5}
TARGET_SCIPY = 1000.0
# ("bidiagonal", 3) has no target: at n = 3 the other two general patterns have closed-form optima
# (upper with zeros is a split pattern, the cyclic band has `cycle3`), and this row shows the
# Newton path from the aligned starts at the same size.
CASES = [("diagonal", 2), ("diagonal", 3), ("diagonal", 6), ("upper_zeros", 3), ("upper_zeros", 6),
         ("cyclic", 3), ("cyclic", 6), ("bidiagonal", 3)]
TOL = 1e-12


def pattern(kind: str, n: int) -> np.ndarray:
    if kind == "diagonal":
        return np.eye(n, dtype=bool)
    if kind == "cyclic":
        P = np.eye(n, dtype=bool)
        P[np.arange(n), (np.arange(n) + 1) % n] = True
        return P
    if kind == "bidiagonal":  # the diagonal and the entries right of it, not cyclic
        return np.eye(n, dtype=bool) | np.eye(n, k=1, dtype=bool)
    if kind == "upper_zeros":  # upper triangle without (0, n-1) and (n-2, n-1)
        P = np.triu(np.ones((n, n), dtype=bool))
        P[0, n - 1] = False
        P[n - 2, n - 1] = False
        return P
    raise ValueError(kind)


def instances(n: int, count: int, rng: np.random.Generator):
    """Random SPD M_m (joints of different sizes), SPD J^T W J and rotor inertias, stacked."""
    G = rng.normal(size=(count, n, n))
    Mm = G @ G.transpose(0, 2, 1) + 0.1 * n * np.eye(n)
    d = np.exp(rng.uniform(-1.5, 1.5, size=(count, n))) * 10.0
    Mm = d[:, :, None] * Mm * d[:, None, :]
    Mm = 0.5 * (Mm + Mm.transpose(0, 2, 1))
    H = rng.normal(size=(count, n, n))
    J = H @ H.transpose(0, 2, 1) + 0.1 * n * np.eye(n)
    J = 0.5 * (J + J.transpose(0, 2, 1)) * 300.0
    rotor = np.exp(rng.uniform(-4, 0, size=(count, n)))
    return Mm, J, rotor


def log_ac(Mm, J, rotor, A):
    """log A.C. (eq. 14, W = I) on stacks, by slogdet."""
    M = Mm + np.einsum("...ij,...j,...kj->...ik", A, rotor, A)
    return 0.5 * np.linalg.slogdet(J)[1] + np.linalg.slogdet(A)[1] - np.linalg.slogdet(M)[1]


# ---- (a) batched numpy Newton for the diagonal pattern ------------------------------------------


def numpy_diagonal_newton(Mm, rotor, tol=TOL, max_iter=100):
    """Optimal diagonal A for every instance of the stack; returns (A, iterations used)."""
    N, n, _ = Mm.shape
    s = np.sqrt(np.einsum("kii->ki", Mm))
    C = Mm / s[:, :, None] / s[:, None, :]
    u = np.zeros((N, n))  # x = 1: the 1-DOF inertia match of each joint
    eye = np.eye(n, dtype=bool)
    active = np.arange(N)
    for it in range(max_iter):
        Ca, ua = C[active], u[active]
        x = np.exp(ua)
        M = Ca.copy()
        M[:, eye] += x
        Minv = np.linalg.inv(M)
        r = np.sqrt(x)
        W = r[:, :, None] * Minv * r[:, None, :]  # X^1/2 M^-1 X^1/2
        g = 0.5 - np.einsum("kii->ki", W)  # dG/du
        done = np.max(np.abs(g), axis=1) <= tol
        if done.all():
            break
        H = W * W
        H[:, eye] -= np.einsum("kii->ki", W)  # -diag(W) + W o W: negative definite
        step = np.linalg.solve(H, -g[:, :, None])[:, :, 0]
        step = np.clip(step, -2.0, 2.0)
        step[done] = 0.0
        u[active] = ua + step
        active = active[~done]
    x = np.exp(u)
    A = np.zeros((N, n, n))
    A[:, eye] = np.sqrt(x * s**2 / rotor)
    return A, it


# ---- (b) scipy per case ---------------------------------------------------------------------------


def scipy_one(Mm, rotor, P):
    n = P.shape[0]
    s = np.sqrt(np.diag(Mm))
    C = Mm / s[:, None] / s[None, :]
    idx = np.flatnonzero(P)

    def fun(v):
        Y = np.zeros(n * n)
        Y[idx] = v
        Y = Y.reshape(n, n)
        sign, lda = np.linalg.slogdet(Y)
        if sign == 0:
            return 1e300, np.zeros_like(v)
        M = C + Y @ Y.T
        G = np.linalg.inv(Y).T - 2.0 * np.linalg.solve(M, Y)
        return -(lda - np.linalg.slogdet(M)[1]), -G.reshape(-1)[idx]

    r = so.minimize(fun, np.eye(n).reshape(-1)[idx], jac=True, method="BFGS", options={"gtol": 1e-10, "maxiter": 2000})
    Y = np.zeros(n * n)
    Y[idx] = r.x
    return s[:, None] * Y.reshape(n, n) / np.sqrt(rotor)[None, :]


# ---- driver ---------------------------------------------------------------------------------------


def best_time(fn, repeat, min_time):
    """The best of at least `repeat` calls, and of as many more as start within `min_time` seconds.

    Why a time window and not only a count: on a shared 2-core machine another tenant's load comes
    and goes, and `repeat` calls of a fast case (2 ms each) all fall inside one such episode: the
    same build's best of 15 calls ranged 3.2e7-6.1e7 solves/s between runs, the best over one second
    5.9e7-6.1e7. Every rate here (gearcap, numpy, scipy) is timed this way.
    """
    best, out, k = float("inf"), None, 0
    t_end = time.perf_counter() + min_time
    while k < repeat or time.perf_counter() < t_end:
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
        k += 1
    return best, out


def fmt(x):
    return f"{'-':>9}" if x is None else f"{x:9.3g}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="10^4 instances, 50 scipy cases")
    p.add_argument("--count", type=int, default=None)
    p.add_argument("--scipy-cases", type=int, default=None)
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--min-time", type=float, default=None,
                   help="seconds over which each rate's best call is taken (default 1; 0.2 with --quick)")
    args = p.parse_args(argv)
    count = args.count or (10_000 if args.quick else 100_000)
    ns = args.scipy_cases or (50 if args.quick else 200)
    min_time = args.min_time if args.min_time is not None else (0.2 if args.quick else 1.0)
    print(f"gearcap {gearcap.__version__}  count={count}  scipy sample={ns}  tol={TOL:g}  "
          f"best over >= {args.repeat} calls and {min_time:g} s  "
          f"RAYON_NUM_THREADS={os.environ.get('RAYON_NUM_THREADS', 'unset')}  cpus={os.cpu_count()}")
    head = (f"{'pattern':<12}{'n':>2} | {'gearcap/s':>9} {'target':>9} {'ok':>3} | {'numpy/s':>9} {'gc/np':>9} | "
            f"{'scipy/s':>9} {'gc/scipy':>9} {'ok':>3} | {'max dlog np':>11} {'max dlog sp':>11} {'sp better':>9}")
    print(head)
    print("-" * len(head))
    rng = np.random.default_rng(2024)
    all_ok = True
    for kind, n in CASES:
        Mm, J, rot = instances(n, count, rng)
        P = pattern(kind, n)
        gearcap.optimize(Mm[:100], J[:100], rot[:100], P)  # warm-up
        t_gc, res = best_time(lambda: gearcap.optimize(Mm, J, rot, P, tol=TOL), args.repeat, min_time)
        gc_rate = count / t_gc
        conv = np.asarray(res.converged)
        lac_gc = np.asarray(res.log_ac)

        np_rate = gc_np = d_np = None
        if kind == "diagonal":
            t_np, (A_np, _) = best_time(lambda: numpy_diagonal_newton(Mm, rot), max(1, args.repeat - 1), min_time)
            np_rate = count / t_np
            gc_np = gc_rate / np_rate
            sample = rng.choice(count, size=min(count, 2000), replace=False)
            d_np = float(np.max(np.abs(log_ac(Mm[sample], J[sample], rot[sample], A_np[sample]) - lac_gc[sample])))
            dA = np.max(np.abs(np.asarray(res.A)[sample] - A_np[sample]) / np.max(np.abs(A_np[sample]), axis=(1, 2))[:, None, None])
            d_np = max(d_np, float(dA))

        idx = rng.choice(count, size=min(ns, count), replace=False)
        t_sp, A_sp = best_time(lambda: np.array([scipy_one(Mm[k], rot[k], P) for k in idx]), 2, min_time)
        sp_rate = len(idx) / t_sp
        diff = log_ac(Mm[idx], J[idx], rot[idx], A_sp) - lac_gc[idx]
        d_sp = float(np.max(np.abs(diff)))
        sp_better = float(np.max(diff))
        target = TARGET.get((kind, n))
        ok_t = target is None or gc_rate >= target
        ok_s = target is None or gc_rate / sp_rate >= TARGET_SCIPY
        agree = conv.all() and sp_better <= 1e-9 and (d_np is None or d_np <= 1e-9)
        all_ok &= ok_t and ok_s and agree
        print(f"{kind:<12}{n:>2} | {gc_rate:9.3g} {fmt(target)} {'-' if target is None else 'yes' if ok_t else 'NO':>3} | "
              f"{fmt(np_rate)} {fmt(gc_np)} | {sp_rate:9.3g} {gc_rate / sp_rate:9.3g} {'-' if target is None else 'yes' if ok_s else 'NO':>3} | "
              f"{'-' if d_np is None else f'{d_np:11.2e}':>11} {d_sp:11.2e} {sp_better:9.1e}"
              + ("" if agree else f"   DISAGREE (converged {conv.mean():.4f})"))
        sys.stdout.flush()
    print(f"\ntargets (issue 3): diagonal n=2 >= 5e7, n=3 >= 1e7, n=6 >= 1e6 solves/s; general n=3 >= 2e6, "
          f"n=6 >= 1e5; >= {TARGET_SCIPY:g}x scipy per case. dlog = |log A.C. difference| on the sample "
          f"(np: also max relative |dA|); 'sp better' = max(scipy log A.C. - gearcap's), must be <= 1e-9.")
    print("all targets met and results agree" if all_ok else "some targets NOT met or results disagree")
    return 0


if __name__ == "__main__":
    sys.exit(main())
