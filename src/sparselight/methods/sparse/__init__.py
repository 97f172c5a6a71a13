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
- **Physical light on any geometry.** The smooth part is not free: it lies in the cone of
  non-negative radiance of SH order 2 (non-negative combinations of lobes (t + μ·ω)², which
  generate that cone: `sphere.nonnegative_sh_lobes`), so the total radiance is ≥ 0 everywhere.
  On an object without cast shadows a directional light's image lies almost entirely (≈ 98%,
  Basri & Jacobs 2003) in the span of the 9 harmonic images, and free harmonics take it as lobes
  with negative rings; non-negative smooth light cannot, so the light comes out as a source.
- **No ℓ1 bias.** The selected sources and the smooth part are refit by non-negative least squares.
- **Off the grid.** The strongest lights are moved to continuous directions by a pattern search
  on the residual, re-tracing their shadows (`Transport.source_images`), within a fixed ray budget.
- **No light split the image cannot resolve.** A cluster of sources around a strong light becomes
  one source when the image cannot tell it from one (Mallows' C_p): on an object without cast
  shadows a cluster and one source at its mean direction differ only along the terminator, so
  a fit left with light its model cannot explain (gloss, noise) spreads a light over a cluster
  that no data supports.
- **What the image cannot tell.** `observability` measures, per direction, how much of a source's
  image the harmonic subspace cannot explain — zero where its shadow is out of view.

Every quadratic problem (the lasso path of each fold, the refits, the refinement's local fits) is
solved exactly by one warm-started active-set solver, `sparselight.solvers.active_set.ActiveSet`,
and checked against its KKT conditions. Layout: this module holds the estimator; `_lambda` the λ
rules; `_offgrid` the refinement and the merge; the Gram data come from `Transport.projection`.
"""

import warnings
from numbers import Integral, Real

import numpy as np

from ..._arrays import readonly
from ...errors import ConvergenceWarning
from ...lighting import Lighting
from ...solvers.active_set import KKT_FAIL, KKT_TOL, ActiveSet
from ...transport import DEFAULT_DIRECTIONS
from ..base import Interval, Method, Options
from ._cone import nnls_with_lobes
from ._lambda import choose, cross_validate, fold_layout, lambda_path, scaled_lasso
from ._offgrid import refine

__all__ = ["SparseMethod", "observability"]


def observability(transport):
    """How well the image observes light from each grid direction: (N,) float64 in [0, 1].

    `HarmonicProjection.observability` of the transport: o_k = ‖(I − P) T_k‖ / max_j ‖(I − P) T_j‖,
    zero where a source's shadow is out of view.
    """
    return transport.projection.observability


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
        Move the strongest sources off the grid and merge the clusters the image cannot resolve
        (Notes, steps 4–5; ray traces shadows; needs the transport's scene).
    refine_sources : int, default=3
        How many of the strongest lights are refined, and around how many clusters are tried.
    max_traces : int, default=150
        Cap on the directional source images ray traced by the refinement and the merges (about
        4 ms each at 128², 2×2 sub-pixels, on 2 cores); one per light is kept for its merge.
    merge_radius : float, default=1.5
        Grid sources within this many grid spacings (√(mean Ω_k)) of a refined light are taken as
        fragments of it: the search for its direction starts from their irradiance-weighted
        centroid with them removed, and the joint refit afterwards keeps them only if they still
        help the fit. It is also the radius of the clusters that step 5 (Notes) may merge.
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
        λ / λ_max (the path's coordinate): λ_max is the smallest λ at which the free-SH selection
        (Notes, step 1) takes no source.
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
        Largest scaled KKT violation over the solves that make the lighting (selection at λ, refits,
        refinement); above `solvers.active_set.KKT_TOL` (1e-6) the fit warns (`ConvergenceWarning`),
        above ``KKT_FAIL`` (1e-3) it raises.
    lambda_rule_kkt_ : float
        The same over the free-SH solves by which the λ rule chose λ (reported, not guarded: they
        only choose λ).
    n_traces_ : int
        Source images ray traced by the refinement.

    Notes
    -----
    Model (Mei et al. 2011 Sec. 4, the SH part physical): b_c ≈ H c_c + T s_c, s_c ≥ 0, for each
    channel c, with the 9 harmonic images H = T Y_Ω and the (d, N) directional source images T,
    and the smooth radiance Σ_j c_j Y_j ≥ 0 everywhere: c_c = g a_c, a_c ≥ 0, for the J lobes g.

    1. **The free-SH selection**, which chooses λ (step 2), on the luminance y = mean_c b_c with c
       free and eliminated exactly (P = H(HᵀH)⁻¹Hᵀ):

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
    3. **Selection and refit with the physical smooth part**, at that λ, warm-started on step 1's
       support: s, a = argmin_{s ≥ 0, a ≥ 0} (1 / 2d) ‖y − T s − H g a‖² + λ Σ_k s_k (the smooth part
       is not penalised: the prior is only that light is sparse *beyond* smooth non-negative
       light), then per channel without the ℓ1 bias on the selected sources S:
       min_{s_S ≥ 0, a ≥ 0} ‖b_c − T_S s_S − H g a‖². Both in Gram form (the lobes' images are
       T Y_Ω g), the lobes entering one at a time (`_cone.nnls_with_lobes`, since beyond 9 of
       them they are exactly dependent), KKT-checked. Where the free-SH fit of step 1 is already
       non-negative this is step 1's solution; where it rang below zero, or took a directional
       light as lobes (objects without cast shadows), the sources take what non-negative smooth
       light cannot explain.
    4. **Off-grid refinement** (``refine=True``), for the ``refine_sources`` strongest lights in
       turn: the grid sources within ``merge_radius`` spacings of the light are taken out and
       its direction is searched from their irradiance-weighted centroid by a compass/quadratic
       pattern search (`_offgrid.pattern_search`) that minimises the residual of the image with the
       other sources fixed and this source's irradiance (≥ 0, per channel) and the smooth part
       refit in closed form on its face of the cone (the span of its active lobes); its shadow
       image is re-traced at every trial direction. Then step 3's refit runs on
       the sources within twice the merge radius (grid and traced; fragments in the light's own
       cell dropped, the others kept only if the NNLS gives them light), with the rest fixed,
       and the move is kept only if it lowers the residual of the whole image — so a light that
       really sits on the grid stays there. After the last move kept, one global NNLS refit of
       all sources (warm-started) lets the far ones adapt to the new shadows.
    5. **Merging what the image cannot resolve** (with step 4), around the ``refine_sources``
       strongest lights in turn: the m ≥ 2 sources within ``merge_radius`` spacings of the light
       are replaced by one source of irradiance ‖Σ_k E_k ω_k‖ at the direction of Σ_k E_k ω_k
       (per channel: the sources' first moment is kept), traced, and all sources and the smooth
       part are refit by NNLS. Wherever every member lights a surface the two images are equal
       (Σ_k E_k max(0, n·ω_k) = n·Σ_k E_k ω_k); they differ only in a band along the terminator
       and the shadow edges as wide as the cluster. The merge is kept when the residual sum of
       squares grows by at most 2 σ̂² per parameter removed, (m − 1)(2 + C) of them (Mallows'
       C_p, Technometrics 15(4), 1973), with σ̂² = RSS / (d C) of the fit before it. The ℓ1
       penalty of step 3 cannot make this choice: a cluster and its merged source carry almost
       the same Σ_k E_k. Where cast shadows or a sharp terminator under low noise show the
       members apart the residual grows by far more than the bound and they stay; on a glossy
       object without cast shadows, whose gloss the Lambertian model leaves in the residual, a
       light comes out of steps 3–4 as a source plus fragments 5–8° around it that cost a few
       σ̂² to merge (`benchmarks/bench_convex.py` prints both).

    Cost: the image-independent Gram data (Q on all pixels, and for "cv" on each fold's training
    pixels: 1 or K + 1 matrices N × N in float64, 8 MB each at N = 1000) is computed once per
    transport and cached with it (`basis_s`). A fit (`solve_s`) is then one pass over T for Tᵀb
    and, for "noise", the scaled lasso's warm-started solves on all pixels (`ActiveSet`;
    together about one bordered factorisation of the final support, O(k³)); for "cv", the K
    folds' warm-started λ paths and one solve on all pixels warm-started on the folds' supports
    at the chosen λ; with ``lambda_ratio`` fixed, only the last. The refinement (`refine_s`) ray
    traces at most ``max_traces`` shadow images.

    The rendered image is H c + Σ_k s_k T_k: sources of irradiance s_k at ω_k plus SH radiance
    c = g a, non-negative on the whole sphere (`Lighting`), which transfers to other scenes as is.
    """

    name = "sparse"
    default_directions = DEFAULT_DIRECTIONS  # measured (docs/results.md §12), not the paper's 977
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

    def __init__(
        self,
        lambda_rule="noise",
        *,
        cv_folds=5,
        block_fraction=0.125,
        cv_rule="min",
        refine=True,
        refine_sources=3,
        max_traces=150,
        merge_radius=1.5,
        random_state=0,
        lambda_ratio=None,
    ):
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
            full = transport.projection
            fold = fold_layout(transport, K, self.block_fraction, self.random_state) if K else None
            if K:
                full.split(fold)  # the folds' Gram data, computed once per transport and layout
            g, W, Q_cone = full.nonnegative_lobes  # computed once per transport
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
            ratios = lambda_path()
            path, self.noise_sigma_ = [], None
            # The selection on all pixels, then the per-channel refit on its support: the linear
            # terms F = [q_y, 1, q_1 … q_C], so that f = q_y − dλ for c = at(λ/λ_max).
            solver = ActiveSet(full.Q, np.column_stack([q_y, np.ones(N), full.project(Utb)]))

            def at(r):
                return np.concatenate([[1.0, -d * lam_max * r], np.zeros(C)])

            kkt = 0.0
            if self.lambda_ratio is not None:
                ratio = float(self.lambda_ratio)
                if ratio < 1 and lam_max > 0:
                    kkt = solver.solve(at(ratio))
            elif self.lambda_rule == "cv":
                path, supports = cross_validate(full, fold, y, u_y, u_ho, lam_max, ratios, self.block_fraction)
                j = choose(path, self.cv_rule)
                ratio = float(ratios[j])
                if j > 0 and lam_max > 0:  # warm-started on the folds' supports at λ
                    solver.start(supports[j])
                    kkt = solver.solve(at(ratio))
            else:
                ratio, self.noise_sigma_, kkt = scaled_lasso(solver, at, full, y, u_y, q_y, lam_max)
            self.cv_path_ = readonly(np.column_stack([ratios[: len(path)], np.asarray(path).reshape(-1, 2)]))
            # The lighting at that λ, with the smooth part in the cone of non-negative radiance
            # (class Notes, step 3), warm-started on the support of the free-SH selection.
            J = W.shape[1]
            q_cone = np.vstack([Utb, W.T @ Utb])
            penalty = np.concatenate([np.full(N, d * lam_max * ratio), np.zeros(J)])  # sources pay λ, lobes not
            warm = np.zeros((N + J, 1))
            warm[solver.support] = 1.0
            z, kkt_sel = nnls_with_lobes(Q_cone, q_cone.mean(axis=1) - penalty, N, x0=warm)
            selected = np.flatnonzero(z[:N, 0] > 0)
            # Refit per channel without the ℓ1 bias: the selected sources and any lobes.
            z, kkt_fit = nnls_with_lobes(Q_cone, q_cone, N, x0=np.repeat(z, C, axis=1), sources=selected)
            # The λ rule's solves only choose λ (and warm-start the selection); the guard is on the
            # problems whose solution is the lighting.
            self.lambda_rule_kkt_, kkt = kkt, max(kkt_sel, kkt_fit)
            S, s, lobes = selected, z[selected], z[N:]
            self.support_ = S
            obs = full.observability
        self.lambda_ = lam_max * ratio
        self.lambda_ratio_ = ratio
        self.observability_ = obs
        directions = transport.omega[S]
        source_obs = obs[S]
        refined, merged = [], []
        self.n_traces_ = 0
        if self.refine and len(S) and self.refine_sources and self.max_traces:
            with self._timed("refine_s"):
                directions, s, lobes, source_obs, refined, merged, kkt_r, self.n_traces_ = refine(
                    transport,
                    b,
                    Utb,
                    S,
                    s,
                    lobes,
                    refine_sources=self.refine_sources,
                    max_traces=self.max_traces,
                    merge_radius=self.merge_radius,
                )
            kkt = max(kkt, kkt_r)
        sh = (g @ lobes).T  # (C, 9): non-negative radiance on the whole sphere
        keep = np.any(s > 0, axis=1)
        directions, s, source_obs = directions[keep], s[keep], source_obs[keep]
        order = np.argsort(-s.mean(axis=1), kind="stable")
        directions, s, source_obs = directions[order], s[order], source_obs[order]
        self.kkt_ = kkt
        if kkt > KKT_FAIL:
            raise RuntimeError(f"SparseMethod: KKT conditions violated (scaled violation {kkt:.3g} > {KKT_FAIL:g})")
        if kkt > KKT_TOL:
            warnings.warn(
                f"SparseMethod: KKT conditions met only to {kkt:.3g} (tolerance {KKT_TOL:g}); the lighting is returned",
                ConvergenceWarning,
                stacklevel=2,
            )
        params = {
            "lambda": float(self.lambda_),
            "lambda_ratio": float(self.lambda_ratio_),
            "lambda_max": float(lam_max),
            "lambda_rule": (
                "fixed ratio to lambda_max (lambda_ratio parameter)"
                if self.lambda_ratio is not None
                else f"{K}-fold block cross-validation of the refit model, rule {self.cv_rule!r}"
                if K
                else "scaled lasso: lambda = sigma * sqrt(2 log N max_k ||(I-P)T_k||^2) / d, sigma the residual RMS"
            ),
            "noise_sigma": self.noise_sigma_,
            "cv_path": [[float(v) for v in row] for row in self.cv_path_],
            "n_support": int(len(S)),
            "n_lobes": int(np.sum(np.any(lobes > 0, axis=1))),
            "n_sources": int(len(s)),
            "kkt_violation": float(kkt),
            "lambda_rule_kkt_violation": float(self.lambda_rule_kkt_),
            "refined": refined,
            "merged": merged,
            "n_traces": int(self.n_traces_),
            "source_observability": [float(v) for v in source_obs],
            "observability": _summarise_observability(obs, transport.solid_angle),
        }
        return Lighting(sh, directions, s, params=params)


def _summarise_observability(obs, solid_angle):
    """JSON summary of the (N,) observability: quantiles and the poorly observed solid angle."""
    frac = lambda t: float(np.sum(solid_angle[obs < t]) / np.sum(solid_angle))  # noqa: E731
    return {
        "definition": "||(I-P) T_k|| / max_j ||(I-P) T_j||, P = projection onto the 9 harmonic images",
        "quantiles": {f"q{int(p)}": float(np.percentile(obs, p)) for p in (5, 25, 50, 75, 95)},
        "fraction_below_0.05": frac(0.05),
        "fraction_below_0.2": frac(0.2),
    }
