"""Objects without cast shadows: is one directional light recovered as a source, in the right direction?

A sphere and a smooth blob (a sphere with low-frequency bumps), slightly glossy (Mitsuba
``roughplastic``: GGX α = 0.2, diffuse reflectance 0.8, interface IOR 1.49 — a ~4% specular
lobe), are each rendered by Mitsuba 3 under one directional light (irradiance π) plus a weak
constant sky (radiance 0.05: 4.8% of the horizontal irradiance), for 26 light directions over the
hemisphere: 20 on a Fibonacci spiral between 10° and 80° elevation, 2 next to the view direction,
4 grazing at 5°. Each render gets sensor noise (shot + read, seeded), is exposed to 0.9 of full
scale and written as a 16-bit linear PNG, then read back through ``sparselight recover SCENE
IMAGE.png --linear --json`` as a user would (in-process `sparselight.cli.main`). Printed per
method: the median and worst angle between the light and the dominant direction of the whole
recovered lighting (`Lighting.dominant_direction`), the median share of the horizontal
irradiance in the sources within 5° of it, and the median and worst angle between the light and
the strongest recovered source. The row "truth" scores the rendered lighting itself (sun and
sky): its dominant direction leans from the sun toward the zenith by the sky's moment, up to
2.8° near the horizon, and its share is the sun's part of the horizontal irradiance, 0.64 for
the grazing lights. The reference is Lambertian least squares on the lit pixels with the true
normals (I_p = b·n_p, direction b/‖b‖). For `sparse`, a last line counts the clusters its
step 5 tried to merge and the growth of the residual (in σ̂²) that kept them or merged them.
A fit that raises (a solve missing its KKT guard) is listed and scored as a failure: 180°, share 0.

The cast-shadow half (``--cast``) runs the same lights (every third) on the builtin teacup and
table-chairs with their own (Lambertian) materials, where shadows carry the direction.

    python benchmarks/bench_convex.py [--size 128] [--directions 1000] [--mitsuba-spp 256]
        [--methods sparse,nnl,...] [--cast]
"""

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from sparselight.camera import Camera
from sparselight.cli import main as cli_main
from sparselight.experiments._common import cache_folder, cached_render
from sparselight.io import write_image
from sparselight.lighting import Lighting
from sparselight.scene import Scene, SceneObject, builtin_scene
from sparselight.scenes.primitives import sphere
from sparselight.sphere import fibonacci_hemisphere
from sparselight.transport._embree import primary_samples

SUN_IRRADIANCE = np.pi  # W = π: a white Lambertian surface facing the light has radiance ρ
SKY_RADIANCE = 0.05  # constant sky: π·0.05 of horizontal irradiance, 4.8% of the total
ALBEDO = 0.8
GLOSS = {
    "type": "roughplastic",
    "distribution": "ggx",
    "alpha": 0.2,
    "int_ior": 1.49,
    "diffuse_reflectance": {"type": "rgb", "value": [ALBEDO] * 3},
}
READ_NOISE, SHOT_NOISE = 2e-3, 2e-4  # σ² = SHOT·v + READ² on the exposed linear value v ∈ [0, 1]
EXPOSURE_TARGET = 0.9
VIEW_ELEVATION_DEG, VIEW_AZIMUTH_DEG = 30.0, 270.0  # the camera looks from −y, 30° up
METHODS = ("sh", "nnl", "haar", "paper", "sparse")
RENDER_VERSION = "bench_convex/1"


def _unit(elev_deg, az_deg):
    e, a = np.radians(elev_deg), np.radians(az_deg)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


def light_directions():
    """The 26 test lights: Fibonacci 10°–80°, two beside the view direction, four grazing (5°)."""
    omega, _ = fibonacci_hemisphere(60)
    elev = np.degrees(np.arcsin(omega[:, 2]))
    spiral = omega[(elev >= 10) & (elev <= 80)]
    spiral = spiral[np.linspace(0, len(spiral) - 1, 20).round().astype(int)]
    near_view = [
        _unit(VIEW_ELEVATION_DEG + 4, VIEW_AZIMUTH_DEG + 3),
        _unit(VIEW_ELEVATION_DEG - 3, VIEW_AZIMUTH_DEG - 4),
    ]
    grazing = [_unit(5.0, az) for az in (20.0, 110.0, 200.0, 300.0)]
    return np.vstack([spiral, near_view, grazing])


def blob_mesh():
    """A unit-radius sphere with low-frequency bumps, centred at z = 1.

    r(ω) = 1 + 0.08 (ω_x ω_y + 0.7 ω_z² − 0.4 ω_x).
    """
    m = trimesh.creation.icosphere(subdivisions=4)
    v = m.vertices / np.linalg.norm(m.vertices, axis=1, keepdims=True)
    r = 1.0 + 0.08 * (v[:, 0] * v[:, 1] + 0.7 * v[:, 2] ** 2 - 0.4 * v[:, 0])
    return trimesh.Trimesh(v * r[:, None] + [0.0, 0.0, 1.0], m.faces, process=False)


