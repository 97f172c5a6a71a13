"""Non-negative l1-regularised least squares by the truncated-Newton interior-point method of Kim et al.

This is a numpy/scipy reimplementation of ``l1_ls_nonneg`` (Kim, Koh, Lustig, Boyd & Gorinevsky,
2007), the solver Mei, Ling & Jacobs (TIP 2011, Sec. 5) use for their Eq. (11). The algorithm,
its defaults and its stopping rule follow ``paper/l1_ls_notes.md`` ("the notes"; comments cite
its step numbers). Deliberate changes, none of which changes the iterates beyond the Newton
system's solve tolerance and round-off:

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
- The line search evaluates the change of the barrier function directly, not as a difference of
  two of its values (which cancels below its round-off in the last Newton steps of a tight
  solve), and a solve whose gap stops decreasing at its round-off floor ends "stalled" with that
  floor instead of running on to ``max_newton`` (see `l1ls_nonneg`, Notes).
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from .._threads import one_blas_thread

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
# The Woodbury form's Newton directions are corrected by their residual in the n × n system
# (`_NewtonSystem.solve`) at most this often per Newton step; each correction costs about as much
# as one Newton step's matrix-vector products, and one is usually enough.
_CORRECT_MAX = 3
# A solve whose relative duality gap has not halved in this many Newton steps (normally it halves
# every one or two, as t doubles) and is below its round-off floor (`_gap_floor`) ends "stalled".
_STALL_STEPS = 10
_NEWTON_SOLVERS = ("auto", "cholesky", "pcg")


@dataclass(frozen=True)
class L1LSResult:
    """Outcome of :func:`l1ls_nonneg`.

    Attributes
    ----------
    x : (n,) float64 ndarray
        The iterate at exit. Strictly positive (an interior point) unless the problem was
        recognised as having the optimum x = 0 (λ ≥ λ_max), in which case it is exactly zero.
    status : {"solved", "stalled", "failed", "max_iter"}
        "solved": the relative duality gap fell below ``tol``. "stalled": it did not, but stopped
        decreasing (no halving in 10 Newton steps, or no step the line search could accept) at
        or below ``gap_floor``, the round-off floor of the problem: ``tol`` was tighter than
        float64 arithmetic can certify here, and ``x`` is as good as it gets. "failed": the
        backtracking line search found no acceptable step in 100 tries, above that floor.
        "max_iter": ``max_newton`` Newton steps were taken without reaching ``tol``. Only
        "solved" certifies the gap ``tol``; every status certifies the final ``gap``.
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
        used instead) and ``"n_correct"`` (corrections of the direction by its residual,
        `_NewtonSystem`).
    newton_solver : {"cholesky", "pcg"}
        How the Newton systems were solved.
    n_refine : int
        "cholesky": total CG iterations that refined the float32 factor's solutions.
    n_float64 : int
        "cholesky": Newton steps whose system was factorised in float64 instead (the fallback).
    n_correct : int
        "cholesky": total corrections of Newton directions by their residual in the n × n system.
    gap_floor : float
        Unless "solved": the estimated round-off floor of the relative duality gap at ``x``,
        eps Σx max_i 2(|A|ᵀ(|A|x + |y|))_i / |dual| (see `l1ls_nonneg`, Notes); ``nan`` if
        "solved" (not computed).
    message : str
        One line saying how the solve ended and, unless "solved", why ``tol`` was not reached.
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
    n_correct: int = 0
    gap_floor: float = math.nan
    message: str = ""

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
        raise ValueError(f"The {name!r} parameter of l1ls_nonneg must be a float in {interval}. Got {value!r} instead.")
    return float(value)


