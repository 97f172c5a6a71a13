"""The photo experiments (paper Sec. 6.3–6.4 on synthesised photos): the quick run end to end."""

import json
import math

import numpy as np
import pytest

from conftest import json_numbers, json_statuses
from sparselight.camera import Camera
from sparselight.experiments.photos import OBJECTS, REGISTRATION_TOL, run_photo_experiments
from sparselight.io import read_image
from sparselight.registration import load_points
from sparselight.scene import builtin_scene
from sparselight.scenes import BUILTIN_SCENES

pytestmark = pytest.mark.mitsuba


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """One quick run with a fresh cache (so the Mitsuba renders and transports are made, not loaded)."""
    out = tmp_path_factory.mktemp("photos")
    cache = tmp_path_factory.mktemp("cache")
    lines = []
    results = run_photo_experiments(out, quick=True, cache=cache, progress=False, log=lines.append)
    return out, cache, results, lines


def test_quick_run_logs(quick_run):
    lines = quick_run[-1]
    assert any(line.startswith("[photos] report:") for line in lines)


def test_writes_every_file(quick_run):
    out, cache, results, _ = quick_run
    for name in (
        "report.md",
        "report.html",
        "results.json",
        "photos.png",
        "fig13_sparsity_chair2.png",
        "fig11_transfer_chair1_to_chair2.png",
        "fig11_transfer_chair2_to_chair1.png",
        "robust_weights.png",
    ):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for obj in OBJECTS:
        assert (out / f"fig10_recovery_{obj}.png").is_file()
        assert (out / f"fig10_recovery_{obj}_robust.png").is_file()
        for f in ("photo.jpg", "POINTS.json", "CAMERA.json"):
            assert (out / "photos" / obj / f).is_file(), (obj, f)
    for fig in results["figures"]:
        assert (out / fig).is_file(), fig
    md = (out / "report.md").read_text()
    for heading in ("Table 4", "Table 5", "Fig. 13", "Registration"):
        assert heading in md
    # the Mitsuba renders were cached under <cache>/mitsuba, 2 per object
    assert len(list((cache / "mitsuba").glob("photo-*.npy"))) == 2 * len(OBJECTS)


