"""Lighting: rendering on transports, envmap export, JSON round trip."""

import numpy as np
import pytest

from sparselight.envmap import envmap_to_weights
from sparselight.errors import InputError
from sparselight.lighting import Lighting
from sparselight.sphere import equirect_solid_angle


def test_on_grid_source_renders_as_transport_column(box_transport):
    k = 42
    L = Lighting(np.zeros((1, 0)), box_transport.omega[[k]], [[3.0]])
    assert np.allclose(L.render_on_grid(box_transport), 3.0 * box_transport.T[:, k])


def test_off_grid_source_is_traced(box_transport):
    w = np.array([0.3, -0.2, 0.9])
    w /= np.linalg.norm(w)
    L = Lighting(np.zeros((1, 0)), [w], [[1.0]])
    assert np.allclose(L.render_on_grid(box_transport), box_transport.source_images(w[None])[:, 0])


def test_sh_lighting_renders_through_harmonic_images(box_transport, rng):
    c = rng.normal(size=(3, 9))
    L = Lighting(c, np.zeros((0, 3)), np.zeros((0, 3)))
    assert np.allclose(L.render_on_grid(box_transport), box_transport.harmonic_images(2) @ c.T)


def test_json_round_trip(tmp_path, rng):
    L = Lighting(
        rng.normal(size=(3, 9)),
        [[0, 0, 1.0], [0.6, 0, 0.8]],
        rng.random((2, 3)),
        "paper",
        {"lam": 0.01},
        {"solve_s": 0.1},
    )
    path = tmp_path / "light.json"
    L.save(path)
    M = Lighting.load(path)
    assert np.array_equal(L.sh, M.sh) and np.array_equal(L.directions, M.directions)
    assert np.array_equal(L.irradiance, M.irradiance)
    assert (M.method, M.params, M.timings) == ("paper", {"lam": 0.01}, {"solve_s": 0.1})


def test_envmap_round_trip_conserves_power_and_lights_the_same(box_transport):
    # sources on texel centres -> envmap -> weights: the same irradiance per transport cell
    w = 64
    L = Lighting(np.zeros((1, 0)), box_transport.omega[[5, 77, 300]], [[1.0], [2.0], [0.5]])
    env = L.to_envmap(w)
    assert env.shape == (32, 64, 1)
    power = (env[..., 0] * equirect_solid_angle(w, 32)[:, None]).sum()
    assert np.isclose(power, 3.5)
    x = envmap_to_weights(env, box_transport.omega)
    assert np.isclose(x.sum(), 3.5)
    img_env = box_transport.render_weights(x[:, 0])
    img_src = L.render_on_grid(box_transport)
    # texel centres differ from the sources' directions by < half a texel (2.8°)
    assert np.abs(img_env - img_src).max() < 0.2 * img_src.max()


def test_sh_envmap_is_the_sh_function_on_the_upper_hemisphere():
    L = Lighting([[2 * np.sqrt(np.pi)] + [0.0] * 8], np.zeros((0, 3)), np.zeros((0, 1)))  # L ≡ 1
    env = L.to_envmap(32)
    assert np.allclose(env[:8], 1.0) and np.allclose(env[8:], 0.0)


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"format": "other"}, "format"),
        ({"format": "sparselight.lighting/1", "channels": 1}, "sh"),
        (
            {
                "format": "sparselight.lighting/1",
                "channels": 1,
                "sh": {"order": 2, "coefficients": [[1, 2]]},
                "sources": [],
            },
            "coefficients|order",
        ),
    ],
)
def test_invalid_lighting_files_are_rejected(doc, match):
    with pytest.raises(InputError, match=match):
        Lighting.from_dict(doc)


# -- where the light is (DESIGN.md §9) ----------------------------------------------------------------


def _y00():
    return 1.0 / np.sqrt(4.0 * np.pi)  # Y_0 = 1/√(4π)


def test_dominant_direction_of_one_source_is_that_source_with_all_the_share():
    w = np.array([0.4, -0.3, 0.6])
    w /= np.linalg.norm(w)
    d = Lighting(np.zeros((3, 0)), [w], [[2.0, 1.0, 0.5]]).dominant_direction()
    assert np.allclose(d["direction"], w, atol=1e-12)
    assert d["share"] == pytest.approx(1.0)
    assert d["source"]["direction"] == pytest.approx(list(w))
    assert d["elevation_deg"] == pytest.approx(np.degrees(np.arcsin(w[2])))
    assert d["azimuth_deg"] == pytest.approx(np.degrees(np.arctan2(w[1], w[0])) % 360)


def test_dominant_direction_of_a_constant_sky_is_the_zenith_with_no_source_share():
    # L = 1 on H⁺: ∫ L ω dω = (0, 0, π) (closed form), so d = +z; no source carries any of it.
    sh = np.zeros((1, 9))
    sh[0, 0] = 1.0 / _y00()
    d = Lighting(sh, np.zeros((0, 3)), np.zeros((0, 1))).dominant_direction()
    assert np.allclose(d["direction"], [0, 0, 1], atol=1e-6)
    assert d["share"] == 0.0 and d["source"] is None


def test_dominant_share_counts_the_sky_in_the_horizontal_irradiance():
    # A zenith source of irradiance E beside a sky L = 1: the sky's horizontal irradiance is π
    # (∫ cos θ dω over H⁺), so the source's share is E / (E + π).
    sh = np.zeros((1, 9))
    sh[0, 0] = 1.0 / _y00()
    E = 5.0
    d = Lighting(sh, [[0.0, 0.0, 1.0]], [[E]]).dominant_direction()
    assert np.allclose(d["direction"], [0, 0, 1], atol=1e-6)
    assert d["share"] == pytest.approx(E / (E + np.pi), rel=1e-4)


def test_dominant_direction_ignores_light_below_the_horizon():
    w_up, w_down = np.array([1.0, 0.0, 1.0]) / np.sqrt(2), np.array([0.0, 1.0, -1.0]) / np.sqrt(2)
    d = Lighting(np.zeros((1, 0)), [w_up, w_down], [[1.0], [10.0]]).dominant_direction()
    assert np.allclose(d["direction"], w_up)
    assert Lighting(np.zeros((1, 0)), [w_down], [[1.0]]).dominant_direction() is None


def test_min_radiance_finds_the_negative_lobe_of_an_sh_fit():
    sh = np.zeros((1, 9))
    sh[0, 0] = 1.0 / _y00()  # L = 1 ...
    assert Lighting(sh, np.zeros((0, 3)), np.zeros((0, 1))).min_radiance() == pytest.approx([1.0])
    sh[0, 2] = -2.0 / np.sqrt(3.0 / (4.0 * np.pi))  # ... − 2 z: negative above 30° elevation, −1 at the zenith
    assert Lighting(sh, np.zeros((0, 3)), np.zeros((0, 1))).min_radiance()[0] == pytest.approx(-1.0, abs=1e-3)


def test_lighting_freezes_its_own_copies_not_the_callers_arrays():
    sh, w, e = np.ones((1, 9)), np.array([[0.0, 0.0, 1.0]]), np.array([[2.0]])
    L = Lighting(sh, w, e)
    sh[0, 0] = e[0, 0] = 7.0  # the caller's arrays stay writable ...
    assert L.sh[0, 0] == 1.0 and L.irradiance[0, 0] == 2.0  # ... and the lighting does not change
    with pytest.raises(ValueError):
        L.sh[0, 0] = 3.0
