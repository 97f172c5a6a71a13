"""The transport cache under several processes at once, killed writers and folders that cannot be written.

Each worker is a separate Python process (``_cache_worker.py``): they start together and write, read
or build one entry; writers are killed by SIGKILL at each point of a write. Afterwards every entry
either verifies or is rebuilt with a warning, and reads never pair one write's arrays with
another's JSON.
"""

import hashlib
import json
import multiprocessing
import os
import signal
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import pytest

import _cache_worker as worker
from sparselight.transport import Transport, build_transport
from sparselight.transport.cache import CacheEntry

pytestmark = pytest.mark.skipif(sys.platform == "win32", reason="POSIX processes and signals")


@pytest.fixture(scope="module")
def processes():
    """A multiprocessing context whose workers fork from a server that has imported them (0.06 s a start, not 1 s)."""
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["_cache_worker"])
    with pytest.MonkeyPatch.context() as m:  # the server finds the module on PYTHONPATH (Python 3.11 drops sys.path)
        m.setenv("PYTHONPATH", os.pathsep.join(p for p in sys.path if p))
        assert _result(*_start(ctx, "ping")) == "pong"  # starts the server now, with that environment
    return ctx


def _start(ctx, name, *args):
    """A started worker process running ``_cache_worker.<name>(*args)``, and the end of its pipe."""
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=worker.run, args=(send, name, *args), daemon=True)
    proc.start()
    send.close()
    return proc, recv


def _result(proc, recv, timeout=120):
    assert recv.poll(timeout), f"worker {proc.pid} sent nothing (exit code {proc.exitcode})"
    result = recv.recv()
    proc.join(timeout)
    assert proc.exitcode == 0, proc.exitcode
    return result


def _run_together(folder, workers, timeout=120):
    """Let ``workers`` go at once: wait until each is ready, then touch ``go``; their results."""
    deadline = time.time() + timeout
    while len(list(folder.glob("ready-*"))) < len(workers):
        assert time.time() < deadline, "workers did not start"
        assert all(p.is_alive() for p, _ in workers), [p.exitcode for p, _ in workers]
        time.sleep(0.01)
    (folder / "go").touch()
    return [_result(p, r, timeout) for p, r in workers]


def _no_part_files(folder):
    return not [p.name for p in Path(folder).glob(".*.part")]


def test_readers_never_pair_one_writes_arrays_with_anothers_json(tmp_path, processes):
    """Two writers replace one entry (arrays, JSON, TᵀT) as fast as they can while two readers load it.

    Generation g has T ≡ g and TᵀT ≡ d·g², and g is in its JSON: a reader that loads arrays of one
    write with the JSON or TᵀT of another would see a mismatch or warn of a bad checksum. (Before
    the entry lock, 1.5 s of this gave each reader some 200 checksum warnings and 6 mismatches.)
    """
    seconds = 1.0
    workers = [_start(processes, "hammer_write", tmp_path, i, 2, seconds) for i in range(2)]
    workers += [_start(processes, "hammer_read", tmp_path, seconds) for _ in range(2)]
    results = _run_together(tmp_path, workers)
    writers, readers = results[:2], results[2:]
    assert all(w["saves"] >= 3 for w in writers), writers
    for r in readers:
        assert r["warnings"] == [] and r["mismatched"] == 0, r
        assert r["loads"] >= 3, r  # the readers did overlap the writers
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        arrays, _, meta = worker.hammer_entry(tmp_path).load(worker.hammer_scene())
    assert np.all(arrays["T"] == meta["timings"]["generation"])
    assert _no_part_files(tmp_path)


def test_processes_building_the_same_entry_at_once_agree(tmp_path, processes):
    """Three processes build, load and compute TᵀT of one transport at once: no warning, one result."""
    results = _run_together(tmp_path, [_start(processes, "build", tmp_path, 3) for _ in range(3)])
    reference = build_transport(worker.build_scene(), worker.BUILD["n"], 1, cache=False)
    expected_T = hashlib.sha256(reference.T.tobytes()).hexdigest()
    for r in results:
        assert r["warnings"] == [], r["warnings"]
        assert set(r["T"]) == {expected_T}
        assert r["cached"][-1]  # by the third call the entry is there
    assert len({g for r in results for g in r["gram"]}) == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = build_transport(worker.build_scene(), worker.BUILD["n"], 1, cache=tmp_path)
    assert again.timings.get("cached") and np.array_equal(again.T, reference.T)
    assert _no_part_files(tmp_path)


