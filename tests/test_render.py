"""Rendering a Lighting without the fitting grid (sparselight.render): closed forms, the transport, Mitsuba.

The sky estimator is checked for bias on surfaces whose irradiance has a closed form: its mean over
seeds must land within 4 standard errors of it (plus float32 rounding, 1e-5 relative).
"""

import numpy as np
import pytest
import trimesh

from conftest import RHO, box_scene, plane_mesh
from sparselight import render
from sparselight.camera import Camera
from sparselight.errors import InputError
from sparselight.lighting import Lighting
from sparselight.metrics import rms255
from sparselight.render import QUALITY, _sh_radiance, render_lighting
from sparselight.scene import Scene, SceneObject
from sparselight.sphere import _legendre_norm, real_sh
from sparselight.transport import build_transport, object_coverage

SEEDS = 8
Y00 = 1.0 / np.sqrt(4.0 * np.pi)


def plane_scene(tilt_deg=0.0, size=24):
    """A large plane through the origin with normal (sin α, 0, cos α), seen from its front: nothing occludes its sky."""
    a = np.radians(tilt_deg)
    mesh = plane_mesh(200.0)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(a, [0.0, 1.0, 0.0]))
    normal = np.array([np.sin(a), 0.0, np.cos(a)])
    cam = Camera.look_at(6.0 * normal + [0.0, -1.5, 0.5], [0.0, 0.0, 0.0], fov_y=40, width=size, height=size)
    return Scene([SceneObject("plane", mesh, np.full(3, RHO))], cam, f"plane{tilt_deg:g}")


def sky(coefficients):
    return Lighting(np.atleast_2d(coefficients), np.zeros((0, 3)), np.zeros((0, 1)))


def test_constant_sky_on_an_unoccluded_horizontal_plane_is_exact():
    scene = plane_scene(0.0)
    c = 2.0
    for seed in (0, 1):
        image = render_lighting(scene, sky([c]), quality="draft", seed=seed)
        # ρ/π · E with E = π L₀ and L₀ = c Y₀₀
        np.testing.assert_allclose(image, RHO / np.pi * np.pi * c * Y00, rtol=1e-5)


def test_constant_sky_on_a_tilted_plane_is_exact():
    # A plane tilted by α sees the sky over the part of its hemisphere above the horizon:
    # E = L₀ π (1 + cos α)/2, the sky view factor (the horizon cuts every shading point's hemisphere).
    for tilt in (30.0, 60.0, 90.0, 120.0):
        image = render_lighting(plane_scene(tilt), sky([1.0]), quality="draft")
        np.testing.assert_allclose(image, RHO * Y00 * (1.0 + np.cos(np.radians(tilt))) / 2.0, rtol=1e-5)


def test_zonal_sky_on_a_horizontal_plane_is_exact():
    # On n = +z, E = ∫_{H⁺} L cos θ dω: azimuthal terms vanish and Y_l0 = K_l P_l(cos θ) gives
    # E = 2π Σ_l sh_l0 K_l ∫₀¹ P_l(μ) μ dμ, with ∫ μ = 1/2, ∫ μ² = 1/3, ∫ (3μ² − 1)μ/2 = 1/8.
    rng = np.random.default_rng(7)
    sh = 0.2 * rng.normal(size=9)
    sh[0] = 3.0
    K = _legendre_norm(2)[:, 0]
    exact = RHO / np.pi * 2 * np.pi * (sh[0] * K[0] / 2 + sh[2] * K[1] / 3 + sh[6] * K[2] / 8)
    np.testing.assert_allclose(render_lighting(plane_scene(0.0), sky(sh), quality="draft"), exact, rtol=1e-5)


def polygon_irradiance(x, n, vertices):
    """Irradiance at x (normal n) from a polygon of unit radiance (Lambert's formula: ½ Σ θ_i n·Γ_i)."""
    v = vertices - x
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    total = 0.0
    for a, b in zip(v, np.roll(v, -1, axis=0)):
        cross = np.cross(a, b)
        total += np.arccos(np.clip(a @ b, -1.0, 1.0)) * (n @ cross) / np.linalg.norm(cross)
    return abs(total) / 2.0


