"""Whether a change to the solver's rules (a pruning radius, the starts) loses maxima on the cyclic band.

    python benches/compare_band_builds.py run <dir> <out.npz> [--seed 21] [--count 20000] [--thorough]
    python benches/compare_band_builds.py compare <before.npz> <after.npz>

`run` imports gearcap from <dir> (a copy of `python/gearcap` with the build under test, so that two
builds can be run side by side) and solves the cyclic band at n = 4..8 on six distributions of M_m:
the benchmark's G G^T + 0.1 n I (not its joint scaling), Wishart (n + 2 degrees of freedom), rank 2 plus a ridge of 1e-6..1e-1, 1e-3..1e-1
and 0.1..3, and unit-row Gram matrices plus 0.05 I; joints scaled by e^(+-3), rotor inertias
e^(-8..0); the band as is and with its rows and columns shuffled. It saves log A.C., `converged`, the
iterations and det(C)^(1/n) (which the solver's start rules switch on). `compare` counts, per row,
the instances whose log A.C. the second build has lower (or higher) by more than 1e-9 and where
`converged` differs, and prints the range of det(C)^(1/n) over those lower and higher. Session 29 used it to check the band's
pruning radius (docs/solver.md, "Pruning"): 2.4 x 10^6 mechanisms in about five minutes per build.
`--thorough` runs the same build's thorough search instead (session 35: how many maxima the default
misses; docs/solver.md, "The thorough search").
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

KINDS = ["bench", "wishart", "rank2a", "rank2b", "rank2c", "unitrow"]
RIDGES = {"rank2a": (-6, -1), "rank2b": (-3, -1), "rank2c": (-1, float(np.log10(3)))}


def mechanisms(kind: str, n: int, count: int, rng: np.random.Generator):
    """(M_m, rotor inertias) of one distribution, stacked."""
    if kind == "bench":
        G = rng.normal(size=(count, n, n))
        M = G @ G.transpose(0, 2, 1) + 0.1 * n * np.eye(n)
    elif kind == "wishart":
        G = rng.normal(size=(count, n, n + 2))
        M = G @ G.transpose(0, 2, 1)
    elif kind in RIDGES:
        G = rng.normal(size=(count, n, 2))
        M = G @ G.transpose(0, 2, 1) + 10 ** rng.uniform(*RIDGES[kind], size=(count, 1, 1)) * np.eye(n)
    elif kind == "unitrow":
        G = rng.normal(size=(count, n, n))
        G /= np.linalg.norm(G, axis=2, keepdims=True)
        M = G @ G.transpose(0, 2, 1) + 0.05 * np.eye(n)
    else:
        raise ValueError(kind)
    d = np.exp(rng.uniform(-3, 3, size=(count, n)))
    M = d[:, :, None] * M * d[:, None, :]
    return 0.5 * (M + M.transpose(0, 2, 1)), np.exp(rng.uniform(-8, 0, size=(count, n)))


def band(n: int) -> np.ndarray:
    # not bench_optimize.pattern: importing that module imports gearcap before `run` has put
    # the build under test first on sys.path
    P = np.eye(n, dtype=bool)
    P[np.arange(n), (np.arange(n) + 1) % n] = True
    return P


def run(pkg: str, out: str, seed: int, count: int, thorough: bool = False) -> None:
    sys.path.insert(0, pkg)
    import gearcap

    print(f"gearcap from {gearcap.__file__}")
    res = {}
    for n in range(4, 9):
        for k, kind in enumerate(KINDS):
            rng = np.random.default_rng([seed, n, k])
            Mm, rot = mechanisms(kind, n, count, rng)
            P = band(n)
            shuffled = P[rng.permutation(n)][:, rng.permutation(n)]
            J = np.broadcast_to(np.eye(n), Mm.shape)
            # C's eigenvalues' geometric mean, det(C)^(1/n) (C: M_m with a unit diagonal), which
            # the solver's start rules switch on (`single::rotations_due`, `band_scaling::due`)
            d = np.sqrt(np.einsum("kii->ki", Mm))
            gm = np.exp(np.linalg.slogdet(Mm / d[:, :, None] / d[:, None, :])[1] / n)
            # the keyword only when asked: builds from before session 35 have no `thorough`
            opt = {"thorough": True} if thorough else {}
            for tag, pattern in (("std", P), ("shuf", shuffled)):
                r = gearcap.optimize(Mm, J, rot, pattern, errors="nan", **opt)
                key = f"{n}_{kind}_{tag}"
                res[key + "_lac"] = np.asarray(r.log_ac)
                res[key + "_conv"] = np.asarray(r.converged)
                res[key + "_it"] = np.asarray(r.iterations)
                res[key + "_gm"] = gm
    np.savez(out, **res)


def compare(before: str, after: str) -> None:
    a, b = np.load(before), np.load(after)
    total = lower = higher = cdiff = 0
    gms: dict[str, list[float]] = {"lower": [], "higher": []}
    for key in sorted(k[:-4] for k in a.files if k.endswith("_lac")):
        d = b[key + "_lac"] - a[key + "_lac"]
        lo, hi = int(np.sum(d < -1e-9)), int(np.sum(d > 1e-9))
        cd = int(np.sum(a[key + "_conv"] != b[key + "_conv"]))
        total, lower, higher, cdiff = total + len(d), lower + lo, higher + hi, cdiff + cd
        if key + "_gm" in a.files:
            gms["lower"] += a[key + "_gm"][d < -1e-9].tolist()
            gms["higher"] += a[key + "_gm"][d > 1e-9].tolist()
        if lo or hi or cd:
            print(f"{key:18s} lower {lo} higher {hi} converged differs {cd} "
                  f"(worst {np.nanmin(d, initial=0.0):.3g}; at {np.flatnonzero(d < -1e-9)[:5].tolist()})")
    print(f"{total} instances: after lower by > 1e-9 on {lower}, higher on {higher}, converged differs on {cdiff}")
    for what, g in gms.items():
        if g:
            print(f"  {what}: det(C)^(1/n) from {min(g):.3f} to {max(g):.3f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("pkg")
    r.add_argument("out")
    r.add_argument("--seed", type=int, default=21)
    r.add_argument("--count", type=int, default=20000)
    r.add_argument("--thorough", action="store_true", help="gearcap.optimize(..., thorough=True)")
    c = sub.add_parser("compare")
    c.add_argument("before")
    c.add_argument("after")
    args = p.parse_args(argv)
    if args.cmd == "run":
        run(args.pkg, args.out, args.seed, args.count, args.thorough)
    else:
        compare(args.before, args.after)
    return 0


if __name__ == "__main__":
    sys.exit(main())
