"""Light transport: the scene's directional source images with cast shadows (paper Sec. 4.1, Eq. 2).

T[p, k] is pixel p of the image of the scene lit by a directional light of unit irradiance from
ω_k (DESIGN.md §2 step 2)::

    T[p, k] = 1/S Σ_s ρ_s/π · max(0, n_s·ω_k) · V(x_s, ω_k)

over the S = spp stratified sub-pixel samples s of pixel p (box filter; samples whose camera ray
misses all geometry contribute 0). ρ_s is the gray albedo (mean of RGB) of the surface hit by
sample s, n_s its geometric normal turned toward the camera, and V the binary visibility of the
light, traced with Embree. An image under radiance L is then I = Σ_k x_k T[:, k] with
x_k = ∫_cell k L dω (`sparselight.envmap.envmap_to_weights`).

For RGB albedo, channel c of the image is ``chroma[:, c] * (T x_c)`` where chroma is the ratio of
the pixel's RGB albedo to its gray albedo; this is exact wherever a pixel's samples share one
albedo colour (everywhere but boundaries between objects of different colour).

**Adaptive sub-pixel sampling** (``adaptive_spp=S′``; default off). The S stratum centres of a
pixel are the midpoint rule for its box filter: exact for a smooth (linear) integrand, aliased
where a silhouette, a depth edge or a shadow boundary crosses the pixel. `build_transport` then
traces the camera rays at S and finds the pixels whose samples disagree (the detector the
renderer uses too, `sparselight.transport._edges`):

- in geometry (`_edges.geometry_stats`, `_edges.refine`): some samples hit and some miss, the
  normals spread over 10°, the albedo differs, the distances differ by 5 %, or any of those makes
  a step rather than a ramp to a row or column neighbour. These pixels are traced at S′ only.
- in shadow, over the N directions (`_edges.shadow_edges`), for the other pixels, from their
  shadow rays at S: σ_pk, the standard deviation over the samples of ρ/π · max(0, n·ω_k) · V,
  gives an aliasing error of about σ_pk · S^(−3/4) (stratified sampling of an edge, Mitchell
  1996); averaged over k, the pixel's expected error under a sun from a random direction. A pixel
  whose expected error is at least 1/255 of T's maximum, one grey level of the brightest pixel
  under that sun, is traced again at S′, for the directions where its S samples disagree (some
  lit, some not) and the 6 nearest directions of each (a shadow boundary moves continuously with
  ω: where it separates the samples at ω_k, it crosses the pixel, maybe between them, nearby).
  At its other directions the samples agree, all lit or all dark, and the midpoint rule of S
  samples is exact on a plane and second-order on a curved surface: the pixel keeps its value.

A refined pixel keeps its S′ samples (`Transport.source_images` traces them); the others their S.
The tolerances are those of a visible difference (1/255 on the scale of the paper's RMS; 10° and
5 % far above float32 noise and far below a real crease or an object in front of another: the
renderer's), chosen on that principle, not on results: levels of 0.5 to 4 grey levels were tried
on the builtin scenes (the share refined and the error both move smoothly with it) and one grey
level kept; the 6 neighbouring directions were added after a trial without them left part of the
shadow edges' error. ``adaptive_tolerance`` scales every tolerance (0
refines every pixel as an edge: the transport at S′; ``inf`` none: the one at S). Not detected:
a shadow edge that falls between all S samples of a pixel and its neighbours', and a thin part
that no sample hits (a test of steps between neighbours over the N directions would find more
edges, but near every object some direction's shadow passes: it refines most pixels). The
S^(−3/4) estimate is an order of magnitude, with no constant fitted. Measured by
``benchmarks/bench_reference_agreement.py --adaptive-spp 16`` at 128², N = 1000, 4 → 16, against
Mitsuba under the five probes (mean RMS): 0.4 % (flagpole) to 32 % (table-chairs) of the pixels
refined; 75–94 % of the way from 4 samples to 16 on the five scenes where 16 helps (teacup
4.57 → 4.05, 16 samples 3.90; table-chairs 7.73 → 6.44, 6.36); builds 1.1–2.1× the 4-sample one
(CPU time, best of 2; the 16-sample one: 3.6–4.1×). Default off: every result of the project
was measured without it, and turning it on changes every transport and its cache key; it is the
cheaper way to most of the 16-sample accuracy (``--adaptive-spp 16``).

With ``bounces=K`` > 1 (DESIGN.md §9), T also carries the light reflected up to K − 1 times off the
scene's Lambertian surfaces before reaching the surface seen: `sparselight.transport._bounce`
(a surface cache, gather operators traced once, bounced by sparse products; its estimator, bias,
noise, cost and what it does with coloured albedo). K = 1 is the transport above, bit for bit.
"""

import time
from dataclasses import asdict
from functools import cached_property
from pathlib import Path

import numpy as np

from .._arrays import readonly
from .._threads import one_blas_thread
from ..errors import InputError
from ..sphere import fibonacci_hemisphere, real_sh
from . import _edges, _memory
from ._bounce import MAX_BOUNCES, BounceOperator, BounceSettings, build_bounce, check_bounces
from ._embree import THREADS, EmbreeTracer, _zeros, primary_samples, sample_rows, trace_sources
from .cache import CacheEntry, default_cache_dir, warn_unwritable

