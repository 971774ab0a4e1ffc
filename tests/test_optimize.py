"""Tests of issue 3: gearcap.optimize, the Newton solver for the optimal gear ratios of any gearing pattern.

Every expected number comes from an independent computation: the scipy multi-start optimiser and the
pattern combinatorics in tests/opt_reference.py, the numpy A.C. of tests/reference.py, the paper's
closed forms (eqs. 50, 52, 54, 55) re-derived here, the theory in ERRATA.md, or Table 1 / ERRATA.md.
gearcap's own output is never used as an expectation, except where a test is about an invariance
(gearcap on one problem against gearcap on an equivalent problem) or about determinism/broadcasting.
"""

from __future__ import annotations

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gearcap
from gearcap import GearcapError
from gearcap.closed_form import coupled_2dof, individual_drive_2dof

import opt_reference as R
import reference as ref

HYP = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ---- the paper's example (Section VII, ERRATA.md) -------------------------------------------------

MM = np.array([[958.0, 29.4], [29.4, 107.0]])  # eq. (57)
J58 = np.array([[0.0, 16.38], [22.86, 6.91]])  # eq. (58)
JTJ = J58.T @ J58  # unrounded, as ERRATA.md says Table 1 used
ROT = np.array([0.088, 0.1])
A_EX1 = np.array([[104.117088, 0.0], [0.0, -32.641679]])
A_EX2 = np.array([[103.896904, 8.987842], [0.0, 32.710854]])
AC_EX1, AC_EX2 = 3.1234358, 3.130062

# ---- helpers --------------------------------------------------------------------------------------


def pattern_of(kind: str, n: int, seed: int = 0) -> np.ndarray:
    if kind == "upper_zeros":
        return R.upper_with_zeros(n)
    if kind == "sparse":
        return R.random_sparse(np.random.default_rng(1000 * n + seed), n)
    return R.named(kind, n)


KINDS = ["diagonal", "upper", "upper_zeros", "lower", "cyclic", "sparse", "full"]
CASES = [(n, k, seed) for n in range(2, 7) for k in KINDS for seed in (0, 1) if not (k == "upper_zeros" and n < 3)]


def instance(n, seed):
    return R.random_instance(np.random.default_rng(7919 * n + seed), n)


def same_up_to_column_signs(A, B, rtol):
    A, B = np.asarray(A, float), np.asarray(B, float)
    scale = np.max(np.abs(B), axis=0, keepdims=True)
    for c in range(A.shape[1]):
        s = 1.0 if np.dot(A[:, c], B[:, c]) >= 0 else -1.0
        if np.max(np.abs(s * A[:, c] - B[:, c])) > rtol * scale[0, c]:
            return False
    return True


def assert_canonical(A):
    """Largest-magnitude entry of each column positive (issue 3's convention)."""
    A = np.asarray(A)
    for c in range(A.shape[-1]):
        col = A[:, c]
        assert col[np.argmax(np.abs(col))] > 0, A


def _congruence(C, D):
    """D C D, exactly symmetric (the upper triangle mirrored)."""
    M = D[:, None] * C * D[None, :]
    return np.triu(M) + np.triu(M, 1).T


_REF_CACHE: dict = {}


def scipy_best(n, kind, seed):
    key = (n, kind, seed)
    if key not in _REF_CACHE:
        Mm, J, rot = instance(n, seed)
        P = pattern_of(kind, n, seed)
        A, f, vals = R.multistart(Mm, rot, P, starts=12, seed=seed)
        _REF_CACHE[key] = (A, R.log_ac_A(Mm, J, rot, A), vals, f)
    return _REF_CACHE[key]


def fd_hessian_eigs(Mm, rot, A, P, h=1e-6):
    """Eigenvalues of a central-difference Hessian of f(Y) (our scaling) at gearcap's A, on the pattern."""
    C, s = R.correlation(Mm)
    Y0 = R.Y_from_A(A, s, rot)
    n = P.shape[0]
    idx = np.flatnonzero(P)

    def g(v):
        Y = np.zeros(n * n)
        Y[idx] = v
        return R.f_and_grad(Y.reshape(n, n), C)[1].reshape(-1)[idx]

    v = Y0.reshape(-1)[idx]
    H = np.array([(g(v + h * e) - g(v - h * e)) / (2 * h) for e in np.eye(v.size)])
    return np.linalg.eigvalsh(0.5 * (H + H.T))


# ---- reference self-checks ------------------------------------------------------------------------


def test_reference_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    C, _ = R.correlation(ref.random_spd(rng, 4))
    Y = rng.normal(size=(4, 4))
    f0, G = R.f_and_grad(Y, C)
    h = 1e-6
    for i in range(4):
        for j in range(4):
            E = np.zeros((4, 4))
            E[i, j] = h
            fd = (R.f_and_grad(Y + E, C)[0] - R.f_and_grad(Y - E, C)[0]) / (2 * h)
            assert abs(fd - G[i, j]) < 1e-7 * max(1, abs(G[i, j]))


def test_reference_triangle_check():
    for n in range(1, 6):
        assert R.contains_triangle(R.named("upper", n)) and R.contains_triangle(R.named("lower", n))
        assert R.contains_triangle(R.named("full", n))
        rng = np.random.default_rng(n)
        P = R.named("upper", n)[rng.permutation(n)][:, rng.permutation(n)]
        assert R.contains_triangle(P)
    for n in range(2, 6):
        assert not R.contains_triangle(R.named("diagonal", n))
    for n in range(3, 6):
        assert not R.contains_triangle(R.upper_with_zeros(n))
        assert not R.contains_triangle(R.cyclic_band(n))
    assert R.contains_triangle(R.cyclic_band(2))
    assert not R.structurally_nonsingular(np.array([[1, 0, 0], [1, 0, 0], [0, 1, 1]], bool))


# ---- against the independent multi-start optimiser ------------------------------------------------


@pytest.mark.parametrize("n,kind,seed", CASES, ids=[f"n{n}-{k}-{s}" for n, k, s in CASES])
def test_against_scipy_multistart(n, kind, seed):
    Mm, J, rot = instance(n, seed)
    P = pattern_of(kind, n, seed)
    res = gearcap.optimize(Mm, J, rot, P.astype(float))
    assert res.converged and res.status == 0
    A = np.asarray(res.A)
    # the returned A has the pattern, is canonical and its A.C. is what gearcap reports
    assert np.all(A[~P] == 0)
    assert_canonical(A)
    la = R.log_ac_A(Mm, J, rot, A)
    assert abs(la - res.log_ac) < 1e-11 * max(1, abs(la))
    assert res.ac == pytest.approx(np.exp(la), rel=1e-11)
    lb = ref.log_bound(Mm, J, rot)
    assert res.bound == pytest.approx(np.exp(lb), rel=1e-11)
    assert res.ratio == pytest.approx(np.exp(la - lb), rel=1e-11)
    np.testing.assert_allclose(res.M_r, (A * rot) @ A.T, rtol=1e-12, atol=1e-13 * np.max(np.abs(Mm)))

    A_ref, la_ref, vals, _ = scipy_best(n, kind, seed)
    # A.C. within 1e-9 relative of the best scipy value, and no start of the multi-start beats gearcap
    assert abs(la - la_ref) < 1e-9
    assert la_ref <= la + 1e-11
    C, s = R.correlation(Mm)
    f_gc = R.f_and_grad(R.Y_from_A(A, s, rot), C)[0]
    assert np.max(vals) <= f_gc + 1e-11

    # attains_bound: theory where it decides, otherwise our own optimum decides
    ratio_ref = np.exp(la_ref - lb)
    assert ratio_ref <= 1 + 1e-12
    assert bool(res.attains_bound) == (res.ratio >= 1 - 1e-9)
    if R.contains_triangle(P):
        assert res.attains_bound and ratio_ref > 1 - 1e-10
    elif P.sum() < n * (n + 1) // 2:
        assert not res.attains_bound and ratio_ref < 1 - 1e-6
    else:
        assert bool(res.attains_bound) == (ratio_ref >= 1 - 1e-9)
    if res.attains_bound:  # M_r = M_m at an attaining design (ERRATA: equality iff M_r = M_m)
        np.testing.assert_allclose((A * rot) @ A.T, Mm, rtol=0, atol=1e-8 * np.max(np.diag(Mm)))

    # first-order optimality: finite-difference gradient of F on the pattern vanishes
    g = R.grad_fd(Mm, rot, A, P)
    assert np.max(np.abs(g)) < 1e-6
    assert res.grad_norm < 1e-8

    # uniqueness: a family of optima shows up as a null direction of the Hessian on the pattern
    eigs = fd_hessian_eigs(Mm, rot, A, P)
    assert np.max(eigs) < 1e-6  # a maximum: negative semidefinite
    if kind == "full" or (R.contains_triangle(P) and P.sum() > n * (n + 1) // 2):
        assert not res.unique
    if kind in ("diagonal", "upper", "lower"):
        assert res.unique
    if res.unique:
        assert np.min(np.abs(eigs)) > 1e-6, eigs
    else:
        assert np.min(np.abs(eigs)) < 1e-6, eigs


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6), density=st.floats(0.1, 0.8),
       cond=st.floats(-3, 0), spread=st.floats(0, 3))
def test_multistart_never_beats_gearcap_on_random_patterns(seed, n, density, cond, spread):
    """Random structurally nonsingular patterns, strongly correlated and badly scaled M_m."""
    Mm, J, rot, P = _random_pattern_case(seed, n, density, cond, spread)
    res = gearcap.optimize(Mm, J, rot, P)
    assert res.converged
    _, _, vals = R.multistart(Mm, rot, P, starts=6, seed=seed, polish=False)
    C, s = R.correlation(Mm)
    f_gc = R.f_and_grad(R.Y_from_A(res.A, s, rot), C)[0]
    assert np.max(vals) <= f_gc + 1e-11
    if R.contains_triangle(P):
        assert res.attains_bound
    elif P.sum() < n * (n + 1) // 2:
        assert not res.attains_bound


def _pattern(bits: str) -> np.ndarray:
    n = int(round(len(bits) ** 0.5))
    return np.array([c == "1" for c in bits]).reshape(n, n)


