"""The SDP (Shirdhonkar & Jacobs 2005) and Haar (Okabe et al. 2004) baselines of Mei et al. 2011 Sec. 6.1.2."""

import json

import numpy as np
import pytest
import trimesh
from scipy.optimize import nnls

from sparselight.camera import Camera
from sparselight.errors import InputError
from sparselight.lighting import Lighting
from sparselight.methods.haar import HaarMethod, cube_texel_solid_angle, haar_basis
from sparselight.methods.sdp import SDPMethod, _product_rule, domain_basis, negative_part, sdp_constraint_tensor
from sparselight.methods.sh import SHMethod
from sparselight.scene import Scene, SceneObject
from sparselight.sphere import equirect_directions, fibonacci_hemisphere, real_sh
from sparselight.transport import build_transport


def rms255(estimate, truth):
    """The paper's RMS (DESIGN.md §1) on the scale where max(truth) = 255."""
    return float(np.sqrt(np.mean((np.asarray(estimate) - truth) ** 2)) * 255.0 / np.max(truth))


@pytest.fixture(scope="module")
def transport():
    """Ground, a coloured box and a thin pole, 40×40, N = 300: cast shadows in several directions."""
    h = 6.0
    ground = trimesh.Trimesh([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], [[0, 1, 2], [0, 2, 3]], process=False)
    box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    box.apply_translation([0.6, 0.4, 0.5])
    pole = trimesh.creation.cylinder(radius=0.08, height=2.0, sections=12)
    pole.apply_translation([-0.9, -0.5, 1.0])
    objects = [
        SceneObject("ground", ground, np.full(3, 0.8)),
        SceneObject("box", box, np.array([0.8, 0.5, 0.3])),
        SceneObject("pole", pole, np.full(3, 0.7)),
    ]
    cam = Camera.look_at([4, -4, 5], [0, 0, 0.3], fov_y=50, width=40, height=40)
    return build_transport(Scene(objects, cam, "baselines"), 300, 1, cache=False)


def single_source_image(transport, z=0.6):
    """The image of one directional source of unit irradiance near elevation asin(z)."""
    k = int(np.argmin(np.abs(transport.omega[:, 2] - z)))
    return transport.render_weights(np.eye(transport.n_directions)[k])


@pytest.fixture(scope="module")
def sdp_single(transport):
    """SDP fits of a single-source image in both domains (the negative part is large there)."""
    b = single_source_image(transport)
    fits = {}
    for domain in ("hemisphere", "sphere"):
        method = SDPMethod(domain=domain)
        fits[domain] = (method, method.fit(transport, b))
    return b, fits


# -- SDP: the constraint map by quadrature ---------------------------------------------------------------


@pytest.mark.parametrize("domain", ["hemisphere", "sphere"])
def test_sdp_quadrature_is_exact(domain):
    A = sdp_constraint_tensor(10, 5, domain)
    omega, w = _product_rule(40, domain)  # a finer rule, exact to degree 40
    Y = real_sh(10, omega)
    finer = np.einsum("q,qi,qj,qk->ijk", w, Y[:, :36], Y[:, :36], Y, optimize=True)
    assert A.shape == (36, 36, 121)
    assert np.abs(A - finer).max() < 1e-12
    assert np.array_equal(A, A.transpose(1, 0, 2))
    assert _product_rule(20, domain)[1].sum() == pytest.approx(
        2 * np.pi if domain == "hemisphere" else 4 * np.pi, rel=1e-14
    )


def test_sdp_constant_lighting_closed_form():
    # Over the sphere, L = Y_0 = 1/sqrt(4π) gives M = ∫ Y_0 Y_i Y_j = δ_ij / sqrt(4π).
    A = sdp_constraint_tensor(10, 5, "sphere")
    assert np.allclose(A[:, :, 0], np.eye(36) / np.sqrt(4 * np.pi), atol=1e-14)
    # Over the hemisphere, M(Y_0) is the hemisphere Gram matrix of the degree-5 SH, over sqrt(4π).
    omega, w = fibonacci_hemisphere(20000)
    Y = real_sh(5, omega)
    G = (Y * w[:, None]).T @ Y
    assert np.allclose(sdp_constraint_tensor(10, 5, "hemisphere")[:, :, 0] * np.sqrt(4 * np.pi), G, atol=5e-4)


