"""Builtin procedural scenes: registry contract, mesh validity, camera coverage, markers."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
import trimesh

from sparselight.scenes import BUILTIN_OBJECTS, BUILTIN_SCENES, SceneSpec, chair, couch, flagpole, primitives

SCENE_NAMES = ["flagpole", "teacup", "table-chairs", "chair1", "chair2", "couch"]


# --- helpers -------------------------------------------------------------------------------------


def _camera_basis(cam):
    """(eye, forward, right, up) of a look-at camera, x right, y down, z forward (DESIGN §1)."""
    eye = np.asarray(cam["eye"], float)
    fwd = np.asarray(cam["target"], float) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, np.asarray(cam["up"], float))
    right /= np.linalg.norm(right)
    return eye, fwd, right, np.cross(right, fwd)


def camera_rays(cam):
    """Unit ray directions (H*W, 3) through pixel centres (+0.5), row 0 at the top."""
    eye, fwd, right, up = _camera_basis(cam)
    w, h = cam["width"], cam["height"]
    t = np.tan(np.radians(cam["fov_y"]) / 2)
    col, row = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x = (2 * col / w - 1) * t * w / h
    y = (1 - 2 * row / h) * t
    d = fwd + x[..., None] * right + y[..., None] * up
    return eye, (d / np.linalg.norm(d, axis=-1, keepdims=True)).reshape(-1, 3)


def project(cam, points):
    """Pixel coordinates (k, 2) = (col, row) of world points (k, 3); also their depth (k,)."""
    eye, fwd, right, up = _camera_basis(cam)
    q = np.asarray(points, float) - eye
    z = q @ fwd
    t = np.tan(np.radians(cam["fov_y"]) / 2)
    w, h = cam["width"], cam["height"]
    col = ((q @ right) / (z * t) * h / w + 1) * w / 2
    row = (1 - (q @ up) / (z * t)) * h / 2
    return np.stack([col, row], axis=1), z


@functools.cache
def built(name):
    """(spec, objects) of a scene, built once per test session."""
    spec = BUILTIN_SCENES[name]
    return spec, spec.objects()


@functools.cache
def first_hits(name):
    """Per camera pixel: index of the object hit first (-1: none), and hit distance."""
    spec, objs = built(name)
    eye, d = camera_rays(spec.camera)
    merged = primitives.merge([m for _, m, _ in objs])
    owner = np.concatenate([np.full(len(m.faces), i) for i, (_, m, _) in enumerate(objs)])
    tri, ray, loc = merged.ray.intersects_id(np.tile(eye, (len(d), 1)), d, multiple_hits=False, return_locations=True)
    obj = np.full(len(d), -1)
    dist = np.full(len(d), np.inf)
    obj[ray] = owner[tri]
    dist[ray] = np.linalg.norm(loc - eye, axis=1)
    return obj, dist


def surface_distance(mesh, points):
    """Distance (k,) from each point to the mesh surface (brute force over all triangles)."""
    tris = mesh.triangles
    out = []
    for p in np.asarray(points, float):
        c = trimesh.triangles.closest_point(tris, np.tile(p, (len(tris), 1)))
        out.append(np.min(np.linalg.norm(c - p, axis=1)))
    return np.array(out)


# --- registry ------------------------------------------------------------------------------------


def test_registry_names_and_types():
    assert sorted(BUILTIN_SCENES) == sorted(SCENE_NAMES)
    for name, spec in BUILTIN_SCENES.items():
        assert isinstance(spec, SceneSpec)
        assert spec.name == name
        assert isinstance(spec.description, str) and spec.description
        assert "\n" not in spec.description
        assert callable(spec.objects)
    assert BUILTIN_OBJECTS["ground"] is primitives.ground
    with pytest.raises(dataclasses.FrozenInstanceError):
        BUILTIN_SCENES["teacup"].name = "x"


@pytest.mark.parametrize("name", sorted(BUILTIN_OBJECTS))
def test_builtin_objects_build_with_defaults(name):
    mesh = BUILTIN_OBJECTS[name]()
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 0
    assert np.all(np.isfinite(mesh.vertices))
    if name != "ground":
        assert mesh.is_watertight and mesh.volume > 0


def test_builtin_ground_scene_file_call():
    # a scene file's {"builtin": "ground", "size": 20.0, "albedo": 0.8}
    g = BUILTIN_OBJECTS["ground"](size=20.0)
    assert np.allclose(g.bounds, [[-10, -10, 0], [10, 10, 0]])


# --- every scene ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_meshes_valid(name):
    spec, objs = built(name)
    names = [n for n, _, _ in objs]
    assert len(set(names)) == len(names)
    assert names.count("ground") == 1
    total = 0
    for obj_name, mesh, albedo in objs:
        assert isinstance(mesh, trimesh.Trimesh)
        assert albedo == 0.8
        assert len(mesh.faces) > 0
        assert np.all(np.isfinite(mesh.vertices))
        # positive area relative to the object's size: no degenerate triangles
        assert mesh.area_faces.min() > 1e-12 * mesh.scale**2, obj_name
        assert mesh.bounds[0, 2] >= -1e-6, obj_name
        if obj_name == "ground":
            assert np.allclose(mesh.vertices[:, 2], 0.0)
            assert np.allclose(mesh.face_normals, [0, 0, 1])
        else:
            # every part a closed, outward-oriented shell
            assert mesh.is_watertight and mesh.is_winding_consistent, obj_name
            assert mesh.volume > 0, obj_name
        total += len(mesh.faces)
    assert total <= 20_000


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_scene_deterministic(name):
    spec = BUILTIN_SCENES[name]
    a, b = spec.objects(), spec.objects()
    assert [n for n, _, _ in a] == [n for n, _, _ in b]
    for (_, ma, _), (_, mb, _) in zip(a, b):
        assert ma is not mb
        assert np.array_equal(ma.vertices, mb.vertices) and np.array_equal(ma.faces, mb.faces)


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_camera_contract(name):
    cam = BUILTIN_SCENES[name].camera
    assert set(cam) == {"eye", "target", "up", "fov_y", "width", "height"}
    assert list(cam["up"]) == [0.0, 0.0, 1.0]
    assert (cam["width"], cam["height"]) == (128, 128)
    assert 0 < cam["fov_y"] < 90


@pytest.mark.parametrize("name", SCENE_NAMES)
def test_every_camera_ray_hits_geometry(name):
    obj, _ = first_hits(name)
    assert np.all(obj >= 0), f"{np.sum(obj < 0)} camera rays miss all geometry"


@pytest.mark.parametrize("name", [n for n in SCENE_NAMES if n != "flagpole"])
def test_objects_fill_the_frame(name):
    spec, objs = built(name)
    ground = [n for n, _, _ in objs].index("ground")
    obj, _ = first_hits(name)
    fg = (obj != ground).reshape(spec.camera["height"], spec.camera["width"])
    assert fg.mean() > 0.10
    rows, cols = np.nonzero(fg)
    # the objects' pixels span most of the frame in at least one direction
    assert max(np.ptp(rows), np.ptp(cols)) > 0.6 * fg.shape[0]


def test_flagpole_is_a_spot_and_shadows_stay_in_view():
    cam = flagpole.CAMERA
    uv, _ = project(cam, [[0, 0, 0], [0, 0, flagpole.POLE_HEIGHT]])
    assert np.linalg.norm(uv[0] - uv[1]) < 2.0  # pixels: the pole seen end-on
    # tip shadow for lights at 45° elevation, all azimuths: (h cos φ, h sin φ, 0)
    phi = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    h = flagpole.POLE_HEIGHT
    tips, _ = project(cam, np.stack([h * np.cos(phi), h * np.sin(phi), 0 * phi], axis=1))
    assert np.all((tips > 4) & (tips < 124))
    # the shadow is at least about a pixel wide: 2 r > one pixel's ground footprint
    footprint = 2 * cam["eye"][2] * np.tan(np.radians(cam["fov_y"]) / 2) / cam["height"]
    assert 2 * flagpole.POLE_RADIUS > footprint


def test_teacup_cup_spoon_plate_visible():
    spec, objs = built("teacup")
    names = [n for n, _, _ in objs]
    obj, _ = first_hits("teacup")
    for part, min_pixels in [("plate", 4000), ("cup", 1000), ("spoon", 80)]:
        assert np.sum(obj == names.index(part)) > min_pixels, part


def test_table_chairs_has_table_and_four_chairs():
    spec, objs = built("table-chairs")
    names = [n for n, _, _ in objs]
    assert names.count("table") == 1 and sum(n.startswith("chair") for n in names) == 4
    obj, _ = first_hits("table-chairs")
    for i, n in enumerate(names):
        assert np.sum(obj == i) > 100, n


# --- markers -------------------------------------------------------------------------------------


@pytest.mark.parametrize("name,k", [("chair1", 8), ("chair2", 8), ("couch", 7)])
def test_markers_project_inside_and_are_visible(name, k):
    spec, objs = built(name)
    m = spec.markers
    assert m.shape == (k, 3) and not m.flags.writeable
    uv, depth = project(spec.camera, m)
    assert np.all(depth > 0)
    assert np.all((uv > 1) & (uv < 127))
    # visible: nothing along the camera ray toward a marker is hit before it (the couch: before
    # its ball). Rays aimed exactly at a corner may slip past it, so a later hit is fine.
    merged = primitives.merge([mesh for _, mesh, _ in objs])
    eye = np.asarray(spec.camera["eye"], float)
    d = m - eye
    dist = np.linalg.norm(d, axis=1)
    _, ray, loc = merged.ray.intersects_id(
        np.tile(eye, (k, 1)), d / dist[:, None], multiple_hits=False, return_locations=True
    )
    hit = np.full(k, np.inf)
    hit[ray] = np.linalg.norm(loc - eye, axis=1)
    tol = 1.01 * couch.BALL_RADIUS if name == "couch" else 1e-4
    assert np.all(hit > dist - tol), hit - dist


@pytest.mark.parametrize("name", ["chair1", "chair2"])
def test_chair_markers_are_surface_corners(name):
    spec, objs = built(name)
    body = primitives.merge([mesh for n, mesh, _ in objs if n != "ground"])
    assert np.all(surface_distance(body, spec.markers) < 1e-9)
    # corners: each marker coincides with a mesh vertex
    dv = np.linalg.norm(body.vertices[None] - spec.markers[:, None], axis=2).min(axis=1)
    assert np.all(dv < 1e-9)


def test_couch_markers_are_ball_centres_on_its_surface():
    spec, objs = built("couch")
    meshes = {n: mesh for n, mesh, _ in objs}
    # centres lie on the couch body's surface (Sec. 6.3.2: "balls with center on the couch")
    assert np.all(surface_distance(meshes["couch"], spec.markers) < 1e-6)
    # ... and inside the balls: each marker is the centre of one ball shell
    balls = meshes["markers"]
    assert balls.is_watertight
    assert np.all(balls.contains(spec.markers))
    r = np.linalg.norm(balls.vertices[None] - spec.markers[:, None], axis=2)
    near = r < 2 * couch.BALL_RADIUS
    assert np.allclose(r[near], couch.BALL_RADIUS)
    assert np.all(near.sum(axis=1) == len(balls.vertices) // 7)


def test_chair1_chair2_differ_only_in_bars():
    _, a = built("chair1")
    _, b = built("chair2")
    ma, mb = {n: m for n, m, _ in a}, {n: m for n, m, _ in b}
    assert ma.keys() == mb.keys()
    for part in ma.keys() - {"bars"}:
        assert np.array_equal(ma[part].vertices, mb[part].vertices), part
        assert np.array_equal(ma[part].faces, mb[part].faces), part
    # each bar is one 12-triangle box
    assert len(ma["bars"].faces) == 12 * chair.N_BARS_CHAIR1 == 36
    assert len(mb["bars"].faces) == 12 * chair.N_BARS_CHAIR2 == 60
    assert np.array_equal(BUILTIN_SCENES["chair1"].markers, BUILTIN_SCENES["chair2"].markers)
    assert BUILTIN_SCENES["chair1"].camera == BUILTIN_SCENES["chair2"].camera


# --- primitives ----------------------------------------------------------------------------------


def test_ground():
    g = primitives.ground(4.0)
    assert len(g.faces) == 2 and np.allclose(g.face_normals, [0, 0, 1])
    assert np.allclose(g.bounds, [[-2, -2, 0], [2, 2, 0]])
    assert np.isclose(g.area, 16.0)
    with pytest.raises(ValueError, match="size"):
        primitives.ground(-1.0)


def test_box_and_rounded_box():
    b = primitives.box([1, 2, 3], [1, 1, 1.5])
    assert np.allclose(b.bounds, [[0.5, 0, 0], [1.5, 2, 3]]) and np.isclose(b.volume, 6)
    rb = primitives.rounded_box([1, 2, 3], [0, 0, 1.5], radius=0.1)
    assert rb.is_watertight and rb.volume > 0
    assert np.allclose(rb.extents, [1, 2, 3], atol=1e-9)
    assert 6 * 0.97 < rb.volume < 6
    with pytest.raises(ValueError, match="radius"):
        primitives.rounded_box([1, 1, 1], radius=0.6)


def test_rod_between_points():
    r = primitives.rod([0, 0, 0], [1, 1, 1], 0.1, sections=32)
    assert r.is_watertight and r.volume > 0
    assert np.isclose(r.volume, np.pi * 0.01 * np.sqrt(3), rtol=0.01)
    assert np.isclose(r.vertices[:, 2].min(), 0.0 - 0.1 * np.sqrt(2 / 3), atol=1e-3)
    with pytest.raises(ValueError, match="differ"):
        primitives.rod([0, 0, 0], [0, 0, 0], 0.1)


def test_lathe_cylinder_profile():
    m = primitives.lathe([(0, 0), (1, 0), (1, 2), (0, 2)], sections=128)
    assert m.is_watertight and m.volume > 0
    assert np.isclose(m.volume, 2 * np.pi, rtol=1e-3)
    # reversed winding gives the same outward solid
    m2 = primitives.lathe([(0, 2), (1, 2), (1, 0), (0, 0)], sections=128)
    assert np.isclose(m2.volume, m.volume)
    with pytest.raises(ValueError, match="axis"):
        primitives.lathe([(0.5, 0), (1, 0), (1, 1)])


def test_tube_straight_and_bent():
    t = primitives.tube([[0, 0, 0], [0, 0, 1], [0, 0, 2]], 0.1, sections=64)
    assert t.is_watertight and t.volume > 0
    assert np.isclose(t.volume, np.pi * 0.01 * 2, rtol=0.01)
    s = np.linspace(0, np.pi, 30)
    arc = np.stack([np.cos(s), np.zeros_like(s), np.sin(s)], axis=1)
    bent = primitives.tube(arc, (0.05, 0.1), sections=16)
    assert bent.is_watertight and bent.volume > 0
    polygon = 16 / (2 * np.pi) * np.sin(2 * np.pi / 16)  # 16-gon area / ellipse area
    assert np.isclose(bent.volume, np.pi * 0.05 * 0.1 * np.pi * polygon, rtol=0.01)
    with pytest.raises(ValueError, match="radius"):
        primitives.tube(arc, -1.0)


def test_merge_keeps_shells_closed():
    parts = [primitives.box([1, 1, 1], [0, 0, 0.5]), primitives.box([1, 1, 1], [0.5, 0, 0.5])]
    m = primitives.merge(parts)
    assert len(m.faces) == 24 and m.is_watertight
    assert np.isclose(m.volume, 2.0)
