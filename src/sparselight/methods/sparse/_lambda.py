"""How `SparseMethod` chooses λ: the scaled lasso (the default) or block cross-validation.

Both rules work on the selection problem of `SparseMethod` (Notes, step 1) in Gram form,
min_{s ≥ 0} ½ sᵀQs − (q − dλ)ᵀs, solved by one warm-started `ActiveSet` per problem, and both
are scale-free: scaling the image scales λ and s and changes nothing else.
"""

import numpy as np

from ...errors import InputError
from ...solvers.active_set import ActiveSet

__all__ = ["lambda_path", "scaled_lasso", "fold_layout", "cross_validate", "choose"]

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


def lambda_path():
    """The ratios λ/λ_max of the path: 1 (no sources: the SH fit alone), then 10^(−j/4), j = 1 … 16."""
    return 10.0 ** (-np.arange(0, _PER_DECADE * int(round(-np.log10(_LAMBDA_MIN_RATIO))) + 1) / _PER_DECADE)


def scaled_lasso(solver, at, projection, y, u_y, q_y, lam_max):
    """λ at the noise level by the scaled lasso (`SparseMethod` Notes, step 2): the fixed point λ = σ̂(λ) λ₀.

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
    h = projection.Y_omega.T @ u_y
    r2_sh = max(float(y @ y - h @ np.linalg.solve(projection.HtH, h)), 0.0)
    lam0 = np.sqrt(2.0 * np.log(N) * float(projection.residual_sq.max(initial=0.0))) / d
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


def fold_layout(transport, n_folds, block_fraction, seed):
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


def _held_out_block(G, train):
    """block_fn(rows, cols, Q_train[rows][:, cols]) -> G_held[rows][:, cols].

    From G_held = G − Q_train − A_trainᵀ M_train⁻¹ A_train.
    """
    A_t, Minv_A_t = train.HtT.T.copy(), train.Minv_HtT.T.copy()  # (N, 9): gathers of rows are contiguous

    def block(r, c, q_rc):
        return G[r][:, c] - q_rc - A_t[r] @ Minv_A_t[c].T

    return block


def cross_validate(projection, fold, y, u_y, u_ho, lam_max, ratios, block_fraction):
    """Cross-validated error along the λ path.

    Each fold runs its own warm-started lasso path on its training pixels (an `ActiveSet` on the
    fold's Q_train, `HarmonicProjection.split`) and, at every λ, refits the luminance without the
    ℓ1 bias on the support and scores it on the held-out pixels in Gram form:

        ‖y_ho − H_ho c − T_ho z‖² = yᵀy − 2(cᵀh + zᵀu) + cᵀM_ho c + 2cᵀA_ho z + zᵀG_ho z

    (h = H_hoᵀy_ho, u = T_hoᵀy_ho, A_ho = H_hoᵀT_ho, M_ho = H_hoᵀH_ho, G_ho on the support kept by
    the solver, O(k²)).

    Parameters
    ----------
    projection : HarmonicProjection
        Of the whole transport.
    fold : (d,) int
        `fold_layout`.
    y : (d,) float64
        The luminance image.
    u_y : (N,) float64
        Tᵀy.
    u_ho : (N, K) float64
        Tᵀ(y on fold f), per fold.
    lam_max : float
    ratios : (J,) float64
        `lambda_path`.
    block_fraction : float
        For the error message when too few folds have pixels.

    Returns
    -------
    path : list of (mean squared held-out error per pixel, its standard error) per λ
    supports : list of (s,) int, the union of the folds' supports per λ (the final fit's warm start)
    """
    Y_omega, G = projection.Y_omega, projection.G
    d, N = len(y), projection.n_directions
    folds = projection.split(fold)
    states = []
    for f, fd in enumerate(folds):
        if not fd.n_pixels:
            continue
        tr = fd.train
        u_tr = u_y - u_ho[:, f]
        y_ho = y[fold == f]
        states.append(
            {
                "fd": fd,
                "solver": ActiveSet(tr.Q, np.column_stack([tr.project(u_tr), np.ones(N)]), _held_out_block(G, tr)),
                "h_tr": Y_omega.T @ u_tr,
                "u_ho": u_ho[:, f],
                "h_ho": Y_omega.T @ u_ho[:, f],
                "yy": float(y_ho @ y_ho),
                "d_tr": d - fd.n_pixels,
            }
        )
    if len(states) < 2:
        raise InputError(
            f"cross-validation needs pixels in at least 2 of the {len(folds)} folds; "
            f"the image is too small for block_fraction={block_fraction}"
        )
    path, supports, best, since_best = [], [], np.inf, 0
    for j, ratio in enumerate(ratios):
        errs, union = [], []
        for st in states:
            fd, solver, tr = st["fd"], st["solver"], st["fd"].train
            if j > 0 and lam_max > 0:
                solver.solve([1.0, -st["d_tr"] * lam_max * ratio])
                union.append(solver.support)
                z, _ = solver.refit([1.0, 0.0])
            else:
                z = np.zeros(solver.fac.k)
            idx, k = solver.fac.indices, solver.fac.k
            c = np.linalg.solve(tr.HtH, st["h_tr"] - tr.HtT[:, idx] @ z)
            err = (
                st["yy"]
                - 2.0 * (c @ st["h_ho"] + z @ st["u_ho"][idx])
                + c @ fd.HtH @ c
                + 2.0 * c @ (fd.HtT[:, idx] @ z)
                + z @ (solver.fac.blk[:k, :k] @ z)
            )
            errs.append(max(err, 0.0) / fd.n_pixels)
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


def choose(path, rule):
    """Index into the path of the λ chosen by ``rule``.

    "min" (least error) or "1se" (largest λ within one standard error).
    """
    err = np.array([p[0] for p in path])
    j = int(np.argmin(err))
    if rule == "1se":
        j = int(np.flatnonzero(err <= err[j] + path[j][1])[0])
    return j
