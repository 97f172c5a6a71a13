"""Agreement of `sparselight.render.render_lighting` with Mitsuba 3 rendering the same Lighting, and its cost.

For each builtin scene (teacup, table-chairs, chair1, couch, flagpole; 128² by default) and each
lighting — a synthetic sun plus a degree-2 sky, and the lightings that ``sparse`` (or each of
``--methods``) recovers (on its default grid as 'recover' fits it, spp 4) from Mitsuba images of the
scene under bundled probes — the lighting is rendered

- by us, `render_lighting` at each quality preset (and any ``--configs SPP:EDGE:RAYS``), with
  ``--seeds`` seeds: the RMS of seed 0 against the reference, the noise (RMS over pixels of the
  standard deviation over seeds) and the time (best of the seeds' renders);
- through the fitting grid, `Lighting.render_on_grid` on the paper's N = 977, spp 4 (what every
  image of a lighting was before DESIGN.md §9), for comparison;
- by Mitsuba (`sparselight.reference.render_mitsuba_lighting`: sources as ``directional``
  emitters, the SH part as an envmap; direct light, ``ldsampler``), two seeds of ``--mitsuba-spp``
  each, whose mean is the reference; its noise (of the mean) is RMS(seed 0 − seed 1)/2.

With ``--bounces K`` both renderers carry up to K − 1 diffuse interreflections (Mitsuba's
``max_depth`` K + 1; ours `render_lighting(..., bounces=K)` with each configuration's final-gather
rays, the fourth field of ``--configs SPP:EDGE:RAYS:GATHER``, 64 if left out).

RMS is DESIGN.md §1's, on the scale where the reference's maximum over the geometry pixels (those
some camera ray of 64 per pixel hits) is 255, over all three channels. ``--time-size 512`` also
times each preset at 512² (best of ``--repeat``). Mitsuba renders, fitting images and recovered
lightings are cached under ``--cache``. The machine's load average is printed before and after:
timings on a shared machine are best-of, and comparable only within one run. Run::

    python benchmarks/bench_render.py --cache /tmp/bench_render [--json out.json]
    python benchmarks/bench_render.py --quick            # one scene, 64², 1024 Mitsuba spp
    python benchmarks/bench_render.py --time-only        # the presets' times only, no Mitsuba reference
    python benchmarks/bench_render.py --size 64 --scenes table-chairs --probes --time-size 0 \
        --mitsuba-spp 1024 --seeds 3 --bounces 3 --configs 16:256:512:64 16:256:512:1024

Measured: see `sparselight.render.QUALITY` and the README (the table there is this script's output).
"""

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from sparselight import reference
from sparselight.envmap import bundled_probe
from sparselight.lighting import Lighting
from sparselight.methods import get_method
from sparselight.metrics import rms255
from sparselight.render import QUALITY, render_lighting
from sparselight.scene import builtin_scene
from sparselight.sphere import real_sh
from sparselight.transport import DEFAULT_SPP, PAPER_DIRECTIONS, build_transport, object_coverage

SCENES = ("teacup", "table-chairs", "chair1", "couch", "flagpole")
PROBES = ("pedestrian_overpass", "royal_esplanade")  # a sunny probe and a soft one
FIT_SPP = 256  # Mitsuba samples per pixel of the images the lightings are recovered from


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def load():
    return "load average {:.2f} {:.2f} {:.2f} (1, 5, 15 min) on {} cores".format(*os.getloadavg(), os.cpu_count())


def sun_and_sky():
    """A sun at 50° elevation plus a bluish sky brighter at the zenith (SH degree 2, positive on H⁺), RGB."""
    sun = np.array(
        [
            np.cos(np.radians(50)) * np.cos(np.radians(30)),
            np.cos(np.radians(50)) * np.sin(np.radians(30)),
            np.sin(np.radians(50)),
        ]
    )
    # radiance (0.5 + 0.4 z + 0.1 x) × colour, projected on real SH by least squares at dense directions
    rng = np.random.default_rng(0)
    w = rng.normal(size=(4000, 3))
    w /= np.linalg.norm(w, axis=1, keepdims=True)
    Y = real_sh(2, w)
    profile = np.linalg.lstsq(Y, 0.5 + 0.4 * w[:, 2] + 0.1 * w[:, 0], rcond=None)[0]
    sky = np.outer([0.6, 0.75, 1.0], profile)
    return Lighting(sky, sun[None], [[3.0, 2.8, 2.5]], method="sun+sky")


