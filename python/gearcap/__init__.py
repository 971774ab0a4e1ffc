"""gearcap: acceleration capacity and optimal gear ratios of geared robotic mechanisms.

Implements Chen & Tsai's generalized principle of inertia match: the acceleration capacity (A.C.,
eq. 14) of a geared n-DOF mechanism with structure matrix A is bounded (eq. 42), with equality
exactly when the reflected rotor inertia A diag(I) A^T equals the link inertia M_m.
"""

from ._core import GearcapError, __version__
from . import closed_form
from .capacity import (
    acceleration_capacity,
    capacity_bound,
    inertia_match_1dof,
    jtwj,
    log_acceleration_capacity,
    log_capacity_bound,
    reflected_inertia,
)
from .optimize import STATUS, OptimizeResult, optimize
from .patterns import PATTERN_NAMES, named_pattern

__all__ = [
    "GearcapError",
    "OptimizeResult",
    "PATTERN_NAMES",
    "STATUS",
    "__version__",
    "acceleration_capacity",
    "capacity_bound",
    "closed_form",
    "inertia_match_1dof",
    "jtwj",
    "log_acceleration_capacity",
    "log_capacity_bound",
    "named_pattern",
    "optimize",
    "reflected_inertia",
]