def test_domain_basis_is_orthonormal_on_the_hemisphere():
    S = domain_basis(10, "hemisphere", 3e-5)
    omega, w = _product_rule(20, "hemisphere")
    Q = real_sh(10, omega) @ S
    assert np.abs((Q * w[:, None]).T @ Q - np.eye(S.shape[1])).max() < 1e-6  # round-off × (1/rcond)²
    assert 100 < S.shape[1] < 121  # the nearly dependent directions are dropped
    assert np.linalg.norm(S, 2) <= (1 / 3e-5) * 1.001  # λ_max = 1: the hemisphere Gram is at most the sphere's, I
    assert np.array_equal(domain_basis(10, "sphere", 3e-5), np.eye(121))


# -- SDP: fits ----------------------------------------------------------------------------------------


def test_sdp_equals_least_squares_when_the_constraint_is_inactive(transport):
    # L = 1 + 0.3 z > 0 is an order-1 SH lighting: b lies in the span of the harmonic images.
    radiance = 1.0 + 0.3 * transport.omega[:, 2]
    b = transport.render_weights(radiance * transport.solid_angle)
    ls = SHMethod(order=10).fit(transport, b)
    assert np.linalg.eigvalsh(sdp_constraint_tensor(10, 5, "hemisphere") @ ls.sh[0]).min() > 0  # LS already feasible
    method = SDPMethod()
    sdp = method.fit(transport, b)
    assert method.min_eigenvalue_[0] > 0.5  # strictly inside: the constraint is inactive
    assert rms255(sdp.render_on_grid(transport), ls.render_on_grid(transport)) < 1e-3
    assert rms255(sdp.render_on_grid(transport), b) < 1e-3
    # Same parametrisation, same answer: the unconstrained least squares over the SDP's basis.
    S = domain_basis(10, "hemisphere", 3e-5)
    Bz = transport.T.astype(np.float64) @ ((real_sh(10, transport.omega) @ S) * transport.solid_angle[:, None])
    z, *_ = np.linalg.lstsq(Bz, b, rcond=None)
    assert rms255(Bz @ np.linalg.lstsq(S, method.coef_[0], rcond=None)[0], Bz @ z) < 1e-3
    assert sdp.params["solver_status"] == ["optimal"] and sdp.params["negative_power_fraction"] == [0.0]


@pytest.mark.parametrize("domain", ["hemisphere", "sphere"])
def test_sdp_semidefinite_constraint_holds(transport, sdp_single, domain):
    b, fits = sdp_single
    method, lighting = fits[domain]
    M = sdp_constraint_tensor(10, 5, domain) @ lighting.sh[0]  # plain SH test basis: a congruence of the solver's
    eig = np.linalg.eigvalsh(M)
    assert eig.min() >= -1e-6 * eig.max()
    assert method.min_eigenvalue_[0] >= -1e-6 * eig.max()
    assert lighting.params["min_eigenvalue"] == method.min_eigenvalue_.tolist()
    assert lighting.params["solver_status"][0] in ("optimal", "optimal_inaccurate")
    assert lighting.sh.shape == (1, 121) and lighting.n_sources == 0
    # Constrained, it fits no better than unconstrained least squares; it renders as it fitted.
    floor = rms255(SHMethod(order=10).fit(transport, b).render_on_grid(transport), b)
    assert floor - 1e-6 <= rms255(lighting.render_on_grid(transport), b) < floor + 2.0


