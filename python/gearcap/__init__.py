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
from .postures import PostureResult, optimize_over_postures
from .catalog import CatalogResult, catalog_design
from .bounded import BoundedResult, bounded_design
from .motors import Motor, MotorSelection, select_motors
from .enumerate import (
    PatternChunk,
    PatternFamily,
    count_patterns,
    enumerate_pattern_ids,
    enumerate_patterns,
    interchangeable_columns,
    iter_pattern_chunks,
    pattern_bits,
    pattern_from_id,
    pattern_id,
    patterns_from_ids,
    structurally_nonsingular,
)
from .sweep import RankingSummary, ResultStore, Sweep, SweepTable, contains_full_triangle, sweep
from .family_limits import rank_within_limits

__all__ = [
    "BoundedResult",
    "CatalogResult",
    "GearcapError",
    "Motor",
    "MotorSelection",
    "PatternChunk",
    "PatternFamily",
    "RankingSummary",
    "ResultStore",
    "Sweep",
    "SweepTable",
    "contains_full_triangle",
    "count_patterns",
    "enumerate_pattern_ids",
    "enumerate_patterns",
    "interchangeable_columns",
    "iter_pattern_chunks",
    "pattern_bits",
    "pattern_from_id",
    "pattern_id",
    "patterns_from_ids",
    "structurally_nonsingular",
    "sweep",
    "OptimizeResult",
    "PATTERN_NAMES",
    "PostureResult",
    "STATUS",
    "__version__",
    "acceleration_capacity",
    "bounded_design",
    "capacity_bound",
    "catalog_design",
    "closed_form",
    "inertia_match_1dof",
    "jtwj",
    "log_acceleration_capacity",
    "log_capacity_bound",
    "named_pattern",
    "optimize",
    "optimize_over_postures",
    "rank_within_limits",
    "reflected_inertia",
    "select_motors",
]
