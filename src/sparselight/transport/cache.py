"""The transport's disk cache: entries keyed by content, written atomically, verified on load.

An entry is ``KEY.npz`` (the transport's arrays), ``KEY.json`` (what it is, its checksum, its
build timings) and, once a fit has needed it, ``KEY.gram.npy`` (TᵀT, its checksum in the JSON).
KEY hashes the cache version, the scene's content hash, the light directions and spp (and, for an
adaptive build, its samples and detector: `_edges.detector_key`; for a transport with
interreflections, K and its sampling settings: `BounceSettings.key`), so a changed scene or grid
never reads a stale entry. An adaptive entry also holds which pixels were refined (``refined``), a
K-bounce one its bounce operator (arrays named ``bounce_*``). A corrupt, stale or incomplete entry
warns and is rebuilt.

Several processes may build and read one entry at once, and a writer may be killed at any point:

- each file is written under a unique temporary name and renamed into place (`atomic_write`), so a
  file is whole or absent; a checksum is taken of the bytes written, before the rename;
- a writer holds an exclusive `fcntl.flock` on ``KEY.lock`` while it replaces the entry's files, a
  reader a shared one while it reads them, so a reader never pairs one writer's ``.npz`` with
  another's ``.json`` (the lock goes with its process, killed or not);
- a writer first removes the old JSON, writes the arrays, then the JSON: an ``.npz`` without its JSON
  is a build that was killed, and is rebuilt with a warning; the temporary files of killed writers
  (``.KEY.*.part``) are removed by the next writer of that entry.

Where `fcntl` is missing (not POSIX) there is no lock and only the checksum guards a reader.
"""

import hashlib
import json
import os
import shutil
import warnings
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..io import atomic_write, write_json

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None

__all__ = ["CacheEntry", "default_cache_dir", "list_entries", "clear", "warn_unwritable"]

VERSION = "sparselight.transport/1"
# The arrays of an entry, beside the per-sample ones (``sample_<name>``); an adaptive build's also ``refined``.
_ARRAYS = ("omega", "solid_angle", "T", "pixel_index", "chroma")
_OPTIONAL = ("refined",)
_SAMPLES = ("origin", "normal", "weight")
_warned_unwritable = set()  # cache folders this process has warned about (`warn_unwritable`)


def default_cache_dir():
    """Where transports are cached.

    ``$SPARSELIGHT_CACHE_DIR``, else ``$XDG_CACHE_HOME/sparselight``, else ``~/.cache/sparselight``.
    """
    env = os.environ.get("SPARSELIGHT_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME")
    return (Path(base) if base else Path.home() / ".cache") / "sparselight"


def warn_unwritable(folder, exc):
    """Warn, once per process and folder, that the cache folder cannot be written and the run goes on without it."""
    folder = str(folder)
    if folder not in _warned_unwritable:
        _warned_unwritable.add(folder)
        why = getattr(exc, "strerror", None) or exc
        warnings.warn(
            f"the transport cache folder {folder} cannot be written ({why}); continuing without caching",
            RuntimeWarning,
            stacklevel=3,
        )


def _key(scene, omega, spp, extra=None):
    h = hashlib.sha256(VERSION.encode())
    h.update(scene.content_hash.encode())
    h.update(np.ascontiguousarray(omega, dtype=np.float64).tobytes())
    h.update(str(spp).encode())
    if extra is not None:  # adaptive sampling, K > 1 bounces; a transport without either keeps its key
        h.update(extra.encode())
    return h.hexdigest()[:32]


def _sha256(f):
    """SHA-256 (hex) of an open binary file from its current position to its end, read in 4 MiB chunks."""
    h = hashlib.sha256()
    for chunk in iter(lambda: f.read(1 << 22), b""):
        h.update(chunk)
    return h.hexdigest()


