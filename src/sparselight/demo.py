"""``sparselight demo``: the main job on the embedded default, written up as a report.

A builtin teacup under a bundled CC0 probe with a sun (pedestrian_overpass) is rendered as the
ground truth; every method recovers its lighting from that one image; each recovered lighting
relights a second scene (table-chairs: illumination transfer, paper Sec. 6, Table 3); the report
shows truth vs recovery vs transfer, error images, the recovered lights over the probe, the
source coefficients and a table of RMS and times.

The truth is rendered by Mitsuba 3's path tracer (direct light, the paper's model) when the
optional extra is installed — an independent renderer, so discretisation and anti-aliasing cost the
methods what they would cost against reality — and otherwise from a transport with 3908
directions (4× the paper's grid; 2.6× sparse's). Last, a virtual ball is inserted into the teacup
image under the recommended method's lighting (`sparselight.insertion`) and compared with the truth
renderer's image of the scene with the ball.
"""

import time
from pathlib import Path

import numpy as np

from .envmap import bundled_probe, envmap_to_weights
from .io import write_json
from .methods import comparison, get_method
from .metrics import image_errors
from .plot import save_coefficients, save_hemisphere_lights, save_observability, save_panels
from .report import markdown_table, write_html
from .scene import builtin_scene
from .transport import PAPER_DIRECTIONS, build_transport

DEMO_PROBE = "pedestrian_overpass"
DEMO_SCENE, TRANSFER_SCENE = "teacup", "table-chairs"
# The virtual object of the insertion panel: a ball on the teacup's plate (m), reddish.
DEMO_BALL = {"center": [-0.07, -0.05, 0.035], "radius": 0.025, "albedo": [0.9, 0.3, 0.2]}


def truth_renderer():
    """ "mitsuba" when Mitsuba 3 imports (the independent reference), else "transport"."""
    from importlib.util import find_spec

    return "mitsuba" if find_spec("mitsuba") is not None else "transport"


def _insert_ball(scene, spp, photo, lighting, label, env, renderer, n_truth, mitsuba_spp, cache, progress):
    """Insert `DEMO_BALL` into ``photo`` (H, W, 3); score it against the truth renderer's image of the scene with it.

    Returns a dict: the truth image and the panels for `save_panels` (popped by the caller), and
    the numbers for the report (RMS on the 255 scale over the pixels the ball changes).
    """
    from .insertion import changed_pixels, insert_objects
    from .metrics import rms255
    from .scene import Scene, SceneObject
    from .scenes.primitives import sphere

    ball = SceneObject("ball", sphere(DEMO_BALL["center"], DEMO_BALL["radius"]), np.asarray(DEMO_BALL["albedo"]))
    augmented = Scene(scene.objects + (ball,), scene.camera, f"{scene.name}+ball")
    if renderer == "mitsuba":
        from .reference import render_mitsuba

        truth = render_mitsuba(
            augmented, envmap=env, spp=mitsuba_spp, seed=0
        )  # the photo's seed: the same noise where the ball changes nothing
    else:
        fine = build_transport(augmented, n_truth, spp, cache=cache, progress=progress)
        truth = fine.to_image(fine.render_weights(envmap_to_weights(env, fine.omega)))
    inserted = insert_objects(photo, scene, lighting, [ball], progress=progress)
    changed = changed_pixels(photo, truth)

    def rms(image):
        return rms255(truth, image, changed)

    return {
        "truth": truth,
        "panels": [
            ("image without the ball", photo, rms(photo)),
            (f"ball inserted ({label})", inserted.composite, rms(inserted.composite)),
        ],
        "method": label,
        "changed_pixels": int(changed.sum()),
        "rms255_changed": rms(inserted.composite),
        "rms255_changed_without": rms(photo),
    }


