"""The paper's real-data experiments (Sec. 6.3–6.4: Tables 4–5, Figs 10, 11, 13 right) on synthesised photos.

We cannot photograph the paper's 3-D-printed chair1, chair2 and couch, so `run_photo_experiments`
makes photo-like data that breaks the method's model the way a photo does, and then runs the
paper's real-data pipeline on it unchanged:

1. **Scene.** Mitsuba 3 (`sparselight.reference`) renders each builtin object standing on a
   *slightly glossy* table: the ground's BSDF (`TABLE_BSDF`) is 94% Lambertian 0.8 plus 6% of a
   GGX specular lobe (α = 0.15) instead of our Lambertian 0.8 — the paper's "big white table
   [that] may not be ideally Lambertian" (Sec. 6.3.4). Paths have
   `BOUNCES` = 3 surface interactions, so interreflections are in the photo as in a real one; the
   methods' model (Eq. 1) has neither gloss nor interreflections.
2. **Light.** The indoor probe interior.exr (the paper's "natural indoor illumination"; from
   ``../shared/probes`` beside the repository when it exists, else the bundled copy), turned about
   z by `PROBE_ROTATE_DEG` so that its windows stand behind the objects: they cast the shadows
   toward the camera and the table reflects them as a broad sheen. chair1 and chair2 are lit by
   exactly the same probe (Sec. 6.3.1); so is the couch.
3. **Camera.** One fixed exposure for the whole shoot (chair1's 99th percentile of linear values ↦
   0.9 of full scale, so a few pixels saturate), shot + read noise (variance
   ``SHOT_NOISE · v + READ_NOISE²`` on the exposed linear value v), clipping, sRGB encoding,
   rounding to 8 bits and JPEG compression (Pillow, quality `JPEG_QUALITY`, its default 4:2:0
   chroma subsampling). Deterministic: fixed Mitsuba seed, seeded noise.
4. **Registration** (Sec. 6.3.2). The registration markers (8 chair corners, 7 couch balls,
   ``BUILTIN_SCENES[name].markers``) are "clicked" at their true projections plus Gaussian noise
   of σ = `CLICK_SIGMA_PX` px, saved as POINTS.json, and the camera is registered from them
   (`register_camera`, the paper's six-parameter pose with known intrinsics) and saved as
   CAMERA.json. The fitting transport is built with that registered camera, so registration
   error enters the fit as in the paper.
5. **Fitting.** Each photo is read back (`read_image`: sRGB-decoded), reduced to the fitting
   pixels by `prepare_photo` (8-bit saturated and near-black pixels excluded) and turned gray (mean
   of linear RGB; the paper's images and tables are gray). Every method of `demo.comparison()`
   fits it, plainly and wrapped in `RobustMethod` (Huber IRLS).

Reported: **Table 4** (recovery RMS against the photo's own linear values on the kept pixels, as
the paper compares against the photo; run times), the same for the robust fits, **Table 5**
(transfer chair1 → chair2 and back: lighting from one photo rendered on the other object with ITS
registered camera, compared with the other photo), **Fig. 13 right** (RMS vs number of directional
sources kept, chair2 photo), the paper's Table 4–5 numbers beside ours, and diagnostics: the
registration error, the photo's noise, and RMS against a *model-consistent reference* — Mitsuba's
direct-light render of the scene with the Lambertian table, the image a perfectly recovered lighting
would give under the methods' own model — which tells how well the light was recovered apart from
how well the model fits a glossy, interreflecting photo.

RMS is the paper's metric (DESIGN.md §1): on the scale where the reference's maximum over the
compared pixels is 255.
"""

import hashlib
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..envmap import bundled_probe, read_envmap, rotate_envmap
from ..errors import InputError
from ..io import atomic_write, file_sha256, linear_to_srgb, read_image, write_json
from ..methods.paper import PaperBasis
from ..metrics import image_errors, rms255
from ..methods.robust import RobustMethod
from ..photo import prepare_photo
from ..registration import camera_to_json, load_points, register_camera
from ..scene import builtin_scene
from ..transport import build_transport
from ._common import (
    ENV_FLOOR,
    ExperimentConfig,
    FitRunner,
    StepTimer,
    available_methods,
    cache_folder,
    cached_render,
    cpu_count,
    fit_seconds,
    floored,
    loadavg,
    probe_folder,
    span_floor_image,
)

__all__ = [
    "run_photo_experiments",
    "OBJECTS",
    "TABLE_BSDF",
    "PAPER_TABLE4",
    "PAPER_TABLE5",
    "PAPER_FIG13_REAL_PLATEAU",
]

