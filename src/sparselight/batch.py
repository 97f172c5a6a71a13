"""Batch recovery: the lighting of many frames of one scene, fitted on a dask.distributed cluster.

A fixed camera watching a known scene (a webcam, a time-lapse) gives many frames with one light
transport. `run_batch` builds that transport once per distinct camera (in core, or out of core by
`sparselight.transport.blocked` when it exceeds the memory bound), computes what every fit needs
of it (TᵀT, the harmonic projection, the harmonic images) once, ships it to every worker once
(``Client.scatter(..., broadcast=True)``; its Embree scene is rebuilt on the worker on first use)
and fits each frame in a task of its own. Per frame it writes a lighting file; for the run, a
table (CSV and Parquet) of each frame's dominant direction (`Lighting.dominant_direction`),
horizontal irradiance, strongest source and fit RMS, a plot of the dominant direction over the
frames, and a summary JSON.

Resuming: a frame's lighting file records (``params["batch"]``) a key hashing the frame's and its
mask's bytes, the scene with its camera, the method and its hyper-parameters, the grid and the
photo options; a frame whose file loads, validates and holds the current key is not fitted again.
A frame that cannot be read or fitted is a row with status ``failed`` and its error; the others go
on. `run_batch` returns the rows; the CLI exits with `EXIT_FAILED_FRAMES` when any frame failed.
"""

import csv
import glob
import hashlib
import json
import logging
import time
import warnings
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .errors import InputError
from .io import atomic_write, file_sha256, read_json, write_json

__all__ = ["Frame", "BatchResult", "EXIT_FAILED_FRAMES", "COLUMNS", "expand_frames", "read_manifest", "run_batch"]

#: Exit status of ``sparselight batch`` when the run finished but some frames failed (0: all
#: succeeded; 2: a usage error stopped it before any fit).
EXIT_FAILED_FRAMES = 3

#: The table's columns: name, type ("str", "float", "int"), meaning.
COLUMNS = [
    ("frame", "str", "frame name (the image's file stem); its lighting file is lighting/FRAME.json"),
    ("image", "str", "the image file"),
    ("status", "str", "ok (fitted now), resumed (a verified lighting file was there) or failed"),
    ("elevation_deg", "float", "dominant direction of the whole lighting: elevation above the horizon"),
    ("azimuth_deg", "float", "dominant direction: azimuth from +x toward +y, in [0, 360)"),
    ("share", "float", "fraction of the horizontal irradiance in the sources within 5 deg of it"),
    ("irradiance", "float", "horizontal irradiance of the whole lighting, integral of L cos(theta), gray"),
    ("strongest_elevation_deg", "float", "strongest source (largest mean irradiance): elevation"),
    ("strongest_azimuth_deg", "float", "strongest source: azimuth"),
    ("strongest_irradiance", "float", "strongest source: its irradiance (mean of the channels)"),
    ("n_sources", "int", "directional sources in the lighting"),
    ("rms255", "float", "RMS of the fit over the fitted pixels, 255 scale (as 'recover' reports)"),
    ("n_pixels", "int", "geometry pixels fitted (after masks and clipping)"),
    ("seconds", "float", "wall seconds of the frame's task (read, fit, render, write)"),
    ("error", "str", "why a frame failed (empty otherwise); warnings of a fitted one"),
]

_MANIFEST_KEYS = ("frame", "camera", "mask")


@dataclass(frozen=True)
class Frame:
    """One frame to fit: its image, and optionally its own camera file and mask (nonzero = ignore)."""

    image: Path
    camera: Path | None = None
    mask: Path | None = None

    @property
    def name(self):
        return self.image.stem


@dataclass
class BatchResult:
    """What `run_batch` did: ``rows`` (one dict per frame, keys `COLUMNS`, in the frames' order), the
    files written (``table_csv``, ``table_parquet``, ``plot``, ``summary``) and the summary dict."""

    rows: list
    table_csv: Path
    table_parquet: Path
    plot: Path
    summary_path: Path
    summary: dict

    @property
    def n_failed(self):
        return sum(r["status"] == "failed" for r in self.rows)


