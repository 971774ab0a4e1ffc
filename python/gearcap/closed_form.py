"""The paper's closed-form optima for two-DOF mechanisms (Section VI), with W_phi = identity.

Both functions take M_m (..., 2, 2), J^T W_x J (..., 2, 2) and rotor inertias (..., 2) and return
``(A, ac)``: the optimal structure matrix and its acceleration capacity from the paper's formula.
"""

from __future__ import annotations

import numpy as np

from ._arrays import as_float_array, scalar_or_array
from ._core import GearcapError

__all__ = ["individual_drive_2dof", "coupled_2dof"]


def _unpack(Mm, JtWJ, rotor_inertia):
    mm = as_float_array(Mm, "Mm", min_ndim=2)
    j = as_float_array(JtWJ, "JtWJ", min_ndim=2)
    r = as_float_array(rotor_inertia, "rotor_inertia", min_ndim=1)
    for name, x, tail in (("Mm", mm, (2, 2)), ("JtWJ", j, (2, 2)), ("rotor_inertia", r, (2,))):
        if x.shape[-len(tail):] != tail:
            raise GearcapError(f"{name}: the 2-DOF closed forms need shape (..., {', '.join(map(str, tail))}); got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise GearcapError(f"{name}: expected finite entries")
    if not np.all(r > 0):
        raise GearcapError("rotor_inertia: expected values > 0")
    m1, m2, m3 = mm[..., 0, 0], mm[..., 0, 1], mm[..., 1, 1]
    rho = m1 * m3 - m2 * m2
    if not (np.all(m1 > 0) and np.all(rho > 0)):
        raise GearcapError("Mm: expected a symmetric positive-definite (2, 2) matrix")
    a, b, c = j[..., 0, 0], j[..., 0, 1], j[..., 1, 1]
    detj = a * c - b * b
    if not (np.all(a > 0) and np.all(detj > 0)):
        raise GearcapError("JtWJ: expected a symmetric positive-definite (2, 2) matrix")
    return m1, m2, m3, rho, detj, r[..., 0], r[..., 1]


def individual_drive_2dof(Mm, JtWJ, rotor_inertia):
    """Individual joint drive, A = diag(g11, g22): eq. (50) for A and eq. (52) for its A.C."""
    m1, m2, m3, rho, detj, i1, i2 = _unpack(Mm, JtWJ, rotor_inertia)
    g11 = (rho * m1 / (i1**2 * m3)) ** 0.25
    g22 = (rho * m3 / (i2**2 * m1)) ** 0.25
    zero = np.zeros_like(g11)
    A = np.stack([np.stack([g11, zero], -1), np.stack([zero, g22], -1)], -2)
    ac = np.sqrt(detj) / (2.0 * np.sqrt(i1 * i2) * (np.sqrt(rho) + np.sqrt(m1 * m3)))
    return A, scalar_or_array(np.asarray(ac))


def coupled_2dof(Mm, JtWJ, rotor_inertia):
    """Gear-coupled drive, A = [[g11, g12], [0, g22]]: eq. (54) for A and eq. (55) for its A.C."""
    m1, m2, m3, rho, detj, i1, i2 = _unpack(Mm, JtWJ, rotor_inertia)
    g11 = np.sqrt(rho / (i1 * m3))
    g12 = m2 / np.sqrt(i2 * m3)
    g22 = np.sqrt(m3 / i2)
    zero = np.zeros_like(g11)
    A = np.stack([np.stack([g11, g12], -1), np.stack([zero, g22], -1)], -2)
    ac = 0.25 * np.sqrt(detj / (i1 * i2 * rho))
    return A, scalar_or_array(np.asarray(ac))
