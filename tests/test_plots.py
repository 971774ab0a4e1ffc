"""The figures: their plotted data checked against independent computations (eqs. 5-7, 13, 14)."""

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from gearcap.plots import ellipse_matrix, fig_acceleration_ellipse, fig_capacity_slice, fig_inertia_match  # noqa: E402

MM = np.array([[958.0, 29.4], [29.4, 107.0]])
J = np.array([[0.0, 16.38], [22.86, 6.91]])
ROT = np.array([0.088, 0.1])


def ac_eq14(Mm, JtWJ, rot, A):
    """Eq. (14) with W_phi = I, straight from the paper."""
    M = Mm + A @ np.diag(rot) @ A.T
    return np.sqrt(np.linalg.det(JtWJ) * np.linalg.det(A @ A.T)) / np.linalg.det(M)


def coupled_opt():
    """Eq. (54)."""
    m1, m2, m3 = MM[0, 0], MM[0, 1], MM[1, 1]
    rho = m1 * m3 - m2 * m2
    return np.array([[np.sqrt(rho / (ROT[0] * m3)), m2 / np.sqrt(ROT[1] * m3)], [0.0, np.sqrt(m3 / ROT[1])]])


def by_gid(ax, gid):
    found = [ln for ln in ax.lines if ln.get_gid() == gid]
    assert found, f"no line with gid {gid!r}"
    return found[0]


def test_fig2b_curve_and_optimum():
    A_built = np.diag([60.0, 20.0])
    fig = fig_inertia_match(MM, ROT, as_built=A_built)
    axes = fig.axes
    assert len(axes) == 2
    for i, ax in enumerate(axes):
        IL, Ii = MM[i, i], ROT[i]
        g, acc = by_gid(ax, "curve").get_data()
        np.testing.assert_allclose(acc, g / (IL + Ii * g**2), rtol=1e-12)  # eq. (5) with unit torque
        go, ao = (v[0] for v in by_gid(ax, "optimum").get_data())
        assert go == pytest.approx(np.sqrt(IL / Ii), rel=1e-12)  # eq. (7)
        assert ao == pytest.approx(1 / (2 * np.sqrt(Ii * IL)), rel=1e-12)  # eq. (6)
        assert ao >= acc.max() and abs(np.log(g[np.argmax(acc)] / go)) < 0.02  # the marked point is the curve's peak
        gb, ab = (v[0] for v in by_gid(ax, "as_built").get_data())
        assert gb == A_built[i, i] and ab == pytest.approx(gb / (IL + Ii * gb**2))


def test_capacity_slice_values_and_markers():
    A_opt = coupled_opt()
    A_built = np.array([[80.0, 8.9878], [0.0, 40.0]])
    fig = fig_capacity_slice(MM, J.T @ J, ROT, A_opt, A_built=A_built, npts=41)
    ax = fig.axes[0]
    mesh = next(c for c in ax.collections if c.get_gid() == "ac_grid")
    Z = np.asarray(mesh.get_array()).reshape(41, 41)
    X, Y = fig.gearcap_data["x"], fig.gearcap_data["y"]
    assert fig.gearcap_data["entries"] == ((0, 0), (1, 1))  # the two largest entries of eq. (54)
    rng = np.random.default_rng(0)
    for r, c in rng.integers(0, 41, (12, 2)):
        A = A_opt.copy()
        A[0, 0], A[1, 1] = X[c], Y[r]
        assert Z[r, c] == pytest.approx(ac_eq14(MM, J.T @ J, ROT, A), rel=1e-10)
    xo, yo = (v[0] for v in by_gid(ax, "optimal").get_data())
    assert (xo, yo) == (A_opt[0, 0], A_opt[1, 1])
    # the optimum of eq. (54) attains the bound: nothing on the slice beats it, and the grid peaks next to it
    assert Z.max() <= ac_eq14(MM, J.T @ J, ROT, A_opt) * (1 + 1e-12)
    r, c = np.unravel_index(np.argmax(Z), Z.shape)
    assert abs(np.log(X[c] / xo)) < 0.06 and abs(np.log(Y[r] / yo)) < 0.06
    xb, yb = (v[0] for v in by_gid(ax, "as_built").get_data())
    assert (xb, yb) == (80.0, 40.0)
    assert X.min() < 80.0 < X.max() and Y.min() < 40.0 < Y.max()


