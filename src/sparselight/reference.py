"""Mitsuba 3 as the independent reference renderer (optional extra: ``pip install sparselight[mitsuba]``).

Our transport (`sparselight.transport`) and Mitsuba share nothing but the scene's triangles, so a
Mitsuba render is the ground truth against which the transport, the methods and the experiments are
checked (DESIGN.md §6). This module translates our conventions (DESIGN.md §1) into Mitsuba's:

- **Geometry.** Each object becomes a triangle mesh with flat face normals (no vertex normals) and a
  ``twosided`` ``diffuse`` BSDF of the object's RGB albedo, as our transport shades with the
  geometric normal turned toward the camera.
- **Camera** (`mitsuba_sensor`). Mitsuba's camera space looks down +z with +y up and +x to the
  *left* (image columns grow toward −x, rows toward −y), OpenCV's looks down +z with +y down and +x
  right: the two differ by diag(−1, −1, 1). With square pixels (f_x = f_y) the camera is Mitsuba's
  own ``perspective`` sensor with ``to_world = [Rᵀ·diag(−1, −1, 1) | c]`` for our world-to-camera R
  and camera centre c, the vertical field of view from f_y (``fov_axis: 'y'``) and an off-centre
  principal point as ``principal_point_offset_x = −(c_x − W/2)/W``, ``principal_point_offset_y =
  −(c_y − H/2)/H``. Calibrated cameras have f_x ≠ f_y (by 0.3 % for f_x = 3772.08, f_y = 3759.01),
  which that sensor cannot represent: its pixels are square by construction and it refuses a scale
  in ``to_world`` ("Scale factors in the camera-to-world transformation are not allowed!", Mitsuba
  3.9). Such a camera is the Python sensor plugin ``sparselight_pinhole`` registered here, which
  traces the ray of film position (u, v) along Rᵀ·((u − c_x)/f_x, (v − c_y)/f_y, 1) from c — the
  inverse of K, as `Camera.rays`, written in Dr.Jit — with the same near/far clipping as
  ``perspective``. In the LLVM variants it is traced once per render into the kernel and costs
  nothing; in ``scalar_rgb`` it is called per sample from Python and is slow.
  Measured (``tests/test_reference.py``): Mitsuba's per-pixel mean hit position (256 random
  samples), projected with `Camera.project`, lands within 0.07 px of the pixel centre with either
  sensor, with and without an off-centre principal point and with f_x = 1.01 f_y or 1.2 f_y; a
  one-pixel error would show as 1 px.
- **Directional sources** (`mitsuba_direction`). Mitsuba's ``directional`` emitter takes the
  direction light *travels*, −ω, and an ``irradiance`` (power per unit area normal to the beam),
  the same quantity as our sources' irradiance.
- **Environment maps** (`envmap_to_mitsuba`). With ``to_world`` = `MITSUBA_ENVMAP_TO_WORLD`
  (90° about +x, so Mitsuba's pole +y becomes our +z), Mitsuba reads its bitmap as bilinearly
  interpolated *samples*: column c′ of a W′-wide bitmap sits at azimuth φ_m = 2π(c′ + ½)/W′ with
  world direction (sin θ sin φ_m, sin θ cos φ_m, cos θ), i.e. our φ = π/2 − φ_m, and row r′ of an
  H′-high bitmap sits at θ = π r′/(H′ − 1) (row 0 on the zenith, the last row on the nadir); our
  texels are constant over cells with centres at θ = π(r + ½)/H. A permutation of texels is
  therefore not enough; we resample (see `envmap_to_mitsuba`), preserving power exactly.

The Mitsuba variant is chosen once per process (`mitsuba_variant`): ``$SPARSELIGHT_MITSUBA_VARIANT``
if set, else ``llvm_ad_rgb`` (then ``llvm_rgb``) when a probe render in a subprocess succeeds —
an LLVM variant without a compatible libLLVM aborts the whole process instead of raising — else
``scalar_rgb``.
"""

import os
import subprocess
import sys
import warnings

import numpy as np
from scipy import sparse

from .errors import InputError
from .sphere import equirect_directions

__all__ = [
    "mitsuba_variant",
    "mitsuba_direction",
    "mitsuba_sensor",
    "PINHOLE_SENSOR",
    "envmap_to_mitsuba",
    "MITSUBA_ENVMAP_TO_WORLD",
    "mitsuba_scene_dict",
    "render_mitsuba",
    "render_mitsuba_lighting",
    "render_mitsuba_positions",
]

