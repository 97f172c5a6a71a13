"""The harmonic projection of a transport, in exact Gram form (paper Sec. 4.2; DESIGN.md §2 steps 4–5).

With T the (d, N) directional source images and Y_Ω = Y(ω_k) Ω_k the (N, 9) real SH of order ≤ 2
weighted by the cells' solid angles, the 9 harmonic images are H = T Y_Ω (cast shadows included)
and P = H (HᵀH)⁻¹ Hᵀ projects onto their span. Everything the methods need of P derives from the
Gram matrix G = TᵀT, never from a (d, N) residual matrix:

- HᵀT = Y_Ωᵀ G (9, N) and HᵀH = HᵀT Y_Ω (9, 9);
- Q = Tᵀ(I − P)T = G − (HᵀT)ᵀ (HᵀH)⁻¹ HᵀT (N, N), the Gram matrix of the residual images
  R_k = (I − P) T_k, whose diagonal gives ‖R_k‖² (Eq. 5–6);
- for an image b with u = Tᵀb: Tᵀ(I − P)b = u − (HᵀT)ᵀ(HᵀH)⁻¹ Y_Ωᵀ u, and the SH part that
  completes sources s into b, c = (HᵀH)⁻¹ (Y_Ωᵀ u − HᵀT s) (DESIGN.md §2, transfer).

`Transport.projection` computes one `HarmonicProjection` per transport, once; its arrays are
read-only and its derived data (the span basis, the unit-residual PCA, the held-out folds) are
computed on first use and kept with it. The paper method, `sparse` and the experiments all use it.
"""

import hashlib
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ._arrays import readonly
from .sphere import nonnegative_sh_lobes

__all__ = ["HarmonicProjection", "Fold"]

# Rows of T converted to float64 at a time for a held-out fold's exact Gram product.
_BLOCK_ROWS = 4096
# Eigenvalues of TᵀT below this fraction of the largest are taken as zero by `span_weights` (the
# span of T to working precision: the float32 T has ~1e-7 relative error, squared ~1e-14 in G).
_SPAN_RTOL = 1e-10
# ‖R_k‖ is floored here so that a direction whose image lies wholly in the harmonic span (no
# cast shadow in view) does not divide by zero.
_NORM_FLOOR = 1e-300


@dataclass(frozen=True)
class Fold:
    """One fold of a pixel split: the projection of the other folds' pixels and this fold's Gram pieces.

    Attributes
    ----------
    train : HarmonicProjection
        On the pixels outside the fold (G − G_f, HᵀT − H_fᵀT_f).
    HtT : (9, N) float64
        H_fᵀ T_f over the fold's pixels.
    HtH : (9, 9) float64
        H_fᵀ H_f over the fold's pixels.
    n_pixels : int
    """

    train: "HarmonicProjection"
    HtT: np.ndarray
    HtH: np.ndarray
    n_pixels: int


