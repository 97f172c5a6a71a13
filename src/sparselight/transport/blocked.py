"""Out-of-core light transport: T built in blocks of pixel rows by Dask tasks and stored as a chunked Zarr array.

T is d × N float32 (1 Mpx at N = 4000 is 16 GB), but a fit needs only TᵀT (N × N), Tᵀb and a few
products T W with narrow W. `build_blocked_transport` builds T in blocks of R consecutive geometry
pixels (rows of T), one task per block: each task traces the camera rays of the image rows that
hold its pixels and then their shadow rays (`primary_samples`, `trace_sources`, the same code and
the same float32 values as `build_transport`) with its worker's own Embree scene, writes its rows
of T and its samples into one chunk of a Zarr store, and returns its block's Gram matrix, which the
caller sums. `BlockedTransport` then reads the store one chunk at a time: its `gram`, `adjoint`,
`render_weights`, `harmonic_images`, `source_images` and its ``T`` (an `OutOfCoreMatrix`, for
``T @ W`` and ``T[rows]``) are block-wise, so every method fits on it unchanged.

Memory. R is chosen so that one block's working set stays within ``memory_limit`` bytes
(`block_rows`): 16 N bytes a row of T (reading: the chunk as zarr decodes it, its copy in the
result and its float64 conversion; building: T in float32 and float64), its samples and ray
buffers (about 300 bytes a sample), three N × N float64 matrices (the running sum, the block's
product, its copy in transit from a worker) and 1 MiB of bookkeeping. The bound holds per process
— each worker, and the caller — whatever the image size, for the arrays the computation allocates
(what tracemalloc counts; the process's resident memory can exceed it by what the C allocator
keeps of freed blocks: 2× the bound measured with glibc, `benchmarks/bench_batch.py`). On top of
it come the per-pixel vectors of one image (the image itself, Tᵀ's input, the harmonic images:
about 100 bytes a pixel, not proportional to N) and each method's own N × N matrices.

Adaptive sub-pixel sampling (`build_transport`'s ``adaptive_spp``) is in core only: its detector
compares each pixel with its neighbours and scales by T's maximum, both across blocks, and
`sparselight.batch` refuses it out of core.

Two phases build the store: tasks over bands of image rows count each row's geometry pixels
(camera rays only, 1/N of the work), then the block tasks, aligned to the chunks so that no two
tasks write one chunk.

Storage. ``KEY.zarr`` beside the transport's cache entry (same KEY, `CacheEntry.for_transport`):
arrays ``T`` (d, N) float32 in (R, N) chunks, ``pixel_index``, ``chroma`` and ``samples`` (d·spp, 7)
(origin, normal, ρ/π of each sub-pixel sample) in matching chunks, ``omega``,
``solid_angle`` and ``gram``; every chunk zstd-compressed with its content checksum, so a corrupt
chunk fails when read. The store is built under a temporary name and renamed when complete.
"""

import os
import shutil
import tempfile
import time
import warnings
import weakref
from functools import cached_property
from pathlib import Path

import numpy as np

from .._arrays import readonly
from ..errors import InputError
from ..sphere import fibonacci_hemisphere
from . import DEFAULT_DIRECTIONS, DEFAULT_SPP, Transport, _check_directions, _check_spp
from ._embree import EmbreeTracer, primary_samples, trace_sources
from .cache import CacheEntry, default_cache_dir

__all__ = [
    "BlockedTransport",
    "OutOfCoreMatrix",
    "build_blocked_transport",
    "block_rows",
    "default_memory_limit",
    "incore_bytes",
]

