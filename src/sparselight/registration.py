"""Camera registration from 2-D ↔ 3-D feature points (paper Sec. 6.3.2).

The paper registers each photo to its CAD model with "a simplified pinhole camera model with six
parameters" — rotation and translation with known intrinsics — "by minimizing the distance between
the feature points on the image and the corresponding feature points from the 3D model" (eight
chair corners, seven marker balls on the couch). `register_camera` does exactly that, by nonlinear
least squares on the reprojection error, and optionally refines the intrinsics (f = fx = fy up to
the given aspect ratio, cx, cy) as well.

Conventions (DESIGN.md §1, `sparselight.camera`): world-to-camera x_cam = R x + t, OpenCV frame
(x right, y down, z forward); pixels are continuous (u, v) = (column, row) with pixel centres at
+½ — a tool that reports the integer index (c, r) of the clicked pixel means (c + ½, r + ½).

Files:

- POINTS.json (`load_points`): ``{"pairs": [[[x, y, z], [u, v]], ...]}`` — world point, pixel.
- CAMERA.json (`camera_to_json`): ``{"K": 3×3, "R": 3×3, "t": [3], "width": W, "height": H,
  "reprojection_rms_px": e}``, which `Camera.from_dict` (and so a scene file's ``camera``) accepts.
"""

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .camera import Camera
from .errors import InputError
from .schema import load

__all__ = ["Registration", "register_camera", "load_points", "camera_to_json"]

MIN_POINTS = 4  # 6 unknowns, 2 equations per point: 3 points leave up to 4 poses (P3P), 4 fix one
MIN_POINTS_INTRINSICS = 6  # 9 unknowns; 5 points would leave one equation of redundancy

# Degeneracy thresholds on the singular values s1 ≥ s2 ≥ s3 of the centred 3-D points (relative to s1).
# Collinear points leave the rotation about their line free; coplanar points fix a pose but not the
# principal point together with the focal length (a plane's homography has 8 degrees of freedom).
_COLLINEAR = 1e-3
_COPLANAR = 1e-3
# A solution whose column-scaled Jacobian has condition number above this does not determine the camera.
_MAX_CONDITION = 1e8

# Robust stage: soft-ℓ1 loss, quadratic below _F_SCALE_PX pixels and linear above, so that one bad
# click pulls the fit with a bounded force. Then the point with the largest leave-one-out prediction
# error (its distance from where the other points' fit projects it) is rejected when that error
# exceeds max(_OUTLIER_MIN_PX, _OUTLIER_FACTOR × the RMS of the others' residuals). Measured on the
# chair1 and couch markers at 128² with σ = 0.5 px (200 trials each): honest points reach a
# leave-one-out error of 3.0 px and 11 × the others' RMS (leverage inflates it by 1/(1 − h)), never
# both at once beyond these thresholds; a 10 px mis-click gives ≥ 8.1 px and ≥ 9.8 ×.
_F_SCALE_PX = 1.0
_OUTLIER_FACTOR = 6.0
_OUTLIER_MIN_PX = 3.0


@dataclass(frozen=True, eq=False)
class Registration:
    """The result of `register_camera`.

    Attributes
    ----------
    camera : Camera
        The registered camera (intrinsics as given unless refined).
    reprojection_rms_px : float
        sqrt(mean ‖project(X_i) − x_i‖²) over the inliers, in pixels.
    residuals_px : (n,) float64
        ‖project(X_i) − x_i‖ of every point at the solution, outliers included, in pixels.
    inliers : (n,) bool
        False for points rejected as outliers (the fit ignores them).
    """

    camera: Camera
    reprojection_rms_px: float
    residuals_px: np.ndarray
    inliers: np.ndarray

    @property
    def outliers(self):
        """Indices of the rejected points, (k,) int."""
        return np.flatnonzero(~self.inliers)

    def summary(self):
        """One line for a log: point count, RMS and any rejected point."""
        n, k = len(self.inliers), int(np.sum(~self.inliers))
        text = f"registered {n} points: reprojection RMS {self.reprojection_rms_px:.3g} px over {n - k} inliers"
        for i in self.outliers:
            text += f"; point {i} rejected as an outlier ({self.residuals_px[i]:.3g} px off)"
        return text


