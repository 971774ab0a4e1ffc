"""The TOML config: parsing, validation errors that name the key path, patterns, round trips."""

import numpy as np
import pytest

from gearcap.config import ConfigError, load_config, parse_config, parse_pattern

PAPER = """
name = "paper arm"
[units]
inertia = "kg cm^2"
length = "cm"
[mechanism]
inertia = [[958.0, 29.4], [29.4, 107.0]]
jacobian = [[0.0, 16.38], [22.86, 6.91]]
[motors]
rotor_inertia = [0.088, 0.1]
[gearing]
pattern = ["diagonal", "upper"]
as_built = [[104.1171, 0.0], [0.0, -32.6417]]
"""

PLANAR = """
[mechanism.planar]
lengths = [0.4, 0.3, 0.15]
masses = [4.0, 2.5, 1.0]
com = [0.2, 0.15, 0.06]
inertias = [0.06, 0.02, 0.003]
posture_deg = [30.0, 60.0, -45.0]
[motors]
rotor_inertia = [1.2e-4, 6.0e-5, 2.0e-5]
"""


def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_matrices_form(tmp_path):
    prob = load_config(write(tmp_path, PAPER))
    J = np.array([[0.0, 16.38], [22.86, 6.91]])
    np.testing.assert_array_equal(prob.Mm, [[958.0, 29.4], [29.4, 107.0]])
    np.testing.assert_allclose(prob.JtWJ, J.T @ J)
    np.testing.assert_array_equal(prob.rotor_inertia, [0.088, 0.1])
    assert [lab for lab, _ in prob.patterns] == ["diagonal", "upper"]
    np.testing.assert_array_equal(prob.patterns[1][1], [[True, True], [False, True]])
    assert prob.as_built[1, 1] == -32.6417
    assert prob.units["inertia"] == "kg cm^2" and prob.name == "paper arm"


def test_task_weights_and_jtwj_form(tmp_path):
    prob = load_config(write(tmp_path, PAPER + "[task]\nw_x = [2.0, 0.5]\n"))
    J = np.array([[0.0, 16.38], [22.86, 6.91]])
    np.testing.assert_allclose(prob.JtWJ, J.T @ np.diag([2.0, 0.5]) @ J)
    text = PAPER.replace("jacobian = [[0.0, 16.38], [22.86, 6.91]]", "jtwj = [[522.5796, 157.9626], [157.9626, 316.0525]]")
    prob = load_config(write(tmp_path, text))
    assert prob.J is None and prob.JtWJ[0, 1] == 157.9626


def test_planar_degrees_and_radians_agree(tmp_path):
    a = load_config(write(tmp_path, PLANAR, "a.toml"))
    rad = np.deg2rad([30.0, 60.0, -45.0]).tolist()
    b = load_config(write(tmp_path, PLANAR.replace("posture_deg = [30.0, 60.0, -45.0]", f"posture_rad = {rad}"), "b.toml"))
    np.testing.assert_allclose(a.Mm, b.Mm, rtol=1e-13)
    np.testing.assert_allclose(a.J, b.J, rtol=1e-13, atol=1e-15)
    assert a.output_names == ["x", "y", "phi"] and a.kind == "planar"


@pytest.mark.parametrize(
    "edit, key, message",
    [
        (lambda t: "bogus = 1\n" + t, "bogus", "unknown key"),
        (lambda t: t + "bogus = 1\n", "gearing.bogus", "unknown key"),
        (lambda t: t.replace("[motors]", "[motors]\nrotor_inertai = [1, 2]"), "motors.rotor_inertai", "unknown key"),
        (lambda t: t.replace("[[958.0, 29.4], [29.4, 107.0]]", "[[958.0, 29.4, 1.0], [29.4, 107.0, 1.0]]"), "mechanism.inertia", "square"),
        (lambda t: t.replace("[[958.0, 29.4], [29.4, 107.0]]", "[[958.0, 29.4], [29.0, 107.0]]"), "mechanism.inertia", "symmetric"),
        (lambda t: t.replace("[[958.0, 29.4], [29.4, 107.0]]", "[[1.0, 2.0], [2.0, 1.0]]"), "mechanism.inertia", "positive definite"),
        (lambda t: t.replace("[[958.0, 29.4], [29.4, 107.0]]", '"big"'), "mechanism.inertia", "expected a matrix"),
        (lambda t: t.replace("[[0.0, 16.38], [22.86, 6.91]]", "[[0.0, 16.38, 1.0]]"), "mechanism.jacobian", "expected shape"),
        (lambda t: t.replace("[[0.0, 16.38], [22.86, 6.91]]", "[[0.0, 16.38]]"), "mechanism.jacobian", "singular"),
        (lambda t: t.replace("rotor_inertia = [0.088, 0.1]", "rotor_inertia = [0.088]"), "motors.rotor_inertia", "expected 2 numbers"),
        (lambda t: t.replace("rotor_inertia = [0.088, 0.1]", "rotor_inertia = [0.088, -0.1]"), "motors.rotor_inertia", "> 0"),
        (lambda t: t.replace("rotor_inertia = [0.088, 0.1]", 'rotor_inertia = ["a", "b"]'), "motors.rotor_inertia", "list of numbers"),
        (lambda t: t.replace("rotor_inertia = [0.088, 0.1]", ""), "motors.rotor_inertia", "missing"),
        (lambda t: t.replace('["diagonal", "upper"]', '"triangular"'), "gearing.pattern", "pattern name"),
        (lambda t: t.replace('["diagonal", "upper"]', "[[1, 1], [0, 0]]"), "gearing.pattern", "structurally singular"),
        (lambda t: t.replace('["diagonal", "upper"]', "[[1, 2], [0, 1]]"), "gearing.pattern", "only 0 and 1"),
        (lambda t: t.replace('["diagonal", "upper"]', "[[1, 0, 0], [0, 1, 0], [0, 0, 1]]"), "gearing.pattern", "expected shape (2, 2)"),
        (lambda t: t.replace('["diagonal", "upper"]', '["diagonal", [[1, 1], [1]]]'), "gearing.pattern[1]", "0/1 matrix"),
        (lambda t: t.replace("[[104.1171, 0.0], [0.0, -32.6417]]", "[[1.0, 2.0], [2.0, 4.0]]"), "gearing.as_built", "singular"),
        (lambda t: t + "[task]\nw_x = [1.0]\n", "task.w_x", "expected 2 numbers"),
        (lambda t: t + "[plot]\nslice = [[0, 0], [0, 5]]\n", "plot.slice", "outside"),
        (lambda t: t + "[plot]\nformat = 'jpeg'\n", "plot.format", "expected one of"),
        (lambda t: t.replace("[mechanism]", "[mechanism]\nplanar = { lengths = [1.0] }"), "mechanism", "exactly one of"),
        (lambda t: t.replace("name = \"paper arm\"", "name = 3"), "name", "expected a string"),
    ],
)
def test_errors_name_the_key(tmp_path, edit, key, message):
    p = write(tmp_path, edit(PAPER))
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"{p}: {key}: ") or msg.startswith(f"{p}: {key} "), msg
    assert message in msg