# -- the paper's numbers (typed in from Tables 4 and 5, Sec. 6.3.3–6.4) ------------------------------------
# Table 4: recovery RMS and run time (s, MATLAB on a 1.73 GHz Core Duo) on the real photos.
# The paper has one NNL row; Fig. 10's caption says NNL (c) uses 100 directional sources.
PAPER_TABLE4 = {
    "SH": {"chair1": (13.99, 0.01), "chair2": (13.77, 0.01), "couch": (9.39, 0.01)},
    "NNL": {"chair1": (10.26, 1854.89), "chair2": (9.62, 1826.67), "couch": (7.37, 2050.22)},
    "SDP": {"chair1": (9.38, 10.88), "chair2": (8.76, 11.30), "couch": (7.01, 14.62)},
    "Haar": {"chair1": (10.75, 1529.60), "chair2": (7.87, 1526.34), "couch": (7.84, 1585.27)},
    "Proposed": {"chair1": (7.50, 14.54), "chair2": (7.79, 14.82), "couch": (6.56, 13.82)},
}
# Table 5: transfer RMS (chair1 → chair2, chair2 → chair1).
PAPER_TABLE5 = {
    "SH": (15.31, 15.51),
    "NNL": (10.35, 11.05),
    "SDP": (9.40, 10.09),
    "Haar": (11.02, 9.03),
    "Proposed": (8.24, 8.58),
}
# Sec. 6.4, Fig. 13 right (chair2 photo): "after ... ≈ 180 ... the error remains constant"; the
# curve's axis runs from RMS ≈ 12.5 down to ≈ 7.5.
PAPER_FIG13_REAL_PLATEAU = 180
# Our comparison labels → the paper's rows (None: no such row in the paper).
PAPER_ROW = {
    "SH": "SH",
    "NNL (100 DS)": "NNL",
    "NNL (300 DS)": None,
    "SDP": "SDP",
    "Haar": "Haar",
    "paper": "Proposed",
    "sparse": None,
}

# -- the synthetic shoot ----------------------------------------------------------------------------------
OBJECTS = ("chair1", "chair2", "couch")
TRANSFER_PAIRS = (("chair1", "chair2"), ("chair2", "chair1"))
FIG13_OBJECT = "chair2"  # Fig. 13 right: "a real image (chair2, middle left of Figure 10)"
EXPOSURE_OBJECT = "chair1"  # the one exposure of the shoot is metered on chair1

PROBE = "interior"
PROBE_FILES = ("interior.exr", "interior.hdr")
# Turning the probe by −154° about z brings its windows (azimuth ≈ 185–255° in the file) to
# azimuth ≈ 30–100°, behind the objects as the cameras see them (the cameras look along azimuth
# ≈ 64°): the windows cast the shadows toward the camera and the table's gloss reflects them.
PROBE_ROTATE_DEG = -154.0

#: The table's BSDF (Mitsuba 3 ``blendbsdf``, wrapped ``twosided``): 94% Lambertian reflectance 0.8
#: plus 6% of a GGX specular lobe of roughness α = 0.15 (``roughconductor`` with reflectance 1), i.e.
#: a Lambertian table of albedo 0.752 with a weak, broad highlight — slightly glossy, as the paper's
#: white table (Sec. 6.3.4). Mitsuba's ``roughplastic`` was tried first and rejected: its dielectric
#: coat makes the *diffuse* part view-dependent too (Fresnel transmission in and out), and even with
#: its specular lobe scaled to 0.25 the best non-negative fit of all N = 977 source images (NNL)
#: left RMS 15.4 on chair1 at 128², against 7.8 for a Lambertian table with the same
#: interreflections — a strongly non-Lambertian table, not a slightly glossy one. With this blend
#: the same fit leaves ≈ 8–9 (w = 0.04–0.08, α = 0.1–0.2 measured: 7.9–11.7).
TABLE_DESCRIPTION = (
    "Mitsuba blendbsdf: 94% diffuse reflectance 0.8 + 6% GGX roughconductor lobe (α 0.15, reflectance 1), two-sided"
)
TABLE_BSDF = {
    "type": "blendbsdf",
    "weight": 0.06,
    "bsdf_0": {"type": "diffuse", "reflectance": {"type": "rgb", "value": [0.8, 0.8, 0.8]}},
    "bsdf_1": {"type": "roughconductor", "material": "none", "distribution": "ggx", "alpha": 0.15},
}
BOUNCES = 3  # surface interactions per path: direct light plus two bounces of interreflection
_MITSUBA_SAMPLER = "ldsampler"
_MITSUBA_SUPERSAMPLE = 2
_MITSUBA_SEED = 0
_RENDER_VERSION = "sparselight.experiments.photos.render/1"

EXPOSURE_PERCENTILE = 99.0  # of chair1's linear values (all pixels and channels) ...
EXPOSURE_TARGET = 0.95  # ... maps to 0.95 of full scale: pixels above ~1.04× that saturate (a few, with noise)
# Shot noise: variance per unit exposed linear value, as for a full well of 10 000 electrons per
# output pixel (~1.5 code values at mid-gray); the paper's DSLR photos, downsampled, had less.
SHOT_NOISE = 1e-4
READ_NOISE = 1e-3  # σ of the signal-independent read noise, exposed linear units
JPEG_QUALITY = 90
CLICK_SIGMA_PX = 0.7  # σ of the clicked feature points, pixels of the photo
SEED = 20110306  # noise and click seed (one stream per object)

