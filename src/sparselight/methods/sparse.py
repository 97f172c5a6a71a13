"""The recommended method: exact sparse lighting with cross-validated λ, shared support, refit and off-grid suns.

Beyond the paper's Algorithm 1 (`sparselight.methods.paper`), which it keeps as a baseline:

- **No PCA.** The fit works in the full pixel space; the data enter only through the exact
  Gram products TᵀT, HᵀT and their per-fold pieces (computed once per transport and cached with
  it) and the image's Tᵀb, all in float64.
- **Scale-free λ.** λ is set to the image's noise level by the scaled lasso (Sun & Zhang 2012):
  the universal threshold that keeps noise alone out of the support, with the noise level σ
  estimated jointly from the fit's own residual; or, with ``lambda_rule="cv"``, by K-fold
  cross-validation over held-out *blocks* of pixels on a path of ratios λ/λ_max. Either way
  scaling the image scales the lighting and changes nothing else.
- **One support for all channels.** Sources are selected on the luminance (the mean of the
  albedo-corrected channels); every selected source then gets its own colour.
- **No ℓ1 bias.** The selected sources and the SH part are refit by non-negative least squares.
- **Off the grid.** The strongest lights are moved to continuous directions by a pattern search
  on the residual, re-tracing their shadows (`Transport.source_images`), within a fixed ray budget.
- **What the image cannot tell.** `observability` measures, per direction, how much of a source's
  image the harmonic subspace cannot explain — zero where its shadow is out of view.

Every quadratic problem (the lasso path of each fold, the refits, the refinement's local fits) is
solved exactly by one warm-started active-set solver, `_ActiveSet`, and checked against its KKT
conditions.
"""

import weakref
from numbers import Integral, Real

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular
from scipy.linalg.blas import dtrmm
from scipy.linalg.lapack import dgesv, dpotrf, dtrtri

from ..errors import InputError
from ..lighting import Lighting
from ..sphere import real_sh
from .base import Interval, Method, Options

__all__ = ["SparseMethod", "observability", "plot_observability", "solve_nonneg_lasso_gram"]

_EPS = np.finfo(np.float64).eps

# Active-set solver (`_ActiveSet`). A dual value w_j = f_j − (Q x)_j counts as positive above
# _DUAL_RTOL × (the magnitude of f and Qx): far above round-off of the O(N)-term products
# (~N·eps ≈ 2e-13 at N = 1000) and far below any change that could alter the fit.
_DUAL_RTOL = 1e-10
# Free coefficients must make their dual values vanish; where one of them is above this (scaled),
# the solve is refined once by the residual (iterative refinement), which restores it to round-off.
_ACCURACY_RTOL = 1e-9
# An index enters a passive set of size k only if the Cholesky pivot of Q[P, P] keeps a fraction
# above 10·k·eps of its diagonal (the backward error of a Cholesky factor of order k is ~k·eps):
# a smaller pivot means the column lies in the span of the passive ones to working precision.
_PIVOT_FACTOR = 10.0
# Indices entering by one pivoting step: those with a dual value above _ENTER_FRACTION of the
# largest, at most _BATCH of them (the largest first).
_ENTER_FRACTION = 0.25
_BATCH = 64
# Block principal pivoting (Kim & Park 2011): exchanges of every infeasible index allowed without
# reducing their number before falling back to exchanging one (Murty's rule, which terminates).
_BACKUP = 3
# Fraction of the factor's positions held at zero by the Schur complement before they are removed.
_HELD_FRACTION = 0.25
# Largest scaled KKT violation accepted from a solve (see `_kkt`); a larger one raises.
_KKT_TOL = 1e-7

# λ path: ratios λ/λ_max from 1 (no sources: SH only) down to _LAMBDA_MIN_RATIO, _PER_DECADE per
# decade. At 1e-4 the support of a 1000-direction grid is already about half the grid (400–600
# sources, measured on the builtin scenes): NNLS in all but name, so going lower only costs time.
# The path stops early once the cross-validated error has risen _PATIENCE times since its best
# (three quarters of a decade; plateaus, where no support changed, do not count).
_LAMBDA_MIN_RATIO = 1e-4
_PER_DECADE = 4
_PATIENCE = 3

# Scaled lasso (the default λ rule): the fixed point λ = σ̂ λ₀ is solved for until λ and σ̂ λ₀ agree
# to _SCALED_RTOL (relative; far below any change of the support), in at most _SCALED_MAX_ITER
# solves (secant steps: 3–10 on the builtin scenes).
_SCALED_RTOL = 1e-4
_SCALED_MAX_ITER = 50
# Until the root is bracketed, a step lowers λ by at most a decade: far above the root the secant
# slope is poor (σ̂ falls fast while the first sources enter) and its step can overshoot down to
# the bottom of the range, where the solve selects half the grid and the next must remove it again
# (measured: 30 + 7 ms at k ≈ 500 against the 1–2 ms steps near the root). It changes the
# solves, not the fixed point found.
_SCALED_MAX_STEP = float(np.log(10.0))

# The refinement's pattern search stops when its step is below this fraction of a grid spacing;
# the step shrinks by _SEARCH_SHRINK after each round that does not move to the ring.
_SEARCH_STOP = 1.0 / 32.0
_SEARCH_SHRINK = 0.5

# Module-level cache of image-independent Gram data per transport (the transport caches TᵀT
# itself). Weak keys: the entry disappears with its transport.
_CACHE = weakref.WeakKeyDictionary()


