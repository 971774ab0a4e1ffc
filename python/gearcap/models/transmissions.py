"""URDF ``<transmission>`` elements -> the as-built structure matrix A and the rotor inertias.

Conventions (paper eqs. 2 and 4): actuator rates phi' = A^T theta', joint torques tau = A xi; column r
of A is transmission line (actuator) r, row i is joint i.

Supported types (ROS 1 ``type`` attribute or ``<type>``, ROS 2 ``<plugin>``; the namespace is ignored):

- ``SimpleTransmission``: one actuator, one joint, ``tau = n xi``: A[j, a] = n (``mechanicalReduction``).
- ``DifferentialTransmission`` (ros_control): actuators a1, a2 and joints j1, j2 by ``<role>`` (or order),
  reductions n_a1, n_a2, n_j1, n_j2:  tau_j1 = n_j1 (n_a1 xi_1 + n_a2 xi_2), tau_j2 = n_j2 (n_a1 xi_1 - n_a2 xi_2).
- ``WristTransmission`` (PR2): right/left actuators, flex/roll joints, reductions as attributes:
  tau_flex = n_f (n_r xi_r - n_l xi_l), tau_roll = n_roll (-n_r xi_r - n_l xi_l).

A rotor inertia is read from the actuator element where one is given: ``<motorInertia>``,
``<rotorInertia>``, ``<motor_inertia>``, ``<rotor_inertia>`` (text or ``value`` attribute) or Drake's
``<drake:rotor_inertia value=.../>``; missing ones are NaN (the config's ``[motors]`` must supply them).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._core import GearcapError

__all__ = ["Transmission", "AsBuilt", "read_transmissions", "structure_matrix", "as_built_from_urdf"]

INERTIA_TAGS = ("motorInertia", "rotorInertia", "motor_inertia", "rotor_inertia")
REDUCTION_TAGS = ("mechanicalReduction", "mechanical_reduction")


@dataclass
class Transmission:
    name: str
    kind: str  # simple | differential | wrist
    actuators: list[str]
    joints: list[str]
    #: tau_joints = block @ xi_actuators (len(joints) x len(actuators))
    block: np.ndarray
    rotor_inertia: list[float] = field(default_factory=list)  # NaN where not given


@dataclass
class AsBuilt:
    A: np.ndarray  # (n, n), rows = joints in the order asked for
    rotor_inertia: np.ndarray  # (n,), NaN where the URDF gives none
    actuators: list[str]
    transmissions: list[Transmission]


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1].rsplit(":", 1)[-1]


def _children(el, name):
    return [c for c in el if _local(c.tag) == name]


def _number(text, what: str) -> float:
    try:
        v = float(str(text).strip())
    except (TypeError, ValueError):
        raise GearcapError(f"{what}: expected a number; got {text!r}") from None
    if not np.isfinite(v):
        raise GearcapError(f"{what}: expected a finite number; got {text!r}")
    return v


def _reduction(el, what: str, default: float = 1.0) -> float:
    if el.get("mechanicalReduction") is not None:
        v = _number(el.get("mechanicalReduction"), what)
    else:
        found = [c for c in el if _local(c.tag) in REDUCTION_TAGS]
        v = _number(found[0].text, what) if found else default
    if v == 0:
        raise GearcapError(f"{what}: mechanical reduction 0")
    return v


def _rotor_inertia(el, what: str) -> float:
    for c in el:
        if _local(c.tag) in INERTIA_TAGS:
            raw = c.get("value") if c.get("value") is not None else c.text
            v = _number(raw, what + " rotor inertia")
            if not v > 0:
                raise GearcapError(f"{what}: rotor inertia must be > 0; got {v:g}")
            return v
    return float("nan")


def _kind(tr) -> str:
    t = tr.get("type")
    if t is None:
        for c in tr:
            if _local(c.tag) in ("type", "plugin") and c.text:
                t = c.text
                break
    t = (t or "").strip().rsplit("/", 1)[-1].rsplit("::", 1)[-1]
    return t


def _by_role(els, prefix):
    def role(e):
        if e.get("role"):
            return e.get("role").strip()
        r = _children(e, "role")
        return r[0].text.strip() if r and r[0].text else None

    roles = [role(e) for e in els]
    if all(r is not None for r in roles):
        order = sorted(range(len(els)), key=lambda i: roles[i])
        if [roles[i] for i in order] != [f"{prefix}1", f"{prefix}2"]:
            raise GearcapError(f"roles {sorted(roles)}: expected {prefix}1 and {prefix}2")
        return [els[i] for i in order]
    return els


def read_transmissions(path) -> list[Transmission]:
    """All transmissions in the URDF file at ``path`` (raises on an unsupported or malformed one)."""
    try:
        root = ET.parse(str(path)).getroot()
    except ET.ParseError as exc:
        raise GearcapError(f"cannot parse URDF {Path(path).name}: {exc}") from None
    except OSError as exc:
        raise GearcapError(f"cannot read URDF {path}: {exc.strerror}") from None
    out = []
    for tr in root.iter():
        if _local(tr.tag) != "transmission":
            continue
        name = tr.get("name", "?")
        kind = _kind(tr)
        what = f"transmission {name!r}"
        if kind == "SimpleTransmission":
            acts, jnts = _children(tr, "actuator"), _children(tr, "joint")
            if len(acts) != 1 or len(jnts) != 1:
                raise GearcapError(f"{what}: a SimpleTransmission needs one actuator and one joint")
            # ROS 1 puts mechanicalReduction in the actuator (or at the transmission level), ROS 2 in the joint too
            n_a = _reduction(acts[0], what, default=float("nan"))
            if np.isnan(n_a):
                n_a = _reduction(tr, what, default=1.0)
            n_j = _reduction(jnts[0], what, default=1.0)
            out.append(Transmission(name, "simple", [acts[0].get("name")], [jnts[0].get("name")],
                                    np.array([[n_a * n_j]]), [_rotor_inertia(acts[0], what)]))
        elif kind == "DifferentialTransmission":
            acts, jnts = _children(tr, "actuator"), _children(tr, "joint")
            if len(acts) != 2 or len(jnts) != 2:
                raise GearcapError(f"{what}: a DifferentialTransmission needs two actuators and two joints")
            try:
                acts, jnts = _by_role(acts, "actuator"), _by_role(jnts, "joint")
            except GearcapError as exc:
                raise GearcapError(f"{what}: {exc}") from None
            na = [_reduction(a, what) for a in acts]
            nj = [_reduction(j, what) for j in jnts]
            block = np.array([[nj[0] * na[0], nj[0] * na[1]], [nj[1] * na[0], -nj[1] * na[1]]])
            out.append(Transmission(name, "differential", [a.get("name") for a in acts], [j.get("name") for j in jnts],
                                    block, [_rotor_inertia(a, what) for a in acts]))
        elif kind == "WristTransmission":
            r, l = _children(tr, "rightActuator"), _children(tr, "leftActuator")
            f, rl = _children(tr, "flexJoint"), _children(tr, "rollJoint")
            if not (len(r) == len(l) == len(f) == len(rl) == 1):
                raise GearcapError(f"{what}: a WristTransmission needs right/left actuators and flex/roll joints")
            nr, nl, nf, nroll = (_reduction(e[0], what) for e in (r, l, f, rl))
            block = np.array([[nf * nr, -nf * nl], [-nroll * nr, -nroll * nl]])
            out.append(Transmission(name, "wrist", [r[0].get("name"), l[0].get("name")], [f[0].get("name"), rl[0].get("name")],
                                    block, [_rotor_inertia(r[0], what), _rotor_inertia(l[0], what)]))
        else:
            out.append(Transmission(name, kind or "unknown", [], [c.get("name") for c in _children(tr, "joint")], np.zeros((0, 0))))
    return out


def structure_matrix(transmissions: list[Transmission], joints: list[str]) -> AsBuilt:
    """Assemble the as-built A for ``joints`` (rows, in this order) from the transmissions that drive them.

    Columns are the actuators, taken transmission by transmission in the order of their first joint, so
    a simple transmission's actuator sits on its joint's diagonal.
    """
    idx = {j: i for i, j in enumerate(joints)}
    driving: dict[str, Transmission] = {}
    for t in transmissions:
        for j in t.joints:
            if j in idx:
                if t.block.size == 0:
                    raise GearcapError(f"transmission {t.name!r} of joint {j!r}: unsupported type {t.kind!r} "
                                       "(supported: SimpleTransmission, DifferentialTransmission, WristTransmission)")
                if j in driving and driving[j] is not t:
                    raise GearcapError(f"joint {j!r} appears in two transmissions ({driving[j].name!r}, {t.name!r})")
                driving[j] = t
    missing = [j for j in joints if j not in driving]
    if missing:
        raise GearcapError(f"no <transmission> drives joint(s) {', '.join(missing)}; give [gearing] as_built "
                           "or set mechanism.urdf.transmissions = false")
    n = len(joints)
    A = np.zeros((n, n))
    rot: list[float] = []
    actuators: list[str] = []
    used: list[Transmission] = []
    for j in joints:
        t = driving[j]
        if any(t is u for u in used):
            continue
        outside = [jj for jj in t.joints if jj not in idx]
        if outside:
            raise GearcapError(f"transmission {t.name!r} also drives {', '.join(outside)}, which is not in the chosen joints")
        used.append(t)
        cols = list(range(len(actuators), len(actuators) + len(t.actuators)))
        actuators += t.actuators
        rot += t.rotor_inertia
        for bi, jj in enumerate(t.joints):
            for bk, c in enumerate(cols):
                A[idx[jj], c] = t.block[bi, bk]
    if len(actuators) != n:
        raise GearcapError(f"the transmissions of these joints have {len(actuators)} actuators for {n} joints")
    return AsBuilt(A, np.array(rot, float), actuators, used)


def as_built_from_urdf(path, joints: list[str]) -> AsBuilt | None:
    """The as-built gearing of ``joints`` from the URDF's transmissions, or None if it has none at all."""
    trs = read_transmissions(path)
    if not trs:
        return None
    return structure_matrix(trs, joints)
