"""Time-lapse demo: a builtin scene under a sun crossing the sky over one day, recovered frame by frame with `batch`.

``sparselight experiment timelapse --out DIR`` renders the teacup with Mitsuba (direct light only,
independent of the fitting transport) under the sun of one day at one place plus a uniform sky,
``frames`` frames spread evenly over the hours when the sun stands above ``min_elevation_deg``,
then recovers every frame's lighting with `sparselight.batch.run_batch` (the `sparse` method on
a local Dask cluster) and compares the recovered sun, the strongest recovered source, with the
true one: the angle between them per frame, its median and its worst (``report.md``,
``results.json``, ``sun_path.csv``, ``sun_path.png``; the batch's own outputs in ``batch/``).

Sun position: NOAA's "General Solar Position Calculations" (NOAA Global Monitoring Laboratory,
https://gml.noaa.gov/grad/solcalc/solareqns.PDF), whose declination and equation of time are the
Fourier series of J. W. Spencer, "Fourier series representation of the position of the sun",
Search 2(5):172, 1971 (declination within 0.0006 rad, equation of time within about 0.5 min).
Atmospheric refraction is ignored (it lifts the sun by 0.6° at the horizon and < 0.1° above 10°).
The scene's axes are taken as east (+x), north (+y) and up (+z).

Light: the sun is a directional source of irradiance ``sun_irradiance`` on a surface facing it,
the sky a uniform radiance ``sky_radiance`` over the upper hemisphere (horizontal irradiance
π · ``sky_radiance``), in the same arbitrary linear units, constant over the day.
"""

import csv
import hashlib
import json
import time
from dataclasses import asdict, dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from ..io import atomic_write, write_json, write_image
from ..transport import DEFAULT_DIRECTIONS
from ._common import cache_folder, cached_render, cpu_count, loadavg

__all__ = ["TimelapseConfig", "config", "solar_position", "daylight_times", "run_timelapse"]


@dataclass(frozen=True)
class TimelapseConfig:
    """The demo's settings (module docstring).

    Attributes
    ----------
    quick : bool
    scene : str
        Builtin scene.
    size : int
        Image side, pixels.
    n_directions, spp : int
        The fitting transport's grid and sub-pixel samples (full run: sparse's default grid,
        `sparselight.transport.DEFAULT_DIRECTIONS`).
    mitsuba_spp : int
        Samples per pixel of the renders.
    frames : int
    latitude_deg, longitude_deg : float
        The place: degrees north and east.
    date : str
        The day, ISO (UTC).
    min_elevation_deg : float
        Frames cover the part of the day with the sun above this.
    sun_irradiance, sky_radiance : float
    """

    quick: bool
    scene: str
    size: int
    n_directions: int
    spp: int
    mitsuba_spp: int
    frames: int
    latitude_deg: float = 48.8566  # Paris
    longitude_deg: float = 2.3522
    date: str = "2026-06-21"
    min_elevation_deg: float = 10.0
    sun_irradiance: float = 1.0
    sky_radiance: float = 0.03


def config(quick=False):
    """The small default run, or the smoke test (``quick``)."""
    if quick:
        return TimelapseConfig(quick=True, scene="teacup", size=32, n_directions=300, spp=1, mitsuba_spp=16, frames=4)
    return TimelapseConfig(
        quick=False, scene="teacup", size=64, n_directions=DEFAULT_DIRECTIONS, spp=4, mitsuba_spp=256, frames=12
    )


# -- the sun ----------------------------------------------------------------------------------------------------