def _check_int_param(value, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or int(value) < low:
        raise ValueError(
            f"The {name!r} parameter of l1ls_nonneg must be an int in [{low}, inf). Got {value!r} instead."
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
    """Solves of the Newton system (2AᵀA + diag(d1)) Δx = rhs, d1 > 0 (n,), for a fixed A (m, n).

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

    The Woodbury form cancels: where x_i is large, u_i = rhs_i t x_i² and 2 D⁻¹Aᵀw are both far
    larger than their difference Δx_i (‖u‖ / ‖Δx‖ ≈ 6·10⁶ at the end of a solve to a relative
    gap of 1e-8, growing with t), so an accurate w still gives a Δx whose own residual can be far
    from small (measured there: Δx 2e-3 off, and Newton steps that stop converging, where the
    n × n system, Jacobi-scaled, has condition number 2e3). `solve` therefore checks the residual
    of Δx in the n × n system and corrects Δx by solves of that residual with the same factor
    (iterative refinement) until it meets the relative tolerance the caller gives, l1_ls's own
    PCG tolerance; where a few corrections do not, the n × n Hessian is factorised instead, for
    this and every later system.
    """

    def __init__(self, A, gram):
        self.A = A
        self.gram = gram
        self.float64 = False  # set once the float32 factor stops paying (`_Factor`)
        if A.shape[0] < A.shape[1]:
            self.woodbury = True
            self.A32 = A.astype(np.float32)
            self.A32_sq = self.A32 * self.A32
            self.buf = np.empty_like(self.A32)
        else:
            self._use_hessian()

    def _use_hessian(self):
        """Solve by the n × n Hessian from now on (its own mixed-precision state, from float32)."""
        if self.gram is None:
            self.gram = self.A.T @ self.A
        self.woodbury = False
        self.float64 = False
        self.gram32 = self.gram.astype(np.float32)
        self.diag_gram = np.diag(self.gram).copy()

    def solve(self, d1, rhs, rtol=0.0):
        """Δx for (2AᵀA + diag(d1)) Δx = rhs.

        Parameters
        ----------
        d1 : (n,) float64 ndarray
            Positive diagonal (the barrier's Hessian 1 / (t x²)).
        rhs : (n,) float64 ndarray
        rtol : float
            Woodbury form only: Δx is corrected until ‖rhs − HΔx‖ ≤ rtol ‖rhs‖; where that takes
            more than _CORRECT_MAX corrections, or one does not halve the residual, this system
            and all later ones are solved by the n × n Hessian instead.

        Returns
        -------
        dx : (n,) float64 ndarray
        Adx : (m,) float64 ndarray or None
            A Δx where it was formed (the Woodbury form's residual check), else None.
        n_iter : int
            CG iterations on the float32 factor; −1 when the float64 factor was used.
        n_correct : int
            Corrections of Δx by its residual in the n × n system.
        """
        if self.woodbury:
            try:
                solved = self._solve_woodbury(d1, rhs, rtol)
            except np.linalg.LinAlgError:
                solved = None
            if solved is not None:
                return solved
            # The Woodbury matrix's condition number ~ 2 t x² ‖a‖² has outgrown float64: its
            # factor fails, or gives directions that a few corrections do not bring to ``rtol``
            # (measured: 100% off at a relative gap of 6e-11). The Jacobi-scaled n × n Hessian
            # stays well conditioned (there, 2e3), so this and every later system is solved by it.
            self._use_hessian()
        return self._solve_hessian(d1, rhs)

    def _solve_hessian(self, d1, rhs):
        """`solve` by the n × n Hessian 2 AᵀA + diag(d1)."""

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

        factor = _Factor(self, scaled32, exact64, op)
        dx = factor.solve(rhs)
        return dx, None, factor.n_iter, 0

    def _solve_woodbury(self, d1, rhs, rtol):
        """`solve` by the m × m Woodbury form, corrected in the n × n system; None where
        _CORRECT_MAX corrections do not reach ``rtol`` or one of them does not halve the residual,
        LinAlgError where the float64 factorisation fails."""
        A = self.A
        inv_d = 1.0 / d1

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

        factor = _Factor(self, scaled32, exact64, op)

        def woodbury(r):
            u = inv_d * r
            return u - inv_d * (2.0 * (A.T @ factor.solve(A @ u)))

        def residual(v):
            Av = A @ v
            res = rhs - (2.0 * (A.T @ Av) + d1 * v)
            return Av, res, float(np.linalg.norm(res))

        dx = woodbury(rhs)
        Adx, res, res_norm = residual(dx)
        target = rtol * float(np.linalg.norm(rhs))
        n_correct = 0
        while res_norm > target:
            if n_correct == _CORRECT_MAX:
                return None  # the factor is too inaccurate for this system
            n_correct += 1
            dx = dx + woodbury(res)
            Adx, res, new_norm = residual(dx)
            if not new_norm < 0.5 * res_norm:
                return None  # corrections stall: likewise
            res_norm = new_norm
        return dx, Adx, factor.n_iter, n_correct


class _Factor:
    """Solves of one SPD system op(x) = b of `_NewtonSystem` with one factorisation.

    By CG on the exact float64 operator ``op``, preconditioned with the float32 Cholesky factor
    of ``scaled32()`` -> (M32, s), the lower triangle of S M S (S = diag(s)); or by the float64
    Cholesky factor of ``exact64()`` (its lower triangle): for this system once spotrf fails or
    CG does not reach _REFINE_RTOL in _REFINE_MAX_ITER iterations, and then, or when CG needed
    more than _REFINE_SWITCH_ITER, for every later system of ``system`` (``system.float64``).

    Attributes
    ----------
    n_iter : int
        CG iterations so far over all solves; −1 once the float64 factor was used.
    """

    def __init__(self, system, scaled32, exact64, op):
        self.system, self.exact64, self.op = system, exact64, op
        self.factor32 = self.factor64 = None
        self.n_iter = 0
        if not system.float64:
            M32, self.s = scaled32()
            factor, info = scipy.linalg.lapack.spotrf(M32, lower=1, clean=0, overwrite_a=1)
            if info == 0:
                self.factor32 = factor
            else:
                system.float64 = True

    def _precondition(self, r):
        z, _ = scipy.linalg.lapack.spotrs(self.factor32, (self.s * r).astype(np.float32), lower=1)
        return self.s * z

    def solve(self, b):
        """x with op(x) = b (float64, (k,)), k the order of the system."""
        if self.factor64 is None and self.factor32 is not None:
            z0 = self._precondition(b)
            x, n_iter, flag = _pcg(self.op, b, z0, self._precondition, _REFINE_RTOL, _REFINE_MAX_ITER)
            if flag == 0:
                self.n_iter += n_iter
                if n_iter > _REFINE_SWITCH_ITER:
                    self.system.float64 = True
                return x
            self.system.float64 = True
        if self.factor64 is None:
            self.factor64 = scipy.linalg.cho_factor(self.exact64(), lower=True, overwrite_a=True, check_finite=False)
            self.n_iter = -1
        return scipy.linalg.cho_solve(self.factor64, b, check_finite=False)


# ---------------------------------------------------------------------------------------------
# The solver
# ---------------------------------------------------------------------------------------------


@one_blas_thread()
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
        Newton-direction tolerance factor: relative residual min(0.1, η·gap / min(1, ‖g‖)),
        where PCG stops ("pcg") and which corrections of the Woodbury form's direction reach
        ("cholesky", m < n).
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
        PCG tolerance and round-off, and stop by the same duality-gap rule.

    Returns
    -------
    L1LSResult
        ``x`` (n,), ``status``, ``message``, ``n_newton``, ``n_pcg``, final relative ``gap``,
        ``gap_floor`` and ``history``. A status other than "solved" is reported, never raised:
        check ``result.status`` ("stalled": ``tol`` is below what float64 can certify for this
        problem, ``gap`` is as small as it gets).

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
    search evaluates φ_t(x + sΔx) − φ_t(x) = 2s zᵀAΔx + s²‖AΔx‖² + λsΣΔx − (1/t)Σ log(1 + sΔx/x)
    (one product with A per Newton step rather than one per trial step, and no cancellation: as
    the difference of two values of φ_t ≈ ‖Ax − y‖² it is lost in their round-off once Newton's
    decrease falls below eps φ_t, and the search then fails short of a tight tolerance, the
    failure of issue 17); the residual is recomputed as Ax − y at the start of every Newton step.

    Round-off floor. The dual bound needs g = 2Aᵀ(Ax − y) + λ ≥ 0; float64 evaluates g_i only to
    within δ_i ≈ eps·2(|A|ᵀ(|A|x + |y|))_i, and an error δ in min g scales the dual point by
    1 − δ/λ, lowering the bound by ≈ δ Σx (as 2xᵀAᵀ(Ax − y) ≈ −λΣx at the optimum). ``gap_floor``
    = eps Σx max_i 2(|A|ᵀ(|A|x + |y|))_i / |dual| bounds this effect on the relative gap as if
    all round-off errors added up (measured on seven random problems, floors 1e-14 to 1e-6: both
    Newton solvers stop improving at 1–5% of it, where a polished independent solution's own
    certificate stops too). A solve whose gap has not halved in 10 Newton steps and is at or
    below that floor, or whose line search fails there, ends "stalled".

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
            raise ValueError(f"x0 must be strictly positive (an interior point); got min(x0)={x.min()!r}")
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
        hist = [dict(primal=yy, dual=yy, gap=0.0, rel_gap=0.0, t=math.nan, step=math.nan, pcg_iter=0, pcg_flag=-1)]
        return L1LSResult(
            x=np.zeros(n), status="solved", n_newton=0, n_pcg=0, gap=0.0, history=hist, newton_solver=newton_solver
        )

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
    n_correct_total = 0
    abs_A = None  # |A|, for the round-off floor of the gap (`_gap_floor`), formed when needed
    gap_floor = math.nan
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
        entry = dict(
            primal=primal, dual=dual_best, gap=gap, rel_gap=rel_gap, t=math.nan, step=math.nan, pcg_iter=0, pcg_flag=-1
        )
        history.append(entry)
        if rel_gap < tol:
            status = "solved"
            break
        if k == max_newton:
            status = "max_iter"
            break
        # No halving of the gap in _STALL_STEPS Newton steps, at its round-off floor: stop.
        if k >= _STALL_STEPS:
            gaps = [h["rel_gap"] for h in history]
            if min(gaps[-_STALL_STEPS:]) > 0.5 * min(gaps[:-_STALL_STEPS]):
                abs_A = np.abs(A) if abs_A is None else abs_A
                gap_floor = _gap_floor(abs_A, y, x, dual_best)
                if rel_gap <= gap_floor:
                    status = "stalled"
                    break

        # Notes step 4: barrier update, μ = 2, only after a long enough step.
        if step >= _STEP_FOR_T_UPDATE and gap > 0.0:
            t = max(min(n * _MU / gap, _MU * t), t)

        # Notes step 5: Newton system (2AᵀA + diag(d1)) Δx = −g, by PCG or exactly.
        inv_x = 1.0 / x
        d1 = inv_x * inv_x / t
        grad = 2.0 * Atz + lam - inv_x / t
        norm_g = float(np.linalg.norm(grad))
        pcg_rtol = min(_PCG_MAX_RTOL, eta * gap / min(1.0, norm_g))
        Adx = None
        if newton_solver == "cholesky":
            dx, Adx, refine_iter, n_correct = newton_system.solve(d1, -grad, pcg_rtol)
            pcg_iter, pcg_flag = 0, -1
            n_refine_total += max(refine_iter, 0)
            n_float64 += refine_iter < 0
            n_correct_total += n_correct
        else:
            inv_precond = 1.0 / (diag_ata2 + d1)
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

        # Notes step 6: backtracking line search on φ_t (α = 0.01, β = 0.5), on the change
        # φ_t(x + sΔx) − φ_t(x) = 2s zᵀAΔx + s²‖AΔx‖² + λsΣΔx − (1/t)Σ log(1 + sΔx/x) itself:
        # as a difference of two values of φ_t it cancels, and the last Newton steps decrease φ_t
        # by less than its round-off (the search would fail at a point not yet centred enough).
        gdx = float(grad @ dx)
        if Adx is None:
            Adx = A @ dx
        zAdx, AdxAdx, sum_dx = float(z @ Adx), float(Adx @ Adx), float(dx.sum())
        dx_rel = dx * inv_x
        s = 1.0
        accepted = False
        for _ in range(_LS_MAX_ITER):
            new_x = x + s * dx
            if float(new_x.min()) > 0.0:
                dphi = s * (2.0 * zAdx + lam * sum_dx) + s * s * AdxAdx - float(np.log1p(s * dx_rel).sum()) / t
                if dphi <= _LS_ALPHA * s * gdx:
                    accepted = True
                    break
            s *= _LS_BETA
        entry.update(t=t, pcg_iter=pcg_iter, pcg_flag=pcg_flag, step=s if accepted else 0.0)
        if newton_solver == "cholesky":
            entry.update(refine_iter=refine_iter, n_correct=n_correct)
        if not accepted:
            status = "failed"
            break
        n_newton += 1
        step = s
        x = new_x

    if status == "solved":
        message = f"relative duality gap {rel_gap:.3g} < tol {tol:g} after {n_newton} Newton steps"
    else:
        gap_floor = _gap_floor(np.abs(A) if abs_A is None else abs_A, y, x, dual_best)
        if status == "failed" and rel_gap <= gap_floor:
            status = "stalled"
        floor = f"its round-off floor for this problem is about {gap_floor:.2g}"
        if status == "stalled":
            message = (
                f"relative duality gap stalled at {rel_gap:.3g} > tol {tol:g} after {n_newton} Newton "
                f"steps, at its round-off floor (about {gap_floor:.2g} for this problem): x is as "
                "close to optimal as float64 can certify"
            )
        elif status == "failed":
            message = (
                f"line search found no decrease in {_LS_MAX_ITER} steps at relative duality gap "
                f"{rel_gap:.3g} > tol {tol:g} after {n_newton} Newton steps; {floor}"
            )
        else:
            message = (
                f"max_newton={max_newton} Newton steps taken, relative duality gap {rel_gap:.3g} > tol {tol:g}; {floor}"
            )
    return L1LSResult(
        x=x,
        status=status,
        n_newton=n_newton,
        n_pcg=n_pcg_total,
        gap=rel_gap,
        history=history,
        newton_solver=newton_solver,
        n_refine=n_refine_total,
        n_float64=n_float64,
        n_correct=n_correct_total,
        gap_floor=gap_floor,
        message=message,
    )


def _gap_floor(abs_A, y, x, dual):
    """Relative duality gap below which float64 arithmetic cannot certify x (`l1ls_nonneg` Notes).

    Parameters
    ----------
    abs_A : (m, n) float64 ndarray
        |A|, elementwise.
    y : (m,) float64 ndarray
    x : (n,) float64 ndarray
        Current iterate, x > 0.
    dual : float
        Current dual bound.

    Returns
    -------
    float
        eps Σx max_i 2 (|A|ᵀ(|A| x + |y|))_i / |dual| (``inf`` if the dual bound is 0).
    """
    if dual == 0.0:
        return math.inf
    delta = 2.0 * float((abs_A.T @ (abs_A @ x + np.abs(y))).max())
    return float(np.finfo(np.float64).eps) * float(x.sum()) * delta / abs(dual)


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
    if (
        isinstance(lam, bool)
        or not isinstance(lam, numbers.Real)
        or not (float(lam) >= 0)
        or not math.isfinite(float(lam))
    ):
        raise ValueError(f"The 'lam' parameter of kkt_violation must be a float in [0, inf). Got {lam!r} instead.")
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
