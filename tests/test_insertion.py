"""Virtual objects inserted into a photo by differential rendering (sparselight.insertion), and the
alpha mattes they need (sparselight.transport.object_coverage), against closed forms."""

import numpy as np
import pytest

from conftest import RHO, plane_mesh
from sparselight.camera import Camera
from sparselight.errors import InputError
from sparselight.insertion import changed_pixels, insert_objects
from sparselight.lighting import Lighting
from sparselight.metrics import rms255
from sparselight.render import QUALITY
from sparselight.scene import Scene, SceneObject
from sparselight.scenes.primitives import sphere
from sparselight.transport import build_transport, object_coverage

SIZE = 64
ELEVATION = np.radians(45.0)
SUN = np.array([np.cos(ELEVATION), 0.0, np.sin(ELEVATION)])  # toward the light, from +x
E = 3.0  # irradiance of the one directional source
CENTER, RADIUS = np.array([0.0, 0.0, 1.0]), 0.5


def ground_scene():
    """A plane seen from straight above (z = 8, 60° field of view): no shadows of its own."""
    cam = Camera.look_at([0, 0, 8], [0, 0, 0], up=[0, 1, 0], fov_y=60, width=SIZE, height=SIZE)
    return Scene([SceneObject("ground", plane_mesh(40.0), np.full(3, RHO))], cam, "ground")


def ball(center=CENTER):
    return SceneObject("ball", sphere(center, RADIUS, subdivisions=4), np.full(3, RHO))


def pixel(scene, point):
    """(row, column) of the pixel that sees a world point."""
    ((u, v),) = scene.camera.project(np.asarray([point], dtype=float))[0]
    return int(v), int(u)


def sphere_shading(scene, rc, spp=4):
    """ρ/π E max(0, n·ω) of the analytic sphere, averaged over the pixel's sub-pixel rays."""
    s = int(np.sqrt(spp))
    offs = (np.arange(s) + 0.5) / s
    uv = np.array([[rc[1] + a, rc[0] + b] for b in offs for a in offs])
    eye, dirs = scene.camera.rays(uv)
    oc = eye - CENTER
    t = -(dirs @ oc) - np.sqrt((dirs @ oc) ** 2 - (oc @ oc - RADIUS**2))  # nearer hit
    n = (eye + t[:, None] * dirs - CENTER) / RADIUS
    return float(np.mean(RHO / np.pi * E * np.maximum(n @ SUN, 0.0)))


SPP = QUALITY["default"]["spp"]  # the renderings' sub-pixel samples


@pytest.fixture(scope="module")
def ground():
    scene = ground_scene()
    lighting = Lighting(np.zeros((1, 0)), SUN[None], [[E]])
    photo = lighting.render(scene)
    return scene, lighting, photo


def test_object_coverage_is_the_projected_area_of_a_sphere():
    scene = ground_scene()
    scene = Scene(scene.objects + (ball(),), scene.camera, "ground+ball")
    cov = object_coverage(scene, spp=16)
    assert cov.shape == (SIZE, SIZE, 2) and np.all(cov >= 0)
    np.testing.assert_allclose(cov.sum(axis=2), 1.0)  # the plane fills the view behind the ball
    # Perspective silhouette of a sphere at distance D: a disc of radius f·tan(asin(r/D)) pixels.
    f = (SIZE / 2) / np.tan(np.radians(30.0))
    D = 8.0 - CENTER[2]
    disc = np.pi * (f * np.tan(np.arcsin(RADIUS / D))) ** 2
    assert cov[..., 1].sum() == pytest.approx(disc, rel=0.03)
    assert cov[pixel(scene, CENTER + [0, 0, RADIUS])][1] == 1.0
    assert cov[0, 0, 1] == 0.0


def test_an_object_that_changes_nothing_leaves_the_photo_as_it_is(ground):
    scene, lighting, photo = ground
    rng = np.random.default_rng(0)
    textured = photo * rng.uniform(0.8, 1.2, photo.shape)  # what the model does not explain stays
    hidden = ball(center=[0.0, 0.0, -50.0])  # under the ground: out of view, shadows nothing above
    out = insert_objects(textured, scene, lighting, [hidden])
    assert np.all(out.alpha == 0.0)
    np.testing.assert_array_equal(out.after, out.before)
    np.testing.assert_allclose(out.composite, textured, rtol=1e-6)