@pytest.mark.parametrize(
    "mode, warns",
    [("in-npz", "incomplete"), ("before-json", "incomplete"), ("in-gram", None), ("before-gram-json", None)],
)
def test_a_killed_build_leaves_an_entry_that_verifies_or_is_rebuilt_with_a_warning(
    tmp_path, mode, warns, monkeypatch, processes
):
    """SIGKILL in the arrays' write (from outside), before their JSON, in TᵀT's write and before its checksum.

    ``in-npz`` rebuilds a corrupt entry (its JSON already removed when the kill comes). Afterwards a
    build warns where the entry is incomplete, returns the right transport and TᵀT, and leaves an
    entry that loads without a warning, TᵀT included, and no temporary file.
    """
    scene, n = worker.build_scene(), worker.BUILD["n"]
    reference = build_transport(scene, n, 1, cache=False)
    if mode == "in-npz":
        build_transport(scene, n, 1, cache=tmp_path)
        npz = next(tmp_path.glob("*.npz"))
        npz.write_bytes(npz.read_bytes()[:-64])
    proc, recv = _start(processes, "kill", mode, tmp_path)
    if mode == "in-npz":
        assert recv.poll(120) and recv.recv() == "WRITING"
        assert list(tmp_path.glob(".*.npz.*.part"))  # caught half-way through
        proc.kill()
    proc.join(120)
    assert proc.exitcode == -signal.SIGKILL

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        tr = build_transport(scene, n, 1, cache=tmp_path)
        gram = np.array(tr.gram)
    messages = [str(w.message) for w in caught]
    if warns:
        assert len(messages) == 1 and warns in messages[0] and "rebuilding" in messages[0], messages
    else:
        assert messages == [] and tr.timings.get("cached")
    assert np.array_equal(tr.T, reference.T) and np.array_equal(gram, reference.gram)

    def no_recompute(self):
        raise AssertionError("TᵀT recomputed although cached")

    monkeypatch.setattr(Transport, "_row_blocks", no_recompute)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = build_transport(scene, n, 1, cache=tmp_path)
        assert again.timings.get("cached") and np.array_equal(again.gram, reference.gram)
    assert _no_part_files(tmp_path)


def test_an_unwritable_cache_folder_warns_once_and_the_run_goes_on(tmp_path):
    scene = worker.build_scene()
    (tmp_path / "file").write_text("a regular file, not a folder")
    folder = tmp_path / "file" / "cache"
    with pytest.warns(RuntimeWarning, match=r"folder .*file/cache cannot be written \(Not a directory\); continuing"):
        tr = build_transport(scene, 30, 1, cache=folder)
    assert not tr.timings.get("cached") and tr.gram.shape == (30, 30)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per folder and process
        assert not build_transport(scene, 30, 1, cache=folder).timings.get("cached")


def test_a_read_only_cache_is_read_but_not_written(tmp_path, monkeypatch):
    """A shared cache that cannot be written (chmod does not stop root: writes fail by monkeypatch)."""
    from sparselight.transport import cache as transport_cache

    scene = worker.build_scene()
    build_transport(scene, 30, 1, cache=tmp_path)

    def read_only(path, write):
        raise PermissionError(13, "Permission denied", str(path))

    monkeypatch.setattr(transport_cache, "atomic_write", read_only)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert build_transport(scene, 30, 1, cache=tmp_path).timings.get("cached")
    with pytest.warns(RuntimeWarning, match="cannot be written .Permission denied"):
        assert not build_transport(scene, 31, 1, cache=tmp_path).timings.get("cached")
    assert len(list(tmp_path.glob("*.npz"))) == 1


def test_cache_entry_binding(tmp_path):
    """A transport's TᵀT is only stored in, and read from, the entry its arrays came from."""
    scene = worker.build_scene()
    a = build_transport(scene, 30, 1, cache=tmp_path)
    entry = a._cache_entry
    assert isinstance(entry, CacheEntry) and entry.sha256 == json.loads(entry.meta.read_text())["sha256"]
    stale = CacheEntry(entry.npz, entry.meta, "0" * 64)
    stale.save_gram(np.zeros((30, 30)))
    assert not entry.gram.exists() and "gram_sha256" not in json.loads(entry.meta.read_text())
    a.gram
    assert stale.load_gram(30) is None and entry.load_gram(30) is not None