VARIANT_ENV = "SPARSELIGHT_MITSUBA_VARIANT"
_PREFERRED_VARIANTS = ("llvm_ad_rgb", "llvm_rgb")
_FALLBACK_VARIANT = "scalar_rgb"
_PROBE_TIMEOUT_S = 180

# Mitsuba's envmap frame has its pole on local +y; rotating 90° about +x takes local +y to world +z
# (local (x, y, z) ↦ world (x, −z, y)). Written out exactly rather than via rotate() (cos 90° ≠ 0 in float).
MITSUBA_ENVMAP_TO_WORLD = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)
# OpenCV camera axes (x right, y down, z forward) in Mitsuba's camera space (x left, y up, z forward).
_OPENCV_TO_MITSUBA_CAMERA = np.diag([-1.0, -1.0, 1.0])

# Relative |f_x − f_y| / f_y up to which Mitsuba's square-pixel ``perspective`` sensor is used: at
# 8192 px it moves the image's edge by 0.004 px.
_SQUARE_PIXEL_RTOL = 1e-6
#: Name of the Python sensor plugin for cameras with f_x ≠ f_y (registered per variant on first use).
PINHOLE_SENSOR = "sparselight_pinhole"
_registered_pinhole = set()  # variants in which PINHOLE_SENSOR is registered

# One llvm render call traces width·height·spp paths at once (wavefront); more than ~4 M samples
# per call costs GiBs of memory, so larger renders are split into passes that are averaged.
_MAX_SAMPLES_PER_PASS = 1 << 22

_variant = None  # the per-process decision of `mitsuba_variant`

_PROBE_SCRIPT = """
import mitsuba as mi
mi.set_variant({variant!r})
scene = mi.load_dict(mi.cornell_box())
image = mi.render(scene, spp=1)
import numpy as np
assert np.isfinite(np.asarray(image)).all()
print("sparselight-mitsuba-probe-ok")
"""


def _import_mitsuba():
    try:
        import mitsuba
    except ImportError as exc:
        raise ImportError(
            "sparselight.reference needs Mitsuba 3, an optional extra: pip install sparselight[mitsuba]"
        ) from exc
    return mitsuba


