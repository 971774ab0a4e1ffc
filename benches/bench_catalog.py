"""Gear ratios from a catalog: what searching gains over rounding, and how fast the search runs.

    python benches/bench_catalog.py [--cases 200] [--seed 1]

(1) Quality: random 3-DOF mechanisms (optimal ratios mostly 5 to 100), patterns diagonal, upper and
    cyclic, catalog 5, 10, 20, 50, 100, 200: how often `gearcap.catalog_design` beats rounding
    each optimal ratio to its nearest catalog value, and by how much (A.C. ratio).
(2) Speed: the exhaustive search of one 6 x 6 upper-with-zeros design (12 free entries, 4 candidates
    each: 4^12 = 16.8e6 > the default cap, so `max_combinations` is raised to cover them) against the
    same combinations scored by a stacked-numpy eq. (14) (slogdet on (N, 6, 6) chunks), measured in
    the same run on a sample; prints designs/s for both and the ratio.
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

import gearcap


def mechanism(rng, n):
    X = rng.normal(size=(n, n))
    Mm = X @ X.T + 0.3 * np.eye(n)
    Y = rng.normal(size=(n, n))
    J = Y @ Y.T + 0.1 * np.eye(n)
    rot = 10 ** rng.uniform(-4.5, -2.5, n) * np.trace(Mm)  # optimal ratios mostly 5-100: inside the catalog
    return Mm, J, rot


def quality(cases: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    cat = [5, 10, 20, 50, 100, 200]
    pats = ("diagonal", "upper", "cyclic")
    gains = {p: [] for p in pats}
    losses = {p: [] for p in pats}
    for _ in range(cases):
        Mm, J, rot = mechanism(rng, 3)
        for pat in pats:
            r = gearcap.optimize(Mm, J, rot, pat, thorough=True)
            c = gearcap.catalog_design(Mm, J, rot, r.A, cat)
            losses[pat].append(c.loss)
            gains[pat].append(c.gain_over_nearest)
    g_all = np.concatenate([gains[p] for p in pats])
    wins = int(np.sum(g_all > 1e-12))
    print(f"quality: {g_all.size} designs, catalog {cat}; the search beat the nearest rounding in {wins} "
          f"({100 * wins / g_all.size:.0f} %), largest gain x{1 + g_all.max():.3g}")
    for p in pats:
        g, lo = np.array(gains[p]), np.array(losses[p])
        won = g[g > 1e-12]
        print(f"  {p:9s} beat rounding in {won.size:3d} of {g.size} (median gain where it did "
              f"{100 * np.median(won) if won.size else 0:.2f} %); median loss against the continuous optimum "
              f"{100 * np.median(lo):.2f} %")


def numpy_scores(Mm, J, rot, batch):
    M = Mm + np.einsum("kij,j,klj->kil", batch, rot, batch)
    _, ld_m = np.linalg.slogdet(M)
    _, ld_a = np.linalg.slogdet(batch)
    return 0.5 * np.linalg.slogdet(J)[1] + ld_a - ld_m


def speed(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 6
    Mm, J, rot = mechanism(rng, n)
    P = np.eye(n, dtype=bool)
    P[0, 1] = P[1, 2] = P[2, 3] = P[3, 4] = P[4, 5] = P[0, 5] = True  # 12 free entries
    A = gearcap.optimize(Mm, J, rot, P, thorough=True).A
    cat = np.geomspace(0.01, 1000.0, 100)  # every entry has 2 ratios on each side
    t0 = time.perf_counter()
    res = gearcap.catalog_design(Mm, J, rot, A, cat, neighbors=2, max_combinations=20_000_000)
    t_gc = time.perf_counter() - t0
    rate_gc = res.evaluated / t_gc
    # numpy on a sample of the same combinations (the first 2^18), same construction
    free = list(zip(*np.nonzero(A)))
    cands = []
    for i, j in free:
        k = np.searchsorted(cat, abs(A[i, j]))
        cands.append(np.copysign(cat[max(0, k - 2):k + 2], A[i, j]))
    sample = list(itertools.islice(itertools.product(*cands), 1 << 18))
    t0 = time.perf_counter()
    batch = np.broadcast_to(A, (len(sample), n, n)).copy()
    rows, cols = np.array([i for i, _ in free]), np.array([j for _, j in free])
    batch[:, rows, cols] = np.array(sample)
    for lo in range(0, len(sample), 1 << 16):
        numpy_scores(Mm, J, rot, batch[lo:lo + (1 << 16)])
    t_np = time.perf_counter() - t0
    rate_np = len(sample) / t_np
    print(f"speed: 6 x 6, 12 free entries, {res.search} over {res.evaluated:.3g} designs in {t_gc:.2f} s: "
          f"gearcap {rate_gc:.3g} designs/s, stacked numpy {rate_np:.3g} designs/s (on {len(sample)}), "
          f"ratio {rate_gc / rate_np:.1f}x; loss {100 * res.loss:.3f} %, gain over rounding {100 * res.gain_over_nearest:.3f} %")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cases", type=int, default=200)
    p.add_argument("--seed", type=int, default=1)
    a = p.parse_args()
    quality(a.cases, a.seed)
    speed(a.seed)


if __name__ == "__main__":
    main()
