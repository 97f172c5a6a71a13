"""Lighting in physical terms: SH radiance plus directional sources; render, envmap, JSON (DESIGN.md §4–5, §9).

A `Lighting` is what every method recovers, and what makes illumination transfer possible: it
does not refer to the scene it came from. Radiance on the upper hemisphere is

    L(ω) = Σ_j sh[c, j] Y_j(ω) + Σ_k E_k[c] δ(ω − ω_k)

with real orthonormal SH Y_j (`sparselight.sphere`) in radiance units and sources of irradiance E_k
(radiance × sr) at unit directions ω_k. Light below the horizon is ignored.
"""

import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from .errors import InputError
from .io import atomic_write
from .schema import LIGHTING_FORMAT, load, validate
from .sphere import direction_to_equirect, equirect_directions, equirect_solid_angle, real_sh, sh_count

__all__ = ["Lighting", "FORMAT"]

FORMAT = LIGHTING_FORMAT
_SAME_DIRECTION = 1e-9  # 1 − cos of the angle under which a source counts as sitting on a grid direction
# The dense hemisphere on which the SH part is integrated and checked (DESIGN.md §9): the upper half
# of a 512 × 256 equirectangular map, texels of 0.7°, far finer than order-2 (or order-10) detail.
_DENSE_WIDTH = 512
# Sources within this angle of the dominant direction count as the light it points at (DESIGN.md §9).
_DOMINANT_CONE_DEG = 5.0


@lru_cache(maxsize=4)
def _dense_hemisphere(order):
    """Texel centres (M, 3), solid angles (M,) and SH values (M, (order+1)²) of the upper half of the dense map."""
    height = _DENSE_WIDTH // 2
    dirs = equirect_directions(_DENSE_WIDTH, height).reshape(-1, 3)
    solid_angle = np.repeat(equirect_solid_angle(_DENSE_WIDTH, height), _DENSE_WIDTH)
    upper = dirs[:, 2] > 0
    dirs, solid_angle = dirs[upper], solid_angle[upper]
    Y = real_sh(order, dirs)
    for a in (dirs, solid_angle, Y):
        a.setflags(write=False)
    return dirs, solid_angle, Y