__all__ = [
    "Transport",
    "build_transport",
    "object_coverage",
    "default_cache_dir",
    "DEFAULT_DIRECTIONS",
    "PAPER_DIRECTIONS",
    "DEFAULT_SPP",
    "DEFAULT_BOUNCES",
    "MAX_DIRECTIONS",
    "MAX_SPP",
    "MAX_BOUNCES",
    "BounceSettings",
]

# The default grid, chosen by measurement: of the N and sub-pixel samplings tried, the one with the lowest
# error against Mitsuba for a transport build of at most 10 s at 128² on a 2-core machine
# (benchmarks/bench_defaults.py, docs/results.md §12: 5.73 mean RMS against 6.63 for the paper's 977).
DEFAULT_DIRECTIONS = 1500
PAPER_DIRECTIONS = 977  # the paper's grid (Sec. 6.1.2: "about one thousand"), which its methods keep
DEFAULT_SPP = 4  # 2 × 2 stratified sub-pixel samples
DEFAULT_BOUNCES = 1  # direct light only: the paper's model (Eq. 2)
MAX_DIRECTIONS = 20000
MAX_SPP = 64
_BLOCK_ROWS = 4096  # rows of T converted to float64 at a time for exact Gram products
# Rows of T converted to float64 at a time by `Transport.adjoint`: a 64 × N block stays in cache,
# which makes the exact float64 product 1.2× the cost of a float32 one (128², N = 1000; 4096-row
# blocks made it 2–3× slower). A float32 product is not enough for the sparse method: its
# cross-validation errors are differences of terms up to 10⁸ times larger on noise-free images.
_ADJOINT_ROWS = 64
# Camera rays traced, at most this many per side, to estimate the geometry's share of the pixels
# before a transport too large for the memory is refused (`_check_memory_before_tracing`).
_COVERAGE_PROBE = 64
# A pixel refined for its shadows is traced again at the directions where its samples disagree, and at
# the nearest directions of each: a shadow boundary moves continuously with the direction, so where it
# separates the samples at ω_k it crosses the pixel, maybe between the samples, at the neighbours of ω_k.
# Six: the cells around a cell of a near-uniform grid (a Fibonacci spiral's are hexagons, mostly).
_DIRECTION_NEIGHBOURS = 6


def _check_directions(n):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_DIRECTIONS:
        raise InputError(f"the number of directions must be an integer in [1, {MAX_DIRECTIONS}]; got {n!r}")


def _check_spp(spp, name="spp"):
    s = int(round(np.sqrt(spp))) if isinstance(spp, (int, np.integer)) and spp > 0 else 0
    if isinstance(spp, bool) or s * s != spp or not 1 <= spp <= MAX_SPP:
        raise InputError(f"{name} must be a square number in [1, {MAX_SPP}] (1, 4, 9, 16, ...); got {spp!r}")


def _check_adaptive(spp, adaptive_spp, tolerance):
    """``(adaptive_spp, tolerance)`` of an adaptive build, checked; None when no pixel is to be refined."""
    if adaptive_spp is None:
        return None
    _check_spp(adaptive_spp, "adaptive_spp")
    if adaptive_spp < spp:
        raise InputError(f"adaptive_spp must be at least spp = {spp}; got {adaptive_spp}")
    number = not isinstance(tolerance, bool) and isinstance(tolerance, (int, float, np.integer, np.floating))
    if not number or not tolerance >= 0:  # NaN too
        raise InputError(f"adaptive_tolerance must be a number >= 0; got {tolerance!r}")
    return None if adaptive_spp == spp else (int(adaptive_spp), float(tolerance))


