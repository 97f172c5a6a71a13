"""Figures people look at: truth/recovery panels, error images, lights on the hemisphere, coefficients.

Every function writes one PNG (atomically) and returns its path. HDR images are tone-mapped with one
shared exposure per figure (the truth's 99.5th percentile maps to white, then sRGB encoding), so
panels can be compared by eye; error images share one colour scale per figure.
"""

import html
from pathlib import Path

import numpy as np

from .io import atomic_write, linear_to_srgb

__all__ = ["pyplot", "save_figure", "tonemap", "save_panels", "save_hemisphere_lights", "save_coefficients", "save_observability", "write_html", "markdown_table"]


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path):
    """Write a figure as PNG atomically, close it, return the path."""
    path = Path(path)
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight"))
    pyplot().close(fig)
    return path


def tonemap(image, white):
    """Linear radiance → display sRGB in [0, 1], with ``white`` mapped to 1."""
    return linear_to_srgb(np.asarray(image, dtype=np.float32) / max(float(white), 1e-30))


def _white(image):
    v = np.asarray(image, dtype=np.float64)
    v = v[v > 0]
    return float(np.percentile(v, 99.5)) if v.size else 1.0


def _show(ax, image, white, title):
    img = tonemap(image, white)
    ax.imshow(img, cmap="gray" if img.ndim == 2 else None, vmin=0, vmax=1, interpolation="nearest")
    ax.set_title(title, fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])


def save_panels(path, truth, estimates, *, title="", mask=None, scale_note="RMS on the 255 scale"):
    """Truth beside each estimate (top row) and |error| images (bottom row), shared tone map and error scale.

    Parameters
    ----------
    truth : (H, W) or (H, W, 3) array
    estimates : list of (label, image, rms)
        ``rms`` is printed under the label.
    mask : (H, W) bool, optional
        Geometry mask; error images are shown only there.
    """
    plt = pyplot()
    n = len(estimates) + 1
    fig, axes = plt.subplots(2, n, figsize=(1.9 * n, 4.3), squeeze=False)
    white = _white(truth)
    _show(axes[0, 0], truth, white, "truth")
    scale = 255.0 / max(float(np.max(truth)), 1e-30)
    errs = [np.abs(np.asarray(img, np.float64) - truth) * scale for _, img, _ in estimates]
    errs = [e.mean(axis=2) if e.ndim == 3 else e for e in errs]
    if mask is not None:
        errs = [np.where(mask, e, np.nan) for e in errs]
    vmax = max([np.nanpercentile(e, 99) for e in errs] + [1e-6])
    axes[1, 0].axis("off")
    axes[1, 0].text(0.5, 0.5, f"|error| ×255/max(truth)\ncolour scale 0–{vmax:.0f}", ha="center", va="center", fontsize=8, transform=axes[1, 0].transAxes)
    for i, ((label, img, rms), err) in enumerate(zip(estimates, errs), start=1):
        _show(axes[0, i], img, white, f"{label}\nRMS {rms:.2f}")
        im = axes[1, i].imshow(err, cmap="magma", vmin=0, vmax=vmax, interpolation="nearest")
        axes[1, i].set_xticks([])
        axes[1, i].set_yticks([])
    fig.colorbar(im, ax=axes[1, 1:].tolist(), fraction=0.02, pad=0.01)
    fig.suptitle(f"{title}  ({scale_note}; shared tone map)", fontsize=10)
    return save_figure(fig, path)


