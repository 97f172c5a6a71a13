"""The K-bounce transport (`sparselight.transport._bounce`): a closed form, energy, K = 1, noise, caching.

Closed form: the inside of a sphere of radius R lit through a circular opening. Between two points
x, y of a sphere's inner surface cos θ_x = cos θ_y = |x − y|/(2R), so the kernel cos θ_x cos θ_y /
|x − y|² is 1/(4R²) whatever x and y: the irradiance that any inner point receives from the rest,
of Lambertian radiance ρ/π · E(y), is

    ∫ ρ/π E(y) cos θ_x cos θ_y / r² dA_y = ρ/(4πR²) ∫ E dA = ρ Φ / (4πR²),

uniform, Φ the flux on the inner surface. The light of unit irradiance from ω (ω_z > 0) that enters
through the opening, a horizontal disc (here the regular n-gon of the mesh's rim, area A_o), all
lands inside: Φ₀ = A_o ω_z. Then E₁ = ρ Φ₀/(4πR²) everywhere, and each further bounce multiplies
the (uniform) irradiance by q = ρ A_s/(4πR²), A_s the inner area, so

    T_K − T₁ = ρ/π Σ_{j=1}^{K−1} E₁ q^{j−1} = ρ/π · E₁ (1 − q^{K−1})/(1 − q)

at every pixel that sees the inside. With the opening above z = R cos α, A_s/(4πR²) = (1 + cos α)/2
(3/4 at α = 60°, q = 0.6 for ρ = 0.8). The facets of the mesh (an inscribed polyhedron) change the
kernel by under 0.1 %.
"""

import numpy as np
import pytest
import trimesh

from sparselight.camera import Camera
from sparselight.errors import InputError
from sparselight.scene import Scene, SceneObject, builtin_scene
from sparselight.transport import BounceSettings, build_transport
from sparselight.transport.cache import CacheEntry

R = 1.0
ALPHA = np.radians(60.0)  # the opening: the sphere above z = R cos α is removed
N_LON, N_LAT = 96, 40
OMEGA = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, np.sqrt(0.75)], [0.0, -0.3, np.sqrt(0.91)]])


def open_sphere(albedo=0.8, size=24):
    """The sphere of radius R with its cap above z = R cos α removed, and a camera at its centre looking down."""
    theta = np.linspace(ALPHA, np.pi, N_LAT + 1)[:-1]  # rings, the rim first; the south pole apart
    phi = 2 * np.pi * np.arange(N_LON) / N_LON
    rings = (
        np.stack(
            [
                np.outer(np.sin(theta), np.cos(phi)),
                np.outer(np.sin(theta), np.sin(phi)),
                np.outer(np.cos(theta), np.ones(N_LON)),
            ],
            axis=-1,
        ).reshape(-1, 3)
        * R
    )
    vertices = np.vstack([rings, [[0.0, 0.0, -R]]])
    faces = []
    for i in range(N_LAT - 1):
        for j in range(N_LON):
            a, b = i * N_LON + j, i * N_LON + (j + 1) % N_LON
            faces += [[a, a + N_LON, b], [b, a + N_LON, b + N_LON]]
    pole, last = len(vertices) - 1, (N_LAT - 1) * N_LON
    faces += [[last + j, pole, last + (j + 1) % N_LON] for j in range(N_LON)]
    mesh = trimesh.Trimesh(vertices, np.array(faces), process=False)
    camera = Camera.look_at([0.0, 0.0, 0.0], [0.0, 0.0, -1.0], up=(0.0, 1.0, 0.0), fov_y=60.0, width=size, height=size)
    return Scene([SceneObject("cavity", mesh, albedo)], camera, "open-sphere")


def closed_form(scene, rho, bounces):
    """T_K − T₁ (N,) at every pixel for the directions OMEGA (module docstring), for albedo ρ."""
    mesh = scene.objects[0].mesh
    rim = R * np.sin(ALPHA)
    opening = 0.5 * N_LON * rim**2 * np.sin(2 * np.pi / N_LON)  # the rim n-gon
    e1 = rho * opening * OMEGA[:, 2] / (4 * np.pi * R**2)
    q = rho * mesh.area / (4 * np.pi * R**2)
    return rho / np.pi * e1 * (1 - q ** (bounces - 1)) / (1 - q)


