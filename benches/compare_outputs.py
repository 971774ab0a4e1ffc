"""Whether two builds give the same bits: every output of `gearcap.optimize` on a fixed set of cases.

    python benches/compare_outputs.py run <dir> <out.npz>
    python benches/compare_outputs.py compare <before.npz> <after.npz>

`run` imports gearcap from <dir> (a copy of `python/gearcap` holding the build under test, so that
two builds can be run side by side) and saves every field of the result (A, M_r, ac, log_ac,
bound, ratio, the flags, iterations, grad_norm, status) for 25 patterns at n = 2..8 (diagonal,
upper, upper with zeros, the cyclic band as is and with rows and columns shuffled, random sparse,
full), each on four kinds of mechanism (random SPD; rank 2 plus a ridge of 1e-6..1e-1; everything
scaled by 1e-5; by 1e5), plus weights, a broadcast operand and bad instances (errors="nan").
`compare` lists the arrays whose bits differ (floats compared as integers, so -0 != +0 and NaNs
by payload). Session 30 used it for changes meant to keep every bit (docs/solver.md): 1 236 arrays
in about 30 seconds.
"""

from __future__ import annotations

import sys

import numpy as np

FIELDS = ["A", "M_r", "ac", "log_ac", "bound", "ratio", "attains_bound", "unique", "converged",
          "iterations", "grad_norm", "status"]
SCALES = {"plain": 1.0, "rank2": 1.0, "tiny": 1e-5, "huge": 1e5}


def instances(n: int, count: int, seed: int, kind: str):
    rng = np.random.default_rng(seed)
    if kind == "rank2":
        G = rng.normal(size=(count, n, 2))
        M = G @ G.transpose(0, 2, 1) + 10 ** rng.uniform(-6, -1, size=(count, 1, 1)) * np.eye(n)
    else:
        G = rng.normal(size=(count, n, n))
        M = G @ G.transpose(0, 2, 1) + 0.1 * n * np.eye(n)
    d = np.exp(rng.uniform(-3, 3, size=(count, n))) * SCALES[kind]
    M = d[:, :, None] * M * d[:, None, :]
    H = rng.normal(size=(count, n, n))
    J = H @ H.transpose(0, 2, 1) + 0.1 * n * np.eye(n)
    rot = np.exp(rng.uniform(-8, 0, size=(count, n))) * SCALES[kind]
    return 0.5 * (M + M.transpose(0, 2, 1)), 0.5 * (J + J.transpose(0, 2, 1)), rot


def patterns():
    def band(n, shuffle=False):
        P = np.eye(n, dtype=bool)
        P[np.arange(n), (np.arange(n) + 1) % n] = True
        if shuffle:
            rng = np.random.default_rng(n)
            P = P[rng.permutation(n)][:, rng.permutation(n)]
        return P

    def upper_zeros(n):
        P = np.triu(np.ones((n, n), dtype=bool))
        P[0, n - 1] = P[n - 2, n - 1] = False
        return P

    out = [(f"diagonal{n}", n, "diagonal") for n in (2, 3, 6)]
    for n in range(3, 9):
        out += [(f"band{n}", n, band(n)), (f"band_shuffled{n}", n, band(n, True))]
    for n in (3, 4, 6):
        out += [(f"upper_zeros{n}", n, upper_zeros(n)), (f"upper{n}", n, "upper")]
    for n in (4, 5, 6):
        rng = np.random.default_rng(10 + n)
        out.append((f"sparse{n}", n, np.eye(n, dtype=bool) | (rng.uniform(size=(n, n)) < 0.3)))
    return out + [("full3", 3, "full")]


def run(pkg: str, out: str) -> None:
    sys.path.insert(0, pkg)
    import gearcap

    arrays = {}

    def save(key, r):
        for f in FIELDS:
            arrays[f"{key}/{f}"] = np.asarray(getattr(r, f))

    seed = 1
    for key, n, P in patterns():
        for kind in SCALES:
            seed += 1
            Mm, J, rot = instances(n, 3000 if n <= 6 else 1500, seed, kind)
            save(f"{key}/{kind}", gearcap.optimize(Mm, J, rot, P, errors="nan"))
    Mm, J, rot = instances(6, 500, 99, "plain")
    band6 = {key: P for key, _, P in patterns()}["band6"]
    w = np.exp(np.random.default_rng(5).uniform(-1, 1, size=(500, 6)))
    save("w_phi", gearcap.optimize(Mm, J, rot, band6, w_phi=w, errors="nan"))
    save("broadcast", gearcap.optimize(Mm, J[0], rot[0], band6, errors="nan"))
    bad = Mm.copy()
    bad[3, 0, 0] = np.nan
    bad[7] = -bad[7]
    bad[11, 0, 1] += 1.0
    save("bad", gearcap.optimize(bad, J, rot, band6, errors="nan"))
    np.savez(out, **arrays)
    print(f"{len(arrays)} arrays from {gearcap.__file__}")


def compare(a_path: str, b_path: str) -> int:
    a, b = np.load(a_path), np.load(b_path)
    if set(a.files) != set(b.files):
        only = sorted(set(a.files) ^ set(b.files))
        print(f"different array sets: {len(only)} arrays in one file only, e.g. {only[:5]}")
        return 1
    differ = []
    for k in a.files:
        x, y = a[k], b[k]
        if x.dtype.kind == "f":
            same = x.shape == y.shape and np.array_equal(x.view(np.uint64), y.view(np.uint64))
        else:
            same = np.array_equal(x, y)
        if not same:
            differ.append(k)
    for k in differ:
        print("differs:", k)
    print(f"{len(a.files)} arrays, {len(differ)} differ")
    return 1 if differ else 0


if __name__ == "__main__":
    if len(sys.argv) == 4 and sys.argv[1] == "run":
        run(sys.argv[2], sys.argv[3])
    elif len(sys.argv) == 4 and sys.argv[1] == "compare":
        sys.exit(compare(sys.argv[2], sys.argv[3]))
    else:
        sys.exit(__doc__)
