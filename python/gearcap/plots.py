"""The figures of ``--plot DIR`` (matplotlib, optional extra ``gearcap[plot]``).

- `fig_inertia_match`: Fig. 2b, output acceleration against gear ratio of a 1-DOF drive (each joint
  alone, load (M_m)_ii, unit motor torque), optimum g = sqrt(I_L / I_i) marked (eqs. 5-7).
- `fig_capacity_slice`: A.C. (eq. 14) over a 2-D slice of gear ratios through the optimal design (two
  entries of A varied, the others held), optimal and as-built designs marked.
- `fig_acceleration_ellipse`: the end-effector acceleration ellipse of eq. (13), x'' = J M^-1 A xi with
  xi^T W_xi xi = 1 and W_xi = W_phi^-1 (the reading under which its volume is eq. 14's A.C.), for the
  as-built and optimal designs; for three or more task coordinates, its projections on the planes of
  the first three.

- `fig_posture_ratios` (a config with several postures, with the capacity slice of the design's
  score instead of the three above): each design's A.C. over the bound of eq. (42) at every posture.

Figures are built on `matplotlib.figure.Figure` (no pyplot state, any backend). Marked points carry a
``gid`` ("optimum", "optimal", "as_built") so that their data can be read back from the artists.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ._core import GearcapError
from .capacity import acceleration_capacity, inertia_match_1dof

__all__ = ["fig_inertia_match", "fig_capacity_slice", "fig_acceleration_ellipse", "fig_posture_ratios", "posture_score", "ellipse_matrix", "slice_entries",
           "write_plots"]


def _figure(**kw):
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise GearcapError("plots need matplotlib, which is not installed: pip install 'gearcap[plot]'") from None
    return Figure(**kw)


def _grid(k: int) -> tuple[int, int]:
    cols = min(k, 3)
    return (k + cols - 1) // cols, cols


def fig_inertia_match(Mm, rotor_inertia, as_built=None, joint_names=None, npts=400):
    """Fig. 2b for each joint as a 1-DOF drive: q'' = g xi / (I_L + I_i g^2) with xi = 1, I_L = (M_m)_ii."""
    Mm = np.asarray(Mm, float)
    rot = np.asarray(rotor_inertia, float)
    n = Mm.shape[0]
    rows, cols = _grid(n)
    fig = _figure(figsize=(4.2 * cols, 3.4 * rows), layout="constrained")
    for i in range(n):
        ax = fig.add_subplot(rows, cols, i + 1)
        IL, Ii = Mm[i, i], rot[i]
        g_opt, acc_max = (float(np.asarray(v).reshape(-1)[0]) for v in inertia_match_1dof(Ii, IL, 1.0))
        lo, hi = g_opt / 10, g_opt * 10
        if as_built is not None and as_built[i, i] != 0:
            gb = abs(float(as_built[i, i]))
            lo, hi = min(lo, gb / 2), max(hi, gb * 2)
        g = np.geomspace(lo, hi, npts)
        ax.plot(g, g / (IL + Ii * g**2), color="C0", gid="curve", label="output acceleration (unit torque)")
        ax.plot([g_opt], [acc_max], "*", color="C3", ms=12, gid="optimum",
                label=f"optimum g = {g_opt:.4g}, q'' = {acc_max:.4g}")
        if as_built is not None and as_built[i, i] != 0:
            gb = abs(float(as_built[i, i]))
            ax.plot([gb], [gb / (IL + Ii * gb**2)], "o", color="C2", gid="as_built", label=f"as built |A_ii| = {gb:.4g}")
        ax.set_xscale("log")
        name = joint_names[i] if joint_names else f"joint {i + 1}"
        ax.set_title(f"{name} as a 1-DOF drive", fontsize=10)
        ax.set_xlabel("gear ratio g")
        ax.set_ylabel("output acceleration q''")
        ax.legend(fontsize=7, loc="lower center")
    fig.suptitle("Principle of inertia match (Fig. 2b): I_L = (M_m)_ii, I_i = rotor inertia")
    return fig


def slice_entries(A_opt, requested=None) -> list[tuple[int, int]]:
    """The two entries of A varied in the slice: ``requested`` or the two largest entries of A_opt."""
    A_opt = np.asarray(A_opt, float)
    if requested is not None:
        ent = [tuple(int(i) for i in e) for e in requested]
        for e in ent:
            if A_opt[e] == 0:
                raise GearcapError(f"plot.slice: entry {list(e)} is zero in the optimal design; choose free entries")
        return ent
    flat = np.argsort(-np.abs(A_opt), axis=None, kind="stable")[:2]
    ent = [tuple(int(i) for i in np.unravel_index(k, A_opt.shape)) for k in flat]
    if any(A_opt[e] == 0 for e in ent):
        raise GearcapError("the capacity slice needs two non-zero entries in the optimal design")
    return ent


def fig_capacity_slice(Mm, JtWJ, rotor_inertia, A_opt, w_phi=None, A_built=None, entries=None, span=3.0, npts=81,
                       value=None, value_name="A.C.", A_catalog=None, A_limited=None, limits=None):
    """A.C. over |A[e1]|, |A[e2]| in [opt/span, opt*span] (log), other entries of A_opt held; designs marked
    (the optimal one, and the as-built, the catalog and the within-limits design when given). ``limits``:
    (ratio_min, ratio_max) as (n, n) arrays (None for none): the two entries' limits drawn as lines.

    ``value(A)`` (A of shape (..., n, n) -> (...)) replaces eq. (14) as the quantity drawn, e.g. the score
    of one design over several postures (`posture_score`); ``value_name`` names it.
    """
    if value is None:
        def value(A):
            return np.asarray(acceleration_capacity(Mm, JtWJ, rotor_inertia, A, w_phi))
    A_opt = np.asarray(A_opt, float)
    n = A_opt.shape[0]
    if n < 2:
        return None
    e1, e2 = slice_entries(A_opt, entries)
    axes_vals = []
    for e in (e1, e2):
        a = abs(A_opt[e])
        lo, hi = a / span, a * span
        for other in (A_built, A_catalog, A_limited):
            if other is not None and other[e] != 0:
                b = abs(float(other[e]))
                lo, hi = min(lo, b / 1.5), max(hi, b * 1.5)
        axes_vals.append(np.geomspace(lo, hi, npts))
    x, y = axes_vals
    X, Y = np.meshgrid(x, y)  # rows: y (entry e2), cols: x (entry e1)
    batch = np.broadcast_to(A_opt, X.shape + (n, n)).copy()
    batch[..., e1[0], e1[1]] = np.sign(A_opt[e1]) * X
    batch[..., e2[0], e2[1]] = np.sign(A_opt[e2]) * Y
    Z = np.stack([value(row) for row in batch])  # a grid row at a time: memory flat in the grid
    ac_opt = float(value(A_opt))

    fig = _figure(figsize=(6.4, 5.2), layout="constrained")
    ax = fig.add_subplot()
    mesh = ax.pcolormesh(X, Y, Z, shading="nearest", cmap="viridis", gid="ac_grid")
    levels = ac_opt * np.array([0.5, 0.7, 0.8, 0.9, 0.95, 0.98, 0.99])
    if np.nanmin(Z) < levels[-1]:
        cs = ax.contour(X, Y, Z, levels=levels[levels > np.nanmin(Z)], colors="white", linewidths=0.8)
        ax.clabel(cs, fmt=lambda v: f"{v / ac_opt:.0%}", fontsize=7)
    fig.colorbar(mesh, ax=ax, label="A.C. (eq. 14)" if value_name == "A.C." else value_name)
    lab = [f"|A[{e[0] + 1},{e[1] + 1}]|" for e in (e1, e2)]
    ax.plot([abs(A_opt[e1])], [abs(A_opt[e2])], "*", color="red", ms=14, gid="optimal", label=f"optimal ({value_name} = {ac_opt:.5g})")
    others = np.ones_like(A_opt, bool)
    others[e1] = others[e2] = False
    if limits is not None:
        for k, (e, line) in enumerate(((e1, ax.axvline), (e2, ax.axhline))):
            vals = axes_vals[k]
            for arr, kind in zip(limits, ("ratio_min", "ratio_max")):
                if arr is not None and np.isfinite(arr[e]) and vals[0] <= arr[e] <= vals[-1]:
                    line(arr[e], color="red", ls="--", lw=1.2, gid=f"{kind}_{k}",
                         label=f"{kind.replace('_', ' ')} of {lab[k]}: {arr[e]:.4g}")
    for other, name, marker, color in ((A_built, "as built", "o", "orange"), (A_catalog, "catalog ratios", "D", "white"),
                                       (A_limited, "within limits", "s", "cyan")):
        if other is None or other[e1] == 0 or other[e2] == 0:
            continue
        same = np.allclose(other[others], A_opt[others], rtol=1e-9, atol=0)
        note = "" if same else "; its other entries differ"
        if np.sign(other[e1]) != np.sign(A_opt[e1]) or np.sign(other[e2]) != np.sign(A_opt[e2]):
            note += "; off the slice: other signs"  # (a design within limits may change signs)
        ax.plot([abs(other[e1])], [abs(other[e2])], marker, color=color, mec="black", ms=9, gid=name.replace(" ", "_"),
                label=f"{name} ({value_name} = {float(value(other)):.5g}{note})")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"gear ratio {lab[0]}")
    ax.set_ylabel(f"gear ratio {lab[1]}")
    ax.set_title(f"{value_name} on a slice through the optimal design\n(other entries held)", fontsize=10)
    ax.legend(fontsize=8, loc="upper right")
    fig.gearcap_data = {"x": x, "y": y, "ac": Z, "entries": (e1, e2)}
    return fig


def ellipse_matrix(J, Mm, rotor_inertia, A, w_phi=None) -> np.ndarray:
    """E with x'' = E u, |u| = 1: the acceleration ellipsoid of eq. (13), E = J M^-1 A W_phi^(1/2)."""
    A = np.asarray(A, float)
    M = np.asarray(Mm, float) + (A * np.asarray(rotor_inertia, float)) @ A.T
    w = np.ones(A.shape[0]) if w_phi is None else np.asarray(w_phi, float)
    return np.asarray(J, float) @ np.linalg.solve(M, A * np.sqrt(w))


def fig_acceleration_ellipse(J, Mm, rotor_inertia, designs, w_phi=None, output_names=None, npts=361, where=""):
    """Eq. (13) for each (label, A) in ``designs``: the ellipse (two task coordinates) or its projections
    on the planes of the first three task coordinates. ``where`` is appended to the title (e.g. the
    posture drawn)."""
    J = np.asarray(J, float)
    m = J.shape[0]
    if m < 2 or not designs:
        return None
    names = list(output_names) if output_names else [f"x{i + 1}" for i in range(m)]
    planes = [(0, 1)] if m == 2 else [(0, 1), (0, 2), (1, 2)]
    fig = _figure(figsize=(4.6 * len(planes), 4.4), layout="constrained")
    t = np.linspace(0.0, 2 * np.pi, npts)
    circle = np.stack([np.cos(t), np.sin(t)])
    for k, (a, b) in enumerate(planes):
        ax = fig.add_subplot(1, len(planes), k + 1)
        for c, (label, A) in enumerate(designs):
            E = ellipse_matrix(J, Mm, rotor_inertia, A, w_phi)[[a, b]]
            U, S, _ = np.linalg.svd(E, full_matrices=False)
            pts = U[:, :2] @ (S[:2, None] * circle) if S.shape[0] >= 2 else np.outer(U[:, 0], S[0] * np.cos(t))
            ax.plot(pts[0], pts[1], color=f"C{c}", gid=label, label=label)
        ax.axhline(0, color="0.8", lw=0.5)
        ax.axvline(0, color="0.8", lw=0.5)
        angular = {"phi", "rx", "ry", "rz"}
        if (names[a] in angular) == (names[b] in angular):  # same kind of coordinate: true shape
            ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel(f"{names[a]}''")
        ax.set_ylabel(f"{names[b]}''")
        if len(planes) > 1:
            ax.set_title(f"projection on ({names[a]}, {names[b]})", fontsize=10)
        ax.legend(fontsize=8)
    fig.suptitle("End-effector acceleration ellipse, eq. (13) (|xi| = 1)" + where)
    return fig


def posture_score(problem):
    """``A (..., n, n) -> (...)``: a design's score over ``problem``'s postures (`report_postures.score`),
    from eq. (14) in log space."""
    from .capacity import log_acceleration_capacity, log_capacity_bound
    from .report_postures import score

    log_bound = np.asarray(log_capacity_bound(problem.Mm, problem.JtWJ, problem.rotor_inertia, problem.w_phi))

    def value(A):
        A = np.asarray(A, float)
        lac = log_acceleration_capacity(problem.Mm, problem.JtWJ, problem.rotor_inertia, A[..., None, :, :], problem.w_phi)
        return score(lac, problem.objective, problem.posture_weights, log_bound)

    return value


def fig_posture_ratios(result: dict):
    """For a result over several postures: each design's A.C. over the bound of eq. (42) at every
    posture (one structure matrix for all of them), the as-built design dashed."""
    r = result["results"]
    names = r["postures"]["names"]
    K = len(names)
    fig = _figure(figsize=(min(max(6.5, 4 + 0.35 * K), 14), 4.2), layout="constrained")
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(K)
    marker = "o" if K <= 60 else None
    if r["as_built"] is not None:
        ax.plot(x, r["as_built"]["ratio"], ls="--", marker=marker, color="k", gid="as_built", label="as built")
    for k, des in enumerate(r["designs"]):
        best = " (best)" if k == r["best"] else ""
        ax.plot(x, [np.nan if v is None else v for v in des["ratio"]], marker=marker, gid=f"design{k}",
                lw=2.2 if best else 1.2, label=f"optimal, {des['label']}{best}")
    cat = r.get("catalog")
    if cat and r["best"] is not None and "ratio" in cat["designs"][r["best"]]:
        des = cat["designs"][r["best"]]
        ax.plot(x, des["ratio"], ls="-.", marker=marker, color="0.35", gid="catalog", label=f"catalog ratios, {des['label']}")
    ax.axhline(1.0, color="C3", lw=0.8, ls=":")
    if K <= 30:
        ax.set_xticks(x, names, rotation=30 if K > 6 else 0, ha="right" if K > 6 else "center", fontsize=8)
    ax.set_xlabel("posture")
    ax.set_ylabel("A.C. / bound (eq. 42) at the posture")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"one design for {K} postures (objective {r['postures']['objective']})", fontsize=10)
    ax.legend(fontsize=8, loc="lower left")
    return fig


def write_plots(problem, result: dict, outdir, fmt: str | None = None) -> list[Path]:
    """Write the figures for ``problem`` and its analysis ``result`` under ``outdir``: the three of one
    posture, or for several postures the designs' A.C./bound at each (`fig_posture_ratios`), the score's
    capacity slice and the ellipse at the best design's worst posture."""
    fmt = fmt or problem.plot.get("format", "png")
    out = Path(outdir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise GearcapError(f"--plot {outdir}: cannot create the folder ({exc.strerror})") from None
    r = result["results"]
    A_built = None if r["as_built"] is None else np.asarray(r["as_built"]["A"])
    best = r["designs"][r["best"]] if r["designs"] else None
    A_opt = None if best is None else np.asarray(best["A"])
    # the catalog version of the best design (same index), when there is one
    cat = (r.get("catalog") or {}).get("designs") or []
    A_cat = np.asarray(cat[r["best"]]["A"]) if best is not None and cat and "A" in cat[r["best"]] else None
    # and its version within the ratio limits, with the limits themselves
    lim = (r.get("limits") or {}).get("designs") or []
    A_lim = np.asarray(lim[r["best"]]["A"]) if best is not None and lim and "A" in lim[r["best"]] else None
    limits = (problem.ratio_min, problem.ratio_max) if A_lim is not None else None
    extra = ([(f"catalog, {best['label']}", A_cat)] if A_cat is not None else []) + (
        [(f"within limits, {best['label']}", A_lim)] if A_lim is not None else [])
    if "postures" in r:
        figs = {"posture_ratios": fig_posture_ratios(result)}
        if A_opt is not None:
            figs["capacity_slice"] = fig_capacity_slice(
                problem.Mm, problem.JtWJ, problem.rotor_inertia, A_opt, problem.w_phi, A_built, problem.plot.get("slice"),
                problem.plot.get("span", 3.0), value=posture_score(problem), value_name=r["postures"]["score"], A_catalog=A_cat,
                A_limited=A_lim, limits=limits)
            # the ellipse where the compromise hurts most: the best design's lowest A.C./bound
            w = best["worst_posture"]
            J, names = _task_jacobian(None if problem.J is None else problem.J[w], problem.JtWJ[w], problem)
            designs = ([("as built", A_built)] if A_built is not None else []) + [(f"optimal, {best['label']}", A_opt)] + extra
            figs["acceleration_ellipse"] = fig_acceleration_ellipse(
                J, problem.Mm[w], problem.rotor_inertia, designs, problem.w_phi, names,
                where=f"\nat posture {r['postures']['names'][w]}, where the best design is lowest against the bound")
        return _save(figs, out, fmt)
    figs = {"fig2b_inertia_match": fig_inertia_match(problem.Mm, problem.rotor_inertia, A_built, problem.joint_names or None)}
    if A_opt is not None:
        figs["capacity_slice"] = fig_capacity_slice(problem.Mm, problem.JtWJ, problem.rotor_inertia, A_opt, problem.w_phi, A_built,
                                                    problem.plot.get("slice"), problem.plot.get("span", 3.0), A_catalog=A_cat,
                                                    A_limited=A_lim, limits=limits)
        J, names = _task_jacobian(problem.J, problem.JtWJ, problem)
        ranked = sorted(range(len(r["designs"])), key=lambda k: -r["designs"][k]["ac"])[:3]
        designs = ([("as built", A_built)] if A_built is not None else []) + [
            (f"optimal, {r['designs'][k]['label']}", np.asarray(r["designs"][k]["A"])) for k in ranked] + extra
        figs["acceleration_ellipse"] = fig_acceleration_ellipse(J, problem.Mm, problem.rotor_inertia, designs, problem.w_phi, names)
    return _save(figs, out, fmt)


def _task_jacobian(J, JtWJ, problem):
    """The Jacobian to draw eq. (13) with, and its coordinates' names. With only J^T W_x J known, any J
    with J^T J = J^T W_x J shows the ellipse up to a rotation."""
    if J is not None:
        return J, problem.output_names or None
    return np.linalg.cholesky(JtWJ).T, [f"weighted task coordinate {i + 1} (up to rotation)" for i in range(problem.n)]


def _save(figs: dict, out: Path, fmt: str) -> list[Path]:
    paths = []
    for name, fig in figs.items():
        if fig is None:
            continue
        p = out / f"{name}.{fmt}"
        fig.savefig(p, dpi=120)
        paths.append(p)
    return paths
