"""Tests of issue 2: acceleration capacity (eq. 14), its bound (eq. 42), the closed forms of Section VI,
the paper's Table 1, broadcasting, numerics and bad input.

Every expected number comes from an independent computation: tests/reference.py (plain numpy from the
paper), scipy brute-force optimisation, or values printed in the paper / ERRATA.md.
"""

from __future__ import annotations

import json
import math
import os
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import optimize

import gearcap
from gearcap import GearcapError
from gearcap.closed_form import coupled_2dof, individual_drive_2dof

import reference as ref

HYP = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ---- the paper's example (Section VII) ------------------------------------------------------------

MM = np.array([[958.0, 29.4], [29.4, 107.0]])  # eq. (57)
J58 = np.array([[0.0, 16.38], [22.86, 6.91]])  # eq. (58)
JTJ = J58.T @ J58  # unrounded, as ERRATA.md says Table 1 used
ROT = np.array([0.088, 0.1])
A_EX1 = np.array([[104.117088, 0.0], [0.0, -32.641679]])  # ERRATA.md
A_EX2 = np.array([[103.896904, 8.987842], [0.0, 32.710854]])  # ERRATA.md
AC_EX1 = 3.1234358
AC_EX2 = 3.130062


def rel(a, b):
    return abs(a - b) / abs(b)


# ---- Table 1 ----------------------------------------------------------------------------------------


def test_jtj_matches_errata():
    np.testing.assert_allclose(gearcap.jtwj(J58), [[522.5796, 157.9626], [157.9626, 316.0525]], atol=5e-5)


def test_table1_values():
    ac1 = gearcap.acceleration_capacity(MM, JTJ, ROT, A_EX1)
    ac2 = gearcap.acceleration_capacity(MM, JTJ, ROT, A_EX2)
    assert isinstance(ac1, float) and isinstance(ac2, float)
    assert rel(ac1, AC_EX1) < 1e-6
    assert rel(ac2, AC_EX2) < 1e-6
    # and the independent reference agrees with both
    assert rel(ac1, ref.ac(MM, JTJ, ROT, A_EX1)) < 1e-12
    assert rel(ac2, ref.ac(MM, JTJ, ROT, A_EX2)) < 1e-12
    # example 2 attains the bound (to the 7 digits of ERRATA's A); the printed 3.13062 exceeds it
    b = gearcap.capacity_bound(MM, JTJ, ROT)
    assert rel(b, ref.bound(MM, JTJ, ROT)) < 1e-12
    assert rel(ac2, b) < 1e-7
    assert 3.13062 > b
    # the coupled design beats the individual drive by 0.21 %
    assert round(100 * (ac2 / ac1 - 1), 2) == 0.21


def test_table1_printed_matrices_give_printed_values():
    # The rounded A's printed in Table 1 reproduce the printed A.C. of example 1, and 3.130062 for example 2.
    a1 = gearcap.acceleration_capacity(MM, JTJ, ROT, [[104.1171, 0], [0, -32.6417]])
    a2 = gearcap.acceleration_capacity(MM, JTJ, ROT, [[103.8970, 8.9879], [0, 32.7109]])
    assert abs(a1 - 3.12344) < 1e-5
    assert abs(a2 - 3.130062) < 1e-6


def test_table1_rounded_eq59():
    # ERRATA: with the rounded eq. (59) the values are 3.1234318 and 3.130058.
    j59 = np.array([[522.58, 157.96], [157.96, 316.05]])
    assert rel(gearcap.acceleration_capacity(MM, j59, ROT, A_EX1), 3.1234318) < 1e-6
    assert rel(gearcap.acceleration_capacity(MM, j59, ROT, A_EX2), 3.130058) < 1e-6


def _run_cli(*args, env=None):
    return subprocess.run([sys.executable, "-m", "gearcap", *args], capture_output=True, text=True, timeout=120, env=env)


def test_cli_paper_json():
    p = _run_cli("paper", "--json")
    assert p.returncode == 0, p.stderr
    data = json.loads(p.stdout)
    ex = data["examples"]
    assert len(ex) == 2
    for e in ex:
        assert {"name", "A", "ac", "printed_ac", "bound", "ratio"} <= set(e)
    e1, e2 = ex
    assert "individual" in e1["name"].lower()
    assert "coupled" in e2["name"].lower()
    A1, A2 = np.array(e1["A"]), np.array(e2["A"])
    assert A1.shape == A2.shape == (2, 2)
    # example 1: diagonal, g22 up to sign
    assert A1[0, 1] == 0 and A1[1, 0] == 0
    np.testing.assert_allclose(np.abs(np.diag(A1)), [104.117088, 32.641679], rtol=0, atol=5.1e-7)  # ERRATA's 6 decimals
    # example 2: upper triangular, up to column signs
    assert A2[1, 0] == 0
    np.testing.assert_allclose(A2 * np.sign(np.diag(A2))[None, :], A_EX2, rtol=0, atol=5.1e-7)
    assert rel(e1["ac"], AC_EX1) < 1e-6
    assert rel(e2["ac"], AC_EX2) < 1e-6
    # A.C. in the JSON is that of its own A, by the independent reference
    assert rel(e1["ac"], ref.ac(MM, JTJ, ROT, A1)) < 1e-12
    assert rel(e2["ac"], ref.ac(MM, JTJ, ROT, A2)) < 1e-12
    assert e1["printed_ac"] == 3.12344
    assert e2["printed_ac"] == 3.13062
    b = ref.bound(MM, JTJ, ROT)
    for e in ex:
        assert rel(e["bound"], b) < 1e-12
        assert rel(e["ratio"], e["ac"] / b) < 1e-12
    assert abs(e2["ratio"] - 1.0) < 1e-12
    assert e1["ratio"] < 1.0
    assert round(100 * (1 - e1["ratio"]), 2) == 0.21


def test_cli_paper_text_and_version():
    p = _run_cli("paper")
    assert p.returncode == 0, p.stderr
    assert "3.1234358" in p.stdout
    assert "3.130062" in p.stdout
    assert "3.13062" in p.stdout and "misprint" in p.stdout
    v = _run_cli("--version")
    assert v.returncode == 0
    assert gearcap.__version__ in v.stdout


# ---- closed forms (Section VI) --------------------------------------------------------------------


def _mech2(m1, m3, c, a, cc, bcorr, i1, i2):
    Mm = np.array([[m1, c * math.sqrt(m1 * m3)], [c * math.sqrt(m1 * m3), m3]])
    JtWJ = np.array([[a, bcorr * math.sqrt(a * cc)], [bcorr * math.sqrt(a * cc), cc]])
    return Mm, JtWJ, np.array([i1, i2])


logpos = st.floats(-4.0, 4.0).map(math.exp)
corr = st.floats(-0.95, 0.95)


def _brute_force(Mm, JtWJ, rot, pattern, x0):
    """Maximise the reference log A.C. over the free entries of the pattern with scipy."""

    def make(x):
        if pattern == "diagonal":
            return np.diag(np.exp(x))
        return np.array([[math.exp(x[0]), x[1]], [0.0, math.exp(x[2])]])

    def f(x):
        return -ref.log_ac(Mm, JtWJ, rot, make(x))

    best = None
    for start in x0:
        r = optimize.minimize(f, start, method="Nelder-Mead", options={"xatol": 1e-10, "fatol": 1e-14, "maxiter": 20000})
        r = optimize.minimize(f, r.x, method="BFGS", options={"gtol": 1e-10})
        if best is None or r.fun < best.fun:
            best = r
    return make(best.x), math.exp(-best.fun)


