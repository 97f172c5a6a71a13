"""The report of ``sparselight experiment photos`` (`photos.run_photo_experiments`): figures, tables, text."""

import numpy as np

from ..io import atomic_write
from ..plot import pyplot, save_figure, save_panels
from ..report import markdown_table, write_html
from .photos import (
    BOUNCES,
    CLICK_SIGMA_PX,
    FIG13_OBJECT,
    JPEG_QUALITY,
    OBJECTS,
    PAPER_FIG13_REAL_PLATEAU,
    PAPER_TABLE4,
    PAPER_TABLE5,
    ROBUST_LOSS,
    TABLE_DESCRIPTION,
    TRANSFER_PAIRS,
    ORACLE_METHODS,
)

__all__ = ["write_figures", "write_report"]


# -- figures -----------------------------------------------------------------------------------------------------


def _fig_photos(path, shots, title):
    """Each JPEG as shot, with the clicked points and the registered projections; below, the excluded pixels."""
    plt = pyplot()
    n = len(shots)
    fig, axes = plt.subplots(2, n, figsize=(3.3 * n, 6.9), squeeze=False)
    for i, s in enumerate(shots):
        ax = axes[0, i]
        ax.imshow(s["jpeg"], interpolation="nearest")
        h, w = s["jpeg"].shape[:2]
        ax.plot(s["clicks"][:, 0] - 0.5, s["clicks"][:, 1] - 0.5, "r+", markersize=8, mew=1.2, label="clicked")
        ax.plot(
            s["projected"][:, 0] - 0.5,
            s["projected"][:, 1] - 0.5,
            "o",
            mfc="none",
            mec="cyan",
            markersize=6,
            mew=1.0,
            label="registered camera",
        )
        ax.set_xlim(-0.5, w - 0.5)
        ax.set_ylim(h - 0.5, -0.5)
        ax.set_title(
            f"{s['name']}: photo (JPEG q{JPEG_QUALITY})\nreprojection RMS {s['reprojection_px']:.2f} px", fontsize=9
        )
        ax.legend(fontsize=6, loc="lower right")
        ax.set_xticks([])
        ax.set_yticks([])
        ax = axes[1, i]
        over = np.asarray(s["jpeg"], dtype=np.float64) / 255.0 * 0.6
        over[s["saturated"]] = [1.0, 0.0, 1.0]
        over[s["dark"]] = [0.0, 0.4, 1.0]
        ax.imshow(over, interpolation="nearest")
        ax.set_title(
            f"excluded: {int(s['saturated'].sum())} saturated (magenta),\n{int(s['dark'].sum())} dark (blue) of "
            f"{s['n_pixels']} pixels",
            fontsize=9,
        )
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _fig_weights(path, panels, title):
    """Robust per-pixel weights (0 = ignored, 1 = full weight) of one method per object."""
    plt = pyplot()
    n = len(panels)
    fig, axes = plt.subplots(1, n, figsize=(3.3 * n, 3.5), squeeze=False)
    im = None
    for ax, (label, image) in zip(axes[0], panels):
        im = ax.imshow(image, cmap="viridis", vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(label, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    if im is not None:
        fig.colorbar(im, ax=axes[0].tolist(), fraction=0.02, pad=0.01, label="IRLS weight")
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def _fig13(path, ks, curves, title):
    """RMS vs sources kept; y from the data (the paper's right panel spans ≈ 7–13)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for label, rms, style in curves:
        ax.plot(ks[: len(rms)], rms, style, label=label, linewidth=1.2, markersize=4)
    lo = min(min(r) for _, r, _ in curves)
    hi = max(max(r) for _, r, _ in curves)
    ax.set_ylim(max(0.0, lo - 0.15 * (hi - lo) - 0.5), hi + 0.15 * (hi - lo) + 0.5)
    ax.axvline(PAPER_FIG13_REAL_PLATEAU, color="gray", linestyle=":", linewidth=1)
    ax.text(PAPER_FIG13_REAL_PLATEAU, ax.get_ylim()[1], " paper: flat after ≈ 180", fontsize=7, va="top", color="gray")
    ax.set_xlabel("number of directional sources kept")
    ax.set_ylabel("RMS (255 scale)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path)


def _fig_harmonics(path, transport, title):
    """The first nine harmonic images (paper Fig. 9), each scaled to its own range."""
    plt = pyplot()
    H = transport.harmonic_images(2)
    fig, axes = plt.subplots(1, 9, figsize=(15, 2.0), squeeze=False)
    for j, ax in enumerate(axes[0]):
        img = transport.to_image(H[:, j])
        lo, hi = float(H[:, j].min()), float(H[:, j].max())
        ax.imshow((img - lo) / max(hi - lo, 1e-30), cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(f"Y{j}", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


# -- tables -------------------------------------------------------------------------------------------------------


def _f(v, fmt="{:.2f}"):
    return "—" if v is None else fmt.format(v)


def _secs(v):
    return "—" if v is None else (f"{v:.2f}" if v < 100 else f"{v:.0f}")


def write_figures(out, cfg, fitdata, shots, recs, transfer_imgs, weights, fig13):
    """The experiment's PNG figures in ``out``; their paths.

    The photos, Figs. 9–11 and 13 analogs, the robust weights.
    """
    figs = []
    figs.append(
        _fig_photos(
            out / "photos.png",
            shots,
            f"The synthesised photos: Mitsuba, glossy table, {BOUNCES} bounces, noise, 8-bit sRGB, JPEG; red +: "
            f"clicked markers (σ = {CLICK_SIGMA_PX} px), cyan o: registered camera",
        )
    )
    for obj in OBJECTS:
        fd = fitdata[obj]
        truth_img = fd["transport"].to_image(fd["photo_gray"])
        mask = fd["prep"].keep_mask
        if recs["plain"].get(obj):
            figs.append(
                save_panels(
                    out / f"fig10_recovery_{obj}.png",
                    truth_img,
                    recs["plain"][obj],
                    mask=mask,
                    title=(
                        f"Fig. 10 analog: {obj} photo (gray, linear) vs each method's re-rendering with the "
                        "registered camera; error on the kept pixels"
                    ),
                )
            )
        if recs["robust"].get(obj):
            figs.append(
                save_panels(
                    out / f"fig10_recovery_{obj}_robust.png",
                    truth_img,
                    [(f"{lab} robust", img, r) for lab, img, r in recs["robust"][obj]],
                    mask=mask,
                    title=f"{obj}: each method inside RobustMethod ({ROBUST_LOSS}, {cfg.robust_iter} reweightings)",
                )
            )
    for src, dst in TRANSFER_PAIRS:
        key = f"{src}->{dst}"
        fd = fitdata[dst]
        if transfer_imgs.get(key):
            figs.append(
                save_panels(
                    out / f"fig11_transfer_{src}_to_{dst}.png",
                    fd["transport"].to_image(fd["photo_gray"]),
                    transfer_imgs[key],
                    mask=fd["prep"].keep_mask,
                    title=(
                        f"Fig. 11 analog: lighting recovered from the {src} photo, rendered on {dst} (its registered "
                        f"camera), vs the {dst} photo"
                    ),
                )
            )
    if weights:
        wl = "paper" if "paper" in weights else next(iter(weights))
        figs.append(
            _fig_weights(
                out / "robust_weights.png",
                [(f"{obj}: {wl} robust", weights[wl][obj]) for obj in OBJECTS if obj in weights[wl]],
                f"Where the robust fit ({ROBUST_LOSS}) stops trusting the photo: final IRLS weights of {wl} "
                "(excluded pixels 0)",
            )
        )
    if fig13.get("status") == "ok":
        figs.append(
            _fig13(
                out / "fig13_sparsity_chair2.png",
                fig13["ks"],
                [("RMS vs the chair2 photo (the paper's measure)", fig13["rms255"], "C0o-")],
                "Fig. 13 right analog: chair2 photo, paper method (one ℓ1 solve, N = "
                f"{fitdata[FIG13_OBJECT]['prep'].transport.n_directions}), k largest sources kept, SH refitted",
            )
        )
    figs.append(
        _fig_harmonics(
            out / "fig9_harmonic_images_chair1.png",
            fitdata["chair1"]["transport"],
            f"Fig. 9 analog: the nine harmonic images of chair1 (registered camera, N = {cfg.n_directions}), each "
            "scaled to its own range",
        )
    )
    return figs


# -- the report -----------------------------------------------------------------------------------------------


def _cell_rms(c, key="rms255"):
    return c.get(key) if isinstance(c, dict) and c.get("status") == "ok" else None


def _pair_table(rows_a, rows_b, key_a, key_b, labels):
    """method | per object: (label_a, label_b) columns from two row lists (plain, robust)."""
    header = ["method"] + [f"{o} {lab}" for o in OBJECTS for lab in labels]
    body = []
    for ra, rb in zip(rows_a, rows_b):
        line = [ra["method"]]
        for o in OBJECTS:
            line += [_f(key_a(ra[o])), _f(key_b(rb[o]))]
        body.append(line)
    return markdown_table(header, body)


def write_report(out, results, cfg):
    """report.md and report.html in ``out``, from ``results`` (the contents of results.json)."""
    cf = results["config"]
    t4, t4r, t5 = results["table4"], results["table4_robust"], results["table5"]

    def paper4(row, obj, i):
        p = PAPER_TABLE4.get(row.get("paper_row") or "", {}).get(obj)
        return None if p is None else p[i]

    def mean(values):
        v = [x for x in values if x is not None]
        return sum(v) / len(v) if len(v) == len(values) else None

    # Table 4: RMS, ours beside the paper's; then run times
    header = ["method"] + [h for o in OBJECTS for h in (f"{o}", "paper")] + ["mean", "paper mean"]
    rows = []
    for r in t4:
        ours = [_cell_rms(r[o]) for o in OBJECTS]
        theirs = [paper4(r, o, 0) for o in OBJECTS]
        rows.append(
            [r["method"]] + [_f(v) for pair in zip(ours, theirs) for v in pair] + [_f(mean(ours)), _f(mean(theirs))]
        )
    table4 = markdown_table(header, rows)
    header = ["method"] + [f"{o} fit (s)" for o in OBJECTS] + [f"paper {o} (s)" for o in OBJECTS]
    table4_times = markdown_table(
        header,
        [
            [r["method"]]
            + [_secs(_cell_rms(r[o], "fit_s")) for o in OBJECTS]
            + [_secs(paper4(r, o, 1)) for o in OBJECTS]
            for r in t4
        ],
    )

    # robust fits
    trusted_plain = lambda c: c.get("rms255_trusted_pixels") if c.get("status") == "ok" else None  # noqa: E731
    robust_all = _pair_table(t4, t4r, _cell_rms, _cell_rms, ("plain", "robust"))
    robust_trusted = _pair_table(
        t4, t4r, trusted_plain, lambda c: _cell_rms(c, "rms255_trusted_pixels"), ("plain", "robust")
    )
    ref = lambda c: _cell_rms(c, "rms255_vs_lambertian_reference")  # noqa: E731
    robust_ref = _pair_table(t4, t4r, ref, ref, ("plain", "robust"))
    header = ["method"] + [h for o in OBJECTS for h in (f"{o} robust fit (s)", "reweightings", "pixels < ½ weight")]
    robust_cost = markdown_table(
        header,
        [
            [rr["method"]]
            + [
                v
                for o in OBJECTS
                for v in (
                    _secs(_cell_rms(rr[o], "fit_s")),
                    str(rr[o].get("n_reweighted", "—")),
                    str(rr[o].get("n_downweighted", "—")),
                )
            ]
            for rr in t4r
        ],
    )
    deltas = [
        (
            _cell_rms(rr[o]) - _cell_rms(r[o]),
            _cell_rms(rr[o], "rms255_trusted_pixels") - trusted_plain(r[o]),
            ref(rr[o]) - ref(r[o]),
        )
        for r, rr in zip(t4, t4r)
        for o in OBJECTS
        if _cell_rms(r[o]) is not None and _cell_rms(rr[o]) is not None
    ]
    if deltas:
        d = np.array(deltas)
        delta_text = (
            f"Over {len(d)} (method, object) pairs, robust minus plain: vs the photo on all kept pixels "
            f"{d[:, 0].mean():+.2f} on average (range {d[:, 0].min():+.2f} … {d[:, 0].max():+.2f}); on the trusted "
            f"pixels {d[:, 1].mean():+.2f} ({d[:, 1].min():+.2f} … {d[:, 1].max():+.2f}); vs the Lambertian "
            f"reference {d[:, 2].mean():+.2f} ({d[:, 2].min():+.2f} … {d[:, 2].max():+.2f})."
        )
    else:
        delta_text = "No method was fitted both ways."

    # Table 5
    keys = [f"{a}->{b}" for a, b in TRANSFER_PAIRS]
    header = ["method"] + [h for k in keys for h in (k.replace("->", " → "), "robust", "paper")]
    rows = []
    for r in t5:
        p = PAPER_TABLE5.get(r.get("paper_row") or "")
        rows.append(
            [r["method"]]
            + [
                v
                for i, k in enumerate(keys)
                for v in (_f(_cell_rms(r[k]["plain"])), _f(_cell_rms(r[k]["robust"])), _f(None if p is None else p[i]))
            ]
        )
    table5 = markdown_table(header, rows)

    reg = results["registration"]
    header = [
        "object",
        "markers",
        "reprojection RMS (px)",
        "camera centre error (mm)",
        "(% of distance)",
        "rotation error (°)",
        "object points moved, RMS (px)",
        "max (px)",
    ]
    reg_table = markdown_table(
        header,
        [
            [
                o,
                str(r["n_points"]),
                r["reprojection_rms_px"],
                f"{1000 * r['centre_error']:.1f}",
                f"{100 * r['centre_error_rel']:.2f}",
                f"{r['rotation_error_deg']:.3f}",
                r["displacement_rms_px"],
                r["displacement_max_px"],
            ]
            for o, r in reg.items()
        ],
    )
    ph = results["photos"]
    header = ["object", "pixels", "kept", "saturated", "dark", "photo vs clean render", "photo vs Lambertian reference"]
    photo_table = markdown_table(
        header,
        [
            [
                o,
                str(p["n_pixels"]),
                str(p["n_kept"]),
                f"{p['excluded']['saturated']} ({100 * p['saturated_fraction']:.2f}%)",
                str(p["excluded"]["dark"]),
                p["rms255_photo_vs_clean_render"],
                p["rms255_photo_vs_lambertian_reference"],
            ]
            for o, p in ph.items()
        ],
    )
    eb = results["error_budget"]
    oracle = [lab for lab in ORACLE_METHODS if all(lab in eb[o] for o in OBJECTS)]
    header = ["object", "photo noise (vs clean render)", "span floor, true camera", "span floor, registered"] + [
        f"{lab}: registered → true camera" for lab in oracle
    ]
    budget_table = markdown_table(
        header,
        [
            [o, ph[o]["rms255_photo_vs_clean_render"], eb[o]["floor_true_camera"], eb[o]["floor_registered"]]
            + [f"{_f(eb[o][lab]['registered'])} → {_f(eb[o][lab]['true_camera'])}" for lab in oracle]
            for o in OBJECTS
        ],
    )

    f13 = results["fig13"]
    if f13.get("status") == "ok":
        fig13_table = markdown_table(
            ["kept sources"] + [str(k) for k in f13["ks"]], [["RMS vs photo"] + [f"{v:.2f}" for v in f13["rms255"]]]
        )
        best = min(f13["rms255"])
        flat = next(
            k for k, v in zip(f13["ks"], f13["rms255"]) if v <= best + 0.05 * (max(f13["rms255"]) - best) + 1e-9
        )
        fig13_text = (
            f"One ℓ1 solve of the paper's method with all N = {cfg.n_directions} sources on the chair2 photo; for "
            "each k the k largest x_k = s_k‖R_k‖ are kept and the SH part refitted (what max_sources = k does; "
            "check: k = 100 reproduces the Table-4 fit to RMS "
            f"{f13.get('check_k100_vs_table4_rms255', float('nan')):.2g}). {f13['n_nonzero']} x_k are positive "
            "before truncation (an interior-point solution: all positive, most tiny). Ours is within 5% of its "
            f"final drop from k = {flat} on, at RMS {best:.2f}; the paper's curve (right panel of its Fig. 13) falls "
            f"from ≈ 12.5 to ≈ 7.5 and stays flat after ≈ {PAPER_FIG13_REAL_PLATEAU} sources. Dropping sources "
            "without re-solving their irradiances (as max_sources does) need not lower the error monotonically. The "
            "paper's axis reads 'number of possible directional sources'; like the synthetic Fig. 13 of the paper "
            "experiments, we read it as the number kept.\n\n" + fig13_table
        )
    else:
        fig13_text = f"Not available: {f13.get('status')}"

    unavailable = [
        f"{lab} ({info['reason']})" for lab, info in results["methods"].items() if info["status"] == "unavailable"
    ]
    failures = [
        f"{r['method']} on {o}: {r[o]['status']}"
        for tab in (t4, t4r)
        for r in tab
        for o in OBJECTS
        if r[o].get("status") != "ok"
    ]
    probe = results["probe"]
    load = results["machine"]
    setup = (
        "We have no photographs of the paper's 3-D-printed objects, so the photos are synthesised to break the model "
        "the way photos do:\n"
        f"- Renderer: Mitsuba 3 ({cf['mitsuba_variant']}), {cf['mitsuba_spp']} spp, {BOUNCES} surface interactions "
        f"per path (interreflections included; the methods' model has none), {cfg.size}×{cfg.size} pixels.\n"
        f"- Table: the ground plane is slightly glossy ({TABLE_DESCRIPTION}), the objects Lambertian 0.8; the "
        "methods assume a Lambertian 0.8 table (paper Sec. 6.3.4: 'the ground plane ... may not be ideally "
        "Lambertian').\n"
        f"- Light: probe {probe['name']} ({probe['source']}, {probe['size'][0]}×{probe['size'][1]}), turned "
        f"{probe['rotate_deg']:+.0f}° about z so that its windows stand behind the objects; chair1, chair2 and the "
        "couch all under exactly the same light (Sec. 6.3.1).\n"
        f"- Camera: one exposure for the shoot ({cf['exposure_percentile']:.0f}th percentile of chair1's linear "
        f"values ↦ {cf['exposure_target']}), shot noise (variance {cf['shot_noise_var_per_unit']}·v) + read noise "
        f"(σ {cf['read_noise_sigma']}), clipping, sRGB, 8 bits, JPEG quality {cf['jpeg_quality']} (Pillow, "
        "4:2:0). Seeded; the Mitsuba renders are cached.\n"
        "- Registration (Sec. 6.3.2): markers (8 chair corners, 7 couch balls) clicked at their projections + "
        f"N(0, {cf['click_sigma_px']}² px²) noise → POINTS.json → register_camera (6-parameter pose, known "
        f"intrinsics) → CAMERA.json. The fitting transport (N = {cfg.n_directions}, {cfg.spp} sub-pixel samples) "
        "is built with the REGISTERED camera.\n"
        "- Fitting: each JPEG read back (sRGB-decoded), prepare_photo drops saturated (any channel ≥ 254) and "
        "near-black pixels, images gray (mean of linear RGB) as the paper's. Every method of the comparison, with "
        f"one parameter set, plainly and inside RobustMethod ({ROBUST_LOSS} IRLS, {cfg.robust_iter} "
        "reweightings).\n"
        "- RMS: the paper's metric, vs the photo's own linear values on the kept pixels (the paper compares "
        "against its photo), on the scale where the photo's maximum there is 255.\n"
        "- Times: a method's own timings (basis + solve; ray tracing excluded), on this machine's "
        f"{load['cpus']} cores, shared with other developers' jobs (load average {load['loadavg_start'][0]:.1f} "
        f"at the start, {load['loadavg_end'][0]:.1f} at the end), so they may be inflated; the paper's are MATLAB "
        "on a 1.73 GHz Core Duo.\n"
        f"- Methods unavailable: {', '.join(unavailable) or 'none'}. Fits that failed: "
        f"{', '.join(failures) or 'none'}."
    )

    robust_text = (
        f"Each method inside RobustMethod ({ROBUST_LOSS}, MAD scale, {cfg.robust_iter} reweightings). A robust fit "
        "gives up on highlights, edges misplaced by the registration and shadow boundaries on purpose, so against "
        "the photo on all kept pixels it can only lose; it is judged by the pixels it trusts (weight ≥ ½ in its "
        "final round; the same pixel set for both fits) and by the transfer (Table 5). "
        + delta_text
        + "\n\n(a) RMS vs the photo, all kept pixels\n\n"
        + robust_all
        + "\n\n(b) RMS vs the photo on the robust fit's trusted pixels\n\n"
        + robust_trusted
        + (
            "\n\n(c) RMS vs the Lambertian direct-light reference (Mitsuba, same light and exposure, table "
            "Lambertian 0.8, no interreflections: the image the true light gives under the methods' own model; "
            "dominated by the interreflections every method folds into its light)\n\n"
        )
        + robust_ref
        + "\n\n(d) cost\n\n"
        + robust_cost
    )
    photo_text = (
        "Saturated pixels, and the photo's distance from its clean render (sensor noise + 8 bits + JPEG) and from "
        "the Lambertian direct-light reference (gloss + interreflections), as RMS on the 255 scale over the kept "
        "pixels.\n\n" + photo_table
    )
    budget_text = (
        "Span floor: the least-squares image over any real lighting on the N grid directions (any sign), a lower "
        "bound for every method here. With the true camera it holds the model's misfit (gloss, interreflections, the "
        "transport's pixel sampling) and the noise; with the registered camera, the registration error as well. "
        "Right: the same methods refitted with the true camera's transport.\n\n" + budget_table
    )
    figs = results["figures"]

    def pick(prefix):
        return [f for f in figs if f.startswith(prefix)]

    sections = [
        ("Setup", setup, []),
        ("The photos", photo_text, pick("photos")),
        (
            "Registration (Sec. 6.3.2)",
            "The registered camera against the true one (known only because we made the photos). 'Object points "
            "moved': how far the objects' vertices project apart under the two cameras — the misregistration the fit "
            "sees. Few clicks fix the pose along the viewing direction loosely, but the image barely moves.\n\n"
            + reg_table,
            [],
        ),
        (
            "Table 4: recovery RMS, ours vs the paper's",
            "The paper's one NNL row is matched to NNL (100 DS) (Fig. 10: NNL uses 100 sources); 'paper' is the "
            "paper's 'Proposed'. Truth panels show the photo (gray, linear); error images only on the kept "
            "pixels.\n\n" + table4 + "\n\nRun times (s)\n\n" + table4_times,
            [f for f in pick("fig10_recovery_") if not f.endswith("_robust.png")],
        ),
        ("Where the error comes from", budget_text, []),
        (
            "Table 4, robust fits",
            robust_text,
            [f for f in pick("fig10_recovery_") if f.endswith("_robust.png")] + pick("robust_weights"),
        ),
        (
            "Table 5: transfer RMS, ours vs the paper's",
            "Lighting recovered from one photo, rendered on the other object with ITS registered camera, "
            "compared with the other photo on its kept pixels.\n\n" + table5,
            pick("fig11_"),
        ),
        ("Fig. 13 (right): RMS vs number of directional sources, chair2 photo", fig13_text, pick("fig13_")),
        (
            "Fig. 9: harmonic images",
            "The nine harmonic images of chair1 (cast shadows included), each scaled to its own range [min, max].",
            pick("fig9_"),
        ),
        (
            "Run",
            f"Wall time {results['wall_s']:.0f} s. Steps (s): "
            + ", ".join(f"{k} {v:.1f}" for k, v in results["timings_s"].items())
            + ".",
            [],
        ),
    ]
    title = "sparselight: the paper's real-data experiments on synthesised photos (Sec. 6.3–6.4)" + (
        " — quick run" if cfg.quick else ""
    )
    write_html(out / "report.html", title, sections)
    md = "\n\n".join(f"## {h}\n\n{txt}\n\n" + "\n".join(f"![{h}]({i})" for i in imgs) for h, txt, imgs in sections)
    atomic_write(out / "report.md", lambda tmp: tmp.write_text(f"# {title}\n\n{md}\n"))
