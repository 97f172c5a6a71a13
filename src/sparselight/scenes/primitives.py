"""Closed, outward-oriented triangle-mesh parts for the builtin scenes (z up, ground z = 0)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh

__all__ = [
    "ground",
    "box",
    "rounded_box",
    "rod",
    "sphere",
    "ellipsoid",
    "lathe",
    "tube",
    "merge",
]


def look_at_camera(eye, target, fov_y, size=128):
    """A builtin scene's camera as scene-file data: a ``size`` × ``size`` look-at camera with z up.

    Parameters
    ----------
    eye, target : (3,) sequence of float
        Camera centre and the point it looks at, metres.
    fov_y : float
        Vertical field of view, degrees.
    size : int, default=128
        Image width and height, pixels.
    """
    return {
        "eye": list(eye),
        "target": list(target),
        "up": [0.0, 0.0, 1.0],
        "fov_y": float(fov_y),
        "width": int(size),
        "height": int(size),
    }


def _as_point(p, name: str) -> np.ndarray:
    """Return ``p`` as a finite float64 array of shape (3,), or raise naming ``name``."""
    a = np.asarray(p, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers; got {p!r}")
    return a


def _positive(x, name: str) -> float:
    """Return ``x`` as a float, or raise if it is not finite and > 0."""
    v = float(x)
    if not np.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0; got {x!r}")
    return v


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Flip a closed mesh in place if its signed volume is negative (inward winding)."""
    if mesh.volume < 0.0:
        mesh.invert()
    return mesh


def ground(size: float = 20.0) -> trimesh.Trimesh:
    """Square ground plane at z = 0, centred at the origin, normal +z.

    Parameters
    ----------
    size : float, default=20.0
        Side length of the square (scene units). Must be > 0.

    Returns
    -------
    trimesh.Trimesh
        4 vertices, 2 triangles wound counter-clockwise seen from +z (face normals (0, 0, 1)).
        An open surface (not watertight) by design.
    """
    h = 0.5 * _positive(size, "size")
    vertices = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=False)


def box(extents: Sequence[float] = (1.0, 1.0, 1.0), center: Sequence[float] = (0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    """Axis-aligned closed box.

    Parameters
    ----------
    extents : (3,) float, default=(1, 1, 1)
        Side lengths along x, y, z (scene units), each > 0.
    center : (3,) float, default=(0, 0, 0)
        Centre of the box (scene units).

    Returns
    -------
    trimesh.Trimesh
        8 vertices, 12 triangles, watertight, outward normals.
    """
    ext = _as_point(extents, "extents")
    if np.any(ext <= 0.0):
        raise ValueError(f"extents must all be > 0; got {extents!r}")
    c = _as_point(center, "center")
    return trimesh.creation.box(extents=ext, transform=trimesh.transformations.translation_matrix(c))


def rounded_box(
    extents: Sequence[float] = (1.0, 1.0, 1.0),
    center: Sequence[float] = (0.0, 0.0, 0.0),
    radius: float = 0.1,
    subdivisions: int = 2,
) -> trimesh.Trimesh:
    """Axis-aligned box with edges and corners rounded to ``radius`` (no sharp corners).

    Built as the convex hull of eight spheres of radius ``radius`` inset from the corners, so it
    is exactly convex and closed.

    Parameters
    ----------
    extents : (3,) float
        Overall side lengths along x, y, z (scene units), each > ``2 * radius``.
    center : (3,) float
        Centre (scene units).
    radius : float, default=0.1
        Rounding radius (scene units), > 0.
    subdivisions : int, default=2
        Icosphere subdivisions of the corner spheres (2 -> ~430 triangles in all).

    Returns
    -------
    trimesh.Trimesh
        Watertight, convex, outward normals.
    """
    ext = _as_point(extents, "extents")
    rad = _positive(radius, "radius")
    if np.any(ext <= 2.0 * rad):
        raise ValueError(f"extents must all exceed 2 * radius = {2 * rad}; got {extents!r}")
    ball = trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=rad).vertices
    half = 0.5 * ext - rad
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    points = (corners[:, None, :] + ball[None, :, :]).reshape(-1, 3) + _as_point(center, "center")
    return _outward(trimesh.convex.convex_hull(points))


def rod(
    p0: Sequence[float] = (0.0, 0.0, 0.0),
    p1: Sequence[float] = (0.0, 0.0, 1.0),
    radius: float = 0.05,
    sections: int = 16,
) -> trimesh.Trimesh:
    """Closed circular cylinder whose axis runs from ``p0`` to ``p1``.

    Parameters
    ----------
    p0, p1 : (3,) float
        Centres of the two end caps (scene units); must differ.
    radius : float, default=0.05
        Cylinder radius (scene units), > 0.
    sections : int, default=16
        Number of facets around the axis (>= 3).

    Returns
    -------
    trimesh.Trimesh
        ``4 * sections`` triangles, watertight, outward normals.
    """
    a, b = _as_point(p0, "p0"), _as_point(p1, "p1")
    if np.linalg.norm(b - a) <= 0.0:
        raise ValueError(f"p0 and p1 must differ; got p0={p0!r}, p1={p1!r}")
    if int(sections) < 3:
        raise ValueError(f"sections must be >= 3; got {sections!r}")
    mesh = trimesh.creation.cylinder(
        radius=_positive(radius, "radius"), segment=np.stack([a, b]), sections=int(sections)
    )
    return _outward(mesh)


def sphere(center: Sequence[float] = (0.0, 0.0, 0.0), radius: float = 1.0, subdivisions: int = 2) -> trimesh.Trimesh:
    """Closed icosphere.

    Parameters
    ----------
    center : (3,) float
        Centre (scene units).
    radius : float, default=1.0
        Radius (scene units), > 0.
    subdivisions : int, default=2
        Icosahedron subdivisions: 20 * 4**subdivisions triangles (2 -> 320).

    Returns
    -------
    trimesh.Trimesh
        Watertight, outward normals.
    """
    mesh = trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=_positive(radius, "radius"))
    mesh.apply_translation(_as_point(center, "center"))
    return mesh


