"""gearcap.optimize_over_postures (issue 3, "Beyond the paper: one design for many postures").

The reference is independent of gearcap (numpy eq. 14 / eq. 42 and scipy optimisers): see
posture_reference.py.
"""

from __future__ import annotations

import functools
import os
import subprocess
import sys

import numpy as np
import pytest

import gearcap
from gearcap import GearcapError, optimize_over_postures
from posture_reference import Reference, log_ac_np, log_bound_np

# the numpy / scipy reference lives in posture_reference.py (shared with the config tests)


# ---- instances and patterns --------------------------------------------------------------------------


def _spd(rng, n):
    X = rng.normal(size=(n, n))
    return X @ X.T / n + 0.3 * np.eye(n)


def postures(n, K, seed, balanced=False):
    """(Mm (K, n, n), JtWJ (K, n, n), rotor (n,)): K postures of one mechanism (joints of different sizes).

    balanced: one J^T W J, rescaled per posture so that every posture has the same bound, eq. (42): then
    no posture dominates and the worst-case optimum has several active postures.
    """
    rng = np.random.default_rng(seed)
    S = np.exp(rng.uniform(-1.0, 1.5, n))
    base = _spd(rng, n)
    Mm = np.stack([S[:, None] * (base + 0.7 * _spd(rng, n)) * S[None, :] for _ in range(K)])
    J = np.stack([_spd(rng, n) * np.exp(rng.uniform(0.0, 2.0)) for _ in range(K)])
    rotor = np.exp(rng.uniform(-4.0, -1.0, n))
    if balanced:
        J = np.broadcast_to(J[0], J.shape).copy()
        lb = np.array([log_bound_np(Mm[k : k + 1], J[k], rotor)[0] for k in range(K)])
        J *= np.exp(2.0 * (lb.max() - lb) / n)[:, None, None]
    return Mm, J, rotor


def upper_with_zeros(n):
    P = np.triu(np.ones((n, n), bool))
    P[0, n - 1] = False
    P[n - 2, n - 1] = False
    return P


PATTERNS = {
    "diagonal": lambda n: np.eye(n, dtype=bool),
    "upper": lambda n: np.triu(np.ones((n, n), bool)),
    "upper_zeros": upper_with_zeros,
    "cyclic": lambda n: np.eye(n, dtype=bool) | np.roll(np.eye(n, dtype=bool), 1, axis=1),
    "full": lambda n: np.ones((n, n), bool),
}


def family(P):
    """More free entries than n(n+1)/2: the optimum is a whole family."""
    n = P.shape[0]
    return int(P.sum()) > n * (n + 1) // 2


def close_log(a, b, tol):
    return abs(a - b) <= tol * max(1.0, abs(b))


GRID = [
    (n, p, K)
    for n in (2, 3, 4)
    for p in PATTERNS
    for K in range(1, 6)
    if not (p == "upper_zeros" and n == 2)  # at n = 2 it is the diagonal
]


def _seed(n, p, K):
    return 1000 * n + 37 * K + sorted(PATTERNS).index(p)


@functools.lru_cache(maxsize=None)
def case(n, p, K, balanced):
    Mm, J, rotor = postures(n, K, _seed(n, p, K), balanced=balanced)
    return Mm, J, rotor, PATTERNS[p](n)


@functools.lru_cache(maxsize=None)
def reference_values(n, p, K, balanced, objective):
    Mm, J, rotor, P = case(n, p, K, balanced)
    ref = Reference(Mm, J, rotor, P)
    fm, vm = ref.mean_log(seed=_seed(n, p, K))
    if objective == "mean_log":
        return fm
    return ref.worst(seed=_seed(n, p, K), extra=[vm])[0]