def test_negative_part_closed_form():
    # L = 1 − 2z: min −1 at the zenith; over the hemisphere (dω = 2π dz) ∫|L| = π, ∫max(0, −L) = π/2.
    c = np.zeros(4)
    c[0], c[2] = np.sqrt(4 * np.pi), -2.0 * np.sqrt(4 * np.pi / 3)
    min_radiance, fraction = negative_part(c)
    assert min_radiance[0] == pytest.approx(-1.0, abs=1e-3)
    assert fraction[0] == pytest.approx(0.5, abs=1e-3)


def test_sdp_negative_part_is_measured_and_reported(transport, sdp_single, capsys):
    b, fits = sdp_single
    omega = equirect_directions(512, 256)[:128].reshape(-1, 3)  # upper half of a lat-long map
    weight = np.repeat(np.sin(np.pi * (np.arange(128) + 0.5) / 256), 512)  # ∝ texel solid angle
    for domain, (method, lighting) in fits.items():
        min_radiance = lighting.params["min_radiance"][0]
        fraction = lighting.params["negative_power_fraction"][0]
        L = real_sh(10, omega) @ lighting.sh[0]
        with capsys.disabled():
            print(
                f"\nSDP ({domain}), one directional source: min L = {min_radiance:.3f} (max L = {L.max():.3f}), "
                f"negative power fraction = {fraction:.3f}, RMS = {rms255(lighting.render_on_grid(transport), b):.2f}"
            )
        assert min_radiance == pytest.approx(L.min(), abs=0.02 * np.abs(L).max())
        independent = np.sum(weight * np.maximum(-L, 0)) / np.sum(weight * np.abs(L))
        assert fraction == pytest.approx(independent, abs=0.01)
        assert 0.0 <= fraction < 1.0
        assert method.min_radiance_[0] == min_radiance and method.negative_power_fraction_[0] == fraction
    # The constraint is only necessary: a single source leaves negative light in both forms.
    assert all(lighting.params["min_radiance"][0] < 0 for _, lighting in fits.values())


def test_sdp_rgb_is_per_channel_and_round_trips(transport):
    # A lower order keeps this test fast; the per-channel code path is the same at order 10.
    x, y, z = transport.omega.T
    radiance = np.stack([1.0 + 0.3 * z, 0.5 + 0.1 * x, 0.8 - 0.2 * y], axis=1)
    point = transport.render_weights(np.eye(transport.n_directions)[17])
    b = transport.render_weights(radiance * transport.solid_angle[:, None]) + 0.5 * point[:, None] * transport.chroma
    method = SDPMethod(order=6, psd_order=3)
    lighting = method.fit(transport, b)
    assert lighting.sh.shape == (3, 49) and len(lighting.params["solver_status"]) == 3
    assert np.all(method.min_eigenvalue_ >= -1e-6 * np.abs(method.coef_).max())
    gray = SDPMethod(order=6, psd_order=3).fit(transport, b[:, 1] / transport.chroma[:, 1])
    assert np.allclose(gray.sh[0], lighting.sh[1], rtol=1e-9, atol=1e-9 * np.abs(gray.sh).max())
    assert rms255(lighting.render_on_grid(transport), b) < 10
    doc = json.loads(json.dumps(lighting.to_dict()))
    again = Lighting.from_dict(doc)
    assert np.array_equal(again.render_on_grid(transport), lighting.render_on_grid(transport))
    assert again.params == lighting.params and again.method == "sdp"


def test_sdp_parameters_are_validated(transport):
    message = "The 'domain' parameter of SDPMethod must be one of 'hemisphere', 'sphere'. Got 'upper' instead."
    with pytest.raises(InputError, match=message):
        SDPMethod(domain="upper").fit(transport, np.ones(transport.n_pixels))
    with pytest.raises(InputError, match="'solver' parameter"):
        SDPMethod(solver="mosek").fit(transport, np.ones(transport.n_pixels))


def test_black_image_gives_zero_lighting(transport):
    lighting = SDPMethod().fit(transport, np.zeros(transport.n_pixels))
    assert np.all(lighting.sh == 0) and lighting.params["solver_used"] == ["none"]
    assert HaarMethod().fit(transport, np.zeros(transport.n_pixels)).n_sources == 0