def _key(*parts):
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:24]


def _cached(path, make):
    """An array from ``path`` (.npy) if there, else ``make()`` saved there; path None: no cache."""
    if path is not None and path.exists():
        return np.load(path)
    value = make()
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, value)
    return value


def mitsuba_lighting(scene, lighting, spp, seed, cache, bounces=1):
    parts = ("lighting", scene.content_hash, lighting.to_dict(), spp, seed, reference.mitsuba_variant())
    key = _key(*parts, *([bounces] if bounces > 1 else []))
    path = Path(cache) / "mitsuba" / f"{key}.npy" if cache else None
    return _cached(
        path, lambda: reference.render_mitsuba_lighting(scene, lighting, spp=spp, seed=seed, bounces=bounces)
    )


def recovered(scene, probe, cache, method="sparse"):
    """``method`` on its default grid, fitted to a Mitsuba image of ``scene`` under the bundled ``probe``."""
    env = bundled_probe(probe)
    env_hash = hashlib.sha256(env.tobytes()).hexdigest()
    key = _key("fit", scene.content_hash, probe, env_hash, FIT_SPP, reference.mitsuba_variant())
    fitter = get_method(method)
    light_path = Path(cache) / "lightings" / f"{key}-{method}-{fitter.default_directions}.json" if cache else None
    if light_path is not None and light_path.exists():
        return Lighting.load(light_path)
    image = _cached(
        Path(cache) / "mitsuba" / f"{key}.npy" if cache else None,
        lambda: reference.render_mitsuba(scene, envmap=env, spp=FIT_SPP, seed=0),
    )
    tr = build_transport(scene, fitter.default_directions, DEFAULT_SPP, cache=cache or False)
    lighting = fitter.fit(tr, tr.from_image(image))
    if light_path is not None:
        light_path.parent.mkdir(parents=True, exist_ok=True)
        lighting.save(light_path)
    return lighting


def configs(names, presets=None):
    """{label: (spp, edge_spp, rays, bounce_rays)}: the presets (or those named), then any SPP:EDGE:RAYS[:GATHER]."""
    out = {
        name: (q["spp"], q["edge_spp"], q["rays"], q["bounce_rays"])
        for name, q in QUALITY.items()
        if presets is None or name in presets
    }
    for c in names or ():
        out[c] = (tuple(int(v) for v in c.split(":")) + (64,))[:4]
    return out


def ours(scene, lighting, cfg, seeds, bounces=1):
    """Renders for each seed, and the best wall and CPU seconds, the preset table temporarily holding ``cfg``."""
    QUALITY["_bench"] = dict(zip(("spp", "edge_spp", "rays", "bounce_rays"), cfg))
    try:
        images, times = [], []
        for seed in range(seeds):
            t0, c0 = time.perf_counter(), time.process_time()
            images.append(render_lighting(scene, lighting, quality="_bench", seed=seed, bounces=bounces))
            times.append((time.perf_counter() - t0, time.process_time() - c0))
    finally:
        del QUALITY["_bench"]
    return np.array(images), min(t for t, _ in times), min(c for _, c in times)


def tables(rows, cfgs, timing, args):
    """Print the agreement table, one row per case, and the summary per configuration."""
    labels = list(cfgs)
    print(
        f"\nRMS (255 scale) against Mitsuba ({args.mitsuba_spp} spp × 2 seeds), {args.size}², seed 0 of ours, "
        f"bounces {args.bounces}"
    )
    head = f"{'scene':<13} {'lighting':<28} {'grid':>6} " + " ".join(f"{lab:>9}" for lab in labels)
    head += f" {'mi noise':>9}"
    print(head + "\n" + "-" * len(head))

    def line(first, grid, cells, noise=""):
        print(f"{first:<42} {grid:6.2f} " + " ".join(f"{c:9.2f}" for c in cells) + noise)

    for r in rows:
        line(
            f"{r['scene']:<13} {r['lighting']}",
            r["grid"],
            [r[lab]["rms"] for lab in labels],
            f" {r['mitsuba_noise']:9.2f}",
        )
    for what, f in (("mean", np.mean), ("max", np.max)):
        line(what, f([r["grid"] for r in rows]), [f([r[lab]["rms"] for r in rows]) for lab in labels])
    print(
        f"\nper configuration, mean (max) over the {len(rows)} cases; noise = RMS of the std over {args.seeds} seeds;"
    )
    print("net = sqrt(RMS² − reference noise²), the error against a converged reference; times best of the seeds")
    for lab in labels:
        spp, edge, rays, gather = cfgs[lab]

        def stat(key, rows=rows, lab=lab):
            values = [r[lab][key] for r in rows if r[lab][key] is not None]
            return f"{np.mean(values):.2f} ({np.max(values):.2f})" if values else "n/a"

        t_big = "".join(f", {k}: {w:.1f} s wall / {c:.1f} s CPU" for k, (w, c) in timing.get(lab, {}).items())
        print(
            f"  {lab:<9} {spp}/{edge} spp, {rays} rays/px"
            + (f", {gather} gather rays/px" if args.bounces > 1 else "")
            + f": RMS {stat('rms')}, net {stat('rms_net')}, "
            f"noise {stat('noise')}, {stat('seconds')} s wall, {stat('cpu_seconds')} s CPU at {args.size}²{t_big}"
        )


