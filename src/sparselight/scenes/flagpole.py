"""Flagpole: a thin pole on a plane seen from nearly straight above (Mei et al. 2011, Sec. 3)."""

from __future__ import annotations

import trimesh

from . import primitives

DESCRIPTION = "A thin 6 m pole on a ground plane, seen from almost straight above (paper Sec. 3, Fig. 1)."

#: Pole height (m). At light elevation 45° its shadow is this long.
POLE_HEIGHT = 6.0
#: Pole radius (m): its shadow is ~1.2 pixels wide at 128 × 128.
POLE_RADIUS = 0.08
#: Ground side (m): the camera's rays meet z = 0 within ±8.6 m; this leaves margin.
GROUND_SIZE = 24.0

# The view axis is tilted 0.9° off the vertical (look-at needs up = +z not parallel to it); the
# pole top then projects ~1 pixel from its foot, so the pole is a spot. The ground seen spans
# ±8.6 m around the pole, more than the 6 m shadow of the top at 45° elevation in any azimuth.
CAMERA = primitives.look_at_camera(eye=[0.0, -0.5, 32.0], target=[0.0, 0.0, 0.0], fov_y=30.0)


def objects() -> list[tuple[str, trimesh.Trimesh, float]]:
    """The scene's objects in world coordinates (metres), as `scenes.ObjectList`: ``("pole", ...)``
    a closed cylinder from z = 0 to ``POLE_HEIGHT``, and the ground; gray albedo 0.8 each.
    """
    pole = primitives.rod([0.0, 0.0, 0.0], [0.0, 0.0, POLE_HEIGHT], POLE_RADIUS, sections=24)
    return [("pole", pole, 0.8), ("ground", primitives.ground(GROUND_SIZE), 0.8)]