def test_closed_forms_paper_values():
    A1, ac1 = individual_drive_2dof(MM, JTJ, ROT)
    A2, ac2 = coupled_2dof(MM, JTJ, ROT)
    np.testing.assert_allclose(np.abs(A1), np.abs(A_EX1), rtol=0, atol=5.1e-7)
    np.testing.assert_allclose(A2, A_EX2, rtol=0, atol=5.1e-7)
    assert rel(ac1, AC_EX1) < 1e-6
    assert rel(ac2, AC_EX2) < 1e-6


@HYP
@given(logpos, logpos, corr, logpos, logpos, corr, logpos, logpos)
def test_closed_forms_direct_evaluation(m1, m3, c, a, cc, b, i1, i2):
    Mm, JtWJ, rot = _mech2(m1, m3, c, a, cc, b, i1, i2)
    A1, ac1 = individual_drive_2dof(Mm, JtWJ, rot)
    A2, ac2 = coupled_2dof(Mm, JtWJ, rot)
    # the forms of eqs. (50) and (54)
    assert A1[0, 1] == 0 and A1[1, 0] == 0
    assert A2[1, 0] == 0
    # eq. (52) / (55) agree with eq. (14) evaluated directly on the matrices of eqs. (50) / (54)
    assert rel(ac1, ref.ac(Mm, JtWJ, rot, A1)) < 1e-9
    assert rel(ac2, ref.ac(Mm, JtWJ, rot, A2)) < 1e-9
    assert rel(ac1, ref.ac_direct(Mm, JtWJ, rot, A1)) < 1e-8
    # and gearcap's kernel agrees with both
    assert rel(gearcap.acceleration_capacity(Mm, JtWJ, rot, A1), ac1) < 1e-9
    assert rel(gearcap.acceleration_capacity(Mm, JtWJ, rot, A2), ac2) < 1e-9
    # coupled: A diag(I) A^T = M_m (eq. 38) and A.C. = bound (eq. 42)
    np.testing.assert_allclose(A2 @ np.diag(rot) @ A2.T, Mm, rtol=1e-10, atol=1e-12 * np.abs(Mm).max())
    assert rel(ac2, ref.bound(Mm, JtWJ, rot)) < 1e-9
    # the diagonal design never beats the coupled one
    assert ac1 <= ac2 * (1 + 1e-12)
    # individual drive optimality condition (ERRATA): x_i (M^-1)_ii = 1/2, x_i = I_i g_ii^2
    x = rot * np.diag(A1) ** 2
    Minv = np.linalg.inv(Mm + np.diag(x))
    np.testing.assert_allclose(x * np.diag(Minv), 0.5, rtol=1e-9)


@settings(max_examples=15, deadline=None)
@given(logpos, logpos, corr, logpos, logpos, corr, logpos, logpos)
def test_closed_forms_against_brute_force(m1, m3, c, a, cc, b, i1, i2):
    Mm, JtWJ, rot = _mech2(m1, m3, c, a, cc, b, i1, i2)
    A1, ac1 = individual_drive_2dof(Mm, JtWJ, rot)
    A2, ac2 = coupled_2dof(Mm, JtWJ, rot)
    g0 = 0.5 * np.log(np.diag(Mm) / rot)  # a crude inertia match per joint
    Ab1, acb1 = _brute_force(Mm, JtWJ, rot, "diagonal", [g0, g0 + 1.0, g0 - 1.0])
    Ab2, acb2 = _brute_force(Mm, JtWJ, rot, "upper", [np.array([g0[0], 0.0, g0[1]]), np.array([g0[0] + 1, 1.0, g0[1] - 1])])
    # no brute-force design beats the closed form, and the closed form is reached
    assert acb1 <= ac1 * (1 + 1e-9) and acb1 >= ac1 * (1 - 1e-8)
    assert acb2 <= ac2 * (1 + 1e-9) and acb2 >= ac2 * (1 - 1e-8)
    # the optimisers land on the closed-form matrices (the optimum is unique up to column signs)
    np.testing.assert_allclose(np.abs(np.diag(Ab1)), np.abs(np.diag(A1)), rtol=1e-3)
    np.testing.assert_allclose(Ab2, A2 * np.sign(np.diag(A2))[None, :], rtol=1e-3, atol=1e-3 * np.abs(A2).max())


def test_closed_forms_batch_and_errors():
    rng = np.random.default_rng(7)
    mechs = [ref.random_mechanism(rng, 2) for _ in range(5)]
    Mm = np.stack([m[0] for m in mechs])
    Jt = np.stack([m[1] for m in mechs])
    rot = np.stack([m[2] for m in mechs])
    A, ac = coupled_2dof(Mm, Jt, rot)
    assert A.shape == (5, 2, 2) and ac.shape == (5,)
    for k in range(5):
        assert rel(ac[k], ref.bound(Mm[k], Jt[k], rot[k])) < 1e-9
    with pytest.raises(GearcapError, match="Mm"):
        coupled_2dof(np.eye(3), np.eye(2), [1, 1])
    with pytest.raises(GearcapError, match="rotor_inertia"):
        individual_drive_2dof(np.eye(2), np.eye(2), [1, -1])
    with pytest.raises(GearcapError, match="Mm"):
        individual_drive_2dof([[1, 2], [2, 1]], np.eye(2), [1, 1])


# ---- the bound, eq. (42) --------------------------------------------------------------------------


seeds = st.integers(0, 2**32 - 1)


@settings(max_examples=150, deadline=None)
@given(seeds, st.integers(1, 8), st.floats(-3, 3))
def test_bound_inequality_random_A(seed, n, lg):
    rng = np.random.default_rng(seed)
    Mm, JtWJ, rot, w = ref.random_mechanism(rng, n)
    typical = np.sqrt(np.mean(np.diag(Mm)) / np.mean(rot))
    A = rng.normal(size=(n, n)) * typical * math.exp(lg)
    if rng.uniform() < 0.3:  # sparse patterns too
        A = A * (rng.uniform(size=(n, n)) < 0.6)
        A[np.arange(n), rng.permutation(n)] += typical * rng.uniform(0.3, 3.0, size=n)
    wv = w if rng.uniform() < 0.5 else None
    ac = gearcap.acceleration_capacity(Mm, JtWJ, rot, A, wv)
    lac = gearcap.log_acceleration_capacity(Mm, JtWJ, rot, A, wv)
    b = gearcap.capacity_bound(Mm, JtWJ, rot, wv)
    lb = gearcap.log_capacity_bound(Mm, JtWJ, rot, wv)
    r = ref.log_ac(Mm, JtWJ, rot, A, wv)
    rb = ref.log_bound(Mm, JtWJ, rot, wv)
    assert abs(lb - rb) < 1e-12 * max(1.0, abs(rb))
    assert rel(b, math.exp(rb)) < 1e-11
    cond = np.linalg.cond(A)
    assert abs(lac - r) < 1e-13 * cond + 1e-11 * max(1.0, abs(r))
    assert rel(ac, math.exp(r)) < 1e-13 * cond + 1e-10
    assert lac <= lb + 1e-12 * max(1.0, abs(lb))
    assert ac <= b * (1 + 1e-12)
    # Minkowski is strict unless M_r = M_m: a random A is strictly below
    assert ac < b * (1 - 1e-12)


