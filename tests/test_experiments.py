"""The paper's experiments (`sparselight experiment paper`): a quick run must produce a complete report.

A quick run with Mitsuba takes 60–110 s on two shared cores (fresh Mitsuba renders, ~70 method
fits, four short fits of the differentiable-rendering peer); without Mitsuba about 30 s. The
helpers below them are checked in milliseconds, the peer itself on a tiny scene in seconds.
"""

import json
import math
import sys

import numpy as np
import pytest

from conftest import json_numbers, json_statuses
from sparselight.experiments import paper, peer
from sparselight.experiments.paper import PEER_LABELS, run_paper_experiments
from sparselight.methods import COMPARISON, comparison
from sparselight.solvers import nonneg_ridge

QUICK_PROBES = ("interior", "pedestrian_overpass")
FIGURES = (
    [
        "fig1_flagpole.png",
        "fig2_l1_vs_l2.png",
        "fig4_harmonic_images.png",
        "fig12_random_projection.png",
        "fig13_sparsity.png",
        "fig7_transfer_teacup_to_table-chairs.png",
        "fig7_transfer_table-chairs_to_teacup.png",
    ]
    + [f"fig5_teacup_{p}.png" for p in QUICK_PROBES]
    + [f"fig6_table-chairs_{p}.png" for p in QUICK_PROBES]
)


def _reject_constant(name):
    raise ValueError(f"results.json holds the non-finite number {name}")


def _check_statuses(doc):
    """Every cell of every method is "ok": a method that failed, was skipped or did not import fails the test.

    Only the peer (Mitsuba AD) may be "unavailable" (no Mitsuba, or no AD variant: its reason is
    in ``peer``), and it is "not applicable" in the model tables; every compared method is a core
    dependency, so each must import ("available").
    """
    peer_status = "ok" if doc["peer"]["status"] == "available" else "unavailable"
    for path, status in json_statuses(doc):
        if path.startswith("results.methods."):
            assert status == "available", (path, status)
        elif path == "results.peer":
            assert status in ("available", "unavailable")
        elif any(label in path for label in PEER_LABELS):
            expected = "not applicable" if ".in_model." in path else peer_status
            assert status.startswith(expected), (path, status)
        else:
            assert status == "ok", (path, status)


def _cells(doc, tables=("table1", "table2"), variant="renderer"):
    """(where, cells by label) for each image of the tables."""
    for table in tables:
        for probe, cells in doc["tables"][table][variant].items():
            yield f"{table} {variant} {probe}", cells