def _probe_variant(variant):
    """True when a tiny render in ``variant`` succeeds in a fresh subprocess (an abort there is harmless)."""
    try:
        result = subprocess.run(
            [sys.executable, "-c", _PROBE_SCRIPT.format(variant=variant)],
            capture_output=True,
            text=True,
            timeout=_PROBE_TIMEOUT_S,
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return result.returncode == 0 and "sparselight-mitsuba-probe-ok" in result.stdout


def _choose_variant(available, forced, probe):
    """The variant to use.

    ``forced`` if given (validated), else the first preferred one ``probe`` accepts, else scalar_rgb.
    """
    if forced:
        if forced not in available or not forced.endswith("_rgb"):
            rgb = ", ".join(sorted(v for v in available if v.endswith("_rgb")))
            raise InputError(
                f"${VARIANT_ENV}={forced!r} is not an RGB variant of this Mitsuba build; choose one of {rgb}"
            )
        return forced
    for variant in _PREFERRED_VARIANTS:
        if variant in available and probe(variant):
            return variant
    if _FALLBACK_VARIANT not in available:
        raise ImportError(
            f"this Mitsuba build has none of the variants {', '.join(_PREFERRED_VARIANTS + (_FALLBACK_VARIANT,))}"
        )
    warnings.warn(
        "Mitsuba's LLVM variants do not work here (missing or incompatible libLLVM); falling back to the much slower "
        "scalar_rgb",
        RuntimeWarning,
        stacklevel=3,
    )
    return _FALLBACK_VARIANT


def mitsuba_variant():
    """The Mitsuba variant this process renders with, chosen once and set; returns its name.

    ``$SPARSELIGHT_MITSUBA_VARIANT`` forces a variant (it must be an RGB variant that this Mitsuba
    build has; it is not probed). Otherwise ``llvm_ad_rgb``, then ``llvm_rgb``, is probed by a
    one-sample Cornell-box render in a subprocess — with a missing or incompatible libLLVM the LLVM
    back end aborts the process rather than raising — and ``scalar_rgb`` is the fallback (with a
    `RuntimeWarning`). The probe costs about a second, once per process.

    Raises
    ------
    ImportError
        When Mitsuba is not installed.
    InputError
        When the forced variant is unknown or not RGB.
    """
    global _variant
    mi = _import_mitsuba()
    if _variant is None:
        forced = os.environ.get(VARIANT_ENV, "").strip()
        _variant = _choose_variant(set(mi.variants()), forced, _probe_variant)
    if mi.variant() != _variant:
        mi.set_variant(_variant)
    return _variant


def _mi():
    """The mitsuba module with our variant set."""
    mitsuba_variant()
    import mitsuba

    return mitsuba


# -- conventions -----------------------------------------------------------------------------------


def mitsuba_direction(omega):
    """Mitsuba ``directional`` emitter direction for our light direction ω.

    Ours points from the scene *toward* the light (DESIGN.md §1); Mitsuba's is the direction the
    light travels, so it is −ω.

    Parameters
    ----------
    omega : (3,) or (n, 3) array_like
        Unit directions toward the light.

    Returns
    -------
    direction : same shape, float64
    """
    return -np.asarray(omega, dtype=np.float64)


def mitsuba_sensor(camera):
    """The Mitsuba sensor that reproduces our pinhole ``camera`` exactly (module docstring).

    Plain NumPy; `mitsuba_scene_dict` adds the clip planes, film and sampler.

    Parameters
    ----------
    camera : Camera

    Returns
    -------
    plugin : str
        ``'perspective'`` when f_x = f_y (relative difference ≤ 1e-6), else `PINHOLE_SENSOR`.
    to_world : (4, 4) float64
        Sensor-to-world matrix, a rotation and the camera centre: ``[Rᵀ·diag(−1, −1, 1) | c]`` for
        ``perspective`` (Mitsuba's camera axes), ``[Rᵀ | c]`` for `PINHOLE_SENSOR` (OpenCV's).
    params : dict of float
        ``perspective``: ``fov`` (degrees, vertical), ``fov_axis`` ('y'), ``principal_point_offset_x``
        and ``_y`` (fractions of the film size). `PINHOLE_SENSOR`: ``fx``, ``fy``, ``cx``, ``cy``
        (pixels, K's entries).

    Raises
    ------
    InputError
        When K has skew (neither sensor has one; `Camera` refuses it too).
    """
    K = camera.K
    if abs(K[0, 1]) > 1e-9 * K[0, 0]:
        raise InputError(f"Mitsuba's sensors have no skew; the camera's K[0, 1] is {K[0, 1]}")
    to_world = np.eye(4)
    to_world[:3, 3] = camera.center
    if abs(K[0, 0] - K[1, 1]) > _SQUARE_PIXEL_RTOL * K[1, 1]:
        to_world[:3, :3] = camera.R.T
        params = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2])}
        return PINHOLE_SENSOR, to_world, params
    to_world[:3, :3] = camera.R.T @ _OPENCV_TO_MITSUBA_CAMERA
    params = {
        "fov": camera.fov_y,
        "fov_axis": "y",
        # measured sign: a principal point right of / below the centre is a negative offset
        "principal_point_offset_x": -(K[0, 2] - camera.width / 2.0) / camera.width,
        "principal_point_offset_y": -(K[1, 2] - camera.height / 2.0) / camera.height,
    }
    return "perspective", to_world, params


