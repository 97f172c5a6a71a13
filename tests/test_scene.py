"""Scene files: loading, transforms, validation with clear messages, export round trip, hashing."""

import json

import numpy as np
import pytest
import trimesh

from sparselight.camera import Camera
from sparselight.errors import InputError
from conftest import plane_mesh
from sparselight.scene import Scene, SceneObject, builtin_scene, load_scene

CAMERA = {"eye": [6, -6, 5], "target": [0, 0, 0.5], "up": [0, 0, 1], "fov_y": 40, "width": 32, "height": 24}


def _write(tmp_path, doc, name="scene.json"):
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


@pytest.fixture
def bench(tmp_path):
    box = trimesh.creation.box(extents=[2, 0.5, 0.5])
    box.export(tmp_path / "bench.obj")
    return tmp_path


@pytest.mark.parametrize("ext", ["obj", "ply", "stl", "glb"])
def test_loads_every_mesh_format_with_transforms(tmp_path, ext):
    box = trimesh.creation.box(extents=[1, 1, 1])
    box.export(tmp_path / f"m.{ext}")
    doc = {
        "camera": CAMERA,
        "objects": [
            {
                "mesh": f"m.{ext}",
                "albedo": [0.2, 0.4, 0.6],
                "translate": [1, 2, 0.5],
                "rotate_deg": [0, 0, 90],
                "scale": 2,
            },
            {"builtin": "ground", "size": 20.0},
        ],
    }
    scene = load_scene(_write(tmp_path, doc))
    obj = scene.objects[0]
    assert np.allclose(obj.mesh.bounds, [[0, 1, -0.5], [2, 3, 1.5]])
    assert np.allclose(obj.albedo, [0.2, 0.4, 0.6])
    assert np.allclose(scene.objects[1].albedo, 0.8)
    assert (scene.camera.width, scene.camera.height) == (32, 24)


def test_builtin_scene_inside_a_scene_file(tmp_path):
    scene = load_scene(_write(tmp_path, {"camera": CAMERA, "objects": [{"builtin": "chair1", "translate": [1, 0, 0]}]}))
    ref = builtin_scene("chair1")
    assert len(scene.objects) == len(ref.objects)
    assert np.allclose(scene.objects[0].mesh.vertices, ref.objects[0].mesh.vertices + [1, 0, 0])


def test_camera_in_K_R_t_form(tmp_path):
    cam = Camera.look_at(CAMERA["eye"], CAMERA["target"], fov_y=40, width=32, height=24)
    scene = load_scene(
        _write(tmp_path, {"camera": {**cam.to_dict(), "reprojection_rms_px": 0.3}, "objects": [{"builtin": "ground"}]})
    )
    assert np.allclose(scene.camera.R, cam.R) and np.allclose(scene.camera.K, cam.K)


def test_export_round_trip_keeps_the_content_hash(tmp_path):
    scene = builtin_scene("teacup", 32, 32)
    path = scene.export(tmp_path / "export")
    again = load_scene(path)
    assert again.content_hash == scene.content_hash


def test_content_hash_changes_with_geometry_albedo_and_camera(bench):
    base = {"camera": CAMERA, "objects": [{"mesh": "bench.obj"}, {"builtin": "ground"}]}
    h0 = load_scene(_write(bench, base)).content_hash
    assert load_scene(_write(bench, base)).content_hash == h0
    variants = [
        {**base, "objects": [{"mesh": "bench.obj", "translate": [0, 0, 0.01]}, {"builtin": "ground"}]},
        {**base, "objects": [{"mesh": "bench.obj", "albedo": 0.5}, {"builtin": "ground"}]},
        {**base, "camera": {**CAMERA, "fov_y": 41}},
    ]
    assert len({load_scene(_write(bench, v)).content_hash for v in variants} | {h0}) == 4