# ----------------------------------------------------------------------------------------------
# Exact non-negative least squares in Gram form, warm-started
# ----------------------------------------------------------------------------------------------
class _Factor:
    """The inverse Cholesky factor of Q[P, P] for a growing, ordered index set P, and what solves need.

    Position i < k holds index ``idx[i]`` of P. With Q[P, P] = UᵀU (U upper triangular) it keeps

    - ``Ui`` = U⁻¹ (k, k), upper triangular, so that a solve is two matrix–vector products;
    - ``rows`` = Q[P, :] (k, N), so that Q z = zᵀ rows for z supported on P;
    - ``W`` = U⁻ᵀ F[P] and ``V`` = Q[P, P]⁻¹ F[P] (k, m) for the linear terms F (N, m) given at
      construction, so that the minimiser on P for any f = F c is V c, O(k);
    - Schur columns ``X[:, c]`` = Q[P, P]⁻¹ e_p (k,) of positions p = ``xpos[c]`` held at zero
      (`schur_solve`);
    - optionally ``blk`` = B[P, P] (k, k) of another symmetric matrix, ``block_fn(rows, cols, Q_rows)``.

    All of them are updated when a block of b indices is appended (bordering, O(k² b) in matrix
    products); `drop` removes positions. Buffers are allocated for P = all N indices at once:
    the pages of a numpy.zeros/empty array cost nothing until written.
    """

    def __init__(self, Q, F, block_fn=None):
        self.Q = Q
        self.N = Q.shape[0]
        self.F = np.ascontiguousarray(F, dtype=np.float64).reshape(self.N, -1)
        self.block_fn = block_fn
        self.pos = np.full(self.N, -1)  # position of each index, −1 outside P
        N, m = self.N, self.F.shape[1]
        self.k = 0
        self.idx = np.empty(N, dtype=np.int64)
        self.Ui = np.zeros((N, N))
        self.rows = np.empty((N, N))
        self.W = np.zeros((N, m))
        self.V = np.zeros((N, m))
        self.X = np.zeros((N, 16))
        self.xpos = np.zeros(0, dtype=np.int64)  # position of each Schur column
        self.blk = np.zeros((N, N)) if self.block_fn is not None else None

    @property
    def indices(self):
        """(k,) the indices of P in position order."""
        return self.idx[: self.k]

    def append(self, B, *, rows=None, blk=None):
        """Append the indices B (in order) unless numerically dependent; return a mask of those accepted.

        ``rows`` (b, N) = Q[B] and ``blk`` (b, k + b), the tracked block's rows of B against the
        positions after the append, may be given when already known.

        With L = U⁻ᵀ Q[P, B] and S = Q[B, B] − LᵀL = U₂₂ᵀU₂₂ (the Schur complement), the new
        inverse factor is [[U⁻¹, −U⁻¹ L U₂₂⁻¹], [0, U₂₂⁻¹]]. An index enters only if its pivot in
        S keeps a fraction above _PIVOT_FACTOR·k·eps of its diagonal Q_jj.
        """
        B = np.asarray(B, dtype=np.int64)
        b, k = len(B), self.k
        if b == 0:
            return np.zeros(0, dtype=bool)
        RB = self.Q[B] if rows is None else rows  # (b, N)
        RBP, QBB = RB[:, self.idx[:k]], RB[:, B]  # Q[B, P] (b, k), Q[B, B] (b, b)
        L = self.tri(RBP.T, transpose=True)  # (k, b)
        S = QBB - L.T @ L
        ok, U22 = _pivots(0.5 * (S + S.T), QBB.diagonal(), k)  # S = U₂₂ᵀU₂₂
        if not ok.all():
            B, RB, L, RBP, QBB = B[ok], RB[ok], L[:, ok], RBP[ok], QBB[np.ix_(ok, ok)]
            blk = None if blk is None else blk[ok][:, np.concatenate([np.ones(k, dtype=bool), ok])]
            b = len(B)
            if b == 0:
                return ok
        Ui22, _ = dtrtri(U22, lower=0)  # U₂₂⁻¹
        Y = self.tri(L @ Ui22, alpha=-1.0)  # (k, b)
        n = k + b
        self.Ui[:k, k:n] = Y
        self.Ui[k:n, k:n] = Ui22
        self.rows[k:n] = RB
        self.idx[k:n] = B
        self.pos[B] = np.arange(k, n)
        # Linear terms: U⁻ᵀ f gains W_B = U₂₂⁻ᵀ(F_B − Lᵀ W); V becomes [V + Y W_B; U₂₂⁻¹ W_B].
        WB = Ui22.T @ (self.F[B] - L.T @ self.W[:k])
        self.V[:k] += Y @ WB
        self.V[k:n] = Ui22 @ WB
        self.W[k:n] = WB
        # Schur columns: the same update with f = e_p, whose new part of U⁻ᵀ e_p is row p of Y.
        nx = len(self.xpos)
        if nx:
            YR = Y[self.xpos].T  # (b, nx)
            self.X[:k, :nx] += Y @ YR
            self.X[k:n, :nx] = Ui22 @ YR
        if self.blk is not None:
            new = self.block_fn(B, self.idx[:n], np.hstack([RBP, QBB])) if blk is None else blk  # (b, n)
            self.blk[k:n, :n] = new
            self.blk[:k, k:n] = new[:, :k].T
        self.k = n
        return ok

    def drop(self, positions):
        """Remove the given positions; return a mask of the remaining old positions that stayed (in order).

        The factor of the positions before the first dropped one, n, is kept as it is; V and the
        Schur columns lose the contribution of the part of U⁻¹ beyond n,
        (Q[P', P']⁻¹ r)[:n] = (U⁻¹ U⁻ᵀ r)[:n] − U⁻¹[:n, n:] (U⁻ᵀ r)[n:], and the kept positions
        after n are appended again from their stored rows: O(n² (k − n)), nothing when the dropped
        positions are the last ones.
        """
        k = self.k
        gone = np.zeros(k, dtype=bool)
        gone[positions] = True
        if not gone.any():
            return np.ones(k, dtype=bool)
        n = int(np.argmax(gone))
        tail = np.flatnonzero(~gone[n:]) + n
        rows = self.rows[tail].copy()
        blk = self.blk[tail][:, np.concatenate([np.arange(n), tail])] if self.blk is not None else None
        B = self.idx[tail].copy()
        Ui_tail = self.Ui[:n, n:k]
        self.V[:n] -= Ui_tail @ self.W[n:k]
        keep = self.xpos < n
        self.X[:k, : int(keep.sum())] = self.X[:k, np.flatnonzero(keep)]
        self.xpos = self.xpos[keep]
        if len(self.xpos):
            self.X[:n, : len(self.xpos)] -= Ui_tail @ self.Ui[self.xpos, n:k].T
        self.pos[self.idx[n:k]] = -1
        self.k = n
        stayed = ~gone
        stayed[tail] = self.append(B, rows=rows, blk=blk)
        return stayed

    def tri(self, B, *, alpha=1.0, transpose=False):
        """alpha · U⁻¹ B, or alpha · U⁻ᵀ B with ``transpose``, for B (k, b): (k, b), by BLAS dtrmm.

        dtrmm reads only the triangle, half of what a general product reads. Ui is C-ordered, so
        its Fortran view Ui.T holds U⁻ᵀ (lower triangular) with leading dimension N; dtrmm uses its
        leading k × k block in place.
        """
        return dtrmm(alpha, self.Ui.T, B, lower=1, trans_a=0 if transpose else 1)

    def solve(self, r):
        """Q[P, P]⁻¹ r for r (k,) or (k, m) on the positions: two products with U⁻¹."""
        Uik = self.Ui[: self.k, : self.k]
        return Uik @ (Uik.T @ r)

    def schur_solve(self, base, R):
        """The minimiser on P with the positions R held at zero, from base = Q[P, P]⁻¹ f[P].

        With X = Q[P, P]⁻¹ E_R (cached columns), the multipliers ν solve (E_Rᵀ X) ν = base_R and
        z = base − X ν. ν_j = f_j − (Q z)_j is the dual value of held position j.

        Returns z (k,) with z_R = 0 and ν (|R|,).
        """
        if len(R) == 0:
            return base.copy(), np.zeros(0)
        cols = self._xcols(R)  # first: it may reallocate X
        XR = self.X[: self.k, cols]
        *_, nu, info = dgesv(XR[R], base[R])  # LAPACK directly: np.linalg.solve's wrapping costs more than the solve
        if info:
            raise np.linalg.LinAlgError("singular Schur complement of the held positions")
        z = base - XR @ nu
        z[R] = 0.0
        return z, nu

    def _xcols(self, R):
        """Columns of X for the positions R, computing the missing ones (one product with U⁻¹)."""
        col = np.full(self.k, -1)
        col[self.xpos] = np.arange(len(self.xpos))
        missing = R[col[R] < 0]
        if len(missing):
            k, nx = self.k, len(self.xpos)
            if nx + len(missing) > self.X.shape[1]:
                X = np.zeros((self.N, max(2 * self.X.shape[1], nx + len(missing))))
                X[:k, :nx] = self.X[:k, :nx]
                self.X = X
            self.X[:k, nx : nx + len(missing)] = self.tri(self.Ui[missing, :k].T)
            col[missing] = nx + np.arange(len(missing))
            self.xpos = np.concatenate([self.xpos, missing])
        return col[R]

    def keep_columns(self, mask):
        """Drop the cached Schur columns of positions p with mask[p] False (they cost O(k b) per append)."""
        keep = mask[self.xpos]
        if not keep.all():
            nx = int(keep.sum())
            self.X[: self.k, :nx] = self.X[: self.k, np.flatnonzero(keep)]
            self.xpos = self.xpos[keep]

    def refresh(self):
        """Recompute V, W and the Schur columns from U⁻¹ (round-off accumulated by the updates)."""
        k = self.k
        Uik = self.Ui[:k, :k]
        self.W[:k] = Uik.T @ self.F[self.idx[:k]]
        self.V[:k] = Uik @ self.W[:k]
        if len(self.xpos):
            self.X[:k, : len(self.xpos)] = Uik @ self.Ui[self.xpos, :k].T

    def Qz(self, z):
        """Q z for z (k,) given on the positions: (N,)."""
        return z @ self.rows[: self.k] if self.k else np.zeros(self.N)


def _pivots(S, qbb, k):
    """Which of a block's indices enter a factor of order k, and the Cholesky factor of S on those.

    Greedy in order on the Schur complement S (b, b): index j enters if its pivot keeps a fraction
    above _PIVOT_FACTOR·(k + 1 + entered)·eps of its diagonal qbb[j]. Returns (mask (b,), upper
    factor U of S[mask, mask] = UᵀU, Fortran-ordered for `dtrtri`).
    """
    b = len(qbb)
    U, info = dpotrf(S, lower=0, clean=1)  # LAPACK directly: np.linalg.cholesky's wrapping costs more at b ≤ 64
    if info == 0 and np.all(qbb > 0) and np.all(U.diagonal() ** 2 > _PIVOT_FACTOR * (k + 1 + np.arange(b)) * _EPS * qbb):
        return np.ones(b, dtype=bool), U
    ok = np.zeros(b, dtype=bool)
    acc, Lc = [], np.zeros((0, 0))
    for j in range(b):
        l = solve_triangular(Lc, S[acc, j], lower=True, check_finite=False) if acc else np.zeros(0)
        d2 = S[j, j] - l @ l
        if qbb[j] > 0 and d2 > _PIVOT_FACTOR * (k + 1 + len(acc)) * _EPS * qbb[j]:
            n = len(acc)
            grown = np.zeros((n + 1, n + 1))
            grown[:n, :n], grown[n, :n], grown[n, n] = Lc, l, np.sqrt(d2)
            Lc = grown
            acc.append(j)
            ok[j] = True
    return ok, np.asfortranarray(Lc.T)


def _kkt(w, x, scale):
    """Scaled KKT violation of min ½xᵀQx − fᵀx, x ≥ 0, from the dual values w = f − Qx.

    max(max_{x_j = 0} w_j, max_{x_j > 0} |w_j|) / scale, scale = max(‖f‖∞, ‖Qx‖∞).
    """
    viol = np.where(x > 0, np.abs(w), np.maximum(w, 0.0))
    return float(viol.max(initial=0.0)) / scale if scale > 0 else 0.0


