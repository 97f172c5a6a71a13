"""Tests of the l1_ls_nonneg reimplementation (Kim et al. 2007) in sparselight.solvers.l1ls."""

import importlib

import numpy as np
import pytest
import scipy.linalg

# Imported once here, so that their import time (seconds on a loaded machine) is not charged to
# one test. cvxpy is optional for sparselight (DESIGN: imported lazily), so its test may skip.
from sklearn.linear_model import Lasso

from sparselight.solvers import L1LSResult, kkt_violation, l1ls_nonneg

try:
    import cvxpy as cp
except ImportError:  # pragma: no cover
    cp = None

l1ls_module = importlib.import_module("sparselight.solvers.l1ls")

# Test anchor of paper/l1_ls_notes.md.
A_ANCHOR = np.array([[1, 0, 0, 0.5], [0, 1, 0.2, 0.3], [0, 0.1, 1, 0.2]])
Y_ANCHOR = A_ANCHOR @ np.array([1.0, 0.0, 1.0, 0.0])
X_ANCHOR = np.array([0.995, 0.0, 0.9951923, 0.0])
OBJ_ANCHOR = 0.01995096


def objective(A, y, lam, x):
    """‖Ax − y‖² + λ Σ x (Kim et al. 2007, Eq. (3) with x ≥ 0)."""
    r = A @ x - y
    return float(r @ r) + lam * float(np.sum(x))


