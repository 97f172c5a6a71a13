"""The command line: round trips through files, and one-line errors with exit status 2."""

import json
import subprocess
import sys

import numpy as np
import pytest

from sparselight.cli import main
from sparselight.io import read_image, write_exr
from sparselight.metrics import rms255

SMALL = ["--size", "32", "32", "--directions", "120", "--spp", "1"]
SMALL_RENDER = ["--size", "32", "32", "--quality", "draft"]  # render and insert use no transport


@pytest.fixture(autouse=True)
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("SPARSELIGHT_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_synth_recover_render_envmap_round_trip(tmp_path, capsys):
    img = tmp_path / "teacup.exr"
    assert _run(capsys, "synth", "teacup", "--envmap", "pedestrian_overpass", "--out", img, "--quiet", *SMALL)[0] == 0
    assert read_image(img).shape == (32, 32, 3)
    light, rec = tmp_path / "light.json", tmp_path / "rec.exr"
    code, out, _ = _run(
        capsys, "recover", "teacup", img, "--method", "paper", "--out", light, "--render", rec, "--json", *SMALL
    )
    assert code == 0
    summary = json.loads(out)
    assert summary["method"] == "paper" and summary["rms255"] < 10 and summary["n_sources"] > 0
    assert json.loads(light.read_text())["format"] == "sparselight.lighting/1"
    assert read_image(rec).shape == (32, 32, 3)
    transfer = tmp_path / "transfer.png"
    assert (
        _run(capsys, "render", "table-chairs", "--lighting", light, "--out", transfer, "--quiet", *SMALL_RENDER)[0] == 0
    )
    assert read_image(transfer).shape == (32, 32, 3)
    env = tmp_path / "env.exr"
    assert _run(capsys, "envmap", light, "--out", env, "--width", "64", "--quiet")[0] == 0
    assert read_image(env).shape == (32, 64, 3)


def test_insert_a_ball_into_the_recovered_scene(tmp_path, capsys):
    img, light = tmp_path / "teacup.exr", tmp_path / "light.json"
    assert _run(capsys, "synth", "teacup", "--envmap", "pedestrian_overpass", "--out", img, "--quiet", *SMALL)[0] == 0
    assert _run(capsys, "recover", "teacup", img, "--method", "paper", "--out", light, "--quiet", *SMALL)[0] == 0
    objects = tmp_path / "ball.json"
    objects.write_text(
        json.dumps(
            {
                "objects": [
                    {"builtin": "sphere", "translate": [-0.07, -0.05, 0.035], "scale": 0.025, "albedo": [0.9, 0.3, 0.2]}
                ]
            }
        )
    )
    comp, alpha = tmp_path / "comp.exr", tmp_path / "alpha.npy"
    code, out, _ = _run(
        capsys,
        "insert",
        "teacup",
        img,
        "--lighting",
        light,
        "--objects",
        objects,
        "--out",
        comp,
        "--alpha",
        alpha,
        "--json",
        *SMALL_RENDER,
    )
    assert code == 0 and json.loads(out)["covered_pixels"] > 0
    photo, composite, a = read_image(img), read_image(comp), np.load(alpha)
    assert composite.shape == photo.shape and a.shape == (32, 32)
    covered = a > 0
    assert np.any(composite[covered] != photo[covered])
    # The ball's own pixels are red, as its albedo; nothing else turns red.
    ball = a == 1
    assert np.all(composite[ball][:, 0] > composite[ball][:, 2])
    # Errors: one line, status 2, no output file.
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"objects": []}))
    comp2 = tmp_path / "comp2.exr"
    assert "non-empty list" in _error(
        capsys, "insert", "teacup", img, "--lighting", light, "--objects", bad, "--out", comp2, *SMALL_RENDER
    )
    assert "not found" in _error(
        capsys,
        "insert",
        "teacup",
        img,
        "--lighting",
        light,
        "--objects",
        tmp_path / "none.json",
        "--out",
        comp2,
        *SMALL_RENDER,
    )
    assert "as .exr or .npy" in _error(
        capsys,
        "insert",
        "teacup",
        img,
        "--lighting",
        light,
        "--objects",
        objects,
        "--out",
        comp2,
        "--alpha",
        tmp_path / "a.png",
        *SMALL_RENDER,
    )
    assert not comp2.exists()


