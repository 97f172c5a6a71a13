"""Exact non-negative least squares and lasso in Gram form: one warm-started active-set solver.

Every quadratic problem of the form

    min_{x ≥ 0} ½ xᵀQx − fᵀx,     Q (N × N) symmetric positive semidefinite,

is solved here: non-negative least squares ½‖Ax − y‖² (Q = AᵀA, f = Aᵀy), the non-negative
lasso (the same with f = Aᵀy − λ, since ℓ1 is linear for x ≥ 0), a λ path warm-started from one
solution to the next, and the refits of a support. `ActiveSet` is a block principal pivoting
method (Kim & Park 2011) with a bordered inverse Cholesky factor of the passive set
(`_Factor`), Murty's single-index rule as the back-up that terminates, and iterative refinement;
every result is checked against the KKT conditions (`kkt_violation`).

The data enter only through Q and f, so the cost of a step is O(N·|P|), independent of the number
of pixels behind Q.
"""

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.blas import dtrmm
from scipy.linalg.lapack import dgesv, dpotrf, dtrtri

__all__ = ["ActiveSet", "KKT_FAIL", "KKT_TOL", "kkt_violation", "nnls_columns", "solve_nonneg_lasso_gram"]

_EPS = np.finfo(np.float64).eps

# Active-set solver (`ActiveSet`). A dual value w_j = f_j − (Q x)_j counts as positive above
# _DUAL_RTOL × (the magnitude of f and Qx): far above round-off of the O(N)-term products
# (~N·eps ≈ 2e-13 at N = 1000) and far below any change that could alter the fit.
_DUAL_RTOL = 1e-10
# Free coefficients must make their dual values vanish; where one of them is above this (scaled),
# the solve is refined by the residual (iterative refinement), which restores it to round-off:
# once for a well-conditioned passive set, a few times where near-dependent columns (the smooth
# part's lobes, exactly dependent in their 9-dimensional image space) make it ill-conditioned.
_ACCURACY_RTOL = 1e-9
_REFINE_STEPS = 4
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
# Largest scaled KKT violation of a converged solve (see `kkt_violation`).
# It is the resolution limit of a Gram-form solve: a column whose part outside the span of the
# passive ones is below ~√(10·k·eps) of its norm fails the pivot test, and its dual value cannot be
# driven below ~√(10·k·eps)·‖column‖·‖residual‖ (`nnls.nnls_gram`, Notes): up to a few 1e-7 of the
# scale, measured, where neighbouring directions' images on a smooth surface are near-parallel.
KKT_TOL = 1e-6
# Above KKT_TOL and up to KKT_FAIL a fit returns with a `ConvergenceWarning` (the solution is then within
# ~√KKT_FAIL of the optimum in the objective's scale); above it the solve has failed and raises.
KKT_FAIL = 1e-3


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
    if (
        info == 0
        and np.all(qbb > 0)
        and np.all(U.diagonal() ** 2 > _PIVOT_FACTOR * (k + 1 + np.arange(b)) * _EPS * qbb)
    ):
        return np.ones(b, dtype=bool), U
    ok = np.zeros(b, dtype=bool)
    acc, Lc = [], np.zeros((0, 0))
    for j in range(b):
        row = solve_triangular(Lc, S[acc, j], lower=True, check_finite=False) if acc else np.zeros(0)
        d2 = S[j, j] - row @ row
        if qbb[j] > 0 and d2 > _PIVOT_FACTOR * (k + 1 + len(acc)) * _EPS * qbb[j]:
            n = len(acc)
            grown = np.zeros((n + 1, n + 1))
            grown[:n, :n], grown[n, :n], grown[n, n] = Lc, row, np.sqrt(d2)
            Lc = grown
            acc.append(j)
            ok[j] = True
    return ok, np.asfortranarray(Lc.T)


def kkt_violation(w, x, scale):
    """Scaled KKT violation of min ½xᵀQx − fᵀx, x ≥ 0, from the dual values w = f − Qx.

    max(max_{x_j = 0} w_j, max_{x_j > 0} |w_j|) / scale, scale = max(‖f‖∞, ‖Qx‖∞).
    """
    viol = np.where(x > 0, np.abs(w), np.maximum(w, 0.0))
    return float(viol.max(initial=0.0)) / scale if scale > 0 else 0.0


