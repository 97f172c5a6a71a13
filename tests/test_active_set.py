"""The exact Gram-form active-set solver (`sparselight.solvers.active_set`): KKT, warm-started paths, the factor."""

import numpy as np

from sparselight.solvers import nnls_gram
from sparselight.solvers.active_set import ActiveSet, _Factor, solve_nonneg_lasso_gram


def test_nonneg_lasso_solver_kkt_on_random_problems(rng):
    for n, m in ((30, 60), (80, 50)):
        A = rng.standard_normal((m, n))
        b = rng.standard_normal(m)
        Q, q = A.T @ A, A.T @ b
        for lam in (0.0, 0.1 * np.abs(q).max(), 2 * np.abs(q).max()):
            x, kkt = solve_nonneg_lasso_gram(Q, q, lam)
            g = Q @ x - q + lam
            assert kkt < 1e-9 and np.all(x >= 0)
            assert np.all(g >= -1e-9 * np.abs(q).max()) and np.all(np.abs(g[x > 0]) < 1e-9 * np.abs(q).max())
        assert not np.any(solve_nonneg_lasso_gram(Q, q, 2 * np.abs(q).max())[0])


def _random_gram(rng, m, n, duplicates=0):
    A = rng.standard_normal((m, n))
    if duplicates:
        A = np.column_stack([A, A[:, :duplicates]])  # exactly dependent columns
    b = rng.standard_normal(m)
    return A, A.T @ A, A.T @ b


def test_warm_started_lambda_path_is_exact(rng):
    """A λ path of the active-set solver: every point satisfies the KKT conditions and matches a
    cold solve; the refit on the support matches Lawson–Hanson on that support."""
    for m, n, dup in ((80, 60, 0), (300, 200, 0), (120, 90, 10)):
        A, Q, q = _random_gram(rng, m, n, dup)
        N = Q.shape[0]
        path = ActiveSet(Q, np.column_stack([q, np.ones(N)]))
        for ratio in 10.0 ** (-np.arange(1, 13) / 4):
            mu = ratio * q.max()
            kkt = path.solve([1.0, -mu])
            x = path.x()
            w = q - mu - Q @ x
            scale = max(np.abs(q - mu).max(), np.abs(Q @ x).max())
            assert kkt < 1e-9 and np.all(x >= 0)
            assert np.all(w <= 1e-9 * scale) and np.all(np.abs(w[x > 0]) <= 1e-9 * scale)
            cold, kkt_cold = solve_nonneg_lasso_gram(Q, q, mu)
            assert kkt_cold < 1e-9
            assert np.allclose(A @ x, A @ cold, atol=1e-8 * np.abs(A @ cold).max())  # fitted values are unique
            S = path.support
            z, kkt_refit = path.refit([1.0, 0.0], check=True)
            refit = np.zeros(N)
            refit[path.fac.indices] = z
            lh = nnls_gram(Q[np.ix_(S, S)], q[S])
            assert kkt_refit < 1e-9 and np.all(z >= 0) and set(np.flatnonzero(refit)) <= set(S)
            assert np.allclose(A @ refit, A[:, S] @ lh.x, atol=1e-8 * np.abs(A @ refit).max())


def test_factor_append_drop_and_held_positions(rng):
    """The bordered inverse factor, its maintained solves and Schur columns stay exact through
    block appends and removals from the middle."""
    A, Q, q = _random_gram(rng, 120, 60)
    F = np.column_stack([q, np.ones(60)])
    fac = _Factor(Q, F)
    fac.append(np.arange(0, 20))
    fac.append(np.arange(40, 50))
    R = np.array([3, 25])
    fac.schur_solve(fac.V[: fac.k, 0], R)  # caches the Schur columns of R
    fac.append(np.arange(20, 30))
    stayed = fac.drop([5, 12, 33])
    assert stayed.sum() == 37 and fac.k == 37
    P = fac.indices
    assert np.allclose(
        fac.Ui[: fac.k, : fac.k] @ fac.Ui[: fac.k, : fac.k].T, np.linalg.inv(Q[np.ix_(P, P)]), rtol=1e-8, atol=1e-10
    )
    assert np.allclose(fac.V[: fac.k], np.linalg.solve(Q[np.ix_(P, P)], F[P]), rtol=1e-8, atol=1e-10)
    R = np.array([0, 7, 30])
    z, nu = fac.schur_solve(fac.V[: fac.k, 0], R)
    free = np.setdiff1d(np.arange(fac.k), R)
    direct = np.linalg.solve(Q[np.ix_(P[free], P[free])], q[P[free]])
    assert np.allclose(z[free], direct, rtol=1e-8) and np.all(z[R] == 0)
    x = np.zeros(fac.N)
    x[P] = z
    assert np.allclose(nu, q[P[R]] - Q[P[R]] @ x, rtol=1e-8, atol=1e-10)  # the held positions' dual values


def test_lawson_hanson_fallback_is_exact_on_degenerate_problems(rng):
    """The one-index-at-a-time fall-back of `ActiveSet.solve` reaches the same optimum as block
    pivoting, also with exactly dependent columns (where the coefficients are not unique)."""
    for m, n, dup in ((80, 60, 0), (120, 90, 10), (40, 120, 0)):
        A, Q, q = _random_gram(rng, m, n, dup)
        N = Q.shape[0]
        for mu in (0.0, 0.1 * q.max()):
            bpp = ActiveSet(Q, np.column_stack([q, np.ones(N)]))
            kkt_bpp = bpp.solve([1.0, -mu])
            lh = ActiveSet(Q, np.column_stack([q, np.ones(N)]))
            kkt_lh = lh._lawson_hanson(np.array([1.0, -mu]), stop=10 * N + 100)
            x = lh.x()
            assert kkt_lh < 1e-9 and kkt_bpp < 1e-9 and np.all(x >= 0)
            assert np.allclose(A @ x, A @ bpp.x(), atol=1e-8 * np.abs(A @ bpp.x()).max())  # fitted values are unique
