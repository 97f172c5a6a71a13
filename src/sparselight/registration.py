"""Camera registration from 2-D ↔ 3-D feature points (paper Sec. 6.3.2).

The paper registers each photo to its CAD model with "a simplified pinhole camera model with six
parameters" — rotation and translation with known intrinsics — "by minimizing the distance between
the feature points on the image and the corresponding feature points from the 3D model" (eight
chair corners, seven marker balls on the couch). `register_camera` does that by nonlinear least
squares on the reprojection error, and optionally refines the intrinsics (f = fx = fy up to the
given aspect ratio, cx, cy) as well.

A mis-clicked or mis-paired point would drag that least-squares camera far off without a sign, so
the fit is preceded by a consensus step (LO-RANSAC: Fischler & Bolles 1981; Chum, Matas & Kittler
2003, "Locally optimized RANSAC"): cameras from minimal point sets, each scored by how many of the
other points it explains, the best refined on the points it explains; the points it does not
explain are reported as outliers, and a camera that too few points agree on is refused.

Conventions (DESIGN.md §1, `sparselight.camera`): world-to-camera x_cam = R x + t, OpenCV frame
(x right, y down, z forward); pixels are continuous (u, v) = (column, row) with pixel centres at
+½ — a tool that reports the integer index (c, r) of the clicked pixel means (c + ½, r + ½).

Files:

- POINTS.json (`load_points`): ``{"pairs": [[[x, y, z], [u, v]], ...]}`` — world point, pixel.
- CAMERA.json (`camera_to_json`): ``{"K": 3×3, "R": 3×3, "t": [3], "width": W, "height": H,
  "reprojection_rms_px": e}``, which `Camera.from_dict` (and so a scene file's ``camera``) accepts.
"""

from dataclasses import dataclass
from itertools import combinations
from math import comb

import numpy as np
from scipy.linalg import rq
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from .camera import Camera
from .errors import InputError
from .schema import load

__all__ = ["CLICK_SIGMA_PX", "Registration", "camera_to_json", "load_points", "register_camera"]

MIN_POINTS = 4  # 6 unknowns, 2 equations per point: 3 points leave up to 4 poses (P3P), 4 fix one
MIN_POINTS_INTRINSICS = 6  # 9 unknowns; the 6-point DLT gives the starting camera

# Degeneracy thresholds on the singular values s1 ≥ s2 ≥ s3 of the centred 3-D points (relative to s1).
# Collinear points leave the rotation about their line free; coplanar points fix a pose but not the
# principal point together with the focal length (a plane's homography has 8 degrees of freedom).
_COLLINEAR = 1e-3
_COPLANAR = 1e-3
# A solution whose column-scaled Jacobian has condition number above this does not determine the camera.
_MAX_CONDITION = 1e8

