"""The `sparse` method: exact recovery, off-grid refinement, shared support, scale-free λ, KKT, observability."""

import json

import numpy as np
import pytest
import trimesh
from conftest import RHO, plane_mesh, pole_scene

from sparselight.camera import Camera
from sparselight.lighting import Lighting
from sparselight.methods.sparse import SparseMethod, observability
from sparselight.plot import plot_observability
from sparselight.solvers.active_set import solve_nonneg_lasso_gram
from sparselight.metrics import rms255
from sparselight.scene import Scene, SceneObject
from sparselight.sphere import nonnegative_sh_lobes, real_sh
from sparselight.transport import build_transport


def _angle(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


@pytest.fixture(scope="module")
def grid_sources(box_transport):
    """Three grid sources of distinct colours (irradiance per RGB channel)."""
    ks = np.array([40, 170, 330])
    colours = np.array([[1.0, 0.3, 0.1], [0.1, 0.9, 0.2], [0.2, 0.3, 1.2]])
    x = np.zeros((box_transport.n_directions, 3))
    x[ks] = colours
    return ks, colours, box_transport.render_weights(x)


@pytest.fixture(scope="module")
def fitted(box_transport, grid_sources):
    method = SparseMethod(refine=False)
    lighting = method.fit(box_transport, grid_sources[2])
    return method, lighting


def test_exact_recovery_of_grid_sources(box_transport, grid_sources, fitted):
    ks, colours, image = grid_sources
    method, lighting = fitted
    assert rms255(image, lighting.render_on_grid(box_transport)) < 1.0
    # The three strongest recovered sources sit on the true grid directions, with the true colours.
    strongest = np.argsort(-lighting.irradiance.mean(axis=1))[:3]
    for k, colour in zip(ks, colours):
        n = strongest[np.argmax(lighting.directions[strongest] @ box_transport.omega[k])]
        assert np.allclose(lighting.directions[n], box_transport.omega[k], atol=1e-12)
        assert np.allclose(lighting.irradiance[n], colour, rtol=1e-3)
    # Anything else is negligible.
    rest = np.setdiff1d(np.arange(lighting.n_sources), strongest)
    assert lighting.irradiance[rest].sum() < 1e-3 * colours.sum()
    assert np.abs(lighting.sh).max() < 1e-3


def test_shared_support_across_channels_with_distinct_colours(box_transport, grid_sources, fitted):
    ks, colours, image = grid_sources
    method, lighting = fitted
    # One set of directions for all channels: each source carries a colour (C values), and the
    # lasso's support is chosen once, on the luminance.
    assert lighting.irradiance.shape == (lighting.n_sources, 3)
    assert set(ks) <= set(method.support_.tolist())
    top = lighting.irradiance[np.argsort(-lighting.irradiance.mean(axis=1))[:3]]
    chroma = top / top.sum(axis=1, keepdims=True)
    assert np.min(np.abs(chroma[:, None, :] - chroma[None, :, :]).sum(axis=2) + 10 * np.eye(3)) > 0.3


@pytest.fixture(scope="module")
def noisy_grid_image(grid_sources):
    """The grid sources' image plus white noise of σ = 1% of its maximum (seeded).

    On the noise-free image the scaled lasso's λ sits at the floor of its range (λ/λ_max = 1e-4),
    where the fixed point is never solved for; with this noise it lies at 0.036 λ_max.
    """
    image = grid_sources[2]
    return image + 0.01 * image.max() * np.random.default_rng(7).standard_normal(image.shape)


@pytest.mark.parametrize("rule", ["noise", "cv"])
def test_lambda_rule_is_scale_free(box_transport, noisy_grid_image, rule):
    from sparselight.methods.sparse._lambda import _LAMBDA_MIN_RATIO

    method = SparseMethod(rule, refine=False)
    lighting = method.fit(box_transport, noisy_grid_image)
    again = SparseMethod(rule, refine=False)
    scaled = again.fit(box_transport, 1000.0 * noisy_grid_image)
    if rule == "noise":  # the fixed point λ = σ̂ λ₀ was solved for, away from the ends of the range
        assert 100 * _LAMBDA_MIN_RATIO < method.lambda_ratio_ < 0.5
        assert np.isclose(again.noise_sigma_, 1000.0 * method.noise_sigma_, rtol=1e-9)
    assert np.isclose(again.lambda_ratio_, method.lambda_ratio_, rtol=1e-9)  # 3e-12 measured
    assert np.isclose(again.lambda_, 1000.0 * method.lambda_, rtol=1e-9)
    assert np.array_equal(again.support_, method.support_)
    assert np.allclose(scaled.directions, lighting.directions)
    assert np.allclose(scaled.irradiance, 1000.0 * lighting.irradiance, rtol=1e-6, atol=1e-9 * scaled.irradiance.max())
    assert np.allclose(scaled.sh, 1000.0 * lighting.sh, atol=1e-7 * scaled.irradiance.max())
    assert lighting.params["lambda_ratio"] == method.lambda_ratio_
    assert (len(method.cv_path_) > 0) == (rule == "cv") and (method.noise_sigma_ is None) == (rule == "cv")


def _noisy(transport, x, sigma_rel, seed):
    """Image of smooth SH light plus the grid sources x (N,), and iid Gaussian noise of σ = sigma_rel × its max."""
    sh = np.zeros(9)
    sh[0], sh[3] = 1.0, 0.3
    clean = transport.harmonic_images(2) @ sh + transport.render_weights(x)
    sigma = sigma_rel * clean.max()
    return clean + sigma * np.random.default_rng(seed).standard_normal(len(clean)), sigma


def test_noise_rule_keeps_noise_out_and_estimates_its_level(box_transport):
    """The scaled lasso on smooth light plus white noise selects no source, and σ̂ is the noise's σ.

    λ lands at λ_max (the free-SH selection takes nothing). The physical fit may still give a
    source what the noise pushed outside the cone of non-negative smooth light: measured at most
    0.9% of the sky's horizontal irradiance (≈ π Y₀ sh₀ ≈ 0.8), bounded at 2%.
    """
    for seed in range(3):
        y, sigma = _noisy(box_transport, np.zeros(box_transport.n_directions), 0.01, seed)
        method = SparseMethod(refine=False)
        lighting = method.fit(box_transport, box_transport.to_image(y))
        assert method.lambda_ratio_ == 1.0
        assert lighting.irradiance.sum() <= 0.02 * np.pi * lighting.sh[0, 0] / np.sqrt(4 * np.pi)
        assert abs(method.noise_sigma_ / sigma - 1.0) < 0.05


def test_noise_rule_is_the_scaled_lasso_fixed_point(box_transport):
    """With sources in the noise: λ = σ̂ √(2 log N max_k ‖(I − P)T_k‖²) / d, σ̂ the residual RMS of
    the lasso at that λ (recomputed here in pixel space), and the sources are all found."""
    ks = np.array([40, 170, 330])
    x = np.zeros(box_transport.n_directions)
    x[ks] = [1.0, 0.6, 0.8]
    y, sigma = _noisy(box_transport, x, 0.003, 0)
    method = SparseMethod(refine=False)
    method.fit(box_transport, box_transport.to_image(y))
    T = box_transport.T.astype(np.float64)
    H = box_transport.harmonic_images(2)
    proj = lambda v: v - H @ np.linalg.lstsq(H, v, rcond=None)[0]  # noqa: E731  (I − P) v
    R = proj(T)
    d, N = T.shape
    lam0 = np.sqrt(2 * np.log(N) * np.max(np.sum(R * R, axis=0))) / d
    s, _ = solve_nonneg_lasso_gram(R.T @ R, R.T @ proj(y), d * method.lambda_)
    sigma_hat = np.linalg.norm(proj(y) - R @ s) / np.sqrt(d)
    assert np.isclose(method.noise_sigma_, sigma_hat, rtol=1e-6)
    assert np.isclose(method.lambda_, sigma_hat * lam0, rtol=2e-4)
    assert 1.0 < method.noise_sigma_ / sigma < 1.15  # the ℓ1 bias adds a little to the noise
    assert set(ks) <= set(method.support_.tolist())


def test_selection_satisfies_kkt(box_transport, grid_sources, fitted):
    """Recompute the selection's optimality conditions at λ from scratch, in pixel space.

    The luminance y is fitted by the sources T s (s ≥ 0, penalised by dλ Σ s) and the smooth part
    H g a (a ≥ 0 on the non-negative lobes, unpenalised): min ½‖y − T s − H g a‖² + dλ Σ s.
    """
    method, _ = fitted
    T = box_transport.T.astype(np.float64)
    H = T @ (real_sh(2, box_transport.omega) * box_transport.solid_angle[:, None])
    D = np.hstack([T, H @ nonnegative_sh_lobes()])
    y = grid_sources[2].mean(axis=1) / 1.0  # gray box: chroma 1
    d, N = len(y), box_transport.n_directions
    penalty = d * method.lambda_ * (np.arange(D.shape[1]) < N)
    Q, q = D.T @ D, D.T @ y - penalty
    x, kkt = solve_nonneg_lasso_gram(Q, q, 0.0)
    assert kkt < 1e-8
    grad = Q @ x - q  # gradient of the objective above
    scale = np.abs(q).max()
    assert np.all(x >= 0)
    assert np.all(grad >= -1e-8 * scale)  # ≥ 0 at x = 0
    assert np.all(np.abs(grad[x > 0]) < 1e-8 * scale)  # = 0 where x > 0
    sources = x[:N]
    assert np.array_equal(np.flatnonzero(sources > 1e-9 * sources.max()), np.sort(method.support_))
    assert method.kkt_ < 1e-7


def test_a_solve_short_of_the_kkt_tolerance_warns_and_a_failed_one_raises(box_transport, grid_sources, monkeypatch):
    """Between KKT_TOL and KKT_FAIL the lighting is returned with a ConvergenceWarning (its violation in params)."""
    import sparselight.methods.sparse as sparse_module
    from sparselight.errors import ConvergenceWarning

    image = grid_sources[2]
    monkeypatch.setattr(sparse_module, "KKT_TOL", 0.0)
    with pytest.warns(ConvergenceWarning, match="KKT conditions met only to"):
        lighting = SparseMethod(refine=False).fit(box_transport, image)
    assert lighting.n_sources > 0 and lighting.params["kkt_violation"] >= 0
    monkeypatch.setattr(sparse_module, "KKT_FAIL", -1.0)
    with pytest.raises(RuntimeError, match="KKT conditions violated"):
        SparseMethod(refine=False).fit(box_transport, image)


@pytest.fixture(scope="module")
def pole_transport_fine():
    """A thicker pole, 2×2 sub-pixels: its shadow moves visibly within a grid cell."""
    return build_transport(pole_scene(width=64, height=64, radius=0.12), 300, 4, cache=False)


def test_off_grid_source_is_refined_to_a_fraction_of_a_cell(pole_transport_fine):
    tr = pole_transport_fine
    spacing = np.degrees(np.sqrt(np.mean(tr.solid_angle)))  # ≈ 8.3° at N = 300
    # A sun between grid directions, at 40° elevation, plus a dim sky.
    elev, az = np.radians(40.0), np.radians(33.0)
    sun = np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
    nearest = np.max(tr.omega @ sun)
    assert _angle(sun, tr.omega[np.argmax(tr.omega @ sun)]) > 0.25 * spacing  # really off the grid
    truth = Lighting(np.array([[0.3 * 2 * np.sqrt(np.pi)] + [0.0] * 8]), sun[None], np.array([[3.0]]))
    image = truth.render_on_grid(tr)
    grid = SparseMethod(refine=False).fit(tr, image)
    method = SparseMethod()
    refined = method.fit(tr, image)
    strongest = refined.directions[np.argmax(refined.irradiance[:, 0])]
    assert _angle(strongest, sun) < 0.2 * spacing
    assert method.n_traces_ <= method.max_traces
    assert refined.params["refined"] and refined.params["n_traces"] == method.n_traces_
    assert rms255(image, refined.render_on_grid(tr)) < rms255(image, grid.render_on_grid(tr))
    assert nearest < 1.0


def _toward(elev_deg, az_deg):
    e, a = np.radians(elev_deg), np.radians(az_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


@pytest.fixture(scope="module")
def ball_transport():
    """A sphere alone, seen from 37° up: no cast shadows, only its terminator."""
    from sparselight.scenes.primitives import sphere

    cam = Camera.look_at([0.0, -5.2, 4.0], [0.0, 0.0, 1.0], fov_y=26.0, width=40, height=40)
    ball = SceneObject("ball", sphere([0.0, 0.0, 1.0], 1.0, subdivisions=4), np.full(3, RHO))
    return build_transport(Scene([ball], cam, "ball"), 300, 1, cache=False)


def test_a_cluster_the_image_cannot_resolve_becomes_one_source(ball_transport):
    """Three lights 2.5° apart on an object without cast shadows, 1% noise: one source at their moment."""
    tr = ball_transport
    spacing = np.degrees(np.sqrt(np.mean(tr.solid_angle)))  # ≈ 8.3° at N = 300
    dirs = np.array(
        [_toward(40, 30), _toward(40 + 0.3 * spacing, 30), _toward(40, 30 + 0.3 * spacing / np.cos(np.radians(40)))]
    )
    E = np.array([2.0, 0.6, 0.6])
    image = tr.source_images(dirs).astype(np.float64) @ E + 0.03 * tr.harmonic_images(2)[:, 0]  # and a dim sky
    image += 0.01 * image.max() * np.random.default_rng(0).standard_normal(image.shape)
    lighting = SparseMethod().fit(tr, image)
    moment = E @ dirs  # Σ_k E_k ω_k
    near = lighting.directions @ moment / np.linalg.norm(moment) > np.cos(np.radians(1.5 * spacing))
    assert near.sum() == 1
    assert lighting.params["merged"][0]["accepted"]
    assert _angle(lighting.directions[near][0], moment / np.linalg.norm(moment)) < 0.2 * spacing
    assert abs(lighting.irradiance[near, 0][0] / np.linalg.norm(moment) - 1.0) < 0.1
    assert lighting.dominant_direction()["share"] > 0.9


def test_lights_whose_shadows_differ_are_not_merged(pole_transport_fine):
    """Two lights one grid spacing apart cast two distinct pole shadows: the merge is refused."""
    tr = pole_transport_fine
    spacing = np.degrees(np.sqrt(np.mean(tr.solid_angle)))
    dirs = np.array([_toward(40, 33), _toward(40, 33 + 1.2 * spacing / np.cos(np.radians(40)))])
    image = tr.source_images(dirs).astype(np.float64) @ np.array([3.0, 1.5])
    lighting = SparseMethod().fit(tr, image)
    tried = lighting.params["merged"][0]
    assert not tried["accepted"] and tried["merged_sources"] >= 2
    assert tried["rss_increase_sigma2"] > 2 * (2 + 1) * (tried["merged_sources"] - 1)  # the C_p bound, C = 1
    for w in dirs:  # each light keeps a source of its own
        assert np.max(lighting.directions @ w) > np.cos(np.radians(0.75 * spacing))


def test_observability_is_zero_where_shadows_fall_out_of_view():
    """A pole at the origin and a camera that sees only the ground at x ∈ [2, 4]: light from +x
    casts the pole's shadow toward −x, out of view, so the image cannot see it."""
    pole = trimesh.creation.cylinder(radius=0.1, height=2.0, sections=16)
    pole.apply_translation([0, 0, 1.0])
    cam = Camera.look_at([3, 0, 8], [3, 0, 0], up=[0, 1, 0], fov_y=14, width=32, height=32)
    scene = Scene(
        [SceneObject("ground", plane_mesh(40), np.full(3, RHO)), SceneObject("pole", pole, np.full(3, RHO))],
        cam,
        "pole-out-of-view",
    )
    tr = build_transport(scene, 200, 1, cache=False)
    obs = observability(tr)
    assert obs.shape == (200,) and np.isclose(obs.max(), 1.0)
    away = tr.omega[:, 0] > 0  # shadows toward −x: out of view
    assert np.all(np.abs(tr.T[:, away] - tr.T[:1, away]) < 1e-6)  # those images are plain shading
    assert obs[away].max() < 0.02
    toward = (tr.omega[:, 0] < -0.5) & (tr.omega[:, 2] < 0.6)  # low light from −x: shadow in view
    assert obs[toward].max() > 0.3
    # Fitted methods expose the same vector and summarise it in the lighting.
    method = SparseMethod(refine=False)
    lighting = method.fit(tr, tr.render_weights(np.eye(200)[np.flatnonzero(toward)[0]]))
    assert np.allclose(method.observability_, obs)
    summary = lighting.params["observability"]
    assert 0.0 < summary["fraction_below_0.05"] < 1.0
    json.dumps(lighting.params)


def test_plot_observability_draws(box_transport, fitted):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    method, lighting = fitted
    fig, axes = plt.subplots(1, 3)
    assert plot_observability(box_transport, method, ax=axes[0]) is axes[0]
    plot_observability(box_transport, lighting, ax=axes[1], projection="latlong")
    plot_observability(box_transport, None, ax=axes[2])
    assert axes[0].collections  # the map and the sources
    plt.close(fig)
    with pytest.raises(ValueError, match="not fitted"):
        plot_observability(box_transport, SparseMethod())


def test_lighting_round_trip_and_params(box_transport, fitted, tmp_path):
    method, lighting = fitted
    lighting.save(tmp_path / "l.json")
    again = Lighting.load(tmp_path / "l.json")
    assert np.allclose(again.render_on_grid(box_transport), lighting.render_on_grid(box_transport))
    for key in (
        "lambda",
        "lambda_ratio",
        "lambda_max",
        "lambda_rule",
        "cv_path",
        "observability",
        "source_observability",
    ):
        assert key in again.params
    assert {"basis_s", "solve_s"} <= set(lighting.timings)


def test_fixed_lambda_ratio_skips_cross_validation(box_transport, grid_sources, fitted):
    method, lighting = fitted
    fixed = SparseMethod(refine=False, lambda_ratio=method.lambda_ratio_)
    again = fixed.fit(box_transport, grid_sources[2])
    assert fixed.cv_path_.shape == (0, 3)
    assert np.array_equal(fixed.support_, method.support_)
    assert np.allclose(again.render_on_grid(box_transport), lighting.render_on_grid(box_transport))
    top = SparseMethod(refine=False, lambda_ratio=1.0)
    none = top.fit(box_transport, grid_sources[2])
    # λ_max: the free-SH selection takes no source; the cone keeps only what smooth light cannot explain.
    assert none.params["lambda_rule"].startswith("fixed") and top.lambda_ == pytest.approx(none.params["lambda_max"])
    assert none.n_sources <= len(method.support_)


# -- physical light on objects without cast shadows (issue #20) ------------------------------------


@pytest.fixture(scope="module")
def sphere_transport():
    """A lone sphere (no ground, no cast shadow anywhere), 48², N = 300, 2×2 sub-pixels."""
    from sparselight.scenes.primitives import sphere

    cam = Camera.look_at([0.0, -5.2, 3.0], [0.0, 0.0, 1.0], fov_y=24.0, width=48, height=48)
    scene = Scene([SceneObject("ball", sphere([0.0, 0.0, 1.0], 1.0, subdivisions=4), np.full(3, 0.8))], cam, "ball")
    return build_transport(scene, 300, 4, cache=False)


@pytest.mark.parametrize("elev_deg, az_deg", [(60.0, 250.0), (35.0, 300.0), (20.0, 160.0)])
def test_a_light_on_a_convex_object_comes_out_as_a_source(sphere_transport, elev_deg, az_deg):
    """One directional light (off the grid) and a weak sky on a sphere: the free harmonics would take
    the light as lobes; the physical smooth part leaves it to a source, in the right direction."""
    tr = sphere_transport
    e, a = np.radians(elev_deg), np.radians(az_deg)
    sun = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    sky = np.zeros((1, 9))
    sky[0, 0] = 0.05 * np.sqrt(4 * np.pi)  # L = 0.05: ~5% of the horizontal irradiance
    image = Lighting(sky, sun[None], [[np.pi]]).render_on_grid(tr)
    noisy = image + 0.002 * image.max() * np.random.default_rng(int(elev_deg)).standard_normal(image.shape)
    lighting = SparseMethod().fit(tr, tr.to_image(noisy))
    dominant = lighting.dominant_direction()
    half_cell = 0.5 * np.degrees(np.sqrt(np.mean(tr.solid_angle)))  # ≈ 4.2° at N = 300
    assert _angle(dominant["direction"], sun) < half_cell
    assert dominant["share"] >= 0.8 and _angle(dominant["source"]["direction"], sun) < half_cell
    assert lighting.min_radiance().min() >= 0.0


def test_recovered_radiance_is_non_negative_on_the_dense_hemisphere(box_transport, grid_sources, fitted):
    _, lighting = fitted
    assert np.all(lighting.min_radiance() >= 0.0) and np.all(lighting.irradiance >= 0.0)
    x = np.zeros(box_transport.n_directions)
    x[grid_sources[0]] = grid_sources[1].mean(axis=1)
    noisy, _ = _noisy(box_transport, x, 0.02, 7)
    assert np.all(SparseMethod().fit(box_transport, box_transport.to_image(noisy)).min_radiance() >= 0.0)