# -- which frames ----------------------------------------------------------------------------------------


def expand_frames(specs):
    """Image paths from file names and glob patterns (``*``, ``?``, ``[...]``), in order, each pattern's matches sorted.

    A pattern that matches nothing raises `InputError`; a plain name is kept even when missing (that
    frame then fails on its own row).
    """
    paths = []
    for spec in specs:
        spec = str(spec)
        if glob.has_magic(spec):
            matches = sorted(glob.glob(spec))
            if not matches:
                raise InputError(f"{spec}: no frame matches this pattern")
            paths.extend(Path(m) for m in matches)
        else:
            paths.append(Path(spec))
    return paths


def read_manifest(path):
    """The frames listed by a manifest file: CSV with a header, or JSON.

    CSV: columns ``frame`` (required), ``camera`` and ``mask`` (optional; empty cells for none).
    JSON: ``{"frames": [...]}`` or a list, each entry a frame path or an object with those keys.
    Relative paths are relative to the manifest's folder; a frame entry may be a glob pattern.
    """
    path = Path(path)
    base = path.parent
    if path.suffix.lower() == ".csv":
        try:
            with open(path, newline="", encoding="utf-8") as f:
                reader = csv.DictReader(f)
                fields = [k.strip() for k in (reader.fieldnames or [])]
                entries = [{k.strip(): (v or "").strip() for k, v in row.items() if k is not None} for row in reader]
        except FileNotFoundError:
            raise InputError(f"{path}: manifest not found") from None
        except (OSError, UnicodeDecodeError, csv.Error) as exc:
            raise InputError(f"{path}: cannot read the manifest as CSV ({exc})") from None
        if "frame" not in fields:
            raise InputError(
                f"{path}: the manifest's header must name a 'frame' column (and optionally 'camera', "
                f"'mask'); got {fields}"
            )
        unknown = [k for k in fields if k not in _MANIFEST_KEYS]
    elif path.suffix.lower() == ".json":
        doc = read_json(path, "manifest")
        entries = doc.get("frames") if isinstance(doc, dict) else doc
        if not isinstance(entries, list):
            raise InputError(f'{path}: the manifest must be a list of frames or {{"frames": [...]}}')
        entries = [{"frame": e} if isinstance(e, str) else e for e in entries]
        unknown = sorted({k for e in entries if isinstance(e, dict) for k in e if k not in _MANIFEST_KEYS})
    else:
        raise InputError(f"{path}: a manifest must be a .csv or .json file")
    if unknown:
        raise InputError(f"{path}: unknown manifest key(s) {unknown}; expected {list(_MANIFEST_KEYS)}")
    frames = []
    for i, entry in enumerate(entries):
        where = f"{path}: frames[{i}]"
        if not isinstance(entry, dict) or not isinstance(entry.get("frame"), str) or not entry["frame"]:
            raise InputError(f"{where}.frame: expected a path to an image")
        for key in ("camera", "mask"):
            if entry.get(key) not in (None, "") and not isinstance(entry[key], str):
                raise InputError(f"{where}.{key}: expected a path or nothing; got {entry[key]!r}")
        extra = {k: base / entry[k] if entry.get(k) else None for k in ("camera", "mask")}
        for image in expand_frames([base / entry["frame"]]):
            frames.append(Frame(image, **extra))
    return frames


def _check_names(frames):
    seen = {}
    for f in frames:
        if f.name in seen and seen[f.name] != f.image:
            raise InputError(f"frames {seen[f.name]} and {f.image} would both write lighting/{f.name}.json: rename one")
        seen[f.name] = f.image


# -- one frame, on a worker ------------------------------------------------------------------------------------


def _job_key(scene_hash, frame, spec):
    """The key a frame's lighting file must hold to be resumed (module docstring), hex."""
    doc = {
        "version": __version__,
        "scene": scene_hash,
        "image": file_sha256(frame.image),
        "mask": file_sha256(frame.mask) if frame.mask is not None else None,
        **spec,
    }
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