# ---- against scipy ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("objective", ["mean_log", "worst"])
@pytest.mark.parametrize("n,p,K", GRID, ids=[f"n{n}-{p}-K{K}" for n, p, K in GRID])
def test_against_scipy(n, p, K, objective):
    balanced = objective == "worst"
    Mm, J, rotor, P = case(n, p, K, balanced)
    res = optimize_over_postures(Mm, J, rotor, P, objective=objective)
    best = reference_values(n, p, K, balanced, objective)
    # gearcap's per-posture numbers are those of its own A, by eq. (14)
    mine = log_ac_np(Mm, J, rotor, res.A)
    np.testing.assert_allclose(res.log_ac, mine, rtol=0, atol=1e-10 * max(1.0, np.abs(mine).max()))
    np.testing.assert_allclose(res.ac, np.exp(mine), rtol=1e-10)
    if objective == "mean_log":
        value = res.objective
        assert close_log(value, float(np.mean(mine)), 1e-12)
        assert res.status == 0 and res.converged
    else:
        value = float(np.log(res.objective))
        # the same number up to the last bit (Rust's exp vs numpy's)
        np.testing.assert_allclose(res.objective, np.min(res.ac), rtol=4e-16)
        assert res.worst_posture == int(np.argmin(res.ac))
        if not family(P):  # family patterns: see test_worst_converges (xfail)
            assert res.status == 0 and res.converged
    tol = max(1.0, abs(best))
    assert value >= best - 1e-9 * tol, f"scipy found a better design: {best!r} > {value!r}"
    assert close_log(value, best, 1e-7)


def test_mean_log_weighted_against_scipy():
    for n, p, K in [(2, "upper", 3), (3, "diagonal", 4), (3, "cyclic", 2), (4, "upper_zeros", 5), (3, "full", 3)]:
        Mm, J, rotor, P = case(n, p, K, False)
        w = np.random.default_rng(K).uniform(0.1, 3.0, K)
        res = optimize_over_postures(Mm, J, rotor, P, weights=w)
        best, _ = Reference(Mm, J, rotor, P, weights=w).mean_log(seed=n)
        mine = log_ac_np(Mm, J, rotor, res.A)
        assert close_log(res.objective, float(w @ mine / w.sum()), 1e-12)
        assert res.objective >= best - 1e-9 * max(1.0, abs(best))
        assert close_log(res.objective, best, 1e-7)


# ---- one posture, bounds and ratios -----------------------------------------------------------------


@pytest.mark.parametrize("objective", ["mean_log", "worst"])
@pytest.mark.parametrize("n,p", [(n, p) for n, p, K in GRID if K == 1])
def test_one_posture_is_optimize(n, p, objective):
    Mm, J, rotor, P = case(n, p, 1, False)
    res = optimize_over_postures(Mm, J, rotor, P, objective=objective)
    one = gearcap.optimize(Mm[0], J[0], rotor, P)
    assert res.ac.shape == (1,)
    np.testing.assert_allclose(res.ac[0], one.ac, rtol=1e-10)
    np.testing.assert_allclose(res.bound[0], one.bound, rtol=1e-12)
    np.testing.assert_allclose(res.ratio[0], one.ratio, rtol=1e-10)
    value = res.objective if objective == "mean_log" else np.log(res.objective)
    assert close_log(value, one.log_ac, 1e-10)


@pytest.mark.parametrize("objective", ["mean_log", "worst"])
def test_ratio_to_own_bound(objective):
    for n, p, K in [(2, "diagonal", 3), (3, "upper", 4), (3, "cyclic", 5), (4, "upper_zeros", 2), (4, "full", 3)]:
        for balanced in (False, True):
            Mm, J, rotor, P = case(n, p, K, balanced)
            w_phi = np.exp(np.random.default_rng(n + K).uniform(-1, 1, n))
            res = optimize_over_postures(Mm, J, rotor, P, objective=objective, w_phi=w_phi)
            lb = log_bound_np(Mm, J, rotor, w_phi)
            la = log_ac_np(Mm, J, rotor, res.A, w_phi)
            np.testing.assert_allclose(res.bound, np.exp(lb), rtol=1e-12)
            np.testing.assert_allclose(res.ac, np.exp(la), rtol=1e-10)
            np.testing.assert_allclose(res.ratio, np.exp(la - lb), rtol=1e-10)
            np.testing.assert_allclose(res.ratio, res.ac / res.bound, rtol=1e-12)
            assert np.all(res.ratio <= 1 + 1e-12)
            for k in range(K):  # every posture's A.C. is at most what a design for it alone reaches
                alone = gearcap.optimize(Mm[k], J[k], rotor, P, w_phi)
                assert res.ac[k] <= alone.ac * (1 + 1e-10)


