"""Property-based tests of the input files and the command line (issue 17).

A file with one wrong value is refused with one line that names the file and the key; every valid
file loads (and round trips); through the CLI a bad file or option exits 2 with exactly one line
``sparselight: error: ...``, no traceback and no output file. The expectations below are written
from the file formats (DESIGN.md §5 and the ranges stated in `sparselight.schema`), independently
of the schema code. Hypothesis runs derandomized with bounded examples, so the tests are
deterministic and take seconds.
"""

import contextlib
import copy
import io
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import write_json_file
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

import sparselight
from sparselight.camera import Camera
from sparselight.cli import main
from sparselight.errors import InputError
from sparselight.lighting import Lighting
from sparselight.registration import load_points
from sparselight.scene import load_objects, load_scene

FUZZ = settings(
    max_examples=60,
    derandomize=True,
    deadline=None,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

MUTATIONS = {
    "string": "x",
    "null": None,
    "list": ["x"],
    "object": {"x": 1},
    "true": True,
    "-1": -1,
    "0": 0,
    "1e308": 1e308,
    "nan": math.nan,
    "inf": math.inf,
}

LOOK = {"eye": [6, -6, 5], "target": [0, 0, 0.5], "up": [0, 0, 1], "fov_y": 40, "width": 32, "height": 24}
MATRIX = Camera.look_at([3, -4, 2], [0, 0, 0.5], fov_y=50, width=40, height=30).to_dict()
OBJECTS = [
    {
        "mesh": "bench.obj",
        "albedo": 0.8,
        "translate": [0.5, 0.25, 0],
        "rotate_deg": [0, 0, 30],
        "scale": 1.5,
        "name": "b",
    },
    {"builtin": "ground", "size": 20.0, "albedo": [0.8, 0.7, 0.6]},
]
LIGHT = {
    "format": "sparselight.lighting/1",
    "method": "sparse",
    "channels": 1,
    "sh": {"order": 1, "coefficients": [[0.5, 0.1, 0.2, -0.1]]},
    "sources": [
        {"direction": [0.6, 0.0, 0.8], "irradiance": [2.0]},
        {"direction": [0.0, -0.6, 0.8], "irradiance": [0.5]},
    ],
    "params": {"lam": 0.1, "solver": "l1_ls"},
    "timings": {"solve_s": 0.2},
}
POINTS = {"pairs": [[[0.1, 0.2, 0.3], [10.5, 20.5]], [[1, 0, 0], [3, 4]], [[0, 1, 0.5], [7.25, 1]]]}

# (name, loader, file name, valid document)
BASES = {
    "scene-look-at": (load_scene, "scene.json", {"name": "s", "camera": LOOK, "objects": OBJECTS}),
    "scene-matrix": (load_scene, "scene.json", {"camera": MATRIX, "objects": OBJECTS[:1]}),
    "objects": (load_objects, "objects.json", {"objects": OBJECTS}),
    "lighting": (Lighting.load, "light.json", LIGHT),
    "camera-matrix": (Camera.load, "camera.json", {**MATRIX, "reprojection_rms_px": 0.4}),
    "camera-look-at": (Camera.load, "camera.json", LOOK),
    "points": (load_points, "points.json", POINTS),
}

ANY = set(MUTATIONS)
# Which of MUTATIONS are valid where (full-match regex on the key path); everything else must be refused.
# A mutation that leaves the value as it was (0 where it was 0) is valid too.
VALID = [
    (r"name|(camera\.)?objects\[\d\]\.name|method", {"string"}),
    (r"(camera\.)?(eye|target|t)\[\d\]|(camera\.)?K\[[01]\]\[2\]", {"-1", "0"}),  # points, translation, cx, cy
    (r"(camera\.)?up\[[01]\]", {"-1", "0"}),
    (r"(camera\.)?up\[2\]", {"-1"}),  # up = 0 would be parallel to nothing: no frame
    (r"objects\[\d\]\.(translate|rotate_deg)\[\d\]", {"-1", "0"}),
    (r"objects\[\d\]\.albedo(\[\d\])?", {"0"}),
    (r"reprojection_rms_px", {"0", "1e308"}),
    (r"sh\.coefficients\[\d\]\[\d\]", {"-1", "0"}),
    (r"sources\[\d\]\.irradiance\[\d\]", {"0"}),
    (r"params|timings", {"object"}),
    (r"params\..+", ANY),
    (r"timings\.\w+", {"0", "1e308"}),
    (r"pairs\[\d\]\[\d\]\[\d\]", {"-1", "0"}),
]


def _path(parts):
    text = ""
    for p in parts:
        text += f"[{p}]" if isinstance(p, int) else (f".{p}" if text else p)
    return text


def _nodes(doc, prefix=()):
    """Key paths of every value below the root."""
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for key, value in items:
        yield prefix + (key,)
        yield from _nodes(value, prefix + (key,))


def _get(doc, parts):
    for p in parts:
        doc = doc[p]
    return doc


def _mutated(doc, parts, value):
    doc = copy.deepcopy(doc)
    _get(doc, parts[:-1])[parts[-1]] = value
    return doc


def _same(a, b):
    numbers = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in (a, b))
    return a == b if numbers else json.dumps(a) == json.dumps(b)