def solar_position(when, latitude_deg, longitude_deg):
    """Where the sun is at time ``when`` seen from a place (NOAA / Spencer 1971; module docstring).

    Parameters
    ----------
    when : datetime
        Timezone-aware (naive is taken as UTC).
    latitude_deg, longitude_deg : float
        Degrees north and east.

    Returns
    -------
    direction : (3,) float64
        Unit vector toward the sun in (east, north, up).
    elevation_deg : float
        Above the horizon (no refraction).
    azimuth_deg : float
        Clockwise from north, in [0, 360).
    """
    t = when.astimezone(timezone.utc) if when.tzinfo else when.replace(tzinfo=timezone.utc)
    days = 366 if (t.year % 4 == 0 and t.year % 100 != 0) or t.year % 400 == 0 else 365
    hour = t.hour + t.minute / 60 + (t.second + t.microsecond * 1e-6) / 3600
    gamma = 2 * np.pi / days * (t.timetuple().tm_yday - 1 + (hour - 12) / 24)  # fractional year, rad
    # Spencer's series: equation of time (minutes) and declination (rad)
    eqtime = 229.18 * (
        0.000075
        + 0.001868 * np.cos(gamma)
        - 0.032077 * np.sin(gamma)
        - 0.014615 * np.cos(2 * gamma)
        - 0.040849 * np.sin(2 * gamma)
    )
    decl = (
        0.006918
        - 0.399912 * np.cos(gamma)
        + 0.070257 * np.sin(gamma)
        - 0.006758 * np.cos(2 * gamma)
        + 0.000907 * np.sin(2 * gamma)
        - 0.002697 * np.cos(3 * gamma)
        + 0.00148 * np.sin(3 * gamma)
    )
    true_solar_minutes = hour * 60 + eqtime + 4 * longitude_deg  # UTC: no time-zone term
    ha = np.radians(true_solar_minutes / 4 - 180)  # hour angle, 0 at solar noon, > 0 in the afternoon
    lat = np.radians(latitude_deg)
    direction = np.array(
        [
            -np.cos(decl) * np.sin(ha),  # east
            np.sin(decl) * np.cos(lat) - np.cos(decl) * np.sin(lat) * np.cos(ha),  # north
            np.sin(decl) * np.sin(lat) + np.cos(decl) * np.cos(lat) * np.cos(ha),  # up: cos of the zenith angle
        ]
    )
    direction /= np.linalg.norm(direction)
    elevation = float(np.degrees(np.arcsin(np.clip(direction[2], -1.0, 1.0))))
    azimuth = float(np.degrees(np.arctan2(direction[0], direction[1])) % 360.0)
    return direction, elevation, azimuth


def daylight_times(date, latitude_deg, longitude_deg, n, min_elevation_deg):
    """``n`` times (UTC) evenly spread over the part of ``date`` (UTC day) with the sun above ``min_elevation_deg``.

    Frame k sits at the centre of the k-th of n equal intervals of that span (on a 1-minute grid).
    Raises ValueError when the sun never gets that high that day.
    """
    start = datetime.fromisoformat(str(date)).replace(tzinfo=timezone.utc)
    minutes = [start + timedelta(minutes=m) for m in range(24 * 60)]
    up = [t for t in minutes if solar_position(t, latitude_deg, longitude_deg)[1] > min_elevation_deg]
    if not up:
        raise ValueError(f"the sun stays below {min_elevation_deg}° on {date} at ({latitude_deg}, {longitude_deg})")
    first, last = up[0], up[-1]
    span = (last - first).total_seconds()
    return [first + timedelta(seconds=round(span * (k + 0.5) / n)) for k in range(int(n))]


def _scene_direction(enu):
    """Scene coordinates of an (east, north, up) vector: +x east, +y north, +z up (module docstring)."""
    return np.asarray(enu, dtype=np.float64)


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(np.clip(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)), -1.0, 1.0))))


def _direction(elevation_deg, azimuth_deg):
    """Unit vector of an elevation and an azimuth from +x toward +y (the table's convention)."""
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


# -- the run ------------------------------------------------------------------------------------------------------


