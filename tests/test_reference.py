"""Mitsuba 3 as the reference renderer: conventions (camera, directional, envmap) against closed forms.

Tests that render need the mitsuba extra (``-m mitsuba`` selects them); the conversions that are
plain NumPy run everywhere. Tolerances are stated where measured (2 cores, llvm_ad_rgb, Mitsuba 3.9).
"""

import sys

import numpy as np
import pytest
import trimesh

from sparselight import reference as ref
from sparselight.camera import Camera
from sparselight.envmap import envmap_to_weights
from sparselight.errors import InputError
from sparselight.lighting import Lighting
from sparselight.scene import Scene, SceneObject, builtin_scene
from sparselight.sphere import equirect_directions, equirect_solid_angle, real_sh
from sparselight.transport import build_transport, object_coverage

mitsuba = pytest.mark.mitsuba


# -- scenes ------------------------------------------------------------------------------------------


def _quad(half):
    return trimesh.Trimesh(
        [[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], [[0, 1, 2], [0, 2, 3]]
    )


def _plane_scene(albedo=0.8, camera=None, half=50.0):
    """A horizontal plane that fills the view: unoccluded, n = +z."""
    camera = camera or Camera.look_at([0.5, -2.0, 5.0], [0.0, 0.0, 0.0], fov_y=30, width=32, height=32)
    return Scene(
        [SceneObject("ground", _quad(half), np.broadcast_to(np.asarray(albedo, float), (3,)).copy())], camera, "plane"
    )


def _box_scene():
    """A box on a plane, seen from above at an angle, non-square image: silhouettes and a cast shadow."""
    box = trimesh.creation.box((0.6, 0.6, 1.5))
    box.apply_translation([0.2, 0.1, 0.75])
    camera = Camera.look_at([3.5, -4.0, 3.5], [0.0, 0.0, 0.4], fov_y=45, width=48, height=40)
    objects = [SceneObject("ground", _quad(4.0), np.full(3, 0.8)), SceneObject("box", box, np.full(3, 0.6))]
    return Scene(objects, camera, "box-on-plane")


def _rms255(image, truth, pixel_index):
    """DESIGN.md §1 RMS over the geometry pixels, on the scale where the truth's maximum there is 255."""
    a = np.asarray(image, np.float64).reshape(-1, *np.shape(image)[2:])[pixel_index]
    b = np.asarray(truth, np.float64).reshape(-1, *np.shape(truth)[2:])[pixel_index]
    return float(np.sqrt(np.mean((a - b) ** 2)) * 255.0 / b.max())


@pytest.fixture(scope="module")
def variant():
    return ref.mitsuba_variant()


# -- conventions, no renderer needed ------------------------------------------------------------------


def test_mitsuba_direction_is_the_direction_light_travels():
    omega = np.array([[0.0, 0.6, 0.8], [0.36, 0.48, 0.8]])
    np.testing.assert_array_equal(ref.mitsuba_direction(omega), -omega)
    np.testing.assert_array_equal(ref.mitsuba_direction(omega[0]), -omega[0])


def test_sensor_maps_opencv_axes():
    cam = Camera.look_at([1.0, -3.0, 2.0], [0.0, 0.0, 0.5], fov_y=35, width=40, height=30)
    plugin, M, params = ref.mitsuba_sensor(cam)
    assert plugin == "perspective"
    np.testing.assert_allclose(M[:3, 3], cam.center)
    # Mitsuba camera +z is our forward, +y our up (−y_cv), +x our left (−x_cv).
    np.testing.assert_allclose(M[:3, 2], cam.R[2], atol=1e-12)
    np.testing.assert_allclose(M[:3, 1], -cam.R[1], atol=1e-12)
    np.testing.assert_allclose(M[:3, 0], -cam.R[0], atol=1e-12)
    assert params["fov_axis"] == "y" and params["fov"] == pytest.approx(35.0)
    assert params["principal_point_offset_x"] == 0.0 and params["principal_point_offset_y"] == 0.0


def _k_camera(base, ratio=1.0, offset=(0.0, 0.0)):
    """``base`` with f_x scaled by ``ratio`` and the principal point moved by ``offset`` pixels."""
    K = base.K.copy()
    K[0, 0] *= ratio
    K[0, 2] += offset[0]
    K[1, 2] += offset[1]
    return Camera(K, base.R, base.t, base.width, base.height)


def test_sensor_for_non_square_pixels_is_the_pinhole_plugin():
    """f_x ≠ f_y (the issue's calibrated camera: 3772.08 vs 3759.01) goes to the K pinhole, OpenCV axes."""
    base = Camera.look_at([1.0, -3.0, 2.0], [0.0, 0.0, 0.5], width=4000, height=3000)
    K = np.array([[3772.08, 0.0, 2011.3], [0.0, 3759.01, 1490.7], [0.0, 0.0, 1.0]])
    cam = Camera(K, base.R, base.t, 4000, 3000)
    plugin, M, params = ref.mitsuba_sensor(cam)
    assert plugin == ref.PINHOLE_SENSOR
    np.testing.assert_allclose(M[:3, :3], cam.R.T, atol=1e-15)
    np.testing.assert_allclose(M[:3, 3], cam.center)
    np.testing.assert_array_equal(M[3], [0, 0, 0, 1])
    assert params == {"fx": 3772.08, "fy": 3759.01, "cx": 2011.3, "cy": 1490.7}
    assert ref.mitsuba_sensor(_k_camera(base, 1 + 1e-7))[0] == "perspective"  # square within 1e-6


def _sphere_quadrature(n):
    theta = (np.arange(n) + 0.5) / n * np.pi
    phi = (np.arange(2 * n) + 0.5) / (2 * n) * 2 * np.pi
    th, ph = np.meshgrid(theta, phi, indexing="ij")
    omega = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
    return omega, (np.sin(th) * (np.pi / n) ** 2).ravel()


@pytest.mark.parametrize("supersample", [1, 2, 3])
def test_envmap_resampling_preserves_power(supersample):
    rng = np.random.default_rng(1)
    h = 12
    env = rng.random((h, 2 * h, 3))
    bitmap = ref.envmap_to_mitsuba(env, supersample)
    assert bitmap.shape == (supersample * h + 1, supersample * 2 * h, 3) and bitmap.dtype == np.float32
    assert bitmap.min() >= 0.0  # a non-negative map stays non-negative, exactly
    upper = equirect_directions(2 * h, h)[:, 0, 2] > 0
    power = np.einsum("rcn,r->n", env[upper], equirect_solid_angle(2 * h, h)[upper])
    omega, weight = _sphere_quadrature(400)
    power_mitsuba = weight @ ref._mitsuba_envmap_eval(bitmap, omega)
    np.testing.assert_allclose(power_mitsuba, power, rtol=3e-5)  # the quadrature's own error: 5e-6 measured


def test_envmap_resampling_keeps_a_texel_in_place():
    """One texel's radiance stays centred on the texel's direction (NumPy model of Mitsuba's lookup)."""
    h, r, c = 16, 4, 11
    env = np.zeros((h, 2 * h))
    env[r, c] = 1.0
    bitmap = ref.envmap_to_mitsuba(env, 3)
    omega, weight = _sphere_quadrature(400)
    L = ref._mitsuba_envmap_eval(bitmap, omega)[:, 0]
    centroid = (weight * L) @ omega
    centroid /= np.linalg.norm(centroid)
    texel = equirect_directions(2 * h, h)[r, c]
    # the texel is 11° wide; its solid-angle centroid sits < 0.2° off its centre direction
    assert np.degrees(np.arccos(np.clip(centroid @ texel, -1, 1))) < 0.5
    assert np.all(L[omega[:, 2] < -np.sin(np.pi / (3 * h)) - 1e-9] == 0)  # nothing far below the horizon


def test_envmap_resampling_zeroes_the_lower_hemisphere():
    h = 8
    env = np.zeros((h, 2 * h, 3))
    env[h // 2 :] = 5.0  # light only below the horizon
    assert not np.any(ref.envmap_to_mitsuba(env, 2))


def test_missing_mitsuba_raises_import_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "mitsuba", None)
    with pytest.raises(ImportError, match=r"pip install sparselight\[mitsuba\]"):
        ref._import_mitsuba()


def test_variant_choice():
    available = {"scalar_rgb", "llvm_ad_rgb", "llvm_rgb", "scalar_spectral"}
    assert ref._choose_variant(available, "", lambda v: True) == "llvm_ad_rgb"
    assert ref._choose_variant(available, "", lambda v: v == "llvm_rgb") == "llvm_rgb"
    assert (
        ref._choose_variant(available, "scalar_rgb", lambda v: pytest.fail("forced variants are not probed"))
        == "scalar_rgb"
    )
    with pytest.warns(RuntimeWarning, match="scalar_rgb"):
        assert ref._choose_variant(available, "", lambda v: False) == "scalar_rgb"
    for bad in ("scalar_spectral", "cuda_nonexistent_rgb"):
        with pytest.raises(InputError, match="RGB variant"):
            ref._choose_variant(available, bad, lambda v: True)


def test_spp_validation():
    with pytest.raises(InputError, match="power of 4"):
        ref._check_spp(100, "ldsampler")
    ref._check_spp(100, "independent")
    assert ref._passes(4096, 128 * 128, "ldsampler") == [256] * 16
    assert sum(ref._passes(1000, 128 * 128, "independent")) == 1000


# -- Mitsuba renders -----------------------------------------------------------------------------------


@mitsuba
def test_probe_rejects_a_broken_variant(variant):
    assert not ref._probe_variant("no_such_variant")
    assert variant.endswith("_rgb")
    assert ref.mitsuba_variant() == variant  # decided once per process


@mitsuba
@pytest.mark.parametrize("ratio", [1.0, 1.01, 1.2])
@pytest.mark.parametrize("offset", [(0.0, 0.0), (3.0, -2.0)])
def test_camera_agreement_positions(variant, offset, ratio):
    """Mitsuba's mean hit position in each pixel projects (with our Camera) onto that pixel's centre.

    ``ratio`` = f_x / f_y: 1 is Mitsuba's ``perspective`` sensor, else the K pinhole plugin.
    """
    base = Camera.look_at([0.5, -2.0, 3.0], [0.0, 0.0, 0.0], fov_y=40, width=40, height=24)
    cam = _k_camera(base, ratio, offset)  # an off-centre principal point, non-square pixels
    positions = ref.render_mitsuba_positions(_plane_scene(camera=cam), spp=256)
    uv, depth = cam.project(positions.reshape(-1, 3))
    rows, cols = np.mgrid[: cam.height, : cam.width]
    err = uv - np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], axis=1)
    assert np.all(depth > 0)
    # measured max 0.07 px with either sensor (256 random samples per pixel); the square sensor on
    # the ratio-1.01 camera would be off by up to 0.2 px at the image's edge, on the 1.2 one by 4 px
    assert np.abs(err).max() < 0.15


