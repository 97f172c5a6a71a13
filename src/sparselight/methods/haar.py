"""Haar: lighting on a cube map in a 2-D Haar wavelet basis, non-negative least squares (Okabe et al. 2004).

Okabe, Sato & Sato [1] map the lighting onto a cube and use 2-D Haar wavelets on each face; the
comparison of Mei et al. [2] (Sec. 6.1.2, Eq. 12) fits them by least squares with the lighting
constrained to be non-negative, using 102 basis functions (Sec. 6.2.2, Figs. 10–11). The papers
leave the details open; the choices made here, each on a stated principle:

Cube and domain — z up, faces ±x, ±y, +z. Only light above the horizon reaches the images
(DESIGN.md §1), so the domain is the top face and the upper halves of the four side faces. It splits
into **12 quarter faces** (the top face's four quadrants; each side's upper half cut at its vertical
midline). All 12 are congruent under the cube's symmetries and cover π/6 sr each, so every level of
the basis treats every part of the hemisphere alike. Each quarter face is the root of one 2-D Haar
tree (a quadtree). Face coordinates (u, v) ∈ [−1, 1]²: the top face is (u, v, 1) with u = x, v = y;
the side +x is (1, u, v) with u along +y, −x is (−1, −u, v), +y is (−u, 1, v), −y is (u, −1, v),
v along +z always (upper half: v > 0).

Resolution — ``face_size`` texels per face edge (a power of two, default 16: 768 texels above the
horizon, 64 per quarter face). The basis functions are piecewise constant on texels; a direction
takes the value of the texel it falls in (central projection onto the cube).

Normalisation — orthonormal with respect to **solid angle**, ∫ ψ_i ψ_j dω = δ_ij: the measure in
which lighting is integrated (I = ∫ L V ρ/π max(0, n·ω) dω), the one in which the SH of the other
baselines are orthonormal, and the one that makes ‖c‖² = ∫ L² dω. Texel solid angles are exact
(the area formula of a rectangle under central projection). Plain Haar functions (±1 on equal-area
halves) are orthogonal only with respect to texel area, so the three wavelets of a quadtree node are
built from the standard 2-D Haar patterns (children ± along u, along v, checkerboard) by removing
their solid-angle-weighted mean and orthonormalising them symmetrically (Löwdin, the orthonormal set
closest to the standard patterns); for equal child solid angles this is the standard 2-D Haar basis.
The scaling function of a root is 1/sqrt(π/6) on it.

Which ~102 functions — fixed, never chosen per image: coarse to fine, by level (the 12 scaling
functions, then the 3 wavelets of each node of level 0, 1, ...), and within a level by the solid
angle of the node's support, largest first (coarser on the sphere), then by height of the node's
centre (higher first), then root and node order. The first ``n_basis`` are used. Complete levels
give 48, 192, 768, ... functions; 102 = 48 + the 36 wavelets of the 12 largest level-1 nodes + 18
of the 24 next largest. 102 follows [2] but cannot respect the cube's symmetry about z: its last
18 functions sit on three of the four top-face quadrants. The nearest counts that keep that
symmetry are 84 and 108 (also 12, 24, 48, 60, 132, 156, 168, 192 below 193).

Fit — basis images B = T · diag(Ω) · Ψ, Ψ[k, i] = ψ_i(ω_k), then per channel
min ‖B c − b‖² subject to Ψ_texels c ≥ 0 on every texel above the horizon (a QP on the Gram
matrix, cvxpy/Clarabel). The result is returned as directional sources on the transport's grid,
E_k = L(ω_k) Ω_k ≥ 0, which render exactly as the fit: T E = B c.

References
----------
.. [1] T. Okabe, I. Sato, Y. Sato, "Spherical harmonics vs. Haar wavelets: basis for recovering
   illumination from cast shadows", IEEE Conference on Computer Vision and Pattern Recognition
   (CVPR), 2004.
.. [2] X. Mei, H. Ling, D. W. Jacobs, "Illumination recovery from image with cast shadows via sparse
   representation", IEEE TIP 20(8), 2011, Sec. 6.1.2.
"""

from dataclasses import dataclass
from functools import lru_cache
from numbers import Integral

