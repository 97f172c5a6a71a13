"""Builtin procedural scenes of Mei, Ling & Jacobs (TIP 2011) and the registry scene.py reads."""

from __future__ import annotations

import copy
import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from . import chair, couch, flagpole, primitives, table_chairs, teacup

__all__ = ["SceneSpec", "BUILTIN_SCENES", "BUILTIN_OBJECTS", "primitives"]

#: What ``SceneSpec.objects()`` returns: (object name, mesh in world coordinates, gray albedo).
ObjectList = list[tuple[str, trimesh.Trimesh, float]]


@dataclass(frozen=True, eq=False)
class SceneSpec:
    """A builtin scene: plain data plus a function that builds its meshes.

    Attributes
    ----------
    name : str
        Registry key, e.g. ``"teacup"``.
    description : str
        One line.
    camera : dict
        Look-at camera: ``eye`` (3,), ``target`` (3,), ``up`` (3,) = [0, 0, 1] (world units),
        ``fov_y`` (vertical field of view, degrees), ``width``, ``height`` (pixels).
        Every camera ray hits geometry. A fresh copy per ``SceneSpec``; treat it as read-only.
    objects : callable () -> list of (str, trimesh.Trimesh, float)
        Builds (name, mesh, albedo) for every object, the ground included (named ``"ground"``).
        Meshes are new on every call (the caller may move them) and identical across calls.
    markers : (k, 3) float ndarray or None
        Read-only world points for photo registration (paper Sec. 6.3.2), or None.
    """

    name: str
    description: str
    camera: dict
    objects: Callable[[], ObjectList]
    markers: np.ndarray | None = None


def _spec(
    name: str, module, objects: Callable[[], ObjectList] | None = None, description: str | None = None
) -> SceneSpec:
    """SceneSpec from a scene module's DESCRIPTION, CAMERA, objects and (optional) MARKERS."""
    markers = getattr(module, "MARKERS", None)
    if markers is not None:
        markers = np.array(markers, dtype=np.float64)
        markers.flags.writeable = False
    return SceneSpec(
        name=name,
        description=description or module.DESCRIPTION,
        camera=copy.deepcopy(module.CAMERA),
        objects=objects or module.objects,
        markers=markers,
    )


#: Builtin scenes by name (the names a scene file's ``builtin`` or the CLI accept).
BUILTIN_SCENES: dict[str, SceneSpec] = {
    "flagpole": _spec("flagpole", flagpole),
    "teacup": _spec("teacup", teacup),
    "table-chairs": _spec("table-chairs", table_chairs),
    "chair1": _spec(
        "chair1",
        chair,
        functools.partial(chair.objects, chair.N_BARS_CHAIR1),
        f"chair1: a chair whose backrest has {chair.N_BARS_CHAIR1} vertical bars (paper Sec. 6.3.1, Fig. 8).",
    ),
    "chair2": _spec(
        "chair2",
        chair,
        functools.partial(chair.objects, chair.N_BARS_CHAIR2),
        f"chair2: chair1 with {chair.N_BARS_CHAIR2} backrest bars instead of "
        f"{chair.N_BARS_CHAIR1} (paper Sec. 6.3.1, Fig. 8).",
    ),
    "couch": _spec("couch", couch),
}

#: Procedural single objects by name: a scene file's ``{"builtin": NAME, **kwargs}`` calls
#: ``BUILTIN_OBJECTS[NAME](**kwargs)`` (albedo and placement keys removed first) and gets one
#: mesh in world units. Every keyword has a default.
BUILTIN_OBJECTS: dict[str, Callable[..., trimesh.Trimesh]] = {
    "ground": primitives.ground,
    "box": primitives.box,
    "rounded_box": primitives.rounded_box,
    "rod": primitives.rod,
    "sphere": primitives.sphere,
    "chair": chair.chair_mesh,
    "table": table_chairs.table,
    "couch": couch.couch,
}
