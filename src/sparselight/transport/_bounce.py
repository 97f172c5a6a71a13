"""Interreflections: the K-bounce transport from a surface cache, without a path tracer per direction.

K counts surface interactions on a path from the camera (DESIGN.md §9; Mitsuba's ``max_depth`` is
K + 1): K = 1 is the direct transport T₁ (paper Eq. 2), K = 2 adds light reflected once off the
scene's Lambertian surfaces, and so on. T_K[p, k] is pixel p under the unit-irradiance directional
light ω_k with up to K − 1 diffuse interreflections before the light reaches the surface seen.

Estimator
---------
The irradiance that a point x (normal n) receives from the surfaces it sees is

    E_ind(x) = ∫_{H(n)} L(y(x, ω)) cos θ dω,   L(y) = ρ(y)/π · E(y)   (Lambertian radiance),

with y(x, ω) the first surface hit along ω. Sampling ω with the cosine density cos θ/π gives
E_ind(x) ≈ 1/R Σ_r ρ(y_r) E(y_r) over R rays. E(y) is not known at arbitrary hits, so it is read
from a **cache** of M surface points c (position, side normal n_c facing the rays that found it):
E(y) ≈ E(c(y)) for the cache point c(y) nearest to y on the same side (`_CacheIndex`). Then

    E₀[c, k]  = max(0, n_c·ω_k) V(x_c, ω_k)                     direct irradiance, (M, N), Embree
    G[c, c']  = 1/R_c Σ_{r: c(y_cr) = c'} ρ(y_cr)               gather between cache points, (M, M)
    P[p, c']  = 1/S Σ_s ρ_s/π · 1/R_s Σ_{r: c(y_sr) = c'} ρ(y_sr)   final gather at the pixels, (d, M)
    T_K = T₁ + P Σ_{j=0}^{K−2} Gʲ E₀

over the S sub-pixel samples s of pixel p (those of T₁, `primary_samples`), R_s rays each, and R_c
rays per cache point. ρ(y) is the albedo of the triangle hit (only the irradiance is read from the
cache). Both operators are traced once for all N directions; the N columns cost sparse products.

Rays are cosine-weighted and stratified: a Fibonacci lattice of R points on the unit square
(u_i = (i + ½)/R, v_i = frac(i/φ)) mapped to the hemisphere by (sin θ, φ) = (√u, 2πv), randomly
shifted (Cranley–Patterson rotation) per origin, so each origin's estimate is unbiased and its
rays cover the hemisphere evenly. Everything is seeded (``BounceSettings.seed``): a build is
deterministic.

The cache points are drawn where the gather rays land: from each sub-pixel sample ⌈M/(S·d)⌉ pilot paths of
min(K − 1, 2) cosine-sampled rays are traced, and M of its hits (both levels pooled) are kept,
uniformly at random. Their density follows the density of the lookups (the final gather's at
level 1, the cache's own at level 2 and, approximately, deeper), which is what the nearest-point
rule needs, and large surfaces that no path reaches (most of a ground plane) get no points.
M = clip(d, 4096, 131072) (one point per geometry pixel), at most the number of pilot hits. The
operators are then the same for every K ≥ 3 (same seed, same random draws): T_{K+1} − T_K =
P G^{K−1} E₀ ≥ 0 exactly, so T_K grows monotonically with K.

Colour. T stays one (d, N) matrix with the pixels' chroma (`sparselight.transport`); an exact RGB
interreflection would need one transport per channel, (d, N, 3), because light reflected j times
is tinted by ρ_c^{j+1} and by the colours of the surfaces between, which no per-pixel chroma can
express. For a scene with coloured albedo the operators are built per channel c (ρ_c everywhere)
and T_K − T₁ is the mean of the three channels' indirect images, (1/3) Σ_c P_c Σ_j G_cʲ E₀: under
a gray light the gray image (mean of RGB) is then exact, and channel c is rendered as chroma_c ×
that mean, i.e. the colour bleeding onto a pixel takes the pixel's own colour. (A per-channel
bounce through the gray albedo would be wrong in energy too: ρ̄ʲ ≠ mean_c ρ_cʲ.) A gray scene
(every triangle with R = G = B) needs one channel, exactly.

Bias and noise
--------------
- Cache interpolation (bias): E(y) is replaced by E at the nearest cache point, an error of about
  |∇E| times the local spacing of the cache, largest across the shadow edges of the direct light
  on the reflecting surfaces; over a pixel's rays it averages out to first order. It does not fall
  with R, only with M. A hit with no point of its side among its 64 nearest cache points is lost
  (energy biased low; its share is ``timings["bounce_lost"]``).
- Noise: each pixel's final gather has the variance of a stratified estimate over S·R_s rays of
  ρ E on the hemisphere, falling like 1/(S R_s) or faster; the cache's own gathers (R_c rays)
  enter the second and later bounces, averaged again by the final gather. The noise is frozen
  (seeded) and shared by all N columns: a fixed pattern, not flicker between directions.
- As T₁: flat geometric normals, sources on the N directions of the upper hemisphere, ρ ≤ 1.

Cost
----
Rays: S·d·(K − 1) pilot + S·d·R_s final-gather + M·R_c cache-gather intersections and M·N shadow
rays for E₀, against S·d·N for T₁ (M ≤ d: at most 1/S of its shadow rays). Arithmetic: (K − 2)
products of G (nnz ≤ M R_c) and one of P (nnz ≤ S d R_s) with the (M, N) cache irradiance:
(K − 2)·M·R_c·N + d·S·R_s·N multiply-adds per channel. Memory: (2C + 1)·M·N·4 bytes for E₀ and
the bounce sums of C channels, and d·N·4 for the indirect image, beside T₁ (checked before
allocation, `sparselight.transport._memory`).

References: the final gather over a cache of diffuse irradiance is Ward, Rubinstein & Clear,
"A ray tracing solution for diffuse interreflection", SIGGRAPH 1988, and Jensen's photon-map
final gather (Realistic Image Synthesis Using Photon Mapping, 2001); the orthonormal basis is
Duff et al., "Building an orthonormal basis, revisited", JCGT 6(1), 2017.
"""

