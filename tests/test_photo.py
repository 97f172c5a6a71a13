"""Real-photo preparation: 8-bit clipping, user masks, known albedo, robust fitting (paper Sec. 6.3)."""

import numpy as np
import pytest
from PIL import Image

from sparselight.errors import InputError
from sparselight.io import read_image, srgb_to_linear
from sparselight.lighting import Lighting
from sparselight.methods import get_method
from sparselight.metrics import rms255
from sparselight.methods.robust import RobustMethod
from sparselight.photo import load_mask, prepare_photo
from sparselight.scene import Scene, SceneObject, builtin_scene
from sparselight.transport import build_transport

N_DIRECTIONS = 240


def with_albedo(scene, albedo):
    """The same geometry and camera with one albedo for every object."""
    return Scene(
        [SceneObject(o.name, o.mesh, np.broadcast_to(albedo, (3,)).astype(float)) for o in scene.objects],
        scene.camera,
        scene.name,
    )


@pytest.fixture(scope="module")
def chair_scene():
    return builtin_scene("chair1").resized(48, 48)


@pytest.fixture(scope="module")
def transports(chair_scene):
    """chair1 at 48² with albedo 0.5, 0.8 and 1 (same geometry, so T scales with ρ exactly)."""
    return {a: build_transport(with_albedo(chair_scene, a), N_DIRECTIONS, 1, cache=False) for a in (0.5, 0.8, 1.0)}


@pytest.fixture(scope="module")
def T(transports):
    return transports[0.5]


@pytest.fixture(scope="module")
def sky():
    """Smooth SH lighting (order 2), exactly in the SH method's model class."""
    return Lighting(np.array([[0.6, 0.1, 0.3, -0.1, 0.05, 0.0, 0.02, 0.0, 0.0]]), np.zeros((0, 3)), np.zeros((0, 1)))


def sources(T, k=(40, 120, 200), e=(2.0, 1.0, 0.7)):
    return Lighting(np.zeros((1, 0)), T.omega[list(k)], np.array(e)[:, None])


# -- 8-bit clipping and masks -------------------------------------------------------------------------


def test_saturated_and_dark_pixels_of_an_8bit_photo_are_counted_and_excluded(T, tmp_path):
    rng = np.random.default_rng(0)
    h, w = T.image_shape
    codes = rng.integers(10, 240, size=(h, w, 3), dtype=np.uint8)
    geo = T.pixel_index
    pick = rng.permutation(len(geo))
    sat_r, sat_g, dark = geo[pick[:37]], geo[pick[37:58]], geo[pick[58:73]]
    edge_ok = geo[pick[73:80]]  # 253 everywhere or [3, 0, 0]: neither saturated nor dark
    flat = codes.reshape(-1, 3)
    flat[sat_r, 0] = 255
    flat[sat_g, 1] = 254
    flat[dark] = [2, 1, 0]
    flat[edge_ok[:4]] = 253
    flat[edge_ok[4:]] = [3, 0, 0]
    background = np.setdiff1d(np.arange(h * w), geo)
    flat[background[:50]] = 255  # clipped background is not a geometry pixel: not counted
    path = tmp_path / "photo.png"
    Image.fromarray(codes).save(path)

    expected = {"mask": 0, "saturated": 58, "dark": 15, "albedo": 0}
    for image in (read_image(path), path, codes):  # linear float from the file, the path, raw codes
        prep = prepare_photo(T, image)
        assert prep.excluded == expected and prep.n_excluded == 73
        excluded = T.pixel_index[np.setdiff1d(np.arange(T.n_pixels), prep.rows)]
        assert set(excluded) == set(sat_r) | set(sat_g) | set(dark)
        assert prep.pixels.shape == (T.n_pixels - 73, 3) and prep.transport.n_pixels == T.n_pixels - 73
    assert np.allclose(prep.pixels, srgb_to_linear(flat[T.pixel_index[prep.rows]] / 255.0))
    assert "58 saturated" in prep.summary() and "15 dark" in prep.summary()
    assert prepare_photo(T, path, eight_bit=False).n_excluded == 0
    # The same codes read as linear 8-bit values (read_image(srgb=False)) are recognised too.
    assert prepare_photo(T, read_image(path, srgb=False)).excluded == expected


def test_a_float_photo_off_the_8bit_grid_loses_no_pixels(T, sky):
    values = sky.render_on_grid(T)
    image = T.to_image(3.0 * values / values.max())  # HDR values, some above 1
    assert image.max() > 1.0
    prep = prepare_photo(T, image)
    assert prep.n_excluded == 0 and np.array_equal(prep.rows, np.arange(T.n_pixels))
    assert np.allclose(prep.pixels[:, 0], T.from_image(image))