ROBUST_LOSS = "huber"
# Methods refitted with the TRUE camera to measure what registration error costs (cheap and telling ones).
ORACLE_METHODS = ("SH", "NNL (100 DS)", "paper", "sparse")

# How close the registered camera must be to the true one (tests/test_photo_experiments.py). Measured
# over 40 click seeds per object with σ = 0.7 px: the objects' vertices move 0.6–0.85 px RMS
# (median), 1.75 px at worst (couch), at 64² and 128² alike; the pose itself is loose along the
# viewing direction — camera centre up to 15% of its distance off at 64² (8% at 128²), rotation up
# to 10° (5°) — while the image barely moves. So the tolerance is set on the image, with a loose pose check.
REGISTRATION_TOL = {"displacement_rms_px": 2.0, "centre_rel": 0.2, "rotation_deg": 12.0}


@dataclass(frozen=True)
class _Config(ExperimentConfig):
    robust_iter: int  # reweightings of RobustMethod
    model_bounces: int = 1  # K of the fitting transports (``--bounces``); the photos have BOUNCES

    @classmethod
    def make(cls, quick, model_bounces=1):
        if quick:
            return cls(
                model_bounces=model_bounces,
                quick=True,
                size=64,
                n_directions=300,
                spp=4,
                mitsuba_spp=64,
                robust_iter=2,
                fig13_ks=(5, 10, 20, 30, 50, 75, 100, 150, 200, 300),
            )
        return cls(
            model_bounces=model_bounces,
            quick=False,
            size=128,
            n_directions=977,
            spp=4,
            mitsuba_spp=1024,
            robust_iter=3,
            fig13_ks=(5, 10, 20, 30, 50, 75, 100, 150, 200, 250, 300, 400, 500, 700, 977),
        )


# -- probe --------------------------------------------------------------------------------------------------


def _load_probe(probes, log):
    """(env (H, W, 3) float32, floored and rotated; info dict)."""
    folder, how = probe_folder(probes)
    path = next((folder / f for f in PROBE_FILES if folder is not None and (folder / f).is_file()), None)
    notes = []
    if path is not None:
        env, source, sha = read_envmap(path), f"{how} folder {folder}", file_sha256(path)
    else:
        env = bundled_probe(PROBE)
        source = "bundled 256×128 CC0 copy"
        sha = hashlib.sha256(np.ascontiguousarray(env, dtype=np.float32).tobytes()).hexdigest()
        if folder is not None:
            notes.append(f"{PROBE}: not found in {folder}; used the bundled 256×128 copy")
    env = rotate_envmap(floored(env), PROBE_ROTATE_DEG)
    log(f"[photos] probe {PROBE}: {source}, {env.shape[1]}x{env.shape[0]}, turned {PROBE_ROTATE_DEG:+.0f} deg about z")
    return env, {
        "name": PROBE,
        "source": source,
        "path": str(path) if path else None,
        "sha256": sha,
        "rotate_deg": PROBE_ROTATE_DEG,
        "size": [int(env.shape[1]), int(env.shape[0])],
        "notes": notes,
    }


# -- Mitsuba renders (cached) ---------------------------------------------------------------------------------


def _render_key(scene, probe_sha, bsdf, bounces, spp, variant):
    h = hashlib.sha256(_RENDER_VERSION.encode())
    parts = (
        scene.content_hash,
        probe_sha,
        repr(PROBE_ROTATE_DEG),
        repr(ENV_FLOOR),
        json.dumps(bsdf, sort_keys=True),
        str(bounces),
        str(spp),
        str(_MITSUBA_SEED),
        _MITSUBA_SAMPLER,
        str(_MITSUBA_SUPERSAMPLE),
        variant,
    )
    for part in parts:
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:32]


def _render(scene, env, *, glossy, bounces, spp):
    """Mitsuba render (H, W, 3) float32: the scene under ``env``, the ground glossy (`TABLE_BSDF`) or as is."""
    from ..reference import _mi, _render_dict, mitsuba_scene_dict

    mi = _mi()
    doc = mitsuba_scene_dict(
        scene, envmap=env, bounces=bounces, spp=spp, sampler=_MITSUBA_SAMPLER, envmap_supersample=_MITSUBA_SUPERSAMPLE
    )
    if glossy:
        names = [o.name for o in scene.objects]
        if "ground" not in names:
            raise InputError(f"scene {scene.name!r} has no object named 'ground' to make glossy")
        # mitsuba_scene_dict names object i "object_{i:03d}"; swap that mesh's BSDF for the table's
        doc[f"object_{names.index('ground'):03d}"].set_bsdf(
            mi.load_dict({"type": "twosided", "bsdf": dict(TABLE_BSDF)})
        )
    return _render_dict(doc, spp, _MITSUBA_SEED)[..., :3]


def _render_cached(scene, env, probe_sha, folder, *, glossy, bounces, spp):
    """(image, cached): a Mitsuba render from the on-disk cache, or rendered now and stored atomically."""
    from ..reference import mitsuba_variant

    bsdf = TABLE_BSDF if glossy else {"type": "diffuse (scene albedo)"}
    path = None
    if folder is not None:
        path = folder / f"photo-{_render_key(scene, probe_sha, bsdf, bounces, spp, mitsuba_variant())}.npy"
    shape = (scene.camera.height, scene.camera.width, 3)
    return cached_render(
        path, shape, lambda: _render(scene, env, glossy=glossy, bounces=bounces, spp=spp), "Mitsuba render"
    )