def sparse_problem(seed, m=60, n=200, k=8, noise=0.01):
    """Unit-norm Gaussian dictionary, k-sparse non-negative truth, a little noise."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((m, n))
    A /= np.linalg.norm(A, axis=0)
    x_true = np.zeros(n)
    x_true[rng.choice(n, k, replace=False)] = rng.uniform(0.5, 2.0, k)
    y = A @ x_true + noise * rng.standard_normal(m)
    return A, y, x_true


def exact_anchor_optimum():
    """x* on the support {0, 2}: the stationarity condition 2A_Sᵀ(A_S x_S − y) + λ = 0."""
    S = [0, 2]
    As = A_ANCHOR[:, S]
    xs = np.linalg.solve(As.T @ As, As.T @ Y_ANCHOR - 0.01 / 2)
    x = np.zeros(4)
    x[S] = xs
    return x


def wide_problem(shape):
    """The problem of issue 17: Gaussian A with unnormalised columns, ~5% of unit weights, noise 0.01."""
    rng = np.random.default_rng(3)
    A = rng.standard_normal(shape)
    y = A @ np.where(rng.random(shape[1]) < 0.05, 1.0, 0.0) + 0.01 * rng.standard_normal(shape[0])
    return A, y


def dual_bound(A, y, lam, x):
    """A lower bound on the minimum, from x, computed here independently of the solver.

    The Lagrange dual of min ‖Ax − y‖² + λΣx, x ≥ 0 is G(ν) = −¼νᵀν − νᵀy subject to Aᵀν ≥ −λ
    (Kim et al. 2007, Sec. III); ν = 2s(Ax − y) with the largest s ≤ 1 that keeps it feasible.
    """
    z = A @ x - y
    g = 2.0 * (A.T @ z)
    s = 1.0 if g.min() >= -lam else lam / -g.min()
    nu = 2.0 * s * z
    return float(-0.25 * (nu @ nu) - nu @ y)


def reference_minimiser(A, y, lam):
    """x* from scikit-learn's coordinate descent (an independent float64 solver), polished.

    sklearn minimises (1/(2m))‖y − Ax‖² + α‖x‖₁, so α = λ / (2m) gives the same minimiser; its
    support S then fixes x*: A_Sᵀ(A_S x_S − y) + λ/2 = 0, solved by QR (A_S = QR, so
    R x_S = Qᵀy − R⁻ᵀ(λ/2) 1), as for the anchor. Returns (x_ref, lower): x_ref and its dual
    bound, so that objective(x_ref) − lower is x_ref's certified gap.
    """
    m = A.shape[0]
    lasso = Lasso(alpha=lam / (2 * m), positive=True, fit_intercept=False, tol=1e-12, max_iter=200_000)
    x_ref = lasso.fit(A, y).coef_
    S = x_ref > 0
    Q, R = np.linalg.qr(A[:, S])
    w = scipy.linalg.solve_triangular(R.T, np.full(R.shape[0], lam / 2), lower=True)
    polished = np.zeros_like(x_ref)
    polished[S] = scipy.linalg.solve_triangular(R, Q.T @ y - w)
    assert np.all(polished[S] > 0)  # the same support, now to round-off
    return polished, dual_bound(A, y, lam, polished)


def assert_certified(A, y, lam, res, x_ref, lower, tol):
    """``res`` is optimal within relative gap ``tol``, judged here independently of the solver.

    Its primal value is the objective at res.x; its dual value lies below the reference's
    objective (a valid lower bound); and res.x's objective exceeds the best lower bound found here,
    ``lower`` or res.x's own dual bound, by at most tol |lower| plus the reference's own certified
    gap (which must itself be below tol |lower|, so that the check has teeth).
    Returns the absolute certified gaps (of res.x, of x_ref).
    """
    f = objective(A, y, lam, res.x)
    f_ref = objective(A, y, lam, x_ref)
    lower = max(lower, dual_bound(A, y, lam, res.x))
    gap, gap_ref = f - lower, f_ref - lower
    last = res.history[-1]
    assert last["primal"] == pytest.approx(f, rel=1e-12, abs=1e-15)
    assert last["dual"] <= f_ref + 1e-12 * abs(f_ref)
    assert gap_ref <= tol * abs(lower)
    assert gap <= tol * abs(lower) + gap_ref + 1e-14 * abs(f)
    return gap, gap_ref


def assert_same_minimiser(A, y, x, x_ref, gap, gap_ref):
    """x and x_ref, whose objectives are within gap and gap_ref (absolute) of the minimum, agree to
    what those gaps and the conditioning of the reference support allow.

    For any feasible x, f(x) − f(x*) = ‖A(x − x*)‖² + ∇f(x*)ᵀ(x − x*) ≥ ‖A(x − x*)‖² (the KKT
    conditions make the second term non-negative), so ‖A(x − x_ref)‖ ≤ √gap + √gap_ref: the
    fitted values agree. On the support S of x_ref (exact zeros elsewhere), with σ the smallest
    singular value of A_S, ‖(x − x_ref)_S‖ ≤ (√gap + √gap_ref + ‖A_{S^c} x_{S^c}‖) / σ.
    """
    bound = np.sqrt(gap) + np.sqrt(gap_ref)
    assert np.linalg.norm(A @ (x - x_ref)) <= bound * (1 + 1e-6) + 1e-12
    S = x_ref > 0
    assert np.count_nonzero(S) <= A.shape[0]  # else A_S has a null space and the bound is void
    sigma = np.linalg.svd(A[:, S], compute_uv=False).min()
    off = np.linalg.norm(A[:, ~S] @ x[~S])
    assert np.linalg.norm(x[S] - x_ref[S]) <= (bound + off) / sigma * (1 + 1e-6) + 1e-12


# ---------------------------------------------------------------------------------------------
# The anchor problem
# ---------------------------------------------------------------------------------------------


def test_anchor_closed_form_is_a_kkt_point():
    x = exact_anchor_optimum()
    np.testing.assert_allclose(x, X_ANCHOR, atol=5e-8)
    assert objective(A_ANCHOR, Y_ANCHOR, 0.01, x) == pytest.approx(OBJ_ANCHOR, abs=1e-8)
    assert kkt_violation(A_ANCHOR, Y_ANCHOR, 0.01, x) < 1e-14


@pytest.mark.parametrize("newton_solver", ["cholesky", "pcg"])
def test_anchor_tight_tolerance(newton_solver):
    # tol = 1e-8 (not the default 1e-3, which leaves |x − x*| ≈ 1.6e-3).
    res = l1ls_nonneg(A_ANCHOR, Y_ANCHOR, 0.01, tol=1e-8, newton_solver=newton_solver)
    assert res.newton_solver == newton_solver
    assert isinstance(res, L1LSResult)
    assert res.status == "solved" and res.solved and "< tol" in res.message
    assert res.gap < 1e-8
    x_star = exact_anchor_optimum()
    lower = dual_bound(A_ANCHOR, Y_ANCHOR, 0.01, x_star)
    gap, gap_ref = assert_certified(A_ANCHOR, Y_ANCHOR, 0.01, res, x_star, lower, 1e-8)
    assert_same_minimiser(A_ANCHOR, Y_ANCHOR, res.x, x_star, gap, gap_ref)
    np.testing.assert_allclose(res.x, X_ANCHOR, atol=1e-4)  # the notes' 4 digits
    assert objective(A_ANCHOR, Y_ANCHOR, 0.01, res.x) == pytest.approx(OBJ_ANCHOR, abs=1e-8)
    assert np.all(res.x > 0)  # interior point: strictly positive
    assert res.x.dtype == np.float64 and res.x.shape == (4,)


@pytest.mark.parametrize("newton_solver", ["cholesky", "pcg"])
def test_anchor_default_tolerance_certifies_the_gap(newton_solver):
    res = l1ls_nonneg(A_ANCHOR, Y_ANCHOR, 0.01, newton_solver=newton_solver)
    assert res.status == "solved"
    assert res.gap < 1e-3
    last = res.history[-1]
    # primal − optimum ≤ gap, and the relative gap is what was reported
    p_star = objective(A_ANCHOR, Y_ANCHOR, 0.01, exact_anchor_optimum())
    assert last["primal"] - p_star <= last["gap"] + 1e-15
    assert last["dual"] <= p_star + 1e-15
    assert last["rel_gap"] == res.gap
    np.testing.assert_allclose(res.x, X_ANCHOR, atol=2e-3)  # measured 1.6e-3


@pytest.mark.parametrize("newton_solver", ["cholesky", "pcg"])
def test_history_and_counts_are_consistent(newton_solver):
    res = l1ls_nonneg(A_ANCHOR, Y_ANCHOR, 0.01, tol=1e-6, newton_solver=newton_solver)
    assert len(res.history) == res.n_newton + 1
    assert sum(h["pcg_iter"] for h in res.history) == res.n_pcg
    assert {"gap", "rel_gap", "primal", "dual", "step", "pcg_iter", "pcg_flag", "t"} <= set(res.history[0])
    duals = [h["dual"] for h in res.history]
    assert all(b >= a for a, b in zip(duals, duals[1:]))  # best dual so far is kept
    assert all(h["gap"] >= -1e-12 for h in res.history)
    steps = [h["step"] for h in res.history[:-1]]
    assert all(0 < s <= 1 for s in steps)
    assert np.isnan(res.history[-1]["step"])


# ---------------------------------------------------------------------------------------------
# Random non-negative sparse recovery: KKT, scikit-learn, cvxpy
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("newton_solver", ["cholesky", "pcg"])
def test_random_default_tol_kkt_and_objective(seed, newton_solver):
    A, y, _ = sparse_problem(seed)
    lam = 0.01
    res = l1ls_nonneg(A, y, lam, newton_solver=newton_solver)
    assert res.status == "solved"
    assert np.all(res.x > 0)
    # measured over seeds 0-4: KKT ≤ 3.0e-4
    assert kkt_violation(A, y, lam, res.x) < 1e-3
    tight = l1ls_nonneg(A, y, lam, tol=1e-10)
    p_star = objective(A, y, lam, tight.x)
    # the certified relative gap bounds the suboptimality (measured ≈ 6e-4 of p*)
    assert objective(A, y, lam, res.x) - p_star <= 1e-3 * p_star


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("newton_solver", ["cholesky", "pcg"])
def test_random_agrees_with_sklearn_lasso(seed, newton_solver):
    A, y, _ = sparse_problem(seed)
    lam = 0.01
    res = l1ls_nonneg(A, y, lam, tol=1e-8, newton_solver=newton_solver)
    assert res.status == "solved"
    # measured over seeds 0-4: KKT ≤ 2.0e-7
    assert kkt_violation(A, y, lam, res.x) < 2e-6
    x_ref, lower = reference_minimiser(A, y, lam)
    assert kkt_violation(A, y, lam, x_ref) < 1e-12
    gap, gap_ref = assert_certified(A, y, lam, res, x_ref, lower, 1e-8)
    assert_same_minimiser(A, y, res.x, x_ref, gap, gap_ref)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.skipif(cp is None, reason="cvxpy is not installed")
def test_random_agrees_with_cvxpy_clarabel(seed):
    A, y, _ = sparse_problem(seed)
    n = A.shape[1]
    lam = 0.01
    res = l1ls_nonneg(A, y, lam, tol=1e-8)
    xv = cp.Variable(n, nonneg=True)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(A @ xv - y) + lam * cp.sum(xv)))
    prob.solve(solver="CLARABEL")
    assert prob.status == "optimal"
    x_cvx = np.maximum(xv.value, 0.0)
    # Clarabel at its default tolerances is the less accurate one here: measured over seeds 0-4
    # max|x − x_cvx| ≤ 6.5e-5, relative objective difference ≤ 7.1e-8, Clarabel's KKT ≤ 1.2e-5.
    np.testing.assert_allclose(res.x, x_cvx, atol=2e-4)
    f, f_cvx = objective(A, y, lam, res.x), objective(A, y, lam, x_cvx)
    assert abs(f - f_cvx) <= 1e-6 * f_cvx
    assert f <= f_cvx + 1e-9 * f_cvx  # l1ls at tol=1e-8 is the (slightly) better point


def test_sparse_recovery_support():
    A, y, x_true = sparse_problem(3, noise=0.0)
    res = l1ls_nonneg(A, y, 1e-3, tol=1e-8)
    assert res.status == "solved"
    top = np.sort(np.argsort(res.x)[-8:])
    np.testing.assert_array_equal(top, np.flatnonzero(x_true))
    np.testing.assert_allclose(res.x, x_true, atol=2e-3)


def scaled_error(A, d1, rhs, dx):
    """‖S⁻¹(Δx − Δx*)‖ / ‖S⁻¹Δx*‖ and cond(SHS) for H = 2AᵀA + diag(d1), S its Jacobi scaling.

    Δx* by a float64 Cholesky factor of SHS (condition number κ): backward stable, so Δx* is
    within ~κ eps of the exact solution in that norm.
    """
    H = 2.0 * A.T @ A + np.diag(d1)
    s = 1.0 / np.sqrt(np.diag(H))
    Hs = H * s[:, None] * s[None, :]
    ref = s * scipy.linalg.cho_solve(scipy.linalg.cho_factor(Hs), s * rhs)
    return np.linalg.norm((dx - ref) / s) / np.linalg.norm(ref / s), np.linalg.cond(Hs)


@pytest.mark.parametrize("shape", [(40, 90), (90, 40)])
def test_newton_cholesky_solves_the_newton_system_exactly(shape):
    # m < n goes through the Woodbury form, m >= n through the Hessian itself.
    rng = np.random.default_rng(7)
    A = rng.standard_normal(shape)
    d1 = 10.0 ** rng.uniform(-6, 6, shape[1])  # barrier terms span many decades near the end
    rhs = rng.standard_normal(shape[1])
    dx, Adx, _, _ = l1ls_module._NewtonSystem(A, A.T @ A).solve(d1, rhs, 1e-12)
    err, kappa = scaled_error(A, d1, rhs, dx)
    assert err <= 1e3 * np.finfo(float).eps * kappa
    if Adx is not None:
        np.testing.assert_allclose(Adx, A @ dx, rtol=0, atol=1e-12 * np.abs(A @ dx).max())


def test_woodbury_directions_are_corrected_where_the_form_cancels():
    # The end of a tight solve: x ≈ 1 on a support of k < m columns (d1 = 1/(t x²) tiny there),
    # x ≈ 1/(t g) off it. Then u = rhs / d1 = rhs t x² is orders of magnitude larger than Δx on
    # the support and the Woodbury form's Δx = u − 2D⁻¹Aᵀw cancels; the n × n system,
    # Jacobi-scaled, is well conditioned.
    rng = np.random.default_rng(5)
    m, n, k, t = 60, 200, 10, 1e11
    A = rng.standard_normal((m, n))
    x = np.where(np.arange(n) < k, rng.uniform(0.5, 2.0, n), 1.0 / (t * rng.uniform(1e-3, 1e-1, n)))
    d1 = 1.0 / (t * x * x)
    rhs = 1e-9 * rng.standard_normal(n)
    H = 2.0 * A.T @ A + np.diag(d1)

    def relres(dx):
        return np.linalg.norm(rhs - H @ dx) / np.linalg.norm(rhs)

    # measured: relative residual 2e-3 uncorrected, 1e-7 after two corrections
    system = l1ls_module._NewtonSystem(A, None)
    plain, _, _, n0 = system.solve(d1, rhs, np.inf)
    corrected, _, _, n1 = system.solve(d1, rhs, 1e-6)
    assert n0 == 0 and relres(plain) > 1e-4
    assert 1 <= n1 <= l1ls_module._CORRECT_MAX and relres(corrected) <= 1e-6 and system.woodbury
    # A tolerance the corrections cannot reach: the n × n Hessian, from then on.
    exact, Adx, _, n2 = system.solve(d1, rhs, 1e-12)
    assert n2 == 0 and Adx is None and not system.woodbury
    err, kappa = scaled_error(A, d1, rhs, exact)
    assert kappa < 1e6 and err <= 1e3 * np.finfo(float).eps * kappa


@pytest.mark.parametrize("shape", [(60, 200), (200, 60)])
@pytest.mark.parametrize("tol", [1e-8, 1e-10])
def test_mixed_precision_newton_solves_match_the_float64_factor(shape, tol, monkeypatch):
    # Issue 17: for (60, 200) at tol 1e-8 the line search used to fail short of the tolerance
    # (gap 2.1e-8) on some BLAS kernels (Haswell), at 1e-10 on every kernel tried (Haswell,
    # Sandybridge, Prescott): the decrease of φ_t it tested was below φ_t's round-off. Newton
    # systems from the float32 factor refined by CG, until that stops paying; then float64.
    A, y = wide_problem(shape)
    lam = 0.01
    x_ref, lower = reference_minimiser(A, y, lam)
    mixed = l1ls_nonneg(A, y, lam, tol=tol, newton_solver="cholesky")
    assert mixed.solved, mixed.message
    refine = [h["refine_iter"] for h in mixed.history[:-1]]
    assert mixed.n_refine == sum(r for r in refine if r > 0) and mixed.n_float64 == refine.count(-1)
    assert mixed.n_correct == sum(h["n_correct"] for h in mixed.history[:-1])
    # CG allowed no iteration and an unreachable tolerance: every system falls back to float64.
    monkeypatch.setattr(l1ls_module, "_REFINE_MAX_ITER", 0)
    monkeypatch.setattr(l1ls_module, "_REFINE_RTOL", 0.0)
    exact = l1ls_nonneg(A, y, lam, tol=tol, newton_solver="cholesky")
    assert exact.solved, exact.message
    assert exact.n_float64 == exact.n_newton and exact.n_refine == 0
    assert all(h["refine_iter"] == -1 for h in exact.history[:-1])
    for res in (mixed, exact):
        gap, gap_ref = assert_certified(A, y, lam, res, x_ref, lower, tol)
        assert_same_minimiser(A, y, res.x, x_ref, gap, gap_ref)


@pytest.mark.parametrize("seed", [0, 1])
def test_cholesky_and_pcg_reach_the_same_minimiser(seed):
    A, y, _ = sparse_problem(seed)
    lam = 0.01
    x_ref, lower = reference_minimiser(A, y, lam)
    chol = l1ls_nonneg(A, y, lam, tol=1e-8, newton_solver="cholesky")
    pcg = l1ls_nonneg(A, y, lam, tol=1e-8, newton_solver="pcg")
    assert chol.solved and pcg.solved
    assert chol.n_pcg == 0 and pcg.n_pcg > 0
    gap_c, gap_ref = assert_certified(A, y, lam, chol, x_ref, lower, 1e-8)
    gap_p, _ = assert_certified(A, y, lam, pcg, x_ref, lower, 1e-8)
    # Both within their gaps of the minimum, so within the larger of each other.
    f_c, f_p = objective(A, y, lam, chol.x), objective(A, y, lam, pcg.x)
    assert abs(f_c - f_p) <= max(gap_c, gap_p)
    assert_same_minimiser(A, y, chol.x, x_ref, gap_c, gap_ref)
    assert_same_minimiser(A, y, pcg.x, x_ref, gap_p, gap_ref)


@pytest.mark.parametrize("newton_solver", ["cholesky", "pcg"])
def test_tolerance_below_the_round_off_floor_is_reported_as_stalled(newton_solver):
    # At tol 1e-15 the gap cannot be certified in float64 (measured: both solvers stop at 4e-14 to
    # 8e-14 on three kernels): the solve stops early, says so, and x is as good as the reference.
    A, y, _ = sparse_problem(0)
    lam = 0.01
    res = l1ls_nonneg(A, y, lam, tol=1e-15, newton_solver=newton_solver)
    assert res.status == "stalled" and not res.solved
    assert "round-off floor" in res.message and f"{res.gap:.3g}" in res.message
    assert 1e-15 < res.gap <= res.gap_floor < 1e-10
    x_ref, lower = reference_minimiser(A, y, lam)
    gap, gap_ref = assert_certified(A, y, lam, res, x_ref, lower, res.gap_floor)
    assert_same_minimiser(A, y, res.x, x_ref, gap, gap_ref)


def test_auto_newton_solver_picks_cholesky_for_small_problems(monkeypatch):
    A, y, _ = sparse_problem(0)
    assert l1ls_nonneg(A, y, 0.01).newton_solver == "cholesky"
    monkeypatch.setattr(l1ls_module, "_DIRECT_MAX", 10)
    assert l1ls_nonneg(A, y, 0.01).newton_solver == "pcg"


def test_non_unit_columns_and_gram_option_agree():
    # PCA-reduced dictionaries have non-unit columns: the preconditioner uses the true diagonal.
    rng = np.random.default_rng(7)
    A, y, _ = sparse_problem(4, m=80, n=150)
    A = A * rng.uniform(0.1, 30.0, A.shape[1])
    lam = 0.05
    res = l1ls_nonneg(A, y, lam, tol=1e-8)
    res_g = l1ls_nonneg(A, y, lam, tol=1e-8, gram=A.T @ A)
    assert res.status == res_g.status == "solved"
    assert kkt_violation(A, y, lam, res.x) < 1e-6
    assert kkt_violation(A, y, lam, res_g.x) < 1e-6
    np.testing.assert_allclose(res.x, res_g.x, atol=1e-6)


def test_warm_start_x0():
    A, y, _ = sparse_problem(5)
    first = l1ls_nonneg(A, y, 0.01)
    again = l1ls_nonneg(A, y, 0.01, x0=first.x)
    assert again.status == "solved"
    assert kkt_violation(A, y, 0.01, again.x) < 1e-3


def test_inputs_not_modified_and_repeatable():
    A, y, _ = sparse_problem(6)
    A0, y0 = A.copy(), y.copy()
    x0 = np.full(A.shape[1], 0.5)
    r1 = l1ls_nonneg(A, y, 0.01, x0=x0)
    r2 = l1ls_nonneg(A, y, 0.01, x0=x0)
    np.testing.assert_array_equal(A, A0)
    np.testing.assert_array_equal(y, y0)
    np.testing.assert_array_equal(x0, 0.5)
    np.testing.assert_allclose(r1.x, r2.x, rtol=1e-12, atol=0)


# ---------------------------------------------------------------------------------------------
# Status reporting
# ---------------------------------------------------------------------------------------------


def test_max_newton_reports_max_iter():
    A, y, _ = sparse_problem(0)
    res = l1ls_nonneg(A, y, 0.01, max_newton=1)
    assert res.status == "max_iter" and not res.solved
    assert res.message.startswith("max_newton=1 Newton steps taken")
    assert res.n_newton == 1
    assert res.gap >= 1e-3


def test_max_newton_zero_evaluates_gap_only():
    res = l1ls_nonneg(A_ANCHOR, Y_ANCHOR, 0.01, max_newton=0)
    assert res.status == "max_iter"
    assert res.n_newton == 0 and res.n_pcg == 0
    np.testing.assert_array_equal(res.x, np.ones(4))


def test_line_search_failure_reports_failed(monkeypatch):
    # Replace PCG by one returning a huge step out of the feasible set: x + sΔx > 0 fails for all
    # s = 1, ..., 2⁻⁹⁹, so backtracking must give up and the status must say so.
    def bad_direction(hess_mv, b, x0, inv_diag, rtol, max_iter):
        return np.full_like(b, -1e40), 1, 0

    monkeypatch.setattr(l1ls_module, "_pcg", bad_direction)
    res = l1ls_nonneg(A_ANCHOR, Y_ANCHOR, 0.01, newton_solver="pcg")
    assert res.status == "failed" and not res.solved
    assert res.n_newton == 0
    assert res.history[-1]["step"] == 0.0
    # far above the round-off floor: a real failure, and the message says which
    assert res.gap > 1e6 * res.gap_floor
    assert res.message.startswith("line search found no decrease") and "round-off floor" in res.message


def test_pcg_limit_is_reported_in_history():
    A, y, _ = sparse_problem(1)
    res = l1ls_nonneg(A, y, 0.01, max_pcg=1, newton_solver="pcg")
    assert any(h["pcg_flag"] == 1 for h in res.history)
    assert all(h["pcg_iter"] <= 1 for h in res.history)


# ---------------------------------------------------------------------------------------------
# λ ≥ λ_max
# ---------------------------------------------------------------------------------------------


def test_lambda_at_or_above_lambda_max_gives_zero():
    A, y, _ = sparse_problem(2)
    lam_max = 2.0 * float(np.max(A.T @ y))
    for lam in (lam_max, 1.5 * lam_max):
        res = l1ls_nonneg(A, y, lam)
        assert res.status == "solved"
        np.testing.assert_array_equal(res.x, np.zeros(A.shape[1]))
        assert res.gap == 0.0 and res.n_newton == 0
        assert kkt_violation(A, y, lam, res.x) == 0.0


def test_lambda_just_below_lambda_max_is_nearly_zero():
    A, y, _ = sparse_problem(2)
    lam = 0.999 * 2.0 * float(np.max(A.T @ y))
    res = l1ls_nonneg(A, y, lam, tol=1e-8)
    assert res.status == "solved"
    assert np.all(res.x > 0) and res.x.max() < 1e-2
    assert kkt_violation(A, y, lam, res.x) < 1e-6


def test_lambda_zero_is_nnls():
    from sparselight.solvers import nnls

    rng = np.random.default_rng(13)
    A = rng.standard_normal((10, 5))
    y = rng.standard_normal(10)
    res = l1ls_nonneg(A, y, 0.0, tol=1e-8)
    assert res.status == "solved"
    np.testing.assert_allclose(res.x, nnls(A, y).x, atol=1e-6)


def test_y_in_negative_cone_gives_zero():
    A = np.abs(np.random.default_rng(0).standard_normal((10, 5)))
    res = l1ls_nonneg(A, -np.ones(10), 0.0)
    assert res.status == "solved"
    np.testing.assert_array_equal(res.x, 0.0)


# ---------------------------------------------------------------------------------------------
# kkt_violation
# ---------------------------------------------------------------------------------------------


def test_kkt_violation_detects_each_condition():
    x_star = exact_anchor_optimum()
    base = kkt_violation(A_ANCHOR, Y_ANCHOR, 0.01, x_star)
    assert base < 1e-14
    neg = x_star.copy()
    neg[1] = -0.1  # infeasible
    assert kkt_violation(A_ANCHOR, Y_ANCHOR, 0.01, neg) > 1e-2
    off = x_star.copy()
    off[0] += 0.05  # g ≠ 0 on the support
    assert kkt_violation(A_ANCHOR, Y_ANCHOR, 0.01, off) > 1e-2
    wrong_zero = x_star.copy()
    wrong_zero[2] = 0.0  # g < 0 at a zero coordinate
    assert kkt_violation(A_ANCHOR, Y_ANCHOR, 0.01, wrong_zero) > 1e-1
    tiny = x_star.copy()
    tiny[3] = 1e-12  # tiny positive where g > 0 counts as (almost) zero
    assert kkt_violation(A_ANCHOR, Y_ANCHOR, 0.01, tiny) < 1e-11


def test_kkt_violation_zero_column():
    A = np.hstack([A_ANCHOR, np.zeros((3, 1))])
    x = np.append(exact_anchor_optimum(), 0.0)
    assert kkt_violation(A, Y_ANCHOR, 0.01, x) < 1e-14
    x[4] = 1.0  # a positive weight on a zero column: g = λ ≠ 0 there
    assert kkt_violation(A, Y_ANCHOR, 0.01, x) > 1e-3


def test_kkt_violation_validates():
    with pytest.raises(ValueError, match=r"x must have shape \(n,\), n=4; got \(3,\)"):
        kkt_violation(A_ANCHOR, Y_ANCHOR, 0.01, np.ones(3))
    with pytest.raises(ValueError, match="'lam' parameter"):
        kkt_violation(A_ANCHOR, Y_ANCHOR, -1.0, np.ones(4))


# ---------------------------------------------------------------------------------------------
# Input validation
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "A, y, match",
    [
        (np.ones(3), np.ones(3), r"A must have shape \(m, n\) with m, n >= 1; got \(3,\)"),
        (np.ones((3, 4, 1)), np.ones(3), r"A must have shape \(m, n\).*got \(3, 4, 1\)"),
        (np.ones((0, 4)), np.ones(0), r"A must have shape \(m, n\).*got \(0, 4\)"),
        (np.ones((3, 4)), np.ones(4), r"y must have shape \(m,\), m=3; got \(4,\)"),
        (np.ones((3, 4)), np.ones((3, 1)), r"y must have shape \(m,\), m=3; got \(3, 1\)"),
        (np.array([[1.0, np.nan], [0, 1]]), np.ones(2), "A must be finite; got 1 NaN or inf"),
        (np.eye(2), np.array([1.0, np.inf]), "y must be finite; got 1 NaN or inf"),
        (np.eye(2) * 1j, np.ones(2), "A must be real-valued"),
        ([["a", "b"]], np.ones(1), "A must be a real numeric array"),
    ],
)
def test_validation_of_arrays(A, y, match):
    with pytest.raises(ValueError, match=match):
        l1ls_nonneg(A, y, 0.01)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (
            dict(lam=-1.0),
            r"The 'lam' parameter of l1ls_nonneg must be a float in \[0, inf\)\. "
            r"Got -1\.0 instead\.",
        ),
        (dict(lam=np.nan), "'lam' parameter"),
        (dict(lam=np.inf), "'lam' parameter"),
        (dict(lam="0.01"), "'lam' parameter"),
        (dict(lam=0.01, tol=0.0), r"'tol' parameter of l1ls_nonneg must be a float in \(0, inf\)"),
        (dict(lam=0.01, eta=-1e-3), "'eta' parameter"),
        (dict(lam=0.01, max_newton=-1), r"'max_newton' parameter .* int in \[0, inf\)"),
        (dict(lam=0.01, max_newton=2.5), "'max_newton' parameter"),
        (dict(lam=0.01, max_newton=True), "'max_newton' parameter"),
        (dict(lam=0.01, max_pcg=0), r"'max_pcg' parameter .* int in \[1, inf\)"),
        (dict(lam=0.01, newton_solver="lu"), "'newton_solver' parameter .* one of"),
        (dict(lam=0.01, x0=np.ones(3)), r"x0 must have shape \(n,\), n=4; got \(3,\)"),
        (dict(lam=0.01, x0=np.array([1.0, 0.0, 1.0, 1.0])), "x0 must be strictly positive"),
        (dict(lam=0.01, x0=np.array([1.0, np.nan, 1.0, 1.0])), "x0 must be finite"),
        (dict(lam=0.01, gram=np.eye(3)), r"gram must have shape \(n, n\), n=4; got \(3, 3\)"),
    ],
)
def test_validation_of_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        l1ls_nonneg(A_ANCHOR, Y_ANCHOR, **kwargs)


def test_lists_and_integer_arrays_are_accepted():
    res = l1ls_nonneg(A_ANCHOR.tolist(), Y_ANCHOR.tolist(), 0.01, tol=1e-8)
    assert res.status == "solved"
    res_int = l1ls_nonneg(np.eye(3, dtype=int), np.array([1, 2, 3]), 1)
    assert res_int.status == "solved"
    np.testing.assert_allclose(res_int.x, [0.5, 1.5, 2.5], atol=5e-3)


def test_result_is_frozen():
    res = l1ls_nonneg(A_ANCHOR, Y_ANCHOR, 0.01)
    with pytest.raises(AttributeError):
        res.status = "solved"