def test_a_user_mask_excludes_exactly_its_pixels(T, sky, tmp_path):
    rng = np.random.default_rng(1)
    h, w = T.image_shape
    mask = rng.random((h, w)) < 0.2
    image = T.to_image(sky.render_on_grid(T))
    np.save(tmp_path / "mask.npy", mask)
    Image.fromarray(np.where(mask, 255, 0).astype(np.uint8)).save(tmp_path / "mask.png")
    Image.fromarray(np.stack([np.zeros((h, w)), np.where(mask, 9, 0), np.zeros((h, w))], -1).astype(np.uint8)).save(
        tmp_path / "rgb.png"
    )
    kept = ~mask.reshape(-1)[T.pixel_index]
    for m in (mask, tmp_path / "mask.npy", tmp_path / "mask.png", tmp_path / "rgb.png"):
        prep = prepare_photo(T, image, mask=m)
        assert prep.excluded["mask"] == int(np.sum(~kept)) and prep.n_excluded == int(np.sum(~kept))
        assert np.array_equal(prep.rows, np.flatnonzero(kept))
        assert np.array_equal(prep.keep_mask, T.mask & ~mask)
    # The fit on the kept pixels of an exact image is exact.
    lighting = prep.fit(get_method("sh"))
    assert np.allclose(lighting.sh, sky.sh, atol=1e-5)
    with pytest.raises(InputError, match=r"mask .*mask.npy must have shape \(48, 48\)"):
        np.save(tmp_path / "mask.npy", mask[:-1])
        prepare_photo(T, image, mask=tmp_path / "mask.npy")
    with pytest.raises(InputError, match="no geometry pixel of the photo is left"):
        prepare_photo(T, image, mask=np.ones((h, w), bool))


def test_a_masked_saturated_pixel_counts_once_under_mask(T):
    codes = np.full(T.image_shape + (3,), 128, np.uint8)
    p = T.pixel_index[5]
    codes.reshape(-1, 3)[p] = 255
    mask = np.zeros(T.image_shape, bool)
    mask.reshape(-1)[p] = True
    prep = prepare_photo(T, codes, mask=mask)
    assert prep.excluded == {"mask": 1, "saturated": 0, "dark": 0, "albedo": 0}


def test_load_mask_rejects_bad_input(tmp_path):
    with pytest.raises(InputError, match="file not found"):
        load_mask(tmp_path / "none.png")
    (tmp_path / "m.txt").write_text("1")
    with pytest.raises(InputError, match="unsupported mask type"):
        load_mask(tmp_path / "m.txt")
    with pytest.raises(InputError, match="must be an"):
        load_mask(np.zeros((2, 2, 2, 2)))


# -- known albedo (paper footnote 1) ----------------------------------------------------------------------


def test_transport_albedo_is_the_scene_albedo(transports):
    for a, T in transports.items():
        assert np.allclose(T.albedo, a, rtol=1e-6)


def test_albedo_image_divides_out_like_a_transport_with_the_true_albedo(transports, sky):
    # The photo shows surfaces of albedo 0.8; the scene says 0.5. Three routes, one lighting:
    #   A: prepare_photo(T_0.5, I, albedo_image=0.8) — b = I · 0.5 / 0.8;
    #   B: fit I on the transport built with the true albedo 0.8;
    #   C: fit the shading I / 0.8 on the transport of the same scene with albedo 1 (footnote 1).
    T05, T08, T1 = transports[0.5], transports[0.8], transports[1.0]
    truth = Lighting(sky.sh, sources(T05).directions, sources(T05).irradiance)
    image = T08.to_image(truth.render_on_grid(T08))
    albedo = np.full(T05.image_shape, 0.8)
    prep = prepare_photo(T05, image, albedo_image=albedo)
    assert prep.n_excluded == 0
    assert np.allclose(prep.pixels[:, 0], truth.render_on_grid(T05), rtol=1e-5)
    for name, params in (("sh", {}), ("nnl", {"max_sources": N_DIRECTIONS})):
        a = prep.fit(get_method(name, **params))
        b = get_method(name, **params).fit(T08, image)
        c = get_method(name, **params).fit(T1, image / 0.8)
        for other in (b, c):
            assert np.allclose(a.sh, other.sh, rtol=1e-4, atol=1e-6)
            assert np.allclose(a.render_on_grid(T05), other.render_on_grid(T05), rtol=1e-4, atol=1e-6)
    # The SH fit of an SH-only photo is the truth itself.
    image_sky = T08.to_image(sky.render_on_grid(T08))
    assert np.allclose(prepare_photo(T05, image_sky, albedo_image=albedo).fit(get_method("sh")).sh, sky.sh, atol=1e-5)