def _check_report(out, results):
    for name in ("report.md", "report.html", "results.json", *FIGURES):
        assert (out / name).is_file(), f"{name} missing"
    for name in results["figures"]:
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{name} is not a PNG"
    doc = json.loads((out / "results.json").read_text(), parse_constant=_reject_constant)
    numbers = list(json_numbers(doc))
    assert len(numbers) > 200
    bad = [(p, v) for p, v in numbers if not math.isfinite(v)]
    assert not bad, bad[:5]

    _check_statuses(doc)
    labels = [label for label, _, _ in comparison()]
    assert len(list(json_statuses(doc))) > 150
    for table in ("table1", "table2"):
        for variant in ("renderer", "in_model"):
            cells = doc["tables"][table][variant]
            assert sorted(cells) == sorted(QUICK_PROBES)
            for probe in QUICK_PROBES:
                assert set(labels) <= set(cells[probe])
                for label in labels:
                    assert cells[probe][label]["rms255"] >= 0 and cells[probe][label]["rel_l2"] >= 0
    pairs = {"teacup->table-chairs", "table-chairs->teacup"}
    for variant in ("renderer", "in_model"):
        assert set(doc["tables"]["table3"][variant]) == pairs
    # transfer under every probe: every method, both directions; Table 3 is its kitchen column
    every = doc["tables"]["transfer_all_probes"]
    assert sorted(every["renderer"]) == sorted(QUICK_PROBES)
    for probe in QUICK_PROBES:
        assert set(every["renderer"][probe]) == pairs
        for k in pairs:
            for label in ("SH", "paper"):
                assert every["renderer"][probe][k][label]["rms255"] >= 0
    assert every["renderer"]["interior"] == doc["tables"]["table3"]["renderer"]
    for label in ("SH", "paper", "sparse"):
        assert every["mean"][label]["cases"] == 2 * len(QUICK_PROBES) and every["mean"][label]["mean_rms255"] > 0
    for what, target in (("transfer", 0.8), ("recovery", 1.0)):
        r = doc["sparse_vs_paper"][what]
        assert r["cases"] == 2 * len(QUICK_PROBES) and r["target"] == target
        assert math.isclose(r["ratio"], r["mean_a"] / r["mean_b"]) and r["holds"] == (r["ratio"] <= target)
    # In the model (images T x of the fitting grid: deterministic), the paper's method is far better than SH
    # (cast shadows matter) and paper and sparse recover the image nearly exactly. Measured on the quick
    # run: paper/SH at most 0.03, paper at most 0.64 and sparse at most 0.25 (255 scale).
    for where, cells in _cells(doc, variant="in_model"):
        assert cells["paper"]["rms255"] < 0.2 * cells["SH"]["rms255"], where
        assert cells["paper"]["rms255"] < 1.5 and cells["sparse"]["rms255"] < 1.0, where
    assert len(doc["fig13"]["in_model"]["rms255"]) == len(doc["fig13"]["ks"])

    md = (out / "report.md").read_text()
    for heading in (
        "Table 1",
        "Table 2",
        "Table 3",
        "in-model",
        "Fig. 1",
        "Fig. 2",
        "Fig. 4",
        "Fig. 12",
        "Fig. 13",
        "grace",
        "Transfer under every probe",
        "Mean transfer RMS sparse / paper",
        "Mean recovery RMS sparse / paper",
        "The modern peer",
    ):
        assert heading in md, heading
    for name in FIGURES:
        assert f"({name})" in md, f"report.md does not show {name}"
    assert "2.33" in md and "5.71" in md and "7.26" in md  # the paper's numbers beside ours
    html = (out / "report.html").read_text()
    assert "<table>" in html and "fig13_sparsity.png" in html
    return doc, md


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


@pytest.mark.mitsuba
def test_quick_run_with_mitsuba(tmp_path, cache_dir):
    lines = []
    results = run_paper_experiments(tmp_path, quick=True, cache=cache_dir, progress=False, log=lines.append)
    doc, md = _check_report(tmp_path, results)
    assert doc["truth"]["mitsuba_variant"] and "Mitsuba 3" in doc["truth"]["renderer"]
    assert "direct light only" in md
    assert all(v is not None and v >= 0 for per in doc["truth"]["noise_rms255"].values() for v in per.values())
    assert any(line.startswith("[paper] table 1") for line in lines)
    assert results["wall_s"] > 0
    # The README's ordering, sparse < paper < SH, on the quick data against Mitsuba's truth. Bounds from
    # the quick run (llvm_ad_rgb, Mitsuba 3.9) with a margin of 15-25%: paper/SH at most 0.76 per image;
    # mean sparse/paper 0.75 in transfer and in recovery; RMS to the Mitsuba image at most 7.53 (sparse)
    # and 12.05 (paper) through the grid, 14.8 (paper, table-chairs under interior) through the renderer
    # at draft quality (2026-12-24; its many sources partly sampled: 14.9).
    for where, cells in _cells(doc):
        assert cells["paper"]["rms255"] < 0.9 * cells["SH"]["rms255"], where
        assert cells["sparse"]["rms255"] < 10.0 and cells["paper"]["rms255"] < 17.5, where
    for what in ("transfer", "recovery"):
        assert doc["sparse_vs_paper"][what]["ratio"] < 0.9, doc["sparse_vs_paper"][what]
    # the modern peer (issue #5), where this Mitsuba can differentiate
    if doc["peer"]["status"] != "available":
        pytest.skip(f"no automatic-differentiation variant of Mitsuba: {doc['peer']['reason']}")
    assert all(label in md for label in PEER_LABELS)
    for table in ("table1", "table2"):
        for probe in QUICK_PROBES:
            budget, converged = (doc["tables"][table]["renderer"][probe][label] for label in PEER_LABELS)
            for cell in (budget, converged):
                assert cell["status"] == "ok", cell
                assert 0 <= cell["rms255"] < 255 and cell["fit_s"] > 0 and cell["iterations"] >= 1
            assert budget["iterations"] <= converged["iterations"] <= doc["peer"]["params"]["max_iter"]
            assert budget["stop"].startswith(("budget", "converged", "iteration cap"))
            assert all(
                doc["tables"][table]["in_model"][probe][label]["status"].startswith("not applicable")
                for label in PEER_LABELS
            )
    for probe in QUICK_PROBES:
        for cells in doc["tables"]["transfer_all_probes"]["renderer"][probe].values():
            assert all(cells[label]["status"] == "ok" and cells[label]["rms255"] >= 0 for label in PEER_LABELS)
    assert any(line.startswith("[paper]   Mitsuba AD") for line in lines)  # progress while it runs