# -- Haar: the basis ------------------------------------------------------------------------------------


def test_cube_texel_solid_angles_close_the_sphere():
    for F in (2, 16, 64):
        assert 6 * cube_texel_solid_angle(F).sum() == pytest.approx(4 * np.pi, rel=1e-13)
    basis = haar_basis(102, 16)
    assert basis.solid_angle.sum() == pytest.approx(2 * np.pi, rel=1e-13)
    assert basis.n_basis == 102 and basis.n_texels == 768
    assert list(np.bincount(basis.level + 1)) == [12, 36, 54]  # coarse to fine
    assert np.all(np.diff(basis.level) >= 0)


def test_haar_basis_is_orthonormal_in_solid_angle_by_quadrature():
    F, sub = 16, 8
    basis = haar_basis(102, F)
    # Independent quadrature: sub × sub midpoints per texel, dω = du dv / (1 + u² + v²)^{3/2}.
    t = (np.arange(sub) + 0.5) / sub
    edges = -1.0 + 2.0 * np.arange(F) / F
    u = (edges[:, None] + (2.0 / F) * t[None, :]).ravel()
    du = 2.0 / (F * sub)
    jac = du * du / (1.0 + u[:, None] ** 2 + u[None, :] ** 2) ** 1.5  # (F·sub, F·sub) on one face
    sa_face = jac.reshape(F, sub, F, sub).sum(axis=(1, 3))
    # Map every texel above the horizon to its face-texel solid angle via its centre direction.
    d = basis.texel_directions
    a = np.max(np.abs(d), axis=1, keepdims=True)
    p = d / a  # central projection onto the cube: the two in-face coordinates are the non-unit ones
    coords = np.sort(np.where(np.isclose(np.abs(p), 1.0), 9.0, p), axis=1)[:, :2]
    idx = np.clip(np.floor((coords + 1.0) * F / 2).astype(int), 0, F - 1)
    sa = sa_face[idx[:, 0], idx[:, 1]]
    assert np.allclose(sa, basis.solid_angle, rtol=2e-4)
    gram = basis.values.T @ (sa[:, None] * basis.values)
    assert np.abs(gram - np.eye(102)).max() < 2e-4
    # And exactly, with the exact texel solid angles.
    exact = basis.values.T @ (basis.solid_angle[:, None] * basis.values)
    assert np.abs(exact - np.eye(102)).max() < 1e-12


def test_haar_texel_lookup_matches_solid_angles():
    basis = haar_basis(102, 16)
    assert np.array_equal(basis.texel_of(basis.texel_directions), np.arange(basis.n_texels))
    omega, _ = fibonacci_hemisphere(100000)
    counts = np.bincount(basis.texel_of(omega), minlength=basis.n_texels)
    expected = len(omega) * basis.solid_angle / (2 * np.pi)
    assert np.all(np.abs(counts - expected) < 0.1 * expected)  # Fibonacci points: a few per texel edge
    per_root = counts.reshape(12, -1).sum(axis=1)  # each quarter face covers π/6 sr
    assert np.all(np.abs(per_root - len(omega) / 12) < 0.01 * len(omega) / 12)
    assert np.all(basis.texel_of(np.array([[0, 0, -1.0], [1.0, 0, 0]])) == -1)
    assert np.all(basis.evaluate(np.array([[0, 0, -1.0]])) == 0)


def test_haar_basis_size_is_checked():
    with pytest.raises(InputError, match=r"n_basis must be in \[1, 48\] for face_size=4"):
        haar_basis(102, 4)
    with pytest.raises(InputError, match="'face_size' parameter of HaarMethod"):
        HaarMethod(face_size=12).fit(None, None)


# -- Haar: fits ------------------------------------------------------------------------------------------


