"""The thorough search, `gearcap.optimize(..., thorough=True)`: every rotation of every aligned start
and the tight pruning radius, one instance at a time (docs/solver.md, "The thorough search").

The references are independent: scipy's multi-start (`opt_reference.multistart`), and the default
search on the same instances (the thorough one runs a superset of its starts)."""

from __future__ import annotations

import json
import pathlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gearcap
from gearcap import GearcapError

import opt_reference as R

DATA = pathlib.Path(__file__).parent / "data"


def _case(name, key=None):
    """(Mm, rotor inertias, boolean pattern) of a pinned case in tests/data."""
    case = json.loads((DATA / name).read_text())
    case = case if key is None else case[key]
    return np.array(case["Mm"]), np.array(case["rotor_inertia"]), np.array(case["pattern"], dtype=bool)


# The three maxima that the default search is known to miss (the strict xfails of test_optimize.py).
KNOWN_MISSES = {
    "band-n5-rotations": ("band_maxima_cases.json", "known_miss"),
    "band-n6-radius": ("band_radius_miss.json", None),
    "sparse-n6-long-step": ("sparse_miss_n6.json", None),
}


@pytest.mark.parametrize("key", sorted(KNOWN_MISSES))
def test_thorough_search_reaches_the_maxima_the_default_misses(key):
    Mm, rot, P = _case(*KNOWN_MISSES[key])
    J = np.eye(len(Mm))
    A, _, _ = R.multistart(Mm, rot, P, starts=30, seed=6)
    ref = R.log_ac_A(Mm, J, rot, A)
    default = gearcap.optimize(Mm, J, rot, P)
    thorough = gearcap.optimize(Mm, J, rot, P, thorough=True)
    # the case pins something: the default ends measurably below scipy's best
    assert float(default.log_ac) < ref - 1e-7, (float(default.log_ac), ref)
    assert thorough.converged
    assert float(thorough.log_ac) >= ref - 1e-9 * max(1.0, abs(ref)), (float(thorough.log_ac), ref)


def _correlated(n, count, seed):
    """Mechanisms with several maxima on the band: M_m of rank 2 plus a ridge of 1e-3..1e-1, joints
    scaled by e^(+-3), rotor inertias e^(-8..0) (benches/compare_band_builds.py's "rank2b")."""
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(count, n, 2))
    Mm = G @ G.transpose(0, 2, 1) + 10 ** rng.uniform(-3, -1, size=(count, 1, 1)) * np.eye(n)
    d = np.exp(rng.uniform(-3, 3, size=(count, n)))
    Mm = d[:, :, None] * Mm * d[:, None, :]
    return 0.5 * (Mm + Mm.transpose(0, 2, 1)), np.exp(rng.uniform(-8, 0, size=(count, n)))


def _patterns():
    rng = np.random.default_rng(3)
    out = [(f"band-{n}", R.cyclic_band(n)) for n in (4, 5, 6)]
    out += [(f"upper-zeros-{n}", R.upper_with_zeros(n)) for n in (4, 6)]
    for n in (5, 6):
        for k in range(2):
            P = R.random_sparse(rng, n, density=0.35)
            while R.contains_triangle(P):
                P = R.random_sparse(rng, n, density=0.35)
            out.append((f"sparse-{n}-{k}", P))
    return out


@pytest.mark.parametrize("name,P", _patterns(), ids=[k for k, _ in _patterns()])
def test_thorough_is_never_below_the_default(name, P):
    n = len(P)
    Mm, rot = _correlated(n, 150, seed=n + len(name))
    J = np.broadcast_to(np.eye(n), Mm.shape)
    default = gearcap.optimize(Mm, J, rot, P, errors="nan")
    thorough = gearcap.optimize(Mm, J, rot, P, errors="nan", thorough=True)
    dc, tc = np.asarray(default.converged), np.asarray(thorough.converged)
    assert tc.sum() >= dc.sum()
    both = dc & tc
    d, t = np.asarray(default.log_ac)[both], np.asarray(thorough.log_ac)[both]
    assert np.all(t >= d - 1e-10 * (1 + np.abs(d))), float(np.max(d - t))
    # every thorough result is a real point of the problem: its A.C. recomputed independently
    A = np.asarray(thorough.A)
    k = int(np.flatnonzero(tc)[0])
    assert abs(R.log_ac_A(Mm[k], J[k], rot[k], A[k]) - float(np.asarray(thorough.log_ac)[k])) <= 1e-9


