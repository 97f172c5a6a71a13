"""The one place that talks to Embree (embreex): camera rays, shadow rays, their float32 casts and offsets.

`_EmbreeTracer` wraps an embreex scene; `primary_samples` traces the camera's sub-pixel rays once;
`trace_sources` traces one occlusion ray per (sample, direction) with n·ω > 0 and box-filters the
samples into pixels (paper Eq. 2), in blocks of directions over a pool of `THREADS` threads.
"""

import mmap
import sys
import threading
from concurrent.futures import ThreadPoolExecutor
from functools import cached_property

import numpy as np

from .._threads import one_blas_thread
from ..errors import InputError

__all__ = ["EmbreeTracer", "THREADS", "primary_samples", "sample_rows", "trace_sources"]

# Embree works in float32. A shadow ray starting exactly on its surface can hit that surface again
# (shadow acne), so origins step off along the normal by a distance proportional to the scene's size:
# 1e-5 × diagonal is ~100 float32 ULPs at the scene's extent, and far below any feature we model.
_EMBREE_DTYPE = np.float32
_RAY_OFFSET = 1e-5
THREADS = 2  # this project's machines have two cores; run() releases the GIL

# A pool task traces a block of consecutive directions and writes their columns of the row-major
# (d, N) T at once: 64 columns are 256 contiguous bytes per pixel, where one column at a time costs a
# cache miss per pixel (measured: 1.9 ms of 7.8 per direction at 65536 pixels and 1 sample each).
# The block's rows of Tᵀ are buffered per thread, at most _BLOCK_BYTES of them.
_BLOCK_DIRECTIONS = 64
_BLOCK_BYTES = 64 << 20
_TFAR = np.float32(1e37)  # shadow rays run to infinity (embreex's own default tfar)
_TFAR_BITS = _TFAR.view(np.int32)
_SIGN_BIT = np.int32(-(1 << 31))  # of a float32, as int32


class EmbreeTracer:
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


# One BLAS thread: OpenBLAS threads on the (n, 3) @ (3, 3) products of the camera rays made this
# step 3× slower on two busy cores (0.25 s against 0.09 s at 256², 4 samples per pixel).
@one_blas_thread()
def primary_samples(scene, spp, *, shading=False, pixels=None, tracer=None):
    """Trace the camera rays of every sub-pixel sample; keep those of pixels that see geometry.

    Returns the tracer, the kept pixels' flat indices (d,), their chroma (d, 3) and the samples
    (spp per kept pixel, pixel-major): ``origin`` (n, 3) float32, offset off the surface;
    ``normal`` (n, 3) float32, turned toward the camera, 0 on a miss; ``weight`` (n,) float32, the
    gray ρ/π; and with ``shading``, ``albedo`` (n, 3) float32, the RGB albedo of the face hit (0 on a
    miss), and ``face`` (n,) int64, its index in ``scene.triangles`` (−1 on a miss).
    ``pixels`` (flat indices) restricts the tracing to those pixels (then none may see geometry);
    ``tracer`` reuses an `EmbreeTracer` of the scene.
    """
    cam = scene.camera
    tracer = tracer if tracer is not None else EmbreeTracer(scene.triangles)
    candidates = np.arange(cam.width * cam.height) if pixels is None else np.asarray(pixels, dtype=np.int64)
    eye, dirs = cam.rays(cam.pixel_samples(spp, None if pixels is None else candidates))
    prim, dist = tracer.intersect(np.broadcast_to(eye, dirs.shape), dirs)
    hit = prim >= 0
    kept = hit.reshape(len(candidates), spp).any(axis=1)
    pixel_index = candidates[kept]
    if len(pixel_index) == 0 and pixels is None:
        raise InputError(f"scene {scene.name!r}: the camera sees no geometry (every camera ray misses)")
    sel = np.repeat(kept, spp)  # samples of kept pixels, spp per pixel, in pixel order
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
    chroma = np.divide(
        per_pixel_rgb, per_pixel_gray[:, None], out=np.ones_like(per_pixel_rgb), where=per_pixel_gray[:, None] > 0
    )
    samples = {
        "origin": origin.astype(_EMBREE_DTYPE),
        "normal": normal.astype(np.float32),
        "weight": (albedo / np.pi).astype(np.float32),  # ρ/π of the Lambertian BRDF
    }
    if shading:
        samples["albedo"] = albedo_rgb.astype(np.float32)
        samples["face"] = np.where(hit, prim, -1)
    return tracer, pixel_index, chroma, samples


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


def sample_rows(counts, rows):
    """Indices of the samples of pixels ``rows`` (d',) int among samples stored pixel-major: (Σ counts[rows],) int.

    ``counts`` is the number of samples of every pixel, (d,) int, or one int S for S per pixel (as
    `primary_samples` returns them); each pixel's samples keep their order.
    """
    rows = np.asarray(rows, dtype=np.int64)
    if np.ndim(counts) == 0:
        return (rows[:, None] * int(counts) + np.arange(int(counts))).ravel()
    counts = np.asarray(counts, dtype=np.int64)
    first = np.cumsum(counts) - counts
    n = counts[rows]
    return np.repeat(first[rows] - (np.cumsum(n) - n), n) + np.arange(int(n.sum()))


