"""The transport's disk cache: entries keyed by content, written atomically, verified on load.

An entry is ``KEY.npz`` (the transport's arrays), ``KEY.json`` (what it is, its checksum, its
build timings) and, once a fit has needed it, ``KEY.gram.npy`` (TᵀT, its checksum in the JSON).
KEY hashes the cache version, the scene's content hash, the light directions and spp, so a
changed scene or grid never reads a stale entry. A corrupt or stale entry warns and is rebuilt.
"""

import hashlib
import json
import os
import shutil
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..io import atomic_write, file_sha256, write_json

__all__ = ["CacheEntry", "default_cache_dir", "list_entries", "clear"]

VERSION = "sparselight.transport/1"
# The arrays of an entry, beside the per-sample ones (``sample_<name>``).
_ARRAYS = ("omega", "solid_angle", "T", "pixel_index", "chroma")
_SAMPLES = ("origin", "normal", "weight")


def default_cache_dir():
    """Where transports are cached: ``$SPARSELIGHT_CACHE_DIR``, else ``$XDG_CACHE_HOME/sparselight``, else ``~/.cache/sparselight``."""
    env = os.environ.get("SPARSELIGHT_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "sparselight"


def _key(scene, omega, spp):
    h = hashlib.sha256(VERSION.encode())
    h.update(scene.content_hash.encode())
    h.update(np.ascontiguousarray(omega, dtype=np.float64).tobytes())
    h.update(str(spp).encode())
    return h.hexdigest()[:32]


@dataclass(frozen=True)
class CacheEntry:
    """One cache entry's files: ``npz`` (arrays), ``meta`` (JSON) and ``gram`` (TᵀT, optional)."""

    npz: Path
    meta: Path

    @classmethod
    def for_transport(cls, folder, scene, omega, spp):
        key = _key(scene, omega, spp)
        folder = Path(folder)
        return cls(folder / f"{key}.npz", folder / f"{key}.json")

    @property
    def gram(self):
        return self.npz.with_name(self.npz.stem + ".gram.npy")

    def load(self, scene):
        """(arrays, samples, meta) of a verified entry for ``scene``, or None when absent.

        A corrupt or stale entry warns and returns None (the caller rebuilds it).
        """
        if not self.npz.is_file() or not self.meta.is_file():
            return None
        try:
            meta = json.loads(self.meta.read_text())
            if meta.get("version") != VERSION or meta.get("scene_hash") != scene.content_hash:
                raise ValueError("stale entry (version or scene changed)")
            if file_sha256(self.npz) != meta.get("sha256"):
                raise ValueError("checksum mismatch")
            with np.load(self.npz, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            samples = {k: arrays.pop(f"sample_{k}") for k in _SAMPLES}
            return {k: arrays[k] for k in _ARRAYS}, samples, meta
        except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
            warnings.warn(f"transport cache entry {self.npz.name} is unusable ({exc}); rebuilding it", RuntimeWarning, stacklevel=3)
            return None

    def save(self, arrays, samples, meta):
        """Write the entry: the arrays (``_ARRAYS``, samples) atomically, then the JSON with their checksum."""
        self.gram.unlink(missing_ok=True)  # a rebuilt entry's old TᵀT is stale
        payload = {k: arrays[k] for k in _ARRAYS}
        payload.update({f"sample_{k}": v for k, v in samples.items()})

        def write_npz(tmp):
            with open(tmp, "wb") as f:
                np.savez(f, **payload)

        atomic_write(self.npz, write_npz)
        write_json(self.meta, {"version": VERSION, **meta, "sha256": file_sha256(self.npz)})

    def load_gram(self, n):
        """The entry's cached TᵀT (n, n) float64, or None when absent. A corrupt one warns and returns None.

        Its checksum is in the entry's JSON (``gram_sha256``), written after the matrix itself.
        """
        try:
            expected = json.loads(self.meta.read_text()).get("gram_sha256")
            if expected is None or not self.gram.is_file():
                return None
            if file_sha256(self.gram) != expected:
                raise ValueError("checksum mismatch")
            G = np.load(self.gram, allow_pickle=False)
            if G.shape != (n, n) or G.dtype != np.float64:
                raise ValueError(f"shape {G.shape} or dtype {G.dtype}, expected ({n}, {n}) float64")
            return G
        except (OSError, ValueError, json.JSONDecodeError) as exc:
            warnings.warn(f"transport cache entry {self.gram.name} is unusable ({exc}); recomputing it", RuntimeWarning, stacklevel=4)
            return None

    def save_gram(self, G):
        """Store TᵀT beside the entry, then its checksum in the entry's JSON (both atomically).

        Best effort: nothing is stored when the entry's JSON is gone or unreadable (the cache was
        cleared meanwhile) or the folder cannot be written (a shared, read-only cache).
        """

        def write_npy(tmp):
            with open(tmp, "wb") as f:
                np.save(f, G)

        try:
            meta = json.loads(self.meta.read_text())
            atomic_write(self.gram, write_npy)
            meta["gram_sha256"] = file_sha256(self.gram)
            write_json(self.meta, meta)
        except (OSError, json.JSONDecodeError):
            return


def list_entries(folder):
    """What the cache folder holds: (entries, bytes), entries a list of (key, description or None).

    The description is ``"SCENE WxH N=... spp=..."``; None for an entry whose JSON is unreadable.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return [], 0
    entries = []
    for path in sorted(folder.glob("*.json")):
        try:
            meta = json.loads(path.read_text())
            desc = f"{meta['scene']} {meta['shape'][1]}x{meta['shape'][0]} N={meta['n_directions']} spp={meta['spp']}"
        except (OSError, ValueError, KeyError, IndexError, TypeError):
            desc = None
        entries.append((path.stem, desc))
    return entries, sum(f.stat().st_size for f in folder.iterdir() if f.is_file())


def clear(folder):
    """Remove the cache folder and everything in it; returns what `list_entries` said it held."""
    entries, size = list_entries(folder)
    if Path(folder).is_dir():
        shutil.rmtree(folder)
    return entries, size
