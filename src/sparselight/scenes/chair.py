"""Chair with a backrest of vertical bars: chair1 and chair2 (Mei et al. 2011, Sec. 6.3.1)."""

from __future__ import annotations

import numpy as np
import trimesh

from . import primitives

DESCRIPTION = (
    "A chair with a seat, four legs and a backrest of vertical bars on a ground plane "
    "(paper Sec. 6.3.1, Fig. 8); chair1 and chair2 differ only in the number of bars."
)

#: Backrest bars of the paper's two printed chairs (Fig. 8): chair1, chair2.
N_BARS_CHAIR1 = 3
N_BARS_CHAIR2 = 5

# Dimensions (m), chair standing at the origin, seat front toward -y, back toward +y.
SEAT_WIDTH = 0.44  # along x
SEAT_DEPTH = 0.42  # along y
SEAT_THICK = 0.03
SEAT_TOP = 0.45  # height of the seat's top face
LEG = 0.03  # square section of legs and back posts
LEG_INSET_X = 0.035  # from the seat's side edges to the legs' outer faces
LEG_INSET_Y = 0.012  # from the seat's front and back edges to the legs' outer faces
BACK_TOP = 0.90  # height of the backrest's top face
RAIL_HEIGHT = 0.07  # top rail of the backrest, along z
RAIL_DEPTH = 0.03  # along y
BAR_WIDTH = 0.022  # vertical bars, along x
BAR_DEPTH = 0.016  # along y
_OVERLAP = 0.002  # parts sink this far into each other: no cracks for rays

#: Ground side (m): the camera's rays meet z = 0 within ±5.1 m; this leaves margin.
GROUND_SIZE = 14.0


def _leg_xy() -> list[tuple[float, float]]:
    """Centres (x, y) of the four legs: front left, front right, back left, back right."""
    x = 0.5 * SEAT_WIDTH - LEG_INSET_X - 0.5 * LEG
    y = 0.5 * SEAT_DEPTH - LEG_INSET_Y - 0.5 * LEG
    return [(-x, -y), (x, -y), (-x, y), (x, y)]


def parts(n_bars: int = N_BARS_CHAIR1) -> dict[str, trimesh.Trimesh]:
    """The chair's parts at the origin (metres), each a union of closed boxes.

    Parameters
    ----------
    n_bars : int, default=3
        Number of vertical backrest bars between the seat and the top rail (>= 1).

    Returns
    -------
    dict of str -> trimesh.Trimesh
        ``seat`` (one box), ``legs`` (four legs, floor to seat), ``backrest`` (two back posts
        above the seat and the top rail), ``bars`` (``n_bars`` vertical bars). Only ``bars``
        depends on ``n_bars``.
    """
    n_bars = int(n_bars)
    if n_bars < 1:
        raise ValueError(f"n_bars must be >= 1; got {n_bars!r}")
    seat_bottom = SEAT_TOP - SEAT_THICK
    seat = primitives.box([SEAT_WIDTH, SEAT_DEPTH, SEAT_THICK], [0.0, 0.0, SEAT_TOP - 0.5 * SEAT_THICK])
    leg_h = seat_bottom + _OVERLAP
    legs = primitives.merge([primitives.box([LEG, LEG, leg_h], [x, y, 0.5 * leg_h]) for x, y in _leg_xy()])
    # back posts continue the back legs above the seat, up to the top rail
    rail_bottom = BACK_TOP - RAIL_HEIGHT
    post_lo, post_hi = SEAT_TOP - _OVERLAP, rail_bottom + _OVERLAP
    (xl, yb), (xr, _) = _leg_xy()[2], _leg_xy()[3]
    posts = [primitives.box([LEG, LEG, post_hi - post_lo], [x, yb, 0.5 * (post_lo + post_hi)]) for x in (xl, xr)]
    rail_x = xr - xl + LEG
    rail = primitives.box([rail_x, RAIL_DEPTH, RAIL_HEIGHT], [0.0, yb, BACK_TOP - 0.5 * RAIL_HEIGHT])
    backrest = primitives.merge(posts + [rail])
    # bars evenly spaced between the posts' inner faces
    inner = xr - 0.5 * LEG
    xs = np.linspace(-inner, inner, n_bars + 2)[1:-1]
    bar_lo, bar_hi = SEAT_TOP - _OVERLAP, rail_bottom + _OVERLAP
    bars = primitives.merge(
        [primitives.box([BAR_WIDTH, BAR_DEPTH, bar_hi - bar_lo], [x, yb, 0.5 * (bar_lo + bar_hi)]) for x in xs]
    )
    return {"seat": seat, "legs": legs, "backrest": backrest, "bars": bars}


def chair_mesh(n_bars: int = N_BARS_CHAIR1) -> trimesh.Trimesh:
    """The whole chair as one mesh (closed shells, not boolean-unioned) at the origin (metres).

    Parameters
    ----------
    n_bars : int, default=3
        Number of vertical backrest bars.

    Returns
    -------
    trimesh.Trimesh
    """
    return primitives.merge(list(parts(n_bars).values()))


def _markers() -> np.ndarray:
    """Eight registration corners (Sec. 6.3.2): four seat-top corners, four backrest-top corners."""
    sx, sy = 0.5 * SEAT_WIDTH, 0.5 * SEAT_DEPTH
    seat = [[-sx, -sy, SEAT_TOP], [sx, -sy, SEAT_TOP], [sx, sy, SEAT_TOP], [-sx, sy, SEAT_TOP]]
    yb, xr = _leg_xy()[2][1], _leg_xy()[3][0]
    rx, ry0, ry1 = xr + 0.5 * LEG, yb - 0.5 * RAIL_DEPTH, yb + 0.5 * RAIL_DEPTH
    top = [[-rx, ry0, BACK_TOP], [rx, ry0, BACK_TOP], [rx, ry1, BACK_TOP], [-rx, ry1, BACK_TOP]]
    return np.array(seat + top, dtype=np.float64)


#: (8, 3) registration points (m): seat-top corners front-left, front-right, back-right,
#: back-left, then the top face of the backrest's rail in the same order. Same for both chairs.
MARKERS = _markers()
MARKERS.flags.writeable = False

CAMERA = primitives.look_at_camera(eye=[-0.88, -1.82, 1.54], target=[0.0, 0.0, 0.43], fov_y=32.0)


def objects(n_bars: int = N_BARS_CHAIR1) -> list[tuple[str, trimesh.Trimesh, float]]:
    """Meshes of the chair scene in world coordinates (metres).

    Parameters
    ----------
    n_bars : int, default=3
        Number of backrest bars: 3 for chair1, 5 for chair2 (``N_BARS_CHAIR1``/``N_BARS_CHAIR2``).

    Returns
    -------
    list of (str, trimesh.Trimesh, float)
        ``seat``, ``legs``, ``backrest`` (posts and top rail), ``bars`` and ``ground``; gray
        albedo 0.8 each. All but ``bars`` are identical for every ``n_bars``.
    """
    p = parts(n_bars)
    return [(name, mesh, 0.8) for name, mesh in p.items()] + [("ground", primitives.ground(GROUND_SIZE), 0.8)]
