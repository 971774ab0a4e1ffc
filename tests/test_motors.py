"""Choosing motors (`gearcap.select_motors`, `[motors] candidates`).

Every ranking is checked against a brute force written here: every combination of the candidate
motors, each optimized independently with scipy (`box_reference.scipy_box`: L-BFGS-B from many
random starts on eq. (14) in numpy, within the ratio limits when there are any, or unbounded);
never against gearcap's own output.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from box_reference import scipy_box, score
from cli_helpers import enumerate_json, enumerate_text
from posture_reference import random_mechanism

import gearcap
from gearcap import GearcapError
from gearcap.bounded import parse_limits
from gearcap.cli import main
from gearcap.config import parse_config
from gearcap.motors import Motor, parse_motors, select_motors

MM = np.array([[958.0, 29.4], [29.4, 107.0]])
J58 = np.array([[0.0, 16.38], [22.86, 6.91]])
JJ = J58.T @ J58
MOTORS = [dict(name="small", rotor_inertia=0.02, torque=0.5), dict(name="mid", rotor_inertia=0.088, torque=1.0),
          dict(name="big", rotor_inertia=0.3, torque=1.7)]


def _brute(Mm, J, pattern, motors, lo, hi, weights=None, starts=10):
    """Every combination's best log score with scipy, from the optimum for that combination's motors."""
    cat = parse_motors(motors)
    n = Mm.shape[-1]
    out = {}
    for combo in itertools.product(range(len(cat)), repeat=n):
        rot = np.array([cat[k].rotor_inertia for k in combo])
        w = np.array([cat[k].w_phi for k in combo])
        if Mm.ndim == 3:
            A = gearcap.optimize_over_postures(Mm, J, rot, pattern, weights=weights, thorough=True).A
        else:
            A = gearcap.optimize(Mm, J, rot, pattern, thorough=True).A
        out[combo] = scipy_box(Mm, J, rot, A, lo, hi, weights=weights, starts=starts, w_phi=w)
    return out


def _check_against(sel, brute, top):
    ranked = sorted(brute.items(), key=lambda kv: -kv[1])
    assert sel.log_score[0] == pytest.approx(ranked[0][1], abs=1e-8)
    assert sel.log_score[0] >= ranked[0][1] - 1e-9
    for row, s in zip(sel.choice, sel.log_score):
        assert s == pytest.approx(brute[tuple(int(k) for k in row)], abs=1e-8)  # each reported score is right
    # the reported ones are the top ones (up to ties within 1e-8)
    assert sel.log_score[min(top, len(ranked)) - 1] >= ranked[min(top, len(ranked)) - 1][1] - 1e-8


@pytest.mark.parametrize("pattern", ["diagonal", "upper"])
def test_free_ratios_pick_the_largest_torque_squared_over_inertia(pattern):
    sel = select_motors(MM, JJ, pattern, MOTORS)
    # w_phi / I: small 12.5, mid 11.4, big 9.6 -> small everywhere
    assert sel.best == ("small", "small") and sel.rule == (0, 0) and sel.solves == 0
    assert sel.gain_over_rule == pytest.approx(0.0, abs=1e-12)
    brute = _brute(MM, JJ, pattern, MOTORS, np.zeros((2, 2)), np.full((2, 2), np.inf))
    _check_against(sel, brute, 5)
    np.testing.assert_allclose(sel.log_score, sel.log_score_unlimited, atol=1e-10)


@pytest.mark.parametrize("pattern,hi", [("upper", 80.0), ("upper", 40.0), ("diagonal", 60.0),
                                        ("upper", {"diagonal": 200.0, "off_diagonal": 5.0})])
def test_ratio_limits_change_the_best_motors_against_a_brute_force(pattern, hi):
    sel = select_motors(MM, JJ, pattern, MOTORS, ratio_max=hi, top=4)
    brute = _brute(MM, JJ, pattern, MOTORS, np.zeros((2, 2)), parse_limits(hi, 2, "hi", np.inf))
    _check_against(sel, brute, 4)
    assert sel.exhaustive and sel.limited
    lim = parse_limits(hi, 2, "hi", np.inf)
    cat = parse_motors(MOTORS)
    for A, row, s in zip(sel.A, sel.choice, sel.log_score):
        assert np.all(np.abs(A) <= lim * (1 + 1e-12))
        rot, w = np.array([cat[k].rotor_inertia for k in row]), np.array([cat[k].w_phi for k in row])
        assert score(MM, JJ, rot, A, w_phi=w) == pytest.approx(s, abs=1e-12)  # the reported A scores that
    assert sel.log_score_rule == pytest.approx(brute[sel.rule], abs=1e-8)


def test_a_tight_limit_prefers_the_heavier_motor():
    """ratio_max 40 on the paper arm: the small motor (best tau^2 / I) would want 218:1; the big one wins,
    by more than a factor of two over the rule."""
    sel = select_motors(MM, JJ, "upper", MOTORS, ratio_max=40)
    assert sel.best[0] == "big" and sel.rule == (0, 0)
    assert sel.gain_over_rule > 1.0


def test_three_joints_and_pruning_against_a_brute_force():
    rng = np.random.default_rng(4)
    Mm, J, _ = random_mechanism(rng, 3)
    motors = [dict(name=f"m{k}", rotor_inertia=float(np.trace(Mm) * 10 ** rng.uniform(-4, -2)),
                   w_phi=float(10 ** rng.uniform(-1, 1))) for k in range(3)]
    A0 = gearcap.optimize(Mm, J, np.ones(3), "upper").A
    hi = float(np.median(np.abs(A0[A0 != 0]))) / np.sqrt(np.trace(Mm) * 1e-3)
    sel = select_motors(Mm, J, "upper", motors, ratio_max=hi, top=3)
    brute = _brute(Mm, J, "upper", motors, np.zeros((3, 3)), np.full((3, 3), hi), starts=6)
    _check_against(sel, brute, 3)
    assert sel.exhaustive and sel.solves <= sel.combinations == 27


def test_max_solves_stops_early_with_an_honest_gap():
    sel = select_motors(MM, JJ, "upper", MOTORS, ratio_max=40, max_solves=2, top=1)
    assert not sel.exhaustive and sel.solves == 2 and sel.gap >= 0
    brute = _brute(MM, JJ, "upper", MOTORS, np.zeros((2, 2)), np.full((2, 2), 40.0))
    best = max(brute.values())
    assert sel.log_score[0] <= best + 1e-9
    assert best <= sel.log_score[0] + sel.gap + 1e-9  # the gap bounds what an unsolved combination could add


def test_several_postures_mean_log_with_limits_against_a_brute_force():
    rng = np.random.default_rng(8)
    Mm, J, _ = random_mechanism(rng, 2, K=3)
    w = np.array([1.0, 2.0, 0.5])
    motors = [dict(name="a", rotor_inertia=float(np.trace(Mm[0]) * 1e-4), torque=1.0),
              dict(name="b", rotor_inertia=float(np.trace(Mm[0]) * 4e-4), torque=1.6)]
    A0 = gearcap.optimize_over_postures(Mm, J, np.full(2, np.trace(Mm[0]) * 1e-4), "upper", weights=w).A
    hi = 0.6 * float(np.abs(A0).max())
    sel = select_motors(Mm, J, "upper", motors, ratio_max=hi, weights=w, top=4)
    brute = _brute(Mm, J, "upper", motors, np.zeros((2, 2)), np.full((2, 2), hi), weights=w)
    _check_against(sel, brute, 4)


@pytest.mark.parametrize("objective", ["mean_log", "worst", "worst_ratio"])
def test_several_postures_without_limits_follow_the_scaling(objective):
    """Each combination's optimum equals a direct solve for its motors (an invariance check)."""
    rng = np.random.default_rng(9)
    Mm, J, _ = random_mechanism(rng, 2, K=3)
    motors = [dict(name="a", rotor_inertia=0.01, torque=1.0), dict(name="b", rotor_inertia=0.05, torque=3.0)]
    sel = select_motors(Mm, J, "diagonal", motors, objective=objective, top=4)
    for row, s in zip(sel.choice, sel.log_score):
        rot = np.array([motors[k]["rotor_inertia"] for k in row])
        wp = np.array([motors[k]["torque"] ** 2 for k in row])
        res = gearcap.optimize_over_postures(Mm, J, rot, "diagonal", objective=objective, w_phi=wp, thorough=True)
        if objective == "worst_ratio":
            direct = np.log(res.objective)
        elif objective == "worst":
            direct = np.min(res.log_ac)
        else:
            direct = np.mean(res.log_ac)
        assert s == pytest.approx(direct, abs=1e-8)


