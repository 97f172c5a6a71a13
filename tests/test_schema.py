"""The declared schema of every input file: messages, limits, published JSON Schemas, unchanged loading."""

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import write_json_file
import trimesh

from sparselight import schema
from sparselight.camera import Camera
from sparselight.cli import main
from sparselight.errors import InputError
from sparselight.lighting import Lighting
from sparselight.registration import load_points
from sparselight.scene import Scene, SceneObject, builtin_scene, builtin_scene_names, load_objects, load_scene
from sparselight.scenes import BUILTIN_OBJECTS, BUILTIN_SCENES, primitives

DOCS = Path(__file__).resolve().parents[1] / "docs" / "schemas"
LOOK = {"eye": [6, -6, 5], "target": [0, 0, 0.5], "up": [0, 0, 1], "fov_y": 40, "width": 32, "height": 24}
LIGHT = {
    "format": "sparselight.lighting/1",
    "method": "sparse",
    "channels": 1,
    "sh": {"order": 1, "coefficients": [[0.5, 0.1, 0.2, -0.1]]},
    "sources": [{"direction": [0.6, 0.0, 0.8], "irradiance": [2.0]}],
    "params": {"lam": 0.1},
    "timings": {"solve_s": 0.2},
}


@pytest.mark.parametrize("kind", sorted(schema.MODELS))
def test_published_schemas_are_up_to_date(kind):
    published = DOCS / f"{kind}.json"
    assert published.is_file(), f"{published} missing: run python -m sparselight.schema docs/schemas"
    assert json.loads(published.read_text()) == schema.json_schema(kind), (
        f"{published} is stale: run python -m sparselight.schema docs/schemas"
    )


@pytest.mark.parametrize("kind", sorted(schema.MODELS))
def test_schema_command_prints_the_schema(kind):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["schema", kind]) == 0
    printed = json.loads(out.getvalue())
    assert printed == schema.json_schema(kind)
    assert printed["$schema"].startswith("https://json-schema.org/draft/2020-12")


def test_published_schemas_agree_with_the_loader_on_examples():
    jsonschema = pytest.importorskip("jsonschema")  # the 'test' extra installs it
    good = {
        "camera": LOOK,
        "objects": [{"mesh": "bench.obj", "albedo": [0.2, 0.4, 0.6]}, {"builtin": "ground", "size": 5}],
    }
    bad = [
        {**good, "camera": {**LOOK, "fov_y": True}},
        {**good, "objects": [{"builtin": ["ground"]}]},
        {**good, "objects": [{"mesh": "bench.obj", "albdo": 0.5}]},
        {**good, "camera": {**LOOK, "width": 0}},
    ]
    validator = jsonschema.Draft202012Validator(json.loads((DOCS / "scene.json").read_text()))
    jsonschema.Draft202012Validator.check_schema(validator.schema)
    assert not list(validator.iter_errors(good))
    for doc in bad:
        assert list(validator.iter_errors(doc)), doc
        with pytest.raises(InputError):
            schema.validate("scene", doc, "scene.json")
    light = jsonschema.Draft202012Validator(json.loads((DOCS / "lighting.json").read_text()))
    assert not list(light.iter_errors(LIGHT))
    assert list(light.iter_errors({**LIGHT, "channels": 2}))


def _cam(**changes):
    """A scene file whose look-at camera has ``changes``."""
    return {"camera": {**LOOK, **changes}, "objects": [{"builtin": "ground"}]}


def _obj(**entry):
    """A scene file with one object entry (a builtin ground unless ``entry`` says otherwise)."""
    return {"camera": LOOK, "objects": [{"builtin": "ground", **entry}]}


def _mat(**changes):
    """A camera file in K/R/t form with ``changes``."""
    return {
        "K": [[50, 0, 16], [0, 50, 12], [0, 0, 1]],
        "R": np.eye(3).tolist(),
        "t": [0, 0, 5],
        "width": 32,
        "height": 24,
        **changes,
    }


def _src(direction, irradiance):
    return {**LIGHT, "sources": [{"direction": direction, "irradiance": irradiance}]}


