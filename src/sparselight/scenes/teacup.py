"""Teacup: a cup with a handle and a spoon on a plate (Mei et al. 2011, Sec. 6.2.1, Figs. 4-5)."""

from __future__ import annotations

import numpy as np
import trimesh

from . import primitives

DESCRIPTION = (
    "A coffee cup with a handle and a teaspoon on a plate on a ground plane, "
    "seen obliquely from above (paper Sec. 6.2.1, Figs. 4-5)."
)

#: Height of the plate's flat well, where cup and spoon rest (m).
PLATE_TOP = 0.008
#: Ground side (m): the camera's rays meet z = 0 within ±0.32 m; this leaves margin.
GROUND_SIZE = 1.0

# Plate outline in the (r, z) half-plane (m): foot ring, underside, lip, raised rim, flat well.
_PLATE_PROFILE = [
    (0.0, 0.0025),
    (0.052, 0.0025),
    (0.055, 0.0),
    (0.062, 0.0),
    (0.065, 0.003),
    (0.095, 0.009),
    (0.112, 0.0135),
    (0.121, 0.0165),
    (0.124, 0.0185),
    (0.123, 0.0205),
    (0.118, 0.0200),
    (0.105, 0.0165),
    (0.088, 0.0110),
    (0.082, 0.0090),
    (0.078, PLATE_TOP),
    (0.0, PLATE_TOP),
]

# Cup outline (m), cup standing at z = 0: foot, outer wall flaring to the rim, rounded lip,
# inner wall 3 mm thick down to a bottom 6 mm thick.
_CUP_PROFILE = [
    (0.0, 0.0015),
    (0.020, 0.0015),
    (0.021, 0.0),
    (0.024, 0.0),
    (0.026, 0.002),
    (0.029, 0.007),
    (0.032, 0.014),
    (0.035, 0.024),
    (0.0375, 0.036),
    (0.0392, 0.048),
    (0.0403, 0.060),
    (0.0410, 0.070),
    (0.0408, 0.0722),
    (0.0395, 0.0730),
    (0.0382, 0.0720),
    (0.0378, 0.0700),
    (0.0372, 0.060),
    (0.0361, 0.048),
    (0.0344, 0.036),
    (0.0318, 0.024),
    (0.0285, 0.0155),
    (0.024, 0.0100),
    (0.016, 0.0070),
    (0.0, 0.0062),
]

#: Cup height above the plate well (m).
CUP_HEIGHT = 0.073


def _cup() -> trimesh.Trimesh:
    """Cup body, standing on the plate well, axis = z axis."""
    cup = primitives.lathe(_CUP_PROFILE, sections=64)
    cup.apply_translation([0.0, 0.0, PLATE_TOP])
    return cup


def _handle() -> trimesh.Trimesh:
    """A D-shaped loop handle on the +x side of the cup, its ends sunk into the wall."""
    # centre line in the xz plane: a half superellipse bulging to +x, ends run 4 mm into the wall
    s = np.linspace(-0.5 * np.pi, 0.5 * np.pi, 25)
    cx, cz, ax, az = 0.047, 0.040, 0.018, 0.021
    x = cx + ax * np.sign(np.cos(s)) * np.abs(np.cos(s)) ** 0.7
    z = cz + az * np.sin(s)
    loop = np.stack([x, np.zeros_like(x), z], axis=1)[::-1]  # top end first
    top_in = [[0.036, 0.0, cz + az]]
    bottom_in = [[0.031, 0.0, cz - az]]
    path = np.concatenate([top_in, loop, bottom_in])
    path[:, 2] += PLATE_TOP
    # cross-section: 4 mm across the loop plane's normal direction (y), 3.2 mm in the loop plane
    return primitives.tube(path, radius=(0.0032, 0.0045), sections=12, normal_hint=[1.0, 0.0, 0.0])


def _spoon() -> trimesh.Trimesh:
    """A teaspoon lying in the plate well in front of the cup (toward -y), bowl to the left."""
    # along the spoon's own axis u (bowl at u < 0), then placed and turned about z
    bowl_center_u, bowl_len, bowl_wid, bowl_thick = -0.040, 0.021, 0.0135, 0.0042
    bowl = primitives.ellipsoid(
        [bowl_center_u, 0.0, PLATE_TOP + bowl_thick], [bowl_len, bowl_wid, bowl_thick], subdivisions=3
    )
    u = np.linspace(bowl_center_u + 0.6 * bowl_len, 0.072, 24)
    t = (u - u[0]) / (u[-1] - u[0])
    # neck arches 3.5 mm up over the first 5/8 of the handle; the end rests near the plate
    arch = np.where(t < 0.625, np.sin(np.pi * 1.6 * np.minimum(t, 0.625)), 0.0)
    z = PLATE_TOP + 0.0016 + 0.0035 * arch + 0.0008 * t
    path = np.stack([u, np.zeros_like(u), z], axis=1)
    half_width = 0.0022 + 0.0030 * t**1.5  # neck 4.4 mm wide, end 10.4 mm
    half_thick = np.full_like(u, 0.0011)
    handle = primitives.tube(
        path, radius=np.stack([half_thick, half_width], axis=1), sections=12, normal_hint=[0.0, 0.0, 1.0]
    )
    spoon = primitives.merge([bowl, handle])
    angle = np.radians(12.0)
    spoon.apply_transform(trimesh.transformations.rotation_matrix(angle, [0, 0, 1]))
    spoon.apply_translation([0.010, -0.060, 0.0])
    return spoon


def _plate() -> trimesh.Trimesh:
    """Plate, 24.8 cm across, standing on the ground."""
    return primitives.lathe(_PLATE_PROFILE, sections=96)


CAMERA = primitives.look_at_camera(eye=[-0.14, -0.33, 0.40], target=[0.0, -0.022, 0.022], fov_y=31.0)


def objects() -> list[tuple[str, trimesh.Trimesh, float]]:
    """The scene's objects in world coordinates (metres), as `scenes.ObjectList`: ``plate``, ``cup``
    (body and handle, two closed shells), ``spoon`` (bowl and handle) and ``ground``; gray albedo
    0.8 each.
    """
    cup = primitives.merge([_cup(), _handle()])
    return [
        ("plate", _plate(), 0.8),
        ("cup", cup, 0.8),
        ("spoon", _spoon(), 0.8),
        ("ground", primitives.ground(GROUND_SIZE), 0.8),
    ]
