"""What `sparselight.experiments.paper` writes: its figures, its tables and its report.

Nothing here computes a result. `write_figures` draws the PNG figures of the paper's synthetic
experiments (Figs. 1, 2, 4, 5–7, 12, 13 and the gap panels) from the arrays the run computed;
`write_report` writes ``report.md`` and ``report.html`` from the results (the dict saved as
``results.json``), with the paper's numbers (``results["paper"]``) beside ours.

Images are gray, as in the run: a transport image is (d,) over the geometry pixels and
``Transport.to_image`` makes it (H, W). This module does not import `sparselight.experiments.paper`
(that module imports this one): what the writers need of the run is passed to them.
"""

import numpy as np

from ..io import atomic_write
from ..plot import pyplot, save_figure, save_panels, save_stems, tonemap
from ..report import markdown_table, write_html

__all__ = ["write_figures", "write_report", "TRANSFER_KEYS"]

PAPER_FIG13_PLATEAU = 50  # Sec. 6.4: "after ≈ 50 directional sources the error remains constant" (grace)
TRANSFER_KEYS = (
    "teacup->table-chairs",
    "table-chairs->teacup",
)  # Table 3's two directions, in the paper's column order (as PAPER_TABLE3)


# -- figures ----------------------------------------------------------------------------------------
def _off(ax):
    """No ticks on an image panel."""
    ax.set_xticks([])
    ax.set_yticks([])


def _fig1(path, images, spectra, title):
    """Flagpole under 1…32 sources (shared tone map) and PCA spectra of source images (paper Fig. 1).

    images : list of (label, (H, W) image); spectra : list of (label, (n,) PCA variances, descending, line style).
    Writes the PNG ``path``; returns its path.
    """
    plt = pyplot()
    fig = plt.figure(figsize=(14, 6.6))
    gs = fig.add_gridspec(
        2, len(images), height_ratios=[2.5, 3.0], hspace=0.28, left=0.05, right=0.98, top=0.9, bottom=0.08, wspace=0.08
    )
    # one exposure for all six: the lit ground (the median pixel, the same under every set of
    # sources since the total irradiance is fixed) at 70% of white, so shadows read as darker gray
    white = float(np.median(np.concatenate([img.ravel() for _, img in images]))) / 0.7
    for i, (label, img) in enumerate(images):
        ax = fig.add_subplot(gs[0, i])
        ax.imshow(tonemap(img, white), cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(f"({'abcdef'[i] if i < 6 else i}) {label}", fontsize=9)
        _off(ax)
    bottom = gs[1, :].subgridspec(1, 2, wspace=0.22)
    ax1 = fig.add_subplot(bottom[0, 0])
    ax2 = fig.add_subplot(bottom[0, 1])
    for label, ev, style in spectra:
        n = min(len(ev), 300)
        ax1.semilogy(np.arange(1, n + 1), ev[:n] / ev[0], style, label=label, linewidth=1.2)
        ax2.plot(np.arange(1, len(ev) + 1), np.cumsum(ev) / ev.sum(), style, label=label, linewidth=1.2)
    ax1.set_xlabel("principal component i")
    ax1.set_ylabel("λ_i / λ_1 (normalised eigenvalue)")
    ax1.set_title("PCA of mean-subtracted directional source images", fontsize=9)
    ax1.set_ylim(1e-4, 1.5)
    ax2.set_xscale("log")
    ax2.set_xlabel("number of principal components")
    ax2.set_ylabel("fraction of variance explained")
    ax2.axhline(0.9, color="0.6", linewidth=0.7, linestyle=":")
    ax2.set_title("cumulative: cast shadows need many components", fontsize=9)
    ax2.legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=10)
    return save_figure(fig, path)