class _ActiveSet:
    """min ½ xᵀQx − fᵀx subject to x ≥ 0, for f = F c, warm-started from the previous solve.

    Parameters
    ----------
    Q : (N, N) float64, symmetric positive semidefinite (e.g. Tᵀ(I − P)T)
    F : (N, m) float64
        The linear terms: each solve takes a combination F c (a λ path: F = [q, 1], c = [1, −μ]).
    block_fn : callable, optional
        ``block_fn(rows, cols, Q[rows][:, cols])`` -> B[rows][:, cols] of a symmetric matrix whose
        block on the passive set is kept in factor order (``fac.blk``; the cross-validation's
        held-out Gram).

    Notes
    -----
    Block principal pivoting (Júdice & Pires 1994; Kim & Park, SIAM J. Sci. Comput. 33(6), 2011):
    from the current passive set, solve on it; every passive coefficient ≤ 0 leaves and every
    other index with a positive dual value w_j = f_j − (Qx)_j enters (up to _BATCH at a time,
    largest w first), until none is left; when an exchange does not reduce the number of
    infeasible indices _BACKUP times running, only the one of largest index is exchanged
    (Murty's rule), which terminates. The passive set lives in a `_Factor` grown by blocks: an
    index that leaves is *held* at zero by a Schur complement instead of a downdate and re-enters
    for free; held positions are removed (`_Factor.drop`) when they are the last ones (free: the
    usual case of an index that enters with a coefficient ≤ 0, which is then skipped until the
    end of the solve, as in Lawson & Hanson) or exceed _HELD_FRACTION of the factor. A λ path
    (f = q − μ1 for decreasing μ) therefore costs about one bordered factorisation of its last
    support, O(k³). Indices whose pivot is below 10·k·eps of their diagonal (dependent on the
    passive ones to working precision) are skipped too. A solve ends when no index is
    infeasible; its KKT conditions are then checked on the dual values w = f − Qx computed from
    Q's rows, with one step of iterative refinement if the free ones are not at round-off.
    """

    def __init__(self, Q, F, block_fn=None):
        self.fac = _Factor(Q, F, block_fn)
        self.held = np.zeros(0, dtype=bool)  # per position: held at zero
        self.z = np.zeros(0)  # the solution on the positions
        self.n_iter = 0

    def start(self, indices):
        """Put ``indices`` in the passive set before the first solve (a warm start)."""
        self.fac.append(indices)
        self.held = np.zeros(self.fac.k, dtype=bool)

    def x(self):
        """The last solution as an (N,) vector."""
        out = np.zeros(self.fac.N)
        out[self.fac.indices] = self.z
        return out

    @property
    def support(self):
        """(s,) indices with a positive coefficient, in position order."""
        return self.fac.indices[self.z > 0]

    def _drop_held(self, positions=None):
        """Remove held positions (all of them by default) from the factor."""
        stayed = self.fac.drop(np.flatnonzero(self.held) if positions is None else positions)
        self.held = self.held[stayed]

    def solve(self, c, *, max_iter=None):
        """Solve for f = F c from the current state; return the scaled KKT violation (`_kkt`)."""
        fac = self.fac
        c = np.asarray(c, dtype=np.float64)
        f = fac.F @ c
        f_max = float(np.abs(f).max(initial=0.0))
        N = fac.N
        skip = np.zeros(N, dtype=bool)
        best, backup, restarts = np.inf, _BACKUP, 10
        fac.keep_columns(self.held)
        stop = self.n_iter + (10 * N + 100 if max_iter is None else max_iter)
        while True:
            self.n_iter += 1
            k = fac.k
            R = np.flatnonzero(self.held)
            z, nu = fac.schur_solve(fac.V[:k] @ c, R)
            Qz = fac.Qz(z)
            w = f - Qz
            scale = max(f_max, float(np.abs(Qz).max(initial=0.0)))
            tol = _DUAL_RTOL * scale
            free = ~self.held
            neg = np.flatnonzero(free & (z <= 0.0))
            back = R[nu > tol]
            out = np.flatnonzero((fac.pos < 0) & ~skip & (w > tol))
            n_inf = len(neg) + len(back) + len(out)
            if n_inf == 0 and k and np.abs(w[fac.indices[free]]).max(initial=0.0) > _ACCURACY_RTOL * scale:
                # The free duals should vanish: refine once by the residual, refresh what the
                # factor maintains, and look again.
                dz, dnu = fac.schur_solve(fac.solve(np.where(free, w[fac.indices], 0.0)), R)
                z, nu = z + dz, nu + dnu
                Qz = fac.Qz(z)
                w = f - Qz
                fac.refresh()
                neg = np.flatnonzero(free & (z <= 0.0))
                back = R[nu > tol]
                out = np.flatnonzero((fac.pos < 0) & ~skip & (w > tol))
                n_inf = len(neg) + len(back) + len(out)
            if n_inf == 0 or self.n_iter >= stop:
                if n_inf == 0 and restarts and np.any(skip & (w > tol)):
                    # Skipped indices still want to enter: give them another chance, without the
                    # held positions (on which a skipped index may be all that depends).
                    self._drop_held()
                    skip[:] = False
                    restarts -= 1
                    continue
                break
            if n_inf < best:
                best, backup = n_inf, _BACKUP
            elif backup > 0:
                backup -= 1
            else:  # Murty's rule: exchange only the infeasible index of largest number
                j = max(int(v) for v in np.concatenate([fac.indices[neg], fac.indices[back], out]))
                p = fac.pos[j]
                neg, back, out = (np.array([p]) if p >= 0 and free[p] else neg[:0], np.array([p]) if p >= 0 and not free[p] else back[:0],
                                  np.array([j]) if p < 0 else out[:0])
            self.held[neg] = True
            self.held[back] = False
            # Held positions at the end of the factor (typically indices that just entered with a
            # coefficient ≤ 0) are dropped for free; as in Lawson–Hanson they are skipped until
            # the end of this solve, when any of them still wanting to enter is reconsidered.
            n = len(self.held) - int(np.argmin(self.held[::-1])) if not self.held.all() else 0
            if n < fac.k:
                skip[fac.indices[n:]] = True
                self._drop_held(np.arange(n, fac.k))
            if len(out):
                out = out[w[out] >= _ENTER_FRACTION * w[out].max()]
                out = out[np.argsort(-w[out], kind="stable")[:_BATCH]]
                ok = fac.append(out)
                skip[out[~ok]] = True
                self.held = np.concatenate([self.held, np.zeros(int(ok.sum()), dtype=bool)])
            if self.held.sum() > max(16, _HELD_FRACTION * fac.k):
                self._drop_held()
        self.z = np.where(self.held, 0.0, z)
        x = np.zeros(N)
        x[fac.indices] = self.z
        return _kkt(w, x, scale)

    def refit(self, c, *, check=False):
        """NNLS for f = F c restricted to the current support: (z on the positions, KKT violation or None).

        From the unconstrained minimiser on the support, block principal pivoting over leaving and
        re-entering support indices only (held positions stay at zero, nothing is appended, the
        solver's state is unchanged). With ``check``, the KKT violation of the restricted problem
        is computed from Q's rows (one (k, N) product) and refined once if above _ACCURACY_RTOL.
        """
        fac = self.fac
        k = fac.k
        c = np.asarray(c, dtype=np.float64)
        base = fac.V[:k] @ c
        f_P = fac.F[fac.indices] @ c
        fixed = self.held | (self.z <= 0)
        held = fixed.copy()
        best, backup = np.inf, _BACKUP
        for _ in range(10 * k + 100):
            R = np.flatnonzero(held)
            z, nu = fac.schur_solve(base, R)
            # Q z on P is f_P − w_P with w = 0 on the free positions and ν on the held ones.
            scale = max(float(np.abs(f_P).max(initial=0.0)), float(np.abs(f_P[R] - nu).max(initial=0.0)))
            neg = np.flatnonzero(~held & (z <= 0.0))
            back = R[(nu > _DUAL_RTOL * scale) & ~fixed[R]]
            n_inf = len(neg) + len(back)
            if n_inf == 0:
                break
            if n_inf < best:
                best, backup = n_inf, _BACKUP
            elif backup > 0:
                backup -= 1
            else:
                cand = np.concatenate([neg, back])
                p = cand[np.argmax(fac.indices[cand])]
                neg, back = (np.array([p]), neg[:0]) if not held[p] else (neg[:0], np.array([p]))
            held[neg] = True
            held[back] = False
        if not check:
            return z, None
        on = ~fixed
        for refine in (True, False):
            w = f_P - fac.Qz(z)[fac.indices]
            scale = max(float(np.abs(f_P[on]).max(initial=0.0)), float(np.abs((f_P - w)[on]).max(initial=0.0)))
            if not (refine and np.abs(w[on & ~held]).max(initial=0.0) > _ACCURACY_RTOL * scale):
                break
            dz, _ = fac.schur_solve(fac.solve(np.where(~held, w, 0.0)), np.flatnonzero(held))
            z = z + dz
        return z, _kkt(w[on], z[on], scale)


def _nnls(Q, F, x0=None):
    """min_{x ≥ 0} ½ xᵀQx − fᵀx for each column f of F (N, C), warm-started on the support of x0 (N, C).

    Returns (x (N, C), largest scaled KKT violation).
    """
    F = np.asarray(F, dtype=np.float64).reshape(len(Q), -1)
    out, kkt = np.zeros(F.shape), 0.0
    for c in range(F.shape[1]):
        solver = _ActiveSet(Q, F[:, c])
        if x0 is not None:
            solver.start(np.flatnonzero(x0[:, min(c, x0.shape[1] - 1)] > 0))
        kkt = max(kkt, solver.solve([1.0]))
        out[:, c] = solver.x()
    return out, kkt


