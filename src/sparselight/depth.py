"""Geometry from a depth map: a height-field triangle mesh, placed in a stated world frame.

A depth map gives, per pixel, the depth z (distance along the optical axis, not along the ray) of
the surface seen through the pixel's centre by a pinhole camera of intrinsics K (DESIGN.md §1:
OpenCV axes, centres at +½). `depth_mesh` turns it into the triangles of a scene:

- **Vertices**: one per valid pixel (finite depth > 0; 0, NaN and ±inf mark missing depth), at
  X_cam = z · K⁻¹ (u, v, 1) in camera coordinates with (u, v) = (c + ½, r + ½) the pixel's centre —
  except on the image's border, where the outermost rows and columns sit on the image's edge
  (u = 0 or W, v = 0 or H) so that the mesh covers the border pixels whole instead of half, their
  depth extrapolated there from the pixel and its inner neighbour (`_extend_to_edges`; exact on a
  plane). Pixels that no kept triangle uses are dropped.
- **Triangles**: each 2 × 2 block of pixels a = (r, c), b = (r, c+1), d = (r+1, c), e = (r+1, c+1)
  is split along b–d into (a, d, b) and (b, d, e), wound so that their normals face the camera. A
  triangle is kept when its three pixels are valid and its depths are within a relative spread
  ``max_depth_jump`` (default `DEFAULT_MAX_DEPTH_JUMP` = 0.05): (z_max − z_min) ≤ jump · z_min.
  A larger spread is a depth discontinuity — an object's silhouette against what lies behind it —
  whose bridging triangle would be a wall that is not there, casting shadows onto the background.
  The price of a relative threshold: a smooth surface seen at a grazing angle changes depth from
  pixel to pixel too. On a plane the depth ratio of neighbouring rows is (v + 1 − v_h)/(v − v_h),
  so a floor is cut within 1/jump = 20 rows of its horizon v_h; in angles, where the view ray
  meets the surface at less than atan(1/(f · jump)) — 2.3° at f = 500 px, 17° at f = 64 px. No
  local rule can do better at low resolution: there a slanted plane and a depth step look alike.
- **World frame** (DESIGN.md §1: z up). ``up`` is the world's up direction in camera coordinates,
  by default the camera's −y (an upright camera: up in the image is up in the world). The world
  axes are, in camera coordinates, e_z = up / ‖up‖, e_y = the optical axis (0, 0, 1) made
  orthogonal to e_z (the camera looks along world +y, tilted by the angle between ``up`` and −y),
  and e_x = e_y × e_z (the camera's right, horizontal). The camera centre is at (0, 0, h): h is
  ``camera_height`` if given, else the height that puts the lowest vertex on z = 0 (a visible
  floor becomes the ground plane z = 0). In the OpenCV convention the camera is R = [e_x e_y e_z]
  (columns), t = −R (0, 0, h), so that X_cam = R X_world + t, and `depth_mesh` returns it with the
  depth map's size: the camera of the scene unless the scene file gives one.

`render_depth` is the inverse, for synthetic data and tests: the z-depth of a scene at the pixel
centres, traced with Embree.
"""

import numpy as np
import trimesh

from .camera import Camera
from .errors import InputError
from .schema import MAX_IMAGE_SIDE, intrinsics_problem

__all__ = ["DEFAULT_MAX_DEPTH_JUMP", "CAMERA_UP", "depth_frame", "depth_mesh", "render_depth"]

#: Largest relative depth spread (z_max − z_min) / z_min of a kept triangle (module docstring).
DEFAULT_MAX_DEPTH_JUMP = 0.05
#: The default world up in camera coordinates: the camera's −y (up in the image).
CAMERA_UP = (0.0, -1.0, 0.0)


def depth_frame(up=CAMERA_UP):
    """The world axes of a depth map's frame, in camera coordinates (module docstring).

    Parameters
    ----------
    up : (3,) array_like, default (0, −1, 0)
        World up in camera coordinates; any length > 0, not along the optical axis.

    Returns
    -------
    R : (3, 3) float64
        Rotation with columns e_x, e_y, e_z: X_cam = R X_world + t.
    """
    up = np.asarray(up, dtype=np.float64)
    norm = np.linalg.norm(up) if up.shape == (3,) and np.all(np.isfinite(up)) else 0.0
    if norm == 0.0 or np.hypot(up[0], up[1]) <= 1e-9 * norm:
        raise InputError(f"up must be a non-zero 3-vector not along the optical axis; got {up.tolist()}")
    e_z = up / norm
    forward = np.array([0.0, 0.0, 1.0])
    e_y = forward - e_z[2] * e_z
    e_y /= np.linalg.norm(e_y)
    e_x = np.cross(e_y, e_z)
    return np.stack([e_x, e_y, e_z], axis=1)


def _check_depth(depth, where):
    """(H, W) float64 depth with missing values as NaN; negative values refused."""
    z = np.array(depth, dtype=np.float64)
    if z.ndim != 2 or min(z.shape) < 2 or max(z.shape) > MAX_IMAGE_SIDE:
        raise InputError(
            f"{where}: expected a depth map of shape (H, W), 2 <= H, W <= {MAX_IMAGE_SIDE}; got shape {z.shape}"
        )
    negative = z < 0  # −inf included
    if np.any(negative):
        raise InputError(
            f"{where}: depth must be >= 0 (0, NaN and inf mark missing depth); "
            f"{int(negative.sum())} values are negative, the smallest {z[negative].min():.6g}"
        )
    z[~np.isfinite(z) | (z == 0)] = np.nan
    return z


def _positions(n):
    """Continuous pixel coordinates of the vertices along one image axis of n pixels: centres, ends on the edges."""
    x = np.arange(n) + 0.5
    x[0], x[-1] = 0.0, float(n)
    return x


