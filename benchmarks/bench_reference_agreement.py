"""Agreement of our transport rendering with converged Mitsuba 3 renders of the same scene and probe.

For each scene and probe, the image synthesised from the transport,

    I = Σ_k x_k T[:, k],   x = envmap_to_weights(probe, ω)      (DESIGN.md §2 step 3)

(`build_transport` with N directions and spp stratified sub-pixel samples), is compared with
Mitsuba's render of the same scene under the same probe (`sparselight.reference.render_mitsuba`,
direct light only, ``ldsampler``), the reference being the mean of two renders with different
seeds. The error is the paper's RMS (DESIGN.md §1) over the transport's geometry pixels
(``transport.pixel_index``, all three channels), on the scale where the Mitsuba image's maximum
over those pixels is 255. Mitsuba's own noise is RMS(seed 0 − seed 1)/√2 on the same scale: the
noise of one render; the two-seed reference carries 1/√2 of it, which sets the floor under which an
error is not resolved.

Scenes: a pole on a plane (built here, so it runs without the builtin scenes) and, when the builtin
scenes are installed, ``teacup`` and ``table-chairs``; 128² by default. Probes: every file in
../shared/probes (full 1024×512; ``--probe-dir``). Grid: N ∈ {250, 1000, 4000} × spp ∈ {1, 4, 16}.

The full grid traces ~10⁹ shadow rays and renders 30 Mitsuba images (2 × 1024 spp each): 24 min
measured on two shared cores (13 min of CPU), 3 min of it per scene for N = 4000 at spp 16 alone.
``--cache DIR`` keeps transports (~2.7 GB for the full grid) and Mitsuba renders on disk, so a
second run only loads and does the arithmetic; ``--quick`` (64², N ≤ 1000, spp ≤ 4, two probes)
takes about a minute. Run::

    python benchmarks/bench_reference_agreement.py [--size 128] [--mitsuba-spp 1024] [--cache DIR]
    python benchmarks/bench_reference_agreement.py --quick

Measured (128², llvm_ad_rgb, Mitsuba 3.9; mean RMS over the five probes; Mitsuba noise per render
1.0-1.25, so the two-seed reference's floor is ~0.8):

    scene            N    spp=1    spp=4   spp=16
    pole-on-plane  250     9.46     7.98     7.51
    pole-on-plane 1000     6.40     4.56     3.98
    pole-on-plane 4000     5.06     3.14     2.35
    teacup         250     9.91     7.53     7.11
    teacup        1000     7.59     4.57     3.90
    teacup        4000     6.53     3.02     2.06
    table-chairs   250    16.04    11.90    10.94
    table-chairs  1000    12.99     7.73     6.36
    table-chairs  4000    11.27     5.04     2.97

Sub-pixel samples cut the aliasing along edges and shadow boundaries (soft probes such as grace:
5.1 → 1.7 on the pole from spp 1 to 16, nearly independent of N); more directions cut the error of
snapping small bright sources to the nearest of N cells (the sun of pedestrian_overpass: 19 → 8.7
→ 3.9 on the pole for N = 250 → 1000 → 4000, nearly independent of spp). Neither alone reaches
the noise floor; N = 4000 with 4 × 4 strata comes within 1-3 RMS of it.

``--render-quality Q`` also renders the probe's grid lighting (a source of irradiance x_k at each
ω_k, `Lighting.from_weights`) with `sparselight.render` at preset Q and each K, against the same
Mitsuba references: what an image of a lighting (DESIGN.md §9) costs and misses, interreflections
included. Measured with ``--size 64 --scenes teacup --directions 1000 --spp 4 --mitsuba-spp 1024
--probes grace.exr pedestrian_overpass.hdr --bounces 3 --render-quality draft`` (load average ~7
on two cores: other agents' jobs), mean RMS over the two probes:

    scene      N   renderer K=1  renderer K=3  its K=1 image vs K=3 truth  T_3 (spp 4)  Mitsuba noise K=3
    teacup  1000           4.01          4.72                       14.83         5.19               1.27

(grace 1.59 → 2.98 from K = 1 to 3, pedestrian_overpass 6.43 → 6.47); 15.8 and 16.6 s per image (2 threads,
one run each), nearly all of it the 1000 sources' shadow rays.

Adaptive sub-pixel sampling (``--adaptive-spp 16``: ``build_transport(..., adaptive_spp=16)`` from
spp 4, beside spp 4 and 16; build times with ``--time-repeats 2``), run 2026-12-21 on two shared
cores at load average 3.2–3.9 (other agents' jobs; the builds got about one core), the six builtin
scenes, 128², N = 1000, mean RMS over the five probes::

    python benchmarks/bench_reference_agreement.py --directions 1000 --spp 4 16 --adaptive-spp 16 \
        --scenes teacup table-chairs flagpole chair1 chair2 couch --time-repeats 2 --cache DIR

    scene         refined  spp=4  spp=16   4>16   wall s: 4 / 16 / 4>16   CPU ratio 4>16 : 4
    teacup          13.1%   4.57    3.90   4.05         6.8 / 23.8 / 6.3                1.49
    table-chairs    31.6%   7.73    6.36   6.44         3.1 / 11.6 / 6.6                2.12
    flagpole         0.4%   5.47    5.42   5.46         2.2 /  8.1 / 2.7                1.13
    chair1          18.4%   6.54    5.35   5.43         2.3 /  8.7 / 4.0                1.54
    chair2          20.3%   6.62    5.44   5.51         2.4 /  9.5 / 4.0                1.57
    couch           17.4%   3.73    3.22   3.35         1.7 /  6.2 / 2.7                1.52

The adaptive transport goes 75–94 % of the way from 4 samples to 16 (flagpole, where 16 gains
0.05, aside) at 1.1–2.1× the 4-sample build's CPU time (16 samples: 3.6–4.1×); the teacup's wall
time below its 4-sample one is the load changing between runs. The largest gaps to 16 samples are
under interior and royal_esplanade (teacup 3.46 against 3.17, 4.00 against 3.74), probes with a
small bright source, whose shadow edges the detector finds only where they separate 4 samples.
"""

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).parent))
from _shared import SHARED_PROBES, probe_files  # noqa: E402

