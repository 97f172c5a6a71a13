"""Recovery and transfer on scenes and probes sparselight was never developed on, against Mitsuba 3.

Every method's parameters were chosen on the builtin scenes and the five shared probes; this
benchmark draws new ones from a seed, so that nothing in it could have been tuned for:

- **Scenes**: a ground plane and three to five trimesh primitives (torus, box, leaning cylinder,
  capsule, cone, sphere) at random places, sizes and turns, each with a random gray or coloured
  albedo, seen by a camera at a random azimuth, elevation (25–60°), distance and field of view, at
  a random image size. They are written as OBJ meshes plus a scene file and read back with
  `load_scene`, the way a user's scene arrives. Scenes come in pairs: the lighting recovered from
  one scene's image is rendered on the other (transfer), both ways.
- **Probes**: every probe of ../shared/probes (else the bundled 256×128 copies) turned about z by a
  random azimuth, and synthetic skies (a gradient, a darker ground) with a 1°-radius sun at a
  random elevation (15–70°) and azimuth, so its direction is on no grid.
- **Truth**: Mitsuba 3 path tracing the scene's triangles under the probe, direct light only
  (the image model of the paper, Eq. 1), ``--mitsuba-spp`` samples, RGB. ``--bounces 8`` adds
  interreflections; ``--model-bounces K [K ...]`` fits and renders with K-bounce transports
  (`build_transport`'s ``bounces``), one set of rows per K, so that ``--bounces 8 --model-bounces
  1 8`` shows what modelling them gains. The printed "true light" column, the probe itself
  rendered by sparselight (the paper's N = 977 directions, K bounces), is the floor of the model.
- **Methods**: ``sh``, ``paper`` and ``sparse`` with their defaults, and ``sparse`` with λ by
  cross-validation (``lambda_rule="cv"``, column "sparse cv"), each on its default grid as
  'recover' fits it (`Method.default_directions`: 977 for ``sh`` and ``paper``, 1500 for
  ``sparse``) unless ``--directions`` sets one N for all, 2×2 sub-pixels.
  Recovered lightings are rendered by `sparselight.render` (`Lighting.render`, default quality), not
  through the fitting grid; the "true light" column alone is the grid's image, the model's floor.

Printed: per scene pair and probe, recovery RMS on the image's own scene and transfer RMS on the
other (DESIGN.md §1: 255 = the truth's maximum over geometry pixels), each method and the true
light (the probe integrated into the 977 cells, rendered by sparselight on both scenes); the means;
and for probes with a sun (`bench_sparse.find_sun`) the angle between the sun and the strongest
recovered source (issue #8's measure), and between the sun and the nearest source of at least half
the strongest's irradiance: a probe can hold a second light as strong as its "sun" (the interior
probe's two lamps), which the first measure then reports as a miss. ``--figures DIR`` also writes a
truth/recovery panel per transfer.

    python benchmarks/bench_unseen.py [--pairs 2] [--seed 2026] [--directions N] [--mitsuba-spp 1024]
        [--bounces 1] [--model-bounces 1 [K ...]] [--probes DIR] [--figures DIR]
"""

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).parent))
from _shared import SHARED_PROBES, probes  # noqa: E402
from bench_sparse import angle_deg, find_sun  # noqa: E402

from sparselight.envmap import envmap_to_weights, rotate_envmap  # noqa: E402
from sparselight.lighting import Lighting  # noqa: E402
from sparselight.metrics import rms255  # noqa: E402
from sparselight.methods import get_method  # noqa: E402
from sparselight.reference import render_mitsuba  # noqa: E402
from sparselight.scene import load_scene  # noqa: E402
from sparselight.sphere import equirect_directions  # noqa: E402
from sparselight.transport import PAPER_DIRECTIONS, build_transport  # noqa: E402

