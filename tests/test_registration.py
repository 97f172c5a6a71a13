"""Camera registration from 2-D ↔ 3-D points (paper Sec. 6.3.2): accuracy, bad clicks, refusals, degeneracy, files."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sparselight.camera import Camera
from sparselight.errors import InputError
from sparselight.registration import camera_to_json, load_points, register_camera
from sparselight.scene import builtin_scene
from sparselight.scenes import BUILTIN_SCENES

SIGMA_PX = 0.5


@pytest.fixture(scope="module")
def chair():
    """chair1's own camera (128², f ≈ 223 px) and its eight registration corners."""
    return builtin_scene("chair1").camera, np.array(BUILTIN_SCENES["chair1"].markers)


def pose_errors(truth, estimate):
    """(rotation error in degrees, camera-centre error in scene units)."""
    angle = np.degrees(Rotation.from_matrix(estimate.R @ truth.R.T).magnitude())
    return angle, float(np.linalg.norm(estimate.center - truth.center))


def test_noise_free_markers_give_the_camera_exactly(chair):
    cam, X = chair
    uv, _ = cam.project(X)
    reg = register_camera(X, uv, cam.K, cam.width, cam.height)
    rot, centre = pose_errors(cam, reg.camera)
    assert rot < 1e-8 and centre < 1e-9
    assert reg.reprojection_rms_px < 1e-8 and reg.inliers.all()
    assert np.allclose(reg.camera.K, cam.K) and (reg.camera.width, reg.camera.height) == (128, 128)


@pytest.mark.parametrize("size, max_rot_deg, max_centre_m", [(128, 2.5, 0.12), (1024, 0.3, 0.012)])
def test_recovers_the_chair1_camera_from_noisy_clicks(chair, size, max_rot_deg, max_centre_m):
    # σ = 0.5 px per axis. Measured over 50 trials at 128² (the scene's own size; the corners span
    # ~60 px): rotation error median 0.87°, max 2.0°; centre error median 0.034 m, max 0.081 m at a
    # distance of ~2.5 m. At 1024² (a photo's resolution): median 0.076°, max 0.20°; 2.8 mm, 7.5 mm.
    cam0, X = chair
    cam = cam0.resized(size, size)
    uv, _ = cam.project(X)
    rng = np.random.default_rng(20110)
    for _ in range(3):
        reg = register_camera(X, uv + rng.normal(0, SIGMA_PX, uv.shape), cam.K, size, size)
        rot, centre = pose_errors(cam, reg.camera)
        assert rot < max_rot_deg and centre < max_centre_m
        assert reg.inliers.all()  # no honest click is rejected
        assert 0.1 < reg.reprojection_rms_px < 1.0  # 8 points, 6 parameters: E[rms] = σ·sqrt(2·10/16)
        assert reg.residuals_px.shape == (8,)


@pytest.mark.parametrize("bad", [0, 2, 5])
def test_one_bad_click_is_rejected_and_reported(chair, bad):
    cam, X = chair
    uv, _ = cam.project(X)
    rng = np.random.default_rng(bad)
    x = uv + rng.normal(0, SIGMA_PX, uv.shape)
    x[bad] += [9.0, -8.0]  # 12 px off
    reg = register_camera(X, x, cam.K, cam.width, cam.height)
    assert list(reg.outliers) == [bad]
    assert reg.residuals_px[bad] > 8.0
    assert reg.reprojection_rms_px < 1.0
    rot, centre = pose_errors(cam, reg.camera)
    assert rot < 2.5 and centre < 0.12
    assert f"point {bad} rejected" in reg.summary() and "threshold 3.72 px" in reg.summary()
    # Without the consensus step the bad click drags the pose, and the RMS bound refuses that camera.
    with pytest.raises(InputError, match="reprojection RMS of .* over 2 × the click σ of 1 px"):
        register_camera(X, x, cam.K, cam.width, cam.height, robust=False)


def test_couch_marker_balls(chair):
    cam = builtin_scene("couch").camera
    X = np.array(BUILTIN_SCENES["couch"].markers)
    uv, _ = cam.project(X)
    x = uv + np.random.default_rng(7).normal(0, SIGMA_PX, uv.shape)
    x[3] += [0.0, 11.0]
    reg = register_camera(X, x, cam.K, cam.width, cam.height)
    assert list(reg.outliers) == [3]
    rot, centre = pose_errors(cam, reg.camera)
    assert rot < 4.0 and centre < 0.3  # 7 balls, 4 m away: measured max 3.3°, 0.24 m over 50 trials