def ellipsoid(
    center: Sequence[float], radii: Sequence[float], subdivisions: int = 3, rotation_z_deg: float = 0.0
) -> trimesh.Trimesh:
    """Closed ellipsoid: an icosphere scaled by ``radii`` along x, y, z, then turned about z.

    Parameters
    ----------
    center : (3,) float
        Centre (scene units).
    radii : (3,) float
        Semi-axes along x, y, z before the turn (scene units), each > 0.
    subdivisions : int, default=3
        Icosphere subdivisions (3 -> 1280 triangles).
    rotation_z_deg : float, default=0
        Turn about the vertical axis through ``center`` (degrees, counter-clockwise from +z).

    Returns
    -------
    trimesh.Trimesh
        Watertight, outward normals.
    """
    r = _as_point(radii, "radii")
    if np.any(r <= 0.0):
        raise ValueError(f"radii must all be > 0; got {radii!r}")
    mesh = trimesh.creation.icosphere(subdivisions=int(subdivisions), radius=1.0)
    mesh.apply_scale(r)
    turn = trimesh.transformations.rotation_matrix(np.radians(rotation_z_deg), [0, 0, 1])
    mesh.apply_transform(turn)
    mesh.apply_translation(_as_point(center, "center"))
    return mesh


def lathe(profile: Sequence[Sequence[float]], sections: int = 64) -> trimesh.Trimesh:
    """Solid of revolution about the z axis (cups, saucers, plates).

    Parameters
    ----------
    profile : (n, 2) float
        Closed outline in the (r, z) half-plane (scene units), r >= 0. The first and last points
        must lie on the axis (r = 0) so that the solid is closed; in between, r > 0. Either winding
        is accepted; the result is oriented outward.
    sections : int, default=64
        Number of facets around the axis.

    Returns
    -------
    trimesh.Trimesh
        Watertight, outward normals; ``2 * (n - 2) * sections`` triangles.
    """
    pts = np.asarray(profile, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
        raise ValueError(f"profile must have shape (n, 2) with n >= 3; got {pts.shape}")
    if pts[0, 0] != 0.0 or pts[-1, 0] != 0.0 or np.any(pts[1:-1, 0] <= 0.0):
        raise ValueError("profile must start and end on the axis (r = 0) and have r > 0 in between")
    mesh = trimesh.creation.revolve(pts, sections=int(sections))
    return _outward(mesh)


def _rotation_minimizing_frames(
    points: np.ndarray, normal_hint: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tangents, normals, binormals (each (n, 3)) along a polyline, by double reflection.

    Wang, Jüttler, Zheng & Liu, "Computation of rotation minimizing frames", ACM TOG 27(1), 2008.
    """
    n = len(points)
    seg = np.diff(points, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True)
    tangents = np.empty((n, 3))
    tangents[0], tangents[-1] = seg[0], seg[-1]
    if n > 2:
        mid = seg[:-1] + seg[1:]
        tangents[1:-1] = mid / np.linalg.norm(mid, axis=1, keepdims=True)
    # first normal: the hint projected off the first tangent, else any perpendicular
    t0 = tangents[0]
    hint = normal_hint if normal_hint is not None else np.array([0.0, 0.0, 1.0])
    u = hint - np.dot(hint, t0) * t0
    if np.linalg.norm(u) < 1e-8:
        u = np.cross(t0, [1.0, 0.0, 0.0] if abs(t0[0]) < 0.9 else [0.0, 1.0, 0.0])
    normals = np.empty((n, 3))
    normals[0] = u / np.linalg.norm(u)
    for i in range(n - 1):
        v1 = points[i + 1] - points[i]
        c1 = np.dot(v1, v1)
        r_l = normals[i] - (2.0 / c1) * np.dot(v1, normals[i]) * v1
        t_l = tangents[i] - (2.0 / c1) * np.dot(v1, tangents[i]) * v1
        v2 = tangents[i + 1] - t_l
        c2 = np.dot(v2, v2)
        r_next = r_l - (2.0 / c2) * np.dot(v2, r_l) * v2 if c2 > 1e-18 else r_l
        normals[i + 1] = r_next / np.linalg.norm(r_next)
    binormals = np.cross(tangents, normals)
    return tangents, normals, binormals


def tube(
    path: Sequence[Sequence[float]],
    radius: float | Sequence[float],
    sections: int = 12,
    normal_hint: Sequence[float] | None = None,
) -> trimesh.Trimesh:
    """Closed tube swept along a polyline, with flat end caps (handles, bent bars).

    Parameters
    ----------
    path : (n, 3) float
        Centre line (scene units), n >= 2, consecutive points distinct. Bends should be gentle
        compared with ``radius`` or the tube folds over itself (still fine for ray tracing).
    radius : float or (2,) float, or (n,) / (n, 2) per path point
        Circular radius, or elliptical semi-axes (along the frame normal, along the binormal),
        in scene units, all > 0.
    sections : int, default=12
        Facets around the centre line (>= 3).
    normal_hint : (3,) float, optional
        Direction the first frame normal is made to point to (projected off the first tangent);
        default +z. For a flat strap lying on a table pass (0, 0, 1) with ``radius=(thick, wide)``.

    Returns
    -------
    trimesh.Trimesh
        Watertight, outward normals; ``2 * sections * n`` triangles.
    """
    pts = np.asarray(path, dtype=np.float64)
    n = len(pts)
    if pts.ndim != 2 or pts.shape[1] != 3 or n < 2 or not np.all(np.isfinite(pts)):
        raise ValueError(f"path must be finite with shape (n, 3), n >= 2; got shape {pts.shape}")
    if np.any(np.linalg.norm(np.diff(pts, axis=0), axis=1) <= 0.0):
        raise ValueError("path has repeated consecutive points")
    m = int(sections)
    if m < 3:
        raise ValueError(f"sections must be >= 3; got {sections!r}")
    r = np.asarray(radius, dtype=np.float64)
    if r.ndim == 0:
        r = np.full((n, 2), float(r))
    elif r.shape == (2,):
        r = np.tile(r, (n, 1))
    elif r.shape == (n,):
        r = np.stack([r, r], axis=1)
    if r.shape != (n, 2) or np.any(~np.isfinite(r)) or np.any(r <= 0.0):
        raise ValueError(f"radius must be > 0 with shape (), (2,), (n,) or (n, 2), n={n}; got {np.shape(radius)}")
    hint = None if normal_hint is None else _as_point(normal_hint, "normal_hint")
    _, nor, bin_ = _rotation_minimizing_frames(pts, hint)

    theta = 2.0 * np.pi * np.arange(m) / m
    cos, sin = np.cos(theta), np.sin(theta)
    # ring vertex (i, j) = p_i + a_i cos θ_j N_i + b_i sin θ_j B_i; (N, B, T) is right-handed
    rings = (
        pts[:, None, :]
        + (r[:, 0, None] * cos)[:, :, None] * nor[:, None, :]
        + (r[:, 1, None] * sin)[:, :, None] * bin_[:, None, :]
    )
    vertices = np.concatenate([rings.reshape(-1, 3), pts[[0, -1]]])
    i = np.arange(n - 1)[:, None]
    j = np.arange(m)[None, :]
    a = i * m + j
    b = i * m + (j + 1) % m
    c = (i + 1) * m + (j + 1) % m
    d = (i + 1) * m + j
    side = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    start, end = n * m, n * m + 1
    jj = np.arange(m)
    cap0 = np.stack([np.full(m, start), (jj + 1) % m, jj], axis=1)
    cap1 = np.stack([np.full(m, end), (n - 1) * m + jj, (n - 1) * m + (jj + 1) % m], axis=1)
    faces = np.concatenate([side, cap0, cap1])
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    return _outward(mesh)


def merge(meshes: Sequence[trimesh.Trimesh]) -> trimesh.Trimesh:
    """Concatenate parts into one mesh without merging vertices (a boolean-free union).

    Overlapping closed parts stay separate closed shells, so the result is watertight when every
    part is; interiors that overlap are harmless for ray tracing.

    Parameters
    ----------
    meshes : sequence of trimesh.Trimesh
        Parts in world coordinates; at least one.

    Returns
    -------
    trimesh.Trimesh
    """
    meshes = list(meshes)
    if not meshes:
        raise ValueError("merge needs at least one mesh")
    vertices, faces, offset = [], [], 0
    for mesh in meshes:
        vertices.append(np.asarray(mesh.vertices, dtype=np.float64))
        faces.append(np.asarray(mesh.faces, dtype=np.int64) + offset)
        offset += len(mesh.vertices)
    return trimesh.Trimesh(vertices=np.concatenate(vertices), faces=np.concatenate(faces), process=False)
