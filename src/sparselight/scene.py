"""Scenes: triangle meshes with Lambertian albedo and a camera; scene files and builtin scenes.

A scene file is JSON (DESIGN.md §5); mesh paths are relative to the file::

    {"camera": {"eye": [6, -6, 5], "target": [0, 0, 0.5], "up": [0, 0, 1],
                "fov_y": 40, "width": 128, "height": 128},
     "objects": [{"mesh": "bench.obj", "albedo": 0.8},
                 {"builtin": "ground", "size": 20.0, "albedo": 0.8}]}

Per object, optional ``translate`` (3,), ``rotate_deg`` (x, y, z, applied in that order about the
world axes, before the translation) and ``scale`` (a number or (3,)). ``builtin`` names a procedural
object (``ground``) or a whole builtin scene, whose objects are all added. An object may also be a
depth map, ``{"depth": "depth.png", "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "scale": 0.001}``
(`sparselight.depth`: a height-field mesh, in a world frame with z up and the camera above the
origin); a scene file with one needs no ``camera``. The format is declared
once, in `sparselight.schema` (``sparselight schema scene``); the loaders here build from its models.
"""

import hashlib
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import trimesh

from .camera import Camera
from .errors import InputError
from .io import read_depth, read_json
from .schema import MAX_IMAGE_SIDE, DepthObjectEntry, load, validate

__all__ = ["SceneObject", "Scene", "load_scene", "load_objects", "builtin_scene", "builtin_scene_names"]

_DEFAULT_ALBEDO = 0.8  # a scene-file object without "albedo" (DESIGN.md §5)


def _albedo(value, where):
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(f"{where}: albedo must be a number or 3 numbers in [0, 1]; got {value!r}") from None
    if a.shape == ():
        a = np.repeat(a, 3)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.any(a < 0) or np.any(a > 1):
        raise InputError(f"{where}: albedo must be a number or 3 numbers in [0, 1]; got {value!r}")
    return a


@dataclass(frozen=True, eq=False)
class SceneObject:
    """One Lambertian object: a triangle mesh in world coordinates and its albedo ρ, (3,) in [0, 1]
    (a number means gray; `Scene` checks and normalises it)."""

    name: str
    mesh: trimesh.Trimesh
    albedo: np.ndarray


def _check_mesh(mesh, where):
    if not isinstance(mesh, trimesh.Trimesh):
        raise InputError(f"{where}: not a triangle mesh (got {type(mesh).__name__})")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise InputError(f"{where}: the mesh is empty (no triangles)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputError(f"{where}: the mesh has non-finite vertex coordinates")
    if mesh.faces.shape[1] != 3 or mesh.faces.max() >= len(mesh.vertices) or mesh.faces.min() < 0:
        raise InputError(f"{where}: the mesh has invalid face indices")
    if not np.any(mesh.area_faces > 0):
        raise InputError(f"{where}: every triangle of the mesh has zero area")


class Scene:
    """An immutable scene: objects and a camera.

    Parameters
    ----------
    objects : sequence of SceneObject
    camera : Camera
    name : str
    """

    def __init__(self, objects, camera, name="scene"):
        objects = tuple(objects)
        if not objects:
            raise InputError(f"scene {name!r} has no objects")
        for obj in objects:
            _check_mesh(obj.mesh, f"scene {name!r}, object {obj.name!r}")
        # A number or 3 numbers in [0, 1], as in a scene file; stored as (3,) float64.
        objects = tuple(
            SceneObject(o.name, o.mesh, _albedo(o.albedo, f"scene {name!r}, object {o.name!r}")) for o in objects
        )
        self.objects = objects
        self.camera = camera
        self.name = name

    def __repr__(self):
        return (
            f"Scene({self.name!r}, {len(self.objects)} objects, {self.n_triangles} triangles, "
            f"{self.camera.width}x{self.camera.height})"
        )

    def with_camera(self, camera):
        """The same objects seen through another camera."""
        return Scene(self.objects, camera, self.name)

    def resized(self, width, height):
        """The same scene rendered at another image size."""
        return self.with_camera(self.camera.resized(width, height))

    @cached_property
    def triangles(self):
        """All triangles, (F, 3, 3) float64 world coordinates; read-only."""
        tri = np.concatenate([np.asarray(o.mesh.triangles, dtype=np.float64) for o in self.objects])
        tri.setflags(write=False)
        return tri

    @property
    def n_triangles(self):
        return sum(len(o.mesh.faces) for o in self.objects)

    @cached_property
    def face_albedo(self):
        """Albedo of every triangle, (F, 3) float64; read-only."""
        a = np.concatenate([np.tile(o.albedo, (len(o.mesh.faces), 1)) for o in self.objects])
        a.setflags(write=False)
        return a

    @cached_property
    def face_normals(self):
        """Geometric unit normal of every triangle (right-hand winding), (F, 3) float64; read-only."""
        tri = self.triangles
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)
        n.setflags(write=False)
        return n

    @cached_property
    def diagonal(self):
        """Length of the diagonal of the scene's bounding box (scene units)."""
        tri = self.triangles.reshape(-1, 3)
        return float(np.linalg.norm(tri.max(0) - tri.min(0)))

    @cached_property
    def content_hash(self):
        """A stable SHA-256 of geometry (float32-rounded), albedo and camera: the transport cache key."""
        h = hashlib.sha256(b"sparselight.scene/1")
        h.update(np.ascontiguousarray(self.triangles, dtype=np.float32).tobytes())
        h.update(np.ascontiguousarray(self.face_albedo, dtype=np.float32).tobytes())
        cam = self.camera
        for a in (cam.K, cam.R, cam.t):
            h.update(np.ascontiguousarray(a, dtype=np.float64).round(9).tobytes())
        h.update(f"{cam.width}x{cam.height}".encode())
        return h.hexdigest()

    def export(self, directory):
        """Write each object as PLY and a resolved scene file ``scene.json`` that loads back to this scene.

        Returns the path of the scene file.
        """
        from .io import atomic_write

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        entries = []
        for i, obj in enumerate(self.objects):
            fname = f"{i:02d}_{_safe(obj.name)}.ply"
            data = obj.mesh.export(file_type="ply")
            atomic_write(directory / fname, lambda tmp, data=data: tmp.write_bytes(data))
            entries.append({"name": obj.name, "mesh": fname, "albedo": obj.albedo.tolist()})
        doc = {"name": self.name, "camera": self.camera.to_dict(), "objects": entries}
        path = directory / "scene.json"
        atomic_write(path, lambda tmp: tmp.write_text(json.dumps(doc, indent=1)))
        return path