def _missed_maximum_cases():
    """Instances with two local maxima where the solver once returned the poorer one (found by
    comparing it with `R.multistart` on random sparse patterns): the starts then embedded the
    matching optimum along each perfect matching, and on these both embeddings ran to the same,
    poorer maximum, which was up to 0.008 below the best in log A.C."""
    rng = np.random.default_rng(7)
    for _ in range(11):
        Mm, J, rot = R.random_instance(rng, 6)
    yield Mm, J, rot, _pattern("100010000110010100010010001000000111")
    Mm = np.array([
        [55.19694102917182, -8.518030762771645, 6.235558705763407, -0.2157738177283428, 6.180028838946258],
        [-8.518030762771645, 14.144369733995074, -9.090440715372525, 3.6727136839121703, -5.929046824187657],
        [6.235558705763407, -9.090440715372525, 28.893593958995492, -21.172863249832552, -4.88603133777048],
        [-0.2157738177283428, 3.6727136839121703, -21.172863249832552, 30.895276975541535, 12.349312437102592],
        [6.180028838946258, -5.929046824187657, -4.88603133777048, 12.349312437102592, 32.045607983951236]])
    rot = np.array([0.22579880649451317, 0.5075250533368104, 0.04999007896699363, 0.5119718995459908,
                    0.09460472553180099])
    yield Mm, np.eye(5), rot, _pattern("1101010001011010110010100")


@pytest.mark.parametrize("case", range(2))
def test_the_best_of_several_local_maxima_is_found(case):
    Mm, J, rot, P = list(_missed_maximum_cases())[case]
    res = gearcap.optimize(Mm, J, rot, P)
    assert res.converged and res.unique
    _, _, vals = R.multistart(Mm, rot, P, starts=30, seed=case, polish=False)
    C, s = R.correlation(Mm)
    f_gc = R.f_and_grad(R.Y_from_A(res.A, s, rot), C)[0]
    # the instance has (at least) two maxima, so picking one at random can fail this test
    assert np.max(vals) - np.min(vals[np.isfinite(vals)]) > 1e-3
    assert np.max(vals) <= f_gc + 1e-11


def test_more_starts_for_large_n():
    """n = 10, random sparse: with the 8 starts of n <= 8 the solver reached a maximum 5.8e-3 below
    the best in log A.C.; with 24 (n >= 9) it finds the best."""
    rng = np.random.default_rng(3)
    for n in (7, 8, 9, 10):
        for _ in range(3):
            P = R.random_sparse(rng, n, density=0.3)
            Mm, J, rot = R.random_instance(rng, n)
            if n == 10:
                break
    res = gearcap.optimize(Mm, J, rot, P)
    assert res.converged
    _, _, vals = R.multistart(Mm, rot, P, starts=8, seed=0, polish=False)
    C, s = R.correlation(Mm)
    assert np.max(vals) <= R.f_and_grad(R.Y_from_A(res.A, s, rot), C)[0] + 1e-11


# Rank-2 M_m plus a small ridge (eigenvalues of the correlation matrix near 3e-5): the n = 6 cyclic
# band's two aligned starts end at different maxima. The pruning test used to compare Y Y^T with
# the first run's optimum entry by entry (within 1e-3 (1 + |entry|)); here that pruned the second
# run on its way to a maximum 0.107 (first case) and 0.0285 (second case) higher in log A.C. It now
# compares relative to the optimum's own Y Y^T (newton::near_best).
_NEAR_SINGULAR_BAND_6 = [
    ([[0.009556994156280963, -0.025462281204969798, 0.03427104230587856, -0.00046715517316928476, -0.5706804714788352, -1.50657080195819],
      [-0.025462281204969798, 0.07697013247332887, -0.07602303855340903, 0.004361442504656905, 1.3762018046287021, 7.165759273447907],
      [0.03427104230587856, -0.07602303855340903, 0.1485952430129157, 0.003554847676852565, -2.2892399615874757, -0.1149930151710019],
      [-0.00046715517316928476, 0.004361442504656905, 0.003554847676852565, 0.0010883897347023818, -0.021496264376359778, 1.151007530192414],
      [-0.5706804714788352, 1.3762018046287021, -2.2892399615874757, -0.021496264376359778, 36.3752906865739, 40.03236105384549],
      [-1.50657080195819, 7.165759273447907, -0.1149930151710019, 1.151007530192414, 40.03236105384549, 1326.877623613358]],
     [0.9134295520548521, 0.7329506955538521, 2.641118085497469e-05, 3.310407198356944e-05, 0.0002576193402203426, 0.007302174404264943]),
    ([[0.0009656331238588767, 0.0027107697059488445, -0.022477043539273628, 0.0004957088368057368, -0.004252585540597575, 0.02765341534764271],
      [0.0027107697059488445, 0.011829844676639873, -0.08972437213277701, 0.0013420892718304764, -0.005716136426023746, -0.02912661679957164],
      [-0.022477043539273628, -0.08972437213277701, 0.6913074737051719, -0.0112264147651933, 0.059725981063884104, 0.029972455661482184],
      [0.0004957088368057368, 0.0013420892718304764, -0.0112264147651933, 0.00025508615837926583, -0.002256174176772974, 0.01544953873277378],
      [-0.004252585540597575, -0.005716136426023746, 0.059725981063884104, -0.002256174176772974, 0.02790902731168801, -0.2792323645234987],
      [0.02765341534764271, -0.02912661679957164, 0.029972455661482184, 0.01544953873277378, -0.2792323645234987, 3.493558651419083]],
     [0.02106703191109844, 0.012508973547981878, 0.033166737856217446, 6.115321432500572e-05, 0.0010534140378123925, 2.265048326950474e-05]),
]


def _multistart_log_ac(Mm, rot, P, seed):
    """log A.C. of the best of scipy's 12 random starts (opt_reference.multistart), unit J^T W J."""
    A, _, _ = R.multistart(Mm, rot, P, starts=12, seed=seed)
    return R.log_ac_A(Mm, np.eye(len(Mm)), rot, A)


def _optimize_matching_multistart(Mm, rot, P, seed):
    """gearcap.optimize on one instance (unit J^T W J), its log A.C. asserted within 1e-9 (relative
    above 1) of `_multistart_log_ac`'s; the result, for further checks."""
    res = gearcap.optimize(Mm, np.eye(len(Mm)), rot, P)
    ref = _multistart_log_ac(Mm, rot, P, seed=seed)
    assert abs(float(res.log_ac) - ref) <= 1e-9 * max(1.0, abs(ref)), (float(res.log_ac), ref)
    return res


@pytest.mark.parametrize("case", range(len(_NEAR_SINGULAR_BAND_6)))
def test_pruning_keeps_the_better_maximum_on_a_nearly_singular_mechanism(case):
    Mm, rot = (np.array(v) for v in _NEAR_SINGULAR_BAND_6[case])
    res = _optimize_matching_multistart(Mm, rot, R.cyclic_band(6), seed=case)
    assert res.converged


def _rank2_plus_ridge(n, count, seed, ridge=(-6, -4)):
    """Nearly singular M_m: rank 2 plus a ridge of 10^ridge (1e-6..1e-4 by default), joints scaled by
    e^(+-5) (a light arm whose inertia is dominated by a point mass: eigenvalues of the correlation
    matrix down to 1e-7)."""
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(count, n, 2))
    Mm = G @ G.transpose(0, 2, 1) + 10 ** rng.uniform(*ridge, size=(count, 1, 1)) * np.eye(n)
    d = np.exp(rng.uniform(-5, 5, size=(count, n)))
    Mm = d[:, :, None] * Mm * d[:, None, :]
    return 0.5 * (Mm + Mm.transpose(0, 2, 1)), np.exp(rng.uniform(-12, 0, size=(count, n)))


# Fraction of 300 instances converged within the default max_iter = 100, measured: before the
# adaptive damping 0.67-0.71, 0.68-0.72, 0.75-0.82, 0.47-0.50 (three seeds each); with it 0.86-0.88,
# 0.99-1.0, 0.98-1.0, 0.84-0.86; with the rotated starts as well (single::rotations_due) 0.94-0.95,
# 1.0, 1.0, 0.96-0.97. The rest still ends at max_iter (docs/solver.md).
_NEARLY_SINGULAR = [(4, "cyclic", 0.9), (6, "cyclic", 0.98), (4, "upper_zeros", 0.98), (6, "upper_zeros", 0.93)]


@pytest.mark.parametrize("n,kind,least", _NEARLY_SINGULAR, ids=[f"n{n}-{k}" for n, k, _ in _NEARLY_SINGULAR])
def test_nearly_singular_mechanisms_converge_within_max_iter(n, kind, least):
    """A run that crosses a wide region where H is indefinite used to take damped steps with a fixed
    shift of 1e-3 |H| (|H| ~ 1e5 here): a gradient crawl (a median of 188 iterations on the n = 4
    band) that often ended at max_iter. The damping now adapts (newton::adapt_damping). The optimality of what converged is
    checked with the tests' own gradient and A.C. (opt_reference).

    First-order optimality is checked relative to the gradient's two terms; where that is not
    met, the point must be at the floor set by the rounding of F itself: with cond C ~ 1e6, log det
    (C + Y Y^T) is only good to ~1e-10, so a line search cannot see the last gains, and the solver
    stops once the predicted gain is below 1e-10 (1 + |F|) (docs/solver.md). There the tests' own
    Newton model (a central-difference Hessian of the reference gradient) must be negative definite
    and predict less than the issue's 1e-9 in log A.C. Seen: 1 to 4 of 300 instances per row end so
    (gradient up to 4e-6 of its terms), with the pivoted Y^{-1} and with the band's closed form."""
    Mm, rot = _rank2_plus_ridge(n, 300, seed=40 + n)
    P = pattern_of(kind, n)
    res = gearcap.optimize(Mm, np.broadcast_to(np.eye(n), Mm.shape), rot, P, errors="nan")
    conv = np.asarray(res.converged)
    assert conv.mean() >= least, conv.mean()
    idx = np.flatnonzero(P)
    for k in np.flatnonzero(conv)[:60]:
        C, s = R.correlation(Mm[k])
        Y = R.Y_from_A(np.asarray(res.A)[k], s, rot[k])
        f, G = R.f_and_grad(Y, C)
        ref_lac = R.log_ac_A(Mm[k], np.eye(n), rot[k], np.asarray(res.A)[k])
        assert np.isfinite(f) and abs(float(res.log_ac[k]) - ref_lac) <= 1e-9 * max(1.0, abs(ref_lac))
        # first-order optimality on the pattern, relative to the gradient's two terms
        scale = np.max(np.abs(np.linalg.inv(Y))) + np.max(np.abs(2.0 * np.linalg.solve(C + Y @ Y.T, Y)))
        g = G.reshape(-1)[idx]
        if np.max(np.abs(g)) <= 1e-6 * scale:
            continue
        gain, eig = _reference_newton_gain(Y, C, idx)
        assert eig < 0.0 and gain <= 1e-9 * max(1.0, abs(f)), (k, np.max(np.abs(g)), scale, gain, eig)