from sparselight import reference  # noqa: E402
from sparselight.camera import Camera  # noqa: E402
from sparselight.envmap import envmap_to_weights, read_envmap  # noqa: E402
from sparselight.errors import InputError  # noqa: E402
from sparselight.experiments._common import cached_render  # noqa: E402
from sparselight.lighting import Lighting  # noqa: E402
from sparselight.render import QUALITY, render_lighting  # noqa: E402
from sparselight.scene import Scene, SceneObject  # noqa: E402
from sparselight.transport import build_transport  # noqa: E402

BUILTINS = ("teacup", "table-chairs")


def log(msg):
    print(msg, file=sys.stderr, flush=True)


def pole_scene(size):
    """A thin pole (radius 0.05, height 2) on a 12 × 12 ground plane, seen obliquely."""
    ground = trimesh.Trimesh([[-6, -6, 0], [6, -6, 0], [6, 6, 0], [-6, 6, 0]], [[0, 1, 2], [0, 2, 3]])
    pole = trimesh.creation.cylinder(radius=0.05, height=2.0, sections=24)
    pole.apply_translation([0.0, 0.0, 1.0])
    camera = Camera.look_at([4.0, -5.0, 3.5], [0.0, 0.0, 0.6], fov_y=45, width=size, height=size)
    objects = [SceneObject("ground", ground, np.full(3, 0.8)), SceneObject("pole", pole, np.full(3, 0.7))]
    return Scene(objects, camera, "pole-on-plane")


def scenes(size, names):
    out = [pole_scene(size)] if "pole" in names else []
    wanted = [n for n in names if n != "pole"]
    if wanted:
        try:
            from sparselight.scene import builtin_scene, builtin_scene_names

            available = builtin_scene_names()
        except (ImportError, AttributeError) as exc:
            log(f"builtin scenes unavailable ({exc}); skipping {', '.join(wanted)}")
            return out
        for name in wanted:
            if name in available:
                out.append(builtin_scene(name, size, size))
            else:
                log(f"builtin scene {name!r} not found; skipping")
    return out