# -- the camera: exposure, noise, 8 bits, JPEG -----------------------------------------------------------------


def _develop(radiance, exposure, rng):
    """Linear radiance → 8-bit sRGB code values (H, W, 3) uint8 of the sensor, before JPEG.

    v = exposure · L; v + N(0, SHOT_NOISE · v + READ_NOISE²), clipped to [0, 1], sRGB-encoded,
    rounded to 8 bits.
    """
    v = np.asarray(radiance, dtype=np.float64) * exposure
    noisy = v + rng.standard_normal(v.shape) * np.sqrt(SHOT_NOISE * np.clip(v, 0, None) + READ_NOISE**2)
    code = np.rint(linear_to_srgb(np.clip(noisy, 0.0, 1.0)).astype(np.float64) * 255.0)
    return code.astype(np.uint8), float(np.mean(np.any(noisy >= 1.0, axis=-1)))


def _write_jpeg(path, codes):
    from PIL import Image

    def write(tmp):
        Image.fromarray(codes, mode="RGB").save(tmp, format="JPEG", quality=JPEG_QUALITY)

    atomic_write(path, write)
    return Path(path)


# -- registration -------------------------------------------------------------------------------------------


def _click(scene, markers, rng):
    """The markers' true projections plus N(0, CLICK_SIGMA_PX²) pixel noise: (k, 2)."""
    uv, depth = scene.camera.project(markers)
    if np.any(depth <= 0):
        raise InputError(f"scene {scene.name!r}: a registration marker is behind the camera")
    return uv + rng.normal(0.0, CLICK_SIGMA_PX, uv.shape)


def _camera_errors(scene, camera):
    """How far the registered camera is from the true one (scene.camera)."""
    true = scene.camera
    pts = _object_points(scene)
    distance = float(np.linalg.norm(true.center - pts.mean(axis=0)))  # to the objects' centroid
    centre = float(np.linalg.norm(camera.center - true.center))
    cos = (np.trace(camera.R @ true.R.T) - 1.0) / 2.0
    rot = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    uv_true, d_true = true.project(pts)
    uv_reg, d_reg = camera.project(pts)
    front = (d_true > 0) & (d_reg > 0)
    disp = np.linalg.norm(uv_reg[front] - uv_true[front], axis=1)
    return {
        "centre_error": centre,
        "centre_error_rel": centre / max(distance, 1e-300),
        "rotation_error_deg": rot,
        "displacement_rms_px": float(np.sqrt(np.mean(disp**2))),
        "displacement_max_px": float(disp.max()),
    }


def _object_points(scene):
    """Vertices of every object but the ground: where registration error shows."""
    pts = [np.asarray(o.mesh.vertices) for o in scene.objects if o.name != "ground"]
    return np.concatenate(pts) if pts else scene.triangles.reshape(-1, 3)


# -- fitting --------------------------------------------------------------------------------------------------


def _shoot(cfg, env, probe_info, folder, log):
    """The Mitsuba renders of the shoot (cached): (scenes, glossy photos, Lambertian references, cache hits)."""
    scenes = {name: builtin_scene(name, cfg.size, cfg.size) for name in OBJECTS}
    glossy, lambert, cached = {}, {}, []
    for name, scene in scenes.items():
        glossy[name], c1 = _render_cached(
            scene, env, probe_info["sha256"], folder, glossy=True, bounces=BOUNCES, spp=cfg.mitsuba_spp
        )
        lambert[name], c2 = _render_cached(
            scene, env, probe_info["sha256"], folder, glossy=False, bounces=1, spp=cfg.mitsuba_spp
        )
        cached += [c1, c2]
        log(
            f"[photos] {name}: Mitsuba photo render (glossy table, {BOUNCES} bounces){' (cached)' if c1 else ''}, "
            f"reference (Lambertian table, direct light){' (cached)' if c2 else ''}"
        )
    return scenes, glossy, lambert, cached


