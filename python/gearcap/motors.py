"""Choosing the motors: which candidate motor on each transmission line, with its gear ratios.

A motor enters eq. (14) through its rotor inertia I_r and its torque weight W_phi,r. With actuator
torques measured against each motor's limit tau_r (W_xi = diag(tau^-2) in eq. 12), eq. (13) makes
W_phi = diag(tau^2): ``torque=tau`` below is ``w_phi=tau**2``.

Free gear ratios: another motor on line r maps every design A to A diag(sqrt(I_r / I'_r)) (same
pattern, same M_r), so the optimum for any set of motors is the optimum for unit inertias with its
columns scaled, and its log score is that optimum's plus sum_r 1/2 log(W_phi,r / I_r), for every
objective (README, "Choosing motors"). The best set is then each line's largest W_phi / I (the
"rule"), and every combination's score is known exactly from one solve.

Ratio limits break that: a motor with a small rotor inertia wants a large ratio, and where the
largest buildable ratio caps it, a heavier motor can do better. `select_motors` then solves each
combination within the limits (`gearcap.bounded_design`, starting from its scaled optimum), in the
order of an upper bound on their limited scores (the smaller of the unlimited score and the score of
the combination with each line's heaviest motor, which has the widest limits in the unit-inertia
problem, and for each line the score with only that line's column limited, which depends on that
line's motor alone, each shifted by the motors' 1/2 sum log(W_phi / I)): once the next
combination's bound is below the ``top``-th best limited score, no combination left can enter the
ranking, and the search stops (``exhaustive``: every combination is ranked exactly, as exactly as the
limited solves themselves find each box's optimum). At most
``max_solves`` limited solves are run (the bounds' 1 + sum of candidates per line included, when there
are more combinations than one batch); if that stops the search first, ``exhaustive`` is False and
``gap`` says by how much (in log score) an unsolved combination could still beat the best found.

Not modelled: the motors' own mass carried by the links (it changes M_m), price, speed limits other
than through ``ratio_max``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ._core import GearcapError
from .bounded import bounded_designs, parse_limits, planned_runs
from .capacity import log_acceleration_capacity, log_capacity_bound
from .optimize import optimize
from .patterns import pattern_array
from .postures import design_inputs, log_score, optimize_over_postures

__all__ = ["Motor", "MotorSelection", "parse_motors", "select_motors"]

_MOTOR_KEYS = {"name", "rotor_inertia", "w_phi", "torque"}
#: at most this many combinations solved within the limits per batch (each runs `bounded_design`'s 26 starts
#: per sign choice of its entries with a floor)
_BATCH = 64
#: and at most this many runs per batch (`bounded.planned_runs`), at least one combination: a batch of `_BATCH`
#: combinations of one sign choice each. Floors pressed on the couplings give a combination up to 1 024 sign
#: choices (about 9 000 runs); a batch of 64 of them had solved many more than the ranking needed
#: (README, "Gear ratios within limits": n = 6 "upper", 84 sets solved in 9.5 s and 25.8 s against 25 and 27
#: in 0.9 s and 2.9 s, the same rankings)
_BATCH_RUNS = _BATCH * 26


@dataclass(frozen=True)
class Motor:
    """One candidate motor: its rotor inertia (the user's inertia unit) and its W_phi weight."""

    name: str
    rotor_inertia: float
    w_phi: float = 1.0

    def spec(self) -> dict:
        """The config / result-file form (a ``torque`` is stored as the w_phi it implies)."""
        return {"name": self.name, "rotor_inertia": self.rotor_inertia, "w_phi": self.w_phi}


@dataclass(frozen=True)
class MotorSelection:
    """The best motor combinations, best first.

    ``choice`` (top, n): indices into ``motors`` of each line's motor (``names``: the same as names);
    ``A`` (top, n, n) its structure matrix (within the limits when there are any); ``log_score``
    (top,) log A.C. (one posture) or the log of the posture objective; ``log_score_unlimited`` the
    same with free ratios. ``rule``: each line's candidate with the largest W_phi / I, and
    ``log_score_rule`` its score. ``solves``: limited solves run (0 without limits).
    """

    motors: tuple[Motor, ...]
    candidates: tuple[tuple[int, ...], ...]
    choice: np.ndarray
    names: list[tuple[str, ...]]
    A: np.ndarray
    log_score: np.ndarray
    log_score_unlimited: np.ndarray
    rule: tuple[int, ...]
    log_score_rule: float
    combinations: int
    solves: int
    exhaustive: bool
    gap: float
    limited: bool

    @property
    def best(self) -> tuple[str, ...]:
        """The best combination's motor names, line by line."""
        return self.names[0]

    @property
    def gain_over_rule(self) -> float:
        """How much more the best combination scores than the W_phi / I rule's (0.05: 5 %)."""
        return math.expm1(float(self.log_score[0]) - self.log_score_rule)


def _motor(m, k: int, where: str) -> Motor:
    if not isinstance(m, Mapping):
        raise GearcapError(f"{where}[{k}]: expected a motor as a table/dict with rotor_inertia and w_phi or torque, "
                           f"e.g. {{name = \"M1\", rotor_inertia = 1.2e-4, torque = 0.5}}; got {type(m).__name__}")
    unknown = sorted(set(map(str, m)) - _MOTOR_KEYS)
    if unknown:
        raise GearcapError(f"{where}[{k}]: unknown key(s) {', '.join(unknown)} (allowed: {', '.join(sorted(_MOTOR_KEYS))})")

    def pos(key):
        v = m[key]
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not (math.isfinite(v) and v > 0):
            raise GearcapError(f"{where}[{k}].{key}: expected a finite number > 0; got {v!r}")
        return float(v)

    if "rotor_inertia" not in m:
        raise GearcapError(f"{where}[{k}]: missing rotor_inertia")
    if "w_phi" in m and "torque" in m:
        raise GearcapError(f"{where}[{k}]: give w_phi or torque (w_phi = torque^2), not both")
    w = pos("w_phi") if "w_phi" in m else pos("torque") ** 2 if "torque" in m else 1.0
    if not (math.isfinite(w) and w > 0):
        raise GearcapError(f"{where}[{k}].torque: its square leaves the floating-point range; rescale the torque unit")
    name = m.get("name", f"motor {k}")
    if not isinstance(name, str) or not name:
        raise GearcapError(f"{where}[{k}].name: expected a non-empty string; got {name!r}")
    return Motor(name, pos("rotor_inertia"), w)


def parse_motors(motors, where: str = "motors") -> tuple[Motor, ...]:
    """Candidate motors: `Motor` objects or mappings with ``rotor_inertia`` and ``w_phi`` or ``torque``
    (and an optional unique ``name``; default "motor k")."""
    if isinstance(motors, (str, bytes, Mapping)) or not isinstance(motors, Sequence) or len(motors) == 0:
        raise GearcapError(f"{where}: expected a non-empty list of motors, each with rotor_inertia and w_phi or torque")
    out = []
    for k, m in enumerate(motors):
        m = _motor(m.spec(), k, where) if isinstance(m, Motor) else _motor(m, k, where)
        out.append(m)
    seen: dict[str, int] = {}
    for k, m in enumerate(out):
        if m.name in seen:
            raise GearcapError(f"{where}[{k}].name: {m.name!r} is also motor {seen[m.name]}'s name (names must be unique)")
        seen[m.name] = k
    return tuple(out)


def _candidates(allowed, motors: tuple[Motor, ...], n: int, where: str) -> tuple[tuple[int, ...], ...]:
    """Each line's candidate motor indices (``allowed``: None for every motor on every line, or n lists of
    motor names or indices)."""
    if allowed is None:
        return tuple(tuple(range(len(motors))) for _ in range(n))
    if isinstance(allowed, (str, bytes)) or not isinstance(allowed, Sequence) or len(allowed) != n:
        raise GearcapError(f"{where}: expected {n} lists (one per transmission line) of motor names or indices, or none")
    index = {m.name: k for k, m in enumerate(motors)}
    out = []
    for r, line in enumerate(allowed):
        if isinstance(line, (str, bytes)) or not isinstance(line, Sequence) or len(line) == 0:
            raise GearcapError(f"{where}[{r}]: expected a non-empty list of motor names or indices; got {line!r}")
        ids: list[int] = []
        for e in line:
            if isinstance(e, str):
                if e not in index:
                    raise GearcapError(f"{where}[{r}]: no motor named {e!r} (motors: {', '.join(index)})")
                k = index[e]
            elif isinstance(e, (int, np.integer)) and not isinstance(e, bool) and 0 <= e < len(motors):
                k = int(e)
            else:
                raise GearcapError(f"{where}[{r}]: expected motor names or indices 0..{len(motors) - 1}; got {e!r}")
            if k in ids:
                raise GearcapError(f"{where}[{r}]: motor {motors[k].name!r} is listed twice")
            ids.append(k)
        out.append(tuple(ids))
    return tuple(out)


def select_motors(Mm, JtWJ, pattern, motors, *, allowed=None, ratio_max=None, ratio_min=None, objective="mean_log",
                  weights=None, top: int = 5, max_combinations: int = 10**6, max_solves: int = 2000) -> MotorSelection:
    """The best candidate motor for each transmission line, with the gear ratios for ``pattern``.

    ``Mm``, ``JtWJ``: (n, n) for one posture, or (K, n, n) for one design over K postures (``objective``,
    ``weights`` as in `gearcap.optimize_over_postures`).
    ``motors``: candidate motors (`parse_motors`); ``allowed``: None (every motor on every line) or n
    lists of the names or indices allowed on each line. ``ratio_max`` / ``ratio_min``: gear-ratio
    limits as in `gearcap.bounded_design`. See the module docstring for the search.
    """
    mm, jj, multi = design_inputs(Mm, JtWJ, objective, weights)
    n = mm.shape[-1]
    limited = ratio_max is not None or ratio_min is not None
    for v, nm, lo in ((top, "top", 1), (max_combinations, "max_combinations", 1), (max_solves, "max_solves", 1)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
            raise GearcapError(f"{nm}: expected a positive integer; got {v!r}")
    cat = parse_motors(motors)
    cand = _candidates(allowed, cat, n, "allowed")
    P = pattern_array(pattern, n)
    if P.shape != (n, n):
        raise GearcapError(f"pattern: expected one ({n}, {n}) pattern; got shape {P.shape}")
    counts = tuple(len(c) for c in cand)
    total = math.prod(counts)
    if total > max_combinations:
        raise GearcapError(f"motors: {' x '.join(map(str, counts))} = {total} combinations exceed max_combinations = "
                           f"{max_combinations}; allow fewer motors per line (allowed=) or raise max_combinations")
    inertia = np.array([m.rotor_inertia for m in cat])
    wphi = np.array([m.w_phi for m in cat])

    # one solve for unit rotor inertias and W_phi; every combination is its columns scaled
    ones = np.ones(n)
    if multi:
        base = optimize_over_postures(mm, jj, ones, P, weights=weights, objective=objective, thorough=True)
    else:
        base = optimize(mm, jj, ones, P, thorough=True)
    A1 = np.asarray(base.A, float)

    def design(row) -> np.ndarray:
        return A1 / np.sqrt(inertia[list(row)])[None, :]

    def score_of(A, row) -> float:
        lac = np.asarray(log_acceleration_capacity(mm, jj, inertia[list(row)], A, wphi[list(row)]), float)
        if not multi:
            return float(lac)
        lb = None
        if objective == "worst_ratio":
            lb = np.asarray(log_capacity_bound(mm, jj, inertia[list(row)], wphi[list(row)]), float)
        return float(log_score(lac, objective, weights, lb))

    first = tuple(c[0] for c in cand)
    s0 = score_of(design(first), first)
    # per-line terms 1/2 log(W_phi / I): the unlimited score of every combination, exactly
    terms = [0.5 * (np.log(wphi[list(c)]) - np.log(inertia[list(c)])) for c in cand]
    grid = terms[0]
    for t in terms[1:]:
        grid = np.add.outer(grid, t)
    grid = np.asarray(grid).reshape(-1)
    if multi and objective == "worst_ratio":
        grid = np.zeros(total)  # A.C./bound does not depend on the motors with free ratios
    unlimited = s0 - grid[0] + grid  # the exact shift from the first combination
    order = np.argsort(-unlimited, kind="stable")  # ties in combination order
    rows = lambda flat: tuple(int(cand[r][d]) for r, d in enumerate(np.unravel_index(flat, counts)))  # noqa: E731
    flat_of = lambda row: int(np.ravel_multi_index(tuple(cand[r].index(k) for r, k in enumerate(row)), counts))  # noqa: E731

    rule = tuple(max(c, key=lambda k: (wphi[k] / inertia[k], -k)) for c in cand)
    found: list[tuple[float, int, np.ndarray]] = []  # (log score, flat index, A)
    solves, exhaustive, gap = 0, True, 0.0

    def solve_within(flats, hi, lo):
        """The combinations ``flats`` solved within the limits ``hi`` / ``lo``, in one batch."""
        rs = [rows(f) for f in flats]
        return bounded_designs(mm, jj, np.array([inertia[list(r)] for r in rs]), np.array([design(r) for r in rs]),
                               ratio_max=hi, ratio_min=lo, w_phi=np.array([wphi[list(r)] for r in rs]),
                               objective=objective if multi else "mean_log", weights=weights if multi else None)

    def batch_size(flats, missing: int) -> int:
        """How many of the combinations ``flats`` (in search order) the next batch takes: those whose runs
        add up to at most `_BATCH_RUNS`, at least one and at least ``missing`` (to fill the ranking)."""
        runs = planned_runs(np.array([design(rows(f)) for f in flats]), lo_all)
        return max(1, missing, int(np.searchsorted(np.cumsum(runs), _BATCH_RUNS, side="right")))

    def limited_designs(flats) -> list[tuple[float, int, np.ndarray]]:
        return [(x.log_score, int(f), x.A) for x, f in zip(solve_within(flats, ratio_max, ratio_min), flats)]

    if not limited:
        for flat in order[:top]:
            row = rows(flat)
            A = design(row)
            found.append((score_of(A, row), int(flat), A))
        s_rule = score_of(design(rule), rule)
    else:
        # A bound on every combination's limited score. Another motor scales column r of the design by
        # sqrt(I / I'), so in the unit-inertia problem the limits of column r scale by sqrt(I'_r): the
        # combination with each line's largest rotor inertia has the largest box, and its limited score,
        # shifted by each combination's 1/2 sum log(W_phi / I), bounds all of them (as the unlimited
        # score does; the smaller of the two is used).
        # (Only without floors: a floor scales with sqrt(I'_r) too, so a heavier motor's box is no superset.)
        bound = unlimited.copy()
        hi_all = parse_limits(ratio_max, n, "ratio_max", math.inf)
        lo_all = parse_limits(ratio_min, n, "ratio_min", 0.0)
        heavy = flat_of(tuple(max(c, key=lambda k: (inertia[k], -k)) for c in cand))
        # else the first batch solves every combination anyway
        bounds_pay = total > max(top, batch_size(order[:_BATCH], top))
        use_heavy = bounds_pay and not np.any((lo_all > 0) & (P != 0))
        if use_heavy:
            found += limited_designs([heavy])
            solves = 1
            bound = np.minimum(bound, found[0][0] - grid[heavy] + grid)
        # and per line r: with the limits of column r alone (a wider box), the score depends on line r's
        # motor only, up to the same shift; one solve per candidate of each line
        digits = np.unravel_index(np.arange(total), counts)
        base_row = tuple(c[0] for c in cand)
        for r in range(n if bounds_pay else 0):
            if not (np.any(np.isfinite(hi_all[:, r]) & (P[:, r] != 0)) or np.any((lo_all[:, r] > 0) & (P[:, r] != 0))):
                continue  # column r has no limit on the pattern: the unlimited score already bounds it
            hi_r = np.full((n, n), math.inf)
            lo_r = np.zeros((n, n))
            hi_r[:, r], lo_r[:, r] = hi_all[:, r], lo_all[:, r]
            flats = [flat_of(base_row[:r] + (k,) + base_row[r + 1:]) for k in cand[r]]
            solves += len(flats)
            G = np.array([x.log_score for x in solve_within(flats, hi_r, lo_r)]) - grid[flats]
            bound = np.minimum(bound, G[digits[r]] + grid)
        order = np.argsort(-bound, kind="stable")
        pos = 0
        while pos < total:
            kth = sorted((f[0] for f in found), reverse=True)[top - 1] if len(found) >= top else -math.inf
            if bound[order[pos]] < kth:  # no combination left can enter the ranking
                break
            if solves >= max_solves:
                exhaustive = False
                gap = max(0.0, float(bound[order[pos]]) - max(f[0] for f in found))
                break
            # the next combinations that can still rank, a batch at a time (at least enough to fill top)
            size = min(batch_size(order[pos:pos + _BATCH], top - len(found)), max_solves - solves, total - pos)
            chunk = [int(f) for f in order[pos:pos + size] if bound[f] >= kth and not (use_heavy and f == heavy)]
            if chunk:
                found += limited_designs(chunk)
            solves += len(chunk)
            pos += size
        rule_flat = flat_of(rule)
        s_rule = next((f[0] for f in found if f[1] == rule_flat), None)
        if s_rule is None:
            s_rule = limited_designs([rule_flat])[0][0]
    found.sort(key=lambda f: (-f[0], f[1]))
    found = found[:top]
    choice = np.array([rows(f[1]) for f in found], dtype=np.int64)
    return MotorSelection(
        motors=cat, candidates=cand, choice=choice, names=[tuple(cat[k].name for k in row) for row in choice],
        A=np.stack([f[2] for f in found]), log_score=np.array([f[0] for f in found]),
        log_score_unlimited=np.array([unlimited[f[1]] for f in found]), rule=rule, log_score_rule=float(s_rule),
        combinations=total, solves=solves, exhaustive=exhaustive, gap=gap, limited=limited,
    )