def test_sky_blocked_by_a_wall_is_unbiased():
    # Ground beside a 2 m wall under a constant sky: E(x) = L₀ (π − Φ(x)), Φ the wall's irradiance at
    # unit radiance (Lambert's polygon formula). The rays toward the wall are the estimator's random
    # part: the mean over seeds must land within 4 standard errors of the closed form.
    wall_corners = np.array([[1.0, -3.0, 0.0], [1.0, 3.0, 0.0], [1.0, 3.0, 2.0], [1.0, -3.0, 2.0]])
    wall = trimesh.Trimesh(wall_corners, [[0, 1, 2], [0, 2, 3]])
    cam = Camera.look_at([-4.0, -1.5, 3.0], [0.0, 0.0, 0.0], fov_y=45, width=32, height=32)
    objects = [SceneObject("ground", plane_mesh(200.0), np.full(3, RHO)), SceneObject("wall", wall, np.full(3, RHO))]
    scene = Scene(objects, cam, "wall")
    spp = QUALITY["draft"]["spp"]
    cover = object_coverage(scene, QUALITY["draft"]["edge_spp"])
    near_wall = np.zeros(cover.shape[:2], dtype=bool)
    for dr in (-2, -1, 0, 1, 2):
        for dc in (-2, -1, 0, 1, 2):
            near_wall |= np.roll(np.roll(cover[..., 1] > 0, dr, axis=0), dc, axis=1)
    pixels = np.flatnonzero((cover[..., 0] == 1.0) & ~near_wall)
    assert len(pixels) > 200
    eye, dirs = cam.rays(cam.pixel_samples(spp, pixels))
    points = eye - dirs * (eye[2] / dirs[:, 2])[:, None]  # on z = 0
    points[:, 2] = 1e-5 * scene.diagonal  # where the shading point sits (transport._embree._RAY_OFFSET)
    up = np.array([0.0, 0.0, 1.0])
    E = np.array([np.pi - polygon_irradiance(p, up, wall_corners) for p in points]).reshape(-1, spp).mean(axis=1)
    exact = float(np.mean(RHO / np.pi * Y00 * E))  # L₀ = Y₀₀ for sh = [1]
    blocked = float(np.mean(RHO / np.pi * Y00 * (np.pi - E)))
    assert blocked > 0.05 * exact
    means = np.array(
        [render_lighting(scene, sky([1.0]), quality="draft", seed=s).ravel()[pixels].mean() for s in range(SEEDS)]
    )
    err = means.std(ddof=1) / np.sqrt(SEEDS)
    assert np.ptp(means) > 0  # the estimator is random here
    assert abs(means.mean() - exact) <= 4.0 * err + 1e-5 * exact


def test_a_directional_source_matches_the_transport_source_image():
    # Each pixel is the transport's source image at the preset's spp, or at its edge_spp where the
    # pixel's samples disagree; the pixels where the two differ much (silhouettes, the shadow's
    # edge) are the refined ones.
    scene = box_scene()
    omega = np.array([0.3, -0.5, 0.8])
    omega /= np.linalg.norm(omega)
    lighting = Lighting(np.zeros((1, 0)), omega[None], [[2.5]])
    coarse, fine = (build_transport(scene, 50, QUALITY["draft"][k], cache=False) for k in ("spp", "edge_spp"))
    lo, hi = (tr.to_image(2.5 * tr.source_images(omega[None])[:, 0]) for tr in (coarse, fine))
    image = render_lighting(scene, lighting, quality="draft")
    assert image.shape == (40, 40) and image.dtype == np.float32
    as_lo, as_hi = np.isclose(image, lo, rtol=1e-5, atol=1e-7), np.isclose(image, hi, rtol=1e-5, atol=1e-7)
    assert np.all(as_lo | as_hi)
    refined = as_hi & ~as_lo
    assert 0.005 < refined.mean() < 0.5
    aliased = np.abs(hi - lo) > 0.05 * hi.max()
    assert aliased.sum() > 20 and refined[aliased].mean() > 0.9
    below = Lighting(np.zeros((1, 0)), [[0.0, 0.6, -0.8]], [[5.0]])  # light below the horizon is ignored
    assert not np.any(render_lighting(scene, below, quality="draft"))


def test_refined_pixels_trace_only_the_sources_whose_shadow_crosses_them(monkeypatch):
    # Five sources, all traced exactly. A refined pixel traces again only the sources whose
    # visibility its base samples or its neighbours' disagree on, and keeps the others'; where that
    # holds, every pixel is still the transport's image at spp or at edge_spp, to float32 rounding.
    scene = box_scene(64, 64)
    directions = np.array([[0.3, -0.5, 0.8], [0.35, -0.45, 0.8], [-0.6, 0.2, 0.7], [0.1, 0.7, 0.6], [-0.2, -0.3, 0.9]])
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    irradiance = np.array([[2.0], [1.0], [0.6], [0.8], [0.4]])
    kept = []
    known_visibility = render._known_visibility

    def spy(*args):
        visible, known = known_visibility(*args)
        kept.append(np.unpackbits(known, axis=1, count=len(directions)).mean())
        return visible, known

    monkeypatch.setattr(render, "_known_visibility", spy)
    image = render_lighting(scene, Lighting(np.zeros((1, 0)), directions, irradiance), quality="draft")
    lo, hi = (build_transport(scene, 50, QUALITY["draft"][k], cache=False) for k in ("spp", "edge_spp"))
    lo, hi = (tr.to_image(tr.source_images(directions) @ irradiance[:, 0]) for tr in (lo, hi))
    assert 0.3 < kept[0] < 0.95  # many of the refined pixels' sources are not traced again
    as_lo, as_hi = np.isclose(image, lo, rtol=1e-5, atol=1e-6), np.isclose(image, hi, rtol=1e-5, atol=1e-6)
    assert np.all(as_lo | as_hi)
    aliased = np.abs(hi - lo) > 0.05 * hi.max()
    assert aliased.sum() > 20 and (as_hi & ~as_lo)[aliased].mean() > 0.9