def test_w_phi_shifts_every_posture():
    Mm, J, rotor, P = case(3, "upper", 4, True)
    w_phi = np.array([0.5, 2.0, 3.0])
    for objective in ("mean_log", "worst"):
        a = optimize_over_postures(Mm, J, rotor, P, objective=objective)
        b = optimize_over_postures(Mm, J, rotor, P, objective=objective, w_phi=w_phi)
        np.testing.assert_allclose(b.log_ac, a.log_ac + 0.5 * np.log(w_phi).sum(), rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.ratio, a.ratio, rtol=1e-9)


# ---- the worst case ------------------------------------------------------------------------------------


WORST_CASES = [(n, p, K, bal) for n, p, K in GRID if K >= 2 for bal in (False, True)]


def test_worst_optimality_structure():
    """objective = min A.C.; at the optimum two postures are active, or the worst posture's own optimum is feasible."""
    n_active = n_alone = 0
    for n, p, K, balanced in WORST_CASES:
        Mm, J, rotor, P = case(n, p, K, balanced)
        res = optimize_over_postures(Mm, J, rotor, P, objective="worst")
        np.testing.assert_allclose(res.objective, np.min(res.ac), rtol=4e-16)
        k0 = res.worst_posture
        active = np.abs(res.log_ac - res.log_ac[k0]) <= 1e-6
        if active.sum() >= 2:
            n_active += 1
            continue
        # one active posture: the design must be that posture's own optimum, and it is feasible for the others
        alone = gearcap.optimize(Mm[k0], J[k0], rotor, P)
        assert close_log(res.log_ac[k0], alone.log_ac, 1e-9), (n, p, K, balanced)
        assert np.all(log_ac_np(Mm, J, rotor, alone.A) >= alone.log_ac - 1e-9 * max(1, abs(alone.log_ac)))
        n_alone += 1
    assert n_active >= 20 and n_alone >= 10  # both kinds of optimum occur


def test_worst_never_below_mean_log_design_and_vice_versa():
    for n, p, K in [(2, "upper", 4), (3, "diagonal", 3), (3, "upper_zeros", 5), (4, "cyclic", 4)]:
        Mm, J, rotor, P = case(n, p, K, True)
        m = optimize_over_postures(Mm, J, rotor, P, objective="mean_log")
        w = optimize_over_postures(Mm, J, rotor, P, objective="worst")
        assert w.objective >= np.min(m.ac) * (1 - 1e-10)
        assert m.objective >= np.mean(w.log_ac) - 1e-10 * max(1, abs(m.objective))


# ---- worst_ratio: the max-min of A.C./bound ---------------------------------------------------------


@pytest.mark.parametrize("n,p,K", [(2, "diagonal", 3), (3, "diagonal", 4), (3, "upper_zeros", 3), (3, "cyclic", 4),
                                   (4, "upper", 3), (4, "cyclic", 3)])
