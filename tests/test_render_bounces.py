"""Interreflections in images of a Lighting (`render_lighting(..., bounces=K)`): units, energy, insertion.

Units are pinned twice: against the K-bounce fitting transport, whose column k is the image of a
unit source at ω_k (`build_transport(..., bounces=K)`), and against the closed form of the open
sphere of `test_bounce` (T_K − T₁ = ρ/π E₁ (1 − q^{K−1})/(1 − q) at every pixel that sees its
inside), for a source and, through the opening of area A_o, for a constant sky of radiance L₀,
whose flux Φ₀ = π L₀ A_o is that of a unit zenith source times π L₀.
"""

import numpy as np
import pytest
import trimesh

from conftest import RHO, plane_mesh
from sparselight.camera import Camera
from sparselight.errors import InputError
from sparselight.insertion import insert_objects
from sparselight.lighting import Lighting
from sparselight.render import render_lighting
from sparselight.scene import Scene, SceneObject, builtin_scene
from sparselight.transport import build_transport
from test_bounce import OMEGA, closed_form, open_sphere

Y00 = 1.0 / np.sqrt(4.0 * np.pi)
SUN = np.array([np.cos(np.radians(30.0)), 0.0, np.sin(np.radians(30.0))])  # 30° above the horizon, from +x


def source(omega, irradiance=1.0):
    return Lighting(np.zeros((1, 0)), np.atleast_2d(omega), [[irradiance]])


def sun_and_sky(sky_radiance=0.5, sun=3.0):
    """A sun of irradiance ``sun`` at `SUN` and a constant sky of radiance ``sky_radiance``, one channel."""
    return Lighting([[sky_radiance / Y00]], SUN[None], [[sun]])


@pytest.fixture(scope="module")
def table():
    return builtin_scene("table-chairs", 40, 40)


def test_one_bounce_is_the_direct_image_and_more_bounces_add_light(table):
    light = sun_and_sky()
    direct = render_lighting(table, light, quality="draft")
    np.testing.assert_array_equal(render_lighting(table, light, quality="draft", bounces=1), direct)
    np.testing.assert_array_equal(light.render(table, quality="draft", bounces=1), direct)
    bounced = light.render(table, quality="draft", bounces=2)
    assert bounced.sum() > 1.02 * direct.sum()  # light under the table and between the chairs
    with pytest.raises(InputError, match="bounces"):
        render_lighting(table, light, bounces=0)


@pytest.mark.parametrize("bounces", [2, 3])
def test_a_unit_source_renders_the_k_bounce_transport_column(table, bounces):
    # At the draft preset (spp 4, 64 gather rays per pixel, seed 0) the renderer builds the very
    # operator of the fitting transport of spp 4: the interreflected part must be its column to
    # float32 rounding, whatever the units are; the direct part differs only by anti-aliasing.
    k = 17
    tr1 = build_transport(table, 60, 4, cache=False)
    trk = build_transport(table, 60, 4, cache=False, bounces=bounces)
    light = source(trk.omega[k])
    direct = trk.from_image(render_lighting(table, light, quality="draft"))
    image = trk.from_image(render_lighting(table, light, quality="draft", bounces=bounces))
    want = trk.T[:, k].astype(np.float64) - tr1.T[:, k]
    assert want.mean() > 0.02 * trk.T[:, k].mean()  # the interreflections matter here (3 % of the light)
    np.testing.assert_allclose(image - direct, want, rtol=1e-4, atol=1e-5 * trk.T[:, k].max())
    assert np.sqrt(np.mean((image - trk.T[:, k]) ** 2)) < 0.1 * trk.T[:, k].mean()  # measured 0.074
    # The default preset builds its own operator (spp 16, 256 rays): the same light, other noise
    # (measured: mean 2.4 % below the transport's at K = 2).
    fine = trk.from_image(render_lighting(table, light, bounces=bounces)) - trk.from_image(
        render_lighting(table, light)
    )
    assert fine.mean() == pytest.approx(want.mean(), rel=0.06)


@pytest.mark.parametrize("bounces", [2, 8])
def test_open_sphere_under_a_source_and_a_sky_matches_its_bounce_series(bounces):
    scene = open_sphere(size=24)
    want = closed_form(scene, 0.8, bounces)[0]  # a unit source at the zenith, OMEGA[0]
    assert np.allclose(OMEGA[0], [0.0, 0.0, 1.0])
    inside = render_lighting(scene, source(OMEGA[0]), quality="draft") > 0
    for light, scale in (
        (source(OMEGA[0]), 1.0),
        (Lighting([[2.0 / Y00]], np.zeros((0, 3)), np.zeros((0, 1))), 2 * np.pi),
    ):
        added = render_lighting(scene, light, quality="draft", bounces=bounces) - render_lighting(
            scene, light, quality="draft"
        )
        assert added[inside].mean() == pytest.approx(scale * want, rel=0.02)