def _fig4(path, rows, title):
    """The nine harmonic images per scene, each scaled to its own range (paper Fig. 4).

    rows : list of (scene label, (H, W, 9) harmonic images, (H, W) bool geometry mask). Returns the PNG's path.
    """
    plt = pyplot()
    names = ["Y₀₀", "Y₁,₋₁", "Y₁₀", "Y₁₁", "Y₂,₋₂", "Y₂,₋₁", "Y₂₀", "Y₂₁", "Y₂₂"]
    fig, axes = plt.subplots(len(rows), 9, figsize=(15, 1.9 * len(rows) + 0.5), squeeze=False)
    for r, (label, images, mask) in enumerate(rows):
        for j in range(9):
            ax = axes[r, j]
            img = images[..., j]
            v = img[mask]
            lo, hi = float(v.min()), float(v.max())
            shown = np.where(mask, (img - lo) / max(hi - lo, 1e-30), np.nan)
            ax.imshow(shown, cmap="gray", vmin=0, vmax=1, interpolation="nearest")
            ax.set_title(f"{names[j]}  [{lo:.2g}, {hi:.2g}]", fontsize=7)
            _off(ax)
        axes[r, 0].set_ylabel(label, fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _overview(path, rows, title):
    """Paper-style grid (Figs. 5, 6): one row per probe, truth then every method; one tone map per row.

    rows : list of (row label, truth (H, W), [(label, (H, W) image, rms)]). Returns the PNG's path.
    """
    plt = pyplot()
    n_cols = 1 + max(len(est) for _, _, est in rows)
    fig, axes = plt.subplots(len(rows), n_cols, figsize=(1.75 * n_cols, 1.95 * len(rows) + 0.4), squeeze=False)
    for r, (row_label, truth, estimates) in enumerate(rows):
        v = np.asarray(truth)[np.asarray(truth) > 0]
        white = float(np.percentile(v, 99.5)) if v.size else 1.0
        for c in range(n_cols):
            ax = axes[r, c]
            _off(ax)
            if c == 0:
                ax.imshow(tonemap(truth, white), cmap="gray", vmin=0, vmax=1, interpolation="nearest")
                ax.set_title("truth", fontsize=8)
                ax.set_ylabel(row_label, fontsize=8)
            elif c - 1 < len(estimates):
                label, img, rms = estimates[c - 1]
                ax.imshow(tonemap(img, white), cmap="gray", vmin=0, vmax=1, interpolation="nearest")
                ax.set_title(f"{label}\nRMS {rms:.2f}", fontsize=8)
            else:
                ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def _fig13(path, panels, title):
    """RMS vs number of directional sources kept (paper Fig. 13).

    panels : list of (panel title, [(label, ks, rms per k, line style)]). Returns the PNG's path.
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 3.6), squeeze=False)
    for ax, (ptitle, curves) in zip(axes[0], panels):
        for label, ks, rms, style in curves:
            ax.plot(ks, rms, style, label=label, linewidth=1.2, markersize=4)
        ax.set_xlabel("number of directional sources kept")
        ax.set_ylabel("RMS (255 scale)")
        ax.set_ylim(bottom=0)
        ax.set_title(ptitle, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


# -- tables -----------------------------------------------------------------------------------------
def _fmt_cell(c):
    """A table cell: "RMS (rel. L2)" of a result cell, else its status in a word ("—": not applicable)."""
    if c is None or "rms255" not in c:
        status = (c or {}).get("status", "n/a")
        for word, shown in (
            ("unavailable", "unavailable"),
            ("skipped", "skipped"),
            ("failed", "failed"),
            ("not applicable", "—"),
        ):
            if status.startswith(word):
                return shown
        return "n/a"
    return f"{c['rms255']:.2f} ({c['rel_l2']:.3f})"


def _mean_time(cells, key):
    """Mean of ``key`` (a time in s) over the cells that have it; None if none does."""
    v = [c[key] for c in cells if c and key in c]
    return float(np.mean(v)) if v else None


def _recovery_table(cells, probes, labels, paper):
    """Markdown: per method, RMS (rel. L2) per probe beside the paper's RMS, mean fit/solve time."""
    header = ["method"]
    for p in probes:
        header.append(f"{p['spec'].column}: ours")
        if p["spec"].paper:
            header.append("paper")
    header += ["fit (s)", "solve (s)", "paper (s)"]
    rows = []
    for label in labels:
        row = [label]
        for p in probes:
            c = cells.get(p["spec"].key, {}).get(label)
            row.append(_fmt_cell(c))
            if p["spec"].paper:
                pv = paper.get(label, ({}, None))[0].get(p["spec"].paper)
                row.append(f"{pv:.2f}" if pv is not None else "—")
        all_cells = [cells.get(p["spec"].key, {}).get(label) for p in probes]
        ft, st = _mean_time(all_cells, "fit_s"), _mean_time(all_cells, "solve_s")
        pt = paper.get(label, ({}, None))[1]
        row += [
            f"{ft:.2f}" if ft is not None else "—",
            f"{st:.2f}" if st is not None else "—",
            f"{pt:g}" if pt is not None else "—",
        ]
        rows.append(row)
    return markdown_table(header, rows)


def _transfer_table(cells, labels, paper):
    """Markdown (Table 3): per method, transfer RMS (rel. L2) in both directions beside the paper's.

    ``paper`` is PAPER_TABLE3.
    """
    header = ["method", "teacup → table-chairs: ours", "paper", "table-chairs → teacup: ours", "paper"]
    rows = []
    for label in labels:
        pv = paper.get(label)
        row = [label]
        for i, key in enumerate(TRANSFER_KEYS):
            row.append(_fmt_cell(cells.get(key, {}).get(label)))
            row.append(f"{pv[i]:.2f}" if pv else "—")
        rows.append(row)
    return markdown_table(header, rows)


def _transfer_all_table(transfer_all, probes, labels, means):
    """Markdown: per method, transfer RMS teacup → table-chairs / back under each probe, and the mean."""
    header = ["method"] + [p["spec"].key for p in probes] + ["mean (cases)"]
    rows = []
    for label in labels:
        row = [label]
        for p in probes:
            pair = [transfer_all[p["spec"].key][k].get(label) for k in TRANSFER_KEYS]
            row.append(" / ".join(f"{c['rms255']:.2f}" if c and "rms255" in c else _fmt_cell(c) for c in pair))
        m = means.get(label)
        row.append(f"{m['mean_rms255']:.2f} ({m['cases']})" if m and m["cases"] else "—")
        rows.append(row)
    return markdown_table(header, rows)


def write_figures(
    out,
    cfg,
    *,
    fit,
    truth,
    floors,
    recs,
    pkeys,
    variant,
    transfer_imgs,
    tkey,
    fig1,
    fig1_images,
    spectra,
    fig2,
    fig12_imgs,
    f12key,
    fig13,
):
    """Write the run's PNG figures into ``out``; the list of their paths, in the order of the report.

    Parameters
    ----------
    out : Path
        Output folder.
    cfg : _Config
        The run's configuration (`sparselight.experiments.paper`); ``cfg.n_directions`` is quoted.
    fit : dict
        {scene name: fitting Transport}, in the order of the tables (teacup, table-chairs).
    truth : dict
        truth["renderer" | "in_model"][scene][probe key]: (d,) gray truth image.
    floors : dict
        floors[scene][probe key]: the gap cell (``rms255`` of the transport's own image vs the truth).
    recs : dict
        recs[scene][probe key]: [(label, (H, W) recovery, RMS)] against the renderer's truth (Figs. 5, 6).
    pkeys : list of str
        The probe keys, in column order.
    variant : str or None
        Mitsuba's variant, None when the truth is the fallback.
    transfer_imgs : dict
        transfer_imgs["src->dst"]: [(label, (H, W) image on dst, RMS)] under probe ``tkey`` (Fig. 7).
    tkey : str
        The probe of Table 3 and Fig. 7 (the kitchen stand-in when present).
    fig1, fig1_images, spectra :
        Fig. 1's results (``elevation_deg`` is quoted), [(label, (H, W) flagpole image)] and
        [(label, (n,) PCA variances, line style)].
    fig2 : dict
        Fig. 2's results: coefficients ``x_l1``, ``x_l2`` (and ``x_l1_matched``), (N,) each, their RMS,
        λ's and supports.
    fig12_imgs : tuple or None
        ((H, W) truth, [(label, (H, W) recovery, RMS)]) of Fig. 12 under probe ``f12key``.
    fig13 : dict
        Fig. 13's results: ``ks``, ``probe``, ``photo`` and per image kind its RMS per k.

    Written: fig1_flagpole.png, fig2_l1_vs_l2.png, fig4_harmonic_images.png, fig5_teacup*.png,
    fig6_table-chairs*.png (an overview and one per probe), fig7_transfer_*.png,
    fig12_random_projection.png, fig13_sparsity.png and gap_<scene>_<tkey>.png.
    """
    figs = []
    figs.append(
        _fig1(
            out / "fig1_flagpole.png",
            fig1_images,
            spectra,
            f"Fig. 1: flagpole under n equal directional sources at {fig1['elevation_deg']:.0f}° elevation (total "
            "irradiance fixed; shared tone map). Bottom: PCA spectra of mean-subtracted source images",
        )
    )
    sup = lambda key: f"{fig2[key][0]} above 1% of max, {fig2[key][1]} hold 99% of Σx"  # noqa: E731
    coeffs = [
        (
            f"(a) ℓ1-regularised LS, λ = {fig2['lambda_l1']} (Alg. 1), RMS {fig2['rms_l1']:.2f}\n{sup('support_l1')}",
            fig2["x_l1"],
        )
    ]
    if fig2["matched"] == "l2":
        coeffs.append(
            (
                f"(b) ℓ2-regularised LS, λ₂ = {fig2['lambda_l2']:.3g} (bisected to equal RMS), RMS "
                f"{fig2['rms_l2']:.2f}\n{sup('support_l2')}",
                fig2["x_l2"],
            )
        )
    else:
        coeffs.append(
            (
                f"(b) ℓ2-regularised LS, λ₂ = {fig2['lambda_l2']:.3g} (its least RMS), RMS {fig2['rms_l2']:.2f}\n"
                f"{sup('support_l2')}",
                fig2["x_l2"],
            )
        )
        coeffs.append(
            (
                f"(c) ℓ1, λ = {fig2['lambda_l1_matched']:.3g} (raised to equal (b)'s RMS), RMS "
                f"{fig2['rms_l1_matched']:.2f}\n{sup('support_l1_matched')}",
                fig2["x_l1_matched"],
            )
        )
    figs.append(
        save_stems(
            out / "fig2_l1_vs_l2.png",
            coeffs,
            ylabel="coefficient x_k",
            panel_size=(5.2, 3.2),
            title=(
                f"Fig. 2: coefficients x of the PCA-reduced problem (Eq. 7, m={fig2['n_components']}), teacup under "
                f"{fig2['probe']}, N={fit['teacup'].n_directions}, in-model image; non-negative fits"
            ),
        )
    )
    figs.append(
        _fig4(
            out / "fig4_harmonic_images.png",
            [(name, tr.to_image(tr.harmonic_images(2)), tr.mask) for name, tr in fit.items()],
            f"Fig. 4: the nine harmonic images (cast shadows included) from N={cfg.n_directions} source images, each "
            "scaled to its own range [min, max]",
        )
    )
    for name, fig_no in (("teacup", 5), ("table-chairs", 6)):
        rows = [
            (key, fit[name].to_image(truth["renderer"][name][key]), recs[name][key])
            for key in pkeys
            if recs[name].get(key)
        ]
        if rows:
            figs.append(
                _overview(
                    out / f"fig{fig_no}_{name}.png",
                    rows,
                    f"Fig. {fig_no}: {name}, truth ({'Mitsuba' if variant else 'fallback'}) and each method's "
                    "recovery, one probe per row (tone map shared along a row)",
                )
            )
        for key in pkeys:
            if recs[name].get(key):
                figs.append(
                    save_panels(
                        out / f"fig{fig_no}_{name}_{key}.png",
                        fit[name].to_image(truth["renderer"][name][key]),
                        recs[name][key],
                        title=(
                            f"Fig. {fig_no}: {name} under {key} — truth ({'Mitsuba' if variant else 'fallback'}) vs "
                            "recovery"
                        ),
                        mask=fit[name].mask,
                    )
                )
    for k, imgs in transfer_imgs.items():
        dst = k.split("->")[1]
        figs.append(
            save_panels(
                out / f"fig7_transfer_{k.replace('->', '_to_')}.png",
                fit[dst].to_image(truth["renderer"][dst][tkey]),
                imgs,
                title=f"Fig. 7: lighting recovered from {k.split('->')[0]} under {tkey}, rendered on {dst}",
                mask=fit[dst].mask,
            )
        )
    if fig12_imgs is not None and fig12_imgs[1]:
        figs.append(
            save_panels(
                out / "fig12_random_projection.png",
                fig12_imgs[0],
                fig12_imgs[1],
                title=f"Fig. 12: teacup / {f12key}, PCA vs random (paper: 4.86)",
                mask=fit["teacup"].mask,
            )
        )
    ks, f13key, photo_info = fig13["ks"], fig13["probe"], fig13["photo"]
    panels13 = []
    c13 = []
    for v, style, lab in (
        ("in_model", "C0o-", "in-model image"),
        ("renderer", "C1s-", "Mitsuba image" if variant else "fallback-truth image"),
    ):
        if fig13.get(v, {}).get("status") == "ok":
            c13.append((lab, ks, fig13[v]["rms255"], style))
    panels13.append((f"teacup under {f13key} (synthetic)", c13))
    if fig13.get("photo_like", {}).get("status") == "ok":
        panels13.append(
            (
                f"photo-like image: noise + 8-bit sRGB ({photo_info['rms255_vs_clean']:.2f} RMS from the clean render)",
                [
                    ("vs the photo-like input (what a photo allows)", ks, fig13["photo_like"]["rms255"], "C2o-"),
                    ("vs the clean render", ks, fig13["photo_like"]["rms255_vs_clean_truth"], "C1s--"),
                ],
            )
        )
    figs.append(
        _fig13(
            out / "fig13_sparsity.png",
            panels13,
            "Fig. 13: RMS vs number of directional sources kept (paper method, one ℓ1 solve, largest x_k kept)",
        )
    )
    for name in fit:
        figs.append(
            save_panels(
                out / f"gap_{name}_{tkey}.png",
                fit[name].to_image(truth["renderer"][name][tkey]),
                [
                    (
                        f"transport image, N={cfg.n_directions}",
                        fit[name].to_image(truth["in_model"][name][tkey]),
                        floors[name][tkey]["rms255"],
                    )
                ],
                title=f"Gap, {name} / {tkey}: truth vs the transport's own image",
                mask=fit[name].mask,
            )
        )
    return figs


def write_report(out, results, probe_list, labels, variant, renderer_label, cfg, *, scenes, transfer_probe):
    """Write ``report.md`` and ``report.html`` into ``out`` from the results.

    Parameters
    ----------
    out : Path
        Output folder; the figures named in ``results["figures"]`` are in it.
    results : dict
        What the run saves as ``results.json``; the paper's numbers are read from ``results["paper"]``
        and the peer's row labels from ``results["peer"]["labels"]``.
    probe_list : list of dict
        The probes used (spec, env (H, W, 3), path, source, sha256), in column order.
    labels : list of str
        Row labels of the tables, in order (the compared methods, then the peer's rows).
    variant, renderer_label : str or None, str
        Mitsuba's variant (None: fallback truth) and the truth's description.
    cfg : _Config
        The run's configuration (`sparselight.experiments.paper`).
    scenes : tuple of str
        The two scenes (teacup, table-chairs), in the order of Tables 1 and 2.
    transfer_probe : str
        The probe Table 3 and Fig. 7 name (the kitchen stand-in).
    """
    t = results["tables"]
    paper, peer_labels = results["paper"], results["peer"]["labels"]
    floors, noise = results["truth"]["floor"], results["truth"]["noise_rms255"]
    pkeys = [p["spec"].key for p in probe_list]

    def role(spec):
        if spec.paper and spec.paper != spec.key:
            return "stands in for the paper's " + spec.paper
        return "the paper's own" if spec.paper else "extra, no counterpart in the paper"

    probe_lines = "\n".join(
        f"- {p['spec'].key} ({role(p['spec'])}): {p['source']}, {p['env'].shape[1]}×{p['env'].shape[0]}"
        for p in probe_list
    )
    notes = "\n".join(f"- {n}" for n in results["probe_notes"]) or "- all five probes found"
    params = "\n".join(
        f"- {lab}: `{info['name']}` {info['params'] or '(defaults)'}"
        + (f" — UNAVAILABLE: {info['reason']}" if info["status"] == "unavailable" else "")
        for lab, info in results["methods"].items()
    )
    skipped = "".join(
        f"\n- {lab}: {n} fit(s) skipped, time budget of {cfg.method_budget_s:.0f} s per method used up"
        for lab, n in results["skipped"].items()
    )
    failures = "".join(f"\n- {lab}: {len(v)} fit(s) failed, first: {v[0]}" for lab, v in results["failures"].items())
    setup = (
        "Scenes: builtin teacup (Tables 1, Fig. 5) and table-chairs (Table 2, Fig. 6), "
        f"{cfg.size}×{cfg.size} pixels, gray images (mean of RGB), albedo 0.8.\n"
        f"Methods fit a transport of N = {cfg.n_directions} directions (Fibonacci spiral on the upper hemisphere, "
        f"Ω = 2π/N), {cfg.spp} sub-pixel samples per pixel.\n"
        f"Ground truth: {renderer_label}. Direct light only: the paper's model (Eq. 1) has no interreflections, "
        "so the truth has none either.\n"
        "In-model variant: the truth is the fitting transport's own image under the probe (probe integrated into "
        "the N cells); it shows the error of the method alone. The renderer variant adds what discretising the "
        'light into N cells and our pixel sampling cost (section "Gap, floor and renderer noise").\n'
        "RMS is the paper's metric on the scale where the truth's maximum over geometry pixels is 255; in "
        "parentheses the relative L2 error ||I − I'|| / ||I||.\n"
        "Times: fit (s) = all of a method's own timings (basis projections + solve), solve (s) = the optimisation "
        "alone, averaged over the probes; ray tracing of the transport is excluded, as in the paper. The paper's "
        "times are MATLAB 7.4 on a 1.73 GHz Core Duo laptop. "
        f"This machine's {results['machine']['cpus']} cores are shared with other developers' jobs, so wall "
        "times may be inflated.\n"
        "Probes:\n"
        f"{probe_lines}\n"
        "Notes on probes:\n"
        f"{notes}\n"
        "One parameter set for every scene and probe (no per-table tuning): sparselight.methods.COMPARISON, plus "
        "`sparse` when registered:\n"
        f"{params}{skipped}{failures}\n"
        f'- {" and ".join(peer_labels)}: the modern peer, differentiable rendering (section "The modern peer")'
    ) + (f" — UNAVAILABLE: {results['peer']['reason']}" if results["peer"]["status"] == "unavailable" else "")

    def floor_table():
        header = ["scene"] + [f"{p['spec'].column}" for p in probe_list]
        rend = "Mitsuba" if variant else "fallback truth"
        rows = [
            [f"{name}: gap, transport image vs {rend}"]
            + [f"{floors[name][k]['rms255']:.2f} ({floors[name][k]['rel_l2']:.3f})" for k in pkeys]
            for name in scenes
        ]
        rows += [
            [f"{name}: floor, best image in span(T) vs {rend}"]
            + [f"{floors[name][k]['ls_rms255']:.2f} ({floors[name][k]['ls_rel_l2']:.3f})" for k in pkeys]
            for name in scenes
        ]
        if variant:
            rows += [
                [f"{name}: Mitsuba noise RMS of the truth (from 2 seeds)"] + [f"{noise[name][k]:.2f}" for k in pkeys]
                for name in scenes
            ]
        return markdown_table(header, rows)

    def fig12_table():
        header = ["truth", "probe", "PCA (Alg. 1)", "random projection"]
        rows = []
        for v in ("renderer", "in_model"):
            for k in pkeys:
                c = results["fig12"][v][k]
                rows.append(
                    [
                        ("Mitsuba" if variant else "fallback") if v == "renderer" else "in-model",
                        k,
                        _fmt_cell(c["pca"]),
                        _fmt_cell(c["random"]),
                    ]
                )
        return markdown_table(header, rows) + (
            f"\n\nThe paper reports RMS {paper['fig12_teacup_rms']} for the teacup with a random projection "
            "(probe not stated)."
        )

    f13 = results["fig13"]

    def fig13_table():
        header = ["kept sources"] + [str(k) for k in f13["ks"]]
        rows = []
        for v, lab in (
            ("in_model", "in-model image"),
            ("renderer", "truth image"),
            ("photo_like", "photo-like vs itself"),
        ):
            if f13.get(v, {}).get("status") == "ok":
                rows.append([lab] + [f"{r:.2f}" for r in f13[v]["rms255"]])
        if f13.get("photo_like", {}).get("status") == "ok":
            rows.append(
                ["photo-like fit vs clean truth"] + [f"{r:.2f}" for r in f13["photo_like"]["rms255_vs_clean_truth"]]
            )
        return markdown_table(header, rows)

    def transfer_all_text():
        ta = t["transfer_all_probes"]
        lines = [
            "Lighting recovered from one scene under each probe, rendered on the other, against that scene's truth "
            f"({'Mitsuba' if variant else 'fallback truth'}) under the same probe; each cell reads teacup → "
            "table-chairs / table-chairs → teacup, RMS on the 255 scale. The kitchen column repeats Table 3.",
            "",
            _transfer_all_table(ta["renderer"], probe_list, labels, ta["mean"]),
            "",
        ]
        for what, target in (("transfer", "≤ 0.8"), ("recovery", "≤ 1")):
            r = results["sparse_vs_paper"][what]
            if r["ratio"] is None:
                lines.append(f"- Mean {what} RMS sparse / paper: not available (no case where both have an RMS).")
            else:
                lines.append(
                    f"- **Mean {what} RMS sparse / paper = {r['mean_a']:.2f} / {r['mean_b']:.2f} = "
                    f"{r['ratio']:.2f}** over {r['cases']} cases "
                    f"({'both scenes, every probe, ' if what == 'recovery' else 'both directions, every probe, '}truth "
                    f"{'Mitsuba' if variant else 'FALLBACK'}): target {target} (issue #8) "
                    f"{'holds' if r['holds'] else 'does NOT hold'}."
                )
        return "\n".join(lines)

    def peer_text():
        info = results["peer"]
        pr = info["params"]
        head = (
            f"What a user would pick today: Mitsuba 3 ({variant or 'unavailable'}) differentiating its own path "
            f"tracer, Adam on a {pr['envmap']} environment map (non-negative as {pr['parametrisation']}, the upper "
            "hemisphere only, the zenith row tied to the ring below; start: the uniform sky whose render has the "
            "image's mean), loss = squared error over the geometry pixels of the gray render, decorrelated (two "
            f"independent renders of {pr['spp_per_iteration'] // 2} spp per iteration, fresh seeds), learning rate "
            f"{pr['learning_rate']} on u (a relative step), prb integrator, direct light. The same parameters for "
            "every scene and probe (`sparselight.experiments.peer`). One trajectory per scene and probe: **budget** "
            f"= the map when {pr['budget_s']:g} s of wall clock had passed (set-up and kernel compilation included); "
            f"**converged** = the same run continued until the mean loss over {pr['window']} iterations improved by "
            f"less than {100 * pr['rtol']:g}% on the {pr['window']} before, or {pr['max_iter']} iterations. Each map "
            f"is rendered back with Mitsuba on both scenes ({pr['eval_spp']} spp {pr['eval_sampler']}, one render, a "
            "seed the truth does not use), never through our Lighting, and compared with the same truth as every "
            'method (RMS, 255 scale). Its rows in the in-model tables are "—": its forward model is Mitsuba, not our '
            "transport, so an in-model truth would only add the transport's own gap to its error; its Mitsuba rows "
            "are its in-model rows (up to the truth's noise)."
        )
        if info["status"] == "unavailable":
            return head + f"\n\nUNAVAILABLE here: {info['reason']}."
        rows = []
        for name in scenes:
            other = next(n for n in scenes if n != name)
            for p in probe_list:
                key = p["spec"].key
                row = [name, key]
                for label in peer_labels:
                    c = t["table1" if name == "teacup" else "table2"]["renderer"][key][label]
                    tr = t["transfer_all_probes"]["renderer"][key][f"{name}->{other}"][label]
                    row += (
                        [
                            f"{c['iterations']}",
                            f"{c['fit_s']:.1f}",
                            c["stop"],
                            f"{c['rms255']:.2f}",
                            f"{tr['rms255']:.2f}",
                        ]
                        if "rms255" in c
                        else [_fmt_cell(c)] + ["—"] * 4
                    )
                rows.append(row)
        header = ["fitted on", "probe"] + [
            f"{lab.split('(')[1][:-1]}: {h}"
            for lab in peer_labels
            for h in ("iterations", "wall (s)", "stopped", "recovery RMS", "transfer RMS")
        ]
        return head + "\n\n" + markdown_table(header, rows)

    f2 = results["fig2"]
    f1 = results["fig1"]
    fig1_text = (
        "Deepest shadow, 1 − darkest pixel / lit ground (off the pole's own pixels), against its bound 1/n: "
        + ", ".join(f"{n} DS {d:.3f} (1/n = {1 / n:.3f})" for n, d in zip(f1["counts"], f1["shadow_depth"]))
        + (
            " — the pole's shadow is about a pixel wide, so one source's shadow covers only part of any pixel and is "
            "not black. RMS contrast of the ground relative to one source, against 1/√n for disjoint shadows: "
        )
        + ", ".join(f"{n} DS {c:.2f} ({n**-0.5:.2f})" for n, c in zip(f1["counts"], f1["contrast_relative"]))
        + ". Components needed for 90% / 99% of the variance: "
        + "; ".join(
            f"{lab}: {s['components_for_90pct']} / {s['components_for_99pct']}" for lab, s in f1["spectra"].items()
        )
        + "."
    )
    sup = lambda key: f"{f2[key][0]} coefficients above 1% of the largest, {f2[key][1]} holding 99% of Σx"  # noqa: E731
    fig2_text = (
        f"Teacup under {f2['probe']}, in-model image, PCA dimension m = {f2['n_components']} of N. Coefficients are "
        "the paper's x (image scaled to max 1, unit-norm residual images); RMS of the rendered recovery (all "
        f"coefficients kept). (a) ℓ1, λ = {f2['lambda_l1']}: RMS {f2['rms_l1']:.2f}, {sup('support_l1')}. (b) "
        "non-negative ridge min ||A*x − b*||² + λ₂||x||² (semi-smooth Newton on its dual, KKT-checked), λ₂ = "
        f"{f2['lambda_l2']:.3g}: RMS {f2['rms_l2']:.2f}, {sup('support_l2')}. "
        + (
            "λ₂ was bisected on log λ₂ so that the two RMS match."
            if f2["matched"] == "l2"
            else (
                "No λ₂ reaches the ℓ1 fit's RMS (ridge RMS over log10 λ₂ = "
                f"{f2['l2_grid_log10_lambda'][0]:.0f}…{f2['l2_grid_log10_lambda'][-1]:.0f}: "
            )
            + ", ".join(f"{r:.2f}" for r in f2["l2_grid_rms255"])
            + (
                "), so (b) is the ridge at its least RMS and (c) is ℓ1 with λ raised by bisection to "
                f"{f2['lambda_l1_matched']:.3g}, matching (b): RMS {f2['rms_l1_matched']:.2f}, "
                f"{sup('support_l1_matched')}. The paper tuned both λ's to similar errors."
            )
        )
        + (
            " Check: the ℓ1 solution truncated to 100 sources reproduces the paper method's Table-1 in-model fit to "
            f"RMS {f2['check_vs_paper_method_rms255']:.2g}."
            if "check_vs_paper_method_rms255" in f2
            else ""
        )
    )
    photo = f13.get("photo", {})
    fig13_text = (
        f"Teacup under {f13['probe']}"
        + (" (grace is missing: the kitchen stand-in is used)" if f13["probe"] != "grace" else "")
        + (
            ". One ℓ1 solve with all N sources; for each k the k largest x_k are kept and the SH part refitted "
            "(exactly what max_sources=k does). The photo-like image is the truth with exposure, shot + read noise "
            f"and 8-bit sRGB quantisation (RMS {photo.get('rms255_vs_clean', float('nan')):.2f} from the clean "
            f"render, {100 * photo.get('clipped_fraction', 0):.2f}% pixels clipped), since we have no photographs. "
            f"The paper: the error stops improving after ≈ {PAPER_FIG13_PLATEAU} sources for grace, ≈ 180 for its "
            "real image.\n\n"
        )
        + fig13_table()
    )
    figs = results["figures"]

    def pick(prefix):
        return [f for f in figs if f.startswith(prefix)]

    sections = [
        ("Setup", setup, []),
        (
            "Table 1: teacup, recovery RMS (rel. L2) — truth from the renderer",
            _recovery_table(t["table1"]["renderer"], probe_list, labels, paper["table1"]),
            [],
        ),
        (
            "Table 1, in-model: truth from the fitting transport",
            _recovery_table(t["table1"]["in_model"], probe_list, labels, paper["table1"]),
            [],
        ),
        (
            "Table 2: table-chairs, recovery RMS (rel. L2) — truth from the renderer",
            _recovery_table(t["table2"]["renderer"], probe_list, labels, paper["table2"]),
            [],
        ),
        ("Table 2, in-model", _recovery_table(t["table2"]["in_model"], probe_list, labels, paper["table2"]), []),
        (
            f"Table 3: transfer under {transfer_probe} (the kitchen stand-in) — truth from the renderer",
            _transfer_table(t["table3"]["renderer"], labels, paper["table3"]),
            [],
        ),
        ("Table 3, in-model", _transfer_table(t["table3"]["in_model"], labels, paper["table3"]), []),
        ("Transfer under every probe — truth from the renderer", transfer_all_text(), []),
        ("The modern peer: Mitsuba AD fitting an environment map", peer_text(), []),
        (
            "Gap, floor and renderer noise",
            "Gap: the fitting transport's own image under the probe (the in-model truth) against the renderer's "
            "truth — what discretising the light into N cells and our pixel sampling cost before any method runs. "
            "Floor: the least-squares image over any real lighting on the N grid directions, a lower bound for every "
            "method here (all of them render in span(T)); methods can beat the gap (they adjust the lighting), never "
            "the floor. Noise: RMS of the renderer's noise in each truth image (mean of two seeds; from their "
            "difference).\n\n" + floor_table(),
            pick("gap_"),
        ),
        ("Fig. 1: flagpole and the dimension of cast shadows (Sec. 3)", fig1_text, pick("fig1_")),
        ("Fig. 2: ℓ1 vs ℓ2 regularisation", fig2_text, pick("fig2_")),
        ("Fig. 4: harmonic images", "Each image scaled to its own range, as in the paper.", pick("fig4_")),
        (
            "Fig. 5: teacup recoveries",
            "Overview as in the paper (one probe per row), then per probe: truth and every method (top, shared tone "
            "map) with |error| (bottom, shared scale).",
            pick("fig5_"),
        ),
        ("Fig. 6: table-chairs recoveries", "As Fig. 5.", pick("fig6_")),
        (
            "Fig. 7: transfer",
            f"Lighting recovered from one scene under {transfer_probe}, rendered on the other.",
            pick("fig7_"),
        ),
        ("Fig. 12: random projection vs PCA", fig12_table(), pick("fig12_")),
        ("Fig. 13: sparsity", fig13_text, pick("fig13_")),
        (
            "Run",
            f"Wall time {results['wall_s']:.0f} s. Steps (s): "
            + ", ".join(f"{k} {v:.1f}" for k, v in results["timings_s"].items())
            + ". Fit time per method (s): "
            + ", ".join(f"{k} {v:.1f}" for k, v in results["method_time_s"].items())
            + ".",
            [],
        ),
    ]
    title = "sparselight: the experiments of Mei, Ling & Jacobs (TIP 2011)" + (" — quick run" if cfg.quick else "")
    write_html(out / "report.html", title, sections)
    md = "\n\n".join(f"## {h}\n\n{txt}\n\n" + "\n".join(f"![{h}]({i})" for i in imgs) for h, txt, imgs in sections)
    atomic_write(out / "report.md", lambda tmp: tmp.write_text(f"# {title}\n\n{md}\n"))