def _reference_newton_gain(Y, C, idx):
    """The gain in F that a Newton step predicts at Y (free entries idx of the flattened Y) on the
    tests' own model, and the largest eigenvalue of that model's Hessian (central differences of
    opt_reference's analytic gradient, steps relative to each entry)."""
    n = Y.shape[0]

    def grad(v):
        Yv = np.zeros(n * n)
        Yv[idx] = v
        return R.f_and_grad(Yv.reshape(n, n), C)[1].reshape(-1)[idx]

    v = Y.reshape(-1)[idx]
    g = grad(v)
    H = np.empty((v.size, v.size))
    for a in range(v.size):
        h = 1e-7 * max(1e-3, abs(v[a]))
        e = np.zeros(v.size)
        e[a] = h
        H[:, a] = (grad(v + e) - grad(v - e)) / (2.0 * h)
    H = 0.5 * (H + H.T)
    return 0.5 * float(g @ np.linalg.solve(-H, g)), float(np.linalg.eigvalsh(H)[-1])


def test_nearly_singular_mechanisms_converge_on_the_diagonal_pattern():
    """On the same kind of mechanism the diagonal solver used to accept steps of no measurable
    length on the noise test and repeat that iteration until max_iter: 28 of these 3 000 (at any
    max_iter). It now ends such a search and judges the model's predicted gain, as the general
    solver does. The pattern is strictly concave in log x, so scipy's BFGS in log x from (and
    around) gearcap's point must find no better value."""
    from scipy import optimize as so

    n = 6
    Mm, rot = _rank2_plus_ridge(n, 3000, seed=46)
    res = gearcap.optimize(Mm, np.broadcast_to(np.eye(n), Mm.shape), rot, "diagonal", errors="nan")
    assert np.asarray(res.converged).all()
    x = rot * np.einsum("kii->ki", np.asarray(res.A)) ** 2
    kkt = np.array([np.max(np.abs(x[k] * np.diag(np.linalg.inv(Mm[k] + np.diag(x[k]))) - 0.5)) for k in range(len(Mm))])
    for k in np.argsort(kkt)[-12:]:
        def neg_f(u, k=k):
            M = Mm[k] + np.diag(np.exp(u))
            L = np.linalg.cholesky(M)
            return -(0.5 * u.sum() - 2.0 * np.log(np.diag(L)).sum()), -(0.5 - np.exp(u) * np.diag(np.linalg.inv(M)))

        u0 = np.log(x[k])
        best = min(so.minimize(neg_f, u0 + d, jac=True, method="BFGS", options={"gtol": 1e-12}).fun for d in (0.0, 0.3, -0.3))
        assert -best <= -neg_f(u0)[0] + 1e-9, (k, kkt[k])


# The n = 4 cyclic band on a mechanism of rank 2 plus a ridge (cond C ~ 960, det C 1.7e-4) has two
# maxima 0.658 apart in log A.C. With the adaptive damping (session 17) both aligned starts ended at
# the lower one, as 7 of scipy's 12 random starts do (session 16's fixed damping happened to reach
# the better one). A nearly singular mechanism (det C < 0.3^n; 0.2^n in session 17) now also starts
# from every rotation of each aligned order (single::rotations_due), and one of those reaches the
# better maximum.
_TWO_MAXIMA_BAND_4 = (
    [[13.695026544779752, 0.56319995442409, -2.908565367179346, 0.003974771521120375],
     [0.56319995442409, 0.046262172982995654, -0.03770598497316152, -0.0011706570100543613],
     [-2.908565367179346, -0.03770598497316152, 0.9156724154007119, -0.005618859885656666],
     [0.003974771521120375, -0.0011706570100543613, -0.005618859885656666, 8.190123782850671e-05]],
    [0.00044056133338256034, 0.6476746039940426, 0.01727091196815082, 0.00011283329675246893],
)


def test_the_better_of_two_maxima_on_a_nearly_rank_2_mechanism():
    Mm, rot = (np.array(v) for v in _TWO_MAXIMA_BAND_4)
    _optimize_matching_multistart(Mm, rot, R.cyclic_band(4), seed=0)


@pytest.mark.parametrize("n", [4, 5])
def test_nearly_rank_2_mechanisms_on_the_band_reach_the_best_maximum(n):
    """scipy's multi-start beat session 16's solver here on 2 of these 16 at n = 4 (by up to 0.19
    in log A.C.) and on 2 of 16 at n = 5 (0.28); without the rotated starts, on 15 of 56 such
    mechanisms at n = 4 with a ridge of 1e-6..1e-1 (docs/solver.md, "Known to miss")."""
    Mm, rot = _rank2_plus_ridge(n, 16, seed=904 + n, ridge=(-4, -2))
    P = R.cyclic_band(n)
    res = gearcap.optimize(Mm, np.broadcast_to(np.eye(n), Mm.shape), rot, P, errors="nan")
    for k in range(16):
        ref = _multistart_log_ac(Mm[k], rot[k], P, seed=k)
        assert float(res.log_ac[k]) >= ref - 1e-9 * max(1.0, abs(ref)), (k, float(res.log_ac[k]), ref)


# Nearly rank-2 mechanisms with det C between 0.2^4 and 0.3^4, where the band's aligned starts ended
# at a lower maximum (by 0.046, 0.33, 0.085 and 0.043 in log A.C.) until the rotated starts' threshold
# (single::rotations_due) rose from 0.2 to 0.3: indices into _rank2_plus_ridge(4, 60, seed=904, ...).
_JUST_ABOVE_0_2 = [((-6, -1), 56), ((-6, -1), 58), ((-3, -1), 1), ((-3, -1), 33)]


@pytest.mark.parametrize("ridge,k", _JUST_ABOVE_0_2)
def test_nearly_rank_2_mechanisms_below_0_3_to_the_n_reach_the_best_maximum(ridge, k):
    Mm, rot = _rank2_plus_ridge(4, 60, seed=904, ridge=ridge)
    Mm, rot = Mm[k], rot[k]
    C, _ = R.correlation(Mm)
    assert 0.2**4 < np.linalg.det(C) < 0.3**4
    _optimize_matching_multistart(Mm, rot, R.cyclic_band(4), seed=k)


# Two maxima close together. A later run is pruned once its Newton step lands within 1e-3 of the
# best run's optimum (relative in Y Y^T, newton::near_best). Looser rules, tried in session 19,
# pruned the run that was heading for the better maximum here: a fixed radius of 1e-1 lost 1.2e-5
# to 1.0e-3 in log A.C. on the first four, and a radius scaled with the optimum's curvature
# (lam_min(-H) / |Y^{-1}|_F^2 within 1e-3..1e-1) 2.1e-5 to 1.5e-4 on the "curvature-" ones, where
# the better maximum lies 0.014-0.037 away (checked against builds with those rules). The
# "band-radius-" case: the cyclic band's radius of 0.3 (newton::BAND_PRUNE_RTOL) lost 2.3e-3 there
# before nearly singular mechanisms were given 1e-3 again (session 21, checked with the exclusion off).
# The "band-wide-" cases (session 29): bands at n = 4 and 5 on mechanisms that are not nearly
# singular, where a radius of 0.5 instead of 0.3 lost 3.6e-6 to 4.0e-4 (checked with that build);
# two of their better maxima lie only 0.32 and 0.40 from the best in the radius's metric.
def _data(name):
    return json.loads((pathlib.Path(__file__).parent / "data" / name).read_text())


def _case_arrays(case):
    """(Mm, rotor inertias, boolean pattern) of a case from tests/data."""
    return np.array(case["Mm"]), np.array(case["rotor_inertia"]), np.array(case["pattern"], dtype=bool)


_PRUNING_CASES = _data("pruning_cases.json")["cases"]


@pytest.mark.parametrize("key", sorted(_PRUNING_CASES))
def test_pruning_keeps_a_nearby_better_maximum(key):
    res = _optimize_matching_multistart(*_case_arrays(_PRUNING_CASES[key]), seed=0)
    assert res.converged


_BAND_MAXIMA = _data("band_maxima_cases.json")


@pytest.mark.parametrize("key", sorted(_BAND_MAXIMA["cases"]))
def test_the_cyclic_band_reaches_the_best_of_its_maxima(key):
    """The band has a local maximum for each place where its cycle is broken; the aligned starts now
    run from every rotation of the first matching's order (single::push_aligned). Session 19's
    solver, one start per matching, ended below scipy's multi-start on each of these by 6e-3 to 0.14."""
    res = _optimize_matching_multistart(*_case_arrays(_BAND_MAXIMA["cases"][key]), seed=0)
    assert res.converged


# Known limitation: two maxima of the n = 5 band 2.5e-4 apart in log A.C. (far apart in Y Y^T, so
# not a pruning matter); the rotated starts of the first matching all end at the poorer one, as
# the second matching's start does (1 of the 48 instances that session 19's solver missed;
# docs/solver.md). Strict: fails loudly once the solver finds the better maximum.
@pytest.mark.xfail(strict=True, reason="known: every rotated start of the band ends at the poorer maximum")
def test_known_missed_maximum_band_n5():
    _optimize_matching_multistart(*_case_arrays(_BAND_MAXIMA["known_miss"]), seed=0)


# Known limitation: the cyclic band's pruning radius (newton::BAND_PRUNE_RTOL, 0.3) stops a run that
# was heading for a better maximum, 3.3e-4 higher in log A.C. and 0.985 from the best in the
# radius's metric: its Newton step landed near the best on the way (1 of 2.4 x 10^6 mechanisms
# against the 1e-3 radius, session 29; docs/solver.md, "Pruning"). Strict: fails loudly once the
# solver finds the better maximum.
@pytest.mark.xfail(strict=True, reason="known: the band's radius prunes a run on its way to a better maximum")
def test_known_missed_maximum_band_radius_n6():
    case = _data("band_radius_miss.json")
    _optimize_matching_multistart(*_case_arrays(case), seed=0)