def _summary_row(lighting):
    """The table's lighting columns of a `Lighting`."""
    row = {}
    dominant = lighting.dominant_direction()
    if dominant is not None:
        row.update(
            elevation_deg=dominant["elevation_deg"],
            azimuth_deg=dominant["azimuth_deg"],
            share=dominant["share"],
            irradiance=dominant["irradiance"],
        )
    strongest = lighting.strongest_source()
    if strongest is not None:
        row.update(
            strongest_elevation_deg=strongest["elevation_deg"],
            strongest_azimuth_deg=strongest["azimuth_deg"],
            strongest_irradiance=float(np.mean(strongest["irradiance"])),
        )
    row["n_sources"] = lighting.n_sources
    return row


def fit_frame(transport, frame, spec, out_path, key):
    """Read, fit and save one frame; a row of the table (a failure is a row too, never an exception).

    Parameters
    ----------
    transport : Transport
        Of the frame's scene and camera.
    frame : Frame
    spec : dict
        ``method``, ``params``, ``linear``, ``eight_bit`` (as for 'recover').
    out_path : Path
        The lighting file to write.
    key : str
        `_job_key` of the frame, stored in the file for resuming.
    """
    from .io import read_image
    from .lighting import Lighting
    from .methods import get_method
    from .metrics import image_errors
    from .photo import prepare_photo

    t0 = time.perf_counter()
    row = {"frame": frame.name, "image": str(frame.image)}
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            image = read_image(frame.image, srgb=not spec["linear"])
            h, w = transport.image_shape
            if image.shape[:2] != (h, w):
                raise InputError(f"{frame.image}: image is {image.shape[1]}x{image.shape[0]} but the camera is {w}x{h}")
            prep = prepare_photo(transport, image, mask=frame.mask, eight_bit=spec["eight_bit"])
            lighting = prep.fit(get_method(spec["method"], **spec["params"]))
            fitted = (
                lighting.render_on_grid(transport).reshape(transport.n_pixels, -1)[prep.rows].reshape(prep.pixels.shape)
            )
            rms = image_errors(prep.pixels, fitted)["rms255"]
        record = {"frame": frame.name, "image": str(frame.image), "key": key, "rms255": rms, "n_pixels": len(prep.rows)}
        lighting = Lighting(
            lighting.sh,
            lighting.directions,
            lighting.irradiance,
            lighting.method,
            {**lighting.params, "batch": record},
            lighting.timings,
        )
        lighting.save(out_path)
        notes = sorted({f"{c.category.__name__}: {c.message}" for c in caught})
        row.update(status="ok", rms255=rms, n_pixels=len(prep.rows), error="; ".join(notes), **_summary_row(lighting))
    except Exception as exc:  # noqa: BLE001 - a bad frame is a row of the table, the run goes on
        row.update(_failed_row(frame, exc))
    row["seconds"] = time.perf_counter() - t0
    return row


def _failed_row(frame, exc):
    """The table row of a frame that could not be fitted: its error, one line."""
    error = f"{type(exc).__name__}: {exc}".replace("\n", " ")
    return {"frame": frame.name, "image": str(frame.image), "status": "failed", "error": error, "seconds": 0.0}


def _resumed_row(frame, out_path, key):
    """The row of a frame whose lighting file is there, validates and holds ``key``; else None."""
    from .lighting import Lighting

    if not out_path.is_file():
        return None
    try:
        lighting = Lighting.load(out_path)
    except InputError:
        return None
    record = lighting.params.get("batch")
    if not isinstance(record, dict) or record.get("key") != key:
        return None
    return {
        "frame": frame.name,
        "image": str(frame.image),
        "status": "resumed",
        "rms255": record.get("rms255"),
        "n_pixels": record.get("n_pixels"),
        "seconds": 0.0,
        "error": "",
        **_summary_row(lighting),
    }


# -- the cluster and the transports ------------------------------------------------------------------------------