def _write_hashed(path, write):
    """`atomic_write` ``path`` with ``write(file object)``; returns the SHA-256 of the bytes written.

    The checksum is of the temporary file, taken before it is renamed into place, so it is the
    checksum of what this process wrote even if another one replaces the file right after.
    """
    digest = []

    def fill(tmp):
        with open(tmp, "w+b") as f:
            write(f)
            f.flush()
            f.seek(0)
            digest.append(_sha256(f))

    atomic_write(path, fill)
    return digest[0]


@dataclass(frozen=True)
class CacheEntry:
    """One cache entry's files: ``npz`` (arrays), ``meta`` (JSON), ``gram`` (TᵀT, optional), ``lock``.

    ``sha256`` is the checksum of the ``.npz`` a transport was loaded from or saved as (`load`,
    `save`); `load_gram` and `save_gram` touch TᵀT only while the entry still holds those arrays.
    """

    npz: Path
    meta: Path
    sha256: str = None

    @classmethod
    def for_transport(cls, folder, scene, omega, spp, extra=None):
        """The entry of a transport; ``extra`` (a string) keys what else it depends on (adaptive sampling, bounces)."""
        key = _key(scene, omega, spp, extra)
        folder = Path(folder)
        return cls(folder / f"{key}.npz", folder / f"{key}.json")

    @property
    def key(self):
        return self.npz.stem

    @property
    def gram(self):
        return self.npz.with_name(self.key + ".gram.npy")

    @property
    def lock(self):
        return self.npz.with_name(self.key + ".lock")

    @contextmanager
    def _locked(self, exclusive):
        """Hold ``flock`` on the entry's lock file: exclusive to write, shared to read.

        A writer that cannot create the lock file raises `OSError` (the folder cannot be written);
        a reader then reads unlocked (a read-only cache that nobody writes to).
        """
        fd = None
        if fcntl is not None:
            try:
                if exclusive:
                    self.lock.parent.mkdir(parents=True, exist_ok=True)
                fd = os.open(self.lock, os.O_RDWR | os.O_CREAT, 0o666)
            except OSError:
                if exclusive:
                    raise
                try:
                    fd = os.open(self.lock, os.O_RDONLY)
                except OSError:
                    fd = None
        try:
            if fd is not None:
                fcntl.flock(fd, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
            yield
        finally:
            if fd is not None:
                os.close(fd)  # releases the lock

    def _remove_orphans(self):
        """Remove the temporary files of killed writers; call with the exclusive lock held."""
        if fcntl is not None:  # no other writer of this entry is running: its temporary files are orphans
            for orphan in self.npz.parent.glob(f".{self.key}.*.part"):
                orphan.unlink(missing_ok=True)

    @staticmethod
    def _unusable(name, exc, action, stacklevel):
        """Warn that a file of the entry is unusable; ``stacklevel`` counts from the caller of this."""
        warnings.warn(
            f"transport cache entry {name} is unusable ({exc}); {action}", RuntimeWarning, stacklevel=stacklevel + 1
        )

    def load(self, scene):
        """(arrays, samples, meta) of a verified entry for ``scene``, or None when absent.

        ``arrays`` holds `_ARRAYS` and any ``bounce_*`` and `_OPTIONAL` arrays the entry was saved with.
        ``meta["sha256"]`` is the checksum of the arrays read. A corrupt, stale or incomplete
        entry (one of its two files missing: a build was killed) warns and returns None (the
        caller rebuilds it).
        """
        with self._locked(exclusive=False):
            has_npz, has_meta = self.npz.is_file(), self.meta.is_file()
            if not has_npz and not has_meta:
                return None
            try:
                if not has_meta or not has_npz:
                    missing = self.meta.name if not has_meta else self.npz.name
                    raise ValueError(f"incomplete: {missing} is missing, a build was interrupted")
                meta = json.loads(self.meta.read_text())
                if meta.get("version") != VERSION or meta.get("scene_hash") != scene.content_hash:
                    raise ValueError("stale entry (version or scene changed)")
                with open(self.npz, "rb") as f:  # one open file: hashed and loaded, whatever replaces the path
                    if _sha256(f) != meta.get("sha256"):
                        raise ValueError("checksum mismatch")
                    f.seek(0)
                    with np.load(f, allow_pickle=False) as z:
                        arrays = {k: z[k] for k in z.files}
                samples = {k: arrays.pop(f"sample_{k}") for k in _SAMPLES}
                extra = {k: v for k, v in arrays.items() if k.startswith("bounce_") or k in _OPTIONAL}
                return {**{k: arrays[k] for k in _ARRAYS}, **extra}, samples, meta
            except (OSError, ValueError, KeyError, json.JSONDecodeError) as exc:
                self._unusable(self.npz.name, exc, "rebuilding it", 3)  # build_transport's caller
                return None

    def save(self, arrays, samples, meta):
        """Write the entry; returns it bound to the arrays written (``sha256``).

        Under the entry's exclusive lock: remove killed writers' temporary files and the old JSON
        and TᵀT, write the arrays (`_ARRAYS`, samples), then the JSON with their checksum, each
        atomically; ``bounce_*`` and `_OPTIONAL` arrays too. Raises `OSError` when the folder cannot be written.
        """
        payload = {k: arrays[k] for k in _ARRAYS}
        payload.update({k: v for k, v in arrays.items() if k.startswith("bounce_") or k in _OPTIONAL})
        payload.update({f"sample_{k}": v for k, v in samples.items()})
        with self._locked(exclusive=True):
            self._remove_orphans()
            self.meta.unlink(missing_ok=True)  # until the new JSON is written, the entry is incomplete
            self.gram.unlink(missing_ok=True)  # a rebuilt entry's old TᵀT is stale
            sha = _write_hashed(self.npz, lambda f: np.savez(f, **payload))
            write_json(self.meta, {"version": VERSION, **meta, "sha256": sha})
        return replace(self, sha256=sha)

    def load_gram(self, n):
        """The entry's cached TᵀT (n, n) float64, or None when absent. A corrupt one warns and returns None.

        Its checksum is in the entry's JSON (``gram_sha256``), written after the matrix itself. None
        too when the entry no longer holds the arrays this transport came from (``sha256``).
        """
        with self._locked(exclusive=False):
            try:
                meta = json.loads(self.meta.read_text())
                expected = meta.get("gram_sha256")
                if expected is None or meta.get("sha256") != self.sha256 or not self.gram.is_file():
                    return None
                with open(self.gram, "rb") as f:
                    if _sha256(f) != expected:
                        raise ValueError("checksum mismatch")
                    f.seek(0)
                    G = np.load(f, allow_pickle=False)
                if G.shape != (n, n) or G.dtype != np.float64:
                    raise ValueError(f"shape {G.shape} or dtype {G.dtype}, expected ({n}, {n}) float64")
                return G
            except FileNotFoundError:
                return None  # the entry was cleared meanwhile
            except (OSError, ValueError, json.JSONDecodeError) as exc:
                self._unusable(self.gram.name, exc, "recomputing it", 4)  # Transport.gram's user
                return None

    def save_gram(self, G):
        """Store TᵀT beside the entry, then its checksum in the entry's JSON (both atomically, under the lock).

        Best effort: nothing is stored when the entry's JSON is gone or unreadable (the cache was
        cleared meanwhile), the entry was rebuilt since this transport was read (another
        ``sha256``), or the folder cannot be written (a shared, read-only cache).
        """
        try:
            with self._locked(exclusive=True):
                meta = json.loads(self.meta.read_text())
                if meta.get("sha256") != self.sha256:
                    return
                self._remove_orphans()
                meta["gram_sha256"] = _write_hashed(self.gram, lambda f: np.save(f, G))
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
            if meta.get("adaptive_spp"):
                desc += f" adaptive_spp={meta['adaptive_spp']}"
            if meta.get("bounces", 1) > 1:
                desc += f" bounces={meta['bounces']}"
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