class Transport:
    """A scene's light transport: directional source images on the geometry pixels.

    Build one with `build_transport`. Arrays are read-only.

    Attributes
    ----------
    scene : Scene
    omega : (N, 3) float64
        Light directions (upper hemisphere, toward the light).
    solid_angle : (N,) float64
        Ω_k in sr, summing to 2π.
    T : (d, N) float32
        Directional source images for unit irradiance, on the d geometry pixels.
    pixel_index : (d,) int64
        Flat (row-major) index of each geometry pixel in the H × W image.
    chroma : (d, 3) float32
        RGB albedo over gray albedo per pixel (ones for gray scenes).
    spp : int
        Sub-pixel samples per pixel (of the pixels not refined).
    adaptive_spp : int or None
        Sub-pixel samples of the refined pixels; None for a transport sampled at ``spp`` everywhere.
    refined : (d,) bool
        The pixels sampled at ``adaptive_spp`` (module docstring: adaptive sub-pixel sampling; a
        shadow edge's row takes those samples at the directions where its ``spp`` ones disagreed).
    bounces : int
        K, surface interactions per light path (1: direct light only; DESIGN.md §9).
    """

    def __init__(
        self,
        scene,
        omega,
        solid_angle,
        T,
        pixel_index,
        chroma,
        samples,
        spp,
        *,
        bounce=None,
        refined=None,
        adaptive_spp=None,
    ):
        self.scene = scene
        self.omega = readonly(np.asarray(omega, dtype=np.float64))
        self.solid_angle = readonly(np.asarray(solid_angle, dtype=np.float64))
        self.T = readonly(np.asarray(T, dtype=np.float32))
        self.pixel_index = readonly(np.asarray(pixel_index, dtype=np.int64))
        self.chroma = readonly(np.asarray(chroma, dtype=np.float32))
        self._samples = {k: readonly(v) for k, v in samples.items()}
        self.spp = int(spp)
        self.adaptive_spp = None if adaptive_spp is None else int(adaptive_spp)
        self.refined = readonly(np.zeros(len(self.T), dtype=bool) if refined is None else np.asarray(refined, bool))
        self._bounce = bounce  # `BounceOperator` of the interreflections (K > 1), else None
        self.bounces = 1 if bounce is None else bounce.bounces
        self.timings = {}
        self._cache_entry = None  # this transport's disk-cache entry (`CacheEntry`), if any
        self._harmonic = {}  # harmonic_images per order

    def __getstate__(self):
        """A pickle of the transport (to ship it to Dask workers once) holds its arrays and what was computed from
        them (TᵀT, the projection, harmonic images), without the Embree scene, a C object rebuilt from the scene's
        triangles on first use (`_tracer`), nor the disk-cache entry, which names files of this machine."""
        state = self.__dict__.copy()
        state.pop("_tracer", None)
        state["_cache_entry"] = None
        return state

    def __repr__(self):
        h, w = self.image_shape
        k = f", bounces={self.bounces}" if self.bounces > 1 else ""
        a = f", adaptive_spp={self.adaptive_spp} ({self.refined_share:.1%} refined)" if self.adaptive_spp else ""
        return (
            f"Transport({self.scene.name!r}, {w}x{h}, d={self.n_pixels}, N={self.n_directions}, spp={self.spp}{a}{k})"
        )

    @property
    def refined_share(self):
        """The share of the geometry pixels sampled at ``adaptive_spp``, in [0, 1]."""
        return float(np.mean(self.refined)) if self.n_pixels else 0.0

    @cached_property
    def _sample_counts(self):
        """(d,) int64: the sub-pixel samples of each pixel, in the pixel-major order of ``_samples``."""
        return readonly(np.where(self.refined, self.adaptive_spp or self.spp, self.spp).astype(np.int64))

    def _sample_rows(self, rows):
        """Indices (into ``_samples``) of the samples of the pixels ``rows`` (d',) int, pixel after pixel."""
        return sample_rows(self._sample_counts, rows)

    @property
    def bounce_settings(self):
        """The `BounceSettings` of the interreflections (K > 1), else None."""
        return None if self._bounce is None else self._bounce.settings

    @property
    def n_pixels(self):
        return self.T.shape[0]

    @property
    def n_directions(self):
        return self.T.shape[1]

    @property
    def image_shape(self):
        """(height, width) of the full image."""
        return self.scene.camera.height, self.scene.camera.width

    @cached_property
    def albedo(self):
        """(d, 3) float64 scene albedo at each geometry pixel, read-only.

        The mean RGB albedo over the pixel's sub-pixel samples that hit geometry, 0 where none
        does; its mean over channels is the gray albedo ρ̄_p of T[p, k] = ρ̄_p · coverage_p ·
        (shading), so a pixel of a surface with albedo A shows A/ρ_p times what the transport
        predicts. A weighted `subset` (rows scaled by √w_p) reports √w_p times it.
        """
        first = np.cumsum(self._sample_counts) - self._sample_counts
        weight = np.add.reduceat(self._samples["weight"].astype(np.float64), first)  # Σ ρ/π over the samples
        n_hit = np.add.reduceat(np.any(self._samples["normal"] != 0, axis=1).astype(np.int64), first)
        gray = np.divide(np.pi * weight, n_hit, out=np.zeros(len(n_hit)), where=n_hit > 0)
        return readonly(gray[:, None] * self.chroma.astype(np.float64))

    @property
    def mask(self):
        """(H, W) bool geometry mask: pixels whose camera rays hit geometry."""
        m = np.zeros(self.image_shape[0] * self.image_shape[1], dtype=bool)
        m[self.pixel_index] = True
        return m.reshape(self.image_shape)

    def subset(self, rows, weights=None):
        """A Transport on some of the geometry pixels, optionally with per-pixel weights.

        Parameters
        ----------
        rows : (d',) int or (d,) bool
            Geometry pixels to keep (indices into 0..d−1, or a mask).
        weights : (d',) float, optional
            Non-negative weights w_p; the rows of T are scaled by √w_p, so a least-squares fit on
            the subset with pixels also scaled by √w_p minimises Σ_p w_p (T x − b)_p². Such a
            transport is a fitting device: render the recovered `Lighting` on the full transport.

        Returns
        -------
        Transport
            Sharing the scene and directions; images map back to the same H × W frame.
        """
        rows = np.asarray(rows)
        rows = np.flatnonzero(rows) if rows.dtype == bool else rows.astype(np.int64)
        if len(rows) == 0:
            raise InputError("no pixels left to fit (the mask excludes every geometry pixel)")
        T = self.T[rows]
        scale = None
        if weights is not None:
            w = np.asarray(weights, dtype=np.float64)
            if w.shape != rows.shape or np.any(w < 0) or not np.all(np.isfinite(w)):
                raise ValueError(f"weights must be finite, non-negative and of shape {rows.shape}; got {w.shape}")
            scale = np.sqrt(w)
            T = T * scale.astype(np.float32)[:, None]
        sample_rows = self._sample_rows(rows)
        samples = {k: v[sample_rows] for k, v in self._samples.items()}
        bounce = None if self._bounce is None else self._bounce.subset(rows, scale)
        sub = Transport(
            self.scene,
            self.omega,
            self.solid_angle,
            T,
            self.pixel_index[rows],
            self.chroma[rows],
            samples,
            self.spp,
            bounce=bounce,
            refined=self.refined[rows],
            adaptive_spp=self.adaptive_spp,
        )
        if weights is not None:
            scale_s = np.repeat(np.sqrt(w), self._sample_counts[rows])
            sub._samples["weight"] = (samples["weight"] * scale_s).astype(np.float32)
        sub.__dict__["_tracer"] = self._tracer
        return sub

    @cached_property
    def _tracer(self):
        return EmbreeTracer(self.scene.triangles)

    # -- images <-> pixel vectors -------------------------------------------------------------
    def from_image(self, image, name="image"):
        """The geometry pixels of an (H, W) or (H, W, C) image: (d,) or (d, C) float64.

        Raises `InputError` when the image does not match the camera's size or holds NaN/inf.
        """
        img = np.asarray(image)
        h, w = self.image_shape
        if img.ndim not in (2, 3) or img.shape[:2] != (h, w) or (img.ndim == 3 and img.shape[2] not in (1, 3)):
            raise InputError(
                f"{name} must have shape ({h}, {w}) or ({h}, {w}, 3) to match the scene's camera; got {img.shape}"
            )
        if not np.all(np.isfinite(img)):
            raise InputError(f"{name} has NaN or infinite values")
        flat = img.reshape(h * w, -1)[self.pixel_index].astype(np.float64)
        return flat[:, 0] if flat.shape[1] == 1 else flat

    def to_image(self, values):
        """Scatter (d,) or (d, C) pixel values into an (H, W) or (H, W, C) float32 image; background 0."""
        v = np.asarray(values)
        h, w = self.image_shape
        out = np.zeros((h * w,) + v.shape[1:], dtype=np.float32)
        out[self.pixel_index] = v
        return out.reshape((h, w) + v.shape[1:])

    # -- derived bases --------------------------------------------------------------------------
    def source_images(self, omega, *, progress=False):
        """Directional source images at arbitrary directions, ray traced now.

        Parameters
        ----------
        omega : (K, 3) array_like
            Unit directions toward the light; those with ω_z ≤ 0 give zero images.

        Returns
        -------
        images : (d, K) float32
            Pixel values for unit irradiance from each direction (module docstring), with this
            transport's interreflections (its cache's direct irradiance traced at ``omega`` too).
        """
        omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
        if not self.refined.any():
            images = trace_sources(
                self._tracer, self._samples, omega, self.n_pixels, self.spp, progress, self.scene.name
            )
        else:  # the pixels of each sample count apart
            images = np.empty((self.n_pixels, len(omega)), dtype=np.float32)
            for spp in np.unique(self._sample_counts):
                rows = np.flatnonzero(self._sample_counts == spp)
                samples = {k: v[self._sample_rows(rows)] for k, v in self._samples.items()}
                images[rows] = trace_sources(
                    self._tracer, samples, omega, len(rows), int(spp), progress, self.scene.name
                )
        if self._bounce is not None:
            images += self._bounce.images(self._tracer, omega, progress, self.scene.name)
        return images

    def harmonic_images(self, order=2):
        """Images under real-SH radiance Y_j (paper Sec. 4.2, Alg. 1 step 2; DESIGN.md §2 step 4).

        H[:, j] = Σ_k Y_j(ω_k) Ω_k T[:, k], cast shadows included.

        Returns
        -------
        H : (d, (order+1)²) float64, read-only (cached per order).
        """
        if order not in self._harmonic:
            weights = (real_sh(order, self.omega) * self.solid_angle[:, None]).astype(np.float32)
            self._harmonic[order] = readonly((self.T @ weights).astype(np.float64))
        return self._harmonic[order]

    @cached_property
    def gram(self):
        """TᵀT, (N, N) float64, accumulated in float64 over row blocks; read-only.

        A transport from the disk cache (`build_transport`) keeps it beside its entry, so that it is
        computed once per entry rather than once per process (0.3 s at 128², N = 977; every
        command line call that fits lighting needs it).
        """
        if self._cache_entry is not None:
            G = self._cache_entry.load_gram(self.n_directions)
            if G is not None:
                return readonly(G)
        G = np.zeros((self.n_directions, self.n_directions))
        for block in self._row_blocks():
            G += block.T @ block
        if self._cache_entry is not None:
            self._cache_entry.save_gram(G)
        return readonly(G)

    @cached_property
    def projection(self):
        """The `HarmonicProjection` of this transport's 9 harmonic images (order 2), computed once."""
        from ..projection import HarmonicProjection

        Y_omega = real_sh(2, self.omega) * self.solid_angle[:, None]  # (N, 9): H = T Y_Ω
        return HarmonicProjection(self.gram, Y_omega, T=self.T)

    def adjoint(self, values):
        """Tᵀ v for pixel values v (d,) or (d, C), in float64: (N,) or (N, C).

        Exact products of the float32 T: it is converted to float64 `_ADJOINT_ROWS` rows at a
        time into one buffer that stays in cache.
        """
        v = np.asarray(values, dtype=np.float64)
        v2 = v.reshape(len(v), -1)
        out = np.zeros((self.n_directions, v2.shape[1]))
        buf = np.empty((_ADJOINT_ROWS, self.n_directions))
        for start in range(0, self.n_pixels, _ADJOINT_ROWS):
            block = buf[: min(_ADJOINT_ROWS, self.n_pixels - start)]
            np.copyto(block, self.T[start : start + _ADJOINT_ROWS])
            out += block.T @ v2[start : start + _ADJOINT_ROWS]
        return out.reshape((self.n_directions,) + v.shape[1:])

    def _row_blocks(self):
        for start in range(0, self.n_pixels, _BLOCK_ROWS):
            yield self.T[start : start + _BLOCK_ROWS].astype(np.float64)

    def render_weights(self, weights):
        """The image Σ_k x_k T[:, k] of directional-source irradiances ``weights`` (N,) or (N, C): (d,) or (d, C).

        RGB weights are tinted by the pixels' albedo chroma.
        """
        x = np.asarray(weights, dtype=np.float64)
        img = self.T.astype(np.float64) @ x if x.ndim == 1 else (self.T @ x.astype(np.float32)).astype(np.float64)
        return img * self.chroma if img.ndim == 2 and img.shape[1] == 3 else img