@contextmanager
def local_cluster(n_workers=None):
    """A `distributed.LocalCluster` on 127.0.0.1 of ``n_workers`` one-thread processes (default: the CPU count)."""
    from distributed import LocalCluster

    from .experiments._common import cpu_count

    n = int(n_workers) if n_workers else cpu_count()
    # Local only; the scheduler's HTTP server on a free port (its default, 8787, may be taken by another cluster).
    # Workers log below CRITICAL to nowhere: a heartbeat that races the scheduler's shutdown logs a traceback at
    # ERROR (seen in bench_batch), while what matters reaches the client (a frame's error is a row of the table,
    # a lost worker an exception of its task).
    with LocalCluster(
        n_workers=n,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        silence_logs=logging.CRITICAL,
    ) as cluster:
        yield cluster


@contextmanager
def _client(scheduler, n_workers):
    """A distributed Client: of the scheduler at ``scheduler``, else of a `local_cluster` of ``n_workers`` processes."""
    from distributed import Client

    if scheduler:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as exc:
            raise InputError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        with client:
            yield client
        return
    with local_cluster(n_workers) as cluster, Client(cluster) as client:
        yield client


def _transport(scene, spec, client, memory_limit, out_of_core, cache, log):
    """The scene's transport (in core when a full-image T fits ``memory_limit``) with what every fit needs of it."""
    from .transport import build_transport
    from .transport.blocked import build_blocked_transport, incore_bytes

    t0 = time.perf_counter()
    N, spp, adaptive_spp = spec["n_directions"], spec["spp"], spec.get("adaptive_spp")
    if out_of_core or incore_bytes(scene, N) > memory_limit:
        if adaptive_spp is not None:  # `run_batch` refused it with out_of_core already
            raise InputError(
                f"scene {scene.name!r}: its {scene.camera.width}x{scene.camera.height} transport exceeds the memory "
                "limit and would be built out of core, where adaptive sub-pixel sampling is not available; drop "
                "--adaptive-spp or raise --memory-limit"
            )
        tr = build_blocked_transport(scene, N, spp, cache=cache, memory_limit=memory_limit, client=client)
        where = f"out of core in {tr.timings.get('blocks', 'stored')} blocks of {tr.block_rows} rows"
    else:
        tr = build_transport(scene, N, spp, cache=cache, adaptive_spp=adaptive_spp)
        where = "in core"
        if tr.adaptive_spp:
            where += f", {tr.adaptive_spp} sub-pixel samples on {tr.refined_share:.1%} of the pixels"
    _ = tr.projection  # TᵀT and the harmonic projection, computed here once and shipped with the transport
    tr.harmonic_images(2)
    cached = " (cached)" if tr.timings.get("cached") else ""
    log(
        f"transport {scene.name}: {tr.n_pixels} pixels x {tr.n_directions} directions, {where}{cached}, "
        f"{time.perf_counter() - t0:.1f} s"
    )
    return tr