def _valid(base, parts, label):
    if _same(_get(BASES[base][2], parts), MUTATIONS[label]):
        return True
    path = _path(parts)
    return any(re.fullmatch(rx, path) and label in labels for rx, labels in VALID)


CASES = [(base, parts, label) for base in BASES for parts in _nodes(BASES[base][2]) for label in MUTATIONS]
INVALID = [c for c in CASES if not _valid(*c)]


def _check_refusal(message, path, key):
    """One line, the file first, then the key path at, above or below ``key`` (or naming it)."""
    assert "\n" not in message and message.startswith(f"{path}: "), message
    reported = message[len(f"{path}: ") :].split(": ")[0]
    assert key.startswith(reported) or reported.startswith(key) or key in message, (key, message)


def test_every_single_mutation_is_refused_naming_the_key_or_loads(folder):
    """Each value of each kind of file replaced by each of MUTATIONS, exhaustively (the issue's experiment)."""
    assert len(CASES) > 1000 and len(INVALID) > 0.7 * len(CASES)
    wrong = []
    for base, parts, label in CASES:
        loader, name, doc = BASES[base]
        path = write_json_file(folder, name, _mutated(doc, parts, MUTATIONS[label]))
        try:
            loader(path)
            refused = None
        except InputError as exc:
            refused = str(exc)
        key = _path(parts)
        if _valid(base, parts, label):
            if refused is not None:
                wrong.append(f"{base} {key}={label} refused: {refused}")
        elif refused is None:
            wrong.append(f"{base} {key}={label} accepted")
        else:
            try:
                _check_refusal(refused, path, key)
            except AssertionError:
                wrong.append(f"{base} {key}={label}: {refused}")
    assert not wrong, "\n".join(wrong)


def _json_values():
    leaves = st.none() | st.booleans() | st.integers(-(10**30), 10**30) | st.floats() | st.text(max_size=6)

    def nest(inner):
        return st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3)

    return st.recursive(leaves, nest, max_leaves=5)


def _json_type(value):
    if isinstance(value, bool) or value is None:
        return repr(value)
    return {int: "number", float: "number", str: "string", list: "list", dict: "object"}[type(value)]


@FUZZ
@given(data=st.data())
def test_a_value_of_another_json_type_is_refused_naming_the_key(folder, data):
    base = data.draw(st.sampled_from(sorted(BASES)))
    loader, name, doc = BASES[base]
    parts = data.draw(st.sampled_from([p for p in _nodes(doc) if not _path(p).startswith("params.")]))
    original = _get(doc, parts)
    value = data.draw(_json_values().filter(lambda v: _json_type(v) != _json_type(original)))
    either_form = {_json_type(original), _json_type(value)} <= {"number", "list"}
    if re.search(r"\.(albedo|scale)$", _path(parts)) and either_form:
        return  # the other form of a number-or-3-numbers field (either way): checked by the valid-file tests
    path = write_json_file(folder, name, _mutated(doc, parts, value))
    with pytest.raises(InputError) as info:
        loader(path)
    _check_refusal(str(info.value), path, _path(parts))


