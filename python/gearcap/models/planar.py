"""A planar serial chain of revolute joints: link inertia matrix M_m and end-effector Jacobian J.

Joint i turns link i about the z axis at the end of link i-1 (joint 1 at the origin); q_i is the
relative angle, so link i points along phi_i = q_1 + ... + q_i. Each link has a length, a mass, a
centroid (in the link frame: x along the link) and a centroidal moment of inertia about z.
The rotors are not part of this model: they enter through the structure matrix (M = M_m + A D A^T).
"""

from __future__ import annotations

import numpy as np

__all__ = ["planar_chain", "PLANAR_OUTPUTS"]

#: The task coordinates a planar chain can output: the end-effector point (x, y) and the angle phi.
PLANAR_OUTPUTS = ("x", "y", "phi")


def _rot(phi: float) -> np.ndarray:
    c, s = np.cos(phi), np.sin(phi)
    return np.array([[c, -s], [s, c]])


def planar_chain(lengths, masses, com, inertias, q, end_effector=None, outputs=None):
    """M_m (n, n), J (m, n) and the output names for a planar nR chain at posture ``q`` (radians).

    ``com`` is (n, 2) centroid positions in the link frames, or (n,) distances along the links.
    ``end_effector`` is a point [x, y] in the last link's frame (default: its tip [L_n, 0]).
    ``outputs`` selects rows of J among ("x", "y", "phi"); default ("x", "y") for n <= 2 and
    ("x", "y", "phi") otherwise, so that J^T J is invertible away from singular postures.
    """
    L = np.asarray(lengths, float)
    n = L.shape[0]
    m = np.asarray(masses, float)
    I = np.asarray(inertias, float)
    c = np.asarray(com, float)
    if c.ndim == 1:
        c = np.stack([c, np.zeros(n)], 1)
    q = np.asarray(q, float)
    ee = np.array([L[-1], 0.0]) if end_effector is None else np.asarray(end_effector, float)
    if outputs is None:
        outputs = ("x", "y") if n <= 2 else ("x", "y", "phi")
    phi = np.cumsum(q)
    joints = np.zeros((n, 2))  # joint positions
    for i in range(1, n):
        joints[i] = joints[i - 1] + _rot(phi[i - 1]) @ np.array([L[i - 1], 0.0])

    def point_jacobian(p: np.ndarray, link: int) -> np.ndarray:
        """d p / d q for a point p fixed to `link` (0-based): z x (p - joint_k) for k <= link."""
        Jp = np.zeros((2, n))
        for k in range(link + 1):
            r = p - joints[k]
            Jp[:, k] = [-r[1], r[0]]
        return Jp

    Mm = np.zeros((n, n))
    for i in range(n):
        ci = joints[i] + _rot(phi[i]) @ c[i]
        Jv = point_jacobian(ci, i)
        jw = np.zeros(n)
        jw[: i + 1] = 1.0
        Mm += m[i] * Jv.T @ Jv + I[i] * np.outer(jw, jw)
    Mm = 0.5 * (Mm + Mm.T)

    pe = joints[-1] + _rot(phi[-1]) @ ee
    Jpe = point_jacobian(pe, n - 1)
    rows = {"x": Jpe[0], "y": Jpe[1], "phi": np.ones(n)}
    J = np.array([rows[o] for o in outputs])
    return Mm, J, tuple(outputs)
