import numpy as np
import pytest

from sparselight.sphere import (
    direction_to_equirect,
    equirect_directions,
    equirect_solid_angle,
    fibonacci_hemisphere,
    real_sh,
    sh_count,
)


@pytest.mark.parametrize("n", [1, 7, 977, 3000])
def test_fibonacci_hemisphere_unit_upper_and_solid_angles_sum_to_2pi(n):
    omega, sa = fibonacci_hemisphere(n)
    assert omega.shape == (n, 3)
    assert np.allclose(np.linalg.norm(omega, axis=1), 1)
    assert np.all(omega[:, 2] > 0)
    assert np.isclose(sa.sum(), 2 * np.pi)


def test_fibonacci_hemisphere_is_near_uniform():
    # Every cap of the hemisphere holds about its share of points.
    omega, _ = fibonacci_hemisphere(2000)
    for z0 in (0.2, 0.5, 0.8):
        frac = np.mean(omega[:, 2] > z0)
        assert abs(frac - (1 - z0)) < 0.01


def _gauss_sphere_quadrature(n_theta=40, n_phi=80):
    x, w = np.polynomial.legendre.leggauss(n_theta)  # cos θ nodes
    phi = 2 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    ct, ph = np.meshgrid(x, phi, indexing="ij")
    st = np.sqrt(1 - ct**2)
    omega = np.stack([st * np.cos(ph), st * np.sin(ph), ct], -1).reshape(-1, 3)
    weights = (w[:, None] * np.full(n_phi, 2 * np.pi / n_phi)[None, :]).ravel()
    return omega, weights


@pytest.mark.parametrize("order", [2, 10])
def test_real_sh_orthonormal_by_quadrature(order):
    omega, w = _gauss_sphere_quadrature()
    Y = real_sh(order, omega)
    assert Y.shape == (len(omega), sh_count(order))
    gram = Y.T @ (Y * w[:, None])
    assert np.allclose(gram, np.eye(sh_count(order)), atol=1e-10)


def test_real_sh_low_order_closed_forms():
    omega = np.array([[0.6, 0.0, 0.8], [0.0, 1.0, 0.0], [0.48, 0.64, 0.6]])
    Y = real_sh(2, omega)
    c1 = np.sqrt(3 / (4 * np.pi))
    assert np.allclose(Y[:, 0], 0.5 / np.sqrt(np.pi))
    assert np.allclose(Y[:, 1], c1 * omega[:, 1])  # y
    assert np.allclose(Y[:, 2], c1 * omega[:, 2])  # z
    assert np.allclose(Y[:, 3], c1 * omega[:, 0])  # x
    assert np.allclose(Y[:, 4], 0.5 * np.sqrt(15 / np.pi) * omega[:, 0] * omega[:, 1])
    assert np.allclose(Y[:, 6], 0.25 * np.sqrt(5 / np.pi) * (3 * omega[:, 2] ** 2 - 1))


def test_sh_projection_is_idempotent():
    # Project a function onto SH (by quadrature), reconstruct, project again: the same coefficients.
    omega, w = _gauss_sphere_quadrature()
    Y = real_sh(4, omega)
    f = np.exp(3 * omega[:, 2]) + omega[:, 0] ** 3
    c1 = Y.T @ (w * f)
    c2 = Y.T @ (w * (Y @ c1))
    assert np.allclose(c1, c2, atol=1e-10)


def test_equirect_solid_angles_sum_to_4pi_and_directions_round_trip():
    w, h = 64, 32
    assert np.isclose(equirect_solid_angle(w, h).sum() * w, 4 * np.pi)
    dirs = equirect_directions(w, h)
    assert np.allclose(
        dirs[0, 0],
        [np.sin(np.pi / 64) * np.cos(np.pi / 64), np.sin(np.pi / 64) * np.sin(np.pi / 64), np.cos(np.pi / 64)],
    )
    col, row = direction_to_equirect(dirs.reshape(-1, 3), w, h)
    rr, cc = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    assert np.allclose(col, cc.ravel()) and np.allclose(row, rr.ravel())
