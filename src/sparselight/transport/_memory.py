"""How much memory a transport needs, and how much it may take: refused before it is allocated.

A transport of d geometry pixels, N directions and S samples per pixel holds T, (d, N) float32, and
the S·d samples it was traced from; building it first traces the W·H·S camera rays. The build is
refused with an `InputError` when what it needs exceeds `memory_limit`: half the memory available
when the build starts (the other half is left to what uses the transport: TᵀT, float64 row
blocks, the fit), or ``$SPARSELIGHT_MAX_MEMORY``.
"""

import os
import re
from pathlib import Path

from ..errors import InputError

__all__ = [
    "MEMORY_ENV",
    "LIMIT_FRACTION",
    "available_memory",
    "memory_limit",
    "primary_bytes",
    "transport_bytes",
    "check_memory",
]

MEMORY_ENV = "SPARSELIGHT_MAX_MEMORY"
LIMIT_FRACTION = 0.5  # of the available memory
# Peak bytes per camera sample while the camera rays are traced (`primary_samples`: sub-pixel
# positions, float64 ray directions, their float32 copies, hits, normals, albedo). Measured with
# tracemalloc: 198-275 B (teacup 256² at spp 1 and 4, table-chairs 192² at spp 9); 300 B with margin.
_PRIMARY_BYTES_PER_SAMPLE = 300
# What a transport keeps per sample (origin and normal float32 × 3, weight float32) and per pixel
# (pixel index int64, chroma float32 × 3 and its float64 intermediate).
_KEPT_BYTES_PER_SAMPLE = 28
_KEPT_BYTES_PER_PIXEL = 8 + 12 + 24
_SUFFIX = {"": 1, "K": 10**3, "M": 10**6, "G": 10**9, "T": 10**12}


def _meminfo_available():
    """MemAvailable of /proc/meminfo in bytes, or None."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _cgroup_available():
    """What this process's cgroup (v2) still allows, in bytes, or None without a limit."""
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
        if limit == "max":
            return None
        return max(0, int(limit) - int(Path("/sys/fs/cgroup/memory.current").read_text()))
    except (OSError, ValueError):
        return None


def available_memory():
    """Bytes of memory available to this process now, or None where it cannot be told.

    The smallest of Linux's MemAvailable (/proc/meminfo), the cgroup's remaining allowance and,
    elsewhere, the free physical pages (``os.sysconf('SC_AVPHYS_PAGES')``).
    """
    known = [v for v in (_meminfo_available(), _cgroup_available()) if v is not None]
    if not known:
        try:
            known = [os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")]
        except (AttributeError, ValueError, OSError):
            return None
    return min(known)


def memory_limit():
    """(bytes, how): what one transport may take, and where that bound comes from (for messages).

    ``$SPARSELIGHT_MAX_MEMORY`` (bytes, or with a suffix K, M, G or T: powers of 1000, e.g. ``8G``)
    when set, else `LIMIT_FRACTION` of `available_memory`; (None, ...) when neither is known.
    """
    env = os.environ.get(MEMORY_ENV, "").strip()
    if env:
        m = re.fullmatch(r"(\d+(?:\.\d*)?)\s*([KMGT]?)B?", env, flags=re.IGNORECASE)
        if not m:
            raise InputError(
                f"${MEMORY_ENV}={env!r}: expected a number of bytes, optionally with K, M, G or T (e.g. 8G)"
            )
        return float(m.group(1)) * _SUFFIX[m.group(2).upper()], f"set by ${MEMORY_ENV}"
    avail = available_memory()
    if avail is None:
        return None, "unknown"
    return LIMIT_FRACTION * avail, f"{LIMIT_FRACTION:.0%} of the {_gb(avail)} available; ${MEMORY_ENV} overrides it"


def primary_bytes(width, height, spp):
    """Peak bytes while the W·H·S camera rays are traced."""
    return _PRIMARY_BYTES_PER_SAMPLE * width * height * spp


def transport_bytes(n_pixels, n_directions, spp, threads=2, block_directions=64, block_bytes=64 << 20):
    """Bytes of a transport of ``n_pixels`` geometry pixels while its shadow rays are traced.

    T (4·d·N), the samples and per-pixel arrays it keeps, and each tracing thread's buffers (a
    block of rows of Tᵀ, at most ``block_bytes``, and 4 float32/int32 values per sample).
    """
    d, n = int(n_pixels), int(n_directions)
    rows = min(block_directions, n, max(1, block_bytes // max(1, 4 * d))) * 4 * d
    return 4 * d * n + d * (_KEPT_BYTES_PER_PIXEL + spp * _KEPT_BYTES_PER_SAMPLE) + threads * (rows + 16 * d * spp)


def _gb(n):
    return f"{n / 1e9:.3g} GB"


def check_memory(need, detail, what):
    """Raise `InputError` when ``need`` bytes exceed `memory_limit`.

    ``detail`` says where the bytes go, ``what`` names the transport ("the transport of scene 'x'
    at WxH, N=..., spp=..."); the message says what to lower.
    """
    limit, how = memory_limit()
    if limit is None or need <= limit:
        return
    raise InputError(
        f"{what} needs about {_gb(need)} of memory ({detail}), more than the {_gb(limit)} allowed "
        f"({how}); lower the image size (--size), the directions N (--directions) or spp (--spp)"
    )
