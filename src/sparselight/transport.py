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
"""

import hashlib
import json
import mmap
import os
import sys
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from functools import cached_property
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from .errors import InputError
from .io import atomic_write, file_sha256, write_json
from .sphere import fibonacci_hemisphere, real_sh

__all__ = ["Transport", "build_transport", "object_coverage", "default_cache_dir", "MAX_DIRECTIONS", "MAX_SPP"]

MAX_DIRECTIONS = 20000
MAX_SPP = 64
_CACHE_VERSION = "sparselight.transport/1"

# Embree works in float32. A shadow ray starting exactly on its surface can hit that surface again
# (shadow acne), so origins step off along the normal by a distance proportional to the scene's size:
# 1e-5 × diagonal is ~100 float32 ULPs at the scene's extent, and far below any feature we model.
_EMBREE_DTYPE = np.float32
_RAY_OFFSET = 1e-5
_THREADS = 2  # this project's machines have two cores; run() releases the GIL

# A pool task traces a block of consecutive directions and writes their columns of the row-major
# (d, N) T at once: 64 columns are 256 contiguous bytes per pixel, where one column at a time costs a
# cache miss per pixel (measured: 1.9 ms of 7.8 per direction at 65536 pixels and 1 sample each).
# The block's rows of Tᵀ are buffered per thread, at most _BLOCK_BYTES of them.
_BLOCK_DIRECTIONS = 64
_BLOCK_BYTES = 64 << 20
_TFAR = np.float32(1e37)  # shadow rays run to infinity (embreex's own default tfar)
_TFAR_BITS = _TFAR.view(np.int32)
_SIGN_BIT = np.int32(-(1 << 31))  # of a float32, as int32

_BLOCK_ROWS = 4096  # rows of T converted to float64 at a time for exact Gram products
# Rows of T converted to float64 at a time by `Transport.adjoint`: a 64 × N block stays in cache,
# which makes the exact float64 product 1.2× the cost of a float32 one (128², N = 1000; 4096-row
# blocks made it 2–3× slower). A float32 product is not enough for the sparse method: its
# cross-validation errors are differences of terms up to 10⁸ times larger on noise-free images.
_ADJOINT_ROWS = 64


def default_cache_dir():
    """Where transports are cached: ``$SPARSELIGHT_CACHE_DIR``, else ``$XDG_CACHE_HOME/sparselight``, else ``~/.cache/sparselight``."""
    env = os.environ.get("SPARSELIGHT_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "sparselight"


class _EmbreeTracer:
    """The one place that talks to embreex: float32 casts, intersection and occlusion queries."""

    def __init__(self, triangles):
        try:
            from embreex import mesh_construction, rtcore_scene
        except ImportError as exc:  # pragma: no cover - embreex is a hard dependency
            raise ImportError("sparselight needs embreex for ray tracing: pip install embreex") from exc
        self._triangles = np.ascontiguousarray(triangles, dtype=_EMBREE_DTYPE).reshape(-1, 3, 3)
        self._scene = rtcore_scene.EmbreeScene()
        mesh_construction.TriangleMesh(self._scene, self._triangles)

    def intersect(self, origins, directions):
        """First hit: (primitive id (n,) int, -1 on a miss; distance (n,) float32)."""
        o = np.ascontiguousarray(origins, dtype=_EMBREE_DTYPE)
        d = np.ascontiguousarray(directions, dtype=_EMBREE_DTYPE)
        out = self._scene.run(o, d, output=1)
        return out["primID"].astype(np.int64), out["tfar"]

    def occlusion_mask(self, origins, directions, tfar):
        """(n,) int32 straight from embreex: −1 where the ray escapes, 0 where it hits geometry before ``tfar``.

        A ray with tfar < tnear = 0 is skipped by Embree, at no measurable cost: a mask that needs
        no gather. embreex 4 reports it as 0 too (see `mask_is_exact`). ``directions`` is (n, 3),
        or (1, 3) for one direction shared by every ray; ``tfar`` is (n,) float32.
        """
        o = np.ascontiguousarray(origins, dtype=_EMBREE_DTYPE)
        d = np.ascontiguousarray(directions, dtype=_EMBREE_DTYPE)
        t = np.ascontiguousarray(tfar, dtype=_EMBREE_DTYPE)
        return self._scene.run(o, d, dists=t, query="OCCLUDED")

    @cached_property
    def mask_is_exact(self):
        """Whether `occlusion_mask` gives exactly −1 (all bits set) for a free ray and 0 for an
        occluded or a skipped one, so that it can be ANDed with float32 bits; checked on three rays.
        """
        tri = self._triangles.astype(np.float64)
        lo, hi = tri.reshape(-1, 3).min(axis=0), tri.reshape(-1, 3).max(axis=0)
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        big = int(np.argmax(np.linalg.norm(cross, axis=1)))
        n = cross[big] / np.linalg.norm(cross[big])
        step = 1e-3 * max(np.linalg.norm(hi - lo), 1e-30)
        above = [(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + step]
        origins = [above, tri[big].mean(axis=0) + step * n, above]  # free, occluded, skipped
        directions = [[0.0, 0.0, 1.0], -n, [0.0, 0.0, 1.0]]
        got = self.occlusion_mask(origins, directions, np.array([_TFAR, _TFAR, -1.0], dtype=_EMBREE_DTYPE))
        return got.dtype == np.int32 and got.tolist() == [-1, 0, 0]


def _check_directions(n):
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not 1 <= n <= MAX_DIRECTIONS:
        raise InputError(f"the number of directions must be an integer in [1, {MAX_DIRECTIONS}]; got {n!r}")


def _check_spp(spp):
    s = int(round(np.sqrt(spp))) if isinstance(spp, (int, np.integer)) and spp > 0 else 0
    if isinstance(spp, bool) or s * s != spp or not 1 <= spp <= MAX_SPP:
        raise InputError(f"spp must be a square number in [1, {MAX_SPP}] (1, 4, 9, 16, ...); got {spp!r}")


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
        Sub-pixel samples per pixel.
    """

    def __init__(self, scene, omega, solid_angle, T, pixel_index, chroma, samples, spp):
        self.scene = scene
        self.omega = _readonly(np.asarray(omega, dtype=np.float64))
        self.solid_angle = _readonly(np.asarray(solid_angle, dtype=np.float64))
        self.T = _readonly(np.asarray(T, dtype=np.float32))
        self.pixel_index = _readonly(np.asarray(pixel_index, dtype=np.int64))
        self.chroma = _readonly(np.asarray(chroma, dtype=np.float32))
        self._samples = {k: _readonly(v) for k, v in samples.items()}
        self.spp = int(spp)
        self.timings = {}
        self._cache_entry = None  # (npz, json) paths of this transport's disk-cache entry, if any

    def __repr__(self):
        h, w = self.image_shape
        return f"Transport({self.scene.name!r}, {w}x{h}, d={self.n_pixels}, N={self.n_directions}, spp={self.spp})"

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
        weight = self._samples["weight"].astype(np.float64).reshape(-1, self.spp)  # ρ/π per sample
        hit = np.any(self._samples["normal"] != 0, axis=1).reshape(-1, self.spp)
        n_hit = hit.sum(axis=1)
        gray = np.divide(np.pi * weight.sum(axis=1), n_hit, out=np.zeros(len(n_hit)), where=n_hit > 0)
        return _readonly(gray[:, None] * self.chroma.astype(np.float64))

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
        if weights is not None:
            w = np.asarray(weights, dtype=np.float64)
            if w.shape != rows.shape or np.any(w < 0) or not np.all(np.isfinite(w)):
                raise ValueError(f"weights must be finite, non-negative and of shape {rows.shape}; got {w.shape}")
            T = T * np.sqrt(w).astype(np.float32)[:, None]
        sample_rows = (rows[:, None] * self.spp + np.arange(self.spp)).ravel()
        samples = {k: v[sample_rows] for k, v in self._samples.items()}
        sub = Transport(self.scene, self.omega, self.solid_angle, T, self.pixel_index[rows], self.chroma[rows], samples, self.spp)
        if weights is not None:
            sub._samples["weight"] = (samples["weight"] * np.repeat(np.sqrt(w), self.spp)).astype(np.float32)
        sub.__dict__["_tracer"] = self._tracer
        return sub

    @cached_property
    def _tracer(self):
        return _EmbreeTracer(self.scene.triangles)

    # -- images <-> pixel vectors -------------------------------------------------------------
    def from_image(self, image, name="image"):
        """The geometry pixels of an (H, W) or (H, W, C) image: (d,) or (d, C) float64.

        Raises `InputError` when the image does not match the camera's size or holds NaN/inf.
        """
        img = np.asarray(image)
        h, w = self.image_shape
        if img.ndim not in (2, 3) or img.shape[:2] != (h, w) or (img.ndim == 3 and img.shape[2] not in (1, 3)):
            raise InputError(f"{name} must have shape ({h}, {w}) or ({h}, {w}, 3) to match the scene's camera; got {img.shape}")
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
            Pixel values for unit irradiance from each direction (module docstring).
        """
        omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
        return _trace_sources(self._tracer, self._samples, omega, self.n_pixels, self.spp, progress, self.scene.name)

    def harmonic_images(self, order=2):
        """Images under real-SH radiance Y_j (paper Sec. 4.2, Alg. 1 step 2; DESIGN.md §2 step 4).

        H[:, j] = Σ_k Y_j(ω_k) Ω_k T[:, k], cast shadows included.

        Returns
        -------
        H : (d, (order+1)²) float64, read-only (cached per order).
        """
        cache = self.__dict__.setdefault("_harmonic_cache", {})
        if order not in cache:
            weights = (real_sh(order, self.omega) * self.solid_angle[:, None]).astype(np.float32)
            cache[order] = _readonly((self.T @ weights).astype(np.float64))
        return cache[order]

    @cached_property
    def gram(self):
        """TᵀT, (N, N) float64, accumulated in float64 over row blocks; read-only.

        A transport from the disk cache (`build_transport`) keeps it beside its entry, so that it is
        computed once per entry rather than once per process (0.3 s at 128², N = 977; every
        command line call that fits lighting needs it).
        """
        if self._cache_entry is not None:
            G = _load_cached_gram(*self._cache_entry, self.n_directions)
            if G is not None:
                return G
        G = np.zeros((self.n_directions, self.n_directions))
        for block in self._row_blocks():
            G += block.T @ block
        if self._cache_entry is not None:
            _save_cached_gram(*self._cache_entry, G)
        return _readonly(G)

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


def _readonly(a):
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


# One BLAS thread: OpenBLAS threads on the (n, 3) @ (3, 3) products of the camera rays made this
# step 3× slower on two busy cores (0.25 s against 0.09 s at 256², 4 samples per pixel).
@threadpool_limits.wrap(limits=1, user_api="blas")
def _primary_samples(scene, spp):
    """Trace the camera rays of every sub-pixel sample; keep those of pixels that see geometry."""
    cam = scene.camera
    tracer = _EmbreeTracer(scene.triangles)
    eye, dirs = cam.rays(cam.pixel_samples(spp))
    prim, dist = tracer.intersect(np.broadcast_to(eye, dirs.shape), dirs)
    hit = prim >= 0
    n_pix = cam.width * cam.height
    hit_pix = hit.reshape(n_pix, spp)
    pixel_index = np.flatnonzero(hit_pix.any(axis=1))
    if len(pixel_index) == 0:
        raise InputError(f"scene {scene.name!r}: the camera sees no geometry (every camera ray misses)")
    keep = np.zeros(n_pix, dtype=bool)
    keep[pixel_index] = True
    sel = np.repeat(keep, spp)  # samples of kept pixels, spp per pixel, in pixel order
    prim, dist, dirs, hit = prim[sel], dist[sel].astype(np.float64), dirs[sel], hit[sel]
    face = np.where(hit, prim, 0)
    normal = np.asarray(scene.face_normals)[face]
    normal *= np.where(np.sum(normal * dirs, axis=1) > 0, -1.0, 1.0)[:, None]  # face the camera
    normal[~hit] = 0.0
    point = eye + dirs * dist[:, None]
    point[~hit] = 0.0
    origin = point + (_RAY_OFFSET * scene.diagonal) * normal
    albedo_rgb = np.where(hit[:, None], np.asarray(scene.face_albedo)[face], 0.0)
    albedo = albedo_rgb.mean(axis=1)
    per_pixel_gray = albedo.reshape(-1, spp).sum(axis=1)
    per_pixel_rgb = albedo_rgb.reshape(-1, spp, 3).sum(axis=1)
    chroma = np.divide(per_pixel_rgb, per_pixel_gray[:, None], out=np.ones_like(per_pixel_rgb), where=per_pixel_gray[:, None] > 0)
    samples = {
        "origin": origin.astype(_EMBREE_DTYPE),
        "normal": normal.astype(np.float32),
        "weight": (albedo / np.pi).astype(np.float32),  # ρ/π of the Lambertian BRDF
    }
    return tracer, pixel_index, chroma, samples


@threadpool_limits.wrap(limits=1, user_api="blas")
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
    prim, _ = _EmbreeTracer(scene.triangles).intersect(np.broadcast_to(eye, dirs.shape), dirs)
    first_face = np.cumsum([0] + [len(o.mesh.faces) for o in scene.objects])
    hit = prim >= 0
    owner = np.searchsorted(first_face, prim[hit], side="right") - 1  # object of each hit triangle
    counts = np.zeros((cam.height * cam.width, len(scene.objects)))
    np.add.at(counts, (np.flatnonzero(hit) // spp, owner), 1.0)
    return (counts / spp).reshape(cam.height, cam.width, len(scene.objects))


def _zeros(shape, dtype=np.float32):
    """np.zeros(shape, dtype); on Linux, a large array in 4 KiB pages, all mapped at once.

    numpy asks Linux for transparent huge pages for arrays of 4 MiB and more, and their first touch
    may wait for the kernel to compact memory: on this project's shared machines, faulting in T
    (256², N = 1000, 262 MB) cost anything from 0.03 to 0.86 s that way, and the strided column
    writes into it 0.6-0.9 s of thread time against 0.2 s into small pages. Anonymous 4 KiB pages
    populated by mmap take 0.06 s (0.17 s faulted in one by one as the writes reach them), and
    T @ x and row blocks of T run as fast on them.
    """
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    if not sys.platform.startswith("linux") or nbytes < 1 << 22:
        return np.zeros(shape, dtype)
    buf = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS | mmap.MAP_POPULATE)
    return np.frombuffer(buf, dtype).reshape(shape)  # anonymous pages read as zero; unmapped with the array


def _direction_blocks(n, threads, largest):
    """(start, stop) of consecutive blocks of directions, one pool task each: ``largest`` long at
    first, then shrinking (a quarter of what is left over the threads) so the threads finish together."""
    start = 0
    while start < n:
        size = int(np.clip((n - start) // (4 * threads), 1, largest))
        yield start, min(start + size, n)
        start += size


def _trace_sources(tracer, samples, omega, n_pixels, spp, progress, name):
    """T for the given directions: blocks of consecutive directions over a pool of `_THREADS` threads.

    Per direction (Eq. 2), one Embree occlusion query runs over all the samples, with those facing
    away from the light (n·ω < 0) masked out by tfar < tnear: Embree skips such a ray at no
    measurable cost, and with the samples left in place there is no gather before the query nor
    scatter after it. (Samples with n·ω = 0 exactly, such as camera misses with their zero normal,
    are traced but contribute 0.) Each thread keeps its buffers (n·ω, tfar, its block's rows of
    Tᵀ), so per direction nothing of the image's size is allocated but embreex's result, and a
    block's columns of T are written together (`_BLOCK_DIRECTIONS`). T itself is allocated by the
    first task, while the other thread starts tracing.
    """
    origin, normal, weight = samples["origin"], samples["normal"], samples["weight"]
    n_samples = len(origin)
    omega_f = np.ascontiguousarray(omega, dtype=_EMBREE_DTYPE)
    local = threading.local()
    box = np.full(spp, 1.0 / spp, dtype=np.float32)
    largest = max(1, min(_BLOCK_DIRECTIONS, _BLOCK_BYTES // (4 * n_pixels), len(omega)))
    exact_mask = tracer.mask_is_exact

    def buffers():
        bufs = getattr(local, "bufs", None)
        if bufs is None:
            bufs = local.bufs = {
                "cos": np.empty(n_samples, dtype=np.float32),
                "tfar": np.empty(n_samples, dtype=_EMBREE_DTYPE),
                "contrib": np.empty(n_samples, dtype=np.float32) if spp > 1 else None,
                "rows": np.empty((largest, n_pixels), dtype=np.float32),
            }
        return bufs

    def one(k, row, bufs):
        """Row k of Tᵀ into ``row`` (n_pixels,): box filter of ρ/π · max(0, n·ω_k) · V over the samples."""
        if omega[k, 2] <= 0:
            row[:] = 0
            return
        w = omega_f[k : k + 1]  # (1, 3): one direction for every ray
        cos = np.matmul(normal, w[0], out=bufs["cos"])
        tfar = bufs["tfar"]
        # tfar = copysign(_TFAR, n·ω) on the bits, 3× faster than np.copysign: n·ω < 0 gives
        # tfar < tnear = 0, a ray Embree skips; n·ω = +0 exactly is traced and contributes 0
        np.bitwise_and(cos.view(np.int32), _SIGN_BIT, out=tfar.view(np.int32))
        np.bitwise_or(tfar.view(np.int32), _TFAR_BITS, out=tfar.view(np.int32))
        free = tracer.occlusion_mask(origin, w, tfar)  # −1 free, 0 in shadow or skipped
        contrib = row if spp == 1 else bufs["contrib"]
        if exact_mask:
            np.multiply(cos, weight, out=contrib)  # ρ/π · n·ω, Eq. 2
            np.bitwise_and(contrib.view(np.int32), free, out=contrib.view(np.int32))  # · V, and +0 where skipped
        else:  # another embreex: the mask as a bool
            np.maximum(cos, 0, out=contrib)
            np.multiply(contrib, weight, out=contrib)  # ρ/π · max(0, n·ω)
            np.copyto(contrib, 0, where=free != -1)  # · V
        if spp > 1:
            np.matmul(contrib.reshape(n_pixels, spp), box, out=row)  # box filter, 1/spp each

    def block(span):
        start, stop = span
        bufs = buffers()
        rows = bufs["rows"][: stop - start]
        for j, k in enumerate(range(start, stop)):
            one(k, rows[j], bufs)
        out.result()[:, start:stop] = rows.T
        return stop - start

    from tqdm import tqdm

    with threadpool_limits(limits=1, user_api="blas"), ThreadPoolExecutor(_THREADS) as pool:
        out = pool.submit(_zeros, (n_pixels, len(omega)), np.float32)  # T, while the other thread traces
        jobs = pool.map(block, _direction_blocks(len(omega), _THREADS, largest))
        with tqdm(total=len(omega), desc=f"transport {name}", unit="dir", disable=not progress, leave=False) as bar:
            for done in jobs:
                bar.update(done)
    return out.result()


def _cache_key(scene, omega, spp):
    h = hashlib.sha256(_CACHE_VERSION.encode())
    h.update(scene.content_hash.encode())
    h.update(np.ascontiguousarray(omega, dtype=np.float64).tobytes())
    h.update(str(spp).encode())
    return h.hexdigest()[:32]


def _load_cached(path_npz, path_meta, scene):
    """A cached Transport, or None when absent. A corrupt or stale entry warns and returns None."""
    if not path_npz.is_file() or not path_meta.is_file():
        return None
    try:
        meta = json.loads(path_meta.read_text())
        if meta.get("version") != _CACHE_VERSION or meta.get("scene_hash") != scene.content_hash:
            raise ValueError("stale entry (version or scene changed)")
        if file_sha256(path_npz) != meta.get("sha256"):
            raise ValueError("checksum mismatch")
        with np.load(path_npz, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        samples = {k: arrays.pop(f"sample_{k}") for k in ("origin", "normal", "weight")}
        transport = Transport(scene, arrays["omega"], arrays["solid_angle"], arrays["T"], arrays["pixel_index"], arrays["chroma"], samples, int(meta["spp"]))
        transport.timings = {**meta.get("timings", {}), "cached": True}
        return transport
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
        warnings.warn(f"transport cache entry {path_npz.name} is unusable ({exc}); rebuilding it", RuntimeWarning, stacklevel=3)
        return None


def _gram_path(path_npz):
    return path_npz.with_name(path_npz.stem + ".gram.npy")


def _load_cached_gram(path_npz, path_meta, n):
    """The entry's cached TᵀT (n, n), or None when absent. A corrupt one warns and returns None.

    Its checksum is in the entry's JSON (``gram_sha256``), written after the matrix itself.
    """
    path = _gram_path(path_npz)
    try:
        expected = json.loads(path_meta.read_text()).get("gram_sha256")
        if expected is None or not path.is_file():
            return None
        if file_sha256(path) != expected:
            raise ValueError("checksum mismatch")
        G = np.load(path, allow_pickle=False)
        if G.shape != (n, n) or G.dtype != np.float64:
            raise ValueError(f"shape {G.shape} or dtype {G.dtype}, expected ({n}, {n}) float64")
        return _readonly(G)
    except (OSError, ValueError, json.JSONDecodeError) as exc:
        warnings.warn(f"transport cache entry {path.name} is unusable ({exc}); recomputing it", RuntimeWarning, stacklevel=4)
        return None


def _save_cached_gram(path_npz, path_meta, G):
    """Store TᵀT beside the entry, then its checksum in the entry's JSON (both atomically).

    Best effort: nothing is stored when the entry's JSON is gone or unreadable (the cache was
    cleared meanwhile) or the folder cannot be written (a shared, read-only cache).
    """
    path = _gram_path(path_npz)

    def write_npy(tmp):
        with open(tmp, "wb") as f:
            np.save(f, G)

    try:
        meta = json.loads(path_meta.read_text())
        atomic_write(path, write_npy)
        meta["gram_sha256"] = file_sha256(path)
        write_json(path_meta, meta)
    except (OSError, json.JSONDecodeError):
        return


def _save_cached(transport, path_npz, path_meta):
    _gram_path(path_npz).unlink(missing_ok=True)  # a rebuilt entry's old TᵀT is stale
    arrays = {
        "omega": transport.omega,
        "solid_angle": transport.solid_angle,
        "T": transport.T,
        "pixel_index": transport.pixel_index,
        "chroma": transport.chroma,
    }
    arrays.update({f"sample_{k}": v for k, v in transport._samples.items()})

    def write_npz(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)

    atomic_write(path_npz, write_npz)
    meta = {
        "version": _CACHE_VERSION,
        "scene": transport.scene.name,
        "scene_hash": transport.scene.content_hash,
        "n_directions": transport.n_directions,
        "spp": transport.spp,
        "shape": list(transport.image_shape),
        "sha256": file_sha256(path_npz),
        "timings": transport.timings,
    }
    write_json(path_meta, meta)


def build_transport(scene, n_directions=977, spp=4, *, omega=None, cache=True, progress=False):
    """Ray trace (or load from the cache) the light transport of a scene.

    Parameters
    ----------
    scene : Scene
    n_directions : int, default=977
        N, the number of directional sources on the upper hemisphere (Fibonacci spiral, Ω_k = 2π/N);
        the paper uses 977. Ignored when ``omega`` is given.
    spp : int, default=4
        Stratified sub-pixel samples per pixel, a square number (4 = 2 × 2).
    omega : (N, 3) array_like, optional
        Explicit unit directions; their solid angles are then taken equal, 2π/N.
    cache : bool or path-like, default=True
        False: always trace. True: use `default_cache_dir`. A path: use that folder. Entries are
        keyed by the scene's content hash, the directions and spp, written atomically and verified
        by checksum on load; a corrupt or stale entry is rebuilt with a warning.
    progress : bool, default=False
        Show a progress bar while tracing.

    Returns
    -------
    Transport
    """
    import time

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

    paths = None
    if cache:
        folder = default_cache_dir() if cache is True else Path(cache)
        key = _cache_key(scene, omega, spp)
        paths = (folder / f"{key}.npz", folder / f"{key}.json")
        cached = _load_cached(*paths, scene)
        if cached is not None:
            cached._cache_entry = paths
            return cached

    t0 = time.perf_counter()
    tracer, pixel_index, chroma, samples = _primary_samples(scene, spp)
    t1 = time.perf_counter()
    T = _trace_sources(tracer, samples, omega, len(pixel_index), spp, progress, scene.name)
    t2 = time.perf_counter()
    transport = Transport(scene, omega, solid_angle, T, pixel_index, chroma, samples, spp)
    transport.__dict__["_tracer"] = tracer
    transport.timings = {"primary_s": t1 - t0, "shadow_s": t2 - t1}
    if paths is not None:
        _save_cached(transport, *paths)
        transport._cache_entry = paths
    return transport