def test_an_rgb_lighting_bounces_each_channel_through_its_own_albedo():
    rho, colour = np.array([0.9, 0.5, 0.2]), np.array([1.0, 2.0, 0.5])
    scene = open_sphere(albedo=rho, size=24)
    light = Lighting(np.zeros((3, 0)), OMEGA[:1], colour[None])
    direct = render_lighting(scene, light, quality="draft")
    added = render_lighting(scene, light, quality="draft", bounces=8) - direct
    inside = direct.max(axis=2) > 0
    want = np.array([closed_form(scene, r, 8)[0] for r in rho]) * colour  # ρ_c^j in channel c, not the mean's
    np.testing.assert_allclose(added[inside].mean(axis=0), want, rtol=0.02)


def test_energy_is_non_negative_monotone_in_k_and_bounded_by_the_albedo_series(table):
    # Each bounce carries at most ρ_max of the light before it (the operators' rows sum to at most
    # ρ_max, the final gather's to ρ_p/π · ρ_max), and the direct irradiance of the cache points is
    # at most E_max = E_sun + π L_sky: the interreflected radiance is at most
    # ρ_max/π · E_max · Σ_{j=1}^{K−1} ρ_max^j per pixel, below ρ_max/π · E_max · ρ_max/(1 − ρ_max).
    light = sun_and_sky(sky_radiance=0.5, sun=3.0)
    e_max = 3.0 + np.pi * 0.5
    rho = float(table.face_albedo.max())
    assert rho < 1
    direct = render_lighting(table, light, quality="draft").astype(np.float64)
    added = {k: render_lighting(table, light, quality="draft", bounces=k) - direct for k in (2, 3, 4, 6)}
    tol = 1e-6 * direct.max()
    for k, image in added.items():
        bound = rho / np.pi * e_max * sum(rho**j for j in range(1, k))
        assert image.min() >= -tol and image.max() <= bound
    assert added[6].max() <= rho / np.pi * e_max * rho / (1 - rho)
    # K >= 3 share one operator: each further bounce adds P G^(K-1) E0 >= 0 at every pixel
    assert np.all(added[4] >= added[3] - tol) and np.all(added[6] >= added[4] - tol)
    assert added[2].sum() < added[3].sum() < added[4].sum() < added[6].sum()
    # a geometric series: the steps shrink
    assert (added[6] - added[4]).sum() < 2 * (added[4] - added[3]).sum()


def test_inserted_bright_object_brightens_the_ground_beside_it_and_is_lit_by_it():
    # A white box (x in [-1, 0]) on a ground lit by a low sun from +x. Its +x face is lit and faces
    # the ground in front of it, which no shadow reaches; its -y face, parallel to the sun, gets no
    # direct light. With K = 1 the box only shadows; with K = 2 it brightens the ground in front of
    # its lit face, and its -y face is lit by the ground.
    cam = Camera.look_at([1.0, -5.0, 3.5], [0.0, 0.0, 0.3], fov_y=45, width=48, height=48)
    scene = Scene([SceneObject("ground", plane_mesh(40.0), np.full(3, RHO))], cam, "ground")
    box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    box.apply_translation([-0.5, 0.0, 0.5])
    white = SceneObject("box", box, np.full(3, 0.95))
    light = source(SUN, 3.0)
    photo = render_lighting(scene, light, quality="draft")

    def pixels(points):
        uv = cam.project(np.asarray(points, dtype=float))[0]
        return np.floor(uv[:, 1]).astype(int), np.floor(uv[:, 0]).astype(int)

    grid = np.stack(np.meshgrid(np.linspace(0.1, 0.5, 5), np.linspace(-0.4, 0.4, 5)), axis=-1).reshape(-1, 2)
    front = pixels(np.column_stack([grid, np.zeros(len(grid))]))  # ground before the lit face
    far = pixels([[2.0 + dx, 1.0 + dy, 0.0] for dx in (-0.2, 0.0, 0.2) for dy in (-0.2, 0.0, 0.2)])  # 2 m away
    side = pixels([[-0.5 + dx, -0.5, 0.5 + dz] for dx in (-0.3, 0.0, 0.3) for dz in (-0.3, 0.0, 0.3)])  # -y face
    out = {k: insert_objects(photo, scene, light, [white], quality="draft", bounces=k) for k in (1, 2)}
    assert np.all(out[1].alpha[front] == 0) and np.all(out[1].alpha[side] == 1)
    change = {k: out[k].composite / photo - 1.0 for k in out}
    assert np.all(np.abs(change[1][front]) < 1e-3) and np.all(out[1].composite[side] == 0)  # K = 1: nothing
    assert change[2][front].mean() > 0.2 and change[2][front].min() > 0.05  # measured 0.18-0.77, mean 0.44
    assert change[2][far].mean() < 0.05  # measured 0.02 (a hit or none of 64 gather rays per pixel)
    assert np.all(out[2].composite[side] > 0.2 * photo[front].mean())  # lit by the ground (measured 0.43 at least)
