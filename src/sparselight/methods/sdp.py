"""SDP: order-10 SH lighting kept non-negative by a semidefinite constraint (Shirdhonkar & Jacobs 2005).

The lighting is L_c(ω) = Σ_j c_j Y_j(ω) over the (L+1)² = 121 real orthonormal SH of degree ≤ L = 10
(`sparselight.sphere`), fitted to the 121 harmonic images H = T · diag(Ω) · Y (cast shadows included,
`Transport.harmonic_images`). Non-negative lighting is imposed through an extension of Szegő's
theorem [1]: the matrix

    M(c)_ij = ∫_D L_c(ω) Y_i(ω) Y_j(ω) dω,        i, j over the 36 SH of degree ≤ 5,

must be positive semidefinite. M(c) ⪰ 0 ⇔ ∫_D L_c q² dω ≥ 0 for every polynomial q of degree ≤ 5,
which is *necessary* (not sufficient) for L_c ≥ 0 on D. M is linear in c; its linear map is built
here by quadrature, not Gaunt tables: L_c Y_i Y_j is a spherical polynomial of degree ≤ 10 + 5 + 5 = 20,
integrated exactly by a product rule, Gauss–Legendre in z = cos θ times a uniform rule in φ
(`sdp_constraint_tensor`).

Domain D (``domain``)
---------------------
Principle: *constrain the lighting where it exists.* In sparselight light exists only on the upper
hemisphere (DESIGN.md §1): T holds only directions with ω_z > 0, and `Lighting.render` and
`Lighting.to_envmap` ignore everything below the horizon. The default is therefore
``domain="hemisphere"``, D = {ω_z > 0}: M ⪰ 0 is then a necessary condition for exactly the physical
requirement, L ≥ 0 where light can be seen. The published full-sphere form (``domain="sphere"``,
D = S²) is necessary for L ≥ 0 on the whole sphere. With upper-hemisphere data it has two defects:
it demands non-negativity of values below the horizon that no image constrains and that are thrown
away, and it does not imply the hemisphere condition, since positive (invisible) light below the
horizon can pay for negative light above it in ∫_{S²} L q². It is offered for fidelity to [1].

Conditioning (``rcond``)
------------------------
Restricted to the hemisphere, the 121 SH of degree ≤ 10 are nearly linearly dependent: the Gram
matrix G = ∫_{z>0} Y Yᵀ dω has eigenvalues from 1 down to 1e-14. A hemisphere function in the last
directions of that span needs SH coefficients up to 10⁷ times its size; an exact fit uses them, and
its lighting then renders as noise through the float32 harmonic images of `Transport` (measured: RMS
500 on the 255 scale on the 128² teacup). So the fit works in an orthonormal basis on D of the
span, Q = Y S with S = V_a / sqrt(λ_a) (G = V Λ Vᵀ), keeping the directions with
sqrt(λ_a) ≥ rcond · sqrt(λ_max): coefficients stay within 1/rcond of the lighting's size on D.
rcond = 3e-5 keeps 115 of 121 directions on the hemisphere; against the untruncated fit it costs
0.1–0.4 RMS and leaves render − fit ≤ 0.05 (255 scale) on the teacup (three test lightings). Over
the sphere G = I and nothing is dropped. The constraint is stated the same way, in an orthonormal
basis on D of the test polynomials q (a congruence Sqᵀ M Sq, which leaves M ⪰ 0 unchanged when
nothing is dropped — the case for degree 5), so the reported smallest eigenvalue is
min ∫_D L q² dω over q with ∫_D q² = 1, in radiance units.

Both forms let L_c dip below zero (the constraint is only necessary); every fit measures how much on
a dense grid of the upper hemisphere and reports it (``min_radiance``, ``negative_power_fraction``).

References
----------
.. [1] S. Shirdhonkar, D. W. Jacobs, "Non-negative lighting and specular object recognition",
   IEEE International Conference on Computer Vision (ICCV), 2005.
.. [2] X. Mei, H. Ling, D. W. Jacobs, "Illumination recovery from image with cast shadows via sparse
   representation", IEEE TIP 20(8), 2011, Sec. 6.1.2.
"""

from functools import lru_cache
from numbers import Integral, Real

import numpy as np

from ..lighting import Lighting
from ..sphere import fibonacci_hemisphere, real_sh, sh_count
from ..solvers.conic import cvxpy, solve_conic
from .base import Interval, Method, Options