def test_negative_sh_radiance_is_written_as_zero_with_a_note(tmp_path, capsys):
    # An SH lighting that rings below zero: ambient 1 minus a strong linear term along +y.
    from sparselight.lighting import Lighting

    sh = np.zeros((1, 9))
    sh[0, 0], sh[0, 1] = 1.0, 2.5
    light = tmp_path / "ringing.json"
    Lighting(sh, np.zeros((0, 3)), np.zeros((0, 1)), method="sh").save(light)
    img, env = tmp_path / "r.exr", tmp_path / "e.exr"
    code, _, err = _run(capsys, "render", "teacup", "--lighting", light, "--out", img, *SMALL_RENDER)
    assert code == 0 and "were negative" in err
    assert read_image(img).min() == 0.0  # readable again: no negative radiance in the file
    code, _, err = _run(capsys, "envmap", light, "--out", env, "--width", "32")
    assert code == 0 and "were negative" in err
    assert read_image(env).min() == 0.0


def test_param_passes_hyper_parameters(tmp_path, capsys):
    img = tmp_path / "i.exr"
    _run(capsys, "synth", "flagpole", "--envmap", "interior", "--out", img, "--gray", "--quiet", *SMALL)
    code, out, _ = _run(
        capsys,
        "recover",
        "flagpole",
        img,
        "--method",
        "nnl",
        "--param",
        "max_sources=7",
        "--out",
        tmp_path / "l.json",
        "--json",
        *SMALL,
    )
    assert code == 0 and json.loads(out)["n_sources"] <= 7


def test_each_method_fits_its_own_default_grid(tmp_path, capsys):
    """Without --directions, 'recover' fits sparse on the measured default N and the paper's methods on 977."""
    from sparselight.transport import DEFAULT_DIRECTIONS, PAPER_DIRECTIONS

    tiny = ["--size", "12", "12", "--spp", "1"]
    img = tmp_path / "i.exr"
    _run(capsys, "synth", "flagpole", "--envmap", "interior", "--out", img, "--quiet", *tiny)
    for method, grid in (("sparse", DEFAULT_DIRECTIONS), ("paper", PAPER_DIRECTIONS), ("sh", PAPER_DIRECTIONS)):
        argv = ("recover", "flagpole", img, "--method", method, "--out", tmp_path / f"{method}.json", "--json")
        code, out, err = _run(capsys, *argv, *tiny)
        assert code == 0, err
        assert json.loads(out)["transport"]["directions"] == grid, method
    code, out, err = _run(capsys, *argv, *tiny, "--directions", "64")
    assert code == 0 and json.loads(out)["transport"]["directions"] == 64


def test_scene_export_and_cache_commands(tmp_path, capsys, cache_dir):
    code, out, _ = _run(capsys, "scene", "couch", "--export", tmp_path / "couch", "--json")
    assert code == 0 and (tmp_path / "couch" / "scene.json").is_file()
    assert json.loads(out)["name"] == "couch"
    _run(capsys, "synth", "flagpole", "--envmap", "interior", "--out", tmp_path / "x.exr", "--quiet", *SMALL)
    code, out, _ = _run(capsys, "cache", "info", "--json")
    assert code == 0 and json.loads(out)["entries"] == 1
    assert _run(capsys, "cache", "clear", "--quiet")[0] == 0
    assert not cache_dir.exists()


def _error(capsys, *argv):
    code, out, err = _run(capsys, *argv)
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("sparselight: error:"), err
    assert "Traceback" not in err
    return lines[0]


def test_adaptive_spp_reports_the_share_of_pixels_refined(tmp_path, capsys):
    img = tmp_path / "teacup.exr"
    argv = ["synth", "teacup", "--envmap", "interior", "--out", img, "--adaptive-spp", "4", *SMALL]
    code, _, err = _run(capsys, *argv)
    assert code == 0 and "4 on" in err and "of the pixels (adaptive)" in err
    code, out, _ = _run(capsys, *argv, "--json")
    transport = json.loads(out)["transport"]
    assert transport["spp"] == 1 and transport["adaptive_spp"] == 4 and 0 < transport["refined_share"] < 1