@pytest.mark.parametrize("pattern", ["diagonal", "upper", "lower", "full"])
def test_thorough_changes_nothing_where_the_optimum_is_closed_form(pattern):
    """A full triangle (upper, lower, full) attains the bound; the diagonal is one concave problem."""
    Mm, rot = _correlated(5, 40, seed=11)
    J = np.broadcast_to(np.eye(5), Mm.shape)
    a = gearcap.optimize(Mm, J, rot, pattern)
    b = gearcap.optimize(Mm, J, rot, pattern, thorough=True)
    assert np.array_equal(np.asarray(a.A), np.asarray(b.A))
    assert np.array_equal(np.asarray(a.log_ac), np.asarray(b.log_ac))


def test_thorough_batch_equals_its_instances_one_by_one():
    Mm, rot = _correlated(6, 12, seed=5)
    J = np.broadcast_to(np.eye(6), Mm.shape)
    P = R.cyclic_band(6)
    batch = gearcap.optimize(Mm, J, rot, P, thorough=True)
    for k in range(len(Mm)):
        one = gearcap.optimize(Mm[k], J[k], rot[k], P, thorough=True)
        assert np.array_equal(np.asarray(batch.A)[k], np.asarray(one.A))


@pytest.mark.parametrize("bad", ["yes", 1, None, 0.0])
def test_thorough_must_be_a_bool(bad):
    with pytest.raises(GearcapError, match="thorough: expected True or False"):
        gearcap.optimize(np.eye(2), np.eye(2), [1.0, 1.0], "upper", thorough=bad)


def _corr(rng, n):
    """A random correlation matrix (unit diagonal), from a random SPD matrix."""
    G = rng.normal(size=(n, n + 1))
    M = G @ G.T
    s = np.sqrt(np.diag(M))
    return M / s[:, None] / s[None, :]


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(n=st.integers(3, 6), kind=st.sampled_from(["cyclic", "upper_zeros", "sparse"]), seed=st.integers(0, 2**31 - 1),
       lo=st.floats(-150, 150), span=st.floats(0, 150), rot_exp=st.floats(-150, 150))
def test_thorough_is_scale_free_and_finite(n, kind, seed, lo, span, rot_exp):
    """M_m -> D M_m D with D from 1e-150..1e150, absurd rotor inertias: the same ratio, finite
    results, never below the default."""
    rng = np.random.default_rng(seed)
    P = {"cyclic": R.cyclic_band, "upper_zeros": R.upper_with_zeros}.get(kind, lambda n: R.random_sparse(rng, n, 0.4))(n)
    C, rot0 = _corr(rng, n), np.exp(rng.uniform(-2, 2, n))
    base = gearcap.optimize(C, np.eye(n), rot0, P, thorough=True)
    D = 10.0 ** np.clip(lo + span * rng.uniform(-1, 1, n), -150, 150)
    Mm, rot = D[:, None] * C * D[None, :], rot0 * 10.0**rot_exp
    Mm = 0.5 * (Mm + Mm.T)
    res = gearcap.optimize(Mm, np.eye(n), rot, P, thorough=True)
    default = gearcap.optimize(Mm, np.eye(n), rot, P)
    assert res.converged
    # ac and bound themselves may over/underflow legitimately (log A.C. up to about 1 400 here)
    for v in (res.A, res.M_r, res.log_ac, res.ratio, res.grad_norm):
        assert np.all(np.isfinite(v))
    if abs(float(res.log_ac)) < 700:
        assert float(res.ac) == pytest.approx(np.exp(float(res.log_ac)), rel=1e-9)
    assert np.all(np.asarray(res.A)[~P] == 0)
    assert float(res.ratio) == pytest.approx(float(base.ratio), rel=1e-11)
    assert float(res.log_ac) >= float(default.log_ac) - 1e-10 * (1 + abs(float(default.log_ac)))