def test_quick_run_without_mitsuba_uses_labelled_fallback(tmp_path, cache_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "mitsuba", None)  # `import mitsuba` now raises ImportError
    results = run_paper_experiments(tmp_path, quick=True, cache=cache_dir, progress=False, log=lambda _: None)
    doc, md = _check_report(tmp_path, results)
    assert doc["truth"]["mitsuba_variant"] is None
    assert doc["truth"]["renderer"].startswith("FALLBACK") and "FALLBACK" in md
    assert "N=1200" in doc["truth"]["renderer"]  # 4 × the fitting directions
    assert doc["peer"]["status"] == "unavailable" and "Mitsuba" in doc["peer"]["reason"]
    assert all(
        doc["tables"]["table1"]["renderer"][p][label]["status"] == "unavailable"
        for p in QUICK_PROBES
        for label in PEER_LABELS
    )
    assert "UNAVAILABLE" in md
    # Against the fallback truth (our transport at 4 N: no path-tracing noise), sparse is below paper.
    # Measured: mean sparse/paper 0.69 in transfer and 0.79 in recovery (0.37 and 0.27 while the
    # images of the lightings were rendered on the grid, like this truth; the quick runs now render
    # them with the draft renderer, whose noise both methods share).
    assert doc["sparse_vs_paper"]["transfer"]["ratio"] < 0.8, doc["sparse_vs_paper"]["transfer"]
    assert doc["sparse_vs_paper"]["recovery"]["ratio"] < 0.9, doc["sparse_vs_paper"]["recovery"]


def test_paper_numbers_cover_the_comparison():
    labels = {label for label, _, _ in COMPARISON}
    assert set(paper.PAPER_TABLE1) == set(paper.PAPER_TABLE2) == set(paper.PAPER_TABLE3) == labels
    assert paper.PAPER_TABLE1["paper"][0] == {"kitchen": 2.33, "grace": 2.69, "building": 1.22, "campus": 1.09}
    assert paper.PAPER_TABLE2["Haar"][0]["building"] == 4.43
    assert paper.PAPER_TABLE3["SDP"] == (18.89, 59.47)
    assert {p.paper for p in paper.PROBES} == {"kitchen", "grace", "building", "campus", None}


def test_probe_folder_falls_back_to_bundled_copies_and_says_grace_is_missing(tmp_path):
    lines = []
    probes, notes, folder, how = paper._load_probes(tmp_path, [p.key for p in paper.PROBES], lines.append)
    assert how == "given" and folder == str(tmp_path)
    keys = [p["spec"].key for p in probes]
    assert "grace" not in keys and {"interior", "pedestrian_overpass", "royal_esplanade", "quarry_01"} <= set(keys)
    assert any("grace" in n and "missing" in n for n in notes)
    assert all(p["source"].startswith("bundled") for p in probes)
    for p in probes:  # floored to be strictly positive (Mitsuba's envmap), finite
        assert np.all(p["env"] > 0) and np.all(np.isfinite(p["env"]))
    with pytest.raises(Exception, match="does not exist"):
        paper._load_probes(tmp_path / "nope", ["interior"], lines.append)