@settings(max_examples=100, deadline=None)
@given(seeds, st.integers(1, 8), st.sampled_from(["reverse_cholesky", "cholesky", "orthogonal"]))
def test_bound_equality_at_Mr_equal_Mm(seed, n, kind):
    rng = np.random.default_rng(seed)
    Mm, JtWJ, rot, w = ref.random_mechanism(rng, n)
    A = ref.optimal_A(Mm, rot, kind, rng)
    np.testing.assert_allclose(A @ np.diag(rot) @ A.T, Mm, rtol=1e-9, atol=1e-11 * np.abs(Mm).max())
    for wv in (None, w):
        ac = gearcap.acceleration_capacity(Mm, JtWJ, rot, A, wv)
        b = gearcap.capacity_bound(Mm, JtWJ, rot, wv)
        assert rel(ac, b) < 1e-9
        assert rel(b, ref.bound(Mm, JtWJ, rot, wv)) < 1e-11
        # moving away from M_r = M_m strictly loses (equality iff M_r = M_m, ERRATA)
        for f in (0.9, 1.1):
            assert gearcap.acceleration_capacity(Mm, JtWJ, rot, A * f, wv) < b * (1 - 1e-5)


def test_bound_batch_shapes():
    rng = np.random.default_rng(3)
    mechs = [ref.random_mechanism(rng, 3) for _ in range(4)]
    Mm = np.stack([m[0] for m in mechs]).reshape(4, 1, 3, 3)
    Jt = np.stack([m[1] for m in mechs[:2]])  # (2, 3, 3)
    rot = mechs[0][2]
    w = np.stack([m[3] for m in mechs[:2]])
    got = gearcap.capacity_bound(Mm, Jt, rot, w)
    assert got.shape == (4, 2)
    want = ref.batch(ref.bound, (4, 2), Mm, Jt, rot, None, w)
    np.testing.assert_allclose(got, want, rtol=1e-11)
    assert isinstance(gearcap.capacity_bound(MM, JTJ, ROT), float)


# ---- invariances ----------------------------------------------------------------------------------


def _rand_case(seed, n):
    rng = np.random.default_rng(seed)
    Mm, JtWJ, rot, w = ref.random_mechanism(rng, n)
    typical = np.sqrt(np.mean(np.diag(Mm)) / np.mean(rot))
    A = rng.normal(size=(n, n)) * typical
    return rng, Mm, JtWJ, rot, w, A


@HYP
@given(seeds, st.integers(1, 12))
def test_column_sign_and_permutation_invariance(seed, n):
    rng, Mm, JtWJ, rot, w, A = _rand_case(seed, n)
    base = gearcap.acceleration_capacity(Mm, JtWJ, rot, A, w)
    signs = rng.choice([-1.0, 1.0], size=n)
    assert rel(gearcap.acceleration_capacity(Mm, JtWJ, rot, A * signs[None, :], w), base) < 1e-13
    p = rng.permutation(n)
    # relabelling actuators: columns of A with their rotor inertias and weights
    assert rel(gearcap.acceleration_capacity(Mm, JtWJ, rot[p], A[:, p], w[p]), base) < 1e-11
    # relabelling joints: rows of A with rows and columns of M_m and J^T W J
    q = rng.permutation(n)
    assert rel(gearcap.acceleration_capacity(Mm[np.ix_(q, q)], JtWJ[np.ix_(q, q)], rot, A[q], w), base) < 1e-11


@HYP
@given(seeds, st.integers(1, 12), st.floats(-6, 6), st.floats(-6, 6), st.floats(-6, 6), st.floats(-3, 3))
def test_unit_scaling(seed, n, ls, lt, lu, lc):
    """Units: M_m and rotor inertias in units s times smaller (mass * length^2 scaled by s) give
    M -> s M, det M -> s^n det M and an unchanged numerator, so A.C. -> s^-n A.C.; likewise
    J^T W J -> t J^T W J multiplies A.C. by t^(n/2), W_phi -> u W_phi by u^(n/2), and gear ratios
    A -> c A with rotor inertias I / c^2 (the same reflected inertia) by c^n. Rescaling the joint
    coordinates (T = diag) maps M_m -> T M_m T, J^T W J -> T J^T W J T, A -> T A and leaves A.C. alone."""
    rng, Mm, JtWJ, rot, w, A = _rand_case(seed, n)
    s, t, u, c = (math.exp(x) for x in (ls, lt, lu, lc))
    base = gearcap.log_acceleration_capacity(Mm, JtWJ, rot, A, w)
    tol = 1e-11 * max(1.0, abs(base)) + 1e-13 * np.linalg.cond(A)
    got = gearcap.log_acceleration_capacity(s * Mm, JtWJ, s * rot, A, w)
    assert abs(got - (base - n * ls)) < tol
    got = gearcap.log_acceleration_capacity(Mm, t * JtWJ, rot, A, w)
    assert abs(got - (base + 0.5 * n * lt)) < tol
    got = gearcap.log_acceleration_capacity(Mm, JtWJ, rot, A, u * w)
    assert abs(got - (base + 0.5 * n * lu)) < tol
    got = gearcap.log_acceleration_capacity(Mm, JtWJ, rot / c**2, c * A, w)
    assert abs(got - (base + n * lc)) < tol
    lb = gearcap.log_capacity_bound(Mm, JtWJ, rot, w)
    assert abs(gearcap.log_capacity_bound(s * Mm, t * JtWJ, s * rot, u * w) - (lb - n * ls + 0.5 * n * (lt + lu))) < 1e-11 * max(1, abs(lb))
    T = np.exp(rng.uniform(-2, 2, size=n))
    got = gearcap.log_acceleration_capacity(T[:, None] * Mm * T, T[:, None] * JtWJ * T, rot, T[:, None] * A, w)
    assert abs(got - base) < tol
    # and the linear values follow (the ratio to the bound is unit-free)
    r0 = gearcap.acceleration_capacity(Mm, JtWJ, rot, A, w) / gearcap.capacity_bound(Mm, JtWJ, rot, w)
    r1 = gearcap.acceleration_capacity(s * Mm, t * JtWJ, s * rot, A, u * w) / gearcap.capacity_bound(s * Mm, t * JtWJ, s * rot, u * w)
    assert rel(r1, r0) < 1e-10


# ---- log vs linear, overflow and underflow --------------------------------------------------------


@HYP
@given(seeds, st.integers(1, 12))
def test_log_equals_log_of_linear(seed, n):
    rng, Mm, JtWJ, rot, w, A = _rand_case(seed, n)
    A = np.stack([A, A * 0.3, ref.optimal_A(Mm, rot)])
    lin = gearcap.acceleration_capacity(Mm, JtWJ, rot, A, w)
    lg = gearcap.log_acceleration_capacity(Mm, JtWJ, rot, A, w)
    np.testing.assert_allclose(np.log(lin), lg, rtol=0, atol=1e-12 * max(1.0, np.abs(lg).max()))