def test_worst_ratio_against_scipy(n, p, K):
    # unbalanced postures: their bounds differ, so the max-min of A.C. and of A.C./bound differ too
    Mm, J, rotor, P = case(n, p, K, False)
    res = optimize_over_postures(Mm, J, rotor, P, objective="worst_ratio")
    lb = log_bound_np(Mm, J, rotor)
    lr = log_ac_np(Mm, J, rotor, res.A) - lb
    np.testing.assert_allclose(np.log(res.ratio), lr, rtol=0, atol=1e-10)
    assert np.isclose(res.objective, np.exp(lr.min()), rtol=1e-12)
    # independently: log A.C._k - log bound_k = (with J^T W J_k := M_m,k) log A.C._k + a constant of k,
    # so scipy's max-min of A.C. with J_k = M_m,k is the max-min of the ratio
    ref = Reference(Mm, Mm, rotor, P)
    _, vm = ref.mean_log(seed=_seed(n, p, K))
    _, vx = ref.worst(seed=_seed(n, p, K), starts=3, extra=[vm])
    best = np.min(log_ac_np(Mm, J, rotor, ref.A(vx)) - lb)
    assert lr.min() >= best - 1e-9 * max(1.0, abs(best)), (lr.min(), best)
    # and it is not the "worst" design in general: that one lets the smallest bound decide
    worst = optimize_over_postures(Mm, J, rotor, P, objective="worst")
    assert lr.min() >= np.min(np.log(worst.ratio)) - 1e-12


def test_worst_ratio_ignores_how_each_posture_weighs_the_task():
    # A.C./bound does not depend on J^T W_x J_k: rescaling it per posture changes no design
    Mm, J, rotor, P = case(3, "upper_zeros", 4, False)
    a = optimize_over_postures(Mm, J, rotor, P, objective="worst_ratio")
    c = np.array([1e-6, 1.0, 3e3, 0.2])
    b = optimize_over_postures(Mm, J * c[:, None, None], rotor, P, objective="worst_ratio")
    np.testing.assert_allclose(b.A, a.A, rtol=1e-8, atol=1e-12 * np.abs(a.A).max())
    np.testing.assert_allclose(b.ratio, a.ratio, rtol=1e-9)
    np.testing.assert_allclose(b.log_ac - a.log_ac, 1.5 * np.log(c), rtol=0, atol=1e-9)
    # with equal bounds it is the "worst" objective
    Mb, Jb, rb, Pb = case(3, "upper_zeros", 4, True)
    w = optimize_over_postures(Mb, Jb, rb, Pb, objective="worst")
    r = optimize_over_postures(Mb, Jb, rb, Pb, objective="worst_ratio")
    np.testing.assert_allclose(np.log(r.ratio).min(), np.log(w.ratio).min(), rtol=0, atol=1e-9)


def test_worst_ratio_takes_no_weights_and_flags_bad_postures():
    Mm, J, rotor = _good()
    with pytest.raises(GearcapError, match="weights: only used by objective='mean_log'"):
        optimize_over_postures(Mm, J, rotor, "upper", weights=np.ones(len(Mm)), objective="worst_ratio")
    bad = Mm.copy()
    bad[1] = -bad[1]
    with pytest.raises(GearcapError, match="Mm"):
        optimize_over_postures(bad, J, rotor, "upper", objective="worst_ratio")
    res = optimize_over_postures(bad, J, rotor, "upper", objective="worst_ratio", errors="nan")
    assert not res.converged and np.isnan(res.objective)


CONVERGE_CASES = [
    pytest.param(n, p, id=f"n{n}-{p}")
    for n in (2, 3, 4) for p in PATTERNS if not (p == "upper_zeros" and n == 2)
]


@pytest.mark.parametrize("K", [1, 3])
@pytest.mark.parametrize("n,p", CONVERGE_CASES)
def test_worst_converges(n, p, K):
    Mm, J, rotor, P = case(n, p, K, True)
    res = optimize_over_postures(Mm, J, rotor, P, objective="worst")
    assert res.status == 0 and res.converged, (res.status, res.iterations)
    nan = optimize_over_postures(Mm, J, rotor, P, objective="worst", errors="nan")
    assert np.isfinite(nan.objective) and np.all(np.isfinite(nan.A))


# ---- weights -----------------------------------------------------------------------------------------


