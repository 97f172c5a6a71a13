"""Couch with seven small marker balls on its surfaces (Mei et al. 2011, Sec. 6.3.1-2, Fig. 8)."""

from __future__ import annotations

import numpy as np
import trimesh

from . import primitives

DESCRIPTION = (
    "A rounded three-seat couch (seat cushions, back, arms, short feet) with seven "
    "small marker balls centred on its surfaces (paper Sec. 6.3.1-6.3.2, Fig. 8)."
)

# Dimensions (m); couch centred at the origin, seat front toward -y, back toward +y.
WIDTH = 1.80  # overall, along x (outer faces of the arms)
DEPTH = 0.85  # overall, along y
FOOT_HEIGHT = 0.06
SEAT_TOP = 0.44  # top of the seat cushions
ARM_WIDTH = 0.20
ARM_TOP = 0.62
BACK_DEPTH = 0.20
BACK_TOP = 0.84
#: Radius of the marker balls (m).
BALL_RADIUS = 0.03

#: Ground side (m): the camera's rays meet z = 0 within ±7.7 m; this leaves margin.
GROUND_SIZE = 20.0

_Y0, _Y1 = -0.5 * DEPTH, 0.5 * DEPTH
_XA = 0.5 * WIDTH - ARM_WIDTH  # inner face of the arms
_BACK_FRONT = _Y1 - BACK_DEPTH - 0.01  # front face of the back
_CUSHION_BOTTOM = 0.29


def couch() -> trimesh.Trimesh:
    """The couch body (metres): feet, base, two seat cushions, back, two arms (closed shells).

    Parts overlap a little instead of sharing faces, so no two visible faces are coplanar.
    """
    parts = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (0.5 * WIDTH - 0.08), sy * (0.5 * DEPTH - 0.08)
            parts.append(primitives.rod([x, y, 0.0], [x, y, FOOT_HEIGHT + 0.01], 0.025, sections=16))
    # base: between the arms, set back 1 cm from their fronts and backs
    base_lo, base_hi = FOOT_HEIGHT, 0.31
    parts.append(
        primitives.rounded_box(
            [2 * _XA + 0.06, DEPTH - 0.02, base_hi - base_lo], [0.0, 0.0, 0.5 * (base_lo + base_hi)], radius=0.03
        )
    )
    # two seat cushions, a 6 mm gap between them, sides sunk into the arms, backs into the back
    c_front, c_back = _Y0 - 0.005, _BACK_FRONT + 0.03
    c_w = _XA + 0.015 - 0.003
    for sx in (-1, 1):
        cx = sx * (0.003 + 0.5 * c_w)
        parts.append(
            primitives.rounded_box(
                [c_w, c_back - c_front, SEAT_TOP - _CUSHION_BOTTOM],
                [cx, 0.5 * (c_front + c_back), 0.5 * (_CUSHION_BOTTOM + SEAT_TOP)],
                radius=0.04,
            )
        )
    # back: 1 cm inside the arms' outer faces and the couch's rear
    parts.append(
        primitives.rounded_box(
            [WIDTH - 0.02, BACK_DEPTH, BACK_TOP - base_lo],
            [0.0, _Y1 - 0.01 - 0.5 * BACK_DEPTH, 0.5 * (base_lo + BACK_TOP)],
            radius=0.06,
        )
    )
    for sx in (-1, 1):
        parts.append(
            primitives.rounded_box(
                [ARM_WIDTH, DEPTH, ARM_TOP - FOOT_HEIGHT],
                [sx * (0.5 * WIDTH - 0.5 * ARM_WIDTH), 0.0, 0.5 * (FOOT_HEIGHT + ARM_TOP)],
                radius=0.06,
            )
        )
    return primitives.merge(parts)


def _marker_centres() -> np.ndarray:
    """Seven ball centres on flat parts of the couch's visible surfaces (m)."""
    xm = 0.5 * WIDTH - 0.5 * ARM_WIDTH
    back_y = _Y1 - 0.01 - 0.5 * BACK_DEPTH
    return np.array(
        [
            [-xm, -0.25, ARM_TOP],  # left arm, top
            [xm, -0.25, ARM_TOP],  # right arm, top
            [-0.55, back_y, BACK_TOP],  # back, top, left
            [0.55, back_y, BACK_TOP],  # back, top, right
            [-0.35, -0.22, SEAT_TOP],  # left cushion, top
            [0.35, -0.22, SEAT_TOP],  # right cushion, top
            [0.0, _BACK_FRONT, 0.64],  # back, front face, centre
        ],
        dtype=np.float64,
    )


#: (7, 3) centres of the seven marker balls (m), used for photo registration (Sec. 6.3.2).
MARKERS = _marker_centres()
MARKERS.flags.writeable = False


def balls() -> trimesh.Trimesh:
    """The seven marker balls (radius ``BALL_RADIUS``), centred on ``MARKERS``."""
    return primitives.merge([primitives.sphere(c, BALL_RADIUS, subdivisions=2) for c in MARKERS])


CAMERA = primitives.look_at_camera(eye=[-1.45, -3.35, 2.30], target=[0.0, 0.0, 0.36], fov_y=32.0)


def objects() -> list[tuple[str, trimesh.Trimesh, float]]:
    """The scene's objects in world coordinates (metres), as `scenes.ObjectList`: ``couch``,
    ``markers`` (the seven balls) and ``ground``; gray albedo 0.8 each.
    """
    return [("couch", couch(), 0.8), ("markers", balls(), 0.8), ("ground", primitives.ground(GROUND_SIZE), 0.8)]