# Ranges of the plain numeric fields (no relation to other fields), as stated in the formats:
# (key path regex, lower, upper, lower inclusive, upper inclusive, integer).
RANGES = [
    (r"(camera\.)?(eye|target)\[\d\]|objects\[\d\]\.translate\[\d\]", -1e6, 1e6, True, True, False),
    (r"(camera\.)?fov_y", 0, 180, False, False, False),
    (r"(camera\.)?(width|height)", 1, 8192, True, True, True),
    (r"objects\[\d\]\.rotate_deg\[\d\]", -360, 360, True, True, False),
    (r"objects\[\d\]\.(albedo|albedo\[\d\])", 0, 1, True, True, False),
    (r"objects\[\d\]\.(size|scale)", 1e-6, 1e6, True, True, False),
    (r"sh\.coefficients\[\d\]\[\d\]", -1e20, 1e20, True, True, False),
    (r"sources\[\d\]\.irradiance\[\d\]", 0, 1e20, True, True, False),
    (r"timings\.\w+|reprojection_rms_px", 0, math.inf, True, True, False),
    (r"pairs\[\d\]\[\d\]\[\d\]", -1e6, 1e6, True, True, False),
]


def _in_range(x, lo, hi, lo_in, hi_in, integer):
    if isinstance(x, float) and (integer or not math.isfinite(x)):
        return False
    return (lo <= x if lo_in else lo < x) and (x <= hi if hi_in else x < hi)


@FUZZ
@given(data=st.data())
def test_numbers_are_refused_exactly_outside_their_stated_range(folder, data):
    base = data.draw(st.sampled_from(sorted(BASES)))
    loader, name, doc = BASES[base]
    ranged = [(p, r) for p in _nodes(doc) for r in RANGES if re.fullmatch(r[0], _path(p))]
    if not ranged:
        return
    parts, (_, lo, hi, lo_in, hi_in, integer) = data.draw(st.sampled_from(ranged))
    edges = [lo, hi, -1e308, 1e308, 0, -0.0, 5e-324]
    inside = st.floats(min_value=float(lo), max_value=min(float(hi), 1e300))
    x = data.draw(
        st.sampled_from(edges)
        | st.floats()
        | st.integers(-(10**7), 10**7)
        | st.floats(min_value=-1e7, max_value=1e7)
        | inside
    )
    if integer and isinstance(x, float) and math.isfinite(x) and x.is_integer() and data.draw(st.booleans()):
        x = int(x)  # 32.0 is refused as an integer, 32 accepted
    key = _path(parts)
    expect = _in_range(x, lo, hi, lo_in, hi_in, integer)
    if re.fullmatch(r"(camera\.)?fov_y", key) and expect:
        focal = 0.5 * _get(doc, parts[:-1])["height"] / math.tan(math.radians(x) / 2)
        expect = focal <= 1e12  # a stated limit of the K entries, pixels
    path = write_json_file(folder, name, _mutated(doc, parts, x))
    if expect:
        loader(path)
    else:
        with pytest.raises(InputError) as info:
            loader(path)
        _check_refusal(str(info.value), path, key)


# -- valid files -------------------------------------------------------------------------------------
_coord = st.floats(-100, 100)
_vec = st.lists(_coord, min_size=3, max_size=3)
_albedo = st.floats(0, 1) | st.lists(st.floats(0, 1), min_size=3, max_size=3)
_scale = st.floats(1e-3, 1e3) | st.lists(st.floats(1e-3, 1e3), min_size=3, max_size=3)


