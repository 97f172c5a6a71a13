"""The paper's method (Algorithm 1) on in-model images with a known answer."""

import numpy as np
import pytest

from sparselight.errors import InputError
from sparselight.lighting import Lighting
from sparselight.methods import get_method
from sparselight.metrics import rms255


def _ambient_plus_sources(transport, ks, irradiance, channels=1):
    sh = np.zeros((channels, 9))
    sh[:, 0] = 0.4 * 2 * np.sqrt(np.pi)  # uniform sky of radiance 0.4
    sh[:, 2] = 0.1  # brighter toward the zenith
    e = np.tile(np.asarray(irradiance, float)[:, None], (1, channels))
    return Lighting(sh, transport.omega[ks], e)


@pytest.mark.parametrize("projection", ["pca", "random"])
def test_recovers_ambient_plus_grid_sources(box_transport, projection):
    ks = [40, 180, 333]
    truth = _ambient_plus_sources(box_transport, ks, [3.0, 2.0, 1.5])
    image = truth.render_on_grid(box_transport)
    method = get_method("paper", projection=projection)
    lighting = method.fit(box_transport, image)
    assert rms255(image, lighting.render_on_grid(box_transport)) < 1.0
    assert lighting.n_sources <= 100
    # the strongest recovered sources sit at (or next to) the true directions
    strongest = lighting.directions[np.argsort(-lighting.irradiance[:, 0])[:3]]
    for w in box_transport.omega[ks]:
        angle = np.degrees(np.arccos(np.clip(strongest @ w, -1, 1))).min()
        assert angle < 8.0  # one grid cell at N = 400 is ~7°
    assert method.status_ == ["solved"]
    assert 0 < method.n_components_ < box_transport.n_directions


def test_transfer_is_the_physical_lighting(box_transport, pole_transport):
    """Rendering the recovered lighting on the source scene equals Alg. 1 step 9's P I + Σ x_k R̂_k."""
    ks = [10, 250]
    image = _ambient_plus_sources(box_transport, ks, [2.0, 1.0]).render_on_grid(box_transport)
    lighting = get_method("paper").fit(box_transport, image)
    H = box_transport.harmonic_images(2)
    T = box_transport.T.astype(np.float64)
    P = H @ np.linalg.solve(H.T @ H, H.T)
    weights, off = lighting.grid_weights(box_transport)
    assert len(off) == 0
    R = T - P @ T
    x = weights[:, 0] * np.linalg.norm(R, axis=0)  # s_k = x_k / ‖R_k‖
    step9 = P @ image + (R / np.linalg.norm(R, axis=0)) @ x
    assert np.allclose(lighting.render_on_grid(box_transport), step9, rtol=1e-6, atol=1e-9 * image.max())
    # and it renders on another scene
    assert np.all(np.isfinite(lighting.render_on_grid(pole_transport)))


def test_rgb_fits_each_channel_with_the_same_directions(box_transport):
    truth = _ambient_plus_sources(box_transport, [60, 200], [2.0, 1.0], channels=3)
    truth = Lighting(truth.sh * [[1.0], [0.8], [0.6]], truth.directions, truth.irradiance * [[1.0, 0.5, 0.2]])
    image = truth.render_on_grid(box_transport)
    lighting = get_method("paper").fit(box_transport, image)
    assert lighting.channels == 3
    assert rms255(image, lighting.render_on_grid(box_transport)) < 1.0


def test_scale_of_the_image_does_not_change_the_sources(box_transport):
    image = _ambient_plus_sources(box_transport, [60, 200], [2.0, 1.0]).render_on_grid(box_transport)
    a = get_method("paper").fit(box_transport, image)
    b = get_method("paper").fit(box_transport, 1000 * image)
    # equal up to the interior-point tolerance (relative duality gap 1e-3)
    assert np.allclose(b.irradiance, 1000 * a.irradiance, rtol=1e-2, atol=1e-2 * 1000 * a.irradiance.max())
    assert np.allclose(b.sh, 1000 * a.sh, rtol=1e-2, atol=1e-2 * np.abs(1000 * a.sh).max())


def test_n_components_must_be_below_n(box_transport):
    with pytest.raises(InputError, match="n_components"):
        get_method("paper", n_components=box_transport.n_directions).fit(box_transport, np.ones(box_transport.n_pixels))