import hashlib
import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from ..errors import InputError
from . import _memory
from ._embree import _EMBREE_DTYPE, _RAY_OFFSET, THREADS, sample_rows, trace_sources

__all__ = ["BounceSettings", "BounceOperator", "build_bounce", "check_bounces", "MAX_BOUNCES"]

MAX_BOUNCES = 64
_GOLDEN = (np.sqrt(5.0) - 1.0) / 2.0  # 1/φ
# Cache points: one per geometry pixel, within these bounds (module docstring).
_MIN_CACHE_POINTS = 4096
_MAX_CACHE_POINTS = 131072
# Levels of the pilot paths: the final gather looks up level 1, the cache's gathers levels 2 and
# deeper. With at most 2, the operator is the same for every K ≥ 3, so T_K is nested in K.
_PILOT_LEVELS = 2
# Cache points considered where the nearest one faces elsewhere (`_CacheIndex`): 8, then 64 for the
# hits (under 1 % on the builtin scenes) with none of their side among those 8.
_NEIGHBOURS = (8, 64)
_SAME_NORMAL = np.cos(np.radians(25.0))  # the nearest cache point is taken when its normal is this close
_RAYS_PER_CHUNK = 1 << 20  # gather rays traced at a time (bounds the temporary arrays)
# Memory of the gather: per ray traced at a time (origins, directions, hits, points, normals in
# float64, ids), and per gather ray kept (its sparse entry per channel: row, column, value, twice
# while the CSR matrix is assembled).
_BYTES_PER_TRACED_RAY = 300
_BYTES_PER_GATHER_RAY = 32
_CACHE_FORMAT = "sparselight.bounce/1"  # in the cache key: changes when the estimator does


def check_bounces(bounces):
    """Raise `InputError` unless ``bounces`` is an integer K in [1, `MAX_BOUNCES`]."""
    if isinstance(bounces, bool) or not isinstance(bounces, (int, np.integer)) or not 1 <= bounces <= MAX_BOUNCES:
        raise InputError(f"bounces must be an integer in [1, {MAX_BOUNCES}] (1 = direct light only); got {bounces!r}")


