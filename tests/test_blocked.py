"""The out-of-core transport: the same T, Gram products and fits as in core, within a memory bound (issue #18)."""

import json
import pickle
import tracemalloc
import warnings

import numpy as np
import pytest
from conftest import box_scene

from sparselight.errors import InputError
from sparselight.lighting import Lighting
from sparselight.methods import get_method
from sparselight.transport import build_transport
from sparselight.transport.blocked import BlockedTransport, block_rows, build_blocked_transport

N = 64
# 1.5 MB: blocks of 192 rows at N = 64, 1 sample per pixel, so the 48 × 40 box (d ≈ 1900) is
# split into about 10 blocks.
LIMIT = 1_500_000


@pytest.fixture(scope="module")
def scene():
    return box_scene(48, 40)


@pytest.fixture(scope="module")
def incore(scene):
    return build_transport(scene, N, 1, cache=False)


@pytest.fixture(scope="module")
def blocked(scene, tmp_path_factory):
    return build_blocked_transport(scene, N, 1, cache=tmp_path_factory.mktemp("store"), memory_limit=LIMIT)


def test_the_bound_splits_the_image_into_many_blocks(blocked, incore):
    assert blocked.block_rows == block_rows(N, 1, LIMIT) == 192
    assert blocked.timings["blocks"] == -(-incore.n_pixels // 192) >= 8


def test_out_of_core_T_and_pixels_are_the_in_core_ones(blocked, incore):
    np.testing.assert_array_equal(blocked.pixel_index, incore.pixel_index)
    np.testing.assert_allclose(blocked.chroma, incore.chroma, rtol=1e-6)
    np.testing.assert_allclose(blocked.T[:], incore.T, rtol=1e-6, atol=1e-7 * float(incore.T.max()))
    np.testing.assert_allclose(blocked.albedo, incore.albedo, rtol=1e-6)
    rows = np.array([5, 0, 1000, 17, incore.n_pixels - 1])
    np.testing.assert_array_equal(blocked.T[rows, 3:9], blocked.T[:][rows][:, 3:9])
    with pytest.raises(TypeError, match="does not fit in memory"):
        np.asarray(blocked.T)


def test_gram_products_agree_to_rounding(blocked, incore, rng):
    G, G0 = blocked.gram, incore.gram
    np.testing.assert_allclose(G, G0, rtol=0, atol=1e-12 * float(np.abs(G0).max()))
    np.testing.assert_allclose(blocked.accumulate_gram(), G0, rtol=0, atol=1e-12 * float(np.abs(G0).max()))
    v = rng.random((incore.n_pixels, 3))
    np.testing.assert_allclose(blocked.adjoint(v), incore.adjoint(v), rtol=1e-12)
    x = rng.random(N)
    np.testing.assert_allclose(blocked.render_weights(x), incore.render_weights(x), rtol=1e-12)
    np.testing.assert_allclose(
        blocked.render_weights(np.c_[x, x, 2 * x]), incore.render_weights(np.c_[x, x, 2 * x]), rtol=1e-6
    )
    np.testing.assert_allclose(
        blocked.harmonic_images(2),
        incore.harmonic_images(2),
        rtol=1e-5,
        atol=1e-6 * float(np.abs(incore.harmonic_images(2)).max()),
    )
    omega = np.array([[0.3, -0.2, 0.9], [0.0, 0.6, 0.5]])
    np.testing.assert_allclose(blocked.source_images(omega), incore.source_images(omega), rtol=1e-6, atol=1e-7)


def test_weighted_subset_reads_only_its_rows(blocked, incore, rng):
    rows = np.flatnonzero(rng.random(incore.n_pixels) < 0.6)
    w = rng.random(len(rows)) + 0.1
    sub, sub0 = blocked.subset(rows, w), incore.subset(rows, w)
    assert isinstance(sub, BlockedTransport) and sub.n_pixels == len(rows)
    np.testing.assert_allclose(sub.gram, sub0.gram, rtol=1e-6, atol=1e-9 * float(np.abs(sub0.gram).max()))
    np.testing.assert_allclose(sub.T[:], sub0.T, rtol=1e-6, atol=1e-8)
    again = sub.subset(np.arange(0, len(rows), 3))
    np.testing.assert_allclose(again.T[:], sub0.T[::3], rtol=1e-6, atol=1e-8)
    with pytest.raises(ValueError, match="increasing rows"):
        blocked.subset(rows[::-1])


# The off-grid refinement re-traces shadows block by block: 20 traces keep the test short.
@pytest.mark.parametrize(
    "name, params",
    [
        ("sparse", {"max_traces": 20}),
        ("sparse", {"lambda_rule": "cv", "cv_folds": 3}),
        ("nnl", {}),
        ("sh", {}),
        ("paper", {}),
    ],
)
def test_methods_fit_the_same_lighting_out_of_core(blocked, incore, name, params, rng):
    directions = np.array([[0.3, 0.4, 0.866], [-0.5, 0.1, 0.86]])
    truth = Lighting(np.zeros((1, 9)), directions / np.linalg.norm(directions, axis=1, keepdims=True), [[2.0], [0.7]])
    image = incore.to_image(truth.render_on_grid(incore) + 0.2)
    a = get_method(name, **params).fit(incore, image)
    b = get_method(name, **params).fit(blocked, image)
    ra, rb = a.render_on_grid(incore), b.render_on_grid(incore)
    assert np.linalg.norm(ra - rb) <= 1e-5 * np.linalg.norm(ra)


def test_memory_stays_under_the_bound(tmp_path):
    # 8 MB: blocks of 2240 rows at N = 128, so that the fixed 1 MiB and the Gram matrices are a
    # small part of each; T of the 184² box (about 31 000 pixels) is over twice that.
    scene, n, limit = box_scene(184, 184), 128, 8_000_000
    build_blocked_transport(box_scene(32, 32), n, 1, cache=tmp_path, memory_limit=limit)  # imports, first-use caches
    tracemalloc.start()
    try:
        peaks = {}
        for step in ("build", "gram", "adjoint", "T @ W"):
            base = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            if step == "build":
                tr = build_blocked_transport(scene, n, 1, cache=False, memory_limit=limit)
                v = np.ones(tr.n_pixels)
            elif step == "gram":
                tr.accumulate_gram()
            elif step == "adjoint":
                tr.adjoint(v)
            else:
                tr.T @ np.ones((n, 4), dtype=np.float32)
            peaks[step] = tracemalloc.get_traced_memory()[1] - base
    finally:
        tracemalloc.stop()
    assert tr.n_pixels * n * 4 > 2 * limit and tr.timings["blocks"] >= 10
    assert max(peaks.values()) <= limit, peaks


def test_a_stored_transport_is_reused_and_a_stale_one_rebuilt(tmp_path):
    scene = box_scene(24, 20)
    first = build_blocked_transport(scene, N, 1, cache=tmp_path, memory_limit=LIMIT)
    again = build_blocked_transport(scene, N, 1, cache=tmp_path, memory_limit=LIMIT)
    assert again.timings.get("cached") and again.path == first.path
    assert first.path.parent == tmp_path and first.path.suffix == ".zarr"
    meta_file = first.path / "zarr.json"
    meta = json.loads(meta_file.read_text())
    meta["attributes"]["scene_hash"] = "something else"
    meta_file.write_text(json.dumps(meta))
    with pytest.warns(RuntimeWarning, match="unusable .*stale"):
        rebuilt = build_blocked_transport(scene, N, 1, cache=tmp_path, memory_limit=LIMIT)
    assert not rebuilt.timings.get("cached")
    with pytest.warns(RuntimeWarning, match="exceed the memory limit"):
        smaller = build_blocked_transport(scene, N, 1, cache=tmp_path, memory_limit=LIMIT - 100_000)
    assert smaller.block_rows < first.block_rows


def test_a_corrupt_chunk_fails_by_its_checksum(scene, tmp_path):
    tr = build_blocked_transport(scene, N, 1, cache=tmp_path, memory_limit=LIMIT)
    chunk = sorted((tr.path / "T" / "c").rglob("*"))[-1]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    with pytest.raises(RuntimeError, match="cannot read T rows .*delete the store"):
        build_blocked_transport(scene, N, 1, cache=tmp_path, memory_limit=LIMIT).accumulate_gram()


def test_a_bound_too_small_for_the_gram_matrices_is_an_input_error():
    with pytest.raises(InputError, match="memory limit 1000000 bytes is too small for N = 977"):
        block_rows(977, 4, 1_000_000)


def test_transports_pickle_without_their_tracer(blocked, incore):
    omega = np.array([[0.2, 0.1, 0.97]])
    for tr in (incore, blocked):
        tr.source_images(omega)  # builds the Embree scene
        assert "_tracer" in tr.__dict__
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            copy = pickle.loads(pickle.dumps(tr))
        assert "_tracer" not in copy.__dict__ and copy._cache_entry is None
        np.testing.assert_array_equal(copy.source_images(omega), tr.source_images(omega))
        np.testing.assert_array_equal(copy.gram, tr.gram)
    fresh = BlockedTransport(blocked.scene, blocked.path, spp=1, block_rows=blocked.block_rows)
    assert len(pickle.dumps(fresh)) < incore.T.nbytes / 4  # the store's path, not T
