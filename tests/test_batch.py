"""`sparselight batch` on a real Dask scheduler with two worker processes on 127.0.0.1 (issue #18)."""

import csv
import json

import numpy as np
import pytest
from conftest import pole_scene

from sparselight.batch import COLUMNS, EXIT_FAILED_FRAMES, Frame, expand_frames, read_manifest, run_batch
from sparselight.camera import Camera
from sparselight.cli import main
from sparselight.errors import InputError
from sparselight.io import write_image
from sparselight.lighting import Lighting
from sparselight.methods import get_method
from sparselight.metrics import rms255
from sparselight.transport import build_transport
from sparselight.transport.blocked import build_blocked_transport

N, SPP = 120, 1
SIZE = 32


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


SUNS = [_unit([np.cos(a), np.sin(a), 1.2]) for a in np.radians([10, 60, 110, 160, 210, 260])]


@pytest.fixture(scope="module")
def cluster():
    pytest.importorskip("distributed")
    from sparselight.batch import local_cluster

    with local_cluster(2) as cluster:
        yield cluster.scheduler_address


@pytest.fixture(scope="module")
def scene():
    return pole_scene(SIZE, SIZE)


@pytest.fixture(scope="module")
def transport(scene, tmp_path_factory):
    return build_transport(scene, N, SPP, cache=tmp_path_factory.mktemp("cache"))


@pytest.fixture(scope="module")
def frames(transport, tmp_path_factory):
    """Six frames of the pole under a sun moving round it plus a sky, and one broken file."""
    folder = tmp_path_factory.mktemp("frames")
    sky = np.zeros((1, 9))
    sky[0, 0] = 0.2 * np.sqrt(4 * np.pi)  # radiance 0.2 everywhere
    paths = []
    for i, sun in enumerate(SUNS):
        image = transport.to_image(Lighting(sky, [sun], [[3.0]]).render_on_grid(transport))
        paths.append(folder / f"frame{i}.exr")
        write_image(paths[-1], image)
    broken = folder / "frame6.exr"
    broken.write_bytes(b"not an EXR file")
    return folder, paths, broken


def _batch(scene, frames, out, cluster, transport, **kw):
    return run_batch(
        scene,
        frames,
        out,
        n_directions=N,
        spp=SPP,
        cache=transport._cache_entry.npz.parent,
        scheduler=cluster,
        log=lambda msg: None,
        **kw,
    )


def test_batch_fits_every_frame_and_reports_the_broken_one(cluster, scene, transport, frames, tmp_path):
    folder, paths, broken = frames
    result = _batch(scene, [Frame(p) for p in expand_frames([folder / "frame*.exr"])], tmp_path, cluster, transport)
    rows = result.rows
    assert [r["frame"] for r in rows] == [f"frame{i}" for i in range(7)]
    assert [r["status"] for r in rows] == ["ok"] * 6 + ["failed"]
    assert "frame6.exr" in rows[6]["error"] and result.n_failed == 1
    for row, path in zip(rows, paths):
        # The workers' fit is the fit of this process on the same transport.
        b = transport.from_image(np.asarray(_read(path)))
        here = get_method("sparse").fit(transport, b)
        there = Lighting.load(tmp_path / "lighting" / f"{row['frame']}.json")
        assert there.params["batch"]["image"] == str(path)
        np.testing.assert_allclose(
            there.render_on_grid(transport), here.render_on_grid(transport), rtol=1e-6, atol=1e-9
        )
        dominant = here.dominant_direction()
        assert row["elevation_deg"] == pytest.approx(dominant["elevation_deg"], abs=1e-6)
        assert row["irradiance"] == pytest.approx(dominant["irradiance"], rel=1e-6)
        assert row["strongest_azimuth_deg"] == pytest.approx(here.strongest_source()["azimuth_deg"], abs=1e-6)
        assert row["rms255"] == pytest.approx(rms255(b, here.render_on_grid(transport)), rel=1e-5)
        assert row["n_pixels"] == transport.n_pixels
    with open(result.table_csv, newline="") as f:
        table = list(csv.DictReader(f))
    assert [r["status"] for r in table] == [r["status"] for r in rows]
    assert list(table[0]) == [c[0] for c in COLUMNS]
    import pyarrow.parquet as pq

    parquet = pq.read_table(result.table_parquet).to_pylist()
    assert parquet[3]["azimuth_deg"] == pytest.approx(rows[3]["azimuth_deg"]) and parquet[6]["elevation_deg"] is None
    assert result.plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads(result.summary_path.read_text())
    assert summary["ok"] == 6 and summary["failed"] == 1 and summary["cluster"]["workers"] == 2

    # Resuming: verified files are kept; a frame whose image changed is fitted again.
    before = {p.name: p.read_bytes() for p in (tmp_path / "lighting").iterdir()}
    write_image(paths[2], _read(paths[4]))
    again = _batch(scene, [Frame(p) for p in paths + [broken]], tmp_path, cluster, transport)
    assert [r["status"] for r in again.rows] == ["resumed"] * 2 + ["ok"] + ["resumed"] * 3 + ["failed"]
    after = {p.name: p.read_bytes() for p in (tmp_path / "lighting").iterdir()}
    assert all(after[k] == before[k] for k in before if k != "frame2.json")
    assert after["frame2.json"] != before["frame2.json"]
    assert again.rows[0]["rms255"] == pytest.approx(rows[0]["rms255"])