@pytest.mark.parametrize(
    "doc, match",
    [
        ({"camera": CAMERA, "objects": [{"mesh": "bench.obj"}], "lights": []}, "unknown key 'lights'"),
        ({"camera": CAMERA, "objects": [{"mesh": "bench.obj", "colour": 1}]}, r"objects\[0\]: unknown key 'colour'"),
        ({"camera": CAMERA, "objects": [{"mesh": "bench.obj", "albedo": 1.5}]}, "albedo"),
        ({"camera": CAMERA, "objects": [{"mesh": "bench.obj", "albedo": "white"}]}, "albedo"),
        ({"camera": CAMERA, "objects": [{"mesh": "missing.obj"}]}, "not found"),
        ({"camera": CAMERA, "objects": [{"mesh": "bench.obj", "scale": -1}]}, "scale"),
        ({"camera": CAMERA, "objects": [{"mesh": "bench.obj", "translate": [1, 2]}]}, "translate"),
        ({"camera": CAMERA, "objects": [{"mesh": "bench.obj", "rotate_deg": "x"}]}, "rotate_deg"),
        ({"camera": {**CAMERA, "eye": "here"}, "objects": [{"builtin": "ground"}]}, "eye"),
        ({"camera": CAMERA, "objects": [{"builtin": "sofa"}]}, "unknown builtin 'sofa'"),
        ({"camera": CAMERA, "objects": [{"builtin": "ground", "size": "big"}]}, "size"),
        ({"camera": CAMERA, "objects": []}, "non-empty"),
        ({"camera": {**CAMERA, "zoom": 2}, "objects": [{"builtin": "ground"}]}, "unknown key 'zoom'"),
        ({"camera": {**CAMERA, "width": 0}, "objects": [{"builtin": "ground"}]}, "width"),
        ({"camera": {**CAMERA, "fov_y": 200}, "objects": [{"builtin": "ground"}]}, "fov_y"),
        ({"objects": [{"builtin": "ground"}]}, "camera"),
    ],
)
def test_bad_scene_files_name_the_file_and_the_problem(bench, doc, match):
    path = _write(bench, doc)
    with pytest.raises(InputError, match=match) as info:
        load_scene(path)
    assert "scene.json" in str(info.value)
    assert "\n" not in str(info.value)


def test_broken_empty_and_non_triangle_meshes(tmp_path):
    (tmp_path / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n1 2\n")
    (tmp_path / "empty.obj").write_text("# nothing\n")
    (tmp_path / "points.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
        "0 0 0\n1 1 1\n"
    )
    for name in ("broken.ply", "empty.obj", "points.ply"):
        with pytest.raises(InputError, match=name.split(".")[0]):
            load_scene(_write(tmp_path, {"camera": CAMERA, "objects": [{"mesh": name}]}))


def test_unreadable_scene_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_scene(tmp_path / "nope.json")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(InputError, match="bad.json"):
        load_scene(tmp_path / "bad.json")
    with pytest.raises(InputError, match="neither a scene file nor a builtin"):
        load_scene("tea-cup")


def test_camera_projection_inverts_rays():
    cam = Camera.look_at([3, -4, 2], [0, 0, 0.5], fov_y=50, width=40, height=30)
    uv = np.array([[0.5, 0.5], [20.0, 15.0], [39.5, 29.5], [7.25, 22.75]])
    eye, d = cam.rays(uv)
    back, depth = cam.project(eye + 3.0 * d)
    assert np.allclose(back, uv) and np.all(depth > 0)
    # the centre pixel looks at the target; image y points down the world's up
    _, centre = cam.rays([[20.0, 15.0]])
    assert np.allclose(
        centre[0], (np.array([0, 0, 0.5]) - [3, -4, 2]) / np.linalg.norm(np.array([0, 0, 0.5]) - [3, -4, 2])
    )
    uv_top, _ = cam.project([[0, 0, 1.5]])
    assert uv_top[0, 1] < 15.0


def test_scene_objects_albedo_is_checked_and_normalised():
    cam = Camera.look_at([0, 0, 5], [0, 0, 0], up=[0, 1, 0], width=8, height=8)
    gray = Scene([SceneObject("ground", plane_mesh(), 0.5)], cam)
    assert gray.objects[0].albedo.tolist() == [0.5, 0.5, 0.5] and gray.face_albedo.shape == (2, 3)
    with pytest.raises(InputError, match="object 'ground': albedo must be"):
        Scene([SceneObject("ground", plane_mesh(), [0.5, 1.5, 0.5])], cam)