def test_user_errors_are_one_line_with_status_2(tmp_path, capsys):
    out = tmp_path / "out.json"
    good = tmp_path / "good.exr"
    write_exr(good, np.ones((32, 32, 3), np.float32))
    wrong = tmp_path / "wrong.exr"
    write_exr(wrong, np.ones((20, 30, 3), np.float32))
    nan = tmp_path / "nan.exr"
    write_exr(nan, np.full((32, 32), np.nan, np.float32))
    neg = tmp_path / "neg.exr"
    write_exr(neg, np.full((32, 32), -1.0, np.float32))
    assert "missing.exr" in _error(capsys, "recover", "teacup", tmp_path / "missing.exr", "--out", out, *SMALL)
    assert "30x20" in _error(capsys, "recover", "teacup", wrong, "--out", out, *SMALL)
    assert "NaN" in _error(capsys, "recover", "teacup", nan, "--out", out, *SMALL)
    assert "negative" in _error(capsys, "recover", "teacup", neg, "--out", out, *SMALL)
    assert "unknown method 'magic'" in _error(
        capsys, "recover", "teacup", good, "--method", "magic", "--out", out, *SMALL
    )
    assert "tea-pot" in _error(capsys, "scene", "tea-pot")
    assert "number of directions" in _error(
        capsys, "synth", "teacup", "--envmap", "interior", "--out", tmp_path / "a.exr", "--directions", "0"
    )
    assert "spp" in _error(capsys, "synth", "teacup", "--envmap", "interior", "--out", tmp_path / "a.exr", "--spp", "3")
    assert "adaptive_spp" in _error(
        capsys, "synth", "teacup", "--envmap", "interior", "--out", tmp_path / "a.exr", "--adaptive-spp", "2"
    )
    assert "lam" in _error(
        capsys, "recover", "teacup", good, "--method", "paper", "--param", "lam=-1", "--out", out, *SMALL
    )
    assert "probe" in _error(capsys, "synth", "teacup", "--envmap", "nowhere.hdr", "--out", tmp_path / "a.exr")
    assert not out.exists() and not list(tmp_path.glob("*.part"))


def test_camera_looking_away_and_broken_mesh(tmp_path, capsys):
    (tmp_path / "away.json").write_text(
        json.dumps(
            {
                "camera": {"eye": [0, 0, 5], "target": [0, 0, 10], "up": [0, 1, 0], "width": 16, "height": 16},
                "objects": [{"builtin": "ground", "size": 2}],
            }
        )
    )
    assert "sees no geometry" in _error(
        capsys, "synth", tmp_path / "away.json", "--envmap", "interior", "--out", tmp_path / "a.exr"
    )
    (tmp_path / "broken.obj").write_text("v 0 0 0\nf 1 2 3\n")
    (tmp_path / "b.json").write_text(
        json.dumps({"camera": {"eye": [3, 3, 3], "target": [0, 0, 0]}, "objects": [{"mesh": "broken.obj"}]})
    )
    assert "broken" in _error(capsys, "scene", tmp_path / "b.json")
    assert not (tmp_path / "a.exr").exists()


def test_corrupt_cache_entry_warns_and_rebuilds(tmp_path, capsys, cache_dir):
    args = ["synth", "flagpole", "--envmap", "interior", "--out", tmp_path / "x.exr", *SMALL]
    assert _run(capsys, *args, "--quiet")[0] == 0
    npz = next(cache_dir.glob("*.npz"))
    npz.write_bytes(npz.read_bytes()[:-100])
    code, _, err = _run(capsys, *args)
    assert code == 0 and "warning" in err and "rebuilding" in err