def indirect(scene, bounces, **settings):
    kw = dict(omega=OMEGA, spp=4, cache=False)
    direct = build_transport(scene, **kw)
    bounced = build_transport(scene, bounces=bounces, bounce_settings=BounceSettings(**settings), **kw)
    return bounced, bounced.T.astype(np.float64) - direct.T


@pytest.fixture(scope="module")
def cavity():
    return open_sphere()


@pytest.mark.parametrize("bounces", [2, 3, 8])
def test_open_sphere_matches_its_bounce_series(cavity, bounces):
    tr, ind = indirect(cavity, bounces)
    want = closed_form(cavity, 0.8, bounces)
    assert tr.bounces == bounces and tr.timings["bounce_lost"] < 1e-3
    np.testing.assert_allclose(ind.mean(axis=0), want, rtol=0.02)
    # every pixel, not only their mean: the noise of 64 rays per pixel (measured 4-9 % RMS, 12-32 %
    # at worst over the 576 pixels) and the cache's interpolation
    error = ind / want - 1
    assert np.all(np.std(error, axis=0) < 0.12) and np.all(np.abs(error) < 0.45)


def test_coloured_albedo_bounces_each_channel_and_averages_them():
    rho = np.array([0.9, 0.5, 0.2])
    scene = open_sphere(albedo=rho)
    _, ind = indirect(scene, 8)
    want = np.mean([closed_form(scene, r, 8) for r in rho], axis=0)  # the mean of the channels' indirect
    gray = closed_form(scene, rho.mean(), 8)  # a bounce through the gray albedo: 18-22 % less
    assert np.all(np.abs(gray / want - 1) > 0.15)
    np.testing.assert_allclose(ind.mean(axis=0), want, rtol=0.02)


def test_a_coloured_lighting_image_bounces_each_channel_through_its_own_albedo():
    rho = np.array([0.9, 0.5, 0.2])
    scene = open_sphere(albedo=rho)
    tr = build_transport(scene, omega=OMEGA, spp=4, cache=False, bounces=8)
    E0 = tr._bounce.cache_irradiance(tr._tracer, OMEGA[:1])  # a unit sun at the zenith, (M, 1)
    rgb = tr._bounce.indirect_channels(np.repeat(E0, 3, axis=1) * [1.0, 2.0, 0.5])  # a coloured sun
    want = np.array([closed_form(scene, r, 8)[0] for r in rho]) * [1.0, 2.0, 0.5]
    np.testing.assert_allclose(rgb.mean(axis=0), want, rtol=0.02)
    # one channel: the channel mean, as in T
    np.testing.assert_allclose(tr._bounce.indirect_channels(E0)[:, 0], tr._bounce.indirect(E0)[:, 0], rtol=1e-5)


def test_energy_is_bounded_monotone_in_k_and_converges_geometrically(cavity):
    q = 0.8 * cavity.objects[0].mesh.area / (4 * np.pi * R**2)
    kw = dict(omega=OMEGA, spp=4, cache=False)
    T = {k: build_transport(cavity, bounces=k, **kw).T.astype(np.float64) for k in (1, 3, 4, 5, 6)}
    steps = [T[k + 1] - T[k] for k in (3, 4, 5)]
    for step in steps:  # one operator for every K >= 3: each step is P G^(K-1) E0 >= 0
        assert step.min() > -1e-6 * T[6].max()
    for a, b in zip(steps, steps[1:]):  # each bounce scales the cavity's uniform light by q
        np.testing.assert_allclose(b.mean() / a.mean(), q, rtol=0.02)
    # the sum of the series bounds every K: T_K - T_1 <= rho/pi * E1 / (1 - q), E1 = rho * Phi0 / (4 pi R^2)
    limit = closed_form(cavity, 0.8, 10_000)
    assert np.all((T[6] - T[1]).mean(axis=0) < limit)


