"""Geometry from a depth map (`sparselight.depth`, scene-file objects ``{"depth": ...}``).

A depth map rendered from a known mesh (`render_depth`, Embree) must give back that geometry in the
stated world frame, a transport close to the mesh's own, no triangles across depth discontinuities,
and bad files must be refused in one line naming the file and the key. Tolerances are measured.
"""

import contextlib
import io
import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from sparselight import schema
from sparselight.camera import Camera
from sparselight.cli import main
from sparselight.depth import DEFAULT_MAX_DEPTH_JUMP, depth_frame, depth_mesh, render_depth
from sparselight.envmap import bundled_probe, envmap_to_weights
from sparselight.errors import InputError
from sparselight.io import read_depth, write_exr
from sparselight.scene import Scene, SceneObject, builtin_scene, load_objects, load_scene
from sparselight.scenes.primitives import ground, sphere
from sparselight.transport import build_transport, object_coverage

K = [[60.0, 0.0, 31.0], [0.0, 58.0, 25.0], [0.0, 0.0, 1.0]]  # fx ≠ fy, off-centre, as calibrated cameras are


def _camera_up(camera):
    """The world's +z in the camera's coordinates: what ``up`` is for a depth map of this camera."""
    return camera.R @ np.array([0.0, 0.0, 1.0])


# -- the mesh and its frame -----------------------------------------------------------------------------


def test_frame_is_z_up_with_the_camera_looking_along_y():
    R = depth_frame()
    np.testing.assert_allclose(R, [[1, 0, 0], [0, 0, -1], [0, 1, 0]], atol=1e-15)  # columns e_x, e_y, e_z
    tilted = depth_frame([0.0, -2.0, -1.0])  # camera pitched down by atan(1/2): up leans toward the viewer
    np.testing.assert_allclose(tilted.T @ tilted, np.eye(3), atol=1e-15)
    assert np.linalg.det(tilted) == pytest.approx(1.0)
    np.testing.assert_allclose(tilted[:, 2], np.array([0, -2, -1]) / np.sqrt(5))
    assert tilted[:, 0] @ [1, 0, 0] == pytest.approx(1.0)  # the camera's right stays the world's +x
    for bad in ([0, 0, 1], [0, 0, 0], [1e-12, 0, -3]):
        with pytest.raises(InputError, match="optical axis"):
            depth_frame(bad)


@pytest.mark.parametrize("pitch_deg", [60.0, 30.0])
def test_a_plane_gives_a_flat_mesh_with_the_camera_at_its_height(pitch_deg):
    """A floor 1.5 m below a pitched camera: back-projected exactly onto z = 0, facing the camera; cut
    only where its depth changes by more than the jump from row to row: within 1/jump rows of the horizon."""
    pitch = np.radians(pitch_deg)
    cam = Camera.look_at([0, 0, 1.5], [0, 1.5 / np.tan(pitch), 0], fov_y=40, width=40, height=30)
    floor = Scene([SceneObject("floor", ground(400.0), 0.5)], cam, "floor")
    z = render_depth(floor)
    assert np.all(np.isfinite(z))
    mesh, camera = depth_mesh(z, cam.K, up=_camera_up(cam))
    assert np.abs(mesh.vertices[:, 2]).max() < 1e-5  # measured 4e-7 (Embree's float32 distances)
    np.testing.assert_allclose(camera.center, [0, 0, 1.5], atol=1e-5)
    np.testing.assert_allclose(camera.R, cam.R, atol=1e-6)  # the look-at camera looks along +y too
    assert (camera.width, camera.height) == (40, 30)
    to_camera = camera.center - mesh.triangles_center
    assert np.all(np.sum(mesh.face_normals * to_camera, axis=1) > 0)
    uv, depth = camera.project(mesh.vertices)
    assert np.all(depth > 0)
    # the depth ratio of rows v and v + 1 is (v + 1 − v_h)/(v − v_h): above 1.05 within 20 rows of the horizon v_h
    horizon = cam.K[1, 2] - cam.K[1, 1] * np.tan(pitch)
    first_kept_row = int(np.ceil(horizon + 1 / DEFAULT_MAX_DEPTH_JUMP - 0.5))
    assert (first_kept_row <= 0) == (pitch_deg == 60.0)
    kept_rows = max(first_kept_row, 0)
    assert len(mesh.faces) == 2 * 39 * (29 - kept_rows)
    # inner vertices sit on the pixel centres, the outermost on the image's edges
    assert set(np.round(uv[:, 0], 6)) == {0.0, 40.0} | {c + 0.5 for c in range(1, 39)}
    top = 0.0 if kept_rows == 0 else kept_rows + 0.5
    assert set(np.round(uv[:, 1], 6)) == {top, 30.0} | {r + 0.5 for r in range(max(kept_rows, 1), 29)}


