"""Planar serial chain: M_m against finite differences of the kinetic energy, J against the paper."""

import numpy as np
import pytest

from gearcap.models.planar import planar_chain


def _positions(L, com, q, ee):
    """Independent forward kinematics with complex numbers: centroids, link angles, end-effector point."""
    n = len(L)
    z = 0j
    phi = 0.0
    cents, angles = [], []
    for i in range(n):
        phi += q[i]
        e = np.exp(1j * phi)
        cents.append(z + e * complex(*com[i]))
        angles.append(phi)
        if i < n - 1:
            z = z + e * L[i]
    tip = z + np.exp(1j * phi) * complex(*ee)
    return np.array(cents), np.array(angles), tip


def _kinetic(L, m, com, I, q, qd, h=1e-6):
    """T = sum 1/2 m |v_c|^2 + 1/2 I w^2 with velocities from central differences of positions."""
    cp, ap, _ = _positions(L, com, q + h * qd, [L[-1], 0])
    cm, am, _ = _positions(L, com, q - h * qd, [L[-1], 0])
    v = (cp - cm) / (2 * h)
    w = (ap - am) / (2 * h)
    return 0.5 * np.sum(m * np.abs(v) ** 2) + 0.5 * np.sum(I * w**2)


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_inertia_matrix_matches_kinetic_energy(n):
    rng = np.random.default_rng(n)
    L = rng.uniform(0.2, 1.0, n)
    m = rng.uniform(0.5, 5.0, n)
    com = np.stack([rng.uniform(0.0, 1.0, n) * L, rng.uniform(-0.05, 0.05, n)], 1)
    I = rng.uniform(0.001, 0.1, n)
    q = rng.uniform(-np.pi, np.pi, n)
    Mm, _, _ = planar_chain(L, m, com, I, q)
    # T(qd) = 1/2 qd^T M qd: polarization over unit vectors
    E = np.eye(n)
    M_fd = np.zeros((n, n))
    for i in range(n):
        M_fd[i, i] = 2 * _kinetic(L, m, com, I, q, E[i])
        for j in range(i):
            M_fd[i, j] = M_fd[j, i] = (_kinetic(L, m, com, I, q, E[i] + E[j]) - _kinetic(L, m, com, I, q, E[i])
                                       - _kinetic(L, m, com, I, q, E[j]))
    np.testing.assert_allclose(Mm, M_fd, rtol=1e-7, atol=1e-9 * np.max(np.abs(M_fd)))
    assert np.all(np.linalg.eigvalsh(Mm) > 0)


def test_single_link_parallel_axis():
    Mm, J, _ = planar_chain([0.5], [2.0], [0.3], [0.01], [0.7])
    assert Mm[0, 0] == pytest.approx(0.01 + 2.0 * 0.3**2)


def test_jacobian_matches_finite_differences():
    L = np.array([0.4, 0.3, 0.15])
    com = np.stack([L / 2, np.zeros(3)], 1)
    q = np.array([0.3, -1.1, 0.8])
    ee = np.array([0.1, 0.02])
    _, J, outs = planar_chain(L, [1, 1, 1], com, [0.01] * 3, q, end_effector=ee)
    assert outs == ("x", "y", "phi")
    h = 1e-6
    cols = []
    for k in range(3):
        dq = np.zeros(3)
        dq[k] = h
        tp = _positions(L, com, q + dq, ee)[2]
        tm = _positions(L, com, q - dq, ee)[2]
        d = (tp - tm) / (2 * h)
        cols.append([d.real, d.imag, 1.0])
    np.testing.assert_allclose(J, np.array(cols).T, atol=1e-8)


def test_reproduces_the_papers_jacobian():
    """Eq. (56) with d2 = 22.86 cm, d3 = 17.78 cm at the design point (22.86, 0) gives eq. (58)."""
    d2, d3 = 22.86, 17.78
    x, y = 22.86, 0.0
    c2 = (x * x + y * y - d2 * d2 - d3 * d3) / (2 * d2 * d3)
    t2 = -np.arccos(c2)  # elbow branch of the paper's figure (J12 = 16.38 > 0)
    t1 = np.arctan2(y, x) - np.arctan2(d3 * np.sin(t2), d2 + d3 * np.cos(t2))
    _, J, _ = planar_chain([d2, d3], [1, 1], [d2 / 2, d3 / 2], [0, 0], [t1, t2], outputs=("x", "y"))
    np.testing.assert_allclose(J, [[0.0, 16.38], [22.86, 6.91]], atol=0.006)