import numpy as np

from ..errors import InputError
from ..lighting import Lighting
from ..solvers.conic import cvxpy, solve_conic
from .base import Interval, Method, Options

__all__ = ["HaarMethod", "HaarBasis", "haar_basis", "cube_texel_solid_angle"]

_FACE_SIZES = (2, 4, 8, 16, 32, 64)  # 64: 12288 texels above the horizon
# Solid angles and heights are rounded to this many decimals before ordering, so that congruent
# nodes (equal up to float rounding) tie exactly and fall back to the fixed root/node order.
_ORDER_DECIMALS = 9

# Faces above the horizon: (name, origin, e_u, e_v): direction ∝ origin + u e_u + v e_v.
_FACES = (
    ("+z", (0, 0, 1), (1, 0, 0), (0, 1, 0)),
    ("+x", (1, 0, 0), (0, 1, 0), (0, 0, 1)),
    ("+y", (0, 1, 0), (-1, 0, 0), (0, 0, 1)),
    ("-x", (-1, 0, 0), (0, -1, 0), (0, 0, 1)),
    ("-y", (0, -1, 0), (1, 0, 0), (0, 0, 1)),
)


def _rect_solid_angle_corner(u, v):
    """F(u, v) = atan(uv / sqrt(1 + u² + v²)): solid angle of [0, u] × [0, v] on the plane at distance 1."""
    return np.arctan2(u * v, np.sqrt(1.0 + u * u + v * v))


def cube_texel_solid_angle(face_size):
    """Solid angle of every texel of one cube face, (F, F) float64 in sr, indexed [iu, iv].

    Exact: the rectangle [u0, u1] × [v0, v1] at distance 1 subtends F(u1,v1) − F(u0,v1) − F(u1,v0) + F(u0,v0).
    The six faces sum to 4π.
    """
    edges = -1.0 + 2.0 * np.arange(face_size + 1) / face_size
    Fc = _rect_solid_angle_corner(edges[:, None], edges[None, :])
    return Fc[1:, 1:] - Fc[:-1, 1:] - Fc[1:, :-1] + Fc[:-1, :-1]


@dataclass(frozen=True, eq=False)
class HaarBasis:
    """A cube-map Haar basis above the horizon (module docstring). Arrays are read-only.

    Attributes
    ----------
    face_size : int
        Texels per face edge, F.
    values : (n_texels, n_basis) float64
        ψ_i on every texel above the horizon (radiance per unit coefficient, sr^-1/2).
    solid_angle : (n_texels,) float64
        Texel solid angles in sr; they sum to 2π.
    texel_directions : (n_texels, 3) float64
        Unit directions of the texel centres.
    level : (n_basis,) int
        −1 for scaling functions, else the quadtree level of the wavelet's node (0 = a whole root).
    support_solid_angle : (n_basis,) float64
        Solid angle of each function's support, in sr.
    """

    face_size: int
    values: np.ndarray
    solid_angle: np.ndarray
    texel_directions: np.ndarray
    level: np.ndarray
    support_solid_angle: np.ndarray

    @property
    def n_basis(self):
        return self.values.shape[1]

    @property
    def n_texels(self):
        return self.values.shape[0]

    def texel_of(self, omega):
        """Index of the texel above the horizon that each unit direction falls in; −1 for ω_z ≤ 0: (n,) int."""
        return _texel_of(np.asarray(omega, dtype=np.float64).reshape(-1, 3), self.face_size)

    def evaluate(self, omega):
        """Ψ[k, i] = ψ_i(ω_k) at unit directions (n, 3); zero below the horizon: (n, n_basis) float64."""
        t = self.texel_of(omega)
        out = np.zeros((len(t), self.n_basis))
        out[t >= 0] = self.values[t[t >= 0]]
        return out