def test_weights_scale_free():
    Mm, J, rotor, P = case(3, "cyclic", 4, False)
    w = np.array([0.3, 1.7, 0.9, 2.2])
    a = optimize_over_postures(Mm, J, rotor, P, weights=w)
    b = optimize_over_postures(Mm, J, rotor, P, weights=4.0 * w)  # exact in floating point
    c = optimize_over_postures(Mm, J, rotor, P, weights=w * 7.31)
    for f in ("A", "objective", "log_ac", "ratio"):
        np.testing.assert_array_equal(getattr(a, f), getattr(b, f))
    # the n = 3 cyclic band can have several distinct optimal A with one objective value (a discrete
    # non-uniqueness): after a rounding-level change of the weights only the optimum value must agree
    np.testing.assert_allclose(c.objective, a.objective, rtol=1e-10, atol=1e-12)
    d = optimize_over_postures(Mm, J, rotor, P)
    e = optimize_over_postures(Mm, J, rotor, P, weights=[2.5] * 4)
    np.testing.assert_allclose(e.objective, d.objective, rtol=1e-12)
    np.testing.assert_allclose(e.A, d.A, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("p", ["diagonal", "upper", "cyclic"])
def test_weight_concentrated_on_one_posture(p):
    Mm, J, rotor, P = case(3, p, 4, False)
    k0 = 2
    alone = gearcap.optimize(Mm[k0], J[k0], rotor, P)
    gaps = []
    for eps in (1e-1, 1e-3, 1e-5, 1e-7):
        w = np.full(4, eps)
        w[k0] = 1.0
        res = optimize_over_postures(Mm, J, rotor, P, weights=w)
        assert res.log_ac[k0] <= alone.log_ac + 1e-12 * max(1, abs(alone.log_ac))
        gaps.append(alone.log_ac - res.log_ac[k0])
    assert all(g2 <= g1 + 1e-13 for g1, g2 in zip(gaps, gaps[1:])), gaps
    assert gaps[-1] <= 1e-8 * max(1, abs(alone.log_ac)), gaps
    assert gaps[0] > 1e-8  # a real trade-off, or the test says nothing


# ---- invariance ------------------------------------------------------------------------------------


@pytest.mark.parametrize("objective", ["mean_log", "worst"])
@pytest.mark.parametrize("p", ["diagonal", "upper", "upper_zeros", "cyclic", "full"])
def test_diagonal_congruence(p, objective):
    """D M_m,k D for every posture: the ratios do not change; log A.C. moves by -log det D."""
    Mm, J, rotor, P = case(4, p, 3, objective == "worst")
    d = np.exp(np.random.default_rng(5).uniform(-3, 3, 4))
    a = optimize_over_postures(Mm, J, rotor, P, objective=objective)
    b = optimize_over_postures(d[:, None] * Mm * d[None, :], J, rotor, P, objective=objective)
    np.testing.assert_allclose(b.ratio, a.ratio, rtol=1e-9)
    np.testing.assert_allclose(b.log_ac, a.log_ac - np.log(d).sum(), rtol=0, atol=1e-9)
    if not family(P):
        # the optimal reflected inertia scales as D M_r D (A itself may be one of a few discrete
        # alternatives with the same M_r, e.g. for cyclic bands, so compare M_r)
        mr_a = (a.A * rotor) @ a.A.T
        mr_b = (b.A * rotor) @ b.A.T
        want = d[:, None] * mr_a * d[None, :]
        np.testing.assert_allclose(mr_b, want, rtol=1e-7, atol=1e-9 * np.abs(want).max())


# ---- batches -----------------------------------------------------------------------------------------


FIELDS = ("A", "objective", "ac", "log_ac", "bound", "ratio", "worst_posture", "converged", "iterations",
          "grad_norm", "status")


def _item(res, i):
    return {f: np.asarray(getattr(res, f))[i] for f in FIELDS}


def _same(one, item):
    for f in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(one, f)), item[f], err_msg=f)