def scatter(cam, k, rng):
    """k points on the ground and in the volume around the chair that cam sees, (k, 3)."""
    out = []
    while len(out) < k:
        P = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.choice([0.0, rng.uniform(0, 1)])])
        uv, depth = cam.project(P[None])
        if depth[0] > 0 and np.all((uv > 0.05 * cam.width) & (uv < 0.95 * cam.width)):
            out.append(P)
    return np.array(out)


@pytest.fixture(scope="module")
def chair16(chair):
    """chair1's camera (128²) and 16 points: the eight corners and eight scattered points."""
    cam, corners = chair
    return cam, np.vstack([corners, scatter(cam, 8, np.random.default_rng(11))])


# Bad clicks of 13–14 px (3.7 × the default inlier threshold) on a corner and two scattered points.
BAD = [3, 12, 9]
OFFSETS = np.array([[12.0, -7.0], [-9.0, -11.0], [6.0, 13.0]])


@pytest.mark.parametrize("n_bad", [1, 2, 3])
def test_bad_clicks_among_16_points_are_rejected_and_the_camera_kept(chair16, n_bad):
    # Measured over 200 noise draws (σ = 0.5 px) each: the bad clicks, and only they, rejected in
    # 200/200; rotation error median 0.25°, max 0.85°; centre error median 0.012 m, max 0.040 m at ~2.3 m
    # (the same as with no bad click: 0.64°, 0.027 m).
    cam, X = chair16
    uv, _ = cam.project(X)
    rng = np.random.default_rng(100 + n_bad)
    for _ in range(3):
        x = uv + rng.normal(0, SIGMA_PX, uv.shape)
        x[BAD[:n_bad]] += OFFSETS[:n_bad]
        reg = register_camera(X, x, cam.K, cam.width, cam.height)
        assert list(reg.outliers) == sorted(BAD[:n_bad])
        assert np.all(reg.residuals_px[reg.outliers] > reg.inlier_threshold_px)
        assert np.all(reg.residuals_px[reg.inliers] <= reg.inlier_threshold_px)
        assert reg.reprojection_rms_px < 1.0
        rot, centre = pose_errors(cam, reg.camera)
        assert rot < 1.5 and centre < 0.06
    # Ordinary least squares on all points is dragged off and refused.
    with pytest.raises(InputError, match="reprojection RMS"):
        register_camera(X, x, cam.K, cam.width, cam.height, robust=False)


def test_two_bad_clicks_among_the_eight_corners(chair):
    # The case of issue #17: the former fit (soft-ℓ1 and one leave-one-out rejection) returned a
    # camera ~10° off at 5 px RMS here and rejected nothing.
    cam, X = chair
    uv, _ = cam.project(X)
    x = uv + np.random.default_rng(0).normal(0, SIGMA_PX, uv.shape)
    x[1] += [10.0, -8.0]
    x[4] += [-9.0, 11.0]
    reg = register_camera(X, x, cam.K, cam.width, cam.height)
    assert list(reg.outliers) == [1, 4]
    rot, centre = pose_errors(cam, reg.camera)
    assert rot < 2.5 and centre < 0.12
    # A third bad click leaves 5 agreeing points: too few to outvote three.
    x[6] += [0.0, -12.0]
    with pytest.raises(InputError, match=r"only 5 of the 8 points agree on a camera .* needs 6 .* points 1, 4, 6 disa"):
        register_camera(X, x, cam.K, cam.width, cam.height)


