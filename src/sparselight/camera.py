"""Pinhole cameras: look-at or intrinsics/extrinsics, camera rays, projection (DESIGN.md §1).

The camera frame is OpenCV's: x right, y down, z forward. ``R``, ``t`` map world to camera,
x_cam = R x_world + t. Image row 0 is the top, column 0 the left; pixel (row r, column c) covers
[c, c+1) × [r, r+1) in continuous pixel coordinates (u, v), so its centre is (c + ½, r + ½).
"""

from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .schema import MAX_IMAGE_SIDE, intrinsics_problem, load, look_at_problem, rotation_problem, validate

__all__ = ["Camera"]


def _as_array(value, shape, name):
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        raise InputError(f"camera {name} must be a finite array of shape {shape}; got {np.shape(value)}")
    return a


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera.

    Attributes
    ----------
    K : (3, 3) float64
        Intrinsics [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels.
    R : (3, 3) float64
        World-to-camera rotation (OpenCV convention).
    t : (3,) float64
        World-to-camera translation.
    width, height : int
        Image size in pixels.
    """

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: int
    height: int

    def __post_init__(self):
        object.__setattr__(self, "K", _as_array(self.K, (3, 3), "K"))
        object.__setattr__(self, "R", _as_array(self.R, (3, 3), "R"))
        object.__setattr__(self, "t", _as_array(self.t, (3,), "t"))
        for name in ("width", "height"):
            v = getattr(self, name)
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 1 <= v <= MAX_IMAGE_SIDE:
                raise InputError(f"camera {name} must be an integer in [1, {MAX_IMAGE_SIDE}]; got {v!r}")
            object.__setattr__(self, name, int(v))
        for name, problem in (("R", rotation_problem(self.R)), ("K", intrinsics_problem(self.K))):
            if problem:
                raise InputError(f"camera {name}: {problem}")

    @classmethod
    def look_at(cls, eye, target, up=(0.0, 0.0, 1.0), fov_y=40.0, width=128, height=128):
        """Camera at ``eye`` looking at ``target``; ``fov_y`` is the vertical field of view in degrees."""
        eye = _as_array(eye, (3,), "eye")
        target = _as_array(target, (3,), "target")
        up = _as_array(up, (3,), "up")
        fov_y = float(fov_y)
        if not 0.0 < fov_y < 180.0:
            raise InputError(f"camera fov_y must be in (0, 180) degrees; got {fov_y}")
        problem = look_at_problem(eye, target, up)
        if problem:
            raise InputError(f"camera: {problem[1]}")
        forward = (target - eye) / np.linalg.norm(target - eye)
        right = np.cross(forward, up)
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        R = np.stack([right, down, forward])
        f = 0.5 * height / np.tan(np.radians(fov_y) / 2.0)
        K = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
        return cls(K=K, R=R, t=-R @ eye, width=width, height=height)

    @classmethod
    def from_dict(cls, d, source="camera"):
        """Camera from a scene file's ``camera`` entry or a camera file: look-at keys or ``K``/``R``/``t``.

        Validated by `sparselight.schema` (DESIGN.md §5); errors name ``source`` and the key.
        """
        return cls.from_spec(validate("camera", d, source))

    @classmethod
    def load(cls, path):
        """Camera from a camera file (``sparselight register --out``, or either form of a scene camera)."""
        return cls.from_spec(load("camera", path))

    @classmethod
    def from_spec(cls, spec):
        """Camera from a validated `schema.LookAtCamera` or `schema.MatrixCamera`."""
        if hasattr(spec, "K"):
            return cls(K=spec.K, R=spec.R, t=spec.t, width=spec.width, height=spec.height)
        return cls.look_at(spec.eye, spec.target, spec.up, spec.fov_y, spec.width, spec.height)

    def to_dict(self):
        """The camera in the ``K``/``R``/``t`` form of a scene file."""
        return {
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "width": self.width,
            "height": self.height,
        }

    def resized(self, width, height):
        """The same view at another resolution (intrinsics scaled)."""
        s = np.diag([width / self.width, height / self.height, 1.0])
        return Camera(K=s @ self.K, R=self.R, t=self.t, width=width, height=height)

    @property
    def center(self):
        """Camera centre in world coordinates, (3,) float64."""
        return -self.R.T @ self.t

    @property
    def fov_y(self):
        """Vertical field of view in degrees."""
        return float(np.degrees(2.0 * np.arctan(0.5 * self.height / self.K[1, 1])))

    def pixel_samples(self, spp, pixels=None):
        """Stratified sub-pixel sample positions.

        Each pixel is split into s × s strata (spp = s²) and sampled at the stratum centres, which
        is a box pixel filter integrated by the midpoint rule.

        Parameters
        ----------
        spp : int
            A square number.
        pixels : (m,) array_like of int, optional
            Flat row-major indices of the pixels to sample, in this order (default: all of them).

        Returns
        -------
        uv : (m·spp, 2) float64
            (u, v) continuous pixel coordinates, pixel-major (the pixels, then strata); m = height·width
            by default, in row-major order.
        """
        s = int(round(np.sqrt(spp)))
        if s * s != spp or s < 1:
            raise InputError(f"spp must be a square number (1, 4, 9, 16, ...); got {spp}")
        offs = (np.arange(s) + 0.5) / s
        sv, su = np.meshgrid(offs, offs, indexing="ij")
        flat = np.arange(self.height * self.width) if pixels is None else np.asarray(pixels, dtype=np.int64)
        rows, cols = np.divmod(flat, self.width)
        u = cols.reshape(-1, 1) + su.reshape(1, -1)
        v = rows.reshape(-1, 1) + sv.reshape(1, -1)
        return np.stack([u.ravel(), v.ravel()], axis=1)

    def rays(self, uv):
        """World-space rays through continuous pixel positions.

        Parameters
        ----------
        uv : (n, 2) array_like
            (u, v) pixel coordinates.

        Returns
        -------
        origin : (3,) float64
            The camera centre.
        direction : (n, 3) float64
            Unit ray directions in world coordinates.
        """
        uv = np.asarray(uv, dtype=np.float64)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        d_cam = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], axis=1)
        d_world = d_cam @ self.R  # Rᵀ d for each row
        return self.center, d_world / np.linalg.norm(d_world, axis=1, keepdims=True)

    def project(self, points):
        """Project world points to continuous pixel coordinates.

        Parameters
        ----------
        points : (n, 3) array_like
            World points.

        Returns
        -------
        uv : (n, 2) float64
            (u, v) = (column, row) in continuous pixel coordinates (centres at +½).
        depth : (n,) float64
            z in the camera frame; points with depth ≤ 0 are behind the camera.
        """
        X = np.asarray(points, dtype=np.float64) @ self.R.T + self.t
        depth = X[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uvw = X @ self.K.T
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv, depth