def test_interreflections_are_bounded_by_the_albedo_on_a_builtin_scene():
    scene = builtin_scene("table-chairs", 24, 24)
    kw = dict(n_directions=40, spp=1, cache=False)
    t1 = build_transport(scene, **kw).T.astype(np.float64)
    t3 = build_transport(scene, bounces=3, **kw).T.astype(np.float64)
    t8 = build_transport(scene, bounces=8, **kw).T.astype(np.float64)
    rho = scene.face_albedo.max()
    # per pixel: rho_p/pi times an irradiance at most sum_j rho^j (each bounce at most rho of the last)
    bound = rho / np.pi * rho * (1 - rho**7) / (1 - rho)
    assert t3.min() >= 0 and np.all(t8 >= t3 - 1e-6) and np.all(t3 >= t1 - 1e-6)
    assert (t8 - t1).max() <= bound
    assert 0.01 < (t3 - t1).sum() / t1.sum() < 0.5  # light under the table and between the chairs


def test_one_bounce_is_todays_transport_bit_for_bit(tmp_path):
    scene = builtin_scene("teacup", 20, 16)
    today = build_transport(scene, 50, 4, cache=False)
    same = build_transport(scene, 50, 4, cache=False, bounces=1)
    assert same.bounces == 1 and same._bounce is None
    for name in ("T", "omega", "solid_angle", "pixel_index", "chroma"):
        np.testing.assert_array_equal(getattr(same, name), getattr(today, name))
    # the cache key of K = 1 is the key a direct transport always had
    build_transport(scene, 50, 4, cache=tmp_path, bounces=1)
    assert CacheEntry.for_transport(tmp_path, scene, today.omega, 4).npz.is_file()


def test_noise_falls_with_the_final_gather_rays(cavity):
    want = closed_form(cavity, 0.8, 2)
    spread = {}
    for rays in (16, 256):
        _, ind = indirect(cavity, 2, pixel_rays=rays, cache_points=16384)
        spread[rays] = np.std(ind / want, axis=0).mean()
    # 16× the rays: at least the 1/4 of the noise of independent rays (1/√R); the stratified rays do
    # better (measured 0.32 -> 0.027 RMS, 0.08×), above the floor of the cache's fixed interpolation
    assert spread[256] < 0.25 * spread[16]


def test_source_images_and_subsets_carry_the_interreflections():
    scene = builtin_scene("table-chairs", 24, 24)
    tr = build_transport(scene, 40, 1, cache=False, bounces=3)
    np.testing.assert_allclose(tr.source_images(tr.omega[:6]), tr.T[:, :6], rtol=1e-5, atol=1e-7)
    rows = np.arange(0, tr.n_pixels, 3)
    w = np.linspace(0.5, 2.0, len(rows))
    sub = tr.subset(rows, w)
    np.testing.assert_allclose(
        sub.source_images(tr.omega[:3]), tr.T[rows, :3] * np.sqrt(w)[:, None], rtol=1e-5, atol=1e-7
    )
    off_grid = np.array([[0.3, 0.2, 0.9]]) / np.linalg.norm([0.3, 0.2, 0.9])
    direct = build_transport(scene, 40, 1, cache=False)
    assert np.all(tr.source_images(off_grid) >= direct.source_images(off_grid) - 1e-7)
    assert tr.source_images(off_grid).sum() > 1.01 * direct.source_images(off_grid).sum()


def test_cached_by_bounces_and_settings(tmp_path):
    scene = builtin_scene("table-chairs", 20, 20)
    kw = dict(n_directions=30, spp=1, cache=tmp_path)
    first = build_transport(scene, bounces=3, **kw)
    again = build_transport(scene, bounces=3, **kw)
    assert again.timings.get("cached") and again.bounces == 3 and not first.timings.get("cached")
    np.testing.assert_array_equal(again.T, first.T)
    off_grid = np.array([[0.0, 0.6, 0.8]])
    np.testing.assert_array_equal(again.source_images(off_grid), first.source_images(off_grid))
    other = [
        build_transport(scene, bounces=4, **kw),
        build_transport(scene, bounces=3, **kw, bounce_settings=BounceSettings(pixel_rays=16)),
    ]
    assert not any(t.timings.get("cached") for t in other)
    assert not np.array_equal(other[0].T, first.T) and not np.array_equal(other[1].T, first.T)
    assert build_transport(scene, bounces=1, **kw).timings.get("cached")  # the direct part, cached on the way