# Known limitation: two maxima 1.8e-4 apart in log A.C., on a random sparse n = 6 pattern (1 miss in
# about 1 300 sampled instances; docs/solver.md). The aligned start of the better maximum's matching
# starts in its basin, but a long damped Newton step carries the run over to the other one. Strict:
# fails loudly once the solver finds the better maximum.
@pytest.mark.xfail(strict=True, reason="known: a long Newton step leaves the better maximum's basin")
def test_known_missed_maximum_sparse_n6():
    Mm, rot, P = _case_arrays(_data("sparse_miss_n6.json"))
    res = gearcap.optimize(Mm, np.eye(6), rot, P)
    _, _, vals = R.multistart(Mm, rot, P, starts=30, seed=6, polish=False)
    C, s = R.correlation(Mm)
    assert np.max(vals) <= R.f_and_grad(R.Y_from_A(res.A, s, rot), C)[0] + 1e-11


@pytest.mark.parametrize("n", [2, 3, 4, 5, 6])
def test_diagonal_optimality_conditions(n):
    """ERRATA: for the diagonal pattern, x_i (M^-1)_ii = 1/2 with x_i = I_i g_ii^2 and M = M_m + diag(x)."""
    for seed in range(3):
        Mm, J, rot = instance(n, 100 + seed)
        res = gearcap.optimize(Mm, J, rot, "diagonal")
        g = np.diag(res.A)
        assert np.all(res.A[~np.eye(n, dtype=bool)] == 0) and np.all(g > 0)
        x = rot * g**2
        Minv = np.linalg.inv(Mm + np.diag(x))
        np.testing.assert_allclose(x * np.diag(Minv), 0.5, rtol=0, atol=1e-10)
        assert not res.attains_bound and res.unique


def _two_block_pattern(rng, n, k2, extra):
    """Two blocks of sizes n - k2 and k2, each a full triangle (plus random extra entries), rows and
    columns shuffled. k2 = 1: an entry alone in its row and column."""
    P = np.zeros((n, n), bool)
    for lo, hi in ((0, n - k2), (n - k2, n)):
        m = hi - lo
        P[lo:hi, lo:hi] = np.triu(np.ones((m, m), bool)) | (rng.random((m, m)) < extra)
    r = rng.permutation(n)  # row i of the result is row r[i] of P
    return P[r][:, rng.permutation(n)], np.flatnonzero(r < n - k2), np.flatnonzero(r >= n - k2)


SPLIT = [(n, k2, extra, seed) for n, k2 in ((3, 1), (4, 1), (4, 2), (5, 2), (6, 1), (6, 3))
         for extra in (0.0, 0.4) for seed in (0, 1)]