def in_span_truth(transport, rng, channels=1):
    """Coefficients whose lighting is ≥ 0.1 everywhere, and the image B c scaled to max 255."""
    basis = haar_basis(102, 16)
    c = rng.normal(size=(channels, 102))
    c[:, :12] = 0.0
    low = (c @ basis.values.T).min(axis=1)
    c[:, :12] = np.sqrt(np.pi / 6) * (0.1 - low)[:, None]  # each scaling function is 1/sqrt(π/6) on its root
    B = transport.T.astype(np.float64) @ (basis.evaluate(transport.omega) * transport.solid_angle[:, None])
    b = B @ c.T
    return c * 255.0 / b.max(), b * 255.0 / b.max(), B


def test_haar_recovers_a_lighting_in_its_span(transport, rng):
    c_true, b, B = in_span_truth(transport, rng)
    assert (c_true @ haar_basis(102, 16).values.T).min() > 0
    method = HaarMethod()
    lighting = method.fit(transport, b[:, 0])
    error = rms255(lighting.render_on_grid(transport), b[:, 0])
    print(f"\nHaar, lighting in its span: RMS = {error:.2e} (255 scale)")
    assert error < 1.0
    assert method.coef_.shape == (1, 102) and method.basis_.n_basis == 102
    assert method.texel_radiance_.min() >= -1e-9 * method.texel_radiance_.max()
    assert np.all(lighting.irradiance >= 0)
    # The sources render exactly as the fit: T E = B c.
    assert rms255(lighting.render_on_grid(transport), B @ method.coef_[0]) < 1e-3


def test_haar_is_nonnegative_and_matches_nnls_on_complete_levels(transport):
    # With 48 functions (scaling + level 0) the span is "constant on each of 48 regions", the
    # constraint is "each region ≥ 0", and the fit is an NNLS over the region images.
    b = single_source_image(transport)
    b *= 255.0 / b.max()
    method = HaarMethod(n_basis=48)
    lighting = method.fit(transport, b)
    assert method.texel_radiance_.min() >= -1e-9 * method.texel_radiance_.max()
    assert np.all(lighting.irradiance >= 0)
    basis = method.basis_
    regions, region_of = np.unique(np.round(basis.values, 12), axis=0, return_inverse=True)
    assert len(regions) == 48
    texel = basis.texel_of(transport.omega)
    R = transport.T.astype(np.float64) @ (np.eye(48)[region_of.ravel()[texel]] * transport.solid_angle[:, None])
    u, _ = nnls(R, b)
    assert rms255(lighting.render_on_grid(transport), R @ u) < 1e-2
    assert rms255(lighting.render_on_grid(transport), b) == pytest.approx(rms255(R @ u, b), abs=1e-3)


def test_haar_rgb_is_per_channel_and_round_trips(transport, rng):
    c_true, b, _ = in_span_truth(transport, rng, channels=3)
    image = b * transport.chroma  # what an RGB scene shows
    method = HaarMethod()
    lighting = method.fit(transport, image)
    assert lighting.channels == 3 and method.coef_.shape == (3, 102)
    assert rms255(lighting.render_on_grid(transport), image) < 1.0
    gray = HaarMethod().fit(transport, b[:, 2])
    assert np.allclose(
        gray.render_on_grid(transport), lighting.render_on_grid(transport)[:, 2] / transport.chroma[:, 2], atol=1e-3
    )
    doc = json.loads(json.dumps(lighting.to_dict()))
    again = Lighting.from_dict(doc)
    assert np.array_equal(again.render_on_grid(transport), lighting.render_on_grid(transport))
    assert again.method == "haar" and again.params["n_basis"] == 102


def test_haar_fit_is_repeatable_and_leaves_inputs_alone(transport, rng):
    _, b, _ = in_span_truth(transport, rng)
    image = b[:, 0].copy()
    method = HaarMethod(n_basis=60, face_size=8)
    first = method.fit(transport, image)
    second = method.fit(transport, image)
    assert np.array_equal(image, b[:, 0]) and method.get_params() == {"n_basis": 60, "face_size": 8, "solver": "auto"}
    assert np.array_equal(first.irradiance, second.irradiance)
    with pytest.raises(ValueError):
        method.fit(transport, np.full(transport.n_pixels, np.nan))