@pytest.mark.parametrize(
    "kind, doc, expected",
    [
        # the cases of issue 17 that ended in a traceback or were accepted
        ("scene", _cam(fov_y="40"), 'camera.fov_y: expected a number; got "40"'),
        ("scene", _cam(width=None), "camera.width: expected an integer; got null"),
        ("scene", _cam(height=[24]), "camera.height: expected an integer; got [24]"),
        (
            "scene",
            {"camera": LOOK, "objects": [{"builtin": "ground"}, {"builtin": ["teacup"]}]},
            "objects[1].builtin: expected a string",
        ),
        ("scene", _obj(builtin={"a": 1}), "objects[0].builtin: expected a string"),
        ("scene", _cam(fov_y=True), "camera.fov_y: expected a number; got true"),
        ("scene", _obj(albedo=True), "objects[0].albedo: expected a number or 3 numbers in [0, 1]; got true"),
        ("scene", _obj(size=1e308), "objects[0].size: expected a value <= 1e+06; got 1e+308"),
        # unknown keys, with the nearest valid name
        ("scene", _cam(fovy=40), "camera: unknown key 'fovy'; did you mean 'fov_y'?"),
        ("scene", _obj(albdo=0.5), "objects[0]: unknown key 'albdo'; did you mean 'albedo'?"),
        ("scene", _obj(builtin="grund"), "objects[0].builtin: unknown builtin 'grund'; did you mean 'ground'?"),
        (
            "lighting",
            {**LIGHT, "sources": [{"direction": [0, 0, 1], "irradiant": [1.0]}]},
            "sources[0]: unknown key 'irradiant'; did you mean 'irradiance'?",
        ),
        ("points", {"pair": []}, "unknown key 'pair'; did you mean 'pairs'?"),
        # ranges, shapes and relations
        ("scene", _cam(fov_y=180), "camera.fov_y: expected a value < 180; got 180"),
        ("scene", _cam(width=8193), "camera.width: expected a value <= 8192; got 8193"),
        ("scene", _cam(width=32.0), "camera.width: expected an integer; got 32.0"),
        ("scene", _cam(up=[-12, 12, -9]), "camera.up: up is parallel"),
        ("scene", _cam(target=[6, -6, 5]), "camera.target: eye and target coincide"),
        ("scene", _obj(albedo=[0.5, 1.5, 0.5]), "objects[0].albedo[1]: expected a value <= 1; got 1.5"),
        ("scene", _obj(scale=[1, 0, 1]), "objects[0].scale[1]: expected a value >= 1e-06; got 0"),
        ("scene", _obj(builtin="sphere", size=2), "objects[0].size: 'size' applies to ground only"),
        ("scene", _obj(mesh="bench.obj"), "objects[0]: give exactly one of 'mesh' or 'builtin'"),
        ("scene", {"camera": LOOK, "objects": [{"mesh": ""}]}, "objects[0].mesh: expected a non-empty string"),
        ("scene", _obj(translate=[0, 0, float("nan")]), "objects[0].translate[2]: expected a finite number; got NaN"),
        ("scene", _obj(rotate_deg=[0, 0, 720]), "objects[0].rotate_deg[2]: expected a value <= 360"),
        ("scene", {"camera": LOOK}, "missing key 'objects'"),
        ("scene", [LOOK], "expected an object; got"),
        (
            "camera",
            _mat(K=[[50, 0, 16], [0, -50, 12], [0, 0, 1]]),
            "K: expected positive focal lengths; got fx=50, fy=-50",
        ),
        ("camera", _mat(K=[[50, 1, 16], [0, 50, 12], [0, 0, 1]]), "K: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]"),
        (
            "camera",
            _mat(R=[[1, 0, 0], [0, 1, 0], [0, 0, 1.001]]),
            "R: expected a rotation matrix (orthonormal within 1e-06, det +1)",
        ),
        ("camera", _mat(R=[[1, 0, 0], [0, 1, 0], [0, 0, -1]]), "R: expected a rotation matrix"),
        ("camera", {k: v for k, v in _mat().items() if k != "height"}, "missing key 'height'"),
        ("camera", 5, "expected an object: {eye, target, up, fov_y, width, height} or {K, R, t, width, height}; got 5"),
        ("lighting", {**LIGHT, "format": "sparselight.lighting/2"}, "format: expected 'sparselight.lighting/1'"),
        ("lighting", {**LIGHT, "channels": 2}, "channels: expected 1 or 3; got 2"),
        ("lighting", {**LIGHT, "channels": True}, "channels: expected an integer; got true"),
        (
            "lighting",
            {**LIGHT, "sh": {"order": 2, "coefficients": [[0.5, 0.1, 0.2, -0.1]]}},
            "sh.coefficients[0]: expected (L+1)² = 9 coefficients for sh.order 2; got 4",
        ),
        ("lighting", {**LIGHT, "channels": 3}, "sh.coefficients: expected 3 lists (one per channel); got 1"),
        ("lighting", _src([0, 0, 0.9], [1.0]), "sources[0].direction: expected a unit vector"),
        ("lighting", _src([0, 0, 1], [-1.0]), "sources[0].irradiance[0]: expected a value >= 0; got -1.0"),
        ("lighting", _src([0, 0, 1], [1.0, 1.0, 1.0]), "sources[0].irradiance: expected 1 values (channels); got 3"),
        ("lighting", {**LIGHT, "timings": {"solve_s": -1}}, "timings.solve_s: expected a value >= 0"),
        (
            "points",
            {"pairs": [[[0, 0, 0], [1, 2]], [[0, 0, 0], [1, True]]]},
            "pairs[1][1][1]: expected a number; got true",
        ),
        ("points", {"pairs": [[[0, 0, 0], [1, 2], [3, 4]]]}, "pairs[0]: expected at most 2 items; got 3"),
        ("objects", {"objects": []}, "objects: expected a non-empty list; got 0"),
    ],
)
def test_messages_name_the_file_the_key_path_and_the_expectation(kind, doc, expected):
    with pytest.raises(InputError) as info:
        schema.validate(kind, doc, "dir/file.json")
    message = str(info.value)
    assert message.startswith("dir/file.json: ") and "\n" not in message
    assert expected in message, message