def test_a_builtin_scene_comes_back_in_its_own_frame():
    """Teacup: each vertex of the depth mesh, taken back to the scene's world, lies on its pixel's ray."""
    teacup = builtin_scene("teacup", width=48, height=36)
    cam = teacup.camera
    z = render_depth(teacup)
    mesh, camera = depth_mesh(z, cam.K, up=_camera_up(cam))
    np.testing.assert_array_equal(camera.K, cam.K)
    assert camera.center[2] == pytest.approx(cam.center[2], rel=1e-5)  # the ground z = 0 is the lowest point
    back = (mesh.vertices @ camera.R.T + camera.t - cam.t) @ cam.R  # world → camera → the scene's world
    uv, depth = cam.project(back)
    inner = np.all((uv > 0.75) & (uv < [47.25, 35.25]), axis=1)
    cols, rows = np.floor(uv[inner]).astype(int).T
    np.testing.assert_allclose(uv[inner] % 1, 0.5, atol=1e-9)
    np.testing.assert_allclose(depth[inner], z[rows, cols], rtol=1e-12)


def _floating_ball():
    """A ball 1 m above a floor, seen from above at an angle: its silhouette is a depth discontinuity all round."""
    cam = Camera.look_at([0, -3.5, 2.5], [0, 0, 0.8], fov_y=40, width=48, height=40)
    objects = [
        SceneObject("ball", sphere([0, 0, 1.0], 0.5, subdivisions=4), 0.8),
        SceneObject("floor", ground(30.0), 0.5),
    ]
    return Scene(objects, cam, "ball")


@pytest.mark.parametrize("jump, bridges", [(DEFAULT_MAX_DEPTH_JUMP, False), (1e6, True)])
def test_triangles_across_depth_discontinuities_are_dropped(jump, bridges):
    scene = _floating_ball()
    mesh, camera = depth_mesh(render_depth(scene), scene.camera.K, up=_camera_up(scene.camera), max_depth_jump=jump)
    back = (mesh.vertices @ camera.R.T + camera.t - scene.camera.t) @ scene.camera.R
    on_ball = np.abs(np.linalg.norm(back - [0, 0, 1.0], axis=1) - 0.5) < 0.01
    on_floor = np.abs(back[:, 2]) < 1e-4
    assert on_ball.sum() > 100 and on_floor.sum() > 500 and np.all(on_ball | on_floor)
    mixed = on_ball[mesh.faces].any(axis=1) & on_floor[mesh.faces].any(axis=1)
    # the ball is 3.3–3.7 m away, the floor behind it farther: bridging triangles spread by 29 % or more (measured)
    assert mixed.any() == bridges, int(mixed.sum())


def _shared_full(a, b, spp):
    """Flat indices of the pixels that geometry covers whole in both scenes."""
    full = (object_coverage(a, spp).sum(axis=2) == 1) & (object_coverage(b, spp).sum(axis=2) == 1)
    return np.flatnonzero(full.ravel())


def _rotation_z(degrees):
    a = np.radians(degrees)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@pytest.mark.parametrize("name, probe_bound, transport_bound", [("couch", 0.16, 0.14), ("teacup", 0.35, 0.22)])
