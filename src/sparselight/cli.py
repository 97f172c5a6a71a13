"""The ``sparselight`` command line: a thin argparse layer over the library.

User errors (bad files, sizes, values, names) print one line ``sparselight: error: ...`` and exit
with status 2, without a traceback and without leaving a partial output file. A command checks
every output path it was given (type, folder) before any work, and writes its outputs together
after all of it (`_Outputs`): all of them or none.
"""

import argparse
import json
import os
import secrets
import shutil
import sys
import time
import warnings
from pathlib import Path

from .errors import InputError

_IMAGE_TYPES = (".exr", ".png", ".npy")
_CACHED = (
    "demo",
    "recover",
    "render",
    "insert",
    "synth",
    "experiment",
    "batch",
)  # the commands that use the transport cache

_EPILOG = {
    "demo": "example:\n  sparselight demo --out demo_out\n  sparselight demo --out demo_out --quick",
    "recover": (
        "examples:\n  sparselight synth teacup --envmap pedestrian_overpass --out teacup.exr\n"
        "  sparselight recover teacup teacup.exr --out light.json --render teacup_rec.exr\n"
        "  sparselight recover teacup teacup.exr --method paper --out light_paper.json"
    ),
    "render": "example:\n  sparselight render table-chairs --lighting light.json --out transfer.exr",
    "synth": (
        "examples:\n  sparselight synth teacup --envmap pedestrian_overpass --out teacup.exr\n"
        "  sparselight synth my_scene.json --envmap probe.hdr --rotate 90 --out img.exr --renderer mitsuba"
    ),
    "scene": "example:\n  sparselight scene couch --export couch_scene/",
    "envmap": "example:\n  sparselight envmap light.json --out light_env.exr --width 512",
    "cache": "examples:\n  sparselight cache info\n  sparselight cache clear",
    "batch": (
        "examples:\n  sparselight batch teacup 'frames/*.exr' --out batch_out\n"
        "  sparselight batch teacup --manifest frames.csv --out batch_out --scheduler tcp://10.0.0.5:8786\n"
        "frames.csv: a header 'frame,camera,mask', one frame per line (camera and mask may be empty).\n"
        "exit status: 0 when every frame was fitted (or resumed), 3 when some frames failed (see frames.csv),\n"
        "2 on a usage error."
    ),
    "experiment": "examples:\n  sparselight experiment paper --out paper_out --quick\n  sparselight experiment paper "
    "--out paper_out\n  sparselight experiment photos --out photos_out"
    "\n  sparselight experiment timelapse --out timelapse_out",
    "register": "example:\n  sparselight register chair1 points.json --out camera.json",
    "schema": "example:\n  sparselight schema scene > scene.schema.json",
    "insert": (
        "example:\n  sparselight recover teacup teacup.exr --out light.json\n"
        "  sparselight insert teacup teacup.exr --lighting light.json --objects ball.json --out teacup_ball.exr\n"
        'with ball.json: {"objects": [{"builtin": "sphere", "translate": [-0.07, -0.05, 0.035], "scale": 0.025, '
        '"albedo": [0.9, 0.3, 0.2]}]}'
    ),
}


def _add_transport_args(p, *, fits=True):
    from .transport import DEFAULT_DIRECTIONS, DEFAULT_SPP, PAPER_DIRECTIONS

    p.add_argument(
        "--directions",
        type=int,
        metavar="N",
        help=(
            f"directional sources on the hemisphere (default {DEFAULT_DIRECTIONS}"
            + (f" for sparse, the paper's {PAPER_DIRECTIONS} for its methods sh, nnl, sdp, haar, paper" if fits else "")
            + "; the README's trade-off table)"
        ),
    )
    p.add_argument(
        "--spp",
        type=int,
        default=DEFAULT_SPP,
        metavar="S",
        help=f"sub-pixel samples, a square number (default {DEFAULT_SPP})",
    )
    p.add_argument(
        "--adaptive-spp",
        type=int,
        metavar="S",
        help="trace again with S sub-pixel samples (a square number >= --spp) the pixels whose samples disagree: "
        "silhouettes, depth edges, shadow boundaries under some of the directions (default: off)",
    )
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="override the camera's image size")
    _add_bounces_arg(p)


def _add_bounces_arg(p):
    p.add_argument(
        "--bounces",
        type=int,
        default=1,
        metavar="K",
        help="surface interactions per light path (default 1: direct light only; K adds K - 1 diffuse "
        "interreflections; Mitsuba's max_depth is K + 1)",
    )


def _bounces(args):
    """``--bounces`` K, checked: an integer in [1, MAX_BOUNCES]."""
    from .transport import MAX_BOUNCES

    if not 1 <= args.bounces <= MAX_BOUNCES:
        raise InputError(f"--bounces {args.bounces}: expected an integer in [1, {MAX_BOUNCES}] (1 = direct light only)")
    return args.bounces