def _safe(name):
    return "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in name)


def builtin_scene_names():
    """Names of the procedural builtin scenes."""
    from .scenes import BUILTIN_SCENES

    return sorted(BUILTIN_SCENES)


def builtin_scene(name, width=None, height=None):
    """A builtin scene (``flagpole``, ``teacup``, ``table-chairs``, ``chair1``, ``chair2``, ``couch``)."""
    from .scenes import BUILTIN_SCENES

    if name not in BUILTIN_SCENES:
        raise InputError(f"unknown builtin scene {name!r}; choose one of {', '.join(sorted(BUILTIN_SCENES))}")
    spec = BUILTIN_SCENES[name]
    objects = [SceneObject(n, m, a) for n, m, a in spec.objects()]
    return _resized(Scene(objects, Camera.from_dict(spec.camera, f"builtin {name}"), name), width, height)


def _transform(mesh, entry):
    """The mesh scaled, rotated (x, y, z about the world axes) and translated as a validated entry says."""
    mesh = mesh.copy()
    if entry.scale is not None:
        s = np.asarray(entry.scale, dtype=np.float64)
        mesh.apply_transform(np.diag(np.append(np.broadcast_to(s, (3,)), 1.0)))
    if entry.rotate_deg is not None:
        for axis, angle in zip(np.eye(3), np.radians(np.asarray(entry.rotate_deg, dtype=np.float64))):
            mesh.apply_transform(trimesh.transformations.rotation_matrix(angle, axis))
    if entry.translate is not None:
        mesh.apply_translation(np.asarray(entry.translate, dtype=np.float64))
    return mesh


def _load_mesh(path, where):
    if not path.is_file():
        raise InputError(f"{where}: mesh file {path} not found")
    try:
        loaded = trimesh.load(path, force="mesh", process=True)
    except Exception as exc:  # trimesh raises many types on broken files
        raise InputError(f"{where}: cannot read mesh {path}: {exc}") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise InputError(f"{where}: {path} holds no triangle mesh")
    _check_mesh(loaded, f"{where} ({path.name})")
    return loaded