def run_timelapse(out, *, quick=False, cache=True, progress=False, log=print, scheduler=None, n_workers=None, cfg=None):
    """Render the day, recover it with `run_batch`, compare the sun paths; returns the results dict.

    Parameters
    ----------
    out : path-like
        Output folder.
    quick : bool, default=False
        The smoke-test configuration (`config`).
    cache : bool or path-like, default=True
        Transport cache; the renders are cached beside it (``timelapse/``).
    scheduler, n_workers
        As `run_batch` (default a local cluster with one worker per CPU).
    cfg : TimelapseConfig, optional
        Overrides ``quick``.
    """
    from ..batch import Frame, run_batch
    from ..lighting import Lighting
    from ..plot import save_direction_track
    from ..reference import render_mitsuba
    from ..scene import load_scene

    cfg = cfg or config(quick)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    scene = load_scene(cfg.scene, cfg.size, cfg.size)
    times = daylight_times(cfg.date, cfg.latitude_deg, cfg.longitude_deg, cfg.frames, cfg.min_elevation_deg)
    suns = [solar_position(t, cfg.latitude_deg, cfg.longitude_deg) for t in times]
    sky_map = np.full((64, 128, 3), cfg.sky_radiance, dtype=np.float32)
    renders = cache_folder(cache, "timelapse")
    frames = []
    log(
        f"[timelapse] {cfg.scene} {cfg.size}², {len(times)} frames on {cfg.date} at {cfg.latitude_deg}° N, "
        f"{cfg.longitude_deg}° E, Mitsuba {cfg.mitsuba_spp} spp"
    )
    for k, (t, (enu, el, az)) in enumerate(zip(times, suns)):
        w = _scene_direction(enu)
        key = hashlib.sha256(
            json.dumps(
                [scene.content_hash, w.tolist(), cfg.sun_irradiance, cfg.sky_radiance, cfg.mitsuba_spp, k]
            ).encode()
        ).hexdigest()[:24]
        image, cached = cached_render(
            None if renders is None else renders / f"{key}.npy",
            (cfg.size, cfg.size, 3),
            lambda w=w, k=k: render_mitsuba(
                scene, envmap=sky_map, sources=[(w, cfg.sun_irradiance)], spp=cfg.mitsuba_spp, seed=k
            ),
            "time-lapse render",
        )
        path = out / "frames" / f"t{t:%H%M}.exr"
        write_image(path, image)
        frames.append(Frame(path))
        log(
            f"[timelapse]   {t:%H:%M} UTC: sun elevation {el:.1f}°, azimuth {az:.1f}° from north"
            + (" (cached render)" if cached else "")
        )
    t_render = time.perf_counter() - t0

    result = run_batch(
        scene,
        frames,
        out / "batch",
        method="sparse",
        n_directions=cfg.n_directions,
        spp=cfg.spp,
        cache=cache,
        scheduler=scheduler,
        n_workers=n_workers,
        progress=progress,
        log=log,
    )

    # The true lighting's dominant direction (sun + uniform sky, DESIGN.md §9), for the batch's own column.
    sky_sh = np.zeros((1, 9))
    sky_sh[0, 0] = cfg.sky_radiance * np.sqrt(4 * np.pi)  # L = c₀₀ Y₀₀, Y₀₀ = 1/√(4π)
    rows = []
    for t, (enu, el, az), row in zip(times, suns, result.rows):
        w = _scene_direction(enu)
        truth = Lighting(sky_sh, [w], [[cfg.sun_irradiance]]).dominant_direction()
        ok = row["status"] != "failed" and row["strongest_elevation_deg"] is not None
        sun = _direction(row["strongest_elevation_deg"], row["strongest_azimuth_deg"]) if ok else None
        dom = _direction(row["elevation_deg"], row["azimuth_deg"]) if ok and row["elevation_deg"] is not None else None
        rows.append(
            {
                "frame": row["frame"],
                "time_utc": t.isoformat(),
                "status": row["status"],
                "true_elevation_deg": el,
                "true_azimuth_deg": float(np.degrees(np.arctan2(w[1], w[0])) % 360.0),
                "recovered_elevation_deg": row["strongest_elevation_deg"],
                "recovered_azimuth_deg": row["strongest_azimuth_deg"],
                "sun_error_deg": _angle_deg(sun, w) if sun is not None else None,
                "dominant_error_deg": _angle_deg(dom, truth["direction"]) if dom is not None else None,
                "rms255": row["rms255"],
            }
        )
    errors = np.array([r["sun_error_deg"] for r in rows if r["sun_error_deg"] is not None])
    dom_errors = np.array([r["dominant_error_deg"] for r in rows if r["dominant_error_deg"] is not None])
    worst = (
        rows[int(np.nanargmax([np.nan if r["sun_error_deg"] is None else r["sun_error_deg"] for r in rows]))]
        if len(errors)
        else None
    )

    def write_table(tmp):
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)

    atomic_write(out / "sun_path.csv", write_table)
    labels = [f"{t:%H:%M}" for t in times]

    def track(el_key, az_key):
        return [[np.nan if r[el_key] is None else r[el_key], np.nan if r[az_key] is None else r[az_key]] for r in rows]

    plot = save_direction_track(
        out / "sun_path.png",
        labels,
        {
            "true sun": track("true_elevation_deg", "true_azimuth_deg"),
            "recovered (strongest source)": track("recovered_elevation_deg", "recovered_azimuth_deg"),
        },
        errors={"sun: recovered vs true": [np.nan if r["sun_error_deg"] is None else r["sun_error_deg"] for r in rows]},
        failed=[i for i, r in enumerate(rows) if r["status"] == "failed"],
        title=f"{cfg.scene} {cfg.size}², {cfg.date} at {cfg.latitude_deg}° N {cfg.longitude_deg}° E (UTC times)",
    )
    summary = {
        "config": asdict(cfg),
        "convention": "scene +x east, +y north, +z up; azimuths in the table from +x toward +y",
        "sun_position": "NOAA General Solar Position Calculations (Spencer 1971 series), no refraction",
        "frames": rows,
        "sun_error_deg": {
            "median": float(np.median(errors)) if len(errors) else None,
            "worst": float(errors.max()) if len(errors) else None,
            "worst_frame": worst["frame"] if worst else None,
            "n": int(len(errors)),
        },
        "dominant_error_deg": {
            "median": float(np.median(dom_errors)) if len(dom_errors) else None,
            "worst": float(dom_errors.max()) if len(dom_errors) else None,
        },
        "failed": result.n_failed,
        "batch": {k: result.summary[k] for k in ("ok", "resumed", "failed", "frames_per_second", "cluster")},
        "timings_s": {"render": t_render, "total": time.perf_counter() - t0},
        "machine": {"cpus": cpu_count(), "loadavg": loadavg()},
        "figures": [plot.name],
    }
    write_json(out / "results.json", summary)
    _write_report(out / "report.md", cfg, rows, summary)
    e = summary["sun_error_deg"]
    if len(errors):
        log(
            f"[timelapse] sun direction error over {e['n']} frames: median {e['median']:.2f}°, worst {e['worst']:.2f}° "
            f"({e['worst_frame']}) -> {out}"
        )
    return summary