def test_a_per_pixel_albedo_texture_divides_out_exactly(transports, sky, tmp_path):
    # A textured surface: each pixel has its own albedo A_p, so the Lambertian photo is
    # I_p = (A_p / ρ_p) (T x)_p with ρ = 0.5 — exactly what the transport would show with albedo A.
    T05, T1 = transports[0.5], transports[1.0]
    rng = np.random.default_rng(2)
    A = rng.uniform(0.2, 1.0, T05.image_shape)
    clean = sky.render_on_grid(T05)
    photo = T05.to_image(clean * T05.from_image(A) / 0.5)
    np.save(tmp_path / "albedo.npy", A.astype(np.float32))
    for albedo in (A, tmp_path / "albedo.npy"):
        prep = prepare_photo(T05, photo, albedo_image=albedo)
        assert np.allclose(prep.pixels[:, 0], clean, rtol=1e-5)
    a = prep.fit(get_method("sh"))
    c = get_method("sh").fit(T1, np.divide(photo, A))  # shading on the white scene
    assert np.allclose(a.sh, sky.sh, atol=1e-5) and np.allclose(c.sh, sky.sh, atol=1e-5)


@pytest.fixture(scope="module")
def T_colour(chair_scene):
    return build_transport(with_albedo(chair_scene, np.array([0.6, 0.4, 0.2])), N_DIRECTIONS, 1, cache=False)


def test_rgb_photo_with_rgb_albedo(T, T_colour, sky):
    rng = np.random.default_rng(3)
    A = rng.uniform(0.3, 0.9, T.image_shape + (3,))
    tint = np.array([1.0, 0.7, 0.4])
    rgb = Lighting(sky.sh * tint[:, None], np.zeros((0, 3)), np.zeros((0, 3)))
    photo = T.to_image(rgb.render_on_grid(T) * T.from_image(A) / 0.5)
    prep = prepare_photo(T, photo, albedo_image=A)
    assert prep.pixels.shape == (T.n_pixels, 3)
    assert np.allclose(prep.fit(get_method("sh")).sh, rgb.sh, atol=1e-5)
    # A coloured scene: ρ_p,c = (0.6, 0.4, 0.2), so b = I · ρ_c / A_c.
    assert np.allclose(T_colour.albedo, [0.6, 0.4, 0.2], rtol=1e-5)
    photo = T_colour.to_image(rgb.render_on_grid(T_colour) * T_colour.from_image(A) / np.array([0.6, 0.4, 0.2]))
    assert np.allclose(prepare_photo(T_colour, photo, albedo_image=A).fit(get_method("sh")).sh, rgb.sh, atol=1e-5)
    # A gray photo with a colour map uses the map's gray albedo.
    gray = prepare_photo(T, photo.mean(axis=2), albedo_image=A)
    assert gray.pixels.shape == (T.n_pixels, 1)


def test_zero_albedo_pixels_are_excluded(T, sky):
    A = np.full(T.image_shape, 0.5)
    A[:10] = 0.0
    image = T.to_image(sky.render_on_grid(T))
    prep = prepare_photo(T, image, albedo_image=A)
    assert prep.excluded["albedo"] == int(np.sum(T.mask[:10]))
    with pytest.raises(InputError, match="albedo image must have shape"):
        prepare_photo(T, image, albedo_image=A[:, :-1])
    with pytest.raises(InputError, match="negative albedo"):
        prepare_photo(T, image, albedo_image=-A)


# -- robust fitting ---------------------------------------------------------------------------------------


def specular_blob(T, image, fraction=0.05, seed=0):
    """A bright highlight on the `fraction` of geometry pixels nearest a random pixel; (corrupted, blob rows)."""
    rng = np.random.default_rng(seed)
    w = T.image_shape[1]
    r, c = T.pixel_index // w, T.pixel_index % w
    centre = rng.integers(T.n_pixels)
    dist2 = (r - r[centre]) ** 2 + (c - c[centre]) ** 2
    blob = np.argsort(dist2, kind="stable")[: int(fraction * T.n_pixels)]
    out = image.copy()
    highlight = 1.5 * image.max() * np.exp(-dist2[blob] / (2.0 * dist2[blob].max()))
    out[blob] += highlight if image.ndim == 1 else highlight[:, None]  # white: every channel
    return out, blob


