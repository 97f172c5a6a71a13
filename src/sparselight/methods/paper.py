"""The paper's method: Algorithm 1 of Mei, Ling & Jacobs (TIP 2011), as published.

Harmonic subspace + sparse non-negative directional sources on the residual, PCA-reduced and
solved by ℓ1-regularised least squares with the truncated-Newton interior-point method of Kim et
al. (2007). Improvements belong in another method; this one stays faithful.
"""

from numbers import Integral, Real

import numpy as np

from ..errors import InputError
from ..lighting import Lighting
from ..solvers import l1ls_nonneg
from .base import Interval, Method, Options, top_k

# λ = 0.01 (Sec. 6.1.2) is an absolute number, so its effect depends on the image's scale. The paper
# reports RMS on a 0..255 scale, but its Fig. 2 shows ℓ1 coefficients up to ~0.3 on unit-norm residual
# images, which only fits images on a 0..1 scale (MATLAB's im2double). The image is therefore scaled
# so that its maximum over the geometry pixels is 1 before the solve, and the lighting scaled back.
_PAPER_SCALE = 1.0


class PaperMethod(Method):
    """Sparse representation for inverse lighting (paper Algorithm 1).

    Parameters
    ----------
    lam : float, default=0.01
        λ of Eq. (11), for the image scaled to a maximum of 1 over the geometry pixels (Sec. 6.1.2;
        the scale is inferred from the coefficient magnitudes of Fig. 2).
    max_sources : int, default=100
        Directional sources kept: the largest x_k (Sec. 6.1.2, "about 100").
    n_components : int or "auto", default="auto"
        m, the PCA dimension of Eq. (7). The paper does not state it and requires m < N
        (Sec. 4.3: the reduced system must be under-determined). "auto" keeps the smallest m that
        explains 99% of the variance of the unit-norm residual images, capped at N/2 so that the
        system stays under-determined by a factor of at least two.
    projection : {"pca", "random"}, default="pca"
        "random": a Gaussian random projection with unit-norm rows instead of PCA (Sec. 6.3.4,
        Fig. 12; as in Wright et al. 2009), applied to the residuals without centring.
    tol : float, default=1e-3
        Relative duality-gap tolerance of l1_ls (its default).
    newton_solver : {"auto", "cholesky", "pcg"}, default="auto"
        How l1_ls solves its Newton systems (`sparselight.solvers.l1ls_nonneg`): "pcg" is the
        original's truncated Newton; "auto" factorises them exactly at the paper's sizes, which
        is 7–9× faster with the same Newton steps and result.
    random_state : int, default=0
        Seed of the random projection.

    Notes
    -----
    With H the 9 harmonic images (cast shadows included) and P = H(HᵀH)⁻¹Hᵀ (Sec. 4.2):
    residuals R_k = T_k − P T_k, A = [R_k/‖R_k‖], r = I − P I (Eq. 5–6); PCA of A gives μ and W
    (m × d) and A* = W(A − μ1ᵀ), b* = W(r − μ) (Eq. 7); then (Eq. 11)

        x = argmin_{x ≥ 0} ‖A* x − b*‖² + λ Σ_k x_k.

    Everything is computed from Gram products (TᵀT, HᵀT, Tᵀb), which is exact: with
    C = AᵀA centred, C = VΛVᵀ, A* = Λ_m^½ V_mᵀ and b* = Λ_m^-½ V_mᵀ (A − μ1ᵀ)ᵀ(r − μ).
    The image is rendered as P I + Σ_k x_k R_k/‖R_k‖ (Alg. 1 step 9), which is the physical
    lighting (DESIGN.md §2, transfer) of sources s_k = x_k/‖R_k‖ at ω_k plus SH radiance
    c' = (HᵀH)⁻¹Hᵀ(I − T s).
    """

    name = "paper"
    _parameter_constraints = {
        "lam": [Interval(Real, 0, None)],
        "max_sources": [Interval(Integral, 1, None)],
        "n_components": [Interval(Integral, 1, None), Options("auto")],
        "projection": [Options("pca", "random")],
        "tol": [Interval(Real, 0, 1, closed="neither")],
        "newton_solver": [Options("auto", "cholesky", "pcg")],
        "random_state": [Interval(Integral, 0, None)],
    }

    def __init__(
        self,
        lam=0.01,
        *,
        max_sources=100,
        n_components="auto",
        projection="pca",
        tol=1e-3,
        newton_solver="auto",
        random_state=0,
    ):
        self.lam = lam
        self.max_sources = max_sources
        self.n_components = n_components
        self.projection = projection
        self.tol = tol
        self.newton_solver = newton_solver
        self.random_state = random_state

    def _fit(self, transport, b):
        N = transport.n_directions
        with self._timed("basis_s"):
            basis = PaperBasis(transport)
            m = self._components(basis)
        scale = _PAPER_SCALE / max(float(b.max()), 1e-300)
        channels = b.shape[1]
        s = np.zeros((N, channels))
        sh = np.zeros((channels, 9))
        status, n_newton, n_pcg = [], 0, 0
        for c in range(channels):
            with self._timed("basis_s"):
                if self.projection == "pca":
                    A_red, b_red = basis.pca_problem(b[:, c] * scale, m)
                else:
                    A_red, b_red = basis.random_problem(b[:, c] * scale, m, self.random_state)
            with self._timed("solve_s"):
                res = l1ls_nonneg(A_red, b_red, self.lam, tol=self.tol, newton_solver=self.newton_solver)
            status.append(res.status)
            n_newton += res.n_newton
            n_pcg += res.n_pcg
            keep = top_k(res.x, self.max_sources)
            s[keep, c] = res.x[keep] / basis.norms[keep] / scale  # physical irradiance s_k = x_k / ‖R_k‖
            sh[c] = basis.sh_for(b[:, c], s[:, c])
        self.n_components_ = m
        self.status_ = status
        self.n_iter_ = n_newton
        self.n_pcg_ = n_pcg
        keep = np.any(s > 0, axis=1)
        params = {
            "n_components_used": int(m),
            "solver_status": status,
            "newton_iterations": n_newton,
            "pcg_iterations": n_pcg,
        }
        return Lighting(sh, transport.omega[keep], s[keep], params=params)

    def _components(self, basis):
        """m: as given (must be < N), or the basis's 99%-variance rule capped at N/2."""
        N = basis.transport.n_directions
        if self.n_components == "auto":
            return basis.auto_components()
        if self.n_components >= N:
            raise InputError(
                f"The 'n_components' parameter of PaperMethod must be < N = {N} (paper Sec. 4.3). Got "
                f"{self.n_components}."
            )
        return int(self.n_components)