@st.composite
def _look_at(draw):
    eye, target, up = draw(_vec), draw(_vec), draw(_vec)
    forward = np.subtract(target, eye)
    assume(np.linalg.norm(forward) > 1e-3 and np.linalg.norm(np.cross(forward / np.linalg.norm(forward), up)) > 1e-3)
    cam = {"eye": eye, "target": target, "up": up}
    for key, value in (("fov_y", st.floats(1, 179)), ("width", st.integers(1, 8192)), ("height", st.integers(1, 8192))):
        if draw(st.booleans()):
            cam[key] = draw(value)
    return cam


@st.composite
def _object(draw):
    entry = draw(
        st.sampled_from(
            [
                {"mesh": "bench.obj"},
                {"builtin": "ground", "size": draw(st.floats(1e-3, 1e3))},
                {"builtin": "box"},
                {"builtin": "ground"},
            ]
        )
    )
    angles = st.lists(st.floats(-360, 360), min_size=3, max_size=3)
    for key, value in (
        ("albedo", _albedo),
        ("translate", _vec),
        ("rotate_deg", angles),
        ("scale", _scale),
        ("name", st.text(min_size=1, max_size=8)),
    ):
        if draw(st.booleans()):
            entry[key] = draw(value)
    return entry


@FUZZ
@given(camera=_look_at(), objects=st.lists(_object(), min_size=1, max_size=3), matrix=st.booleans())
def test_every_generated_valid_scene_loads_and_round_trips(folder, camera, objects, matrix):
    if matrix:
        camera = Camera.from_dict(camera).to_dict()
    scene = load_scene(write_json_file(folder, "valid.json", {"camera": camera, "objects": objects}))
    assert len(scene.objects) == len(objects)
    for obj, entry in zip(scene.objects, objects):
        np.testing.assert_array_equal(obj.albedo, np.broadcast_to(entry.get("albedo", 0.8), (3,)))
    assert load_scene(scene.export(folder / "export")).content_hash == scene.content_hash
    assert load_objects(write_json_file(folder, "objs.json", {"objects": objects}))[0].name == scene.objects[0].name


@st.composite
def _lighting(draw):
    channels, order = draw(st.sampled_from([1, 3])), draw(st.integers(-1, 3))
    coef = draw(
        st.lists(
            st.lists(st.floats(-1e3, 1e3), min_size=(order + 1) ** 2, max_size=(order + 1) ** 2),
            min_size=channels,
            max_size=channels,
        )
    )
    sources = []
    for v in draw(st.lists(st.lists(st.floats(-1, 1), min_size=3, max_size=3), max_size=4)):
        if np.linalg.norm(v) > 0.1:
            d = np.asarray(v) / np.linalg.norm(v)
            irradiance = draw(st.lists(st.floats(0, 1e6), min_size=channels, max_size=channels))
            sources.append({"direction": d.tolist(), "irradiance": irradiance})
    doc = {
        "format": "sparselight.lighting/1",
        "channels": channels,
        "sh": {"order": order, "coefficients": coef},
        "sources": sources,
    }
    if draw(st.booleans()):
        doc |= {
            "method": draw(st.text(max_size=5)),
            "params": draw(st.dictionaries(st.text(max_size=4), _json_values(), max_size=2)),
            "timings": draw(st.dictionaries(st.text(max_size=4), st.floats(0, 1e3), max_size=2)),
        }
    return doc


@FUZZ
@given(doc=_lighting())
def test_every_generated_valid_lighting_file_loads_and_round_trips(folder, doc):
    path = write_json_file(folder, "light.json", doc)
    lighting = Lighting.load(path)
    assert lighting.channels == doc["channels"] and lighting.n_sources == len(doc["sources"])
    lighting.save(path)
    assert Lighting.load(path).to_dict() == json.loads(json.dumps(lighting.to_dict()))


