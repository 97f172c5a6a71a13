"""Closed forms and invariants of the ray-traced light transport."""

import json
import warnings

import numpy as np
import pytest

from conftest import RHO, box_scene, plane_mesh, pole_scene
from sparselight.transport import _embree, cache as transport_cache
from sparselight.envmap import envmap_to_weights
from sparselight.errors import InputError
from sparselight.scene import Scene, SceneObject
from sparselight.sphere import fibonacci_hemisphere
from sparselight.transport import Transport, build_transport
from sparselight.transport._embree import _direction_blocks, primary_samples, trace_sources


def _far_from_pole(transport, k, margin=0.5):
    """Geometry pixels whose ground point is not in the shadow of the pole for light k."""
    cam = transport.scene.camera
    rows, cols = np.divmod(transport.pixel_index, cam.width)
    eye, dirs = cam.rays(np.stack([cols + 0.5, rows + 0.5], 1))
    t = -eye[2] / dirs[:, 2]
    p = eye + dirs * t[:, None]  # ground points
    w = transport.omega[k]
    # the shadow of a pole of height 2 is the segment from 0 to −2 w_xy / w_z
    tip = -2.0 * w[:2] / w[2]
    seg = np.clip((p[:, :2] @ tip) / (tip @ tip), 0, 1)
    dist = np.linalg.norm(p[:, :2] - seg[:, None] * tip, axis=1)
    return dist > margin, p


def test_plane_under_one_directional_light_is_rho_over_pi_cos(pole_transport):
    for k in (0, 50, 150, 299):
        lit, _ = _far_from_pole(pole_transport, k)
        expected = RHO / np.pi * pole_transport.omega[k, 2]
        assert np.allclose(pole_transport.T[lit, k], expected, rtol=1e-5)


def test_pole_shadow_falls_where_geometry_says(pole_transport):
    k = 120  # an intermediate elevation
    w = pole_transport.omega[k]
    _, p = _far_from_pole(pole_transport, k)
    tip = -2.0 * w[:2] / w[2]
    # points on the shadow segment (centre line), well inside its length: fully shadowed
    seg = np.clip((p[:, :2] @ tip) / (tip @ tip), 0, 1)
    dist = np.linalg.norm(p[:, :2] - seg[:, None] * tip, axis=1)
    along = (p[:, :2] @ tip) / (tip @ tip)
    core = (dist < 0.02) & (along > 0.1) & (along < 0.9)
    assert core.sum() > 0
    dark = pole_transport.T[:, k] < 0.5 * RHO / np.pi * w[2]
    # every shadowed pixel lies near the geometric shadow (pixel footprint ~0.2 units)
    assert np.all(dist[dark] < 0.25)
    assert np.all(dark[core])


def test_uniform_envmap_on_unoccluded_plane_gives_rho_L():
    scene = pole_scene(width=16, height=16, radius=1e-3, pole_height=1e-3)
    tr = build_transport(scene, 2000, 1, cache=False)
    L = 2.5
    env = np.full((64, 128, 3), L, np.float32)
    x = envmap_to_weights(env, tr.omega)[:, 0]
    img = tr.render_weights(x)
    # Σ_k L Ω_k ρ/π cos θ_k → ρ L; the Fibonacci quadrature of cos θ is accurate to ~1e-3 at N = 2000
    assert np.allclose(img, RHO * L, rtol=2e-3)


def test_envmap_to_weights_conserves_energy(rng):
    env = rng.random((32, 64, 3)).astype(np.float32)
    from sparselight.sphere import equirect_directions, equirect_solid_angle, fibonacci_hemisphere

    omega, _ = fibonacci_hemisphere(200)
    w = envmap_to_weights(env, omega)
    upper = equirect_directions(64, 32)[..., 2] > 0
    total = (env * equirect_solid_angle(64, 32)[:, None, None])[upper].sum(0)
    assert np.allclose(w.sum(0), total)