def test_swapped_pairs_are_rejected_or_refused(chair16, tmp_path):
    cam, X = chair16
    uv, _ = cam.project(X)
    x = uv + np.random.default_rng(4).normal(0, SIGMA_PX, uv.shape)
    for i, j in ((0, 5), (9, 13)):  # 67 and 89 px apart in the image
        x[[i, j]] = x[[j, i]]
    reg = register_camera(X, x, cam.K, cam.width, cam.height)
    assert list(reg.outliers) == [0, 5, 9, 13]
    rot, centre = pose_errors(cam, reg.camera)
    assert rot < 1.5 and centre < 0.06
    # Among the eight corners alone, two swapped pairs leave four consistent points: refused, the
    # message naming the points file.
    corners = x[:8].copy()
    corners[[2, 7]] = uv[[7, 2]]
    points = tmp_path / "POINTS.json"
    with pytest.raises(InputError, match=r"^.*POINTS\.json: only 4 of the 8 points agree on a camera"):
        register_camera(X[:8], corners, cam.K, cam.width, cam.height, source=points)


@pytest.mark.parametrize("n_bad", [8, 12])
def test_too_many_bad_clicks_are_refused(chair16, n_bad):
    # Half of the points or more off: no consensus is trusted, whichever camera the rest agree on.
    cam, X = chair16
    uv, _ = cam.project(X)
    rng = np.random.default_rng(n_bad)
    x = uv + rng.normal(0, SIGMA_PX, uv.shape)
    bad = rng.choice(len(X), n_bad, replace=False)
    angle = rng.uniform(0, 2 * np.pi, n_bad)
    x[bad] += 15.0 * np.column_stack([np.cos(angle), np.sin(angle)])
    with pytest.raises(InputError, match="points agree on a camera"):
        register_camera(X, x, cam.K, cam.width, cam.height)


def test_five_points_cannot_outvote_a_bad_click(chair):
    cam, X = chair
    uv, _ = cam.project(X[:5])
    uv[2] += [9.0, 9.0]
    with pytest.raises(InputError, match="only 4 of the 5 points agree .* point"):
        register_camera(X[:5], uv, cam.K, cam.width, cam.height)


def test_the_click_sigma_sets_the_threshold_and_the_rms_bound(chair16):
    cam, X = chair16
    uv, _ = cam.project(X)
    x = uv + np.random.default_rng(9).normal(0, 1.5, uv.shape)  # honest but coarse clicks, σ = 1.5 px
    reg = register_camera(X, x, cam.K, cam.width, cam.height, click_sigma_px=1.5)
    assert reg.inliers.all() and reg.inlier_threshold_px == pytest.approx(1.5 * np.sqrt(2 * np.log(1000)))
    # Stated 3 × too precise: the least-squares fit of all of them is over the RMS bound. (The consensus
    # fit instead rejects the honest clicks beyond 1.86 px and lists them; refusal needs half of them off.)
    with pytest.raises(InputError, match=r"RMS of 2\.\d+ px, over 2 × the click σ of 0.5 px"):
        register_camera(X, x, cam.K, cam.width, cam.height, click_sigma_px=0.5, robust=False)
    for bad in (0, -1.0, np.nan, True, "1"):
        with pytest.raises(InputError, match=r"click_sigma_px \(--click-sigma\) must be a positive number"):
            register_camera(X, x, cam.K, cam.width, cam.height, click_sigma_px=bad)


def test_bad_clicks_with_intrinsics(chair):
    cam0, corners = chair
    cam = cam0.resized(1024, 1024)
    X = np.vstack([corners, scatter(cam, 12, np.random.default_rng(3))])
    uv, _ = cam.project(X)
    x = uv + np.random.default_rng(5).normal(0, SIGMA_PX, uv.shape)
    x[[2, 10]] += [[40.0, -25.0], [-30.0, 35.0]]
    guess = cam.K.copy()
    guess[:2, :2] *= 1.15
    guess[:2, 2] += [30.0, -20.0]
    reg = register_camera(X, x, guess, 1024, 1024, refine_intrinsics=True)
    assert list(reg.outliers) == [2, 10]
    assert abs(reg.camera.K[0, 0] / cam.K[0, 0] - 1) < 0.02 and pose_errors(cam, reg.camera)[0] < 0.5