def convex_scenes(size):
    eye = [0.0, 0.0, 1.0] + 6.0 * _unit(VIEW_ELEVATION_DEG, VIEW_AZIMUTH_DEG)
    cam = Camera.look_at(eye, [0.0, 0.0, 1.0], fov_y=24.0, width=size, height=size)
    return {
        "sphere": Scene(
            [SceneObject("sphere", sphere([0.0, 0.0, 1.0], 1.0, subdivisions=5), np.full(3, ALBEDO))], cam, "sphere"
        ),
        "blob": Scene([SceneObject("blob", blob_mesh(), np.full(3, ALBEDO))], cam, "blob"),
    }


def mitsuba_render(scene, omega, spp, glossy, folder):
    """Mitsuba render (H, W, 3) of the scene under the sun at ``omega`` plus the sky; cached by content."""
    import hashlib

    from sparselight.reference import _mi, _render_dict, mitsuba_scene_dict

    sky = np.full((64, 128, 3), SKY_RADIANCE, dtype=np.float32)
    key = hashlib.sha256(
        f"{RENDER_VERSION} {scene.content_hash} {np.round(omega, 12).tolist()} {spp} {glossy}".encode()
    ).hexdigest()[:32]
    path = folder / f"convex-{key}.npy" if folder is not None else None

    def render():
        mi = _mi()
        doc = mitsuba_scene_dict(scene, envmap=sky, sources=[(omega, np.full(3, SUN_IRRADIANCE))], bounces=1, spp=spp)
        if glossy:
            for i in range(len(scene.objects)):
                doc[f"object_{i:03d}"].set_bsdf(mi.load_dict(GLOSS))
        return _render_dict(doc, spp, 0)[..., :3]

    return cached_render(path, (scene.camera.height, scene.camera.width, 3), render, "bench_convex render")[0]


def develop(radiance, rng):
    """Exposure (99.9th percentile → 0.9), shot + read noise, clipping: linear values in [0, 1]."""
    v = np.asarray(radiance, dtype=np.float64)
    v = v * EXPOSURE_TARGET / max(float(np.percentile(v[v > 0], 99.9)), 1e-30)
    noisy = v + rng.standard_normal(v.shape) * np.sqrt(SHOT_NOISE * np.clip(v, 0, None) + READ_NOISE**2)
    return np.clip(noisy, 0.0, 1.0)


