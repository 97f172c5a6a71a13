"""Off-grid refinement of `SparseMethod`'s strongest lights and the merge of their clusters (its Notes, steps 4–5).

A light that falls between grid directions comes out of the grid fit as a few neighbouring
sources; its shadow edges sit where none of them cast theirs. `refine` takes such a cluster out,
searches the light's direction in the continuum by a pattern search on the image residual
(`pattern_search`), re-tracing its shadow image at every trial direction
(`Transport.source_images`), refits the sources near it and keeps the move only if the whole
image is fitted better. Then the sources left around each strong light are merged into one
where the image cannot tell them from it (`_merge_cluster`, step 5). Every product is exact
Gram form over grid columns and traced images.
"""

import numpy as np

from ._cone import nnls_with_lobes

__all__ = ["refine", "pattern_search"]

# The refinement's pattern search stops when its step is below this fraction of a grid spacing;
# the step shrinks by _SEARCH_SHRINK after each round that does not move to the ring.
_SEARCH_STOP = 1.0 / 32.0
_SEARCH_SHRINK = 0.5


def refine(transport, b, Utb, S, s, lobes, *, refine_sources, max_traces, merge_radius):
    """Move the strongest lights off the grid and merge the clusters around them (`SparseMethod` Notes, steps 4–5).

    Parameters
    ----------
    transport : Transport
        The fitting transport; its scene is ray traced at the trial directions.
    b : (d, C) float64
        The image.
    Utb : (N, C) float64
        Tᵀb.
    S : (k,) int
        Grid indices of the selected sources.
    s : (k, C) float64
        Their irradiances (the refit).
    lobes : (J, C) float64
        The coefficients ≥ 0 of the smooth part on `HarmonicProjection.nonnegative_lobes`.
    refine_sources, max_traces, merge_radius
        As `SparseMethod`'s parameters.

    Returns
    -------
    directions : (k', 3) float64
    irradiance : (k', C) float64
    lobes : (J, C) float64
        The smooth part, refitted with the sources.
    observability : (k',) float64
        ‖(I − P) B_k‖ of each source's image over the grid's largest.
    refined : list of dict
        One record per light moved (or tried).
    merged : list of dict
        One record per cluster of two or more sources whose merge was tried (`_merge_cluster`).
    kkt : float
        Largest scaled KKT violation of the refits.
    n_traces : int
        Source images ray traced.
    """
    H = transport.harmonic_images(2)  # (d, 9) pixel form, for the search objective
    spacing = float(np.sqrt(np.mean(transport.solid_angle)))  # rad, grid spacing
    cols = _Columns(transport, b, Utb, S)
    E, A = s.copy(), np.array(lobes, dtype=np.float64)
    # One trace per light is kept back for the merge of its cluster (below), the rest pays the searches.
    reserve = min(int(refine_sources), int(max_traces))
    budget, n_traces_total = int(max_traces) - reserve, 0
    done = np.zeros(len(cols), dtype=bool)
    refined, kkt = [], 0.0
    for _ in range(int(refine_sources)):
        lum = np.where(done, -np.inf, E.mean(axis=1))
        i = int(np.argmax(lum))
        if not lum[i] > 0 or budget < 8:
            break
        lum = E.mean(axis=1)
        cos = np.clip(cols.directions @ cols.directions[i], -1.0, 1.0)
        members = np.flatnonzero((np.arccos(cos) <= merge_radius * spacing) & (lum > 0) & ~done)
        start = _normalise(lum[members] @ cols.directions[members])
        # The image left to the refined light and the smooth part: b minus every other source.
        # The search scores a direction by the fit it gives with the smooth part refit freely on
        # the face of the cone it sits on: the span of its active lobes' images B.
        r = b - cols.render_all(E) + cols.render(members, E[members])
        U = _orthonormal(H @ cols.g[:, A.mean(axis=1) > 0])  # (d, r): an orthonormal basis of span(B)
        Utr = U.T @ r

        def objective(omegas, r=r, U=U, Utr=Utr):
            # The fit's gain from one source at ω (irradiance ≥ 0 per channel): with P_B the
            # projection onto span(B), ⟨(I − P_B)t, (I − P_B)r⟩² / ‖(I − P_B)t‖².
            t = transport.source_images(omegas).astype(np.float64)  # (d, n)
            Ut = U.T @ t
            tt = np.einsum("pn,pn->n", t, t) - np.einsum("jn,jn->n", Ut, Ut)
            tr = t.T @ r - Ut.T @ Utr  # (n, C)
            gain = np.sum(np.maximum(tr, 0.0) ** 2, axis=1) / np.where(tt > 0, tt, np.inf)
            return -gain, t

        omega, image, n_traces = pattern_search(start, objective, 0.5 * spacing, _SEARCH_STOP * spacing, budget)
        budget -= n_traces
        n_traces_total += n_traces
        k_new = cols.add(omega, image)
        done = np.append(done, True)
        done[members] = True
        E_before = np.vstack([E, np.zeros((1, E.shape[1]))])
        # Fragments in the refined light's own grid cell (within half a spacing) are that light.
        E_try = E_before.copy()
        same = members[np.arccos(np.clip(cols.directions[members] @ omega, -1.0, 1.0)) < 0.5 * spacing]
        E_try[same] = 0.0
        # Refit the sources near the light (within twice the merge radius, the new one
        # included) and the smooth part, warm-started, with all other sources fixed, in exact
        # Gram form; the variables are the columns idx followed by the lobes.
        idx = np.flatnonzero((E_before.mean(axis=1) > 0) | (np.arange(len(cols)) == k_new))
        Q, q = cols.problem(idx)
        near = np.arccos(np.clip(cols.directions[idx] @ omega, -1.0, 1.0)) <= 2.0 * merge_radius * spacing
        near &= ~np.isin(idx, same)
        far = ~near & ~np.isin(idx, same)
        free = np.concatenate([near, np.ones(len(A), dtype=bool)])
        fixed = np.concatenate([far, np.zeros(len(A), dtype=bool)])
        X_try = np.vstack([E_try[idx], A])
        X_loc, kkt_i = nnls_with_lobes(
            Q[np.ix_(free, free)], q[free] - Q[np.ix_(free, fixed)] @ X_try[fixed], int(near.sum()), x0=X_try[free]
        )
        kkt = max(kkt, kkt_i)
        X_after = X_try.copy()
        X_after[free] = X_loc
        obj_before = _objective(Q, q, np.vstack([E_before[idx], A]))
        obj = _objective(Q, q, X_after)
        # Keep the move only if the whole image is fitted better than on the grid.
        accepted = obj < obj_before
        if accepted:
            E = E_try
            E[idx] = X_after[: len(idx)]
            A = X_after[len(idx) :]
        else:
            E = E_before
        refined.append(
            {
                "accepted": bool(accepted),
                "residual_reduction": float((obj_before - obj) / max(abs(obj_before), 1e-300)),
                "from_direction": [float(v) for v in cols.directions[i]],
                "start_direction": [float(v) for v in start],
                "direction": [float(v) for v in omega],
                "moved_deg": float(np.degrees(np.arccos(np.clip(omega @ cols.directions[i], -1, 1)))),
                "merged_grid_sources": int(len(members)),
                "fragments_kept": int(np.sum(E[members].mean(axis=1) > 0)) if accepted else int(len(members)),
                "traces": int(n_traces),
            }
        )
    active = np.flatnonzero(E.mean(axis=1) > 0)
    if any(r["accepted"] for r in refined):
        # The moves were kept on local refits; one global refit (warm-started) lets every
        # other source adapt to the new shadows. NNLS: it can only lower the residual.
        Q, q = cols.problem(active)
        X, kkt_g = nnls_with_lobes(Q, q, len(active), x0=np.vstack([E[active], A]))
        kkt = max(kkt, kkt_g)
        E[:] = 0.0
        E[active], A = X[: len(active)], X[len(active) :]
    # The clusters around the strongest lights, in turn, merged where the image cannot resolve
    # them (`_merge_cluster`); one trace each, from the budget kept back for them.
    budget += reserve
    merged, seeds = [], []
    cos_radius = np.cos(merge_radius * spacing)
    for _ in range(int(refine_sources)):
        lum = E.mean(axis=1)
        free = lum > 0
        for w in seeds:
            free &= cols.directions @ w < cos_radius
        if budget < 1 or not np.any(free):
            break
        seed = int(np.argmax(np.where(free, lum, -np.inf)))
        seeds.append(cols.directions[seed].copy())
        cluster = np.flatnonzero((cols.directions @ cols.directions[seed] >= cos_radius) & (lum > 0))
        if len(cluster) < 2:
            continue
        E, A, record, kkt_m = _merge_cluster(cols, E, A, cluster)
        budget -= 1
        n_traces_total += 1
        kkt = max(kkt, kkt_m)
        merged.append(record)
    active = np.flatnonzero(E.mean(axis=1) > 0)
    BtB, HtB, _, _ = cols.gram(active)
    # ‖(I − P) B_k‖² per source, over the largest on the grid (`observability`).
    res2 = np.maximum(np.diag(BtB) - np.einsum("jk,jk->k", HtB, np.linalg.solve(cols.projection.HtH, HtB)), 0.0)
    obs = np.sqrt(res2) / max(float(np.sqrt(cols.projection.residual_sq).max()), 1e-300)
    return cols.directions[active], E[active], A, obs, refined, merged, kkt, n_traces_total