def test_many_points_draw_minimal_sets_from_the_seed(chair):
    cam, corners = chair
    X = np.vstack([corners, scatter(cam, 22, np.random.default_rng(8))])  # C(30, 3) > 2000: drawn sets
    uv, _ = cam.project(X)
    x = uv + np.random.default_rng(6).normal(0, SIGMA_PX, uv.shape)
    x[[1, 17, 25]] += [[14.0, 3.0], [-4.0, 15.0], [11.0, -11.0]]
    a = register_camera(X, x, cam.K, cam.width, cam.height, seed=1)
    b = register_camera(X, x, cam.K, cam.width, cam.height, seed=1)
    c = register_camera(X, x, cam.K, cam.width, cam.height, seed=2)
    assert np.array_equal(a.camera.R, b.camera.R) and np.array_equal(a.camera.t, b.camera.t)
    for reg in (a, c):
        assert list(reg.outliers) == [1, 17, 25]
        assert max(pose_errors(cam, reg.camera)) < 1.0
    assert np.allclose(a.camera.t, c.camera.t, atol=1e-6)  # the same inliers: the same least-squares camera


def test_four_points_suffice_without_noise(chair):
    cam, X = chair
    for subset in ([0, 1, 2, 4], [4, 5, 6, 7]):
        uv, _ = cam.project(X[subset])
        reg = register_camera(X[subset], uv, cam.K, cam.width, cam.height)
        assert max(pose_errors(cam, reg.camera)) < 1e-8


def test_coplanar_points_fix_the_pose(chair):
    cam, _ = chair
    P = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, -0.3, 0], [-0.4, 0.6, 0]])
    uv, _ = cam.project(P)
    reg = register_camera(P, uv, cam.K, cam.width, cam.height)
    assert max(pose_errors(cam, reg.camera)) < 1e-8
    with pytest.raises(InputError, match="coplanar"):
        register_camera(P, uv, cam.K, cam.width, cam.height, refine_intrinsics=True)


def test_refines_intrinsics_from_a_wrong_guess(chair):
    # 9 parameters need points spread over the image: the 8 corners plus 12 points on the ground
    # and in the volume around the chair, at 1024². Measured over 10 trials (σ = 0.5 px): f within
    # 0.4% (median) / 1.0% (max), principal point within 4.6 / 9.7 px, rotation 0.19° / 0.34°.
    cam0, corners = chair
    cam = cam0.resized(1024, 1024)
    rng = np.random.default_rng(3)
    extra = []
    while len(extra) < 12:
        P = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.choice([0.0, rng.uniform(0, 1)])])
        uv, depth = cam.project(P[None])
        if depth[0] > 0 and np.all((uv > 30) & (uv < 994)):
            extra.append(P)
    X = np.vstack([corners, extra])
    uv, _ = cam.project(X)
    guess = cam.K.copy()
    guess[0, 0] *= 1.15
    guess[1, 1] *= 1.15
    guess[:2, 2] += [30.0, -20.0]
    exact = register_camera(X, uv, guess, 1024, 1024, refine_intrinsics=True)
    assert np.allclose(exact.camera.K, cam.K, rtol=1e-8) and max(pose_errors(cam, exact.camera)) < 1e-7
    reg = register_camera(X, uv + rng.normal(0, SIGMA_PX, uv.shape), guess, 1024, 1024, refine_intrinsics=True)
    assert abs(reg.camera.K[0, 0] / cam.K[0, 0] - 1) < 0.02
    assert np.allclose(reg.camera.K[1, 1] / reg.camera.K[0, 0], 1.0)  # fx = fy kept
    assert np.all(np.abs(reg.camera.K[:2, 2] - cam.K[:2, 2]) < 15.0)
    assert pose_errors(cam, reg.camera)[0] < 0.5
    # Pose only with the wrong K cannot fit the noise-free clicks (3.5 px RMS over all 20): refused
    # once the clicks' σ is stated (with the default σ = 1 px it keeps 14 points at 1.8 px RMS and
    # reports the other 6 as outliers).
    with pytest.raises(InputError, match="reprojection RMS|agree on a camera"):
        register_camera(X, uv, guess, 1024, 1024, click_sigma_px=SIGMA_PX)
    with pytest.raises(InputError, match=r"reprojection RMS of 3\.[45]"):
        register_camera(X, uv, guess, 1024, 1024, robust=False)


def test_initial_camera_is_used(chair):
    cam, X = chair
    uv, _ = cam.project(X)
    near = Camera(
        K=cam.K, R=Rotation.from_rotvec([0.05, -0.03, 0.02]).as_matrix() @ cam.R, t=cam.t + 0.05, width=128, height=128
    )
    reg = register_camera(X, uv, cam.K, 128, 128, initial=near)
    assert max(pose_errors(cam, reg.camera)) < 1e-8
    with pytest.raises(InputError, match="initial must be a Camera"):
        register_camera(X, uv, cam.K, 128, 128, initial="camera.json")