class HarmonicProjection:
    """P = H(HᵀH)⁻¹Hᵀ of a set of pixels in Gram form (module docstring).

    Parameters
    ----------
    G : (N, N) float64
        TᵀT over the pixels.
    Y_omega : (N, 9) float64
        Y(ω_k) Ω_k, so that H = T Y_Ω.
    HtT : (9, N) float64, optional
        HᵀT, when known (a fold's); else Y_Ωᵀ G.
    T : (d, N) array, optional
        The source images themselves. A transport's own projection has them (`split` and
        `span_weights` need them and G); a fold's training projection keeps neither.

    Attributes
    ----------
    G : (N, N) float64 or None
        TᵀT, kept by a transport's own projection (None for a fold's).
    Y_omega : (N, 9) float64
    HtT : (9, N) float64
        HᵀT.
    HtH : (9, 9) float64
        HᵀH.
    Minv_HtT : (9, N) float64
        (HᵀH)⁻¹ HᵀT.
    Q : (N, N) float64
        Tᵀ(I − P)T, symmetric positive semidefinite.
    residual_sq : (N,) float64
        ‖(I − P) T_k‖² ≥ 0, the diagonal of Q.
    """

    def __init__(self, G, Y_omega, HtT=None, *, T=None):
        self.Y_omega = readonly(Y_omega)
        self.HtT = readonly(Y_omega.T @ G if HtT is None else HtT)
        self.HtH = readonly(self.HtT @ Y_omega)
        self.Minv_HtT = readonly(np.linalg.solve(self.HtH, self.HtT))
        Q = G - self.HtT.T @ self.Minv_HtT
        self.Q = readonly(0.5 * (Q + Q.T))
        self.residual_sq = readonly(np.maximum(np.diag(self.Q), 0.0))
        self.G, self._T = (readonly(G), T) if T is not None else (None, None)
        self._folds = {}

    @property
    def n_directions(self):
        return self.Q.shape[0]

    @cached_property
    def norms(self):
        """‖R_k‖ = ‖(I − P) T_k‖, (N,) float64, floored at 1e-300 (paper Eq. 6's normalisation)."""
        return readonly(np.sqrt(np.maximum(self.residual_sq, _NORM_FLOOR)))

    @cached_property
    def observability(self):
        """How well the image observes light from each grid direction: (N,) float64 in [0, 1].

        o_k = ‖(I − P) T_k‖ / max_j ‖(I − P) T_j‖, the norm of source k's image (unit irradiance)
        outside the span of the 9 harmonic images — the part of its effect that smooth lighting
        cannot mimic: its cast and attached shadows in view. o_k = 0 means the image is blind to
        light from ω_k beyond its low-frequency shading (e.g. a shadow that falls outside the view);
        the recovered irradiance there is a guess.
        """
        r = np.sqrt(self.residual_sq)
        top = float(r.max(initial=0.0))
        return readonly(r / top if top > 0 else np.zeros_like(r))

    # -- images in Gram form ------------------------------------------------------------------
    def project(self, u):
        """Tᵀ(I − P)v from u = Tᵀv, (N,) or (N, C)."""
        return u - self.Minv_HtT.T @ (self.Y_omega.T @ u)

    def residual_correlation(self, u):
        """Aᵀr for the unit-norm residuals A = [R_k/‖R_k‖] and r = (I − P)v, from u = Tᵀv: (N,) or (N, C)."""
        q = self.project(u)
        return q / (self.norms if q.ndim == 1 else self.norms[:, None])

    def sh_fit(self, h, support, s):
        """SH coefficients c = (HᵀH)⁻¹(Hᵀv − (HᵀT)_S s) completing sources s on ``support`` into v.

        Parameters
        ----------
        h : (9,) or (9, C) float64
            Hᵀv = Y_Ωᵀ Tᵀv.
        support : (k,) int
            Grid indices of the sources.
        s : (k,) or (k, C) float64
            Their irradiances.

        Returns
        -------
        c : (9,) or (9, C) float64
        """
        return np.linalg.solve(self.HtH, h - self.HtT[:, support] @ s)

    def sh_for(self, u, s):
        """SH coefficients c' = (HᵀH)⁻¹Hᵀ(v − T s) for sources s (N,) on the whole grid, from u = Tᵀv (N,)."""
        return np.linalg.solve(self.HtH, self.Y_omega.T @ u - self.HtT @ s)

    # -- derived data, computed on first use ---------------------------------------------------
    @cached_property
    def unit_residual_pca(self):
        """PCA of the unit-norm residual images A (paper Eq. 7), from their Gram matrix.

        Returns
        -------
        AtA : (N, N) float64
            AᵀA = Q / (‖R‖‖R‖ᵀ).
        eigval : (N,) float64
            Eigenvalues ≥ 0 of the centred J AᵀA J (J = I − 11ᵀ/N), largest first.
        eigvec : (N, N) float64
            Their eigenvectors, as columns.
        """
        N = self.n_directions
        AtA = self.Q / np.outer(self.norms, self.norms)
        J = np.eye(N) - 1.0 / N  # centring: A − μ1ᵀ = A J
        eigval, eigvec = np.linalg.eigh(J @ AtA @ J)
        return readonly(AtA), readonly(np.clip(eigval[::-1], 0, None)), readonly(eigvec[:, ::-1])

    @cached_property
    def _span_basis(self):
        if self.G is None:
            raise ValueError("span_weights needs the transport's projection (HarmonicProjection(..., T=...))")
        ev, U = np.linalg.eigh(self.G)
        keep = ev > _SPAN_RTOL * ev.max()
        return readonly(U[:, keep]), readonly(ev[keep])

    @cached_property
    def nonnegative_lobes(self):
        """The cone of non-negative order-2 radiance (`sphere.nonnegative_sh_lobes`) as images, in Gram form.

        Lobe j of SH coefficients g_j has the image H g_j = T w_j with w_j = Y_Ω g_j, so its Gram
        products with the sources and with the other lobes follow from TᵀT.

        Returns
        -------
        g : (9, J) float64
            The lobes' SH coefficients.
        W : (N, J) float64
            Y_Ω g: each lobe as weights on the grid's source images.
        Q : (N + J, N + J) float64
            The Gram matrix of the N source images followed by the J lobe images:
            [[TᵀT, TᵀT W], [Wᵀ TᵀT, Wᵀ TᵀT W]].
        """
        if self.G is None:
            raise ValueError("nonnegative_lobes needs the transport's projection (HarmonicProjection(..., T=...))")
        g = nonnegative_sh_lobes()
        W = self.Y_omega @ g
        GW = self.G @ W
        Q = np.block([[self.G, GW], [GW.T, W.T @ GW]])
        return g, readonly(W), readonly(0.5 * (Q + Q.T))

    def span_weights(self, u):
        """x minimising ‖T x − v‖ over all real x (N,), from u = Tᵀv (N,): the least-squares image T x.

        Every method's image lies in span(T) (harmonic images are T Y_Ω; SDP, Haar and the sources
        sit on the grid), so ‖v − T x‖ bounds their error from below: the experiments' floor.
        Eigenvalues of TᵀT below 1e-10 × the largest are dropped.
        """
        U, ev = self._span_basis
        return U @ ((U.T @ u) / ev)

    def split(self, fold):
        """The projection of each fold's complement and the fold's own Gram pieces, for cross-validation.

        Parameters
        ----------
        fold : (d,) int
            The fold of each pixel, 0 … K−1.

        Returns
        -------
        list of Fold, one per fold index 0 … max(fold); computed once per distinct ``fold``
        (keyed by its content).
        """
        fold = np.ascontiguousarray(fold, dtype=np.int64)
        key = hashlib.sha256(fold.tobytes()).hexdigest()
        if key not in self._folds:
            if self._T is None:
                raise ValueError("split needs the transport's source images (HarmonicProjection(..., T=...))")
            folds = []
            for f in range(int(fold.max(initial=-1)) + 1):
                rows = np.flatnonzero(fold == f)
                G_f = np.zeros_like(self.G)
                for start in range(0, len(rows), _BLOCK_ROWS):
                    blk = self._T[rows[start : start + _BLOCK_ROWS]].astype(np.float64)
                    G_f += blk.T @ blk
                HtT_f = self.Y_omega.T @ G_f
                train = HarmonicProjection(self.G - G_f, self.Y_omega, self.HtT - HtT_f)
                folds.append(Fold(train, readonly(HtT_f), readonly(HtT_f @ self.Y_omega), len(rows)))
            self._folds[key] = folds
        return self._folds[key]
