"""Adaptive sub-pixel sampling of the transport: its limits, where it refines, its cache entries."""

import numpy as np
import pytest

from conftest import RHO, box_scene
from sparselight.errors import InputError
from sparselight.transport import build_transport, cache as transport_cache
from sparselight.transport._bounce import _sample_faces
from sparselight.transport._embree import primary_samples

N = 24


@pytest.fixture(scope="module")
def scene():
    return box_scene(24, 24)


@pytest.fixture(scope="module")
def plain(scene):
    """The box scene's transports at 4 and at 16 samples everywhere."""
    return {spp: build_transport(scene, N, spp, cache=False) for spp in (4, 16)}


def _same(a, b):
    assert np.array_equal(a.pixel_index, b.pixel_index)
    np.testing.assert_allclose(a.T, b.T, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(a.chroma, b.chroma, rtol=1e-6)
    np.testing.assert_allclose(a.albedo, b.albedo, rtol=1e-6)


def test_tolerance_zero_refines_every_pixel_and_gives_the_transport_at_adaptive_spp(scene, plain):
    adaptive = build_transport(scene, N, 4, cache=False, adaptive_spp=16, adaptive_tolerance=0.0)
    _same(adaptive, plain[16])
    assert adaptive.refined.all() and adaptive.refined_share == 1.0
    assert adaptive.spp == 4 and adaptive.adaptive_spp == 16


def test_infinite_tolerance_refines_none_and_gives_the_transport_at_spp(scene, plain):
    adaptive = build_transport(scene, N, 4, cache=False, adaptive_spp=16, adaptive_tolerance=np.inf)
    _same(adaptive, plain[4])
    assert not adaptive.refined.any() and adaptive.refined_share == 0.0


def test_refined_pixels_take_the_values_at_adaptive_spp_and_the_others_those_at_spp(scene, plain):
    """A refined pixel's entries are those of the transport at 16 samples (an edge: all of them; a shadow
    edge: where its samples disagreed, else those at 4), the others' those at 4; its samples are the 16."""
    adaptive = build_transport(scene, N, 4, cache=False, adaptive_spp=16)
    assert 0 < adaptive.refined_share < 1
    fine, coarse = adaptive.refined, ~adaptive.refined
    T16 = plain[16].T[_rows_at(plain[16], adaptive.pixel_index[fine])]
    T4 = plain[4].T[_rows_at(plain[4], adaptive.pixel_index[coarse])]
    np.testing.assert_allclose(adaptive.T[coarse], T4, rtol=1e-6, atol=1e-7)
    as_fine = np.isclose(adaptive.T[fine], T16, rtol=1e-6, atol=1e-7)
    seen = np.isin(adaptive.pixel_index[fine], plain[4].pixel_index)  # pixels some of whose 4 samples hit
    as_coarse = np.zeros_like(as_fine)
    as_coarse[seen] = np.isclose(
        adaptive.T[fine][seen], plain[4].T[_rows_at(plain[4], adaptive.pixel_index[fine][seen])]
    )
    assert np.all(as_fine | as_coarse) and as_fine.mean() > 0.9 and as_fine[~seen].all()
    images = adaptive.source_images(adaptive.omega)
    np.testing.assert_allclose(images[fine], T16, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(images[coarse], T4, rtol=1e-6, atol=1e-7)


def _rows_at(ref, pixels):
    """Rows of transport ``ref`` of the flat ``pixels`` (all of them among its geometry pixels)."""
    at = np.searchsorted(ref.pixel_index, pixels)
    assert np.array_equal(ref.pixel_index[at], pixels)
    return at


def test_silhouettes_and_shadow_boundaries_are_refined_and_flat_lit_ground_is_not():
    """One light (N = 1): pixels whose 2 × 2 samples see part of the box, or part of its shadow, are
    refined; ground that all its samples and its neighbours' see lit (or shadowed) alike is not."""
    scene = box_scene(40, 40)
    omega = [[0.5, 0.3, 0.8]]
    coarse = build_transport(scene, omega=omega, spp=4, cache=False)
    adaptive = build_transport(scene, omega=omega, spp=4, cache=False, adaptive_spp=16)
    refined = np.zeros(40 * 40, dtype=bool)
    refined[adaptive.pixel_index[adaptive.refined]] = True

    tracer, pixel_index, _, samples = primary_samples(scene, 4, shading=True)
    on_box = (samples["face"] >= len(scene.objects[0].mesh.faces)).reshape(-1, 4)
    silhouette = pixel_index[on_box.any(axis=1) & ~on_box.all(axis=1)]
    assert len(silhouette) > 10 and refined[silhouette].all()
    fine = build_transport(scene, omega=omega, spp=16, cache=False)  # one direction: refined rows are all at 16
    rows = adaptive.refined
    np.testing.assert_allclose(adaptive.T[rows], fine.T[_rows_at(fine, adaptive.pixel_index[rows])], rtol=1e-6)

    lit = RHO / np.pi * np.float32(0.8) / np.linalg.norm(omega)  # an unoccluded ground pixel, ρ/π cos θ
    value = np.zeros(40 * 40)
    value[coarse.pixel_index] = coarse.T[:, 0]
    ground = np.zeros(40 * 40, dtype=bool)
    ground[pixel_index[~on_box.any(axis=1)]] = True
    penumbra = ground & (value > 0.01 * lit) & (value < 0.99 * lit)
    assert penumbra.sum() > 10 and refined[penumbra].all()

    # the pixel and its 8 neighbours all on the ground, and all lit or all in shadow alike
    grid, on_ground = value.reshape(40, 40), ground.reshape(40, 40)
    calm = np.zeros((40, 40), dtype=bool)
    for level in (0.0, lit):
        same = np.ones((38, 38), dtype=bool)
        for dy in (-1, 0, 1):
            for dx in (-1, 0, 1):
                near = (slice(1 + dy, 39 + dy), slice(1 + dx, 39 + dx))
                same &= on_ground[near] & np.isclose(grid[near], level, rtol=1e-4, atol=1e-7)
        calm[1:-1, 1:-1] |= same
    assert calm.sum() > 400 and not refined[calm.ravel()].any()


def test_subsets_trace_each_pixel_with_its_own_samples(scene):
    adaptive = build_transport(scene, N, 4, cache=False, adaptive_spp=16)
    rows = np.arange(0, adaptive.n_pixels, 3)
    w = np.linspace(0.5, 2.0, len(rows))
    sub = adaptive.subset(rows, w)
    assert np.array_equal(sub.refined, adaptive.refined[rows])
    expected = adaptive.source_images(adaptive.omega[3:5])[rows] * np.sqrt(w)[:, None].astype(np.float32)
    np.testing.assert_allclose(sub.source_images(adaptive.omega[3:5]), expected, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(sub.albedo, adaptive.albedo[rows] * np.sqrt(w)[:, None], rtol=1e-6)


def test_interreflections_gather_from_the_refined_samples(scene):
    from sparselight.transport import BounceSettings

    settings = BounceSettings(pixel_rays=16, cache_rays=16, cache_points=512)
    every = build_transport(
        scene, N, 4, cache=False, bounces=2, bounce_settings=settings, adaptive_spp=16, adaptive_tolerance=0.0
    )
    fine = build_transport(scene, N, 16, cache=False, bounces=2, bounce_settings=settings)
    np.testing.assert_allclose(every.T, fine.T, rtol=1e-5, atol=1e-7)
    assert every.bounces == 2 and every.refined.all()


def test_sample_faces_follow_each_pixels_own_sample_count(scene):
    counts = np.array([4, 16, 16, 4, 9])
    pixel_index = np.array([300, 301, 340, 341, 400])
    faces = _sample_faces(scene, counts, pixel_index)
    expected = []
    for spp, pixel in zip(counts, pixel_index):
        _, _, _, s = primary_samples(scene, int(spp), shading=True, pixels=[pixel])
        expected.append(s["face"])
    assert np.array_equal(faces, np.concatenate(expected))


def test_cache_keys_differ_and_an_adaptive_entry_round_trips(scene, tmp_path):
    plain = build_transport(scene, N, 4, cache=tmp_path)
    first = build_transport(scene, N, 4, cache=tmp_path, adaptive_spp=16)
    build_transport(scene, N, 4, cache=tmp_path, adaptive_spp=16, adaptive_tolerance=2.0)
    build_transport(scene, N, 4, cache=tmp_path, adaptive_spp=9)
    assert len(list(tmp_path.glob("*.npz"))) == 4
    again = build_transport(scene, N, 4, cache=tmp_path, adaptive_spp=16)
    assert again.timings.get("cached") and not plain.refined.any()
    assert again.adaptive_spp == 16 and np.array_equal(again.refined, first.refined)
    assert np.array_equal(again.T, first.T) and np.array_equal(again.albedo, first.albedo)
    described = [desc for _, desc in transport_cache.list_entries(tmp_path)[0]]
    assert sum("adaptive_spp=16" in d for d in described) == 2 and sum("adaptive_spp=9" in d for d in described) == 1
    same = build_transport(scene, N, 4, cache=tmp_path, adaptive_spp=4)  # as many samples: no refinement
    assert same.timings.get("cached") and same.adaptive_spp is None


@pytest.mark.parametrize(
    "adaptive_spp, tolerance, match",
    [(3, 1.0, "adaptive_spp must be a square"), (1, 1.0, "at least spp"), (16, -1.0, ">= 0"), (16, np.nan, ">= 0")],
)
def test_bad_adaptive_parameters(scene, adaptive_spp, tolerance, match):
    with pytest.raises(InputError, match=match):
        build_transport(scene, N, 4, cache=False, adaptive_spp=adaptive_spp, adaptive_tolerance=tolerance)