def test_thorough_flags_a_bad_instance_and_solves_the_rest():
    Mm, rot = _correlated(5, 3, seed=9)
    Mm[1] = -Mm[1]  # not positive definite
    J = np.broadcast_to(np.eye(5), Mm.shape)
    P = R.cyclic_band(5)
    res = gearcap.optimize(Mm, J, rot, P, errors="nan", thorough=True)
    status = np.asarray(res.status)
    assert status[1] != 0 and np.isnan(np.asarray(res.log_ac)[1])
    for k in (0, 2):
        one = gearcap.optimize(Mm[k], J[k], rot[k], P, thorough=True)
        assert status[k] == 0 and np.array_equal(np.asarray(res.A)[k], np.asarray(one.A))
    with pytest.raises(GearcapError, match=r"^Mm\[1\]: expected a symmetric positive-definite"):
        gearcap.optimize(Mm, J, rot, P, thorough=True)


@pytest.mark.parametrize("objective", ["mean_log", "worst"])
@pytest.mark.parametrize("name,P", [("band-5", R.cyclic_band(5)), ("sparse-6", _patterns()[-1][1])])
def test_thorough_postures_never_below_the_default(objective, name, P):
    """One design for K = 3 postures: the thorough search adds runs from each posture's thorough
    optimum, after the default's, so its design is at least as good, and its per-posture A.C. is
    that of its own A."""
    n, B, K = len(P), 25, 3
    Mm, rot = _correlated(n, B * K, seed=21 + n)
    Mm = Mm.reshape(B, K, n, n)
    rot = rot[::K]
    J = np.eye(n)
    default = gearcap.optimize_over_postures(Mm, J, rot, P, objective=objective, errors="nan")
    thorough = gearcap.optimize_over_postures(Mm, J, rot, P, objective=objective, errors="nan", thorough=True)
    ok = np.asarray(default.converged) & np.asarray(thorough.converged)
    assert ok.mean() > 0.8
    d, t = np.asarray(default.objective), np.asarray(thorough.objective)
    if objective == "worst":
        d, t = np.log(d), np.log(t)
    assert np.all(t[ok] >= d[ok] - 1e-9 * (1 + np.abs(d[ok]))), float(np.max((d - t)[ok]))
    b = int(np.flatnonzero(ok)[0])
    for k in range(K):
        lac = R.log_ac_A(Mm[b, k], J, rot[b], np.asarray(thorough.A)[b])
        assert lac == pytest.approx(float(np.asarray(thorough.log_ac)[b, k]), abs=1e-9)


def test_thorough_postures_must_be_a_bool():
    with pytest.raises(GearcapError, match="thorough: expected True or False"):
        gearcap.optimize_over_postures(np.stack([np.eye(2)] * 2), np.eye(2), [1.0, 1.0], "upper", thorough="no")


def test_thorough_sweep_and_its_fingerprint():
    """`gearcap.sweep(..., thorough=True)` solves each pattern as `optimize(..., thorough=True)` does,
    and only a thorough sweep gets a new fingerprint: default sweeps resume the result files they
    wrote before the option existed."""
    import hashlib

    from gearcap.sweep import _mechanism, sweep

    Mm, rot, P = _case("sparse_miss_n6.json")
    J = np.eye(6)
    pats = np.stack([P, R.cyclic_band(6), np.triu(np.ones((6, 6), bool))])
    rows = {}
    for th in (False, True):
        tables = list(sweep(Mm, J, rot, pats, thorough=th))
        rows[th] = np.concatenate([t["ac"] for t in tables])
        assert np.array_equal(rows[th], np.asarray(gearcap.optimize(Mm, J, rot, pats, thorough=th).ac))
    assert rows[True][0] > rows[False][0] * (1 + 1e-7)  # the pinned better maximum
    assert rows[True][2] == rows[False][2]  # the full triangle: closed form either way
    default = _mechanism(Mm, J, rot, None, None, None, 1e-12, 100)
    h = hashlib.sha256()  # the fingerprint as it was computed before `thorough`
    for a in (default.Mm, default.JtWJ, default.rotor_inertia, None, None):
        if a is None:
            h.update(b"none")
        else:
            h.update(str(a.shape).encode())
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    h.update(repr((None, 1e-12, 100)).encode())
    assert default.fingerprint() == h.hexdigest()
    assert _mechanism(Mm, J, rot, None, None, None, 1e-12, 100, True).fingerprint() != h.hexdigest()
    with pytest.raises(GearcapError, match="thorough: expected True or False"):
        sweep(Mm, J, rot, pats, thorough="yes")