def _interior(coverage):
    """(H, W) bool: pixels whose 3 × 3 neighbourhood is wholly covered or wholly empty (away from edges)."""

    def everywhere(m):
        pad = np.pad(m, 1, mode="edge")
        return np.all([pad[i : i + m.shape[0], j : j + m.shape[1]] for i in range(3) for j in range(3)], axis=0)

    return everywhere(coverage == 1) | everywhere(coverage == 0)


@mitsuba
@pytest.mark.parametrize("ratio", [1.01, 1.2])
def test_non_square_camera_agrees_with_the_transport(variant, ratio):
    """A builtin scene through a K camera with f_x = ratio · f_y and an off-centre principal point:
    Mitsuba and our transport give the same image of a directional light and the same geometry mask."""
    teacup = builtin_scene("teacup", width=48, height=40)
    cam = _k_camera(teacup.camera, ratio, (3.3, -2.1))
    scene = teacup.with_camera(cam)
    omega = np.array([0.45, -0.3, 0.84]) / np.linalg.norm([0.45, -0.3, 0.84])
    transport = build_transport(scene, omega=omega[None], spp=16, cache=False)
    ours = Lighting(np.zeros((1, 0)), omega[None], np.array([[2.0]])).render_on_grid(transport)
    image = ref.render_mitsuba(scene, sources=[(omega, 2.0)], spp=256).mean(axis=2)
    mitsuba_px = image.ravel()[transport.pixel_index]
    # measured RMS 2.73 (1.01) and 2.79 (1.2), the anti-aliasing floor of 4 × 4 strata (2.38 with
    # square pixels, 2.77 at 1024 spp); the square-pixel camera f_x = f_y instead: 6.3 and 49.7
    assert _rms255(ours, mitsuba_px, slice(None)) < 4.0
    assert mitsuba_px.mean() == pytest.approx(ours.mean(), rel=3e-3)  # measured 2e-4

    # The silhouettes, on the objects without the ground plane: the alpha of Mitsuba's path
    # integrator (box filter) is the share of samples that hit geometry.
    objects = Scene([o for o in teacup.objects if o.name != "ground"], cam, "teacup-objects")
    doc = ref.mitsuba_scene_dict(objects, spp=256)
    doc["sensor"]["film"]["pixel_format"] = "rgba"
    alpha = ref._render_dict(doc, 256, 0)[..., 3]
    coverage = object_coverage(objects, 16).sum(axis=2)
    interior = _interior(coverage)
    assert interior.sum() > 0.75 * interior.size
    np.testing.assert_array_equal(alpha[interior], coverage[interior])  # 0 or 1 exactly, pixel by pixel
    mask = build_transport(objects, omega=omega[None], spp=16, cache=False).mask
    np.testing.assert_array_equal((alpha > 0)[interior], mask[interior])
    # along the edges: measured RMS 0.0085 (1.01) and 0.0090 (1.2); f_x = f_y instead: 0.026 and 0.25
    assert np.sqrt(np.mean((alpha - coverage) ** 2)) < 0.015