@lru_cache(maxsize=16)
def _texel_layout(F):
    """Upper-hemisphere texels in root-major order: per root its R×R texels (R = F/2), row-major in local (iu, iv).

    Returns the texel table (face index, iu, iv), (12, R, R, 3) int, and a (5, F, F) map from face
    texel to texel index (−1 below the horizon); both read-only.
    """
    R = F // 2
    table = np.zeros((12, R, R, 3), dtype=np.int64)
    lookup = np.full((5, F, F), -1, dtype=np.int64)
    root = 0
    for f in range(5):
        # top face: 4 quadrants (u−v−, u+v−, u−v+, u+v+); sides: the upper half (v > 0), u− then u+.
        corners = [(0, 0), (R, 0), (0, R), (R, R)] if f == 0 else [(0, R), (R, R)]
        for u0, v0 in corners:
            iu, iv = np.meshgrid(np.arange(u0, u0 + R), np.arange(v0, v0 + R), indexing="ij")
            table[root, :, :, 0] = f
            table[root, :, :, 1] = iu
            table[root, :, :, 2] = iv
            lookup[f, iu, iv] = root * R * R + (iu - u0) * R + (iv - v0)
            root += 1
    table.setflags(write=False)
    lookup.setflags(write=False)
    return table, lookup


def _face_frames():
    origin = np.array([f[1] for f in _FACES], dtype=np.float64)
    eu = np.array([f[2] for f in _FACES], dtype=np.float64)
    ev = np.array([f[3] for f in _FACES], dtype=np.float64)
    return origin, eu, ev


def _texel_of(omega, F):
    """Central projection onto the cube: the texel above the horizon each direction falls in; −1 for ω_z ≤ 0."""
    origin, eu, ev = _face_frames()
    x, y, z = omega[:, 0], omega[:, 1], omega[:, 2]
    ax, ay = np.abs(x), np.abs(y)
    face = np.where(z >= np.maximum(ax, ay), 0, np.where(ax >= ay, np.where(x >= 0, 1, 3), np.where(y >= 0, 2, 4)))
    depth = np.einsum("ij,ij->i", omega, origin[face])  # distance along the face normal, > 0
    safe = np.where(depth > 0, depth, 1.0)
    u = np.einsum("ij,ij->i", omega, eu[face]) / safe
    v = np.einsum("ij,ij->i", omega, ev[face]) / safe
    iu = np.clip(np.floor((u + 1.0) * 0.5 * F).astype(np.int64), 0, F - 1)
    iv = np.clip(np.floor((v + 1.0) * 0.5 * F).astype(np.int64), 0, F - 1)
    idx = _texel_layout(F)[1][face, iu, iv]
    return np.where((z > 0) & (idx >= 0), idx, -1)


def _node_wavelets(w):
    """Three wavelets on a node's four children (solid angles w, order u−v−, u+v−, u−v+, u+v+).

    Standard 2-D Haar patterns (along u, along v, checkerboard) minus their w-weighted mean,
    orthonormalised symmetrically (Löwdin) in ⟨f, g⟩ = Σ f g w: (4, 3) values, each column with
    Σ ψ w = 0 and Σ ψ_a ψ_b w = δ_ab.
    """
    patterns = np.array([[1, -1, 1, -1], [1, 1, -1, -1], [1, -1, -1, 1]], dtype=np.float64).T
    patterns -= np.outer(np.ones(4), w @ patterns / w.sum())
    G = patterns.T @ (w[:, None] * patterns)
    lam, V = np.linalg.eigh(G)
    return patterns @ (V @ np.diag(lam**-0.5) @ V.T)


def _levels_for(n_basis):
    """Quadtree levels needed for the first n_basis functions: 12 scaling + 12·3·4^l per level l."""
    count, levels = 12, 0
    while count < n_basis:
        count += 36 * 4**levels
        levels += 1
    return levels