def load_probe(path):
    """A probe as (H, W, 3) float32 radiance: `read_envmap`, or OpenCV for .hdr files it rejects."""
    try:
        return read_envmap(path)
    except InputError as exc:
        if path.suffix.lower() != ".hdr":
            raise
        import cv2

        log(f"  read_envmap failed ({exc}); reading {path.name} with OpenCV instead")
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        return np.ascontiguousarray(img[..., ::-1], dtype=np.float32)


def rms255(ours, truth, pixel_index, scale_image=None):
    """DESIGN.md §1 RMS of ours (d, 3) against truth (H, W, 3) on its geometry pixels.

    On the scale where ``scale_image`` (default: truth) has its maximum over those pixels at 255.
    """
    t = truth.reshape(-1, 3)[pixel_index].astype(np.float64)
    s = t if scale_image is None else scale_image.reshape(-1, 3)[pixel_index]
    return float(np.sqrt(np.mean((np.asarray(ours, np.float64) - t) ** 2)) * 255.0 / s.max())


def mitsuba_render(scene, probe_name, env, spp, seed, cache, bounces=1):
    """Mitsuba render, cached on disk under ``cache`` (keyed by scene, probe content, spp, seed, variant, bounces)."""
    path = None
    if cache:
        parts = [
            scene.content_hash,
            probe_name,
            hashlib.sha256(env.tobytes()).hexdigest(),
            spp,
            seed,
            reference.mitsuba_variant(),
        ]
        key = hashlib.sha256(json.dumps(parts + ([bounces] if bounces > 1 else [])).encode()).hexdigest()[:24]
        path = Path(cache) / "mitsuba" / f"{key}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
    shape = (scene.camera.height, scene.camera.width, 3)
    return cached_render(
        path,
        shape,
        lambda: reference.render_mitsuba(scene, envmap=env, spp=spp, seed=seed, bounces=bounces),
        "Mitsuba render",
    )[0]


def best_build_times(scene, n, spp, bounces, repeats):
    """Best of ``repeats`` uncached builds of T₁ and of T_K, interleaved: (t1, tK, load averages before and after)."""
    import os

    load = [os.getloadavg()[0]]
    t1 = tk = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        build_transport(scene, n, spp, cache=False)
        t1 = min(t1, time.perf_counter() - t0)
        t0 = time.perf_counter()
        build_transport(scene, n, spp, cache=False, bounces=bounces)
        tk = min(tk, time.perf_counter() - t0)
    load.append(os.getloadavg()[0])
    return t1, tk, load


def timed_build(scene, n, spp, **kwargs):
    """One uncached `build_transport`: (transport, wall s, CPU s: user + system, all threads)."""
    t0, c0 = time.perf_counter(), time.process_time()
    transport = build_transport(scene, n, spp, cache=False, **kwargs)
    return transport, time.perf_counter() - t0, time.process_time() - c0


def best_adaptive_times(scene, n, spp, adaptive_spp, repeats):
    """Best of ``repeats`` uncached builds at spp, at adaptive_spp and adaptive spp → adaptive_spp, interleaved.

    Returns ({"spp": s, "fine": s, "adaptive": s, "cpu_spp": s, ...}, the adaptive build's timings, load averages
    before and after): best wall and best CPU (user + system, all threads) seconds of each.
    """
    import os

    load = [os.getloadavg()[0]]
    best = dict.fromkeys(("spp", "fine", "adaptive", "cpu_spp", "cpu_fine", "cpu_adaptive"), float("inf"))
    steps = {"fine": {}, "adaptive": {"adaptive_spp": adaptive_spp}}
    parts = None
    for r in range(repeats):
        for name in ("spp", "fine", "adaptive") if r % 2 == 0 else ("adaptive", "fine", "spp"):
            tr, t, cpu = timed_build(scene, n, adaptive_spp if name == "fine" else spp, **steps.get(name, {}))
            if name == "adaptive" and t < best[name]:
                parts = tr.timings
            best[name] = min(best[name], t)
            best[f"cpu_{name}"] = min(best[f"cpu_{name}"], cpu)
            del tr
    load.append(os.getloadavg()[0])
    return best, parts, load