def solve_nonneg_lasso_gram(Q, q, lam, x0=None):
    """Exact non-negative lasso in Gram form.

    Minimises ½ xᵀ Q x − qᵀ x + λ Σ_k x_k subject to x ≥ 0, i.e. ½‖A x − y‖² + λ‖x‖₁ with
    Q = AᵀA and q = Aᵀy. With x ≥ 0 the ℓ1 term is linear, so this is non-negative least squares
    with the linear term q − λ, solved by the active-set method of `_ActiveSet`.

    Parameters
    ----------
    Q : (N, N) array_like, symmetric positive semidefinite
    q : (N,) array_like
    lam : float ≥ 0
    x0 : (N,) array_like, optional
        Warm start (e.g. the solution at a larger λ): its support starts the passive set.

    Returns
    -------
    x : (N,) float64
    kkt : float
        Scaled KKT violation, max over j of |w_j| (x_j > 0) or max(w_j, 0) (x_j = 0), with
        w = q − λ − Qx, over max(‖q − λ‖∞, ‖Qx‖∞).
    """
    Q = np.asarray(Q, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    if Q.ndim != 2 or Q.shape[0] != Q.shape[1] or q.shape != (Q.shape[0],):
        raise ValueError(f"Q must be (N, N) and q (N,); got {Q.shape} and {q.shape}")
    if not (np.all(np.isfinite(Q)) and np.all(np.isfinite(q))):
        raise ValueError("Q and q must be finite")
    x, kkt = _nnls(0.5 * (Q + Q.T), (q - float(lam))[:, None], None if x0 is None else np.asarray(x0, dtype=np.float64).reshape(-1, 1))
    return x[:, 0], kkt


# ----------------------------------------------------------------------------------------------
# Image-independent Gram data of a transport (cached per transport)
# ----------------------------------------------------------------------------------------------
class _Projected:
    """Harmonic-projected Gram data of a set of pixels, Q = Tᵀ(I − P)T formed once.

    With H = T Y_Ω (harmonic images, DESIGN.md §2 step 4) and G = TᵀT on these pixels:
    A = HᵀT = Y_Ωᵀ G (9, N), M = HᵀH = A Y_Ω (9, 9), Q = G − Aᵀ M⁻¹ A (N, N), all float64.
    """

    def __init__(self, G, Y_omega, A):
        self.Y_omega = Y_omega
        self.A = A
        self.M = A @ Y_omega
        self.Minv_A = np.linalg.solve(self.M, A)
        Q = G - A.T @ self.Minv_A
        self.Q = _readonly(0.5 * (Q + Q.T))

    def sh_fit(self, h, S, s):
        """SH coefficients c = M⁻¹(Hᵀv − A_S s) given h = Hᵀv (9,) or (9, C)."""
        return np.linalg.solve(self.M, h - self.A[:, S] @ s)

    def project(self, u):
        """q = Tᵀ(I − P)v from u = Tᵀv (N,) or (N, C): u − Aᵀ M⁻¹ Y_Ωᵀ u."""
        return u - self.Minv_A.T @ (self.Y_omega.T @ u)


def _fold_layout(transport, n_folds, block_fraction, seed):
    """Fold index (d,) of each geometry pixel: square image tiles, dealt to folds at random.

    Neighbouring pixels are correlated (shadow edges, smooth shading), so held-out pixels come in
    contiguous tiles of side ``block_fraction`` × the image's larger side.
    """
    h, w = transport.image_shape
    side = max(1, int(round(block_fraction * max(h, w))))
    row, col = np.divmod(transport.pixel_index, w)
    tiles_per_row = -(-w // side)
    tile = (row // side) * tiles_per_row + col // side
    used, tile_rank = np.unique(tile, return_inverse=True)
    rng = np.random.default_rng(seed)
    fold_of_tile = np.empty(len(used), dtype=int)
    fold_of_tile[rng.permutation(len(used))] = np.arange(len(used)) % n_folds
    return fold_of_tile[tile_rank]


def _gram_data(transport, n_folds, block_fraction, seed):
    """Cached per (transport, folds): Y_Ω, the full projected Gram data and each fold's.

    Fold f holds out the pixels of its tiles: G = G_train + G_held, with G_held = T_heldᵀT_held
    from the held-out rows alone; its training problem `_Projected(G − G_held, ...)` is formed
    once, and the held-out block needed for its error is G − Q_train − A_trainᵀ M_train⁻¹ A_train.
    """
    entry = _CACHE.setdefault(transport, {})
    key = (n_folds, float(block_fraction), int(seed))
    if key in entry:
        return entry[key]
    base = entry.get("base")
    if base is None:
        Y_omega = real_sh(2, transport.omega) * transport.solid_angle[:, None]  # (N, 9): H = T Y_Ω
        G = transport.gram
        full = _Projected(G, Y_omega, Y_omega.T @ G)
        base = {"Y_omega": Y_omega, "full": full, "diag_Q": np.maximum(np.diag(full.Q), 0.0)}
        entry["base"] = base
    Y_omega, G = base["Y_omega"], transport.gram
    fold = _fold_layout(transport, n_folds, block_fraction, seed) if n_folds >= 2 else None
    folds = []
    for f in range(n_folds if fold is not None else 0):
        rows = np.flatnonzero(fold == f)
        G_ho = np.zeros_like(G)
        for start in range(0, len(rows), 4096):
            blk = transport.T[rows[start : start + 4096]].astype(np.float64)
            G_ho += blk.T @ blk
        A_ho = Y_omega.T @ G_ho
        train = _Projected(G - G_ho, Y_omega, base["full"].A - A_ho)
        del G_ho
        folds.append({"A_ho": A_ho, "M_ho": A_ho @ Y_omega, "train": train, "n_pixels": len(rows)})
    data = {**base, "fold": fold, "folds": folds}
    entry[key] = data
    return data


def _held_out_block(G, train):
    """block_fn(rows, cols, Q_train[rows][:, cols]) -> G_held[rows][:, cols], from G_held = G − Q_train − A_trainᵀ M_train⁻¹ A_train."""
    A_t, Minv_A_t = train.A.T.copy(), train.Minv_A.T.copy()  # (N, 9): gathers of rows are contiguous

    def block(r, c, q_rc):
        return G[r][:, c] - q_rc - A_t[r] @ Minv_A_t[c].T

    return block


# ----------------------------------------------------------------------------------------------
# Observability
# ----------------------------------------------------------------------------------------------
def observability(transport):
    """How well the image observes light from each grid direction: (N,) float64 in [0, 1].

    o_k = ‖(I − P) T_k‖ / max_j ‖(I − P) T_j‖, the norm of source k's image (unit irradiance)
    outside the span of the 9 harmonic images — the part of its effect that smooth lighting
    cannot mimic: its cast and attached shadows in view. o_k = 0 means the image is blind to
    light from ω_k beyond its low-frequency shading (e.g. a shadow that falls outside the view);
    the recovered irradiance there is a guess. Computed exactly from the Gram matrix.
    """
    data = _gram_data(transport, 0, 0.125, 0)
    r = np.sqrt(data["diag_Q"])
    top = float(r.max(initial=0.0))
    return r / top if top > 0 else np.zeros_like(r)


# ----------------------------------------------------------------------------------------------
# The method
# ----------------------------------------------------------------------------------------------


class SparseMethod(Method):
    """Sparse directional sources + 9 SH, exact and scale-free: the recommended method.

    Parameters
    ----------
    lambda_rule : {"noise", "cv"}, default="noise"
        How λ is chosen (Notes, step 2). "noise": the scaled lasso, λ at the noise level σ̂ that
        the fit's own residual shows — a few warm-started solves on all pixels, several times
        faster than "cv". "cv": K-fold cross-validation over held-out pixel blocks along the λ
        path, which assumes nothing about the error but costs a λ path per fold.
    cv_folds : int, default=5
        K of the K-fold cross-validation (``lambda_rule="cv"``; the standard choice: each fold
        holds out a fifth of the image).
    block_fraction : float, default=0.125
        Side of the held-out pixel blocks as a fraction of the image's larger side (16 px at
        128²; ``lambda_rule="cv"``): contiguous blocks, because neighbouring pixels are
        correlated, so that a held-out pixel is not predicted from its twin next door.
    cv_rule : {"min", "1se"}, default="min"
        λ with the least cross-validated error, or the largest λ within one standard error of it
        (``lambda_rule="cv"``).
    refine : bool, default=True
        Move the strongest sources off the grid (ray traces shadows; needs the transport's scene).
    refine_sources : int, default=3
        How many of the strongest lights are refined.
    max_traces : int, default=150
        Cap on the directional source images ray traced by the refinement (about 4 ms each at
        128², 2×2 sub-pixels, on 2 cores).
    merge_radius : float, default=1.5
        Grid sources within this many grid spacings (√(mean Ω_k)) of a refined light are taken as
        fragments of it: the search for its direction starts from their irradiance-weighted
        centroid with them removed, and the joint refit afterwards keeps them only if they still
        help the fit.
    random_state : int, default=0
        Seed of the assignment of pixel blocks to folds (``lambda_rule="cv"``).
    lambda_ratio : float in (0, 1] or None, default=None
        None: λ by ``lambda_rule``. A number fixes λ = ratio · λ_max instead — still scale-free —
        for batch work on images like ones whose ratio is known (``lighting.params["lambda_ratio"]``).

    Attributes
    ----------
    lighting_ : Lighting
    lambda_ : float
        The chosen λ, in the units of the luminance objective below.
    lambda_ratio_ : float
        λ / λ_max (the path's coordinate; 1 means no sources).
    noise_sigma_ : float or None
        σ̂, the noise level the scaled lasso settled on (RMS per pixel of the luminance residual,
        in image units; ``lambda_rule="noise"``), else None.
    cv_path_ : (J, 3) float64
        Rows (λ/λ_max, cross-validated mean squared error per pixel, its standard error); empty
        unless ``lambda_rule="cv"``.
    support_ : (k,) int
        Grid directions selected by the lasso at λ (before refit and refinement).
    observability_ : (N,) float64
        `observability` of each grid direction, in [0, 1].
    kkt_ : float
        Largest scaled KKT violation over the final lasso and refits.
    n_traces_ : int
        Source images ray traced by the refinement.

    Notes
    -----
    Model (Mei et al. 2011 Sec. 4 with the SH part free): b_c ≈ H c_c + T s_c, s_c ≥ 0, for each
    channel c, with the 9 harmonic images H = T Y_Ω and the (d, N) directional source images T.

    1. **Selection** on the luminance y = mean_c b_c, with c eliminated exactly (P = H(HᵀH)⁻¹Hᵀ):

           s = argmin_{s ≥ 0} (1 / 2d) ‖(I − P)(y − T s)‖² + λ Σ_k s_k,

       in Gram form Q = Tᵀ(I − P)T = TᵀT − (HᵀT)ᵀ(HᵀH)⁻¹HᵀT, q = Tᵀ(I − P)y, solved exactly by an
       active-set method (ℓ1 with s ≥ 0 is linear: NNLS with linear term q − dλ) and checked
       against its KKT conditions. λ_max = max_k q_k / d gives s = 0.
    2. **λ**, by one of two rules, both scale-free (b → a b gives λ → a λ, the same support and
       s → a s), held within λ/λ_max ∈ [1e-4, 1]:

       - "noise" (default): the scaled lasso (Sun & Zhang, Biometrika 99(4), 2012). Noise of
         level σ in every pixel alone gives |q_k|/d ≤ σ ‖(I − P)T_k‖ √(2 log N) / d for all k with
         high probability (the universal threshold, Donoho & Johnstone 1994), so
         λ = σ λ₀, λ₀ = √(2 log N · max_k ‖(I − P)T_k‖²) / d, selects no source that noise alone
         would explain. σ is unknown; it is estimated jointly, as the residual RMS of the fit at
         that λ, σ̂ = ‖(I − P)(y − T s)‖ / √d, by iterating λ ← σ̂ λ₀ from s = 0 (each step one
         warm-started solve; the fixed point minimises the jointly convex
         ‖(I − P)(y − T s)‖² / (2dσ) + σ / 2 + λ₀ Σ_k s_k). σ̂ counts every error the model leaves
         (sensor noise, the grid, interreflections), and the theory's independent-noise
         assumption holds only for the first: it is the rule's stated principle, not a guarantee.
       - "cv": K-fold cross-validation over pixel blocks on λ = λ_max · 10^(−j/4), j = 0 … 16:
         each fold fits steps 1 and 3 on the other folds' pixels and scores the squared error of
         the *refit* prediction on its own.
    3. **Refit** without the ℓ1 bias, per channel, on the shared support S:
       min_{c, s_S ≥ 0} ‖b_c − H c − T_S s_S‖² (NNLS in Gram form, KKT-checked).
    4. **Off-grid refinement** (``refine=True``), for the ``refine_sources`` strongest lights in
       turn: the grid sources within ``merge_radius`` spacings of the light are taken out and
       its direction is searched from their irradiance-weighted centroid by a compass/quadratic
       pattern search (`_pattern_search`) that minimises the residual of the image with the other
       sources fixed and this source's irradiance (≥ 0, per channel) and the SH part refit in
       closed form; its shadow image is re-traced at every trial direction. Then step 3 runs on
       the sources within twice the merge radius (grid and traced; fragments in the light's own
       cell dropped, the others kept only if the NNLS gives them light), with the rest fixed,
       and the move is kept only if it lowers the residual of the whole image — so a light that
       really sits on the grid stays there. After the last move kept, one global NNLS refit of
       all sources (warm-started) lets the far ones adapt to the new shadows.

    Cost: the image-independent Gram data (Q on all pixels, and for "cv" on each fold's training
    pixels: 1 or K + 1 matrices N × N in float64, 8 MB each at N = 1000) is computed once per
    transport and cached with it (`basis_s`). A fit (`solve_s`) is then one pass over T for Tᵀb
    and, for "noise", the scaled lasso's warm-started solves on all pixels (`_ActiveSet`;
    together about one bordered factorisation of the final support, O(k³)); for "cv", the K
    folds' warm-started λ paths and one solve on all pixels warm-started on the folds' supports
    at the chosen λ; with ``lambda_ratio`` fixed, only the last. The refinement (`refine_s`) ray
    traces at most ``max_traces`` shadow images.

    The rendered image is H c + Σ_k s_k T_k: sources of irradiance s_k at ω_k plus SH radiance c
    (`Lighting`), which transfers to other scenes as is.
    """

    name = "sparse"
    _parameter_constraints = {
        "lambda_rule": [Options("noise", "cv")],
        "cv_folds": [Interval(Integral, 2, None)],
        "block_fraction": [Interval(Real, 0, 1, closed="right")],
        "cv_rule": [Options("min", "1se")],
        "refine": [Options(True, False)],
        "refine_sources": [Interval(Integral, 0, None)],
        "max_traces": [Interval(Integral, 0, None)],
        "merge_radius": [Interval(Real, 0, None)],
        "random_state": [Interval(Integral, 0, None)],
        "lambda_ratio": [Interval(Real, 0, 1, closed="right"), Options(None)],
    }

    def __init__(self, lambda_rule="noise", *, cv_folds=5, block_fraction=0.125, cv_rule="min", refine=True,
                 refine_sources=3, max_traces=150, merge_radius=1.5, random_state=0, lambda_ratio=None):
        self.lambda_rule = lambda_rule
        self.cv_folds = cv_folds
        self.block_fraction = block_fraction
        self.cv_rule = cv_rule
        self.refine = refine
        self.refine_sources = refine_sources
        self.max_traces = max_traces
        self.merge_radius = merge_radius
        self.random_state = random_state
        self.lambda_ratio = lambda_ratio


    # -- the fit -----------------------------------------------------------------------------
    def _fit(self, transport, b):
        d, C = b.shape
        N = transport.n_directions
        K = self.cv_folds if self.lambda_ratio is None and self.lambda_rule == "cv" else 0
        with self._timed("basis_s"):
            data = _gram_data(transport, K, self.block_fraction, self.random_state)
        Y_omega, full, fold = data["Y_omega"], data["full"], data["fold"]
        with self._timed("solve_s"):
            y = b.mean(axis=1)  # luminance of the albedo-corrected channels
            # One pass over T: Tᵀb per channel and Tᵀ(y on fold f) per fold.
            V = np.concatenate([b] + ([y[:, None] * (fold[:, None] == np.arange(K))] if K else []), axis=1)
            U = transport.adjoint(V)
            Utb, u_ho = U[:, :C], U[:, C:]
            u_y = Utb.mean(axis=1)
            q_y = full.project(u_y)
            lam_max = max(float(q_y.max()), 0.0) / d
            # Path: ratio 1 stands for "no sources" (the SH fit alone), then 10^(−j/4), j = 1 … 16.
            ratios = 10.0 ** (-np.arange(0, _PER_DECADE * int(round(-np.log10(_LAMBDA_MIN_RATIO))) + 1) / _PER_DECADE)
            path, self.noise_sigma_ = [], None
            # The selection on all pixels, then the per-channel refit on its support: the linear
            # terms F = [q_y, 1, q_1 … q_C], so that f = q_y − dλ for c = at(λ/λ_max).
            solver = _ActiveSet(full.Q, np.column_stack([q_y, np.ones(N), full.project(Utb)]))

            def at(r):
                return np.concatenate([[1.0, -d * lam_max * r], np.zeros(C)])

            kkt = 0.0
            if self.lambda_ratio is not None:
                ratio = float(self.lambda_ratio)
                if ratio < 1 and lam_max > 0:
                    kkt = solver.solve(at(ratio))
            elif self.lambda_rule == "cv":
                path, supports = self._cross_validate(transport, data, y, u_y, u_ho, lam_max, ratios)
                j = self._choose(path)
                ratio = float(ratios[j])
                if j > 0 and lam_max > 0:  # warm-started on the folds' supports at λ
                    solver.start(supports[j])
                    kkt = solver.solve(at(ratio))
            else:
                ratio, self.noise_sigma_, kkt = self._scaled_lasso(solver, at, data, y, u_y, q_y, lam_max)
            self.cv_path_ = _readonly(np.column_stack([ratios[: len(path)], np.asarray(path).reshape(-1, 2)]))
            on = solver.z > 0
            order = np.argsort(solver.fac.indices[on])
            S = solver.fac.indices[on][order]
            s = np.zeros((len(S), C))
            for c in range(C):
                z, kkt_c = solver.refit(np.eye(2 + C)[2 + c], check=True)
                s[:, c] = np.maximum(z[on][order], 0.0)
                kkt = max(kkt, kkt_c)
            self.support_ = S
            sh = full.sh_fit(Y_omega.T @ Utb, S, s).T  # (C, 9)
            obs = np.sqrt(data["diag_Q"])
            obs = obs / obs.max() if obs.max() > 0 else obs
        self.lambda_ = lam_max * ratio
        self.lambda_ratio_ = ratio
        self.observability_ = _readonly(obs)
        directions = transport.omega[S]
        source_obs = obs[S]
        refined = []
        self.n_traces_ = 0
        if self.refine and len(S) and self.refine_sources and self.max_traces:
            with self._timed("refine_s"):
                directions, s, sh, source_obs, refined, kkt_r = self._refine(transport, data, b, Utb, S, s)
            kkt = max(kkt, kkt_r)
        keep = np.any(s > 0, axis=1)
        directions, s, source_obs = directions[keep], s[keep], source_obs[keep]
        order = np.argsort(-s.mean(axis=1), kind="stable")
        directions, s, source_obs = directions[order], s[order], source_obs[order]
        self.kkt_ = kkt
        if kkt > _KKT_TOL:
            raise RuntimeError(f"SparseMethod: KKT conditions violated (scaled violation {kkt:.3g} > {_KKT_TOL:g})")
        params = {
            "lambda": float(self.lambda_),
            "lambda_ratio": float(self.lambda_ratio_),
            "lambda_max": float(lam_max),
            "lambda_rule": ("fixed ratio to lambda_max (lambda_ratio parameter)" if self.lambda_ratio is not None
                            else f"{K}-fold block cross-validation of the refit model, rule {self.cv_rule!r}" if K
                            else "scaled lasso: lambda = sigma * sqrt(2 log N max_k ||(I-P)T_k||^2) / d, sigma the residual RMS"),
            "noise_sigma": self.noise_sigma_,
            "cv_path": [[float(v) for v in row] for row in self.cv_path_],
            "n_support": int(len(S)),
            "n_sources": int(len(s)),
            "kkt_violation": float(kkt),
            "refined": refined,
            "n_traces": int(self.n_traces_),
            "source_observability": [float(v) for v in source_obs],
            "observability": _summarise_observability(obs, transport.solid_angle),
        }
        return Lighting(sh, directions, s, params=params)

    def _cross_validate(self, transport, data, y, u_y, u_ho, lam_max, ratios):
        """Cross-validated error along the λ path.

        Each fold runs its own warm-started lasso path on its training pixels (`_ActiveSet` on the
        fold's cached Q_train) and, at every λ, refits the luminance without the ℓ1 bias on the
        support and scores it on the held-out pixels in Gram form:

            ‖y_ho − H_ho c − T_ho z‖² = yᵀy − 2(cᵀh + zᵀu) + cᵀM_ho c + 2cᵀA_ho z + zᵀG_ho z

        (h = H_hoᵀy_ho, u = T_hoᵀy_ho, G_ho on the support kept by the solver, O(k²)).

        Returns
        -------
        path : list of (mean squared held-out error per pixel, its standard error) per λ
        supports : list of (s,) int, the union of the folds' supports per λ (the final fit's warm start)
        """
        Y_omega, fold, G = data["Y_omega"], data["fold"], transport.gram
        d, N = len(y), transport.n_directions
        states = []
        for f, fd in enumerate(data["folds"]):
            if not fd["n_pixels"]:
                continue
            tr = fd["train"]
            u_tr = u_y - u_ho[:, f]
            y_ho = y[fold == f]
            states.append({
                "fd": fd, "solver": _ActiveSet(tr.Q, np.column_stack([tr.project(u_tr), np.ones(N)]), _held_out_block(G, tr)),
                "h_tr": Y_omega.T @ u_tr, "u_ho": u_ho[:, f], "h_ho": Y_omega.T @ u_ho[:, f], "yy": float(y_ho @ y_ho),
                "d_tr": d - fd["n_pixels"],
            })
        if len(states) < 2:
            raise InputError(f"cross-validation needs pixels in at least 2 of the {len(data['folds'])} folds; the image is too small for block_fraction={self.block_fraction}")
        path, supports, best, since_best = [], [], np.inf, 0
        for j, ratio in enumerate(ratios):
            errs, union = [], []
            for st in states:
                fd, solver, tr = st["fd"], st["solver"], st["fd"]["train"]
                if j > 0 and lam_max > 0:
                    solver.solve([1.0, -st["d_tr"] * lam_max * ratio])
                    union.append(solver.support)
                    z, _ = solver.refit([1.0, 0.0])
                else:
                    z = np.zeros(solver.fac.k)
                idx, k = solver.fac.indices, solver.fac.k
                c = np.linalg.solve(tr.M, st["h_tr"] - tr.A[:, idx] @ z)
                err = (st["yy"] - 2.0 * (c @ st["h_ho"] + z @ st["u_ho"][idx]) + c @ fd["M_ho"] @ c
                       + 2.0 * c @ (fd["A_ho"][:, idx] @ z) + z @ (solver.fac.blk[:k, :k] @ z))
                errs.append(max(err, 0.0) / fd["n_pixels"])
            errs = np.array(errs)
            path.append((float(np.mean(errs)), float(np.std(errs, ddof=1) / np.sqrt(len(errs)))))
            supports.append(np.unique(np.concatenate(union)) if union else np.zeros(0, dtype=np.int64))
            if path[-1][0] < best:
                best, since_best = path[-1][0], 0
            elif path[-1][0] > best:  # a plateau (same supports) is not evidence of overfitting
                since_best += 1
                if since_best >= _PATIENCE:
                    break
        return path, supports

    def _scaled_lasso(self, solver, at, data, y, u_y, q_y, lam_max):
        """λ at the noise level by the scaled lasso (class Notes, step 2): the fixed point λ = σ̂(λ) λ₀.

        ``solver`` (the selection on all pixels) is left holding the solution at the returned λ;
        ``at(r)`` is its combination for λ = r·λ_max. With s = 0 the residual is (I − P)y, whose
        squared norm is yᵀy − hᵀM⁻¹h (h = Hᵀy = Y_Ωᵀ Tᵀy, M = HᵀH); for s on the passive set it is
        that − 2 q_yᵀs + sᵀQs. In x = log(λ/λ_max) the fixed point is the root of
        g(x) = x − log(σ̂(x) λ₀ / λ_max), increasing in x (σ̂ grows with λ, more slowly); it is found
        by secant steps (plain iteration λ ← σ̂ λ₀ is the secant step with slope 1, and needs
        ~30 solves where the residual is nearly all ℓ1 bias), bisecting once the root is
        bracketed, to |g| ≤ _SCALED_RTOL. λ/λ_max is held in [_LAMBDA_MIN_RATIO, 1], the range of
        the "cv" path; each solve is warm-started on the last.

        Returns (λ / λ_max, σ̂, KKT violation of the last solve).
        """
        d, N = len(y), len(q_y)
        full = data["full"]
        h = data["Y_omega"].T @ u_y
        r2_sh = max(float(y @ y - h @ np.linalg.solve(full.M, h)), 0.0)
        lam0 = np.sqrt(2.0 * np.log(N) * float(data["diag_Q"].max(initial=0.0))) / d
        sigma0 = np.sqrt(r2_sh / d)
        if lam_max <= 0 or sigma0 * lam0 >= lam_max:  # noise alone would explain every source
            return 1.0, float(sigma0), 0.0
        lo_x, kkt = np.log(_LAMBDA_MIN_RATIO), 0.0

        def g(x):
            nonlocal kkt
            kkt = solver.solve(at(np.exp(x)))
            idx, z = solver.fac.indices, solver.z
            r2 = r2_sh - 2.0 * float(q_y[idx] @ z) + float(z @ solver.fac.Qz(z)[idx])
            sigma = np.sqrt(max(r2, 0.0) / d)
            return x - np.log(max(sigma * lam0, 1e-300) / lam_max), sigma

        # From x = 0 (s = 0, g > 0) two plain steps, which stay above the root (σ̂ falls with λ);
        # the secant needs points where sources are in (σ̂ is constant for λ ≥ λ_max, a kink at 0).
        x = max(np.log(max(sigma0 * lam0, 1e-300) / lam_max), lo_x)
        below, above, prev = None, 0.0, None  # the bracket: g(below) < 0 < g(above)
        for _ in range(_SCALED_MAX_ITER):
            gx, sigma = g(x)
            ratio = float(np.exp(x))  # the solver holds the solution at this λ
            if abs(gx) <= _SCALED_RTOL or (x == lo_x and gx > 0):
                break
            if gx < 0:
                below = x
            else:
                above = x
            slope = (gx - prev[1]) / (x - prev[0]) if prev is not None and x != prev[0] else 0.0
            step = gx / slope if 0 < slope < np.inf else gx  # else the plain iteration
            if below is None:
                step = min(step, _SCALED_MAX_STEP)
            prev, x = (x, gx), min(max(x - step, lo_x), 0.0)
            if below is not None and not below < x < above:
                x = 0.5 * (below + above)
        return ratio, float(sigma), kkt

    def _choose(self, path):
        err = np.array([p[0] for p in path])
        j = int(np.argmin(err))
        if self.cv_rule == "1se":
            j = int(np.flatnonzero(err <= err[j] + path[j][1])[0])
        return j

    # -- off-grid refinement -------------------------------------------------------------------
    def _refine(self, transport, data, b, Utb, S, s):
        """Move the strongest lights off the grid; return the new sources, SH and bookkeeping."""
        H = transport.harmonic_images(2)  # (d, 9) pixel form, for the search objective
        M_pix = cho_factor(H.T @ H, lower=True)
        spacing = float(np.sqrt(np.mean(transport.solid_angle)))  # rad, grid spacing
        cols = _Columns(transport, data, b, Utb, S)
        E = s.copy()
        budget = int(self.max_traces)
        done = np.zeros(len(cols), dtype=bool)
        refined, kkt = [], 0.0
        for _ in range(int(self.refine_sources)):
            lum = np.where(done, -np.inf, E.mean(axis=1))
            i = int(np.argmax(lum))
            if not lum[i] > 0 or budget < 8:
                break
            lum = E.mean(axis=1)
            cos = np.clip(cols.directions @ cols.directions[i], -1.0, 1.0)
            members = np.flatnonzero((np.arccos(cos) <= self.merge_radius * spacing) & (lum > 0) & ~done)
            start = _normalise(lum[members] @ cols.directions[members])
            # The image left to the refined light (+ SH): b minus every other source.
            r = b - cols.render_all(E) + cols.render(members, E[members])
            Mi_Hr = cho_solve(M_pix, H.T @ r)

            def objective(omegas, r=r, Mi_Hr=Mi_Hr):
                t = transport.source_images(omegas).astype(np.float64)  # (d, n)
                Ht = H.T @ t
                tt = np.einsum("pn,pn->n", t, t) - np.einsum("jn,jn->n", Ht, cho_solve(M_pix, Ht))
                tr = t.T @ r - Ht.T @ Mi_Hr  # (n, C): ⟨(I − P)t, (I − P)r⟩
                gain = np.sum(np.maximum(tr, 0.0) ** 2, axis=1) / np.where(tt > 0, tt, np.inf)
                return -gain, t

            omega, image, n_traces = _pattern_search(start, objective, 0.5 * spacing, _SEARCH_STOP * spacing, budget)
            budget -= n_traces
            self.n_traces_ += n_traces
            k_new = cols.add(omega, image)
            done = np.append(done, True)
            done[members] = True
            E_before = np.vstack([E, np.zeros((1, E.shape[1]))])
            # Fragments in the refined light's own grid cell (within half a spacing) are that light.
            E_try = E_before.copy()
            same = members[np.arccos(np.clip(cols.directions[members] @ omega, -1.0, 1.0)) < 0.5 * spacing]
            E_try[same] = 0.0
            # Refit the sources near the light (within twice the merge radius, the new one
            # included, warm-started) with all others fixed, in exact Gram form.
            idx = np.flatnonzero((E_before.mean(axis=1) > 0) | (np.arange(len(cols)) == k_new))
            Q, q = cols.problem(idx)
            near = np.arccos(np.clip(cols.directions[idx] @ omega, -1.0, 1.0)) <= 2.0 * self.merge_radius * spacing
            near &= ~np.isin(idx, same)
            far = ~near & ~np.isin(idx, same)
            E_loc, kkt_i = _nnls(Q[np.ix_(near, near)], q[near] - Q[np.ix_(near, far)] @ E_try[idx[far]], x0=E_try[idx[near]])
            kkt = max(kkt, kkt_i)
            E_after = E_try.copy()
            E_after[idx[near]] = E_loc
            obj_before = _objective(Q, q, E_before[idx])
            obj = _objective(Q, q, E_after[idx])
            # Keep the move only if the whole image is fitted better than on the grid.
            accepted = obj < obj_before
            E = E_after if accepted else E_before
            refined.append({
                "accepted": bool(accepted),
                "residual_reduction": float((obj_before - obj) / max(abs(obj_before), 1e-300)),
                "from_direction": [float(v) for v in cols.directions[i]],
                "start_direction": [float(v) for v in start],
                "direction": [float(v) for v in omega],
                "moved_deg": float(np.degrees(np.arccos(np.clip(omega @ cols.directions[i], -1, 1)))),
                "merged_grid_sources": int(len(members)),
                "fragments_kept": int(np.sum(E[members].mean(axis=1) > 0)) if accepted else int(len(members)),
                "traces": int(n_traces),
            })
        active = np.flatnonzero(E.mean(axis=1) > 0)
        if any(r["accepted"] for r in refined):
            # The moves were kept on local refits; one global refit (warm-started) lets every
            # other source adapt to the new shadows. NNLS: it can only lower the residual.
            Q, q = cols.problem(active)
            E_act, kkt_g = _nnls(Q, q, x0=E[active])
            kkt = max(kkt, kkt_g)
            E[:] = 0.0
            E[active] = E_act
            active = np.flatnonzero(E.mean(axis=1) > 0)
        BtB, HtB, _ = cols.gram(active)
        sh = np.linalg.solve(cols.full.M, cols.Y_omega.T @ Utb - HtB @ E[active]).T
        # ‖(I − P) B_k‖² per source, over the largest on the grid (`observability`).
        res2 = np.maximum(np.diag(BtB) - np.einsum("jk,jk->k", HtB, np.linalg.solve(cols.full.M, HtB)), 0.0)
        obs = np.sqrt(res2) / max(float(np.sqrt(data["diag_Q"]).max()), 1e-300)
        return cols.directions[active], E[active], sh, obs, refined, kkt


class _Columns:
    """Source images (grid columns of T and ray-traced off-grid ones) with their exact Gram products."""

    def __init__(self, transport, data, b, Utb, S):
        self.transport = transport
        self.full = data["full"]
        self.Y_omega = data["Y_omega"]
        self.b = b
        self.Utb = Utb  # Tᵀb (N, C)
        self.directions = transport.omega[S].copy()
        self.grid = np.asarray(S, dtype=np.int64)  # grid index of each column, or −1 for a traced one
        self.traced = {}  # column -> (image (d,), Tᵀ image (N,))

    def __len__(self):
        return len(self.grid)

    def add(self, omega, image):
        k = len(self.grid)
        self.grid = np.append(self.grid, -1)
        self.directions = np.vstack([self.directions, omega])
        self.traced[k] = (image, self.transport.adjoint(image))
        return k

    def render_all(self, E):
        """Σ_k B_k E_k over all columns (E (len, C)), with one product over the grid: (d, C) float64."""
        on = self.grid >= 0
        W = np.zeros((self.transport.n_directions, E.shape[1]), dtype=np.float32)
        np.add.at(W, self.grid[on], E[on].astype(np.float32))
        out = (self.transport.T @ W).astype(np.float64)
        for k in np.flatnonzero(~on):
            out += np.outer(self.traced[k][0], E[k])
        return out

    def render(self, idx, E):
        """Σ_k B_k E_k over the columns idx: (d, C) float64."""
        idx = np.asarray(idx, dtype=int)
        grid = self.grid[idx]
        on = grid >= 0
        out = (self.transport.T[:, grid[on]] @ E[on].astype(np.float32)).astype(np.float64)
        for k, e in zip(idx[~on], E[~on]):
            out += np.outer(self.traced[k][0], e)
        return out

    def gram(self, idx):
        """BᵀB (k, k), HᵀB (9, k) and Bᵀb (k, C) for the columns idx, exact (grid parts from TᵀT)."""
        idx = np.asarray(idx, dtype=int)
        g = self.grid[idx]
        on = g >= 0
        TtB = np.empty((self.transport.n_directions, len(idx)))  # Tᵀ B
        TtB[:, on] = self.transport.gram[g[on]].T  # TᵀT is symmetric: rows are columns
        off = np.flatnonzero(~on)
        for n in off:
            TtB[:, n] = self.traced[idx[n]][1]
        BtB = np.empty((len(idx), len(idx)))
        BtB[on] = TtB[g[on]]
        for n in off:
            img = self.traced[idx[n]][0]
            BtB[n, on] = self.traced[idx[n]][1][g[on]]
            BtB[n, off] = [img @ self.traced[idx[m]][0] for m in off]
        BtB = 0.5 * (BtB + BtB.T)
        Btb = np.empty((len(idx), self.b.shape[1]))
        Btb[on] = self.Utb[g[on]]
        for n in off:
            Btb[n] = self.traced[idx[n]][0] @ self.b
        return BtB, self.Y_omega.T @ TtB, Btb

    def problem(self, idx):
        """Q = Bᵀ(I − P)B (k, k) and q = Bᵀ(I − P)b (k, C) for the columns idx (exact Gram form)."""
        BtB, HtB, Btb = self.gram(idx)
        Mi_HtB = np.linalg.solve(self.full.M, HtB)
        return BtB - HtB.T @ Mi_HtB, Btb - Mi_HtB.T @ (self.Y_omega.T @ self.Utb)


def _objective(Q, q, E):
    """Σ_c ½ e_cᵀ Q e_c − q_cᵀ e_c = ½ Σ_c ‖(I − P)(b_c − B e_c)‖² − const."""
    return float(0.5 * np.einsum("kc,kc->", E, Q @ E) - np.einsum("kc,kc->", q, E))


def _pattern_search(start, objective, h0, h_min, budget):
    """Minimise objective(ω) over unit directions near ``start`` by a compass search with quadratic steps.

    Directions are ω(u, v) = normalise(ω₀ + u e₁ + v e₂) in a tangent frame at ω₀ (u, v ≈ radians).
    Each round evaluates a hexagon of radius h around the centre in one batch, fits a quadratic
    to the 7 values and tries its minimum when it lies within 1.5 h; the best point becomes the
    centre. h halves unless the best point is on the ring (the minimum may lie further out).
    Stops when h < h_min or the trace budget cannot pay for another round. The start is traced in
    one batch with the first hexagon: traced alone, one direction keeps one of the tracer's two
    threads idle (measured, teacup 128², 4 spp: 26 ms for the 7 together, 28–38 ms as 1 + 6).

    Returns (ω, its image (d,), traces used).
    """
    start = _normalise(start)
    e1 = _normalise(np.cross(start, [0.0, 0.0, 1.0]) if abs(start[2]) < 0.999 else np.cross(start, [1.0, 0.0, 0.0]))
    e2 = np.cross(start, e1)

    def dirs(p):
        w = start[None, :] + p[:, :1] * e1 + p[:, 1:] * e2
        return w / np.linalg.norm(w, axis=1, keepdims=True)

    hexagon = np.column_stack([np.cos(np.arange(6) * np.pi / 3), np.sin(np.arange(6) * np.pi / 3)])
    centre, h = np.zeros(2), float(h0)
    first_ring = h >= h_min and 1 + 7 <= budget  # the loop below runs at least once
    f, imgs = objective(dirs(np.vstack([centre, h * hexagon] if first_ring else [centre])))
    f_c, img_c, used = float(f[0]), imgs[:, 0], 1
    ring = (f[1:], imgs[:, 1:]) if first_ring else None
    while h >= h_min and used + 7 <= budget:
        pts = centre + h * hexagon
        f, imgs = objective(dirs(pts)) if ring is None else ring
        ring = None
        used += 6
        cand_p, cand_f, cand_img = list(pts), list(f), list(imgs.T)
        q = _quadratic_min(np.vstack([centre, pts]) - centre, np.concatenate([[f_c], f]))
        if q is not None and np.linalg.norm(q) <= 1.5 * h:
            fq, iq = objective(dirs((centre + q)[None]))
            used += 1
            cand_p.append(centre + q)
            cand_f.append(float(fq[0]))
            cand_img.append(iq[:, 0])
        n = int(np.argmin(cand_f))
        improved = cand_f[n] < f_c
        if improved:
            centre, f_c, img_c = cand_p[n], float(cand_f[n]), cand_img[n]
        if not (improved and n < 6):  # stay at this radius only after a move to the ring
            h *= _SEARCH_SHRINK
    return dirs(centre[None])[0], img_c.astype(np.float64), used


def _quadratic_min(p, f):
    """Stationary point of the least-squares quadratic through (p_i, f_i), if it is a minimum; else None."""
    u, v = p[:, 0], p[:, 1]
    X = np.column_stack([np.ones_like(u), u, v, 0.5 * u * u, u * v, 0.5 * v * v])
    coef, *_ = np.linalg.lstsq(X, f, rcond=None)
    g = coef[1:3]
    A = np.array([[coef[3], coef[4]], [coef[4], coef[5]]])
    if not np.all(np.isfinite(A)) or np.linalg.eigvalsh(A).min() <= 0:
        return None
    return -np.linalg.solve(A, g)


def _normalise(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _readonly(a):
    a = np.array(a)
    a.setflags(write=False)
    return a


def _summarise_observability(obs, solid_angle):
    """JSON summary of the (N,) observability: quantiles and the poorly observed solid angle."""
    frac = lambda t: float(np.sum(solid_angle[obs < t]) / np.sum(solid_angle))  # noqa: E731
    return {
        "definition": "||(I-P) T_k|| / max_j ||(I-P) T_j||, P = projection onto the 9 harmonic images",
        "quantiles": {f"q{int(p)}": float(np.percentile(obs, p)) for p in (5, 25, 50, 75, 95)},
        "fraction_below_0.05": frac(0.05),
        "fraction_below_0.2": frac(0.2),
    }


# ----------------------------------------------------------------------------------------------
# Figure
# ----------------------------------------------------------------------------------------------
def _equal_area_xy(omega):
    """Lambert azimuthal equal-area projection of the upper hemisphere onto the unit disc.

    r = √(1 − cos θ) (zenith at the centre, horizon at r = 1; area ∝ r², so equal solid angles
    cover equal areas), azimuth φ counter-clockwise from +x (east, right) toward +y (up).
    """
    omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
    r = np.sqrt(np.clip(1.0 - omega[:, 2], 0.0, 1.0))
    phi = np.arctan2(omega[:, 1], omega[:, 0])
    return r * np.cos(phi), r * np.sin(phi)


def plot_observability(transport, method_or_lighting=None, ax=None, *, projection="equal-area", cmap="magma"):
    """Draw the observability of every light direction as a map over the hemisphere, sources on top.

    Parameters
    ----------
    transport : Transport
        The scene's transport (its grid directions are the map's samples).
    method_or_lighting : SparseMethod (fitted), Lighting or None
        A fitted `SparseMethod` gives its ``observability_`` and recovered ``lighting_``; a
        `Lighting` gives the sources to overlay (observability is computed from the transport);
        None draws the map alone.
    ax : matplotlib Axes, optional
        Where to draw; a new figure is made if omitted.
    projection : {"equal-area", "latlong"}, default="equal-area"
        "equal-area": Lambert azimuthal equal-area disc, zenith at the centre, horizon on the
        rim, azimuth 0 (+x) to the right and 90° (+y) up. "latlong": azimuth (0…360°) against
        elevation (0…90°).
    cmap : str, default="magma"

    Returns
    -------
    ax : matplotlib Axes

    Notes
    -----
    The colour is o_k = ‖(I − P)T_k‖ / max_j ‖(I − P)T_j‖ (`observability`): 0 (dark) where
    the image cannot tell light from ω_k apart from smooth SH lighting — its shadows fall out
    of view — and 1 for the best-observed direction. Recovered sources are drawn as circles
    of area ∝ irradiance (luminance), filled with their colour; the strongest is starred.
    """
    import matplotlib.pyplot as plt
    from matplotlib.tri import Triangulation

    if projection not in ("equal-area", "latlong"):
        raise InputError(f"projection must be 'equal-area' or 'latlong'; got {projection!r}")
    lighting = None
    if isinstance(method_or_lighting, SparseMethod):
        if not hasattr(method_or_lighting, "observability_"):
            raise InputError("This SparseMethod instance is not fitted yet: call fit(transport, image) first")
        obs = method_or_lighting.observability_
        lighting = method_or_lighting.lighting_
    else:
        obs = observability(transport)
        lighting = method_or_lighting
        if lighting is not None and not isinstance(lighting, Lighting):
            raise InputError(f"method_or_lighting must be a fitted SparseMethod, a Lighting or None; got {type(lighting).__name__}")
    if ax is None:
        _, ax = plt.subplots(figsize=(5.5, 5) if projection == "equal-area" else (8, 3.6))

    def xy(omega):
        if projection == "equal-area":
            return _equal_area_xy(omega)
        omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
        az = np.degrees(np.mod(np.arctan2(omega[:, 1], omega[:, 0]), 2 * np.pi))
        return az, np.degrees(np.arcsin(np.clip(omega[:, 2], -1, 1)))

    omega = transport.omega
    if projection == "equal-area":
        # Pad the rim with horizon points (nearest grid value) so the disc is filled to r = 1.
        rim_phi = np.linspace(0, 2 * np.pi, 181)[:-1]
        rim = np.column_stack([np.cos(rim_phi), np.sin(rim_phi), np.zeros_like(rim_phi)])
        nearest = np.argmax(rim @ omega.T, axis=1)
        x, y = _equal_area_xy(np.vstack([omega, rim]))
        values = np.concatenate([obs, obs[nearest]])
    else:
        # Pad the zenith and horizon rows (nearest grid value) and wrap the azimuth seam.
        az = np.radians(np.arange(0.0, 361.0, 5.0))
        pad = np.concatenate([np.column_stack([np.cos(az), np.sin(az), np.zeros_like(az)]),
                              np.column_stack([1e-9 * np.cos(az), 1e-9 * np.sin(az), np.ones_like(az)])])
        x, y = xy(np.vstack([omega, pad]))
        y[len(omega) + len(az):] = 90.0
        v = np.concatenate([obs, obs[np.argmax(pad @ omega.T, axis=1)]])
        x = np.concatenate([x, x - 360.0, x + 360.0])
        y = np.concatenate([y, y, y])
        values = np.concatenate([v, v, v])
    tri = Triangulation(x, y)
    art = ax.tripcolor(tri, values, shading="gouraud", cmap=cmap, vmin=0.0, vmax=1.0)
    plt.colorbar(art, ax=ax, fraction=0.046, pad=0.04, label="observability ‖(I−P)T_k‖ / max")
    if projection == "equal-area":
        t = np.linspace(0, 2 * np.pi, 361)
        ax.plot(np.cos(t), np.sin(t), color="0.5", lw=0.8)
        for elev in (30, 60):
            r = np.sqrt(1 - np.sin(np.radians(elev)))
            ax.plot(r * np.cos(t), r * np.sin(t), color="0.6", lw=0.5, ls=":")
        for label, (px, py) in (("+x", (1.08, 0)), ("+y", (0, 1.08)), ("−x", (-1.1, 0)), ("−y", (0, -1.1))):
            ax.text(px, py, label, ha="center", va="center", fontsize=8)
        ax.set_xlim(-1.18, 1.18)
        ax.set_ylim(-1.18, 1.18)
        ax.set_aspect("equal")
        ax.axis("off")
    else:
        ax.set_xlim(0, 360)
        ax.set_ylim(0, 90)
        ax.set_xlabel("azimuth φ (deg, from +x toward +y)")
        ax.set_ylabel("elevation (deg)")
    if lighting is not None and lighting.n_sources:
        lum = lighting.irradiance.mean(axis=1)
        keep = lighting.directions[:, 2] > 0
        sx, sy = xy(lighting.directions[keep])
        size = 400.0 * lum[keep] / max(float(lum.max()), 1e-300)
        rgb = lighting.irradiance[keep] if lighting.channels == 3 else np.repeat(lighting.irradiance[keep], 3, axis=1)
        rgb = np.clip(rgb / np.maximum(rgb.max(axis=1, keepdims=True), 1e-300), 0, 1)
        ax.scatter(sx, sy, s=np.maximum(size, 4.0), c=rgb, edgecolors="cyan", linewidths=0.6, zorder=3)
        top = int(np.argmax(np.where(keep, lum, -np.inf)))
        tx, ty = xy(lighting.directions[top])
        ax.scatter(tx, ty, marker="*", s=160, c="none", edgecolors="cyan", linewidths=1.2, zorder=4)
    ax.set_title(f"What the image observes ({transport.scene.name}, N={transport.n_directions})", fontsize=9)
    return ax
