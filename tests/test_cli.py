"""The command line: evaluate / optimize / paper, JSON, result files, plots, exit codes, examples."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import gearcap
from gearcap.cli import main
from gearcap.report import read_result

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
needs_optimizer = pytest.mark.skipif(not hasattr(gearcap, "optimize"), reason="gearcap.optimize (optimizer issue) not available")

MM = np.array([[958.0, 29.4], [29.4, 107.0]])
J = np.array([[0.0, 16.38], [22.86, 6.91]])
ROT = np.array([0.088, 0.1])


def ac_eq14(Mm, JtWJ, rot, A):
    M = Mm + A @ np.diag(rot) @ A.T
    return np.sqrt(np.linalg.det(JtWJ) * np.linalg.det(A) ** 2) / np.linalg.det(M)


def run_json(capsys, *argv):
    assert main(list(argv) + ["--json"]) == 0
    return json.loads(capsys.readouterr().out)


def test_version_and_paper_unchanged(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"gearcap {gearcap.__version__}"
    assert main(["paper"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("Chen & Tsai, Section VII")
    assert "A.C. gearcap 3.13006" in out and "beats the individual drive by 0.21" in out
    doc = run_json(capsys, "paper")
    assert [r["name"] for r in doc["examples"]] == ["individual joint drive", "gear-coupled"]


@needs_optimizer
def test_optimize_without_config_is_the_papers_table1(capsys):
    doc = run_json(capsys, "optimize")
    d = {x["label"]: x for x in doc["results"]["designs"]}
    assert set(d) == {"diagonal", "upper"}
    # ERRATA.md: 3.1234358 (eq. 52) and 3.130062 (eq. 55, the bound)
    m1, m2, m3 = MM[0, 0], MM[0, 1], MM[1, 1]
    rho = m1 * m3 - m2**2
    JtJ = J.T @ J
    detj = np.linalg.det(JtJ)
    ac52 = np.sqrt(detj) / (2 * np.sqrt(ROT.prod()) * (np.sqrt(rho) + np.sqrt(m1 * m3)))
    ac55 = 0.25 * np.sqrt(detj / (ROT.prod() * rho))
    assert d["diagonal"]["ac"] == pytest.approx(ac52, rel=1e-9)
    assert d["upper"]["ac"] == pytest.approx(ac55, rel=1e-9)
    assert doc["results"]["bound"] == pytest.approx(ac55, rel=1e-12)
    assert round(d["diagonal"]["ac"], 5) == 3.12344 and round(d["upper"]["ac"], 6) == 3.130062
    A = np.array(d["upper"]["A"])
    np.testing.assert_allclose(A, [[103.896904, 8.987842], [0, 32.710854]], rtol=1e-7)
    assert d["upper"]["attains_bound"] is True
    assert doc["results"]["designs"][doc["results"]["best"]]["label"] == "upper"
    capsys.readouterr()
    assert main(["optimize"]) == 0
    out = capsys.readouterr().out
    assert "3.13006" in out and "attains bound" in out and "kg cm^2" in out


@needs_optimizer
def test_evaluate_paper_example(capsys):
    doc = run_json(capsys, "evaluate", str(EXAMPLES / "paper_2dof.toml"))
    r = doc["results"]
    A_built = np.array([[104.1171, 0.0], [0.0, -32.6417]])
    assert r["as_built"]["ac"] == pytest.approx(ac_eq14(MM, J.T @ J, ROT, A_built), rel=1e-12)
    own = r["designs"][r["own_pattern"]]
    assert own["label"] == "as-built pattern" and own["pattern"] == [[1, 0], [0, 1]]
    assert own["ac"] >= r["as_built"]["ac"] * (1 - 1e-12)  # printed ratios are near-optimal for their pattern
    best = r["designs"][r["best"]]
    assert best["ac"] == pytest.approx(r["bound"], rel=1e-9)
    assert r["gain_best_pattern"] == pytest.approx(best["ac"] / r["as_built"]["ac"] - 1)
    # own pattern (= diagonal) first, then the other named patterns; the config's patterns are duplicates
    assert [x["label"] for x in r["designs"]] == ["as-built pattern", "upper", "lower", "full"]


@needs_optimizer
def test_out_file_is_complete_and_can_be_rerun(tmp_path, capsys):
    out = tmp_path / "res" / "paper.json"
    assert main(["optimize", str(EXAMPLES / "planar_3r.toml"), "--out", str(out), "--pattern", "diagonal", "--pattern", "upper"]) == 0
    capsys.readouterr()
    doc = read_result(out)
    assert doc["gearcap_version"] == gearcap.__version__
    assert "unit-agnostic" in doc["units_note"] and "kg m^2" in doc["units_note"]
    assert doc["inputs"]["mechanism"]["inertia"] and doc["inputs"]["motors"]["rotor_inertia"]
    assert doc["source"]["kind"] == "planar"
    again = run_json(capsys, "optimize", str(out))
    for a, b in zip(doc["results"]["designs"], again["results"]["designs"]):
        assert a["label"] == b["label"]
        assert b["ac"] == pytest.approx(a["ac"], rel=1e-9)
    assert again["results"]["bound"] == pytest.approx(doc["results"]["bound"], rel=1e-14)
    # each design's A.C. is what eq. (14) gives for its A
    Mm = np.array(doc["inputs"]["mechanism"]["inertia"])
    Jm = np.array(doc["inputs"]["mechanism"]["jacobian"])
    for d in doc["results"]["designs"]:
        assert d["ac"] == pytest.approx(ac_eq14(Mm, Jm.T @ Jm, np.array(doc["inputs"]["motors"]["rotor_inertia"]), np.array(d["A"])), rel=1e-9)


@needs_optimizer
def test_cyclic_pattern_by_name_round_trips(tmp_path, capsys):
    # --pattern cyclic on the paper's arm (n = 2: the band is the full pattern) and in a result
    # file: written by name, re-run to the same A.C., which is eq. (14) of the design's A
    out = tmp_path / "r.json"
    pfile = tmp_path / "coupled.txt"
    pfile.write_text("1 1\n0 1\n")
    doc = run_json(capsys, "optimize", "--pattern", "cyclic", "--pattern", "diagonal", "--pattern", str(pfile),
                   "--out", str(out))
    labels = [d["label"] for d in doc["results"]["designs"]]
    assert labels[0].endswith("cyclic") and labels[1].endswith("diagonal") and labels[2].endswith("coupled.txt")
    # what was studied is what the file's inputs say (a pattern file inlined as its matrix)
    assert json.loads(out.read_text())["inputs"]["gearing"]["pattern"] == ["cyclic", "diagonal", [[1, 1], [0, 1]]]
    again = run_json(capsys, "optimize", str(out))
    Mm = np.array(doc["inputs"]["mechanism"]["inertia"])
    Jm = np.array(doc["inputs"]["mechanism"]["jacobian"])
    rot = np.array(doc["inputs"]["motors"]["rotor_inertia"])
    for a, b in zip(doc["results"]["designs"], again["results"]["designs"]):
        assert b["ac"] == pytest.approx(a["ac"], rel=1e-12)
        assert a["ac"] == pytest.approx(ac_eq14(Mm, Jm.T @ Jm, rot, np.array(a["A"])), rel=1e-9)
    # the full pattern attains the bound (n = 2: contains a full triangle)
    assert doc["results"]["designs"][0]["ratio"] == pytest.approx(1.0, rel=1e-9)


@needs_optimizer
def test_pattern_file_and_plots(tmp_path, capsys):
    pytest.importorskip("matplotlib")
    pfile = tmp_path / "coupled.txt"
    pfile.write_text("1 1\n0 1\n")
    plots = tmp_path / "plots"
    doc = run_json(capsys, "optimize", "--pattern", str(pfile), "--plot", str(plots), "--format", "svg")
    assert doc["results"]["designs"][0]["label"] == "coupled.txt"
    names = sorted(p.name for p in plots.iterdir())
    assert names == ["acceleration_ellipse.svg", "capacity_slice.svg", "fig2b_inertia_match.svg"]
    assert all((plots / n).stat().st_size > 1000 for n in names)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["optimize", "missing.toml"], "missing.toml: no such file"),
        (["optimize", "--pattern", "zigzag"], "--pattern: expected a pattern name"),
        (["optimize", "--pattern", "{bad}"], "--pattern"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, message, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("gearcap: error: ") and message in err
    assert "Traceback" not in err


def test_config_errors_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[mechanism]\ninertia = [[1.0, 2.0], [2.0, 1.0]]\njtwj = [[1.0, 0.0], [0.0, 1.0]]\n[motors]\nrotor_inertia = [1.0, 1.0]\n")
    assert main(["evaluate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"gearcap: error: {bad}: mechanism.inertia: M_m must be positive definite; smallest eigenvalue -1"
    with pytest.raises(gearcap.GearcapError):
        main(["evaluate", str(bad), "--debug"])


@needs_optimizer
def test_evaluate_needs_an_as_built_design(tmp_path, capsys):
    c = tmp_path / "c.toml"
    c.write_text((EXAMPLES / "paper_2dof.toml").read_text().split("as_built")[0])
    assert main(["evaluate", str(c)]) == 2
    assert "as-built structure matrix" in capsys.readouterr().err


def test_console_script_exit_code_and_no_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("nonsense = true\n")
    p = subprocess.run([sys.executable, "-m", "gearcap", "optimize", str(bad)], capture_output=True, text=True)
    assert p.returncode == 2
    assert p.stderr.strip() == f"gearcap: error: {bad}: nonsense: unknown key (expected one of: gearing, mechanism, motors, name, plot, postures, task, units)"
    p = subprocess.run([sys.executable, "-m", "gearcap", "--debug", "optimize", str(bad)], capture_output=True, text=True)
    assert p.returncode != 0 and "Traceback" in p.stderr


def _example_ready(name):
    if name == "pr2_arm":
        pytest.importorskip("pinocchio")
        from gearcap.models.urdf import example_robot_data_dir

        try:
            example_robot_data_dir()
        except gearcap.GearcapError:
            pytest.skip("example-robot-data is not installed")


@needs_optimizer
@pytest.mark.parametrize("name", ["paper_2dof", "planar_3r", "planar_3r_motors", "pr2_arm"])
def test_examples_run(name, capsys):
    _example_ready(name)
    doc = run_json(capsys, "evaluate", str(EXAMPLES / f"{name}.toml"))
    r = doc["results"]
    assert r["as_built"] is not None and 0 < r["as_built"]["ratio"] <= 1 + 1e-12
    assert all(0 < d["ratio"] <= 1 + 1e-9 for d in r["designs"])
    assert r["designs"][r["best"]]["ratio"] == pytest.approx(1.0, abs=1e-6)  # full/upper patterns attain eq. (42)
    assert main(["evaluate", str(EXAMPLES / f"{name}.toml")]) == 0
    assert "bound of eq. (42)" in capsys.readouterr().out


@needs_optimizer
def test_motors_example_beats_the_torque_squared_over_inertia_rule(capsys):
    """The example's 60:1 cap makes the light motors' ideal ratios unreachable: the chosen set beats each
    line's largest tau^2 / I (read off the file here), and its designs respect the cap."""
    from gearcap.config import tomllib  # tomllib, or tomli before Python 3.11

    cfg = tomllib.loads((EXAMPLES / "planar_3r_motors.toml").read_text())
    cands = {m["name"]: m for m in cfg["motors"]["candidates"]}
    rule = [max(line, key=lambda k: cands[k]["torque"] ** 2 / cands[k]["rotor_inertia"]) for line in cfg["motors"]["allowed"]]
    doc = run_json(capsys, "optimize", str(EXAMPLES / "planar_3r_motors.toml"))
    for d in doc["results"]["motors"]["designs"]:
        assert d["rule"] == rule
        assert d["gain_over_rule"] > 0.05 and d["motors"] != rule
        assert np.all(np.abs(np.array(d["A"])) <= 60 * (1 + 1e-12))