def test_transport_from_a_depth_map_matches_the_mesh(name, probe_bound, transport_bound):
    """A builtin scene and the scene of its depth map, 64 × 48, under the same lights (rotated into the
    depth map's frame): relative RMS over the pixels both cover whole.

    Measured: couch 0.119 under pedestrian_overpass and 0.107 over all 300 directional images,
    teacup 0.273 and 0.169. What differs is what a depth map cannot hold: the hidden side of each
    object (the back of the cup casts the sun's shadow on the saucer), steps in depth (the fronts of
    the cushions), the silhouettes' mixed pixels. The lights rotated by a further 20° about z give
    0.23 (couch) and 0.26 (teacup) over the directional images.
    """
    scene = builtin_scene(name, width=64, height=48)
    mesh, camera = depth_mesh(render_depth(scene), scene.camera.K, up=_camera_up(scene.camera))
    from_depth = Scene([SceneObject("depth", mesh, 0.8)], camera, f"{name}-depth")
    truth = build_transport(scene, 300, 4, cache=False)
    to_depth_frame = camera.R.T @ scene.camera.R  # scene world → camera → depth world: a turn about z
    pixels = _shared_full(scene, from_depth, 4)
    assert len(pixels) > 0.8 * truth.n_pixels
    rows = np.searchsorted(truth.pixel_index, pixels)
    shading = truth.T[rows] / truth.albedo.mean(axis=1)[rows, None] * 0.8  # the depth scene has albedo 0.8
    weights = envmap_to_weights(bundled_probe("pedestrian_overpass").mean(axis=2), truth.omega)

    def errors(turn):
        ours = build_transport(from_depth, omega=truth.omega @ (turn @ to_depth_frame).T, spp=4, cache=False)
        T = ours.T[np.searchsorted(ours.pixel_index, pixels)]
        probe = np.linalg.norm(T @ weights - shading @ weights) / np.linalg.norm(shading @ weights)
        return probe, np.linalg.norm(T - shading) / np.linalg.norm(shading)

    probe, transport = errors(np.eye(3))
    assert probe < probe_bound and transport < transport_bound, (probe, transport)
    assert errors(_rotation_z(20.0))[1] > transport + 0.05  # the comparison sees a wrong frame


# -- files ----------------------------------------------------------------------------------------------


def _depth_values(shape=(36, 48)):
    """A slanted floor with a box on it, metres: depth from 2 to 3.4 m, a step at the box."""
    rows, cols = np.mgrid[: shape[0], : shape[1]]
    z = 2.0 + 1.4 * (shape[0] - 1 - rows) / (shape[0] - 1)
    z[10:20, 15:30] -= 0.5
    return z


def _scene_file(folder, entry, **top):
    path = folder / "scene.json"
    path.write_text(json.dumps({"objects": [{"K": K, "scale": 1.0, **entry}], **top}))
    return path


def test_depth_files_are_read_exactly(tmp_path):
    z = _depth_values()
    mm = np.round(z * 1000).astype(np.uint16)
    Image.fromarray(mm).save(tmp_path / "d16.png")  # a 16-bit gray PNG written by Pillow
    np.save(tmp_path / "d.npy", z)
    with_missing = z.astype(np.float32)
    with_missing[0, :5] = np.inf
    with_missing[1, :5] = np.nan
    with_missing[2, :5] = 0
    write_exr(tmp_path / "d.exr", with_missing)
    np.testing.assert_array_equal(read_depth(tmp_path / "d16.png"), mm)
    np.testing.assert_array_equal(read_depth(tmp_path / "d.npy"), z)
    np.testing.assert_array_equal(read_depth(tmp_path / "d.exr"), with_missing.astype(np.float64))

    scenes = {
        name: load_scene(_scene_file(tmp_path, {"depth": name, "scale": scale, "albedo": 0.6}))
        for name, scale in (("d16.png", 0.001), ("d.npy", 1.0), ("d.exr", 1.0))
    }
    for scene in scenes.values():  # the camera from K and the depth map's size
        assert (scene.camera.width, scene.camera.height) == (48, 36)
        np.testing.assert_array_equal(scene.camera.K, K)
        assert scene.objects[0].albedo.tolist() == [0.6] * 3
    np.testing.assert_allclose(
        scenes["d16.png"].objects[0].mesh.vertices, scenes["d.npy"].objects[0].mesh.vertices, atol=1e-3
    )  # millimetre codes
    # missing pixels have no vertex: 15 of them, and the triangles they would have made
    assert len(scenes["d.exr"].objects[0].mesh.vertices) == len(scenes["d.npy"].objects[0].mesh.vertices) - 15