# -- the consensus rule ------------------------------------------------------------------------------
# Clicks are modelled as the true projections plus isotropic Gaussian noise of σ = click_sigma_px per
# axis. Then ‖residual‖²/σ² is χ² with 2 degrees of freedom, whose upper quantile q is −2 ln(1 − q):
# a point is an inlier when its residual is at most σ·sqrt(−2 ln(1 − 0.999)) = 3.72 σ (an honest click
# is rejected with probability 1e-3; Hartley & Zisserman 2004, Sec. 4.7.1, take the same test at 0.95).
CLICK_SIGMA_PX = 1.0  # default σ of a click, pixels per axis
_INLIER_QUANTILE = 0.999
# The camera is refused when
# - it rejects points and fewer than _MIN_CONSENSUS of them agree (the minimal set plus two: each
#   rejection must be outvoted by points beyond those that fix the camera), or not more than half;
# - the RMS of its inliers' residuals exceeds _MAX_RMS_FACTOR·σ (honest clicks give about σ·sqrt(2 − p/n)
#   with p parameters, as E Σ‖r‖² = (2n − p)σ²; Σ‖r‖²/σ² above 4n is a χ²(2n − p) tail below 1e-3 for n ≥ 4).
_MIN_CONSENSUS = {False: MIN_POINTS + 2, True: MIN_POINTS_INTRINSICS + 2}
_MAX_RMS_FACTOR = 2.0
# Minimal sets: every one when there are at most this many, else this many drawn at random. With the
# refusal's inlier ratio > ½ a drawn set is clean with probability ≥ 2⁻³ (P3P) or 2⁻⁶ (DLT), so all
# _MAX_SAMPLES miss with probability below 0.875²⁰⁰⁰ resp. (63/64)²⁰⁰⁰ ≈ 2e-14.
_MAX_SAMPLES = 2000
_N_LOCAL = 8  # hypotheses (with distinct inlier sets) given the local optimisation, best score first
_LOCAL_ROUNDS = 8  # refit-and-reclassify rounds of one local optimisation (it stops when the set is stable)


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
        ‖project(X_i) − x_i‖ of every point at the solution, outliers included, in pixels (inf for a
        point behind the camera).
    inliers : (n,) bool
        False for points rejected as outliers (the fit ignores them).
    inlier_threshold_px : float
        The residual above which a point is an outlier, pixels (3.72 × the click σ).
    """

    camera: Camera
    reprojection_rms_px: float
    residuals_px: np.ndarray
    inliers: np.ndarray
    inlier_threshold_px: float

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
        if k:
            text += f" (threshold {self.inlier_threshold_px:.3g} px)"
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


def _constrained_K(f, cx, cy, K0):
    """K with focal length f (= fx), the aspect ratio fy/fx and skew ratio s/fx of K0, principal point (cx, cy)."""
    return np.array([[f, K0[0, 1] * f / K0[0, 0], cx], [0.0, K0[1, 1] / K0[0, 0] * f, cy], [0.0, 0.0, 1.0]])


def _unpack(params, K0, refine):
    """(R, t, K) from [rvec(3), t(3)] or [rvec, t, log f, cx, cy]; fy/fx keeps the given aspect ratio.

    The focal length enters as log f so that every parameter vector is a camera with f > 0.
    """
    R = _rodrigues(params[:3])
    t = params[3:6]
    if not refine:
        return R, t, K0
    return R, t, _constrained_K(np.exp(np.clip(params[6], -50.0, 50.0)), params[7], params[8], K0)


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


def _point_errors(params, X, x, K, refine):
    """(‖project(X_i) − x_i‖ (n,) px, depth (n,)) at the parameters; the error is inf behind the camera."""
    uv, depth = _project(params, X, K, refine)
    err = np.linalg.norm(uv - x, axis=1)
    return np.where(depth > 0, err, np.inf), depth


def _solve(params0, X, x, K0, refine):
    """Least squares from params0: scipy's trust-region "trf" with the analytic Jacobian."""

    def fun(p):
        return (_project(p, X, K0, refine)[0] - x).ravel()

    def jac(p):
        return _jacobian(p, X, K0, refine)

    return least_squares(
        fun,
        params0,
        jac=jac,
        method="trf",
        x_scale="jac",
        xtol=1e-10,
        ftol=1e-10,
        gtol=1e-10,
        max_nfev=100 * len(params0),
    )


def _lm(p, X, x, K0, refine, n_iter=30):
    """A short Levenberg–Marquardt run from p on the points (X, x): the refined parameters.

    scipy's least_squares costs ~1 ms per evaluation in overhead on these small problems; this loop
    costs ~0.1 ms per iteration, which the local optimisation of many hypotheses needs.
    """
    with np.errstate(all="ignore"):  # a wandering step may overflow; its cost is then inf and the step refused
        p = np.array(p, dtype=np.float64)
        r = (_project(p, X, K0, refine)[0] - x).ravel()
        cost = float(r @ r)
        lam = 1e-3
        for _ in range(n_iter):
            J = _jacobian(p, X, K0, refine)
            A, g = J.T @ J, J.T @ r
            improved = done = False
            for _ in range(8):
                try:
                    step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
                except np.linalg.LinAlgError:
                    lam *= 10.0
                    continue
                q = p + step
                rq_ = (_project(q, X, K0, refine)[0] - x).ravel()
                cq = float(rq_ @ rq_)
                if np.isfinite(cq) and cq < cost:
                    improved, done = True, cost - cq < 1e-12 * (1.0 + cost)
                    p, r, cost = q, rq_, cq
                    lam = max(lam / 3.0, 1e-12)
                    break
                lam *= 4.0
            if not improved or done:
                break
    return p