class ActiveSet:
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
    Q's rows, with iterative refinement while the free ones are not at round-off.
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
        """Solve for f = F c from the current state; return the scaled KKT violation (`kkt_violation`)."""
        fac = self.fac
        c = np.asarray(c, dtype=np.float64)
        f = fac.F @ c
        f_max = float(np.abs(f).max(initial=0.0))
        N = fac.N
        skip = np.zeros(N, dtype=bool)
        best, backup, restarts = np.inf, _BACKUP, 10
        fac.keep_columns(self.held)
        budget = 10 * N + 100 if max_iter is None else int(max_iter)
        stop = self.n_iter + budget
        # Block pivoting that has not settled in half the budget is cycling on degenerate columns
        # (near-parallel images): Lawson & Hanson's one-index-at-a-time method takes over.
        fallback = self.n_iter + max(budget // 2, 1)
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
            for _ in range(_REFINE_STEPS):
                if not (n_inf == 0 and k and np.abs(w[fac.indices[free]]).max(initial=0.0) > _ACCURACY_RTOL * scale):
                    break
                # The free duals should vanish: refine by the residual, refresh what the factor
                # maintains, and look again.
                dz, dnu = fac.schur_solve(fac.solve(np.where(free, w[fac.indices], 0.0)), R)
                z, nu = z + dz, nu + dnu
                Qz = fac.Qz(z)
                w = f - Qz
                fac.refresh()
                neg = np.flatnonzero(free & (z <= 0.0))
                back = R[nu > tol]
                out = np.flatnonzero((fac.pos < 0) & ~skip & (w > tol))
                n_inf = len(neg) + len(back) + len(out)
            if n_inf and self.n_iter >= fallback and budget > 1:
                return self._lawson_hanson(c, stop)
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
                neg, back, out = (
                    np.array([p]) if p >= 0 and free[p] else neg[:0],
                    np.array([p]) if p >= 0 and not free[p] else back[:0],
                    np.array([j]) if p < 0 else out[:0],
                )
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
        return kkt_violation(w, x, scale)

    def _lawson_hanson(self, c, stop):
        """Lawson & Hanson's NNLS (1995, Ch. 23) for f = F c on a fresh factor, from x = 0.

        One index enters at a time, the one of largest dual value; the solve on the passive set is
        exact, and where it is not positive the iterate steps back to feasibility and the
        positions that reach 0 leave. An entering index whose pivot fails the test, or whose new
        coefficient is ≤ 0, is skipped until the passive set next changes. It cannot cycle, so it is
        the fall-back of `solve` on degenerate problems. Returns the scaled KKT violation.
        """
        old = self.fac
        fac = self.fac = _Factor(old.Q, old.F, old.block_fn)
        f = fac.F @ c
        f_max = float(np.abs(f).max(initial=0.0))
        skip = np.zeros(fac.N, dtype=bool)
        x = np.zeros(0)  # on the positions
        while True:
            Qx = fac.Qz(x)
            w = f - Qx
            scale = max(f_max, float(np.abs(Qx).max(initial=0.0)))
            cand = np.where((fac.pos < 0) & ~skip, w, -np.inf)
            j = int(np.argmax(cand))
            if not cand[j] > _DUAL_RTOL * scale or self.n_iter >= stop:
                break
            self.n_iter += 1
            if not fac.append(np.array([j]))[0]:
                skip[j] = True
                continue
            x = np.append(x, 0.0)
            while True:
                z = fac.V[: fac.k] @ c
                if z[-1] <= 0.0 and x[-1] == 0.0:  # the new index would not be positive: reject it
                    fac.drop([fac.k - 1])
                    x, skip[j] = x[:-1], True
                    break
                if np.all(z > 0.0):
                    x, skip[:] = z, False
                    break
                # Step from x toward z until the first coordinate reaches 0; it leaves.
                ratio = np.full(len(x), np.inf)
                neg = z <= 0.0
                ratio[neg] = x[neg] / (x[neg] - z[neg])
                i = int(np.argmin(ratio))
                x = x + ratio[i] * (z - x)
                x[i] = 0.0
                stayed = fac.drop(np.flatnonzero(x <= 0.0))
                x = x[stayed]
        self.held = np.zeros(fac.k, dtype=bool)
        self.z = x
        full = np.zeros(fac.N)
        full[fac.indices] = x
        return kkt_violation(w, full, scale)

    def refit(self, c, *, check=False):
        """NNLS for f = F c restricted to the current support: (z on the positions, KKT violation or None).

        From the unconstrained minimiser on the support, block principal pivoting over leaving and
        re-entering support indices only (held positions stay at zero, nothing is appended, the
        solver's state is unchanged). With ``check``, the KKT violation of the restricted problem
        is computed from Q's rows (one (k, N) product) and refined while above _ACCURACY_RTOL
        (at most _REFINE_STEPS times).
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
        for step in range(_REFINE_STEPS + 1):
            w = f_P - fac.Qz(z)[fac.indices]
            scale = max(float(np.abs(f_P[on]).max(initial=0.0)), float(np.abs((f_P - w)[on]).max(initial=0.0)))
            if step == _REFINE_STEPS or np.abs(w[on & ~held]).max(initial=0.0) <= _ACCURACY_RTOL * scale:
                break
            dz, _ = fac.schur_solve(fac.solve(np.where(~held, w, 0.0)), np.flatnonzero(held))
            z = z + dz
        return z, kkt_violation(w[on], z[on], scale)


def nnls_columns(Q, F, x0=None):
    """min_{x ≥ 0} ½ xᵀQx − fᵀx for each column f of F (N, C), warm-started on the support of x0 (N, C).

    Returns (x (N, C), largest scaled KKT violation).
    """
    F = np.asarray(F, dtype=np.float64).reshape(len(Q), -1)
    out, kkt = np.zeros(F.shape), 0.0
    for c in range(F.shape[1]):
        solver = ActiveSet(Q, F[:, c])
        if x0 is not None:
            solver.start(np.flatnonzero(x0[:, min(c, x0.shape[1] - 1)] > 0))
        kkt = max(kkt, solver.solve([1.0]))
        out[:, c] = solver.x()
    return out, kkt


def solve_nonneg_lasso_gram(Q, q, lam, x0=None):
    """Exact non-negative lasso in Gram form.

    Minimises ½ xᵀ Q x − qᵀ x + λ Σ_k x_k subject to x ≥ 0, i.e. ½‖A x − y‖² + λ‖x‖₁ with
    Q = AᵀA and q = Aᵀy. With x ≥ 0 the ℓ1 term is linear, so this is non-negative least squares
    with the linear term q − λ, solved by the active-set method of `ActiveSet`.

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
    x, kkt = nnls_columns(
        0.5 * (Q + Q.T),
        (q - float(lam))[:, None],
        None if x0 is None else np.asarray(x0, dtype=np.float64).reshape(-1, 1),
    )
    return x[:, 0], kkt
