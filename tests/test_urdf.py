"""URDF mechanisms (Pinocchio) and URDF <transmission> parsing.

M_m and J are checked against an independent numpy implementation of the URDF kinematics
(homogeneous transforms, geometric Jacobians, sum of link kinetic energies), not Pinocchio's CRBA.
"""

import sys
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from gearcap import GearcapError
from gearcap.config import ConfigError, load_config
from gearcap.models.transmissions import read_transmissions, structure_matrix

TEST_URDF = """<?xml version="1.0"?>
<robot name="three_link">
  <link name="base"/>
  <link name="l1">
    <inertial><origin xyz="0.02 0.01 0.15" rpy="0.1 0.2 0.3"/><mass value="3.0"/>
      <inertia ixx="0.05" ixy="0.002" ixz="-0.001" iyy="0.04" iyz="0.003" izz="0.02"/></inertial>
  </link>
  <link name="l2">
    <inertial><origin xyz="0.2 0.0 0.01" rpy="0 0 0.4"/><mass value="2.0"/>
      <inertia ixx="0.004" ixy="0" ixz="0" iyy="0.03" iyz="0" izz="0.03"/></inertial>
  </link>
  <link name="l3">
    <inertial><origin xyz="0.1 0.02 0.0" rpy="0.3 0 0"/><mass value="1.0"/>
      <inertia ixx="0.002" ixy="0.0001" ixz="0" iyy="0.008" iyz="0" izz="0.009"/></inertial>
  </link>
  <link name="tool"><inertial><origin xyz="0.03 0 0"/><mass value="0.5"/>
      <inertia ixx="0.0005" ixy="0" ixz="0" iyy="0.0005" iyz="0" izz="0.0005"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="10" velocity="2"/></joint>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0 0.05 0.3" rpy="1.5707963 0 0"/><axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="10" velocity="2"/></joint>
  <joint name="j3" type="continuous"><parent link="l2"/><child link="l3"/>
    <origin xyz="0.4 0 0" rpy="0 0.2 0"/><axis xyz="0.6 0 0.8"/></joint>
  <joint name="tool_joint" type="fixed"><parent link="l3"/><child link="tool"/>
    <origin xyz="0.25 0 0" rpy="0 0 0.5"/></joint>
  <transmission name="t1">
    <type>transmission_interface/SimpleTransmission</type>
    <joint name="j1"><hardwareInterface>EffortJointInterface</hardwareInterface></joint>
    <actuator name="m1"><mechanicalReduction>120</mechanicalReduction><motorInertia>2.5e-5</motorInertia></actuator>
  </transmission>
  <transmission name="t23">
    <type>transmission_interface/DifferentialTransmission</type>
    <actuator name="m3"><role>actuator2</role><mechanicalReduction>-40</mechanicalReduction><motorInertia>1e-5</motorInertia></actuator>
    <actuator name="m2"><role>actuator1</role><mechanicalReduction>50</mechanicalReduction><motorInertia>1.5e-5</motorInertia></actuator>
    <joint name="j2"><role>joint1</role><mechanicalReduction>2.0</mechanicalReduction></joint>
    <joint name="j3"><role>joint2</role><mechanicalReduction>1.5</mechanicalReduction></joint>
  </transmission>
</robot>
"""


def _rpy(r, p, y):
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _axis_angle(a, t):
    a = np.asarray(a, float) / np.linalg.norm(a)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(t) * K + (1 - np.cos(t)) * K @ K


def _vec(s, default="0 0 0"):
    return np.array([float(v) for v in (s or default).split()])