def _photographs(cfg, scenes, glossy, lambert, out, cache, progress, log):
    """Develop each render into a JPEG, click and register its markers, read it back and build its fitting transport.

    One exposure for the whole shoot, noise, 8 bits, JPEG; clicks; registration. Returns (photos, registration,
    shots, fitdata): diagnostics per photo, registration errors, what the photo figure needs, and per object the
    registered transport, prepared photo, gray pixels b, kept rows, Lambertian reference and gray photo.
    """
    from ..scenes import BUILTIN_SCENES

    exposure = EXPOSURE_TARGET / max(float(np.percentile(glossy[EXPOSURE_OBJECT], EXPOSURE_PERCENTILE)), 1e-30)
    photos, registration, shots, fitdata = {}, {}, [], {}
    for i, (name, scene) in enumerate(scenes.items()):
        rng = np.random.default_rng([SEED, i])
        folder_i = out / "photos" / name
        codes, clipped_sensor = _develop(glossy[name], exposure, rng)
        jpg = _write_jpeg(folder_i / "photo.jpg", codes)
        markers = np.asarray(BUILTIN_SCENES[name].markers, dtype=np.float64)
        clicks = _click(scene, markers, rng)
        points_path = folder_i / "POINTS.json"
        doc = {"pairs": [[p.tolist(), q.tolist()] for p, q in zip(markers, clicks)]}
        atomic_write(points_path, lambda tmp, doc=doc: tmp.write_text(json.dumps(doc, indent=1)))
        X, x = load_points(points_path)
        cam = scene.camera
        reg = register_camera(X, x, cam.K, cam.width, cam.height)
        atomic_write(
            folder_i / "CAMERA.json", lambda tmp, reg=reg: tmp.write_text(json.dumps(camera_to_json(reg), indent=1))
        )
        errs = _camera_errors(scene, reg.camera)
        registration[name] = {
            "n_points": int(len(X)),
            "click_sigma_px": CLICK_SIGMA_PX,
            "reprojection_rms_px": float(reg.reprojection_rms_px),
            "n_outliers_rejected": int(len(reg.outliers)),
            **errs,
        }
        log(
            f"[photos] {name}: {reg.summary()}; camera centre off by {1000 * errs['centre_error']:.1f} mm "
            f"({100 * errs['centre_error_rel']:.2f}% of the distance), rotation {errs['rotation_error_deg']:.3f} deg, "
            f"object points move {errs['displacement_rms_px']:.2f} px RMS"
        )

        # read the photo back as any user would, build the registered transport, select pixels
        photo = read_image(jpg)  # linear RGB, sRGB-decoded 8-bit
        reg_scene = scene.with_camera(reg.camera)
        tr = build_transport(
            reg_scene, cfg.n_directions, cfg.spp, cache=cache, progress=progress, bounces=cfg.model_bounces
        )
        prep = prepare_photo(tr, photo)
        b = prep.pixels.mean(axis=1)  # gray: mean of linear RGB
        rows = prep.rows
        ref = (tr.from_image(lambert[name]) * exposure).mean(axis=1)  # model-consistent reference, same exposure
        clean = (tr.from_image(glossy[name]) * exposure).mean(axis=1)  # the photo before noise, 8 bits and JPEG
        photo_gray = tr.from_image(photo).mean(axis=1)
        log(f"[photos] {name}: {prep.summary()}")
        fitdata[name] = {"transport": tr, "prep": prep, "b": b, "rows": rows, "ref": ref, "photo_gray": photo_gray}
        # diagnostics of the photo
        codes_read = np.rint(linear_to_srgb(photo).astype(np.float64) * 255.0)
        photos[name] = {
            "jpeg": str(jpg.relative_to(out)),
            "points": str(points_path.relative_to(out)),
            "camera": str((folder_i / "CAMERA.json").relative_to(out)),
            "exposure": exposure,
            "sensor_clipped_fraction": clipped_sensor,
            "n_pixels": int(tr.n_pixels),
            "n_kept": int(len(rows)),
            "excluded": dict(prep.excluded),
            "saturated_fraction": prep.excluded["saturated"] / tr.n_pixels,
            "rms255_photo_vs_clean_render": rms255(photo_gray[rows], clean[rows]),
            "rms255_photo_vs_lambertian_reference": rms255(photo_gray[rows], ref[rows]),
            "rms255_clean_vs_lambertian_reference": rms255(clean[rows], ref[rows]),
            "table_gloss_luminance_ratio": float(np.mean(clean) / max(float(np.mean(ref)), 1e-30)),
        }
        h, w = tr.image_shape
        sat = np.zeros(h * w, bool)
        dark = np.zeros(h * w, bool)
        any_sat = np.any(codes_read.reshape(h * w, -1) >= 254, axis=1)
        all_dark = np.all(codes_read.reshape(h * w, -1) <= 2, axis=1)
        sat[tr.pixel_index] = any_sat[tr.pixel_index]
        dark[tr.pixel_index] = all_dark[tr.pixel_index] & ~any_sat[tr.pixel_index]
        shots.append(
            {
                "name": name,
                "jpeg": np.asarray(codes_read, dtype=np.uint8),
                "clicks": clicks,
                "projected": reg.camera.project(markers)[0],
                "reprojection_px": reg.reprojection_rms_px,
                "saturated": sat.reshape(h, w),
                "dark": dark.reshape(h, w),
                "n_pixels": tr.n_pixels,
            }
        )
        log(
            f"[photos] {name}: photo vs its clean render RMS {photos[name]['rms255_photo_vs_clean_render']:.2f}; "
            f"vs the Lambertian direct-light reference {photos[name]['rms255_photo_vs_lambertian_reference']:.2f}"
        )
        _ = prep.transport.gram  # computed once, shared by every method fitted on this photo
    return photos, registration, shots, fitdata