def test_harmonic_images_of_constant_radiance_match_uniform_lighting(box_transport):
    # Y_0 = 1/(2√π): radiance L ≡ 1 is 2√π Y_0, so 2√π H[:, 0] is the image under L ≡ 1 on the hemisphere.
    H = box_transport.harmonic_images(2)
    uniform = box_transport.render_weights(box_transport.solid_angle)
    assert np.allclose(2 * np.sqrt(np.pi) * H[:, 0], uniform, rtol=1e-5, atol=1e-7)


def test_gram_and_adjoint_are_exact(box_transport, rng):
    T = box_transport.T.astype(np.float64)
    assert np.allclose(box_transport.gram, T.T @ T)
    assert box_transport.n_pixels % 64 and box_transport.n_pixels > 64  # several row blocks, one partial
    v = rng.standard_normal((box_transport.n_pixels, 3))
    exact = T.T @ v
    tol = dict(rtol=1e-13, atol=1e-13 * np.abs(exact).max())
    assert np.allclose(box_transport.adjoint(v), exact, **tol)
    assert np.allclose(box_transport.adjoint(v[:, 0]), exact[:, 0], **tol)


def test_source_images_match_transport_columns(box_transport):
    k = [3, 100, 399]
    again = box_transport.source_images(box_transport.omega[k])
    assert np.array_equal(again, box_transport.T[:, k])
    assert np.all(box_transport.source_images(np.array([[0.0, 0.6, -0.8]])) == 0)  # below the horizon


def _trace_one_column_at_a_time(tracer, samples, omega, n_pixels, spp):
    """Eq. 2 traced plainly: per direction, gather the samples facing the light, trace them, scatter."""
    origin, normal, weight = samples["origin"], samples["normal"], samples["weight"]
    T = np.zeros((n_pixels, len(omega)), np.float32)
    for k, w in enumerate(omega.astype(np.float32)):
        if w[2] <= 0:
            continue
        cos = normal @ w
        lit = np.flatnonzero(cos > 0)
        dirs = np.ascontiguousarray(np.broadcast_to(w, (len(lit), 3)))
        hit = lit[tracer._scene.run(np.ascontiguousarray(origin[lit]), dirs, query="OCCLUDED") == -1]  # embreex itself
        contrib = np.zeros(len(origin), np.float32)
        contrib[hit] = weight[hit] * cos[hit]
        T[:, k] = contrib.reshape(n_pixels, spp) @ np.full(spp, 1 / spp, np.float32)
    return T


@pytest.mark.parametrize("spp", [1, 4])
@pytest.mark.parametrize("block", [1, 3, 64])
@pytest.mark.parametrize("exact_mask", [True, False])
def test_blocked_tracer_matches_plain_tracing_bit_for_bit(spp, block, exact_mask, monkeypatch):
    # a small ground plane, so that sub-pixel samples at its edge miss (zero normal, zero weight)
    box = box_scene(20, 20)
    scene = Scene([SceneObject("ground", plane_mesh(3.0), np.full(3, RHO)), box.objects[1]], box.camera, "box")
    tracer, pixel_index, _, samples = primary_samples(scene, spp)
    assert spp == 1 or np.any(samples["weight"] == 0)
    assert tracer.mask_is_exact  # embreex 4: −1 free, 0 occluded or skipped
    tracer.__dict__["mask_is_exact"] = exact_mask  # False: the path for an embreex that differs
    omega, _ = fibonacci_hemisphere(37)
    omega = np.insert(omega, 5, [0.0, 0.6, -0.8], axis=0)  # below the horizon: a zero column
    monkeypatch.setattr(_embree, "_BLOCK_BYTES", block * 4 * len(pixel_index))
    T = trace_sources(tracer, samples, omega, len(pixel_index), spp, False, scene.name)
    expected = _trace_one_column_at_a_time(tracer, samples, omega, len(pixel_index), spp)
    assert np.array_equal(T.view(np.int32), expected.view(np.int32))  # same bits, no −0
    assert np.all(T[:, 5] == 0) and np.all(T >= 0)