@pytest.mark.parametrize("n,k2,extra,seed", SPLIT, ids=[f"n{n}-{k}-x{e}-{s}" for n, k, e, s in SPLIT])
def test_two_block_patterns_reach_the_block_optimum(n, k2, extra, seed):
    """Two blocks, each containing a triangle: Y Y^T ranges over all SPD matrices of that block
    structure, so the optimum G = Y Y^T satisfies (G_b)^-1 / 2 = ((C + G)^-1)_bb on each block
    (stationarity in G), and it is the global one: scipy's multi-start finds nothing better."""
    rng = np.random.default_rng(4242 + 100 * n + 10 * k2 + seed)
    P, rows1, rows2 = _two_block_pattern(rng, n, k2, extra)
    Mm, J, rot = instance(n, 50 + seed)
    res = gearcap.optimize(Mm, J, rot, P)
    assert res.converged and res.status == 0
    A = np.asarray(res.A)
    assert np.all(A[~P] == 0)
    C, s = R.correlation(Mm)
    Y = R.Y_from_A(A, s, rot)
    G = Y @ Y.T
    Minv = np.linalg.inv(C + G)
    np.testing.assert_allclose(G[np.ix_(rows1, rows2)], 0, atol=1e-12)
    for rows in (rows1, rows2):
        np.testing.assert_allclose(2 * G[np.ix_(rows, rows)] @ Minv[np.ix_(rows, rows)], np.eye(len(rows)), atol=1e-9)
    A_ref, f_ref, vals = R.multistart(Mm, rot, P, starts=9, seed=seed)
    la = R.log_ac_A(Mm, J, rot, A)
    assert R.log_ac_A(Mm, J, rot, A_ref) <= la + 1e-11
    assert abs(R.log_ac_A(Mm, J, rot, A_ref) - la) < 1e-9
    # unique up to column signs exactly when both blocks are bare triangles
    k1 = n - k2
    assert bool(res.unique) == (P.sum() == k1 * (k1 + 1) // 2 + k2 * (k2 + 1) // 2)
    assert not res.attains_bound


def test_upper_plus_one_entry_is_a_family():
    n = 4
    P = R.named("upper", n)
    P[3, 0] = True
    Mm, J, rot = instance(n, 5)
    res = gearcap.optimize(Mm, J, rot, P)
    assert res.converged and res.attains_bound and not res.unique


def _band_patterns_3():
    """The six 3 x 3 patterns with two entries in each row and column (the complements of the
    permutation matrices): each is the cyclic band after reordering rows and columns."""
    import itertools

    return [~np.eye(3, dtype=bool)[list(p)] for p in itertools.permutations(range(3))]


@pytest.mark.parametrize("k", range(6))
def test_cyclic_band_3_attains_the_bound_exactly_when_flipped_mm_is_definite(k):
    """n = 3 cyclic band (any of its six forms): Y Y^T = C has a solution on the band iff M_m with
    one off-diagonal entry negated is positive definite (negating an entry of Y maps the band's
    Y Y^T onto those matrices; docs/solver.md). Where it has one, the closed form is the optimum:
    no Newton step, ratio 1 and M_r = M_m; elsewhere the optimum is strictly below the bound.
    Units as in SI robots (rotor inertias ~1e-5, link inertias from 1e-3 to 10)."""
    P = _band_patterns_3()[k]
    rng = np.random.default_rng(300 + k)
    count = 3000
    G = rng.normal(size=(count, 3, 3))
    Mm = G @ G.transpose(0, 2, 1) + 0.02 * np.eye(3)
    d = np.exp(rng.uniform(np.log(3e-2), np.log(3.0), size=(count, 3)))
    Mm = d[:, :, None] * Mm * d[:, None, :]
    Mm = 0.5 * (Mm + Mm.transpose(0, 2, 1))
    rot = np.exp(rng.uniform(np.log(1e-6), np.log(1e-4), size=(count, 3)))
    J = np.broadcast_to(np.eye(3), (count, 3, 3))
    flipped = Mm.copy()
    flipped[:, 1, 2] *= -1
    flipped[:, 2, 1] *= -1
    rel_det = np.linalg.det(flipped) / np.prod(np.diagonal(Mm, axis1=1, axis2=2), axis=1)
    # just outside the cone the optimum is within rounding of the bound (its gap is second order in
    # the distance), so attains_bound (1e-9) can be True there
    clear = np.abs(rel_det) > 1e-3
    res = gearcap.optimize(Mm, J, rot, P)
    assert np.all(res.converged)
    attains = np.asarray(res.attains_bound)
    inside = rel_det > 0
    assert 0.2 < inside.mean() < 0.9  # both cases are exercised
    np.testing.assert_array_equal(attains[clear], inside[clear])
    it = np.asarray(res.iterations)
    # the closed form is the optimum itself: no Newton step (rounding may ask for one)
    assert np.mean(it[inside & clear] == 0) > 0.99
    A = np.asarray(res.A)
    Mr = (A * rot[:, None, :]) @ A.transpose(0, 2, 1)
    s = np.sqrt(np.diagonal(Mm, axis1=1, axis2=2))
    rel = (Mr - Mm) / s[:, :, None] / s[:, None, :]
    assert np.max(np.abs(rel[inside & clear])) < 1e-9
    assert np.all(A[:, ~P] == 0)
    assert np.all(np.asarray(res.ratio)[~inside & clear] < 1 - 1e-9)
    assert np.all(np.asarray(res.unique)[inside & clear])


# ---- the paper's closed forms and Table 1 ---------------------------------------------------------


def eq50(Mm, rot):
    m1, m2, m3 = Mm[0, 0], Mm[0, 1], Mm[1, 1]
    rho = m1 * m3 - m2**2
    return np.diag([(rho * m1 / (rot[0] ** 2 * m3)) ** 0.25, (rho * m3 / (rot[1] ** 2 * m1)) ** 0.25])


def eq52(Mm, J, rot):
    m1, m2, m3 = Mm[0, 0], Mm[0, 1], Mm[1, 1]
    rho = m1 * m3 - m2**2
    return np.sqrt(np.linalg.det(J)) / (2 * np.sqrt(rot[0] * rot[1]) * (np.sqrt(rho) + np.sqrt(m1 * m3)))


def eq54(Mm, rot):
    m1, m2, m3 = Mm[0, 0], Mm[0, 1], Mm[1, 1]
    rho = m1 * m3 - m2**2
    return np.array([[np.sqrt(rho / (rot[0] * m3)), m2 / np.sqrt(rot[1] * m3)], [0.0, np.sqrt(m3 / rot[1])]])


def eq55(Mm, J, rot):
    m1, m2, m3 = Mm[0, 0], Mm[0, 1], Mm[1, 1]
    return 0.25 * np.sqrt(np.linalg.det(J) / (rot[0] * rot[1] * (m1 * m3 - m2**2)))


@pytest.mark.parametrize("seed", range(6))
def test_two_dof_closed_forms(seed):
    rng = np.random.default_rng(seed)
    Mm, J, rot = R.random_instance(rng, 2)
    if seed % 2:
        Mm[0, 1] = Mm[1, 0] = -Mm[0, 1]  # negative coupling too
    d = gearcap.optimize(Mm, J, rot, "diagonal")
    A_cf, ac_cf = individual_drive_2dof(Mm, J, rot)
    assert same_up_to_column_signs(d.A, eq50(Mm, rot), 1e-10)
    assert same_up_to_column_signs(d.A, A_cf, 1e-10)
    assert d.ac == pytest.approx(eq52(Mm, J, rot), rel=1e-10)
    assert d.ac == pytest.approx(ac_cf, rel=1e-10)
    u = gearcap.optimize(Mm, J, rot, "upper")
    A_cf, ac_cf = coupled_2dof(Mm, J, rot)
    assert same_up_to_column_signs(u.A, eq54(Mm, rot), 1e-10)
    assert same_up_to_column_signs(u.A, A_cf, 1e-10)
    assert u.ac == pytest.approx(eq55(Mm, J, rot), rel=1e-10)
    assert u.ratio == pytest.approx(1.0, abs=1e-12)


def test_table1():
    r1 = gearcap.optimize(MM, JTJ, ROT, "diagonal")
    r2 = gearcap.optimize(MM, JTJ, ROT, "upper")
    assert same_up_to_column_signs(r1.A, A_EX1, 1e-8 / 1e-2) and np.max(np.abs(np.abs(r1.A) - np.abs(A_EX1))) < 1e-6
    assert np.max(np.abs(r2.A - A_EX2)) < 1e-6  # already canonical
    assert abs(r1.ac - AC_EX1) <= 5.1e-8
    assert abs(r2.ac - AC_EX2) <= 5.1e-7
    assert r2.attains_bound and not r1.attains_bound
    assert r2.ac / r1.ac - 1 == pytest.approx(0.0021, abs=5e-5)  # ERRATA: 0.21 %
    # through a 0/1 array too, and the lower-triangular form attains the same bound
    r3 = gearcap.optimize(MM, JTJ, ROT, [[1, 0], [0, 1]])
    assert r3.ac == r1.ac
    r4 = gearcap.optimize(MM, JTJ, ROT, "lower")
    assert r4.ac == pytest.approx(ref.bound(MM, JTJ, ROT), rel=1e-12)


# ---- invariances ----------------------------------------------------------------------------------

INV = [(n, k) for n in (3, 5) for k in ("diagonal", "upper", "upper_zeros", "cyclic", "sparse", "full")]


@pytest.mark.parametrize("n,kind", INV, ids=[f"n{n}-{k}" for n, k in INV])
def test_invariances(n, kind):
    Mm, J, rot = instance(n, 11)
    P = pattern_of(kind, n, 11)
    base = gearcap.optimize(Mm, J, rot, P)
    rng = np.random.default_rng(n)
    # The objective depends on A only through M_r = A D A^T (|det A|^2 = det M_r / det D), so what an
    # invariance fixes is the optimal M_r; A itself is fixed up to column signs only where the factor of M_r
    # in the pattern is unique (diagonal, triangular). E.g. a cyclic band admits two bidiagonal-cyclic factors
    # of the same M_r, with the same A.C.
    tri = kind in ("diagonal", "upper", "lower")
    same_M = bool(base.unique) or bool(base.attains_bound)
    Mr0 = (base.A * rot) @ base.A.T

    def check(r, rot_r, Mr_expected, A_expected):
        assert_canonical(r.A)
        assert np.all(np.asarray(r.A)[~P_r] == 0)
        if same_M:
            Mr = (r.A * rot_r) @ r.A.T
            d = np.sqrt(np.diag(Mr_expected))
            np.testing.assert_allclose(Mr / d[:, None] / d[None, :], Mr_expected / d[:, None] / d[None, :],
                                       rtol=0, atol=1e-8)
        if tri:
            assert same_up_to_column_signs(r.A, A_expected, 1e-8)

    # column signs: the pattern-equivalent problem S M_m S (S = diag(+-1)) has optimum S A
    P_r = P
    S = rng.choice([-1.0, 1.0], n)
    r = gearcap.optimize(S[:, None] * Mm * S[None, :], J, rot, P)
    assert r.ac == pytest.approx(base.ac, rel=1e-11)
    check(r, rot, S[:, None] * Mr0 * S[None, :], S[:, None] * base.A)
    # and the A.C. of the optimum itself ignores column signs (independent evaluation)
    la = R.log_ac_A(Mm, J, rot, base.A * S[None, :])
    assert la == pytest.approx(base.log_ac, abs=1e-11)

    # permuting columns together with the rotor inertias (relabelling actuators)
    perm = rng.permutation(n)
    P_r = P[:, perm]
    r = gearcap.optimize(Mm, J, rot[perm], P_r)
    assert r.ac == pytest.approx(base.ac, rel=1e-11)
    check(r, rot[perm], Mr0, base.A[:, perm])
    P_r = P

    # positive diagonal congruence D M_m D: ratio unchanged, optimum D A
    D = np.exp(rng.uniform(-3, 3, n))
    r = gearcap.optimize(D[:, None] * Mm * D[None, :], J, rot, P)
    assert r.ratio == pytest.approx(base.ratio, rel=1e-11)
    assert r.log_ac == pytest.approx(base.log_ac - np.log(D).sum(), abs=1e-10)
    check(r, rot, D[:, None] * Mr0 * D[None, :], D[:, None] * base.A)

    # units: M_m and I both scaled by s: same A, ratio unchanged, A.C. / s^n
    s = 1e-4
    r = gearcap.optimize(Mm * s, J, rot * s, P)
    assert r.ratio == pytest.approx(base.ratio, rel=1e-11)
    assert r.log_ac == pytest.approx(base.log_ac - n * np.log(s), abs=1e-10)
    check(r, rot * s, Mr0 * s, base.A)

    # J^T W_x J and w_phi do not change the optimal design at all
    w = np.exp(rng.uniform(-1, 1, n))
    J2 = ref.random_spd(rng, n)
    r = gearcap.optimize(Mm, J2, rot, P, w_phi=w)
    assert r.ratio == pytest.approx(base.ratio, rel=1e-11)
    check(r, rot, Mr0, base.A)
    assert r.log_ac == pytest.approx(ref.log_ac(Mm, J2, rot, r.A, w), abs=1e-10)


@pytest.mark.parametrize("n,kind", INV, ids=[f"n{n}-{k}" for n, k in INV])
def test_each_lines_motor_scales_the_optimum_by_its_own_factor(n, kind):
    """Another motor on line r (rotor inertia I_r -> I'_r, W_phi,r -> W'_r) maps every design A to
    A diag(sqrt(I / I')), same pattern and same M_r, so the optimal A.C. changes by exactly
    prod_r sqrt((W'_r / I'_r) / (W_r / I_r)) and column r of the optimum by sqrt(I_r / I'_r): the best
    motor for each line is the largest W_phi / I (tau^2 / I), whatever the mechanism and pattern
    (README, "Choosing motors"). Expected values from eq. (14) in numpy, not from the solver."""
    Mm, J, rot = instance(n, 23)
    P = pattern_of(kind, n, 23)
    rng = np.random.default_rng(50 + n)
    base = gearcap.optimize(Mm, J, rot, P, thorough=True)
    rot2 = rot * np.exp(rng.uniform(-4, 4, n))
    w2 = np.exp(rng.uniform(-3, 3, n))
    mapped = base.A * np.sqrt(rot / rot2)[None, :]
    expected = ref.log_ac(Mm, J, rot2, mapped, w2)
    assert expected == pytest.approx(base.log_ac + 0.5 * np.sum(np.log(rot / rot2) + np.log(w2)), abs=1e-9)
    r = gearcap.optimize(Mm, J, rot2, P, w2, thorough=True)
    assert r.log_ac == pytest.approx(expected, abs=1e-9)
    assert r.ratio == pytest.approx(base.ratio, rel=1e-9)
    if kind in ("diagonal", "upper", "lower", "upper_zeros") or bool(base.unique):
        np.testing.assert_allclose(((r.A * rot2) @ r.A.T), (base.A * rot) @ base.A.T, rtol=1e-7,
                                   atol=1e-9 * np.abs(Mm).max())
    if kind in ("diagonal", "upper", "lower"):
        assert same_up_to_column_signs(r.A, mapped, 1e-8)


@pytest.mark.parametrize("objective", ["mean_log", "worst", "worst_ratio"])
def test_each_lines_motor_scales_the_posture_optimum_too(objective):
    """The same map is posture-independent, so one design for K postures moves the same way."""
    n, K = 3, 4
    rng = np.random.default_rng(7)
    Mm = np.stack([R.random_instance(rng, n)[0] for _ in range(K)])
    J = np.stack([ref.random_spd(rng, n) for _ in range(K)])
    rot = np.exp(rng.uniform(-3, 0, n))
    rot2 = rot * np.exp(rng.uniform(-3, 3, n))
    for P in ("diagonal", R.cyclic_band(n)):
        base = gearcap.optimize_over_postures(Mm, J, rot, P, objective=objective, thorough=True)
        r = gearcap.optimize_over_postures(Mm, J, rot2, P, objective=objective, thorough=True)
        mapped = base.A * np.sqrt(rot / rot2)[None, :]
        expected = np.array([ref.log_ac(Mm[k], J[k], rot2, mapped) for k in range(K)])
        np.testing.assert_allclose(r.log_ac, expected, rtol=0, atol=1e-8)
        np.testing.assert_allclose(r.log_ac, base.log_ac + 0.5 * np.log(rot / rot2).sum(), rtol=0, atol=1e-8)


# ---- batches --------------------------------------------------------------------------------------

FIELDS = ["A", "M_r", "ac", "log_ac", "bound", "ratio", "attains_bound", "unique", "converged", "iterations",
          "grad_norm", "status"]


def assert_result_equal(batch, index, single):
    for f in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(batch, f))[index], np.asarray(getattr(single, f)), err_msg=f)


def test_batch_patterns_against_one_mechanism():
    n = 4
    Mm, J, rot = instance(n, 21)
    pats = np.array([pattern_of(k, n, 21) for k in KINDS]).astype(float)
    res = gearcap.optimize(Mm, J, rot, pats)
    assert np.shape(res.ac) == (len(KINDS),) and res.A.shape == (len(KINDS), n, n)
    for k in range(len(KINDS)):
        assert_result_equal(res, k, gearcap.optimize(Mm, J, rot, pats[k]))


def test_batch_mechanisms_against_patterns():
    n, Pn, K = 3, 4, 5
    ins = [instance(n, 30 + p) for p in range(Pn)]
    Mm = np.array([i[0] for i in ins])[:, None]
    J = np.array([i[1] for i in ins])[:, None]
    rot = np.array([i[2] for i in ins])[:, None]
    pats = np.array([pattern_of(k, n, 3) for k in ["diagonal", "upper", "upper_zeros", "cyclic", "full"]])[None]
    assert pats.shape == (1, K, n, n)
    res = gearcap.optimize(Mm, J, rot, pats)
    assert np.shape(res.ac) == (Pn, K) and res.A.shape == (Pn, K, n, n) and res.M_r.shape == (Pn, K, n, n)
    for p in range(Pn):
        for k in range(K):
            assert_result_equal(res, (p, k), gearcap.optimize(Mm[p, 0], J[p, 0], rot[p, 0], pats[0, k]))