@pytest.mark.parametrize(
    "edit, key, message",
    [
        (lambda t: t.replace("masses = [4.0, 2.5, 1.0]", "masses = [4.0, 2.5]"), "mechanism.planar.masses", "expected 3 numbers"),
        (lambda t: t.replace("posture_deg = [30.0, 60.0, -45.0]", ""), "mechanism.planar", "posture_deg"),
        (lambda t: t.replace("posture_deg", "posture_deg = [1.0, 2.0, 3.0]\nposture_rad"), "mechanism.planar", "exactly one"),
        (lambda t: t.replace("com = [0.2, 0.15, 0.06]", "com = [[0.2, 0.0], [0.1]]"), "mechanism.planar.com", "[x, y] pairs"),
        (lambda t: t + "", None, None),
        (lambda t: t.replace("[mechanism.planar]", "[mechanism.planar]\noutputs = ['x']"), "mechanism.planar.outputs", "singular"),
        (lambda t: t.replace("[mechanism.planar]", "[mechanism.planar]\noutputs = ['x', 'q']"), "mechanism.planar.outputs", "subset"),
        (lambda t: t.replace("[mechanism.planar]", "[mechanism.planar]\nlinks = 3"), "mechanism.planar.links", "unknown key"),
    ],
)
def test_planar_errors_name_the_key(tmp_path, edit, key, message):
    p = write(tmp_path, edit(PLANAR))
    if key is None:
        load_config(p)
        return
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: {key}"), msg
    assert message in msg


def test_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "missing.toml")
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_config(write(tmp_path, "[mechanism\ninertia = 1"))
    with pytest.raises(ConfigError, match="mechanism: missing table"):
        load_config(write(tmp_path, "name = 'x'\n"))


def test_pattern_files(tmp_path):
    txt = write(tmp_path, "# upper with a zero\n1 1 0\n0 1 1\n0 0 1\n", "p.txt")
    lab, P = parse_pattern(str(txt), 3)
    assert lab == "p.txt"
    np.testing.assert_array_equal(P, [[1, 1, 0], [0, 1, 1], [0, 0, 1]])
    tml = write(tmp_path, "pattern = [[1, 0, 0], [1, 1, 0], [0, 1, 1]]\n", "p.toml")
    np.testing.assert_array_equal(parse_pattern(str(tml), 3)[1], [[1, 0, 0], [1, 1, 0], [0, 1, 1]])
    lab, P = parse_pattern("lower", 3)
    np.testing.assert_array_equal(P, np.tril(np.ones((3, 3))).astype(bool))
    # every name the Python API knows is a config name too (the cyclic band among them)
    lab, P = parse_pattern("cyclic", 4)
    assert lab == "cyclic"
    np.testing.assert_array_equal(P, [[1, 1, 0, 0], [0, 1, 1, 0], [0, 0, 1, 1], [1, 0, 0, 1]])
    with pytest.raises(ConfigError, match="expected shape"):
        parse_pattern(str(txt), 2)
    # a pattern file given in the config is found relative to the config
    write(tmp_path, "1 1\n0 1\n", "up.txt")
    prob = load_config(write(tmp_path, PAPER.replace('["diagonal", "upper"]', '"up.txt"')))
    assert prob.patterns[0][0] == "up.txt"


def test_inputs_round_trip(tmp_path):
    for text in (PAPER, PLANAR):
        a = load_config(write(tmp_path, text))
        b = parse_config(a.inputs(), origin="roundtrip")
        np.testing.assert_array_equal(a.Mm, b.Mm)
        np.testing.assert_allclose(a.JtWJ, b.JtWJ, rtol=1e-15)
        np.testing.assert_array_equal(a.rotor_inertia, b.rotor_inertia)
        assert [lab for lab, _ in a.patterns] == [lab for lab, _ in b.patterns]
        assert (a.as_built is None) == (b.as_built is None)