def test_several_problems_are_counted_in_one_line():
    doc = {"camera": {**LOOK, "fov_y": "x", "width": "y"}, "objects": [{"builtin": "ground", "size": -1}]}
    with pytest.raises(InputError, match=r"camera\.fov_y: expected a number; got \"x\" \(and 2 more problems\)$"):
        schema.validate("scene", doc, "s.json")


def test_limits_apply_to_files_and_to_cameras_built_in_code():
    side = schema.MAX_IMAGE_SIDE
    assert schema.validate("camera", {**LOOK, "width": side, "height": 1}, "c").width == side
    cam = Camera.look_at(LOOK["eye"], LOOK["target"], width=32, height=24)
    with pytest.raises(InputError, match=f"camera width must be an integer in \\[1, {side}\\]"):
        cam.resized(side + 1, 24)
    with pytest.raises(InputError, match="camera K: expected positive focal lengths"):
        Camera(K=np.diag([-50.0, 50.0, 1.0]), R=cam.R, t=cam.t, width=32, height=24)
    with pytest.raises(InputError, match="camera R: expected a rotation matrix"):
        Camera(K=cam.K, R=cam.R * 1.01, t=cam.t, width=32, height=24)
    with pytest.raises(InputError, match="camera: eye and target coincide"):
        Camera.look_at([1, 2, 3], [1, 2, 3])


def test_image_size_override_is_checked_not_dropped():
    assert load_scene("teacup", 64, None).camera.width == 64
    assert load_scene("teacup", None, 40).camera.height == 40
    for size in [(0, 10), (10, -1), (schema.MAX_IMAGE_SIDE + 1, 10)]:
        with pytest.raises(InputError, match=r"image size .*: width and height must be integers in \[1, 8192\]"):
            load_scene("teacup", *size)


def test_loaders_name_their_file(folder):
    cases = [
        (
            load_scene,
            "scene.json",
            {"camera": LOOK, "objects": [{"mesh": "bench.obj", "scale": "x"}]},
            "objects[0].scale",
        ),
        (load_objects, "objects.json", {"objects": [{"mesh": "bench.obj"}], "camera": LOOK}, "unknown key 'camera'"),
        (Lighting.load, "light.json", {**LIGHT, "sh": None}, "sh: expected an object; got null"),
        (Camera.load, "camera.json", {**LOOK, "eye": [1, 2]}, "eye: expected at least 3 items; got 2"),
        (
            load_points,
            "points.json",
            {"pairs": [[[0, 0, 0], [1, 2]], [[0, 0, 0], [1]]]},
            "pairs[1][1]: expected at least 2",
        ),
    ]
    for loader, name, doc, expected in cases:
        path = write_json_file(folder, name, doc)
        with pytest.raises(InputError) as info:
            loader(path)
        assert str(info.value).startswith(f"{path}: ") and expected in str(info.value), str(info.value)
    with pytest.raises(InputError, match=r"objects\[0\]\.mesh: mesh file .*missing\.obj not found"):
        load_scene(write_json_file(folder, "scene.json", {"camera": LOOK, "objects": [{"mesh": "missing.obj"}]}))