def test_named_pattern_broadcasts_over_mechanisms():
    ins = [instance(3, 40 + p) for p in range(6)]
    Mm, J, rot = (np.array([i[c] for i in ins]) for c in range(3))
    res = gearcap.optimize(Mm, J, rot, "cyclic")
    for p in range(6):
        assert_result_equal(res, p, gearcap.optimize(Mm[p], J[p], rot[p], R.cyclic_band(3)))


_THREAD_SCRIPT = textwrap.dedent(
    """
    import sys, numpy as np, gearcap
    sys.path.insert(0, {tests!r})
    import opt_reference as R
    rng = np.random.default_rng(5)
    out = {{}}
    for n in (2, 3, 6):
        ins = [R.random_instance(rng, n) for _ in range(400)]
        Mm, J, rot = (np.array([i[c] for i in ins]) for c in range(3))
        for kind, P in (("diagonal", R.named("diagonal", n)), ("cyclic", R.cyclic_band(n)), ("full", R.named("full", n)),
                        ("uz", R.upper_with_zeros(n) if n > 2 else R.named("upper", n))):
            r = gearcap.optimize(Mm, J, rot, P)
            for f in ("A", "M_r", "ac", "log_ac", "ratio", "iterations", "grad_norm", "status"):
                out[f"{{n}}-{{kind}}-{{f}}"] = np.asarray(getattr(r, f))
    np.savez(sys.argv[1], **out)
    """
)


def test_bit_identical_across_thread_counts(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(_THREAD_SCRIPT.format(tests=os.path.dirname(os.path.abspath(__file__))))
    outs = []
    for t in ("1", "2"):
        env = dict(os.environ, RAYON_NUM_THREADS=t)
        path = tmp_path / f"out{t}.npz"
        subprocess.run([sys.executable, str(script), str(path)], check=True, env=env, timeout=120)
        outs.append(np.load(path))
    assert sorted(outs[0].files) == sorted(outs[1].files)
    for k in outs[0].files:
        a, b = outs[0][k], outs[1][k]
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), k


# ---- bad input ------------------------------------------------------------------------------------


def _mixed_batch(n, m, seed):
    """m instances, patterns cycling through matchings (diagonal, a permutation) and general ones,
    so that the lane kernel (matchings, 8 at a time) and the general path share one batch."""
    Mm, J, rot = _batch(n, m, seed)
    perm = np.eye(n)[np.roll(np.arange(n), 1)]
    kinds = [np.eye(n), perm, pattern_of("upper", n), pattern_of("cyclic", n)]
    P = np.array([kinds[k % 4] if k % 7 else np.eye(n) for k in range(m)])
    return Mm, J, rot, P


@pytest.mark.parametrize("n", [2, 3, 5])
def test_mixed_lane_and_general_batch_equals_one_by_one(n):
    # 37 instances: lane groups of 8 that do not line up with the mix, a partial last group
    Mm, J, rot, P = _mixed_batch(n, 37, 80 + n)
    res = gearcap.optimize(Mm, J, rot, P)
    for k in range(37):
        assert_result_equal(res, k, gearcap.optimize(Mm[k], J[k], rot[k], P[k]))


def test_bad_matching_instances_fall_back_without_disturbing_their_group():
    n = 3
    Mm, J, rot, P = _mixed_batch(n, 24, 90)
    clean = gearcap.optimize(Mm, J, rot, P)
    Mm[8, 0, 0] = -1.0  # a diagonal-pattern instance: not positive definite
    rot[12, 1] = 0.0  # a diagonal-pattern instance, another lane group
    Mm[13] *= 1e250  # valid, but its products leave the lane kernel's plain range
    res = gearcap.optimize(Mm, J, rot, P, errors="nan")
    assert res.status[8] == 3 and res.status[12] == 3 and np.isnan(res.ac[8]) and np.isnan(res.ac[12])
    assert res.status[13] == 0 and res.converged[13]
    np.testing.assert_allclose(res.ratio[13], clean.ratio[13], rtol=1e-12)
    for k in set(range(24)) - {8, 12, 13}:
        assert_result_equal(res, k, gearcap.optimize(Mm[k], J[k], rot[k], P[k]))


def test_raise_names_the_lowest_bad_index_across_lane_groups():
    # the lane groups are solved after the general instances around them: the error must still be
    # the one of the lowest index
    n = 3
    Mm, J, rot, P = _mixed_batch(n, 24, 95)
    assert np.array_equal(P[6], pattern_of("upper", n)) and np.array_equal(P[4], np.eye(n))
    Mm[6, 1, 1] = np.nan  # general pattern, solved before the lane group of index 4
    Mm[4, 2, 2] = -5.0  # matching pattern, lane kernel first
    with pytest.raises(GearcapError, match=r"\[4\]"):
        gearcap.optimize(Mm, J, rot, P)


@pytest.mark.parametrize("n", [2, 3, 5])
def test_one_matching_for_the_batch_reads_the_right_items(n):
    # one matching pattern for the whole batch goes through the run kernel, which reads each
    # instance from the operands itself (stacked ones at its index, one-item ones at 0). The same
    # instances with the pattern stacked per instance take the per-instance dispatch: every field
    # must agree exactly, for bad instances and a fallback to the general path too.
    m = 37
    Mm, J, rot = _batch(n, m, 120 + n)
    w = np.random.default_rng(n).uniform(0.5, 2.0, size=(m, n))
    perm = np.eye(n)[np.roll(np.arange(n), 1)]
    Mm[8, 0, 0] = -1.0  # not positive definite
    rot[12, 1] = 0.0  # not positive
    Mm[13] *= 1e250  # valid, beyond the lane kernel's plain range: the general path
    for P in (np.eye(n), perm):
        for jtwj, w_phi in ((J, None), (J[5], w), (J, w[3])):
            res = gearcap.optimize(Mm, jtwj, rot, P, w_phi, errors="nan")
            ref = gearcap.optimize(Mm, jtwj, rot, np.broadcast_to(P, (m, n, n)), w_phi, errors="nan")
            for f in FIELDS:
                np.testing.assert_array_equal(np.asarray(getattr(res, f)), np.asarray(getattr(ref, f)), err_msg=f)
            assert res.status[8] == 3 and res.status[12] == 3 and np.isnan(res.ac[8])
            assert res.status[13] == 0 and res.converged[13] and np.all(np.isfinite(res.A[13]))
            ok = np.ones(m, bool)
            ok[[8, 12]] = False
            assert np.all(res.converged[ok]) and np.all(res.status[ok] == 0)
            # the matrices hold the pattern's entries only
            assert np.all((res.A[ok] != 0) == P.astype(bool))
    with pytest.raises(GearcapError, match=r"\[8\]"):
        gearcap.optimize(Mm, J, rot, np.eye(n))


@pytest.mark.parametrize("n,kind", [(3, "upper_zeros"), (4, "sparse"), (6, "cyclic"), (6, "full"), (8, "upper_zeros")])
def test_same_pattern_groups_equal_one_by_one(n, kind):
    # 21 instances of one general pattern are solved in lockstep, eight at a time (a partial last
    # group); one instance alone takes the scalar path. Every field must agree exactly, also for an
    # invalid instance inside the group and for mechanisms scaled by 1e-120 and 1e120.
    Mm, J, rot = _batch(n, 21, 300 + n)
    Mm[3] *= 1e-120
    Mm[11] *= 1e120
    rot[17] *= 1e30
    Mm[9, 0, 1] += 1.0  # not symmetric: an error inside the group
    P = pattern_of(kind, n, 3)
    res = gearcap.optimize(Mm, J, rot, P, errors="nan")
    assert res.status[9] == 3 and np.isnan(res.ac[9])  # STATUS[3]: invalid mechanism
    assert np.all(res.converged[np.arange(21) != 9])
    for k in set(range(21)) - {9}:
        assert_result_equal(res, k, gearcap.optimize(Mm[k], J[k], rot[k], P))
    with pytest.raises(GearcapError, match=r"\[9\]"):
        gearcap.optimize(Mm, J, rot, P)


def _random_pattern_case(seed, n, density, cond, spread):
    """A random structurally nonsingular pattern with a strongly correlated, badly scaled M_m (the
    instances of `test_multistart_never_beats_gearcap_on_random_patterns`)."""
    rng = np.random.default_rng(seed)
    G = rng.normal(size=(n, n))
    Mm = G @ G.T + 10**cond * np.eye(n)
    Mm = _congruence(Mm, np.exp(rng.uniform(-spread, spread, n)))
    J = ref.random_spd(rng, n)
    rot = np.exp(rng.uniform(-5, 1, n))
    return Mm, J, rot, R.random_sparse(rng, n, density=density)


# Found by sampling the distribution of the test above: a dense n = 6 pattern where every start of
# the first eight matchings in depth-first order (all through entry (0, 0)) reached a maximum at 78 %
# of the bound, while random starts found 98 %. The matchings are now chosen to cover the pattern's
# entries; this pins the fix (the reference must not beat gearcap, and gearcap must reach 98 %).
def test_dense_n6_pattern_reaches_the_better_maximum():
    Mm, J, rot, P = _random_pattern_case(2901242, 6, 0.46875, 0.0, 0.0)
    res = gearcap.optimize(Mm, J, rot, P)
    assert res.converged and res.ratio > 0.98
    _, _, vals = R.multistart(Mm, rot, P, starts=6, seed=2901242, polish=False)
    C, s = R.correlation(Mm)
    assert np.max(vals) <= R.f_and_grad(R.Y_from_A(res.A, s, rot), C)[0] + 1e-11


# Two more dense n = 6 instances of that sampling that used to end at max_iter: the best run shortened
# its line search below the rounding of F, then accepted the same vanishing step again and again (and
# in the first, that run beat seven converged ones by 5e-13 in F). The search now ends there and the
# floor tests decide; a converged run wins a tie. Case one attains the bound, checked independently.
def test_dense_n6_pattern_at_the_bound_converges():
    Mm, J, rot, P = _random_pattern_case(124720410, 6, 0.621391551387366, -2.209280064060054, 2.6988479582774465)
    res = gearcap.optimize(Mm, J, rot, P, errors="nan")
    assert res.converged and res.status == 0 and res.iterations < 100
    lb = ref.log_bound(Mm, J, rot)
    assert abs(ref.log_ac(Mm, J, rot, np.asarray(res.A)) - lb) < 1e-9
    assert res.attains_bound