def test_pr2_example_as_built_has_the_wrist_differential():
    _example_ready("pr2_arm")
    from gearcap.config import load_config

    prob = load_config(EXAMPLES / "pr2_arm.toml")
    A = prob.as_built
    assert A.shape == (6, 6)
    assert np.count_nonzero(A[4:, 4:]) == 4 and np.count_nonzero(A) == 8  # 4 simple + one 2x2 differential block
    assert prob.actuator_names[4:] == ["r_wrist_r_motor", "r_wrist_l_motor"]


@needs_optimizer
def test_optimize_command_takes_the_thorough_search(tmp_path, capsys):
    """A pinned mechanism whose better maximum the default search misses (tests/test_thorough.py):
    the designer's command reports the better one."""
    case = json.loads((Path(__file__).parent / "data" / "sparse_miss_n6.json").read_text())
    Mm, rot, P = np.array(case["Mm"]), np.array(case["rotor_inertia"]), np.array(case["pattern"], dtype=bool)
    cfg = tmp_path / "sparse.toml"
    rows = lambda m: "[" + ", ".join("[" + ", ".join(repr(float(v)) for v in r) + "]" for r in m) + "]"
    cfg.write_text(f"[mechanism]\ninertia = {rows(Mm)}\njtwj = {rows(np.eye(6))}\n\n"
                   f"[motors]\nrotor_inertia = [{', '.join(repr(float(v)) for v in rot)}]\n")
    pfile = tmp_path / "sparse.txt"
    pfile.write_text("\n".join(" ".join(str(int(v)) for v in r) for r in P) + "\n")
    doc = run_json(capsys, "optimize", str(cfg), "--pattern", str(pfile))
    assert doc["results"]["search"] == "thorough"
    (design,) = doc["results"]["designs"]
    default = gearcap.optimize(Mm, np.eye(6), rot, P)
    thorough = gearcap.optimize(Mm, np.eye(6), rot, P, thorough=True)
    assert float(thorough.log_ac) > float(default.log_ac) + 1e-7
    assert design["ac"] == pytest.approx(float(thorough.ac), rel=1e-12)


def test_result_file_from_a_newer_gearcap_is_refused(tmp_path):
    from gearcap.report import RESULT_FORMAT

    f = tmp_path / "new.json"
    f.write_text(json.dumps({"gearcap_version": "9.0", "format": RESULT_FORMAT + 1, "inputs": {}, "results": {}}))
    with pytest.raises(gearcap.GearcapError, match=f"result format {RESULT_FORMAT + 1} is newer than this gearcap understands"):
        read_result(f)
    f.write_text(json.dumps({"gearcap_version": "0.1", "format": 2, "inputs": {}, "results": {}}))
    assert read_result(f)["format"] == 2  # several postures: this gearcap reads it
