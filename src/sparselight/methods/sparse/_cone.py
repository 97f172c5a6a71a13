"""Fits whose smooth part lies in the cone of non-negative radiance: sources and lobes, lobes one at a time.

The variables are z = [s (n sources), a (J lobes)], both ≥ 0, in the Gram form of the active-set
solver: min ½ zᵀQz − fᵀz (a penalty on the sources is already in f). The lobes
(`HarmonicProjection.nonnegative_lobes`) are far more than their 9-dimensional image space holds,
so most of them are exactly dependent on the others: handed to the active set all at once they
make its passive sets singular to round-off (measured: hundreds of pivoting steps and KKT
violations of 1e-6–1e-5). Here they enter as in Lawson & Hanson's outer loop instead: the active
set solves exactly over every source and the lobes L entered so far, then the lobe of largest
positive dual value enters, until none has one. Lobes whose coefficient the solve sets to 0 leave
L, so L stays a handful of independent lobes (at most 9 are needed to reach any smooth part).
"""

import numpy as np

from ...solvers.active_set import ActiveSet, kkt_violation

__all__ = ["nnls_with_lobes"]

# A lobe enters while its dual value exceeds this fraction of the problem's scale (max |f|, |Qz|):
# the active set's own threshold for "positive" (`active_set._DUAL_RTOL`).
_LOBE_DUAL_RTOL = 1e-10
# Outer iterations at most: far above the ~10 that a fit needs, a guard against cycling.
_MAX_OUTER = 200
# A solve whose KKT violation is above this gets one exchange (`_solve_with_exchange`): well above
# round-off (~1e-15), well below the fit's guard (`active_set.KKT_TOL`, 1e-7).
_EXCHANGE_KKT = 1e-10


def _solve_with_exchange(Q, f, start):
    """The active set's solution x of min_{x ≥ 0} ½ xᵀQx − fᵀx from the passive set ``start``, exchanged once if needed.

    Near-parallel columns (images of neighbouring directions on smooth surfaces) can leave a column
    that wants in but fails the pivot test against the passive ones, although the solution needs
    it *instead of* one of them. If the KKT conditions then miss round-off, the solve is repeated
    with the wanting indices entered first, so that the test falls on the redundant column.
    """
    solver = ActiveSet(Q, f)
    solver.start(start)
    kkt = solver.solve([1.0])
    x = solver.x()
    if kkt <= _EXCHANGE_KKT:
        return x
    w = f - Q[:, x > 0] @ x[x > 0]
    scale = max(float(np.abs(f).max(initial=0.0)), float(np.abs(f - w).max(initial=0.0)))
    want = np.flatnonzero((x == 0) & (w > _LOBE_DUAL_RTOL * scale))
    again = ActiveSet(Q, f)
    again.start(np.concatenate([want[np.argsort(-w[want], kind="stable")], np.flatnonzero(x > 0)]))
    return again.x() if again.solve([1.0]) < kkt else x


def nnls_with_lobes(Q, F, n_sources, *, x0=None, sources=None):
    """min_{z ≥ 0} ½ zᵀQz − fᵀz for each column f of F, z = [sources, lobes], lobes entering one at a time.

    Parameters
    ----------
    Q : (n + J, n + J) float64
        Gram matrix of the n source images followed by the J lobe images.
    F : (n + J,) or (n + J, C) float64
        Linear terms (a penalty on the sources included).
    n_sources : int
        n.
    x0 : (n + J, C) float64, optional
        Warm start: its positive sources start the passive set, its positive lobes start L.
    sources : (k,) int, optional
        Only these sources may be non-zero (a refit on a support); default all.

    Returns
    -------
    z : (n + J, C) float64
    kkt : float
        The largest scaled KKT violation over all variables allowed to move (`kkt_violation`).
    """
    F = np.asarray(F, dtype=np.float64).reshape(len(Q), -1)
    n, J = int(n_sources), len(Q) - int(n_sources)
    allowed = np.arange(n) if sources is None else np.asarray(sources, dtype=np.int64)
    out, kkt = np.zeros(F.shape), 0.0
    for c in range(F.shape[1]):
        f = F[:, c]
        start = x0[:, min(c, x0.shape[1] - 1)] if x0 is not None else np.zeros(len(Q))
        lobes = [int(j) for j in np.flatnonzero(start[n:] > 0)]
        support = allowed[start[allowed] > 0]
        blocked = np.zeros(J, dtype=bool)  # lobes that entered and were given nothing, until L changes
        z = np.zeros(len(Q))
        for _ in range(_MAX_OUTER):
            cols = np.concatenate([allowed, n + np.asarray(lobes, dtype=np.int64)])
            x = _solve_with_exchange(
                Q[np.ix_(cols, cols)],
                f[cols],
                np.flatnonzero(np.isin(cols, np.concatenate([support, n + np.asarray(lobes, dtype=np.int64)]))),
            )
            z = np.zeros(len(Q))
            z[cols] = x
            support = allowed[z[allowed] > 0]
            kept = [j for j in lobes if z[n + j] > 0]
            if len(kept) != len(lobes):
                blocked[:] = False
            lobes = kept
            on = np.flatnonzero(z)
            Qz = Q[:, on] @ z[on]
            w = f - Qz
            scale = max(float(np.abs(f).max(initial=0.0)), float(np.abs(Qz).max(initial=0.0)))
            w_lobes = np.where(blocked | (z[n:] > 0), -np.inf, w[n:])
            j = int(np.argmax(w_lobes)) if J else 0
            if not J or not w_lobes[j] > _LOBE_DUAL_RTOL * scale:
                break
            blocked[j] = True  # if the solve gives it nothing, it may not enter again until L changes
            lobes.append(j)
        moving = np.zeros(len(Q), dtype=bool)
        moving[allowed] = True
        moving[n:] = True
        kkt = max(kkt, kkt_violation(w[moving], z[moving], scale))
        out[:, c] = z
    return out, kkt