def _table4(cfg, methods, fitdata, runner, log):
    """Table 4: every method's recovery on each photo, plainly and inside RobustMethod.

    Returns (table4, table4_robust, lightings, recs, weights).
    """
    from ..methods import method_class

    lightings = {"plain": {}, "robust": {}}
    recs = {"plain": {}, "robust": {}}
    weights = {}
    table4, table4_robust = [], []
    for label, name, params in methods:
        row = {"method": label, "paper_row": PAPER_ROW.get(label)}
        row_r = {"method": label}
        for obj in OBJECTS:
            fd = fitdata[obj]
            tr, prep, b, rows, ref = fd["transport"], fd["prep"], fd["b"], fd["rows"], fd["ref"]
            for variant_key, make in (
                ("plain", lambda: method_class(name)(**params)),
                (
                    "robust",
                    lambda: RobustMethod(method_class(name)(**params), n_iter=cfg.robust_iter, loss=ROBUST_LOSS),
                ),
            ):
                run_label = f"{label} ({variant_key}) on {obj}"
                method = make()
                lighting, status = runner.fit(run_label, method, prep.transport, b)
                wall = runner.last[run_label]
                target = row if variant_key == "plain" else row_r
                if lighting is None:
                    target[obj] = {"status": status, "wall_s": wall}
                    continue
                # an image of it (DESIGN.md §9), with the bounces of the transport it was fitted on
                rec = tr.from_image(lighting.render(tr, quality=cfg.render_quality, bounces=tr.bounces))
                cell = {
                    "status": "ok",
                    "rms255": rms255(b, rec[rows]),
                    "rel_l2": image_errors(b, rec[rows])["rel_l2"],
                    "rms255_vs_lambertian_reference": rms255(ref[rows], rec[rows]),
                    "fit_s": fit_seconds(lighting)[0],
                    "wall_s": wall,
                    "n_sources": int(lighting.n_sources),
                }
                if variant_key == "robust":
                    cell.update(
                        {
                            "n_reweighted": int(lighting.params.get("n_reweighted", 0)),
                            "n_downweighted": int(lighting.params.get("n_downweighted", 0)),
                            "n_rejected": int(lighting.params.get("n_rejected", 0)),
                        }
                    )
                    full_w = np.zeros(tr.n_pixels)
                    full_w[rows] = method.weights_
                    weights.setdefault(label, {})[obj] = tr.to_image(full_w)
                    # RMS on the pixels the robust fit trusts (weight ≥ 0.5), for the plain fit as well
                    trusted = method.weights_ >= 0.5
                    cell["rms255_trusted_pixels"] = rms255(b[trusted], rec[rows][trusted])
                    cell["n_trusted"] = int(trusted.sum())
                    plain = lightings["plain"].get(label, {}).get(obj)
                    if plain is not None:
                        plain_rec = tr.from_image(plain.render(tr, quality=cfg.render_quality, bounces=tr.bounces))
                        row[obj]["rms255_trusted_pixels"] = rms255(b[trusted], plain_rec[rows][trusted])
                target[obj] = cell
                lightings[variant_key].setdefault(label, {})[obj] = lighting
                recs[variant_key].setdefault(obj, []).append((label, tr.to_image(rec), cell["rms255"]))
                log(
                    f"[photos]   {label} ({variant_key}) on {obj}: RMS {cell['rms255']:.2f} vs photo, "
                    f"{cell['rms255_vs_lambertian_reference']:.2f} vs Lambertian reference, {cell['fit_s']:.2f} s, "
                    f"{cell['n_sources']} sources"
                )
        table4.append(row)
        table4_robust.append(row_r)
    return table4, table4_robust, lightings, recs, weights


def _table5(methods, fitdata, lightings, log, quality):
    """Table 5: transfer chair1 → chair2 and back, with each target's registered camera: (table5, transfer images)."""
    table5 = []
    transfer_imgs = {}
    for label, _, _ in methods:
        row = {"method": label, "paper_row": PAPER_ROW.get(label)}
        for src, dst in TRANSFER_PAIRS:
            fd = fitdata[dst]
            key = f"{src}->{dst}"
            cell = {}
            for variant_key in ("plain", "robust"):
                lighting = lightings[variant_key].get(label, {}).get(src)
                if lighting is None:
                    cell[variant_key] = {"status": "no lighting (the fit failed)"}
                    continue
                tr = fd["transport"]
                rec = tr.from_image(lighting.render(tr, quality=quality, bounces=tr.bounces))
                cell[variant_key] = {
                    "status": "ok",
                    "rms255": rms255(fd["b"], rec[fd["rows"]]),
                    "rms255_vs_lambertian_reference": rms255(fd["ref"][fd["rows"]], rec[fd["rows"]]),
                }
                if variant_key == "plain":
                    transfer_imgs.setdefault(key, []).append(
                        (label, fd["transport"].to_image(rec), cell[variant_key]["rms255"])
                    )
            row[key] = cell
            log(
                f"[photos]   transfer {key}, {label}: RMS {cell['plain'].get('rms255', float('nan')):.2f} (robust "
                f"{cell['robust'].get('rms255', float('nan')):.2f})"
            )
        table5.append(row)
    return table5, transfer_imgs