def _direction_blocks(n, threads, largest):
    """(start, stop) of consecutive blocks of directions, one pool task each: ``largest`` long at
    first, then shrinking (a quarter of what is left over the threads) so the threads finish together."""
    start = 0
    while start < n:
        size = int(np.clip((n - start) // (4 * threads), 1, largest))
        yield start, min(start + size, n)
        start += size


def trace_sources(tracer, samples, omega, n_pixels, spp, progress, name, *, disagreement=False, active=None):
    """T for the given directions: blocks of consecutive directions over a pool of `THREADS` threads.

    Per direction (Eq. 2), one Embree occlusion query runs over all the samples, with those facing
    away from the light (n·ω < 0) masked out by tfar < tnear: Embree skips such a ray at no
    measurable cost, and with the samples left in place there is no gather before the query nor
    scatter after it. (Samples with n·ω = 0 exactly, such as camera misses with their zero normal,
    are traced but contribute 0.) Each thread keeps its buffers (n·ω, tfar, its block's rows of
    Tᵀ), so per direction nothing of the image's size is allocated but embreex's result, and a
    block's columns of T are written together (`_BLOCK_DIRECTIONS`). T itself is allocated by the
    first task, while the other thread starts tracing.

    With ``disagreement``, returns (T, spread, disagree) for `_edges.shadow_edges` and the
    refinement: spread (n_pixels,) float64 is the standard deviation of the term
    ρ/π · max(0, n·ω_k) · V over each pixel's samples, averaged over the directions (each thread sums
    its directions in float64, so the order of the sum changes its last bits only); disagree
    (N, ⌈n_pixels/8⌉) uint8 holds, packed (`np.packbits`) per direction, whether some of the
    pixel's samples receive light from ω_k and some do not. ``active``, such packed bits, traces
    each direction for its pixels only: the others' samples get tfar < 0, and their values are 0.
    """
    origin, normal, weight = samples["origin"], samples["normal"], samples["weight"]
    n_samples = len(origin)
    omega_f = np.ascontiguousarray(omega, dtype=_EMBREE_DTYPE)
    local = threading.local()
    box = np.full(spp, 1.0 / spp, dtype=np.float32)
    ones = np.ones(spp, dtype=np.float32)
    largest = max(1, min(_BLOCK_DIRECTIONS, _BLOCK_BYTES // (4 * n_pixels), len(omega)))
    exact_mask = tracer.mask_is_exact
    lock, spreads = threading.Lock(), []  # each thread's sum of σ over its directions
    disagree = np.zeros((len(omega), -(-n_pixels // 8)), dtype=np.uint8) if disagreement else None

    def buffers():
        bufs = getattr(local, "bufs", None)
        if bufs is None:
            bufs = local.bufs = {
                "cos": np.empty(n_samples, dtype=np.float32),
                "tfar": np.empty(n_samples, dtype=_EMBREE_DTYPE),
                "contrib": np.empty(n_samples, dtype=np.float32) if spp > 1 else None,
                "rows": np.empty((largest, n_pixels), dtype=np.float32),
            }
            if disagreement:
                bufs["square"] = np.empty(n_samples, dtype=np.float32)
                bufs["lit"] = np.empty(n_samples, dtype=np.float32)
                bufs["per_pixel"] = np.empty(n_pixels, dtype=np.float32)
                bufs["row_square"] = np.empty(n_pixels, dtype=np.float32)
                bufs["spread"] = np.zeros(n_pixels)
                with lock:
                    spreads.append(bufs["spread"])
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
        if active is not None:  # the samples of the pixels not traced for ω_k: tfar < 0, skipped
            skip = np.unpackbits(active[k], count=n_pixels) == 0
            np.bitwise_or(
                tfar.view(np.int32),
                np.repeat(np.where(skip, _SIGN_BIT, 0).astype(np.int32), spp),
                out=tfar.view(np.int32),
            )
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
        if disagreement and spp > 1:
            # σ_p² = mean_s c_s² − T_p²: 0 exactly where the samples agree (spp a power of 2: sums of equal
            # float32 halves are exact), and at float32 rounding elsewhere, 3e-4 T_p, far below a grey level
            square, lit, per_pixel = bufs["square"], bufs["lit"], bufs["per_pixel"]
            np.multiply(contrib, contrib, out=square)
            np.matmul(square.reshape(n_pixels, spp), box, out=per_pixel)
            np.subtract(per_pixel, np.square(row, out=bufs["row_square"]), out=per_pixel)
            np.maximum(per_pixel, 0, out=per_pixel)
            bufs["spread"] += np.sqrt(per_pixel, out=per_pixel)
            np.greater(contrib, 0, out=lit)  # (matmul counts faster than any/all along an axis of spp)
            np.matmul(lit.reshape(n_pixels, spp), ones, out=per_pixel)  # samples lit
            disagree[k] = np.packbits((per_pixel > 0) & (per_pixel < spp))

    def block(span):
        start, stop = span
        bufs = buffers()
        rows = bufs["rows"][: stop - start]
        for j, k in enumerate(range(start, stop)):
            one(k, rows[j], bufs)
        out.result()[:, start:stop] = rows.T
        return stop - start

    from tqdm import tqdm

    with one_blas_thread(), ThreadPoolExecutor(THREADS) as pool:
        out = pool.submit(_zeros, (n_pixels, len(omega)), np.float32)  # T, while the other thread traces
        jobs = pool.map(block, _direction_blocks(len(omega), THREADS, largest))
        with tqdm(total=len(omega), desc=f"transport {name}", unit="dir", disable=not progress, leave=False) as bar:
            for done in jobs:
                bar.update(done)
    if disagreement:
        return out.result(), sum(spreads, np.zeros(n_pixels)) / max(1, len(omega)), disagree
    return out.result()
