"""Tests of the Gram-form Lawson–Hanson NNLS in sparselight.solvers.nnls."""

import numpy as np
import pytest
import scipy.optimize

from sparselight.solvers import NNLSResult, nnls, nnls_gram


def kkt_of(T, b, a):
    """Unscaled KKT residuals of min ‖Ta − b‖², a ≥ 0, computed from T (not from the Gram matrix).

    Returns (min a, max of w over a = 0, max |w| over a > 0, scale) with w = Tᵀ(b − Ta).
    """
    w = T.T @ (b - T @ a)
    pos = a > 0
    scale = max(np.abs(T.T @ b).max(), np.abs(T.T @ (T @ a)).max())
    zero_part = float(w[~pos].max(initial=-np.inf))
    pos_part = float(np.abs(w[pos]).max(initial=0.0))
    return float(a.min()), zero_part, pos_part, scale


def assert_kkt(T, b, a, rtol):
    a_min, w_zero, w_pos, scale = kkt_of(T, b, a)
    assert a_min >= 0.0
    assert w_zero <= rtol * scale
    assert w_pos <= rtol * scale


# ---------------------------------------------------------------------------------------------
# Closed forms and exact recovery
# ---------------------------------------------------------------------------------------------


def test_tiny_closed_form():
    T = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    res = nnls(T, np.array([2.0, 1.0, 1.0]))
    assert isinstance(res, NNLSResult)
    np.testing.assert_allclose(res.x, [1.5, 1.0], atol=1e-14)
    res = nnls(T, np.array([2.0, 1.0, -1.0]))
    np.testing.assert_allclose(res.x, [1.5, 0.0], atol=1e-14)
    assert res.x[1] == 0.0  # exact zero off the passive set


def test_all_negative_correlation_gives_zero():
    rng = np.random.default_rng(0)
    T = rng.random((30, 6))
    res = nnls(T, -T @ rng.random(6))
    np.testing.assert_array_equal(res.x, np.zeros(6))
    assert res.kkt == 0.0


def test_exact_recovery_of_nonnegative_combination():
    rng = np.random.default_rng(1)
    d, N = 400, 60
    T = rng.random((d, N))
    a = np.zeros(N)
    a[rng.choice(N, 12, replace=False)] = rng.uniform(0.5, 2.0, 12)
    res = nnls(T, T @ a)
    # measured: max|x − a| ≈ 3e-14, kkt ≈ 5e-16
    np.testing.assert_allclose(res.x, a, atol=1e-10)
    assert np.all(res.x[a == 0] < 1e-10 * a.max())  # the support, to round-off
    assert res.kkt < 1e-12


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_kkt_holds_on_noisy_problems(seed):
    rng = np.random.default_rng(seed)
    d, N = 300, 80
    T = rng.random((d, N))
    b = T @ (rng.random(N) * (rng.random(N) < 0.3)) + 0.5 * rng.standard_normal(d)
    res = nnls(T, b)
    assert res.kkt < 1e-12  # measured ≤ 4.3e-16
    assert_kkt(T, b, res.x, 1e-11)
    assert np.count_nonzero(res.x) < N  # some bounds are active


@pytest.mark.parametrize("seed", [5, 6])
def test_agrees_with_scipy_on_well_conditioned_problem(seed):
    rng = np.random.default_rng(seed)
    d, N = 50, 12
    T = rng.standard_normal((d, N))
    b = rng.standard_normal(d)
    assert np.linalg.cond(T) < 10
    res = nnls(T, b)
    x_sp, rnorm_sp = scipy.optimize.nnls(T, b)
    assert_kkt(T, b, x_sp, 1e-12)  # scipy's answer is itself checked
    # measured: max|x − x_scipy| ≈ 1e-16
    np.testing.assert_allclose(res.x, x_sp, atol=1e-12)
    assert np.linalg.norm(T @ res.x - b) == pytest.approx(rnorm_sp, rel=1e-13)


def test_gram_and_tall_forms_agree_and_float32_is_accepted():
    rng = np.random.default_rng(7)
    T = rng.random((5000, 40)).astype(np.float32)  # more than one 4096-row block
    b = T.astype(np.float64) @ rng.random(40) + 0.1 * rng.standard_normal(5000)
    T64 = T.astype(np.float64)
    res = nnls(T, b)
    res_g = nnls_gram(T64.T @ T64, T64.T @ b)
    np.testing.assert_allclose(res.x, res_g.x, rtol=1e-9, atol=1e-12)
    assert res.x.dtype == np.float64


# ---------------------------------------------------------------------------------------------
# Rank deficiency
# ---------------------------------------------------------------------------------------------


def test_duplicate_columns_kkt_and_fitted_values():
    rng = np.random.default_rng(8)
    d = 200
    T0 = rng.random((d, 30))
    T = np.hstack([T0, T0[:, :10], 2.0 * T0[:, 5:8], np.zeros((d, 1))])  # exact dependence
    G = T.T @ T
    assert np.linalg.matrix_rank(G) == 30
    a0 = np.zeros(T.shape[1])
    a0[[0, 3, 5, 12, 20, 30, 33, 41]] = [1.0, 2.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.5]
    b = T @ a0 + 0.01 * rng.standard_normal(d)
    res = nnls(T, b)
    assert res.kkt < 1e-12  # measured ≈ 1e-16
    assert_kkt(T, b, res.x, 1e-11)
    x_sp, rnorm_sp = scipy.optimize.nnls(T, b)
    # the minimiser is not unique, the fitted values are (measured difference ≈ 2e-14)
    np.testing.assert_allclose(T @ res.x, T @ x_sp, atol=1e-10)
    assert np.linalg.norm(T @ res.x - b) == pytest.approx(rnorm_sp, rel=1e-12)
    assert res.x[-1] == 0.0  # the zero column takes no weight