@pytest.mark.parametrize("n", [3, 8, 12])
@pytest.mark.parametrize("lg_s", [-40.0, -20.0, 20.0, 40.0])
def test_log_finite_where_linear_over_or_underflows(n, lg_s):
    rng = np.random.default_rng(100 + n)
    Mm0, J0, rot0, w = ref.random_mechanism(rng, n)
    A = np.stack([ref.optimal_A(Mm0, rot0), rng.normal(size=(n, n)) * np.sqrt(np.mean(np.diag(Mm0)) / np.mean(rot0))])
    s = 10.0**lg_s
    Mm, rot = s * Mm0, s * rot0
    JtWJ = J0 * 10.0 ** (-lg_s / 2)  # pushes the same way: A.C. ~ s^(-5n/4)
    lg = gearcap.log_acceleration_capacity(Mm, JtWJ, rot, A, w)
    lin = gearcap.acceleration_capacity(Mm, JtWJ, rot, A, w)
    want = np.array([ref.log_ac(Mm, JtWJ, rot, a, w) for a in A])
    want0 = np.array([ref.log_ac(Mm0, J0, rot0, a, w) for a in A]) - 1.25 * n * lg_s * math.log(10)
    np.testing.assert_allclose(want, want0, rtol=1e-10)  # the reference itself is sound
    assert np.all(np.isfinite(lg))
    np.testing.assert_allclose(lg, want, rtol=1e-11)
    for l, v in zip(want, lin):
        if l > 709.8:
            assert v == np.inf
        elif l < -745.2:
            assert v == 0.0
        elif l > -708:
            assert rel(v, math.exp(l)) < 1e-10
    lb = gearcap.log_capacity_bound(Mm, JtWJ, rot, w)
    assert np.isfinite(lb) and abs(lb - ref.log_bound(Mm, JtWJ, rot, w)) < 1e-11 * abs(lb)
    assert abs(lg[0] - lb) < 1e-9 * abs(lb)


def _log_ac_diag_exact(g):
    """log A.C. of the paper's arm for A = diag(g), from det M = (m1 + I1 g1^2)(m3 + I2 g2^2) - m2^2
    evaluated in logarithms (the reference for the next tests, independent of reference.py)."""
    lg = np.log(np.abs(g))
    l11 = np.logaddexp(np.log(MM[0, 0]), np.log(ROT[0]) + 2 * lg[0])
    l22 = np.logaddexp(np.log(MM[1, 1]), np.log(ROT[1]) + 2 * lg[1])
    lp = l11 + l22
    ld_m = lp + np.log1p(-np.exp(2 * np.log(MM[0, 1]) - lp))
    return 0.5 * np.log(np.linalg.det(JTJ)) + lg.sum() - ld_m


EXTREME_DIAG = [
    [1e-149, 1e-200],  # |det A| = 1e-349: the product of LU pivots underflows
    [1e100, 1e250],  # |det A| = 1e350: the product of LU pivots overflows
    [1e160, 1e160],
    [1e200, 1.0],  # entries of A diag(I) A^T overflow
    [1e-200, 1e-200],
    [1e300, 1e-300],
]


@pytest.mark.parametrize("diag", EXTREME_DIAG)
def test_log_finite_for_extreme_gear_ratios(diag):
    """A.C. of the paper's arm with absurd (but finite) gear ratios: the value itself under- or
    overflows, its log must be finite and right."""
    A = np.diag(diag)
    want = _log_ac_diag_exact(np.array(diag))
    assert abs(ref.log_ac_rowscaled(MM, JTJ, ROT, A) - want) < 1e-12 * abs(want)  # the references agree
    got = gearcap.log_acceleration_capacity(MM, JTJ, ROT, A)
    assert np.isfinite(got)
    assert abs(got - want) < 1e-10 * abs(want)
    lin = gearcap.acceleration_capacity(MM, JTJ, ROT, A)
    assert lin == pytest.approx(math.exp(want), rel=1e-9, abs=1e-320)


@pytest.mark.parametrize("scale", [1e100, 1e150] + [x for x in (1e155, 1e160, 1e200, 1e300, 1.5e308)])
def test_log_right_for_huge_coupled_gear_ratios(scale):
    """A = [[g, g], [0, 1]] with huge g: A diag(I) A^T overflows; the log of A.C. is finite and
    (reference: row-equilibrated numpy, tests/reference.py) about -log(g)."""
    A = np.array([[scale, scale], [0.0, 1.0]])
    want = ref.log_ac_rowscaled(MM, JTJ, ROT, A)
    # det M ~ g^2 ((I1 + I2)(m3 + I2) - I2^2): log A.C. ~ 0.5 log det JtJ - log g - log(...)
    approx = 0.5 * np.log(np.linalg.det(JTJ)) - np.log(scale) - np.log((ROT.sum()) * (MM[1, 1] + ROT[1]) - ROT[1] ** 2)
    assert abs(want - approx) < 1e-9 * abs(want)
    got = gearcap.log_acceleration_capacity(MM, JTJ, ROT, A)
    assert abs(got - want) < 1e-10 * abs(want)


# ---- singular A -----------------------------------------------------------------------------------


def _singular_As(n, rng):
    out = []
    A = rng.normal(size=(n, n))
    Z = A.copy(); Z[:, rng.integers(n)] = 0.0; out.append(Z)  # a missing transmission line
    Z = A.copy(); Z[rng.integers(n), :] = 0.0; out.append(Z)  # an undriven joint
    out.append(np.zeros((n, n)))
    return np.stack(out)


@pytest.mark.parametrize("n", [1, 2, 3, 5, 8, 9, 12])
def test_singular_A_is_exactly_zero(n):
    rng = np.random.default_rng(n)
    Mm, JtWJ, rot, w = ref.random_mechanism(rng, n)
    As = _singular_As(n, rng)
    for a in As:
        assert np.linalg.matrix_rank(a) < n
    lin = gearcap.acceleration_capacity(Mm, JtWJ, rot, As, w)
    lg = gearcap.log_acceleration_capacity(Mm, JtWJ, rot, As, w)
    assert np.all(lin == 0.0)
    assert np.all(lg == -np.inf)
    assert gearcap.acceleration_capacity(Mm, JtWJ, rot, np.zeros((n, n))) == 0.0
    assert gearcap.log_acceleration_capacity(Mm, JtWJ, rot, np.zeros((n, n))) == -np.inf


@pytest.mark.parametrize("n", [2, 3, 5, 8, 9, 12])
def test_duplicate_columns_are_numerically_zero(n):
    # equal or proportional columns: singular in exact arithmetic; LU leaves at most rounding-level residue
    rng = np.random.default_rng(50 + n)
    Mm, JtWJ, rot, w = ref.random_mechanism(rng, n)
    A = rng.normal(size=(n, n)) * np.sqrt(np.mean(np.diag(Mm)) / np.mean(rot))
    B = A.copy(); B[:, 0] = B[:, n - 1]
    C = A.copy(); C[:, 0] = 3.0 * C[:, n - 1]
    D = A.copy(); D[0] = D[n - 1]
    got = gearcap.acceleration_capacity(Mm, JtWJ, rot, np.stack([B, C, D]), w)
    assert np.all(got >= 0.0)
    assert np.all(got <= 1e-12 * gearcap.capacity_bound(Mm, JtWJ, rot, w))


@pytest.mark.parametrize("n", [2, 3, 8, 12])
def test_equal_rows_are_exactly_zero(n):
    # Two joints driven identically: exactly singular in floating point. Partial-pivot elimination keeps
    # the two rows equal until one is the pivot; the other's multiplier a/piv is then exactly 1 and the
    # row becomes exactly 0 (a multiplier computed as a * (1/piv) need not be 1: 49 * (1/49) < 1).
    rng = np.random.default_rng(70 + n)
    Mm, JtWJ, rot, w = ref.random_mechanism(rng, n)
    A = rng.normal(size=(n, n))
    A[:, 0] = 49.0
    A[1] = A[0]
    assert gearcap.acceleration_capacity(Mm, JtWJ, rot, A, w) == 0.0
    assert gearcap.log_acceleration_capacity(Mm, JtWJ, rot, A, w) == -np.inf
    if n == 2:
        assert gearcap.acceleration_capacity(MM, JTJ, ROT, [[49.0, 1.0], [49.0, 1.0]]) == 0.0


