"""Configs with several postures: postures_deg / postures_rad (lists or CSV files), stacked matrices,
the [postures] table, and the errors that name the key (and the posture, the CSV line)."""

from __future__ import annotations

import hypothesis.extra.numpy as hnp
import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from gearcap.config import ConfigError, load_config, parse_config
from posture_reference import PLANAR_3R, Q_DEG

def write(tmp_path, text, name="c.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def planar(tmp_path, posture, extra="", name="c.toml"):
    return load_config(write(tmp_path, PLANAR_3R.format(posture=posture, extra=extra), name))


def test_planar_postures_match_single_posture_configs(tmp_path):
    prob = planar(tmp_path, f"postures_deg = {Q_DEG}")
    assert prob.multi_posture and prob.postures == 3 and prob.objective == "mean_log"
    assert prob.Mm.shape == (3, 3, 3) and prob.J.shape == (3, 3, 3) and prob.JtWJ.shape == (3, 3, 3)
    assert prob.posture_names == ["posture 1", "posture 2", "posture 3"] and prob.posture_weights is None
    for k, q in enumerate(Q_DEG):
        one = planar(tmp_path, f"posture_deg = {q}", name=f"one{k}.toml")
        assert not one.multi_posture and one.postures == 1
        np.testing.assert_array_equal(prob.Mm[k], one.Mm)
        np.testing.assert_array_equal(prob.J[k], one.J)
        np.testing.assert_allclose(prob.JtWJ[k], one.JtWJ, rtol=1e-14, atol=0)
    np.testing.assert_allclose(prob.source["postures_rad"], np.deg2rad(Q_DEG), rtol=1e-15)


def test_radians_and_csv_files_give_the_same_postures(tmp_path):
    ref = planar(tmp_path, f"postures_deg = {Q_DEG}")
    rad = planar(tmp_path, f"postures_rad = {np.deg2rad(Q_DEG).tolist()}", name="rad.toml")
    np.testing.assert_allclose(rad.Mm, ref.Mm, rtol=1e-13)
    # no header: n angles per row in joint order; comments and blank lines skipped
    (tmp_path / "plain.csv").write_text("# a trajectory\n" + "\n".join(", ".join(map(str, q)) for q in Q_DEG) + "\n\n")
    plain = planar(tmp_path, 'postures_deg = "plain.csv"', name="plain.toml")
    np.testing.assert_array_equal(plain.Mm, ref.Mm)
    # a header: the joints picked by name, in any column order, other columns (time) ignored
    rows = ["time,joint3,joint1,joint2"] + [f"{0.1 * k},{q[2]},{q[0]},{q[1]}" for k, q in enumerate(Q_DEG)]
    (tmp_path / "named.csv").write_text("\n".join(rows) + "\n")
    named = planar(tmp_path, 'postures_deg = "named.csv"', name="named.toml")
    np.testing.assert_array_equal(named.Mm, ref.Mm)
    np.testing.assert_array_equal(named.J, ref.J)


def test_sampled_postures(tmp_path):
    ranges = [[-90.0, 90.0], [20.0, 160.0], [-160.0, -20.0]]
    prob = planar(tmp_path, f"postures_deg = {{ count = 40, seed = 9, ranges = {ranges} }}")
    q = np.random.default_rng(9).uniform(*np.asarray(ranges).T, size=(40, 3))  # uniform per joint, degrees
    np.testing.assert_array_equal(prob.source["postures_rad"], np.deg2rad(q))
    as_list = planar(tmp_path, f"postures_deg = {[[repr(float(v)) for v in row] for row in q]}".replace("'", ""), name="list.toml")
    np.testing.assert_array_equal(prob.Mm, as_list.Mm)
    other = planar(tmp_path, f"postures_deg = {{ count = 40, seed = 10, ranges = {ranges} }}", name="other.toml")
    assert not np.allclose(other.Mm, prob.Mm)


def test_postures_table(tmp_path):
    prob = planar(tmp_path, f"postures_deg = {Q_DEG}",
                  '[postures]\nnames = ["a", "b", "c"]\nweights = [1.0, 2.0, 3.0]\n')
    assert prob.posture_names == ["a", "b", "c"] and prob.objective == "mean_log"
    np.testing.assert_array_equal(prob.posture_weights, [1.0, 2.0, 3.0])
    worst = planar(tmp_path, f"postures_deg = {Q_DEG}", '[postures]\nobjective = "worst"\n', name="w.toml")
    assert worst.objective == "worst"


def test_matrices_form_stacks_and_round_trip(tmp_path):
    prob = planar(tmp_path, f"postures_deg = {Q_DEG}", '[postures]\nnames = ["a", "b", "c"]\nweights = [1, 1, 2]\n')
    again = parse_config(prob.inputs(), origin="inputs")
    np.testing.assert_array_equal(again.Mm, prob.Mm)
    np.testing.assert_array_equal(again.J, prob.J)
    np.testing.assert_allclose(again.JtWJ, prob.JtWJ, rtol=1e-15)
    assert again.posture_names == ["a", "b", "c"] and again.objective == "mean_log"
    np.testing.assert_array_equal(again.posture_weights, [1, 1, 2])
    # one jtwj shared by every posture of a stacked inertia
    doc = {"mechanism": {"inertia": prob.Mm.tolist(), "jtwj": prob.JtWJ[0].tolist()},
           "motors": {"rotor_inertia": prob.rotor_inertia.tolist()}}
    shared = parse_config(doc)
    assert shared.JtWJ.shape == (3, 3, 3)
    for k in range(3):
        np.testing.assert_array_equal(shared.JtWJ[k], prob.JtWJ[0])


def _err(tmp_path, posture, extra="", files=None):
    for name, text in (files or {}).items():
        (tmp_path / name).write_text(text)
    with pytest.raises(ConfigError) as e:
        planar(tmp_path, posture, extra)
    return str(e.value)


@pytest.mark.parametrize(
    "posture, extra, files, expected",
    [
        (f"posture_deg = [0, 0, 0]\npostures_deg = {Q_DEG}", "", None, "mechanism.planar: give exactly one of"),
        ("postures_deg = [[0, 0, 0], [1, 2]]", "", None, "mechanism.planar.postures_deg[1]: expected 3 numbers (one per joint); got 2"),
        ("postures_deg = []", "", None, "mechanism.planar.postures_deg: expected a list of postures"),
        ("postures_deg = 5", "", None, "mechanism.planar.postures_deg: expected a list of postures"),
        ('postures_deg = "none.csv"', "", None, "mechanism.planar.postures_deg: cannot read"),
        ('postures_deg = "t.csv"', "", {"t.csv": "t,joint1,joint3\n0,1,2\n"},
         "mechanism.planar.postures_deg: t.csv: the header has no column for joint(s) joint2"),
        ('postures_deg = "t.csv"', "", {"t.csv": "joint1,joint2,joint3,joint2\n1,2,3,4\n"},
         "t.csv: the header names column(s) joint2 more than once"),
        ('postures_deg = "t.csv"', "", {"t.csv": "1,2,3\n4,x,6\n"}, "t.csv, line 2: expected a finite number for joint2; got 'x'"),
        ('postures_deg = "t.csv"', "", {"t.csv": "1,2,3\n4,5\n"}, "t.csv, line 2: expected 3 comma-separated values; got 2"),
        ('postures_deg = "t.csv"', "", {"t.csv": "# nothing\n"}, "t.csv: no postures"),
        ('postures_deg = "t.csv"', "", {"t.csv": "joint1,joint2,joint3\n"}, "t.csv: no postures after the header"),
        ("posture_deg = [0, 10, 20]", '[postures]\nobjective = "worst"\n', None, "postures: only with several postures"),
        ("postures_deg = { count = 5 }", "", None,
         "mechanism.planar.postures_deg.ranges: missing: [low, high] per joint (no limits known for joint1, joint2, joint3)"),
        ("postures_deg = { seed = 1, ranges = [[0, 1], [0, 1], [0, 1]] }", "", None,
         "mechanism.planar.postures_deg.count: expected an integer from 1 to 100000"),
        ("postures_deg = { count = 0, ranges = [[0, 1], [0, 1], [0, 1]] }", "", None, "postures_deg.count: expected an integer"),
        ("postures_deg = { count = true, ranges = [[0, 1], [0, 1], [0, 1]] }", "", None, "postures_deg.count: expected an integer"),
        ("postures_deg = { count = 5, seed = -1, ranges = [[0, 1], [0, 1], [0, 1]] }", "", None,
         "postures_deg.seed: expected a non-negative integer; got the number -1"),
        ("postures_deg = { count = 5, ranges = [[0, 1], [0, 1]] }", "", None, "postures_deg.ranges: expected shape (3, 2); got (2, 2)"),
        ("postures_deg = { count = 5, ranges = [[0, 1], [5, 5], [0, 1]] }", "", None,
         "postures_deg.ranges: expected low < high for every joint; joint2 has [5.0, 5.0]"),
        ("postures_deg = { count = 5, ranges = [[0, 1], [0, 1], [0, 1]], how = 1 }", "", None, "postures_deg.how: unknown key"),
        (f"postures_deg = {Q_DEG}", '[postures]\nnames = ["a", "b"]\n', None, "postures.names: expected 3 names; got 2"),
        (f"postures_deg = {Q_DEG}", '[postures]\nweights = [1, 0, 1]\n', None, "postures.weights: expected values > 0; entry 1 is 0"),
        (f"postures_deg = {Q_DEG}", '[postures]\nobjective = "worst"\nweights = [1, 2, 1]\n', None,
         "postures.weights: only used by objective = 'mean_log'"),
        (f"postures_deg = {Q_DEG}", '[postures]\nobjective = "min"\n', None, "postures.objective: expected one of 'mean_log', 'worst'"),
        (f"postures_deg = {Q_DEG}", '[postures]\nspeed = 1\n', None, "postures.speed: unknown key"),
    ],
)
def test_errors_name_the_key(tmp_path, posture, extra, files, expected):
    assert expected in _err(tmp_path, posture, extra, files)


def test_singular_posture_is_named(tmp_path):
    # a stretched-out 2R arm with outputs x, y is singular at q2 = 0: the message names the posture
    text = PLANAR_3R.replace("lengths = [0.4, 0.3, 0.15]", "lengths = [0.4, 0.3]").replace("masses = [4.0, 2.5, 1.0]", "masses = [4.0, 2.5]")
    text = text.replace("com = [0.2, 0.15, 0.06]", "com = [0.2, 0.15]").replace("inertias = [0.06, 0.02, 0.003]", "inertias = [0.06, 0.02]")
    text = text.replace('outputs = ["x", "y", "phi"]', 'outputs = ["x", "y"]').replace("[1.2e-4, 6.0e-5, 2.0e-5]", "[1.2e-4, 6.0e-5]")
    with pytest.raises(ConfigError, match=r"mechanism.planar.postures_deg\[1\]: J\^T W_x J is singular"):
        load_config(write(tmp_path, text.format(posture="postures_deg = [[10, 20], [30, 0]]", extra="")))


def test_matrices_form_errors():
    M = [[2.0, 0.1], [0.1, 1.0]]
    base = {"motors": {"rotor_inertia": [0.1, 0.1]}}
    cases = [
        ({"inertia": M, "jtwj": [M, M]}, "mechanism.jtwj: a list of 2 matrices (one per posture) needs one inertia matrix per posture"),
        ({"inertia": [M, M, M], "jtwj": [M, M]}, "mechanism.jtwj: expected 3 matrices, one per posture"),
        ({"inertia": [M, [[1.0, 2.0], [2.0, 1.0]]], "jtwj": M}, "mechanism.inertia[1]: M_m must be positive definite"),
        ({"inertia": [M, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]], "jtwj": M}, "mechanism.inertia: the matrices differ in shape"),
        ({"inertia": [M, M], "jacobian": [M, [[1.0, 0.0]]]}, "mechanism.jacobian: the matrices differ in shape"),
    ]
    for mech, expected in cases:
        with pytest.raises(ConfigError) as e:
            parse_config({**base, "mechanism": mech})
        assert expected in str(e.value), (mech, str(e.value))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
