"""Exact non-negative least squares through the Gram matrix, checked against its KKT conditions.

Used by the NNL baseline of Mei et al. (TIP 2011, Sec. 6.1.2; Belhumeur & Kriegman): min ‖T a − b‖²,
a ≥ 0, with T tall (d up to 65536 pixels, N up to 3000 directional-source images). Working on
G = TᵀT (N × N) instead of T makes each active-set step cost O(N·|P|) instead of O(d·|P|), and the
result is always checked against the KKT conditions, since ``scipy.optimize.nnls`` has had
regressions (DESIGN §3). The solve itself is the project's one Gram-form active-set solver,
`sparselight.solvers.active_set.ActiveSet`; this module validates the input and checks the result.
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import numpy as np

from .._threads import one_blas_thread
from .active_set import ActiveSet

__all__ = ["NNLSResult", "nnls_gram", "nnls", "nonneg_ridge"]

# Default tolerance of the final KKT check (scaled; see NNLSResult.kkt).
_KKT_TOL = 1e-8

# G counts as symmetric if max|G − Gᵀ| ≤ _SYM_RTOL · max|G| (BLAS-formed TᵀT is symmetric to ~eps).
_SYM_RTOL = 1e-10

# Rows of T converted to float64 per block when forming the Gram matrix in nnls().
_GRAM_BLOCK_ROWS = 4096


@dataclass(frozen=True)
class NNLSResult:
    """Outcome of :func:`nnls_gram` / :func:`nnls`.

    Attributes
    ----------
    x : (N,) float64 ndarray
        The minimiser; entries are ≥ 0, and exactly 0 outside the final passive set.
    n_iter : int
        Number of pivoting steps of the active-set solver (each one solve on the passive set).
    kkt : float
        Scaled KKT violation at ``x``: with w = c − G x (half the negative gradient),
        max(max_{x_j = 0} w_j, max_{x_j > 0} |w_j|) / max(‖c‖∞, ‖G x‖∞).
    """

    x: np.ndarray
    n_iter: int
    kkt: float


def _as_float_array(value, name: str) -> np.ndarray:
    if np.iscomplexobj(value):
        raise ValueError(f"{name} must be real-valued; got dtype {np.asarray(value).dtype}")
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a real numeric array; got {type(value).__name__}") from exc


def _check_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        n_bad = int(arr.size - np.count_nonzero(np.isfinite(arr)))
        raise ValueError(f"{name} must be finite; got {n_bad} NaN or inf entries")


def _scale(c: np.ndarray, gx: np.ndarray) -> float:
    """Magnitude of the terms whose difference is w = c − G x (1 if both vanish)."""
    s = max(float(np.abs(c).max(initial=0.0)), float(np.abs(gx).max(initial=0.0)))
    return s if s > 0.0 else 1.0


def _symmetrize_inplace(G: np.ndarray, tile: int = 512) -> float:
    """Replace G by (G + Gᵀ)/2 tile by tile (cache-friendly); return max|G − Gᵀ| before."""
    n = G.shape[0]
    asym = 0.0
    for i in range(0, n, tile):
        for j in range(i, n, tile):
            upper = G[i : i + tile, j : j + tile]
            lower_t = G[j : j + tile, i : i + tile].T
            asym = max(asym, float(np.abs(upper - lower_t).max()))
            mean = 0.5 * (upper + lower_t)
            G[i : i + tile, j : j + tile] = mean
            G[j : j + tile, i : i + tile] = mean.T
    return asym


def _kkt(G: np.ndarray, c: np.ndarray, x: np.ndarray) -> float:
    gx = G @ x
    w = c - gx
    pos = x > 0
    viol = np.where(pos, np.abs(w), np.maximum(w, 0.0))
    viol = np.maximum(viol, np.maximum(-x, 0.0) * float(np.abs(np.diag(G)).max(initial=0.0)))
    return float(viol.max(initial=0.0)) / _scale(c, gx)


@one_blas_thread()
def nnls_gram(G, c, *, max_iter=None, kkt_tol=_KKT_TOL) -> NNLSResult:
    """Minimise aᵀ G a − 2 cᵀ a subject to a ≥ 0 (NNLS in Gram form), exactly.

    Parameters
    ----------
    G : (N, N) array_like of float
        Symmetric positive semidefinite Gram matrix TᵀT. May be singular (duplicate or nearly
        parallel columns of T).
    c : (N,) array_like of float
        Tᵀb.
    max_iter : int, optional
        Maximum number of pivoting steps. Default ``max(3 N, 100)``.
    kkt_tol : float, default=1e-8
        Tolerance of the final KKT check on the scaled violation (see :class:`NNLSResult`).

    Returns
    -------
    NNLSResult
        ``x`` (N,), ``n_iter`` and the scaled KKT violation ``kkt`` (≤ ``kkt_tol``).

    Raises
    ------
    ValueError
        On malformed G or c (shape, NaN/inf, asymmetry, negative diagonal).
    RuntimeError
        If the result violates the KKT conditions by more than ``kkt_tol`` (the message gives the
        violation and whether ``max_iter`` was reached).

    Notes
    -----
    With G = TᵀT and c = Tᵀb, ‖T a − b‖² = aᵀ G a − 2 cᵀ a + bᵀb, so this is the NNLS problem

    .. math:: \\min_{a \\ge 0} \\|T a - b\\|_2^2 .

    The KKT conditions, with w = c − G a (half the negative gradient), are a ≥ 0, w ≤ 0, and
    w_j = 0 where a_j > 0. They are solved by `ActiveSet` (block principal pivoting on a bordered
    inverse Cholesky factor of G_PP, with Murty's rule as the back-up that terminates; see its
    Notes), the solver every Gram-form non-negative problem of this project uses, and then checked
    here independently on w = c − G a.

    Rank deficiency: an index enters a passive set of size k only if its column's component
    orthogonal to the passive columns keeps a fraction > 10·k·eps of its squared norm (the
    Schur-complement pivot, compared with the round-off floor of a Cholesky factor of order k).
    A column failing that test lies, to working precision, in the span of the passive columns, so
    its w_j is 0 up to round-off and it cannot lower the objective. Exact duplicates never enter
    together: one of them takes the weight, so the coefficients are one of the many minimisers,
    while the fitted values T a, which are unique, are optimal. Working with G squares the
    condition number of T: a column whose part outside the passive span is below
    ~sqrt(10·k·eps) ≈ 1e-6 of its norm cannot be resolved, and its multiplier is then at most
    ~1e-6 ‖t_j‖ ‖T a − b‖. The final KKT check raises if such a leftover exceeds ``kkt_tol``.

    References
    ----------
    .. [1] J. Kim and H. Park, "Fast nonnegative matrix factorization: an active-set-like method
       and comparisons", SIAM J. Sci. Comput. 33(6):3261–3281, 2011 (block principal pivoting).
       https://doi.org/10.1137/110821172
    .. [2] P. N. Belhumeur and D. J. Kriegman, "What is the set of images of an object under all
       possible illumination conditions?", IJCV 28(3):245–260, 1998 (the NNL baseline).

    Examples
    --------
    >>> import numpy as np
    >>> T = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    >>> b = np.array([2.0, 1.0, -1.0])
    >>> res = nnls_gram(T.T @ T, T.T @ b)
    >>> np.round(res.x, 12).tolist(), bool(res.x[1] == 0.0)
    ([1.5, 0.0], True)
    """
    G = _as_float_array(G, "G")
    if G.ndim != 2 or G.shape[0] != G.shape[1] or G.shape[0] < 1:
        raise ValueError(f"G must have shape (N, N) with N >= 1; got {G.shape}")
    _check_finite(G, "G")
    N = G.shape[0]
    c = _as_float_array(c, "c")
    if c.shape != (N,):
        raise ValueError(f"c must have shape (N,), N={N}; got {c.shape}")
    _check_finite(c, "c")
    G = np.array(G, dtype=np.float64, order="C")  # private copy, symmetrised in place
    g_max = float(np.abs(G).max())
    asym = _symmetrize_inplace(G)
    if asym > _SYM_RTOL * g_max:
        raise ValueError(f"G must be symmetric; got max|G - G.T| = {asym:.3g} (max|G| = {g_max:.3g})")
    if float(np.diag(G).min()) < 0.0:
        raise ValueError(f"G must be positive semidefinite; got min(diag(G)) = {np.diag(G).min():.3g}")
    if max_iter is None:
        max_iter = max(3 * N, 100)
    elif isinstance(max_iter, bool) or not isinstance(max_iter, numbers.Integral) or max_iter < 1:
        raise ValueError(
            f"The 'max_iter' parameter of nnls_gram must be an int in [1, inf) or None. Got {max_iter!r} instead."
        )
    if isinstance(kkt_tol, bool) or not isinstance(kkt_tol, numbers.Real) or not kkt_tol > 0:
        raise ValueError(f"The 'kkt_tol' parameter of nnls_gram must be a float in (0, inf). Got {kkt_tol!r} instead.")
    solver = ActiveSet(G, np.ascontiguousarray(c)[:, None])
    solver.solve([1.0], max_iter=max_iter)
    x = solver.x()
    kkt = _kkt(G, c, x)
    if kkt > kkt_tol:
        why = f" after reaching max_iter={max_iter}" if solver.n_iter >= max_iter else ""
        raise RuntimeError(f"nnls_gram: KKT conditions violated{why}: scaled violation {kkt:.3g} > kkt_tol={kkt_tol:g}")
    return NNLSResult(x=x, n_iter=solver.n_iter, kkt=kkt)


def nnls(T, b, *, max_iter=None, kkt_tol=_KKT_TOL) -> NNLSResult:
    """Solve min ‖T a − b‖², a ≥ 0, for tall T, through its Gram matrix.

    Parameters
    ----------
    T : (d, N) array_like of float
        Tall matrix, e.g. the transport matrix of N unit-irradiance directional-source images of
        d pixels (float32 is fine: it is converted to float64 block by block).
    b : (d,) array_like of float
        Right-hand side, e.g. the image.
    max_iter, kkt_tol
        As in :func:`nnls_gram`.

    Returns
    -------
    NNLSResult
        As in :func:`nnls_gram`.

    Notes
    -----
    Forms G = TᵀT and c = Tᵀb in float64 over blocks of 4096 rows (so a float32 T is never
    copied whole), then calls :func:`nnls_gram`. Forming G costs d·N² flops, which dominates
    for d ≫ N.

    Examples
    --------
    >>> import numpy as np
    >>> T = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    >>> np.round(nnls(T, np.array([2.0, 1.0, 1.0])).x, 12).tolist()
    [1.5, 1.0]
    """
    if np.iscomplexobj(T):
        raise ValueError(f"T must be real-valued; got dtype {np.asarray(T).dtype}")
    T = np.asarray(T)
    if T.dtype.kind not in "fiub":
        T = _as_float_array(T, "T")
    if T.ndim != 2 or T.shape[0] < 1 or T.shape[1] < 1:
        raise ValueError(f"T must have shape (d, N) with d, N >= 1; got {T.shape}")
    d, N = T.shape
    b = _as_float_array(b, "b")
    if b.shape != (d,):
        raise ValueError(f"b must have shape (d,), d={d}; got {b.shape}")
    _check_finite(b, "b")
    G = np.zeros((N, N))
    c = np.zeros(N)
    for start in range(0, d, _GRAM_BLOCK_ROWS):
        block = np.asarray(T[start : start + _GRAM_BLOCK_ROWS], dtype=np.float64)
        _check_finite(block, "T")
        G += block.T @ block
        c += block.T @ b[start : start + _GRAM_BLOCK_ROWS]
    return nnls_gram(G, c, max_iter=max_iter, kkt_tol=kkt_tol)


def nonneg_ridge(A, y, lam, *, max_iter=200, kkt_tol=1e-9):
    """argmin_{x ≥ 0} ‖A x − y‖² + λ ‖x‖² (λ > 0) by semi-smooth Newton on the dual.

    Parameters
    ----------
    A : (m, N) float64
    y : (m,) float64
    lam : float > 0
    max_iter : int, default=200
    kkt_tol : float, default=1e-9

    Returns
    -------
    x : (N,) float64, ≥ 0

    Notes
    -----
    With r = y − A x and multiplier u, the dual is the unconstrained, concave, piecewise-quadratic
    maximisation of g(u) = 2uᵀy − ‖u‖² − ‖max(0, Aᵀu)‖²/λ, and x = max(0, Aᵀu)/λ. Its generalised
    Hessian −2(I + A_S A_Sᵀ/λ) (S: where Aᵀu > 0) is m × m, so each step costs one m × m solve —
    for the under-determined A* of Eq. (7) (m < N) this is much cheaper and far more robust than an
    active-set NNLS on the N × N augmented Gram AᵀA + λI, which is nearly singular for small λ.
    Backtracking (Armijo) line search. Stops when the primal KKT conditions hold to ``kkt_tol`` ×
    max|2Aᵀy|; raises `RuntimeError` if they do not within ``max_iter`` steps.
    """
    m = A.shape[0]
    u = np.array(y, dtype=np.float64)

    def dual(u):
        z = np.maximum(A.T @ u, 0.0)
        return 2.0 * u @ y - u @ u - z @ z / lam, z

    val, z = dual(u)
    scale = max(float(np.max(np.abs(2.0 * A.T @ y))), 1e-300)
    for _ in range(max_iter):
        x = z / lam
        grad_p = 2.0 * (A.T @ (A @ x - y)) + 2.0 * lam * x
        kkt = float(np.max(np.abs(np.where(x > 0, grad_p, np.minimum(grad_p, 0.0)))))
        if kkt <= kkt_tol * scale:
            return x
        grad = 2.0 * y - 2.0 * u - 2.0 * (A @ z) / lam
        S = z > 0
        step = np.linalg.solve(2.0 * np.eye(m) + (2.0 / lam) * (A[:, S] @ A[:, S].T), grad)
        t, slope = 1.0, float(grad @ step)
        while True:
            new_val, new_z = dual(u + t * step)
            if new_val >= val + 1e-4 * t * slope or t < 1e-14:
                break
            t *= 0.5
        u, val, z = u + t * step, new_val, new_z
    raise RuntimeError(f"non-negative ridge: KKT violation {kkt:.3g} after {max_iter} Newton steps (λ = {lam:g})")
