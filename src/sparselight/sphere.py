"""Directions on the sphere: hemisphere sampling, solid angles, real spherical harmonics, lat-long maps.

Conventions (DESIGN.md §1), stated once here and used everywhere:

- z is up; a direction ω is a unit vector pointing from the scene *toward* the light; only the
  upper hemisphere (ω_z > 0) carries light.
- Polar angle θ is measured from +z, azimuth φ from +x toward +y:
  ω = (sin θ cos φ, sin θ sin φ, cos θ).
- Real spherical harmonics are orthonormal on the unit sphere, ∫ Y_j Y_j' dω = δ_jj', indexed
  j = l² + l + m for degree l and order m ∈ [−l, l]. They are defined without the Condon–Shortley
  phase in the real form, so that Y_1,−1 ∝ y, Y_1,0 ∝ z and Y_1,1 ∝ x with positive constants
  (the convention of Ramamoorthi & Hanrahan 2001 and Sloan's "Stupid SH tricks").
"""

from functools import lru_cache

import numpy as np
from scipy.spatial import cKDTree

__all__ = [
    "fibonacci_hemisphere",
    "sh_count",
    "real_sh",
    "equirect_directions",
    "equirect_solid_angle",
    "direction_to_equirect",
    "nearest_direction",
    "nonnegative_sh_lobes",
]

_GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))  # rad, 2π / φ²


def fibonacci_hemisphere(n):
    """Near-uniform directions on the upper hemisphere (paper Sec. 4.1, Alg. 1 step 1).

    A Fibonacci spiral with heights z_k = 1 − (k + ½)/n is equal-area in expectation: each point
    stands for a cell of solid angle Ω_k = 2π/n sr.

    Parameters
    ----------
    n : int
        Number of directions, n ≥ 1.

    Returns
    -------
    omega : (n, 3) float64
        Unit vectors with ω_z > 0.
    solid_angle : (n,) float64
        Ω_k in steradians; sums to 2π.
    """
    n = int(n)
    if n < 1:
        raise ValueError(f"the number of directions must be >= 1; got {n}")
    k = np.arange(n, dtype=np.float64)
    z = 1.0 - (k + 0.5) / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = k * _GOLDEN_ANGLE
    omega = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    return omega, np.full(n, 2.0 * np.pi / n)


def sh_count(order):
    """Number of real SH of degree ≤ ``order``: (order + 1)²."""
    return (int(order) + 1) ** 2


@lru_cache(maxsize=None)
def _legendre_norm(order):
    """Normalisation K_l^m = sqrt((2l+1)/(4π) · (l−m)!/(l+m)!) for 0 ≤ m ≤ l ≤ order."""
    from math import lgamma

    K = np.zeros((order + 1, order + 1))
    for ell in range(order + 1):
        for m in range(ell + 1):
            K[ell, m] = np.sqrt((2 * ell + 1) / (4 * np.pi) * np.exp(lgamma(ell - m + 1) - lgamma(ell + m + 1)))
    return K


def real_sh(order, omega):
    """Real orthonormal spherical harmonics up to degree ``order`` at unit directions.

    Parameters
    ----------
    order : int
        Largest degree L ≥ 0 (2 gives the 9 harmonics of the paper, 10 the 121 of the SDP baseline).
    omega : (n, 3) array_like
        Unit directions.

    Returns
    -------
    Y : (n, (L+1)²) float64
        Y[:, l² + l + m] = Y_l^m(ω), orthonormal over the sphere (module docstring).
    """
    order = int(order)
    if order < 0:
        raise ValueError(f"SH order must be >= 0; got {order}")
    omega = np.asarray(omega, dtype=np.float64)
    if omega.ndim != 2 or omega.shape[1] != 3:
        raise ValueError(f"omega must have shape (n, 3); got {omega.shape}")
    x, y, z = omega[:, 0], omega[:, 1], np.clip(omega[:, 2], -1.0, 1.0)
    n = omega.shape[0]
    sin_t = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.arctan2(y, x)

    # Associated Legendre P_l^m(z) without the Condon–Shortley phase, by the standard recurrences.
    P = np.zeros((order + 1, order + 1, n))
    P[0, 0] = 1.0
    for m in range(1, order + 1):
        P[m, m] = (2 * m - 1) * sin_t * P[m - 1, m - 1]
    for m in range(order):
        P[m + 1, m] = (2 * m + 1) * z * P[m, m]
    for m in range(order + 1):
        for ell in range(m + 2, order + 1):
            P[ell, m] = ((2 * ell - 1) * z * P[ell - 1, m] - (ell + m - 1) * P[ell - 2, m]) / (ell - m)

    K = _legendre_norm(order)
    Y = np.empty((n, sh_count(order)))
    sqrt2 = np.sqrt(2.0)
    for ell in range(order + 1):
        Y[:, ell * ell + ell] = K[ell, 0] * P[ell, 0]
        for m in range(1, ell + 1):
            Y[:, ell * ell + ell + m] = sqrt2 * K[ell, m] * np.cos(m * phi) * P[ell, m]
            Y[:, ell * ell + ell - m] = sqrt2 * K[ell, m] * np.sin(m * phi) * P[ell, m]
    return Y