class PaperBasis:
    """The image-independent part of Algorithm 1 for one transport, in exact Gram form.

    A view of the transport's `HarmonicProjection` (computed once per transport): the residual
    norms ‖R_k‖ and the PCA of the unit-norm residuals A = [R_k/‖R_k‖] (Sec. 4.2–4.3), from which
    the reduced problem of Eq. (7) is formed for each image.

    Attributes
    ----------
    transport : Transport
    projection : HarmonicProjection
    norms : (N,) float64
        ‖R_k‖, the residual norm of each directional source image.
    eigval, eigvec : (N,), (N, N) float64
        Eigen-decomposition of the centred AᵀA (the PCA of A), largest first.
    """

    def __init__(self, transport):
        self.transport = transport
        self.projection = transport.projection
        self.norms = self.projection.norms
        self.AtA, self.eigval, self.eigvec = self.projection.unit_residual_pca
        self._random = {}

    def auto_components(self):
        """The smallest m explaining 99% of the variance of A, at most N/2 (PaperMethod's "auto")."""
        frac = np.cumsum(self.eigval) / max(self.eigval.sum(), 1e-300)
        return int(min(np.searchsorted(frac, 0.99) + 1, self.transport.n_directions // 2))

    def pca_problem(self, b, m):
        """(A*, b*) of Eq. (7) for image b (d,) and m principal components: A* = Λ^½Vᵀ, b* = Λ^-½Vᵀ(A − μ1ᵀ)ᵀ(r − μ)."""
        lam, V = np.maximum(self.eigval[:m], 1e-300), self.eigvec[:, :m]
        corr = self.projection.residual_correlation(self.transport.adjoint(b))  # Aᵀr
        centred = corr - self.AtA.mean(axis=1)
        centred = centred - centred.mean()  # J (Aᵀr − AᵀA 1/N) = (A − μ1ᵀ)ᵀ(r − μ)
        return np.sqrt(lam)[:, None] * V.T, (V.T @ centred) / np.sqrt(lam)

    def reduced(self, b):
        """(A*, b*, scale, m) of Eq. (7) for image b (d,) scaled to a maximum of 1, m by the "auto" rule."""
        m = self.auto_components()
        scale = _PAPER_SCALE / max(float(b.max()), 1e-300)
        A_red, b_red = self.pca_problem(b * scale, m)
        return A_red, b_red, scale, m

    def random_problem(self, b, m, seed):
        """(W A, W r) for a Gaussian W (m × d) with unit-norm rows (Sec. 6.3.4), drawn from ``seed``."""
        proj = self.projection
        if (m, seed) not in self._random:
            rng = np.random.default_rng(seed)
            W = rng.standard_normal((m, self.transport.n_pixels))
            W /= np.linalg.norm(W, axis=1, keepdims=True)
            WT = self.transport.adjoint(W.T).T  # W T, (m, N)
            WH = WT @ proj.Y_omega
            WA = (WT - WH @ proj.Minv_HtT) / self.norms  # W R, unit-norm columns
            self._random[(m, seed)] = W, WH, WA
        W, WH, WA = self._random[(m, seed)]
        Htb = proj.Y_omega.T @ self.transport.adjoint(b)
        return WA, W @ b - WH @ np.linalg.solve(proj.HtH, Htb)

    def sh_for(self, b, s):
        """SH radiance c' = (HᵀH)⁻¹Hᵀ(b − T s) that completes sources s (N,) into the image b.

        DESIGN.md §2, transfer.
        """
        return self.projection.sh_for(self.transport.adjoint(b), s)

    def lighting(self, b, s, method="given"):
        """The gray `Lighting` of sources s (N,) on the grid plus the SH part `sh_for` gives."""
        keep = s > 0
        return Lighting(self.sh_for(b, s)[None, :], self.transport.omega[keep], s[keep][:, None], method=method)

    def truncate(self, b, lighting_all, k):
        """The paper's gray lighting keeping the k largest x_k = s_k ‖R_k‖ of a fit with all sources (Fig. 13).

        ``lighting_all``'s sources on the grid, s (N,) (its channels averaged), are cut to the k
        largest coefficients x_k of Eq. (11) and the SH part is refitted to the image b (d,).
        """
        w, _ = lighting_all.grid_weights(self.transport)
        s = w.mean(axis=1)
        keep = top_k(s * self.norms, k)
        s_k = np.zeros_like(s)
        s_k[keep] = s[keep]
        return self.lighting(b, s_k, method="paper")