def test_results_json_is_complete_and_finite(quick_run):
    out, _, results, _ = quick_run
    text = (out / "results.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    doc = json.loads(text)
    bad = [(p, v) for p, v in json_numbers(doc) if not math.isfinite(v)]
    assert not bad, bad[:5]
    assert doc["table4"] and doc["table5"] and doc["fig13"]["status"] == "ok"
    # every method imports, and every cell of every method is "ok" (a failed or skipped fit fails the test)
    statuses = list(json_statuses(doc))
    assert len(statuses) > 80
    for path, status in statuses:
        assert status == ("available" if path.startswith("results.methods.") else "ok"), (path, status)
    assert {r["method"] for r in doc["table4"]} >= {"SH", "NNL (100 DS)", "SDP", "Haar", "paper", "sparse"}
    for r in doc["table4_robust"]:
        for o in OBJECTS:
            if r[o].get("status") == "ok":
                assert r[o]["n_reweighted"] >= 1
    # the paper's numbers are typed in beside ours
    assert doc["paper"]["table4"]["Proposed"]["chair1"]["rms255"] == 7.50
    assert doc["paper"]["table5"]["Proposed"]["chair2->chair1"] == 8.58


def test_sparse_is_below_paper_and_sh_on_every_photo(quick_run):
    """Table 4 on the quick photos (8-bit, registered cameras, Mitsuba truth), the recovered lightings
    rendered by `sparselight.render` (DESIGN.md §9): sparse below both SH and paper per object.

    Measured sparse/min(SH, paper): 0.72 (chair1), 0.85 (chair2), 0.90 (couch), plain and robust;
    bound 0.95. (paper/SH was 0.76–0.85 while the images were rendered on the fitting grid; through
    the renderer the paper method's negative harmonic lobes cost it: 1.04–1.43.)
    """
    _, _, results, _ = quick_run
    for table in ("table4", "table4_robust"):
        rows = {r["method"]: r for r in results[table]}
        for obj in OBJECTS:
            best_other = min(rows["paper"][obj]["rms255"], rows["SH"][obj]["rms255"])
            assert rows["sparse"][obj]["rms255"] < 0.95 * best_other, (table, obj)


def test_photos_are_8bit_jpegs_and_saturated_pixels_were_excluded(quick_run):
    out, _, results, _ = quick_run
    for obj in OBJECTS:
        from PIL import Image

        with Image.open(out / "photos" / obj / "photo.jpg") as im:
            assert im.format == "JPEG" and im.mode == "RGB" and im.size == (64, 64)
        p = results["photos"][obj]
        assert p["excluded"]["saturated"] > 0, obj  # the exposure clips a few pixels, and prepare_photo drops them
        assert p["excluded"]["saturated"] < 0.05 * p["n_pixels"]  # ... only a few
        assert p["n_kept"] + sum(p["excluded"].values()) == p["n_pixels"]
        img = read_image(out / "photos" / obj / "photo.jpg")
        assert img.shape == (64, 64, 3) and float(img.max()) > 0.95  # some channel near white: saturated


def test_registered_cameras_are_close_to_the_true_ones(quick_run):
    """Tolerance (REGISTRATION_TOL): the objects' vertices project within 2 px RMS of where the true camera puts them.

    With 8 (chairs) or 7 (couch) clicks of σ = 0.7 px at 64², the pose itself is loosely determined
    along the viewing direction (measured over 40 seeds: camera centre up to 15% of the distance
    off, rotation up to 10°, at 128² half that) while the image barely moves (object points
    0.6–0.8 px RMS typical, 1.75 px worst) — so the tolerance is on the image, with a loose pose check.
    """
    out, _, results, _ = quick_run
    for obj in OBJECTS:
        true = builtin_scene(obj, 64, 64)
        cam = Camera.from_dict(
            {
                k: v
                for k, v in json.loads((out / "photos" / obj / "CAMERA.json").read_text()).items()
                if k != "reprojection_rms_px"
            }
        )
        verts = np.concatenate([o.mesh.vertices for o in true.objects if o.name != "ground"])
        uv_true, _ = true.camera.project(verts)
        uv_reg, depth = cam.project(verts)
        assert np.all(depth > 0)
        disp = float(np.sqrt(np.mean(np.sum((uv_reg - uv_true) ** 2, axis=1))))
        assert disp < REGISTRATION_TOL["displacement_rms_px"], (obj, disp)
        rel = np.linalg.norm(cam.center - true.camera.center) / np.linalg.norm(true.camera.center - verts.mean(axis=0))
        assert rel < REGISTRATION_TOL["centre_rel"], (obj, rel)
        np.testing.assert_allclose(cam.K, true.camera.K)  # known intrinsics, as in the paper's six-parameter model
        reg = results["registration"][obj]
        assert reg["displacement_rms_px"] == pytest.approx(disp, rel=1e-6)
        assert reg["rotation_error_deg"] < REGISTRATION_TOL["rotation_deg"]
        # the clicks are the markers, within a few σ of their true projections
        X, x = load_points(out / "photos" / obj / "POINTS.json")
        np.testing.assert_allclose(X, BUILTIN_SCENES[obj].markers)
        uv, _ = true.camera.project(X)
        assert np.max(np.abs(x - uv)) < 5 * reg["click_sigma_px"]


def test_rerun_is_deterministic_and_uses_the_cache(quick_run, tmp_path):
    out, cache, results, _ = quick_run
    lines = []
    again = run_photo_experiments(tmp_path, quick=True, cache=cache, progress=False, log=lines.append)
    assert again["config"]["all_renders_cached"]
    assert (tmp_path / "photos" / "chair1" / "photo.jpg").read_bytes() == (
        out / "photos" / "chair1" / "photo.jpg"
    ).read_bytes()
    assert again["registration"] == results["registration"]
    a = {r["method"]: r["chair1"].get("rms255") for r in results["table4"]}
    b = {r["method"]: r["chair1"].get("rms255") for r in again["table4"]}
    assert a == pytest.approx(b, rel=1e-9)