def angle_deg(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def lambertian_reference(scene, image):
    """Light direction by least squares I_p = b·n_p over the lit pixels (true normals, 1 sample per pixel).

    No intercept: where the lit region is a thin crescent its normals barely vary, and an ambient
    term a trades off against b (measured: 12–44° off for lights away from the view).
    """
    _, pixel_index, _, samples = primary_samples(scene, 1)
    n = samples["normal"].astype(np.float64)
    intensity = image.reshape(-1, image.shape[-1]).mean(axis=1)[pixel_index]
    lit = intensity > 0.05 * intensity.max()  # well above the noise floor (read noise ≈ 0.2% of full scale)
    b, *_ = np.linalg.lstsq(n[lit], intensity[lit], rcond=None)
    return b


def recover(scene_file, png, method, directions):
    """``sparselight recover SCENE PNG --linear --method M --json``: the summary it prints; the lighting's params.

    (None, message) when the fit raises RuntimeError (a solve that misses its KKT guard): the
    user gets no lighting, and the image is scored as a failure.
    """
    out = io.StringIO()
    with (
        tempfile.TemporaryDirectory() as tmp,
        contextlib.redirect_stdout(out),
        contextlib.redirect_stderr(io.StringIO()),
    ):
        try:
            rc = cli_main(
                [
                    "recover",
                    str(scene_file),
                    str(png),
                    "--linear",
                    "--method",
                    method,
                    "--json",
                    "--directions",
                    str(directions),
                    "--out",
                    str(Path(tmp) / "light.json"),
                ]
            )
        except RuntimeError as exc:
            return None, str(exc)
        if rc not in (0, None):
            raise RuntimeError(f"recover exited {rc}")
        params = json.loads((Path(tmp) / "light.json").read_text())["params"]
    return json.loads(out.getvalue()), params


def true_lighting(omega):
    """The rendered lighting as a `Lighting`: the sun, and the sky as constant SH radiance (its upper half counts)."""
    sh = np.zeros((3, 9))
    sh[:, 0] = SKY_RADIANCE * np.sqrt(4.0 * np.pi)  # Y_00 = 1/√(4π)
    return Lighting(sh, omega[None], np.full((1, 3), SUN_IRRADIANCE))


def _score(row, dom, source, omega):
    """Append the dominant direction's angle to ω and share, and the strongest source's angle (180° when none)."""
    row["angle"].append(angle_deg(dom["direction"], omega) if dom else 180.0)
    row["share"].append(dom["share"] if dom else 0.0)
    row["source"].append(angle_deg(source, omega) if source is not None else 180.0)


def run(scenes, lights, args, folder, glossy, label):
    rows = {m: {"angle": [], "share": [], "source": [], "merged": [], "failed": []} for m in args.methods}
    ref_angles, truth = [], {"angle": [], "share": [], "source": []}
    rng = np.random.default_rng(20)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for name, scene in scenes.items():
            scene_file = scene.export(Path(tmp) / name)  # a scene file, as a user hands it to recover
            for i, omega in enumerate(lights):
                img = develop(mitsuba_render(scene, omega, args.mitsuba_spp, glossy, folder), rng)
                png = Path(tmp) / f"{name}_{i:02d}.png"
                write_image(png, img, bits=16, srgb=False)
                if glossy:
                    ref_angles.append(angle_deg(lambertian_reference(scene, img), omega))
                dom = true_lighting(omega).dominant_direction()
                _score(truth, dom, omega, omega)
                for m in args.methods:
                    summary, params = recover(scene_file, png, m, args.directions)
                    if summary is None:  # scored as no light found
                        rows[m]["failed"].append((len(rows[m]["angle"]), f"{name} light {i}: {params}"))
                        _score(rows[m], None, None, omega)
                        continue
                    strongest = summary.get("strongest_source")
                    _score(rows[m], summary["dominant_direction"], strongest and strongest["direction"], omega)
                    rows[m]["merged"] += params.get("merged", [])
    n = len(lights) * len(scenes)
    print(f"\n## {label}: {n} images ({', '.join(scenes)}), {time.perf_counter() - t0:.0f} s")
    print(
        f"{'method':<10} {'median °':>9} {'worst °':>8} {'share (median)':>15} {'share ≥ 0.8':>12}"
        f" {'source median °':>16} {'source worst °':>15}"
    )
    if ref_angles:
        print(f"{'LS ref':<10} {np.median(ref_angles):9.2f} {np.max(ref_angles):8.2f} {'—':>15} {'—':>12}")
    for m, row in [("truth", truth)] + [(m, rows[m]) for m in args.methods]:
        a, s, src = (np.array(row[k]) for k in ("angle", "share", "source"))
        print(
            f"{m:<10} {np.median(a):9.2f} {a.max():8.2f} {np.median(s):15.2f} {int(np.sum(s >= 0.8)):>7} of {n}"
            f" {np.median(src):16.2f} {src.max():15.2f}"
        )
    for m in args.methods:
        for _, failure in rows[m]["failed"]:
            print(f"{m} failed (scored 180°, share 0): {failure}")
        if rows[m]["failed"]:
            fitted = np.setdiff1d(np.arange(n), [k for k, _ in rows[m]["failed"]])
            a, src = (np.array(rows[m][k])[fitted] for k in ("angle", "source"))
            print(f"{m}: worst over the {len(fitted)} images fitted: {a.max():.2f}°, source {src.max():.2f}°")
        if rows[m]["merged"]:  # sparse's step 5: growth of the residual by each merge tried, in σ̂²
            inc = np.array([r["rss_increase_sigma2"] for r in rows[m]["merged"]])
            ok = np.array([r["accepted"] for r in rows[m]["merged"]])
            kept = f"{ok.sum()} merged (growth ≤ {inc[ok].max():.1f} σ̂²)" if ok.any() else "none merged"
            apart = f", {(~ok).sum()} kept apart (growth ≥ {inc[~ok].min():.1f} σ̂²)" if (~ok).any() else ""
            print(f"{m}: clusters tried {len(ok)}: {kept}{apart}")
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--directions", type=int, default=1000)
    ap.add_argument("--mitsuba-spp", type=int, default=256, help="a power of 4 (ldsampler)")
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--cast", action="store_true", help="also the cast-shadow half (teacup, table-chairs)")
    ap.add_argument("--cache", default=os.environ.get("SPARSELIGHT_CACHE_DIR") or True)
    args = ap.parse_args()
    args.methods = [m for m in args.methods.split(",") if m]
    folder = cache_folder(args.cache, "mitsuba")
    lights = light_directions()
    print(
        f"# bench_convex: {args.size}², N = {args.directions}, Mitsuba {args.mitsuba_spp} spp, {len(lights)} lights, "
        f"load {os.getloadavg()[0]:.2f}"
    )
    run(convex_scenes(args.size), lights, args, folder, True, "objects without cast shadows (glossy)")
    if args.cast:
        cast = {n: builtin_scene(n, args.size, args.size) for n in ("teacup", "table-chairs")}
        run(cast, lights[::3], args, folder, False, "cast shadows (builtin scenes, Lambertian)")


if __name__ == "__main__":
    sys.exit(main())