def _extend_to_edges(z, max_depth_jump):
    """Depth at the vertices: z, but on the outermost rows and columns extrapolated half a pixel outward.

    Inverse depth is affine in the image coordinates on a plane, so 1/z at the image's edge is
    1.5/z₀ − 0.5/z₁ from the outermost pixel (z₀) and its inner neighbour (z₁); where the
    neighbour is missing, across a depth discontinuity, or the extrapolation does not stay within
    the jump, z₀ is kept.
    """
    zv = z.copy()
    for axis in (1, 0):  # columns, then rows (the corners get both)
        for outer, inner in ((0, 1), (-1, -2)):
            z0, z1 = np.take(zv, outer, axis=axis), np.take(zv, inner, axis=axis)
            with np.errstate(invalid="ignore", divide="ignore"):
                edge = 1.0 / (1.5 / z0 - 0.5 / z1)
                ok = np.isfinite(edge) & (edge > 0) & (np.abs(edge - z0) <= 0.5 * max_depth_jump * z0)
                ok &= np.abs(z1 - z0) <= max_depth_jump * np.minimum(z0, z1)
            index = [slice(None), slice(None)]
            index[axis] = outer
            zv[tuple(index)] = np.where(ok, edge, z0)
    return zv


def depth_mesh(
    depth, K, *, scale=1.0, up=CAMERA_UP, max_depth_jump=DEFAULT_MAX_DEPTH_JUMP, camera_height=None, where="depth map"
):
    """The height-field mesh of a depth map in its world frame, and the camera that took it.

    Parameters
    ----------
    depth : (H, W) array_like
        Stored depth values, z = ``scale`` · value; 0, NaN and inf mark missing depth.
    K : (3, 3) array_like
        Intrinsics of the depth map's pixels, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
    scale : float, default=1
        Scene units (metres) per stored value, e.g. 0.001 for a 16-bit PNG in millimetres.
    up : (3,) array_like, default (0, −1, 0)
        World up in camera coordinates (`depth_frame`).
    max_depth_jump : float, default=0.05
        Largest relative depth spread of a kept triangle (module docstring).
    camera_height : float, optional
        Height of the camera centre above z = 0, scene units; default: the lowest vertex on z = 0.
    where : str
        Names the input in error messages.

    Returns
    -------
    mesh : trimesh.Trimesh
        World coordinates (scene units), normals facing the camera.
    camera : Camera
        K, the frame's R, t and the depth map's size.

    Raises
    ------
    InputError
        A bad shape, negative depth, a bad K, ``up`` or ``scale``, or no triangle left.
    """
    z = _check_depth(depth, where)
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or intrinsics_problem(K):
        raise InputError(f"{where}: K: {intrinsics_problem(K) if K.shape == (3, 3) else 'expected a 3x3 matrix'}")
    if not (np.isfinite(scale) and scale > 0):
        raise InputError(f"{where}: scale must be a finite number > 0; got {scale!r}")
    if not (0 < max_depth_jump < np.inf):
        raise InputError(f"{where}: max_depth_jump must be a finite number > 0; got {max_depth_jump!r}")
    R = depth_frame(up)
    z = z * float(scale)
    h, w = z.shape
    # pixel centres, but on the image's outer edge for the outermost rows and columns (module docstring)
    v, u = np.meshgrid(_positions(h), _positions(w), indexing="ij")
    zv = _extend_to_edges(z, max_depth_jump)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam_points = np.stack([(u - cx) / fx * zv, (v - cy) / fy * zv, zv], axis=-1).reshape(-1, 3)

    index = np.arange(h * w).reshape(h, w)
    a, b, d, e = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    faces = np.concatenate([np.stack([a, d, b], -1).reshape(-1, 3), np.stack([b, d, e], -1).reshape(-1, 3)])
    zf = z.ravel()[faces]  # (F, 3), NaN where a pixel is missing
    with np.errstate(invalid="ignore"):
        keep = np.all(np.isfinite(zf), axis=1) & (zf.max(axis=1) - zf.min(axis=1) <= max_depth_jump * zf.min(axis=1))
    faces = faces[keep]
    if len(faces) == 0:
        valid = int(np.isfinite(z).sum())
        raise InputError(
            f"{where}: no triangle left: {valid} of {z.size} pixels have depth, and no three "
            f"neighbouring ones within a relative depth spread of {max_depth_jump:g} (max_depth_jump)"
        )
    used = np.unique(faces)
    cam_points = cam_points[used]
    faces = np.searchsorted(used, faces)
    world_rel = cam_points @ R  # Rᵀ X_cam per row: world coordinates relative to the camera centre
    height = -float(world_rel[:, 2].min()) if camera_height is None else float(camera_height)
    centre = np.array([0.0, 0.0, height])
    mesh = trimesh.Trimesh(world_rel + centre, faces, process=False)
    camera = Camera(K=K, R=R, t=-(R @ centre), width=w, height=h)
    return mesh, camera


def render_depth(scene):
    """The z-depth of a scene at its camera's pixel centres, traced with Embree (float32 rays).

    Parameters
    ----------
    scene : Scene

    Returns
    -------
    depth : (H, W) float64
        Depth along the optical axis, scene units; inf where the pixel's centre ray misses.
    """
    from .transport._embree import EmbreeTracer

    cam = scene.camera
    eye, dirs = cam.rays(cam.pixel_samples(1))
    prim, dist = EmbreeTracer(scene.triangles).intersect(np.broadcast_to(eye, dirs.shape), dirs)
    z = dist.astype(np.float64) * (dirs @ cam.R[2])  # distance along the unit ray × cos(angle to the axis)
    z[prim < 0] = np.inf
    return z.reshape(cam.height, cam.width)
