"""Benchmark of the `sparse` method against the paper's Algorithm 1 (`paper`, defaults).

Prints tables (not a test):

1. Recovery and transfer RMS (DESIGN §1: truth's max over geometry pixels = 255, over geometry
   pixels) on the builtin teacup and table-chairs under every probe in the shared probe folder,
   lighting recovered on one scene and rendered on the other, in two settings:

   - **in-model**: truth = T x on the fitting transport itself (N = 1000, 2×2 sub-pixels),
     x = `envmap_to_weights(probe)`; recovered lighting rendered on the same transport.
   - **stand-in** for an independent renderer (the Mitsuba reference is not used here): truth
     rendered on a finer transport (N = 4000 directions, 4×4 sub-pixels) with the probe's sun
     (texels ≥ 1% of the brightest within 5° of it) taken out of the map and put back as one
     exact directional source at its power-weighted centroid, ray traced at 4×4 sub-pixels; so
     the sun lies off every grid. Fits use N = 1000, 2×2 sub-pixels; recovered lighting is
     rendered with N = 1000 directions at 4×4 sub-pixels (off-grid sources ray traced).

2. The angle between the strongest recovered source and the probe's sun (stand-in setting).
3. Timings against issue #8's targets, N = 1000, 128², 2×2 sub-pixels, on both scenes, for the
   images of the grace and quarry_01 probes (in-model and, unless --quick, stand-in), best of 3
   after a warm-up:

   - **fit** = ``solve_s``: everything that depends on the image — Tᵀb, the choice of λ (the
     scaled lasso's warm-started solves on all pixels), the selection and the per-channel
     refit, SH and observability. Not included: ``basis_s``, the image-independent Gram data
     (TᵀT and its harmonic projection, the analogue of the paper's basis), computed once per
     transport and shared by every image (printed apart). Target < 0.05 s. The same fit with
     λ by cross-validation (``lambda_rule="cv"``) and at a fixed λ is printed beside it.
   - **refine** = ``refine_s``: the off-grid refinement, its shadow ray tracing included.
     Target: fit + refine < 2 s.

Usage: ``python benchmarks/bench_sparse.py [--cache DIR] [--probes DIR] [--quick] [--timing]``.
``--timing`` prints the timings only. Transports are built on first use and cached (the
N = 4000, 16-spp ones take minutes).
"""

import argparse
import os
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from _shared import SHARED_PROBES, probe_files  # noqa: E402

from sparselight.envmap import envmap_to_weights, read_envmap  # noqa: E402
from sparselight.lighting import Lighting  # noqa: E402
from sparselight.methods.paper import PaperMethod  # noqa: E402
from sparselight.methods.sparse import SparseMethod  # noqa: E402
from sparselight.scene import builtin_scene  # noqa: E402
from sparselight.sphere import equirect_directions, equirect_solid_angle  # noqa: E402
from sparselight.transport import build_transport  # noqa: E402

SCENES = ("teacup", "table-chairs")
TIMING_PROBES = ("grace", "quarry_01")
FIT = (1000, 4)  # N, spp of the fitting transport
EVAL = (1000, 16)  # rendering of recovered lighting in the stand-in setting
TRUTH = (4000, 16)  # truth transport of the stand-in setting


def rms(image, truth):
    """Paper's RMS on the 0..255 scale of the truth's maximum over geometry pixels."""
    scale = 255.0 / float(np.max(truth))
    return float(np.sqrt(np.mean((np.asarray(image) - truth) ** 2))) * scale


def find_sun(env, *, radius_deg=5.0, rel=0.01, min_fraction=0.25):
    """The probe's sun: texels ≥ ``rel`` × the brightest within ``radius_deg`` of it,

    if they hold ≥ ``min_fraction`` of the upper hemisphere's power.

    Returns (direction (3,), mask (H, W) bool, irradiance (C,)) or None.
    """
    h, w = env.shape[:2]
    dirs = equirect_directions(w, h)
    sa = np.broadcast_to(equirect_solid_angle(w, h)[:, None], (h, w))
    lum = env.mean(axis=2)
    upper = dirs[..., 2] > 0
    i = np.unravel_index(np.argmax(np.where(upper, lum, -np.inf)), lum.shape)
    ang = np.degrees(np.arccos(np.clip(dirs @ dirs[i], -1, 1)))
    mask = upper & (ang < radius_deg) & (lum >= rel * lum[i])
    power = lum * sa
    if power[mask].sum() < min_fraction * power[upper].sum():
        return None
    centroid = (power[mask][:, None] * dirs[mask]).sum(axis=0)
    irradiance = (env[mask] * sa[mask][:, None]).sum(axis=0)
    return centroid / np.linalg.norm(centroid), mask, irradiance


def angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b), -1.0, 1.0))))