@lru_cache(maxsize=16)
def _ordered_basis(F, n_levels):
    """The scaling functions and wavelets of levels < n_levels, in the fixed order (module docstring)."""
    R = F // 2
    table, _ = _texel_layout(F)
    sa = cube_texel_solid_angle(F)[table[..., 1], table[..., 2]]  # (12, R, R): faces share texel solid angles
    origin, eu, ev = _face_frames()
    f = table[..., 0]
    uc = -1.0 + (2.0 * table[..., 1] + 1.0) / F
    vc = -1.0 + (2.0 * table[..., 2] + 1.0) / F
    dirs = origin[f] + uc[..., None] * eu[f] + vc[..., None] * ev[f]
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)

    def height(r, u0, v0, size):
        centre = dirs[r, u0 : u0 + size, v0 : v0 + size].reshape(-1, 3).mean(axis=0)
        return centre[2] / np.linalg.norm(centre)

    columns, keys = [], []  # keys: (level, −support sr, −height, root, node, kind), ascending

    def add(r, block, u0, v0, level, support, h, node, kind):
        col = np.zeros((12, R, R))
        col[r, u0 : u0 + block.shape[0], v0 : v0 + block.shape[1]] = block
        columns.append(col.ravel())
        keys.append((level, -round(support, _ORDER_DECIMALS), -round(h, _ORDER_DECIMALS), r, node, kind))

    for r in range(12):
        omega_root = sa[r].sum()  # π/6 sr
        add(r, np.full((R, R), 1.0 / np.sqrt(omega_root)), 0, 0, -1, omega_root, height(r, 0, 0, R), 0, 0)
        for level in range(n_levels):
            size = R >> level  # node edge in texels
            half = size // 2
            quads = ((0, 0), (1, 0), (0, 1), (1, 1))  # children (a along u, c along v): u−v−, u+v−, u−v+, u+v+
            for nu in range(1 << level):
                for nv in range(1 << level):
                    u0, v0 = nu * size, nv * size
                    node_sa = sa[r, u0 : u0 + size, v0 : v0 + size].reshape(2, half, 2, half).sum(axis=(1, 3))  # [a, c]
                    child_sa = np.array([node_sa[a, c] for a, c in quads])
                    psi = _node_wavelets(child_sa)
                    h = height(r, u0, v0, size)
                    for kind in range(3):
                        block = np.zeros((size, size))
                        for k, (a, c) in enumerate(quads):
                            block[a * half : (a + 1) * half, c * half : (c + 1) * half] = psi[k, kind]
                        add(r, block, u0, v0, level, child_sa.sum(), h, nu * (1 << level) + nv, kind)
    order = sorted(range(len(keys)), key=keys.__getitem__)
    values = np.stack([columns[i] for i in order], axis=1)
    level = np.array([keys[i][0] for i in order])
    support = np.array([-keys[i][1] for i in order])
    for a in (values, level, support):
        a.setflags(write=False)
    return values, sa.ravel(), dirs.reshape(-1, 3), level, support


def haar_basis(n_basis=102, face_size=16):
    """The first ``n_basis`` functions of the cube-map Haar basis at ``face_size`` (module docstring).

    Raises
    ------
    InputError
        When ``face_size`` is not one of 2, 4, ..., 64 or ``n_basis`` exceeds the 3·face_size²
        texels above the horizon.
    """
    if face_size not in _FACE_SIZES:
        raise InputError(f"face_size must be one of {', '.join(map(str, _FACE_SIZES))}; got {face_size!r}")
    n_max = 3 * face_size * face_size
    if not 1 <= n_basis <= n_max:
        raise InputError(
            f"n_basis must be in [1, {n_max}] for face_size={face_size} (3·face_size² texels above the horizon); got "
            f"{n_basis}"
        )
    values, sa, dirs, level, support = _ordered_basis(int(face_size), _levels_for(n_basis))
    arrays = [values[:, :n_basis].copy(), sa.copy(), dirs.copy(), level[:n_basis].copy(), support[:n_basis].copy()]
    for a in arrays:
        a.setflags(write=False)
    return HaarBasis(int(face_size), *arrays)


