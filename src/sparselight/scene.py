"""Scenes: triangle meshes with Lambertian albedo and a camera; scene files and builtin scenes.

A scene file is JSON (DESIGN.md §5); mesh paths are relative to the file::

    {"camera": {"eye": [6, -6, 5], "target": [0, 0, 0.5], "up": [0, 0, 1],
                "fov_y": 40, "width": 128, "height": 128},
     "objects": [{"mesh": "bench.obj", "albedo": 0.8},
                 {"builtin": "ground", "size": 20.0, "albedo": 0.8}]}

Per object, optional ``translate`` (3,), ``rotate_deg`` (x, y, z, applied in that order about the
world axes, before the translation) and ``scale`` (a number or (3,)). ``builtin`` names a procedural
object (``ground``) or a whole builtin scene, whose objects are all added.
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
from .io import read_json

__all__ = ["SceneObject", "Scene", "load_scene", "load_objects", "builtin_scene", "builtin_scene_names"]

_OBJECT_KEYS = {"mesh", "builtin", "albedo", "translate", "rotate_deg", "scale", "size", "name"}
_SCENE_KEYS = {"camera", "objects", "name"}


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
        objects = tuple(SceneObject(o.name, o.mesh, _albedo(o.albedo, f"scene {name!r}, object {o.name!r}")) for o in objects)
        self.objects = objects
        self.camera = camera
        self.name = name

    def __repr__(self):
        return f"Scene({self.name!r}, {len(self.objects)} objects, {self.n_triangles} triangles, {self.camera.width}x{self.camera.height})"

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
    objects = [SceneObject(n, m, _albedo(a, f"builtin {name}")) for n, m, a in spec.objects()]
    scene = Scene(objects, Camera.from_dict(spec.camera), name)
    if width or height:
        scene = scene.resized(width or scene.camera.width, height or scene.camera.height)
    return scene


def _numbers(entry, key, shapes, where, what):
    """entry[key] as a finite float array of one of ``shapes``, else an InputError saying ``what``."""
    try:
        a = np.asarray(entry[key], dtype=np.float64)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape not in shapes or not np.all(np.isfinite(a)):
        raise InputError(f"{where}: {key!r} must be {what}; got {entry[key]!r}")
    return a


def _transform(mesh, entry, where):
    mesh = mesh.copy()
    if "scale" in entry:
        s = _numbers(entry, "scale", [(), (3,)], where, "a positive number or 3 positive numbers")
        if np.any(s <= 0):
            raise InputError(f"{where}: 'scale' must be a positive number or 3 positive numbers; got {entry['scale']!r}")
        mesh.apply_transform(np.diag(np.append(np.broadcast_to(s, (3,)), 1.0)))
    if "rotate_deg" in entry:
        r = _numbers(entry, "rotate_deg", [(3,)], where, "3 numbers (x, y, z)")
        for axis, angle in zip(np.eye(3), np.radians(r)):
            mesh.apply_transform(trimesh.transformations.rotation_matrix(angle, axis))
    if "translate" in entry:
        mesh.apply_translation(_numbers(entry, "translate", [(3,)], where, "3 numbers"))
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


def _objects_from_entry(entry, index, base, source):
    where = f"{source}: objects[{index}]"
    if not isinstance(entry, dict):
        raise InputError(f"{where} must be an object; got {type(entry).__name__}")
    unknown = set(entry) - _OBJECT_KEYS
    if unknown:
        raise InputError(f"{where}: unknown key {sorted(unknown)[0]!r} (allowed: {', '.join(sorted(_OBJECT_KEYS))})")
    if ("mesh" in entry) == ("builtin" in entry):
        raise InputError(f"{where}: give exactly one of 'mesh' or 'builtin'")
    albedo = _albedo(entry.get("albedo", 0.8), where)
    if "mesh" in entry:
        if not isinstance(entry["mesh"], str):
            raise InputError(f"{where}: 'mesh' must be a path string; got {entry['mesh']!r}")
        mesh = _load_mesh(base / entry["mesh"], where)
        name = entry.get("name", Path(entry["mesh"]).stem)
        return [SceneObject(str(name), _transform(mesh, entry, where), albedo)]
    from .scenes import BUILTIN_OBJECTS, BUILTIN_SCENES

    kind = entry["builtin"]
    if kind in BUILTIN_OBJECTS:
        kwargs = {}
        if "size" in entry:
            size = entry["size"]
            if not isinstance(size, (int, float)) or isinstance(size, bool) or not size > 0:
                raise InputError(f"{where}: 'size' must be a positive number; got {size!r}")
            kwargs["size"] = float(size)
        mesh = BUILTIN_OBJECTS[kind](**kwargs)
        return [SceneObject(str(entry.get("name", kind)), _transform(mesh, entry, where), albedo)]
    if kind in BUILTIN_SCENES:
        if "size" in entry:
            raise InputError(f"{where}: 'size' applies to builtin objects, not to the scene {kind!r}")
        given = "albedo" in entry
        return [
            SceneObject(n, _transform(m, entry, where), albedo if given else _albedo(a, where))
            for n, m, a in BUILTIN_SCENES[kind].objects()
        ]
    choices = ", ".join(sorted(BUILTIN_OBJECTS) + sorted(BUILTIN_SCENES))
    raise InputError(f"{where}: unknown builtin {kind!r}; choose one of {choices}")


def scene_from_dict(doc, base=Path("."), source="scene"):
    """A Scene from a parsed scene file; ``base`` resolves relative mesh paths, ``source`` names it in errors."""
    if not isinstance(doc, dict):
        raise InputError(f"{source}: a scene file must hold a JSON object")
    unknown = set(doc) - _SCENE_KEYS
    if unknown:
        raise InputError(f"{source}: unknown key {sorted(unknown)[0]!r} (allowed: {', '.join(sorted(_SCENE_KEYS))})")
    if "camera" not in doc or "objects" not in doc:
        raise InputError(f"{source}: a scene file needs 'camera' and 'objects'")
    if not isinstance(doc["objects"], list) or not doc["objects"]:
        raise InputError(f"{source}: 'objects' must be a non-empty list")
    try:
        camera = Camera.from_dict(doc["camera"])
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None
    objects = []
    for i, entry in enumerate(doc["objects"]):
        objects.extend(_objects_from_entry(entry, i, base, source))
    return Scene(objects, camera, str(doc.get("name", Path(source).stem)))


def load_objects(path):
    """Objects from a JSON file ``{"objects": [...]}`` whose entries are a scene file's (README).

    Relative mesh paths are resolved from the file's folder. Returns a list of SceneObject, e.g.
    the virtual objects of `sparselight.insertion.insert_objects`.
    """
    path = Path(path)
    doc = read_json(path, "objects file")
    if not isinstance(doc, dict) or set(doc) != {"objects"} or not isinstance(doc["objects"], list) or not doc["objects"]:
        raise InputError(f"{path}: an objects file must hold {{\"objects\": [...]}}, a non-empty list of scene-file objects")
    objects = []
    for i, entry in enumerate(doc["objects"]):
        objects.extend(_objects_from_entry(entry, i, path.parent, str(path)))
    return objects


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
    scene = scene_from_dict(read_json(path, "scene file"), path.parent, str(path))
    if width or height:
        scene = scene.resized(width or scene.camera.width, height or scene.camera.height)
    return scene