class NumpyURDF:
    """Just enough of the URDF semantics for fixed-base serial trees with revolute/continuous/fixed joints."""

    def __init__(self, path):
        root = ET.parse(path).getroot()
        self.links = {}
        for ln in root.findall("link"):
            inert = ln.find("inertial")
            if inert is None:
                self.links[ln.get("name")] = None
                continue
            o = inert.find("origin")
            i = inert.find("inertia")
            g = lambda k: float(i.get(k, 0))
            I = np.array([[g("ixx"), g("ixy"), g("ixz")], [g("ixy"), g("iyy"), g("iyz")], [g("ixz"), g("iyz"), g("izz")]])
            self.links[ln.get("name")] = (float(inert.find("mass").get("value")),
                                          _vec(o.get("xyz") if o is not None else None),
                                          _rpy(*_vec(o.get("rpy") if o is not None else None)), I)
        self.joints = {}
        for j in root.findall("joint"):
            o = j.find("origin")
            ax = j.find("axis")
            self.joints[j.get("name")] = dict(type=j.get("type"), parent=j.find("parent").get("link"),
                                              child=j.find("child").get("link"),
                                              xyz=_vec(o.get("xyz") if o is not None else None),
                                              R=_rpy(*_vec(o.get("rpy") if o is not None else None)),
                                              axis=_vec(ax.get("xyz") if ax is not None else None, "1 0 0"))
        self.parent_joint = {j["child"]: name for name, j in self.joints.items()}

    def chain(self, link):
        out = []
        while link in self.parent_joint:
            jn = self.parent_joint[link]
            out.append(jn)
            link = self.joints[jn]["parent"]
        return out[::-1]

    def pose(self, link, q):
        """World rotation and position of `link`, and the world axis/point of each joint above it."""
        R, p = np.eye(3), np.zeros(3)
        axes = {}
        for jn in self.chain(link):
            j = self.joints[jn]
            p = p + R @ j["xyz"]
            R = R @ j["R"]
            if j["type"] in ("revolute", "continuous"):
                axes[jn] = (R @ (j["axis"] / np.linalg.norm(j["axis"])), p.copy())
                R = R @ _axis_angle(j["axis"], q.get(jn, 0.0))
        return R, p, axes

    def mass_matrix(self, joints, q):
        n = len(joints)
        M = np.zeros((n, n))
        for link, props in self.links.items():
            if props is None:
                continue
            m, c_local, Rc, I = props
            R, p, axes = self.pose(link, q)
            c = p + R @ c_local
            Jv, Jw = np.zeros((3, n)), np.zeros((3, n))
            for k, jn in enumerate(joints):
                if jn in axes:
                    a, o = axes[jn]
                    Jw[:, k] = a
                    Jv[:, k] = np.cross(a, c - o)
            Iw = (R @ Rc) @ I @ (R @ Rc).T
            M += m * Jv.T @ Jv + Jw.T @ Iw @ Jw
        return M

    def point(self, link, q):
        return self.pose(link, q)[1]


@pytest.fixture
def urdf_file(tmp_path):
    p = tmp_path / "three_link.urdf"
    p.write_text(TEST_URDF)
    return p


def _config(tmp_path, urdf, extra=""):
    c = tmp_path / "robot.toml"
    c.write_text(f"""
[mechanism.urdf]
file = "{urdf}"
joints = ["j1", "j2", "j3"]
posture_deg = [20.0, -35.0, 60.0]
end_effector = "tool"
{extra}
""")
    return c


def test_mass_matrix_and_jacobian_match_numpy_kinematics(tmp_path, urdf_file):
    pytest.importorskip("pinocchio")
    prob = load_config(_config(tmp_path, urdf_file))
    q = dict(zip(["j1", "j2", "j3"], np.deg2rad([20.0, -35.0, 60.0])))
    ref = NumpyURDF(urdf_file)
    np.testing.assert_allclose(prob.Mm, ref.mass_matrix(["j1", "j2", "j3"], q), rtol=1e-9, atol=1e-12)
    # J: position rows by central differences of the tool frame origin
    h = 1e-6
    Jfd = np.zeros((3, 3))
    for k, jn in enumerate(["j1", "j2", "j3"]):
        qp, qm = dict(q), dict(q)
        qp[jn] += h
        qm[jn] -= h
        Jfd[:, k] = (ref.point("tool", qp) - ref.point("tool", qm)) / (2 * h)
    np.testing.assert_allclose(prob.J, Jfd, atol=1e-8)
    assert prob.output_names == ["x", "y", "z"]