def test_singular_A_paper_arm():
    for A in ([[1.0, 2.0], [2.0, 4.0]], [[0.0, 0.0], [0.0, 30.0]], [[100.0, 0.0], [3.0, 0.0]]):
        assert gearcap.acceleration_capacity(MM, JTJ, ROT, A) == 0.0
        assert gearcap.log_acceleration_capacity(MM, JTJ, ROT, A) == -np.inf


def test_singular_A_with_huge_entries():
    # singular however large the entries: A.C. is exactly 0, not an error
    A = np.array([[1e200, 0.0], [0.0, 0.0]])
    assert gearcap.acceleration_capacity(MM, JTJ, ROT, A) == 0.0
    assert gearcap.log_acceleration_capacity(MM, JTJ, ROT, A) == -np.inf


# ---- the dynamic path and agreement with the reference -------------------------------------------


@settings(max_examples=80, deadline=None)
@given(seeds, st.integers(1, 12))
def test_against_reference_batch(seed, n):
    rng = np.random.default_rng(seed)
    Mm, JtWJ, rot, w = ref.random_mechanism(rng, n)
    typical = np.sqrt(np.mean(np.diag(Mm)) / np.mean(rot))
    N = 7
    A = rng.normal(size=(N, n, n)) * typical * np.exp(rng.uniform(-3, 3, size=(N, 1, 1)))
    got = gearcap.log_acceleration_capacity(Mm, JtWJ, rot, A, w)
    want = np.array([ref.log_ac(Mm, JtWJ, rot, a, w) for a in A])
    cond = np.array([np.linalg.cond(a) for a in A])
    assert np.all(np.abs(got - want) < 1e-13 * cond + 1e-11 * np.maximum(1, np.abs(want)))
    lin = gearcap.acceleration_capacity(Mm, JtWJ, rot, A, w)
    assert np.all(np.abs(lin - np.exp(want)) <= (1e-13 * cond + 1e-10) * np.exp(want))


@pytest.mark.parametrize("n", [9, 10, 11, 12])
def test_dynamic_path_reference_and_bound(n):
    rng = np.random.default_rng(1000 + n)
    Mm, JtWJ, rot, w = ref.random_mechanism(rng, n)
    As = np.stack([ref.optimal_A(Mm, rot, k, rng) for k in ("reverse_cholesky", "cholesky", "orthogonal")])
    b = gearcap.capacity_bound(Mm, JtWJ, rot, w)
    assert rel(b, ref.bound(Mm, JtWJ, rot, w)) < 1e-11
    np.testing.assert_allclose(gearcap.acceleration_capacity(Mm, JtWJ, rot, As, w), b, rtol=1e-9)


def test_near_cancelling_M_is_accurate():
    """M_m tiny next to A D A^T with a nearly singular A: det M by plain elimination would cancel."""
    rng = np.random.default_rng(11)
    for n in (2, 3, 6, 10):
        Mm = ref.random_spd(rng, n) * 1e-8
        JtWJ = ref.random_spd(rng, n)
        rot = np.exp(rng.uniform(-1, 1, n))
        U, _ = np.linalg.qr(rng.normal(size=(n, n)))
        V, _ = np.linalg.qr(rng.normal(size=(n, n)))
        sv = np.logspace(0, -5, n)
        A = U @ np.diag(sv) @ V.T
        got = gearcap.log_acceleration_capacity(Mm, JtWJ, rot, A)
        # reference in extended care: log det(M_m + B B^T) = log det M_m + log det(I + K^T K), K = L^-1 B
        L = np.linalg.cholesky(Mm)
        K = np.linalg.solve(L, A * np.sqrt(rot))
        ld_m = np.linalg.slogdet(Mm)[1] + np.linalg.slogdet(np.eye(n) + K.T @ K)[1]
        want = 0.5 * np.linalg.slogdet(JtWJ)[1] + np.log(sv).sum() - ld_m
        assert abs(got - want) < 1e-9 * max(1, abs(want)), n


# ---- broadcasting ---------------------------------------------------------------------------------


def test_one_mechanism_many_A():
    rng = np.random.default_rng(5)
    for n in (2, 3, 6, 10):
        Mm, JtWJ, rot, w = ref.random_mechanism(rng, n)
        A = rng.normal(size=(50, n, n)) * np.sqrt(np.mean(np.diag(Mm)) / np.mean(rot))
        got = gearcap.acceleration_capacity(Mm, JtWJ, rot, A, w)
        assert got.shape == (50,) and got.dtype == np.float64
        want = ref.batch(ref.ac, (50,), Mm, JtWJ, rot, A, w)
        np.testing.assert_allclose(got, want, rtol=1e-9)
        # a multi-dimensional batch of A's
        got2 = gearcap.acceleration_capacity(Mm, JtWJ, rot, A.reshape(5, 2, 5, n, n), w)
        assert got2.shape == (5, 2, 5)
        np.testing.assert_array_equal(got2.ravel(), got)


@pytest.mark.parametrize("n", [2, 4, 9])
def test_outer_broadcast(n):
    rng = np.random.default_rng(20 + n)
    K, N = 3, 4
    mechs = [ref.random_mechanism(rng, n) for _ in range(K)]
    Mm = np.stack([m[0] for m in mechs])[:, None]  # (K, 1, n, n)
    JtWJ = np.stack([m[1] for m in mechs])[:, None]
    rot = np.stack([m[2] for m in mechs])[:, None]  # (K, 1, n)
    w = np.exp(rng.uniform(-1, 1, size=(N, n)))  # (N, n)
    A = rng.normal(size=(1, N, n, n)) * 3.0
    got = gearcap.acceleration_capacity(Mm, JtWJ, rot, A, w)
    assert got.shape == (K, N)
    want = ref.batch(ref.ac, (K, N), Mm, JtWJ, rot, A, w)
    np.testing.assert_allclose(got, want, rtol=1e-9)
    # mixed: Mm batched (K,1), J^T W J unbatched, rotor (N,), A (K, N)
    A2 = rng.normal(size=(K, N, n, n))
    rot2 = np.exp(rng.uniform(-2, 0, size=(N, n)))
    got = gearcap.log_acceleration_capacity(Mm, JtWJ[0, 0], rot2, A2)
    want = ref.batch(ref.log_ac, (K, N), Mm, JtWJ[0, 0], rot2, A2)
    np.testing.assert_allclose(got, want, rtol=1e-10)
    # extra leading dims on one side only
    got = gearcap.acceleration_capacity(Mm[None], JtWJ[0, 0], rot[0, 0], A2[0])
    assert got.shape == (1, K, N)


def test_scalar_and_empty():
    v = gearcap.acceleration_capacity(MM, JTJ, ROT, A_EX2)
    assert type(v) is float
    assert type(gearcap.log_acceleration_capacity(MM, JTJ, ROT, A_EX2)) is float
    one = gearcap.acceleration_capacity(MM, JTJ, ROT, A_EX2[None])
    assert isinstance(one, np.ndarray) and one.shape == (1,)
    for shape in [(0, 2, 2), (3, 0, 2, 2), (0, 1, 2, 2)]:
        e = gearcap.acceleration_capacity(MM, JTJ, ROT, np.ones(shape))
        assert isinstance(e, np.ndarray) and e.shape == shape[:-2]
    e = gearcap.acceleration_capacity(np.ones((0, 2, 2)), JTJ, ROT, A_EX2)
    assert e.shape == (0,)
    e = gearcap.log_acceleration_capacity(MM[None, None, None], JTJ, ROT, np.ones((4, 0, 2, 2)))
    assert e.shape == (1, 4, 0)
    assert gearcap.capacity_bound(np.ones((0, 2, 2)), JTJ, ROT).shape == (0,)