@pytest.mark.parametrize("objective", ["mean_log", "worst"])
def test_batch_of_mechanisms(objective):
    B, K, n = 5, 3, 3
    stacks = [postures(n, K, 300 + b, balanced=(b % 2 == 0)) for b in range(B)]
    Mm = np.stack([s[0] for s in stacks])
    J = np.stack([s[1] for s in stacks])
    rotor = np.stack([s[2] for s in stacks])
    res = optimize_over_postures(Mm, J, rotor, "upper", objective=objective)
    assert res.A.shape == (B, n, n) and res.ac.shape == (B, K) and res.objective.shape == (B,)
    for b in range(B):
        _same(optimize_over_postures(Mm[b], J[b], rotor[b], "upper", objective=objective), _item(res, b))
    # one rotor for the whole batch broadcasts
    res1 = optimize_over_postures(Mm, J, rotor[0], "upper", objective=objective)
    for b in (0, 3):
        _same(optimize_over_postures(Mm[b], J[b], rotor[0], "upper", objective=objective), _item(res1, b))


@pytest.mark.parametrize("objective", ["mean_log", "worst"])
def test_one_mechanism_many_patterns(objective):
    Mm, J, rotor = postures(3, 4, 77, balanced=True)
    Ps = np.stack([PATTERNS[p](3) for p in ("diagonal", "upper", "upper_zeros", "cyclic")]).astype(float)
    res = optimize_over_postures(Mm, J, rotor, Ps, objective=objective)
    assert res.A.shape == (4, 3, 3) and res.ac.shape == (4, 4)
    for i in range(4):
        _same(optimize_over_postures(Mm, J, rotor, Ps[i], objective=objective), _item(res, i))


def test_one_jtwj_for_all_postures():
    Mm, J, rotor = postures(3, 4, 78)
    a = optimize_over_postures(Mm, J[0], rotor, "upper")
    b = optimize_over_postures(Mm, np.broadcast_to(J[0], J.shape), rotor, "upper")
    c = optimize_over_postures(Mm, J[:1], rotor, "upper")
    for f in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(c, f)))


_THREAD_SCRIPT = r"""
import hashlib, sys
import numpy as np
import gearcap
rng = np.random.default_rng(11)
B, K, n = 900, 3, 3
X = rng.normal(size=(B, K, n, n))
S = np.exp(rng.uniform(-1, 1.5, size=(B, 1, n)))
Mm = S[..., :, None] * (X @ X.swapaxes(-1, -2) / n + 0.3 * np.eye(n)) * S[..., None, :]
Z = rng.normal(size=(B, K, n, n))
J = Z @ Z.swapaxes(-1, -2) + 0.5 * np.eye(n)
rotor = np.exp(rng.uniform(-4, -1, size=(B, n)))
h = hashlib.sha256()
for obj in ("mean_log", "worst"):
    for p in ("diagonal", "upper_zeros", "upper"):
        P = np.triu(np.ones((n, n))) if p != "diagonal" else np.eye(n)
        if p == "upper_zeros":
            P[0, 2] = P[1, 2] = 0
        r = gearcap.optimize_over_postures(Mm, J, rotor, P, objective=obj)
        for a in (r.A, r.objective, r.log_ac, r.ratio, r.iterations, r.status, r.grad_norm):
            h.update(np.ascontiguousarray(a).tobytes())
print(h.hexdigest())
"""


def test_bit_identical_across_thread_counts():
    out = []
    for threads in ("1", "2"):
        env = dict(os.environ, RAYON_NUM_THREADS=threads)
        r = subprocess.run([sys.executable, "-c", _THREAD_SCRIPT], env=env, capture_output=True, text=True,
                           timeout=120)
        assert r.returncode == 0, r.stderr
        out.append(r.stdout.strip())
    assert len(out[0]) == 64 and out[0] == out[1]


# ---- bad input ---------------------------------------------------------------------------------------


def _good():
    Mm, J, rotor = postures(3, 4, 5)
    return Mm, J, rotor