__all__ = ["SDPMethod", "sdp_constraint_tensor", "sdp_constraint_matrix", "domain_basis", "negative_part"]

# Directions of the dense upper-hemisphere grid on which the negative part of every fit is measured:
# a Fibonacci spiral with equal solid angle 2π/n each, ~1.1° apart, far finer than degree-10 detail.
_DENSE_DIRECTIONS = 16384
_DOMAINS = ("hemisphere", "sphere")


@lru_cache(maxsize=16)
def _product_rule(degree, domain):
    """Nodes (n, 3) and weights (n,) in sr, exact for spherical polynomials of ``degree`` on the domain.

    Averaging a degree-p spherical polynomial over φ leaves a polynomial of degree ≤ p in z, which
    n_z Gauss–Legendre nodes integrate exactly for p ≤ 2 n_z − 1; n_φ uniform φ nodes integrate
    e^{imφ} exactly for 0 < |m| < n_φ (to 0). Over the hemisphere the z rule lives on [0, 1].
    """
    n_z = degree // 2 + 1
    n_phi = degree + 1
    x, w = np.polynomial.legendre.leggauss(n_z)
    if domain == "hemisphere":
        z, wz = 0.5 * (x + 1.0), 0.5 * w  # z ∈ [−1, 1] → [0, 1]
    else:
        z, wz = x, w
    phi = 2.0 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    omega = np.stack([np.outer(r, np.cos(phi)).ravel(), np.outer(r, np.sin(phi)).ravel(), np.repeat(z, n_phi)], axis=1)
    weights = np.repeat(wz, n_phi) * (2.0 * np.pi / n_phi)
    return omega, weights


def _check_domain(domain):
    if domain not in _DOMAINS:
        raise ValueError(f"domain must be 'hemisphere' or 'sphere'; got {domain!r}")


@lru_cache(maxsize=16)
def _constraint_tensor(order, psd_order, domain):
    omega, w = _product_rule(order + 2 * psd_order, domain)
    Y = real_sh(order, omega)
    Yq = Y[:, : sh_count(psd_order)]
    A = np.einsum("q,qi,qj,qk->ijk", w, Yq, Yq, Y, optimize=True)
    A = 0.5 * (A + A.transpose(1, 0, 2))  # symmetric to the last bit
    A.setflags(write=False)
    return A


def sdp_constraint_tensor(order=10, psd_order=5, domain="hemisphere"):
    """The linear map c ↦ M(c) of the semidefinite constraint, by exact quadrature.

    Parameters
    ----------
    order : int, default=10
        Largest SH degree of the lighting.
    psd_order : int, default=5
        Largest SH degree of the harmonics Y_i, Y_j indexing M.
    domain : {"hemisphere", "sphere"}, default="hemisphere"
        Integrate over ω_z > 0 or over the whole sphere (module docstring).

    Returns
    -------
    A : (J', J', J) float64, read-only
        A[i, j, k] = ∫_D Y_i Y_j Y_k dω, J' = (psd_order+1)², J = (order+1)²; M(c) = A @ c.
    """
    _check_domain(domain)
    return _constraint_tensor(int(order), int(psd_order), domain)


def sdp_constraint_matrix(coefficients, psd_order=5, domain="hemisphere"):
    """M(c) for SH radiance coefficients ``coefficients`` (J,): (J', J') float64 (see `sdp_constraint_tensor`)."""
    c = np.asarray(coefficients, dtype=np.float64)
    order = int(round(np.sqrt(c.shape[-1]))) - 1
    return sdp_constraint_tensor(order, psd_order, domain) @ c


@lru_cache(maxsize=16)
def _domain_basis(order, domain, rcond):
    J = sh_count(order)
    if domain == "sphere":  # the real SH are orthonormal on the sphere already
        S = np.eye(J)
    else:
        omega, w = _product_rule(2 * order, domain)
        Y = real_sh(order, omega)
        lam, V = np.linalg.eigh((Y * w[:, None]).T @ Y)
        keep = (lam > 0) & (lam >= rcond**2 * lam.max())
        S = V[:, keep] / np.sqrt(lam[keep])
    S.setflags(write=False)
    return S