# angles away from 0 and 180 degrees: a 3R arm with outputs x, y, phi is singular when stretched or folded
@given(q=hnp.arrays(np.float64, st.tuples(st.integers(1, 6), st.just(3)), elements=st.floats(15, 165)),
       order=st.permutations([0, 1, 2]), time_column=st.booleans())
def test_csv_with_any_column_order_equals_the_list(tmp_path, q, order, time_column):
    """A CSV of way points (columns in any order, a time column or not) gives the postures of the list form."""
    names = [f"joint{i + 1}" for i in order]
    header = (["t"] if time_column else []) + names
    rows = [",".join(([f"{0.1 * k!r}"] if time_column else []) + [repr(float(v)) for v in qk[list(order)]]) for k, qk in enumerate(q)]
    (tmp_path / "wp.csv").write_text("\n".join([",".join(header)] + rows) + "\n")
    from_csv = planar(tmp_path, 'postures_deg = "wp.csv"', name="csv.toml")
    from_list = planar(tmp_path, f"postures_deg = {[[repr(float(v)) for v in qk] for qk in q]}".replace("'", ""), name="list.toml")
    np.testing.assert_array_equal(from_csv.Mm, from_list.Mm)
    np.testing.assert_array_equal(from_csv.J, from_list.J)
    np.testing.assert_allclose(from_csv.source["postures_rad"], np.deg2rad(q), rtol=1e-15, atol=0)