def test_occlusion_mask_of_free_occluded_and_skipped_rays(pole_transport):
    tracer = pole_transport._tracer
    up = np.array([[0.0, 0.0, 1.0]], np.float32)
    origins = np.array(
        [[3.0, 3.0, 0.01], [0.0, 0.0, -1.0], [3.0, 3.0, 0.01]], np.float32
    )  # free, under the plane, free
    tfar = np.array([1e37, 1e37, -1.0], np.float32)  # the last one skipped
    mask = tracer.occlusion_mask(origins, up, tfar)
    assert mask.dtype == np.int32 and mask.tolist() == [-1, 0, 0]


@pytest.mark.parametrize("n", [1, 2, 7, 64, 977, 1000, 3001])
@pytest.mark.parametrize("largest", [1, 16, 64])
def test_direction_blocks_cover_all_directions_in_order(n, largest):
    blocks = list(_direction_blocks(n, 2, largest))
    assert blocks[0][0] == 0 and blocks[-1][1] == n
    assert all(a[1] == b[0] for a, b in zip(blocks, blocks[1:]))
    sizes = [stop - start for start, stop in blocks]
    assert all(1 <= s <= largest for s in sizes) and sizes[-1] == 1  # the threads finish together


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e3])
def test_no_shadow_acne_at_any_scene_scale(scale):
    scene = pole_scene(width=24, height=24, scale=scale)
    tr = build_transport(scene, 50, 1, cache=False)
    k = 10
    w = tr.omega[k]
    lit = tr.T[:, k] > 0
    # the pole covers a thin segment; all but a few percent of the plane must be lit exactly
    assert lit.mean() > 0.9
    assert np.allclose(tr.T[lit, k].max(), RHO / np.pi * w[2], rtol=1e-5)


def test_spp_antialiases_shadow_edges():
    scene = box_scene(width=24, height=24)
    t1 = build_transport(scene, 20, 1, cache=False)
    t4 = build_transport(scene, 20, 4, cache=False)
    levels1 = np.unique(np.round(t1.T[:, 5] / t1.T[:, 5].max(), 3))
    levels4 = np.unique(np.round(t4.T[:, 5] / t4.T[:, 5].max(), 3))
    assert len(levels4) > len(levels1)  # partial coverage gives intermediate values


def test_image_round_trip_and_mask(box_transport, rng):
    v = rng.random(box_transport.n_pixels)
    img = box_transport.to_image(v)
    assert img.shape == box_transport.image_shape
    assert np.allclose(box_transport.from_image(img), v, atol=1e-7)
    assert box_transport.mask.sum() == box_transport.n_pixels
    with pytest.raises(InputError, match="must have shape"):
        box_transport.from_image(np.zeros((10, 10)))


def test_camera_looking_away_is_an_error():
    from sparselight.camera import Camera

    scene = box_scene().with_camera(Camera.look_at([0, 0, 5], [0, 0, 10], up=[0, 1, 0], width=8, height=8))
    with pytest.raises(InputError, match="sees no geometry"):
        build_transport(scene, 10, 1, cache=False)


@pytest.mark.parametrize("n, spp", [(0, 1), (10**6, 1), (10, 3), (10, 0), (10, 100)])
def test_out_of_range_parameters(n, spp):
    with pytest.raises(InputError):
        build_transport(box_scene(8, 8), n, spp, cache=False)