def test_scene_file_keys(tmp_path):
    np.save(tmp_path / "d.npy", _depth_values())
    default = load_scene(_scene_file(tmp_path, {"depth": "d.npy"}))
    assert default.objects[0].name == "d" and default.objects[0].albedo.tolist() == [0.8] * 3
    assert abs(default.objects[0].mesh.vertices[:, 2].min()) < 1e-12 and default.camera.center[2] > 0  # lowest on z = 0
    up = [0.0, -1.0, -0.3]
    tilted = load_scene(_scene_file(tmp_path, {"depth": "d.npy", "up": up, "camera_height": 1.6, "name": "room"}))
    np.testing.assert_allclose(tilted.camera.center, [0, 0, 1.6], atol=1e-15)
    np.testing.assert_allclose(tilted.camera.R @ [0, 0, 1], np.array(up) / np.linalg.norm(up))
    loose = load_scene(_scene_file(tmp_path, {"depth": "d.npy", "max_depth_jump": 1.0}))
    assert loose.n_triangles == 2 * 35 * 47 > default.n_triangles  # the box's step is kept when allowed
    # a camera in the file is used as given; mesh objects go along in the same world frame
    cam = Camera.look_at([0, -1, 2], [0, 3, 0], width=20, height=16)
    mixed = _scene_file(tmp_path, {"depth": "d.npy"}, camera=cam.to_dict())
    doc = json.loads(mixed.read_text())
    doc["objects"].append({"builtin": "ground"})
    mixed.write_text(json.dumps(doc))
    scene = load_scene(mixed)
    assert (scene.camera.width, len(scene.objects)) == (20, 2)
    np.testing.assert_allclose(scene.camera.R, cam.R)
    objects = tmp_path / "objects.json"
    objects.write_text(json.dumps({"objects": [{"depth": "d.npy", "K": K, "scale": 1.0}]}))
    assert len(load_objects(objects)) == 1


def test_published_scene_schema_accepts_depth_objects(tmp_path):
    jsonschema = pytest.importorskip("jsonschema")
    validator = jsonschema.Draft202012Validator(schema.json_schema("scene"))
    good = {"objects": [{"depth": "d.png", "K": K, "scale": 0.001, "albedo": 0.5, "up": [0, -1, -0.2]}]}
    assert not list(validator.iter_errors(good))
    for bad in (
        {"objects": [{"builtin": "ground"}]},
        {"objects": [{"depth": "d.png", "K": K}]},
        {"objects": [{"depth": "d.png", "K": K, "scale": 0.001, "size": 2}]},
    ):
        assert list(validator.iter_errors(bad)), bad
        with pytest.raises(InputError):
            schema.validate("scene", bad, "scene.json")


def _bad_files(folder):
    """(file name, writer) of depth maps that must be refused."""

    def raw(data):
        return lambda path: path.write_bytes(data)

    return {
        "missing.png": None,
        "garbage.png": raw(b"\x89PNG\r\n\x1a\nnot really"),
        "text.npy": raw(b"depth"),
        "rgb.png": lambda path: Image.fromarray(np.full((8, 8, 3), 9, np.uint8)).save(path),
        "cube.npy": lambda path: np.save(path, np.ones((4, 4, 2))),
        "strings.npy": lambda path: np.save(path, np.array([["a", "b"], ["c", "d"]])),
        "negative.npy": lambda path: np.save(path, -_depth_values()),
        "empty.npy": lambda path: np.save(path, np.zeros((36, 48))),
        "line.npy": lambda path: np.save(path, np.ones((1, 48))),
        "depth.jpg": lambda path: Image.fromarray(np.full((8, 8), 9, np.uint8)).save(path),
        "rgb.exr": lambda path: write_exr(path, np.ones((8, 8, 3))),
        "speckle.npy": lambda path: np.save(path, np.where(np.indices((36, 48)).sum(0) % 2, 2.0, 0.0)),
    }


