"""Figures people look at: truth/recovery panels, error images, lights on the hemisphere, coefficients, observability.

Every ``save_*`` function writes one PNG (atomically) and returns its path. HDR images are
tone-mapped with one shared exposure per figure (the truth's 99.5th percentile maps to white, then
sRGB encoding), so panels can be compared by eye; error images share one colour scale per figure.
`plot_observability` draws into a matplotlib Axes. The experiments' own figures
(`experiments.paper_report`, `experiments.photos_report`) are built from these helpers.
"""

from pathlib import Path

import numpy as np

from .errors import InputError
from .io import atomic_write, linear_to_srgb
from .lighting import Lighting

__all__ = [
    "pyplot",
    "save_figure",
    "tonemap",
    "save_panels",
    "save_hemisphere_lights",
    "save_stems",
    "save_coefficients",
    "save_direction_track",
    "save_observability",
    "plot_observability",
]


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
    axes[1, 0].text(
        0.5,
        0.5,
        f"|error| ×255/max(truth)\ncolour scale 0–{vmax:.0f}",
        ha="center",
        va="center",
        fontsize=8,
        transform=axes[1, 0].transAxes,
    )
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


def save_direction_track(path, labels, tracks, *, errors=None, failed=(), title=""):
    """Directions over a sequence of frames.

    Elevation (top) and azimuth (middle) per frame, one marker series per track.

    Parameters
    ----------
    labels : list of str
        The frames, in order (x axis; thinned to about 12 tick labels).
    tracks : dict label -> (n, 2) array_like
        (elevation, azimuth) in degrees per frame, azimuth from +x toward +y; NaN where a frame
        has none.
    errors : dict label -> (n,) array_like, optional
        Angles in degrees per frame (e.g. recovered against true), drawn in a third panel.
    failed : sequence of int
        Frames that failed, marked by a red band in every panel.
    """
    plt = pyplot()
    n = len(labels)
    rows = 3 if errors else 2
    fig, axes = plt.subplots(
        rows, 1, figsize=(max(6.0, min(14.0, 0.25 * n + 4.0)), 2.2 * rows), sharex=True, squeeze=False
    )
    x = np.arange(n)
    markers = "os^dv"
    for i, (label, values) in enumerate(tracks.items()):
        v = np.asarray(values, dtype=np.float64).reshape(n, 2)
        style = dict(marker=markers[i % len(markers)], markersize=4, linewidth=0.8, label=label)
        axes[0, 0].plot(x, v[:, 0], **style)
        axes[1, 0].plot(x, v[:, 1], linestyle="none", **{k: w for k, w in style.items() if k != "linewidth"})
    axes[0, 0].set_ylabel("elevation (°)", fontsize=8)
    axes[1, 0].set_ylabel("azimuth (°)\nfrom +x toward +y", fontsize=8)
    axes[1, 0].set_ylim(0, 360)
    axes[1, 0].set_yticks([0, 90, 180, 270, 360])
    if errors:
        for label, values in errors.items():
            axes[2, 0].plot(
                x, np.asarray(values, dtype=np.float64), marker="o", markersize=4, linewidth=0.8, label=label
            )
        axes[2, 0].set_ylabel("angle (°)", fontsize=8)
        axes[2, 0].set_ylim(bottom=0)
        axes[2, 0].legend(fontsize=7)
    for ax in axes[:, 0]:
        for k in failed:
            ax.axvspan(k - 0.4, k + 0.4, color="red", alpha=0.15, linewidth=0)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    step = max(1, int(np.ceil(n / 12)))
    axes[-1, 0].set_xticks(x[::step])
    axes[-1, 0].set_xticklabels([labels[k] for k in x[::step]], rotation=30, ha="right", fontsize=7)
    axes[-1, 0].set_xlabel("frame" + (" (red: failed)" if len(failed) else ""), fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return save_figure(fig, path)


def save_observability(path, transport, lighting):
    """How well each light direction is observed, over the hemisphere (from the `sparse` method)."""
    fig, ax = pyplot().subplots(figsize=(7, 3.2))
    plot_observability(transport, lighting, ax=ax)
    return save_figure(fig, path)


def _equal_area_xy(omega):
    """Lambert azimuthal equal-area projection of the upper hemisphere onto the unit disc.

    r = √(1 − cos θ) (zenith at the centre, horizon at r = 1; area ∝ r², so equal solid angles
    cover equal areas), azimuth φ counter-clockwise from +x (east, right) toward +y (up).
    """
    omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
    r = np.sqrt(np.clip(1.0 - omega[:, 2], 0.0, 1.0))
    phi = np.arctan2(omega[:, 1], omega[:, 0])
    return r * np.cos(phi), r * np.sin(phi)


def plot_observability(transport, method_or_lighting=None, ax=None, *, projection="equal-area", cmap="magma"):
    """Draw the observability of every light direction as a map over the hemisphere, sources on top.

    Parameters
    ----------
    transport : Transport
        The scene's transport (its grid directions are the map's samples).
    method_or_lighting : SparseMethod (fitted), Lighting or None
        A fitted `SparseMethod` gives its ``observability_`` and recovered ``lighting_``; a
        `Lighting` gives the sources to overlay (observability is computed from the transport);
        None draws the map alone.
    ax : matplotlib Axes, optional
        Where to draw; a new figure is made if omitted.
    projection : {"equal-area", "latlong"}, default="equal-area"
        "equal-area": Lambert azimuthal equal-area disc, zenith at the centre, horizon on the
        rim, azimuth 0 (+x) to the right and 90° (+y) up. "latlong": azimuth (0…360°) against
        elevation (0…90°).
    cmap : str, default="magma"

    Returns
    -------
    ax : matplotlib Axes

    Notes
    -----
    The colour is o_k = ‖(I − P)T_k‖ / max_j ‖(I − P)T_j‖ (`HarmonicProjection.observability`): 0 (dark) where
    the image cannot tell light from ω_k apart from smooth SH lighting — its shadows fall out
    of view — and 1 for the best-observed direction. Recovered sources are drawn as circles
    of area ∝ irradiance (luminance), filled with their colour; the strongest is starred.
    """
    import matplotlib.pyplot as plt
    from matplotlib.tri import Triangulation

    if projection not in ("equal-area", "latlong"):
        raise InputError(f"projection must be 'equal-area' or 'latlong'; got {projection!r}")
    lighting = None
    from .methods.sparse import SparseMethod

    if isinstance(method_or_lighting, SparseMethod):
        if not hasattr(method_or_lighting, "observability_"):
            raise InputError("This SparseMethod instance is not fitted yet: call fit(transport, image) first")
        obs = method_or_lighting.observability_
        lighting = method_or_lighting.lighting_
    else:
        obs = transport.projection.observability
        lighting = method_or_lighting
        if lighting is not None and not isinstance(lighting, Lighting):
            raise InputError(
                f"method_or_lighting must be a fitted SparseMethod, a Lighting or None; got {type(lighting).__name__}"
            )
    if ax is None:
        _, ax = plt.subplots(figsize=(5.5, 5) if projection == "equal-area" else (8, 3.6))

    def xy(omega):
        if projection == "equal-area":
            return _equal_area_xy(omega)
        omega = np.asarray(omega, dtype=np.float64).reshape(-1, 3)
        az = np.degrees(np.mod(np.arctan2(omega[:, 1], omega[:, 0]), 2 * np.pi))
        return az, np.degrees(np.arcsin(np.clip(omega[:, 2], -1, 1)))

    omega = transport.omega
    if projection == "equal-area":
        # Pad the rim with horizon points (nearest grid value) so the disc is filled to r = 1.
        rim_phi = np.linspace(0, 2 * np.pi, 181)[:-1]
        rim = np.column_stack([np.cos(rim_phi), np.sin(rim_phi), np.zeros_like(rim_phi)])
        nearest = np.argmax(rim @ omega.T, axis=1)
        x, y = _equal_area_xy(np.vstack([omega, rim]))
        values = np.concatenate([obs, obs[nearest]])
    else:
        # Pad the zenith and horizon rows (nearest grid value) and wrap the azimuth seam.
        az = np.radians(np.arange(0.0, 361.0, 5.0))
        pad = np.concatenate(
            [
                np.column_stack([np.cos(az), np.sin(az), np.zeros_like(az)]),
                np.column_stack([1e-9 * np.cos(az), 1e-9 * np.sin(az), np.ones_like(az)]),
            ]
        )
        x, y = xy(np.vstack([omega, pad]))
        y[len(omega) + len(az) :] = 90.0
        v = np.concatenate([obs, obs[np.argmax(pad @ omega.T, axis=1)]])
        x = np.concatenate([x, x - 360.0, x + 360.0])
        y = np.concatenate([y, y, y])
        values = np.concatenate([v, v, v])
    tri = Triangulation(x, y)
    art = ax.tripcolor(tri, values, shading="gouraud", cmap=cmap, vmin=0.0, vmax=1.0)
    plt.colorbar(art, ax=ax, fraction=0.046, pad=0.04, label="observability ‖(I−P)T_k‖ / max")
    if projection == "equal-area":
        t = np.linspace(0, 2 * np.pi, 361)
        ax.plot(np.cos(t), np.sin(t), color="0.5", lw=0.8)
        for elev in (30, 60):
            r = np.sqrt(1 - np.sin(np.radians(elev)))
            ax.plot(r * np.cos(t), r * np.sin(t), color="0.6", lw=0.5, ls=":")
        for label, (px, py) in (("+x", (1.08, 0)), ("+y", (0, 1.08)), ("−x", (-1.1, 0)), ("−y", (0, -1.1))):
            ax.text(px, py, label, ha="center", va="center", fontsize=8)
        ax.set_xlim(-1.18, 1.18)
        ax.set_ylim(-1.18, 1.18)
        ax.set_aspect("equal")
        ax.axis("off")
    else:
        ax.set_xlim(0, 360)
        ax.set_ylim(0, 90)
        ax.set_xlabel("azimuth φ (deg, from +x toward +y)")
        ax.set_ylabel("elevation (deg)")
    if lighting is not None and lighting.n_sources:
        lum = lighting.irradiance.mean(axis=1)
        keep = lighting.directions[:, 2] > 0
        sx, sy = xy(lighting.directions[keep])
        size = 400.0 * lum[keep] / max(float(lum.max()), 1e-300)
        rgb = lighting.irradiance[keep] if lighting.channels == 3 else np.repeat(lighting.irradiance[keep], 3, axis=1)
        rgb = np.clip(rgb / np.maximum(rgb.max(axis=1, keepdims=True), 1e-300), 0, 1)
        ax.scatter(sx, sy, s=np.maximum(size, 4.0), c=rgb, edgecolors="cyan", linewidths=0.6, zorder=3)
        top = int(np.argmax(np.where(keep, lum, -np.inf)))
        tx, ty = xy(lighting.directions[top])
        ax.scatter(tx, ty, marker="*", s=160, c="none", edgecolors="cyan", linewidths=1.2, zorder=4)
    ax.set_title(f"What the image observes ({transport.scene.name}, N={transport.n_directions})", fontsize=9)
    return ax
