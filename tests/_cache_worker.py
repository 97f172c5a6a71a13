"""Worker processes for tests/test_cache_concurrency.py: write, read or build one transport cache entry.

Each function runs in its own process (`run`, started by the test with multiprocessing) and sends
what it saw back through a pipe. The hammer and build workers wait for FOLDER/go (after writing
FOLDER/ready-PID) so that they all start at once. `kill` dies by SIGKILL at one point of a cache
write: ``in-npz`` sends "WRITING" half-way through the arrays and waits for the test to kill it;
the other modes kill themselves.
"""

import os
import signal
import time
import warnings

import numpy as np

from sparselight.scene import builtin_scene
from sparselight.sphere import fibonacci_hemisphere
from sparselight.transport import build_transport
from sparselight.transport import cache as transport_cache
from sparselight.transport.cache import CacheEntry

HAMMER_PIXELS, HAMMER_DIRECTIONS = 4000, 64  # a 1 MB T: writes take long enough to overlap
BUILD = {"scene": "flagpole", "size": 24, "n": 40}


def hammer_scene():
    return builtin_scene("flagpole", 8, 8)


def build_scene():
    return builtin_scene(BUILD["scene"], BUILD["size"], BUILD["size"])


def hammer_entry(folder):
    omega, _ = fibonacci_hemisphere(HAMMER_DIRECTIONS)
    return CacheEntry.for_transport(folder, hammer_scene(), omega, 1)


def _wait_for_go(folder):
    (folder / f"ready-{os.getpid()}").touch()
    deadline = time.time() + 60
    while not (folder / "go").exists():
        if time.time() > deadline:
            raise SystemExit("no go")
        time.sleep(0.005)


def hammer_write(folder, writer, n_writers, seconds):
    """Save entries of generation g (every value of T is g) and their TᵀT, as fast as possible.

    For ``seconds``, and at least 3 times whatever the machine's load (the test needs overlap, not speed).
    """
    scene, entry = hammer_scene(), hammer_entry(folder)
    d, n = HAMMER_PIXELS, HAMMER_DIRECTIONS
    omega, solid_angle = fibonacci_hemisphere(n)
    _wait_for_go(folder)
    saves, g, end = 0, writer + 1, time.time() + seconds
    while time.time() < end or saves < 3:
        arrays = {
            "omega": omega,
            "solid_angle": solid_angle,
            "T": np.full((d, n), g, np.float32),
            "pixel_index": np.arange(d),
            "chroma": np.ones((d, 3), np.float32),
        }
        samples = {
            "origin": np.zeros((d, 3), np.float32),
            "normal": np.zeros((d, 3), np.float32),
            "weight": np.zeros(d, np.float32),
        }
        bound = entry.save(
            arrays,
            samples,
            {
                "scene": scene.name,
                "scene_hash": scene.content_hash,
                "n_directions": n,
                "spp": 1,
                "shape": [8, 8],
                "timings": {"generation": g},
            },
        )
        bound.save_gram(np.full((n, n), float(d) * g * g))
        saves, g = saves + 1, g + n_writers
    return {"saves": saves}


def hammer_read(folder, seconds):
    """Load the entry (and its TᵀT) over and over; count loads whose arrays and JSON disagree, and warnings.

    For ``seconds``, and until at least 3 loads succeeded whatever the machine's load.
    """
    scene, entry = hammer_scene(), hammer_entry(folder)
    _wait_for_go(folder)
    stats = {"loads": 0, "misses": 0, "grams": 0, "mismatched": 0, "warnings": []}
    end = time.time() + seconds
    while time.time() < end or stats["loads"] < 3:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            loaded = entry.load(scene)
            if loaded is None:
                stats["misses"] += 1
            else:
                arrays, _, meta = loaded
                g = meta["timings"]["generation"]
                stats["loads"] += 1
                stats["mismatched"] += int(not np.all(arrays["T"] == g))
                G = CacheEntry(entry.npz, entry.meta, meta["sha256"]).load_gram(HAMMER_DIRECTIONS)
                if G is not None:
                    stats["grams"] += 1
                    stats["mismatched"] += int(not np.all(G == float(HAMMER_PIXELS) * g * g))
        stats["warnings"] += [str(w.message) for w in caught]
    return stats


def build(folder, repeats):
    """build_transport and its TᵀT, ``repeats`` times: checksums of what came back, and any warning."""
    import hashlib

    _wait_for_go(folder)
    out = {"T": [], "gram": [], "cached": [], "warnings": []}
    for _ in range(repeats):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            tr = build_transport(build_scene(), BUILD["n"], 1, cache=folder)
            out["T"].append(hashlib.sha256(tr.T.tobytes()).hexdigest())
            out["gram"].append(hashlib.sha256(np.ascontiguousarray(tr.gram).tobytes()).hexdigest())
            out["cached"].append(bool(tr.timings.get("cached")))
        out["warnings"] += [str(w.message) for w in caught]
    return out


def _die():
    os.kill(os.getpid(), signal.SIGKILL)


def kill(mode, folder, conn):
    """Build the transport into ``folder`` and die by SIGKILL at the point ``mode`` names."""
    import numpy.lib.format as npy_format

    write_array = npy_format.write_array

    if mode == "in-npz":  # half-way through the arrays: tell the test, which kills this process
        calls = []

        def stalled(fp, array, *args, **kwargs):
            calls.append(1)
            if len(calls) == 3:
                conn.send("WRITING")
                time.sleep(60)
            return write_array(fp, array, *args, **kwargs)

        npy_format.write_array = stalled
    elif mode == "before-json":  # the arrays are in place, their JSON is not
        transport_cache.write_json = lambda *args: _die()
    tr = build_transport(build_scene(), BUILD["n"], 1, cache=folder)
    if mode == "in-gram":  # TᵀT half-written

        def half(fp, array, *args, **kwargs):
            fp.write(b"\x93NUMPY half")
            fp.flush()
            _die()

        npy_format.write_array = half
    elif mode == "before-gram-json":  # TᵀT in place, its checksum not in the JSON
        transport_cache.write_json = lambda *args: _die()
    tr.gram
    return {"survived": mode}


def ping():
    return "pong"


def run(conn, name, *args):
    """Process entry point: ``name(*args)`` (``kill`` also gets ``conn``); its result goes through ``conn``."""
    result = kill(*args, conn) if name == "kill" else globals()[name](*args)
    conn.send(result)
    conn.close()