# ---- determinism across thread counts -------------------------------------------------------------

_DETERMINISM = textwrap.dedent(
    """
    import sys, numpy as np, gearcap
    rng = np.random.default_rng(1234)
    out = []
    for n, N in ((2, 100000), (3, 60000), (6, 20000), (10, 5000)):
        G = rng.normal(size=(4, n, n)); Mm = G @ np.swapaxes(G, -1, -2) + n * np.eye(n)
        H = rng.normal(size=(n, n)); J = H @ H.T + np.eye(n)
        rot = np.exp(rng.uniform(-3, 0, size=(4, 1, n)))
        A = rng.normal(size=(N // 4, n, n)) * 5
        A[::97, :, 1] = A[::97, :, 0] + 1e-6 * A[::97, :, 1]  # nearly dependent columns,
        A[::97] *= 1e3  # dominating M_m: det M cancels (the robust path)
        A[::101, :, 0] = 0.0  # some singular A's
        out.append(gearcap.acceleration_capacity(Mm[:, None], J, rot, A).ravel())
        out.append(gearcap.log_acceleration_capacity(Mm[:, None], J, rot, A).ravel())
    sys.stdout.buffer.write(np.concatenate(out).tobytes())
    """
)


def test_bit_identical_for_any_thread_count():
    outs = []
    for threads in ("1", "2", "3"):
        env = dict(os.environ, RAYON_NUM_THREADS=threads)
        p = subprocess.run([sys.executable, "-c", _DETERMINISM], capture_output=True, env=env, timeout=300)
        assert p.returncode == 0, p.stderr.decode()
        outs.append(p.stdout)
    assert len(outs[0]) > 0
    assert outs[0] == outs[1] == outs[2]


_NO_COPY = textwrap.dedent(
    """
    import resource, numpy as np, gearcap
    n, N = 2, 1_000_000
    Mm = np.array([[958.0, 29.4], [29.4, 107.0]]); J = np.array([[522.6, 158.0], [158.0, 316.1]])
    rot = np.array([0.088, 0.1])
    A = np.empty((N, n, n))  # 32 MB, filled in place so that no temporary sets the peak
    np.random.default_rng(0).standard_normal(out=A)
    A *= 30.0
    r0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = gearcap.acceleration_capacity(Mm, J, rot, A)  # 8 MB of output
    r1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print((r1 - r0) / 1024.0)
    """
)


