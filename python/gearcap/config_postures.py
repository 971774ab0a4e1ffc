"""The postures of a config: one, or several for one design over all of them.

`joint_angles` reads ``posture_deg`` / ``posture_rad`` (one posture) or ``postures_deg`` /
``postures_rad`` (a list, a CSV file of way points or a joint-state log, or a table that samples the
joint space); `per_posture` takes matrices given once or per posture; `postures_table` reads
``[postures]`` (names, weights, objective). Errors name the key (and the posture, the CSV line).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ._validate import _Ctx, _tname
from .postures import OBJECTIVES

__all__ = ["POSTURE_KEYS", "POSTURES_KEYS", "SAMPLE_KEYS", "MAX_SAMPLED_POSTURES", "joint_angles", "per_posture",
           "postures_table"]

POSTURE_KEYS = ("posture_deg", "posture_rad", "postures_deg", "postures_rad")
POSTURES_KEYS = {"names", "weights", "objective"}


def per_posture(ctx: _Ctx, a: np.ndarray, K: int | None, path: str) -> np.ndarray:
    """A Jacobian (or J^T W_x J) given once or per posture, as one per posture when there are K."""
    if a.ndim == 3:
        if K is None:
            raise ctx.err(path, f"a list of {a.shape[0]} matrices (one per posture) needs one inertia matrix per posture too "
                          "(mechanism.inertia as a list of matrices)")
        if a.shape[0] != K:
            raise ctx.err(path, f"expected {K} matrices, one per posture of mechanism.inertia; got {a.shape[0]}")
        return a
    return a if K is None else np.broadcast_to(a, (K, *a.shape)).copy()


def postures_table(ctx: _Ctx, data: dict, Mm: np.ndarray) -> tuple[str | None, list[str], np.ndarray | None]:
    """[postures]: (objective, names, weights); objective None for a single-posture config."""
    t = ctx.table(data, "postures", "postures", POSTURES_KEYS)
    if Mm.ndim == 2:
        if t is not None:
            raise ctx.err("postures", "only with several postures: postures_deg / postures_rad in [mechanism.planar] or "
                          "[mechanism.urdf], or mechanism.inertia as a list of matrices")
        return None, [], None
    K = Mm.shape[0]
    t = t or {}
    objective = ctx.string(t, "objective", "postures.objective", choices=OBJECTIVES, default="mean_log")
    names = ctx.strings(t, "names", "postures.names", K) or [f"posture {k + 1}" for k in range(K)]
    weights = ctx.vector(t, "weights", "postures.weights", K, positive=True, what=" (one per posture)")
    if weights is not None and objective != "mean_log":
        raise ctx.err("postures.weights", f"only used by objective = 'mean_log' ({objective!r} maximizes the smallest value)")
    return objective, names, weights


def joint_angles(ctx: _Ctx, t: dict, path: str, n: int, joints: list[str], base_dir: Path,
                 limits: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Joint angles in radians: (n,) from posture_deg / posture_rad, or (K, n) from postures_deg /
    postures_rad (a list of K postures, a CSV file of them, or a table that samples them: see
    `_sampled_postures`; ``limits`` (n, 2) radians, NaN where unknown, are its default ranges). The
    key states the unit.

    Also returns the CSV's other numeric columns by name, (K,) each and converted alike (a URDF's
    joints outside the chain follow them), or {}.
    """
    given = [k for k in POSTURE_KEYS if k in t]
    if len(given) != 1:
        raise ctx.err(path, "give exactly one of " + ", ".join(f"'{k}'" for k in POSTURE_KEYS)
                      + " (joint angles, units stated by the key; postures_*: several postures, as a list, a CSV file "
                      "or a table { count, seed, ranges } that samples them)"
                      + (f"; got {', '.join(given)}" if given else ""))
    key = given[0]
    kp = f"{path}.{key}"
    columns: dict[str, np.ndarray] = {}
    if key.startswith("posture_"):
        q = ctx.vector(t, key, kp, n, what=" (one per joint)")
    elif isinstance(t[key], str):
        q, columns = _postures_csv(ctx, kp, base_dir / t[key] if not Path(t[key]).is_absolute() else Path(t[key]), n, joints)
    elif isinstance(t[key], dict):
        unit_limits = None if limits is None else (np.rad2deg(limits) if key.endswith("_deg") else limits)
        q = _sampled_postures(ctx, kp, t[key], n, joints, unit_limits)
    else:
        v = t[key]
        if not isinstance(v, list) or not v:
            raise ctx.err(kp, f"expected a list of postures (each a list of {n} joint angles), a CSV file name or a table "
                          f"{{ count, seed, ranges }} that samples them; got {_tname(v)}")
        q = np.stack([ctx.vector({"q": row}, "q", f"{kp}[{k}]", n, what=" (one per joint)") for k, row in enumerate(v)])
    if key.endswith("_deg"):
        return np.deg2rad(q), {c: np.deg2rad(a) for c, a in columns.items()}
    return q, columns