def domain_basis(order, domain="hemisphere", rcond=3e-5):
    """An orthonormal basis on D of the span of the SH of degree ≤ ``order``, truncated at ``rcond``.

    With the Gram matrix G = ∫_D Y Yᵀ dω = V Λ Vᵀ (exact quadrature), the functions
    Q_a = Σ_j S[j, a] Y_j with S = V_a / sqrt(λ_a) are orthonormal on D. Directions with
    sqrt(λ_a) < rcond · sqrt(λ_max) are dropped: functions that nearly vanish on D, whose SH
    coefficients would be more than 1/rcond times their size there. Over the sphere S = I.

    Returns
    -------
    S : (J, r) float64, read-only
        J = (order+1)², r ≤ J kept directions.
    """
    _check_domain(domain)
    return _domain_basis(int(order), domain, float(rcond))


@lru_cache(maxsize=4)
def _dense_sh(order):
    Y = real_sh(order, fibonacci_hemisphere(_DENSE_DIRECTIONS)[0])
    Y.setflags(write=False)
    return Y


def negative_part(coefficients, omega=None):
    """How negative SH radiance is on the upper hemisphere.

    Parameters
    ----------
    coefficients : (C, J) or (J,) array_like
        SH radiance per channel.
    omega : (n, 3) array_like, optional
        Equal-solid-angle directions to measure on; default a Fibonacci spiral of 16384.

    Returns
    -------
    min_radiance : (C,) float64
        min_ω L(ω) (radiance units).
    negative_fraction : (C,) float64
        ∫ max(0, −L) dω / ∫ |L| dω: the share of the absolute power that is negative (0 when L ≥ 0).
    """
    c = np.atleast_2d(np.asarray(coefficients, dtype=np.float64))
    order = int(round(np.sqrt(c.shape[1]))) - 1
    Y = _dense_sh(order) if omega is None else real_sh(order, np.asarray(omega, dtype=np.float64))
    L = Y @ c.T  # (n, C) radiance
    absolute = np.abs(L).sum(axis=0)
    negative = np.maximum(-L, 0.0).sum(axis=0)
    fraction = np.divide(negative, absolute, out=np.zeros_like(negative), where=absolute > 0)
    return L.min(axis=0), fraction