def save_hemisphere_lights(path, envmap, lightings, *, title=""):
    """The probe's upper hemisphere (lat-long, tone-mapped) with each method's sources drawn over it.

    Parameters
    ----------
    envmap : (H, W, 3) array
        The probe (row 0 at the zenith).
    lightings : list of (label, Lighting)
        Sources are drawn as circles of area ∝ irradiance (luminance), azimuth on x, elevation on y.
    """
    plt = pyplot()
    n = len(lightings)
    fig, axes = plt.subplots(n, 1, figsize=(7, 2.3 * n), squeeze=False)
    h = envmap.shape[0]
    upper = np.asarray(envmap)[: h // 2]
    white = _white(upper)
    for ax, (label, lighting) in zip(axes[:, 0], lightings):
        ax.imshow(tonemap(upper, white), extent=[0, 360, 0, 90], aspect="auto", interpolation="nearest")
        if lighting.n_sources:
            d = lighting.directions
            az = np.degrees(np.mod(np.arctan2(d[:, 1], d[:, 0]), 2 * np.pi))
            el = np.degrees(np.arcsin(np.clip(d[:, 2], -1, 1)))
            e = lighting.irradiance.mean(axis=1)
            size = 400 * e / max(e.max(), 1e-30)
            ax.scatter(az, el, s=size, facecolors="none", edgecolors="cyan", linewidths=1.0)
            k = int(np.argmax(e))
            ax.scatter([az[k]], [el[k]], marker="+", s=120, c="red", linewidths=1.5)
        ax.set_xlim(0, 360)
        ax.set_ylim(0, 90)
        ax.set_ylabel("elevation (°)", fontsize=8)
        ax.set_title(f"{label}: {lighting.n_sources} sources (circle area ∝ irradiance, + strongest)", fontsize=9)
    axes[-1, 0].set_xlabel("azimuth φ (°), from +x toward +y", fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def save_stems(path, panels, *, ylabel, title="", panel_size=(4.0, 2.8)):
    """One stem plot over the directional sources k per (panel title, (N,) values), as paper Fig. 2."""
    plt = pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(panel_size[0] * len(panels), panel_size[1]), squeeze=False)
    for ax, (label, x) in zip(axes[0], panels):
        x = np.asarray(x, dtype=np.float64)
        ax.vlines(np.arange(len(x)), 0, x, linewidth=0.8)
        ax.set_xlim(-5, len(x) + 5)
        ax.set_ylim(min(float(x.min()), 0.0) * 1.08, max(float(x.max()), 1e-12) * 1.08)
        ax.set_xlabel("directional source k")
        ax.set_ylabel(ylabel)
        ax.set_title(label, fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def save_coefficients(path, transport, lightings, *, title=""):
    """Source irradiance per grid direction k (paper Fig. 2), one panel per lighting."""
    panels = []
    for label, lighting in lightings:
        weights, off = lighting.grid_weights(transport)
        w = weights.mean(axis=1)
        if len(off):  # off-grid sources: attribute to their nearest grid direction for the plot
            nearest = np.argmax(lighting.directions[off] @ transport.omega.T, axis=1)
            np.add.at(w, nearest, lighting.irradiance[off].mean(axis=1))
        panels.append((f"{label}: {int(np.sum(w > 0))} non-zero", w))
    return save_stems(path, panels, ylabel="irradiance", title=title)


def save_observability(path, transport, lighting):
    """How well each light direction is observed, over the hemisphere (from the `sparse` method)."""
    from .methods.sparse import plot_observability

    fig, ax = pyplot().subplots(figsize=(7, 3.2))
    plot_observability(transport, lighting, ax=ax)
    return save_figure(fig, path)


def markdown_table(header, rows, fmt="{:.2f}"):
    """A Markdown table; floats formatted with ``fmt``."""
    cell = lambda v: fmt.format(v) if isinstance(v, float) else str(v)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def write_html(path, title, sections):
    """A self-contained HTML page from (heading, markdown-ish text, [png names]) sections.

    Text is escaped; Markdown tables (lines starting with '|') become HTML tables.
    """
    parts = [f"<!doctype html><meta charset='utf-8'><title>{html.escape(title)}</title>",
             "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;line-height:1.4}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 8px;text-align:right}"
             "img{max-width:100%}</style>", f"<h1>{html.escape(title)}</h1>"]
    for heading, text, images in sections:
        parts.append(f"<h2>{html.escape(heading)}</h2>")
        table = []
        for line in text.splitlines() + [""]:
            if line.startswith("|"):
                table.append(line)
                continue
            if table:
                rows = [r.strip("|").split("|") for r in table if not set(r) <= set("|-: ")]
                head, body = rows[0], rows[1:]
                parts.append("<table><tr>" + "".join(f"<th>{html.escape(c.strip())}</th>" for c in head) + "</tr>"
                             + "".join("<tr>" + "".join(f"<td>{html.escape(c.strip())}</td>" for c in r) + "</tr>" for r in body) + "</table>")
                table = []
            if line.strip():
                parts.append(f"<p>{html.escape(line)}</p>")
        for img in images:
            parts.append(f"<p><img src='{html.escape(str(img))}'></p>")
    text = "\n".join(parts)
    atomic_write(Path(path), lambda tmp: tmp.write_text(text))
    return Path(path)