@pytest.mark.parametrize("name", sorted(_bad_files(None)))
def test_bad_depth_files_are_one_line_naming_the_file_and_the_key(tmp_path, name):
    writer = _bad_files(tmp_path)[name]
    if writer is not None:
        writer(tmp_path / name)
    path = _scene_file(tmp_path, {"depth": name})
    with pytest.raises(InputError) as info:
        load_scene(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: objects[0].depth: {tmp_path / name}"), message


@pytest.mark.parametrize(
    "entry, expected",
    [
        ({"depth": "d.npy", "K": K}, "objects[0]: missing key 'scale'"),
        ({"depth": "d.npy", "K": K, "scale": 0}, "objects[0].scale: expected a value >= 1e-06; got 0"),
        (
            {"depth": "d.npy", "K": [[60, 0, 31], [0, -58, 25], [0, 0, 1]], "scale": 1},
            "objects[0].K: expected positive",
        ),
        ({"depth": "d.npy", "K": K[:2], "scale": 1}, "objects[0].K: expected at least 3 items; got 2"),
        (
            {"depth": "d.npy", "K": K, "scale": 1, "up": [0, 0, -1]},
            "objects[0].up: expected a non-zero vector not along",
        ),
        (
            {"depth": "d.npy", "K": K, "scale": 1, "max_depth_jump": 0},
            "objects[0].max_depth_jump: expected a value > 0",
        ),
        ({"depth": "d.npy", "K": K, "scale": 1, "scal": 1}, "objects[0]: unknown key 'scal'; did you mean 'scale'?"),
        ({"depth": "", "K": K, "scale": 1}, "objects[0].depth: expected a non-empty string"),
        ({"depth": ["d.npy"], "K": K, "scale": 1}, "objects[0].depth: expected a string"),
        ({"depth": "d.npy", "K": K, "scale": 1, "translate": [0, 0, 1]}, "objects[0]: unknown key 'translate'"),
    ],
)
def test_bad_depth_entries_are_one_line_naming_the_key(tmp_path, entry, expected):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({"objects": [entry]}))
    with pytest.raises(InputError) as info:
        load_scene(path)
    assert str(info.value).startswith(f"{path}: {expected}"), str(info.value)


def test_a_scene_without_camera_needs_a_depth_object(tmp_path):
    path = tmp_path / "scene.json"
    path.write_text(json.dumps({"objects": [{"builtin": "ground"}]}))
    with pytest.raises(InputError, match=r"scene.json: missing key 'camera' \(it may be left out only when"):
        load_scene(path)


def test_cli_refuses_a_bad_depth_file_in_one_line(tmp_path):
    np.save(tmp_path / "d.npy", -_depth_values())
    path = _scene_file(tmp_path, {"depth": "d.npy"})
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        assert main(["scene", str(path), "--export", str(tmp_path / "out")]) == 2
    lines = err.getvalue().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"sparselight: error: {path}: objects[0].depth: "), lines
    assert "depth must be >= 0" in lines[0] and not (tmp_path / "out").exists()


def test_a_depth_scene_exports_and_loads_back(tmp_path):
    z = render_depth(_floating_ball())
    np.save(tmp_path / "ball.npy", z)
    scene = load_scene(_scene_file(tmp_path, {"depth": "ball.npy"}))
    again = load_scene(scene.export(tmp_path / "export"))
    assert again.content_hash == scene.content_hash
    assert isinstance(again.objects[0].mesh, trimesh.Trimesh)


@pytest.mark.mitsuba
def test_mitsuba_renders_a_depth_scene_through_its_calibrated_camera(tmp_path):
    """The depth map's camera has f_x ≠ f_y: Mitsuba (its K pinhole sensor) and the transport agree."""
    ref = pytest.importorskip("sparselight.reference")
    pytest.importorskip("mitsuba")
    np.save(tmp_path / "d.npy", _depth_values())
    scene = load_scene(_scene_file(tmp_path, {"depth": "d.npy"}))
    assert ref.mitsuba_sensor(scene.camera)[0] == ref.PINHOLE_SENSOR
    omega = np.array([0.3, -0.5, 0.81]) / np.linalg.norm([0.3, -0.5, 0.81])
    transport = build_transport(scene, omega=omega[None], spp=16, cache=False)
    image = ref.render_mitsuba(scene, sources=[(omega, 1.0)], spp=256).mean(axis=2).ravel()[transport.pixel_index]
    ours = transport.T[:, 0]
    # measured: RMS 2.89 on the 255 scale (2.90 at 1024 spp: the anti-aliasing floor of 4 × 4 strata
    # at the box's edges), means within 8e-4
    assert np.sqrt(np.mean((image - ours) ** 2)) * 255 / image.max() < 4.0
    assert image.mean() == pytest.approx(ours.mean(), rel=3e-3)