@pytest.mark.parametrize("bounces", [0, -1, 65, 2.5, True, "3"])
def test_bad_bounces_are_refused(bounces):
    with pytest.raises(InputError, match="bounces must be an integer in"):
        build_transport(builtin_scene("teacup", 8, 8), 10, 1, cache=False, bounces=bounces)


@pytest.mark.parametrize("settings", [dict(pixel_rays=0), dict(cache_rays=5000), dict(cache_points=0), dict(seed=-1)])
def test_bad_bounce_settings_are_refused(settings):
    with pytest.raises(InputError, match="BounceSettings"):
        BounceSettings(**settings)


# -- the command line ------------------------------------------------------------------------------------
SMALL = ["--size", "24", "24", "--directions", "60", "--spp", "1"]
PROBE = "pedestrian_overpass"


def _run(capsys, *argv):
    from sparselight.cli import main

    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_bounces_flow_through_synth_and_recover(tmp_path, capsys, monkeypatch):
    import json

    from sparselight.envmap import bundled_probe, envmap_to_weights
    from sparselight.io import read_image

    monkeypatch.setenv("SPARSELIGHT_CACHE_DIR", str(tmp_path / "cache"))
    img = {k: tmp_path / f"synth{k}.npy" for k in (1, 3)}
    for k, path in img.items():
        assert (
            _run(capsys, "synth", "table-chairs", "--envmap", PROBE, "--out", path, "--bounces", k, "--quiet", *SMALL)[
                0
            ]
            == 0
        )
    tr = build_transport(builtin_scene("table-chairs", 24, 24), 60, 1, bounces=3)
    want = tr.to_image(tr.render_weights(envmap_to_weights(bundled_probe(PROBE), tr.omega)))
    np.testing.assert_allclose(read_image(img[3]), want, rtol=1e-6)
    assert read_image(img[3]).sum() > 1.02 * read_image(img[1]).sum()  # interreflections add light

    light = tmp_path / "light.json"
    code, out, err = _run(
        capsys, "recover", "table-chairs", img[3], "--method", "paper", "--out", light, "--bounces", 3, "--json", *SMALL
    )
    assert code == 0 and json.loads(out)["rms255"] < 5
    # images of the lighting (`sparselight.render`) with the same K: recover --render, render, insert
    rendered = {k: tmp_path / f"render{k}.npy" for k in (1, 3)}
    for k, path in rendered.items():
        code = _run(
            capsys,
            "render",
            "table-chairs",
            "--lighting",
            light,
            "--out",
            path,
            "--bounces",
            k,
            "--quiet",
            "--size",
            24,
            24,
            "--quality",
            "draft",
        )[0]
        assert code == 0
    assert read_image(rendered[3]).sum() > 1.02 * read_image(rendered[1]).sum()
    again = tmp_path / "again.npy"
    code = _run(
        capsys,
        "recover",
        "table-chairs",
        img[3],
        "--method",
        "paper",
        "--out",
        tmp_path / "l2.json",
        "--bounces",
        3,
        "--render",
        again,
        "--quality",
        "draft",
        "--quiet",
        *SMALL,
    )[0]
    assert code == 0
    np.testing.assert_allclose(read_image(again), read_image(rendered[3]), rtol=1e-5, atol=1e-7)
    objects = tmp_path / "ball.json"
    objects.write_text(json.dumps({"objects": [{"builtin": "sphere", "translate": [0, 0, 0.8], "scale": 0.3}]}))
    for k in (3, 0):
        code, _, err = _run(
            capsys,
            "insert",
            "table-chairs",
            img[3],
            "--lighting",
            light,
            "--objects",
            objects,
            "--out",
            tmp_path / "ins.npy",
            "--bounces",
            k,
            "--quality",
            "draft",
            "--quiet",
            "--size",
            24,
            24,
        )
        assert code == (0 if k else 2) and (k or "--bounces 0" in err)


def test_cli_experiment_takes_bounces():
    from sparselight.cli import _parser

    assert _parser().parse_args(["experiment", "photos", "--out", "x", "--bounces", "3"]).bounces == 3
    assert _parser().parse_args(["experiment", "paper", "--out", "x"]).bounces == 1