def test_capacity_slice_marks_the_catalog_design_and_the_cli_draws_it(tmp_path):
    A_opt = coupled_opt()
    A_cat = np.array([[100.0, 10.0], [0.0, 30.0]])
    fig = fig_capacity_slice(MM, J.T @ J, ROT, A_opt, A_catalog=A_cat, npts=21)
    ax = fig.axes[0]
    line = by_gid(ax, "catalog_ratios")
    assert tuple(v[0] for v in line.get_data()) == (100.0, 30.0)
    assert "its other entries differ" in line.get_label()  # A[0, 1] = 10, not 8.9878
    assert f"A.C. = {ac_eq14(MM, J.T @ J, ROT, A_cat):.5g}" in line.get_label()
    from gearcap.cli import main

    assert main(["optimize", "--catalog", "10,20,30,50,80,100,120,160", "--plot", str(tmp_path)]) == 0
    assert (tmp_path / "capacity_slice.png").stat().st_size > 0


def test_capacity_slice_draws_the_limits_and_the_design_within_them(tmp_path):
    from gearcap.bounded import bounded_design
    from gearcap.cli import main

    A_opt = coupled_opt()  # a11 = 103.9, a22 = 32.7
    res = bounded_design(MM, J.T @ J, ROT, A_opt, ratio_max=80)
    hi = np.full((2, 2), np.inf)
    hi[0, 0] = hi[1, 1] = 80.0
    fig = fig_capacity_slice(MM, J.T @ J, ROT, A_opt, A_limited=res.A, limits=(None, hi), npts=21)
    ax = fig.axes[0]
    line = by_gid(ax, "within_limits")
    assert tuple(v[0] for v in line.get_data()) == (abs(res.A[0, 0]), abs(res.A[1, 1]))
    assert f"A.C. = {ac_eq14(MM, J.T @ J, ROT, res.A):.5g}" in line.get_label()
    assert fig.gearcap_data["entries"] == ((0, 0), (1, 1))  # x: A[1,1] (103.9), y: A[2,2] (32.7)
    assert by_gid(ax, "ratio_max_0").get_xdata()[0] == 80.0  # both caps lie inside the slice's ranges
    assert by_gid(ax, "ratio_max_1").get_ydata()[0] == 80.0
    assert not [ln for ln in ax.lines if str(ln.get_gid()).startswith("ratio_min")]  # no floor given
    assert main(["optimize", "--ratio-max", "80", "--plot", str(tmp_path)]) == 0
    assert (tmp_path / "capacity_slice.png").stat().st_size > 0


def _area(x, y):
    return 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))


def test_ellipse_is_eq13_and_its_area_is_the_capacity():
    A_opt = coupled_opt()
    A_diag = np.diag([60.0, 20.0])
    fig = fig_acceleration_ellipse(J, MM, ROT, [("as built", A_diag), ("optimal", A_opt)], npts=2001)
    ax = fig.axes[0]
    areas = {}
    for label, A in (("as built", A_diag), ("optimal", A_opt)):
        x, y = by_gid(ax, label).get_data()
        M = MM + A @ np.diag(ROT) @ A.T
        T = np.linalg.inv(A) @ M @ np.linalg.inv(J)  # xi = A^-1 M J^-1 x'' (eq. 11)
        pts = np.stack([x, y])
        quad = np.einsum("ik,ij,jk->k", T @ pts, np.eye(2), T @ pts)  # eq. (13) with W_xi = I
        np.testing.assert_allclose(quad, 1.0, rtol=1e-10)
        areas[label] = _area(x, y)
        # with W_x = I the ellipse area is pi * A.C.
        assert areas[label] == pytest.approx(np.pi * ac_eq14(MM, J.T @ J, ROT, A), rel=1e-5)
    assert areas["optimal"] > areas["as built"]


def test_ellipse_projections_for_three_dof():
    rng = np.random.default_rng(3)
    B = rng.normal(size=(3, 3))
    Mm = B @ B.T + 3 * np.eye(3)
    J3 = rng.normal(size=(3, 3))
    rot = np.array([1e-3, 2e-3, 1.5e-3])
    A = np.diag([30.0, 25.0, 20.0])
    fig = fig_acceleration_ellipse(J3, Mm, rot, [("design", A)], output_names=["x", "y", "z"], npts=721)
    assert len(fig.axes) == 3
    E = J3 @ np.linalg.solve(Mm + A @ np.diag(rot) @ A.T, A)  # x'' = E xi, |xi| = 1
    for ax, (a, b) in zip(fig.axes, [(0, 1), (0, 2), (1, 2)]):
        x, y = by_gid(ax, "design").get_data()
        P = E[[a, b]]
        for t in np.linspace(0, np.pi, 7):
            d = np.array([np.cos(t), np.sin(t)])
            # support function of the projected ellipsoid: max over |xi| = 1 of d . P xi = |P^T d|
            assert np.max(d[0] * x + d[1] * y) == pytest.approx(np.linalg.norm(P.T @ d), rel=1e-4)
    np.testing.assert_allclose(ellipse_matrix(J3, Mm, rot, A), E, rtol=1e-12)