def test_subchain_is_the_submatrix_with_other_joints_held(tmp_path, urdf_file):
    pytest.importorskip("pinocchio")
    c = tmp_path / "sub.toml"
    c.write_text(f"""
[mechanism.urdf]
file = "{urdf_file}"
joints = ["j2", "j3"]
posture_rad = [0.4, -0.7]
other_joints_deg = {{ j1 = 30.0 }}
end_effector = "tool"
outputs = ["x", "z"]
transmissions = false
[motors]
rotor_inertia = [1e-5, 1e-5]
""")
    prob = load_config(c)
    ref = NumpyURDF(urdf_file)
    q = {"j1": np.deg2rad(30.0), "j2": 0.4, "j3": -0.7}
    np.testing.assert_allclose(prob.Mm, ref.mass_matrix(["j2", "j3"], q), rtol=1e-9, atol=1e-12)
    assert prob.as_built is None


def test_armature_is_zeroed(urdf_file):
    pin = pytest.importorskip("pinocchio")
    from gearcap.models.urdf import load_model, mechanism_matrices

    model = load_model(urdf_file)
    M0, _, _ = mechanism_matrices(model, ["j1", "j2", "j3"], [0.1, 0.2, 0.3], "tool")
    model2 = load_model(urdf_file)
    model2.armature[:] = 7.0  # as if the URDF/MJCF carried reflected rotor inertia
    M1, _, _ = mechanism_matrices(model2, ["j1", "j2", "j3"], [0.1, 0.2, 0.3], "tool")
    np.testing.assert_allclose(M1, M0, rtol=1e-12)
    assert np.all(model2.armature == 0.0)
    assert pin is not None


def test_transmissions_give_the_as_built_structure_matrix(tmp_path, urdf_file):
    trs = read_transmissions(urdf_file)
    ab = structure_matrix(trs, ["j1", "j2", "j3"])
    # ros_control semantics, written out: tau_j2 = 2.0 (50 xi_m2 + (-40) xi_m3), tau_j3 = 1.5 (50 xi_m2 - (-40) xi_m3)
    expected = np.array([[120.0, 0, 0], [0, 2.0 * 50, 2.0 * -40], [0, 1.5 * 50, -1.5 * -40]])
    np.testing.assert_allclose(ab.A, expected)
    assert ab.actuators == ["m1", "m2", "m3"]
    np.testing.assert_allclose(ab.rotor_inertia, [2.5e-5, 1.5e-5, 1e-5])
    # power balance: actuator rates phi' = A^T theta' and tau = A xi give xi . phi' = tau . theta'
    rng = np.random.default_rng(0)
    xi, th = rng.normal(size=3), rng.normal(size=3)
    assert (ab.A.T @ th) @ xi == pytest.approx((ab.A @ xi) @ th)


def test_config_takes_rotors_and_as_built_from_the_urdf(tmp_path, urdf_file):
    pytest.importorskip("pinocchio")
    prob = load_config(_config(tmp_path, urdf_file))
    np.testing.assert_allclose(prob.rotor_inertia, [2.5e-5, 1.5e-5, 1e-5])
    assert prob.as_built is not None and prob.as_built[1, 2] == -80.0
    assert prob.actuator_names == ["m1", "m2", "m3"]


def test_transmission_errors_name_the_joint(tmp_path, urdf_file):
    trs = read_transmissions(urdf_file)
    with pytest.raises(GearcapError, match="also drives j3, which is not in the chosen joints"):
        structure_matrix(trs, ["j1", "j2"])  # half of a differential
    with pytest.raises(GearcapError, match="no <transmission> drives joint"):
        structure_matrix([t for t in trs if t.name != "t1"], ["j1", "j2", "j3"])
    no_tr = tmp_path / "bare.urdf"
    no_tr.write_text(TEST_URDF.replace('<transmission name="t1">', '<transmission name="t1" x="">').replace(
        "transmission_interface/SimpleTransmission", "transmission_interface/FancyTransmission"))
    with pytest.raises(GearcapError, match="unsupported type 'FancyTransmission'"):
        structure_matrix(read_transmissions(no_tr), ["j1", "j2", "j3"])


def test_bad_urdf_keys_name_the_key(tmp_path, urdf_file):
    pytest.importorskip("pinocchio")
    with pytest.raises(ConfigError, match=r"mechanism\.urdf\.end_effector: no link or frame 'nope'"):
        load_config(_write(tmp_path, _config(tmp_path, urdf_file).read_text().replace('"tool"', '"nope"')))
    with pytest.raises(ConfigError, match=r"mechanism\.urdf\.joints: no joint 'j9'"):
        load_config(_write(tmp_path, _config(tmp_path, urdf_file).read_text().replace('"j3"]', '"j9"]')))