def _add_quality_arg(p):
    from .render import DEFAULT_QUALITY, QUALITY, quality_help

    p.add_argument(
        "--quality",
        choices=list(QUALITY),
        default=DEFAULT_QUALITY,
        help=f"of the rendered image (default %(default)s): {quality_help()}",
    )


def _parser():
    from .methods import method_names

    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--quiet", action="store_true", help="no progress bars or messages")
    common.add_argument("--json", action="store_true", help="print a machine-readable summary on stdout")
    common.add_argument(
        "--cache-dir",
        type=Path,
        help="transport cache folder (default: $SPARSELIGHT_CACHE_DIR or ~/.cache/sparselight)",
    )
    common.add_argument("--no-cache", action="store_true", help="neither read nor write the transport cache")

    parser = argparse.ArgumentParser(
        prog="sparselight",
        description="Recover the lighting of a scene from one image with cast shadows (Mei, Ling & Jacobs, TIP 2011), "
        "and relight.",
        epilog="SCENE is a scene file (JSON) or a builtin scene: flagpole, teacup, table-chairs, chair1, chair2, "
        "couch.\n"
        "PROBE is an EXR/.hdr equirectangular map or a bundled probe name. Run 'sparselight COMMAND --help' for more.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    from . import __version__

    parser.add_argument("--version", action="version", version=f"sparselight {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name, help_):
        return sub.add_parser(
            name,
            parents=[common],
            help=help_,
            description=help_,
            epilog=_EPILOG.get(name),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )

    p = add("demo", "the main job on the embedded default: truth, recovery by every method, transfer, figures, report")
    p.add_argument("--out", type=Path, required=True, help="output folder for the report")
    p.add_argument("--quick", action="store_true", help="smaller images and fewer directions (a smoke test)")

    p = add("recover", "recover the lighting of IMAGE of SCENE")
    p.add_argument("scene", metavar="SCENE")
    p.add_argument("image", metavar="IMAGE", help="linear EXR/.hdr/.npy, or sRGB PNG/JPEG; size must match the camera")
    p.add_argument(
        "--method",
        default="sparse" if "sparse" in method_names() else "paper",
        choices=None,
        metavar="M",
        help=f"one of {', '.join(method_names())} (default %(default)s)",
    )
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a method hyper-parameter (repeatable), e.g. --param lam=0.05",
    )
    p.add_argument("--out", type=Path, required=True, help="the lighting file to write (JSON)")
    p.add_argument("--render", type=Path, help="also write the image re-rendered with the recovered lighting")
    p.add_argument("--linear", action="store_true", help="PNG/JPEG values are linear, not sRGB")
    p.add_argument(
        "--camera",
        type=Path,
        metavar="CAMERA.json",
        help="use this camera (e.g. from 'sparselight register') instead of the scene's",
    )
    p.add_argument("--mask", type=Path, metavar="FILE", help="pixels to ignore (PNG or .npy, nonzero = ignore)")
    p.add_argument("--albedo", type=Path, metavar="FILE", help="an albedo image to divide out (paper footnote 1)")
    p.add_argument("--no-clip-8bit", action="store_true", help="keep saturated and near-black pixels of 8-bit photos")
    p.add_argument(
        "--robust",
        choices=["huber", "tukey", "cauchy"],
        help="iteratively reweighted fit with this loss (glossy surfaces, registration error)",
    )
    p.add_argument(
        "--robust-iter", type=int, default=5, metavar="K", help="reweighting iterations with --robust (default 5)"
    )
    _add_transport_args(p)
    _add_quality_arg(p)

    p = add("render", "render SCENE under a lighting file (relighting, illumination transfer)")
    p.add_argument("scene", metavar="SCENE")
    p.add_argument("--lighting", type=Path, required=True, help="a lighting file written by 'recover'")
    p.add_argument("--out", type=Path, required=True, help="output image (.exr, .png or .npy)")
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="override the camera's image size")
    _add_quality_arg(p)
    _add_bounces_arg(p)

    p = add("insert", "insert virtual objects into IMAGE of SCENE, lit and shadowed by a recovered lighting (AR)")
    p.add_argument("scene", metavar="SCENE")
    p.add_argument("image", metavar="IMAGE", help="the photo the lighting was recovered from (as for 'recover')")
    p.add_argument("--lighting", type=Path, required=True, help="a lighting file written by 'recover' from IMAGE")
    p.add_argument(
        "--objects",
        type=Path,
        required=True,
        metavar="OBJECTS.json",
        help='{"objects": [...]}, entries as in a scene file',
    )
    p.add_argument("--out", type=Path, required=True, help="the composite image (.exr, .png or .npy)")
    p.add_argument("--alpha", type=Path, help="also write the objects' coverage of each pixel, linear (.exr or .npy)")
    p.add_argument("--linear", action="store_true", help="PNG/JPEG values are linear, not sRGB")
    p.add_argument(
        "--camera", type=Path, metavar="CAMERA.json", help="use this camera instead of the scene's (as for 'recover')"
    )
    p.add_argument("--size", type=int, nargs=2, metavar=("W", "H"), help="override the camera's image size")
    _add_quality_arg(p)
    _add_bounces_arg(p)

    p = add("synth", "render an image of SCENE under an environment map")
    p.add_argument("scene", metavar="SCENE")
    p.add_argument("--envmap", required=True, metavar="PROBE")
    p.add_argument("--rotate", type=float, default=0.0, metavar="DEG", help="rotate the probe about z by DEG degrees")
    p.add_argument("--out", type=Path, required=True, help="output image (.exr, .png or .npy)")
    p.add_argument("--gray", action="store_true", help="write the luminance-free gray image (mean of RGB)")
    p.add_argument(
        "--renderer",
        choices=["transport", "mitsuba"],
        default="transport",
        help="sparselight's transport (default) or Mitsuba 3's path tracer (optional extra)",
    )
    p.add_argument(
        "--mitsuba-spp", type=int, default=1024, metavar="S", help="samples per pixel for --renderer mitsuba"
    )
    _add_transport_args(p, fits=False)

    p = add("scene", "describe a scene, or export its meshes and a resolved scene file")
    p.add_argument("scene", metavar="SCENE")
    p.add_argument("--export", type=Path, metavar="DIR", help="write PLY meshes and scene.json here")

    p = add("envmap", "write a lighting file as an equirectangular environment map")
    p.add_argument("lighting", type=Path, metavar="LIGHT.json")
    p.add_argument("--out", type=Path, required=True, help="output map (.exr)")
    p.add_argument("--width", type=int, default=256, help="map width W (height W/2; default 256)")

    p = add(
        "batch",
        "recover the lighting of many frames of SCENE on a Dask cluster: a lighting file per frame, a table, a plot",
    )
    p.add_argument("scene", metavar="SCENE")
    p.add_argument("frames", nargs="*", metavar="FRAME", help="image files or quoted glob patterns (as for 'recover')")
    p.add_argument(
        "--manifest",
        type=Path,
        metavar="FILE",
        help="CSV or JSON list of frames, with optional per-frame camera and mask",
    )
    p.add_argument(
        "--out",
        type=Path,
        required=True,
        help="output folder (lighting/FRAME.json, frames.csv, frames.parquet, dominant_direction.png)",
    )
    p.add_argument(
        "--method", default="sparse", metavar="M", help=f"one of {', '.join(method_names())} (default %(default)s)"
    )
    p.add_argument(
        "--param", action="append", default=[], metavar="KEY=VALUE", help="a method hyper-parameter (repeatable)"
    )
    p.add_argument("--linear", action="store_true", help="PNG/JPEG values are linear, not sRGB")
    p.add_argument("--no-clip-8bit", action="store_true", help="keep saturated and near-black pixels of 8-bit photos")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="a running Dask scheduler (default: a local cluster of --workers processes)",
    )
    p.add_argument("--workers", type=int, metavar="K", help="worker processes of the local cluster (default: the CPUs)")
    p.add_argument(
        "--memory-limit",
        metavar="BYTES",
        help="memory for the transport per process, e.g. 4GB (default: a quarter of the machine's, shared); "
        "a bigger transport is built out of core in blocks that fit",
    )
    p.add_argument(
        "--out-of-core", action="store_true", help="build the transport out of core (Zarr, in blocks) whatever its size"
    )
    p.add_argument(
        "--force", action="store_true", help="refit frames whose lighting file is already there and verifies"
    )
    _add_transport_args(p)

    p = add("cache", "show or clear the transport cache")
    p.add_argument("action", choices=["info", "clear"])

    p = add("experiment", "reproduce the paper's tables and figures")
    p.add_argument(
        "name",
        choices=["paper", "photos", "timelapse"],
        help="paper: synthetic Tables 1-3 and figures; photos: photo-like Tables 4-5 (Sec. 6.3); "
        "timelapse: a day of sun recovered frame by frame with 'batch' (needs Mitsuba)",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder for the report")
    p.add_argument("--quick", action="store_true", help="smaller images, fewer directions, two probes (a smoke test)")
    p.add_argument(
        "--probes",
        type=Path,
        help="folder of full-size probes (default ../shared/probes when present, else the bundled copies); other "
        ".exr/.hdr files in it are extra columns of the full run",
    )
    _add_bounces_arg(p)

    p = add("register", "register a camera to a photo from 2-D/3-D point pairs (paper Sec. 6.3.2)")
    p.add_argument("scene", metavar="SCENE", help="gives the intrinsics and image size")
    p.add_argument("points", type=Path, metavar="POINTS.json", help='{"pairs": [[[x, y, z], [u, v]], ...]}')
    p.add_argument("--out", type=Path, required=True, help="CAMERA.json to write")
    p.add_argument("--intrinsics", action="store_true", help="also refine the focal length and principal point")
    p.add_argument(
        "--size",
        type=int,
        nargs=2,
        metavar=("W", "H"),
        help="the photo's size, if not the camera's (intrinsics are scaled)",
    )
    p.add_argument(
        "--click-sigma",
        type=float,
        default=1.0,
        metavar="PX",
        help="σ of the clicks' error in pixels (default 1): points off by over 3.72 σ are rejected as outliers",
    )

    p = add("schema", "print the JSON Schema of an input file (for editors and validators; copies in docs/schemas)")
    p.add_argument("kind", choices=["scene", "objects", "lighting", "camera", "points"])
    return parser


class _Outputs:
    """A command's output files: checked before any work, written together after it, all or none.

    `check` refuses (`InputError`, naming the option) a path of the wrong type, an existing
    folder where a file goes (or a file where a folder goes), a folder under a regular file or
    one that cannot be written, and two outputs on one path. `add` queues a writer; `commit` runs
    each into a temporary name beside its target and, once all have succeeded, renames them into
    place; when one fails, the others' temporary files and the folders made for them are removed.
    """

    def __init__(self):
        self._checked = {}  # resolved path -> option
        self._pending = []  # (path, write(path), is_folder)

    def check(self, path, option, types=None, message=None):
        """The output ``path`` of ``option`` (a `Path`), after checking it; ``types`` None: a folder.

        ``message`` replaces the one for a wrong type.
        """
        path = Path(path)
        if types is not None:
            ext = path.suffix.lower()
            if ext not in types:
                raise InputError(
                    message
                    or f"{option} {path}: cannot write {ext or 'a file without an extension'}; use {', '.join(types)}"
                )
            if path.is_dir():
                raise InputError(f"{option} {path}: is a folder, expected a {'/'.join(types)} file")
        elif path.exists() and not path.is_dir():
            raise InputError(f"{option} {path}: exists and is not a folder")
        folder = path.parent if types is not None else path
        existing = folder
        while not existing.exists() and existing != existing.parent:
            existing = existing.parent
        if not existing.is_dir():
            raise InputError(f"{option} {path}: {existing} is not a folder")
        if not os.access(existing, os.W_OK | os.X_OK):
            raise InputError(f"{option} {path}: cannot write in {existing}")
        key = os.path.abspath(path)
        if key in self._checked:
            raise InputError(f"{option} {path}: the same path as {self._checked[key]}")
        self._checked[key] = option
        return path

    def add(self, path, write, folder=False):
        """Queue ``write(tmp)``, which fills ``tmp`` (a file of ``path``'s type, or a folder) for ``path``."""
        self._pending.append((Path(path), write, folder))

    @staticmethod
    def _missing_folders(path):
        missing = []
        while not path.exists() and path != path.parent:
            missing.append(path)
            path = path.parent
        return missing  # deepest first

    def commit(self):
        staged, made = [], []
        try:
            for path, write, folder in self._pending:
                made += [p for p in self._missing_folders(path if folder else path.parent) if p not in made]
                path.parent.mkdir(parents=True, exist_ok=True)
                tmp = path.with_name(f".{path.stem}.{secrets.token_hex(4)}.part{'' if folder else path.suffix}")
                staged.append((tmp, path, folder))
                if folder:
                    tmp.mkdir()
                write(tmp)
            for tmp, path, folder in staged:
                if folder:
                    path.mkdir(exist_ok=True)
                    for f in sorted(tmp.iterdir()):
                        os.replace(f, path / f.name)
                    tmp.rmdir()
                else:
                    os.replace(tmp, path)
        except BaseException:
            for tmp, _, folder in staged:
                if folder:
                    shutil.rmtree(tmp, ignore_errors=True)
                else:
                    tmp.unlink(missing_ok=True)
            for p in sorted(made, key=lambda p: len(p.parts), reverse=True):
                try:
                    p.rmdir()
                except OSError:
                    pass
            raise
        finally:
            self._pending = []


class _Context:
    """What every command needs: output, caching, timing."""

    def __init__(self, args):
        self.args = args
        self.quiet = args.quiet or args.json
        self.summary = {"command": args.command}
        self.t0 = time.perf_counter()
        self.outputs = _Outputs()

    def check_cache_dir(self):
        """An explicit ``--cache-dir`` that cannot be written is an error (the default one only warns, when used)."""
        folder = self.args.cache_dir
        if not folder or self.args.no_cache:
            return
        try:
            folder.mkdir(parents=True, exist_ok=True)
            with open(folder / f".write-test.{secrets.token_hex(4)}", "xb") as f:
                Path(f.name).unlink()
        except OSError as exc:
            raise InputError(f"--cache-dir {folder}: cannot write there ({exc.strerror or exc})") from None

    @property
    def cache(self):
        if self.args.no_cache:
            return False
        return self.args.cache_dir if self.args.cache_dir else True

    def say(self, msg):
        if not self.quiet:
            print(msg, file=sys.stderr)

    def scene(self, spec):
        from .scene import load_scene

        size = getattr(self.args, "size", None)
        return load_scene(spec, *(size or (None, None)))

    def transport(self, scene, method=None):
        """The transport of ``scene`` on ``--directions``, by default ``method``'s (`Method.default_directions`)."""
        from .transport import DEFAULT_DIRECTIONS, build_transport

        t = time.perf_counter()
        if self.args.directions is not None:
            n_directions = self.args.directions
        else:
            n_directions = DEFAULT_DIRECTIONS if method is None else method.default_directions
        tr = build_transport(
            scene,
            n_directions,
            self.args.spp,
            cache=self.cache,
            progress=not self.quiet,
            bounces=_bounces(self.args),
            adaptive_spp=self.args.adaptive_spp,
        )
        cached = " (cached)" if tr.timings.get("cached") else ""
        bounces = f", {tr.bounces} bounces" if tr.bounces > 1 else ""
        self.say(
            f"transport {scene.name}: {tr.n_pixels} pixels x {tr.n_directions} directions, spp {tr.spp}"
            f"{_refined(tr)}{bounces}{cached}, {time.perf_counter() - t:.1f} s"
        )
        self.summary["transport"] = {"pixels": tr.n_pixels, "directions": tr.n_directions, "spp": tr.spp}
        if tr.adaptive_spp:
            self.summary["transport"].update(adaptive_spp=tr.adaptive_spp, refined_share=tr.refined_share)
        return tr


def _refined(transport):
    """ ", spp S' on P% of the pixels" for an adaptive transport (`build_transport`), else ""."""
    if not getattr(transport, "adaptive_spp", None):
        return ""
    return f", {transport.adaptive_spp} on {transport.refined_share:.1%} of the pixels (adaptive)"


def _probe(spec, rotate=0.0):
    from .envmap import bundled_probe, bundled_probe_names, read_envmap, rotate_envmap

    if spec in bundled_probe_names():
        env = bundled_probe(spec)
        return rotate_envmap(env, rotate) if rotate else env
    path = Path(spec)
    if not path.exists():
        raise InputError(f"{spec}: probe file not found (bundled probes: {', '.join(bundled_probe_names())})")
    return read_envmap(path, rotate_deg=rotate)


def _parse_params(items):
    params = {}
    for item in items:
        if "=" not in item:
            raise InputError(f"--param {item!r}: expected KEY=VALUE")
        key, value = item.split("=", 1)
        try:
            params[key] = json.loads(value)
        except json.JSONDecodeError:
            params[key] = value
    return params


def _radiance(ctx, values, what):
    """``values`` clipped at 0 for writing: a 9-term SH lighting can ring below zero away from its
    peaks, and a file of negative radiance is unphysical (and refused as input by every command)."""
    import numpy as np

    values = np.asarray(values)
    n_neg = int(np.count_nonzero(values < 0))
    if n_neg:
        ctx.say(
            f"note: {what}: {n_neg} of {values.size} values were negative (SH ringing, minimum "
            f"{float(values.min()):.3g}); written as 0"
        )
    return np.maximum(values, 0)


def _scene_and_photo(ctx):
    """The SCENE (with --camera if given) and IMAGE of 'recover' and 'insert', checked to match in size."""
    from .io import read_image

    a = ctx.args
    scene = ctx.scene(a.scene)
    if a.camera:
        scene = scene.with_camera(_camera_file(a.camera))
    image = read_image(a.image, srgb=not a.linear)
    h, w = scene.camera.height, scene.camera.width
    if image.shape[:2] != (h, w):
        raise InputError(
            f"{a.image}: image is {image.shape[1]}x{image.shape[0]} but the camera of {scene.name!r} is {w}x{h}"
        )
    return scene, image


def cmd_recover(ctx):
    from .io import write_image
    from .methods import get_method
    from .metrics import image_errors
    from .methods.robust import RobustMethod
    from .photo import prepare_photo

    a = ctx.args
    ctx.outputs.check(a.out, "--out", (".json",))
    if a.render:
        ctx.outputs.check(a.render, "--render", _IMAGE_TYPES)
    scene, image = _scene_and_photo(ctx)
    try:
        method = get_method(a.method, **_parse_params(a.param))
    except TypeError as exc:
        raise InputError(f"--param: {exc}") from None
    if a.robust:
        method = RobustMethod(method, loss=a.robust, n_iter=a.robust_iter)
    method.validate_params()  # before the (slow) transport
    tr = ctx.transport(scene, method)
    eight_bit = False if a.no_clip_8bit else ("linear" if a.linear else None)
    prep = prepare_photo(tr, image, mask=a.mask, albedo_image=a.albedo, eight_bit=eight_bit)
    if prep.n_excluded:
        ctx.say(prep.summary())
    lighting = prep.fit(method)
    ctx.outputs.add(a.out, lighting.save)
    fitted = lighting.render_on_grid(tr)  # the fit's own model: its RMS is the fit's
    errors = image_errors(prep.pixels, fitted.reshape(tr.n_pixels, -1)[prep.rows].reshape(prep.pixels.shape))
    if a.render:
        # an image of it, off the grid, with the transport's bounces
        image = lighting.render(scene, quality=a.quality, bounces=tr.bounces, progress=not ctx.quiet)
        rendered = _radiance(ctx, image, a.render)
        ctx.outputs.add(a.render, lambda p: write_image(p, rendered))
    ctx.outputs.commit()
    ctx.say(
        f"{lighting.method}: {lighting.n_sources} sources, RMS {errors['rms255']:.2f} (255 scale) on {len(prep.rows)} "
        f"pixels, solve {lighting.timings.get('solve_s', 0):.3f} s -> {a.out}"
    )
    chosen = {k: lighting.params[k] for k in ("lambda", "lambda_ratio", "noise_sigma") if k in lighting.params}
    if "lambda_ratio" in chosen:  # sparse: say which λ its rule chose
        sigma = f", noise level σ̂ = {chosen['noise_sigma']:.3g}" if chosen.get("noise_sigma") is not None else ""
        ctx.say(
            f"λ = {chosen['lambda']:.3g} = {chosen['lambda_ratio']:.3g} λ_max "
            f"({lighting.params['lambda_rule'].split(':')[0]}{sigma})"
        )
        ctx.summary.update(chosen)
    if lighting.n_sources:
        strongest = lighting.strongest_source()
        ctx.say(
            f"strongest source: elevation {strongest['elevation_deg']:.1f}°, azimuth {strongest['azimuth_deg']:.1f}° "
            f"(from +x toward +y), {strongest['share']:.0%} of the sources' irradiance"
        )
        ctx.summary["strongest_source"] = strongest
    dominant = lighting.dominant_direction()
    if dominant is not None:
        held = (
            f"; {dominant['share']:.0%} of the horizontal irradiance in the sources within 5° of it"
            if dominant["source"] is not None
            else "; no source within 5° of it"
        )
        ctx.say(
            f"dominant direction of the whole lighting: elevation {dominant['elevation_deg']:.1f}°, "
            f"azimuth {dominant['azimuth_deg']:.1f}°{held}"
        )
    ctx.summary["dominant_direction"] = dominant
    ctx.summary.update(
        method=lighting.method,
        lighting=str(a.out),
        n_sources=lighting.n_sources,
        timings=lighting.timings,
        excluded=prep.excluded,
        **errors,
    )


def _camera_file(path):
    from .camera import Camera

    return Camera.load(path)


def cmd_render(ctx):
    from .io import write_image
    from .lighting import Lighting

    a = ctx.args
    ctx.outputs.check(a.out, "--out", _IMAGE_TYPES)
    bounces = _bounces(a)
    lighting = Lighting.load(a.lighting)
    scene = ctx.scene(a.scene)
    image = _radiance(ctx, lighting.render(scene, quality=a.quality, bounces=bounces, progress=not ctx.quiet), a.out)
    ctx.outputs.add(a.out, lambda p: write_image(p, image))
    ctx.outputs.commit()
    ctx.say(f"rendered {scene.name} under {a.lighting} -> {a.out}")
    ctx.summary.update(out=str(a.out), scene=scene.name)


def cmd_insert(ctx):
    from .insertion import insert_objects
    from .io import write_image
    from .lighting import Lighting
    from .scene import load_objects

    a = ctx.args
    ctx.outputs.check(a.out, "--out", _IMAGE_TYPES)
    bounces = _bounces(a)
    if a.alpha:
        ctx.outputs.check(
            a.alpha,
            "--alpha",
            (".exr", ".npy"),
            f"--alpha {a.alpha}: the alpha matte is linear coverage: write it as .exr or .npy",
        )
    lighting = Lighting.load(a.lighting)
    objects = load_objects(a.objects)
    scene, image = _scene_and_photo(ctx)
    if image.ndim == 3 and image.shape[2] == 3 and lighting.channels == 1:
        image = image.mean(axis=2)  # a gray lighting (recovered from the gray image) composites in gray
    out = insert_objects(
        image,
        scene,
        lighting,
        objects,
        quality=a.quality,
        bounces=bounces,
        progress=not ctx.quiet,
        name=str(a.image),
    )
    ctx.outputs.add(a.out, lambda p: write_image(p, out.composite))
    if a.alpha:
        ctx.outputs.add(a.alpha, lambda p: write_image(p, out.alpha.astype("float32")))
    ctx.outputs.commit()
    covered = int((out.alpha > 0).sum())
    ctx.say(
        f"inserted {', '.join(o.name for o in objects)} into {scene.name} under {a.lighting} ({covered} pixels "
        f"covered) -> {a.out}"
    )
    ctx.summary.update(out=str(a.out), objects=[o.name for o in objects], covered_pixels=covered)


def cmd_synth(ctx):
    from .envmap import envmap_to_weights
    from .io import write_image

    a = ctx.args
    ctx.outputs.check(a.out, "--out", _IMAGE_TYPES)
    scene = ctx.scene(a.scene)
    env = _probe(a.envmap, a.rotate)
    if a.renderer == "mitsuba":
        from .reference import render_mitsuba

        if a.mitsuba_spp < 1:
            raise InputError("--mitsuba-spp must be >= 1")
        image = render_mitsuba(scene, envmap=env, spp=a.mitsuba_spp, bounces=_bounces(a))
    else:
        tr = ctx.transport(scene)
        image = tr.to_image(tr.render_weights(envmap_to_weights(env, tr.omega)))
    if a.gray and image.ndim == 3:
        image = image.mean(axis=2)
    ctx.outputs.add(a.out, lambda p: write_image(p, image))
    ctx.outputs.commit()
    ctx.say(f"synthesised {scene.name} under {a.envmap} ({a.renderer}) -> {a.out}")
    ctx.summary.update(out=str(a.out), renderer=a.renderer)


def cmd_scene(ctx):
    a = ctx.args
    if a.export:
        ctx.outputs.check(a.export, "--export")
    scene = ctx.scene(a.scene)
    info = {
        "name": scene.name,
        "objects": [
            {"name": o.name, "triangles": len(o.mesh.faces), "albedo": o.albedo.tolist()} for o in scene.objects
        ],
        "camera": {
            "width": scene.camera.width,
            "height": scene.camera.height,
            "fov_y": round(scene.camera.fov_y, 3),
            "center": scene.camera.center.tolist(),
        },
        "hash": scene.content_hash,
    }
    if a.export:
        written = []
        ctx.outputs.add(a.export, lambda tmp: written.append(scene.export(tmp)), folder=True)
        ctx.outputs.commit()
        info["exported"] = str(a.export / written[0].name)
    if not a.json:
        print(f"{scene!r}\n  hash {scene.content_hash[:16]}")
        for o in info["objects"]:
            print(f"  {o['name']}: {o['triangles']} triangles, albedo {o['albedo']}")
        if a.export:
            print(f"  exported to {info['exported']}")
    ctx.summary.update(info)


def cmd_envmap(ctx):
    from .io import write_exr
    from .lighting import Lighting

    a = ctx.args
    ctx.outputs.check(a.out, "--out", (".exr",))
    lighting = Lighting.load(a.lighting)
    env = _radiance(ctx, lighting.to_envmap(a.width), a.out)
    ctx.outputs.add(a.out, lambda p: write_exr(p, env))
    ctx.outputs.commit()
    ctx.say(f"{a.lighting} -> {a.out} ({a.width}x{a.width // 2})")
    ctx.summary.update(out=str(a.out))


def cmd_cache(ctx):
    from .transport import cache

    folder = Path(ctx.args.cache_dir) if ctx.args.cache_dir else cache.default_cache_dir()
    if ctx.args.action == "clear":
        entries, size = cache.clear(folder)
        ctx.say(f"cleared {len(entries)} entries ({size / 1e6:.1f} MB) from {folder}")
    else:
        entries, size = cache.list_entries(folder)
        if not ctx.args.json:
            print(f"{folder}: {len(entries)} entries, {size / 1e6:.1f} MB")
            for key, desc in entries:
                print(f"  {key}: {desc or 'unreadable'}")
    ctx.summary.update(folder=str(folder), entries=len(entries), bytes=size)


def cmd_batch(ctx):
    from .batch import EXIT_FAILED_FRAMES, Frame, expand_frames, read_manifest, run_batch

    a = ctx.args
    frames = [Frame(p) for p in expand_frames(a.frames)] + (read_manifest(a.manifest) if a.manifest else [])
    if not frames:
        raise InputError("batch: give frames (files or glob patterns) or --manifest")
    if a.workers is not None and a.workers < 1:
        raise InputError(f"--workers must be >= 1; got {a.workers}")
    memory_limit = None
    if a.memory_limit is not None:
        from dask.utils import parse_bytes

        try:
            memory_limit = parse_bytes(a.memory_limit)
        except ValueError:
            raise InputError(f"--memory-limit {a.memory_limit!r}: expected bytes, e.g. 4000000000 or 4GB") from None
    eight_bit = False if a.no_clip_8bit else ("linear" if a.linear else None)
    result = run_batch(
        ctx.scene(a.scene),
        frames,
        a.out,
        method=a.method,
        params=_parse_params(a.param),
        n_directions=a.directions,
        spp=a.spp,
        adaptive_spp=a.adaptive_spp,
        cache=ctx.cache,
        scheduler=a.scheduler,
        n_workers=a.workers,
        memory_limit=memory_limit,
        out_of_core=a.out_of_core,
        linear=a.linear,
        eight_bit=eight_bit,
        force=a.force,
        progress=not ctx.quiet,
        log=ctx.say,
    )
    s = result.summary
    rate = f" ({s['frames_per_second']:.2f} frames/s)" if s["frames_per_second"] else ""
    ctx.say(
        f"{s['frames']} frames: {s['ok']} fitted, {s['resumed']} resumed, {s['failed']} failed{rate} -> "
        f"{result.table_csv}, {result.plot}"
    )
    for name, error in s["failed_frames"].items():
        ctx.say(f"  failed: {name}: {error}")
    ctx.summary.update(s)
    return EXIT_FAILED_FRAMES if result.n_failed else 0


def cmd_demo(ctx):
    from .demo import run_demo

    report = run_demo(ctx.args.out, quick=ctx.args.quick, cache=ctx.cache, progress=not ctx.quiet, log=ctx.say)
    ctx.summary.update(report)


def cmd_experiment(ctx):
    a = ctx.args
    if a.name == "timelapse":
        from .experiments.timelapse import run_timelapse

        ctx.summary.update(run_timelapse(a.out, quick=a.quick, cache=ctx.cache, progress=not ctx.quiet, log=ctx.say))
        return
    if a.name == "paper":
        from .experiments.paper import run_paper_experiments as run
    else:
        from .experiments.photos import run_photo_experiments as run
    report = run(
        a.out, quick=a.quick, probes=a.probes, cache=ctx.cache, progress=not ctx.quiet, log=ctx.say, bounces=_bounces(a)
    )
    ctx.summary.update(report)


def cmd_register(ctx):
    from .io import atomic_write
    from .registration import camera_to_json, load_points, register_camera

    a = ctx.args
    ctx.outputs.check(a.out, "--out", (".json",))
    scene = ctx.scene(a.scene)
    points3d, pixels = load_points(a.points)
    cam = scene.camera
    reg = register_camera(
        points3d,
        pixels,
        cam.K,
        cam.width,
        cam.height,
        refine_intrinsics=a.intrinsics,
        click_sigma_px=a.click_sigma,
        source=a.points,
    )
    doc = camera_to_json(reg)
    ctx.outputs.add(a.out, lambda p: atomic_write(p, lambda tmp: tmp.write_text(json.dumps(doc, indent=1))))
    ctx.outputs.commit()
    ctx.say(f"{scene.name}: {reg.summary()} -> {a.out}")
    ctx.summary.update(
        out=str(a.out),
        reprojection_rms_px=reg.reprojection_rms_px,
        outliers=[int(i) for i in reg.outliers],
        inlier_threshold_px=reg.inlier_threshold_px,
    )


def cmd_schema(ctx):
    from .schema import json_schema

    print(json.dumps(json_schema(ctx.args.kind), indent=2, ensure_ascii=False))


COMMANDS = {
    "demo": cmd_demo,
    "recover": cmd_recover,
    "render": cmd_render,
    "insert": cmd_insert,
    "synth": cmd_synth,
    "scene": cmd_scene,
    "envmap": cmd_envmap,
    "cache": cmd_cache,
    "batch": cmd_batch,
    "experiment": cmd_experiment,
    "register": cmd_register,
    "schema": cmd_schema,
}


def main(argv=None):
    """Entry point of the ``sparselight`` command; returns the exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    ctx = _Context(args)
    with warnings.catch_warnings():
        warnings.filterwarnings("always", category=RuntimeWarning, module="sparselight")
        warnings.showwarning = lambda message, category, *rest: print(
            f"sparselight: warning: {message}", file=sys.stderr
        )
        try:
            if args.command in _CACHED:
                ctx.check_cache_dir()
            status = COMMANDS[args.command](ctx) or 0
        except InputError as exc:
            print(f"sparselight: error: {exc}", file=sys.stderr)
            return 2
        except (ImportError, OSError) as exc:  # a missing optional extra; an unwritable output path
            print(f"sparselight: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("sparselight: interrupted", file=sys.stderr)
            return 130
    if args.json:
        ctx.summary["wall_s"] = round(time.perf_counter() - ctx.t0, 3)
        print(json.dumps(ctx.summary, indent=1, default=str))
    return status


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