def test_rejects_degenerate_input(chair):
    cam, X = chair
    uv, _ = cam.project(X)
    with pytest.raises(InputError, match="at least 4 point pairs"):
        register_camera(X[:3], uv[:3], cam.K, 128, 128)
    with pytest.raises(InputError, match="at least 6 point pairs"):
        register_camera(X[:5], uv[:5], cam.K, 128, 128, refine_intrinsics=True)
    line = np.outer(np.linspace(0, 1, 6), [1.0, 0.5, 0.2]) + [0, 0, 0.4]
    with pytest.raises(InputError, match="collinear"):
        register_camera(line, cam.project(line)[0], cam.K, 128, 128)
    bad = uv.copy()
    bad[2, 1] = np.nan
    with pytest.raises(InputError, match="point 2 has NaN"):
        register_camera(X, bad, cam.K, 128, 128)
    with pytest.raises(InputError, match="pair up"):
        register_camera(X, uv[:-1], cam.K, 128, 128)
    with pytest.raises(InputError, match=r"shape \(n, 2\)"):
        register_camera(X, uv[:, :1], cam.K, 128, 128)
    with pytest.raises(InputError, match="K must be"):
        register_camera(X, uv, -cam.K, 128, 128)


def test_clicks_of_a_camera_among_the_points_are_refused(chair):
    _, X = chair
    # Clicks that only a camera standing among the points explains: half of them lie behind it. A
    # camera in front explains at most 4 of the 8 (too few to reject the rest), the least-squares fit
    # of all 8 is 160 px RMS off.
    centre = X.mean(axis=0)
    inside = Camera.look_at(centre, centre + [1.0, 0.2, 0.0], fov_y=60, width=128, height=128)
    uv, depth = inside.project(X)
    assert np.any(depth < 0) and np.any(depth > 0)
    with pytest.raises(InputError, match="only 4 of the 8 points agree on a camera .* pair up"):
        register_camera(X, uv, inside.K, 128, 128)
    with pytest.raises(InputError, match="reprojection RMS"):
        register_camera(X, uv, inside.K, 128, 128, robust=False)


def test_points_file_and_camera_file_round_trip(chair, tmp_path):
    cam, X = chair
    uv, _ = cam.project(X)
    x = uv + np.random.default_rng(1).normal(0, SIGMA_PX, uv.shape)
    path = tmp_path / "POINTS.json"
    path.write_text(json.dumps({"pairs": [[p.tolist(), q.tolist()] for p, q in zip(X, x)]}))
    X2, x2 = load_points(path)
    assert np.array_equal(X2, X) and np.array_equal(x2, x)

    reg = register_camera(X2, x2, cam.K, cam.width, cam.height)
    doc = json.loads(json.dumps(camera_to_json(reg)))
    assert set(doc) == {"K", "R", "t", "width", "height", "reprojection_rms_px"}
    assert doc["reprojection_rms_px"] == pytest.approx(reg.reprojection_rms_px)
    back = Camera.from_dict(doc)
    assert np.allclose(back.project(X)[0], reg.camera.project(X)[0], atol=1e-9)


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        ('{"points": []}', "unknown key 'points'; allowed keys: pairs"),
        ('{"pairs": {}}', "pairs: expected a list"),
        ('{"pairs": [[[0, 0, 0], [1, 2]], [[0, 0], [1, 2]]]}', r"pairs\[1\]\[0\]: expected at least 3 items"),
        ('{"pairs": [[[0, 0, 0], [1, "a"]]]}', r"pairs\[0\]\[1\]\[1\]: expected a number"),
        ('{"pairs": [], "K": 1}', "unknown key 'K'"),
    ],
)
def test_bad_points_files_name_the_file(tmp_path, content, message):
    path = tmp_path / "POINTS.json"
    path.write_text(content)
    with pytest.raises(InputError, match=message) as info:
        load_points(path)
    assert "POINTS.json" in str(info.value)
    with pytest.raises(InputError, match="file not found"):
        load_points(tmp_path / "missing.json")