VERSION = "sparselight.transport.zarr/1"
_ROW_COPIES = 16  # bytes per row of T and direction: float32 chunk, its copy out of zarr, float64 conversion
# Bytes of one block per row of T beyond its 16 N bytes, per sub-pixel
# sample: the stored samples (28 B) and the camera rays' float64 temporaries while tracing them
# (uv, directions, hits, normals, points: about 25 float64), and per pixel the two tracing threads'
# buffers of up to 64 rows of Tᵀ (`trace_sources`, 2 × 64 × 4 B).
_SAMPLE_BYTES = 300
_PIXEL_BYTES = 512
_N2_MATRICES = 3  # the running sum, the block's product, its pickled copy in transit from a worker
# Per task, whatever the block: threadpoolctl's scan of the loaded libraries, the tracing thread pool,
# zarr's codec pipeline, Python objects (0.3 MB measured with tracemalloc at 64 rows, N = 100).
_TASK_BYTES = 1 << 20
# `adjoint` converts T to float64 this many rows at a time, as `Transport.adjoint` does, so that
# both sum the same products in the same order (R is a multiple of it).
_ADJOINT_ROWS = 64
_CODEC_LEVEL = 1  # zstd level: T's zeros (shadows, back faces) compress; level 1 decodes at GB/s


