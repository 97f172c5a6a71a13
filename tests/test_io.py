"""Image and probe files: EXR round trip, Radiance .hdr, validation, atomic writes."""

import numpy as np
import pytest

from sparselight.envmap import downsample_envmap, read_envmap, rotate_envmap
from sparselight.errors import InputError
from sparselight.io import atomic_write, read_exr, read_hdr, read_image, read_json, write_exr, write_image
from sparselight.sphere import equirect_solid_angle


def test_exr_round_trip_rgb_and_gray(tmp_path, rng):
    for img in (rng.random((6, 10, 3)).astype(np.float32), rng.random((6, 10)).astype(np.float32)):
        write_exr(tmp_path / "a.exr", img)
        assert np.array_equal(read_exr(tmp_path / "a.exr"), img)


def _write_rle_hdr(path, img):
    """Minimal independent RGBE writer (new-style RLE with only literal runs) for the test."""
    m = img.max(axis=2)
    e = np.where(m > 1e-32, np.floor(np.log2(np.maximum(m, 1e-32))) + 1, 0)
    mant = np.where(m[..., None] > 1e-32, img / np.exp2(e)[..., None] * 256, 0)
    rgbe = np.concatenate([np.clip(mant, 0, 255).astype(np.uint8), np.where(m > 1e-32, e + 128, 0).astype(np.uint8)[..., None]], 2)
    h, w = img.shape[:2]
    out = bytearray(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n" + f"-Y {h} +X {w}\n".encode())
    for row in rgbe:
        out += bytes([2, 2, w >> 8, w & 255])
        for c in range(4):
            for start in range(0, w, 128):
                chunk = row[start : start + 128, c]
                out += bytes([len(chunk)]) + chunk.tobytes()
    path.write_bytes(bytes(out))


def test_hdr_reader_decodes_rle(tmp_path, rng):
    img = (rng.random((4, 40, 3)) * 100).astype(np.float32)
    _write_rle_hdr(tmp_path / "a.hdr", img)
    got = read_hdr(tmp_path / "a.hdr")
    # RGBE shares one exponent per texel: each channel is exact to 1/256 of the texel's maximum
    assert np.all(np.abs(got - img) <= img.max(axis=2, keepdims=True) / 256 + 1e-6)


def test_shared_probes_read_if_present():
    from pathlib import Path

    probes = Path(__file__).resolve().parents[1] / ".." / "shared" / "probes"
    files = sorted(probes.glob("*.exr")) + sorted(probes.glob("*.hdr"))
    if not files:
        pytest.skip("../shared/probes is not there")
    for f in files:
        env = read_envmap(f)
        assert env.shape == (512, 1024, 3) and env.min() >= 0 and np.isfinite(env).all()


@pytest.mark.parametrize("bad, match", [(np.nan, "NaN"), (np.inf, "infinite"), (-5.0, "negative")])
def test_bad_radiance_is_rejected_with_the_file_name(tmp_path, bad, match):
    img = np.ones((4, 8, 3), np.float32)
    img[1, 2, 0] = bad
    write_exr(tmp_path / "bad.exr", img)
    with pytest.raises(InputError, match=f"bad.exr.*{match}"):
        read_image(tmp_path / "bad.exr")


def test_missing_and_broken_files(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_image(tmp_path / "nope.exr")
    (tmp_path / "broken.exr").write_bytes(b"not an exr")
    with pytest.raises(InputError, match="broken.exr"):
        read_image(tmp_path / "broken.exr")
    (tmp_path / "x.tiff").write_bytes(b"")
    with pytest.raises(InputError, match="unsupported"):
        read_image(tmp_path / "x.tiff")


def test_read_json_errors_are_one_line_and_name_the_file(tmp_path):
    good = tmp_path / "ok.json"
    good.write_text('{"a": [1, 2]}')
    assert read_json(good, "scene file") == {"a": [1, 2]}
    broken = tmp_path / "broken.json"
    broken.write_text('{"a": 1,\n "b": }')
    not_text = tmp_path / "binary.json"
    not_text.write_bytes(b"\xff\xfe\x00{")
    cases = [
        (tmp_path / "none.json", "none.json: scene file not found$"),
        (broken, "broken.json: scene file is not valid JSON \\(Expecting value at line 2, column 7\\)$"),
        (not_text, "binary.json: scene file is not valid JSON \\(not UTF-8 text\\)$"),
        (tmp_path, "cannot read scene file: "),
    ]
    for path, match in cases:
        with pytest.raises(InputError, match=match) as info:
            read_json(path, "scene file")
        assert "\n" not in str(info.value)


def _png16(path, pixels):
    """A 16-bit-per-channel PNG of ``pixels`` (H, W, C) uint16, written by hand (Pillow cannot)."""
    import struct
    import zlib

    h, w, c = pixels.shape
    rows = b"".join(b"\x00" + row.astype(">u2").tobytes() for row in pixels)

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 16, {1: 0, 2: 4, 3: 2, 4: 6}[c], 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))


def test_16_bit_png_gray_is_read_exactly_colour_and_alpha_refused(tmp_path):
    gray = np.arange(0, 65536, 1024, dtype=np.uint16).reshape(8, 8, 1)
    _png16(tmp_path / "g16.png", gray)
    np.testing.assert_allclose(read_image(tmp_path / "g16.png", srgb=False), gray[..., 0] / 65535.0, rtol=0, atol=1e-7)
    for channels, mode in ((2, "LA"), (3, "RGB"), (4, "RGBA")):
        path = tmp_path / f"c{channels}.png"
        _png16(path, np.full((4, 4, channels), 40000, dtype=np.uint16))
        with pytest.raises(InputError, match=f"c{channels}.png: 16-bit {mode} PNG"):
            read_image(path)


def test_envmap_must_be_2_to_1(tmp_path):
    write_exr(tmp_path / "sq.exr", np.ones((8, 8, 3), np.float32))
    with pytest.raises(InputError, match="twice as wide"):
        read_envmap(tmp_path / "sq.exr")


def test_png_is_srgb_decoded(tmp_path):
    img = np.array([[0.0, 0.2140, 1.0]], np.float32)  # linear 0.214 ≈ sRGB 0.5
    write_image(tmp_path / "a.png", img)
    back = read_image(tmp_path / "a.png")
    assert np.allclose(back, img, atol=0.005)


def test_atomic_write_leaves_nothing_on_failure(tmp_path):
    def boom(tmp):
        tmp.write_bytes(b"partial")
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError):
        atomic_write(tmp_path / "out.exr", boom)
    assert list(tmp_path.iterdir()) == []


def test_rotate_envmap_whole_and_fractional_texels(rng):
    env = rng.random((8, 16, 3)).astype(np.float32)
    assert np.array_equal(rotate_envmap(env, 360 / 16 * 3), np.roll(env, 3, axis=1))
    half = rotate_envmap(env, 360 / 32)
    assert np.allclose(half.sum(), env.sum(), rtol=1e-6)
    assert np.allclose(rotate_envmap(env, 360), env)


def test_downsample_preserves_power(rng):
    env = rng.random((32, 64, 3)).astype(np.float32)
    small = downsample_envmap(env, 4)
    p = lambda e: (e * equirect_solid_angle(e.shape[1], e.shape[0])[:, None, None]).sum((0, 1))
    assert np.allclose(p(small), p(env), rtol=1e-5)