@dataclass(frozen=True, eq=False)
class Lighting:
    """Recovered or given lighting.

    Attributes
    ----------
    sh : (C, J) float64
        SH radiance coefficients per channel, J = (L+1)² (J = 0: no SH part).
    directions : (K, 3) float64
        Unit directions of the directional sources (toward the light).
    irradiance : (K, C) float64
        Irradiance of each source per channel (≥ 0 for physical sources).
    method : str
    params : dict
        The method's hyper-parameters and choices (JSON-serialisable).
    timings : dict
        Seconds: ``basis_s`` (projections/factorisations) and ``solve_s`` (the optimisation).
    """

    sh: np.ndarray
    directions: np.ndarray
    irradiance: np.ndarray
    method: str = "given"
    params: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)

    def __post_init__(self):
        # Own copies: the arrays are frozen below, and the caller's must stay writable.
        sh = np.atleast_2d(np.array(self.sh, dtype=np.float64))
        d = np.array(self.directions, dtype=np.float64).reshape(-1, 3)
        e = np.array(self.irradiance, dtype=np.float64)
        e = e.reshape(len(d), -1) if e.size or len(d) else np.zeros((0, sh.shape[0]))
        if sh.size == 0:
            sh = np.zeros((e.shape[1], 0))
        channels = sh.shape[0]
        if channels not in (1, 3) or e.shape[1] != channels:
            raise ValueError(f"sh has {channels} channels and irradiance {e.shape[1]}; both must be 1 or 3 and agree")
        order = int(round(np.sqrt(sh.shape[1]))) - 1
        if sh.shape[1] and sh_count(order) != sh.shape[1]:
            raise ValueError(f"sh must have (L+1)² coefficients per channel; got {sh.shape[1]}")
        for name, a in (("sh", sh), ("directions", d), ("irradiance", e)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"lighting {name} has NaN or infinite values")
        norm = np.linalg.norm(d, axis=1)
        if np.any(np.abs(norm - 1) > 1e-6):
            raise ValueError("source directions must be unit vectors")
        for name, a in (("sh", sh), ("directions", d), ("irradiance", e)):
            a.setflags(write=False)
            object.__setattr__(self, name, a)

    @property
    def channels(self):
        return self.sh.shape[0]

    @property
    def sh_order(self):
        """Largest SH degree L, or −1 without an SH part."""
        return int(round(np.sqrt(self.sh.shape[1]))) - 1

    @property
    def n_sources(self):
        return len(self.directions)

    @classmethod
    def from_weights(cls, transport, weights, **kwargs):
        """Directional sources of irradiance ``weights`` (N,) or (N, C) on the transport's grid (zeros dropped)."""
        w = np.asarray(weights, dtype=np.float64)
        w = w[:, None] if w.ndim == 1 else w
        keep = np.any(w != 0, axis=1)
        return cls(np.zeros((w.shape[1], 0)), transport.omega[keep], w[keep], **kwargs)

    # -- rendering ----------------------------------------------------------------------------------
    def grid_weights(self, transport):
        """Split the sources into irradiance on the transport's own directions and the rest.

        Returns
        -------
        weights : (N, C) float64
            Irradiance of the sources that sit on grid direction k (within 1e-9 of 1 − cos).
        off_grid : (K_off,) int
            Indices of the sources that sit on no grid direction.
        """
        weights = np.zeros((transport.n_directions, self.channels))
        if self.n_sources == 0:
            return weights, np.zeros(0, dtype=int)
        cos = self.directions @ transport.omega.T
        nearest = np.argmax(cos, axis=1)
        on_grid = 1.0 - cos[np.arange(self.n_sources), nearest] < _SAME_DIRECTION
        np.add.at(weights, nearest[on_grid], self.irradiance[on_grid])
        return weights, np.flatnonzero(~on_grid)

    def render(self, scene, *, quality="default", seed=0, bounces=1, progress=False):
        """The image of ``scene`` under this lighting (DESIGN.md §9): what every command writes.

        Sources are traced at their own directions and the SH part integrated over the upper
        hemisphere with visibility at each shading point (`sparselight.render.render_lighting`),
        independently of any fitting grid.

        Parameters
        ----------
        scene : Scene or Transport
            A transport stands for its scene (neither its grid nor its ``bounces`` is used).
        quality : {'draft', 'default', 'final'}, default='default'
            `sparselight.render.QUALITY`.
        seed : int, default=0
            Seed of the sky rays and the interreflections' rays (independent noise per seed).
        bounces : int, default=1
            K, surface interactions per light path (DESIGN.md §9): 1 is direct light only, K > 1
            adds up to K − 1 diffuse interreflections.
        progress : bool, default=False

        Returns
        -------
        image : (H, W) for one channel, (H, W, 3) for RGB, float32
            Background 0. ``transport.from_image`` gives its geometry pixels.
        """
        from .render import render_lighting

        return render_lighting(
            getattr(scene, "scene", scene), self, quality=quality, seed=seed, bounces=bounces, progress=progress
        )

    def render_on_grid(self, transport):
        """The transport's own model of this lighting on its geometry pixels: what the methods fit.

        The SH part is seen through the transport's N cells (its harmonic images), sources on its
        grid reuse its columns and the others are traced at the transport's samples. In-model by
        definition: use it for fitting and for scores against in-model images, and `render` for
        an image of the lighting.

        Returns
        -------
        values : (d,) for one channel, (d, 3) for RGB, float64
            Use ``transport.to_image`` for the (H, W[, 3]) image.
        """
        d = transport.n_pixels
        img = np.zeros((d, self.channels))
        if self.sh.shape[1]:
            img += transport.harmonic_images(self.sh_order) @ self.sh.T
        weights, off = self.grid_weights(transport)
        if np.any(weights):
            img += (transport.T @ weights.astype(np.float32)).astype(np.float64)
        if len(off):
            img += transport.source_images(self.directions[off]).astype(np.float64) @ self.irradiance[off]
        if self.channels == 3:
            img *= transport.chroma
        return img[:, 0] if self.channels == 1 else img

    # -- environment map -------------------------------------------------------------------------------
    def strongest_source(self):
        """The source of largest mean irradiance, as a dict (None without sources).

        Keys: ``direction`` (3,), ``elevation_deg`` and ``azimuth_deg`` (from +x toward +y,
        DESIGN.md §1), ``irradiance`` (per channel, in the image's radiance units times sr) and ``share``, its
        part of the summed mean irradiance of all sources.
        """
        if not self.n_sources:
            return None
        power = self.irradiance.mean(axis=1)
        k = int(np.argmax(power))
        x, y, z = (float(v) for v in self.directions[k])
        return {
            "direction": [x, y, z],
            "elevation_deg": float(np.degrees(np.arcsin(np.clip(z, -1.0, 1.0)))),
            "azimuth_deg": float(np.degrees(np.arctan2(y, x)) % 360.0),
            "irradiance": [float(v) for v in self.irradiance[k]],
            "share": float(power[k] / power.sum()),
        }

    def min_radiance(self):
        """The least radiance (C,) of the SH part on the upper hemisphere (dense map, DESIGN.md §9).

        Sources are deltas of irradiance ≥ 0 and cannot lower it; a negative value means the
        lighting is not physical there (an SH fit that rings below zero). 0 without an SH part.
        """
        if not self.sh.shape[1]:
            return np.zeros(self.channels)
        _, _, Y = _dense_hemisphere(self.sh_order)
        return (Y @ self.sh.T).min(axis=0)

    def dominant_direction(self):
        """Where the light comes from: the irradiance-weighted mean direction of the whole lighting.

        d = ∫_{H⁺} L(ω) ω dω / ‖·‖ over the total gray radiance L (mean of the channels): the SH part
        integrated on the dense hemisphere, each source adding E_k ω_k (DESIGN.md §9). For a single
        directional light it is that light's direction, whatever the geometry it was recovered on.

        Returns
        -------
        dict or None
            ``direction`` (3,), ``elevation_deg``, ``azimuth_deg`` (from +x toward +y), ``share``:
            the fraction of the horizontal irradiance ∫ L(ω) cos θ dω (θ from the zenith) carried
            by the sources within 5° of d, and ``source``: the strongest of those sources
            (direction, irradiance), or None when no source lies that close; ``irradiance``: that
            horizontal irradiance ∫ L(ω) cos θ dω itself (gray, sources included). None when the
            lighting's mean direction vanishes (no light, or light symmetric about the horizon).
        """
        moment = np.zeros(3)
        flux = 0.0
        if self.sh.shape[1]:
            dirs, solid_angle, Y = _dense_hemisphere(self.sh_order)
            L = (Y @ self.sh.T).mean(axis=1) * solid_angle  # gray radiance × dω per texel
            moment += L @ dirs
            flux += float(L @ dirs[:, 2])
        up = self.directions[:, 2] > 0
        E = self.irradiance.mean(axis=1) * up
        moment += E @ self.directions
        flux += float(E @ np.where(up, self.directions[:, 2], 0.0))
        norm = float(np.linalg.norm(moment))
        if not norm > 0:
            return None
        d = moment / norm
        near = up & (self.directions @ d >= np.cos(np.radians(_DOMINANT_CONE_DEG)))
        share = float(E[near] @ self.directions[near, 2]) / flux if flux > 0 else 0.0
        source = None
        if np.any(near):
            k = int(np.flatnonzero(near)[np.argmax(E[near])])
            source = {
                "direction": [float(v) for v in self.directions[k]],
                "irradiance": [float(v) for v in self.irradiance[k]],
            }
        return {
            "direction": [float(v) for v in d],
            "elevation_deg": float(np.degrees(np.arcsin(np.clip(d[2], -1.0, 1.0)))),
            "azimuth_deg": float(np.degrees(np.arctan2(d[1], d[0])) % 360.0),
            "share": share,
            "source": source,
            "irradiance": flux,
        }

    def to_envmap(self, width=256):
        """The lighting as an equirectangular map (W × W/2, row 0 at the zenith; DESIGN.md §1).

        The SH part is evaluated at texel centres of the upper hemisphere; each source deposits
        its irradiance into the texel that contains its direction, as radiance E / Ω_texel.

        Returns
        -------
        env : (W/2, W, C) float32
        """
        width = int(width)
        if width < 2 or width % 2:
            raise InputError(f"envmap width must be an even integer >= 2; got {width}")
        height = width // 2
        dirs = equirect_directions(width, height).reshape(-1, 3)
        env = np.zeros((height * width, self.channels))
        upper = dirs[:, 2] > 0
        if self.sh.shape[1]:
            env[upper] = real_sh(self.sh_order, dirs[upper]) @ self.sh.T
        if self.n_sources:
            col, row = direction_to_equirect(self.directions, width, height)
            r = np.clip(np.floor(row + 0.5).astype(int), 0, height - 1)
            c = np.mod(np.floor(col + 0.5).astype(int), width)
            sa = equirect_solid_angle(width, height)[r]
            np.add.at(env, r * width + c, self.irradiance / sa[:, None])
        return env.reshape(height, width, self.channels).astype(np.float32)

    # -- JSON --------------------------------------------------------------------------------------
    def to_dict(self):
        return {
            "format": FORMAT,
            "method": self.method,
            "channels": self.channels,
            "sh": {"order": self.sh_order, "coefficients": self.sh.tolist()},
            "sources": [
                {"direction": d.tolist(), "irradiance": e.tolist()} for d, e in zip(self.directions, self.irradiance)
            ],
            "params": self.params,
            "timings": self.timings,
        }

    @classmethod
    def from_dict(cls, doc, source="lighting"):
        """Parse the lighting-file format (DESIGN.md §5, `sparselight.schema.LightingFile`); errors name ``source``."""
        return cls._from_spec(validate("lighting", doc, source))

    @classmethod
    def _from_spec(cls, spec):
        channels = spec.channels
        coeffs = np.asarray(spec.sh.coefficients, dtype=np.float64).reshape(channels, -1)
        dirs = np.asarray([s.direction for s in spec.sources], dtype=np.float64).reshape(-1, 3)
        irr = np.asarray([s.irradiance for s in spec.sources], dtype=np.float64).reshape(len(spec.sources), channels)
        return cls(coeffs, dirs, irr, spec.method, dict(spec.params), dict(spec.timings))

    def save(self, path):
        """Write the lighting file atomically."""
        text = json.dumps(self.to_dict(), indent=1)
        atomic_write(Path(path), lambda tmp: tmp.write_text(text))

    @classmethod
    def load(cls, path):
        """Read and validate a lighting file; errors name the file and the key."""
        return cls._from_spec(load("lighting", path))