def sampling(spp, adaptive_spp):
    """The column label of a transport's sub-pixel sampling: "spp=4", or "4>16" for adaptive 4 → 16."""
    return f"spp={spp}" if adaptive_spp is None else f"{spp}>{adaptive_spp}"


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--size", type=int, default=128, help="image width and height (default 128)")
    parser.add_argument("--directions", type=int, nargs="+", default=[250, 1000, 4000], help="N values")
    parser.add_argument("--spp", type=int, nargs="+", default=[1, 4, 16], help="transport sub-pixel sample counts")
    parser.add_argument(
        "--adaptive-spp",
        type=int,
        default=None,
        metavar="S",
        help="also each spp < S refined to S where its samples disagree (build_transport's adaptive_spp)",
    )
    parser.add_argument("--mitsuba-spp", type=int, default=1024, help="Mitsuba samples per pixel per seed (power of 4)")
    parser.add_argument("--scenes", nargs="+", default=["pole", *BUILTINS], help="pole and/or builtin scene names")
    parser.add_argument("--probes", nargs="+", default=None, help="probe file names in --probe-dir (default all)")
    parser.add_argument(
        "--probe-dir", type=Path, default=SHARED_PROBES, help="folder of full-size probes (default ../shared/probes)"
    )
    parser.add_argument("--cache", default=None, help="folder to keep transports and Mitsuba renders in between runs")
    parser.add_argument("--json", default=None, help="also write the results as JSON here")
    parser.add_argument(
        "--quick", action="store_true", help="smoke run: 64², N 250/1000, spp 1/4, two probes, 256 Mitsuba spp"
    )
    parser.add_argument(
        "--bounces",
        type=int,
        default=1,
        metavar="K",
        help="also compare the K-bounce transport with Mitsuba at K bounces (default 1: direct light only)",
    )
    parser.add_argument(
        "--render-quality",
        choices=list(QUALITY),
        default=None,
        help="also render the probe's grid lighting (a source per cell of N, Lighting.from_weights) with "
        "sparselight.render at this preset and each K, once per N, against the same Mitsuba references",
    )
    parser.add_argument(
        "--time-repeats",
        type=int,
        default=0,
        metavar="R",
        help="with --bounces: also time R uncached builds of T_1 and T_K per scene, N and spp (best of R); with "
        "--adaptive-spp S: of spp, S and spp -> S",
    )
    args = parser.parse_args(argv)
    if args.quick:
        args.size, args.directions, args.spp, args.mitsuba_spp = 64, [250, 1000], [1, 4], 256
        args.probes = args.probes or ["grace.exr", "pedestrian_overpass.hdr"]

    probe_paths = probe_files(args.probe_dir)
    if args.probes:
        probe_paths = [args.probe_dir / p for p in args.probes]
    t_start = time.perf_counter()
    log(f"Mitsuba variant: {reference.mitsuba_variant()}")
    probes = {}
    for p in probe_paths:
        probes[p.name] = load_probe(p)
        log(f"probe {p.name}: {probes[p.name].shape[1]}x{probes[p.name].shape[0]}")

    levels = sorted({1, args.bounces})
    configs = [(s, None) for s in args.spp]
    if args.adaptive_spp:
        configs += [(s, args.adaptive_spp) for s in args.spp if s < args.adaptive_spp]
    results, timing, adaptive_timing = [], [], []
    for scene in scenes(args.size, args.scenes):
        log(f"\n== {scene!r}")
        refs, noise = {}, {}
        for k in levels:
            for name, env in probes.items():
                t0 = time.perf_counter()
                a = mitsuba_render(scene, name, env, args.mitsuba_spp, 0, args.cache, k)
                b = mitsuba_render(scene, name, env, args.mitsuba_spp, 1, args.cache, k)
                refs[k, name] = 0.5 * (a + b)
                noise[k, name] = (a, b)
                log(f"  mitsuba {name}, bounces {k}: 2 × {args.mitsuba_spp} spp, {time.perf_counter() - t0:.1f} s")
        for n in args.directions:
            for spp, adaptive_spp in configs:
                transports = {}
                label = sampling(spp, adaptive_spp)
                for k in levels:
                    t0 = time.perf_counter()
                    transports[k] = build_transport(
                        scene, n, spp, cache=args.cache or False, bounces=k, adaptive_spp=adaptive_spp
                    )
                    t_build = time.perf_counter() - t0
                    refined = f", {transports[k].refined_share:.1%} refined" if adaptive_spp else ""
                    log(
                        f"  transport N={n} {label} bounces={k}: {t_build:.1f} s{refined}"
                        + (" (cached)" if transports[k].timings.get("cached") else "")
                    )
                direct = transports[1]
                rendered = {}  # (K, probe): the renderer's image of the grid lighting, (d, 3), and its seconds
                for k, transport in transports.items():
                    for name, env in probes.items():
                        weights = envmap_to_weights(env, transport.omega)
                        ours = transport.render_weights(weights)
                        a, b = noise[k, name]
                        ref = refs[k, name]
                        one_noise = rms255(
                            a.reshape(-1, 3)[transport.pixel_index], b, transport.pixel_index, ref
                        ) / np.sqrt(2.0)
                        extra = {}
                        # the lighting does not depend on spp: rendered once, beside the first plain transport
                        if args.render_quality and (spp, adaptive_spp) == (args.spp[0], None):
                            t0 = time.perf_counter()
                            light = Lighting.from_weights(transport, weights)
                            image = render_lighting(scene, light, quality=args.render_quality, bounces=k)
                            rendered[k, name] = (transport.from_image(image), time.perf_counter() - t0)
                            extra = {
                                "rms_renderer": rms255(rendered[k, name][0], ref, transport.pixel_index),
                                # the direct image of the same lighting against this truth (K = 1 came first)
                                "rms_renderer_direct": rms255(rendered[1, name][0], ref, transport.pixel_index),
                                "render_s": rendered[k, name][1],
                            }
                            log(
                                f"  render {name} N={n} bounces={k} ({args.render_quality}): "
                                f"{rendered[k, name][1]:.1f} s, RMS {extra['rms_renderer']:.2f}"
                            )
                        results.append(
                            {
                                "scene": scene.name,
                                "probe": name,
                                "N": n,
                                "spp": spp,
                                "adaptive_spp": adaptive_spp,
                                "sampling": label,
                                "refined_share": transport.refined_share,
                                "bounces": k,
                                "d": transport.n_pixels,
                                "rms": rms255(ours, ref, transport.pixel_index),
                                # what leaving the interreflections out costs: the direct transport against this truth
                                "rms_direct": rms255(direct.render_weights(weights), ref, transport.pixel_index),
                                "mitsuba_noise": one_noise,
                                **extra,
                            }
                        )
                if adaptive_spp and args.time_repeats > 0:
                    best, parts, load = best_adaptive_times(scene, n, spp, adaptive_spp, args.time_repeats)
                    share = transports[1].refined_share
                    adaptive_timing.append(
                        {"scene": scene.name, "N": n, "sampling": label, **best, "refined_share": share}
                        | {"parts": parts, "load": load}
                    )
                    log(
                        f"  builds N={n}: spp={spp} {best['spp']:.1f} s, spp={adaptive_spp} {best['fine']:.1f} s, "
                        f"{label} {best['adaptive']:.1f} s ({share:.1%} refined; best of {args.time_repeats}, load "
                        f"{load[0]:.1f} -> {load[1]:.1f})"
                    )
                if args.bounces > 1 and args.time_repeats > 0 and not adaptive_spp:
                    t1, tk, load = best_build_times(scene, n, spp, args.bounces, args.time_repeats)
                    timing.append({"scene": scene.name, "N": n, "spp": spp, "t1_s": t1, "tK_s": tk, "load": load})
                    log(
                        f"  builds N={n} spp={spp}: T_1 {t1:.1f} s, T_{args.bounces} {tk:.1f} s (best of "
                        f"{args.time_repeats}, "
                        f"load {load[0]:.1f} -> {load[1]:.1f})"
                    )
    direct_results = [r for r in results if r["bounces"] == 1]

    # -- tables ------------------------------------------------------------------------------
    labels = list(dict.fromkeys(sampling(*c) for c in configs))
    print(
        f"\nRMS (255 scale, Mitsuba max = 255) of the transport image vs Mitsuba ({args.mitsuba_spp} spp × 2 seeds), "
        f"{args.size}²"
    )
    head = f"{'scene':<14} {'probe':<24} {'N':>5} " + " ".join(f"{s:>8}" for s in labels) + f" {'mi noise':>9}"
    print(head)
    print("-" * len(head))
    key = lambda r: (r["scene"], r["probe"], r["N"])  # noqa: E731
    rows = {}
    for r in direct_results:
        rows.setdefault(key(r), {})[r["sampling"]] = r
    for (scene_name, probe, n), by_spp in rows.items():
        cells = " ".join(f"{by_spp[s]['rms']:8.2f}" if s in by_spp else f"{'':>8}" for s in labels)
        print(f"{scene_name:<14} {probe:<24} {n:>5} {cells} {by_spp[labels[0]]['mitsuba_noise']:9.2f}")

    print("\nMean over probes")
    head = f"{'scene':<14} {'N':>5} " + " ".join(f"{s:>8}" for s in labels) + f" {'mi noise':>9}"
    print(head)
    print("-" * len(head))
    for scene_name in dict.fromkeys(r["scene"] for r in results):
        for n in args.directions:
            sel = [r for r in direct_results if r["scene"] == scene_name and r["N"] == n]
            cells = " ".join(f"{np.mean([r['rms'] for r in sel if r['sampling'] == s]):8.2f}" for s in labels)
            print(f"{scene_name:<14} {n:>5} {cells} {np.mean([r['mitsuba_noise'] for r in sel]):9.2f}")
    print("\nMitsuba noise: one render's RMS, RMS(seed0 − seed1)/√2; the two-seed reference carries 1/√2 of it.")
    if args.bounces > 1:
        k = args.bounces
        print(
            f"\nInterreflections: the {k}-bounce transport vs Mitsuba at {k} bounces (max_depth {k + 1}), against the "
            "direct "
            f"transport vs Mitsuba direct (K = 1); mean RMS over probes"
        )
        head = (
            f"{'scene':<14} {'N':>5} {'spp':>6} {'K=1':>7} {'K=' + str(k):>7} {'ratio':>6} {'T1 vs K':>8} "
            f"{'noise 1':>8} {'noise K':>8}"
        )
        print(head)
        print("-" * len(head))
        for scene_name in dict.fromkeys(r["scene"] for r in results):
            for n in args.directions:
                for spp in labels:

                    def mean(field, bounces, scene_name=scene_name, n=n, spp=spp):
                        return np.mean(
                            [
                                r[field]
                                for r in results
                                if (r["scene"], r["N"], r["sampling"], r["bounces"]) == (scene_name, n, spp, bounces)
                            ]
                        )

                    one, many = mean("rms", 1), mean("rms", k)
                    print(
                        f"{scene_name:<14} {n:>5} {spp:>6} {one:7.2f} {many:7.2f} {many / one:6.2f} "
                        f"{mean('rms_direct', k):8.2f} "
                        f"{mean('mitsuba_noise', 1):8.2f} {mean('mitsuba_noise', k):8.2f}"
                    )
        print(
            "T1 vs K: the direct transport against the K-bounce truth (the model error that the interreflections "
            "remove)."
        )
        if args.render_quality:
            print(
                f"\nThe renderer (sparselight.render, {args.render_quality}) on the probe's grid lighting vs Mitsuba; "
                f"mean RMS over probes; 'direct' is its K = 1 image against the K = {k} truth"
            )
            head = (
                f"{'scene':<14} {'N':>5} {'K=1':>7} {'K=' + str(k):>7} {'direct':>7} {'T_K':>7} {'noise K':>8} "
                f"{'s K=1':>6} {'s K=' + str(k):>7}"
            )
            print(head)
            print("-" * len(head))
            for scene_name in dict.fromkeys(r["scene"] for r in results):
                for n in args.directions:
                    sel = {
                        kk: [
                            r
                            for r in results
                            if (r["scene"], r["N"], r["sampling"], r["bounces"])
                            == (scene_name, n, sampling(args.spp[0], None), kk)
                        ]
                        for kk in (1, k)
                    }

                    def mean(field, kk, sel=sel):
                        return np.mean([r[field] for r in sel[kk]])

                    print(
                        f"{scene_name:<14} {n:>5} {mean('rms_renderer', 1):7.2f} {mean('rms_renderer', k):7.2f} "
                        f"{mean('rms_renderer_direct', k):7.2f} {mean('rms', k):7.2f} {mean('mitsuba_noise', k):8.2f} "
                        f"{mean('render_s', 1):6.1f} {mean('render_s', k):7.1f}"
                    )
            print(f"T_K: the {k}-bounce transport (spp {args.spp[0]}) on the same grid, for comparison.")
        if timing:
            print(
                f"\nBuild time, uncached, best of {args.time_repeats} (interleaved); load average (1 min) before -> "
                "after"
            )
            head = f"{'scene':<14} {'N':>5} {'spp':>4} {'T_1 s':>7} {'T_' + str(k) + ' s':>7} {'ratio':>6} {'load':>11}"
            print(head)
            print("-" * len(head))
            for t in timing:
                print(
                    f"{t['scene']:<14} {t['N']:>5} {t['spp']:>4} {t['t1_s']:7.1f} {t['tK_s']:7.1f} "
                    f"{t['tK_s'] / t['t1_s']:6.2f} "
                    f"{t['load'][0]:5.1f}->{t['load'][1]:.1f}"
                )
    if adaptive_timing:
        print(
            f"\nAdaptive sub-pixel sampling: build time uncached, best of {args.time_repeats} (interleaved), "
            "mean RMS over probes; load average (1 min) before -> after"
        )
        head = (
            f"{'scene':<14} {'N':>5} {'adaptive':>8} {'refined':>8} {'RMS spp':>8} {'RMS fine':>8} {'RMS adapt':>9} "
            f"{'t spp':>6} {'t fine':>6} {'t adapt':>7} {'/t spp':>6} {'cpu /':>6} {'load':>11}"
        )
        print(head)
        print("-" * len(head))
        for t in adaptive_timing:
            spp, fine = (int(v) for v in t["sampling"].split(">"))
            sel = [r for r in direct_results if r["scene"] == t["scene"] and r["N"] == t["N"]]
            rms = {s: np.mean([r["rms"] for r in sel if r["sampling"] == s]) for s in {r["sampling"] for r in sel}}
            missing = float("nan")
            print(
                f"{t['scene']:<14} {t['N']:>5} {t['sampling']:>8} {t['refined_share']:8.1%} "
                f"{rms.get(sampling(spp, None), missing):8.2f} {rms.get(sampling(fine, None), missing):8.2f} "
                f"{rms[t['sampling']]:9.2f} {t['spp']:6.1f} {t['fine']:6.1f} {t['adaptive']:7.1f} "
                f"{t['adaptive'] / t['spp']:6.2f} {t['cpu_adaptive'] / t['cpu_spp']:6.2f} "
                f"{t['load'][0]:5.1f}->{t['load'][1]:.1f}"
            )
        print(
            "RMS fine: the transport at the refined count everywhere (nan where --spp does not list it). t: wall "
            "seconds; /t spp: the adaptive build's over the build at spp; cpu /: the same ratio of the best CPU "
            "times (user + system, both threads), which other jobs on the machine disturb less."
        )
    print(f"total {time.perf_counter() - t_start:.0f} s")
    if args.json:
        extra = {"timing": timing} if timing else {}
        extra.update({"adaptive_timing": adaptive_timing} if adaptive_timing else {})
        Path(args.json).write_text(json.dumps({"results": results, **extra} if extra else results, indent=1))


if __name__ == "__main__":
    main()