def test_console_script_help_lists_every_command():
    res = subprocess.run(
        [sys.executable, "-m", "sparselight.cli", "--help"], capture_output=True, text=True, check=True
    )
    for cmd in ("demo", "recover", "render", "insert", "synth", "scene", "envmap", "cache", "experiment", "register"):
        assert cmd in res.stdout
    for cmd in ("demo", "recover", "render", "insert", "synth"):
        sub = subprocess.run(
            [sys.executable, "-m", "sparselight.cli", cmd, "--help"], capture_output=True, text=True, check=True
        )
        assert "example" in sub.stdout


def test_register_then_recover_a_photo_with_mask_and_robust_fit(tmp_path, capsys):
    from sparselight.io import write_image
    from sparselight.scene import builtin_scene
    from sparselight.scenes import BUILTIN_SCENES

    scene = builtin_scene("chair1", 48, 48)
    uv, _ = scene.camera.project(BUILTIN_SCENES["chair1"].markers)
    uv[2] += [12.0, -9.0]  # one bad click
    (tmp_path / "points.json").write_text(
        json.dumps({"pairs": [[p.tolist(), q.tolist()] for p, q in zip(BUILTIN_SCENES["chair1"].markers, uv)]})
    )
    code, out, _ = _run(
        capsys,
        "register",
        "chair1",
        tmp_path / "points.json",
        "--out",
        tmp_path / "camera.json",
        "--size",
        "48",
        "48",
        "--json",
    )
    assert code == 0
    summary = json.loads(out)
    assert summary["outliers"] == [2] and summary["reprojection_rms_px"] < 0.01
    cam = json.loads((tmp_path / "camera.json").read_text())
    assert np.allclose(cam["R"], scene.camera.R, atol=1e-6)

    photo = tmp_path / "photo.png"  # an 8-bit sRGB "photo"
    _run(
        capsys,
        "synth",
        "chair1",
        "--envmap",
        "interior",
        "--out",
        tmp_path / "lin.exr",
        "--quiet",
        "--size",
        "48",
        "48",
        "--directions",
        "150",
        "--spp",
        "1",
    )
    img = read_image(tmp_path / "lin.exr")
    write_image(photo, img / np.percentile(img, 99))
    mask = np.zeros((48, 48), np.uint8)
    mask[:10] = 1
    np.save(tmp_path / "mask.npy", mask)
    code, out, _ = _run(
        capsys,
        "recover",
        "chair1",
        photo,
        "--camera",
        tmp_path / "camera.json",
        "--mask",
        tmp_path / "mask.npy",
        "--method",
        "sh",
        "--robust",
        "huber",
        "--out",
        tmp_path / "l.json",
        "--json",
        "--size",
        "48",
        "48",
        "--directions",
        "150",
        "--spp",
        "1",
    )
    assert code == 0, out
    summary = json.loads(out)
    assert summary["excluded"]["mask"] == 480 and summary["excluded"]["saturated"] > 0
    assert summary["method"] == "robust"