def _write(tmp_path, text):
    p = tmp_path / "edited.toml"
    p.write_text(text)
    return p


def test_missing_pinocchio_names_the_extra(tmp_path, urdf_file, monkeypatch):
    monkeypatch.setitem(sys.modules, "pinocchio", None)  # import pinocchio -> ImportError
    with pytest.raises(ConfigError, match=r"pip install 'gearcap\[urdf\]'"):
        load_config(_config(tmp_path, urdf_file))


def _erd():
    from gearcap.models.urdf import example_robot_data_dir

    try:
        return example_robot_data_dir()
    except Exception:
        pytest.skip("example-robot-data is not installed")


def test_ur5_from_example_robot_data_matches_numpy(tmp_path):
    pytest.importorskip("pinocchio")
    root = _erd()
    urdf = root / "ur_description/urdf/ur5_robot.urdf"
    joints = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
    qdeg = [10.0, -50.0, 70.0, -40.0, 80.0, 20.0]
    c = _write(tmp_path, f"""
[mechanism.urdf]
example_robot_data = "ur_description/urdf/ur5_robot.urdf"
joints = {joints!r}
posture_deg = {qdeg!r}
end_effector = "tool0"
[motors]
rotor_inertia = [1e-5, 1e-5, 1e-5, 5e-6, 5e-6, 5e-6]
""".replace("'", '"'))
    prob = load_config(c)
    ref = NumpyURDF(urdf)
    q = dict(zip(joints, np.deg2rad(qdeg)))
    np.testing.assert_allclose(prob.Mm, ref.mass_matrix(joints, q), rtol=1e-8, atol=1e-10)
    assert prob.J.shape == (6, 6)
    np.testing.assert_allclose(prob.as_built, np.eye(6))  # the UR5 URDF declares reductions of 1


def test_pr2_wrist_transmission_matches_pr2_velocity_equations():
    root = _erd()
    trs = read_transmissions(root / "pr2_description/urdf/pr2.urdf")
    ab = structure_matrix(trs, ["r_wrist_flex_joint", "r_wrist_roll_joint"])
    wrist = next(t for t in trs if t.name == "r_wrist_trans")
    assert wrist.kind == "wrist" and ab.actuators == ["r_wrist_r_motor", "r_wrist_l_motor"]
    n_r = n_l = 60.1714285714
    n_f, n_roll = -1.0, 1.0
    # pr2_mechanism_model WristTransmission::propagatePosition, actuator rates -> joint rates
    rng = np.random.default_rng(1)
    phi_r, phi_l = rng.normal(size=2)
    flex = (phi_r / n_r - phi_l / n_l) / (2 * n_f)
    roll = (-phi_r / n_r - phi_l / n_l) / (2 * n_roll)
    # gearcap: phi' = A^T theta'
    np.testing.assert_allclose(ab.A.T @ [flex, roll], [phi_r, phi_l], rtol=1e-12)


def test_postures_from_a_trajectory_csv_match_numpy_kinematics(tmp_path, urdf_file):
    # a designer's trajectory: a CSV with a time column and the joints in another order
    pytest.importorskip("pinocchio")
    qs = np.array([[20.0, -35.0, 60.0], [0.0, 10.0, -20.0], [-45.0, 30.0, 90.0]])
    rows = ["t,j3,j1,j2"] + [f"{0.5 * k},{q[2]},{q[0]},{q[1]}" for k, q in enumerate(qs)]
    (tmp_path / "traj.csv").write_text("\n".join(rows) + "\n")
    c = _config(tmp_path, urdf_file).read_text().replace("posture_deg = [20.0, -35.0, 60.0]", 'postures_deg = "traj.csv"')
    (tmp_path / "robot.toml").write_text(c)
    prob = load_config(tmp_path / "robot.toml")
    assert prob.Mm.shape == (3, 3, 3) and prob.J.shape == (3, 3, 3) and prob.postures == 3
    ref = NumpyURDF(urdf_file)
    for k, q in enumerate(qs):
        qd = dict(zip(["j1", "j2", "j3"], np.deg2rad(q)))
        np.testing.assert_allclose(prob.Mm[k], ref.mass_matrix(["j1", "j2", "j3"], qd), rtol=1e-9, atol=1e-12)