class SDPMethod(Method):
    """Order-10 SH lighting with a semidefinite non-negativity constraint (Shirdhonkar & Jacobs 2005).

    Parameters
    ----------
    order : int, default=10
        Largest SH degree L of the lighting; (L+1)² = 121 coefficients per channel (the paper's SDP).
    psd_order : int, default=5
        Largest degree of the harmonics indexing the constraint matrix M (36 × 36 for 5).
    domain : {"hemisphere", "sphere"}, default="hemisphere"
        Where M integrates: the upper hemisphere, where light exists here, or the whole sphere as
        published (module docstring gives the reasons for the default).
    rcond : float, default=3e-5
        Lighting directions whose SH coefficients would exceed 1/rcond times their size on the
        domain are left out (module docstring, "Conditioning"); 0 keeps all 121.
    solver : {"auto", "clarabel", "scs"}, default="auto"
        cvxpy back-end; "auto" tries Clarabel (interior point), then SCS.

    Attributes
    ----------
    coef_ : (C, (L+1)²) float64
        SH radiance coefficients per channel (also the returned ``Lighting.sh``).
    n_basis_ : int
        Dimension of the lighting space after the ``rcond`` cut (121 when nothing is dropped).
    solver_ : list of str
        Solver that produced each channel's solution ("none" for an all-zero channel).
    status_ : list of str
        cvxpy status per channel ("optimal" or "optimal_inaccurate").
    min_eigenvalue_ : (C,) float64
        Smallest eigenvalue of the constraint matrix in the orthonormal test basis, i.e.
        min ∫_D L q² dω over ∫_D q² = 1 (radiance units; ≥ 0 up to solver tolerance).
    min_radiance_, negative_power_fraction_ : (C,) float64
        The negative part of the recovered lighting on a dense upper-hemisphere grid (`negative_part`).
    timings_ : dict
        ``basis_s``: basis images, Gram matrix, constraint map; ``solve_s``: the SDPs.

    Notes
    -----
    Per channel, with b the channel's d pixel values and H the (d, J) harmonic images::

        min_c ‖H c − b‖²   subject to   Σ_k c_k A_k ⪰ 0,   A_k[i, j] = ∫_D Y_i Y_j Y_k dω

    solved as c = S z over the orthonormal basis Q = Y S on D (module docstring), with basis images
    B = T · diag(Ω) · Q(ω) (computed directly, not as H S, which would magnify H's float32 error).
    cvxpy never sees the d rows: ‖B z − b‖² = zᵀ(BᵀB)z − 2 (Bᵀb)ᵀz + ‖b‖², so the solver gets the
    r × r Gram matrix and an r-vector, scaled by 1/(d·max|b|²) so that its tolerances are relative.
    The problem is compiled once and re-solved per channel with a new Bᵀb (a cvxpy Parameter).
    Paper: Mei et al. 2011 Sec. 6.1.2; Shirdhonkar & Jacobs 2005.

    Examples
    --------
    >>> from sparselight.methods.sdp import SDPMethod
    >>> SDPMethod(domain="sphere")
    SDPMethod(order=10, psd_order=5, domain='sphere', rcond=3e-05, solver='auto')
    """

    name = "sdp"
    _parameter_constraints = {
        "order": [Interval(Integral, 0, 20)],
        "psd_order": [Interval(Integral, 0, 10)],
        "domain": [Options(*_DOMAINS)],
        "rcond": [Interval(Real, 0, 1, closed="left")],
        "solver": [Options("auto", "clarabel", "scs")],
    }

    def __init__(self, order=10, psd_order=5, *, domain="hemisphere", rcond=3e-5, solver="auto"):
        self.order = order
        self.psd_order = psd_order
        self.domain = domain
        self.rcond = rcond
        self.solver = solver

    def _fit(self, transport, b):
        cp = cvxpy()
        d, channels = b.shape
        rcond = float(self.rcond)
        with self._timed("basis_s"):
            S = domain_basis(self.order, self.domain, rcond)  # (J, r): c = S z
            Sq = domain_basis(self.psd_order, self.domain, rcond)  # (J', r'): orthonormal test basis
            # Basis images of the orthonormal lights Q_a, like Transport.harmonic_images (Sec. 4.2).
            weights = (real_sh(self.order, transport.omega) @ S) * transport.solid_angle[:, None]
            B = (transport.T @ weights.astype(np.float32)).astype(np.float64)
            gram = B.T @ B
            gram = 0.5 * (gram + gram.T)
            Btb = B.T @ b  # (r, C)
            A = sdp_constraint_tensor(self.order, self.psd_order, self.domain)  # (J', J', J)
            Aq = np.einsum("ai,abk,bj->ijk", Sq, A, Sq, optimize=True)  # (r', r', J): test basis Q'
            Az = Aq @ S  # (r', r', r): M in terms of z
            Az = 0.5 * (Az + Az.transpose(1, 0, 2))
        r, rq = S.shape[1], Sq.shape[1]

        coef = np.zeros((channels, S.shape[0]))
        solvers, statuses = [], []
        with self._timed("solve_s"):
            # Sec. 6.1.2, [1]: min zᵀPz − 2qᵀz  s.t.  Σ_a z_a Az_a ⪰ 0, in scaled units (Notes).
            z = cp.Variable(r)
            q = cp.Parameter(r)
            M = cp.reshape(Az.reshape(rq * rq, r) @ z, (rq, rq), order="C")
            objective = cp.quad_form(z, cp.psd_wrap(gram / d)) - 2 * (q @ z)
            problem = cp.Problem(cp.Minimize(objective), [M >> 0])
            for ch in range(channels):
                scale = float(np.max(np.abs(b[:, ch])))
                if scale == 0.0:  # a black channel: c = 0 is the solution
                    solvers.append("none")
                    statuses.append("optimal")
                    continue
                q.value = Btb[:, ch] / (d * scale)
                used, status = solve_conic(problem, self.solver, f"SDPMethod: the semidefinite program of channel {ch}")
                coef[ch] = S @ np.asarray(z.value, dtype=np.float64) * scale
                solvers.append(used)
                statuses.append(status)

        min_eig = np.array([np.linalg.eigvalsh(Aq @ coef[ch]).min() for ch in range(channels)])
        min_radiance, negative_fraction = negative_part(coef)
        self.coef_ = coef
        self.n_basis_ = r
        self.solver_ = solvers
        self.status_ = statuses
        self.min_eigenvalue_ = min_eig
        self.min_radiance_ = min_radiance
        self.negative_power_fraction_ = negative_fraction
        params = {
            "n_basis": r,
            "solver_used": solvers,
            "solver_status": statuses,
            "min_eigenvalue": min_eig.tolist(),
            "min_radiance": min_radiance.tolist(),
            "negative_power_fraction": negative_fraction.tolist(),
        }
        return Lighting(coef, np.zeros((0, 3)), np.zeros((0, channels)), params=params)
