"""Non-negative l1-regularised least squares by the truncated-Newton interior-point method of Kim et al.

This is a numpy/scipy reimplementation of ``l1_ls_nonneg`` (Kim, Koh, Lustig, Boyd & Gorinevsky,
2007), the solver Mei, Ling & Jacobs (TIP 2011, Sec. 5) use for their Eq. (11). The algorithm,
its defaults and its stopping rule follow ``paper/l1_ls_notes.md`` ("the notes"; comments cite
its step numbers). Two deliberate changes, neither of which changes the iterates beyond the
Newton system's solve tolerance:

- The Jacobi preconditioner uses the true diagonal of 2AᵀA (the original assumes unit-norm
  columns, diag = 2, wrong for a PCA-reduced A).
- Small problems solve the Newton system exactly by Cholesky instead of by PCG
  (``newton_solver="auto"``). l1_ls is built for problems too large to factorise; the paper's
  reduced problem (m = 488, n = 977) is not. There PCG needs 100–250 iterations per Newton step
  (AᵀA is ill-conditioned: neighbouring directions' shadow images are nearly parallel), each a
  memory-bound pass over A, while one Cholesky of the m × m Woodbury form costs about as much as
  20 of them. The factor is computed in float32 and its solutions refined to float64 accuracy
  by a few CG steps (`_NewtonSystem`), which halves the cost again (measured, one core: l1_ls
  0.9 s with PCG, 0.14–0.18 s with a float64 factor, 0.11 s mixed precision; same Newton steps and
  result). ``newton_solver="pcg"`` runs the original truncated-Newton path.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from ._threads import single_blas_thread

__all__ = ["L1LSResult", "l1ls_nonneg", "kkt_violation"]

# Interior-point and line-search constants of l1_ls_nonneg.m (Kim et al. 2007; notes, "Defaults").
_MU = 2.0  # barrier parameter t grows by at most this factor per Newton step
_LS_ALPHA = 0.01  # sufficient-decrease fraction of the backtracking line search
_LS_BETA = 0.5  # step shrink factor of the backtracking line search
_LS_MAX_ITER = 100  # backtracking steps before the method reports "failed"
_PCG_MAX_RTOL = 0.1  # loosest relative PCG tolerance (notes step 5: "min(0.1, ...)")
_STEP_FOR_T_UPDATE = 0.5  # t is raised only after a step of at least this length
# "auto" factorises the Newton system when min(m, n) is at most this: the factor is min(m, n)²
# doubles (128 MB here) and one factorisation costs ~min(m, n)² max(m, n) flops, about 20–40 PCG
# iterations' worth for the reduced problems of the paper method (m ≤ n/2, n ≤ 3000).
_DIRECT_MAX = 4000
# Mixed-precision Newton solves (`_NewtonSystem`): CG on the float64 system, preconditioned by the
# float32 factor, stops at this relative residual (a float64 Cholesky solve's own residual at the
# condition numbers ~10⁸ of the barrier path's end is up to eps·10⁸ ≈ 1e-8) and gives way to a
# float64 factor after _REFINE_MAX_ITER iterations. A solve that needed more than
# _REFINE_SWITCH_ITER makes the later Newton steps use float64 directly: at the paper's size
# (m = 488, n = 977) a CG step costs 0.43 ms and the float32 factor saves ~2.3 ms, so beyond
# ~5 steps it no longer pays, and the steps only get harder along the barrier path.
_REFINE_RTOL = 1e-12
_REFINE_MAX_ITER = 10
_REFINE_SWITCH_ITER = 5
_NEWTON_SOLVERS = ("auto", "cholesky", "pcg")


@dataclass(frozen=True)
class L1LSResult:
    """Outcome of :func:`l1ls_nonneg`.

    Attributes
    ----------
    x : (n,) float64 ndarray
        The iterate at exit. Strictly positive (an interior point) unless the problem was
        recognised as having the optimum x = 0 (λ ≥ λ_max), in which case it is exactly zero.
    status : {"solved", "failed", "max_iter"}
        "solved": the relative duality gap fell below ``tol``. "failed": the backtracking line
        search found no acceptable step in 100 tries. "max_iter": ``max_newton`` Newton steps were
        taken without reaching ``tol``. Only "solved" certifies the gap.
    n_newton : int
        Number of Newton steps taken.
    n_pcg : int
        Total number of PCG iterations over all Newton steps.
    gap : float
        Final relative duality gap (primal − dual) / |dual| (``inf`` if the dual bound is 0).
    history : list of dict
        One dict per duality-gap evaluation, in order, with keys ``"primal"``, ``"dual"``,
        ``"gap"`` (absolute), ``"rel_gap"``, ``"t"`` (barrier parameter used for the following
        Newton step), ``"step"`` (accepted line-search step length, ``nan`` if no step followed),
        ``"pcg_iter"`` and ``"pcg_flag"`` (0 converged, 1 hit ``max_pcg``, 4 breakdown; -1 if no
        step followed or the step was solved by Cholesky); with ``newton_solver="cholesky"`` also
        ``"refine_iter"`` (CG iterations on the float32 factor, −1 where the float64 factor was
        used instead).
    newton_solver : {"cholesky", "pcg"}
        How the Newton systems were solved.
    n_refine : int
        "cholesky": total CG iterations that refined the float32 factor's solutions.
    n_float64 : int
        "cholesky": Newton steps whose system was factorised in float64 instead (the fallback).
    """

    x: np.ndarray
    status: str
    n_newton: int
    n_pcg: int
    gap: float
    history: list = field(default_factory=list, repr=False)
    newton_solver: str = "pcg"
    n_refine: int = 0
    n_float64: int = 0

    @property
    def solved(self) -> bool:
        """True when the relative duality gap reached the requested tolerance."""
        return self.status == "solved"


# ---------------------------------------------------------------------------------------------
# Input validation
# ---------------------------------------------------------------------------------------------


def _as_float_array(value, name: str) -> np.ndarray:
    if np.iscomplexobj(value):
        raise ValueError(f"{name} must be real-valued; got dtype {np.asarray(value).dtype}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real numeric array; got {type(value).__name__}") from exc
    return arr


def _check_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        n_bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
        raise ValueError(f"{name} must be finite; got {n_bad} NaN or inf entries")


def _check_real_param(value, name: str, low: float, *, low_open: bool = False) -> float:
    interval = f"({low:g}, inf)" if low_open else f"[{low:g}, inf)"
    bad = (
        isinstance(value, bool)
        or not isinstance(value, numbers.Real)
        or not math.isfinite(float(value))
        or (float(value) <= low if low_open else float(value) < low)
    )
    if bad:
        raise ValueError(
            f"The {name!r} parameter of l1ls_nonneg must be a float in {interval}. "
            f"Got {value!r} instead."
        )
    return float(value)


def _check_int_param(value, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < low:
        raise ValueError(
            f"The {name!r} parameter of l1ls_nonneg must be an int in [{low}, inf). "
            f"Got {value!r} instead."
        )
    return int(value)


def _validate_problem(A, y) -> tuple[np.ndarray, np.ndarray]:
    A = _as_float_array(A, "A")
    if A.ndim != 2 or A.shape[0] < 1 or A.shape[1] < 1:
        raise ValueError(f"A must have shape (m, n) with m, n >= 1; got {A.shape}")
    _check_finite(A, "A")
    y = _as_float_array(y, "y")
    m = A.shape[0]
    if y.shape != (m,):
        raise ValueError(f"y must have shape (m,), m={m}; got {y.shape}")
    _check_finite(y, "y")
    return np.ascontiguousarray(A), np.ascontiguousarray(y)


# ---------------------------------------------------------------------------------------------
# Preconditioned conjugate gradients (Kim et al. 2007; notes step 5)
# ---------------------------------------------------------------------------------------------


def _pcg(hess_mv, b, x0, precondition, rtol, max_iter):
    """Preconditioned CG for H x = b, warm-started at x0; ``precondition(r)`` applies M⁻¹ ≈ H⁻¹.

    Stops when ‖b − H x‖ ≤ rtol ‖b‖, the convention of MATLAB's ``pcg`` that l1_ls relies on.
    Returns ``(x, n_iter, flag)``, flag 0 = converged, 1 = ``max_iter`` reached, 4 = breakdown
    (pᵀHp ≤ 0, round-off only), as MATLAB's ``pcg`` numbers them; ``n_iter`` is 0 when the warm
    start already meets the tolerance.
    """
    b_norm = float(np.linalg.norm(b))
    if b_norm == 0.0:
        return np.zeros_like(b), 0, 0
    threshold = rtol * b_norm
    x = x0.copy()
    r = b - hess_mv(x)
    if float(np.linalg.norm(r)) <= threshold:
        return x, 0, 0
    z = precondition(r)
    p = z.copy()
    rz = float(r @ z)
    for it in range(1, max_iter + 1):
        q = hess_mv(p)
        pq = float(p @ q)
        if not pq > 0.0:  # H is positive definite; this only happens at round-off level
            return x, it, 4
        step = rz / pq
        x += step * p
        r -= step * q
        if float(np.linalg.norm(r)) <= threshold:
            return x, it, 0
        z = precondition(r)
        rz_new = float(r @ z)
        p *= rz_new / rz
        p += z
        rz = rz_new
    return x, max_iter, 1


class _NewtonSystem:
    """Exact solves of the Newton system (2AᵀA + diag(d1)) Δx = rhs, d1 > 0 (n,), for a fixed A (m, n).

    For m < n by the Woodbury identity: with u = rhs / d1 and B = A D^-½ (D = diag(d1)),
    Δx = u − 2 D⁻¹Aᵀ w with (I + 2 B Bᵀ) w = A u, an m × m system. Otherwise the n × n
    Hessian 2AᵀA + D itself, from AᵀA (``gram``) formed once.

    Mixed precision (as LAPACK's dsposv, but with conjugate gradients instead of plain iterative
    refinement): the system matrix, Jacobi-scaled to a unit diagonal, is formed and factorised in
    float32 (BLAS ssyrk and spotrf, about half the time of float64), and its factor
    preconditions CG on the exact float64 operator down to a relative residual of _REFINE_RTOL.
    Near the end of the barrier path the matrix's condition number reaches ~10⁸, where plain
    refinement from a float32 factor stalls but CG still converges in a few steps (measured,
    paper problem m = 488, n = 977, l1_ls's tolerance 1e-3: 1–5 iterations per Newton step,
    solutions equal to the float64 factor's within 1e-10). At tighter tolerances the few
    sources left carry most of B Bᵀ and the float32 factor breaks down (spotrf finds a
    non-positive pivot) or CG needs more steps than the float32 factor saves (a sun's source
    does this on some images at the default tolerance); from then on, since the barrier path
    only grows more ill-conditioned, the systems are factorised in float64.
    """

    def __init__(self, A, gram):
        self.A = A
        m, n = A.shape
        self.woodbury = m < n
        self.float64 = False  # set once the float32 factor stops paying (`_refined`)
        if self.woodbury:
            self.A32 = A.astype(np.float32)
            self.A32_sq = self.A32 * self.A32
            self.buf = np.empty_like(self.A32)
        else:
            self.gram = gram
            self.gram32 = gram.astype(np.float32)
            self.diag_gram = np.diag(gram).copy()

    def solve(self, d1, rhs):
        """(Δx (n,), CG iterations; −1 when the system was factorised in float64)."""
        if not self.woodbury:
            def op(v):
                return 2.0 * (self.gram @ v) + d1 * v

            def scaled32():
                s = 1.0 / np.sqrt(2.0 * self.diag_gram + d1)
                s32 = s.astype(np.float32)
                M32 = 2.0 * self.gram32
                M32[np.diag_indices_from(M32)] += d1.astype(np.float32)
                M32 *= s32[:, None]
                M32 *= s32[None, :]
                return M32, s

            def exact64():
                H = 2.0 * self.gram
                H[np.diag_indices_from(H)] += d1
                return H

            return self._solve(scaled32, exact64, op, rhs)
        A = self.A
        inv_d = 1.0 / d1
        u = inv_d * rhs
        b = A @ u

        def op(v):
            return v + 2.0 * (A @ (inv_d * (A.T @ v)))

        def scaled32():
            inv_d32 = inv_d.astype(np.float32)
            s = 1.0 / np.sqrt(1.0 + 2.0 * (self.A32_sq @ inv_d32).astype(np.float64))
            # Rows of S B in float32, then S M S = S² + 2 (S B)(S B)ᵀ, lower triangle by syrk
            # on the Fortran view (no copy).
            np.multiply(self.A32, np.sqrt(inv_d32)[None, :], out=self.buf)
            self.buf *= s.astype(np.float32)[:, None]
            M32 = scipy.linalg.blas.ssyrk(2.0, self.buf.T, lower=1, trans=1)
            M32[np.diag_indices_from(M32)] += (s * s).astype(np.float32)
            return M32, s

        def exact64():
            M = scipy.linalg.blas.dsyrk(2.0, (A * np.sqrt(inv_d)).T, lower=1, trans=1)
            M[np.diag_indices_from(M)] += 1.0
            return M

        w, n_iter = self._solve(scaled32, exact64, op, b)
        return u - inv_d * (2.0 * (A.T @ w)), n_iter

    def _solve(self, scaled32, exact64, op, b):
        """op(x) = b for the SPD system whose Jacobi-scaled float32 lower triangle and scaling are
        ``scaled32()`` -> (M32, s) and whose float64 matrix is ``exact64()``: by CG preconditioned
        with the float32 factor (`_refined`), or by a float64 Cholesky factor once that has stopped
        paying. Returns (x, CG iterations; −1 for the float64 factor).
        """
        if not self.float64:
            x, n_iter = self._refined(*scaled32(), op, b)
            if x is not None:
                return x, n_iter
        return _cholesky_solve(exact64(), b), -1

    def _refined(self, M32, s, op, b):
        """Solve op(x) = b (the exact SPD operator, float64) by CG preconditioned with the float32
        Cholesky factor of M32, the lower triangle of S M S (S = diag(s)).

        Returns (x, CG iterations), or (None, −1) when the factor fails or CG does not reach
        _REFINE_RTOL in _REFINE_MAX_ITER iterations. Sets ``float64`` (later systems are
        factorised in float64) then, and when CG needed more than _REFINE_SWITCH_ITER.
        """
        factor, info = scipy.linalg.lapack.spotrf(M32, lower=1, clean=0, overwrite_a=1)
        if info == 0:
            def precondition(r):
                z, _ = scipy.linalg.lapack.spotrs(factor, (s * r).astype(np.float32), lower=1)
                return s * z

            x, n_iter, flag = _pcg(op, b, precondition(b), precondition, _REFINE_RTOL, _REFINE_MAX_ITER)
            if flag == 0:
                self.float64 = n_iter > _REFINE_SWITCH_ITER
                return x, n_iter
        self.float64 = True
        return None, -1


def _cholesky_solve(M, b):
    """M⁻¹ b for M symmetric positive definite (its lower triangle is read), in float64."""
    factor = scipy.linalg.cho_factor(M, lower=True, overwrite_a=True, check_finite=False)
    return scipy.linalg.cho_solve(factor, b, check_finite=False)


# ---------------------------------------------------------------------------------------------
# The solver
# ---------------------------------------------------------------------------------------------


@single_blas_thread
def l1ls_nonneg(
    A,
    y,
    lam,
    *,
    tol=1e-3,
    max_newton=400,
    max_pcg=5000,
    eta=1e-3,
    x0=None,
    gram=None,
    newton_solver="auto",
) -> L1LSResult:
    """Solve min ‖A x − y‖² + λ Σ x_i subject to x ≥ 0 by truncated-Newton interior point.

    Parameters
    ----------
    A : (m, n) array_like of float
        Dictionary, e.g. the PCA-reduced residual images A* of Mei et al. Eq. (11). Columns need
        not have unit norm: the preconditioner uses the true diagonal of 2AᵀA.
    y : (m,) array_like of float
        Observation, e.g. the reduced image I*.
    lam : float
        Regularisation weight λ ≥ 0 (Mei et al. use 0.01). Note there is no ½ before the square.
        λ = 0 (plain NNLS) works: the dual bound is 0 until 2Aᵀ(Ax − y) ≥ 0, which holds near
        the central path; for exact NNLS prefer :func:`sparselight.solvers.nnls`.
    tol : float, default=1e-3
        Target relative duality gap (primal − dual) / |dual|.
    max_newton : int, default=400
        Maximum number of Newton (interior-point) steps.
    max_pcg : int, default=5000
        Maximum number of PCG iterations per Newton step.
    eta : float, default=1e-3
        PCG tolerance factor: relative tolerance min(0.1, η·gap / min(1, ‖g‖)).
    x0 : (n,) array_like of float, optional
        Strictly positive starting point. Default ``ones(n)``.
    gram : (n, n) array_like of float, optional
        AᵀA, if the caller has it. PCG then applies the Hessian as 2 (AᵀA) v + d₁∘v, costing n²
        instead of 2mn per iteration, which pays only for m ≳ n (measured, 2-core CPU:
        m = n = 1000 0.11 s vs 0.17 s; m = 500, n = 977 no gain; m = 200, n = 3000 eight times
        slower). It is trusted, not recomputed (only its shape and finiteness are checked).
        The Cholesky path uses it for m ≥ n.
    newton_solver : {"auto", "cholesky", "pcg"}, default="auto"
        How each Newton system is solved: "pcg", the original's truncated Newton (Jacobi PCG to
        the tolerance below, ``max_pcg``, ``eta``); "cholesky", exactly, by one Cholesky
        factorisation per Newton step (of the m × m Woodbury form when m < n; in float32,
        refined to float64 accuracy by CG, `_NewtonSystem`); "auto",
        "cholesky" when min(m, n) ≤ 4000, else "pcg". Both take the same Newton steps up to the
        PCG tolerance and stop by the same duality-gap rule.

    Returns
    -------
    L1LSResult
        ``x`` (n,), ``status``, ``n_newton``, ``n_pcg``, final relative ``gap`` and ``history``.
        A status other than "solved" is reported, never raised: check ``result.status``.

    Raises
    ------
    ValueError
        On a malformed A or y (wrong shape, NaN/inf), lam < 0, or invalid tolerances.

    Notes
    -----
    The problem (Kim et al. 2007, Eq. (3) with x ≥ 0; Mei et al. 2011, Eq. (11)) is

    .. math:: \\min_{x \\ge 0} \\; \\|A x - y\\|_2^2 + \\lambda \\sum_i x_i .

    x = 0 is optimal iff λ ≥ λ_max = 2 max_i (Aᵀy)_i; then this function returns ``x`` exactly
    zero with status "solved", gap 0 and no Newton step (the interior-point method would instead
    crawl towards 0 with a strictly positive x).

    Each Newton step minimises the barrier function
    φ_t(x) = ‖Ax − y‖² + λ Σ x_i − (1/t) Σ log x_i. The dual point is ν = 2(Ax − y), scaled by
    λ / (−min Aᵀν) when min Aᵀν < −λ, giving the dual bound −¼ νᵀν − νᵀy (the best so far is kept).
    The method stops when (primal − dual) / |dual| < ``tol``. After a step of length ≥ 0.5 the
    barrier parameter is raised, t ← max(min(2n / gap, 2t), t), starting from
    t₀ = min(max(1, 1/λ), n / 10⁻³). The Newton system (2AᵀA + diag(1/(t x²))) Δx = −∇φ_t is
    solved either exactly by Cholesky or, as in the original, matrix-free by PCG with the Jacobi
    preconditioner 1 / (2 diag(AᵀA) + 1/(t x²)), warm-started from the previous Δx, to the
    relative tolerance min(0.1, η·gap / min(1, ‖∇φ_t‖)), cut tenfold when the previous PCG needed
    no iteration. A backtracking line search (α = 0.01, β = 0.5, at most 100 steps) keeps x > 0.

    Changes to the MATLAB original besides the preconditioner and the Cholesky option: the line
    search evaluates trial residuals as z + s·AΔx (one product with A per Newton step rather than
    one per trial step); the residual itself is recomputed as Ax − y at the start of every Newton
    step.

    References
    ----------
    .. [1] S.-J. Kim, K. Koh, M. Lustig, S. Boyd and D. Gorinevsky, "An interior-point method for
       large-scale l1-regularized least squares", IEEE J. Sel. Topics Signal Process. 1(4):606–617,
       2007. https://doi.org/10.1109/JSTSP.2007.910971
    .. [2] X. Mei, H. Ling and D. W. Jacobs, "Illumination recovery from image with cast shadows via
       sparse representation", IEEE Trans. Image Process., 2011, Sec. 5 and Eq. (11).

    Examples
    --------
    >>> import numpy as np
    >>> A = np.array([[1, 0, 0, .5], [0, 1, .2, .3], [0, .1, 1, .2]])
    >>> y = A @ np.array([1.0, 0.0, 1.0, 0.0])
    >>> res = l1ls_nonneg(A, y, 0.01, tol=1e-8)
    >>> res.status, np.round(res.x, 4).tolist()
    ('solved', [0.995, 0.0, 0.9952, 0.0])
    """
    A, y = _validate_problem(A, y)
    m, n = A.shape
    lam = _check_real_param(lam, "lam", 0.0)
    tol = _check_real_param(tol, "tol", 0.0, low_open=True)
    eta = _check_real_param(eta, "eta", 0.0, low_open=True)
    max_newton = _check_int_param(max_newton, "max_newton", 0)
    max_pcg = _check_int_param(max_pcg, "max_pcg", 1)
    if newton_solver not in _NEWTON_SOLVERS:
        raise ValueError(
            f"The 'newton_solver' parameter of l1ls_nonneg must be one of {_NEWTON_SOLVERS}. "
            f"Got {newton_solver!r} instead."
        )
    if newton_solver == "auto":
        newton_solver = "cholesky" if min(m, n) <= _DIRECT_MAX else "pcg"
    if x0 is None:
        x = np.ones(n)
    else:
        x = _as_float_array(x0, "x0")
        if x.shape != (n,):
            raise ValueError(f"x0 must have shape (n,), n={n}; got {x.shape}")
        _check_finite(x, "x0")
        if not np.all(x > 0):
            raise ValueError(
                f"x0 must be strictly positive (an interior point); got min(x0)={x.min()!r}"
            )
        x = x.copy()
    if gram is not None:
        gram = _as_float_array(gram, "gram")
        if gram.shape != (n, n):
            raise ValueError(f"gram must have shape (n, n), n={n}; got {gram.shape}")
        _check_finite(gram, "gram")
        gram = np.ascontiguousarray(gram)

    At = A.T
    Aty = At @ y
    lam_max = 2.0 * float(Aty.max())
    # x = 0 is optimal (Notes): return it exactly, with a zero duality gap.
    if lam >= lam_max:
        yy = float(y @ y)
        hist = [dict(primal=yy, dual=yy, gap=0.0, rel_gap=0.0, t=math.nan, step=math.nan,
                     pcg_iter=0, pcg_flag=-1)]
        return L1LSResult(x=np.zeros(n), status="solved", n_newton=0, n_pcg=0, gap=0.0,
                          history=hist, newton_solver=newton_solver)

    if newton_solver == "pcg":
        # Jacobi preconditioner: true diagonal of the Hessian 2AᵀA (unit columns would give 2).
        diag_ata2 = 2.0 * (np.einsum("ij,ij->j", A, A) if gram is None else np.diag(gram).copy())
    else:
        if gram is None and m >= n:
            gram = At @ A  # the Cholesky path factorises 2AᵀA + diag(d1): form AᵀA once, not per step
        newton_system = _NewtonSystem(A, gram)

    t = min(max(1.0, 1.0 / lam) if lam > 0 else math.inf, n / 1e-3)
    dual_best = -math.inf
    step = math.inf  # last line-search step; ∞ forces the first t update
    pcg_iter = 0
    dx = np.zeros(n)
    history: list[dict] = []
    n_pcg_total = 0
    n_refine_total = 0
    n_float64 = 0
    refine_iter = -1
    n_newton = 0
    status = "max_iter"
    rel_gap = math.inf

    for k in range(max_newton + 1):
        z = A @ x - y  # recomputed each step, as in l1_ls_nonneg.m (no drift from updates)
        # Notes steps 1-3: dual feasible ν from the residual, duality gap, stopping rule.
        Atz = At @ z
        nu_scale = 2.0
        min_Atnu = 2.0 * float(Atz.min())
        if min_Atnu < -lam:
            nu_scale = 2.0 * lam / (-min_Atnu)
        nu = nu_scale * z
        primal = float(z @ z) + lam * float(x.sum())
        dual_best = max(-0.25 * float(nu @ nu) - float(nu @ y), dual_best)
        gap = primal - dual_best
        if gap <= 0.0:
            rel_gap = 0.0
        elif dual_best != 0.0:
            rel_gap = gap / abs(dual_best)
        else:
            rel_gap = math.inf
        entry = dict(primal=primal, dual=dual_best, gap=gap, rel_gap=rel_gap, t=math.nan,
                     step=math.nan, pcg_iter=0, pcg_flag=-1)
        history.append(entry)
        if rel_gap < tol:
            status = "solved"
            break
        if k == max_newton:
            status = "max_iter"
            break

        # Notes step 4: barrier update, μ = 2, only after a long enough step.
        if step >= _STEP_FOR_T_UPDATE and gap > 0.0:
            t = max(min(n * _MU / gap, _MU * t), t)

        # Notes step 5: Newton system (2AᵀA + diag(d1)) Δx = −g, by PCG or exactly.
        inv_x = 1.0 / x
        d1 = inv_x * inv_x / t
        grad = 2.0 * Atz + lam - inv_x / t
        if newton_solver == "cholesky":
            dx, refine_iter = newton_system.solve(d1, -grad)
            pcg_iter, pcg_flag = 0, -1
            n_refine_total += max(refine_iter, 0)
            n_float64 += refine_iter < 0
        else:
            inv_precond = 1.0 / (diag_ata2 + d1)
            norm_g = float(np.linalg.norm(grad))
            pcg_rtol = min(_PCG_MAX_RTOL, eta * gap / min(1.0, norm_g))
            if k != 0 and pcg_iter == 0:
                pcg_rtol *= 0.1
            if gram is None:
                def hess_mv(v):
                    return 2.0 * (At @ (A @ v)) + d1 * v
            else:
                def hess_mv(v):
                    return 2.0 * (gram @ v) + d1 * v
            dx, pcg_iter, pcg_flag = _pcg(hess_mv, -grad, dx, lambda r: inv_precond * r, pcg_rtol, max_pcg)
            n_pcg_total += pcg_iter

        # Notes step 6: backtracking line search on φ_t (α = 0.01, β = 0.5).
        phi = float(z @ z) + lam * float(x.sum()) - float(np.log(x).sum()) / t
        gdx = float(grad @ dx)
        Adx = A @ dx
        s = 1.0
        accepted = False
        for _ in range(_LS_MAX_ITER):
            new_x = x + s * dx
            if float(new_x.min()) > 0.0:
                new_z = z + s * Adx
                new_phi = (float(new_z @ new_z) + lam * float(new_x.sum())
                           - float(np.log(new_x).sum()) / t)
                if new_phi - phi <= _LS_ALPHA * s * gdx:
                    accepted = True
                    break
            s *= _LS_BETA
        entry.update(t=t, pcg_iter=pcg_iter, pcg_flag=pcg_flag, step=s if accepted else 0.0)
        if newton_solver == "cholesky":
            entry["refine_iter"] = refine_iter
        if not accepted:
            status = "failed"
            break
        n_newton += 1
        step = s
        x = new_x

    return L1LSResult(x=x, status=status, n_newton=n_newton, n_pcg=n_pcg_total, gap=rel_gap,
                      history=history, newton_solver=newton_solver, n_refine=n_refine_total,
                      n_float64=n_float64)


def kkt_violation(A, y, lam, x) -> float:
    """Scaled violation of the optimality conditions of min ‖Ax − y‖² + λ Σ x_i, x ≥ 0.

    Parameters
    ----------
    A : (m, n) array_like of float
    y : (m,) array_like of float
    lam : float
        λ ≥ 0.
    x : (n,) array_like of float
        Candidate solution.

    Returns
    -------
    float
        max_i |r_i| / (λ + ‖2Aᵀy‖∞) (denominator 1 if it is 0), where, with the gradient
        g = 2Aᵀ(Ax − y) + λ and the Hessian diagonal h_i = 2‖a_i‖²,
        r_i = min(h_i x_i, g_i). Zero exactly at a KKT point.

    Notes
    -----
    The KKT conditions are x ≥ 0, g ≥ 0, and g_i = 0 wherever x_i > 0. r_i is the
    diagonally scaled projected-gradient ("natural") residual h_i (x_i − max(0, x_i − g_i / h_i)):

    - x_i < 0 gives |r_i| ≥ h_i |x_i| (infeasibility, in gradient units);
    - g_i < 0 gives |r_i| ≥ |g_i| (where x_i = 0 this is the condition g ≥ 0);
    - x_i > 0 and g_i > 0 gives min(h_i x_i, g_i): |g_i| when x_i is clearly positive, but only
      h_i x_i — the change in g_i that setting x_i to zero would make — when x_i is tiny.

    The last point lets the strictly positive output of an interior-point method be judged
    without choosing a threshold for "x_i = 0". For a zero column (h_i = 0) g_i = λ, and the
    residual is g_i where x_i > 0, min(g_i, 0) where x_i = 0, and |x_i| times the scale where
    x_i < 0.
    """
    A, y = _validate_problem(A, y)
    n = A.shape[1]
    if isinstance(lam, bool) or not isinstance(lam, numbers.Real) or not (float(lam) >= 0) \
            or not math.isfinite(float(lam)):
        raise ValueError(
            f"The 'lam' parameter of kkt_violation must be a float in [0, inf). Got {lam!r} instead."
        )
    lam = float(lam)
    x = _as_float_array(x, "x")
    if x.shape != (n,):
        raise ValueError(f"x must have shape (n,), n={n}; got {x.shape}")
    _check_finite(x, "x")
    scale = lam + 2.0 * float(np.abs(A.T @ y).max())
    if scale == 0.0:
        scale = 1.0
    g = 2.0 * (A.T @ (A @ x - y)) + lam
    h = 2.0 * np.einsum("ij,ij->j", A, A)
    r = np.minimum(h * x, g)
    zero_col = h == 0.0
    if np.any(zero_col):
        xz, gz = x[zero_col], g[zero_col]
        r[zero_col] = np.where(xz > 0, gz, np.where(xz == 0, np.minimum(gz, 0.0), xz * scale))
    return float(np.abs(r).max()) / scale