def _fmt(v, spec=".1f"):
    return "—" if v is None else format(v, spec)


def _write_report(path, cfg, rows, summary):
    e = summary["sun_error_deg"]
    lines = [
        "# Time-lapse: the sun's path recovered frame by frame",
        "",
        f"{cfg.scene} at {cfg.size}×{cfg.size}, rendered with Mitsuba ({cfg.mitsuba_spp} spp, direct light) under the "
        f"sun of {cfg.date} at {cfg.latitude_deg}° N, {cfg.longitude_deg}° E (NOAA solar position, Spencer 1971; no "
        f"refraction) and a uniform sky of radiance {cfg.sky_radiance} (sun irradiance {cfg.sun_irradiance}); "
        f"recovered with `sparselight batch` (method `sparse`, N = {cfg.n_directions}, spp {cfg.spp}). The recovered "
        "sun is the strongest source. Azimuths from +x (east) toward +y (north).",
        "",
        f"**Sun direction error: median {_fmt(e['median'], '.2f')}°, worst {_fmt(e['worst'], '.2f')}° "
        f"({e['worst_frame'] or '—'}) over {e['n']} frames**; dominant direction of the whole lighting against the "
        f"truth's: median {_fmt(summary['dominant_error_deg']['median'], '.2f')}°, worst "
        f"{_fmt(summary['dominant_error_deg']['worst'], '.2f')}°.",
        "",
        "| time (UTC) | true elevation | true azimuth | recovered elevation | recovered azimuth | error (°) "
        "| RMS (255) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['time_utc'][11:16]} | {r['true_elevation_deg']:.1f} | {r['true_azimuth_deg']:.1f} | "
            f"{_fmt(r['recovered_elevation_deg'])} | {_fmt(r['recovered_azimuth_deg'])} | "
            f"{_fmt(r['sun_error_deg'], '.2f')} | {_fmt(r['rms255'], '.2f')} |"
        )
    lines += ["", "![sun path](sun_path.png)", ""]
    atomic_write(path, lambda tmp: tmp.write_text("\n".join(lines), encoding="utf-8"))