SAMPLE_KEYS = {"count", "seed", "ranges"}
#: the most postures a sample draws (each is a mechanism evaluation; a trajectory file has no limit)
MAX_SAMPLED_POSTURES = 100_000


def _sampled_postures(ctx: _Ctx, key: str, spec: dict, n: int, joints: list[str], limits: np.ndarray | None) -> np.ndarray:
    """``{ count = K, seed = S, ranges = [[lo, hi], ...] }``: K postures drawn uniformly and independently
    per joint from the ranges (in the key's unit; default: a URDF's joint limits), reproducible by seed.

    Why uniform per joint: it weighs the joint space evenly, what a design for the whole workspace
    (rather than for a trajectory) asks for; the sampled angles are recorded in the result's source.
    """
    ctx.no_unknown(spec, key, SAMPLE_KEYS)
    count, seed = spec.get("count"), spec.get("seed", 0)
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= MAX_SAMPLED_POSTURES:
        raise ctx.err(f"{key}.count", f"expected an integer from 1 to {MAX_SAMPLED_POSTURES} (how many postures to sample); "
                      f"got {_tname(count) if count is not None else 'none'}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ctx.err(f"{key}.seed", f"expected a non-negative integer; got {_tname(seed)}")
    if "ranges" in spec:
        r = ctx.matrix(spec, "ranges", f"{key}.ranges", (n, 2))
    elif limits is not None and np.all(np.isfinite(limits)):
        r = limits
    else:
        unknown = list(joints) if limits is None else [joints[i] for i in np.flatnonzero(~np.isfinite(limits[:, 0]))]
        raise ctx.err(f"{key}.ranges", f"missing: [low, high] per joint (no limits known for {', '.join(unknown)})")
    bad = np.flatnonzero(~(r[:, 0] < r[:, 1]))
    if bad.size:
        raise ctx.err(f"{key}.ranges", f"expected low < high for every joint; {joints[bad[0]]} has {r[bad[0]].tolist()}")
    return np.random.default_rng(seed).uniform(r[:, 0], r[:, 1], size=(count, n))


def _postures_csv(ctx: _Ctx, key: str, f: Path, n: int, joints: list[str]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """A (K, n) array of joint angles from a CSV file: one row per posture, ``#`` comments allowed.

    With a header row of column names, the chain's joints are picked by name; the other columns
    whose values are all finite numbers are returned by name (e.g. time, or joints outside the
    chain), the rest ignored. Without a header, each row holds exactly n angles in joint order.
    """
    try:
        lines = f.read_text().splitlines()
    except OSError as exc:
        raise ctx.err(key, f"cannot read {f}: {exc.strerror}") from None
    rows = [(i + 1, [c.strip() for c in line.split(",")]) for i, line in enumerate(lines)
            if line.strip() and not line.lstrip().startswith("#")]
    if not rows:
        raise ctx.err(key, f"{f.name}: no postures")

    def number(c: str) -> float | None:
        try:
            return float(c)
        except ValueError:
            return None

    cols = list(range(n))
    if any(number(c) is None for c in rows[0][1]):
        header = rows[0][1]
        missing = [j for j in joints if j not in header]
        if missing:
            raise ctx.err(key, f"{f.name}: the header has no column for joint(s) {', '.join(missing)} "
                          f"(columns: {', '.join(header)})")
        twice = sorted({h for h in header if header.count(h) > 1})
        if twice:
            raise ctx.err(key, f"{f.name}: the header names column(s) {', '.join(twice)} more than once")
        cols = [header.index(j) for j in joints]
        width, rows = len(header), rows[1:]
        if not rows:
            raise ctx.err(key, f"{f.name}: no postures after the header")
    else:
        header, width = [], n
    q = np.empty((len(rows), n))
    for k, (line, cells) in enumerate(rows):
        if len(cells) != width:
            raise ctx.err(key, f"{f.name}, line {line}: expected {width} comma-separated values; got {len(cells)}")
        for i, c in enumerate(cols):
            v = number(cells[c])
            if v is None or not math.isfinite(v):
                raise ctx.err(key, f"{f.name}, line {line}: expected a finite number for {joints[i]}; got {cells[c]!r}")
            q[k, i] = v
    columns = {}
    for c, name in enumerate(header):
        vals = [number(cells[c]) for _, cells in rows]
        if name not in joints and all(v is not None and math.isfinite(v) for v in vals):
            columns[name] = np.asarray(vals, float)
    return q, columns