def test_allowed_motors_per_line():
    sel = select_motors(MM, JJ, "upper", MOTORS, allowed=[["mid", "big"], [2]], ratio_max=80)
    assert sel.combinations == 2 and all(n[1] == "big" and n[0] in ("mid", "big") for n in sel.names)
    brute = {k: v for k, v in _brute(MM, JJ, "upper", MOTORS, np.zeros((2, 2)), np.full((2, 2), 80.0)).items()
             if k[0] in (1, 2) and k[1] == 2}
    _check_against(sel, brute, 2)


def test_torque_is_w_phi_squared():
    a = select_motors(MM, JJ, "diagonal", [dict(rotor_inertia=0.1, torque=2.0)])
    b = select_motors(MM, JJ, "diagonal", [Motor("motor 0", 0.1, 4.0)])
    assert a.log_score[0] == b.log_score[0]
    assert a.names[0] == ("motor 0", "motor 0")


@pytest.mark.parametrize("motors,kw,msg", [
    ([], {}, "motors: expected a non-empty list"),
    ([{"rotor_inertia": -1}], {}, "motors[0].rotor_inertia: expected a finite number > 0"),
    ([{"rotor_inertia": 1, "torque": 1, "w_phi": 1}], {}, "give w_phi or torque"),
    ([{"rotor_inertia": 1, "speed": 3}], {}, "unknown key(s) speed"),
    ([{"torque": 1}], {}, "missing rotor_inertia"),
    ([{"name": "a", "rotor_inertia": 1}, {"name": "a", "rotor_inertia": 2}], {}, "names must be unique"),
    ([{"rotor_inertia": 1}], {"allowed": [["x"], [0]]}, "allowed[0]: no motor named 'x'"),
    ([{"rotor_inertia": 1}], {"allowed": [[0]]}, "allowed: expected 2 lists"),
    ([{"rotor_inertia": 1}], {"allowed": [[0, 0], [0]]}, "listed twice"),
    ([{"rotor_inertia": 1}], {"top": 0}, "top: expected a positive integer"),
    ([{"rotor_inertia": 1}] * 1, {"max_combinations": 0}, "max_combinations"),
    ([{"rotor_inertia": 1}], {"objective": "worst"}, "needs several postures"),
    ([{"name": f"m{k}", "rotor_inertia": 1} for k in range(3)], {"max_combinations": 8}, "9 combinations exceed"),
])
def test_bad_input_names_the_argument(motors, kw, msg):
    with pytest.raises(GearcapError) as e:
        select_motors(MM, JJ, "diagonal", motors, **kw)
    assert msg in str(e.value)


