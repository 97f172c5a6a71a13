"""Checks every registered method must pass (scikit-learn's common-estimator checks, for lighting)."""

import copy
import inspect

import numpy as np
import pytest

from sparselight.errors import InputError
from sparselight.lighting import Lighting
from sparselight.methods import METHODS, get_method, method_class
from sparselight.metrics import rms255

NAMES = list(METHODS)


@pytest.fixture(scope="module")
def smooth_image(box_transport):
    """An image under smooth, positive sky lighting L(ω) = 1 + 0.5 z (SH order 1), which every method can represent."""
    sh = np.zeros((1, 4))
    sh[0, 0] = 2 * np.sqrt(np.pi)  # 1 = 2√π Y_0
    sh[0, 2] = 0.5 / np.sqrt(3 / (4 * np.pi))  # z = Y_1,0 / sqrt(3/4π)
    return Lighting(sh, np.zeros((0, 3)), np.zeros((0, 1))).render_on_grid(box_transport)


@pytest.mark.parametrize("name", NAMES)
def test_constructs_from_defaults_and_stores_only_params(name):
    cls = method_class(name)
    method = cls()
    params = method.get_params()
    sig = inspect.signature(cls.__init__)
    assert set(params) == {p for p in sig.parameters if p != "self"}
    assert set(vars(method)) == set(params)  # nothing else set in __init__
    assert method.name == name
    for key, constraints in cls._parameter_constraints.items():
        assert key in params and any(c.accepts(params[key]) for c in constraints), key


@pytest.mark.parametrize("name", NAMES)
def test_fit_leaves_params_and_inputs_unchanged_and_is_idempotent(name, box_transport, smooth_image):
    method = get_method(name)
    before = copy.deepcopy(method.get_params())
    image = smooth_image.copy()
    a = method.fit(box_transport, image)
    assert method.get_params() == before
    assert np.array_equal(image, smooth_image)
    b = method.fit(box_transport, image)
    assert np.allclose(a.render_on_grid(box_transport), b.render_on_grid(box_transport), rtol=1e-6, atol=1e-9)
    assert a.method == name and set(before) <= set(a.params)
    assert {"basis_s", "solve_s"} <= set(a.timings)


@pytest.fixture(scope="module")
def sources_image(box_transport):
    """An image under 20 grid sources: inside NNL's model class even after truncation to 100."""
    ks = np.linspace(0, box_transport.n_directions - 1, 20).astype(int)
    return box_transport.render_weights(np.bincount(ks, minlength=box_transport.n_directions) * 1.0)


@pytest.mark.parametrize("name", NAMES)
def test_recovers_a_noise_free_image_of_its_model_class(name, box_transport, smooth_image, sources_image):
    # NNL keeps its 100 largest sources without refitting (the paper's NNL (100 DS)), so a smooth sky
    # is outside its model class; every other method represents smooth positive lighting.
    image = sources_image if name == "nnl" else smooth_image
    lighting = get_method(name).fit(box_transport, image)
    assert rms255(image, lighting.render_on_grid(box_transport)) < 3.0


@pytest.mark.parametrize("name", NAMES)
def test_rejects_nan_and_wrong_shapes(name, box_transport, smooth_image):
    bad = smooth_image.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        get_method(name).fit(box_transport, bad)
    with pytest.raises(InputError, match="shape"):
        get_method(name).fit(box_transport, smooth_image[:-1])


@pytest.mark.parametrize("name", NAMES)
def test_lighting_json_round_trip_renders_the_same(name, box_transport, smooth_image, tmp_path):
    lighting = get_method(name).fit(box_transport, np.stack([smooth_image, 0.5 * smooth_image, 0.2 * smooth_image], 1))
    lighting.save(tmp_path / "l.json")
    again = Lighting.load(tmp_path / "l.json")
    assert again.channels == 3
    assert np.allclose(
        again.render_on_grid(box_transport), lighting.render_on_grid(box_transport), rtol=1e-9, atol=1e-12
    )


@pytest.mark.parametrize("name", NAMES)
def test_bad_hyper_parameter_is_named(name):
    cls = method_class(name)
    key = next(iter(cls._parameter_constraints))
    method = cls(**{key: "not-a-valid-value"})
    with pytest.raises(InputError, match=f"'{key}' parameter of {cls.__name__}"):
        method.validate_params()