# -- minimal solvers (batched) ------------------------------------------------------------------------


def _normalized(pixels, K):
    """Normalised image coordinates K⁻¹[u, v, 1]ᵀ, (n, 2)."""
    h = np.column_stack([pixels, np.ones(len(pixels))]) @ np.linalg.inv(K).T
    return h[:, :2] / h[:, 2:3]


def _pmul(p, q):
    """Products of polynomials, coefficients ascending: (k, a) × (k, b) → (k, a + b − 1)."""
    out = np.zeros((p.shape[0], p.shape[1] + q.shape[1] - 1))
    for i in range(p.shape[1]):
        out[:, i : i + q.shape[1]] += p[:, i : i + 1] * q
    return out


def _pad(p, size):
    return np.pad(p, ((0, 0), (0, size - p.shape[1])))


def _kabsch(A, B):
    """Rotations and translations with B_i ≈ R A_i + t, batched: A, B (h, m, 3) → R (h, 3, 3), t (h, 3).

    The least-squares rigid motion (Kabsch 1976; Umeyama 1991 for the reflection guard).
    """
    a0, b0 = A.mean(axis=1), B.mean(axis=1)
    H = np.einsum("hmi,hmj->hij", A - a0[:, None], B - b0[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("hji,hkj->hik", Vt, U)))  # det(V Uᵀ)
    D = np.zeros((len(A), 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = np.where(d == 0, 1.0, d)
    R = np.einsum("hji,hjk,hlk->hil", Vt, D, U)  # V D Uᵀ
    return R, b0 - np.einsum("hij,hj->hi", R, a0)


def _p3p(Xs, fs):
    """Every pose that puts three world points on three viewing rays (Grunert 1841), batched.

    With distances a = |P2 P3|, b = |P1 P3|, c = |P1 P2|, ray cosines cos α = f2·f3, cos β = f1·f3,
    cos γ = f1·f2 and depths s2 = u s1, s3 = v s1, the law of cosines gives
    b²(u² + v² − 2uv cos α) = a² D(v) and b²(1 + u² − 2u cos γ) = c² D(v), D(v) = 1 + v² − 2v cos β.
    Their difference is linear in u: u = N(v)/W(v), N = b²(1 − v²) + (a² − c²) D, W = 2b²(cos γ − v cos α);
    substituted back, b² N² − 2b² cos γ N W + (b² − c² D) W² = 0 is a quartic in v (Haralick et al.
    1994, "Review and analysis of solutions of the three point perspective pose estimation problem").
    Its positive real roots with u > 0 give s1 = b / sqrt(D(v)), the three camera-frame points s_i f_i,
    and the pose by `_kabsch`.

    Parameters
    ----------
    Xs : (k, 3, 3) float64
        Three world points per set.
    fs : (k, 3, 3) float64
        Their unit viewing rays in the camera frame.

    Returns
    -------
    R : (h, 3, 3), t : (h, 3), owner : (h,) int
        Up to four poses per set; owner[j] is the set of pose j.
    """
    P1, P2, P3 = Xs[:, 0], Xs[:, 1], Xs[:, 2]
    b2 = np.sum((P1 - P3) ** 2, axis=1)
    ok = b2 > 0
    b2 = np.where(ok, b2, 1.0)
    a2 = np.sum((P2 - P3) ** 2, axis=1) / b2  # scaled to b = 1
    c2 = np.sum((P1 - P2) ** 2, axis=1) / b2
    ca = np.sum(fs[:, 1] * fs[:, 2], axis=1)
    cb = np.sum(fs[:, 0] * fs[:, 2], axis=1)
    cg = np.sum(fs[:, 0] * fs[:, 1], axis=1)
    one = np.ones_like(a2)
    D = np.column_stack([one, -2 * cb, one])
    N = np.column_stack([one + a2 - c2, -2 * cb * (a2 - c2), -one + a2 - c2])
    W = np.column_stack([2 * cg, -2 * ca])
    one_minus_c2D = np.column_stack([one, 0 * one, 0 * one]) - c2[:, None] * D
    Q = _pmul(N, N) - 2 * cg[:, None] * _pad(_pmul(N, W), 5) + _pmul(one_minus_c2D, _pmul(W, W))
    scale = np.max(np.abs(Q), axis=1)
    ok &= np.abs(Q[:, 4]) > 1e-10 * np.where(scale > 0, scale, 1.0)
    Q, k_ok = Q[ok], np.flatnonzero(ok)
    monic = Q[:, :4] / Q[:, 4:5]
    C = np.zeros((len(Q), 4, 4))
    C[:, 1, 0] = C[:, 2, 1] = C[:, 3, 2] = 1.0
    C[:, :, 3] = -monic
    roots = np.linalg.eigvals(C)  # (k', 4)
    v = roots.real
    real = np.abs(roots.imag) <= 1e-3 * np.maximum(1.0, np.abs(v))
    for _ in range(2):  # Newton polish of the (near-)real roots
        val = Q[:, 4:5] * v**4 + Q[:, 3:4] * v**3 + Q[:, 2:3] * v**2 + Q[:, 1:2] * v + Q[:, 0:1]
        der = 4 * Q[:, 4:5] * v**3 + 3 * Q[:, 3:4] * v**2 + 2 * Q[:, 2:3] * v + Q[:, 1:2]
        v = np.where(np.abs(der) > 1e-300, v - val / np.where(der == 0, 1.0, der), v)
    rows, cols = np.nonzero(real & (v > 0))
    owner = k_ok[rows]
    v = v[rows, cols]
    Nv = N[owner, 0] + N[owner, 1] * v + N[owner, 2] * v**2
    Wv = W[owner, 0] + W[owner, 1] * v
    Dv = 1.0 + v**2 - 2 * cb[owner] * v
    with np.errstate(divide="ignore", invalid="ignore"):
        u = Nv / Wv
        s1 = np.sqrt(b2[owner] / Dv)
    good = np.isfinite(u) & (u > 0) & np.isfinite(s1) & (Dv > 0)
    owner, u, v, s1 = owner[good], u[good], v[good], s1[good]
    depths = np.column_stack([s1, u * s1, v * s1])
    R, t = _kabsch(Xs[owner], depths[:, :, None] * fs[owner])
    return R, t, owner


def _dlt(Xs, xs):
    """Camera matrices P (3 × 4) from six or more world points and pixels by the DLT, batched.

    Solves x × (P X̃) = 0 (Hartley & Zisserman 2004, Alg. 7.1) on points normalised per set (Hartley
    1997), then undoes the normalisation and fixes the sign so that det(P[:, :3]) > 0: a point is then
    in front exactly when (P X̃)_3 > 0.

    Parameters
    ----------
    Xs : (k, m, 3), xs : (k, m, 2) float64
        World points and their pixels, m ≥ 6.

    Returns
    -------
    (k, 3, 4) float64
    """
    k, m = Xs.shape[:2]
    c, mu = Xs.mean(axis=1), xs.mean(axis=1)
    s = np.sqrt(3.0) / np.maximum(np.sqrt(np.mean(np.sum((Xs - c[:, None]) ** 2, axis=2), axis=1)), 1e-300)
    sp = np.sqrt(2.0) / np.maximum(np.sqrt(np.mean(np.sum((xs - mu[:, None]) ** 2, axis=2), axis=1)), 1e-300)
    Xh = np.concatenate([(Xs - c[:, None]) * s[:, None, None], np.ones((k, m, 1))], axis=2)
    xn = (xs - mu[:, None]) * sp[:, None, None]
    A = np.zeros((k, m, 2, 12))
    A[:, :, 0, 0:4] = Xh
    A[:, :, 0, 8:12] = -xn[:, :, :1] * Xh
    A[:, :, 1, 4:8] = Xh
    A[:, :, 1, 8:12] = -xn[:, :, 1:] * Xh
    Pn = np.linalg.svd(A.reshape(k, 2 * m, 12))[2][:, -1].reshape(k, 3, 4)
    T_inv = np.zeros((k, 3, 3))  # pixels: x = T⁻¹ x_n
    T_inv[:, 0, 0] = T_inv[:, 1, 1] = 1.0 / sp
    T_inv[:, :2, 2] = mu
    T_inv[:, 2, 2] = 1.0
    S = np.zeros((k, 4, 4))  # world: X̃_n = S X̃
    S[:, 0, 0] = S[:, 1, 1] = S[:, 2, 2] = s
    S[:, :3, 3] = -s[:, None] * c
    S[:, 3, 3] = 1.0
    P = T_inv @ Pn @ S
    return P * np.sign(np.linalg.det(P[:, :, :3]))[:, None, None]


def _camera_params(P, K0):
    """Model parameters [rvec, t, log f, cx, cy] closest to the camera matrix P = K [R | t], or None.

    P's left block splits as K R by an RQ decomposition; f is the mean of fx and fy/aspect, and the
    aspect and skew ratios are K0's.
    """
    Kr, Q = rq(P[:, :3])
    signs = np.sign(np.diag(Kr))
    if np.any(signs == 0) or not np.all(np.isfinite(Kr)):
        return None
    Kr, Q = Kr * signs, signs[:, None] * Q  # K R = (K S)(S R) with S = diag(signs), S² = I
    if np.linalg.det(Q) < 0:
        return None
    t = np.linalg.solve(Kr, P[:, 3])
    lam = Kr[2, 2]
    Kr = Kr / lam
    f = 0.5 * (Kr[0, 0] + Kr[1, 1] * K0[0, 0] / K0[1, 1])
    if not f > 0:
        return None
    return _pack(Q, t, _constrained_K(f, Kr[0, 2], Kr[1, 2], K0), True)


# -- validation ----------------------------------------------------------------------------------------


def _check_inputs(points3d, pixels, K, width, height, refine, where):
    X = np.asarray(points3d, dtype=np.float64)
    x = np.asarray(pixels, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != 3:
        raise InputError(f"{where}points3d must have shape (n, 3); got {X.shape}")
    if x.ndim != 2 or x.shape[1] != 2:
        raise InputError(f"{where}pixels must have shape (n, 2); got {x.shape}")
    if len(X) != len(x):
        raise InputError(f"{where}points3d and pixels must pair up; got {len(X)} 3-D points and {len(x)} pixels")
    bad = ~(np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(x), axis=1))
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise InputError(f"{where}registration points must be finite; point {i} has NaN or infinite values")
    need = MIN_POINTS_INTRINSICS if refine else MIN_POINTS
    if len(X) < need:
        what = "the pose and intrinsics (9 parameters)" if refine else "a camera pose (6 parameters)"
        raise InputError(f"{where}registration needs at least {need} point pairs to determine {what}; got {len(X)}")
    K = np.asarray(K, dtype=np.float64)
    if (
        K.shape != (3, 3)
        or not np.all(np.isfinite(K))
        or K[0, 0] <= 0
        or K[1, 1] <= 0
        or not np.allclose(K[2], [0, 0, 1])
    ):
        raise InputError(
            "K must be a finite 3×3 intrinsics matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0; got "
            f"{K.tolist()}"
        )
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise InputError(f"{name} must be a positive integer; got {v!r}")
    _check_spread(X, refine, where, "")
    if np.max(np.ptp(x, axis=0)) <= 0:
        raise InputError(f"{where}the pixels all coincide")
    return X, x, K


def _check_spread(X, refine, where, which):
    """Refuse 3-D points (``which``: "" or "inlying ") that cannot fix the camera.

    Collinear points cannot; coplanar points cannot fix the intrinsics.
    """
    sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    if sv[0] <= 0 or sv[1] < _COLLINEAR * sv[0]:
        raise InputError(
            f"{where}the {which}3-D points are collinear (or coincide): they cannot fix the rotation about their line"
        )
    if refine and sv[2] < _COPLANAR * sv[0]:
        raise InputError(
            f"{where}the {which}3-D points are coplanar: a plane fixes the pose but not the focal length and "
            "principal point together; register without refining intrinsics, or add off-plane points"
        )


# -- consensus -----------------------------------------------------------------------------------------


def _samples(n, m, seed):
    """Minimal sets of m of n indices, (k, m) int: all of them, or _MAX_SAMPLES drawn with default_rng(seed)."""
    if comb(n, m) <= _MAX_SAMPLES:
        return np.array(list(combinations(range(n), m)), dtype=np.intp)
    rng = np.random.default_rng(seed)
    return np.argsort(rng.random((_MAX_SAMPLES, n)), axis=1)[:, :m]


def _score(uv, depth, x, thr):
    """MSAC scores of hypotheses (Torr & Zisserman 2000): Σ_i min(e_i², thr²), and the inlier masks.

    uv (h, n, 2) and depth (h, n) are the hypotheses' projections of the n points; a point behind the
    camera is an outlier.
    """
    e2 = np.where(depth > 0, np.sum((uv - x) ** 2, axis=2), np.inf)
    e2 = np.where(np.isfinite(e2), e2, np.inf)
    return np.sum(np.minimum(e2, thr**2), axis=1), e2 <= thr**2


def _hypotheses(X, x, K, refine, thr, seed):
    """Cameras from minimal sets, best MSAC score first: a list of (params, inlier mask (n,)).

    Pose only: P3P on triples of the points (rays K⁻¹x). With intrinsics: the DLT on sextuples (a
    camera matrix with 11 degrees of freedom), scored as it is, then fitted to the model. Only the
    best _N_LOCAL hypotheses with distinct inlier sets are kept.
    """
    n = len(X)
    with np.errstate(all="ignore"):  # degenerate sets give non-finite cameras, scored as explaining nothing
        if not refine:
            rays = np.column_stack([_normalized(x, K), np.ones(n)])
            rays /= np.linalg.norm(rays, axis=1, keepdims=True)
            idx = _samples(n, 3, seed)
            R, t, _ = _p3p(X[idx], rays[idx])
            Xc = np.einsum("hij,nj->hni", R, X) + t[:, None]
            z = Xc[..., 2]
            a, b = Xc[..., 0] / z, Xc[..., 1] / z
            uv = np.stack([K[0, 0] * a + K[0, 1] * b + K[0, 2], K[1, 1] * b + K[1, 2]], axis=-1)
        else:
            idx = _samples(n, 6, seed)
            P = _dlt(X[idx], x[idx])
            proj = np.einsum("hij,nj->hni", P, np.column_stack([X, np.ones(n)]))
            z = proj[..., 2]
            uv = proj[..., :2] / z[..., None]
        cost, masks = _score(uv, z, x, thr)
    order = np.argsort(np.where(np.isfinite(cost), cost, np.inf), kind="stable")
    out, seen = [], set()
    for j in order:
        key = masks[j].tobytes()
        if key in seen:
            continue
        params = _pack(R[j], t[j], K, False) if not refine else _camera_params(P[j], K)
        if params is None or not np.all(np.isfinite(params)):
            continue
        seen.add(key)
        out.append((params, masks[j]))
        if len(out) == _N_LOCAL:
            break
    return out


def _local_optimisation(params, mask, X, x, K, refine, thr, min_fit):
    """Refit on the inliers and reclassify until the inlier set is stable (Chum et al. 2003).

    Returns the best (MSAC cost, params, inlier mask) seen, or None when the hypothesis has fewer than
    min_fit inliers.
    """
    best = None
    for _ in range(_LOCAL_ROUNDS):
        if np.sum(mask) < min_fit:
            break
        params = _lm(params, X[mask], x[mask], K, refine)
        err, _ = _point_errors(params, X, x, K, refine)
        cost = float(np.sum(np.minimum(err**2, thr**2)))
        new = err <= thr
        if best is None or cost < best[0]:
            best = (cost, params, new)
        if np.array_equal(new, mask):
            break
        mask = new
    return best


def _list(indices, at_most=8):
    text = ", ".join(str(int(i)) for i in indices[:at_most])
    return text + (", …" if len(indices) > at_most else "")


# -- the solver --------------------------------------------------------------------------------------


def register_camera(
    points3d,
    pixels,
    K,
    width,
    height,
    *,
    refine_intrinsics=False,
    initial=None,
    robust=True,
    click_sigma_px=CLICK_SIGMA_PX,
    seed=0,
    source=None,
):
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
        A starting camera (e.g. a previous registration), tried besides the minimal-set ones.
    robust : bool, default=True
        Reject the points that the consensus camera does not explain (see Notes). False: ordinary
        least squares on all points, started from the consensus camera; nothing is rejected.
    click_sigma_px : float, default=1.0
        σ of the clicks' error, pixels per axis. A point is an outlier when its residual exceeds
        3.72 σ; the camera is refused when its inliers' RMS exceeds 2 σ.
    seed : int, default=0
        Seed of `numpy.random.default_rng` for the minimal sets when there are too many to try all
        (more than 2000: over 24 points, or 14 with ``refine_intrinsics``).
    source : str or Path, optional
        The points' file, named at the start of every error message about the points.

    Returns
    -------
    Registration

    Raises
    ------
    InputError
        Fewer than 4 points (6 with ``refine_intrinsics``), non-finite values, collinear 3-D points,
        coplanar points with ``refine_intrinsics``, a solution that leaves the camera undetermined,
        points behind the camera (``robust=False``), and an unreliable camera: one that rejects
        points while fewer than 6 (8 with intrinsics) or not more than half of them agree on it, or
        whose inliers' reprojection RMS exceeds 2 × ``click_sigma_px``.

    Notes
    -----
    The camera minimises Σ_i ‖π(K, R(r) X_i + t) − x_i‖² over the inliers, over (r, t) [and f, cx,
    cy], with R(r) the rotation of the rotation vector r and π the pinhole projection (u, v) =
    (fx X/Z + s Y/Z + cx, fy Y/Z + cy) (scipy's trust-region least squares).

    The inliers come from LO-RANSAC (Chum, Matas & Kittler 2003). Hypotheses: the poses of every
    triple of points by P3P (`_p3p`; with intrinsics, the cameras of every sextuple by the DLT),
    all of them when there are at most 2000 sets, else 2000 drawn with ``seed``, and ``initial``.
    Each is scored by MSAC, Σ_i min(e_i², τ²) with τ = 3.72 σ (the 0.999 quantile of a 2-D Gaussian
    click error's norm); the best 8 with distinct inlier sets are refined on their inliers and
    reclassified until the set is stable, and the best of those is refined once more by least
    squares. 4 or 5 points fix a camera but cannot outvote a bad click among them: the camera is then
    kept only when every point fits.
    """
    where = f"{source}: " if source is not None else ""
    if (
        isinstance(click_sigma_px, bool)
        or not isinstance(click_sigma_px, (int, float, np.integer, np.floating))
        or not 0 < click_sigma_px < np.inf
    ):
        raise InputError(f"click_sigma_px (--click-sigma) must be a positive number of pixels; got {click_sigma_px!r}")
    sigma = float(click_sigma_px)
    X, x, K = _check_inputs(points3d, pixels, K, width, height, refine_intrinsics, where)
    if initial is not None and not isinstance(initial, Camera):
        raise InputError(f"initial must be a Camera; got {type(initial).__name__}")
    n = len(X)
    refine = bool(refine_intrinsics)
    min_fit = MIN_POINTS_INTRINSICS if refine else MIN_POINTS
    thr = sigma * np.sqrt(-2.0 * np.log1p(-_INLIER_QUANTILE))

    # 1. Hypotheses, each locally optimised; the best MSAC score wins.
    hypotheses = _hypotheses(X, x, K, refine, thr, seed)
    if initial is not None:
        p0 = _pack(initial.R, initial.t, initial.K, refine)
        err, _ = _point_errors(p0, X, x, K, refine)
        hypotheses.append((p0, err <= thr))
    best = None
    for params, mask in hypotheses:
        found = _local_optimisation(params, mask, X, x, K, refine, thr, min_fit)
        if found is not None and (best is None or found[0] < best[0]):
            best = found
    if best is None and not robust and hypotheses:
        best = (None, *hypotheses[0])  # least squares on all points needs only a start
    if best is None:
        raise InputError(
            f"{where}no camera explains more than {min_fit - 1} of the {n} points within {thr:.3g} px "
            f"(3.72 × the click σ of {sigma:g} px): check that the 3-D points and pixels pair up"
        )
    _, params, mask = best

    # 2. Least squares on the inliers (on all points if not robust), reclassified until stable.
    if not robust:
        mask = np.ones(n, dtype=bool)
    for _ in range(_LOCAL_ROUNDS):
        res = _solve(params, X[mask], x[mask], K, refine)
        params = res.x
        err, depth = _point_errors(params, X, x, K, refine)
        new = err <= thr
        if not robust or np.array_equal(new, mask) or np.sum(new) < min_fit:
            break
        mask = new

    # 3. Refuse an unreliable camera.
    if np.any(depth[mask] <= 0):
        raise InputError(
            f"{where}the camera fit puts feature points behind the camera: check that the 3-D points and pixels pair up"
        )
    k = int(np.sum(mask))
    need = max(_MIN_CONSENSUS[refine], n // 2 + 1)
    if k < n and k < need:
        raise InputError(
            f"{where}only {k} of the {n} points agree on a camera (within {thr:.3g} px, 3.72 × the click σ of "
            f"{sigma:g} px) and rejecting the rest needs {need} (the camera's {min_fit}, two more, and over half); "
            f"points {_list(np.flatnonzero(~mask))} disagree: check that the 3-D points and pixels pair up"
        )
    _check_spread(X[mask], refine, where, "inlying ")
    J = res.jac
    norms = np.linalg.norm(J, axis=0)
    sv = np.linalg.svd(J / np.where(norms > 0, norms, 1.0), compute_uv=False)
    if np.min(norms) <= 0 or sv[-1] <= 0 or sv[0] / sv[-1] > _MAX_CONDITION:
        raise InputError(
            f"{where}the feature points do not determine the camera (degenerate configuration); "
            "add points spread in depth and across the image"
        )
    rms = float(np.sqrt(np.mean(err[mask] ** 2)))
    if rms > _MAX_RMS_FACTOR * sigma:
        raise InputError(
            f"{where}the camera fits its {k} inlying points with a reprojection RMS of {rms:.3g} px, over "
            f"{_MAX_RMS_FACTOR:g} × the click σ of {sigma:g} px: check the intrinsics (K, the image size) and the "
            "points, or state the clicks' σ (click_sigma_px, --click-sigma) if they are less precise"
        )
    R, t, K_fit = _unpack(params, K, refine)
    camera = Camera(K=K_fit, R=_nearest_rotation(R), t=t, width=int(width), height=int(height))
    err.setflags(write=False)
    mask.setflags(write=False)
    return Registration(
        camera=camera, reprojection_rms_px=rms, residuals_px=err, inliers=mask, inlier_threshold_px=float(thr)
    )


def _nearest_rotation(M):
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    if np.linalg.det(R) < 0:
        R = U @ np.diag([1.0, 1.0, -1.0]) @ Vt
    return R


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