def run_demo(out, *, quick=False, cache=True, progress=True, log=print):
    """Run the demo and write ``report.html``, ``report.md``, ``results.json`` and figures into ``out``.

    Parameters
    ----------
    out : path-like
        Output folder (created).
    quick : bool
        64² images and N = 300 for every method (a smoke test), instead of 128² and each method's
        grid (`Method.default_directions`: 977 for the paper's methods, 1500 for sparse).
    cache : bool or path-like
        Transport cache (see `build_transport`).

    Returns
    -------
    dict
        The summary written to ``results.json``.
    """
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # quick: one small grid for every method; otherwise each method's own (`Method.default_directions`)
    size, quick_dirs, n_truth, spp, mitsuba_spp = (64, 300, 1200, 4, 256) if quick else (128, None, 3908, 4, 1024)
    paper_grid = quick_dirs or PAPER_DIRECTIONS
    env = bundled_probe(DEMO_PROBE)
    scenes = {name: builtin_scene(name, size, size) for name in (DEMO_SCENE, TRANSFER_SCENE)}
    fits = {}  # (scene name, N) -> the fitting transport, built once

    def fit_transport(name, n_dirs):
        if (name, n_dirs) not in fits:
            fits[name, n_dirs] = build_transport(scenes[name], n_dirs, spp, cache=cache, progress=progress)
        return fits[name, n_dirs]

    renderer = truth_renderer()
    truth = {}  # scene name -> the truth image (H, W, 3)
    for name, scene in scenes.items():
        if renderer == "mitsuba":
            from .reference import render_mitsuba

            log(f"[demo] {name}: truth by Mitsuba 3 path tracing ({mitsuba_spp} spp, direct light), {size}x{size}")
            truth[name] = render_mitsuba(scene, envmap=env, spp=mitsuba_spp, seed=0)
        else:
            log(f"[demo] {name}: truth from a finer transport N={n_truth} (Mitsuba not available), {size}x{size}")
            fine = build_transport(scene, n_truth, spp, cache=cache, progress=progress)
            truth[name] = fine.to_image(fine.render_weights(envmap_to_weights(env, fine.omega)))

    src = fit_transport(DEMO_SCENE, paper_grid)  # the paper's grid: the masks and the coefficient plot
    rows, lightings, recovered, transferred, fitted_on = [], [], [], [], {}
    for label, name, params in comparison():
        method = get_method(name, **params)
        n_dirs = quick_dirs or method.default_directions
        on_src, on_dst = fit_transport(DEMO_SCENE, n_dirs), fit_transport(TRANSFER_SCENE, n_dirs)
        log(f"[demo] {label}: fitting on N={n_dirs}, spp {spp} ...")
        seen, target = on_src.from_image(truth[DEMO_SCENE]), on_dst.from_image(truth[TRANSFER_SCENE])
        lighting = method.fit(on_src, seen)
        lighting.save(out / "lights" / f"{name}{params.get('max_sources', '')}.json")
        # images of the lighting (DESIGN.md §9)
        rec, tra = on_src.from_image(lighting.render(on_src)), on_dst.from_image(lighting.render(on_dst))
        e_rec, e_tra = image_errors(seen, rec), image_errors(target, tra)
        t_solve = lighting.timings.get("solve_s", 0.0) + lighting.timings.get("basis_s", 0.0)
        rows.append(
            {
                "method": label,
                "n_directions": n_dirs,
                "recovery_rms255": e_rec["rms255"],
                "recovery_rel_l2": e_rec["rel_l2"],
                "transfer_rms255": e_tra["rms255"],
                "transfer_rel_l2": e_tra["rel_l2"],
                "n_sources": lighting.n_sources,
                "fit_s": t_solve,
                "params": lighting.params,
            }
        )
        lightings.append((label, lighting))
        fitted_on[label] = on_src
        recovered.append((label, on_src.to_image(rec), e_rec["rms255"]))
        transferred.append((label, on_dst.to_image(tra), e_tra["rms255"]))
        log(f"[demo]   recovery RMS {e_rec['rms255']:.2f}, transfer RMS {e_tra['rms255']:.2f}, {t_solve:.2f} s")
    dst = fit_transport(TRANSFER_SCENE, paper_grid)
    seen_image = src.to_image(src.from_image(truth[DEMO_SCENE]))  # the geometry pixels, the rest 0
    target_image = dst.to_image(dst.from_image(truth[TRANSFER_SCENE]))

    figs = {
        "recovery": save_panels(
            out / "recovery.png",
            seen_image,
            recovered,
            title=f"Recovery: {DEMO_SCENE} under {DEMO_PROBE}",
            mask=src.mask,
        ),
        "transfer": save_panels(
            out / "transfer.png",
            target_image,
            transferred,
            title=f"Transfer: lighting from {DEMO_SCENE} rendered on {TRANSFER_SCENE}",
            mask=dst.mask,
        ),
        "lights": save_hemisphere_lights(
            out / "lights.png",
            env,
            [(lab, g) for lab, g in lightings if g.n_sources],
            title=f"Recovered directional sources over the probe {DEMO_PROBE} (upper hemisphere)",
        ),
        "coefficients": save_coefficients(
            out / "coefficients.png",
            src,
            [(lab, g) for lab, g in lightings if g.n_sources and lab in ("NNL (300 DS)", "paper", "sparse")],
            title="Source irradiance per grid direction (paper Fig. 2)",
        ),
    }
    sparse = next((g for lab, g in lightings if lab == "sparse"), None)
    if sparse is not None:
        figs["observability"] = save_observability(out / "observability.png", fitted_on["sparse"], sparse)
    label, lighting = next(
        ((lab, g) for lab, g in lightings if lab == "sparse"),
        next((lab, g) for lab, g in lightings if lab == "paper"),
    )
    log(f"[demo] insertion: a ball on the plate under the {label} lighting")
    insertion = _insert_ball(
        scenes[DEMO_SCENE],
        spp,
        seen_image,
        lighting,
        label,
        env,
        renderer,
        n_truth,
        mitsuba_spp,
        cache,
        progress,
    )
    figs["insertion"] = save_panels(
        out / "insertion.png",
        insertion.pop("truth"),
        insertion.pop("panels"),
        title=f"Insertion, {label} lighting (RMS over the pixels the ball changes)",
    )

    table = markdown_table(
        ["method", "recovery RMS", "recovery rel. L2", "transfer RMS", "transfer rel. L2", "sources", "fit (s)"],
        [
            [
                r["method"],
                r["recovery_rms255"],
                r["recovery_rel_l2"],
                r["transfer_rms255"],
                r["transfer_rel_l2"],
                r["n_sources"],
                r["fit_s"],
            ]
            for r in rows
        ],
    )
    truth_text = (
        f"Mitsuba 3 path tracing ({mitsuba_spp} spp, direct light only, as the paper's model)"
        if renderer == "mitsuba"
        else f"a finer transport, N = {n_truth} (Mitsuba is not installed)"
    )
    by_grid = {}
    for r in rows:
        by_grid.setdefault(r["n_directions"], []).append(r["method"])
    grids = "; ".join(f"N = {n} directions ({', '.join(labels)})" for n, labels in by_grid.items())
    setup = (
        f"Scene {DEMO_SCENE} ({size}x{size}, {src.n_pixels} geometry pixels) under the bundled CC0 probe {DEMO_PROBE} "
        f"(RGB). Methods fit a transport of {grids}, spp {spp}; the truth comes from {truth_text}. "
        f"Transfer: each recovered lighting rendered on {TRANSFER_SCENE}. RMS is the paper's metric on the scale where "
        "the truth's maximum over geometry pixels is 255; rel. L2 = ||I - I'|| / ||I||. Fit time excludes ray tracing."
    )
    sections = [
        ("Setup", setup, []),
        ("Results", table, []),
        (
            "Recovery",
            "Top: truth and each method's re-rendering; bottom: absolute error (shared scale).",
            [figs["recovery"].name],
        ),
        (
            "Transfer",
            "The lighting recovered from the teacup, rendered on the table and chairs.",
            [figs["transfer"].name],
        ),
        (
            "Recovered lights",
            "Directional sources of each method over the probe they came from.",
            [figs["lights"].name],
        ),
        (
            "Coefficients",
            "Irradiance of each directional source (compare the paper's Fig. 2).",
            [figs["coefficients"].name],
        ),
    ]
    if "observability" in figs:
        sections.append(
            (
                "What the image cannot tell",
                "How well light from each direction is observed in this image.",
                [figs["observability"].name],
            )
        )
    sections.append(
        (
            "Insertion (augmented reality)",
            f"A virtual ball rendered into the teacup image under the recovered {insertion['method']} lighting, with "
            "its "
            "shadows, by differential rendering (`sparselight insert`), beside the truth renderer's image of the scene "
            "with "
            f"the ball. RMS over the {insertion['changed_pixels']} pixels the ball changes: "
            f"{insertion['rms255_changed']:.2f} inserted, {insertion['rms255_changed_without']:.2f} for the image "
            "without it.",
            [figs["insertion"].name],
        )
    )
    write_html(out / "report.html", f"sparselight demo: {DEMO_SCENE} under {DEMO_PROBE}", sections)
    md = "\n\n".join(f"## {h}\n\n{t}\n\n" + "\n".join(f"![{h}]({i})" for i in imgs) for h, t, imgs in sections)
    (out / "report.md").write_text(f"# sparselight demo\n\n{md}\n")
    summary = {
        "report": str(out / "report.html"),
        "scene": DEMO_SCENE,
        "transfer_scene": TRANSFER_SCENE,
        "probe": DEMO_PROBE,
        "size": size,
        "n_directions": {r["method"]: r["n_directions"] for r in rows},
        "truth": renderer,
        "spp": spp,
        "methods": rows,
        "insertion": insertion,
        "wall_s": time.perf_counter() - t_start,
    }
    write_json(out / "results.json", summary)
    log(f"[demo] report: {out / 'report.html'} ({summary['wall_s']:.0f} s)")
    return summary