# -- the model ----------------------------------------------------------------------------------------


def _skew(v):
    """[v]×, (..., 3, 3), so that [v]× w = v × w."""
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2], S[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    S[..., 1, 0], S[..., 2, 0], S[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return S


def _rodrigues(r):
    """Rotation matrix of the rotation vector r (axis × angle in radians)."""
    theta = np.linalg.norm(r)
    if theta < 1e-12:
        return np.eye(3) + _skew(r)
    k = _skew(r / theta)
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * (k @ k)


def _unpack(params, K0, refine):
    """(R, t, K) from [rvec(3), t(3)] or [rvec, t, log f, cx, cy]; fy/fx keeps the given aspect ratio.

    The focal length enters as log f so that every parameter vector is a camera with f > 0.
    """
    R = _rodrigues(params[:3])
    t = params[3:6]
    if not refine:
        return R, t, K0
    f, cx, cy = np.exp(np.clip(params[6], -50.0, 50.0)), params[7], params[8]
    aspect = K0[1, 1] / K0[0, 0]
    K = np.array([[f, K0[0, 1] * f / K0[0, 0], cx], [0.0, aspect * f, cy], [0.0, 0.0, 1.0]])
    return R, t, K


def _project(params, X, K0, refine):
    """(uv (n, 2), depth (n,)) of world points X under the parameters."""
    R, t, K = _unpack(params, K0, refine)
    Xc = X @ R.T + t
    z = Xc[:, 2]
    zs = np.where(np.abs(z) < 1e-12, 1e-12, z)  # keep the residual finite while the solver wanders
    a, b = Xc[:, 0] / zs, Xc[:, 1] / zs
    uv = np.empty((len(X), 2))
    uv[:, 0] = K[0, 0] * a + K[0, 1] * b + K[0, 2]
    uv[:, 1] = K[1, 1] * b + K[1, 2]
    return uv, z


def _jacobian(params, X, K0, refine):
    """d(uv − x)/d(params), (2n, 6 or 9), analytic.

    Rotation part from Gallego & Yezzi (2015), "A compact formula for the derivative of a 3-D
    rotation in exponential coordinates": ∂(R v)/∂r = −R [v]× (r rᵀ + (Rᵀ − I)[r]×) / ‖r‖²,
    and −[v]× at r = 0.
    """
    r = params[:3]
    R, t, K = _unpack(params, K0, refine)
    Xc = X @ R.T + t
    z = np.where(np.abs(Xc[:, 2]) < 1e-12, 1e-12, Xc[:, 2])
    a, b = Xc[:, 0] / z, Xc[:, 1] / z
    n = len(X)
    # d(a, b)/d(Xc): [[1/z, 0, −a/z], [0, 1/z, −b/z]]
    dab = np.zeros((n, 2, 3))
    dab[:, 0, 0] = 1 / z
    dab[:, 0, 2] = -a / z
    dab[:, 1, 1] = 1 / z
    dab[:, 1, 2] = -b / z
    Kab = np.array([[K[0, 0], K[0, 1]], [0.0, K[1, 1]]])
    duv_dXc = np.einsum("ij,njk->nik", Kab, dab)  # (n, 2, 3)
    theta2 = float(r @ r)
    if theta2 < 1e-24:
        dXc_dr = -_skew(X)  # (n, 3, 3)
    else:
        M = (np.outer(r, r) + (R.T - np.eye(3)) @ _skew(r)) / theta2
        dXc_dr = -np.einsum("ij,njk->nik", R, _skew(X)) @ M
    J = np.zeros((n, 2, 9 if refine else 6))
    J[:, :, :3] = duv_dXc @ dXc_dr
    J[:, :, 3:6] = duv_dXc
    if refine:
        aspect = K0[1, 1] / K0[0, 0]
        f = K[0, 0]
        J[:, 0, 6] = f * (a + K0[0, 1] / K0[0, 0] * b)  # d/d(log f)
        J[:, 1, 6] = f * aspect * b
        J[:, 0, 7] = 1.0
        J[:, 1, 8] = 1.0
    return J.reshape(2 * n, -1)


def _pack(R, t, K, refine):
    p = np.concatenate([Rotation.from_matrix(R).as_rotvec(), t])
    if refine:
        p = np.concatenate([p, [np.log(K[0, 0]), K[0, 2], K[1, 2]]])
    return p


def _solve(params0, X, x, K0, refine, loss, max_nfev=None):
    """Trust-region least squares (scipy's "trf", analytic Jacobian) from params0."""

    def fun(p):
        return (_project(p, X, K0, refine)[0] - x).ravel()

    def jac(p):
        return _jacobian(p, X, K0, refine)

    return least_squares(
        fun, params0, jac=jac, loss=loss, f_scale=_F_SCALE_PX, method="trf", x_scale="jac",
        xtol=1e-10, ftol=1e-10, gtol=1e-10, max_nfev=max_nfev or 100 * len(params0),
    )


# -- initial poses -------------------------------------------------------------------------------------


def _normalized(pixels, K):
    """Normalised image coordinates K⁻¹[u, v, 1]ᵀ, (n, 2)."""
    h = np.column_stack([pixels, np.ones(len(pixels))]) @ np.linalg.inv(K).T
    return h[:, :2] / h[:, 2:3]


def _nearest_rotation(M):
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    return R


def _dlt_pose(X, xn):
    """Pose from the DLT on normalised coordinates (≥ 6 non-coplanar points), or None.

    Solves x_n × (P X) = 0 for P (3 × 4) with the 3-D points centred and scaled (Hartley), then
    takes the nearest rotation to P's left 3 × 3 block and the sign that puts the points in front.
    """
    if len(X) < 6:
        return None
    c = X.mean(axis=0)
    s = np.sqrt(3.0) / max(np.sqrt(np.mean(np.sum((X - c) ** 2, axis=1))), 1e-300)
    Xh = np.column_stack([(X - c) * s, np.ones(len(X))])
    rows = []
    for Xi, (a, b) in zip(Xh, xn):
        rows.append(np.concatenate([Xi, np.zeros(4), -a * Xi]))
        rows.append(np.concatenate([np.zeros(4), Xi, -b * Xi]))
    _, _, Vt = np.linalg.svd(np.asarray(rows))
    P = Vt[-1].reshape(3, 4)
    if np.mean(Xh @ P[2]) < 0:
        P = -P
    M = P[:, :3]
    scale = np.mean(np.linalg.svd(M, compute_uv=False))
    if scale <= 0:
        return None
    R = _nearest_rotation(M / scale)
    # Undo the normalisation: x_cam ∝ M s (X − c) + p  ⇒  R X + t with t = p/scale·(1/s) − R c.
    t = P[:, 3] / (scale * s) - R @ c
    return R, t


def _dlt_intrinsics(X, pixels, K0):
    """A starting K (f, cx, cy) from the DLT in pixel coordinates, P = K [R | t] (≥ 6 non-coplanar points).

    The pixels are centred and scaled before the solve (Hartley); the left 3 × 3 block of P is
    split into K R by an RQ decomposition. Returns K shaped like K0 (its aspect and skew ratio), or None.
    """
    from scipy.linalg import rq

    m = pixels.mean(axis=0)
    sc = np.sqrt(2.0) / max(np.sqrt(np.mean(np.sum((pixels - m) ** 2, axis=1))), 1e-300)
    Tn = np.array([[sc, 0.0, -sc * m[0]], [0.0, sc, -sc * m[1]], [0.0, 0.0, 1.0]])
    c = X.mean(axis=0)
    s = np.sqrt(3.0) / max(np.sqrt(np.mean(np.sum((X - c) ** 2, axis=1))), 1e-300)
    Xh = np.column_stack([(X - c) * s, np.ones(len(X))])
    xn = _normalized(pixels, np.linalg.inv(Tn))
    rows = []
    for Xi, (a, b) in zip(Xh, xn):
        rows.append(np.concatenate([Xi, np.zeros(4), -a * Xi]))
        rows.append(np.concatenate([np.zeros(4), Xi, -b * Xi]))
    P = np.linalg.inv(Tn) @ np.linalg.svd(np.asarray(rows))[2][-1].reshape(3, 4)
    Kr, _ = rq(P[:, :3])
    Kr = Kr @ np.diag(np.sign(np.diag(Kr)))
    if not np.all(np.isfinite(Kr)) or Kr[2, 2] == 0:
        return None
    Kr = Kr / Kr[2, 2]
    f = 0.5 * (Kr[0, 0] + Kr[1, 1] * K0[0, 0] / K0[1, 1])
    if not f > 0:
        return None
    return np.array([[f, K0[0, 1] * f / K0[0, 0], Kr[0, 2]], [0.0, f * K0[1, 1] / K0[0, 0], Kr[1, 2]], [0.0, 0.0, 1.0]])


def _planar_pose(X, xn, basis):
    """Pose from the plane-to-image homography (≥ 4 coplanar points), or None."""
    c, e1, e2 = basis
    ab = np.column_stack([(X - c) @ e1, (X - c) @ e2])
    scale = max(np.sqrt(np.mean(np.sum(ab**2, axis=1))), 1e-300)
    abh = np.column_stack([ab / scale, np.ones(len(X))])
    rows = []
    for Pi, (a, b) in zip(abh, xn):
        rows.append(np.concatenate([Pi, np.zeros(3), -a * Pi]))
        rows.append(np.concatenate([np.zeros(3), Pi, -b * Pi]))
    _, _, Vt = np.linalg.svd(np.asarray(rows))
    H = Vt[-1].reshape(3, 3) @ np.diag([1.0 / scale, 1.0 / scale, 1.0])
    lam = 0.5 * (np.linalg.norm(H[:, 0]) + np.linalg.norm(H[:, 1]))
    if lam <= 0:
        return None
    if H[2, 2] < 0:  # the plane origin c must lie in front: depth ∝ h3_z
        H = -H
    r1, r2 = H[:, 0] / lam, H[:, 1] / lam
    Q = _nearest_rotation(np.column_stack([r1, r2, np.cross(r1, r2)]))
    E = np.column_stack([e1, e2, np.cross(e1, e2)])
    R = Q @ E.T
    t = H[:, 2] / lam - R @ c
    return R, t


def _look_at_starts(X, pixels, K, n_views=16, n_rolls=4):
    """Poses looking at the points' centroid from directions spread over the sphere, several rolls.

    The distance is the one at which the points' spread would project to the pixels' spread.
    """
    c = X.mean(axis=0)
    spread3 = np.sqrt(np.mean(np.sum((X - c) ** 2, axis=1)))
    spread2 = max(np.sqrt(np.mean(np.sum((pixels - pixels.mean(axis=0)) ** 2, axis=1))), 1.0)
    dist = max(K[0, 0] * spread3 / spread2, 1e-6 * spread3)
    i = np.arange(n_views) + 0.5
    z = 1.0 - 2.0 * i / n_views
    phi = np.pi * (1.0 + 5**0.5) * i
    dirs = np.column_stack([np.sqrt(1 - z**2) * np.cos(phi), np.sqrt(1 - z**2) * np.sin(phi), z])
    starts = []
    for d in dirs:
        forward = -d
        helper = np.array([0.0, 0.0, 1.0]) if abs(forward[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
        right = np.cross(forward, helper)
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R0 = np.stack([right, down, forward])
        for roll in np.arange(n_rolls) * (2 * np.pi / n_rolls):
            Rz = Rotation.from_rotvec([0.0, 0.0, roll]).as_matrix()
            R = Rz @ R0
            eye = c + dist * d
            starts.append((R, -R @ eye))
    return starts


# -- validation ----------------------------------------------------------------------------------------


def _check_inputs(points3d, pixels, K, width, height, refine):
    X = np.asarray(points3d, dtype=np.float64)
    x = np.asarray(pixels, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise InputError(f"points3d must have shape (n, 3); got {X.shape}")
    if x.ndim != 2 or x.shape[1] != 2:
        raise InputError(f"pixels must have shape (n, 2); got {x.shape}")
    if len(X) != len(x):
        raise InputError(f"points3d and pixels must pair up; got {len(X)} 3-D points and {len(x)} pixels")
    bad = ~(np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(x), axis=1))
    if np.any(bad):
        raise InputError(f"registration points must be finite; point {int(np.flatnonzero(bad)[0])} has NaN or infinite values")
    need = MIN_POINTS_INTRINSICS if refine else MIN_POINTS
    if len(X) < need:
        what = "the pose and intrinsics (9 parameters)" if refine else "a camera pose (6 parameters)"
        raise InputError(f"registration needs at least {need} point pairs to determine {what}; got {len(X)}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]):
        raise InputError(
            f"K must be a finite 3×3 intrinsics matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0; got {K.tolist()}"
        )
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(f"{name} must be a positive integer; got {v!r}")
    c = X.mean(axis=0)
    sv = np.linalg.svd(X - c, compute_uv=False)
    if sv[0] <= 0 or sv[1] < _COLLINEAR * sv[0]:
        raise InputError("the 3-D points are collinear (or coincide): they cannot fix the rotation about their line")
    coplanar = sv[2] < _COPLANAR * sv[0]
    if coplanar and refine:
        raise InputError(
            "the 3-D points are coplanar: a plane fixes the pose but not the focal length and principal point "
            "together; register without refining intrinsics, or add off-plane points"
        )
    if np.max(np.ptp(x, axis=0)) <= 0:
        raise InputError("the pixels all coincide")
    basis = None
    if coplanar:
        _, _, Vt = np.linalg.svd(X - c)
        basis = (c, Vt[0], Vt[1])
    return X, x, K, basis


# -- the solver --------------------------------------------------------------------------------------


def _cost(res_vec, loss):
    """Robust cost Σ ρ(r_i²) of a residual vector, as least_squares defines it (f_scale = _F_SCALE_PX)."""
    z = (res_vec / _F_SCALE_PX) ** 2
    if loss == "soft_l1":
        return float(np.sum(2 * (np.sqrt(1 + z) - 1)))
    return float(np.sum(z))


def _screen(params0, X, x, K0, refine, loss, n_iter=40):
    """A short Levenberg–Marquardt run (IRLS for soft-ℓ1) to rank a start cheaply: (cost, params).

    scipy's least_squares costs ~1 ms per evaluation in overhead on these 16-residual problems;
    this loop costs ~0.1 ms per iteration, so every start can be tried and only the best polished.
    """
    with np.errstate(all="ignore"):  # a wandering start may overflow; its cost is then inf and the step refused
        return _screen_loop(np.array(params0, dtype=np.float64), X, x, K0, refine, loss, n_iter)


def _screen_loop(p, X, x, K0, refine, loss, n_iter):
    r = (_project(p, X, K0, refine)[0] - x).ravel()
    cost = _cost(r, loss)
    lam = 1e-3
    for _ in range(n_iter):
        J = _jacobian(p, X, K0, refine)
        w = 1.0 / np.sqrt(1.0 + (r / _F_SCALE_PX) ** 2) if loss == "soft_l1" else np.ones_like(r)
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        improved = False
        for _ in range(8):
            try:
                step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            q = p + step
            rq = (_project(q, X, K0, refine)[0] - x).ravel()
            cq = _cost(rq, loss)
            if np.isfinite(cq) and cq < cost:
                improved = True
                done = cost - cq < 1e-12 * (1.0 + cost)
                p, r, cost = q, rq, cq
                lam = max(lam / 3.0, 1e-12)
                break
            lam *= 4.0
        if not improved or done:
            break
    return cost, p


def _best_pose(X, x, K, refine, starts, loss, n_polish=4):
    """Screen every start, polish the best few with least_squares.

    Returns the lowest-cost solution with every point in front, and the lowest-cost one overall,
    each as (cost, params) or None.
    """
    # Two rounds of screening: a few iterations from every start, then a full run from the best 8.
    rough = sorted((_screen(p0, X, x, K, refine, loss, n_iter=8) for p0 in starts), key=lambda cp: cp[0])
    screened = sorted((_screen(p0, X, x, K, refine, loss, n_iter=60) for _, p0 in rough[:8]), key=lambda cp: cp[0])
    screened += rough[8:]
    best_front, best_any = None, None
    polished = 0
    for _, p0 in screened:
        _, depth0 = _project(p0, X, K, refine)
        if polished >= n_polish and (best_front is not None or not np.all(depth0 > 0)):
            continue
        with np.errstate(all="ignore"):
            res = _solve(p0, X, x, K, refine, loss)
        polished += 1
        cost = _cost(res.fun, loss)
        _, depth = _project(res.x, X, K, refine)
        if best_any is None or cost < best_any[0]:
            best_any = (cost, res.x)
        if np.all(depth > 0) and (best_front is None or cost < best_front[0]):
            best_front = (cost, res.x)
        if polished >= 2 * n_polish + 8 and best_front is not None:
            break
    return best_front, best_any


def _point_errors(params, X, x, K, refine):
    uv, depth = _project(params, X, K, refine)
    return np.linalg.norm(uv - x, axis=1), depth


def register_camera(points3d, pixels, K, width, height, *, refine_intrinsics=False, initial=None, robust=True):
    """Register a pinhole camera to a photo from 2-D ↔ 3-D feature points (paper Sec. 6.3.2).

    Parameters
    ----------
    points3d : (n, 3) array_like
        Feature points on the model, world coordinates (scene units).
    pixels : (n, 2) array_like
        Where they appear in the photo: continuous (u, v) = (column, row), pixel centres at +½.
    K : (3, 3) array_like
        Intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]] in pixels of the photo (from EXIF focal
        length and sensor size, or a calibration). With ``refine_intrinsics`` only a starting value.
    width, height : int
        Size of the photo in pixels.
    refine_intrinsics : bool, default=False
        Also fit f (fx = f, fy = f · fy/fx of the given K), cx and cy: 9 parameters, needs ≥ 6
        non-coplanar points. The paper's model has 6 (pose only).
    initial : Camera, optional
        A starting pose (e.g. a previous registration), tried besides the automatic ones.
    robust : bool, default=True
        Fit with a soft-ℓ1 loss (quadratic below 1 px, linear above) and reject the single point
        whose leave-one-out reprojection error is far above the rest (> max(3 px, 6 × the others'
        RMS)), keeping at least 5 points (7 with intrinsics). The final camera is the ordinary
        least-squares fit on the inliers. False: ordinary least squares on all points.

    Returns
    -------
    Registration

    Raises
    ------
    InputError
        Fewer than 4 points (6 with ``refine_intrinsics``), non-finite values, collinear 3-D points,
        coplanar points with ``refine_intrinsics``, a solution that leaves the camera undetermined,
        or a best fit that puts points behind the camera.

    Notes
    -----
    min over (r, t) [and f, cx, cy] of Σ_i ‖π(K, R(r) X_i + t) − x_i‖², with R(r) the rotation of the
    rotation vector r and π the pinhole projection (u, v) = (fx X/Z + s Y/Z + cx, fy Y/Z + cy), by
    scipy's trust-region least squares. Starts: the DLT on normalised coordinates (≥ 6 non-coplanar
    points; also with each point left out, so that one bad click cannot spoil every start), the
    plane homography (coplanar points), ``initial``, and 64 look-at poses around the points'
    centroid (16 directions × 4 rolls); the lowest-cost solution with every point in front wins.
    """
    X, x, K, basis = _check_inputs(points3d, pixels, K, width, height, refine_intrinsics)
    n = len(X)
    loss = "soft_l1" if robust else "linear"
    refine = bool(refine_intrinsics)

    # 1. Starting poses.
    xn = _normalized(x, K)
    poses = []
    if basis is None:
        loo = robust and 7 <= n <= 12  # with more points the robust loss alone copes with one bad click
        subsets = [np.arange(n)] + ([np.delete(np.arange(n), i) for i in range(n)] if loo else [])
        for s in subsets:
            pose = _dlt_pose(X[s], xn[s])
            if pose is not None:
                poses.append(pose)
    else:
        pose = _planar_pose(X, xn, basis)
        if pose is not None:
            poses.append(pose)
    if initial is not None:
        if not isinstance(initial, Camera):
            raise InputError(f"initial must be a Camera; got {type(initial).__name__}")
        poses.append((initial.R, initial.t))
    poses += _look_at_starts(X, x, K)
    starts = [_pack(R, t, K, refine) for R, t in poses]
    if refine:
        K_dlt = _dlt_intrinsics(X, x, K) if basis is None else None
        if K_dlt is not None:
            pose = _dlt_pose(X, _normalized(x, K_dlt))
            if pose is not None:
                starts.append(_pack(*pose, K_dlt, refine))
        if initial is not None:
            starts.append(_pack(initial.R, initial.t, initial.K, refine))

    # 2. Robust fit on all points.
    best_front, best_any = _best_pose(X, x, K, refine, starts, loss)
    # A fit with points behind the camera that explains the clicks far better than any fit in front
    # means the data only fit a camera among the points (mismatched pairs, a mirrored model).
    behind_wins = best_front is not None and best_any[0] < 0.25 * best_front[0] and best_front[0] > 0.5 * n
    if best_front is None or behind_wins:
        raise InputError("the best camera fit puts feature points behind the camera: check that the 3-D points and pixels pair up")
    params = best_front[1]

    # 3. Reject the one point that its neighbours' fit predicts worst, when it is far off.
    inliers = np.ones(n, dtype=bool)
    min_keep = (MIN_POINTS_INTRINSICS if refine else MIN_POINTS) + 1
    if robust and n - 1 >= min_keep:
        worst_ratio, worst = 0.0, None
        for i in range(n):
            keep = np.arange(n) != i
            _, p_i = _screen(params, X[keep], x[keep], K, refine, "linear")
            err, depth = _point_errors(p_i, X, x, K, refine)
            if np.any(depth[keep] <= 0):
                continue
            rest_rms = np.sqrt(np.mean(err[keep] ** 2))
            threshold = max(_OUTLIER_MIN_PX, _OUTLIER_FACTOR * rest_rms)
            ratio = err[i] / threshold
            if ratio > worst_ratio:
                worst_ratio, worst, worst_params = ratio, i, p_i
        if worst is not None and worst_ratio > 1.0:
            inliers[worst] = False
            params = worst_params

    # 4. Final ordinary least squares on the inliers.
    res = _solve(params, X[inliers], x[inliers], K, refine, "linear")
    params = res.x
    err, depth = _point_errors(params, X, x, K, refine)
    if np.any(depth[inliers] <= 0):
        raise InputError("the camera fit puts feature points behind the camera: check that the 3-D points and pixels pair up")
    J = res.jac
    norms = np.linalg.norm(J, axis=0)
    sv = np.linalg.svd(J / np.where(norms > 0, norms, 1.0), compute_uv=False)
    if np.min(norms) <= 0 or sv[-1] <= 0 or sv[0] / sv[-1] > _MAX_CONDITION:
        raise InputError(
            "the feature points do not determine the camera (degenerate configuration); "
            "add points spread in depth and across the image"
        )
    R, t, K_fit = _unpack(params, K, refine)
    if K_fit[0, 0] <= 0 or K_fit[1, 1] <= 0:
        raise InputError(f"the refined focal length is not positive ({K_fit[0, 0]:.4g}); register without refining intrinsics")
    camera = Camera(K=K_fit, R=_nearest_rotation(R), t=t, width=int(width), height=int(height))
    rms = float(np.sqrt(np.mean(err[inliers] ** 2)))
    err.setflags(write=False)
    inliers.setflags(write=False)
    return Registration(camera=camera, reprojection_rms_px=rms, residuals_px=err, inliers=inliers)


# -- files ---------------------------------------------------------------------------------------------


def load_points(path):
    """Read a POINTS.json file: ``{"pairs": [[[x, y, z], [u, v]], ...]}``.

    Returns
    -------
    points3d : (n, 3) float64
        World points.
    pixels : (n, 2) float64
        (u, v) = (column, row), pixel centres at +½.

    Raises
    ------
    InputError
        Naming the file (and the pair) when it is missing, not JSON, or malformed.
    """
    pairs = load("points", path).pairs  # validated by sparselight.schema.PointsFile
    X = np.array([p[0] for p in pairs], dtype=np.float64).reshape(-1, 3)
    return X, np.array([p[1] for p in pairs], dtype=np.float64).reshape(-1, 2)


def camera_to_json(registration):
    """CAMERA.json content: ``{"K", "R", "t", "width", "height", "reprojection_rms_px"}``.

    `Camera.from_dict` reads it back (the ``K``/``R``/``t`` form of a scene file's ``camera``).
    """
    d = registration.camera.to_dict()
    d["reprojection_rms_px"] = float(registration.reprojection_rms_px)
    return d