def test_one_mechanism_is_not_copied_per_structure_matrix():
    # 10^6 A's against one mechanism: the peak memory grows by the output (8 MB), not by 10^6 copies
    # of the mechanism (M_m alone would be 32 MB, its factors more)
    p = subprocess.run([sys.executable, "-c", _NO_COPY], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    grew_mb = float(p.stdout.strip())
    assert grew_mb < 20.0, grew_mb


# ---- array layouts and dtypes ---------------------------------------------------------------------


def test_noncontiguous_readonly_and_dtypes_work():
    rng = np.random.default_rng(9)
    n = 3
    Mm, JtWJ, rot, w = ref.random_mechanism(rng, n)
    A = rng.normal(size=(6, n, n)) * 10
    want = gearcap.acceleration_capacity(Mm, JtWJ, rot, A, w)
    np.testing.assert_allclose(want, ref.batch(ref.ac, (6,), Mm, JtWJ, rot, A, w), rtol=1e-9)

    big = np.zeros((12, n, 2 * n))
    big[::2, :, ::2] = A
    A_strided = big[::2, :, ::2]
    assert not A_strided.flags.c_contiguous
    A_fortran = np.asfortranarray(A)
    A_T = np.ascontiguousarray(np.swapaxes(A, -1, -2)).swapaxes(-1, -2)  # a transposed view
    A_rev = np.ascontiguousarray(A[::-1])[::-1]  # negative strides
    A_ro = A.copy()
    A_ro.flags.writeable = False
    want_log = gearcap.log_acceleration_capacity(Mm, JtWJ, rot, A, w)
    for a in (A_strided, A_fortran, A_T, A_rev, A_ro):
        np.testing.assert_array_equal(gearcap.acceleration_capacity(Mm, JtWJ, rot, a, w), want)
        np.testing.assert_array_equal(gearcap.log_acceleration_capacity(Mm, JtWJ, rot, a, w), want_log)
    # a broadcast (zero-stride, read-only) mechanism batch
    Mm_b = np.broadcast_to(Mm, (6, n, n))
    rot_b = np.broadcast_to(rot, (6, n))
    assert not Mm_b.flags.writeable
    np.testing.assert_array_equal(gearcap.acceleration_capacity(Mm_b, JtWJ.T.copy().T, rot_b, A, w[::-1][::-1]), want)
    # read-only and strided mechanism arguments
    ro = [x.copy() for x in (Mm, JtWJ, rot, w)]
    for x in ro:
        x.flags.writeable = False
    np.testing.assert_array_equal(gearcap.acceleration_capacity(*ro[:3], A, ro[3]), want)
    np.testing.assert_array_equal(gearcap.capacity_bound(*ro), gearcap.capacity_bound(Mm, JtWJ, rot, w))
    # lists, float32 and integers convert (to the same values)
    Ai = np.round(A).astype(np.int64)
    np.testing.assert_array_equal(
        gearcap.acceleration_capacity(Mm, JtWJ, rot, Ai, w), gearcap.acceleration_capacity(Mm, JtWJ, rot, Ai.astype(float), w)
    )
    a32 = A.astype(np.float32)
    np.testing.assert_array_equal(
        gearcap.acceleration_capacity(Mm, JtWJ, rot, a32, w), gearcap.acceleration_capacity(Mm, JtWJ, rot, a32.astype(float), w)
    )
    assert gearcap.acceleration_capacity(MM.tolist(), JTJ.tolist(), ROT.tolist(), A_EX2.tolist()) == gearcap.acceleration_capacity(
        MM, JTJ, ROT, A_EX2
    )


# ---- bad input ------------------------------------------------------------------------------------

NAMES = ("Mm", "JtWJ", "rotor_inertia", "A", "w_phi")


def _args2():
    return {"Mm": MM.copy(), "JtWJ": JTJ.copy(), "rotor_inertia": ROT.copy(), "A": A_EX2.copy(), "w_phi": np.ones(2)}


def _call(kw, fn=gearcap.acceleration_capacity):
    if fn is gearcap.capacity_bound:
        kw = {k: v for k, v in kw.items() if k != "A"}
    return fn(**kw)


def _raises(kw, *patterns, fn=gearcap.acceleration_capacity):
    with pytest.raises(GearcapError) as ei:
        _call(kw, fn)
    msg = str(ei.value)
    assert isinstance(ei.value, ValueError)
    for p in patterns:
        assert re.search(p, msg), f"{p!r} not in {msg!r}"
    return msg


def test_error_is_valueerror_subclass():
    assert issubclass(GearcapError, ValueError)
    assert gearcap.GearcapError is GearcapError


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("fn", [gearcap.acceleration_capacity, gearcap.log_acceleration_capacity, gearcap.capacity_bound])
def test_wrong_ndim(name, fn):
    if fn is gearcap.capacity_bound and name == "A":
        pytest.skip("the bound has no A")
    kw = _args2()
    kw[name] = kw[name][0] if kw[name].ndim == 2 else np.float64(1.0)
    _raises(kw, rf"^{name}\b", fn=fn)


@pytest.mark.parametrize("name", ["Mm", "JtWJ", "A"])
def test_non_square(name):
    kw = _args2()
    kw[name] = np.ones((2, 3))
    _raises(kw, rf"^{name}\b", r"\(2, 3\)")
    kw[name] = np.ones((4, 3, 2))
    _raises(kw, rf"^{name}\b")


@pytest.mark.parametrize("name", ["JtWJ", "rotor_inertia", "A", "w_phi"])
def test_n_mismatch(name):
    kw = _args2()
    kw[name] = np.eye(3) if kw[name].ndim == 2 else np.ones(3)
    _raises(kw, rf"^{name}\b", "3")


def test_n_mismatch_mm_against_others():
    kw = _args2()
    kw["Mm"] = np.eye(3)
    with pytest.raises(GearcapError) as ei:
        gearcap.acceleration_capacity(**kw)
    assert re.search("JtWJ|rotor_inertia|A|Mm", str(ei.value))


@pytest.mark.parametrize(
    "name,batch_a,batch_b",
    [("A", (3,), (4,)), ("rotor_inertia", (3,), (2,)), ("w_phi", (5,), (2,)), ("JtWJ", (2, 3), (3, 2))],
)
def test_batch_shapes_that_do_not_broadcast(name, batch_a, batch_b):
    kw = _args2()
    kw["Mm"] = np.broadcast_to(MM, batch_a + (2, 2)).copy()
    core = kw[name].shape
    kw[name] = np.broadcast_to(kw[name], batch_b + core).copy()
    msg = _raises(kw, name, "Mm", "broadcast")
    if name != "A":
        _raises(kw, name, "Mm", "broadcast", fn=gearcap.capacity_bound)
    del msg


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_names_argument_and_index(name, bad):
    kw = _args2()
    x = kw[name]
    B = np.broadcast_to(x, (2, 3) + x.shape).copy()
    B[(1, 2) + (0,) * x.ndim] = bad
    kw[name] = B
    _raises(kw, rf"^{name}\[1, 2\]")
    _raises(kw, rf"^{name}\[1, 2\]", fn=gearcap.log_acceleration_capacity)
    if name != "A":
        _raises(kw, rf"^{name}\[1, 2\]", fn=gearcap.capacity_bound)
    # the first bad index is reported
    B[(0, 1) + (0,) * x.ndim] = bad
    _raises(kw, rf"^{name}\[0, 1\]")


def test_non_finite_A_first_index_in_large_batch():
    A = np.broadcast_to(A_EX2, (5000, 2, 2)).copy()
    A[4321, 1, 0] = np.nan
    A[3999, 0, 1] = np.inf
    msg = _raises({"Mm": MM, "JtWJ": JTJ, "rotor_inertia": ROT, "A": A}, r"^A\[3999\]")
    A2 = A.reshape(50, 100, 2, 2)
    _raises({"Mm": MM, "JtWJ": JTJ, "rotor_inertia": ROT, "A": A2}, r"^A\[39, 99\]")
    del msg


def test_overflowing_but_finite_A_is_not_non_finite():
    # huge gear ratios whose sum overflows are still finite input: never reported as NaN/inf
    A = np.array([[1.5e308, 1.5e308], [0.0, 1.0]])
    try:
        gearcap.log_acceleration_capacity(MM, JTJ, ROT, A)
    except GearcapError as e:
        assert "finite" not in str(e)


@pytest.mark.parametrize("name", ["Mm", "JtWJ"])
def test_non_symmetric(name):
    kw = _args2()
    B = np.broadcast_to(kw[name], (3, 2, 2)).copy()
    B[2, 0, 1] *= 1.01
    kw[name] = B
    _raises(kw, rf"^{name}\[2\]", "symmetric")
    _raises(kw, rf"^{name}\[2\]", "symmetric", fn=gearcap.capacity_bound)
    # within a relative tolerance of 1e-12 it is accepted (and symmetrised)
    B[2, 0, 1] = kw[name][0, 1, 0] * (1 + 1e-13)
    _call(kw)


@pytest.mark.parametrize("name", ["Mm", "JtWJ"])
@pytest.mark.parametrize("M", [[[1.0, 2.0], [2.0, 1.0]], [[1.0, 1.0], [1.0, 1.0]], [[-1.0, 0.0], [0.0, 1.0]], [[0.0, 0.0], [0.0, 0.0]]])
def test_not_positive_definite(name, M):
    kw = _args2()
    B = np.broadcast_to(kw[name], (4, 2, 2)).copy()
    B[3] = M
    kw[name] = B
    _raises(kw, rf"^{name}\[3\]", "positive.definite")
    _raises(kw, rf"^{name}\[3\]", "positive.definite", fn=gearcap.capacity_bound)


@pytest.mark.parametrize("name", ["rotor_inertia", "w_phi"])
@pytest.mark.parametrize("bad", [0.0, -0.1, -0.0])
def test_non_positive_vectors(name, bad):
    kw = _args2()
    B = np.broadcast_to(kw[name], (2, 2, 2)).copy()
    B[1, 0, 1] = bad
    kw[name] = B
    _raises(kw, rf"^{name}\[1, 0\]", ">")
    _raises(kw, rf"^{name}\[1, 0\]", ">", fn=gearcap.capacity_bound)


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("kind", ["str", "complex", "object", "ragged", "none"])
def test_non_float_input(name, kind):
    kw = _args2()
    x = kw[name]
    if kind == "str":
        kw[name] = np.full(x.shape, "a")
    elif kind == "complex":
        kw[name] = x + 1j
    elif kind == "object":
        kw[name] = np.full(x.shape, object())
    elif kind == "ragged":
        kw[name] = [[1.0, 2.0], [3.0]] if x.ndim == 2 else [1.0, [2.0, 3.0]]
    else:
        if name == "w_phi":
            pytest.skip("None is w_phi's default")
        kw[name] = None
    _raises(kw, rf"^{name}\b")


def test_complex_with_zero_imaginary_is_still_rejected_or_equal():
    # complex dtype is not silently truncated to its real part
    with pytest.raises(GearcapError, match="^A"):
        gearcap.acceleration_capacity(MM, JTJ, ROT, A_EX2.astype(complex))


# ---- helpers: reflected inertia, J^T W J, the 1-DOF principle -------------------------------------


def test_reflected_inertia():
    rng = np.random.default_rng(4)
    A = rng.normal(size=(3, 4, 5, 5))
    rot = np.exp(rng.uniform(-2, 1, size=(4, 5)))
    got = gearcap.reflected_inertia(A, rot)
    assert got.shape == (3, 4, 5, 5)
    for i in range(3):
        for j in range(4):
            want = sum(rot[j, k] * np.outer(A[i, j, :, k], A[i, j, :, k]) for k in range(5))
            np.testing.assert_allclose(got[i, j], want, rtol=1e-12, atol=1e-12)
    # eqs. (29)-(32) for n = 2
    (g11, g12), (g21, g22) = A_EX2
    I1, I2 = ROT
    k = gearcap.reflected_inertia(A_EX2, ROT)
    np.testing.assert_allclose(
        k, [[I1 * g11**2 + I2 * g12**2, I1 * g11 * g21 + I2 * g12 * g22], [I1 * g11 * g21 + I2 * g12 * g22, I1 * g21**2 + I2 * g22**2]], rtol=1e-13
    )
    # at the paper's coupled optimum, M_r = M_m (eq. 38) to ERRATA's printed digits
    np.testing.assert_allclose(k, MM, rtol=2e-7, atol=1e-5)
    with pytest.raises(GearcapError, match="^A"):
        gearcap.reflected_inertia(np.ones((2, 3)), ROT)
    with pytest.raises(GearcapError, match="^rotor_inertia"):
        gearcap.reflected_inertia(A_EX2, [1.0, 2.0, 3.0])
    with pytest.raises(GearcapError, match=r"^rotor_inertia"):
        gearcap.reflected_inertia(A_EX2, [1.0, -2.0])
    with pytest.raises(GearcapError, match=r"^A"):
        gearcap.reflected_inertia([[1.0, np.nan], [0.0, 1.0]], ROT)


def test_reflected_inertia_error_index():
    # the index is printed as a plain index, like the kernels' messages (A[1, 2]: ...)
    with pytest.raises(GearcapError) as ei:
        gearcap.reflected_inertia(A_EX2, [1.0, -2.0])
    assert re.match(r"^rotor_inertia\[1\]", str(ei.value)), str(ei.value)
    with pytest.raises(GearcapError) as ei:
        gearcap.reflected_inertia(np.stack([A_EX2, [[1.0, np.nan], [0.0, 1.0]]]), ROT)
    assert re.match(r"^A\[1, 0, 1\]", str(ei.value)), str(ei.value)


def test_jtwj():
    rng = np.random.default_rng(8)
    J = rng.normal(size=(4, 3, 2))  # 3 task coordinates, 2 joints
    w = np.exp(rng.uniform(-1, 1, size=(4, 3)))
    got = gearcap.jtwj(J, w)
    assert got.shape == (4, 2, 2)
    for k in range(4):
        np.testing.assert_allclose(got[k], J[k].T @ np.diag(w[k]) @ J[k], rtol=1e-13)
    np.testing.assert_allclose(gearcap.jtwj(J), np.einsum("kij,kil->kjl", J, J), rtol=1e-13)
    np.testing.assert_allclose(gearcap.jtwj(J58, [2.0, 3.0]), J58.T @ np.diag([2.0, 3.0]) @ J58, rtol=1e-13)
    with pytest.raises(GearcapError, match="^w_x"):
        gearcap.jtwj(J58, [1.0, 2.0, 3.0])
    with pytest.raises(GearcapError, match=r"^J\b"):
        gearcap.jtwj([1.0, 2.0])
    with pytest.raises(GearcapError, match=r"^J\b"):
        gearcap.jtwj([[1.0, np.inf], [0.0, 1.0]])


@pytest.mark.parametrize("bad", [0.0, -1.0, np.nan])
def test_jtwj_bad_weights_name_index(bad):
    with pytest.raises(GearcapError) as ei:
        gearcap.jtwj(J58, [1.0, bad])
    assert re.match(r"^w_x\[1\]", str(ei.value)), str(ei.value)


@HYP
@given(logpos, logpos, st.floats(-3, 3).map(math.exp))
def test_inertia_match_1dof(Ii, IL, xi):
    g, acc = gearcap.inertia_match_1dof(Ii, IL, xi)
    g, acc = np.asarray(g).item(), np.asarray(acc).item()  # (the return type is tested below)

    # eq. (5): (I_i g^2 + I_L) q'' = g xi; brute-force maximisation over g > 0
    def negacc(lg):
        gg = math.exp(lg)
        return -gg * xi / (IL + Ii * gg * gg)

    r = optimize.minimize_scalar(negacc, bounds=(-20, 20), method="bounded", options={"xatol": 1e-12})
    assert rel(acc, -r.fun) < 1e-10
    assert rel(g, math.exp(r.x)) < 1e-4
    assert rel(g * g, IL / Ii) < 1e-12  # eq. (7)
    assert rel(acc, xi / (2 * math.sqrt(Ii * IL))) < 1e-12  # eq. (6)
    # no other gear ratio does better
    for f in (0.5, 0.99, 1.01, 2.0):
        assert -negacc(math.log(g * f)) < acc


def test_inertia_match_1dof_scalar_gives_floats():
    g, acc = gearcap.inertia_match_1dof(1.0, 2.0)
    assert type(g) is float and type(acc) is float
    assert g == math.sqrt(2.0) and rel(acc, 1 / (2 * math.sqrt(2.0))) < 1e-15


def test_inertia_match_1dof_batch_and_errors():
    g, acc = gearcap.inertia_match_1dof([1.0, 4.0], [4.0, 1.0], 2.0)
    np.testing.assert_allclose(g, [2.0, 0.5], rtol=1e-15)
    np.testing.assert_allclose(acc, [0.5, 0.5], rtol=1e-15)
    with pytest.raises(GearcapError, match="^input_inertia"):
        gearcap.inertia_match_1dof(0.0, 1.0)
    with pytest.raises(GearcapError, match="^load_inertia"):
        gearcap.inertia_match_1dof(1.0, -1.0)
    with pytest.raises(GearcapError, match="^torque"):
        gearcap.inertia_match_1dof(1.0, 1.0, np.nan)
    with pytest.raises(GearcapError):
        gearcap.inertia_match_1dof([1.0, 2.0], [1.0, 2.0, 3.0])


# ---- result buffers are reused between calls (rust/src/pool.rs) ------------------------------------


@pytest.mark.parametrize("log", [False, True])
def test_capacity_results_in_reused_buffers_are_this_calls(log):
    """A.C. results come from the pool of freed result buffers and are written without a fill
    pass: every element must be this call's. Consecutive batches (at least 256 KiB of results, so
    the pool serves them) with different A, singular ones among them, and a failed call between
    them, each checked against numpy's slogdet."""
    rng = np.random.default_rng(11)
    n, N = 3, 40_000
    Mm, JtJ, rotor, _ = ref.random_mechanism(rng, n)
    fn = gearcap.log_acceleration_capacity if log else gearcap.acceleration_capacity
    for round_ in range(4):
        A = rng.normal(size=(N, n, n)) * (1 + round_)
        A[round_::97, :, 0] = 0.0  # singular: A.C. exactly 0 (log: -inf)
        got = fn(Mm, JtJ, rotor, A)
        D = A * rotor[None, None, :]
        sign_m, ld_m = np.linalg.slogdet(Mm[None] + D @ A.transpose(0, 2, 1))
        _, ld_a = np.linalg.slogdet(A)
        want = 0.5 * np.linalg.slogdet(JtJ)[1] + ld_a - ld_m
        assert np.all(sign_m > 0)
        if not log:
            want = np.exp(want)
        assert np.array_equal(np.isinf(got), np.isinf(want))
        fin = np.isfinite(want)
        assert np.allclose(got[fin], want[fin], rtol=1e-9, atol=0), round_
        if not log:
            assert np.all(got[~fin] == 0) and np.all(got[round_::97] == 0)
        del got  # its buffer goes back to the pool for the next round
        bad = A.copy()
        bad[N // 2, 0, 0] = np.nan
        with pytest.raises(GearcapError, match=r"A\[" + str(N // 2)):
            fn(Mm, JtJ, rotor, bad)