def test_other_probes_in_the_folder_become_extra_columns_of_the_full_run(tmp_path):
    from sparselight.io import write_exr

    env = np.full((32, 64, 3), 0.5, dtype=np.float32)
    env[3, 10] = 500.0
    for name in ("interior.exr", "my_studio.exr", "forest.exr"):
        write_exr(tmp_path / name, env)
    (tmp_path / "my_studio.hdr").write_bytes(b"same stem: the .exr is the one taken")
    (tmp_path / "notes.txt").write_text("not a probe")
    lines = []
    probes, notes, _, _ = paper._load_probes(tmp_path, ["interior", "grace"], lines.append, extras=True)
    assert [p["spec"].key for p in probes] == ["interior", "forest", "my_studio"]
    assert probes[0]["source"] == "given folder" and probes[0]["spec"].paper == "kitchen"
    assert all(p["spec"].paper is None and p["source"] == "given folder" for p in probes[1:])
    assert any("grace" in n and "missing" in n for n in notes)
    quick, quick_notes, _, _ = paper._load_probes(tmp_path, ["interior"], lines.append)
    assert [p["spec"].key for p in quick] == ["interior"]
    assert any("forest, my_studio" in n and "full run only" in n for n in quick_notes)


def test_truth_cache_key_separates_every_input():
    from sparselight.scene import builtin_scene

    a, b = builtin_scene("teacup", 32, 32), builtin_scene("teacup", 48, 48)
    key = paper._truth_key(a, "p", 256, 0)
    assert key == paper._truth_key(a, "p", 256, 0)
    assert (
        len(
            {
                key,
                paper._truth_key(b, "p", 256, 0),
                paper._truth_key(a, "q", 256, 0),
                paper._truth_key(a, "p", 1024, 0),
                paper._truth_key(a, "p", 256, 1),
            }
        )
        == 5
    )


def test_helpers_bisect_support_photo():
    x, n = paper._bisect(lambda t: t**3, 0.0, 2.0, 2.0, rtol=1e-6, max_iter=60)
    assert abs(x - 2.0 ** (1 / 3)) < 1e-5 and n > 1
    assert paper._support(np.array([0.0, 0.0, 0.0])) == (0, 0)
    assert paper._support(np.array([10.0, 0.05, 0.2, 0.0])) == (2, 2)
    rng = np.random.default_rng(0)
    clean = np.linspace(0.1, 2.0, 5000)
    info = {}
    photo = paper._photo_like(clean, rng, info)
    assert photo.shape == clean.shape and np.all(np.isfinite(photo)) and np.all(photo >= 0)
    assert 0 < info["rms255_vs_clean"] < 10 and info["bits"] == 8
    codes = np.unique(np.round(paper.linear_to_srgb(np.clip(photo * info["exposure"], 0, 1)) * 255))
    assert len(codes) <= 256


def test_pca_spectrum_of_orthogonal_shadows_is_flat():
    # Sec. 3: equal, disjoint shadows on a constant ground give equally significant components
    d, k = 400, 20
    X = np.ones((d, k))
    for j in range(k):
        X[j * 10 : j * 10 + 10, j] = 0.0
    ev = paper._pca_spectrum(X.T @ X)
    assert len(ev) == k - 1
    assert np.allclose(ev, ev[0], rtol=1e-9)


def test_nonneg_ridge_matches_nnls_on_the_augmented_system(rng):
    from sparselight.solvers import nnls_gram

    A = rng.standard_normal((15, 40))  # under-determined, as the PCA-reduced A* of Eq. (7)
    y = rng.standard_normal(15)
    for lam in (1e-6, 1e-2, 1.0):
        x = nonneg_ridge(A, y, lam)
        ref = nnls_gram(A.T @ A + lam * np.eye(40), A.T @ y).x
        assert np.all(x >= 0)
        obj = lambda v: np.sum((A @ v - y) ** 2) + lam * np.sum(v**2)  # noqa: E731
        assert obj(x) <= obj(ref) * (1 + 1e-9) + 1e-12
        np.testing.assert_allclose(x, ref, atol=1e-6 * max(1.0, np.abs(ref).max()))


def test_mean_and_ratio_helpers():
    a = [{"rms255": 2.0}, {"rms255": 4.0}, {"status": "failed: x"}]
    b = [{"rms255": 5.0}, {"rms255": 5.0}, {"rms255": 9.0}]
    assert paper._mean_rms(a) == {"mean_rms255": 3.0, "cases": 2}
    r = paper._ratio(a, b, 0.8)  # only the cases where both have an RMS
    assert r["cases"] == 2 and math.isclose(r["ratio"], 0.6) and r["holds"] is True
    assert paper._ratio([], b, 1.0)["ratio"] is None