def _merge_cluster(cols, E, A, cluster):
    """Replace the sources ``cluster`` by one if the image cannot tell them apart (`SparseMethod` Notes, step 5).

    The members ω_k (irradiance E_k per channel) become one source of irradiance ‖Σ_k E_k ω_k‖
    at the direction of Σ_k E_k ω_k (per channel; the direction of the luminance's): wherever
    every member lights a surface, Σ_k E_k max(0, n·ω_k) = n·Σ_k E_k ω_k, so the two images
    differ only in the band along the terminator (and the shadow edges) as wide as the cluster.
    The merged source is traced, all sources and the smooth part are refit by NNLS, and the
    merge is kept when the residual sum of squares grows by at most 2 σ̂² per parameter it
    removes (Mallows' C_p, Technometrics 15(4), 1973): each removed source carries 2 + C
    parameters (its direction and its irradiance per channel), and σ̂² = RSS / (d C) of the
    fit before the merge (every error the model leaves, as the scaled lasso's σ̂).

    Parameters
    ----------
    cols : _Columns
    E : (n, C) float64
        Irradiance of each column.
    A : (J, C) float64
        Lobe coefficients.
    cluster : (m,) int
        The columns to merge, m ≥ 2, all lit (E > 0).

    Returns
    -------
    E : (n + 1, C) float64
        The fit after the merge, or before it (the traced column n then dark).
    A : (J, C) float64
    record : dict
        ``direction`` of the merged source, ``merged_sources`` m, ``accepted``, and
        ``rss_increase_sigma2``: the growth of the residual sum of squares in units of σ̂².
    kkt : float
        Scaled KKT violation of the refit.
    """
    C = E.shape[1]
    moment = E[cluster].T @ cols.directions[cluster]  # (C, 3): Σ_k E_k ω_k per channel
    omega = _normalise(moment.mean(axis=0))
    b2 = float(np.sum(cols.b * cols.b))
    active = np.flatnonzero(E.mean(axis=1) > 0)
    Q, q = cols.problem(active)
    rss = 2.0 * _objective(Q, q, np.vstack([E[active], A])) + b2  # Σ_c ‖b_c − B e_c‖²
    k_new = cols.add(omega, cols.transport.source_images(omega[None])[:, 0].astype(np.float64))
    E = np.vstack([E, np.linalg.norm(moment, axis=1)[None, :]])
    idx = np.append(np.setdiff1d(active, cluster), k_new)
    Q, q = cols.problem(idx)
    X, kkt = nnls_with_lobes(Q, q, len(idx), x0=np.vstack([E[idx], A]))
    rss_merged = 2.0 * _objective(Q, q, X) + b2
    sigma2 = max(rss, 0.0) / (len(cols.b) * C)
    accepted = rss_merged - rss <= 2.0 * sigma2 * (len(cluster) - 1) * (2 + C)
    if accepted:
        E[:] = 0.0
        E[idx], A = X[: len(idx)], X[len(idx) :]
    else:
        E[k_new] = 0.0
    record = {
        "direction": [float(v) for v in omega],
        "merged_sources": int(len(cluster)),
        "accepted": bool(accepted),
        "rss_increase_sigma2": float((rss_merged - rss) / max(sigma2, 1e-300)),
    }
    return E, A, record, kkt


