"""M_m and J of a URDF robot at a posture, through Pinocchio (``pip install 'gearcap[urdf]'``).

M_m is Pinocchio's CRBA mass matrix restricted to the chosen joints (the other joints are held at
their posture, i.e. their rates are zero), computed with the model's armature set to zero: rotor
inertia enters gearcap through the structure matrix (M = M_m + A diag(I) A^T) and must not be counted
twice. J is the frame Jacobian of the end-effector frame (rows selected by ``outputs``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .._core import GearcapError

__all__ = ["URDF_OUTPUTS", "REFERENCE_FRAMES", "UrdfInputError", "example_robot_data_dir", "load_model",
           "actuated_joints", "mechanism_matrices", "require_pinocchio"]

#: Rows of the 6-D frame Jacobian: linear velocity then angular velocity.
URDF_OUTPUTS = ("x", "y", "z", "rx", "ry", "rz")
REFERENCE_FRAMES = ("local_world_aligned", "world", "local")

MISSING_PIN = "Pinocchio is not installed; URDF mechanisms need it: pip install 'gearcap[urdf]'"


class UrdfInputError(GearcapError):
    """A bad value in [mechanism.urdf]; ``key`` names the offending key."""

    def __init__(self, key: str, msg: str):
        super().__init__(msg)
        self.key = key


def require_pinocchio():
    try:
        import pinocchio  # noqa: F401
    except ImportError:
        raise GearcapError(MISSING_PIN) from None
    return pinocchio


def example_robot_data_dir() -> Path:
    """The ``robots`` folder of the installed example-robot-data package (PyPI, cmeel layout or older)."""
    from importlib import metadata

    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        dist = None
    if dist is not None:
        p = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data/robots")))
        if p.is_dir():
            return p
    try:  # older releases shipped a Python module
        import example_robot_data  # type: ignore  # noqa: F401  (present: the old layout)

        from example_robot_data.path import EXAMPLE_ROBOT_DATA_MODEL_DIR  # type: ignore

        return Path(EXAMPLE_ROBOT_DATA_MODEL_DIR)
    except ImportError:
        pass
    raise GearcapError("example-robot-data is not installed: pip install 'gearcap[urdf]'")


def load_model(path):
    """A Pinocchio model of the URDF at ``path`` (fixed base; meshes are not loaded)."""
    pin = require_pinocchio()
    try:
        return pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as exc:
        msg = str(exc).strip().splitlines()
        raise GearcapError(f"cannot load URDF {path}: {msg[0] if msg else type(exc).__name__}") from None


def actuated_joints(model) -> list[str]:
    """Names of the model's one-DOF joints, in model order."""
    return [model.names[i] for i in range(1, model.njoints) if model.joints[i].nv == 1]


def joint_limits(model, joints) -> np.ndarray:
    """(n, 2) position limits in radians of the named one-DOF joints; NaN where the URDF gives none
    (a continuous joint, or an unbounded one)."""
    names = list(model.names)
    out = np.full((len(joints), 2), np.nan)
    for i, name in enumerate(joints):
        if name not in names:  # reported by mechanism_matrices, which names the key
            continue
        j = model.joints[names.index(name)]
        lo, hi = float(model.lowerPositionLimit[j.idx_q]), float(model.upperPositionLimit[j.idx_q])
        if j.nq == 1 and np.isfinite(lo) and np.isfinite(hi) and lo < hi and max(abs(lo), abs(hi)) < 1e6:
            out[i] = lo, hi
    return out


def _set_joint(pin, model, q: np.ndarray, jid: int, angle: float) -> None:
    j = model.joints[jid]
    if j.nq == 1:
        q[j.idx_q] = angle
    elif j.nq == 2 and j.nv == 1:  # continuous joint: (cos, sin)
        q[j.idx_q] = np.cos(angle)
        q[j.idx_q + 1] = np.sin(angle)
    else:
        raise UrdfInputError("joints", f"joint {model.names[jid]!r} is not a one-DOF joint")


def mechanism_matrices(model, joints, q, end_effector, outputs=None, reference_frame="local_world_aligned",
                       other_joints=None):
    """(M_m, J, outputs) for ``joints`` (names) at angles ``q`` (radians) and the frame ``end_effector``.

    Joints not listed are held at ``other_joints`` (name -> angle) or at the model's neutral posture.
    Default ``outputs``: ("x", "y", "z") for up to 3 joints, all six rows otherwise.
    """
    pin = require_pinocchio()
    names = list(model.names)
    jids = []
    for name in joints:
        if name not in names:
            raise UrdfInputError("joints", f"no joint {name!r} in the URDF")
        jid = names.index(name)
        if model.joints[jid].nv != 1:
            raise UrdfInputError("joints", f"joint {name!r} has {model.joints[jid].nv} DOF; gearcap needs one-DOF joints")
        jids.append(jid)
    n = len(jids)
    if outputs is None:
        outputs = URDF_OUTPUTS[:3] if n <= 3 else URDF_OUTPUTS
    if not model.existFrame(end_effector):
        raise UrdfInputError("end_effector", f"no link or frame {end_effector!r} in the URDF")
    qfull = pin.neutral(model)
    for name, angle in (other_joints or {}).items():
        if name not in names:
            raise UrdfInputError("other_joints_deg", f"no joint {name!r} in the URDF")
        if name in joints:
            raise UrdfInputError("other_joints_deg", f"joint {name!r} is also in 'joints'")
        _set_joint(pin, model, qfull, names.index(name), float(angle))
    for jid, angle in zip(jids, q):
        _set_joint(pin, model, qfull, jid, float(angle))

    # rotors are counted through A diag(I) A^T: zero any armature the model carries
    model.armature[:] = 0.0
    if hasattr(model, "rotorInertia"):
        model.rotorInertia[:] = 0.0
    data = model.createData()
    M = np.array(pin.crba(model, data, qfull))
    M = np.triu(M) + np.triu(M, 1).T  # CRBA fills the upper triangle
    iv = [model.joints[j].idx_v for j in jids]
    Mm = M[np.ix_(iv, iv)]
    ref = {"local_world_aligned": pin.ReferenceFrame.LOCAL_WORLD_ALIGNED, "world": pin.ReferenceFrame.WORLD,
           "local": pin.ReferenceFrame.LOCAL}[reference_frame]
    fid = model.getFrameId(end_effector)
    J6 = np.array(pin.computeFrameJacobian(model, data, qfull, fid, ref))
    J = J6[[URDF_OUTPUTS.index(o) for o in outputs]][:, iv]
    return Mm, J, tuple(outputs)