def test_dense_n6_pattern_with_a_stalling_search_converges():
    seed = 1563020659
    Mm, J, rot, P = _random_pattern_case(seed, 6, 0.5608726730326268, -1.8555849997197678, 0.11313507367183306)
    res = gearcap.optimize(Mm, J, rot, P, errors="nan")
    assert res.converged and res.iterations < 100
    _, _, vals = R.multistart(Mm, rot, P, starts=6, seed=seed, polish=False)
    C, s = R.correlation(Mm)
    assert np.max(vals) <= R.f_and_grad(R.Y_from_A(res.A, s, rot), C)[0] + 1e-11


# Formerly a known limitation (same sampling): Newton ran into max_iter on this dense n = 6 pattern (a
# nearly singular maximum, approached along a flat curved valley, where Newton converges only
# linearly). Since the starts are factors of C aligned with the pattern's matchings, the best run
# starts in that maximum's quadratic basin. Checked against an independent multistart.
def test_dense_n6_pattern_that_ran_into_max_iter_converges():
    seed = 1048067344
    Mm, J, rot, P = _random_pattern_case(seed, 6, 0.636795610859104, -1.3118582949067692, 1.0666793204706742)
    res = gearcap.optimize(Mm, J, rot, P, errors="nan")
    assert res.converged and res.status == 0 and res.iterations < 100
    _, _, vals = R.multistart(Mm, rot, P, starts=6, seed=seed, polish=False)
    C, s = R.correlation(Mm)
    assert np.max(vals) <= R.f_and_grad(R.Y_from_A(res.A, s, rot), C)[0] + 1e-11


def test_dense_n6_pattern_converges():
    Mm, J, rot, P = _random_pattern_case(354630426, 6, 0.6184788357658765, -2.0804303766920818, 2.481646619111144)
    res = gearcap.optimize(Mm, J, rot, P, errors="nan")
    assert res.converged
    _, _, vals = R.multistart(Mm, rot, P, starts=6, seed=354630426, polish=False)
    C, s = R.correlation(Mm)
    assert np.max(vals) <= R.f_and_grad(R.Y_from_A(res.A, s, rot), C)[0] + 1e-11


def _batch(n=3, m=6, seed=50):
    ins = [instance(n, seed + p) for p in range(m)]
    return tuple(np.array([i[c] for i in ins]) for c in range(3))


SINGULAR = np.array([[1, 0, 0], [1, 0, 0], [0, 1, 1]], float)


def test_raise_names_the_bad_index_nan_mechanism():
    Mm, J, rot = _batch()
    Mm[3, 1, 1] = np.nan
    with pytest.raises(GearcapError, match=r"\[3\]"):
        gearcap.optimize(Mm, J, rot, "upper")


def test_raise_names_the_bad_index_singular_pattern():
    Mm, J, rot = _batch()
    P = np.array([np.eye(3)] * 6)
    P[4] = SINGULAR
    with pytest.raises(GearcapError, match=r"\[4\].*singular|singular.*\[4\]"):
        gearcap.optimize(Mm, J, rot, P)
    with pytest.raises(GearcapError, match="singular"):
        gearcap.optimize(Mm[0], J[0], rot[0], SINGULAR)


@pytest.mark.parametrize("bad", [0.5, 2.0, -1.0, np.nan])
def test_raise_non_01_pattern(bad):
    Mm, J, rot = _batch()
    P = np.array([np.eye(3)] * 6)
    P[2, 0, 1] = bad
    with pytest.raises(GearcapError, match=r"\[2\]"):
        gearcap.optimize(Mm, J, rot, P)


def test_raise_bad_mechanisms():
    Mm, J, rot = _batch()
    for mutate, idx in ((lambda m, j, r: r.__setitem__((1, 0), -1.0), 1),
                        (lambda m, j, r: m.__setitem__((5,), -np.eye(3)), 5),
                        (lambda m, j, r: j.__setitem__((2, 0, 0), np.inf), 2)):
        m, j, r = Mm.copy(), J.copy(), rot.copy()
        mutate(m, j, r)
        with pytest.raises(GearcapError, match=rf"\[{idx}\]"):
            gearcap.optimize(m, j, r, "upper")


@pytest.mark.parametrize("pattern", ["bogus", "Upper", "", "triangular"])
def test_raise_bad_names(pattern):
    Mm, J, rot = _batch()
    with pytest.raises(GearcapError):
        gearcap.optimize(Mm, J, rot, pattern)


@pytest.mark.parametrize(
    "kw",
    [dict(tol=0.0), dict(tol=-1e-3), dict(tol=1.0), dict(tol=np.nan), dict(tol="x"), dict(max_iter=-1),
     dict(max_iter=1.5), dict(max_iter=True), dict(max_iter="10"), dict(errors="ignore"), dict(errors=None)],
    ids=lambda kw: repr(kw),
)
def test_raise_bad_options(kw):
    Mm, J, rot = _batch()
    with pytest.raises(GearcapError):
        gearcap.optimize(Mm, J, rot, "upper", **kw)


def test_bad_option_messages_name_the_argument_and_range():
    Mm, J, rot = _batch()
    with pytest.raises(GearcapError, match=r"max_iter: expected an integer in \[0, 2\*\*32\); got 4294967296"):
        gearcap.optimize(Mm, J, rot, "upper", max_iter=2**32)


@pytest.mark.parametrize("pattern", ["upper", "diagonal", np.zeros((0, 0), dtype=bool)], ids=repr)
def test_empty_matrices_name_mm(pattern):
    # a pattern name is resolved with Mm's n: an empty Mm is reported as Mm's fault, as the kernels do
    z = np.zeros((0, 0))
    with pytest.raises(GearcapError, match=r"^Mm: expected n >= 1; got n = 0$"):
        gearcap.optimize(z, z, np.zeros(0), pattern)
    with pytest.raises(GearcapError, match=r"^Mm: expected n >= 1; got n = 0$"):
        gearcap.optimize_over_postures(z[None], z[None], np.zeros(0), pattern)


def test_raise_bad_shapes():
    Mm, J, rot = _batch()
    with pytest.raises(GearcapError):
        gearcap.optimize(Mm, J, rot, np.eye(4))
    with pytest.raises(GearcapError):
        gearcap.optimize(Mm, J, rot[:, :2], "upper")


NAN_FIELDS = ["ac", "log_ac", "ratio", "grad_norm"]


def _check_nan_run(res, clean, bad_index, status):
    st_ = np.asarray(res.status)
    assert st_[bad_index] == status and status in gearcap.STATUS
    for f in NAN_FIELDS:
        assert np.isnan(np.asarray(getattr(res, f))[bad_index]), f
    assert np.all(np.isnan(res.A[bad_index])) and np.all(np.isnan(res.M_r[bad_index]))
    assert not np.asarray(res.converged)[bad_index] and not np.asarray(res.attains_bound)[bad_index]
    good = np.ones(st_.shape, bool)
    good[bad_index] = False
    for f in FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(res, f))[good], np.asarray(getattr(clean, f))[good], err_msg=f)
    assert np.all(np.asarray(res.status)[good] == 0)


def test_errors_nan_mechanism():
    Mm, J, rot = _batch()
    clean = gearcap.optimize(Mm, J, rot, "cyclic")
    Mm[3, 0, 2] = Mm[3, 2, 0] = np.nan
    res = gearcap.optimize(Mm, J, rot, "cyclic", errors="nan")
    _check_nan_run(res, clean, 3, 3)


def test_errors_nan_patterns():
    Mm, J, rot = _batch()
    P = np.array([R.cyclic_band(3)] * 6, float)
    clean = gearcap.optimize(Mm, J, rot, P)
    P1 = P.copy()
    P1[4] = SINGULAR
    _check_nan_run(gearcap.optimize(Mm, J, rot, P1, errors="nan"), clean, 4, 5)
    P2 = P.copy()
    P2[1, 0, 0] = 0.5
    _check_nan_run(gearcap.optimize(Mm, J, rot, P2, errors="nan"), clean, 1, 4)


def test_errors_nan_nonconverged_is_flagged_consistently():
    Mm, J, rot = _batch(n=5, m=8)
    res = gearcap.optimize(Mm, J, rot, R.upper_with_zeros(5), max_iter=1, errors="nan")
    conv = np.asarray(res.converged)
    st_ = np.asarray(res.status)
    assert np.all(st_[conv] == 0) and np.all(np.isin(st_[~conv], [1, 2]))
    assert np.all(np.isnan(np.asarray(res.ac)[~conv])) and np.all(np.isfinite(np.asarray(res.ac)[conv]))


def test_raise_mode_flags_nonconverged_with_a_warning():
    Mm, J, rot = _batch(n=5, m=8)
    P = R.upper_with_zeros(5)
    full = gearcap.optimize(Mm, J, rot, P)
    with pytest.warns(RuntimeWarning, match="did not converge"):
        res = gearcap.optimize(Mm, J, rot, P, max_iter=1)
    conv = np.asarray(res.converged)
    assert not conv.all()
    assert np.all(np.asarray(res.status)[~conv] == 1)
    # the best point found: finite, on the pattern, never better than the converged optimum
    assert np.all(np.isfinite(res.A)) and np.all(res.A[:, ~P] == 0)
    assert np.all(np.asarray(res.log_ac) <= np.asarray(full.log_ac) + 1e-12)
    for k in range(8):
        assert res.log_ac[k] == pytest.approx(R.log_ac_A(Mm[k], J[k], rot[k], res.A[k]), abs=1e-10)


# ---- scale robustness -----------------------------------------------------------------------------

PATS = ["diagonal", "upper", "upper_zeros", "cyclic", "full", "lower"]


def _corr(rng, n):
    G = rng.normal(size=(n, n))
    M = G @ G.T + 0.05 * n * np.eye(n)
    d = 1 / np.sqrt(np.diag(M))
    return d[:, None] * M * d[None, :]


def _check_sane(res, Mm, J, rot, P):
    assert res.converged and res.status == 0
    for f in ("A", "M_r", "log_ac", "ratio", "grad_norm"):
        assert np.all(np.isfinite(np.asarray(getattr(res, f)))), f
    # ac and bound themselves may legitimately over/underflow (their logs are finite): they must then be
    # the correctly rounded exp of the log
    lb = ref.log_bound(Mm, J, rot)
    for v, lv in ((res.ac, res.log_ac), (res.bound, lb)):
        with np.errstate(over="ignore", under="ignore"):  # the over/underflow is the case checked
            e = np.exp(lv)
        if abs(lv) < 700:
            assert v == pytest.approx(e, rel=1e-9)
        else:
            # lb is this test's own log of the bound: its last-bit rounding (about |lv| eps) is
            # amplified by exp, so the two agree to a few |lv| ulps, not exactly
            assert v == pytest.approx(e, rel=8 * abs(lv) * np.finfo(float).eps, abs=0)
    assert res.ratio == pytest.approx(np.exp(res.log_ac - lb), rel=1e-9)
    assert 0 < res.ratio <= 1 + 1e-12
    assert res.log_ac == pytest.approx(R.log_ac_A(Mm, J, rot, res.A), abs=1e-9)
    assert np.all(np.asarray(res.A)[~P] == 0)


