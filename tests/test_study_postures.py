"""`gearcap optimize / evaluate / enumerate` on a config with several postures: one design for all.

Checked against independent computations: each posture's matrices from single-posture configs,
eq. (14) and eq. (42) in numpy, the optimum from scipy (posture_reference.Reference), and each
posture's own optimum from `gearcap optimize` on that posture's single-posture config.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gearcap.config import load_config
from gearcap.report import analyze
from posture_reference import PLANAR_3R, Q_DEG, Reference, log_ac_np, log_bound_np

GEARING = """
[gearing]
pattern = ["diagonal", "upper", [[1, 1, 0], [0, 1, 1], [1, 0, 1]]]
as_built = [[100.0, 0.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 50.0]]
"""
PATTERNS = [np.eye(3, dtype=bool), np.triu(np.ones((3, 3), bool)), np.array([[1, 1, 0], [0, 1, 1], [1, 0, 1]], bool)]


def _write(tmp_path, posture=f"postures_deg = {Q_DEG}", extra="", name="robot.toml"):
    p = tmp_path / name
    p.write_text(PLANAR_3R.format(posture=posture, extra=GEARING + extra))
    return p


def _singles(tmp_path):
    """Each posture as its own single-posture config (the independent route to its matrices)."""
    return [_write(tmp_path, f"posture_deg = {q}", name=f"posture{k}.toml") for k, q in enumerate(Q_DEG)]


def _stack(tmp_path):
    ps = [load_config(p) for p in _singles(tmp_path)]
    return np.stack([p.Mm for p in ps]), np.stack([p.JtWJ for p in ps]), ps[0].rotor_inertia


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "gearcap", *map(str, args)], capture_output=True, text=True, timeout=300)


def _score(lac, objective, w=None):
    """log of the score from per-posture log values (log A.C., or log A.C./bound for worst_ratio)."""
    w = np.ones(len(lac)) if w is None else np.asarray(w, float)
    return np.min(lac) if objective in ("worst", "worst_ratio") else float(w @ lac / w.sum())


@pytest.mark.parametrize("objective", ["mean_log", "worst", "worst_ratio"])
def test_designs_against_numpy_and_scipy(tmp_path, objective):
    prob = load_config(_write(tmp_path, extra=f'[postures]\nobjective = "{objective}"\n'))
    res = analyze(prob, "optimize")["results"]
    Mm, J, rot = _stack(tmp_path)
    lb = log_bound_np(Mm, J, rot)
    np.testing.assert_allclose(res["log_bound"], lb, rtol=1e-12)
    assert [d["label"] for d in res["designs"]] == ["diagonal", "upper", "custom"]
    for d, P in zip(res["designs"], PATTERNS):
        A = np.asarray(d["A"])
        assert np.all((A != 0) <= P)  # only free entries are non-zero
        lac = log_ac_np(Mm, J, rot, A)  # eq. (14) of the reported A at each posture
        np.testing.assert_allclose(d["log_ac"], lac, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(d["ratio"], np.exp(lac - lb), rtol=1e-11)
        assert d["worst_posture"] == int(np.argmin(lac - lb))
        assert np.isclose(np.log(d["score"]), _score(lac - (lb if objective == "worst_ratio" else 0), objective),
                          rtol=1e-13, atol=1e-13)
        # the optimum over postures from scipy, found independently (for the ratio: with J_k := M_m,k,
        # log A.C._k is log A.C._k / bound_k plus a constant of k)
        ref = Reference(Mm, Mm if objective == "worst_ratio" else J, rot, P)
        best_mean, v = ref.mean_log(seed=3)
        if objective == "mean_log":
            best = best_mean
        else:
            vx = ref.worst(seed=3, extra=[v])[1]
            best = np.min(log_ac_np(Mm, J, rot, ref.A(vx)) - (lb if objective == "worst_ratio" else 0))
        assert np.log(d["score"]) >= best - 1e-9 * max(1.0, abs(best)), (d["label"], np.log(d["score"]), best)
        assert d["converged"]
    # the full triangle is best by the score; the simplest of tied designs would be named
    assert res["best"] == 1


def test_compromise_against_each_postures_own_optimum(tmp_path):
    prob = load_config(_write(tmp_path))
    res = analyze(prob, "optimize")["results"]
    Mm, J, rot = _stack(tmp_path)
    singles = [json.loads(_cli("optimize", p, "--json").stdout)["results"] for p in _singles(tmp_path)]
    for i, d in enumerate(res["designs"]):
        own = np.array([s["designs"][i]["ac"] for s in singles])  # gearcap optimize at that posture alone
        np.testing.assert_allclose(d["own_optimum_ac"], own, rtol=1e-9)
        np.testing.assert_allclose(d["share_of_own_optimum"], np.asarray(d["ac"]) / own, rtol=1e-9)
        assert np.all(np.asarray(d["share_of_own_optimum"]) <= 1 + 1e-9)
        # the design for all postures beats applying any one posture's own optimum everywhere
        for s in singles:
            lac = log_ac_np(Mm, J, rot, np.asarray(s["designs"][i]["A"]))
            assert np.log(d["score"]) >= _score(lac, "mean_log") - 1e-12
    # the upper triangle attains the bound at each posture alone: its own optimum is the bound
    np.testing.assert_allclose(res["designs"][1]["own_optimum_ac"], res["bound"], rtol=1e-9)


def test_weights_move_the_design_toward_the_heavy_posture(tmp_path):
    plain = analyze(load_config(_write(tmp_path)), "optimize")["results"]
    heavy = analyze(load_config(_write(tmp_path, extra="[postures]\nweights = [1.0, 1.0, 20.0]\n", name="w.toml")),
                    "optimize")["results"]
    Mm, J, rot = _stack(tmp_path)
    for d0, d1, P in zip(plain["designs"], heavy["designs"], PATTERNS):
        # at the optimum of a weighted sum, raising one weight cannot lower that posture's value
        assert d1["log_ac"][2] >= d0["log_ac"][2] - 1e-12
        assert d1["log_ac"][2] > d0["log_ac"][2] + 1e-6 or d0["ratio"][2] > 1 - 1e-9
        ref = Reference(Mm, J, rot, P, weights=[1.0, 1.0, 20.0])
        best, _ = ref.mean_log(seed=5)
        assert np.log(d1["score"]) >= best - 1e-9 * max(1.0, abs(best))
        assert np.isclose(np.log(d1["score"]), _score(np.asarray(d1["log_ac"]), "mean_log", [1, 1, 20]), rtol=1e-13)


def test_worst_raises_the_smallest_capacity(tmp_path):
    mean = analyze(load_config(_write(tmp_path)), "optimize")["results"]
    worst = analyze(load_config(_write(tmp_path, extra='[postures]\nobjective = "worst"\n', name="w.toml")), "optimize")["results"]
    for dm, dw in zip(mean["designs"], worst["designs"]):
        assert min(dw["log_ac"]) >= min(dm["log_ac"]) - 1e-12
        assert np.mean(dm["log_ac"]) >= np.mean(dw["log_ac"]) - 1e-12


def test_evaluate_result_file_and_rerun(tmp_path):
    cfg = _write(tmp_path, extra='[postures]\nnames = ["reach", "up", "folded"]\n')
    out = tmp_path / "r.json"
    p = _cli("evaluate", cfg, "--out", out)
    assert p.returncode == 0, p.stderr
    assert "A.C./bound at each posture" in p.stdout and "folded" in p.stdout
    doc = json.loads(out.read_text())
    r = doc["results"]
    assert doc["inputs"]["postures"] == {"names": ["reach", "up", "folded"], "objective": "mean_log"}
    assert doc["format"] == 2  # per-posture lists: gearcap versions without several postures refuse it
    assert json.loads(_cli("evaluate", _singles(tmp_path)[0], "--json").stdout)["format"] == 1
    Mm, J, rot = _stack(tmp_path)
    A0 = np.array([[100.0, 0, 0], [0, 100.0, 0], [0, 0, 50.0]])
    np.testing.assert_allclose(r["as_built"]["log_ac"], log_ac_np(Mm, J, rot, A0), rtol=1e-12)
    assert np.isclose(r["gain_own_pattern"], r["designs"][0]["score"] / r["as_built"]["score"] - 1, rtol=1e-12)
    again = json.loads(_cli("evaluate", out, "--json").stdout)["results"]
    for a, b in zip(r["designs"], again["designs"]):
        assert a["label"] == b["label"]
        np.testing.assert_allclose(b["log_ac"], a["log_ac"], rtol=1e-12)


def test_objective_flag(tmp_path):
    cfg = _write(tmp_path, extra="[postures]\nweights = [1.0, 2.0, 3.0]\n")
    doc = json.loads(_cli("optimize", cfg, "--objective", "worst", "--pattern", "diagonal", "--json").stdout)
    r = doc["results"]
    assert r["postures"]["objective"] == "worst" and r["postures"]["weights"] is None
    assert any("ignores postures.weights" in n for n in doc["notes"])
    assert np.isclose(r["designs"][0]["score"], min(r["designs"][0]["ac"]), rtol=1e-12)
    doc = json.loads(_cli("optimize", cfg, "--objective", "worst_ratio", "--pattern", "diagonal", "--json").stdout)
    r = doc["results"]
    assert r["postures"]["score"] == "smallest A.C./bound" and any("ignores postures.weights" in n for n in doc["notes"])
    assert np.isclose(r["designs"][0]["score"], min(r["designs"][0]["ratio"]), rtol=1e-12)
    one = _cli("optimize", _write(tmp_path, f"posture_deg = {Q_DEG[0]}", name="one.toml"), "--objective", "worst")
    assert one.returncode == 2 and "--objective: needs a config with several postures" in one.stderr


def test_plot_shows_each_designs_ratios(tmp_path):
    pytest.importorskip("matplotlib")
    from gearcap.plots import fig_capacity_slice, fig_posture_ratios, posture_score

    cfg = _write(tmp_path)
    p = _cli("optimize", cfg, "--plot", tmp_path / "plots")
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "plots" / "posture_ratios.png").stat().st_size > 0
    assert (tmp_path / "plots" / "capacity_slice.png").stat().st_size > 0
    prob = load_config(cfg)
    result = analyze(prob, "optimize")
    fig = fig_posture_ratios(result)
    lines = {ln.get_gid(): ln for ax in fig.axes for ln in ax.get_lines() if ln.get_gid()}
    for k, d in enumerate(result["results"]["designs"]):
        np.testing.assert_allclose(lines[f"design{k}"].get_ydata(), d["ratio"])
    # the slice shows the score over the postures: numpy's at sampled grid points, never above the optimum
    best = result["results"]["designs"][result["results"]["best"]]
    A = np.asarray(best["A"])
    sl = fig_capacity_slice(prob.Mm, prob.JtWJ, prob.rotor_inertia, A, npts=9, value=posture_score(prob), value_name="score")
    (e1, e2), Z = sl.gearcap_data["entries"], sl.gearcap_data["ac"]
    Mm, J, rot = _stack(tmp_path)
    for i, j in [(0, 0), (4, 4), (8, 2), (3, 7)]:
        B = A.copy()
        B[e1], B[e2] = np.sign(A[e1]) * sl.gearcap_data["x"][j], np.sign(A[e2]) * sl.gearcap_data["y"][i]
        assert np.isclose(np.log(Z[i, j]), np.mean(log_ac_np(Mm, J, rot, B)), rtol=1e-12)
    assert np.max(Z) <= best["score"] * (1 + 1e-9)


def test_plots_with_a_catalog_and_the_ellipse_at_the_worst_posture(tmp_path):
    """With several postures and a catalog: the ratios chart has the catalog design's line (its A.C./bound
    per posture, numpy), and the ellipse of eq. (13) is drawn at the best design's worst posture."""
    pytest.importorskip("matplotlib")
    from gearcap.plots import write_plots

    cfg = _write(tmp_path, extra="catalog = [10, 20, 30, 50, 70, 100, 150]\n")
    prob = load_config(cfg)
    result = analyze(prob, "optimize")
    r = result["results"]
    cat = r["catalog"]["designs"][r["best"]]
    Mm, J, rot = _stack(tmp_path)
    Ac = np.asarray(cat["A"])
    np.testing.assert_allclose(cat["ratio"], np.exp(log_ac_np(Mm, J, rot, Ac) - log_bound_np(Mm, J, rot)), rtol=1e-10)
    import matplotlib.pyplot as plt

    orig = plt.Figure.savefig
    figs = {}

    def keep(self, path, *a, **kw):
        figs[Path(path).stem] = self
        return orig(self, path, *a, **kw)

    plt.Figure.savefig = keep
    try:
        paths = write_plots(prob, result, tmp_path / "plots")
    finally:
        plt.Figure.savefig = orig
    assert {p.stem for p in paths} == {"posture_ratios", "capacity_slice", "acceleration_ellipse"}
    line = next(ln for ax in figs["posture_ratios"].axes for ln in ax.get_lines() if ln.get_gid() == "catalog")
    np.testing.assert_allclose(line.get_ydata(), cat["ratio"])
    best = r["designs"][r["best"]]
    w = best["worst_posture"]
    fig = figs["acceleration_ellipse"]
    assert prob.posture_names[w] in fig._suptitle.get_text()
    # the optimal design's ellipse in the (x, y) plane: its farthest point is the largest singular value of
    # the xy rows of J_w (M_m,w + A D A^T)^-1 A, with J_w from the posture's own single config
    Jw = load_config(_singles(tmp_path)[w]).J
    A = np.asarray(best["A"])
    E = Jw @ np.linalg.solve(Mm[w] + (A * rot) @ A.T, A)
    ln = next(ln for ln in fig.axes[0].get_lines() if ln.get_gid() == f"optimal, {best['label']}")
    radius = np.max(np.hypot(*ln.get_data()))
    assert radius == pytest.approx(np.linalg.svd(E[[0, 1]], compute_uv=False)[0], rel=1e-4)
    assert any(ln.get_gid() == f"catalog, {best['label']}" for ln in fig.axes[0].get_lines())