def test_several_postures_worst_with_limits_against_a_brute_force():
    """The smallest A.C. over K postures within a cap: every combination solved by SLSQP on the epigraph."""
    from box_reference import scipy_box_maxmin

    rng = np.random.default_rng(10)
    Mm, J, _ = random_mechanism(rng, 2, K=3)
    tr = float(np.trace(Mm[0]))
    motors = [dict(name="a", rotor_inertia=tr * 1e-4, torque=1.0), dict(name="b", rotor_inertia=tr * 5e-4, torque=1.8)]
    A0 = gearcap.optimize_over_postures(Mm, J, np.full(2, tr * 1e-4), "upper", objective="worst").A
    hi = 0.5 * float(np.abs(A0).max())
    sel = select_motors(Mm, J, "upper", motors, ratio_max=hi, objective="worst", top=4)
    cat = parse_motors(motors)
    brute = {}
    for combo in itertools.product(range(2), repeat=2):
        rot = np.array([cat[k].rotor_inertia for k in combo])
        A = gearcap.optimize_over_postures(Mm, J, rot, "upper", objective="worst", thorough=True).A
        w = np.array([cat[k].w_phi for k in combo])
        # w_phi shifts every posture's log A.C. by the same 1/2 sum log w_phi
        brute[combo] = scipy_box_maxmin(Mm, J, rot, A, np.zeros((2, 2)), np.full((2, 2), hi)) + 0.5 * np.log(w).sum()
    _check_against(sel, brute, 4)


# ---- config and command line ---------------------------------------------------------------------

CFG = {
    "name": "arm",
    "mechanism": {"inertia": MM.tolist(), "jacobian": J58.tolist()},
    "motors": {"rotor_inertia": [0.088, 0.1], "candidates": MOTORS},
    "gearing": {"pattern": ["diagonal", "upper"], "ratio_max": 80},
}


