"""Acceleration capacity (eq. 14), its bound (eq. 42) and the small helpers around them."""

from __future__ import annotations

import numpy as np

from . import _core
from ._arrays import as_float_array, scalar_or_array
from ._core import GearcapError

__all__ = [
    "acceleration_capacity",
    "log_acceleration_capacity",
    "capacity_bound",
    "log_capacity_bound",
    "reflected_inertia",
    "jtwj",
    "inertia_match_1dof",
]


def _mech(Mm, JtWJ, rotor_inertia, w_phi):
    mm = as_float_array(Mm, "Mm", min_ndim=2, what="an (..., n, n) array")
    j = as_float_array(JtWJ, "JtWJ", min_ndim=2, what="an (..., n, n) array")
    r = as_float_array(rotor_inertia, "rotor_inertia", min_ndim=1, what="an (..., n) array")
    w = None if w_phi is None else as_float_array(w_phi, "w_phi", min_ndim=1, what="an (..., n) array")
    return mm, j, r, w


def acceleration_capacity(Mm, JtWJ, rotor_inertia, A, w_phi=None):
    """Eq. (14): A.C. = sqrt(det(J^T W_x J) det(A W_phi A^T)) / det(M_m + A diag(I) A^T).

    Mm, JtWJ and A are (..., n, n), rotor_inertia and w_phi (..., n); leading batch dimensions
    broadcast as in numpy without copying (one mechanism against 10^6 candidate A's reads the
    mechanism once). A singular A is a valid design with A.C. = 0. Returns an array of the broadcast
    batch shape, or a float for unbatched input.
    """
    mm, j, r, w = _mech(Mm, JtWJ, rotor_inertia, w_phi)
    a = as_float_array(A, "A", min_ndim=2, what="an (..., n, n) array")
    return scalar_or_array(_core.acceleration_capacity(mm, j, r, a, w, log=False))


def log_acceleration_capacity(Mm, JtWJ, rotor_inertia, A, w_phi=None):
    """Natural log of eq. (14); finite where A.C. itself under- or overflows (-inf for singular A)."""
    mm, j, r, w = _mech(Mm, JtWJ, rotor_inertia, w_phi)
    a = as_float_array(A, "A", min_ndim=2, what="an (..., n, n) array")
    return scalar_or_array(_core.acceleration_capacity(mm, j, r, a, w, log=True))


def capacity_bound(Mm, JtWJ, rotor_inertia, w_phi=None):
    """Eq. (42): (1/2^n) sqrt(det(J^T W_x J) det(W_phi) / (prod(I) det(M_m))), the largest A.C. of any A."""
    mm, j, r, w = _mech(Mm, JtWJ, rotor_inertia, w_phi)
    return scalar_or_array(_core.capacity_bound(mm, j, r, w, log=False))


def log_capacity_bound(Mm, JtWJ, rotor_inertia, w_phi=None):
    """Natural log of eq. (42)."""
    mm, j, r, w = _mech(Mm, JtWJ, rotor_inertia, w_phi)
    return scalar_or_array(_core.capacity_bound(mm, j, r, w, log=True))


def _check_finite(x: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(x)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(x))[0])
        raise GearcapError(f"{name}{list(bad)}: expected finite entries; found {x[bad]}")


def _check_positive(x: np.ndarray, name: str) -> None:
    _check_finite(x, name)
    if not np.all(x > 0):
        bad = tuple(int(i) for i in np.argwhere(~(x > 0))[0])
        raise GearcapError(f"{name}{list(bad)}: expected values > 0; found {x[bad]}")


def reflected_inertia(A, rotor_inertia):
    """M_r = A diag(I) A^T (eq. 22), for (..., n, n) A and (..., n) rotor inertias."""
    a = as_float_array(A, "A", min_ndim=2, what="an (..., n, n) array")
    r = as_float_array(rotor_inertia, "rotor_inertia", min_ndim=1, what="an (..., n) array")
    n = a.shape[-1]
    if a.shape[-2] != n:
        raise GearcapError(f"A: expected shape (..., n, n); got {a.shape}")
    if r.shape[-1] != n:
        raise GearcapError(f"rotor_inertia: expected shape (..., {n}) to match A; got {r.shape}")
    _check_finite(a, "A")
    _check_positive(r, "rotor_inertia")
    try:
        return (a * r[..., None, :]) @ np.swapaxes(a, -1, -2)
    except ValueError as exc:
        raise GearcapError(f"rotor_inertia: batch shape {r.shape[:-1]} does not broadcast with A {a.shape[:-2]}") from exc


def jtwj(J, w_x=None):
    """J^T W_x J for a Jacobian J of shape (..., m, n) and task weights w_x (..., m) (default ones)."""
    j = as_float_array(J, "J", min_ndim=2, what="an (..., m, n) array")
    _check_finite(j, "J")
    if w_x is None:
        return np.swapaxes(j, -1, -2) @ j
    w = as_float_array(w_x, "w_x", min_ndim=1, what="an (..., m) array")
    if w.shape[-1] != j.shape[-2]:
        raise GearcapError(f"w_x: expected shape (..., {j.shape[-2]}) to match J's rows; got {w.shape}")
    _check_positive(w, "w_x")
    try:
        return np.swapaxes(j, -1, -2) @ (w[..., :, None] * j)
    except ValueError as exc:
        raise GearcapError(f"w_x: batch shape {w.shape[:-1]} does not broadcast with J {j.shape[:-2]}") from exc


def inertia_match_1dof(input_inertia, load_inertia, torque=1.0):
    """The 1-DOF principle of inertia match, eqs. (6)-(7).

    Returns ``(g_opt, max_output_acceleration)`` with g_opt^2 = I_L / I_i and
    max acceleration = torque / (2 sqrt(I_i I_L)). Inputs broadcast; floats for scalar input.
    """
    ii = as_float_array(input_inertia, "input_inertia")
    il = as_float_array(load_inertia, "load_inertia")
    t = as_float_array(torque, "torque")
    _check_positive(ii, "input_inertia")
    _check_positive(il, "load_inertia")
    _check_finite(t, "torque")
    try:
        g = np.sqrt(il / ii)
        acc = t / (2.0 * np.sqrt(ii * il))
    except ValueError as exc:
        raise GearcapError(f"input_inertia, load_inertia, torque: shapes do not broadcast ({exc})") from None
    return scalar_or_array(np.asarray(g)), scalar_or_array(np.asarray(acc))