def _error_budget(cfg, methods, scenes, fitdata, photos, table4, runner, out, cache, progress, log):
    """Where the error comes from: the span floor, and the fit with the TRUE camera, per object."""
    from ..methods import method_class

    budget = {}
    for obj in OBJECTS:
        fd = fitdata[obj]
        scene = scenes[obj]
        tr_true = build_transport(
            scene, cfg.n_directions, cfg.spp, cache=cache, progress=progress, bounces=cfg.model_bounces
        )
        prep_true = prepare_photo(tr_true, read_image(out / photos[obj]["jpeg"]))
        b_true = prep_true.pixels.mean(axis=1)
        entry = {
            "floor_registered": rms255(fd["b"], span_floor_image(fd["prep"].transport, fd["b"])),
            "floor_true_camera": rms255(b_true, span_floor_image(prep_true.transport, b_true)),
        }
        for label, name, params in methods:
            if label not in ORACLE_METHODS:
                continue
            lighting, status = runner.fit(
                f"{label} (true camera) on {obj}", method_class(name)(**params), prep_true.transport, b_true
            )
            registered = next((r[obj] for r in table4 if r["method"] == label), {})
            true_rms = None
            if lighting is not None:
                image = lighting.render(scene, quality=cfg.render_quality, bounces=cfg.model_bounces)
                true_rms = rms255(b_true, prep_true.transport.from_image(image))
            entry[label] = {"true_camera": true_rms, "registered": registered.get("rms255"), "status": status}
        budget[obj] = entry
        log(
            f"[photos] {obj}: best image in span(T) vs photo: {entry['floor_registered']:.2f} (registered camera), "
            f"{entry['floor_true_camera']:.2f} (true camera); "
            + ", ".join(
                f"{lab} {entry[lab]['registered'] or float('nan'):.2f} -> "
                f"{entry[lab]['true_camera'] or float('nan'):.2f}"
                for lab in ORACLE_METHODS
                if lab in entry
            )
        )
    return budget


def _fig13_data(cfg, fitdata, lightings, runner, log):
    """Fig. 13 right: RMS vs number of directional sources kept, on the chair2 photo."""
    from ..methods import method_class

    fd = fitdata[FIG13_OBJECT]
    sub = fd["prep"].transport
    ks = [k for k in cfg.fig13_ks if k <= sub.n_directions]
    fig13 = {"object": FIG13_OBJECT, "ks": ks}
    lighting_all, status = runner.fit(
        "paper (all sources)", method_class("paper")(max_sources=sub.n_directions), sub, fd["b"]
    )
    if lighting_all is None:
        fig13["status"] = status
    else:
        basis = PaperBasis(sub)
        rms_photo, rms_ref = [], []
        for k in ks:
            rec = basis.truncate(fd["b"], lighting_all, k).render_on_grid(fd["transport"])[fd["rows"]]
            rms_photo.append(rms255(fd["b"], rec))
            rms_ref.append(rms255(fd["ref"][fd["rows"]], rec))
        fig13.update(
            {
                "status": "ok",
                "rms255": rms_photo,
                "rms255_vs_lambertian_reference": rms_ref,
                "n_nonzero": int(lighting_all.n_sources),
                "fit_s": fit_seconds(lighting_all)[0],
            }
        )
        paper_100 = lightings["plain"].get("paper", {}).get(FIG13_OBJECT)
        if paper_100 is not None and 100 in ks:
            # consistency: keeping 100 must reproduce the Table-4 fit of the paper method (same solver, same image)
            rec100 = basis.truncate(fd["b"], lighting_all, 100).render_on_grid(fd["transport"])
            fig13["check_k100_vs_table4_rms255"] = rms255(paper_100.render_on_grid(fd["transport"]), rec100)
        log("[photos] fig 13 (chair2 photo): " + ", ".join(f"{k}:{r:.2f}" for k, r in zip(ks, rms_photo)))
    return fig13


# -- the experiment ------------------------------------------------------------------------------------------