@one_blas_thread()
def object_coverage(scene, spp=4):
    """Each object's share of each pixel: alpha mattes of the scene's objects as the camera sees them.

    Parameters
    ----------
    scene : Scene
    spp : int, default=4
        Stratified sub-pixel camera rays per pixel, a square number (as `build_transport`).

    Returns
    -------
    coverage : (H, W, n_objects) float64 in [0, 1]
        The fraction of the pixel's sub-pixel rays whose first hit is on each object, in the order
        of ``scene.objects``; over the objects it sums to the pixel's geometry coverage (≤ 1).
    """
    _check_spp(spp)
    cam = scene.camera
    eye, dirs = cam.rays(cam.pixel_samples(spp))
    prim, _ = EmbreeTracer(scene.triangles).intersect(np.broadcast_to(eye, dirs.shape), dirs)
    first_face = np.cumsum([0] + [len(o.mesh.faces) for o in scene.objects])
    hit = prim >= 0
    owner = np.searchsorted(first_face, prim[hit], side="right") - 1  # object of each hit triangle
    counts = np.zeros((cam.height * cam.width, len(scene.objects)))
    np.add.at(counts, (np.flatnonzero(hit) // spp, owner), 1.0)
    return (counts / spp).reshape(cam.height, cam.width, len(scene.objects))


def _describe(scene, n_directions, spp, bounces=1, adaptive=None):
    cam = scene.camera
    k = f", bounces={bounces}" if bounces > 1 else ""
    a = f", adaptive_spp={adaptive[0]}" if adaptive else ""
    return f"the transport of scene {scene.name!r} at {cam.width}x{cam.height}, N={n_directions}, spp={spp}{a}{k}"


def _check_memory_before_tracing(scene, n_directions, spp):
    """Refuse, before the camera rays, a transport that would not fit (`_memory.check_memory`).

    Checked: the camera rays' own peak, and the transport for the pixels that see geometry,
    bounded by all W·H pixels or, where that bound is too much, estimated from camera rays through
    at most `_COVERAGE_PROBE`² pixel centres (the exact check follows the camera rays). The
    message gives the larger of the two.
    """
    cam = scene.camera
    n_all = cam.width * cam.height
    primary = (_memory.primary_bytes(cam.width, cam.height, spp), f"{n_all * spp:,} camera rays while tracing them")
    bound = _memory.transport_bytes(n_all, n_directions, spp, THREADS)
    limit, _ = _memory.memory_limit()
    if limit is None or max(primary[0], bound) <= limit:
        return
    d, share = n_all, "all the pixels"
    if bound > limit:
        nu, nv = min(cam.width, _COVERAGE_PROBE), min(cam.height, _COVERAGE_PROBE)
        u, v = np.meshgrid((np.arange(nu) + 0.5) * cam.width / nu, (np.arange(nv) + 0.5) * cam.height / nv)
        eye, dirs = cam.rays(np.stack([u.ravel(), v.ravel()], 1))
        prim, _ = EmbreeTracer(scene.triangles).intersect(np.broadcast_to(eye, dirs.shape), dirs)
        coverage = float(np.mean(prim >= 0))
        d, share = int(round(coverage * n_all)), f"{coverage:.0%} of the image"
    shadow = (
        _memory.transport_bytes(d, n_directions, spp, THREADS),
        f"T: about {d:,} geometry pixels ({share}) x {n_directions} directions x 4 bytes",
    )
    _memory.check_memory(*max(primary, shadow), _describe(scene, n_directions, spp))


def build_transport(
    scene,
    n_directions=DEFAULT_DIRECTIONS,
    spp=DEFAULT_SPP,
    *,
    omega=None,
    cache=True,
    progress=False,
    bounces=DEFAULT_BOUNCES,
    bounce_settings=None,
    adaptive_spp=None,
    adaptive_tolerance=1.0,
):
    """Ray trace (or load from the cache) the light transport of a scene.

    Parameters
    ----------
    scene : Scene
    n_directions : int, default=DEFAULT_DIRECTIONS (1500)
        N, the number of directional sources on the upper hemisphere (Fibonacci spiral, Ω_k = 2π/N);
        the paper uses 977 (`PAPER_DIRECTIONS`). Ignored when ``omega`` is given.
    spp : int, default=4
        Stratified sub-pixel samples per pixel, a square number (4 = 2 × 2).
    omega : (N, 3) array_like, optional
        Explicit unit directions; their solid angles are then taken equal, 2π/N.
    cache : bool or path-like, default=True
        False: always trace. True: use `default_cache_dir`. A path: use that folder. Entries are
        keyed by the scene's content hash, the directions and spp, written atomically and verified
        by checksum on load; a corrupt, stale or incomplete entry is rebuilt with a warning. Safe
        for several processes at once (`sparselight.transport.cache`). A folder that cannot be
        written warns once and the transport is returned uncached.
    progress : bool, default=False
        Show a progress bar while tracing.
    bounces : int, default=1
        K, surface interactions on a path from the camera (DESIGN.md §9; Mitsuba's ``max_depth`` is
        K + 1): 1 is direct light only (paper Eq. 2); K > 1 adds up to K − 1 diffuse
        interreflections (`sparselight.transport._bounce`), on top of the direct transport (itself
        read from or written to the cache). Its cache entry is keyed by K and ``bounce_settings``.
    bounce_settings : BounceSettings, optional
        Rays and cache points of the interreflections (defaults: `BounceSettings`); unused for K = 1.
    adaptive_spp : int, optional
        Adaptive sub-pixel sampling (module docstring): pixels whose ``spp`` samples disagree (a
        silhouette, a depth edge, a shadow boundary under some of the directions) are traced again
        with ``adaptive_spp`` samples, a square number ≥ spp; the share refined is the transport's
        `Transport.refined_share`. None (default) or ``spp`` samples every pixel at ``spp``, as
        before. Part of the cache key; the interreflections (K > 1) gather from the same samples.
    adaptive_tolerance : float, default=1.0
        A factor on every tolerance of the detector (`sparselight.transport._edges`): smaller
        refines more pixels, 0 every one (then the transport is the one at ``adaptive_spp``), ``inf``
        none (the one at ``spp``). Part of the cache key.

    Returns
    -------
    Transport

    Raises
    ------
    InputError
        For out-of-range N, spp, adaptive_spp or K, a camera that sees no geometry, and a transport that would not
        fit in memory (`sparselight.transport._memory`: half the available memory, or
        ``$SPARSELIGHT_MAX_MEMORY``), checked before it is allocated.
    """
    if omega is None:
        _check_directions(n_directions)
        omega, solid_angle = fibonacci_hemisphere(n_directions)
    else:
        omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
        _check_directions(len(omega))
        omega = omega / np.linalg.norm(omega, axis=1, keepdims=True)
        if np.any(omega[:, 2] <= 0):
            raise InputError("light directions must lie on the upper hemisphere (z > 0)")
        solid_angle = np.full(len(omega), 2 * np.pi / len(omega))
    _check_spp(spp)
    adaptive = _check_adaptive(spp, adaptive_spp, adaptive_tolerance)
    check_bounces(bounces)
    settings = BounceSettings() if bounce_settings is None else bounce_settings
    if not isinstance(settings, BounceSettings):
        raise InputError(f"bounce_settings must be a BounceSettings; got {type(settings).__name__}")
    return _build(scene, omega, solid_angle, spp, cache, progress, int(bounces), settings, adaptive)


def _build(scene, omega, solid_angle, spp, cache, progress, bounces=1, settings=None, adaptive=None):
    """`build_transport` after its checks: from the cache, or traced (and then cached).

    ``adaptive``: ``(adaptive_spp, tolerance)`` for adaptive sub-pixel sampling, else None.
    """
    n = len(omega)
    what = _describe(scene, n, spp, bounces, adaptive)
    entry = None
    if cache:
        keys = [_edges.detector_key(*adaptive) if adaptive else None, settings.key(bounces) if bounces > 1 else None]
        extra = ";".join(k for k in keys if k) or None  # None: the key of a transport without either
        folder = default_cache_dir() if cache is True else Path(cache)
        entry = CacheEntry.for_transport(folder, scene, omega, spp, extra)
        if entry.npz.is_file():  # loading reads the arrays into memory
            _memory.check_memory(entry.npz.stat().st_size, f"its cache entry {entry.npz.name}", what)
        loaded = entry.load(scene)
        if loaded is not None:
            arrays, samples, meta = loaded
            bounce = None
            if bounces > 1:
                bounce = BounceOperator.from_arrays(
                    {k[len("bounce_") :]: v for k, v in arrays.items() if k.startswith("bounce_")},
                    bounces,
                    settings,
                    scene.diagonal,
                )
            transport = Transport(
                scene,
                arrays["omega"],
                arrays["solid_angle"],
                arrays["T"],
                arrays["pixel_index"],
                arrays["chroma"],
                samples,
                int(meta["spp"]),
                bounce=bounce,
                refined=arrays.get("refined"),
                adaptive_spp=meta.get("adaptive_spp"),
            )
            transport.timings = {**meta.get("timings", {}), "cached": True}
            transport._cache_entry = CacheEntry(entry.npz, entry.meta, meta["sha256"])
            return transport

    if bounces > 1:
        transport = _build_bounced(scene, omega, solid_angle, spp, cache, progress, bounces, settings, what, adaptive)
    elif adaptive:
        transport = _build_adaptive(scene, omega, solid_angle, spp, progress, *adaptive)
    else:
        transport = _build_direct(scene, omega, solid_angle, spp, progress)
    if entry is not None:
        arrays = {k: getattr(transport, k) for k in ("omega", "solid_angle", "T", "pixel_index", "chroma")}
        meta = {
            "scene": scene.name,
            "scene_hash": scene.content_hash,
            "n_directions": transport.n_directions,
            "spp": transport.spp,
            "shape": list(transport.image_shape),
            "timings": transport.timings,
        }
        if bounces > 1:
            arrays.update({f"bounce_{k}": v for k, v in transport._bounce.arrays().items()})
            meta.update(bounces=bounces, bounce_settings=asdict(settings))
        if adaptive:
            arrays["refined"] = transport.refined
            meta.update(adaptive_spp=adaptive[0], adaptive_tolerance=adaptive[1])
        try:
            transport._cache_entry = entry.save(arrays, transport._samples, meta)
        except OSError as exc:  # a cache folder that cannot be written: go on without it
            warn_unwritable(entry.npz.parent, exc)
    return transport


def _build_bounced(scene, omega, solid_angle, spp, cache, progress, bounces, settings, what, adaptive=None):
    """T_K = T₁ + the interreflections (`_bounce`), T₁ from the cache or traced (and cached)."""
    direct = _build(scene, omega, solid_angle, spp, cache, progress, adaptive=adaptive)
    tracer = direct._tracer
    t0 = time.perf_counter()
    operator, timings = build_bounce(
        scene, tracer, direct._samples, direct._sample_counts, direct.pixel_index, bounces, settings, what
    )
    operator.check_memory(len(omega), what)
    t1 = time.perf_counter()
    E0 = operator.cache_irradiance(tracer, omega, progress, scene.name)
    t2 = time.perf_counter()
    T = operator.indirect(E0)
    del E0
    np.add(T, direct.T, out=T)
    t3 = time.perf_counter()
    transport = Transport(
        scene,
        omega,
        solid_angle,
        T,
        direct.pixel_index,
        direct.chroma,
        direct._samples,
        spp,
        bounce=operator,
        refined=direct.refined,
        adaptive_spp=direct.adaptive_spp,
    )
    transport.__dict__["_tracer"] = tracer
    transport.timings = {
        "direct": direct.timings,
        **timings,
        "bounce_operator_s": t1 - t0,
        "bounce_cache_shadow_s": t2 - t1,
        "bounce_sum_s": t3 - t2,
    }
    return transport


def _build_direct(scene, omega, solid_angle, spp, progress):
    """T₁ traced (paper Eq. 2; module docstring)."""
    n = len(omega)
    _check_memory_before_tracing(scene, n, spp)
    t0 = time.perf_counter()
    tracer, pixel_index, chroma, samples = primary_samples(scene, spp)
    _memory.check_memory(
        _memory.transport_bytes(len(pixel_index), n, spp, THREADS),
        f"T: {len(pixel_index):,} geometry pixels x {n} directions x 4 bytes",
        _describe(scene, n, spp),
    )
    t1 = time.perf_counter()
    T = trace_sources(tracer, samples, omega, len(pixel_index), spp, progress, scene.name)
    t2 = time.perf_counter()
    transport = Transport(scene, omega, solid_angle, T, pixel_index, chroma, samples, spp)
    transport.__dict__["_tracer"] = tracer
    transport.timings = {"primary_s": t1 - t0, "shadow_s": t2 - t1}
    return transport


def _build_adaptive(scene, omega, solid_angle, spp, progress, adaptive_spp, tolerance):
    """T₁ with adaptive sub-pixel sampling (module docstring): traced at ``spp``, refined at ``adaptive_spp``.

    The camera rays at ``spp`` give the geometric edges (`_edges.geometry_stats`, `_edges.refine`),
    traced at ``adaptive_spp`` only. The other pixels' shadow rays at ``spp`` give their rows of T,
    their spread (`_edges.shadow_edges`) and, per direction, whether their samples disagree; the
    pixels of shadow edges are traced again at ``adaptive_spp`` for those directions only. Rows stay
    in pixel order, samples pixel-major.
    """
    n = len(omega)
    what = _describe(scene, n, spp, adaptive=(adaptive_spp, tolerance))
    _check_memory_before_tracing(scene, n, spp)
    cam = scene.camera
    t0 = time.perf_counter()
    tracer, pixel_index, chroma, samples = primary_samples(scene, spp, shading=True)
    geometric, features = _edges.geometry_stats(samples, spp, cam.center, tolerance)
    edges = _edges.refine(
        pixel_index, geometric, features, _edges.geometry_tolerances(features, tolerance), (cam.height, cam.width)
    )
    coarse = np.flatnonzero(~np.isin(pixel_index, edges))  # rows of pixel_index traced at spp
    samples = {k: samples[k][sample_rows(spp, coarse)] for k in ("origin", "normal", "weight")}
    _memory.check_memory(
        _memory.transport_bytes(len(coarse), n, spp, THREADS) + n * len(coarse) // 8,
        f"T: {len(coarse):,} pixels x {n} directions x 4 bytes",
        what,
    )
    t1 = time.perf_counter()
    if len(coarse):
        T_coarse, spread, disagree = trace_sources(
            tracer, samples, omega, len(coarse), spp, progress, scene.name, disagreement=True
        )
    else:  # every pixel is an edge
        T_coarse, spread, disagree = np.zeros((0, n), dtype=np.float32), np.zeros(0), np.zeros((n, 0), np.uint8)
    shadow = np.flatnonzero(_edges.shadow_edges(spread, spp, float(T_coarse.max(initial=0.0)), tolerance))
    t2 = time.perf_counter()
    _, edge_index, edge_chroma, edge_samples = primary_samples(scene, adaptive_spp, pixels=edges, tracer=tracer)
    _, shadow_index, shadow_chroma, shadow_samples = primary_samples(
        scene, adaptive_spp, pixels=pixel_index[coarse[shadow]], tracer=tracer
    )
    shadow = shadow[np.isin(pixel_index[coarse[shadow]], shadow_index)]  # (all, unless no finer sample hits)
    kept = np.setdiff1d(np.arange(len(coarse)), shadow)  # rows of T_coarse that stay as they are
    d = len(kept) + len(edge_index) + len(shadow_index)
    if d == 0:
        raise InputError(f"scene {scene.name!r}: the camera sees no geometry (every camera ray misses)")
    fine = len(edge_index) + len(shadow_index)
    _memory.check_memory(
        4 * n * (len(coarse) + d) + _memory.transport_bytes(fine, n, adaptive_spp, THREADS),
        f"T: {d:,} geometry pixels x {n} directions x 4 bytes, {fine:,} of them refined, and the "
        f"{len(coarse):,} rows traced before",
        what,
    )
    # per direction, the shadow edges' pixels whose samples at spp disagree there or at a neighbouring
    # direction (`_DIRECTION_NEIGHBOURS`): packed bits over shadow_index
    disagree = np.stack([np.packbits(np.unpackbits(row, count=len(coarse))[shadow]) for row in disagree])
    active = np.bitwise_or.reduce(disagree[_direction_neighbours(omega)], axis=1)
    del disagree
    t3 = time.perf_counter()

    def trace(index, fine_samples, **kw):
        if not len(index):
            return np.zeros((0, n), dtype=np.float32)
        return trace_sources(tracer, fine_samples, omega, len(index), adaptive_spp, progress, scene.name, **kw)

    T_edge = trace(edge_index, edge_samples)
    t_edge = time.perf_counter()
    T_shadow = trace(shadow_index, shadow_samples, active=active)
    t4 = time.perf_counter()
    # rows in pixel order: the coarse rows kept, the edges', the shadow edges', each put in its place
    parts = [(pixel_index[coarse[kept]], spp), (edge_index, adaptive_spp), (shadow_index, adaptive_spp)]
    source = np.concatenate([p for p, _ in parts])
    place = np.empty(d, dtype=np.int64)
    place[np.argsort(source, kind="stable")] = np.arange(d)
    at = np.split(place, np.cumsum([len(p) for p, _ in parts])[:-1])
    T = _zeros((d, n), dtype=np.float32)  # (small pages: `_zeros`)
    T[at[0]] = T_coarse[kept]
    T[at[1]] = T_edge
    del T_edge
    for a in range(0, len(shadow), _BLOCK_ROWS):  # where its samples at spp agreed, a shadow edge keeps its value
        b = min(a + _BLOCK_ROWS, len(shadow))
        traced = np.unpackbits(active[:, a // 8 : -(-b // 8)], axis=1, count=b - a).T.astype(bool)
        T[at[2][a:b]] = np.where(traced, T_shadow[a:b], T_coarse[shadow[a:b]])
    del T_coarse, T_shadow
    refined = np.zeros(d, dtype=bool)
    refined[np.concatenate(at[1:])] = True
    all_chroma = np.empty((d, 3), dtype=chroma.dtype)
    all_chroma[place] = np.concatenate([chroma[coarse[kept]], edge_chroma, shadow_chroma])
    owner = np.concatenate([np.repeat(rows, count) for rows, (_, count) in zip(at, parts)])
    order = np.argsort(owner, kind="stable")  # pixel-major, each pixel's samples in stratum order
    all_samples = {
        k: np.concatenate([samples[k][sample_rows(spp, kept)], edge_samples[k], shadow_samples[k]])[order]
        for k in samples
    }
    t5 = time.perf_counter()
    transport = Transport(
        scene,
        omega,
        solid_angle,
        T,
        np.sort(source),
        all_chroma,
        all_samples,
        spp,
        refined=refined,
        adaptive_spp=adaptive_spp,
    )
    transport.__dict__["_tracer"] = tracer
    transport.timings = {
        "primary_s": t1 - t0,
        "shadow_s": t2 - t1,
        "refine_primary_s": t3 - t2,
        "refine_edges_s": t_edge - t3,
        "refine_shadows_s": t4 - t_edge,
        "refine_merge_s": t5 - t4,
        "refined_edges": len(edge_index),
        "refined_shadows": len(shadow_index),
        # of the shadow edges' (pixel, direction) pairs, the share traced again
        "refined_shadow_directions": float(np.unpackbits(active, axis=1, count=len(shadow_index)).mean())
        if len(shadow_index)
        else 0.0,
    }
    return transport


def _direction_neighbours(omega):
    """(N, 1 + `_DIRECTION_NEIGHBOURS`) int: each direction and its nearest ones (unit vectors (N, 3))."""
    from scipy.spatial import cKDTree

    k = min(len(omega), 1 + _DIRECTION_NEIGHBOURS)
    return cKDTree(omega).query(omega, k)[1].reshape(len(omega), k)