def _depth_object(entry, where, base):
    """The SceneObject and camera of one validated `schema.DepthObjectEntry` (`sparselight.depth`)."""
    from .depth import depth_mesh

    path = base / entry.depth
    try:
        values = read_depth(path)
    except InputError as exc:
        raise InputError(f"{where}.depth: {exc}") from None
    mesh, camera = depth_mesh(
        values,
        entry.K,
        scale=entry.scale,
        up=entry.up,
        max_depth_jump=entry.max_depth_jump,
        camera_height=entry.camera_height,
        where=f"{where}.depth: {path}",
    )
    albedo = _albedo(_DEFAULT_ALBEDO if entry.albedo is None else entry.albedo, where)
    return SceneObject(Path(entry.depth).stem if entry.name is None else entry.name, mesh, albedo), camera


def _entry_objects(entry, index, base, source):
    """(SceneObjects, camera or None) of one validated entry: the camera of a depth map, None otherwise."""
    if isinstance(entry, DepthObjectEntry):
        obj, camera = _depth_object(entry, f"{source}: objects[{index}]", base)
        return [obj], camera
    return _objects_from_entry(entry, index, base, source), None


def _objects_from_entry(entry, index, base, source):
    """SceneObjects of one validated `schema.SceneObjectEntry` (a builtin scene gives several)."""
    where = f"{source}: objects[{index}]"
    albedo = _albedo(_DEFAULT_ALBEDO if entry.albedo is None else entry.albedo, where)
    if entry.mesh is not None:
        mesh = _load_mesh(base / entry.mesh, f"{where}.mesh")
        name = Path(entry.mesh).stem if entry.name is None else entry.name
        return [SceneObject(name, _transform(mesh, entry), albedo)]
    from .scenes import BUILTIN_OBJECTS, BUILTIN_SCENES

    kind = entry.builtin
    if kind in BUILTIN_OBJECTS:
        mesh = BUILTIN_OBJECTS[kind](**({} if entry.size is None else {"size": entry.size}))
        return [SceneObject(kind if entry.name is None else entry.name, _transform(mesh, entry), albedo)]
    return [
        SceneObject(n, _transform(m, entry), _albedo(a, where) if entry.albedo is None else albedo)
        for n, m, a in BUILTIN_SCENES[kind].objects()
    ]


def scene_from_dict(doc, base=Path("."), source="scene"):
    """A Scene from a parsed scene file (`sparselight.schema.SceneFile`).

    ``base`` resolves relative mesh and depth-map paths, ``source`` names the file in errors. Without
    ``camera`` the camera is that of the first depth object (`sparselight.depth.depth_mesh`).
    """
    spec = validate("scene", doc, source)
    objects, cameras = [], []
    for i, entry in enumerate(spec.objects):
        entry_objects, camera = _entry_objects(entry, i, base, source)
        objects.extend(entry_objects)
        cameras.append(camera)
    camera = Camera.from_spec(spec.camera) if spec.camera is not None else next(c for c in cameras if c is not None)
    return Scene(objects, camera, Path(source).stem if spec.name is None else spec.name)


def load_objects(path):
    """Objects from a JSON file ``{"objects": [...]}`` whose entries are a scene file's (README).

    Relative mesh paths are resolved from the file's folder. Returns a list of SceneObject, e.g.
    the virtual objects of `sparselight.insertion.insert_objects`.
    """
    path = Path(path)
    spec = load("objects", path)
    objects = []
    for i, entry in enumerate(spec.objects):
        objects.extend(_entry_objects(entry, i, path.parent, str(path))[0])
    return objects


def _resized(scene, width, height):
    """The scene at width × height pixels (None keeps the camera's), or an InputError naming the size."""
    if width is None and height is None:
        return scene
    width = scene.camera.width if width is None else width
    height = scene.camera.height if height is None else height
    for v in (width, height):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or not 1 <= v <= MAX_IMAGE_SIDE:
            raise InputError(f"image size {width}x{height}: width and height must be integers in [1, {MAX_IMAGE_SIDE}]")
    return scene.resized(int(width), int(height))


def load_scene(spec, width=None, height=None):
    """Load a scene from a scene-file path or a builtin scene name.

    Parameters
    ----------
    spec : str or Path
        A path to a JSON scene file, or a builtin scene name (see `builtin_scene_names`).
    width, height : int, optional
        Override the camera's image size (the view is kept).
    """
    from .scenes import BUILTIN_SCENES

    if isinstance(spec, str) and spec in BUILTIN_SCENES:
        return builtin_scene(spec, width, height)
    path = Path(spec)
    if not path.is_file() and path.suffix.lower() != ".json":
        raise InputError(f"{spec}: neither a scene file nor a builtin scene ({', '.join(sorted(BUILTIN_SCENES))})")
    return _resized(scene_from_dict(read_json(path, "scene file"), path.parent, str(path)), width, height)