_leaf = st.one_of(st.floats(-200, 200), st.integers(-5, 5), st.booleans(), st.text(max_size=3), st.none())
_junk = st.recursive(_leaf, lambda inner: st.lists(inner, max_size=4), max_leaves=20).filter(lambda v: v is not None)


@settings(max_examples=150, deadline=None)
@given(value=st.one_of(_junk, st.dictionaries(st.sampled_from(["count", "seed", "ranges", "other"]),
                                               st.one_of(_junk, st.integers(-3, 50)), max_size=3)),
       key=st.sampled_from(["postures_deg", "postures_rad"]),
       table=st.dictionaries(st.sampled_from(["names", "weights", "objective", "other"]), _junk, max_size=3))
def test_any_postures_value_is_parsed_or_named(value, key, table):
    """Whatever a user writes for the postures: they parse, or a ConfigError names the key, never another error."""
    import tomllib

    data = tomllib.loads(PLANAR_3R.format(posture="", extra=""))
    data["mechanism"]["planar"][key] = value
    if table:
        data["postures"] = table
    try:
        prob = parse_config(data, origin="c.toml")
    except ConfigError as exc:
        assert str(exc).startswith("c.toml: ") and (key in str(exc) or "postures" in str(exc) or "mechanism.planar" in str(exc))
        return
    assert prob.Mm.ndim == 3 and prob.Mm.shape[1:] == (3, 3) and np.all(np.isfinite(prob.Mm))