def _read(path):
    from sparselight.io import read_image

    return read_image(path)


def test_cli_batch_exit_status_manifest_cameras_and_masks(cluster, scene, transport, frames, tmp_path, capsys):
    folder, paths, broken = frames
    cache = str(transport._cache_entry.npz.parent)
    common = [
        "--directions",
        str(N),
        "--spp",
        str(SPP),
        "--size",
        str(SIZE),
        str(SIZE),
        "--scheduler",
        cluster,
        "--cache-dir",
        cache,
        "--quiet",
    ]
    scene_file = scene.export(tmp_path / "scene")
    rc = main(["batch", str(scene_file), str(paths[0]), str(broken), "--out", str(tmp_path / "a")] + common)
    assert rc == EXIT_FAILED_FRAMES

    # A manifest: one frame with the scene's camera and a mask, one with its own (moved) camera.
    moved = Camera.look_at([0.5, 0, 8], [0.5, 0, 0], up=[0, 1, 0], fov_y=60, width=SIZE, height=SIZE)
    (tmp_path / "moved.json").write_text(json.dumps(moved.to_dict()))
    mask = np.zeros((SIZE, SIZE), dtype=bool)
    mask[:4] = True
    np.save(tmp_path / "mask.npy", mask)
    moved_image = build_transport(scene.with_camera(moved), N, SPP, cache=False)
    write_image(
        tmp_path / "moved_frame.exr",
        moved_image.to_image(Lighting(np.zeros((1, 0)), [SUNS[1]], [[3.0]]).render_on_grid(moved_image)),
    )
    manifest = tmp_path / "frames.csv"
    manifest.write_text(f"frame,camera,mask\n{paths[1]},,mask.npy\nmoved_frame.exr,moved.json,\n")
    rc = main(
        ["batch", str(scene_file), "--manifest", str(manifest), "--out", str(tmp_path / "b"), "--json"] + common[:-1]
    )
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ok"] == 2 and summary["failed"] == 0
    with open(tmp_path / "b" / "frames.csv", newline="") as f:
        rows = {r["frame"]: r for r in csv.DictReader(f)}
    assert int(rows["frame1"]["n_pixels"]) == transport.n_pixels - int(mask.reshape(-1)[transport.pixel_index].sum())
    assert int(rows["moved_frame"]["n_pixels"]) == moved_image.n_pixels


def test_out_of_core_transport_built_by_the_workers_matches_in_core(cluster, scene, transport, tmp_path):
    from distributed import Client

    with Client(cluster) as client:
        # 2 MB: blocks of 192 rows at N = 120
        blocked = build_blocked_transport(scene, N, SPP, cache=tmp_path, memory_limit=2_000_000, client=client)
    assert blocked.timings["blocks"] >= 3
    np.testing.assert_allclose(blocked.T[:], transport.T, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(blocked.gram, transport.gram, rtol=0, atol=1e-12 * float(transport.gram.max()))


def test_manifest_and_frame_errors_name_the_file_and_key(tmp_path):
    bad = tmp_path / "m.csv"
    bad.write_text("image,mask\na.exr,\n")
    with pytest.raises(InputError, match=r"m\.csv: the manifest's header must name a 'frame' column"):
        read_manifest(bad)
    bad = tmp_path / "m.json"
    bad.write_text(json.dumps({"frames": [{"frame": "a.exr", "camra": "c.json"}]}))
    with pytest.raises(InputError, match=r"m\.json: unknown manifest key\(s\) \['camra'\]"):
        read_manifest(bad)
    bad.write_text(json.dumps({"frames": [{"frame": 3}]}))
    with pytest.raises(InputError, match=r"m\.json: frames\[0\]\.frame: expected a path"):
        read_manifest(bad)
    with pytest.raises(InputError, match="no frame matches this pattern"):
        expand_frames([str(tmp_path / "*.png")])
    good = tmp_path / "ok.json"
    good.write_text(json.dumps(["x/a.exr", {"frame": "b.exr", "mask": "m.png"}]))
    assert read_manifest(good) == [Frame(tmp_path / "x" / "a.exr"), Frame(tmp_path / "b.exr", mask=tmp_path / "m.png")]
    with pytest.raises(InputError, match="would both write lighting/a.json"):
        run_batch(pole_scene(8, 8), [Frame(tmp_path / "x" / "a.exr"), Frame(tmp_path / "a.exr")], tmp_path)
    with pytest.raises(InputError, match="not available out of core"):
        run_batch(pole_scene(8, 8), [Frame(tmp_path / "a.exr")], tmp_path, out_of_core=True, adaptive_spp=16)


def test_dominant_direction_reports_the_horizontal_irradiance():
    # A zenith source E beside a sky L = 1: ∫ L cos θ dω = π, so the horizontal irradiance is E + π.
    sky = np.zeros((1, 9))
    sky[0, 0] = np.sqrt(4 * np.pi)
    d = Lighting(sky, [[0.0, 0.0, 1.0]], [[5.0]]).dominant_direction()
    assert d["irradiance"] == pytest.approx(5.0 + np.pi, rel=1e-4)