@pytest.mark.mitsuba
def test_peer_fits_a_nonnegative_upper_hemisphere_map():
    if peer.peer_status()[0] is None:
        pytest.skip(peer.peer_status()[1])
    from sparselight.reference import envmap_to_mitsuba, render_mitsuba
    from sparselight.scene import builtin_scene
    from sparselight.transport import build_transport

    scene = builtin_scene("teacup", 24, 24)
    tr = build_transport(scene, 60, 1, cache=False)
    env = np.full((8, 16, 3), 0.2, dtype=np.float32)
    env[2, 5] = 40.0  # a small bright light above the horizon
    # a map in Mitsuba's layout renders exactly as our map it came from
    rendered = render_mitsuba(scene, envmap=env, spp=16, seed=3, sampler="independent")
    np.testing.assert_allclose(
        render_mitsuba(scene, envmap_bitmap=envmap_to_mitsuba(env, 2), spp=16, seed=3, sampler="independent"),
        rendered,
        rtol=1e-5,
        atol=1e-7,
    )
    b = tr.from_image(render_mitsuba(scene, envmap=env, spp=64, sampler="independent").mean(axis=2))
    lines = []
    res = peer.fit_envmap(scene, tr.pixel_index, b, budget_s=0.0, max_iter=60, log=lines.append, log_every=20)
    # Counts fixed by the control flow, not by the arithmetic: a zero budget is used up by the first
    # iteration, and the stopping rule first compares windows at 2 × WINDOW = 100 > 60 iterations.
    assert peer.WINDOW * 2 > 60
    assert res.budget.iterations == 1 and res.budget.stop == "budget"
    assert res.converged.iterations == 60 and res.converged.stop == "iteration cap" and len(res.losses) == 60
    assert res.converged.wall_s >= res.budget.wall_s > 0 and len(lines) == 3
    for state in (res.budget, res.converged):
        m = state.bitmap
        assert m.shape == (peer.ENVMAP_ROWS, peer.ENVMAP_WIDTH) and np.all(np.isfinite(m)) and np.all(m >= 0)
        assert not np.any(m[peer.ENVMAP_ROWS // 2 + 1 :])  # nothing below the horizon
        assert np.ptp(m[0]) == 0  # one zenith value
        assert state.rgb.shape == m.shape + (3,)
    assert res.initial_level > 0
    assert np.mean(res.losses[-10:]) < 0.5 * np.mean(res.losses[:10])  # the fit improves


def test_peer_refuses_a_mismatched_image():
    from sparselight.scene import builtin_scene

    scene = builtin_scene("teacup", 16, 16)
    with pytest.raises(ValueError, match="one finite value per geometry pixel"):
        peer.fit_envmap(scene, np.arange(10), np.ones(9), budget_s=1.0, max_iter=5)
    with pytest.raises(ValueError, match="max_iter"):
        peer.fit_envmap(scene, np.arange(10), np.ones(10), budget_s=1.0, max_iter=0)


def test_cached_render_reuses_good_entries_and_rerenders_bad_ones(tmp_path):
    from sparselight.experiments._common import cached_render

    calls = []

    def render():
        calls.append(1)
        return np.full((2, 3, 3), 0.5)

    path = tmp_path / "r.npy"
    img, cached = cached_render(path, (2, 3, 3), render, "test")
    assert not cached and path.is_file() and img.dtype == np.float32
    img, cached = cached_render(path, (2, 3, 3), render, "test")
    assert cached and len(calls) == 1 and np.all(img == 0.5)
    np.save(path, np.full((2, 3, 3), np.nan))
    with pytest.warns(RuntimeWarning, match="test cache entry r.npy is unusable"):
        img, cached = cached_render(path, (2, 3, 3), render, "test")
    assert not cached and len(calls) == 2 and np.all(img == 0.5)
    with pytest.warns(RuntimeWarning, match="unusable"):
        assert not cached_render(path, (3, 3, 3), render, "test")[1]  # wrong shape
