"""Shared fixtures: small scenes and transports that build in well under a second.

Tests marked ``mitsuba`` need the mitsuba extra: they are skipped where it is missing, except under
CI (``CI=true``, as CI services set it), where a missing Mitsuba, or one whose LLVM back end does
not work (`sparselight.reference.mitsuba_variant` falls back to scalar_rgb), fails them instead.
"""

import json
import os
import warnings

import numpy as np
import pytest
import trimesh

from sparselight.camera import Camera
from sparselight.scene import Scene, SceneObject
from sparselight.transport import build_transport

RHO = 0.8
CI = os.environ.get("CI", "").strip().lower() in ("1", "true", "yes")


def require_mitsuba():
    """Skip the calling test where Mitsuba is missing; under CI fail it, also where LLVM does not work."""
    try:
        import mitsuba  # noqa: F401

        missing = None
    except ImportError as exc:
        missing = str(exc)
    if missing and CI:
        pytest.fail(f"CI=true: Mitsuba is not installed ({missing}); install the mitsuba extra", pytrace=False)
    if missing:
        pytest.skip(f"needs the mitsuba extra ({missing})")
    if CI:
        from sparselight.reference import mitsuba_variant

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the scalar_rgb fallback's warning: failed below
            variant = mitsuba_variant()
        if not variant.startswith("llvm_"):
            pytest.fail(
                f"CI=true: Mitsuba renders with {variant}, not an LLVM variant: libLLVM is missing or "
                "incompatible (.ci/run installs libllvm19)",
                pytrace=False,
            )


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item):
    """Before the fixtures of a test marked ``mitsuba`` are set up: `require_mitsuba`."""
    if item.get_closest_marker("mitsuba"):
        require_mitsuba()


def json_numbers(node, path="results"):
    """Every number (int or float, not bool) in a parsed JSON document, with where it sits."""
    if isinstance(node, bool):
        return
    if isinstance(node, (int, float)):
        yield path, node
    elif isinstance(node, dict):
        for k, v in node.items():
            yield from json_numbers(v, f"{path}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from json_numbers(v, f"{path}[{i}]")


def json_statuses(node, path="results"):
    """Every ``"status"`` string in a parsed JSON document, with the path of the object holding it."""
    if isinstance(node, dict):
        if isinstance(node.get("status"), str):
            yield path, node["status"]
        for k, v in node.items():
            yield from json_statuses(v, f"{path}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from json_statuses(v, f"{path}[{i}]")


def plane_mesh(size=20.0):
    h = size / 2
    return trimesh.Trimesh(vertices=[[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], faces=[[0, 1, 2], [0, 2, 3]])


def pole_scene(width=48, height=48, radius=0.05, pole_height=2.0, scale=1.0):
    """A vertical pole of the given height at the origin on a plane, seen from straight above."""
    pole = trimesh.creation.cylinder(radius=radius * scale, height=pole_height * scale, sections=16)
    pole.apply_translation([0, 0, pole_height * scale / 2])
    cam = Camera.look_at([0, 0, 8 * scale], [0, 0, 0], up=[0, 1, 0], fov_y=60, width=width, height=height)
    objects = [
        SceneObject("ground", plane_mesh(40 * scale), np.full(3, RHO)),
        SceneObject("pole", pole, np.full(3, RHO)),
    ]
    return Scene(objects, cam, "pole")


def box_scene(width=40, height=40):
    """A box on a plane seen obliquely: attached and cast shadows, several normals."""
    box = trimesh.creation.box(extents=[1.0, 1.0, 1.0])
    box.apply_translation([0, 0, 0.5])
    cam = Camera.look_at([4, -4, 4], [0, 0, 0.3], fov_y=45, width=width, height=height)
    return Scene(
        [SceneObject("ground", plane_mesh(), np.full(3, RHO)), SceneObject("box", box, np.full(3, RHO))], cam, "box"
    )


@pytest.fixture(scope="session")
def pole_transport():
    return build_transport(pole_scene(), 300, 1, cache=False)


@pytest.fixture(scope="session")
def box_transport():
    return build_transport(box_scene(), 400, 1, cache=False)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A folder holding bench.obj (a 1 × 0.5 × 0.25 box), for the scene files the tests write."""
    path = tmp_path_factory.mktemp("files")
    trimesh.creation.box(extents=[1.0, 0.5, 0.25]).export(path / "bench.obj")
    return path


def write_json_file(folder, name, doc):
    """``doc`` as the JSON file ``folder/name``; NaN and Infinity as Python's json writes and reads them."""
    path = folder / name
    path.write_text(json.dumps(doc))
    return path