def test_a_pixel_refined_for_its_sources_keeps_its_base_sky():
    # Under a sun and a sky, a pixel refined for the sun's shadow alone renders the sun again at
    # edge_spp and keeps the sky of its base samples; one refined for its geometry renders both
    # again. With the same seed the sky-only image has the same sky in every pixel (same samples,
    # same rotations), so the difference is the sun's image at spp or at edge_spp, pixel by pixel.
    scene = box_scene()
    omega = np.array([0.3, -0.5, 0.8])
    omega /= np.linalg.norm(omega)
    coefficients = [0.8 / Y00, 0.1, 0.3, 0.0]
    both = render_lighting(scene, Lighting(np.atleast_2d(coefficients), omega[None], [[2.5]]), quality="draft", seed=3)
    alone = render_lighting(scene, sky(coefficients), quality="draft", seed=3)
    lo, hi = (build_transport(scene, 50, QUALITY["draft"][k], cache=False) for k in ("spp", "edge_spp"))
    lo, hi = (tr.to_image(2.5 * tr.source_images(omega[None])[:, 0]) for tr in (lo, hi))
    sun = both - alone
    tol = 1e-5 * float(both.max())
    as_lo, as_hi = np.isclose(sun, lo, rtol=0, atol=tol), np.isclose(sun, hi, rtol=0, atol=tol)
    assert np.all(as_lo | as_hi)
    assert (as_hi & ~as_lo).mean() > 0.005  # some pixels are refined
    assert np.ptp(alone) > 0  # the sky is not constant over the image


def test_many_sources_are_sampled_without_bias():
    # 200 sources (one of them strong) at draft: the 16 strongest traced exactly, the other 184 by
    # 16 importance-sampled shadow rays per sample. Where the pixel's 4 and 16 samples agree, the
    # mean over seeds is the transport's exact image Σ_k E_k T[:, k] within 4 standard errors.
    scene = box_scene()
    rng = np.random.default_rng(7)
    directions = rng.normal(size=(200, 3))
    directions[:, 2] = np.abs(directions[:, 2]) + 0.2
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    irradiance = rng.uniform(0.005, 0.02, size=(200, 1))
    irradiance[0] = 1.5
    lighting = Lighting(np.zeros((1, 0)), directions, irradiance)
    lo, hi = (build_transport(scene, 50, QUALITY["draft"][k], cache=False) for k in ("spp", "edge_spp"))
    exact_lo, exact_hi = (tr.to_image(tr.source_images(directions) @ irradiance[:, 0]) for tr in (lo, hi))
    images = np.array([render_lighting(scene, lighting, quality="draft", seed=s) for s in range(SEEDS)])
    mean, err = images.mean(axis=0), images.std(axis=0, ddof=1) / np.sqrt(SEEDS)
    smooth = np.abs(exact_hi - exact_lo) < 1e-3 * exact_hi.max()
    sampled = err > 0
    assert smooth.mean() > 0.8 and (smooth & sampled).mean() > 0.5  # the estimate is random there
    gap = np.abs(mean - exact_lo)[smooth]
    assert np.mean(gap <= 4.0 * err[smooth] + 1e-5 * exact_lo.max()) > 0.99
    # over all those pixels together, the mean error is within 4 of its standard errors of zero
    total = (mean - exact_lo)[smooth].sum()
    assert abs(total) <= 4.0 * np.sqrt((err[smooth] ** 2).sum()) + 1e-5 * np.abs(exact_lo[smooth]).sum()