def test_mm_without_posture_axis():
    Mm, J, rotor = _good()
    with pytest.raises(GearcapError, match="Mm"):
        optimize_over_postures(Mm[0], J[0], rotor, "upper")


@pytest.mark.parametrize("kj", [2, 5])
def test_jtwj_posture_count_mismatch(kj):
    Mm, J, rotor = _good()
    Jk = np.stack([J[0]] * kj)
    with pytest.raises(GearcapError, match="JtWJ"):
        optimize_over_postures(Mm, Jk, rotor, "upper")


@pytest.mark.parametrize(
    "weights",
    [[1.0, 1.0, 1.0], [1.0] * 5, [1.0, 0.0, 1.0, 1.0], [1.0, -0.5, 1.0, 1.0], [1.0, np.nan, 1.0, 1.0],
     [1.0, np.inf, 1.0, 1.0], [[1.0, 1.0], [1.0, 1.0]]],
    ids=["short", "long", "zero", "negative", "nan", "inf", "2d"],
)
def test_bad_weights(weights):
    Mm, J, rotor = _good()
    for objective in ("mean_log", "worst"):
        with pytest.raises(GearcapError, match="weights"):
            optimize_over_postures(Mm, J, rotor, "upper", weights=weights, objective=objective)


@pytest.mark.parametrize("objective", ["max_min", "mean", "", "MEAN_LOG"])
def test_unknown_objective(objective):
    Mm, J, rotor = _good()
    with pytest.raises(GearcapError, match="objective"):
        optimize_over_postures(Mm, J, rotor, "upper", objective=objective)


def _batch_with_bad_posture(arg):
    B, K, n = 4, 3, 3
    stacks = [postures(n, K, 400 + b, balanced=True) for b in range(B)]
    Mm = np.stack([s[0] for s in stacks])
    J = np.stack([s[1] for s in stacks])
    rotor = stacks[0][2]
    bad = (Mm if arg == "Mm" else J).copy()
    bad[2, 1, 0, 1] = bad[2, 1, 1, 0] = np.nan  # design 2, posture 1
    return (bad, J, rotor) if arg == "Mm" else (Mm, bad, rotor)


@pytest.mark.parametrize("objective", ["mean_log", "worst"])
@pytest.mark.parametrize("arg", ["Mm", "JtWJ"])
def test_nan_in_one_posture(arg, objective):
    Mm, J, rotor = _batch_with_bad_posture(arg)
    with pytest.raises(GearcapError, match=rf"{arg}\[2, 1\]"):
        optimize_over_postures(Mm, J, rotor, "upper", objective=objective)
    with pytest.raises(GearcapError, match=rf"{arg}\[1\]"):  # one design: the posture's index
        optimize_over_postures(Mm[2], J[2], rotor, "upper", objective=objective)
    res = optimize_over_postures(Mm, J, rotor, "upper", objective=objective, errors="nan")
    assert res.status[2] != 0 and not res.converged[2]
    assert np.isnan(res.objective[2]) and np.all(np.isnan(res.A[2])) and np.all(np.isnan(res.ac[2]))
    assert np.all(np.isnan(res.ratio[2]))
    for b in (0, 1, 3):
        one = optimize_over_postures(Mm[b], J[b], rotor, "upper", objective=objective)
        assert res.status[b] == 0
        _same(one, _item(res, b))


def test_not_positive_definite_posture():
    Mm, J, rotor = _good()
    bad = Mm.copy()
    bad[3] = -bad[3]
    with pytest.raises(GearcapError, match=r"Mm\[3\]"):
        optimize_over_postures(bad, J, rotor, "diagonal")
    res = optimize_over_postures(np.stack([Mm, bad]), J, rotor, "diagonal", errors="nan")
    assert res.status[0] == 0 and res.status[1] != 0
    assert np.isfinite(res.objective[0]) and np.isnan(res.objective[1])
    _same(optimize_over_postures(Mm, J, rotor, "diagonal"), _item(res, 0))