def equirect_directions(width, height):
    """Direction of every texel centre of a W×H equirectangular map (DESIGN.md §1).

    Row r ↦ θ = π(r + ½)/H (row 0 at the zenith), column c ↦ φ = 2π(c + ½)/W.

    Returns
    -------
    omega : (H, W, 3) float64
    """
    theta = np.pi * (np.arange(height) + 0.5) / height
    phi = 2.0 * np.pi * (np.arange(width) + 0.5) / width
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    return np.stack(
        [st * np.cos(phi)[None, :], st * np.sin(phi)[None, :], np.broadcast_to(ct, (height, width))], axis=2
    )


def equirect_solid_angle(width, height):
    """Solid angle of the texels of each row: (2π/W)(cos θ_top − cos θ_bottom), (H,) float64 in sr.

    The rows sum to 4π/W, so the whole map sums to 4π exactly.
    """
    edges = np.pi * np.arange(height + 1) / height
    return (2.0 * np.pi / width) * (np.cos(edges[:-1]) - np.cos(edges[1:]))


def direction_to_equirect(omega, width, height):
    """Continuous texel coordinates (column, row) of unit directions; inverse of `equirect_directions`.

    Returns
    -------
    col, row : (n,) float64
        Continuous indices: the centre of texel (r, c) maps to exactly (c, r).
    """
    omega = np.asarray(omega, dtype=np.float64)
    theta = np.arccos(np.clip(omega[:, 2], -1.0, 1.0))
    phi = np.mod(np.arctan2(omega[:, 1], omega[:, 0]), 2.0 * np.pi)
    return phi / (2.0 * np.pi) * width - 0.5, theta / np.pi * height - 0.5


def nearest_direction(query, directions):
    """Index of the nearest of ``directions`` (N, 3) for each unit vector of ``query`` (n, 3): (n,) int."""
    tree = cKDTree(np.asarray(directions, dtype=np.float64))
    return tree.query(np.asarray(query, dtype=np.float64).reshape(-1, 3))[1]


# The cone of non-negative order-2 radiance is generated by squares of affine functions (t + μ·ω)²
# (`nonnegative_sh_lobes`); it is discretised by these offsets t (t = ∞: the constant) and, per
# offset, by the lobe axes μ: a Fibonacci spiral of _LOBE_AXES directions on each hemisphere
# (t = 0 is symmetric in μ, so the upper one suffices); with the linear lobes, 451, axes ~20° apart.
_LOBE_OFFSETS = (0.0, 0.5, 1.0, 2.0)
_LOBE_AXES = 50


@lru_cache(maxsize=None)
def _gauss_sphere(n_theta=8, n_phi=16):
    """A product quadrature on the sphere exact for polynomials of degree ≤ 2·n_theta − 1 in cos θ and
    trigonometric degree < n_phi in φ (Gauss–Legendre × uniform): directions (M, 3), weights (M,) in sr."""
    x, w = np.polynomial.legendre.leggauss(n_theta)
    phi = 2.0 * np.pi * np.arange(n_phi) / n_phi
    ct, ph = np.meshgrid(x, phi, indexing="ij")
    st = np.sqrt(1.0 - ct**2)
    dirs = np.stack([st * np.cos(ph), st * np.sin(ph), ct], axis=-1).reshape(-1, 3)
    weights = np.repeat(w, n_phi) * (2.0 * np.pi / n_phi)
    return dirs, weights


@lru_cache(maxsize=None)
def nonnegative_sh_lobes():
    """SH coefficients of lobes that generate the non-negative order-2 radiance, (9, J) float64, read-only.

    A quadratic polynomial f(ω) = [1, ω]ᵀ M [1, ω] is non-negative on the unit sphere exactly when
    M + τ·diag(−1, 1, 1, 1) ⪰ 0 for some τ (the S-lemma; on the sphere the added term is
    |ω|² − 1 = 0), i.e. when f is a sum of squares of affine functions (t + μ·ω)². Every
    non-negative radiance of SH order ≤ 2 is therefore a non-negative combination of such lobes,
    and every such combination is non-negative on the whole sphere. The lobes here discretise that
    cone: the constant, the linear 1 + μ·ω (a sum of such squares on the sphere; with them every
    non-negative a + b·ω with ‖b‖ below ~0.98 a is an exact combination), and (t + μ·ω)² for
    t ∈ {0, ½, 1, 2}, for unit axes μ on a Fibonacci spiral of 50 directions per hemisphere (both
    hemispheres but for t = 0: a lobe whose axis is below the horizon still lights the upper
    hemisphere). Each lobe is scaled to unit power over the whole sphere. The projection onto the
    9 real SH (module conventions) is exact: the integrands are polynomials of degree ≤ 4,
    integrated by a Gauss–Legendre × uniform product rule.
    """
    dirs, weights = _gauss_sphere()
    up, _ = fibonacci_hemisphere(_LOBE_AXES)
    axes = np.vstack([up, -up])
    lobes = [np.ones(len(dirs))] + [1.0 + dirs @ mu for mu in axes]
    for t in _LOBE_OFFSETS:
        for mu in up if t == 0 else axes:
            lobes.append((t + dirs @ mu) ** 2)
    lobes = np.array(lobes)  # (J, M) radiance at the quadrature nodes
    lobes /= (lobes @ weights)[:, None]  # unit power over the sphere
    g = (real_sh(2, dirs).T * weights) @ lobes.T  # (9, J)
    g.setflags(write=False)
    return g