def truth_images(env, sun, transports):
    """Per scene: in-model truth (fit transport) and stand-in truth (fine transport, exact sun)."""
    out = {}
    for name in SCENES:
        fit, fine = transports[name]["fit"], transports[name]["truth"]
        in_model = Lighting.from_weights(fit, envmap_to_weights(env, fit.omega)).render_on_grid(fit)
        env_rest = env.copy()
        dirs, irr = np.zeros((0, 3)), np.zeros((0, env.shape[2]))
        if sun is not None:
            env_rest[sun[1]] = 0.0
            dirs, irr = sun[0][None], sun[2][None]
        w = envmap_to_weights(env_rest, fine.omega)
        keep = np.any(w > 0, axis=1)
        standin = Lighting(
            np.zeros((3, 0)), np.vstack([fine.omega[keep], dirs]), np.vstack([w[keep], irr])
        ).render_on_grid(fine)
        out[name] = {"in-model": in_model, "stand-in": standin}
    return out


def evaluate(method_factory, transports, truths, setting):
    """Fit on each scene, render on both: {(a, b): (recovery RMS on a, transfer RMS on b, lighting)}."""
    results = {}
    render_key = "fit" if setting == "in-model" else "eval"
    for a, b in ((SCENES[0], SCENES[1]), (SCENES[1], SCENES[0])):
        lighting = method_factory().fit(transports[a]["fit"], transports[a]["fit"].to_image(truths[a][setting]))
        rec = rms(lighting.render_on_grid(transports[a][render_key]), truths[a][setting])
        tra = rms(lighting.render_on_grid(transports[b][render_key]), truths[b][setting])
        results[(a, b)] = (rec, tra, lighting)
    return results


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument(
        "--cache",
        default=os.environ.get("SPARSELIGHT_CACHE_DIR") or True,
        help="transport cache folder (default: sparselight's, $SPARSELIGHT_CACHE_DIR or ~/.cache/sparselight)",
    )
    parser.add_argument(
        "--probes", type=Path, default=SHARED_PROBES, help="folder of full-size probes (default ../shared/probes)"
    )
    parser.add_argument("--quick", action="store_true", help="in-model setting only (no fine transports)")
    parser.add_argument("--setting", choices=("in-model", "stand-in"), help="run one setting only")
    parser.add_argument("--timing", action="store_true", help="timings only (no RMS tables)")
    args = parser.parse_args()
    load_before = os.getloadavg()

    probes = probe_files(args.probes)
    settings = ("in-model",) if args.quick else ("in-model", "stand-in")
    if args.setting:
        settings = (args.setting,)
    transports = {}
    for name in SCENES:
        scene = builtin_scene(name)
        transports[name] = {"fit": build_transport(scene, *FIT, cache=args.cache, progress=True)}
        if not args.quick:
            transports[name]["eval"] = build_transport(scene, *EVAL, cache=args.cache, progress=True)
            transports[name]["truth"] = build_transport(scene, *TRUTH, cache=args.cache, progress=True)
    methods = {"paper": PaperMethod, "sparse": SparseMethod}

    rows, suns, timing_images = [], [], {}
    for probe in probes:
        if args.timing and probe.stem not in TIMING_PROBES:
            continue
        env = read_envmap(probe)
        sun = find_sun(env)
        if args.quick:
            truths = {
                n: {
                    "in-model": Lighting.from_weights(
                        transports[n]["fit"], envmap_to_weights(env, transports[n]["fit"].omega)
                    ).render_on_grid(transports[n]["fit"])
                }
                for n in SCENES
            }
        else:
            truths = truth_images(env, sun, transports)
        for setting in settings:
            if probe.stem in TIMING_PROBES:
                for n in SCENES:
                    timing_images[(n, f"{probe.stem} {setting}")] = transports[n]["fit"].to_image(truths[n][setting])
            if args.timing:
                continue
            res = {m: evaluate(f, transports, truths, setting) for m, f in methods.items()}
            for pair in res["paper"]:
                rows.append((setting, probe.stem, pair, {m: res[m][pair][:2] for m in methods}, res["sparse"][pair][2]))
                if sun is not None and setting == "stand-in":
                    for m in methods:
                        L = res[m][pair][2]
                        strongest = L.directions[np.argmax(L.irradiance.mean(axis=1))] if L.n_sources else None
                        suns.append(
                            (probe.stem, pair[0], m, angle_deg(strongest, sun[0]) if strongest is not None else np.nan)
                        )
            print(f"  done {probe.stem} {setting}", flush=True)

    for setting in settings if not args.timing else ():
        print(f"\n## Recovery and transfer RMS ({setting}; 255 = truth's max)\n")
        print(
            f"{'probe':<20} {'fit → render':<26} {'rec paper':>9} {'rec sparse':>10} {'tra paper':>9} "
            f"{'tra sparse':>10} {'ratio':>6} {'λ/λmax':>8} {'k':>4}"
        )
        tr_ratio, rec_ratio = [], []
        for s, probe, (a, b), r, L in rows:
            if s != setting:
                continue
            ratio = r["sparse"][1] / r["paper"][1]
            tr_ratio.append(ratio)
            rec_ratio.append(r["sparse"][0] / r["paper"][0])
            print(
                f"{probe:<20} {a + ' → ' + b:<26} {r['paper'][0]:9.3f} {r['sparse'][0]:10.3f} {r['paper'][1]:9.3f} "
                f"{r['sparse'][1]:10.3f} {ratio:6.2f} {L.params['lambda_ratio']:8.1e} {L.n_sources:4d}"
            )
        for m in methods:
            rec = statistics.mean(v[3][m][0] for v in rows if v[0] == setting)
            tra = statistics.mean(v[3][m][1] for v in rows if v[0] == setting)
            print(f"{'mean':<20} {m:<26} recovery {rec:7.3f}  transfer {tra:7.3f}")
        print(
            f"mean ratio sparse/paper: transfer {statistics.mean(tr_ratio):.3f}, recovery "
            f"{statistics.mean(rec_ratio):.3f}"
        )

    if suns:
        print("\n## Strongest recovered source vs the probe's sun (stand-in setting), degrees\n")
        print(f"{'probe':<20} {'fit on':<14} {'paper':>7} {'sparse':>7}")
        for probe in sorted({s[0] for s in suns}):
            for scene in SCENES:
                v = {m: a for p, sc, m, a in suns if p == probe and sc == scene}
                print(f"{probe:<20} {scene:<14} {v['paper']:7.2f} {v['sparse']:7.2f}")

    print_timings(transports, timing_images, load_before)