def run_photo_experiments(out, *, quick=False, probes=None, cache=True, progress=True, log=print, bounces=1):
    """Synthesise photos of chair1, chair2 and couch and run the paper's real-data experiments on them.

    Parameters
    ----------
    out : path-like
        Output folder (created): ``report.md``, ``report.html``, ``results.json`` (every number),
        PNG figures, and per object ``photos/NAME/`` with ``photo.jpg``, ``POINTS.json`` (the
        clicks) and ``CAMERA.json`` (the registered camera) — the inputs of
        ``sparselight recover NAME photo.jpg --camera CAMERA.json``.
    quick : bool, default=False
        A smoke test: 64² photos, N = 300, Mitsuba at 64 spp; otherwise 128², N = 977, 1024 spp.
    probes : path-like, optional
        Folder holding interior.exr. Default: ``../shared/probes`` beside the repository when it
        exists, else the bundled 256×128 copy.
    cache : bool or path-like, default=True
        Transport cache (`build_transport`) and, in its subfolder ``mitsuba``, the Mitsuba renders
        (key: scene content hash, probe file hash and rotation, BSDF, bounces, spp, seed, variant).
        False: no cache.
    progress : bool, default=True
        Progress bars while ray tracing.
    log : callable, default=print
        Receives one line per step.
    bounces : int, default=1
        K surface interactions (DESIGN.md §9) of the fitting transports; the photos themselves are
        rendered with `BOUNCES` (interreflections are in them, as in real photographs).

    Returns
    -------
    dict
        The contents of ``results.json``: ``table4``, ``table4_robust``, ``table5`` (lists of
        dicts, one per method), ``fig13``, ``registration``, ``photos``, ``methods``, ``config``,
        ``paper`` (the paper's Tables 4–5), ``timings_s``.

    Raises
    ------
    ImportError
        When Mitsuba 3 is not installed (the photos cannot be synthesised without it).
    """
    from ..reference import mitsuba_variant
    from . import photos_report

    t_start = time.perf_counter()
    cfg = _Config.make(bool(quick), bounces)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    step = StepTimer()

    load_start = loadavg()
    with warnings.catch_warnings(record=True) as caught:  # the scalar fallback warns; say so in the log instead
        warnings.simplefilter("always")
        variant = mitsuba_variant()  # ImportError without Mitsuba: no photos can be made
    for w in caught:
        log(f"[photos] warning: {w.message}")
    log(
        f"[photos] {'quick' if cfg.quick else 'full'} run: {cfg.size}x{cfg.size}, N={cfg.n_directions}, spp {cfg.spp}, "
        f"Mitsuba {variant} {cfg.mitsuba_spp} spp, {BOUNCES} bounces, model {cfg.model_bounces} -> {out}"
    )
    env, probe_info = _load_probe(probes, log)
    folder = cache_folder(cache, "mitsuba")
    step("setup")

    # --- methods ---
    methods, method_info = available_methods(log, "photos")
    runner = FitRunner(log, "photos")

    scenes, glossy, lambert, cached = _shoot(cfg, env, probe_info, folder, log)
    step("mitsuba")

    photos, registration, shots, fitdata = _photographs(cfg, scenes, glossy, lambert, out, cache, progress, log)
    step("photos + registration + transports")

    table4, table4_robust, lightings, recs, weights = _table4(cfg, methods, fitdata, runner, log)
    step("table 4 (recovery)")

    table5, transfer_imgs = _table5(methods, fitdata, lightings, log, cfg.render_quality)
    step("table 5 (transfer)")

    budget = _error_budget(cfg, methods, scenes, fitdata, photos, table4, runner, out, cache, progress, log)
    step("error budget (true camera)")

    fig13 = _fig13_data(cfg, fitdata, lightings, runner, log)
    step("fig 13")

    figs = photos_report.write_figures(out, cfg, fitdata, shots, recs, transfer_imgs, weights, fig13)
    step("figures")

    results = {
        "config": {
            "quick": cfg.quick,
            "size": cfg.size,
            "n_directions": cfg.n_directions,
            "spp": cfg.spp,
            "mitsuba_spp": cfg.mitsuba_spp,
            "mitsuba_variant": variant,
            "bounces": BOUNCES,
            "model_bounces": cfg.model_bounces,
            "table_bsdf": TABLE_BSDF,
            "exposure_percentile": EXPOSURE_PERCENTILE,
            "exposure_target": EXPOSURE_TARGET,
            "shot_noise_var_per_unit": SHOT_NOISE,
            "read_noise_sigma": READ_NOISE,
            "jpeg_quality": JPEG_QUALITY,
            "click_sigma_px": CLICK_SIGMA_PX,
            "seed": SEED,
            "robust_loss": ROBUST_LOSS,
            "robust_iter": cfg.robust_iter,
            "gray": "mean of linear RGB",
            "all_renders_cached": bool(cached) and all(cached),
        },
        "probe": probe_info,
        "methods": method_info,
        "photos": photos,
        "registration": registration,
        "registration_tolerance": REGISTRATION_TOL,
        "table4": table4,
        "table4_robust": table4_robust,
        "table5": table5,
        "fig13": fig13,
        "error_budget": budget,
        "paper": {
            "table4": {k: {o: {"rms255": v[0], "run_s": v[1]} for o, v in d.items()} for k, d in PAPER_TABLE4.items()},
            "table5": {k: {"chair1->chair2": v[0], "chair2->chair1": v[1]} for k, v in PAPER_TABLE5.items()},
            "fig13_plateau": PAPER_FIG13_REAL_PLATEAU,
            "row_of_our_label": PAPER_ROW,
        },
        "figures": [p.name for p in figs],
    }
    step("results")
    results["machine"] = {"cpus": cpu_count(), "loadavg_start": load_start, "loadavg_end": loadavg()}
    results["timings_s"] = dict(step.steps)
    results["wall_s"] = time.perf_counter() - t_start
    photos_report.write_report(out, results, cfg)
    write_json(out / "results.json", results)
    log(f"[photos] report: {out / 'report.html'} ({results['wall_s']:.0f} s)")
    return results