def test_cache_round_trip_and_corruption_is_rebuilt(tmp_path):
    scene = box_scene(16, 16)
    a = build_transport(scene, 30, 1, cache=tmp_path)
    b = build_transport(scene, 30, 1, cache=tmp_path)
    assert b.timings.get("cached") and np.array_equal(a.T, b.T)
    npz = next(tmp_path.glob("*.npz"))
    data = bytearray(npz.read_bytes())
    data[len(data) // 2] ^= 0xFF
    npz.write_bytes(bytes(data))
    with pytest.warns(RuntimeWarning, match="checksum"):
        c = build_transport(scene, 30, 1, cache=tmp_path)
    assert not c.timings.get("cached") and np.array_equal(a.T, c.T)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = build_transport(scene, 30, 1, cache=tmp_path)  # rebuilt entry is valid again
    assert d.timings.get("cached")
    assert not list(tmp_path.glob("*.part"))  # no partial files left behind


def test_gram_is_cached_beside_the_entry(tmp_path, monkeypatch):
    """TᵀT is computed once per cache entry: a later process reads it back (checksummed); a
    corrupt copy is recomputed with a warning; a subset (other pixels) never uses it."""
    scene = box_scene(16, 16)
    a = build_transport(scene, 30, 1, cache=tmp_path)
    T64 = a.T.astype(np.float64)
    assert np.allclose(a.gram, T64.T @ T64, rtol=1e-12, atol=1e-12)
    gram_file = next(tmp_path.glob("*.gram.npy"))
    assert "gram_sha256" in json.loads(next(tmp_path.glob("*.json")).read_text())

    def no_recompute(self):
        raise AssertionError("TᵀT recomputed although cached")

    with monkeypatch.context() as m:
        m.setattr(Transport, "_row_blocks", no_recompute)
        b = build_transport(scene, 30, 1, cache=tmp_path)
        assert np.array_equal(b.gram, a.gram) and not b.gram.flags.writeable
    sub = b.subset(np.arange(0, b.n_pixels, 2))
    T_sub = sub.T.astype(np.float64)
    assert np.allclose(sub.gram, T_sub.T @ T_sub, rtol=1e-12, atol=1e-12)
    data = bytearray(gram_file.read_bytes())
    data[-8] ^= 0xFF
    gram_file.write_bytes(bytes(data))
    with pytest.warns(RuntimeWarning, match="gram.npy is unusable .checksum"):
        c = build_transport(scene, 30, 1, cache=tmp_path).gram
    assert np.array_equal(c, a.gram)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert np.array_equal(build_transport(scene, 30, 1, cache=tmp_path).gram, a.gram)  # rewritten, valid again
    assert not list(tmp_path.glob("*.part"))
    gram_file.unlink()

    def read_only(path, write):
        raise PermissionError(13, "Permission denied", str(path))

    with monkeypatch.context() as m:  # a read-only cache (chmod does not stop root): TᵀT is computed, not stored
        m.setattr(transport_cache, "atomic_write", read_only)
        d = build_transport(scene, 30, 1, cache=tmp_path)
        assert np.array_equal(d.gram, a.gram) and not gram_file.exists()


def test_cache_key_depends_on_scene_and_parameters(tmp_path):
    scene = box_scene(16, 16)
    build_transport(scene, 30, 1, cache=tmp_path)
    build_transport(scene, 31, 1, cache=tmp_path)
    build_transport(scene, 30, 4, cache=tmp_path)
    build_transport(scene.resized(8, 8), 30, 1, cache=tmp_path)
    assert len(list(tmp_path.glob("*.npz"))) == 4


def test_subset_and_weights(box_transport, rng):
    rows = np.sort(rng.choice(box_transport.n_pixels, 200, replace=False))
    w = rng.random(200)
    sub = box_transport.subset(rows, w)
    assert np.allclose(sub.T, box_transport.T[rows] * np.sqrt(w)[:, None].astype(np.float32))
    assert np.array_equal(sub.pixel_index, box_transport.pixel_index[rows])
    # tracing new directions on a weighted subset gives the weighted rows of the full transport
    k = [7, 200]
    assert np.allclose(sub.source_images(box_transport.omega[k]), sub.T[:, k], rtol=1e-5, atol=1e-7)
    with pytest.raises(InputError, match="no pixels"):
        box_transport.subset(np.zeros(box_transport.n_pixels, bool))


@pytest.mark.parametrize("shape", [(3, 5), (2048, 1000)])  # below and above numpy's huge-page size
def test_zeros_for_t_are_writable_zeros(shape):
    a = _embree._zeros(shape, np.float32)
    assert a.shape == shape and a.dtype == np.float32 and a.flags.c_contiguous and a.flags.writeable
    assert not a.any()
    a[-1, -1] = 1.0
    assert a.sum() == 1.0


def _never_traced(*args, **kwargs):
    raise AssertionError("camera rays traced for a transport that cannot fit")


def test_a_transport_too_large_for_memory_is_refused_before_tracing(monkeypatch):
    """4096² at N = 4000 (≈ 270 GB of T): refused in milliseconds, saying how much and what to lower.

    Before the camera rays, the share of pixels that see geometry is estimated from 64² probe rays;
    it agrees with the share a real (256²) transport of the scene has.
    """
    import re

    import sparselight.transport as transport_module

    share = build_transport(box_scene(256, 256), 10, 1, cache=False).n_pixels / 256**2
    monkeypatch.setattr(transport_module, "primary_samples", _never_traced)
    monkeypatch.setenv("SPARSELIGHT_MAX_MEMORY", "64G")
    with pytest.raises(InputError) as info:
        build_transport(box_scene(4096, 4096), 4000, 4, cache=False)
    msg = str(info.value)
    assert "\n" not in msg and "at 4096x4096, N=4000, spp=4 needs about" in msg and "64 GB allowed" in msg
    assert "lower the image size (--size), the directions N (--directions) or spp (--spp)" in msg
    need_gb = float(re.search(r"needs about ([\d.]+) GB", msg).group(1))
    assert need_gb == pytest.approx(4 * 4096**2 * 4000 * share / 1e9, rel=0.05)  # T, and 2% for the samples


def test_the_memory_estimate_counts_only_the_pixels_that_see_geometry(monkeypatch):
    """A small ball in an empty view (≈ 6% of the pixels): all W·H pixels would exceed the bound,
    the estimate does not, and the transport is built; a tighter bound refuses it before tracing."""
    import trimesh

    import sparselight.transport as transport_module
    from sparselight.camera import Camera

    ball = SceneObject("ball", trimesh.creation.icosphere(subdivisions=2, radius=0.5), np.full(3, RHO))
    scene = Scene([ball], Camera.look_at([0, 0, 5], [0, 0, 0], up=[0, 1, 0], fov_y=40, width=128, height=128), "ball")
    monkeypatch.setenv("SPARSELIGHT_MAX_MEMORY", "12M")
    assert 4 * 128 * 128 * 500 > 12e6  # T for every pixel would not fit
    tr = build_transport(scene, 500, 1, cache=False)
    assert 0.03 < tr.n_pixels / 128**2 < 0.1
    monkeypatch.setenv("SPARSELIGHT_MAX_MEMORY", "1.5M")
    monkeypatch.setattr(transport_module, "primary_samples", _never_traced)
    with pytest.raises(InputError, match=r"'ball' at 128x128, N=500, spp=1 needs about .* than the 0.0015 GB allowed"):
        build_transport(scene, 500, 1, cache=False)


def test_memory_limit_from_the_machine_or_the_environment(tmp_path, monkeypatch):
    from sparselight.transport import _memory

    monkeypatch.delenv("SPARSELIGHT_MAX_MEMORY", raising=False)
    limit, how = _memory.memory_limit()
    available = _memory.available_memory()
    assert available > 0 and limit == pytest.approx(_memory.LIMIT_FRACTION * available) and "available" in how
    for text, value in (("8G", 8e9), ("512M", 512e6), ("1000", 1000.0), ("1.5 GB", 1.5e9)):
        monkeypatch.setenv("SPARSELIGHT_MAX_MEMORY", text)
        assert _memory.memory_limit()[0] == value
    monkeypatch.setenv("SPARSELIGHT_MAX_MEMORY", "lots")
    with pytest.raises(InputError, match=r"\$SPARSELIGHT_MAX_MEMORY='lots': expected a number of bytes"):
        build_transport(box_scene(8, 8), 10, 1, cache=False)
    # a cache entry larger than the bound is refused before it is read
    monkeypatch.delenv("SPARSELIGHT_MAX_MEMORY")
    build_transport(box_scene(16, 16), 30, 1, cache=tmp_path)
    monkeypatch.setenv("SPARSELIGHT_MAX_MEMORY", "1K")
    with pytest.raises(InputError, match=r"needs about .* \(its cache entry \w+\.npz\)"):
        build_transport(box_scene(16, 16), 30, 1, cache=tmp_path)
