"""Every command's output paths are checked before any work, and its outputs are written all or none.

A bad output path (type, folder) is a one-line error with status 2 before anything is read: the
inputs named below do not even exist. A write that fails after the work leaves no output, no
temporary file and no folder made for it. The transport cache folder and the memory bound are
checked up front too.
"""

import json

import numpy as np
import pytest

from sparselight.cli import main

SMALL = ["--size", "24", "24", "--directions", "60", "--spp", "1"]


@pytest.fixture(autouse=True)
def cache_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("SPARSELIGHT_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


def _files(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if "cache" not in p.parts)


def _fails(capsys, tmp_path, *argv):
    """Run ``argv``: it must exit 2 with one error line and write nothing; returns the line."""
    before = _files(tmp_path)
    code = main([str(a) for a in argv])
    _, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("sparselight: error: "), err
    assert _files(tmp_path) == before
    return lines[0]


def _bad_outputs(t):
    """(argv, what the error says) per command with outputs; every input named is missing."""
    (t / "a_file").write_text("a regular file")
    (t / "folder.exr").mkdir()
    photo, light, objects, points = t / "no.exr", t / "no.json", t / "no_objects.json", t / "no_points.json"
    return [
        (["recover", "teacup", photo, "--out", t / "light.json", "--render", t / "rec.tiff"], "--render"),
        (["recover", "teacup", photo, "--out", t / "light.txt"], "use .json"),
        (["recover", "teacup", photo, "--out", t / "a_file" / "light.json"], "is not a folder"),
        (["render", "teacup", "--lighting", light, "--out", t / "transfer.tiff"], "use .exr, .png, .npy"),
        (["render", "teacup", "--lighting", light, "--out", t / "folder.exr"], "is a folder"),
        (["synth", "teacup", "--envmap", "interior", "--out", t / "img.jpg"], "cannot write .jpg"),
        (["synth", "teacup", "--envmap", "interior", "--out", t / "img"], "without an extension"),
        (
            [
                "insert",
                "teacup",
                photo,
                "--lighting",
                light,
                "--objects",
                objects,
                "--out",
                t / "c.exr",
                "--alpha",
                t / "a.png",
            ],
            "as .exr or .npy",
        ),
        (
            [
                "insert",
                "teacup",
                photo,
                "--lighting",
                light,
                "--objects",
                objects,
                "--out",
                t / "c.exr",
                "--alpha",
                t / "c.exr",
            ],
            "the same path as --out",
        ),
        (["insert", "teacup", photo, "--lighting", light, "--objects", objects, "--out", t / "c.bmp"], "--out"),
        (["envmap", light, "--out", t / "env.png"], "use .exr"),
        (["register", "chair1", points, "--out", t / "camera.txt"], "use .json"),
        (["scene", "couch", "--export", t / "a_file"], "exists and is not a folder"),
        (["scene", "couch", "--export", t / "a_file" / "sub"], "is not a folder"),
    ]


def test_every_bad_output_path_is_refused_before_any_work(tmp_path, capsys):
    for argv, says in _bad_outputs(tmp_path):
        line = _fails(capsys, tmp_path, *argv)
        assert says in line, (argv, line)
        assert "no.exr" not in line and "no.json" not in line  # the inputs were never looked at


def test_recover_writes_both_outputs_or_neither(tmp_path, capsys, monkeypatch):
    """The render fails to write (a full disk) after the lighting file's turn: neither is left,
    nor the folders made for them; with a working disk both are written."""
    import sparselight.io as io

    img = tmp_path / "img.exr"
    assert main(["synth", "teacup", "--envmap", "interior", "--out", str(img), "--quiet", *SMALL]) == 0
    light, rec = tmp_path / "new" / "deep" / "light.json", tmp_path / "new" / "rec.exr"

    def full_disk(path, image):
        raise OSError(28, "No space left on device", str(path))

    with monkeypatch.context() as m:
        m.setattr(io, "write_exr", full_disk)
        assert "No space left on device" in _fails(
            capsys,
            tmp_path,
            "recover",
            "teacup",
            img,
            "--method",
            "sh",
            "--out",
            light,
            "--render",
            rec,
            "--quiet",
            *SMALL,
        )
    assert not (tmp_path / "new").exists()
    assert (
        main(
            [
                "recover",
                "teacup",
                str(img),
                "--method",
                "sh",
                "--out",
                str(light),
                "--render",
                str(rec),
                "--quiet",
                *SMALL,
            ]
        )
        == 0
    )
    assert json.loads(light.read_text())["format"] == "sparselight.lighting/1" and rec.is_file()
    assert _files(tmp_path / "new") == ["deep", "deep/light.json", "rec.exr"]  # no temporary file left


def test_scene_export_writes_every_file_or_none(tmp_path, capsys, monkeypatch):
    import sparselight.io as io

    out = tmp_path / "couch"
    calls = []
    real = io.atomic_write

    def fails_second(path, write):
        calls.append(path)
        if len(calls) == 2:
            raise OSError(28, "No space left on device", str(path))
        return real(path, write)

    with monkeypatch.context() as m:
        m.setattr(io, "atomic_write", fails_second)
        assert "No space left" in _fails(capsys, tmp_path, "scene", "couch", "--export", out)
    assert len(calls) == 2 and not out.exists()
    out.mkdir()
    (out / "notes.txt").write_text("kept")
    assert main(["scene", "couch", "--export", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["exported"] == str(out / "scene.json")
    assert "notes.txt" in _files(out) and "scene.json" in _files(out) and any(f.endswith(".ply") for f in _files(out))
    assert not [f for f in _files(tmp_path) if ".part" in f]


def test_an_explicit_cache_dir_that_cannot_be_written_is_an_error(tmp_path, capsys, monkeypatch):
    (tmp_path / "a_file").write_text("a regular file")
    out = tmp_path / "img.exr"
    line = _fails(
        capsys,
        tmp_path,
        "synth",
        "teacup",
        "--envmap",
        "interior",
        "--out",
        out,
        "--cache-dir",
        tmp_path / "a_file" / "cache",
        *SMALL,
    )
    assert "--cache-dir" in line and "cannot write there (Not a directory)" in line
    # the default folder (here from $SPARSELIGHT_CACHE_DIR) only warns, and the run goes on uncached
    monkeypatch.setenv("SPARSELIGHT_CACHE_DIR", str(tmp_path / "a_file" / "cache"))
    assert main(["synth", "teacup", "--envmap", "interior", "--out", str(out), "--quiet", *SMALL]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("sparselight: warning: the transport cache folder")
    assert "continuing without caching" in err[0] and out.is_file()


def test_a_transport_too_large_for_memory_is_a_one_line_error(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("SPARSELIGHT_MAX_MEMORY", "64G")
    line = _fails(
        capsys,
        tmp_path,
        "synth",
        "teacup",
        "--envmap",
        "interior",
        "--out",
        tmp_path / "big.exr",
        "--size",
        "4096",
        "4096",
        "--directions",
        "4000",
    )
    assert "4096x4096, N=4000, spp=4 needs about" in line and "lower the image size (--size)" in line


def test_insert_writes_the_composite_and_alpha_together(tmp_path, capsys):
    img, light = tmp_path / "img.exr", tmp_path / "light.json"
    assert main(["synth", "teacup", "--envmap", "interior", "--out", str(img), "--quiet", *SMALL]) == 0
    assert main(["recover", "teacup", str(img), "--method", "sh", "--out", str(light), "--quiet", *SMALL]) == 0
    objects = tmp_path / "ball.json"
    objects.write_text(json.dumps({"objects": [{"builtin": "sphere", "translate": [0, 0, 0.03], "scale": 0.03}]}))
    comp, alpha = tmp_path / "out" / "comp.png", tmp_path / "out" / "alpha.npy"
    assert (
        main(
            [
                "insert",
                "teacup",
                str(img),
                "--lighting",
                str(light),
                "--objects",
                str(objects),
                "--out",
                str(comp),
                "--alpha",
                str(alpha),
                "--quiet",
                *SMALL[:3],  # insert renders without a transport: no --directions, no --spp
                "--quality",
                "draft",
            ]
        )
        == 0
    )
    assert comp.is_file() and np.load(alpha).shape == (24, 24)
    assert _files(tmp_path / "out") == ["alpha.npy", "comp.png"]