# column -> (method, hyper-parameters); "sparse cv" is sparse with its other λ rule
METHODS = {
    "sh": ("sh", {}),
    "paper": ("paper", {}),
    "sparse": ("sparse", {}),
    "sparse cv": ("sparse", {"lambda_rule": "cv"}),
}
COLUMNS = tuple(METHODS) + ("true light",)  # the probe itself on the fitting grid: the model's floor
SUN_COLUMNS = ("paper", "sparse", "sparse cv")
SPP = 4  # sub-pixel samples of the fitting transport


def _primitive(rng):
    """One closed primitive standing on z = 0, its footprint within ~0.6 of the origin: (mesh, kind)."""
    kind = rng.choice(["torus", "box", "cylinder", "capsule", "cone", "sphere"])
    if kind == "torus":
        r = rng.uniform(0.35, 0.6)
        mesh = trimesh.creation.torus(major_radius=r, minor_radius=rng.uniform(0.08, 0.2) * r / 0.4)
        mesh.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0.0, 1.4), [1, 0, 0]))
    elif kind == "box":
        mesh = trimesh.creation.box(extents=rng.uniform([0.3, 0.3, 0.3], [0.9, 0.9, 1.6]))
    elif kind == "cylinder":
        mesh = trimesh.creation.cylinder(radius=rng.uniform(0.06, 0.2), height=rng.uniform(1.0, 2.0))
        mesh.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0.0, 0.5), [1, 0, 0]))
    elif kind == "capsule":
        mesh = trimesh.creation.capsule(height=rng.uniform(0.3, 1.0), radius=rng.uniform(0.15, 0.35))
    elif kind == "cone":
        mesh = trimesh.creation.cone(radius=rng.uniform(0.2, 0.5), height=rng.uniform(0.5, 1.5))
    else:
        mesh = trimesh.creation.icosphere(subdivisions=3, radius=rng.uniform(0.2, 0.5))
    mesh.apply_transform(trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1]))
    # Stand it on the ground; a random lift makes some float (shadows detached from the object).
    mesh.apply_translation([0.0, 0.0, -mesh.bounds[0, 2] + (rng.uniform(0.2, 0.8) if rng.random() < 0.2 else 0.0)])
    return mesh, str(kind)


def sun_angles(lighting, sun):
    """Degrees from the sun direction (3,) to the strongest source, and to the nearest with ≥ ½ its irradiance."""
    power = lighting.irradiance.mean(axis=1)
    strong = lighting.directions[power >= 0.5 * power.max()]
    return angle_deg(lighting.directions[np.argmax(power)], sun), min(angle_deg(d, sun) for d in strong)


def random_scene(rng, folder, name):
    """Write a random scene (OBJ meshes + scene file) into ``folder``; return the scene file's path."""
    objects = []
    for i in range(int(rng.integers(3, 6))):
        mesh, kind = _primitive(rng)
        radius, angle = rng.uniform(0.0, 1.8), rng.uniform(0, 2 * np.pi)
        mesh.apply_translation([radius * np.cos(angle), radius * np.sin(angle), 0.0])
        mesh.export(folder / f"{name}_{i}_{kind}.obj")
        albedo = float(rng.uniform(0.4, 0.9)) if rng.random() < 0.5 else rng.uniform(0.3, 0.9, 3).round(3).tolist()
        objects.append({"mesh": f"{name}_{i}_{kind}.obj", "albedo": albedo})
    objects.append({"builtin": "ground", "size": 30.0, "albedo": float(rng.uniform(0.5, 0.85))})
    azimuth, elevation = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(25, 60))
    distance = rng.uniform(6.0, 8.0)
    eye = distance * np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    width = 128
    height = int(rng.choice([96, 112, 128]))
    camera = {
        "eye": eye.round(4).tolist(),
        "target": [0.0, 0.0, 0.4],
        "up": [0, 0, 1],
        "fov_y": float(rng.uniform(38, 50)),
        "width": width,
        "height": height,
    }
    path = folder / f"{name}.json"
    path.write_text(json.dumps({"camera": camera, "objects": objects}, indent=1))
    return path