def best_of(factory, transport, image, repeats=3):
    """Fit once to warm up (the Gram data get cached), then ``repeats`` times.

    Returns ({timing key: fastest seconds over the repeats}, the last Lighting).
    """
    factory().fit(transport, image)
    runs = [factory().fit(transport, image) for _ in range(repeats)]
    return {key: min(L.timings.get(key, 0.0) for L in runs) for key in ("solve_s", "refine_s")}, runs[-1]


def print_timings(transports, timing_images, load_before):
    print(
        f"\n## Timings against issue #8, N = {FIT[0]}, 128², {FIT[1]} sub-pixels (best of 3 after a warm-up; seconds)\n"
    )
    print("fit = solve_s: everything that depends on the image (Tᵀb, the scaled lasso's solves, selection, refit, SH);")
    print("basis_s, the method's image-independent Gram data cached per transport (its harmonic projection; TᵀT")
    print("itself is cached on the transport), is excluded and printed once per scene.")
    print(
        "refine = refine_s: the off-grid refinement with its ray tracing. Targets: fit < 0.05 s, fit + refine < 2 s.\n"
    )
    print(
        f"{'scene':<13} {'image':<20} {'fit':>7} {'':4} {'refine':>7} {'fit+ref':>8} {'':4} {'k':>4} {'traces':>6} "
        f"{'λ/λmax':>8} {'cv fit':>7} {'fixed-λ fit':>11}"
    )
    verdict = {"fit": [], "total": []}
    for name in SCENES:
        tr = transports[name]["fit"]
        basis = None
        for (scene, label), img in timing_images.items():
            if scene != name:
                continue
            if basis is None:
                tr.gram  # TᵀT: cached on the transport for every method, not part of basis_s
                forget_gram_data(tr)
                basis = SparseMethod(refine=False).fit(tr, img).timings["basis_s"]
                print(f"{name:<13} {'(basis_s, once)':<20} {basis:7.3f}")
            timings, L = best_of(SparseMethod, tr, img)
            cv, _ = best_of(lambda: SparseMethod("cv", refine=False), tr, img)
            fixed, _ = best_of(lambda: SparseMethod(refine=False, lambda_ratio=L.params["lambda_ratio"]), tr, img)
            fit, refine = timings["solve_s"], timings.get("refine_s", 0.0)
            ok_fit, ok_total = fit < 0.05, fit + refine < 2.0
            verdict["fit"].append(ok_fit)
            verdict["total"].append(ok_total)
            print(
                f"{name:<13} {label:<20} {fit:7.3f} {'PASS' if ok_fit else 'FAIL':4} {refine:7.3f} {fit + refine:8.3f} "
                f"{'PASS' if ok_total else 'FAIL':4} "
                f"{L.params['n_support']:4d} {L.params['n_traces']:6d} {L.params['lambda_ratio']:8.1e} "
                f"{cv['solve_s']:7.3f} {fixed['solve_s']:11.3f}"
            )
    print(
        f"\nfit < 0.05 s: {sum(verdict['fit'])}/{len(verdict['fit'])} PASS; fit + refine < 2 s: "
        f"{sum(verdict['total'])}/{len(verdict['total'])} PASS"
    )
    print("k: sources selected (n_support); cv fit: the same image with lambda_rule='cv' (5-fold cross-validation);")
    print("fixed-λ fit: with lambda_ratio given (no choice of λ).")
    print(
        f"load average (1, 5, 15 min) before: {', '.join(f'{v:.1f}' for v in load_before)}; after: "
        f"{', '.join(f'{v:.1f}' for v in os.getloadavg())}; {os.cpu_count()} cores (shared machine: other jobs inflate "
        "these)"
    )


def forget_gram_data(transport):
    """Forget the harmonic projection cached on ``transport``, so that the next fit measures basis_s."""
    transport.__dict__.pop("projection", None)


if __name__ == "__main__":
    main()