@mitsuba
def test_camera_agreement_silhouette_and_shadow(variant):
    """Box on a plane under a directional light: same silhouette and shadow, to the pixel."""
    scene = _box_scene()
    transport = build_transport(scene, 200, 16, cache=False)
    k = int(np.argmin(np.abs(transport.omega[:, 2] - 0.6) + np.abs(transport.omega[:, 0] - 0.5)))
    image = ref.render_mitsuba(scene, sources=[(transport.omega[k], 1.0)], spp=1024)
    ours = transport.to_image(transport.T[:, k])
    diff = np.abs(image[..., 0] - ours)
    # measured: max 4.3 % of the maximum (anti-aliasing, 4×4 strata vs 1024 samples); a 1-pixel
    # offset of the principal point gives 38 %.
    assert diff.max() < 0.12 * image.max()
    assert _rms255(ours, image[..., 0], transport.pixel_index) < 2.5  # measured 1.24


@mitsuba
def test_plane_under_directional_light_closed_form(variant):
    albedo = np.array([0.8, 0.5, 0.2])
    scene = _plane_scene(albedo)
    transport = build_transport(scene, 64, 1, cache=False)
    assert transport.n_pixels == 32 * 32
    k = 17
    omega, irradiance = transport.omega[k], 2.5
    image = ref.render_mitsuba(scene, sources=[(omega, irradiance)], spp=4)
    closed = albedo / np.pi * omega[2] * irradiance  # ρ/π · cos θ · E
    np.testing.assert_allclose(image, np.broadcast_to(closed, image.shape), rtol=1e-5)  # measured 1e-7
    gray = transport.to_image(transport.T[:, k] * irradiance)
    np.testing.assert_allclose(image.mean(axis=2), gray, rtol=1e-5)
    # a source below the horizon is dropped, as in our model
    assert not np.any(ref.render_mitsuba(scene, sources=[(-omega, irradiance)], spp=1))