def test_config_and_cli_report_the_motor_selection(tmp_path, capsys):
    prob = parse_config(CFG)
    assert [m.name for m in prob.motor_candidates] == ["small", "mid", "big"]
    p = tmp_path / "arm.json"
    p.write_text(json.dumps({"inputs": CFG}))
    out = tmp_path / "res.json"
    assert main(["optimize", str(p), "--json", "--out", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)["results"]
    mot = res["motors"]
    assert [m["name"] for m in mot["candidates"]] == ["small", "mid", "big"]
    for d, des in zip(mot["designs"], res["designs"]):
        brute = _brute(MM, JJ, np.asarray(des["pattern"], bool), MOTORS, np.zeros((2, 2)), np.full((2, 2), 80.0), starts=6)
        assert np.log(d["score"]) == pytest.approx(max(brute.values()), abs=1e-8)
        assert brute[tuple(["small", "mid", "big"].index(m) for m in d["motors"])] == pytest.approx(np.log(d["score"]), abs=1e-8)
        # the configured motors' design within the limits, for comparison
        assert d["configured_score"] == pytest.approx(res["limits"]["designs"][res["designs"].index(des)]["score"], rel=1e-12)
    again = json.loads(out.read_text())
    assert again["inputs"]["motors"]["candidates"][0] == {"name": "small", "rotor_inertia": 0.02, "w_phi": 0.25}
    assert main(["optimize", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["results"]["motors"]["designs"][1]["A"] == mot["designs"][1]["A"]
    assert main(["optimize", str(p)]) == 0
    assert "motors from the candidates" in capsys.readouterr().out


@pytest.mark.parametrize("motors,msg", [
    ({"rotor_inertia": [0.1, 0.1], "candidates": "big"}, "motors.candidates: expected a non-empty list"),
    ({"rotor_inertia": [0.1, 0.1], "candidates": [{"rotor_inertia": 0}]}, "motors.candidates[0].rotor_inertia"),
    ({"rotor_inertia": [0.1, 0.1], "allowed": [["a"], ["a"]]}, "motors.allowed: needs motors.candidates"),
    ({"rotor_inertia": [0.1, 0.1], "candidates": [{"name": "a", "rotor_inertia": 1}], "allowed": [["b"], ["a"]]},
     "motors.allowed[0]: no motor named 'b'"),
])
def test_config_errors(motors, msg):
    cfg = json.loads(json.dumps(CFG))
    cfg["motors"] = motors
    with pytest.raises(GearcapError) as e:
        parse_config(cfg)
    assert msg in str(e.value)


@pytest.mark.parametrize("pattern,floor", [("diagonal", None), ("upper", None), ("upper", "cap and floor"),
                                           ("diagonal", "floor only")])
def test_the_bounds_prune_without_losing_the_ranking(pattern, floor, monkeypatch):
    """125 combinations (more than one batch, so the bounds run): the ranking equals every combination
    solved within the limits one by one (the pruning is what is tested here; the solver itself is
    checked against scipy above), with fewer solves than combinations."""
    import gearcap.motors as motors_module

    monkeypatch.setattr(motors_module, "_BATCH", 4)  # small batches: the bounds decide what is solved
    n = 3
    Mm, J, motors, tr = _random_motors(np.random.default_rng(42), n, 5)
    A1 = gearcap.optimize(Mm, J, np.ones(n), pattern).A
    cap = float(np.median(np.abs(A1[A1 != 0]))) / np.sqrt(tr * 1e-3)
    # a floor on the reducers: with it a heavier motor's box is no superset (the heaviest motors' bound
    # does not hold; "floor only" fails when it is used)
    lo = None if floor is None else np.where(np.eye(n, dtype=bool), (0.5 if floor == "cap and floor" else 4.0) * cap, 0.0)
    if floor == "floor only":
        cap = None
    sel = select_motors(Mm, J, pattern, motors, ratio_max=cap, ratio_min=lo, top=5)
    ranked = sorted((x.log_score for x in _every_combination(Mm, J, pattern, motors, ratio_max=cap, ratio_min=lo)),
                    reverse=True)
    np.testing.assert_allclose(sel.log_score, ranked[:5], atol=1e-9)
    assert sel.exhaustive and sel.solves < sel.combinations == 125


def _random_motors(rng, n: int, k: int):
    """A random mechanism (Mm, J), k random motors for it, and trace(Mm)."""
    Mm, J, _ = random_mechanism(rng, n)
    tr = float(np.trace(Mm))
    motors = [dict(name=f"m{i}", rotor_inertia=tr * 10 ** rng.uniform(-4, -2), torque=float(10 ** rng.uniform(-0.3, 0.3)))
              for i in range(k)]
    return Mm, J, motors, tr


def _every_combination(Mm, J, pattern, motors, **limits) -> list:
    """The brute force: every combination of the motors solved within the limits on its own (`bounded_design`)."""
    from gearcap.bounded import bounded_design

    cat = parse_motors(motors)
    out = []
    for combo in itertools.product(range(len(cat)), repeat=Mm.shape[-1]):
        rot = np.array([cat[k].rotor_inertia for k in combo])
        w = np.array([cat[k].w_phi for k in combo])
        out.append(bounded_design(Mm, J, rot, gearcap.optimize(Mm, J, rot, pattern).A, w_phi=w, **limits))
    return out


def test_combinations_with_many_sign_choices_are_solved_a_few_at_a_time():
    """Floors pressed on the couplings (n = 3 "upper", 1.5 times their median): most combinations have two
    sign choices, so a batch holds fewer combinations than `_BATCH` (the runs add up to `_BATCH_RUNS`), and
    the search stops before it has solved all 64 combinations, as one batch of 64 did. The ranking equals
    every combination solved within the limits one by one."""
    n = 3
    Mm, J, motors, _ = _random_motors(np.random.default_rng(7), n, 4)
    A1 = gearcap.optimize(Mm, J, np.full(n, np.median([m["rotor_inertia"] for m in motors])), "upper").A
    off = ~np.eye(n, dtype=bool) & (A1 != 0)
    lo = np.where(off, 1.5 * np.median(np.abs(A1[off])), 0.0)
    sel = select_motors(Mm, J, "upper", motors, ratio_min=lo, top=3)
    every = _every_combination(Mm, J, "upper", motors, ratio_min=lo)
    # most combinations have two sign choices (52 runs; the others' optimum lies within the limits: no run)
    assert sum(x.runs >= 52 for x in every) >= 40
    np.testing.assert_allclose(sel.log_score, sorted((x.log_score for x in every), reverse=True)[:3], atol=1e-9)
    assert sel.exhaustive and sel.solves < sel.combinations == 64


def test_one_joint_against_the_1dof_principle():
    """n = 1: A.C. = tau g / (I_L + I g^2) (eqs. 5-7 with W_phi = tau^2, J = 1), best at g* = sqrt(I_L / I)
    and increasing below it, so with a cap the ratio is min(g*, cap); the ranking follows in closed form."""
    IL, cap = 2.0, 20.0
    motors = [dict(name=f"m{k}", rotor_inertia=I, torque=t) for k, (I, t) in
              enumerate([(1e-3, 1.0), (1e-2, 2.0), (4e-3, 1.3), (2.5e-2, 2.9)])]
    sel = select_motors([[IL]], [[1.0]], "diagonal", motors, ratio_max=cap, top=4)

    def ac(I, t):
        g = min(np.sqrt(IL / I), cap)
        return t * g / (IL + I * g * g)

    want = sorted(((np.log(ac(m["rotor_inertia"], m["torque"])), m["name"]) for m in motors), reverse=True)
    np.testing.assert_allclose(sel.log_score, [w[0] for w in want], rtol=0, atol=1e-12)
    assert [nm[0] for nm in sel.names] == [w[1] for w in want]
    free = select_motors([[IL]], [[1.0]], "diagonal", motors, top=4)  # tau / (2 sqrt(I_L I)): largest tau^2 / I first
    assert [nm[0] for nm in free.names] == [m["name"] for m in sorted(motors, key=lambda m: -m["torque"] ** 2 / m["rotor_inertia"])]


def test_enumerate_chooses_motors_for_the_top_patterns(tmp_path, capsys):
    doc = enumerate_json(tmp_path, capsys, CFG)
    mot = doc["motors"]
    assert [d["pattern_id"] for d in mot["designs"]] == [r["pattern_id"] for r in doc["summary"]["top"]]
    for d in mot["designs"]:
        brute = _brute(MM, JJ, np.asarray(d["pattern"], bool), MOTORS, np.zeros((2, 2)), np.full((2, 2), 80.0), starts=6)
        assert np.log(d["score"]) == pytest.approx(max(brute.values()), abs=1e-8)
    scores = [mot["designs"][k]["score"] for k in mot["order"]]
    assert scores == sorted(scores, reverse=True)
    assert "motors from the candidates" in enumerate_text(capsys, doc["_config_path"])