def time_table(rows, cfgs, timing, args):
    """Print the time of each configuration (``--time-only``): per case, then mean (max) per kind of lighting."""
    labels = list(cfgs)
    print(f"\nseconds wall (CPU), best of {args.seeds}, {args.size}²")
    head = f"{'scene':<13} {'lighting':<28} {'sources':>7} " + " ".join(f"{lab:>16}" for lab in labels)
    print(head + "\n" + "-" * len(head))
    for r in rows:
        cells = " ".join(f"{r[lab]['seconds']:7.2f} ({r[lab]['cpu_seconds']:6.2f})" for lab in labels)
        print(f"{r['scene']:<13} {r['lighting']:<28} {r['n_sources']:7d} {cells}")
    groups = {"sun+sky": [r for r in rows if r["lighting"] == "sun+sky"]}
    groups["recovered"] = [r for r in rows if r["lighting"] != "sun+sky"]
    groups["all"] = rows
    for what, group in groups.items():
        if group:
            walls = {lab: [r[lab]["seconds"] for r in group] for lab in labels}
            cells = " ".join(f"{np.mean(walls[lab]):7.2f} ({np.max(walls[lab]):6.2f})" for lab in labels)
            print(f"{'mean (max) ' + what:<50} {cells}")
    for lab in labels:
        for key, (wall, cpu) in timing.get(lab, {}).items():
            print(f"  {lab:<9} {key}: {wall:.1f} s wall / {cpu:.1f} s CPU (best of {args.repeat})")


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--scenes", nargs="+", default=list(SCENES))
    parser.add_argument("--probes", nargs="*", default=list(PROBES), help="bundled probes to recover lightings from")
    parser.add_argument(
        "--methods",
        nargs="+",
        default=["sparse"],
        help="methods whose recovered lightings are rendered (nnl, sdp, haar: hundreds of sources, the sampled path)",
    )
    parser.add_argument("--mitsuba-spp", type=int, default=4096, help="per seed, power of 4 (default 4096)")
    parser.add_argument("--seeds", type=int, default=4, help="our renders per case, for the noise and best-of time")
    parser.add_argument(
        "--configs",
        nargs="*",
        default=[],
        metavar="SPP:EDGE:RAYS",
        help="more (spp, edge_spp, rays per pixel) to evaluate",
    )
    parser.add_argument(
        "--presets", nargs="*", choices=list(QUALITY), help="the quality presets to evaluate (default all)"
    )
    parser.add_argument("--time-size", type=int, default=512, help="also time the presets at this size (0: no)")
    parser.add_argument("--repeat", type=int, default=2, help="best of this many at --time-size")
    parser.add_argument(
        "--bounces", type=int, default=1, metavar="K", help="surface interactions per path, both renderers (default 1)"
    )
    parser.add_argument("--cache", default=None)
    parser.add_argument("--json", default=None)
    parser.add_argument(
        "--quick", action="store_true", help="teacup at 64², 1024 Mitsuba spp, one probe, no 512² timing"
    )
    parser.add_argument(
        "--time-only",
        action="store_true",
        help="no Mitsuba reference: only time each preset on each case (best of --seeds) and at --time-size",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.size, args.scenes, args.probes = 64, ["teacup"], ["pedestrian_overpass"]
        args.mitsuba_spp, args.time_size = 1024, 0

    cfgs = configs(args.configs, args.presets)
    log(f"Mitsuba variant: {reference.mitsuba_variant()}; start: {load()}")
    t_start = time.perf_counter()
    rows = []
    for name in args.scenes:
        scene = builtin_scene(name, args.size, args.size)
        mask = object_coverage(scene, 64).sum(axis=2) > 0
        lightings = {"sun+sky": sun_and_sky()}
        for probe in args.probes:
            for method in args.methods:
                lightings[f"{method}({probe})"] = recovered(scene, probe, args.cache, method)
        grid_tr = (
            None
            if args.time_only
            else build_transport(scene, PAPER_DIRECTIONS, DEFAULT_SPP, cache=args.cache or False, bounces=args.bounces)
        )
        for lname, lighting in lightings.items():
            if args.time_only:
                row = {"scene": name, "lighting": lname, "n_sources": lighting.n_sources}
                for label, cfg in cfgs.items():
                    best, cpu = ours(scene, lighting, cfg, args.seeds, args.bounces)[1:]
                    row[label] = {"seconds": best, "cpu_seconds": cpu}
                rows.append(row)
                cells = ", ".join(f"{k} {row[k]['seconds']:.2f} s ({row[k]['cpu_seconds']:.2f} CPU)" for k in cfgs)
                log(f"{name:<13} {lname:<28} {lighting.n_sources:4d} sources; {cells}; {load()}")
                continue
            t0 = time.perf_counter()
            a = mitsuba_lighting(scene, lighting, args.mitsuba_spp, 0, args.cache, args.bounces)
            b = mitsuba_lighting(scene, lighting, args.mitsuba_spp, 1, args.cache, args.bounces)
            t_mitsuba = time.perf_counter() - t0
            ref = 0.5 * (a + b)
            if lighting.channels == 1:
                ref = ref.mean(axis=2)
            row = {
                "scene": name,
                "lighting": lname,
                "n_sources": lighting.n_sources,
                "mitsuba_noise": rms255(ref[mask], ref[mask] + 0.5 * (a - b)[mask].reshape(ref[mask].shape)),
            }
            grid = grid_tr.to_image(lighting.render_on_grid(grid_tr))
            row["grid"] = rms255(ref[mask], grid[mask])
            scale = 255.0 / ref[mask].max()
            for label, cfg in cfgs.items():
                imgs, best, cpu = ours(scene, lighting, cfg, args.seeds, args.bounces)
                rms = rms255(ref[mask], imgs[0][mask])
                noise = float(np.sqrt(np.mean(imgs.var(axis=0, ddof=1)[mask])) * scale) if args.seeds > 1 else None
                # the reference's noise adds in quadrature: sqrt(RMS² − its noise²) estimates the error
                # against a converged reference
                row[label] = {
                    "rms": rms,
                    "rms_net": float(np.sqrt(max(rms**2 - row["mitsuba_noise"] ** 2, 0.0))),
                    "rms_mean_of_seeds": rms255(ref[mask], imgs.mean(0)[mask]),
                    "noise": noise,
                    "seconds": best,
                    "cpu_seconds": cpu,
                }
            rows.append(row)
            cells = ", ".join(f"{k} {row[k]['rms']:.2f} ({row[k]['seconds']:.1f} s)" for k in cfgs)
            log(
                f"{name:<13} {lname:<28} {lighting.n_sources:4d} sources; mitsuba {t_mitsuba:5.1f} s, "
                f"noise {row['mitsuba_noise']:.2f}; grid {row['grid']:.2f}; {cells}"
            )

    timing = {}
    if args.time_size:
        scene = builtin_scene("table-chairs", args.time_size, args.time_size)
        cases = {"sun+sky": sun_and_sky()}
        if args.probes:
            small = builtin_scene("table-chairs", args.size, args.size)  # the lighting recovered at the table's size
            cases[f"sparse({args.probes[0]})"] = recovered(small, args.probes[0], args.cache)
        for label, cfg in cfgs.items():
            for lname, lighting in cases.items():
                key = f"{args.time_size}² table-chairs {lname}"
                timing.setdefault(label, {})[key] = ours(scene, lighting, cfg, args.repeat, args.bounces)[1:]
                log(
                    f"{key} {label}: {timing[label][key][0]:.1f} s wall, {timing[label][key][1]:.1f} s CPU "
                    f"(best of {args.repeat}; {load()})"
                )

    (time_table if args.time_only else tables)(rows, cfgs, timing, args)
    print(f"\nend: {load()}; total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "timing": timing, "configs": cfgs}, indent=1))


if __name__ == "__main__":
    main()