@pytest.mark.parametrize(
    "name, params, truth_kind",
    [("sh", {}, "sky"), ("nnl", {"max_sources": N_DIRECTIONS}, "sources")],
)
def test_robust_fit_ignores_a_specular_highlight(T, sky, name, params, truth_kind):
    # Measured (chair1 48², N = 240, noise σ = 0.5% of the maximum, a highlight of up to 1.5 × the
    # maximum on 5% of the pixels), RMS on the 0..255 scale over the uncorrupted pixels against the
    # clean image: SH plain 33.7, robust 0.54 (Huber) / 0.068 (Tukey); NNL plain 23.5, robust
    # 0.35 / 0.075. (Huber keeps a bounded pull c·σ from every outlier; Tukey's bisquare drops them.)
    truth = sky if truth_kind == "sky" else sources(T)
    clean = truth.render_on_grid(T)
    rng = np.random.default_rng(4)
    noisy = clean + rng.normal(0, 0.005 * clean.max(), clean.shape)
    photo, blob = specular_blob(T, noisy)
    good = np.setdiff1d(np.arange(T.n_pixels), blob)

    plain = get_method(name, **params).fit(T, photo)
    plain_err = rms255(clean[good], plain.render_on_grid(T)[good])
    assert plain_err > 10.0
    for loss, bound in (("huber", 1.0), ("tukey", 0.2)):
        method = RobustMethod(get_method(name, **params), loss=loss)
        lighting = method.fit(T, photo)
        err = rms255(clean[good], lighting.render_on_grid(T)[good])
        assert err < bound and err < plain_err / 20
        assert method.weights_.shape == (T.n_pixels,)
        assert np.all(method.weights_[blob] < 0.5)
        assert np.mean(method.weights_[good] < 0.5) < 0.03  # Gaussian tail beyond ~2.6 σ: ~1%
        assert lighting.method == "robust"
        assert (
            lighting.params["base"] == name
            and lighting.params["base_params"] == get_method(name, **params).get_params()
        )
        assert lighting.params["loss"] == loss and lighting.params["n_rejected"] >= (
            len(blob) if loss == "tukey" else 0
        )


def test_robust_fit_of_a_clean_image_is_the_plain_fit(T, T_colour, sky):
    image = sky.render_on_grid(T)
    method = RobustMethod("sh")
    lighting = method.fit(T, image)
    assert np.allclose(lighting.sh, sky.sh, atol=1e-5)
    assert np.all(method.weights_ > 0.9)
    # RGB on a coloured scene: the base method sees the same raw pixels as without the wrapper.
    rgb = Lighting(sky.sh * np.array([[1.0], [0.7], [0.4]]), np.zeros((0, 3)), np.zeros((0, 3)))
    photo, blob = specular_blob(T_colour, rgb.render_on_grid(T_colour))
    lighting = RobustMethod("sh", loss="tukey").fit(T_colour, photo)
    assert np.allclose(lighting.sh, rgb.sh, atol=1e-4)


def test_robust_fit_on_a_prepared_photo_and_json(T, sky, tmp_path):
    image = T.to_image(sky.render_on_grid(T))
    photo, _ = specular_blob(T, T.from_image(image))
    mask = np.zeros(T.image_shape, bool)
    mask[:, :8] = True
    prep = prepare_photo(T, T.to_image(photo), mask=mask)
    method = RobustMethod("sh", loss="tukey")
    lighting = prep.fit(method)
    assert method.weights_.shape == (len(prep.rows),)
    assert np.allclose(lighting.sh, sky.sh, atol=1e-4)
    path = tmp_path / "light.json"
    lighting.save(path)
    back = Lighting.load(path)
    assert np.allclose(back.render_on_grid(T), lighting.render_on_grid(T)) and back.params["base"] == "sh"


def test_robust_method_leaves_its_base_unfitted_and_validates(T, sky):
    base = get_method("sh")
    RobustMethod(base, n_iter=1).fit(T, sky.render_on_grid(T))
    assert not hasattr(base, "lighting_")
    for kwargs, message in (
        ({"base": "nope"}, "'base' parameter"),
        ({"base": "sh", "loss": "l2"}, "'loss' parameter"),
        ({"base": "sh", "n_iter": -1}, "'n_iter' parameter"),
        ({"base": "sh", "scale": 0.0}, "'scale' parameter"),
    ):
        with pytest.raises(InputError, match=message):
            RobustMethod(**kwargs).fit(T, sky.render_on_grid(T))
    method = RobustMethod("sh", scale=0.01, c=2.0, n_iter=2)
    method.fit(T, sky.render_on_grid(T))
    assert method.scale_ == 0.01 and method.n_iter_ <= 2