def sun_sky(rng, width=1024):
    """A synthetic sky probe (H, W, 3) with a 1°-radius sun at a random direction: (name, envmap)."""
    height = width // 2
    dirs = equirect_directions(width, height)
    z = dirs[..., 2:]
    env = np.where(z > 0, np.array([0.35, 0.5, 0.9]) * (0.3 + 0.7 * z), np.array([0.12, 0.1, 0.08]))
    elevation, azimuth = np.radians(rng.uniform(15, 70)), rng.uniform(0, 2 * np.pi)
    sun = np.array([np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)])
    disc = dirs @ sun > np.cos(np.radians(1.0))
    # Sun radiance so that its irradiance is ~4× the sky's on a horizontal plane (a clear day).
    sky_irradiance = 0.35 * np.pi * 0.65
    env[disc] = 4.0 * sky_irradiance / (np.pi * np.radians(1.0) ** 2) * np.array([1.0, 0.95, 0.85])
    return f"sun-sky el {np.degrees(elevation):.0f}°", env.astype(np.float32)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--pairs", type=int, default=2, help="scene pairs (each scene is fitted and is the other's transfer target)"
    )
    ap.add_argument("--skies", type=int, default=2, help="synthetic sun-sky probes")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--directions", type=int, help="one grid N for every method (default: each method's, as 'recover')")
    ap.add_argument("--mitsuba-spp", type=int, default=1024, help="a power of 4 (ldsampler)")
    ap.add_argument(
        "--bounces", type=int, default=1, help="Mitsuba light bounces (1: direct light, the methods' model)"
    )
    ap.add_argument(
        "--model-bounces",
        type=int,
        nargs="+",
        default=[1],
        metavar="K",
        help="bounces of the fitting (and rendering) transports, one set of rows per K (default 1)",
    )
    ap.add_argument("--probes", type=Path, default=SHARED_PROBES)
    ap.add_argument("--cache", default=os.environ.get("SPARSELIGHT_CACHE_DIR") or True)
    ap.add_argument("--figures", type=Path, help="write a transfer panel per case here")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    real, where = probes(args.probes)
    probe_list = [
        (f"{n} turned {a:.0f}°", rotate_envmap(env, a)) for (n, env), a in zip(real, rng.uniform(0, 360, len(real)))
    ]
    probe_list += [sun_sky(rng) for _ in range(args.skies)]
    if args.figures:
        from sparselight.plot import save_panels

        args.figures.mkdir(parents=True, exist_ok=True)
    grids = {
        m: args.directions or get_method(name, **params).default_directions for m, (name, params) in METHODS.items()
    }
    floor_grid = args.directions or PAPER_DIRECTIONS  # the grid of the "true light" column
    n_text = ", ".join(f"{m} {n}" for m, n in grids.items())
    print(
        f"# Unseen scenes and probes against Mitsuba: seed {args.seed}, N: {n_text}, true light {floor_grid}, "
        f"Mitsuba {args.mitsuba_spp} spp and {args.bounces} bounce(s), {where}, {args.skies} synthetic skies\n"
    )
    with tempfile.TemporaryDirectory() as tmp:
        names = [f"s{i}" for i in range(2 * args.pairs)]
        scenes = [load_scene(random_scene(rng, Path(tmp), name)) for name in names]
        for name, sc in zip(names, scenes):
            kinds = ", ".join(o.name.split("_")[-1] for o in sc.objects[:-1])
            print(f"scene {name}: {sc.camera.width}×{sc.camera.height}, {kinds}")
        models = {  # K -> N -> a transport per scene
            k: {
                n: [build_transport(sc, n, SPP, cache=args.cache, bounces=k) for sc in scenes]
                for n in sorted({*grids.values(), floor_grid})
            }
            for k in args.model_bounces
        }
        print(
            f"\n{'pair':<9} {'probe':<32} {'K':>2} "
            + " ".join(f"{m + ' rec/transfer':>20}" for m in COLUMNS)
            + f" {'sun angle (°) paper  sparse  sparse cv':>40}"
        )
        rows, angles = {k: [] for k in models}, {k: [] for k in models}
        for p in range(args.pairs):
            for probe, env in probe_list:
                sun = find_sun(env)
                truths = [
                    render_mitsuba(scenes[i], envmap=env, spp=args.mitsuba_spp, bounces=args.bounces)
                    for i in (2 * p, 2 * p + 1)
                ]
                for (a, b), k in ((ab, k) for ab in ((0, 1), (1, 0)) for k in models):
                    row, case_angles, panels = {}, {}, []
                    for m, (name, params) in METHODS.items():
                        ta, tb = models[k][grids[m]][2 * p + a], models[k][grids[m]][2 * p + b]
                        lighting = get_method(name, **params).fit(ta, ta.from_image(truths[a]))
                        # images of the lighting (DESIGN.md §9), with the model's K bounces
                        on_b = tb.from_image(lighting.render(tb, bounces=k))
                        on_a = ta.from_image(lighting.render(ta, bounces=k))
                        row[m] = (rms255(ta.from_image(truths[a]), on_a), rms255(tb.from_image(truths[b]), on_b))
                        panels.append((m, tb.to_image(on_b), row[m][1]))
                        if sun is not None and m != "sh" and lighting.n_sources:
                            case_angles[m] = sun_angles(lighting, sun[0])
                    ta, tb = models[k][floor_grid][2 * p + a], models[k][floor_grid][2 * p + b]
                    probe_light = Lighting.from_weights(ta, envmap_to_weights(env, ta.omega))
                    row["true light"] = (
                        rms255(ta.from_image(truths[a]), probe_light.render_on_grid(ta)),
                        rms255(tb.from_image(truths[b]), probe_light.render_on_grid(tb)),
                    )
                    rows[k].append(row)
                    if case_angles:
                        angles[k].append(case_angles)
                    label = f"{names[2 * p + a]}→{names[2 * p + b]}"
                    sun_text = (
                        "  ".join("{:.1f} ({:.1f})".format(*case_angles.get(m, (np.nan, np.nan))) for m in SUN_COLUMNS)
                        if case_angles
                        else "no sun"
                    )
                    print(
                        f"{label:<9} {probe:<32} {k:>2} "
                        + " ".join(f"{row[m][0]:9.2f} / {row[m][1]:8.2f}" for m in COLUMNS)
                        + f" {sun_text:>40}",
                        flush=True,
                    )
                    if args.figures:
                        stem = f"{label.replace('→', '_to_')}_{probe.split()[0]}_K{k}_{len(rows[k])}"
                        save_panels(
                            args.figures / f"{stem}.png", truths[b], panels, title=f"transfer {label}, {probe}, K = {k}"
                        )
    for k in models:
        print(
            f"\n{'mean, fitting transport K = ' + str(k):<45} "
            + " ".join(
                f"{np.mean([r[m][0] for r in rows[k]]):9.2f} / {np.mean([r[m][1] for r in rows[k]]):8.2f}"
                for m in COLUMNS
            )
        )
        for m in ("sparse", "sparse cv"):
            ratio = np.mean([r[m][1] for r in rows[k]]) / np.mean([r["paper"][1] for r in rows[k]])
            print(
                f"{m} / paper mean transfer RMS: {ratio:.2f}; {m} recovery no worse than paper's in "
                f"{sum(r[m][0] <= r['paper'][0] for r in rows[k])} of {len(rows[k])} cases"
            )
        if angles[k]:
            print("sun angle (°), strongest source (nearest strong source):")
            for m in SUN_COLUMNS:
                v = np.array([c[m] for c in angles[k] if m in c])
                print(
                    f"  {m}: median {np.median(v[:, 0]):.2f} ({np.median(v[:, 1]):.2f}), max {v[:, 0].max():.2f} "
                    f"({v[:, 1].max():.2f}), "
                    f"under 2° in {int((v[:, 0] < 2).sum())} ({int((v[:, 1] < 2).sum())}) of {len(v)}"
                )


if __name__ == "__main__":
    main()
