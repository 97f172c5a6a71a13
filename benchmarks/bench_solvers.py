"""Benchmark the l1_ls interior-point solver against scikit-learn and cvxpy (Clarabel).

The problem is the reduced one of Mei, Ling & Jacobs (TIP 2011, Eq. (11), Sec. 5):

    min_x ‖A x − y‖² + λ Σ_k x_k,  x ≥ 0,   λ = 0.01,

with A (m × n) the PCA-reduced dictionary. Here A is synthetic, shaped like it: m = 200 or 500
rows, n = 977 or 3000 unit-norm Gaussian columns (977 is the paper's source count, 3000 a denser
sampling). The truth is k = 50 non-negative weights, scaled so that max|y| = 255 (an 8-bit image
scale), plus Gaussian noise of 1 % of the RMS of y.

Each solver is timed with ``time.perf_counter``, best of 3, on the same problem:

- ``l1ls``: :func:`sparselight.solvers.l1ls_nonneg` at its default relative gap 1e-3 (the setting
  of the paper), Newton systems by Cholesky (its "auto" choice at these sizes).
- ``l1ls-pcg``: the same with ``newton_solver="pcg"``, the original's truncated Newton.
- ``sklearn``: ``Lasso(alpha=λ / (2m), positive=True, fit_intercept=False, tol=1e-6,
  max_iter=100000)`` (scikit-learn minimises (1/(2m))‖y − Ax‖² + α‖x‖₁). Its default tol=1e-4
  is relative to ‖y‖² and, on these problems, stops after ~10 epochs at an objective 2-3 times
  the optimum; 1e-6 gives an objective within ~1e-4 of it, comparable to l1ls at gap 1e-3.
- ``cvxpy``: ``cp.sum_squares(A x − y) + λ Σx`` with x ≥ 0, Clarabel at its defaults; the time
  includes cvxpy's problem construction and compilation.

Each row gives the objective, its excess over the best of the three, and the scaled KKT violation
of :func:`sparselight.solvers.kkt_violation`. Run::

    python benchmarks/bench_solvers.py            # the four paper-shaped problems
    python benchmarks/bench_solvers.py --quick    # one small problem, one repeat
    python benchmarks/bench_solvers.py --blas-threads 0   # leave BLAS threading alone
    python benchmarks/bench_solvers.py --y-max 1          # y on a [0, 1] scale, same λ

The scale matters to l1ls: at max|y| = 255, λ = 0.01 is ~1e-5 λ_max, and from its start x = 1 the
method spends a few hundred short damped Newton steps before t first grows (one of the four
problems, m = 500, n = 977, ends in status "max_iter" at 400 Newton steps).

BLAS is limited to one thread by default (threadpoolctl, which scikit-learn installs): l1ls makes
tens of thousands of small matrix-vector products, and on a loaded machine multi-threaded BLAS
spends more time synchronising than computing (measured, 200 × 3000 at load average 11 on
2 cores: 26 s with one thread, 127 s with two). Coordinate descent and Clarabel do not use
multi-threaded BLAS for their main work.

To benchmark a real reduced problem, call :func:`compare_solvers` with its A*, I* and λ.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from sparselight.solvers import kkt_violation, l1ls_nonneg

LAM = 0.01  # Mei et al. Sec. 6: λ = 0.01 for all experiments
Y_MAX = 255.0  # intensity scale of y (8-bit image)
NOISE_REL = 0.01  # noise standard deviation as a fraction of the RMS of y
N_ACTIVE = 50  # non-zero weights in the synthetic truth
SKLEARN_TOL = 1e-6  # scikit-learn's dual-gap tolerance, relative to ‖y‖² (see module docstring)


def _objective(A, y, lam, x):
    r = A @ x - y
    return float(r @ r) + lam * float(np.sum(x))


def _solve_l1ls(A, y, lam, newton_solver="auto"):
    res = l1ls_nonneg(A, y, lam, newton_solver=newton_solver)
    return res.x, res.status, f"{res.n_newton} Newton ({res.newton_solver}) / {res.n_pcg} PCG"


def _solve_l1ls_pcg(A, y, lam):
    return _solve_l1ls(A, y, lam, "pcg")


def _solve_sklearn(A, y, lam):
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.linear_model import Lasso

    m = A.shape[0]
    model = Lasso(alpha=lam / (2 * m), positive=True, fit_intercept=False, tol=SKLEARN_TOL, max_iter=100_000)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        model.fit(A, y)
    converged = not any(issubclass(w.category, ConvergenceWarning) for w in caught)
    return model.coef_.copy(), "converged" if converged else "not converged", f"{model.n_iter_} CD epochs"


def _solve_cvxpy(A, y, lam):
    import cvxpy as cp

    x = cp.Variable(A.shape[1], nonneg=True)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(A @ x - y) + lam * cp.sum(x)))
    prob.solve(solver="CLARABEL")
    iters = prob.solver_stats.num_iters if prob.solver_stats is not None else "?"
    xv = np.zeros(A.shape[1]) if x.value is None else np.maximum(x.value, 0.0)
    return xv, str(prob.status), f"{iters} IPM"


SOLVERS = {"l1ls": _solve_l1ls, "l1ls-pcg": _solve_l1ls_pcg, "sklearn": _solve_sklearn, "cvxpy": _solve_cvxpy}


def compare_solvers(A, y, lam, *, repeats=3, solvers=("l1ls", "l1ls-pcg", "sklearn", "cvxpy")) -> list[dict]:
    """Time each solver on min ‖Ax − y‖² + λ Σx, x ≥ 0, and report accuracy.

    Parameters
    ----------
    A : (m, n) array_like of float
        Dictionary (e.g. the PCA-reduced A* of Mei et al. Eq. (11)).
    y : (m,) array_like of float
        Observation (e.g. the reduced image I*).
    lam : float
        λ (no ½ before the square, as in Kim et al. 2007).
    repeats : int, default=3
        Each solver runs this many times; the best wall time is reported.
    solvers : sequence of {"l1ls", "l1ls-pcg", "sklearn", "cvxpy"}
        Which solvers to run, in order.

    Returns
    -------
    list of dict
        One dict per solver with keys ``solver``, ``time_s`` (best of ``repeats``),
        ``objective``, ``excess`` (relative objective excess over the best solver),
        ``kkt`` (:func:`sparselight.solvers.kkt_violation`), ``status``, ``iterations``,
        ``n_large`` (weights above 1e-3 of the largest) and ``x`` ((n,) solution of the last run).
    """
    A = np.ascontiguousarray(A, dtype=np.float64)
    y = np.ascontiguousarray(y, dtype=np.float64)
    rows = []
    for name in solvers:
        solve = SOLVERS[name]
        best = np.inf
        for _ in range(repeats):
            t0 = time.perf_counter()
            x, status, iterations = solve(A, y, lam)
            best = min(best, time.perf_counter() - t0)
        x = np.asarray(x, dtype=np.float64)
        rows.append(
            dict(
                solver=name,
                time_s=best,
                objective=_objective(A, y, lam, x),
                kkt=kkt_violation(A, y, lam, x),
                status=status,
                iterations=iterations,
                n_large=int(np.count_nonzero(x > 1e-3 * max(float(x.max()), 1e-300))),
                x=x,
            )
        )
    f_best = min(r["objective"] for r in rows)
    for r in rows:
        r["excess"] = (r["objective"] - f_best) / abs(f_best) if f_best != 0 else 0.0
    return rows


def synthetic_problem(m, n, *, seed=0, n_active=N_ACTIVE, y_max=Y_MAX):
    """Unit-norm Gaussian (m, n) dictionary, n_active-sparse non-negative truth, max|y| = y_max."""
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((m, n))
    A /= np.linalg.norm(A, axis=0)
    x_true = np.zeros(n)
    x_true[rng.choice(n, n_active, replace=False)] = rng.uniform(0.1, 1.0, n_active)
    y = A @ x_true
    x_true *= y_max / np.abs(y).max()
    y *= y_max / np.abs(y).max()
    y += NOISE_REL * np.sqrt(np.mean(y * y)) * rng.standard_normal(m)
    return A, y, x_true


def print_table(title, rows):
    print(title)
    print(
        f"  {'solver':<8} {'time [s]':>9} {'objective':>14} {'excess':>9} {'KKT':>9} "
        f"{'#x>1e-3max':>10}  {'status':<14} iterations"
    )
    for r in rows:
        print(
            f"  {r['solver']:<8} {r['time_s']:>9.3f} {r['objective']:>14.6e} {r['excess']:>9.1e} "
            f"{r['kkt']:>9.1e} {r['n_large']:>10d}  {r['status']:<14} {r['iterations']}"
        )


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="one small problem, one repeat")
    parser.add_argument(
        "--blas-threads", type=int, default=1, help="BLAS threads (default 1; 0 leaves the library default)"
    )
    parser.add_argument(
        "--y-max", type=float, default=Y_MAX, help=f"scale of y, max|y| (default {Y_MAX:g}); λ stays {LAM}"
    )
    parser.add_argument(
        "--solvers", default="l1ls,l1ls-pcg,sklearn,cvxpy", help="comma-separated subset of l1ls,l1ls-pcg,sklearn,cvxpy"
    )
    args = parser.parse_args(argv)
    if args.blas_threads > 0:
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=args.blas_threads, user_api="blas"):
            _run(args)
    else:
        _run(args)


def _run(args):
    solvers = tuple(s.strip() for s in args.solvers.split(",") if s.strip())
    unknown = set(solvers) - set(SOLVERS)
    if unknown:
        raise SystemExit(f"unknown solvers {sorted(unknown)}; choose from {sorted(SOLVERS)}")
    shapes = [(100, 300)] if args.quick else [(200, 977), (200, 3000), (500, 977), (500, 3000)]
    repeats = 1 if args.quick else 3
    print(
        f"λ = {LAM}, y scaled to max|y| = {args.y_max:g}, {N_ACTIVE}-sparse truth, "
        f"noise {NOISE_REL:.0%} of RMS(y); best of {repeats}; "
        f"BLAS threads: {args.blas_threads or 'default'}"
    )
    for m, n in shapes:
        A, y, _ = synthetic_problem(m, n, y_max=args.y_max)
        rows = compare_solvers(A, y, LAM, repeats=repeats, solvers=solvers)
        print_table(f"\nm = {m}, n = {n}", rows)


if __name__ == "__main__":
    main()