def test_the_inserted_ball_is_lit_and_casts_its_shadow(ground):
    scene, lighting, photo = ground
    residual = 0.02 * E * RHO / np.pi
    out = insert_objects(photo + residual, scene, lighting, [ball()])
    lit = RHO / np.pi * E * SUN[2]  # the plane: ρ/π E cos θ
    np.testing.assert_allclose(out.before, photo)
    # Far from the ball and its shadow: the photo, residual included.
    far = pixel(scene, [1.5, 1.5, 0.0])
    assert out.alpha[far] == 0.0 and out.composite[far] == pytest.approx(lit + residual, rel=1e-5)
    # The shadow of the ball's centre falls at (−h / tan 45°, 0) = (−1, 0): an ellipse of semi-axes
    # r / sin 45° along x and r along y. Inside it, seen beside the ball: no direct light; what
    # remains is the photo's residual.
    umbra = pixel(scene, [-1.25, 0.0, 0.0])
    assert out.alpha[umbra] == 0.0 and out.after[umbra] == 0.0
    assert out.composite[umbra] == pytest.approx(residual, rel=1e-4)
    # On the ball: its rendering, ρ/π E max(0, n·ω) (3%: the facets' normals are not the sphere's).
    top = pixel(scene, CENTER + [0, 0, RADIUS])
    assert out.alpha[top] == 1.0
    assert out.composite[top] == pytest.approx(sphere_shading(scene, top, SPP), rel=0.03)
    side = pixel(scene, CENTER + [0.3, 0.1, 0.0])  # the side toward the light, clear of the silhouette
    assert out.alpha[side] == 1.0 and out.composite[side] == pytest.approx(sphere_shading(scene, side, SPP), rel=0.03)
    assert out.composite.dtype == np.float32 and out.composite.shape == photo.shape


def test_rgb_photo_and_lighting(ground):
    scene, _, _ = ground
    colour = np.array([[1.0, 0.5, 0.25]]) * E
    lighting = Lighting(np.zeros((3, 0)), SUN[None], colour)
    photo = lighting.render(scene)
    out = insert_objects(photo, scene, lighting, [ball()])
    assert out.composite.shape == (SIZE, SIZE, 3) and out.alpha.shape == (SIZE, SIZE)
    top = pixel(scene, CENTER + [0, 0, RADIUS])
    np.testing.assert_allclose(out.composite[top], sphere_shading(scene, top, SPP) * colour[0] / E, rtol=0.03)


def test_bad_input_is_a_clear_error(ground):
    scene, lighting, photo = ground
    with pytest.raises(InputError, match="no virtual objects"):
        insert_objects(photo, scene, lighting, [])
    with pytest.raises(InputError, match="must have shape"):
        insert_objects(photo[:10], scene, lighting, [ball()])
    with pytest.raises(InputError, match="negative"):
        insert_objects(photo - 1.0, scene, lighting, [ball()])
    with pytest.raises(InputError, match="NaN"):
        insert_objects(np.full_like(photo, np.nan), scene, lighting, [ball()])
    with pytest.raises(InputError, match="channel"):
        insert_objects(np.repeat(photo[..., None], 3, axis=2), scene, lighting, [ball()])
    with pytest.raises(InputError, match="quality"):
        insert_objects(photo, scene, lighting, [ball()], quality="best")


@pytest.mark.mitsuba
def test_insertion_agrees_with_mitsuba_rendering_the_scene_with_the_ball():
    # The photo and the truth (the scene with the ball) are Mitsuba renders with the same seed, so
    # pixels the ball does not change carry the same noise; the lighting is recovered from the photo.
    from sparselight.envmap import bundled_probe
    from sparselight.methods import get_method
    from sparselight.reference import render_mitsuba
    from sparselight.scene import builtin_scene

    scene = builtin_scene("teacup", 48, 48)
    real_ball = SceneObject("ball", sphere([-0.07, -0.05, 0.035], 0.025, subdivisions=3), np.array([0.9, 0.3, 0.2]))
    env = bundled_probe("pedestrian_overpass")
    photo = render_mitsuba(scene, envmap=env, spp=64, seed=0)
    truth = render_mitsuba(Scene(scene.objects + (real_ball,), scene.camera, "teacup+ball"), envmap=env, spp=64, seed=0)
    transport = build_transport(scene, 300, 4, cache=False)
    lighting = get_method("sparse").fit(transport, transport.from_image(photo))
    out = insert_objects(photo, scene, lighting, [real_ball])
    changed = changed_pixels(photo, truth)  # the ball and its shadows
    assert changed.sum() > 100

    def rms(image):
        return rms255(truth, image, changed)

    a = out.alpha[..., None]
    no_shadow = a * out.after + (1 - a) * photo
    # Measured: 6.4 against 22.9 without the shadows and 45.9 without the ball (48², N = 300).
    assert rms(out.composite) < 0.4 * rms(no_shadow) and rms(out.composite) < 9.0
