"""Gear ratios within limits (`gearcap.bounded_design`, `[gearing] ratio_max` / `ratio_min`).

Expected values come from independent computations: the 1-DOF principle (eqs. 5-7) where M_m is
diagonal (the diagonal pattern then separates joint by joint), scipy's L-BFGS-B from many random
starts on the same box problem with eq. (14) in numpy (`posture_reference.log_ac_np`), and central
finite differences of that numpy A.C. for the optimality conditions; never gearcap's own output.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from box_reference import scipy_box as _scipy_box
from cli_helpers import enumerate_json, enumerate_text
from box_reference import score as _score
from posture_reference import random_mechanism

import gearcap
from gearcap import GearcapError
from gearcap.bounded import bounded_design, bounded_designs, limits_spec, parse_limits, planned_runs
from gearcap.cli import main
from gearcap.config import parse_config

MM = np.array([[958.0, 29.4], [29.4, 107.0]])
J58 = np.array([[0.0, 16.38], [22.86, 6.91]])
JJ = J58.T @ J58
ROT = np.array([0.088, 0.1])


def _mechanism(rng, n, K=None):
    return random_mechanism(rng, n, K, rot_decades=(-4.0, -2.0))


# ---- closed forms ---------------------------------------------------------------------------------


def test_uncorrelated_joints_follow_the_1dof_principle_clipped():
    """Diagonal M_m, diagonal pattern: A.C. is a product of 1-DOF terms g / (I_L + I g^2) (eqs. 5-7),
    each increasing up to g* = sqrt(I_L / I) and decreasing after it: the optimum is g* clipped."""
    IL = np.array([4.0, 1.0, 0.25, 2.0])
    Mm, J, I = np.diag(IL), np.eye(4), np.array([1e-4, 1e-4, 1e-4, 4e-4])
    g_star = np.sqrt(IL / I)
    np.testing.assert_allclose(np.diag(gearcap.optimize(Mm, J, I, "diagonal").A), g_star, rtol=1e-12)
    hi = np.array([120.0, 150.0, 40.0, 1e3])
    lo = np.array([0.0, 110.0, 0.0, 80.0])
    res = bounded_design(Mm, J, I, np.diag(g_star), ratio_max=hi, ratio_min=lo)
    expect = np.clip(g_star, lo, hi)
    np.testing.assert_allclose(np.diag(res.A), expect, rtol=1e-9)
    np.testing.assert_array_equal(res.at_upper.diagonal(), [True, False, True, False])
    np.testing.assert_array_equal(res.at_lower.diagonal(), [False, True, False, True])
    term = lambda g: np.log(g) - np.log(IL + I * g ** 2)  # noqa: E731
    assert res.log_score - res.log_score_continuous == pytest.approx(np.sum(term(expect) - term(g_star)), abs=1e-12)
    assert res.loss == pytest.approx(-np.expm1(np.sum(term(expect) - term(g_star))), rel=1e-9)
    assert res.converged


def test_a_design_inside_the_limits_is_returned_as_it_is():
    A = gearcap.optimize(MM, JJ, ROT, "upper", thorough=True).A
    res = bounded_design(MM, JJ, ROT, A, ratio_max=200, ratio_min=1)
    np.testing.assert_array_equal(res.A, A)
    assert res.loss == 0 and res.runs == 0 and not res.at_upper.any()


def test_the_paper_arm_with_a_capped_reducer_against_scipy():
    A = gearcap.optimize(MM, JJ, ROT, "upper", thorough=True).A  # a11 = 103.9
    for hi in (100.0, 80.0, 50.0, {"diagonal": 200.0, "off_diagonal": 5.0}):
        res = bounded_design(MM, JJ, ROT, A, ratio_max=hi)
        ref = _scipy_box(MM, JJ, ROT, A, np.zeros((2, 2)), parse_limits(hi, 2, "hi", np.inf))
        assert res.log_score == pytest.approx(ref, abs=1e-9)
        assert res.log_score >= ref - 1e-10
        assert res.log_score == pytest.approx(_score(MM, JJ, ROT, res.A), abs=1e-12)
        assert np.all(np.abs(res.A) <= parse_limits(hi, 2, "hi", np.inf) * (1 + 1e-12))


# ---- against scipy on random instances -----------------------------------------------------------

CASES = [(n, p, seed) for n in (2, 3, 4) for p in ("diagonal", "upper", "cyclic") for seed in range(3)]


@pytest.mark.parametrize("n,pattern,seed", CASES, ids=[f"n{n}-{p}-{s}" for n, p, s in CASES])
def test_random_limits_against_scipy_multistart(n, pattern, seed):
    rng = np.random.default_rng(100 * n + seed)
    Mm, J, rot = _mechanism(rng, n)
    A = gearcap.optimize(Mm, J, rot, pattern, thorough=True).A
    mag = np.abs(A)
    # limits that cut into the optimum: caps below some entries, floors above others
    hi = np.where(rng.random((n, n)) < 0.5, mag * rng.uniform(0.3, 0.9, (n, n)), np.inf)
    lo = np.where((rng.random((n, n)) < 0.3) & ~np.isfinite(hi), mag * rng.uniform(1.1, 2.0, (n, n)), 0.0)
    res = bounded_design(Mm, J, rot, A, ratio_max=hi, ratio_min=lo)
    ref = _scipy_box(Mm, J, rot, A, lo, hi)
    assert res.converged
    assert res.log_score >= ref - 1e-9, (res.log_score, ref)
    assert res.log_score == pytest.approx(ref, abs=1e-7)
    free = A != 0
    m = np.abs(res.A)[free]
    assert np.all(m <= hi[free] * (1 + 1e-12)) and np.all(m >= lo[free] * (1 - 1e-12))
    assert np.all(res.A[~free] == 0)
    assert res.log_score <= res.log_score_continuous + 1e-12


@pytest.mark.parametrize("seed", range(4))
def test_kkt_conditions_by_finite_differences(seed):
    """At the result, d log A.C. / d|a| is ~0 on entries strictly inside their limits, >= 0 at an upper
    limit and <= 0 at a lower one (numpy A.C., central differences in log |a|)."""
    rng = np.random.default_rng(seed)
    n = 3
    Mm, J, rot = _mechanism(rng, n)
    A = gearcap.optimize(Mm, J, rot, "upper", thorough=True).A
    hi = np.where(rng.random((n, n)) < 0.5, 0.6 * np.abs(A), np.inf)
    res = bounded_design(Mm, J, rot, A, ratio_max=hi)
    h = 1e-6
    for i, j in zip(*np.nonzero(A)):
        up, dn = res.A.copy(), res.A.copy()
        up[i, j] *= np.exp(h)
        dn[i, j] *= np.exp(-h)
        d = (_score(Mm, J, rot, up) - _score(Mm, J, rot, dn)) / (2 * h)
        if res.at_upper[i, j]:
            assert d >= -1e-6
        else:
            assert abs(d) <= 1e-6, (i, j, d)


def test_several_postures_maximize_the_weighted_mean_against_scipy():
    rng = np.random.default_rng(3)
    n, K = 3, 4
    Mm, J, rot = _mechanism(rng, n, K)
    w = np.array([1.0, 2.0, 1.0, 0.5])
    A = gearcap.optimize_over_postures(Mm, J, rot, "upper", weights=w, thorough=True).A
    hi = np.where(np.array([[1, 0, 1], [0, 1, 0], [0, 0, 0]]) == 1, np.abs(A) * np.array([[0.5, 1, 0.8], [1, 0.7, 1], [1, 1, 1]]), np.inf)
    res = bounded_design(Mm, J, rot, A, ratio_max=hi, weights=w)
    ref = _scipy_box(Mm, J, rot, A, np.zeros((n, n)), hi, weights=w)
    assert res.log_score == pytest.approx(ref, abs=1e-8) and res.log_score >= ref - 1e-9
    assert np.shape(res.log_ac) == (K,)
    assert res.log_score == pytest.approx(float(np.dot(w / w.sum(), res.log_ac)), abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(scale=st.floats(-8, 6), rot_exp=st.floats(-8, 0), cut=st.floats(0.2, 0.95), seed=st.integers(0, 10**6))
def test_scale_robustness(scale, rot_exp, cut, seed):
    """SI-sized and kg cm^2-sized inputs: finite results, limits respected, never above the continuous
    optimum, and the same relative loss whatever the unit (M_m and I scaled together)."""
    rng = np.random.default_rng(seed)
    Mm, J, rot = _mechanism(rng, 3)
    rot = rot / rot.max() * 10.0 ** rot_exp * np.trace(Mm)
    A = gearcap.optimize(Mm, J, rot, "cyclic", thorough=True).A
    hi = np.abs(A).max() * cut
    base = bounded_design(Mm, J, rot, A, ratio_max=hi)
    s = 10.0 ** scale
    res = bounded_design(Mm * s, J, rot * s, A, ratio_max=hi)
    assert np.all(np.isfinite(res.A)) and np.isfinite(res.log_score)
    assert np.all(np.abs(res.A) <= hi * (1 + 1e-12))
    assert res.loss == pytest.approx(base.loss, abs=1e-8)


# ---- input forms and errors ----------------------------------------------------------------------


def test_limit_forms_round_trip():
    n = 3
    for v in (50.0, {"diagonal": 100.0, "off_diagonal": 5.0}, [100.0, 50.0, 20.0], np.arange(9.0).reshape(3, 3).tolist()):
        lim = parse_limits(v, n, "x", np.inf)
        np.testing.assert_array_equal(parse_limits(limits_spec(lim), n, "x", np.inf), lim)
    lim = parse_limits({"diagonal": 100.0}, n, "x", np.inf)
    assert limits_spec(lim) == {"diagonal": 100.0, "off_diagonal": "inf"}
    np.testing.assert_array_equal(parse_limits(limits_spec(lim), n, "x", np.inf), lim)


@pytest.mark.parametrize("kw,msg", [
    ({}, "give at least one limit"),
    ({"ratio_max": -1}, "ratio_max: expected a gear-ratio limit >= 0"),
    ({"ratio_max": [1, 2, 3]}, "ratio_max: expected a number, 2 numbers"),
    ({"ratio_max": {"diag": 3}}, "ratio_max: a table of limits takes the keys"),
    ({"ratio_max": [[1, np.nan], [1, 1]]}, "entry (0, 1)"),
    ({"ratio_max": 50, "ratio_min": 60}, "ratio_min: entry (0, 0) is 60, above its ratio_max 50"),
    ({"ratio_max": 50, "starts": -1}, "starts: expected an integer >= 0"),
    ({"ratio_max": 50, "tol": 0}, "tol: expected a number in (0, 1)"),
    ({"ratio_max": 50, "weights": [1, 1]}, "weights: needs several postures"),
    ({"ratio_max": "many"}, "ratio_max: expected a number"),
])
def test_bad_input_names_the_argument(kw, msg):
    A = gearcap.optimize(MM, JJ, ROT, "upper").A
    with pytest.raises(GearcapError) as e:
        bounded_design(MM, JJ, ROT, A, **kw)
    assert msg in str(e.value)


def test_bad_mechanism_and_design():
    A = gearcap.optimize(MM, JJ, ROT, "upper").A
    with pytest.raises(GearcapError, match="Mm"):
        bounded_design(np.ones((3, 3)), JJ, ROT, A, ratio_max=50)
    with pytest.raises(GearcapError, match="singular A"):
        bounded_design(MM, JJ, ROT, np.array([[1.0, 1.0], [1.0, 1.0]]), ratio_max=50)
    with pytest.raises(GearcapError, match="rotor_inertia"):
        bounded_design(MM, JJ, [0.1, -1], A, ratio_max=50)


# ---- config and command line ---------------------------------------------------------------------

CFG = {
    "name": "arm",
    "mechanism": {"inertia": MM.tolist(), "jacobian": J58.tolist()},
    "motors": {"rotor_inertia": ROT.tolist()},
    "gearing": {"pattern": ["diagonal", "upper"], "ratio_max": {"diagonal": 80, "off_diagonal": 5}},
}


def test_cli_json_has_the_limited_designs(tmp_path, capsys):
    p = tmp_path / "arm.json"
    p.write_text(json.dumps({"inputs": CFG}))
    prob = parse_config(CFG)
    np.testing.assert_array_equal(prob.ratio_max, parse_limits({"diagonal": 80, "off_diagonal": 5}, 2, "x", np.inf))
    out = tmp_path / "res.json"
    assert main(["optimize", str(p), "--json", "--out", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    lim = res["results"]["limits"]
    assert lim["ratio_max"] == {"diagonal": 80.0, "off_diagonal": 5.0}
    for d, des in zip(lim["designs"], res["results"]["designs"]):
        A = np.array(d["A"])
        assert np.all(np.abs(A[np.eye(2, dtype=bool)]) <= 80 * (1 + 1e-12))
        assert np.all(np.abs(A[~np.eye(2, dtype=bool)]) <= 5 * (1 + 1e-12))
        assert d["score"] == pytest.approx(np.exp(_score(MM, JJ, ROT, A)), rel=1e-10)
        assert d["score"] <= des["ac"] * (1 + 1e-12)
        ref = _scipy_box(MM, JJ, ROT, np.array(des["A"]), np.zeros((2, 2)),
                         parse_limits({"diagonal": 80, "off_diagonal": 5}, 2, "x", np.inf))
        assert np.log(d["score"]) == pytest.approx(ref, abs=1e-8)
    # the result file re-runs with the same limits
    again = json.loads(out.read_text())
    assert again["inputs"]["gearing"]["ratio_max"] == {"diagonal": 80.0, "off_diagonal": 5.0}
    assert main(["optimize", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["results"]["limits"]["designs"][1]["A"] == lim["designs"][1]["A"]
    # the table
    assert main(["optimize", str(p), "--ratio-max", "60"]) == 0
    text = capsys.readouterr().out
    assert "gear ratios within limits" in text


@pytest.mark.parametrize("gearing,msg", [
    ({"ratio_max": -3}, "gearing.ratio_max"),
    ({"ratio_max": [1, 2, 3]}, "gearing.ratio_max"),
    ({"ratio_min": 50, "ratio_max": 20}, "gearing.ratio_min"),
    ({"ratio_max": True}, "gearing.ratio_max"),
])
def test_config_errors(gearing, msg):
    cfg = json.loads(json.dumps(CFG))
    cfg["gearing"] = {"pattern": "upper", **gearing}
    with pytest.raises(GearcapError) as e:
        parse_config(cfg)
    assert msg in str(e.value)


def test_cli_bad_ratio_max(tmp_path, capsys):
    assert main(["optimize", "--ratio-max", "lots"]) != 0
    assert "--ratio-max" in capsys.readouterr().err


def test_catalog_with_limits_offers_only_ratios_within_them(capsys, tmp_path):
    """With both, the catalog design is the best over the catalog ratios within the limits (a brute force
    over itertools.product with numpy eq. 14), not a rounding of the unlimited optimum past a limit."""
    import itertools

    cat = [5.0, 10.0, 20.0, 30.0, 50.0, 80.0, 100.0, 120.0]
    cfg = json.loads(json.dumps(CFG))
    cfg["gearing"] = {"pattern": ["upper"], "ratio_max": {"diagonal": 90, "off_diagonal": 20}, "catalog": cat,
                      "catalog_neighbors": "all"}
    p = tmp_path / "arm.json"
    p.write_text(json.dumps({"inputs": cfg}))
    assert main(["optimize", str(p), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)["results"]
    A = np.array(res["catalog"]["designs"][0]["A"])
    assert np.abs(A[0, 0]) <= 90 and np.abs(A[1, 1]) <= 90 and np.abs(A[0, 1]) <= 20
    signs = np.sign(np.array(res["limits"]["designs"][0]["A"]))
    best = -np.inf
    for a, b, c in itertools.product([x for x in cat if x <= 90], [x for x in cat if x <= 20], [x for x in cat if x <= 90]):
        B = np.array([[a, b], [0.0, c]]) * signs
        best = max(best, _score(MM, JJ, ROT, B))
    assert np.log(res["catalog"]["designs"][0]["score"]) == pytest.approx(best, abs=1e-12)


def test_booleans_and_limits_that_leave_no_invertible_design():
    A = gearcap.optimize(MM, JJ, ROT, "diagonal").A
    with pytest.raises(GearcapError, match="booleans"):
        bounded_design(MM, JJ, ROT, A, ratio_max=True)
    with pytest.raises(GearcapError, match="no start within the limits gives an invertible A"):
        bounded_design(MM, JJ, ROT, A, ratio_max=[0.0, 50.0])  # joint 0's reducer forced to 0: det A = 0


def _family_within_limits(Mm, J, rot, family, n, lo, hi):
    """Every pattern of a family within the limits, by scipy from the pattern's own unlimited optimum:
    {pattern id: log A.C.} (the brute-force reference of `gearcap enumerate`'s ranking within limits)."""
    from gearcap.enumerate import enumerate_pattern_ids, pattern_from_id

    out = {}
    for pid in enumerate_pattern_ids(n, family):
        A = gearcap.optimize(Mm, J, rot, pattern_from_id(pid, n), thorough=True).A
        out[int(pid)] = _scipy_box(Mm, J, rot, A, lo, hi, starts=12)
    return out


def _cfg3():
    rng = np.random.default_rng(31)
    Mm, J, rot = _mechanism(rng, 3)
    cfg = {"name": "3-DOF", "mechanism": {"inertia": Mm.tolist(), "jtwj": J.tolist()},
           "motors": {"rotor_inertia": rot.tolist()}}
    return cfg, Mm, J, rot


@pytest.mark.parametrize("floor, batch, pool", [(10.0, 64, 2000), (10.0, 2, 3), (1.0, 1, 2000)])
def test_enumerate_ranks_the_family_within_the_limits(tmp_path, capsys, monkeypatch, floor, batch, pool):
    """n = 3 upper family (8 patterns), a floor on the coupling ratios: the ranking within the limits
    is the brute force's (scipy within the limits for every pattern), whichever patterns the unlimited
    ranking puts first; solved a pattern at a time, it stops once no pattern left can enter; with a pool
    smaller than the family, it says so unless it could stop, and its gap bounds what it left out."""
    import gearcap.report_limits as rl
    from gearcap.enumerate import pattern_from_id

    monkeypatch.setattr(rl, "POOL_BATCH", batch)
    monkeypatch.setattr(rl, "POOL", pool)
    cfg, Mm, J, rot = _cfg3()
    # a coupling gear has a ratio of at least 10: couplings that want less now cost A.C. (the unlimited
    # optima's off-diagonal ratios here are 0.9-3.7), and the ranking changes; at least 1: it costs little
    cfg["gearing"] = {"ratio_min": {"diagonal": 0, "off_diagonal": floor}}
    lo = parse_limits(cfg["gearing"]["ratio_min"], 3, "x", 0.0)
    src = tmp_path / "c.json"
    src.write_text(json.dumps({"inputs": cfg}))
    assert main(["enumerate", str(src), "--family", "upper", "--top", "3", "--no-progress", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    lim = doc["limits"]
    ref = _family_within_limits(Mm, J, rot, "upper", 3, lo, np.full((3, 3), np.inf))
    best = sorted(ref.values(), reverse=True)
    got = [np.log(d["score"]) for d in lim["designs"]]
    assert len(doc["summary"]["top"]) == 3 and lim["patterns"] == 8
    if lim["exhaustive"]:
        np.testing.assert_allclose(got, best[:3], atol=1e-8)
        for d in lim["designs"]:
            assert np.log(d["score"]) == pytest.approx(ref[d["pattern_id"]], abs=1e-8)
    else:
        assert lim["examined"] == pool < 8 and lim["gap"] >= 0
        assert best[0] <= got[min(2, len(got) - 1)] + lim["gap"] + 1e-8
    if floor == 1.0:  # stopped early: the patterns left cannot enter (their unlimited A.C. is below the 3rd's)
        assert lim["exhaustive"] and lim["examined"] == 3
        unl = sorted((gearcap.optimize(Mm, J, rot, pattern_from_id(p, 3), thorough=True).log_ac
                      for p in ref), reverse=True)
        assert unl[3] < got[2]
    elif pool == 2000:  # the unlimited ranking's order differs from the limited one (else this shows nothing)
        assert [d["pattern_id"] for d in lim["designs"]] != [r["pattern_id"] for r in doc["summary"]["top"]]
    for d in lim["designs"]:
        A = np.array(d["A"])
        assert np.all((A == 0) | (np.abs(A) >= lo * (1 - 1e-12)))


def test_enumerate_within_limits_with_a_catalog(tmp_path, capsys):
    """n = 2 upper family: a catalog after the limits offers only ratios within them, and the tables print."""
    hi = {"diagonal": 70, "off_diagonal": 20}
    cfg = json.loads(json.dumps(CFG))
    cfg["gearing"] = {"ratio_max": hi, "catalog": [10, 20, 30, 50, 80], "catalog_neighbors": "all"}
    doc = enumerate_json(tmp_path, capsys, cfg)
    lim = doc["limits"]
    box = parse_limits(hi, 2, "x", np.inf)
    for d in lim["designs"]:
        A = gearcap.optimize(MM, JJ, ROT, np.asarray(d["pattern"], bool), thorough=True).A
        assert np.log(d["score"]) == pytest.approx(_scipy_box(MM, JJ, ROT, A, np.zeros((2, 2)), box), abs=1e-8)
    scores = [d["score"] for d in lim["designs"]]
    assert scores == sorted(scores, reverse=True) and lim["exhaustive"]
    assert [d["pattern_id"] for d in doc["catalog"]["designs"]] == [d["pattern_id"] for d in lim["designs"]]
    for d in doc["catalog"]["designs"]:
        assert np.all(np.abs(np.array(d["A"])) <= box)
    text = enumerate_text(capsys, doc["_config_path"])
    assert "the top patterns within the ratio limits" in text and "no other pattern can rank among them" in text


def test_a_design_inside_the_limits_that_is_not_an_optimum_is_improved():
    A = gearcap.optimize(MM, JJ, ROT, "upper", thorough=True).A
    off = A * np.array([[0.9, 1.2], [1.0, 1.1]])  # inside the limits, not stationary
    res = bounded_design(MM, JJ, ROT, off, ratio_max=200)
    assert res.runs > 0 and res.converged
    assert res.log_score == pytest.approx(_score(MM, JJ, ROT, A), abs=1e-10)  # the bound: upper attains it


def test_a_batch_of_designs_gives_each_designs_own_result():
    """bounded_designs runs every start of every design in one batch: each result is the one
    bounded_design gives for that design alone (same starts, same iteration)."""
    from gearcap.bounded import bounded_designs

    rng = np.random.default_rng(12)
    Mm, J, _ = _mechanism(rng, 4)
    A1 = gearcap.optimize(Mm, J, np.ones(4), "cyclic", thorough=True).A
    rots = np.exp(rng.uniform(-8, -4, (5, 4)))
    As = A1[None] / np.sqrt(rots)[:, None, :]
    ws = np.exp(rng.uniform(-1, 1, (5, 4)))
    hi = 0.7 * np.abs(As).max(axis=(1, 2)).min()
    batch = bounded_designs(Mm, J, rots, As, ratio_max=hi, w_phi=ws)
    for b in range(5):
        one = bounded_design(Mm, J, rots[b], As[b], ratio_max=hi, w_phi=ws[b])
        np.testing.assert_allclose(batch[b].A, one.A, rtol=1e-12, atol=0)
        assert batch[b].log_score == pytest.approx(one.log_score, abs=1e-12)
        assert batch[b].runs == one.runs and batch[b].converged == one.converged
    # designs of different patterns in one batch (as `gearcap enumerate` passes a family): the same
    # results as one by one, bit for bit (each run is on its own in the kernel; the starts' random
    # draws depend only on the seed and n)
    mixed = np.stack([As[0], np.diag(np.diag(As[1])), np.triu(As[2])])
    for objective, kw in (("mean_log", {}), ("worst", {"starts": 4})):
        mm_, jj_ = (Mm, J) if objective == "mean_log" else (np.stack([Mm, Mm * 1.5]), np.stack([J, 2 * J]))
        batch = bounded_designs(mm_, jj_, rots[:3], mixed, ratio_max=hi, objective=objective, **kw)
        for b in range(3):
            one = bounded_design(mm_, jj_, rots[b], mixed[b], ratio_max=hi, objective=objective, **kw)
            assert np.array_equal(batch[b].A, one.A) and batch[b].log_score == one.log_score
            assert np.array_equal(batch[b].A != 0, mixed[b] != 0)


@pytest.mark.parametrize("objective", ["worst", "worst_ratio"])
@pytest.mark.parametrize("pattern", ["diagonal", "upper"])
def test_max_min_objectives_within_limits_against_scipy(objective, pattern):
    """One design for K postures maximizing the smallest A.C. (or A.C./bound) within the limits: the
    barrier path ends at the max-min optimum (within 1e-8 in log), checked against SLSQP on the epigraph."""
    from box_reference import scipy_box_maxmin

    rng = np.random.default_rng(21 if pattern == "upper" else 22)
    n, K = 3, 4
    Mm, J, rot = _mechanism(rng, n, K)
    A = gearcap.optimize_over_postures(Mm, J, rot, pattern, objective=objective, thorough=True).A
    hi = np.where(rng.random((n, n)) < 0.5, 0.6 * np.abs(A), np.inf)
    res = bounded_design(Mm, J, rot, A, ratio_max=hi, objective=objective)
    assert res.converged  # judged on the max-min's optimality condition (the multipliers' weighted gradient)
    ref = scipy_box_maxmin(Mm, J, rot, A, np.zeros((n, n)), hi, ratio=(objective == "worst_ratio"))
    assert res.log_score >= ref - 1e-8, (res.log_score, ref)
    assert res.log_score == pytest.approx(ref, abs=1e-6)
    free = A != 0
    assert np.all(np.abs(res.A)[free] <= hi[free] * (1 + 1e-12))
    lb = np.array([np.log(gearcap.capacity_bound(Mm[k], J[k], rot)) for k in range(K)])
    want = np.min(res.log_ac - (lb if objective == "worst_ratio" else 0.0))
    assert res.log_score == pytest.approx(want, abs=1e-12)
    assert res.log_score <= res.log_score_continuous + 1e-9


def test_config_with_several_postures_and_the_worst_objective(tmp_path, capsys):
    """[postures] objective = "worst" with ratio limits: the report's limited designs are SLSQP's max-min
    within the box (the continuous design from the thorough optimize_over_postures)."""
    from box_reference import scipy_box_maxmin

    rng = np.random.default_rng(31)
    Mm, _, _ = _mechanism(rng, 2, K=3)
    cfg = {"name": "k3", "mechanism": {"inertia": Mm.tolist(), "jacobian": J58.tolist()},
           "motors": {"rotor_inertia": (np.trace(Mm[0]) * np.array([2e-4, 5e-4])).tolist()},
           "gearing": {"pattern": ["upper"], "ratio_max": 30}, "postures": {"objective": "worst"}}
    p = tmp_path / "k3.json"
    p.write_text(json.dumps({"inputs": cfg}))
    assert main(["optimize", str(p), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)["results"]
    d = res["limits"]["designs"][0]
    rot = np.array(cfg["motors"]["rotor_inertia"])
    A = np.array(res["designs"][0]["A"])
    ref = scipy_box_maxmin(Mm, JJ, rot, A, np.zeros((2, 2)), np.full((2, 2), 30.0))
    assert np.log(d["score"]) == pytest.approx(ref, abs=1e-7) and np.log(d["score"]) >= ref - 1e-8
    assert np.log(d["score"]) == pytest.approx(np.min(np.log(d["ac"])), abs=1e-12)


_THREADS_SCRIPT = """
import sys
import numpy as np
sys.path.insert(0, {tests!r})
from posture_reference import random_mechanism
import gearcap
from gearcap.bounded import bounded_designs
rng = np.random.default_rng(4)
Mm, J, rot = random_mechanism(rng, 4, rot_decades=(-4.0, -2.0))
As = np.stack([gearcap.optimize(Mm, J, rot, p, thorough=True).A for p in ("diagonal", "upper", "cyclic", "full")] * 6)
res = bounded_designs(Mm, J, np.broadcast_to(rot, (24, 4)), As, ratio_max=0.6 * np.abs(As).max(), ratio_min=2.0)
np.save(sys.argv[1], np.stack([r.A for r in res]))
"""


def test_bit_identical_across_thread_counts(tmp_path):
    """The limits kernel runs every start on its own over rayon's threads: 1 or 2 threads, the same bits."""
    import os
    import subprocess
    import sys

    script = tmp_path / "run.py"
    script.write_text(_THREADS_SCRIPT.format(tests=os.path.dirname(os.path.abspath(__file__))))
    outs = []
    for t in ("1", "2"):
        path = tmp_path / f"out{t}.npy"
        subprocess.run([sys.executable, str(script), str(path)], check=True, env=dict(os.environ, RAYON_NUM_THREADS=t),
                       timeout=120)
        outs.append(np.load(path))
    assert outs[0].tobytes() == outs[1].tobytes()


def test_enumerate_takes_the_limits_and_the_pool_from_the_command_line(tmp_path, capsys):
    """--ratio-min / --ratio-max on `gearcap enumerate` (no limits in the config), --limits-pool caps the
    candidates: the n = 3 floor case needs all 8 patterns, so with 4 it is not exhaustive and says by how much."""
    cfg, Mm, J, rot = _cfg3()
    src = tmp_path / "c.json"
    src.write_text(json.dumps({"inputs": cfg}))
    argv = ["enumerate", str(src), "--family", "upper", "--top", "2", "--no-progress", "--ratio-min", "0,10,10"]
    assert main(argv + ["--json", "--limits-pool", "4"]) == 0
    lim = json.loads(capsys.readouterr().out)["limits"]
    assert lim["ratio_min"] == [0.0, 10.0, 10.0] and lim["examined"] == 4 and not lim["exhaustive"] and lim["gap"] > 0
    assert main(argv + ["--limits-pool", "4"]) == 0
    assert "not exhaustive: a pattern not examined could lie up to" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(argv + ["--limits-pool", "0"])  # a positive integer
    assert "--limits-pool: expected a positive integer" in capsys.readouterr().err


def test_enumerate_records_the_ranking_within_the_limits_in_the_results_file(tmp_path, capsys):
    """With --out, the ranking within the limits (what the command printed) goes into FILE.meta.json
    beside the unlimited sweep; a re-run with other limits reuses the finished file and records its
    own ranking, and a run without limits records none (the meta says what the last run computed)."""
    cfg, Mm, J, rot = _cfg3()
    src = tmp_path / "c.json"
    src.write_text(json.dumps({"inputs": cfg}))
    out = tmp_path / "r.csv"
    meta = tmp_path / "r.csv.meta.json"
    base = ["enumerate", str(src), "--family", "upper", "--top", "3", "--no-progress", "--json", "--out", str(out)]
    assert main(base + ["--ratio-min", "0,10,10"]) == 0
    printed = json.loads(capsys.readouterr().out)["limits"]
    recorded = json.loads(meta.read_text())
    assert recorded["complete"] and recorded["studies"]["limits"] == printed
    assert printed["ratio_min"] == [0.0, 10.0, 10.0] and len(printed["designs"]) == 3
    for d in printed["designs"]:  # the recorded designs are the limited ones: every coupling ratio 0 or >= 10
        A = np.array(d["A"])
        assert np.all((A == 0) | (np.abs(A) >= np.array([0.0, 10.0, 10.0])[:, None] * (1 - 1e-12)))
    csv_before = out.read_bytes()
    assert main(base + ["--ratio-max", "20"]) == 0  # the finished sweep is reused (same file), new limits recorded
    printed = json.loads(capsys.readouterr().out)["limits"]
    assert out.read_bytes() == csv_before
    assert json.loads(meta.read_text())["studies"]["limits"] == printed and printed["ratio_max"] == 20.0
    assert main(base) == 0
    capsys.readouterr()
    assert json.loads(meta.read_text())["studies"] == {}


def test_tables_of_a_6dof_family_within_limits_print_every_number(tmp_path, capsys, monkeypatch):
    """Printed to a pipe (capsys) on an 80-column setting, the n = 6 tables lose nothing: every limited
    design's score and every entry of its matrix appear as the JSON has them (rich had cut the score
    column to "1.2915e..." beside a 6 x 6 matrix), and the held entries are marked on the pattern grid."""
    from gearcap.report import _fmt_num

    monkeypatch.setenv("COLUMNS", "80")
    Mm, J, rot = _mechanism(np.random.default_rng(5), 6)
    # (J^T J scaled up: A.C. near 1e9 and above, printed as 10-character words like 1.0518e+09)
    cfg = {"name": "6-DOF", "mechanism": {"inertia": Mm.tolist(), "jtwj": (J * 1e6).tolist()},
           "motors": {"rotor_inertia": rot.tolist()}}
    A = gearcap.optimize(Mm, J, rot, "upper").A
    cap = float(np.median(np.abs(np.diag(A))))  # the larger half of the diagonal ratios is cut
    src = tmp_path / "c.json"
    src.write_text(json.dumps({"inputs": cfg}))
    argv = ["enumerate", str(src), "--top", "3", "--no-progress", "--ratio-max", repr(cap), "--limits-pool", "8"]
    assert main(argv + ["--json"]) == 0
    lim = json.loads(capsys.readouterr().out)["limits"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "\u2026" not in text and len(lim["designs"]) == 3
    for d in lim["designs"]:
        assert _fmt_num(d["score"]) in text and str(d["pattern_id"]) in text
        for v in np.asarray(d["A"]).ravel():
            assert _fmt_num(v) in text
        assert np.any(d["at_upper"])
    rows = [line for line in text.splitlines() if "^" in line]
    assert len(rows) >= 3  # a held entry at its ratio_max on at least one grid row per design
    # a console narrower than the table (a file at 60 columns): still every number, none cut
    import io

    from rich.console import Console

    from gearcap.report import render
    from gearcap.report_limits import render_limits_top

    buf = io.StringIO()
    render_limits_top(lim, "A.C.", Console(file=buf, width=60))
    narrow = buf.getvalue()
    assert "\u2026" not in narrow
    for d in lim["designs"]:
        assert _fmt_num(d["score"]) in narrow and all(_fmt_num(v) in narrow for v in np.asarray(d["A"]).ravel())
    # gearcap optimize's tables of the same mechanism (four patterns and their designs within the cap)
    cfg["gearing"] = {"pattern": ["diagonal", "upper", "lower", "full"], "ratio_max": cap}
    src.write_text(json.dumps({"inputs": cfg}))
    assert main(["optimize", str(src), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    res = doc["results"]
    assert main(["optimize", str(src)]) == 0
    text = capsys.readouterr().out
    buf = io.StringIO()
    render(doc, Console(file=buf, width=60))  # and to a file narrower than the tables
    for out in (text, buf.getvalue()):
        assert "\u2026" not in out
        for d in res["designs"] + res["limits"]["designs"]:
            assert _fmt_num(d["ac"] if "ac" in d and not isinstance(d["ac"], list) else d["score"]) in out
            assert all(_fmt_num(v) in out for v in np.asarray(d["A"]).ravel())


@pytest.mark.parametrize("seed", [0, 3, 6, 7])
def test_floors_above_the_optimum_try_the_other_signs(seed, monkeypatch):
    """Floors on the couplings at 1.5 times the largest unlimited coupling (n = 3, full pattern): an entry
    with a floor cannot pass through 0, so each choice of signs is its own box, and the best can be another
    one than the unlimited optimum's. The result equals scipy over every choice of signs (up to column
    flips); on seeds 3, 6 and 7 it is above the best design with A's signs (bounded_design limited to one
    sign variant), so this shows the variants at work."""
    import gearcap.bounded as gb

    rng = np.random.default_rng(seed)
    Mm, J, rot = random_mechanism(rng, 3, None, rot_decades=(-4.0, -2.0))
    A = gearcap.optimize(Mm, J, rot, "full", thorough=True).A
    off = ~np.eye(3, dtype=bool)
    lo = np.where(off, 1.5 * np.max(np.abs(A[off])), 0.0)
    res = bounded_design(Mm, J, rot, A, ratio_min=lo)
    ref = _scipy_box(Mm, J, rot, A, lo, np.full((3, 3), np.inf), starts=6)
    assert res.log_score == pytest.approx(ref, abs=1e-7)
    free = A != 0
    assert np.all(np.abs(res.A)[free & off] >= lo[free & off] * (1 - 1e-12))
    monkeypatch.setattr(gb, "_SIGN_VARIANTS", 1)
    kept = bounded_design(Mm, J, rot, A, ratio_min=lo)
    if seed == 0:
        assert res.log_score == pytest.approx(kept.log_score, abs=1e-9)  # A's signs were the best here
    else:
        assert res.log_score > kept.log_score + 1e-2


def test_every_sign_choice_of_the_entries_pressed_against_their_floor_against_scipy(monkeypatch):
    """n = 4 cyclic band with floors on every entry (couplings at 3 times their median, reducers at 1.2 times
    the optimum's): every entry is pressed against its floor, so 2^4 = 16 sign choices up to column flips.
    The result equals scipy over all 16; solving only the 8 choices of the 3 entries pressed hardest
    (`_SIGN_VARIANTS` 8) gives less, so the fourth entry's choices are at work."""
    import gearcap.bounded as gb
    from box_reference import sign_choices

    band = np.eye(4, dtype=bool) | np.roll(np.eye(4, dtype=bool), 1, axis=1)
    Mm, J, rot = random_mechanism(np.random.default_rng(7), 4, None, rot_decades=(-4.0, -2.0))
    A = gearcap.optimize(Mm, J, rot, band, thorough=True).A
    off = ~np.eye(4, dtype=bool)
    lo = np.where(off, 3.0 * np.median(np.abs(A[off & band])), 1.2 * np.abs(np.diag(A)))
    assert len(sign_choices(A, lo)) == 16
    res = bounded_design(Mm, J, rot, A, ratio_min=lo)
    ref = _scipy_box(Mm, J, rot, A, lo, np.full((4, 4), np.inf), starts=4)
    assert res.log_score == pytest.approx(ref, abs=1e-7)
    assert res.runs == 16 * 26
    monkeypatch.setattr(gb, "_SIGN_VARIANTS", 8)
    assert bounded_design(Mm, J, rot, A, ratio_min=lo).log_score < res.log_score - 1e-3


@pytest.mark.parametrize("seed", [2, 5])
def test_many_sign_choices_are_screened_without_losing_the_best(seed, monkeypatch):
    """n = 5 upper with floors on the couplings (1.5 times their median) and the reducers (0.8 times the
    optimum's): 256-512 sign choices, more than `_FULL_VARIANTS`, so each runs its first 8 starts and the
    64 best the others. Same result as every start on every choice (the brute force over the screening),
    in fewer runs; and in a batch with a design that is not screened, each design's result is its own."""
    import gearcap.bounded as gb

    Mm, J, rot = random_mechanism(np.random.default_rng(seed), 5, None, rot_decades=(-4.0, -2.0))
    A = gearcap.optimize(Mm, J, rot, "upper").A
    off = ~np.eye(5, dtype=bool)
    lo = np.where(off, 1.5 * np.median(np.abs(A[off & (A != 0)])), 0.8 * np.abs(np.diag(A)))
    res = bounded_design(Mm, J, rot, A, ratio_min=lo)
    Ad = gearcap.optimize(Mm, J, rot, "diagonal").A
    both = bounded_designs(Mm, J, np.stack([rot, rot]), np.stack([Ad, A]), ratio_min=lo)
    alone = bounded_design(Mm, J, rot, Ad, ratio_min=lo)
    assert np.array_equal(both[1].A, res.A) and both[1].runs == res.runs
    assert np.array_equal(both[0].A, alone.A) and both[0].runs == alone.runs == 26
    monkeypatch.setattr(gb, "_CHUNK", 100)  # the boxes solved in several calls: the same bits
    assert np.array_equal(bounded_design(Mm, J, rot, A, ratio_min=lo).A, res.A)
    monkeypatch.setattr(gb, "_FULL_VARIANTS", 10 ** 6)
    full = bounded_design(Mm, J, rot, A, ratio_min=lo)
    assert full.runs >= 256 * 26 and res.runs < full.runs / 2
    assert res.log_score == pytest.approx(full.log_score, abs=1e-9)
    # the count callers size their batches by is the count of runs made, with and without the screening
    assert planned_runs(A[None], lo)[0] == full.runs
    monkeypatch.setattr(gb, "_FULL_VARIANTS", 64)
    assert planned_runs(np.stack([Ad, A]), lo).tolist() == [26, res.runs]


def test_entries_clear_of_their_floor_keep_their_sign():
    """A floor below half the continuous optimum's magnitude leaves the entry's sign as it is (one run per
    start: no sign choices), one at or above it gives two (the paper's arm, upper pattern, a_11 capped at
    80: a floor on the coupling a_12 and a low one on a_22, which holds column 2's sign, so a_12's sign
    is a choice only where its floor presses on it)."""
    A = gearcap.optimize(MM, JJ, ROT, "upper").A
    mag = np.abs(A)
    cap = np.array([[80.0, np.inf], [np.inf, np.inf]])
    for frac, runs in ((0.4, 26), (0.6, 52)):
        lo = np.array([[0.0, frac * mag[0, 1]], [0.0, 0.3 * mag[1, 1]]])
        assert bounded_design(MM, JJ, ROT, A, ratio_max=cap, ratio_min=lo).runs == runs
        assert planned_runs(A[None], lo)[0] == runs


def test_enumerate_within_a_cap_is_bounded_by_the_union_of_the_family(tmp_path, capsys, monkeypatch):
    """A cap only (no floors): every upper pattern's box is the full upper triangle's box with some entries
    held at 0, so that pattern's limited score bounds them all. With a pool of 2 of the 8 patterns of
    n = 3, the reported gap is sound against the brute force (scipy over every pattern within the limits)
    and no wider than the union's brute-force score allows, where the unlimited scores alone would leave
    the gap to the next pattern's unlimited score."""
    import gearcap.report_limits as rl
    from gearcap.enumerate import pattern_from_id, pattern_id

    monkeypatch.setattr(rl, "POOL_BATCH", 1)
    cfg, Mm, J, rot = _cfg3()
    A = gearcap.optimize(Mm, J, rot, "upper").A
    cap = float(np.median(np.abs(A[A != 0])))
    hi = np.full((3, 3), cap)
    src = tmp_path / "c.json"
    src.write_text(json.dumps({"inputs": cfg}))
    argv = ["enumerate", str(src), "--family", "upper", "--top", "2", "--no-progress", "--json", "--ratio-max", repr(cap)]
    assert main(argv + ["--limits-pool", "3"]) == 0
    doc = json.loads(capsys.readouterr().out)
    lim = doc["limits"]
    ref = _family_within_limits(Mm, J, rot, "upper", 3, np.zeros((3, 3)), hi)
    best = sorted(ref.values(), reverse=True)
    got = [np.log(d["score"]) for d in lim["designs"]]
    union = ref[pattern_id(np.triu(np.ones((3, 3), bool)))]
    assert union == pytest.approx(best[0], abs=1e-8)  # the union is the best pattern within a cap
    if not lim["exhaustive"]:
        assert best[0] <= got[1] + lim["gap"] + 1e-8  # sound
        assert lim["gap"] <= union - got[1] + 1e-8  # and bounded by the union
        unl = sorted((gearcap.optimize(Mm, J, rot, pattern_from_id(p, 3), thorough=True).log_ac for p in ref), reverse=True)
        assert lim["gap"] < unl[3] - got[1] - 1e-6  # tighter than the 4th pattern's unlimited score allows
    else:
        np.testing.assert_allclose(got, best[:2], atol=1e-8)


def test_merging_columns_keeps_apart_columns_the_limits_tell_apart(tmp_path, capsys):
    """Equal rotor inertias make columns interchangeable, but {diagonal, off_diagonal} limits do not treat
    a column's entries alike after a permutation (the diagonal moves off it): --merge-symmetric then merges
    nothing, and the ranking within the limits is the unmerged one. Limits per joint (per row) are the same
    in every column, and merging goes ahead."""
    rng = np.random.default_rng(8)
    Mm, J, _ = _mechanism(rng, 3)
    cfg = {"name": "3-DOF", "mechanism": {"inertia": Mm.tolist(), "jtwj": J.tolist()},
           "motors": {"rotor_inertia": [1e-3, 1e-3, 1e-3]}}
    src = tmp_path / "c.json"
    src.write_text(json.dumps({"inputs": cfg}))
    base = ["enumerate", str(src), "--family", "general", "--top", "4", "--no-progress", "--json"]

    def run(*extra):
        assert main(base + list(extra)) == 0
        return json.loads(capsys.readouterr().out)

    cap = ["--ratio-max", "20,20,20"]  # a number per joint: every column has the same limits
    assert run("--merge-symmetric", *cap)["summary"]["patterns"] < run(*cap)["summary"]["patterns"]
    cfg["gearing"] = {"ratio_max": {"diagonal": 30, "off_diagonal": 5}}
    src.write_text(json.dumps({"inputs": cfg}))
    merged, plain = run("--merge-symmetric"), run()
    assert merged["summary"]["patterns"] == plain["summary"]["patterns"] == 247
    assert [d["log_score"] for d in merged["limits"]["designs"]] == [d["log_score"] for d in plain["limits"]["designs"]]


def test_rank_within_limits_from_python(tmp_path, capsys):
    """`gearcap.rank_within_limits`: the n = 3 upper family with a floor on the couplings is the scipy brute
    force over every pattern, and the section is the one `gearcap enumerate` prints (bit for bit); one
    design over two postures (mean of log A.C.) is the brute force of that objective too."""
    cfg, Mm, J, rot = _cfg3()
    lo = {"diagonal": 0.0, "off_diagonal": 10.0}
    sec = gearcap.rank_within_limits(Mm, J, rot, "upper", ratio_min=lo, top=3)
    ref = _family_within_limits(Mm, J, rot, "upper", 3, parse_limits(lo, 3, "x", 0.0), np.full((3, 3), np.inf))
    assert sec["exhaustive"] and sec["patterns"] == 8
    np.testing.assert_allclose([d["log_score"] for d in sec["designs"]], sorted(ref.values(), reverse=True)[:3], atol=1e-8)
    src = tmp_path / "c.json"
    src.write_text(json.dumps({"inputs": {**cfg, "gearing": {"ratio_min": lo}}}))
    assert main(["enumerate", str(src), "--top", "3", "--no-progress", "--json"]) == 0
    assert json.dumps(json.loads(capsys.readouterr().out)["limits"], sort_keys=True) == json.dumps(sec, sort_keys=True)
    # two postures, one design each pattern: the weighted mean of log A.C. within a cap
    rng = np.random.default_rng(12)
    MmK, JK, rotK = _mechanism(rng, 3, 2)
    w = np.array([2.0, 1.0])
    A = gearcap.optimize_over_postures(MmK, JK, rotK, "upper", weights=w).A
    cap = float(np.median(np.abs(A[A != 0])))
    sec = gearcap.rank_within_limits(MmK, JK, rotK, "upper", ratio_max=cap, objective="mean_log", weights=w, top=2)
    from gearcap.enumerate import enumerate_pattern_ids, pattern_from_id

    ref = []
    for pid in enumerate_pattern_ids(3, "upper"):
        Ap = gearcap.optimize_over_postures(MmK, JK, rotK, pattern_from_id(pid, 3), weights=w, thorough=True).A
        ref.append(_scipy_box(MmK, JK, rotK, Ap, np.zeros((3, 3)), np.full((3, 3), cap), weights=w, starts=8))
    np.testing.assert_allclose([d["log_score"] for d in sec["designs"]], sorted(ref, reverse=True)[:2], atol=1e-8)


def test_rank_within_limits_bad_input():
    Mm, J, rot = MM, JJ, ROT
    for kw, msg in (({}, "ratio_max, ratio_min: give at least one limit"),
                    ({"ratio_max": 50, "objective": "best"}, "objective: expected one of"),
                    ({"ratio_max": 50, "top": 0}, "top: expected a positive integer"),
                    ({"ratio_max": 50, "pool": 1.5}, "pool: expected a positive integer"),
                    ({"ratio_max": 10, "ratio_min": 20}, "ratio_min: entry (0, 0) is 20, above its ratio_max 10"),
                    ({"ratio_max": 50, "family": gearcap.PatternFamily(3, "upper")}, "family: a family of n = 3")):
        with pytest.raises(GearcapError, match=re.escape(msg)):
            gearcap.rank_within_limits(Mm, J, rot, **kw)
    with pytest.raises(GearcapError, match="objective: several postures"):
        gearcap.rank_within_limits(np.stack([Mm, Mm]), J, rot, ratio_max=50)