def default_memory_limit(processes=1):
    """A quarter of the machine's physical memory, shared by ``processes`` processes: bytes (int)."""
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # not POSIX: ask psutil (a dependency of distributed)
        import psutil

        total = psutil.virtual_memory().total
    return int(total // (4 * max(1, int(processes))))


def incore_bytes(scene, n_directions):
    """Bytes of an in-core T for ``scene`` at N directions if every pixel saw geometry: H·W·N·4."""
    return int(scene.camera.width) * int(scene.camera.height) * int(n_directions) * 4


def block_rows(n_directions, spp, memory_limit):
    """R, the rows of T per block that keep a block's working set within ``memory_limit`` bytes (module docstring).

    A multiple of 64 when at least 64 rows fit. Raises `InputError` when not even one row fits.
    """
    N = int(n_directions)
    fixed = _TASK_BYTES + _N2_MATRICES * 8 * N * N
    per_row = _ROW_COPIES * N + _SAMPLE_BYTES * int(spp) + _PIXEL_BYTES
    rows = (int(memory_limit) - fixed) // per_row
    if rows < 1:
        need = fixed + per_row
        raise InputError(
            f"memory limit {int(memory_limit)} bytes is too small for N = {N} directions: one row of T "
            f"and the N x N Gram matrices need {need} bytes ({need / 2**20:.1f} MiB)"
        )
    return int(rows - rows % _ADJOINT_ROWS if rows >= _ADJOINT_ROWS else rows)


# -- the build: tasks that run on Dask workers (or in this process) -----------------------------------------

_TRACERS = {}  # per process: the Embree scene of the last scene seen, by content hash


def _tracer_for(scene):
    """This process's Embree scene of ``scene``, built from its triangles once per process."""
    key = scene.content_hash
    if key not in _TRACERS:
        _TRACERS.clear()
        _TRACERS[key] = EmbreeTracer(scene.triangles)
    return _TRACERS[key]


def _band(scene, start, stop):
    """Flat indices of the pixels of image rows start … stop − 1, row-major."""
    width = scene.camera.width
    return np.arange(start * width, stop * width, dtype=np.int64)


def _row_counts(scene, spp, start, stop):
    """Geometry pixels in each image row start … stop − 1: (stop − start,) int64."""
    _, pixel_index, _, _ = primary_samples(scene, spp, pixels=_band(scene, start, stop), tracer=_tracer_for(scene))
    return np.bincount(pixel_index // scene.camera.width - start, minlength=stop - start).astype(np.int64)


def _block_samples(scene, spp, first_row, row_start, a, b, band_pixels):
    """Pixel index, chroma and samples of geometry pixels a … b − 1, whose first lies in image row ``first_row``.

    ``row_start`` (H + 1,) int64: the index of each row's first geometry pixel. The rows are traced
    in bands of about ``band_pixels`` pixels, so the camera rays' temporaries stay within the block's
    share of memory.
    """
    width, height = scene.camera.width, scene.camera.height
    step = max(1, band_pixels // width)
    last_row = int(np.searchsorted(row_start, b, side="left"))  # rows first_row … last_row − 1 hold a … b − 1
    parts = []
    tracer = _tracer_for(scene)
    for r0 in range(first_row, min(last_row, height), step):
        _, pix, chroma, samples = primary_samples(
            scene, spp, pixels=_band(scene, r0, min(r0 + step, last_row)), tracer=tracer
        )
        parts.append((pix, chroma, samples))
    offset = a - int(row_start[first_row])
    n = b - a
    pixel_index = np.concatenate([p[0] for p in parts])[offset : offset + n]
    chroma = np.concatenate([p[1] for p in parts])[offset : offset + n]
    samples = {k: np.concatenate([p[2][k] for p in parts])[offset * spp : (offset + n) * spp] for k in parts[0][2]}
    return pixel_index, chroma, samples


def _trace_block(scene, path, a, b, first_row, row_start, omega, spp, band_pixels):
    """Build rows a … b − 1 of T into the store at ``path``; return their Gram matrix (N, N) float64."""
    pixel_index, chroma, samples = _block_samples(scene, spp, first_row, row_start, a, b, band_pixels)
    T = trace_sources(_tracer_for(scene), samples, omega, b - a, spp, False, scene.name)
    arrays = _writable(path)
    arrays["T"][a:b] = T
    arrays["pixel_index"][a:b] = pixel_index
    arrays["chroma"][a:b] = chroma
    arrays["samples"][a * spp : b * spp] = _pack_samples(samples)
    T64 = T.astype(np.float64)
    del T
    return T64.T @ T64


def _pack_samples(samples):
    """The samples as one (n, 7) float32 array: origin (3), normal (3), weight (ρ/π)."""
    return np.column_stack([samples["origin"], samples["normal"], samples["weight"]]).astype(np.float32)


def _unpack_samples(packed):
    return {
        "origin": np.ascontiguousarray(packed[:, 0:3]),
        "normal": np.ascontiguousarray(packed[:, 3:6]),
        "weight": np.ascontiguousarray(packed[:, 6]),
    }


_WRITABLE = {}  # per process: the arrays of the store being built, opened once


def _writable(path):
    import zarr

    key = str(path)
    if key not in _WRITABLE:
        _WRITABLE.clear()
        group = zarr.open_group(key, mode="r+")
        _WRITABLE[key] = {name: group[name] for name in ("T", "pixel_index", "chroma", "samples")}
    return _WRITABLE[key]


def _run(client, fn, calls, progress, desc):
    """fn(*args) for each args in ``calls``, as Dask tasks on ``client`` or else here; yields results as they finish."""
    from tqdm import tqdm

    with tqdm(total=len(calls), desc=desc, unit="block", disable=not progress, leave=False) as bar:
        if client is None:
            for args in calls:
                yield fn(*args)
                bar.update(1)
            return
        from distributed import as_completed

        futures = [client.submit(fn, *args, pure=False) for args in calls]
        for future in as_completed(futures):
            yield future.result()
            future.release()
            bar.update(1)


def _directions(n_directions, omega):
    if omega is None:
        _check_directions(n_directions)
        return fibonacci_hemisphere(n_directions)
    omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
    _check_directions(len(omega))
    omega = omega / np.linalg.norm(omega, axis=1, keepdims=True)
    if np.any(omega[:, 2] <= 0):
        raise InputError("light directions must lie on the upper hemisphere (z > 0)")
    return omega, np.full(len(omega), 2 * np.pi / len(omega))


def _create_store(path, d, N, spp, rows):
    import zarr
    from zarr.codecs import ZstdCodec

    group = zarr.open_group(str(path), mode="w")
    codec = [ZstdCodec(level=_CODEC_LEVEL, checksum=True)]
    for name, shape, chunks, dtype in (
        ("T", (d, N), (rows, N), "float32"),
        ("pixel_index", (d,), (rows,), "int64"),
        ("chroma", (d, 3), (rows, 3), "float32"),
        ("samples", (d * spp, 7), (rows * spp, 7), "float32"),
    ):
        group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, compressors=codec)
    return group


def _store_path(scene, omega, spp, cache):
    """Where the store of this transport lives: beside its cache entry (KEY.zarr), or None without a cache."""
    if not cache:
        return None
    folder = default_cache_dir() if cache is True else Path(cache)
    entry = CacheEntry.for_transport(folder, scene, omega, spp)
    return entry.npz.with_suffix(".zarr")


def build_blocked_transport(
    scene,
    n_directions=DEFAULT_DIRECTIONS,
    spp=DEFAULT_SPP,
    *,
    omega=None,
    cache=True,
    memory_limit=None,
    client=None,
    progress=False,
):
    """Ray trace (or open from the cache) a scene's light transport out of core, in blocks of pixel rows.

    Parameters
    ----------
    scene : Scene
    n_directions, spp, omega
        As `build_transport`.
    cache : bool or path-like, default=True
        Where the Zarr store goes: True the default cache folder, a path that folder (both keep it,
        ``KEY.zarr`` beside the in-core entry's ``KEY.npz``, and reuse it on the next call); False
        a temporary folder removed with the last transport object of this process that uses it
        (workers on other machines cannot read it).
    memory_limit : int, optional
        Bytes one block's working set may use, per process (module docstring); default
        `default_memory_limit` for the caller and its client's workers. A stored transport whose
        blocks are larger than this bound allows is rebuilt.
    client : distributed.Client, optional
        Build on its workers, one task per block (each worker builds its own Embree scene once);
        without one the blocks are built here, one after another. The store must be on a file
        system the workers share.
    progress : bool, default=False

    Returns
    -------
    BlockedTransport
    """
    omega, solid_angle = _directions(n_directions, omega)
    _check_spp(spp)
    N = len(omega)
    if memory_limit is None:
        workers = len(client.scheduler_info()["workers"]) if client is not None else 0
        memory_limit = default_memory_limit(processes=workers + 1)
    rows = block_rows(N, spp, memory_limit)
    path = _store_path(scene, omega, spp, cache)
    owner = None
    if path is not None and path.is_dir():
        opened = _open_store(path, scene, rows)
        if opened is not None:
            return opened
    if path is None:
        owner = _TempFolder()
        path = owner.path / "transport.zarr"

    t0 = time.perf_counter()
    cam = scene.camera
    band = max(1, rows // cam.width)  # image rows per counting task: at most R pixels
    scene_arg = client.scatter(scene, broadcast=True) if client is not None else scene
    calls = [(scene_arg, spp, r, min(r + band, cam.height)) for r in range(0, cam.height, band)]
    counts = np.concatenate(_run_ordered(client, _row_counts, calls))
    row_start = np.concatenate([[0], np.cumsum(counts)])
    d = int(row_start[-1])
    if d == 0:
        raise InputError(f"scene {scene.name!r}: the camera sees no geometry (every camera ray misses)")
    t1 = time.perf_counter()

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
    group = _create_store(tmp, d, N, spp, rows)
    group.create_array("omega", data=np.asarray(omega, dtype=np.float64))
    group.create_array("solid_angle", data=np.asarray(solid_angle, dtype=np.float64))
    blocks = []
    for a in range(0, d, rows):
        b = min(a + rows, d)
        first_row = int(np.searchsorted(row_start, a, side="right") - 1)
        blocks.append((scene_arg, tmp, a, b, first_row, row_start, omega, spp, rows))
    try:
        G = np.zeros((N, N))
        for G_block in _run(client, _trace_block, blocks, progress, f"transport {scene.name} (out of core)"):
            G += G_block
            del G_block
        t2 = time.perf_counter()
        group.create_array("gram", data=G, chunks=(N, N), compressors=[_zstd()])
        group.attrs.update(
            {
                "version": VERSION,
                "scene": scene.name,
                "scene_hash": scene.content_hash,
                "n_directions": N,
                "spp": int(spp),
                "shape": [int(cam.height), int(cam.width)],
                "n_pixels": d,
                "block_rows": rows,
                "timings": {"primary_s": t1 - t0, "shadow_s": t2 - t1},
                "complete": True,
            }
        )
        shutil.rmtree(path, ignore_errors=True)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    transport = _open_store(path, scene, rows, check=False)
    transport._owner = owner
    transport.timings = {"primary_s": t1 - t0, "shadow_s": t2 - t1, "blocks": len(blocks), "block_rows": rows}
    return transport


class _TempFolder:
    """A temporary folder, removed when the last transport holding it is gone (or at exit)."""

    def __init__(self):
        self.path = Path(tempfile.mkdtemp(prefix="sparselight-T-"))
        weakref.finalize(self, shutil.rmtree, self.path, True)


def _run_ordered(client, fn, calls):
    """fn(*args) for each args, in order (tasks on ``client`` when given)."""
    if client is None:
        return [fn(*args) for args in calls]
    return client.gather(client.map(fn, *zip(*calls), pure=False))


def _zstd():
    from zarr.codecs import ZstdCodec

    return ZstdCodec(level=_CODEC_LEVEL, checksum=True)


def _open_store(path, scene, rows, check=True):
    """The `BlockedTransport` of a complete store for ``scene`` with blocks of at most ``rows``, else None (warns)."""
    import zarr

    try:
        group = zarr.open_group(str(path), mode="r")
        meta = dict(group.attrs)
        if check:
            current = meta.get("version") == VERSION and meta.get("scene_hash") == scene.content_hash
            if not current or not meta.get("complete"):
                raise ValueError("stale or incomplete store (version or scene changed, or the build was interrupted)")
            if int(meta["block_rows"]) > rows:
                raise ValueError(f"its blocks of {meta['block_rows']} rows exceed the memory limit's {rows}")
        transport = BlockedTransport(scene, path, spp=int(meta["spp"]), block_rows=int(meta["block_rows"]))
        transport.timings = {**meta.get("timings", {}), "cached": True}
        return transport
    except (OSError, ValueError, KeyError, TypeError) as exc:
        warnings.warn(
            f"out-of-core transport store {Path(path).name} is unusable ({exc}); rebuilding it",
            RuntimeWarning,
            stacklevel=3,
        )
        return None


# -- the transport that reads the store block by block --------------------------------------------------------


class OutOfCoreMatrix:
    """The (d, N) float32 T of a `BlockedTransport`, read one block of rows at a time.

    Supports what the methods do with a transport's T: ``T @ W`` for W (N,) or (N, K), ``T[rows]``
    (rows: a slice or an int array), ``T[rows, cols]``, ``shape``, ``dtype``, ``ndim``. Converting
    it to a whole array (``np.asarray``) raises `TypeError`: it is what does not fit in memory.
    """

    dtype = np.dtype(np.float32)
    ndim = 2

    def __init__(self, transport):
        self._transport = transport

    @property
    def shape(self):
        return (self._transport.n_pixels, self._transport.n_directions)

    def __repr__(self):
        return f"OutOfCoreMatrix(shape={self.shape}, dtype=float32)"

    def __array__(self, dtype=None, copy=None):
        raise TypeError(
            "the out-of-core transport's T does not fit in memory: use T @ W, T[rows] or the transport's "
            "block-wise gram/adjoint/render_weights"
        )

    def __matmul__(self, W):
        W = np.asarray(W)
        if W.ndim not in (1, 2) or W.shape[0] != self.shape[1]:
            raise ValueError(f"T @ W: W must have shape ({self.shape[1]},) or ({self.shape[1]}, K); got {W.shape}")
        out = np.empty((self.shape[0],) + W.shape[1:], dtype=np.result_type(self.dtype, W.dtype))
        for lo, hi, block in self._transport._blocks():
            out[lo:hi] = block @ W
        return out

    def __getitem__(self, key):
        rows, cols = key if isinstance(key, tuple) else (key, slice(None))
        rows = np.arange(self.shape[0])[rows] if isinstance(rows, slice) else np.asarray(rows)
        if rows.dtype == bool:
            rows = np.flatnonzero(rows)
        if rows.ndim != 1 or rows.dtype.kind not in "iu":
            raise TypeError(f"T[rows] takes a slice, an int array or a bool mask of rows; got {key!r}")
        rows = np.where(rows < 0, rows + self.shape[0], rows).astype(np.int64)
        if len(rows) and (rows.min() < 0 or rows.max() >= self.shape[0]):
            raise IndexError(f"row index out of range for T with {self.shape[0]} rows")
        n_cols = len(np.arange(self.shape[1])[cols])
        out = np.empty((len(rows), n_cols), dtype=np.float32)
        order = np.argsort(rows, kind="stable")
        sorted_rows = rows[order]
        for lo, hi, block in self._transport._blocks(rows=sorted_rows):
            i, j = np.searchsorted(sorted_rows, [lo, hi])
            out[order[i:j]] = block[sorted_rows[i:j] - lo][:, cols]
        return out


class BlockedTransport(Transport):
    """A `Transport` whose T lives in a Zarr store and is read one block of rows at a time.

    Build one with `build_blocked_transport`. It holds in memory only what scales with d alone
    (``pixel_index``, ``chroma``) and with N alone (``omega``, ``solid_angle``, TᵀT); ``T`` is an
    `OutOfCoreMatrix`. `subset` returns a view on the same store. Pickles as the store's path (for
    Dask workers that share its file system), with TᵀT once it is loaded, without the Embree scene.

    Attributes
    ----------
    path : Path
        The Zarr store.
    block_rows : int
        R, the rows of T per stored chunk.
    """

    def __init__(self, scene, path, *, spp, block_rows, rows=None, sqrt_weight=None):
        import zarr

        self.scene = scene
        self.path = Path(path)
        self.spp = int(spp)
        self.adaptive_spp = None  # adaptive sub-pixel sampling is in core only (`sparselight.batch` refuses it here)
        self.block_rows = int(block_rows)
        group = zarr.open_group(str(self.path), mode="r")
        self.omega = readonly(group["omega"][:])
        self.solid_angle = readonly(group["solid_angle"][:])
        self._stored_pixels = int(group["T"].shape[0])
        self._rows = None if rows is None else readonly(np.asarray(rows, dtype=np.int64))
        self._sqrt_weight = None if sqrt_weight is None else readonly(np.asarray(sqrt_weight, dtype=np.float32))
        pixel_index, chroma = group["pixel_index"][:], group["chroma"][:]
        self.pixel_index = readonly(pixel_index if rows is None else pixel_index[self._rows])
        self.chroma = readonly(chroma if rows is None else chroma[self._rows])
        self.refined = readonly(np.zeros(len(self.pixel_index), dtype=bool))
        self._samples = None
        self.timings = {}
        self._cache_entry = None
        self._harmonic = {}
        self._owner = None  # the temporary folder of an uncached store, removed with its last user

    def __repr__(self):
        return "Blocked" + super().__repr__() + f" at {self.path}"

    def __getstate__(self):
        state = super().__getstate__()
        state.pop("_group", None)
        state["_owner"] = None  # a worker's copy does not own the temporary folder
        return state

    @property
    def T(self):
        return OutOfCoreMatrix(self)

    @property
    def n_pixels(self):
        return len(self.pixel_index)

    @property
    def n_directions(self):
        return len(self.omega)

    @cached_property
    def _group(self):
        import zarr

        return zarr.open_group(str(self.path), mode="r")

    # -- reading blocks ----------------------------------------------------------------------------------
    def _stored_blocks(self, names=("T",), stored_rows=None):
        """(start, stop, arrays) per stored chunk (rows start … stop − 1) holding any of ``stored_rows`` (sorted)."""
        R, spp = self.block_rows, self.spp
        for a in range(0, self._stored_pixels, R):
            b = min(a + R, self._stored_pixels)
            if stored_rows is not None:
                i, j = np.searchsorted(stored_rows, [a, b])
                if i == j:
                    continue
            arrays = {}
            for name in names:
                per = spp if name == "samples" else 1
                try:
                    arrays[name] = self._group[name][a * per : b * per]
                except Exception as exc:  # a chunk that fails its checksum or cannot be read
                    raise RuntimeError(
                        f"out-of-core transport store {self.path}: cannot read {name} rows {a}-{b} "
                        f"({type(exc).__name__}: {exc}); delete the store to rebuild it"
                    ) from exc
            yield a, b, arrays

    def _blocks(self, names=("T",), rows=None):
        """(lo, hi, block) per stored chunk: this transport's rows lo … hi − 1 (those chunks holding ``rows``, sorted).

        Each block holds this transport's rows (its selection and weights applied): T as (hi − lo, N)
        float32 for ``names`` = ("T",), else a dict of the named arrays (samples: spp rows per pixel).
        """
        spp = self.spp
        selected = self._rows if self._rows is not None else None
        wanted = None
        if rows is not None:
            wanted = rows if selected is None else selected[rows]
        for a, b, arrays in self._stored_blocks(names, wanted if wanted is not None else selected):
            if selected is None:
                lo, hi, local = a, b, None
            else:
                lo, hi = np.searchsorted(selected, [a, b])
                local = selected[lo:hi] - a
            out = {}
            for name, v in arrays.items():
                if local is not None:
                    v = v[local] if name != "samples" else v[(local[:, None] * spp + np.arange(spp)).ravel()]
                if name == "samples":
                    v = _unpack_samples(v)
                if self._sqrt_weight is not None and name in ("T", "samples"):
                    w = self._sqrt_weight[lo:hi]
                    if name == "T":
                        v = v * w[:, None]
                    else:
                        v["weight"] = v["weight"] * np.repeat(w, spp)
                out[name] = v
            yield int(lo), int(hi), (out["T"] if names == ("T",) else out)

    # -- block-wise products ----------------------------------------------------------------------------
    def accumulate_gram(self):
        """TᵀT (N, N) float64 summed block by block from the store (what `gram` does for a `subset`)."""
        N = self.n_directions
        G, product, buf = np.zeros((N, N)), np.empty((N, N)), None
        for _, _, block in self._blocks():
            if buf is None:
                buf = np.empty((self.block_rows, N))  # the float64 copy of a block, one buffer for all of them
            block64 = buf[: len(block)]
            np.copyto(block64, block)
            del block
            G += np.matmul(block64.T, block64, out=product)
        return G

    @cached_property
    def gram(self):
        """TᵀT, (N, N) float64, read-only: stored by the build; a `subset`'s summed block by block."""
        G = self._group["gram"][:] if self._rows is None and self._sqrt_weight is None else self.accumulate_gram()
        return readonly(G)

    def adjoint(self, values):
        """Tᵀ v for pixel values v (d,) or (d, C), in float64, block by block: (N,) or (N, C).

        The same float64 products, summed in the same order, as `Transport.adjoint`.
        """
        v = np.asarray(values, dtype=np.float64)
        v2 = v.reshape(len(v), -1)
        if len(v2) != self.n_pixels:
            raise ValueError(f"adjoint: values must have {self.n_pixels} rows; got {v.shape}")
        out = np.zeros((self.n_directions, v2.shape[1]))
        buf = np.empty((_ADJOINT_ROWS, self.n_directions))
        for lo, hi, block in self._blocks():
            for start in range(0, hi - lo, _ADJOINT_ROWS):
                sub = buf[: min(_ADJOINT_ROWS, hi - lo - start)]
                np.copyto(sub, block[start : start + _ADJOINT_ROWS])
                out += sub.T @ v2[lo + start : lo + start + len(sub)]
        return out.reshape((self.n_directions,) + v.shape[1:])

    def render_weights(self, weights):
        """Σ_k x_k T[:, k] for ``weights`` (N,) or (N, C), block by block: (d,) or (d, C) float64 (as `Transport`'s)."""
        x = np.asarray(weights, dtype=np.float64)
        img = np.empty((self.n_pixels,) + x.shape[1:])
        x32 = x.astype(np.float32)
        for lo, hi, block in self._blocks():
            img[lo:hi] = block.astype(np.float64) @ x if x.ndim == 1 else block @ x32
        return img * self.chroma if img.ndim == 2 and img.shape[1] == 3 else img

    def _row_blocks(self):
        for _, _, block in self._blocks():
            yield block.astype(np.float64)

    def source_images(self, omega, *, progress=False):
        """Directional source images at arbitrary directions (K, 3), traced block by block: (d, K) float32."""
        omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
        out = np.empty((self.n_pixels, len(omega)), dtype=np.float32)
        for lo, hi, arrays in self._blocks(("samples",)):
            samples = arrays["samples"]
            out[lo:hi] = trace_sources(self._tracer, samples, omega, hi - lo, self.spp, False, self.scene.name)
        return out

    @cached_property
    def albedo(self):
        """(d, 3) float64 scene albedo per geometry pixel, read-only (as `Transport.albedo`), block by block."""
        out = np.empty((self.n_pixels, 3))
        for lo, hi, arrays in self._blocks(("samples",)):
            samples = arrays["samples"]
            weight = samples["weight"].astype(np.float64).reshape(-1, self.spp)
            hit = np.any(samples["normal"] != 0, axis=1).reshape(-1, self.spp)
            n_hit = hit.sum(axis=1)
            gray = np.divide(np.pi * weight.sum(axis=1), n_hit, out=np.zeros(len(n_hit)), where=n_hit > 0)
            out[lo:hi] = gray[:, None] * self.chroma[lo:hi].astype(np.float64)
        return readonly(out)

    def subset(self, rows, weights=None):
        """A view on some of the geometry pixels, optionally weighted (as `Transport.subset`), on the same store.

        ``rows`` must be increasing (a mask, or indices in order).
        """
        rows = np.asarray(rows)
        rows = np.flatnonzero(rows) if rows.dtype == bool else rows.astype(np.int64)
        if len(rows) == 0:
            raise InputError("no pixels left to fit (the mask excludes every geometry pixel)")
        if np.any(np.diff(rows) <= 0) or rows[0] < 0 or rows[-1] >= self.n_pixels:
            raise ValueError(f"an out-of-core subset takes increasing rows in [0, {self.n_pixels}); got {rows[:8]}...")
        sqrt_w = None if self._sqrt_weight is None else self._sqrt_weight[rows].astype(np.float64)
        if weights is not None:
            w = np.asarray(weights, dtype=np.float64)
            if w.shape != rows.shape or np.any(w < 0) or not np.all(np.isfinite(w)):
                raise ValueError(f"weights must be finite, non-negative and of shape {rows.shape}; got {w.shape}")
            sqrt_w = np.sqrt(w) if sqrt_w is None else sqrt_w * np.sqrt(w)
        stored = rows if self._rows is None else self._rows[rows]
        sub = BlockedTransport(
            self.scene, self.path, spp=self.spp, block_rows=self.block_rows, rows=stored, sqrt_weight=sqrt_w
        )
        sub._owner = self._owner
        if "_tracer" in self.__dict__:
            sub.__dict__["_tracer"] = self._tracer
        return sub