@FUZZ
@given(
    camera=_look_at(),
    rms=st.floats(0, 100),
    pairs=st.lists(st.tuples(_vec, st.lists(st.floats(-1e4, 1e4), min_size=2, max_size=2)), max_size=8),
)
def test_every_generated_camera_and_points_file_loads(folder, camera, rms, pairs):
    cam = Camera.from_dict(camera)
    back = Camera.load(write_json_file(folder, "camera.json", {**cam.to_dict(), "reprojection_rms_px": rms}))
    assert np.array_equal(back.K, cam.K) and np.array_equal(back.R, cam.R) and np.array_equal(back.t, cam.t)
    X, x = load_points(write_json_file(folder, "points.json", {"pairs": [[list(p), list(q)] for p, q in pairs]}))
    assert X.shape == (len(pairs), 3) and np.array_equal(x, np.array([q for _, q in pairs]).reshape(-1, 2))


# -- the command line --------------------------------------------------------------------------------
def _run(argv):
    err, out = io.StringIO(), io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        status = main(argv)
    return status, err.getvalue()


def _assert_one_error_line(status, stderr):
    lines = stderr.splitlines()
    assert status == 2 and len(lines) == 1 and lines[0].startswith("sparselight: error: "), stderr
    assert "Traceback" not in stderr


_SCENE_CASES = [c for c in INVALID if c[0].startswith("scene")]
_LIGHT_CASES = [c for c in INVALID if c[0] == "lighting"]


@settings(FUZZ, max_examples=25)
@given(case=st.sampled_from(_SCENE_CASES))
def test_scene_export_of_a_bad_scene_file_is_one_error_line_and_no_output(folder, case):
    base, parts, label = case
    path = write_json_file(folder, "cli_scene.json", _mutated(BASES[base][2], parts, MUTATIONS[label]))
    out = folder / "cli_export"
    _assert_one_error_line(*_run(["scene", str(path), "--export", str(out)]))
    assert not out.exists()


@settings(FUZZ, max_examples=25)
@given(case=st.sampled_from(_LIGHT_CASES))
def test_render_with_a_bad_lighting_file_is_one_error_line_and_no_output(folder, case):
    _, parts, label = case
    path = write_json_file(folder, "cli_light.json", _mutated(LIGHT, parts, MUTATIONS[label]))
    out = folder / "cli_render.exr"
    _assert_one_error_line(
        *_run(
            [
                "render",
                "teacup",
                "--lighting",
                str(path),
                "--out",
                str(out),
                "--quiet",
                "--no-cache",
                "--size",
                "8",
                "8",
                "--quality",
                "draft",
            ]
        )
    )
    assert not out.exists()


@pytest.mark.parametrize(
    "argv",
    [
        ["render", "teacup", "--lighting", "LIGHT", "--out", "OUT.exr", "--size", "0", "10"],
        ["render", "teacup", "--lighting", "LIGHT", "--out", "OUT.exr", "--size", "16", "8193"],
        ["synth", "teacup", "--envmap", "interior", "--out", "OUT.exr", "--spp", "3"],
        ["synth", "teacup", "--envmap", "interior", "--out", "OUT.exr", "--directions", "0"],
        ["envmap", "LIGHT", "--out", "OUT.exr", "--width", "3"],
    ],
)
def test_options_out_of_range_are_one_error_line_and_no_output(folder, argv):
    light, out = write_json_file(folder, "opt_light.json", LIGHT), folder / "opt_out.exr"
    argv = [str(light) if a == "LIGHT" else str(out) if a == "OUT.exr" else a for a in argv]
    _assert_one_error_line(*_run([*argv, "--quiet", "--no-cache"]))
    assert not out.exists()


def test_a_bad_scene_file_in_a_real_process(folder):
    path = write_json_file(
        folder, "proc.json", {"camera": {**LOOK, "fov_y": "wide"}, "objects": [{"builtin": ["ground"]}]}
    )
    out = folder / "proc_export"
    env = {**os.environ, "PYTHONPATH": str(Path(sparselight.__file__).parents[1])}
    proc = subprocess.run(
        [sys.executable, "-m", "sparselight.cli", "scene", str(path), "--export", str(out)],
        check=False,
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
    )
    _assert_one_error_line(proc.returncode, proc.stderr)
    assert "camera.fov_y: expected a number" in proc.stderr and not out.exists() and proc.stdout == ""