@HYP
@given(n=st.integers(2, 6), kind=st.sampled_from(PATS), seed=st.integers(0, 2**31 - 1))
def test_si_like_robots(n, kind, seed):
    """SI units: rotor inertias ~1e-6..1e-4 kg m^2, optimal gear ratios 1..200, link inertias from base to wrist."""
    rng = np.random.default_rng(seed)
    rot = 10 ** rng.uniform(-6, -4, n)
    g = 10 ** rng.uniform(0, np.log10(200), n)
    diag = np.sort(rot * g**2)[::-1]  # base joints heaviest
    C = _corr(rng, n)
    Mm = np.sqrt(diag)[:, None] * C * np.sqrt(diag)[None, :]
    J = ref.random_spd(rng, n, scale=10 ** rng.uniform(-2, 1))
    P = pattern_of(kind, n)
    res = gearcap.optimize(Mm, J, rot, P)
    _check_sane(res, Mm, J, rot, P)
    if R.contains_triangle(P):
        assert res.attains_bound


@HYP
@given(n=st.integers(2, 6), kind=st.sampled_from(PATS), seed=st.integers(0, 2**31 - 1),
       lo=st.floats(-150, 150), span=st.floats(0, 150), rot_exp=st.floats(-150, 150))
def test_extreme_diagonal_scalings(n, kind, seed, lo, span, rot_exp):
    """M_m -> D M_m D with D from 1e-150..1e150 (and absurd rotor inertias): ratio unchanged, all finite."""
    rng = np.random.default_rng(seed)
    C = _corr(rng, n)
    rot0 = np.exp(rng.uniform(-2, 2, n))
    J = ref.random_spd(rng, n)
    P = pattern_of(kind, n)
    base = gearcap.optimize(C, J, rot0, P)
    e = np.clip(lo + span * rng.uniform(-1, 1, n), -150, 150)
    Mm = _congruence(C, 10.0**e)
    rot = rot0 * 10.0**rot_exp
    res = gearcap.optimize(Mm, J, rot, P)
    _check_sane(res, Mm, J, rot, P)
    assert res.ratio == pytest.approx(base.ratio, rel=1e-11)
    if R.contains_triangle(P):
        assert res.attains_bound


def test_ill_conditioned_two_dof_upper_matches_eq54():
    Mm = np.array([[1.0, 0.999995], [0.999995, 1.0]])
    rot = np.ones(2)
    res = gearcap.optimize(Mm, np.eye(2), rot, "upper", errors="nan")
    assert res.converged and res.status == 0
    assert same_up_to_column_signs(res.A, eq54(Mm, rot), 1e-6)
    assert res.ac == pytest.approx(eq55(Mm, np.eye(2), rot), rel=1e-8)


@pytest.mark.parametrize("n", [2, 4, 6])
def test_ill_conditioned_correlations_converge(n):
    rng = np.random.default_rng(n)
    for kind in ("upper", "diagonal", "cyclic", "full"):
        for _ in range(10):
            Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
            Mm = (Q * np.logspace(0, -6, n)) @ Q.T
            Mm = np.triu(Mm) + np.triu(Mm, 1).T
            res = gearcap.optimize(Mm, np.eye(n), np.ones(n), kind, errors="nan")
            assert res.converged and np.isfinite(res.log_ac), (kind, res.status)
            if kind in ("upper", "full"):
                assert res.ratio == pytest.approx(1.0, abs=1e-8)


def test_extreme_scaling_with_rounding_asymmetry():
    """D M_m D computed the plain numpy way is symmetric only to an ulp; at tiny scales it must still pass the
    symmetry check (relative to sqrt(m_ii) sqrt(m_jj), which must not underflow)."""
    C = np.array([[1.0, 0.3, 0.2], [0.3, 1.0, 0.1], [0.2, 0.1, 1.0]])
    D = np.array([1e-100, 1e-95, 1e-110])
    Mm = _congruence(C, D)
    Mm[1, 0] *= 1 + 2.0**-52  # one ulp apart, as D[:, None] * C * D[None, :] can produce
    res = gearcap.optimize(Mm, np.eye(3), np.ones(3), "upper")
    assert res.converged and res.ratio == pytest.approx(1.0, abs=1e-12)


@HYP
@given(n=st.integers(2, 6), kind=st.sampled_from(PATS), seed=st.integers(0, 2**31 - 1))
def test_paper_units(n, kind, seed):
    """kg cm^2 as in the paper: link inertias 10..1000, rotor inertias 0.01..1."""
    rng = np.random.default_rng(seed)
    C = _corr(rng, n)
    d = 10 ** rng.uniform(1, 3, n)
    Mm = np.sqrt(d)[:, None] * C * np.sqrt(d)[None, :]
    rot = 10 ** rng.uniform(-2, 0, n)
    J = ref.random_spd(rng, n, scale=300.0)
    P = pattern_of(kind, n)
    res = gearcap.optimize(Mm, J, rot, P)
    _check_sane(res, Mm, J, rot, P)



# ---- result buffers are reused between calls (rust/src/pool.rs) ------------------------------------


def test_reused_result_buffers_never_carry_an_earlier_result():
    import gc

    rng = np.random.default_rng(77)
    n, N = 2, 40_000  # every numeric column >= 256 KiB: all of them go through the pool
    batches = []
    for _ in range(2):
        G = rng.normal(size=(N, n, n))
        Mm = G @ G.transpose(0, 2, 1) + 0.5 * np.eye(n)
        H = rng.normal(size=(N, n, n))
        J = H @ H.transpose(0, 2, 1) + 0.5 * np.eye(n)
        batches.append((Mm, J, np.exp(rng.uniform(-3, 0, size=(N, n)))))
    names = ("A", "M_r", "ac", "log_ac", "bound", "ratio", "grad_norm", "iterations", "status")
    first = gearcap.optimize(*batches[0], "diagonal")
    keep = {k: np.array(getattr(first, k), copy=True) for k in names}
    view = first.A  # a view outlives its result object
    second = gearcap.optimize(*batches[1], "upper")
    want = {k: np.array(getattr(second, k), copy=True) for k in names}
    # the user scribbles over the second result, then frees it: its buffers go back to the pool
    for k in names:
        getattr(second, k)[...] = -7
    del second, first
    gc.collect()
    # the next calls reuse those buffers: they must give exactly the fresh results
    Mm, J, rot = batches[1]
    Mm_bad = Mm.copy()
    Mm_bad[5] = np.nan  # and an invalid instance among them (NaN results, a status)
    third = gearcap.optimize(Mm_bad, J, rot, "upper", errors="nan")
    again = gearcap.optimize(*batches[1], "upper")
    for k in names:
        np.testing.assert_array_equal(getattr(again, k), want[k], err_msg=k)
        got = np.asarray(getattr(third, k))
        np.testing.assert_array_equal(np.delete(got, 5, axis=0), np.delete(want[k], 5, axis=0), err_msg=k)
    assert third.status[5] == 3 and np.isnan(third.A[5]).all()
    np.testing.assert_array_equal(view, keep["A"])


def test_reused_result_buffers_are_rewritten_on_every_path():
    """Result columns come from the pool unfilled and nothing clears them: every
    slot is written on every path (matching lanes, lockstep lanes, one by one; valid, invalid,
    not converged), so a scribbled-over earlier result never shows through."""
    import gc

    rng = np.random.default_rng(79)
    n, N = 3, 34_000  # every numeric column >= 256 KiB
    G = rng.normal(size=(N, n, n))
    Mm = G @ G.transpose(0, 2, 1) + 0.3 * np.eye(n)
    J = Mm + np.eye(n)
    rot = np.exp(rng.uniform(-3, 0, size=(N, n)))
    Mm[7] = np.nan
    rot[11, 0] = -1.0
    cyclic = np.eye(n, dtype=bool) | np.roll(np.eye(n, dtype=bool), 1, axis=1)
    names = ("A", "M_r", "ac", "log_ac", "bound", "ratio", "grad_norm", "iterations", "status",
             "converged", "attains_bound", "unique")
    # max_iter where some instances stop there (status 1), others converge
    for pattern, max_iter in (("diagonal", 3), (cyclic, 5), ("upper", 100)):
        kw = dict(errors="nan", max_iter=max_iter)
        first = gearcap.optimize(Mm, J, rot, pattern, **kw)
        want = {k: np.array(getattr(first, k), copy=True) for k in names}
        assert (want["status"] == 0).sum() > N // 3
        assert (want["status"] == 1).any() or max_iter == 100
        assert want["status"][7] == 3 and want["status"][11] == 3
        for k in names:
            getattr(first, k)[...] = True if want[k].dtype == bool and k != "converged" else -7
        del first
        gc.collect()
        again = gearcap.optimize(Mm, J, rot, pattern, **kw)
        for k in names:
            np.testing.assert_array_equal(getattr(again, k), want[k], err_msg=f"{k}, pattern {pattern}")


def test_reused_result_buffers_under_concurrent_calls():
    """Threads solving and freeing batches at once (the GIL is released while Rust works): every
    result equals its one-thread computation."""
    import threading

    rng = np.random.default_rng(78)
    n, N = 2, 40_000
    batches, want = [], []
    for _ in range(4):
        G = rng.normal(size=(N, n, n))
        Mm = G @ G.transpose(0, 2, 1) + 0.5 * np.eye(n)
        b = (Mm, Mm + np.eye(n), np.exp(rng.uniform(-3, 0, size=(N, n))))
        batches.append(b)
        want.append(np.array(gearcap.optimize(*b, "diagonal").A, copy=True))
    errors = []

    def work(t):
        try:
            for _ in range(6):
                r = gearcap.optimize(*batches[t], "diagonal")
                if not np.array_equal(r.A, want[t]):
                    errors.append(t)
                del r
        except Exception as e:  # pragma: no cover - reported below
            errors.append(repr(e))

    threads = [threading.Thread(target=work, args=(t,)) for t in range(4)]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert errors == []