@pytest.mark.parametrize("name", builtin_scene_names())
def test_builtin_scenes_load_identically_through_a_scene_file(name, tmp_path):
    scene = builtin_scene(name)
    if name not in BUILTIN_OBJECTS:  # "couch" in a scene file is the builtin object (it comes first)
        doc = {"name": name, "camera": BUILTIN_SCENES[name].camera, "objects": [{"builtin": name}]}
        assert load_scene(write_json_file(tmp_path, "s.json", doc)).content_hash == scene.content_hash
    exported = load_scene(scene.export(tmp_path / "export"))
    assert exported.content_hash == scene.content_hash and exported.name == name


def test_a_scene_file_loads_as_the_scene_built_in_code(folder):
    """Every key of a scene file against the same scene assembled from trimesh and Camera calls."""
    doc = {
        "name": "mixed",
        "camera": {**LOOK, "fov_y": 35},
        "objects": [
            {
                "mesh": "bench.obj",
                "albedo": [0.2, 0.5, 0.9],
                "translate": [1, 2, 0.25],
                "rotate_deg": [10, 20, 30],
                "scale": [1, 2, 0.5],
                "name": "b",
            },
            {"builtin": "ground", "size": 7.5, "albedo": 0.3},
            {"builtin": "teacup", "scale": 3},
        ],
    }
    loaded = load_scene(write_json_file(folder, "mixed.json", doc))

    def placed(mesh, scale, angles=(0, 0, 0), shift=(0, 0, 0)):
        m = mesh.copy()
        m.apply_scale(scale)
        for axis, angle in zip(np.eye(3), np.radians(angles)):
            m.apply_transform(trimesh.transformations.rotation_matrix(angle, axis))
        m.apply_translation(shift)
        return m

    bench = trimesh.load(folder / "bench.obj", force="mesh", process=True)
    objects = [
        SceneObject("b", placed(bench, [1, 2, 0.5], [10, 20, 30], [1, 2, 0.25]), [0.2, 0.5, 0.9]),
        SceneObject("ground", primitives.ground(7.5), 0.3),
    ]
    objects += [SceneObject(n, placed(m, 3), a) for n, m, a in BUILTIN_SCENES["teacup"].objects()]
    camera = Camera.look_at(LOOK["eye"], LOOK["target"], LOOK["up"], 35, 32, 24)
    assert [o.name for o in loaded.objects] == [o.name for o in objects]
    for got, want in zip(loaded.objects, Scene(objects, camera).objects):
        np.testing.assert_allclose(got.mesh.triangles, want.mesh.triangles, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(got.albedo, want.albedo)
    np.testing.assert_array_equal(loaded.camera.K, camera.K)
    np.testing.assert_array_equal(loaded.camera.R, camera.R)
    assert loaded.content_hash == Scene(objects, camera, "mixed").content_hash


def test_camera_and_lighting_files_round_trip(folder):
    cam = Camera.look_at([3, -4, 2], [0, 0, 0.5], fov_y=50, width=40, height=30)
    back = Camera.load(write_json_file(folder, "cam.json", {**cam.to_dict(), "reprojection_rms_px": 0.4}))
    for a in ("K", "R", "t"):
        np.testing.assert_array_equal(getattr(back, a), getattr(cam, a))
    light = Lighting.from_dict(LIGHT, "light.json")
    path = folder / "light.json"
    light.save(path)
    again = Lighting.load(path)
    assert again.to_dict() == light.to_dict() and again.params == {"lam": 0.1} and again.sh_order == 1
    empty = Lighting(np.zeros((3, 0)), np.zeros((0, 3)), np.zeros((0, 3)))
    assert Lighting.from_dict(json.loads(json.dumps(empty.to_dict()))).sh.shape == (3, 0)