def test_rgb_is_exact_per_sample_albedo():
    # A red box on a gray ground: a white RGB lighting averages, over channels, to the gray one
    # (gray albedo = mean of RGB), and pixels wholly on one object have its colour exactly.
    scene = box_scene()
    red_box = SceneObject("box", scene.objects[1].mesh, np.array([0.9, 0.2, 0.1]))
    red = Scene((scene.objects[0], red_box), scene.camera, "red box")
    omega = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    sh = np.zeros(9)
    sh[0], sh[2] = 1.0, 0.4
    gray = Lighting(sh[None], omega[None], [[2.0]])
    rgb = Lighting(np.repeat(sh[None], 3, axis=0), omega[None], [[2.0, 2.0, 2.0]])
    a, b = render_lighting(red, rgb, quality="draft"), render_lighting(red, gray, quality="draft")
    assert a.shape == (40, 40, 3)
    np.testing.assert_allclose(a.mean(axis=2), b, rtol=1e-5, atol=1e-7)
    cover = object_coverage(red, QUALITY["draft"]["spp"])
    box_only = (cover[..., 1] == 1.0) & (object_coverage(red, QUALITY["draft"]["edge_spp"])[..., 1] == 1.0)
    assert box_only.sum() > 50
    np.testing.assert_allclose(a[box_only], b[box_only][:, None] * np.array([0.9, 0.2, 0.1]) / 0.4, rtol=1e-5)
    mixed = (cover[..., 1] > 0) & (cover[..., 1] < 1)
    tr = build_transport(red, 50, QUALITY["draft"]["spp"], cache=False)
    chroma = tr.to_image(tr.chroma)  # the transport's per-pixel approximation differs exactly there
    assert np.abs(a[mixed] - b[mixed][:, None] * chroma[mixed]).max() > 1e-3 * a.max()


def test_noise_falls_with_quality_and_seeds_are_reproducible():
    scene = box_scene()
    lighting = sky([1.0, 0.0, 0.5, 0.0])
    noise = {}
    for q in ("draft", "default"):
        images = np.array([render_lighting(scene, lighting, quality=q, seed=s) for s in range(3)])
        noise[q] = float(np.sqrt(images.var(axis=0, ddof=1).mean()))
    assert 0 < noise["default"] < 0.7 * noise["draft"]
    np.testing.assert_array_equal(
        render_lighting(scene, lighting, quality="draft", seed=4),
        render_lighting(scene, lighting, quality="draft", seed=4),
    )


def test_lighting_render_is_this_renderer_and_on_grid_stays_in_model(box_transport):
    lighting = sky([1.0, 0.0, 0.5, 0.0])
    scene = box_transport.scene
    np.testing.assert_array_equal(
        lighting.render(box_transport, quality="draft"), render_lighting(scene, lighting, quality="draft")
    )
    np.testing.assert_allclose(
        lighting.render_on_grid(box_transport), box_transport.harmonic_images(1) @ lighting.sh[0]
    )
    with pytest.raises(InputError, match="quality must be one of"):
        lighting.render(scene, quality="best")
    assert not np.any(Lighting(np.zeros((1, 0)), np.zeros((0, 3)), np.zeros((0, 1))).render(scene, quality="draft"))


def test_cartesian_sh_match_real_sh():
    rng = np.random.default_rng(3)
    omega = rng.normal(size=(500, 3))
    omega /= np.linalg.norm(omega, axis=1, keepdims=True)
    for order in (0, 1, 2, 6, 10):
        sh = rng.normal(size=(3, (order + 1) ** 2))
        np.testing.assert_allclose(
            _sh_radiance(order, omega.astype(np.float32), sh),
            real_sh(order, omega) @ sh.T,
            atol=2e-6 * np.abs(sh).sum(),
        )


@pytest.mark.mitsuba
def test_agrees_with_mitsuba_on_a_builtin_scene():
    # Mitsuba renders the same Lighting (sources as directional emitters, the SH part as an envmap).
    pytest.importorskip("mitsuba")
    from sparselight.reference import render_mitsuba_lighting
    from sparselight.scene import builtin_scene

    scene = builtin_scene("couch", 48, 48)
    sun = np.array([0.55, 0.32, 0.77]) / np.linalg.norm([0.55, 0.32, 0.77])
    sh = np.zeros((3, 9))
    sh[:, 0], sh[:, 2] = [1.2, 1.4, 1.8], [0.5, 0.6, 0.8]
    lighting = Lighting(sh, sun[None], [[3.0, 2.8, 2.5]])
    a = render_mitsuba_lighting(scene, lighting, spp=1024, seed=0)
    b = render_mitsuba_lighting(scene, lighting, spp=1024, seed=1)
    truth = 0.5 * (a + b)
    mask = object_coverage(scene, 64).sum(axis=2) > 0
    mitsuba_noise = rms255(truth[mask], truth[mask] + 0.5 * (a - b)[mask])
    ours = rms255(truth[mask], render_lighting(scene, lighting, quality="default")[mask])
    tr = build_transport(scene, 300, 4, cache=False)
    grid = rms255(truth[mask], tr.to_image(lighting.render_on_grid(tr))[mask])
    # measured (48², 2 × 1024 Mitsuba spp): 0.89 against 4.29 through a 300-direction grid, with the
    # reference's own noise 0.66 of it
    assert mitsuba_noise < 1.0
    assert ours < 1.5 and ours < 0.4 * grid