def _sun_sky(path, sun, radius_deg=2.0, width=256):
    """A sky EXR (gradient, darker ground) with a sun disc of ``radius_deg`` around ``sun`` (3,)."""
    from sparselight.sphere import equirect_directions

    dirs = equirect_directions(width, width // 2)
    z = dirs[..., 2:]
    env = np.where(z > 0, np.array([0.35, 0.5, 0.9]) * (0.3 + 0.7 * z), np.array([0.12, 0.1, 0.08]))
    env[dirs @ sun > np.cos(np.radians(radius_deg))] = [300.0, 285.0, 255.0]
    write_exr(path, env.astype(np.float32))


@pytest.mark.mitsuba
def test_user_scene_files_end_to_end_against_mitsuba(tmp_path, capsys):
    """A user's own scenes (OBJ/PLY/STL meshes + scene files) and probe (EXR), truth by Mitsuba, all
    through the command line: `sparse` finds the sun and transfers to the other scene far better than SH."""
    import trimesh

    torus = trimesh.creation.torus(major_radius=0.8, minor_radius=0.25)
    torus.apply_translation([0, 0, 1.3])
    pedestal = trimesh.creation.box(extents=[0.6, 0.6, 1.05])
    pedestal.apply_translation([0, 0, 0.525])
    trimesh.util.concatenate([torus, pedestal]).export(tmp_path / "sculpture.obj")
    post = trimesh.creation.cylinder(radius=0.15, height=2.0)
    post.apply_transform(trimesh.transformations.rotation_matrix(0.4, [1, 0, 0]))
    post.apply_translation([1.6, 0.8, 0.9])
    post.export(tmp_path / "post.ply")
    blocks = []
    for i, (x, y, h) in enumerate([(-1, -1, 0.6), (1.2, -0.5, 1.4), (0.2, 1.1, 0.9)]):
        b = trimesh.creation.box(extents=[0.7, 0.5, h])
        b.apply_transform(trimesh.transformations.rotation_matrix(0.3 * i, [0, 0, 1]))
        b.apply_translation([x, y, h / 2])
        blocks.append(b)
    trimesh.util.concatenate(blocks).export(tmp_path / "blocks.stl")
    ground = {"builtin": "ground", "size": 24.0, "albedo": 0.75}
    (tmp_path / "a.json").write_text(
        json.dumps(
            {
                "camera": {
                    "eye": [4.5, -5.5, 4.0],
                    "target": [0.3, 0.2, 0.6],
                    "up": [0, 0, 1],
                    "fov_y": 45,
                    "width": 64,
                    "height": 48,
                },
                "objects": [
                    {"mesh": "sculpture.obj", "albedo": 0.7},
                    {"mesh": "post.ply", "albedo": [0.8, 0.6, 0.5]},
                    ground,
                ],
            }
        )
    )
    (tmp_path / "b.json").write_text(
        json.dumps(
            {
                "camera": {
                    "eye": [-3.0, -6.0, 5.0],
                    "target": [0, 0, 0.4],
                    "up": [0, 0, 1],
                    "fov_y": 42,
                    "width": 56,
                    "height": 56,
                },
                "objects": [{"mesh": "blocks.stl", "albedo": 0.8, "rotate_deg": [0, 0, 15]}, ground],
            }
        )
    )
    sun = np.array([np.sin(0.9) * np.cos(2.2), np.sin(0.9) * np.sin(2.2), np.cos(0.9)])  # between grid directions
    _sun_sky(tmp_path / "sky.exr", sun)
    grid = ["--directions", "400", "--spp", "4", "--quiet"]
    for s in "ab":
        assert (
            _run(
                capsys,
                "synth",
                tmp_path / f"{s}.json",
                "--envmap",
                tmp_path / "sky.exr",
                "--renderer",
                "mitsuba",
                "--mitsuba-spp",
                "256",
                "--out",
                tmp_path / f"truth_{s}.exr",
                *grid,
            )[0]
            == 0
        )
    transfer = {}
    for method in ("sh", "sparse"):
        light = tmp_path / f"{method}.json"
        assert (
            _run(
                capsys,
                "recover",
                tmp_path / "a.json",
                tmp_path / "truth_a.exr",
                "--method",
                method,
                "--out",
                light,
                *grid,
            )[0]
            == 0
        )
        out_b = tmp_path / f"{method}_b.exr"
        assert _run(capsys, "render", tmp_path / "b.json", "--lighting", light, "--out", out_b, "--quiet")[0] == 0
        truth = read_image(tmp_path / "truth_b.exr")
        transfer[method] = rms255(
            truth, read_image(tmp_path / f"{method}_b.exr"), truth.max(axis=2) > 0
        )  # geometry pixels
    code, out, _ = _run(
        capsys,
        "recover",
        tmp_path / "a.json",
        tmp_path / "truth_a.exr",
        "--out",
        tmp_path / "again.json",
        "--json",
        *grid,
    )
    assert code == 0
    strongest = json.loads(out)["strongest_source"]  # the default method is sparse
    assert strongest["elevation_deg"] == pytest.approx(np.degrees(np.arcsin(strongest["direction"][2])))
    angle = np.degrees(np.arccos(np.clip(np.dot(strongest["direction"], sun), -1, 1)))
    assert angle < 2.0  # measured 0.22° (grid spacing at N = 400: ~7°)
    assert transfer["sparse"] < 0.6 * transfer["sh"]  # measured 3.49 against 7.88