def test_joints_outside_the_chain_follow_the_postures_file(tmp_path, urdf_file):
    # a joint-state log holds every joint: j2 is not in the chain, yet each posture sets it
    pytest.importorskip("pinocchio")
    qs = np.array([[20.0, -35.0, 60.0], [0.0, 10.0, -20.0], [-45.0, 70.0, 90.0]])  # j1, j2, j3
    rows = ["j3,j2,j1,t"] + [f"{q[2]},{q[1]},{q[0]},{0.1 * k}" for k, q in enumerate(qs)]
    (tmp_path / "log.csv").write_text("\n".join(rows) + "\n")
    text = _config(tmp_path, urdf_file).read_text()
    text = text.replace('joints = ["j1", "j2", "j3"]', 'joints = ["j1", "j3"]').replace(
        "posture_deg = [20.0, -35.0, 60.0]", 'postures_deg = "log.csv"\ntransmissions = false')
    text += "[motors]\nrotor_inertia = [1e-5, 1e-5]\n"
    (tmp_path / "robot.toml").write_text(text)
    prob = load_config(tmp_path / "robot.toml")
    ref = NumpyURDF(urdf_file)
    for k, q in enumerate(qs):
        qd = dict(zip(["j1", "j2", "j3"], np.deg2rad(q)))
        np.testing.assert_allclose(prob.Mm[k], ref.mass_matrix(["j1", "j3"], qd), rtol=1e-9, atol=1e-12)
    assert not np.allclose(prob.Mm[0], prob.Mm[2])  # j2 moved between them
    assert any("outside the chain" in note and "j2" in note for note in prob.notes)
    np.testing.assert_allclose(prob.source["outside_joints_rad"]["j2"], np.deg2rad(qs[:, 1]))
    # given in two places: an error naming the key
    (tmp_path / "robot.toml").write_text(text.replace('end_effector = "tool"', 'end_effector = "tool"\nother_joints_deg = { j2 = 5.0 }'))
    with pytest.raises(ConfigError, match=r"mechanism.urdf.other_joints_deg: joint 'j2' is also a column of the postures file"):
        load_config(tmp_path / "robot.toml")


def test_sampled_postures_use_the_urdf_joint_limits(tmp_path, urdf_file):
    pytest.importorskip("pinocchio")
    base = _config(tmp_path, urdf_file).read_text()
    # j3 is continuous: no limits, so the sample needs ranges for it...
    (tmp_path / "robot.toml").write_text(base.replace("posture_deg = [20.0, -35.0, 60.0]", "postures_rad = { count = 50, seed = 4 }"))
    with pytest.raises(ConfigError, match=r"mechanism.urdf.postures_rad.ranges: missing: \[low, high\] per joint \(no limits known for j3\)"):
        load_config(tmp_path / "robot.toml")
    # ...and without j3 the URDF's limits (-3, 3) rad of j1 and j2 are the ranges
    text = base.replace('joints = ["j1", "j2", "j3"]', 'joints = ["j1", "j2"]').replace(
        "posture_deg = [20.0, -35.0, 60.0]", "postures_rad = { count = 50, seed = 4 }\ntransmissions = false")
    (tmp_path / "robot.toml").write_text(text + "[motors]\nrotor_inertia = [1e-5, 1e-5]\n")
    prob = load_config(tmp_path / "robot.toml")
    q = np.asarray(prob.source["postures_rad"])
    assert q.shape == (50, 2) and np.all(np.abs(q) <= 3.0) and np.ptp(q, axis=0).min() > 3.0  # spread over the range
    np.testing.assert_array_equal(q, np.random.default_rng(4).uniform([-3, -3], [3, 3], size=(50, 2)))
    ref = NumpyURDF(urdf_file)
    for k in (0, 17, 49):
        qd = {"j1": q[k, 0], "j2": q[k, 1], "j3": 0.0}
        np.testing.assert_allclose(prob.Mm[k], ref.mass_matrix(["j1", "j2"], qd), rtol=1e-9, atol=1e-12)