class HaarMethod(Method):
    """Non-negative lighting in a cube-map Haar wavelet basis (Okabe, Sato & Sato 2004).

    Parameters
    ----------
    n_basis : int, default=102
        Number of basis functions, the first in the fixed coarse-to-fine order (module docstring);
        102 as in Mei et al. 2011 Sec. 6.2.2.
    face_size : int, default=16
        Texels per cube-face edge, one of 2, 4, ..., 64; n_basis ≤ 3·face_size².
    solver : {"auto", "clarabel", "scs"}, default="auto"
        cvxpy back-end; "auto" tries Clarabel (interior point), then SCS.

    Attributes
    ----------
    basis_ : HaarBasis
        The basis used.
    coef_ : (C, n_basis) float64
        Wavelet coefficients per channel (radiance · sr^1/2).
    texel_radiance_ : (C, n_texels) float64
        L = Ψ c on every texel above the horizon, as solved (≥ 0 up to solver tolerance).
    solver_, status_ : list of str
        Solver used and cvxpy status per channel.
    timings_ : dict
        ``basis_s``: basis images and Gram matrix; ``solve_s``: the QPs.

    Notes
    -----
    Per channel, with Ψ[k, i] = ψ_i(ω_k) at the N transport directions and B = T · diag(Ω) · Ψ::

        min_c ‖B c − b‖²   subject to   Ψ_texels c ≥ 0

    (Mei et al. 2011 Sec. 6.1.2, Eq. 12). The solver sees the Gram matrix BᵀB and Bᵀb only, scaled
    by 1/(d·max|b|²); the constraint rows are the distinct rows of Ψ_texels (texels on which every
    used function is constant give one row). Output: sources E_k = max(0, (Ψ c)_k) Ω_k on the
    transport's grid (the clip removes solver round-off, reported as ``max_constraint_violation``).

    Examples
    --------
    >>> from sparselight.methods.haar import HaarMethod
    >>> HaarMethod()
    HaarMethod(n_basis=102, face_size=16, solver='auto')
    """

    name = "haar"
    _parameter_constraints = {
        "n_basis": [Interval(Integral, 1, None)],
        "face_size": [Options(*_FACE_SIZES)],
        "solver": [Options("auto", "clarabel", "scs")],
    }

    def __init__(self, n_basis=102, face_size=16, *, solver="auto"):
        self.n_basis = n_basis
        self.face_size = face_size
        self.solver = solver

    def _fit(self, transport, b):
        cp = cvxpy()
        d, channels = b.shape
        with self._timed("basis_s"):
            basis = haar_basis(self.n_basis, self.face_size)
            Psi = basis.evaluate(transport.omega)  # (N, n): ψ_i(ω_k)
            weights = Psi * transport.solid_angle[:, None]  # radiance × sr = irradiance per direction
            B = (transport.T @ weights.astype(np.float32)).astype(np.float64)
            gram = B.T @ B
            gram = 0.5 * (gram + gram.T)
            Btb = B.T @ b
            rows = np.unique(np.round(basis.values, 12), axis=0)  # distinct texel constraints

        n = basis.n_basis
        coef = np.zeros((channels, n))
        solvers, statuses = [], []
        with self._timed("solve_s"):
            c = cp.Variable(n)
            q = cp.Parameter(n)
            objective = cp.quad_form(c, cp.psd_wrap(gram / d)) - 2 * (q @ c)
            problem = cp.Problem(cp.Minimize(objective), [rows @ c >= 0])
            for ch in range(channels):
                scale = float(np.max(np.abs(b[:, ch])))
                if scale == 0.0:
                    solvers.append("none")
                    statuses.append("optimal")
                    continue
                q.value = Btb[:, ch] / (d * scale)
                used, status = solve_conic(problem, self.solver, f"HaarMethod: the least-squares fit of channel {ch}")
                coef[ch] = np.asarray(c.value, dtype=np.float64) * scale
                solvers.append(used)
                statuses.append(status)

        texel_radiance = coef @ basis.values.T  # (C, n_texels)
        radiance = coef @ Psi.T  # (C, N) at the transport's directions
        peak = max(float(np.max(np.abs(texel_radiance))), np.finfo(float).tiny)
        violation = float(max(0.0, -texel_radiance.min())) / peak
        irradiance = np.maximum(radiance, 0.0).T * transport.solid_angle[:, None]  # E_k = L(ω_k) Ω_k
        self.basis_ = basis
        self.coef_ = coef
        self.texel_radiance_ = texel_radiance
        self.solver_ = solvers
        self.status_ = statuses
        params = {
            "solver_used": solvers,
            "solver_status": statuses,
            "max_constraint_violation": violation,
            "coefficients": coef.tolist(),
        }
        return Lighting.from_weights(transport, irradiance, params=params)