class _Columns:
    """Source images (grid columns of T and ray-traced off-grid ones) with their exact Gram products."""

    def __init__(self, transport, b, Utb, S):
        self.transport = transport
        self.projection = transport.projection
        self.g, self.W, self.Q_lobes = self.projection.nonnegative_lobes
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
        """BᵀB (k, k), HᵀB (9, k), Bᵀb (k, C) and TᵀB (N, k) for the columns idx, exact (grid parts from TᵀT)."""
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
        return BtB, self.projection.Y_omega.T @ TtB, Btb, TtB

    def problem(self, idx):
        """The fit by the columns idx and the smooth part's lobes, exact Gram form: Q (k+J, k+J), q (k+J, C).

        The lobes' images are T W (`HarmonicProjection.nonnegative_lobes`): their products with a
        column B are (TᵀB)ᵀW, with each other WᵀTᵀTW.
        """
        BtB, _, Btb, TtB = self.gram(idx)
        N = self.transport.n_directions
        BtL = TtB.T @ self.W  # (k, J)
        Q = np.block([[BtB, BtL], [BtL.T, self.Q_lobes[N:, N:]]])
        return 0.5 * (Q + Q.T), np.vstack([Btb, self.W.T @ self.Utb])


def _objective(Q, q, E):
    """Σ_c ½ e_cᵀ Q e_c − q_cᵀ e_c = ½ Σ_c ‖b_c − B e_c‖² − const, for the columns B of `_Columns.problem`."""
    return float(0.5 * np.einsum("kc,kc->", E, Q @ E) - np.einsum("kc,kc->", q, E))


def pattern_search(start, objective, h0, h_min, budget):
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


def _orthonormal(B):
    """An orthonormal basis (d, r) of the span of the columns of B (d, m), rank r to round-off.

    By eigen-decomposition of BᵀB.
    """
    if not B.shape[1]:
        return B
    ev, V = np.linalg.eigh(B.T @ B)
    keep = ev > 1e-12 * max(float(ev.max()), 1e-300)
    return B @ (V[:, keep] / np.sqrt(ev[keep]))


def _normalise(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)