def run_batch(
    scene,
    frames,
    out,
    *,
    method="sparse",
    params=None,
    n_directions=None,
    spp=None,
    adaptive_spp=None,
    cache=True,
    scheduler=None,
    n_workers=None,
    memory_limit=None,
    out_of_core=False,
    linear=False,
    eight_bit=None,
    force=False,
    progress=False,
    log=print,
):
    """Recover the lighting of every frame on a Dask cluster; write the lighting files, the table, the plot.

    Parameters
    ----------
    scene : Scene
        The scene with the camera of frames that name none.
    frames : list of Frame
    out : path-like
        Output folder: ``lighting/FRAME.json``, ``frames.csv``, ``frames.parquet``,
        ``dominant_direction.png``, ``batch.json``.
    method : str, default="sparse"
        A registered method (`sparselight.methods.METHODS`).
    params : dict, optional
        Its hyper-parameters.
    n_directions, spp : int, optional
        The transport's grid (default the method's, `Method.default_directions`) and sub-pixel
        samples (default `build_transport`'s).
    adaptive_spp : int, optional
        Adaptive sub-pixel sampling of the transport (`build_transport`); in core only: an
        out-of-core transport (``out_of_core`` or over ``memory_limit``) with it raises `InputError`.
    cache : bool or path-like, default=True
        The transport cache (`build_transport`).
    scheduler : str, optional
        Address of a running Dask scheduler (e.g. ``tcp://10.0.0.5:8786``); default a LocalCluster.
    n_workers : int, optional
        LocalCluster worker processes (one thread each); default the CPUs of this machine.
    memory_limit : int, optional
        Bytes per process for the transport: in core when the whole image's T (H·W·N·4 bytes) fits,
        else out of core with blocks that fit (`sparselight.transport.blocked`). Default
        `default_memory_limit` shared by the workers and this process.
    out_of_core : bool, default=False
        Build the transport out of core whatever its size.
    linear, eight_bit
        As 'recover' (``--linear``, ``--no-clip-8bit``): PNG/JPEG values are linear; the clipped
        pixels of 8/16-bit files (`prepare_photo`).
    force : bool, default=False
        Fit every frame, even those whose lighting file is there and verifies.
    progress : bool, default=False
        A progress bar over the frames.
    log : callable
        Receives one line per step.

    Returns
    -------
    BatchResult
    """
    from .camera import Camera
    from .methods import get_method
    from .transport import DEFAULT_SPP
    from .transport.blocked import default_memory_limit

    # Absolute paths: the workers need not share this process's working directory (a remote cluster
    # must share the file system of the frames, masks, output folder and an out-of-core store).
    frames = [
        Frame(
            f.image.absolute(),
            None if f.camera is None else f.camera.absolute(),
            None if f.mask is None else f.mask.absolute(),
        )
        for f in frames
    ]
    if not frames:
        raise InputError("no frames to fit")
    _check_names(frames)
    params = dict(params or {})
    try:
        fitter = get_method(method, **params)
    except TypeError as exc:
        raise InputError(f"--param: {exc}") from None
    fitter.validate_params()
    spec = {
        "method": method,
        "params": params,
        "linear": bool(linear),
        "eight_bit": eight_bit,
        "n_directions": int(n_directions or fitter.default_directions),
        "spp": int(spp or DEFAULT_SPP),
        "adaptive_spp": None if adaptive_spp is None else int(adaptive_spp),
    }
    if out_of_core and spec["adaptive_spp"] is not None:
        raise InputError("adaptive sub-pixel sampling (--adaptive-spp) is not available out of core (--out-of-core)")
    fit_spec = {k: spec[k] for k in ("method", "params", "linear", "eight_bit")}
    out = Path(out).absolute()
    (out / "lighting").mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()

    # Frames by camera: the transport is built once per distinct camera (keyed by the scene's hash).
    rows, pending, scenes = {}, [], {}
    for frame in frames:
        out_path = out / "lighting" / f"{frame.name}.json"
        try:
            cam_scene = scene if frame.camera is None else scene.with_camera(Camera.load(frame.camera))
            if frame.mask is not None and not frame.mask.is_file():
                raise InputError(f"{frame.mask}: mask file not found")
            key = _job_key(cam_scene.content_hash, frame, spec)
        except (InputError, OSError) as exc:
            rows[frame.name] = _failed_row(frame, exc)
            continue
        resumed = None if force else _resumed_row(frame, out_path, key)
        if resumed is not None:
            rows[frame.name] = resumed
            continue
        scenes.setdefault(cam_scene.content_hash, cam_scene)
        pending.append((frame, cam_scene.content_hash, out_path, key))
    n_resumed = sum(r["status"] == "resumed" for r in rows.values())
    if n_resumed:
        log(f"{n_resumed} of {len(frames)} frames already have a verified lighting file (resumed, not refitted)")

    cluster_info = {}
    if pending:
        with _client(scheduler, n_workers) as client:
            workers = client.scheduler_info()["workers"]
            cluster_info = {"scheduler": client.scheduler.address, "workers": len(workers)}
            limit = int(memory_limit) if memory_limit else default_memory_limit(processes=len(workers) + 1)
            cluster_info["memory_limit"] = limit
            log(f"dask cluster {client.scheduler.address}: {len(workers)} workers; fitting {len(pending)} frames")
            shipped = {}
            for h, cam_scene in scenes.items():
                tr = _transport(cam_scene, spec, client, limit, out_of_core, cache, log)
                shipped[h] = client.scatter(tr, broadcast=True, hash=False)
                del tr
            t_fit = time.perf_counter()
            rows.update(_fit_all(client, pending, shipped, fit_spec, progress))
            cluster_info["fit_wall_s"] = time.perf_counter() - t_fit
    ordered = [_complete(rows[f.name]) for f in frames]
    wall = time.perf_counter() - t_start
    return _write_outputs(out, ordered, spec, cluster_info, wall, len(pending))