def test_enumerate_ranks_one_design_for_all_postures(tmp_path):
    cfg = _write(tmp_path, extra="[postures]\nweights = [1.0, 1.0, 20.0]\n")
    a = _cli("enumerate", cfg, "--family", "upper", "--json", "--top", "8")
    b = _cli("enumerate", cfg, "--family", "upper", "--json", "--top", "8", "--out", tmp_path / "e.csv")
    assert a.returncode == 0 and b.returncode == 0, a.stderr + b.stderr
    ta, tb = (json.loads(x.stdout)["summary"]["top"] for x in (a, b))
    # a result file ranks with the config's weights too
    assert [r["pattern_id"] for r in ta] == [r["pattern_id"] for r in tb]
    np.testing.assert_allclose([r["score"] for r in ta], [r["score"] for r in tb], rtol=1e-12)
    Mm, J, rot = _stack(tmp_path)
    for r in ta[:3]:
        P = np.array([c == "1" for c in r["bits"]]).reshape(3, 3)
        best, _ = Reference(Mm, J, rot, P, weights=[1.0, 1.0, 20.0]).mean_log(seed=7)
        assert np.isclose(np.log(r["score"]), best, rtol=0, atol=1e-9 * max(1.0, abs(best))), (r, best)


def test_ur5_trajectory_example(tmp_path):
    pytest.importorskip("pinocchio")
    from gearcap.models.urdf import example_robot_data_dir

    try:
        example_robot_data_dir()
    except Exception:
        pytest.skip("example-robot-data is not installed")
    ex = Path(__file__).resolve().parents[1] / "examples"
    p = _cli("evaluate", ex / "ur5_trajectory.toml", "--json")
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)["results"]
    assert r["postures"]["count"] == 8 and r["postures"]["names"][3] == "pick"
    # each way point as its own single-posture config: the CSV's columns picked by joint name
    lines = [ln for ln in (ex / "ur5_pick_place.csv").read_text().splitlines() if ln and not ln.startswith("#")]
    header = lines[0].split(",")
    assert header[1:] == ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
                          "wrist_3_joint"]
    text = (ex / "ur5_trajectory.toml").read_text()
    text = text[: text.index("[postures]")]
    singles = []
    for k, row in enumerate(lines[1:]):
        q = [float(v) for v in row.split(",")[1:]]
        f = tmp_path / f"wp{k}.toml"
        f.write_text(text.replace('postures_deg = "ur5_pick_place.csv"', f"posture_deg = {q}"))
        singles.append(load_config(f))
    Mm = np.stack([s.Mm for s in singles])
    J = np.stack([s.JtWJ for s in singles])
    rot = singles[0].rotor_inertia
    lb = log_bound_np(Mm, J, rot)
    np.testing.assert_allclose(r["log_bound"], lb, rtol=1e-12)
    np.testing.assert_allclose(r["as_built"]["log_ac"], log_ac_np(Mm, J, rot, 101.0 * np.eye(6)), rtol=1e-12)
    for d in r["designs"]:
        np.testing.assert_allclose(d["log_ac"], log_ac_np(Mm, J, rot, np.asarray(d["A"])), rtol=1e-12)
    # the individual drive over the cycle against scipy; the triangle's own optimum is each bound
    best, _ = Reference(Mm, J, rot, np.eye(6, dtype=bool)).mean_log(seed=11)
    assert np.log(r["designs"][0]["score"]) >= best - 1e-9 * abs(best)
    upper = next(d for d in r["designs"] if d["label"] == "upper")
    np.testing.assert_allclose(upper["own_optimum_ac"], r["bound"], rtol=1e-9)
