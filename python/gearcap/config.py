"""The gearcap configuration file (TOML): a mechanism at one or more postures, its motors, task weights and gearing.

`load_config(path)` reads and validates a file and returns a `Problem`: the numbers gearcap works on
(M_m, J^T W_x J, rotor inertias, W_phi, the patterns to optimize, an as-built structure matrix) plus
what is needed to report them (names, units, where they came from). Every error is a `ConfigError`
(a `GearcapError`) whose one-line message names the file and the key path, e.g.
``robot.toml: mechanism.planar.masses: expected 3 numbers (one per link); got 2``.

Several postures (``postures_deg`` / ``postures_rad``, a list or a CSV file; or stacked matrices)
ask for one design for all of them: ``[postures]`` gives their names, weights and the objective
(`gearcap.optimize_over_postures`).

A result file written by ``gearcap optimize --out`` is also accepted: its ``inputs`` section is a
config in the matrices form, so results can be checked in and re-run. See docs/config.md.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._core import GearcapError
from ._validate import ConfigError, _Ctx, _is_num, _tname
from .bounded import limits_spec, parse_limits
from .catalog import catalog_spec, parse_catalog
from .config_postures import POSTURE_KEYS, joint_angles, per_posture, postures_table
from .patterns import PATTERN_NAMES as _PATTERNS
from .patterns import named_pattern
from .postures import OBJECTIVES  # noqa: F401  (re-exported: what [postures] objective accepts)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["ConfigError", "Problem", "load_config", "parse_config", "parse_pattern", "paper_problem", "PATTERN_NAMES", "DEFAULT_PATTERNS"]

#: the pattern names a config or --pattern accepts: every name `gearcap.named_pattern` knows
PATTERN_NAMES = tuple(_PATTERNS)
#: the patterns studied when a config names none
DEFAULT_PATTERNS = ("diagonal", "upper", "lower", "full")


@dataclass
class Problem:
    """One mechanism at one posture or at K postures, with its motors and the gearing questions asked about it.

    With K postures (``objective`` set), Mm and JtWJ are (K, n, n) and J is (K, m, n): one design is
    sought for all of them.
    """

    name: str
    Mm: np.ndarray  # (n, n) link inertia matrix, or (K, n, n)
    JtWJ: np.ndarray  # (n, n) J^T W_x J, or (K, n, n)
    rotor_inertia: np.ndarray  # (n,)
    w_phi: np.ndarray | None = None  # (n,) or None (ones)
    J: np.ndarray | None = None  # (m, n) or (K, m, n) Jacobian when known
    w_x: np.ndarray | None = None  # (m,) task weights when J is known
    patterns: list[tuple[str, np.ndarray]] = field(default_factory=list)  # (label, bool (n, n))
    as_built: np.ndarray | None = None  # (n, n)
    joint_names: list[str] = field(default_factory=list)
    actuator_names: list[str] = field(default_factory=list)
    output_names: list[str] = field(default_factory=list)
    units: dict[str, str] = field(default_factory=dict)
    kind: str = "matrices"  # matrices | planar | urdf
    source: dict[str, Any] = field(default_factory=dict)  # provenance: the mechanism table as given
    notes: list[str] = field(default_factory=list)
    plot: dict[str, Any] = field(default_factory=dict)
    path: str | None = None
    objective: str | None = None  # None: one posture; else one design for K postures (postures.OBJECTIVES)
    posture_names: list[str] = field(default_factory=list)  # K names when objective is set
    posture_weights: np.ndarray | None = None  # (K,) for "mean_log", None: equal
    catalog: list[list[np.ndarray]] | None = None  # n x n sorted arrays of available gear ratios, or None
    catalog_neighbors: int | None = 2  # catalog ratios tried on each side of each optimal entry (None: all)
    ratio_max: np.ndarray | None = None  # (n, n) largest gear-ratio magnitudes (inf: none), or None: no limits
    ratio_min: np.ndarray | None = None  # (n, n) smallest gear-ratio magnitudes, or None
    motor_candidates: tuple | None = None  # candidate motors (`gearcap.motors.Motor`) to choose from, or None
    motor_allowed: list[list[str]] | None = None  # per transmission line, the candidates' names allowed (None: all)

    @property
    def n(self) -> int:
        return int(self.Mm.shape[-1])

    @property
    def multi_posture(self) -> bool:
        return self.objective is not None

    @property
    def postures(self) -> int:
        """K, the number of postures (1 for a single-posture problem)."""
        return int(self.Mm.shape[0]) if self.multi_posture else 1

    def inputs(self) -> dict[str, Any]:
        """This problem as a config dict in the matrices form (what ``--out`` files store as ``inputs``)."""
        mech: dict[str, Any] = {"inertia": self.Mm.tolist()}
        if self.J is not None:
            mech["jacobian"] = self.J.tolist()
        else:
            mech["jtwj"] = self.JtWJ.tolist()
        if self.joint_names:
            mech["joints"] = list(self.joint_names)
        if self.output_names and self.J is not None:
            mech["outputs"] = list(self.output_names)
        motors: dict[str, Any] = {"rotor_inertia": self.rotor_inertia.tolist()}
        if self.w_phi is not None:
            motors["w_phi"] = self.w_phi.tolist()
        if self.actuator_names:
            motors["names"] = list(self.actuator_names)
        if self.motor_candidates is not None:
            motors["candidates"] = [m.spec() for m in self.motor_candidates]
            if self.motor_allowed is not None:
                motors["allowed"] = [list(a) for a in self.motor_allowed]
        out: dict[str, Any] = {"name": self.name, "mechanism": mech, "motors": motors}
        if self.units:
            out["units"] = dict(self.units)
        if self.w_x is not None:
            out["task"] = {"w_x": self.w_x.tolist()}
        gearing: dict[str, Any] = {}
        if self.patterns:
            gearing["pattern"] = [lab if lab in PATTERN_NAMES else p.astype(int).tolist() for lab, p in self.patterns]
        if self.as_built is not None:
            gearing["as_built"] = self.as_built.tolist()
        if self.catalog is not None:
            gearing["catalog"] = catalog_spec(self.catalog)
            gearing["catalog_neighbors"] = "all" if self.catalog_neighbors is None else self.catalog_neighbors
        for key in ("ratio_max", "ratio_min"):
            if getattr(self, key) is not None:
                gearing[key] = limits_spec(getattr(self, key))
        if gearing:
            out["gearing"] = gearing
        if self.plot:
            out["plot"] = dict(self.plot)
        if self.multi_posture:
            post: dict[str, Any] = {"names": list(self.posture_names), "objective": self.objective}
            if self.posture_weights is not None:
                post["weights"] = self.posture_weights.tolist()
            out["postures"] = post
        return out


# ----------------------------------------------------------------------------------------------
# patterns


def parse_pattern(spec, n: int, where: str = "pattern", origin: str = "pattern") -> tuple[str, np.ndarray]:
    """A pattern given as a name, a 0/1 (or bool) matrix, or a path to a file holding one.

    Returns ``(label, bool (n, n) array)``. Files: .toml/.json with a ``pattern`` key (or the top-level
    JSON list), otherwise whitespace- or comma-separated 0/1 rows.
    """
    ctx = _Ctx(origin)
    if isinstance(spec, str):
        if spec in PATTERN_NAMES:
            return spec, named_pattern(spec, n)
        p = Path(spec)
        if not p.exists():
            raise ctx.err(where, f"expected a pattern name ({', '.join(PATTERN_NAMES)}) or a file; got {spec!r}")
        return p.name, _pattern_matrix(_read_pattern_file(p, ctx, where), n, ctx, where)
    return "custom", _pattern_matrix(spec, n, ctx, where)


def _read_pattern_file(p: Path, ctx: _Ctx, where: str):
    try:
        text = p.read_text()
    except OSError as exc:
        raise ctx.err(where, f"cannot read {p}: {exc.strerror}") from None
    try:
        if p.suffix == ".toml":
            d = tomllib.loads(text)
            if "pattern" not in d:
                raise ctx.err(where, f"{p.name}: expected a 'pattern' key")
            return d["pattern"]
        if p.suffix == ".json":
            d = json.loads(text)
            return d["pattern"] if isinstance(d, dict) else d
        rows = [r.replace(",", " ").split() for r in text.splitlines() if r.strip() and not r.lstrip().startswith("#")]
        return [[float(x) for x in r] for r in rows]
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, ValueError, KeyError) as exc:
        raise ctx.err(where, f"{p.name}: cannot parse a 0/1 matrix ({exc})") from None


def _pattern_matrix(v, n: int, ctx: _Ctx, where: str) -> np.ndarray:
    try:
        a = np.asarray(v)
    except Exception:
        a = np.asarray([], dtype=float)
    if a.dtype == object or a.ndim != 2 or a.dtype.kind not in "biuf":
        raise ctx.err(where, "expected a pattern name or a 0/1 matrix")
    if a.shape != (n, n):
        raise ctx.err(where, f"expected shape ({n}, {n}); got {a.shape}")
    if not np.all((a == 0) | (a == 1)):
        raise ctx.err(where, "expected only 0 and 1 (or true/false) entries")
    p = a.astype(bool)
    # structurally singular: no A with this pattern is invertible (then A.C. = 0 for every choice)
    rng = np.random.default_rng(12345)
    if abs(np.linalg.det(np.where(p, rng.uniform(0.5, 1.5, (n, n)), 0.0))) < 1e-12:
        raise ctx.err(where, "structurally singular: no structure matrix with this pattern is invertible")
    return p


# ----------------------------------------------------------------------------------------------
# the file

TOP_KEYS = {"name", "units", "mechanism", "motors", "task", "gearing", "plot", "postures"}
UNIT_KEYS = {"inertia", "length", "angle", "note"}
MECH_KEYS = {"inertia", "jacobian", "jtwj", "joints", "outputs", "planar", "urdf"}
PLANAR_KEYS = {"lengths", "masses", "com", "inertias", *POSTURE_KEYS, "end_effector", "outputs", "joints"}
URDF_KEYS = {"file", "example_robot_data", "joints", *POSTURE_KEYS, "other_joints_deg", "other_joints_rad",
             "end_effector", "outputs", "reference_frame", "transmissions"}
MOTOR_KEYS = {"rotor_inertia", "w_phi", "names", "candidates", "allowed"}
TASK_KEYS = {"w_x"}
GEARING_KEYS = {"pattern", "as_built", "catalog", "catalog_neighbors", "ratio_max", "ratio_min"}
PLOT_KEYS = {"format", "slice", "span"}


def load_config(path: str | Path) -> Problem:
    """Read and validate a TOML config (or a JSON result file written by ``--out``)."""
    p = Path(path)
    origin = str(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{origin}: no such file") from None
    except OSError as exc:
        raise ConfigError(f"{origin}: cannot read ({exc.strerror})") from None
    if p.suffix == ".json":
        try:
            doc = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{origin}: not valid JSON ({exc})") from None
        if not isinstance(doc, dict) or "inputs" not in doc:
            raise ConfigError(f"{origin}: a JSON input must be a gearcap result file with an 'inputs' section")
        data = doc["inputs"]
        if not isinstance(data, dict):
            raise ConfigError(f"{origin}: inputs: expected an object")
    else:
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except UnicodeDecodeError:
            raise ConfigError(f"{origin}: not a UTF-8 text file") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{origin}: invalid TOML ({exc})") from None
    return parse_config(data, origin=origin, base_dir=p.parent)


def parse_config(data: dict, origin: str = "config", base_dir: str | Path = ".") -> Problem:
    """Validate a config already parsed into a dict (see `load_config`)."""
    ctx = _Ctx(origin)
    base_dir = Path(base_dir)
    ctx.no_unknown(data, "", TOP_KEYS)
    name = ctx.string(data, "name", "name", default=None)
    units_t = ctx.table(data, "units", "units", UNIT_KEYS) or {}
    units = {k: ctx.string(units_t, k, f"units.{k}") for k in units_t}

    mech = ctx.table(data, "mechanism", "mechanism", MECH_KEYS, required=True)
    forms = [k for k in ("planar", "urdf") if k in mech]
    matrix_keys = [k for k in ("inertia", "jacobian", "jtwj") if k in mech]
    if len(forms) + bool(matrix_keys) != 1:
        given = forms + (["inertia/jacobian/jtwj"] if matrix_keys else [])
        raise ctx.err("mechanism", "expected exactly one of: matrices (inertia with jacobian or jtwj), "
                      f"[mechanism.planar], [mechanism.urdf]; got {', '.join(given) if given else 'none'}")

    task = ctx.table(data, "task", "task", TASK_KEYS) or {}
    motors = ctx.table(data, "motors", "motors", MOTOR_KEYS) or {}
    gearing = ctx.table(data, "gearing", "gearing", GEARING_KEYS) or {}
    plot = ctx.table(data, "plot", "plot", PLOT_KEYS) or {}

    J = None
    jtwj_given = None
    joint_names: list[str] = []
    output_names: list[str] = []
    actuator_names: list[str] = []
    notes: list[str] = []
    urdf_rotors = None
    urdf_A = None
    source: dict[str, Any] = {}

    if matrix_keys:
        kind = "matrices"
        if "inertia" not in mech:
            raise ctx.err("mechanism.inertia", "missing (the link inertia matrix M_m)")
        # one (n, n) matrix, or a list of K, one per posture (then J or J^T W_x J may be one for all)
        Mm = ctx.matrices(mech, "inertia", "mechanism.inertia")
        n = Mm.shape[-1]
        Mm = ctx.spd_stack(Mm, "mechanism.inertia", "M_m")
        K = Mm.shape[0] if Mm.ndim == 3 else None
        if ("jacobian" in mech) == ("jtwj" in mech):
            raise ctx.err("mechanism", "give exactly one of 'jacobian' (J) and 'jtwj' (J^T W_x J)")
        if "jacobian" in mech:
            J = per_posture(ctx, ctx.matrices(mech, "jacobian", "mechanism.jacobian", (None, n)), K, "mechanism.jacobian")
        else:
            jtwj_given = ctx.matrices(mech, "jtwj", "mechanism.jtwj", (n, n))
            jtwj_given = per_posture(ctx, ctx.spd_stack(jtwj_given, "mechanism.jtwj", "J^T W_x J"), K, "mechanism.jtwj")
        joint_names = ctx.strings(mech, "joints", "mechanism.joints", n) or []
        if J is not None:
            output_names = ctx.strings(mech, "outputs", "mechanism.outputs", J.shape[-2]) or []
        elif "outputs" in mech:
            raise ctx.err("mechanism.outputs", "only meaningful with 'jacobian'")
        source = {"kind": "matrices"}
    elif "planar" in mech:
        kind = "planar"
        for k in ("joints", "outputs"):
            if k in mech:
                raise ctx.err(f"mechanism.{k}", "put it inside [mechanism.planar]")
        pl = ctx.table(mech, "planar", "mechanism.planar", PLANAR_KEYS)
        Mm, J, joint_names, output_names, q = _planar(ctx, pl, base_dir)
        n = Mm.shape[-1]
        units.setdefault("inertia", "kg m^2 (if lengths in m and masses in kg)")
        source = {"kind": "planar", "planar": pl}
        if q.ndim == 2:
            source["postures_rad"] = q.tolist()
    else:
        kind = "urdf"
        for k in ("joints", "outputs"):
            if k in mech:
                raise ctx.err(f"mechanism.{k}", "put it inside [mechanism.urdf]")
        ut = ctx.table(mech, "urdf", "mechanism.urdf", URDF_KEYS)
        info = _urdf(ctx, ut, base_dir)
        Mm, J, joint_names, output_names = info["Mm"], info["J"], info["joints"], info["outputs"]
        n = Mm.shape[-1]
        urdf_A, urdf_rotors, actuator_names = info.get("A"), info.get("rotor_inertia"), info.get("actuators", [])
        notes += info.get("notes", [])
        units.setdefault("inertia", "kg m^2")
        units.setdefault("length", "m")
        source = {"kind": "urdf", "urdf": {k: v for k, v in ut.items()}, "urdf_path": info["path"]}
        if info["q"].ndim == 2:
            source["postures_rad"] = info["q"].tolist()
        if info["follow"]:
            source["outside_joints_rad"] = {c: a.tolist() for c, a in info["follow"].items()}

    # task weights
    w_x = None
    if "w_x" in task:
        if J is None:
            raise ctx.err("task.w_x", "needs the Jacobian; 'mechanism.jtwj' already includes W_x")
        w_x = ctx.vector(task, "w_x", "task.w_x", J.shape[-2], positive=True, what=" (one per row of J)")
    if J is not None:
        m = J.shape[-2]
        JtWJ = np.einsum("...ki,k,...kj->...ij", J, w_x if w_x is not None else np.ones(m), J)
        JtWJ = 0.5 * (JtWJ + np.swapaxes(JtWJ, -1, -2))
        for k, jj in enumerate(JtWJ.reshape(-1, n, n)):
            if m < n or np.linalg.matrix_rank(jj, tol=1e-12 * max(np.max(np.abs(jj)), 1e-300)) < n:
                where = {"matrices": "mechanism.jacobian", "planar": "mechanism.planar.outputs", "urdf": "mechanism.urdf.outputs"}[kind]
                if JtWJ.ndim == 3 and m >= n:  # several postures: name the one that is singular
                    where = "mechanism.jacobian" if kind == "matrices" else \
                        f"mechanism.{kind}.{next(key for key in POSTURE_KEYS if key in mech[kind])}"
                    where += f"[{k}]"
                raise ctx.err(where, f"J^T W_x J is singular: the {m} task coordinate(s) do not determine the {n} joint "
                              "rates (use more outputs or fewer joints, or move away from a singular posture)")
    else:
        JtWJ = jtwj_given

    # motors
    rot = ctx.vector(motors, "rotor_inertia", "motors.rotor_inertia", n, positive=True, what=" (one per transmission line)")
    if rot is None:
        if urdf_rotors is not None and np.all(np.isfinite(urdf_rotors)):
            rot = urdf_rotors
        elif urdf_rotors is not None:
            missing = [actuator_names[i] for i in np.flatnonzero(~np.isfinite(urdf_rotors))]
            raise ctx.err("motors.rotor_inertia", f"missing: the URDF gives no rotor inertia for {', '.join(missing)}")
        else:
            raise ctx.err("motors.rotor_inertia", f"missing (expected {n} rotor inertias, one per transmission line)")
    elif urdf_rotors is not None and np.any(np.isfinite(urdf_rotors)):
        notes.append("motors.rotor_inertia overrides the rotor inertias found in the URDF")
    w_phi = ctx.vector(motors, "w_phi", "motors.w_phi", n, positive=True, what=" (one per transmission line)")
    names = ctx.strings(motors, "names", "motors.names", n)
    if names:
        actuator_names = names
    candidates, allowed = _motor_candidates(ctx, motors, n)
    if candidates is not None and w_phi is None and any(m.w_phi != 1.0 for m in candidates):
        notes.append("motors.w_phi is not given: the configured motors are compared with the candidates at W_phi = 1 "
                     "(give w_phi = torque^2 there to compare like with like)")

    # gearing
    patterns: list[tuple[str, np.ndarray]] = []
    if "pattern" in gearing:
        specs = _pattern_specs(gearing["pattern"])
        for k, s in enumerate(specs):
            key = "gearing.pattern" if len(specs) == 1 else f"gearing.pattern[{k}]"
            if isinstance(s, str) and s not in PATTERN_NAMES:
                s = str((base_dir / s)) if not Path(s).is_absolute() else s
            patterns.append(parse_pattern(s, n, key, origin))
    as_built = None
    if "as_built" in gearing:
        as_built = ctx.matrix(gearing, "as_built", "gearing.as_built", (n, n))
        if abs(np.linalg.det(as_built)) == 0.0:
            raise ctx.err("gearing.as_built", "singular structure matrix (A.C. = 0)")
        if urdf_A is not None:
            notes.append("gearing.as_built overrides the URDF transmissions")
    elif urdf_A is not None:
        as_built = urdf_A

    catalog, neighbors = _catalog(ctx, gearing, n)
    ratio_max, ratio_min = _limits(ctx, gearing, n)

    # plot options
    fmt = ctx.string(plot, "format", "plot.format", choices=("png", "svg"))
    plot_opts: dict[str, Any] = {}
    if fmt:
        plot_opts["format"] = fmt
    if "slice" in plot:
        s = plot["slice"]
        ok = (isinstance(s, list) and len(s) == 2 and all(isinstance(e, list) and len(e) == 2 and all(isinstance(i, int) and not isinstance(i, bool) for i in e) for e in s))
        if not ok:
            raise ctx.err("plot.slice", "expected two [row, column] entries of A, e.g. [[0, 0], [1, 1]]")
        for e in s:
            if not all(0 <= i < n for i in e):
                raise ctx.err("plot.slice", f"entry {e} is outside a ({n}, {n}) matrix (indices start at 0)")
        if s[0] == s[1]:
            raise ctx.err("plot.slice", "the two entries must differ")
        plot_opts["slice"] = s
    if "span" in plot:
        sp = plot["span"]
        if not _is_num(sp) or not sp > 1:
            raise ctx.err("plot.span", f"expected a number > 1 (the slice covers optimum/span .. optimum*span); got {_tname(sp)}")
        plot_opts["span"] = float(sp)

    objective, posture_names, posture_weights = postures_table(ctx, data, Mm)

    return Problem(
        name=name or (Path(origin).stem if origin not in ("config", "") else "mechanism"),
        Mm=Mm, JtWJ=JtWJ, rotor_inertia=rot, w_phi=w_phi, J=J, w_x=w_x, patterns=patterns, as_built=as_built,
        joint_names=joint_names, actuator_names=actuator_names, output_names=output_names, units=units, kind=kind,
        source=source, notes=notes, plot=plot_opts, path=origin,
        objective=objective, posture_names=posture_names, posture_weights=posture_weights,
        catalog=catalog, catalog_neighbors=neighbors, ratio_max=ratio_max, ratio_min=ratio_min,
        motor_candidates=candidates, motor_allowed=allowed,
    )


def _motor_candidates(ctx: _Ctx, motors: dict, n: int):
    """motors.candidates (motors to choose from: name, rotor_inertia, w_phi or torque) and motors.allowed (per
    line, the names allowed), checked by `gearcap.motors`."""
    from .motors import _candidates, parse_motors

    if "candidates" not in motors:
        if "allowed" in motors:
            raise ctx.err("motors.allowed", "needs motors.candidates (the motors to choose from)")
        return None, None
    try:
        cands = parse_motors(motors["candidates"], "motors.candidates")
        allowed = motors.get("allowed")
        if allowed is not None:
            _candidates(allowed, cands, n, "motors.allowed")
            if not all(isinstance(e, str) for line in allowed for e in line):
                raise GearcapError("motors.allowed: expected motor names (strings)")
    except GearcapError as exc:
        raise ctx.err("", str(exc)) from None
    return cands, None if allowed is None else [list(line) for line in allowed]


def _has_bool(x) -> bool:
    """Whether a TOML value holds a boolean anywhere (in its lists and tables too)."""
    if isinstance(x, dict):
        x = list(x.values())
    return isinstance(x, bool) or (isinstance(x, list) and any(_has_bool(e) for e in x))


def _limits(ctx: _Ctx, gearing: dict, n: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """gearing.ratio_max / ratio_min (any form of `gearcap.bounded.parse_limits`), as (n, n) arrays or None."""
    out = []
    for key, default in (("ratio_max", np.inf), ("ratio_min", 0.0)):
        if key not in gearing:
            out.append(None)
            continue
        v = gearing[key]
        if _has_bool(v):  # numpy would read true as 1
            raise ctx.err(f"gearing.{key}", f"expected gear-ratio limits (numbers >= 0, inf for none); got {_tname(v)}")
        try:
            out.append(parse_limits(v, n, f"gearing.{key}", default))
        except GearcapError as exc:
            raise ctx.err("", str(exc)) from None
    hi, lo = out
    if hi is not None and lo is not None and np.any(lo > hi):
        i, j = (int(x) for x in np.argwhere(lo > hi)[0])
        raise ctx.err("gearing.ratio_min", f"entry ({i}, {j}) is {lo[i, j]:g}, above gearing.ratio_max's {hi[i, j]:g}")
    return hi, lo


def _catalog(ctx: _Ctx, gearing: dict, n: int) -> tuple[list[list[np.ndarray]] | None, int | None]:
    """gearing.catalog (any form of `gearcap.catalog.parse_catalog`) and gearing.catalog_neighbors."""
    if "catalog" not in gearing:
        if "catalog_neighbors" in gearing:
            raise ctx.err("gearing.catalog_neighbors", "needs gearing.catalog (the available gear ratios)")
        return None, 2
    v = gearing["catalog"]

    def nums(x, empty_ok=False):
        return isinstance(x, list) and (bool(x) or empty_ok) and all(_is_num(e) for e in x)

    ok = (nums(v) or (isinstance(v, dict) and all(nums(x, True) for x in v.values()))
          or (isinstance(v, list) and v and (all(nums(r) for r in v)
                                             or all(isinstance(r, list) and r and all(nums(c, True) for c in r) for r in v))))
    if not ok:
        raise ctx.err("gearing.catalog", f"expected a list of gear ratios, e.g. [30, 50, 80, 100]; a table "
                      f"{{diagonal = [...], off_diagonal = [...]}}; {n} such lists (one per joint); or {n} x {n} "
                      f"(one per entry); got {_tname(v)}")
    try:
        catalog = parse_catalog(v, n, "gearing.catalog")
    except GearcapError as exc:
        raise ctx.err("", str(exc)) from None
    nb = gearing.get("catalog_neighbors", 2)
    if nb == "all":
        return catalog, None
    if not isinstance(nb, int) or isinstance(nb, bool) or nb < 1:
        raise ctx.err("gearing.catalog_neighbors", f"expected a positive integer (catalog ratios tried on each side of "
                      f"each optimal gear ratio) or \"all\"; got {_tname(nb)}")
    return catalog, nb


def _pattern_specs(spec) -> list:
    """``pattern`` holds one spec (a name/file or a matrix) or a list of them."""
    if isinstance(spec, list) and spec and all(isinstance(e, str) or (isinstance(e, list) and e and isinstance(e[0], list)) for e in spec):
        return list(spec)
    return [spec]


def _planar(ctx: _Ctx, pl: dict, base_dir: Path):
    from .models.planar import PLANAR_OUTPUTS, planar_chain

    path = "mechanism.planar"
    for k in ("lengths", "masses", "inertias"):
        if k not in pl:
            raise ctx.err(f"{path}.{k}", "missing")
    L = ctx.vector(pl, "lengths", f"{path}.lengths", positive=True)
    n = L.shape[0]
    m = ctx.vector(pl, "masses", f"{path}.masses", n, positive=True, what=" (one per link)")
    inertias = ctx.vector(pl, "inertias", f"{path}.inertias", n, what=" (centroidal, about the joint axis, one per link)")
    if np.any(inertias < 0):
        raise ctx.err(f"{path}.inertias", "expected values >= 0")
    if "com" in pl:
        c = pl["com"]
        if isinstance(c, list) and len(c) == n and all(_is_num(x) for x in c):
            com = np.stack([np.asarray(c, float), np.zeros(n)], 1)
        elif isinstance(c, list) and len(c) == n and all(isinstance(r, list) and len(r) == 2 and all(_is_num(x) for x in r) for r in c):
            com = np.asarray(c, float)
        else:
            raise ctx.err(f"{path}.com", f"expected {n} distances along the links or {n} [x, y] pairs in the link frames")
    else:
        com = np.stack([L / 2, np.zeros(n)], 1)
    joints = ctx.strings(pl, "joints", f"{path}.joints", n) or [f"joint{i + 1}" for i in range(n)]
    q, _ = joint_angles(ctx, pl, path, n, joints, base_dir)  # a planar chain has no joints outside it
    ee = ctx.vector(pl, "end_effector", f"{path}.end_effector", 2, what=" ([x, y] in the last link's frame)")
    outs = ctx.strings(pl, "outputs", f"{path}.outputs")
    if outs is not None:
        bad = [o for o in outs if o not in PLANAR_OUTPUTS]
        if bad or not outs:
            raise ctx.err(f"{path}.outputs", f"expected a non-empty subset of {list(PLANAR_OUTPUTS)}; got {outs}")
    per = [planar_chain(L, m, com, inertias, qk, end_effector=ee, outputs=outs) for qk in np.atleast_2d(q)]
    Mm, J = (np.stack([r[i] for r in per]) if q.ndim == 2 else per[0][i] for i in (0, 1))
    return Mm, J, joints, list(per[0][2]), q


def _urdf(ctx: _Ctx, ut: dict, base_dir: Path) -> dict:
    from .models import urdf as urdf_mod

    path = "mechanism.urdf"
    has_file, has_erd = "file" in ut, "example_robot_data" in ut
    if has_file == has_erd:
        raise ctx.err(path, "give exactly one of 'file' (a URDF path) and 'example_robot_data' (a path inside that package)")
    if has_file:
        f = Path(ctx.string(ut, "file", f"{path}.file"))
        fpath = f if f.is_absolute() else base_dir / f
        if not fpath.exists():
            raise ctx.err(f"{path}.file", f"no such file: {fpath}")
    else:
        rel = ctx.string(ut, "example_robot_data", f"{path}.example_robot_data")
        try:
            root = urdf_mod.example_robot_data_dir()
        except GearcapError as exc:
            raise ctx.err(f"{path}.example_robot_data", str(exc)) from None
        fpath = root / rel
        if not fpath.exists():
            raise ctx.err(f"{path}.example_robot_data", f"no file {rel!r} in example-robot-data ({root})")
    joints = ctx.strings(ut, "joints", f"{path}.joints")
    if joints is not None and not joints:
        raise ctx.err(f"{path}.joints", "expected at least one joint")
    if "end_effector" not in ut:
        raise ctx.err(f"{path}.end_effector", "missing (the name of a link or frame)")
    ee = ctx.string(ut, "end_effector", f"{path}.end_effector")
    outs = ctx.strings(ut, "outputs", f"{path}.outputs")
    if outs is not None:
        bad = [o for o in outs if o not in urdf_mod.URDF_OUTPUTS]
        if bad or not outs:
            raise ctx.err(f"{path}.outputs", f"expected a non-empty subset of {list(urdf_mod.URDF_OUTPUTS)}; got {outs}")
    ref = ctx.string(ut, "reference_frame", f"{path}.reference_frame", choices=urdf_mod.REFERENCE_FRAMES,
                     default="local_world_aligned")
    use_tr = ctx.boolean(ut, "transmissions", f"{path}.transmissions", True)
    others: dict[str, float] = {}
    for key, conv in (("other_joints_deg", math.radians), ("other_joints_rad", float)):
        if key in ut:
            t = ut[key]
            if not isinstance(t, dict) or not all(_is_num(v) for v in t.values()):
                raise ctx.err(f"{path}.{key}", "expected a table of joint name = angle")
            others.update({k: conv(v) for k, v in t.items()})
    try:
        model = urdf_mod.load_model(fpath)
    except GearcapError as exc:
        raise ctx.err(path, str(exc)) from None
    if joints is None:
        joints = urdf_mod.actuated_joints(model)
    n = len(joints)
    q, columns = joint_angles(ctx, ut, path, n, joints, base_dir, limits=urdf_mod.joint_limits(model, joints))
    # a trajectory CSV (e.g. a joint-state log) may hold joints outside the chain: they follow it
    outside = set(urdf_mod.actuated_joints(model)) - set(joints)
    follow = {c: a for c, a in columns.items() if c in outside}
    for c in follow:
        if c in others:
            okey = next(k for k in ("other_joints_deg", "other_joints_rad") if k in ut and c in ut[k])
            raise ctx.err(f"{path}.{okey}", f"joint {c!r} is also a column of the postures file: give it in one place")
    try:
        per = [urdf_mod.mechanism_matrices(model, joints, qk, ee, outputs=outs, reference_frame=ref,
                                           other_joints={**others, **{c: float(a[k]) for c, a in follow.items()}})
               for k, qk in enumerate(np.atleast_2d(q))]
    except urdf_mod.UrdfInputError as exc:
        raise ctx.err(f"{path}.{exc.key}", str(exc)) from None
    Mm, J = (np.stack([r[i] for r in per]) if q.ndim == 2 else per[0][i] for i in (0, 1))
    info: dict[str, Any] = {"Mm": Mm, "J": J, "joints": joints, "outputs": list(per[0][2]), "path": str(fpath), "notes": [],
                            "q": q, "follow": follow}
    if follow:
        info["notes"].append(f"joints outside the chain set from the postures file at each posture: {', '.join(sorted(follow))}")
    if use_tr:
        from .models.transmissions import as_built_from_urdf

        try:
            tr = as_built_from_urdf(fpath, joints)
        except GearcapError as exc:
            raise ctx.err(f"{path}.transmissions", str(exc)) from None
        if tr is not None:
            info["A"], info["rotor_inertia"], info["actuators"] = tr.A, tr.rotor_inertia, tr.actuators
            info["notes"].append(f"as-built A and rotor inertias from {len(tr.transmissions)} URDF <transmission> element(s)")
    return info


# ----------------------------------------------------------------------------------------------
# the built-in example


def paper_problem() -> Problem:
    """Chen & Tsai's 2-DOF arm (Section VII) as a Problem: eqs. (57)-(58), I = (0.088, 0.1) kg cm^2.

    The patterns are the paper's two designs (individual joint drive and gear-coupled); the as-built
    design is left empty.
    """
    from .paper import J, MM, ROTOR_INERTIA

    n = 2
    return Problem(
        name="Chen & Tsai 2-DOF arm (Section VII)", Mm=MM.copy(), JtWJ=J.T @ J, rotor_inertia=ROTOR_INERTIA.copy(), J=J.copy(),
        patterns=[("diagonal", named_pattern("diagonal", n)), ("upper", named_pattern("upper", n))],
        joint_names=["joint1", "joint2"], output_names=["x", "y"],
        units={"inertia": "kg cm^2", "length": "cm"}, kind="matrices",
        source={"kind": "builtin", "reference": "Chen & Tsai, eqs. (57)-(58)"}, path=None,
    )