def test_wide_matrix_singular_gram():
    rng = np.random.default_rng(9)
    T = rng.random((20, 120))  # rank 20 Gram matrix of order 120
    b = T @ (rng.random(120) * (rng.random(120) < 0.5))
    res = nnls(T, b)
    assert res.kkt < 1e-10
    assert np.count_nonzero(res.x) <= 20
    assert np.linalg.norm(T @ res.x - b) <= 1e-6 * np.linalg.norm(b)  # measured ≈ 1.4e-15


@pytest.mark.parametrize("rel_perturbation", [1e-4, 1e-5, 1e-6])
def test_nearly_parallel_columns(rel_perturbation):
    # 40 columns, each one of 5 base columns plus a tiny perturbation: cond(T) ≈ 2.6e5-2.6e7, so
    # cond(G) ≈ 7e10-7e14. A fixed pivot threshold d²/G_jj > 1e-10 (tried first) rejects useful
    # columns at 1e-5 and raises with a KKT violation of 7e-8.
    rng = np.random.default_rng(10)
    d, N = 100, 40
    T = rng.random((d, 5))[:, rng.integers(0, 5, N)] + rel_perturbation * rng.random((d, N))
    b = rng.standard_normal(d) + T @ rng.random(N)
    res = nnls(T, b)
    assert res.kkt < 1e-8  # measured ≤ 2e-16
    x_sp, rnorm_sp = scipy.optimize.nnls(T, b, maxiter=100 * N)
    f, f_sp = np.linalg.norm(T @ res.x - b) ** 2, rnorm_sp**2
    assert f <= f_sp + 1e-12 * np.linalg.norm(b) ** 2  # measured: equal to round-off


# ---------------------------------------------------------------------------------------------
# Failure reporting and validation
# ---------------------------------------------------------------------------------------------


def test_iteration_limit_raises_with_violation():
    rng = np.random.default_rng(11)
    T = rng.random((100, 30))
    b = T @ rng.random(30)
    # One pivoting step solves on the empty passive set only: x = 0, far from optimal.
    with pytest.raises(
        RuntimeError,
        match=r"KKT conditions violated after reaching max_iter=1: "
        r"scaled violation [0-9.e+-]+ > kkt_tol=1e-08",
    ):
        nnls(T, b, max_iter=1)


def test_inputs_not_modified():
    rng = np.random.default_rng(12)
    T = rng.random((50, 10))
    G = T.T @ T
    G[0, 1] += 1e-14 * G[0, 1]  # slightly asymmetric, as a BLAS product can be
    G0 = G.copy()
    c = T.T @ rng.standard_normal(50)
    c0 = c.copy()
    nnls_gram(G, c)
    np.testing.assert_array_equal(G, G0)
    np.testing.assert_array_equal(c, c0)


@pytest.mark.parametrize(
    "G, c, kwargs, match",
    [
        (np.ones(3), np.ones(3), {}, r"G must have shape \(N, N\) with N >= 1; got \(3,\)"),
        (np.ones((3, 2)), np.ones(3), {}, r"G must have shape \(N, N\).*got \(3, 2\)"),
        (np.eye(3), np.ones(2), {}, r"c must have shape \(N,\), N=3; got \(2,\)"),
        (np.array([[1.0, np.nan], [np.nan, 1.0]]), np.ones(2), {}, "G must be finite; got 2"),
        (np.eye(2), np.array([np.inf, 0.0]), {}, "c must be finite"),
        (np.array([[1.0, 0.5], [0.0, 1.0]]), np.ones(2), {}, "G must be symmetric"),
        (-np.eye(2), np.ones(2), {}, "G must be positive semidefinite"),
        (np.eye(2), np.ones(2), dict(max_iter=0), r"'max_iter' parameter of nnls_gram"),
        (np.eye(2), np.ones(2), dict(kkt_tol=0.0), r"'kkt_tol' parameter of nnls_gram"),
    ],
)
def test_gram_validation(G, c, kwargs, match):
    with pytest.raises(ValueError, match=match):
        nnls_gram(G, c, **kwargs)


@pytest.mark.parametrize(
    "T, b, match",
    [
        (np.ones(3), np.ones(3), r"T must have shape \(d, N\) with d, N >= 1; got \(3,\)"),
        (np.ones((4, 2)), np.ones(3), r"b must have shape \(d,\), d=4; got \(3,\)"),
        (np.array([[1.0, np.nan], [0.0, 1.0]]), np.ones(2), "T must be finite"),
        (np.eye(2), np.array([np.nan, 0.0]), "b must be finite"),
        (np.eye(2) * 1j, np.ones(2), "T must be real-valued"),
    ],
)
def test_tall_validation(T, b, match):
    with pytest.raises(ValueError, match=match):
        nnls(T, b)


def test_result_is_frozen():
    res = nnls(np.eye(2), np.ones(2))
    with pytest.raises(AttributeError):
        res.x = None