def _register_pinhole(mi):
    """Register `PINHOLE_SENSOR` in the current variant (once per variant)."""
    variant = mi.variant()
    if variant in _registered_pinhole:
        return
    import drjit as dr

    class PinholeSensor(mi.Sensor):
        """A pinhole of intrinsics f_x, f_y, c_x, c_y (pixels), OpenCV axes, ``to_world = [Rᵀ | c]``."""

        def __init__(self, props):
            super().__init__(props)
            self.fx, self.fy = float(props["fx"]), float(props["fy"])
            self.cx, self.cy = float(props["cx"]), float(props["cy"])
            self.near_clip = float(props.get("near_clip", 1e-2))
            self.far_clip = float(props.get("far_clip", 1e4))
            self.m_needs_sample_3 = False  # no aperture

        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            wavelengths, weight = self.sample_wavelengths(dr.zeros(mi.SurfaceInteraction3f), sample1, active)
            film = self.film()
            # sample2 ∈ [0, 1)² spans the crop window; (u, v) are continuous pixel coordinates of the film
            u = sample2.x * film.crop_size().x + film.crop_offset().x
            v = sample2.y * film.crop_size().y + film.crop_offset().y
            d = dr.normalize(mi.Vector3f((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0))
            to_world = self.world_transform()
            inv_z = dr.rcp(d.z)  # clip planes are distances along the optical axis, as in 'perspective'
            direction = to_world @ d
            origin = to_world.translation() + direction * (self.near_clip * inv_z)
            ray = mi.Ray3f(origin, direction, (self.far_clip - self.near_clip) * inv_z, time, wavelengths)
            return ray, weight

        def sample_ray_differential(self, time, sample1, sample2, sample3, active=True):
            ray, weight = self.sample_ray(time, sample1, sample2, sample3, active)
            return mi.RayDifferential3f(ray), weight  # no differentials: no textures to filter

        def to_string(self):
            return f"PinholeSensor[fx={self.fx}, fy={self.fy}, cx={self.cx}, cy={self.cy}]"

    mi.register_sensor(PINHOLE_SENSOR, lambda props: PinholeSensor(props))
    _registered_pinhole.add(variant)


# -- environment maps ------------------------------------------------------------------------------


def _hat_antiderivative(x, centre, half_width, weight):
    """G(x) = ∫_{−∞}^{x} hat(t) w(t) dt for the hat of ``half_width`` at ``centre``; w = 1 or sin.

    Broadcasts ``x`` against ``centre``. On [a, s] the hat is (t − a)/h, on [s, b] it is (b − t)/h.
    """
    h = half_width
    a, b = centre - h, centre + h
    x1 = np.clip(x, a, centre)
    x2 = np.clip(x, centre, b)
    if weight == "one":
        rise = lambda t: (t - a) ** 2 / (2 * h)  # noqa: E731
        fall = lambda t: -((b - t) ** 2) / (2 * h)  # noqa: E731
    else:  # ∫ (t − a) sin t dt = −(t − a) cos t + sin t ; ∫ (b − t) sin t dt = −(b − t) cos t − sin t
        rise = lambda t: (-(t - a) * np.cos(t) + np.sin(t)) / h  # noqa: E731
        fall = lambda t: (-(b - t) * np.cos(t) - np.sin(t)) / h  # noqa: E731
    return rise(x1) - rise(a) + fall(x2) - fall(centre)


def _hat_box_integrals(centres, half_width, edges, weight, period=None):
    """A[i, j] = ∫_{edges[j]}^{edges[j+1]} hat_i(t) w(t) dt, exactly; hats repeat with ``period`` if given."""
    c = np.asarray(centres, dtype=np.float64)[:, None]
    e = np.asarray(edges, dtype=np.float64)[None, :]
    shifts = (-period, 0.0, period) if period else (0.0,)
    A = 0.0
    for s in shifts:
        G = _hat_antiderivative(e, c + s, half_width, weight)
        A = A + (G[:, 1:] - G[:, :-1])
    return np.maximum(A, 0.0)  # ≥ 0 exactly; the antiderivative differences round to ±1e-17 off the support


def envmap_to_mitsuba(env, supersample=2):
    """Resample our equirectangular radiance map into the bitmap Mitsuba's ``envmap`` expects.

    Our map (DESIGN.md §1) is piecewise constant on H × W texels, and only its upper hemisphere
    lights a scene (texels with centre ω_z > 0, as in `sparselight.envmap.envmap_to_weights`);
    the rest is zeroed. Mitsuba's map is bilinear between samples (module docstring); with
    ``to_world`` = `MITSUBA_ENVMAP_TO_WORLD` it has H′ = k·H + 1 rows at θ = π r′/(k H) — so our
    texel edges fall on its rows — and W′ = k·W columns at φ = π/2 − 2π(c′ + ½)/W′, where
    k = ``supersample``.

    Each Mitsuba sample i gets the hat-weighted mean of our radiance around it,

        M_i = ∫ L(ω) B_i(ω) dω / ∫ B_i(ω) dω,

    with B_i the bilinear hat of sample i in (φ, θ) (integrated in closed form against our
    texels, weight sin θ). The hats sum to one, so Mitsuba's map carries exactly our power:
    ∫ L_mitsuba dω = Σ_texels L Ω (and the same for every channel). The price is a blur of one
    Mitsuba sample spacing, π/(kH) in θ, which also lets a sliver of the lowest sky texels leak
    that far below the horizon.

    Parameters
    ----------
    env : (H, W, C) or (H, W) array_like
        Radiance, W = 2H; C = 1 or 3.
    supersample : int, default=2
        k ≥ 1, Mitsuba samples per texel along each axis.

    Returns
    -------
    bitmap : (k H + 1, k W, 3) float32
        Linear RGB radiance for ``mi.Bitmap`` (one channel is repeated to three).
    """
    env = np.asarray(env, dtype=np.float64)
    if env.ndim == 2:
        env = env[..., None]
    if env.ndim != 3 or env.shape[2] not in (1, 3) or env.shape[1] != 2 * env.shape[0]:
        raise InputError(f"envmap must have shape (H, 2H) or (H, 2H, 1|3); got {env.shape}")
    if not np.all(np.isfinite(env)):
        raise InputError("envmap has NaN or infinite values")
    k = int(supersample)
    if k < 1 or k != supersample:
        raise InputError(f"supersample must be an integer >= 1; got {supersample!r}")
    h, w = env.shape[:2]
    upper = equirect_directions(w, h)[:, 0, 2] > 0  # per row: centre above the horizon
    L = np.where(upper[:, None, None], env, 0.0)
    if L.shape[2] == 1:
        L = np.repeat(L, 3, axis=2)

    hm, wm = k * h + 1, k * w
    # Rows: hats in θ (rad) of half-width π/(k h) at θ = π r′/(k h), against our rows [π r/h, π(r+1)/h].
    theta_edges = np.pi * np.arange(h + 1) / h
    A_v = _hat_box_integrals(np.pi * np.arange(hm) / (hm - 1), np.pi / (hm - 1), theta_edges, "sin")
    # Columns, in our u = φ/2π ∈ [0, 1): Mitsuba column c′ sits at u = ¼ − (c′ + ½)/W′ (mod 1).
    u_centres = np.mod(0.25 - (np.arange(wm) + 0.5) / wm, 1.0)
    A_u = _hat_box_integrals(u_centres, 1.0 / wm, np.arange(w + 1) / w, "one", period=1.0)
    norm = A_v.sum(axis=1)[:, None] * A_u.sum(axis=1)[None, :]
    # M = A_v L A_uᵀ per channel; both factors are banded (a hat meets at most a few texels).
    A_v, A_u = sparse.csr_array(A_v), sparse.csr_array(A_u)
    M = np.stack([(A_u @ (A_v @ L[..., ch]).T).T for ch in range(3)], axis=2) / norm[..., None]
    # the hat weights are non-negative, so M ≥ 0 up to round-off (−3e-10 seen on exact-zero texels)
    return np.ascontiguousarray(np.maximum(M, 0.0), dtype=np.float32)


def _mitsuba_envmap_eval(bitmap, omega):
    """Radiance of a Mitsuba envmap bitmap (as from `envmap_to_mitsuba`) toward world directions ω.

    A NumPy transcription of Mitsuba's lookup (bilinear, periodic in φ) with
    ``to_world`` = `MITSUBA_ENVMAP_TO_WORLD`, for tests: (n, 3) → (n, 3).
    """
    bitmap = np.asarray(bitmap, dtype=np.float64)
    hm, wm = bitmap.shape[:2]
    omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
    local = omega @ MITSUBA_ENVMAP_TO_WORLD[:3, :3]  # R⁻¹ ω = Rᵀ ω, row-wise
    u = np.arctan2(local[:, 0], -local[:, 2]) / (2 * np.pi)
    v = np.arccos(np.clip(local[:, 1], -1.0, 1.0)) / np.pi
    x = np.mod(u - 0.5 / wm, 1.0) * wm
    y = v * (hm - 1)
    x0 = np.minimum(np.floor(x).astype(int), wm - 1)
    y0 = np.minimum(np.floor(y).astype(int), hm - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x1 = (x0 + 1) % wm
    top = (1 - fx) * bitmap[y0, x0] + fx * bitmap[y0, x1]
    bottom = (1 - fx) * bitmap[y0 + 1, x0] + fx * bitmap[y0 + 1, x1]
    return (1 - fy) * top + fy * bottom


# -- scene ---------------------------------------------------------------------------------------


def _rgb(value):
    v = np.broadcast_to(np.asarray(value, dtype=np.float64), (3,))
    return [float(x) for x in v]


def _mesh(mi, name, mesh, albedo):
    """A Mitsuba triangle mesh from a trimesh: flat face normals, two-sided Lambertian albedo."""
    vertices = np.ascontiguousarray(mesh.vertices, dtype=np.float32)
    faces = np.ascontiguousarray(mesh.faces, dtype=np.uint32)
    out = mi.Mesh(name, len(vertices), len(faces), has_vertex_normals=False, has_vertex_texcoords=False)
    params = mi.traverse(out)
    params["vertex_positions"] = type(params["vertex_positions"])(vertices.ravel())
    params["faces"] = type(params["faces"])(faces.ravel())
    params.update()
    bsdf = {"type": "twosided", "bsdf": {"type": "diffuse", "reflectance": {"type": "rgb", "value": _rgb(albedo)}}}
    out.set_bsdf(mi.load_dict(bsdf))
    return out


def _check_sources(sources):
    """Normalise ``sources`` to a list of (unit ω (3,), irradiance (3,)) pairs above the horizon."""
    out = []
    for i, item in enumerate(sources or ()):
        try:
            omega, irradiance = item
        except (TypeError, ValueError):
            raise InputError(f"sources[{i}] must be a pair (omega, irradiance); got {item!r}") from None
        w = np.asarray(omega, dtype=np.float64)
        e = np.asarray(irradiance, dtype=np.float64)
        if w.shape != (3,) or not np.all(np.isfinite(w)) or np.linalg.norm(w) == 0:
            raise InputError(f"sources[{i}]: omega must be a non-zero 3-vector; got {omega!r}")
        if e.shape not in ((), (1,), (3,)) or not np.all(np.isfinite(e)):
            raise InputError(f"sources[{i}]: irradiance must be a number or 3 numbers; got {irradiance!r}")
        w = w / np.linalg.norm(w)
        if w[2] <= 0:  # DESIGN.md §1: light below the horizon is ignored
            continue
        out.append((w, np.broadcast_to(e.reshape(-1), (3,)).copy()))
    return out


def _check_bitmap(bitmap):
    """A Mitsuba-layout envmap bitmap as contiguous (H′, W′, 3) float32, checked finite and ≥ 0."""
    b = np.asarray(bitmap, dtype=np.float32)
    if b.ndim != 3 or b.shape[2] != 3 or b.shape[0] < 2 or b.shape[1] < 1:
        raise InputError(f"envmap_bitmap must have shape (H', W', 3) with H' >= 2; got {b.shape}")
    if not np.all(np.isfinite(b)) or np.any(b < 0):
        raise InputError("envmap_bitmap must hold finite radiance >= 0")
    return np.ascontiguousarray(b)


def _check_spp(spp, sampler):
    if isinstance(spp, bool) or not isinstance(spp, (int, np.integer)) or spp < 1:
        raise InputError(f"spp must be a positive integer; got {spp!r}")
    if sampler == "ldsampler" and (spp & (spp - 1) or (spp.bit_length() - 1) % 2):
        raise InputError(f"Mitsuba's ldsampler needs spp to be a power of 4 (1, 4, 16, ..., 1024, 4096); got {spp}")
    if sampler not in ("ldsampler", "independent", "stratified", "multijitter"):
        raise InputError(f"sampler must be one of ldsampler, independent, stratified, multijitter; got {sampler!r}")


def mitsuba_scene_dict(
    scene,
    *,
    envmap=None,
    envmap_bitmap=None,
    sources=None,
    bounces=1,
    spp=1024,
    sampler="ldsampler",
    envmap_supersample=2,
):
    """A Mitsuba scene dict (for ``mi.load_dict``) of our scene under an envmap and/or directional sources.

    Parameters
    ----------
    scene : Scene
    envmap : (H, 2H, C) or (H, 2H) array_like, optional
        Our equirectangular radiance map (DESIGN.md §1); resampled by `envmap_to_mitsuba`. Only its
        upper hemisphere lights the scene.
    envmap_bitmap : (H′, W′, 3) array_like, optional
        Instead of ``envmap``: a map already in Mitsuba's own layout (the module docstring; what
        `envmap_to_mitsuba` returns, or one optimised in that layout), radiance ≥ 0, used as is
        with ``to_world`` = `MITSUBA_ENVMAP_TO_WORLD`.
    sources : sequence of (omega, irradiance), optional
        Directional sources: ω (3,) toward the light, irradiance a number or (3,) RGB.
        Sources below the horizon are dropped.
    bounces : int, default=1
        Surface interactions per path: 1 is direct light only (our transport's model); more adds
        interreflections. Mitsuba's ``max_depth`` is ``bounces + 1``.
    spp : int, default=1024
        Samples per pixel (a power of 4 for ``ldsampler``).
    sampler : str, default='ldsampler'
        Mitsuba sampler plugin.
    envmap_supersample : int, default=2
        Mitsuba map samples per texel of ``envmap`` along each axis.

    Returns
    -------
    dict
        Holds Mitsuba objects (meshes, bitmap) of the current variant, which this function sets.
        The background is black (``hide_emitters``); the film is linear RGB with a box filter.
    """
    mi = _mi()
    if isinstance(bounces, bool) or not isinstance(bounces, (int, np.integer)) or bounces < 1:
        raise InputError(f"bounces must be an integer >= 1; got {bounces!r}")
    _check_spp(spp, sampler)
    cam = scene.camera
    plugin, to_world, sensor_params = mitsuba_sensor(cam)
    if plugin == PINHOLE_SENSOR:
        _register_pinhole(mi)
    # Clip planes bracketing the scene: Mitsuba's defaults (0.01, 1e4) clip small or large scenes.
    corners = scene.triangles.reshape(-1, 3)
    far = 2.0 * float(np.max(np.linalg.norm(corners - cam.center, axis=1))) + scene.diagonal
    doc = {
        "type": "scene",
        "integrator": {"type": "path", "max_depth": int(bounces) + 1, "hide_emitters": True},
        "sensor": {
            "type": plugin,
            "to_world": mi.ScalarTransform4f(to_world.astype(np.float32)),
            "near_clip": far * 1e-6,
            "far_clip": far,
            **sensor_params,
            "film": {
                "type": "hdrfilm",
                "width": cam.width,
                "height": cam.height,
                "rfilter": {"type": "box"},
                "pixel_format": "rgb",
                "component_format": "float32",
            },
            "sampler": {"type": sampler, "sample_count": int(spp)},
        },
    }
    for i, obj in enumerate(scene.objects):
        doc[f"object_{i:03d}"] = _mesh(mi, f"object_{i:03d}", obj.mesh, obj.albedo)
    if envmap is not None and envmap_bitmap is not None:
        raise InputError("give envmap or envmap_bitmap, not both")
    bitmap = None
    if envmap is not None:
        if np.any(np.asarray(envmap) < 0):
            raise InputError(
                "envmap has negative radiance; Mitsuba's envmap needs radiance >= 0 (split it, as "
                "render_mitsuba_lighting does)"
            )
        bitmap = envmap_to_mitsuba(envmap, envmap_supersample)
    elif envmap_bitmap is not None:
        bitmap = _check_bitmap(envmap_bitmap)
    if bitmap is not None and np.any(bitmap > 0):
        doc["envmap"] = {
            "type": "envmap",
            "bitmap": mi.Bitmap(bitmap),
            "to_world": mi.ScalarTransform4f(MITSUBA_ENVMAP_TO_WORLD.astype(np.float32)),
        }
    for i, (omega, irradiance) in enumerate(_check_sources(sources)):
        doc[f"source_{i:04d}"] = {
            "type": "directional",
            "direction": [float(x) for x in mitsuba_direction(omega)],
            "irradiance": {"type": "rgb", "value": _rgb(irradiance)},
        }
    return doc


def _passes(spp, n_pixels, sampler):
    """Split spp into render passes of at most `_MAX_SAMPLES_PER_PASS` samples: list of per-pass spp."""
    cap = max(1, _MAX_SAMPLES_PER_PASS // max(1, n_pixels))
    if sampler == "ldsampler":  # passes must stay powers of 4 that divide spp
        per = 1
        while per * 4 <= min(cap, spp):
            per *= 4
        return [per] * (spp // per)
    n = -(-spp // cap)
    base, extra = divmod(spp, n)
    return [base + (i < extra) for i in range(n)]


def _render_dict(doc, spp, seed):
    """Render a scene dict in passes and average them: (H, W, C) float32."""
    mi = _mi()
    film = doc["sensor"]["film"]
    sampler = doc["sensor"]["sampler"]["type"]
    passes = _passes(spp, film["width"] * film["height"], sampler)
    doc = dict(doc, sensor=dict(doc["sensor"], sampler=dict(doc["sensor"]["sampler"], sample_count=passes[0])))
    mscene = mi.load_dict(doc)
    total = None
    for i, n in enumerate(passes):
        pass_seed = (int(seed) * 1_000_003 + i) % (1 << 32)  # distinct across passes and seeds
        image = np.asarray(mi.render(mscene, seed=pass_seed, spp=n), dtype=np.float64)
        total = image * n if total is None else total + image * n
    return (total / spp).astype(np.float32)


def render_mitsuba(
    scene,
    *,
    envmap=None,
    envmap_bitmap=None,
    sources=None,
    spp=1024,
    bounces=1,
    seed=0,
    sampler="ldsampler",
    envmap_supersample=2,
):
    """Render our scene with Mitsuba 3 under an envmap and/or directional sources.

    Parameters
    ----------
    scene : Scene
    envmap, envmap_bitmap, sources, bounces, sampler, envmap_supersample
        As in `mitsuba_scene_dict`.
    spp : int, default=1024
        Samples per pixel. Large renders run in passes of at most ~4 M samples, averaged.
    seed : int, default=0
        Sampler seed; different seeds give independent noise.

    Returns
    -------
    image : (H, W, 3) float32
        Linear RGB radiance; pixels that see no geometry are 0.
    """
    doc = mitsuba_scene_dict(
        scene,
        envmap=envmap,
        envmap_bitmap=envmap_bitmap,
        sources=sources,
        bounces=bounces,
        spp=spp,
        sampler=sampler,
        envmap_supersample=envmap_supersample,
    )
    return _render_dict(doc, spp, seed)[..., :3]


def render_mitsuba_lighting(
    scene, lighting, *, envmap_width=256, spp=1024, bounces=1, seed=0, sampler="ldsampler", envmap_supersample=2
):
    """Render one of our `Lighting` objects with Mitsuba: its SH part as an envmap, its sources as directional lights.

    The SH radiance is tabulated by ``Lighting.to_envmap(envmap_width)`` (sources excluded) and may
    be negative in places; since Mitsuba's envmap needs radiance ≥ 0 and images are linear in the
    light, the positive and negative parts are rendered separately and subtracted.

    Parameters
    ----------
    scene : Scene
    lighting : Lighting
        One or three channels; a one-channel lighting is rendered as gray.
    envmap_width : int, default=256
        Width of the tabulated SH envmap.
    spp, bounces, seed, sampler, envmap_supersample
        As in `render_mitsuba`.

    Returns
    -------
    image : (H, W, 3) float32
    """
    from .lighting import Lighting

    sources = [(w, e) for w, e in zip(lighting.directions, lighting.irradiance)]
    env = None
    if lighting.sh.shape[1]:
        env = Lighting(lighting.sh, np.zeros((0, 3)), np.zeros((0, lighting.channels))).to_envmap(envmap_width)
    kwargs = dict(spp=spp, bounces=bounces, sampler=sampler, envmap_supersample=envmap_supersample)
    if env is None or not np.any(env < 0):
        if env is None and not sources:
            return np.zeros((scene.camera.height, scene.camera.width, 3), dtype=np.float32)
        return render_mitsuba(scene, envmap=env, sources=sources, seed=seed, **kwargs)
    positive = render_mitsuba(scene, envmap=np.maximum(env, 0), sources=sources, seed=seed, **kwargs)
    negative = render_mitsuba(scene, envmap=np.maximum(-env, 0), seed=seed + 1, **kwargs)
    return (positive - negative).astype(np.float32)


def render_mitsuba_positions(scene, *, spp=256, seed=0):
    """Mitsuba's mean world position of the surface seen by each pixel (``aov`` integrator, box filter).

    For checking camera agreement: on a smooth surface, `Camera.project` of a pixel's value should
    land on that pixel's centre. Pixels that see nothing hold 0; pixels across a silhouette hold a
    coverage-weighted mix.

    Returns
    -------
    positions : (H, W, 3) float32
    """
    doc = mitsuba_scene_dict(scene, spp=spp, sampler="independent")
    doc["integrator"] = {"type": "aov", "aovs": "pp:position"}
    return _render_dict(doc, spp, seed)[..., :3]