@dataclass(frozen=True)
class BounceSettings:
    """How the K-bounce transport is sampled (module docstring).

    Attributes
    ----------
    pixel_rays : int, default=64
        Final-gather rays per pixel, R_s = ⌈pixel_rays / S⌉ per sub-pixel sample.
    cache_rays : int, default=64
        Gather rays R_c per cache point.
    cache_points : int or None, default=None
        M; None: one per geometry pixel within [4096, 131072]. Never more than the pilot hits.
    seed : int, default=0
        Seed of every random choice (ray rotations, pilot paths, the cache subset).
    """

    pixel_rays: int = 64
    cache_rays: int = 64
    cache_points: int = None
    seed: int = 0

    def __post_init__(self):
        for name in ("pixel_rays", "cache_rays"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= 4096:
                raise InputError(f"BounceSettings.{name} must be an integer in [1, 4096]; got {v!r}")
        m = self.cache_points
        if m is not None and (isinstance(m, bool) or not isinstance(m, (int, np.integer)) or not 1 <= m <= 1 << 24):
            raise InputError(f"BounceSettings.cache_points must be None or an integer in [1, {1 << 24}]; got {m!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise InputError(f"BounceSettings.seed must be a non-negative integer; got {self.seed!r}")

    def key(self, bounces):
        """What the transport cache key adds for K > 1 bounces (the estimator's version and these settings)."""
        doc = {
            "format": _CACHE_FORMAT,
            "bounces": int(bounces),
            **{k: (None if v is None else int(v)) for k, v in asdict(self).items()},
        }
        return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


# -- sampling ----------------------------------------------------------------------------------------
def _frames(normals):
    """Tangent and bitangent (n, 3) of unit normals (n, 3): Duff et al. 2017, branch-free."""
    nx, ny, nz = normals[:, 0], normals[:, 1], normals[:, 2]
    sign = np.where(nz >= 0, 1.0, -1.0)
    a = -1.0 / (sign + nz)
    b = nx * ny * a
    t = np.stack([1.0 + sign * nx * nx * a, sign * b, -sign * nx], axis=1)
    u = np.stack([b, sign + ny * ny * a, -ny], axis=1)
    return t, u


def cosine_directions(normals, n_rays, rng):
    """Stratified cosine-weighted directions about each normal.

    Parameters
    ----------
    normals : (n, 3) float
        Unit normals.
    n_rays : int
        R, rays per normal.
    rng : numpy.random.Generator
        Draws one Cranley–Patterson shift (2,) per normal.

    Returns
    -------
    (n, R, 3) float64
        Unit directions with density cos θ / π about their normal: a Fibonacci lattice of R points,
        shifted per normal, mapped by (sin θ, φ) = (√u, 2πv).
    """
    normals = np.asarray(normals, dtype=np.float64)
    i = np.arange(n_rays)
    lattice = np.stack([(i + 0.5) / n_rays, (i * _GOLDEN) % 1.0], axis=1)  # (R, 2)
    uv = (lattice[None] + rng.random((len(normals), 1, 2))) % 1.0  # (n, R, 2)
    sin_t = np.sqrt(uv[..., 0])
    phi = 2.0 * np.pi * uv[..., 1]
    cos_t = np.sqrt(np.maximum(0.0, 1.0 - uv[..., 0]))
    t, u = _frames(normals)
    return (
        (sin_t * np.cos(phi))[..., None] * t[:, None]
        + (sin_t * np.sin(phi))[..., None] * u[:, None]
        + cos_t[..., None] * normals[:, None]
    )


def _trace(tracer, scene, origins, directions):
    """First hits of rays (n, 3): (face (n,) int, −1 on a miss; point (n, 3); side normal (n, 3)).

    The side normal is the triangle's geometric normal turned toward the ray's origin: the side of
    a two-sided surface that the ray found. The rays are split over `THREADS` threads.
    """
    n = len(origins)
    face = np.empty(n, dtype=np.int64)
    dist = np.empty(n, dtype=np.float32)
    step = -(-n // THREADS) if n else 1
    spans = [(a, min(a + step, n)) for a in range(0, n, step)]

    def one(span):
        a, b = span
        face[a:b], dist[a:b] = tracer.intersect(origins[a:b], directions[a:b])

    with ThreadPoolExecutor(THREADS) as pool:
        list(pool.map(one, spans))
    hit = face >= 0
    f = np.where(hit, face, 0)
    normal = np.asarray(scene.face_normals)[f]
    normal *= np.where(np.sum(normal * directions, axis=1) > 0, -1.0, 1.0)[:, None]
    point = origins + directions * np.where(hit, dist, 0.0)[:, None]
    return np.where(hit, face, -1), point, normal


class _CacheIndex:
    """Nearest cache point on the same side of the surface, for hit points.

    The nearest cache point (3-D distance) is taken when its normal is within `_SAME_NORMAL` of the
    hit's side normal (most hits: the same smooth surface). Otherwise, among the 8 nearest (then 64:
    `_NEIGHBOURS`), those whose normal is within 90° of the hit's are candidates, and the one of
    least |Δx|² + s²|Δn|² is chosen, s twice the distance to the farthest of them (a local scale, so
    that at a crease or across a thin slab a point of the same orientation wins over a nearer one on
    the other face). No candidate: −1 (the hit is lost).
    """

    def __init__(self, points, normals):
        self.points = np.asarray(points, dtype=np.float64)
        self.normals = np.asarray(normals, dtype=np.float64)
        self._tree = cKDTree(self.points)

    def lookup(self, points, normals):
        _, out = self._tree.query(points, k=1, workers=THREADS)
        out = np.asarray(out, dtype=np.int64).reshape(len(points))
        redo = np.flatnonzero(np.einsum("nj,nj->n", self.normals[out], normals) < _SAME_NORMAL)
        for k in _NEIGHBOURS:
            if not len(redo):
                break
            out[redo] = self._best_of(points[redo], normals[redo], min(k, len(self.points)))
            redo = redo[out[redo] < 0]
        return out

    def _best_of(self, points, normals, k):
        """The best of the k nearest cache points by the class docstring's score; −1 where none faces the same way."""
        dist, idx = self._tree.query(points, k=k, workers=THREADS)
        dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
        cos = np.einsum("nkj,nj->nk", self.normals[idx], normals)
        score = dist**2 + (2.0 * dist[:, -1:]) ** 2 * (2.0 - 2.0 * cos)
        score[cos <= 0] = np.inf
        best = np.argmin(score, axis=1)
        rows = np.arange(len(points))
        return np.where(np.isfinite(score[rows, best]), idx[rows, best], -1)


# -- the operator -------------------------------------------------------------------------------------
class BounceOperator:
    """The interreflection part of a K-bounce transport: T_K = T₁ + P Σ_{j<K−1} Gʲ E₀ (module docstring).

    Attributes
    ----------
    bounces : int
        K ≥ 2.
    points, normals : (M, 3) float32
        Cache points and their side normals.
    gather : (C·M, C·M) scipy.sparse.csr_matrix, float32
        G, block-diagonal over the C channels (C = 1 for a gray scene, 3 otherwise).
    pixels : (d, C·M) scipy.sparse.csr_matrix, float32
        P, with the channel mean (1/C) folded in.
    settings : BounceSettings
    """

    def __init__(self, bounces, points, normals, gather, pixels, channels, settings, scene_diagonal):
        self.bounces = int(bounces)
        self.channels = int(channels)
        self.points = np.asarray(points, dtype=np.float32)
        self.normals = np.asarray(normals, dtype=np.float32)
        self.gather = sparse.csr_matrix(gather, dtype=np.float32)
        self.pixels = sparse.csr_matrix(pixels, dtype=np.float32)
        self.settings = settings
        self._diagonal = float(scene_diagonal)

    @property
    def n_points(self):
        return len(self.points)

    @property
    def origins(self):
        """(M, 3) float32: the cache points stepped off their surface along their normals (shadow-ray origins)."""
        return (self.points.astype(np.float64) + (_RAY_OFFSET * self._diagonal) * self.normals).astype(_EMBREE_DTYPE)

    def cache_irradiance(self, tracer, omega, progress=False, name="scene"):
        """E₀ (M, N) float32: direct irradiance max(0, n_c·ω_k) V(x_c, ω_k) at the cache points, Embree."""
        if self.n_points == 0:
            return np.zeros((0, len(omega)), dtype=np.float32)
        samples = {
            "origin": self.origins,
            "normal": self.normals,
            "weight": np.ones(self.n_points, dtype=np.float32),
        }
        return trace_sources(
            tracer, samples, np.asarray(omega, dtype=np.float64), self.n_points, 1, progress, f"{name} cache"
        )

    def check_memory(self, n_directions, what):
        c, m, d = self.channels, self.n_points, self.pixels.shape[0]
        need = 4 * (2 * c + 1) * m * n_directions + 4 * d * n_directions
        _memory.check_memory(
            need,
            f"interreflections: {m:,} cache points x {n_directions} directions x {2 * c + 1} and the indirect image",
            what,
        )

    def indirect(self, E0):
        """T_K − T₁ (d, N) float32 from the cache's direct irradiance E₀ (M, N)."""
        E0 = np.asarray(E0, dtype=np.float32)
        X = np.tile(E0, (self.channels, 1)) if self.channels > 1 else E0
        S = X.copy()
        for _ in range(self.bounces - 2):
            X = self.gather @ X
            S += X
        return np.asarray(self.pixels @ S, dtype=np.float32)

    def indirect_channels(self, E0):
        """The interreflected image of one lighting, per channel, with each channel's own albedos.

        For rendering a lighting (not fitting one): its direct irradiance at the cache points,
        E₀ (M, L) for L = 1 or 3 channels (sources and sky, with visibility), gives
        P_c Σ_j G_cʲ E₀[:, c] per channel c, where a coloured scene's channel c bounces through ρ_c
        everywhere (exact RGB interreflection, unlike the channel mean of a fitting transport's T).
        A one-channel E₀ on a coloured scene gives the channel mean (the gray image).

        Returns
        -------
        (d, L) float64
            Radiance added to the direct image, in E₀'s units times 1/sr.
        """
        E0 = np.asarray(E0, dtype=np.float64).reshape(self.n_points, -1)
        if self.channels == 1 or E0.shape[1] == 1:
            return np.asarray(self.indirect(E0.astype(np.float32)), dtype=np.float64)
        m, out = self.n_points, []
        for c in range(E0.shape[1]):
            block = slice(c * m, (c + 1) * m)
            G, P = self.gather[block, block], self.pixels[:, block] * self.channels  # undo the channel mean
            X = S = E0[:, c]
            for _ in range(self.bounces - 2):
                X = G @ X
                S = S + X
            out.append(P @ S)
        return np.stack(out, axis=1)

    def images(self, tracer, omega, progress=False, name="scene"):
        """T_K − T₁ for the directions ``omega`` (n, 3): traces E₀ there, then `indirect`."""
        return self.indirect(self.cache_irradiance(tracer, omega, progress, name))

    def subset(self, rows, scale=None):
        """The operator on some pixels (rows of P), each row scaled by ``scale`` (d',) if given."""
        P = self.pixels[rows]
        if scale is not None:
            P = sparse.diags(np.asarray(scale, dtype=np.float32)) @ P
        return BounceOperator(
            self.bounces, self.points, self.normals, self.gather, P, self.channels, self.settings, self._diagonal
        )

    # -- the disk cache -------------------------------------------------------------------------------
    def arrays(self):
        """The operator as plain arrays (for `sparselight.transport.cache`)."""
        out = {"points": self.points, "normals": self.normals, "channels": np.asarray(self.channels)}
        for name, m in (("gather", self.gather), ("pixels", self.pixels)):
            out.update(
                {
                    f"{name}_data": m.data,
                    f"{name}_indices": m.indices,
                    f"{name}_indptr": m.indptr,
                    f"{name}_shape": np.asarray(m.shape, dtype=np.int64),
                }
            )
        return out

    @classmethod
    def from_arrays(cls, arrays, bounces, settings, scene_diagonal):
        def csr(name):
            shape = tuple(int(v) for v in arrays[f"{name}_shape"])
            return sparse.csr_matrix(
                (arrays[f"{name}_data"], arrays[f"{name}_indices"], arrays[f"{name}_indptr"]), shape=shape
            )

        return cls(
            bounces,
            arrays["points"],
            arrays["normals"],
            csr("gather"),
            csr("pixels"),
            int(arrays["channels"]),
            settings,
            scene_diagonal,
        )


def _sample_faces(scene, counts, pixel_index):
    """The triangle hit by each sub-pixel sample of the kept pixels (as `primary_samples` traces them), −1 on a miss.

    ``counts`` (d,) int: the samples of each pixel of ``pixel_index`` (d,), pixel-major.
    """
    from ._embree import EmbreeTracer

    cam = scene.camera
    tracer = EmbreeTracer(scene.triangles)
    prim = np.empty(int(np.sum(counts)), dtype=np.int64)
    for spp in np.unique(counts):
        rows = np.flatnonzero(counts == spp)
        eye, dirs = cam.rays(cam.pixel_samples(int(spp), pixel_index[rows]))
        prim[sample_rows(counts, rows)] = tracer.intersect(np.broadcast_to(eye, dirs.shape), dirs)[0]
    return prim


def build_bounce(scene, tracer, samples, counts, pixel_index, bounces, settings=None, what="the transport"):
    """Trace the cache and the gather operators of the K-bounce transport (module docstring).

    Parameters
    ----------
    scene : Scene
    tracer : EmbreeTracer
        Of ``scene.triangles``.
    samples : dict
        The direct transport's sub-pixel samples (``origin``, ``normal``, ``weight`` = ρ̄/π), pixel-major.
    counts : int or (d,) int
        S, the samples of each pixel: ``spp``, or per pixel (more where an adaptive transport refined
        it). A pixel's samples share its ``pixel_rays`` final-gather rays, ⌈pixel_rays / S⌉ each.
    pixel_index : (d,) int
        The geometry pixels, in the order of the samples.
    bounces : int
        K ≥ 2.
    settings : BounceSettings, optional
    what : str
        Names the transport in the message of a memory error.

    Returns
    -------
    operator : BounceOperator
    timings : dict
        Seconds of each step and ``bounce_lost``, the share of gather hits with no cache point.
    """
    settings = settings or BounceSettings()
    # one stream per step, so that two scenes that differ somewhere (an inserted object) draw the same
    # final-gather rays from the same pixels and the same pilot paths until the paths meet the change
    pilot_rng, subset_rng, cache_rng, pixel_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(settings.seed).spawn(4)
    )
    t0 = time.perf_counter()
    d = len(pixel_index)
    origin = samples["origin"].astype(np.float64)
    normal = samples["normal"].astype(np.float64)
    weight = samples["weight"].astype(np.float64)  # ρ̄_s/π, 0 on a miss
    live = np.flatnonzero(np.any(normal != 0, axis=1))  # samples that hit geometry
    face_albedo = np.asarray(scene.face_albedo, dtype=np.float64)
    gray = bool(np.all(face_albedo.max(axis=1) == face_albedo.min(axis=1)))
    channels = 1 if gray else 3
    offset = _RAY_OFFSET * scene.diagonal
    counts = np.broadcast_to(np.asarray(counts, dtype=np.int64), (d,))
    owner = np.repeat(np.arange(d), counts)  # the pixel of each sample
    live_counts = counts[owner[live]]  # S of each live sample's pixel
    r_s = -(-settings.pixel_rays // live_counts)  # final-gather rays per live sample
    m_rule = settings.cache_points or int(np.clip(d, _MIN_CACHE_POINTS, _MAX_CACHE_POINTS))
    n_rays = int(np.sum(r_s)) + m_rule * settings.cache_rays
    _memory.check_memory(
        _BYTES_PER_GATHER_RAY * channels * n_rays + _BYTES_PER_TRACED_RAY * _RAYS_PER_CHUNK,
        f"interreflections: {n_rays:,} gather rays",
        what,
    )

    # pilot paths: where the gather rays land, min(K − 1, 2) levels
    pool_points, pool_normals = [], []
    paths = max(1, -(-m_rule // max(1, len(live))))  # per sample: at least M level-1 paths in all
    o, n = np.repeat(origin[live], paths, axis=0), np.repeat(normal[live], paths, axis=0)
    for _ in range(min(bounces - 1, _PILOT_LEVELS)):
        if not len(o):
            break
        dirs = cosine_directions(n, 1, pilot_rng)[:, 0]
        face, point, side = _trace(tracer, scene, o, dirs)
        hit = face >= 0
        pool_points.append(point[hit])
        pool_normals.append(side[hit])
        o, n = point[hit] + offset * side[hit], side[hit]
    pool_points = np.concatenate(pool_points) if pool_points else np.zeros((0, 3))
    pool_normals = np.concatenate(pool_normals) if pool_normals else np.zeros((0, 3))
    m = min(m_rule, len(pool_points))
    t1 = time.perf_counter()
    if m == 0:  # no gather ray meets the scene: no interreflection at all
        return BounceOperator(
            bounces,
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            sparse.csr_matrix((0, 0)),
            sparse.csr_matrix((d, 0)),
            channels,
            settings,
            scene.diagonal,
        ), {"bounce_pilot_s": t1 - t0, "bounce_points": 0, "bounce_lost": 0.0}
    chosen = np.sort(subset_rng.choice(len(pool_points), size=m, replace=False))  # sorted: pixel order, for locality
    points, normals = pool_points[chosen], pool_normals[chosen]
    index = _CacheIndex(points, normals)

    def gather(origins, normals_, n_rays, row_of, row_weight, n_rows, rng):
        """Sparse (n_rows, C·M) float32, the channel blocks side by side: Σ over R cosine rays from
        each origin i of row_weight[i] (C,) · ρ_c(hit) at (row_of[i], c·M + the hit's cache point).

        Origins in chunks of at most `_RAYS_PER_CHUNK` rays. Returns (matrix, hits, lost hits).
        """
        per_chunk = max(1, _RAYS_PER_CHUNK // n_rays)
        triples, hits, lost = [], 0, 0
        for a in range(0, len(origins), per_chunk):
            b = min(a + per_chunk, len(origins))
            dirs = cosine_directions(normals_[a:b], n_rays, rng).reshape(-1, 3)
            src = np.repeat(np.arange(a, b), n_rays)
            face, point, side = _trace(tracer, scene, origins[src], dirs)
            hit = np.flatnonzero(face >= 0)
            ids = index.lookup(point[hit], side[hit])
            hits, lost = hits + len(hit), lost + int(np.count_nonzero(ids < 0))
            ok = ids >= 0
            ray, ids = hit[ok], ids[ok]
            rho = face_albedo[face[ray]] if channels > 1 else face_albedo[face[ray]].mean(axis=1, keepdims=True)
            vals = row_weight[src[ray]] * rho  # (n_ok, C)
            chunk = sparse.csr_matrix(
                (
                    vals.T.ravel(),
                    (np.tile(row_of[src[ray]], channels), (ids[None] + m * np.arange(channels)[:, None]).ravel()),
                ),
                shape=(n_rows, channels * m),
                dtype=np.float32,
            ).tocoo()
            triples.append((chunk.row, chunk.col, chunk.data))
        rows, cols, vals = (np.concatenate([t[i] for t in triples]) for i in range(3))
        return sparse.csr_matrix((vals, (rows, cols)), shape=(n_rows, channels * m), dtype=np.float32), hits, lost

    # cache gather G, block-diagonal over the channels
    G, hits_c, lost_c = gather(
        points + offset * normals,
        normals,
        settings.cache_rays,
        np.arange(m),
        np.full((m, channels), 1.0 / settings.cache_rays),
        m,
        cache_rng,
    )
    if channels > 1:  # channel c's rows gather channel c: G was built as (M, C·M)
        G = sparse.block_diag([G[:, c * m : (c + 1) * m] for c in range(channels)], format="csr", dtype=np.float32)
    t2 = time.perf_counter()

    # final gather P at the pixels' sub-pixel samples, channels side by side and averaged
    if channels == 1:
        albedo_s = weight[live, None] * np.pi  # ρ̄_s
    else:  # each sample's own RGB albedo
        sface = _sample_faces(scene, counts, pixel_index)[live]
        albedo_s = face_albedo[np.where(sface >= 0, sface, 0)] * (sface >= 0)[:, None]
    P, hits_p, lost_p = None, 0, 0
    for rays in np.unique(r_s):  # one gather per count of rays (one for a transport of S samples everywhere)
        group = np.flatnonzero(r_s == rays)
        part, hits, lost = gather(
            origin[live[group]],
            normal[live[group]],
            int(rays),
            owner[live[group]],
            albedo_s[group] / (np.pi * live_counts[group, None] * rays * channels),
            d,
            pixel_rng,
        )
        P, hits_p, lost_p = (part if P is None else P + part), hits_p + hits, lost_p + lost
    t3 = time.perf_counter()
    timings = {
        "bounce_pilot_s": t1 - t0,
        "bounce_cache_gather_s": t2 - t1,
        "bounce_pixel_gather_s": t3 - t2,
        "bounce_points": m,
        "bounce_lost": (lost_c + lost_p) / max(1, hits_c + hits_p),
    }
    return BounceOperator(bounces, points, normals, G, P, channels, settings, scene.diagonal), timings