@mitsuba
def test_negative_envmap_is_refused(variant):
    env = np.ones((8, 16, 3))
    env[2, 3, 1] = -0.5
    with pytest.raises(InputError, match="negative radiance"):
        ref.mitsuba_scene_dict(_plane_scene(), envmap=env)


@mitsuba
def test_uniform_envmap_lights_a_plane_with_albedo_times_radiance(variant):
    radiance, albedo = 1.7, 0.6
    env = np.full((32, 64, 3), radiance)
    image = ref.render_mitsuba(_plane_scene(albedo), envmap=env, spp=256, envmap_supersample=4)
    # ρ/π · ∫ L cos θ dω = ρ L. The resampling's horizon blur costs 1e-4 here (analytic); measured
    # image mean within 1e-4 and per-pixel within 0.6 % (noise).
    assert image.mean() == pytest.approx(albedo * radiance, rel=2e-3)
    np.testing.assert_allclose(image, albedo * radiance, rtol=2e-2)


@mitsuba
def test_one_texel_envmap_equals_directional_light(variant):
    """All radiance L in one sky texel lights like a directional source of irradiance L·Ω_texel."""
    h, r, c, L = 32, 6, 13, 50.0
    env = np.zeros((h, 2 * h, 3))
    env[r, c] = L
    direction = equirect_directions(2 * h, h)[r, c]
    irradiance = L * equirect_solid_angle(2 * h, h)[r]
    scene = _box_scene()
    from_env = ref.render_mitsuba(scene, envmap=env, spp=256, envmap_supersample=4)
    from_source = ref.render_mitsuba(scene, sources=[(direction, irradiance)], spp=256)
    # measured: means agree to 0.16 %, RMS 2.6 (255 scale) from the 5.6°-wide texel's soft shadow edge
    assert from_env.mean() == pytest.approx(from_source.mean(), rel=1e-2)
    mask = from_source[..., 0] > 0
    assert _rms255(from_env[..., 0], from_source[..., 0], np.flatnonzero(mask)) < 5.0

    # Our transport: envmap_to_weights puts the texel's power L·Ω on its direction exactly.
    others = np.array([[0.0, 0.0, 1.0], [0.6, 0.0, 0.8], [0.0, -0.6, 0.8]])
    transport = build_transport(scene, omega=np.vstack([direction, others]), spp=16, cache=False)
    weights = envmap_to_weights(env[..., 0], transport.omega)
    np.testing.assert_allclose(weights[:, 0], [irradiance, 0, 0, 0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(transport.render_weights(weights[:, 0]), irradiance * transport.T[:, 0], rtol=1e-6)
    # and agrees with Mitsuba's directional render to the anti-aliasing floor of 4×4 strata (measured RMS 2.2;
    # 6.9 with 2×2)
    assert (
        _rms255(transport.to_image(transport.render_weights(weights[:, 0])), from_source[..., 0], transport.pixel_index)
        < 5.0
    )


@mitsuba
def test_render_lighting_splits_negative_sh(variant):
    """SH radiance negative in places is rendered as positive minus negative part; sources ride along."""
    albedo = 0.7
    scene = _plane_scene(albedo)
    sh = np.zeros((1, 9))
    sh[0, 0] = 2.0  # constant radiance 2 Y_00 = 1/√π
    sh[0, 3] = 3.0  # Y_1,1 ∝ x: negative for x < 0, integrates to 0 against cos θ on a horizontal plane
    omega = np.array([0.0, 0.6, 0.8])
    lighting = Lighting(sh, omega[None], np.array([[1.5]]))
    assert np.any(Lighting(sh, np.zeros((0, 3)), np.zeros((0, 1))).to_envmap(64) < 0)
    image = ref.render_mitsuba_lighting(scene, lighting, envmap_width=64, spp=256, envmap_supersample=4)
    y00 = real_sh(0, np.array([[0.0, 0.0, 1.0]]))[0, 0]
    closed = albedo * 2.0 * y00 + albedo / np.pi * omega[2] * 1.5
    assert image.mean() == pytest.approx(closed, rel=3e-3)  # measured 4e-4
    transport = build_transport(scene, 977, 1, cache=False)
    on_grid = lighting.render_on_grid(transport)
    assert on_grid.mean() == pytest.approx(closed, rel=2e-2)  # the 977-direction quadrature of the SH terms
    ours = lighting.render(scene)  # the SH part integrated per shading point: measured 1e-4
    assert ours.mean() == pytest.approx(closed, rel=1e-3)
