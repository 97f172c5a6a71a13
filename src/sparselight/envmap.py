"""Environment maps: read probes, rotate about z, resample, integrate into directional-source weights.

An environment map is an equirectangular (H, W, C) float32 array of radiance with W = 2H, row 0 at
the zenith (conventions in `sparselight.sphere`). Only the upper hemisphere lights a scene.
"""

from pathlib import Path

import numpy as np

from .errors import InputError
from .io import read_image
from .sphere import equirect_directions, equirect_solid_angle, nearest_direction

__all__ = [
    "read_envmap",
    "rotate_envmap",
    "downsample_envmap",
    "envmap_to_weights",
    "bundled_probe",
    "bundled_probe_names",
]

_DATA = Path(__file__).parent / "data"


def read_envmap(path, *, rotate_deg=0.0):
    """Read an equirectangular probe (EXR or .hdr) as (H, W, 3) float32 radiance, optionally rotated about z.

    Raises `InputError` naming the file when it is unreadable, not 2:1, or holds NaN, infinite or
    negative radiance.
    """
    env = read_image(path)
    if env.ndim == 2:
        env = np.repeat(env[..., None], 3, axis=2)
    h, w = env.shape[:2]
    if w != 2 * h:
        raise InputError(f"{path}: an equirectangular environment map must be twice as wide as high; got {w}x{h}")
    return rotate_envmap(env, rotate_deg) if rotate_deg else env


def bundled_probe_names():
    """Names of the small CC0 probes shipped with the package."""
    return sorted(p.stem for p in _DATA.glob("*.exr"))


def bundled_probe(name):
    """A probe shipped with the package (downsampled CC0 Poly Haven HDRIs; see data/README.md)."""
    path = _DATA / f"{name}.exr"
    if not path.is_file():
        raise InputError(f"unknown bundled probe {name!r}; choose one of {', '.join(bundled_probe_names())}")
    return read_envmap(path)


def rotate_envmap(env, azimuth_deg):
    """Rotate a map about +z by ``azimuth_deg``: light that came from azimuth φ comes from φ + azimuth.

    A whole-texel rotation is an exact cyclic shift; a fractional one interpolates linearly
    between neighbouring columns (which conserves the total power).
    """
    env = np.asarray(env)
    w = env.shape[1]
    shift = (float(azimuth_deg) / 360.0 * w) % w
    k, frac = int(np.floor(shift)), shift - np.floor(shift)
    out = np.roll(env, k, axis=1)
    if frac > 1e-9:
        out = (1.0 - frac) * out + frac * np.roll(out, 1, axis=1)
    return out.astype(env.dtype, copy=False)


def downsample_envmap(env, factor):
    """Box-downsample by an integer ``factor``, weighting texels by solid angle (power-preserving)."""
    env = np.asarray(env, dtype=np.float64)
    h, w = env.shape[:2]
    if h % factor or w % factor:
        raise ValueError(f"map size {w}x{h} is not divisible by {factor}")
    sa = equirect_solid_angle(w, h)[:, None, None]
    power = (env * sa).reshape(h // factor, factor, w // factor, factor, -1).sum(axis=(1, 3))
    sa_small = equirect_solid_angle(w // factor, h // factor)[:, None, None]
    return (power / sa_small).astype(np.float32)


def envmap_to_weights(env, omega):
    """Integrate a map into the cells of a direction set (DESIGN.md §2 step 3).

    x_k = Σ_texels L(texel) Ω(texel) over the upper-hemisphere texels whose centre is nearest to
    ω_k — the irradiance (W m⁻² per unit radiance scale) that directional source k stands for.

    Parameters
    ----------
    env : (H, W, C) or (H, W) array_like
        Radiance.
    omega : (N, 3) array_like
        Unit directions of the transport (upper hemisphere).

    Returns
    -------
    weights : (N, C) float64
        Their sum equals the upper hemisphere's Σ L Ω exactly (energy is conserved).
    """
    env = np.asarray(env, dtype=np.float64)
    if env.ndim == 2:
        env = env[..., None]
    h, w, c = env.shape
    dirs = equirect_directions(w, h)
    sa = np.broadcast_to(equirect_solid_angle(w, h)[:, None], (h, w))
    upper = dirs[..., 2] > 0
    cell = nearest_direction(dirs[upper], omega)
    power = env[upper] * sa[upper][:, None]
    weights = np.zeros((len(omega), c))
    for ch in range(c):
        weights[:, ch] = np.bincount(cell, weights=power[:, ch], minlength=len(omega))
    return weights