def _fit_all(client, pending, shipped, fit_spec, progress):
    """Submit one task per frame; rows by frame name as the tasks finish (a lost task is a failed row)."""
    from distributed import as_completed
    from tqdm import tqdm

    futures = {}
    for frame, h, out_path, key in pending:
        fut = client.submit(fit_frame, shipped[h], frame, fit_spec, out_path, key, pure=False)
        futures[fut] = frame
    rows = {}
    with tqdm(total=len(futures), desc="frames", unit="frame", disable=not progress) as bar:
        for fut in as_completed(futures):
            frame = futures[fut]
            try:
                rows[frame.name] = fut.result()
            except Exception as exc:  # noqa: BLE001 - the worker died or the task could not run
                rows[frame.name] = _failed_row(frame, exc)
            fut.release()
            bar.update(1)
    return rows


def _complete(row):
    """A row with every column of `COLUMNS` (None where a frame has no value)."""
    return {name: row.get(name, "" if kind == "str" else None) for name, kind, _ in COLUMNS}


# -- outputs -----------------------------------------------------------------------------------------------------------


def _write_outputs(out, rows, spec, cluster_info, wall, n_fitted):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from .plot import save_direction_track

    csv_path = out / "frames.csv"

    def write_csv(tmp):
        with open(tmp, "w", newline="", encoding="utf-8") as f:
            writer = csv.DictWriter(f, fieldnames=[c[0] for c in COLUMNS])
            writer.writeheader()
            writer.writerows(rows)

    atomic_write(csv_path, write_csv)
    types = {"str": pa.string(), "float": pa.float64(), "int": pa.int64()}
    schema = pa.schema([pa.field(name, types[kind], metadata={"description": doc}) for name, kind, doc in COLUMNS])
    table = pa.Table.from_pylist(rows, schema=schema)
    parquet_path = out / "frames.parquet"
    atomic_write(parquet_path, lambda tmp: pq.write_table(table, tmp))

    def track(prefix):
        return np.array(
            [
                [
                    np.nan if r[f"{prefix}elevation_deg"] is None else r[f"{prefix}elevation_deg"],
                    np.nan if r[f"{prefix}azimuth_deg"] is None else r[f"{prefix}azimuth_deg"],
                ]
                for r in rows
            ]
        )

    failed = [i for i, r in enumerate(rows) if r["status"] == "failed"]
    plot_path = save_direction_track(
        out / "dominant_direction.png",
        [r["frame"] for r in rows],
        {"dominant direction": track(""), "strongest source": track("strongest_")},
        failed=failed,
        title=f"{len(rows)} frames, method {spec['method']}",
    )
    counts = {s: sum(r["status"] == s for r in rows) for s in ("ok", "resumed", "failed")}
    fit_seconds = [r["seconds"] for r in rows if r["status"] == "ok"]
    summary = {
        "frames": len(rows),
        **counts,
        "method": spec["method"],
        "params": spec["params"],
        "n_directions": spec["n_directions"],
        "spp": spec["spp"],
        "adaptive_spp": spec["adaptive_spp"],
        "cluster": cluster_info,
        "wall_s": wall,
        # frames fitted per second of the fitting phase (after the cluster and the transports were ready)
        "frames_per_second": n_fitted / cluster_info["fit_wall_s"] if n_fitted else None,
        "median_task_s": float(np.median(fit_seconds)) if fit_seconds else None,
        "failed_frames": {r["frame"]: r["error"] for r in rows if r["status"] == "failed"},
        "table": {"csv": csv_path.name, "parquet": parquet_path.name, "columns": {c[0]: c[2] for c in COLUMNS}},
        "plot": plot_path.name,
    }
    summary_path = write_json(out / "batch.json", summary)
    return BatchResult(rows, csv_path, parquet_path, plot_path, summary_path, summary)
