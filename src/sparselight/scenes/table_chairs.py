"""Table and four chairs with thin legs, seen obliquely from above (Mei et al. 2011, Sec. 6.2.1)."""

from __future__ import annotations

import numpy as np
import trimesh

from . import chair, primitives

DESCRIPTION = (
    "A table and four chairs with thin legs on a ground plane, seen obliquely from "
    "above; the legs cast thin shadows (paper Sec. 6.2.1, Figs. 4, 6)."
)

# Table dimensions (m).
TABLE_LENGTH = 1.20  # along x
TABLE_WIDTH = 0.80  # along y
TABLE_TOP = 0.75  # height of the top face
TOP_THICK = 0.03
LEG_RADIUS = 0.02  # round legs, 4 cm thick
LEG_INSET = 0.07  # from the top's edges to the leg axes
APRON_HEIGHT = 0.07  # rails under the top joining the legs
APRON_THICK = 0.02
#: Chair backrest bars.
CHAIR_BARS = 3
#: Gap between the table's edge and the front edge of each chair's seat (m).
CHAIR_GAP = 0.06

#: Ground side (m): the camera's rays meet z = 0 within ±5.6 m; this leaves margin.
GROUND_SIZE = 16.0


def table() -> trimesh.Trimesh:
    """Table at the origin (metres): top, four round legs, apron rails (closed shells)."""
    top = primitives.box([TABLE_LENGTH, TABLE_WIDTH, TOP_THICK], [0.0, 0.0, TABLE_TOP - 0.5 * TOP_THICK])
    x = 0.5 * TABLE_LENGTH - LEG_INSET
    y = 0.5 * TABLE_WIDTH - LEG_INSET
    leg_top = TABLE_TOP - TOP_THICK + 0.002
    legs = [
        primitives.rod([sx * x, sy * y, 0.0], [sx * x, sy * y, leg_top], LEG_RADIUS, sections=16)
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    z = TABLE_TOP - TOP_THICK - 0.5 * APRON_HEIGHT + 0.001
    h = APRON_HEIGHT + 0.002
    # rails between the leg axes, their outer faces 15 mm inside the legs' outer sides
    ax = x - LEG_RADIUS + 0.5 * APRON_THICK + 0.005
    ay = y - LEG_RADIUS + 0.5 * APRON_THICK + 0.005
    aprons = [primitives.box([2 * x, APRON_THICK, h], [0.0, sy * ay, z]) for sy in (-1, 1)]
    aprons += [primitives.box([APRON_THICK, 2 * y, h], [sx * ax, 0.0, z]) for sx in (-1, 1)]
    return primitives.merge([top] + legs + aprons)


def _placed_chair(angle_deg: float, offset: tuple[float, float]) -> trimesh.Trimesh:
    """A chair (front toward -y at the origin) turned about z by ``angle_deg``, then moved."""
    mesh = chair.chair_mesh(CHAIR_BARS)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.radians(angle_deg), [0, 0, 1]))
    mesh.apply_translation([offset[0], offset[1], 0.0])
    return mesh


def chairs() -> list[tuple[str, trimesh.Trimesh]]:
    """The four chairs, one per side of the table, each facing it, pulled out by ``CHAIR_GAP``."""
    dy = 0.5 * TABLE_WIDTH + CHAIR_GAP + 0.5 * chair.SEAT_DEPTH
    dx = 0.5 * TABLE_LENGTH + CHAIR_GAP + 0.5 * chair.SEAT_DEPTH
    return [
        ("chair_south", _placed_chair(180.0, (0.0, -dy))),  # front (+y) faces the table
        ("chair_north", _placed_chair(0.0, (0.0, dy))),
        ("chair_west", _placed_chair(90.0, (-dx, 0.0))),
        ("chair_east", _placed_chair(-90.0, (dx, 0.0))),
    ]


CAMERA = primitives.look_at_camera(eye=[1.55, -2.75, 2.75], target=[0.08, 0.02, 0.30], fov_y=38.0)


def objects() -> list[tuple[str, trimesh.Trimesh, float]]:
    """The scene's objects in world coordinates (metres), as `scenes.ObjectList`: ``table``,
    ``chair_south``, ``chair_north``, ``chair_west``, ``chair_east`` and ``ground``; gray albedo 0.8
    each.
    """
    return (
        [("table", table(), 0.8)]
        + [(n, m, 0.8) for n, m in chairs()]
        + [("ground", primitives.ground(GROUND_SIZE), 0.8)]
    )
