"""Image and probe files: EXR round trip, Radiance .hdr, validation, atomic writes.

Photographs (PNG, JPEG, TIFF, HDR) are written by other libraries or by hand and read with `read_image`:
see the second half.
"""

import numpy as np
import pytest

from sparselight.envmap import downsample_envmap, read_envmap, rotate_envmap
from sparselight.errors import InputError
from sparselight.io import (
    atomic_write,
    read_exr,
    read_hdr,
    read_image,
    read_json,
    srgb_to_linear,
    write_exr,
    write_image,
)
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
    rgbe = np.concatenate(
        [np.clip(mant, 0, 255).astype(np.uint8), np.where(m > 1e-32, e + 128, 0).astype(np.uint8)[..., None]], 2
    )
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
    (tmp_path / "x.bmp").write_bytes(b"BM")
    with pytest.raises(InputError, match="x.bmp: unsupported image type .bmp"):
        read_image(tmp_path / "x.bmp")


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

    def power(e):
        return (e * equirect_solid_angle(e.shape[1], e.shape[0])[:, None, None]).sum((0, 1))

    assert np.allclose(power(small), power(env), rtol=1e-5)


# -- photographs, written by other libraries (or by hand) and read with read_image -------------------------
#
# Writers: Pillow (8-bit PNG of every colour type, 16-bit gray PNG, JPEG, TIFF), tifffile (TIFF),
# imagecodecs' libjpeg (plain-ink CMYK JPEG) and RGBE codec (.hdr), and `_png16` below, a PNG encoder
# written from the specification, for the 16-bit colour PNG that Pillow cannot write.


def _png16(path, pixels):
    """A 16-bit PNG of ``pixels`` (H, W, C) uint16, C = 1..4, filtered row by row with None, Sub and Up.

    PNG 3rd ed., Sec. 7 and 9: big-endian samples; filter byte 1 (Sub) stores x − a, the byte one
    pixel (2C bytes) to the left; 2 (Up) stores x − b, the byte above; both modulo 256.
    """
    import struct
    import zlib

    h, w, c = pixels.shape
    raw = pixels.astype(">u2").view(np.uint8).reshape(h, w * c * 2)
    bpp = 2 * c
    rows = []
    for y in range(h):
        kind = y % 3
        x = raw[y].astype(np.int16)
        if kind == 1:
            x[bpp:] -= raw[y, :-bpp]
        elif kind == 2 and y > 0:
            x -= raw[y - 1]
        rows.append(bytes([kind if (kind != 2 or y > 0) else 0]) + (x % 256).astype(np.uint8).tobytes())

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 16, {1: 0, 2: 4, 3: 2, 4: 6}[c], 0, 0, 0)
    idat = zlib.compress(b"".join(rows))
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def _srgb_decode64(v):
    """The sRGB decoding in float64, for comparing with the float32 reader (IEC 61966-2-1)."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_16_bit_png_of_every_colour_type_is_read_exactly(tmp_path, rng, channels):
    codes = rng.integers(0, 65536, size=(7, 9, channels), dtype=np.uint16)
    codes[0, 0] = 0
    codes[-1, -1] = 65535
    path = tmp_path / f"c{channels}.png"
    _png16(path, codes)
    colour = codes[..., 0] if channels <= 2 else codes[..., :3]  # gray+alpha and RGBA: alpha dropped
    linear = read_image(path, srgb=False)
    assert linear.dtype == np.float32 and linear.shape == colour.shape
    assert np.array_equal(linear, colour.astype(np.float32) / np.float32(65535))
    np.testing.assert_allclose(read_image(path), _srgb_decode64(colour / 65535.0), rtol=1e-6, atol=1e-9)


def test_16_bit_gray_png_written_by_pillow(tmp_path, rng):
    from PIL import Image

    codes = rng.integers(0, 65536, size=(5, 11), dtype=np.uint16)
    Image.fromarray(codes).save(tmp_path / "g16.png")
    assert np.array_equal(read_image(tmp_path / "g16.png", srgb=False), codes / np.float32(65535))


@pytest.mark.parametrize("mode", ["1", "L", "LA", "RGB", "RGBA", "P", "P+tRNS"])
def test_8_bit_png_written_by_pillow_matches_pillows_own_rgb(tmp_path, rng, mode):
    from PIL import Image

    rgba = Image.frombytes("RGBA", (12, 6), rng.integers(0, 256, size=(6, 12, 4), dtype=np.uint8).tobytes())
    if mode.startswith("P"):
        im = rgba.convert("RGB").quantize(16)
        im.save(tmp_path / "a.png", **({"transparency": 3} if mode == "P+tRNS" else {}))
        expected = np.asarray(im.convert("RGB"))  # the palette's colours, not the indices
    else:
        im = rgba.convert(mode)
        im.save(tmp_path / "a.png")
        expected = np.asarray(im.convert("L" if mode in ("1", "L", "LA") else "RGB"))
    got = read_image(tmp_path / "a.png", srgb=False)
    assert np.array_equal(got, expected / np.float32(255))
    assert np.array_equal(read_image(tmp_path / "a.png"), srgb_to_linear(expected / np.float32(255)))


def _smooth_rgb(h=32, w=48):
    """A smooth 8-bit RGB image, which JPEG keeps to a few codes."""
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    return np.stack([40 + 180 * x, 30 + 200 * y, 120 + 100 * np.sin(3 * x + 2 * y)], axis=-1).round().astype(np.uint8)


def test_gray_and_rgb_jpeg_match_an_independent_decoder(tmp_path):
    import imagecodecs
    from PIL import Image

    rgb = _smooth_rgb()
    for name, im in (("rgb.jpg", Image.fromarray(rgb)), ("gray.jpg", Image.fromarray(rgb).convert("L"))):
        im.save(tmp_path / name, quality=90)
        theirs = imagecodecs.jpeg8_decode((tmp_path / name).read_bytes()).astype(np.int64)
        ours = read_image(tmp_path / name, srgb=False) * 255
        assert ours.shape == theirs.shape and np.abs(ours - theirs).max() <= 1 + 1e-3  # IDCT rounding


def _cmyk_to_rgb(cmyk):
    """Naive CMYK (ink amounts, 0–255) to RGB codes: R = (1 − C)(1 − K) etc."""
    c = np.asarray(cmyk, dtype=np.float64) / 255
    return 255 * (1 - c[..., :3]) * (1 - c[..., 3:])


def test_adobe_cmyk_jpeg_is_converted_to_rgb_not_read_inverted(tmp_path):
    import imagecodecs
    from PIL import Image

    rgb = _smooth_rgb()
    k = np.linspace(0, 90, rgb.shape[1]).round().astype(np.uint8)[None, :].repeat(rgb.shape[0], 0)
    cmyk = np.concatenate([255 - rgb, k[..., None]], axis=-1)  # ink amounts, with some black ink
    Image.frombytes("CMYK", (rgb.shape[1], rgb.shape[0]), cmyk.tobytes()).save(tmp_path / "adobe.jpg", quality=95)
    path = tmp_path / "adobe.jpg"
    with Image.open(path) as im:
        assert im.mode == "CMYK" and "adobe" in im.info  # Pillow writes Adobe's inverted polarity
        pillow_rgb = np.asarray(im.convert("RGB"))
    got = read_image(path, srgb=False) * 255
    assert np.allclose(got, pillow_rgb, atol=1e-3)
    # An independent decoder's stored values, which are Adobe-inverted ink amounts:
    stored = imagecodecs.jpeg8_decode(path.read_bytes())
    assert np.abs(got - _cmyk_to_rgb(255 - stored.astype(np.int64))).max() <= 1.5
    # And the colours meant: within JPEG's loss of the image before it was written.
    expected = _cmyk_to_rgb(cmyk)
    assert np.abs(got - expected).mean() < 1.5 and np.abs(got - expected).max() < 12


def _strip_jpeg_segment(data, marker):
    """The JPEG ``data`` without its segments of the given marker (e.g. 0xEE, APP14 "Adobe")."""
    out, pos = bytearray(data[:2]), 2  # SOI
    while data[pos] == 0xFF and data[pos + 1] != 0xDA:  # up to the start of scan
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if data[pos + 1] != marker:
            out += data[pos : pos + 2 + length]
        pos += 2 + length
    return bytes(out + data[pos:])


def test_plain_cmyk_jpeg_without_adobe_segment_is_not_inverted(tmp_path):
    import imagecodecs
    from PIL import Image

    rgb = _smooth_rgb()
    cmyk = np.concatenate([255 - rgb, np.full(rgb.shape[:2] + (1,), 40, np.uint8)], axis=-1)
    data = imagecodecs.jpeg8_encode(cmyk, level=95, colorspace="CMYK", outcolorspace="CMYK")  # plain ink amounts
    path = tmp_path / "plain.jpg"
    path.write_bytes(_strip_jpeg_segment(data, 0xEE))
    with Image.open(path) as im:
        assert im.mode == "CMYK" and "adobe" not in im.info
    got = read_image(path, srgb=False) * 255
    stored = imagecodecs.jpeg8_decode(path.read_bytes()).astype(np.int64)
    assert np.abs(got - _cmyk_to_rgb(stored)).max() <= 1.5
    assert np.abs(got - _cmyk_to_rgb(cmyk)).mean() < 1.5


def _exif(orientation):
    from PIL import Image

    exif = Image.Exif()
    exif[0x0112] = orientation
    return exif


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_exif_orientation_identity_is_read_others_are_refused_in_one_line(tmp_path, ext):
    from PIL import Image

    rgb = _smooth_rgb(8, 12)
    Image.fromarray(rgb).save(tmp_path / f"upright{ext}", exif=_exif(1))
    assert read_image(tmp_path / f"upright{ext}").shape == (8, 12, 3)
    for orientation, shown in ((6, "rotated 90° clockwise"), (3, "rotated 180°"), (2, "mirrored left-right")):
        path = tmp_path / f"turned{orientation}{ext}"
        Image.fromarray(rgb).save(path, exif=_exif(orientation))
        with pytest.raises(
            InputError,
            match=f"turned{orientation}{ext}: its orientation tag \\({orientation}\\) asks to show the pixels {shown}",
        ) as info:
            read_image(path)
        assert "\n" not in str(info.value)


def test_tiff_orientation_tag_is_refused(tmp_path):
    import tifffile

    tifffile.imwrite(tmp_path / "o.tif", np.zeros((4, 6), np.uint8), extratags=[(274, "H", 1, 8, True)])
    with pytest.raises(InputError, match="o.tif: its orientation tag \\(8\\) asks .* 90° counter-clockwise"):
        read_image(tmp_path / "o.tif")


def test_float_and_16_bit_tiff_are_read_exactly(tmp_path, rng):
    import tifffile
    from PIL import Image

    hdr = (rng.random((6, 10, 3)) * 50).astype(np.float32)
    tifffile.imwrite(tmp_path / "f.tif", hdr, photometric="rgb", compression="zlib")
    gray_f = rng.random((6, 10)).astype(np.float32)
    Image.fromarray(gray_f, "F").save(tmp_path / "gf.tif")  # Pillow's float TIFF
    u16 = rng.integers(0, 65536, size=(6, 10, 3), dtype=np.uint16)
    tifffile.imwrite(tmp_path / "u16.tif", u16, photometric="rgb")
    planes = np.moveaxis(u16, -1, 0)  # (3, H, W): one plane per sample
    tifffile.imwrite(
        tmp_path / "u16p.tif", planes, photometric="rgb", planarconfig="separate", compression="zlib", predictor=True
    )
    g16 = rng.integers(0, 65536, size=(6, 10), dtype=np.uint16)
    Image.fromarray(g16).save(tmp_path / "g16.tif")  # Pillow's 16-bit gray TIFF
    u8 = rng.integers(0, 256, size=(6, 10, 4), dtype=np.uint8)
    Image.fromarray(u8, "RGBA").save(tmp_path / "u8.tif")

    for srgb in (True, False):  # float TIFF is linear either way
        assert np.array_equal(read_image(tmp_path / "f.tif", srgb=srgb), hdr)
        assert np.array_equal(read_image(tmp_path / "gf.tif", srgb=srgb), gray_f)
    for name in ("u16.tif", "u16p.tif"):
        assert np.array_equal(read_image(tmp_path / name, srgb=False), u16 / np.float32(65535))
    np.testing.assert_allclose(read_image(tmp_path / "u16.tif"), _srgb_decode64(u16 / 65535.0), rtol=1e-6, atol=1e-9)
    assert np.array_equal(read_image(tmp_path / "g16.tif", srgb=False), g16 / np.float32(65535))
    assert np.array_equal(read_image(tmp_path / "u8.tif", srgb=False), u8[..., :3] / np.float32(255))


def test_palette_and_min_is_white_tiff_are_converted(tmp_path, rng):
    import tifffile
    from PIL import Image

    im = Image.fromarray(rng.integers(0, 256, size=(5, 7, 3), dtype=np.uint8)).quantize(12)
    im.save(tmp_path / "pal8.tif")  # Pillow writes its 8-bit palette as c·256
    assert np.array_equal(
        read_image(tmp_path / "pal8.tif", srgb=False), np.asarray(im.convert("RGB")) / np.float32(255)
    )
    cmap = rng.integers(0, 65536, size=(3, 256), dtype=np.uint16)
    index = rng.integers(0, 256, size=(5, 7), dtype=np.uint8)
    tifffile.imwrite(tmp_path / "pal16.tif", index, photometric="palette", colormap=cmap)
    expected = cmap[:, index].transpose(1, 2, 0) / np.float32(65535)
    assert np.array_equal(read_image(tmp_path / "pal16.tif", srgb=False), expected)
    white0 = rng.integers(0, 65536, size=(5, 7), dtype=np.uint16)
    tifffile.imwrite(tmp_path / "w.tif", white0, photometric="miniswhite")
    assert np.array_equal(read_image(tmp_path / "w.tif", srgb=False), (65535 - white0) / np.float32(65535))


def test_unsupported_tiff_kinds_are_refused_in_one_line(tmp_path):
    import tifffile

    tifffile.imwrite(tmp_path / "cmyk.tif", np.zeros((4, 6, 4), np.uint8), photometric="separated")
    tifffile.imwrite(tmp_path / "signed.tif", np.zeros((4, 6), np.int16))
    for name, match in (("cmyk.tif", "SEPARATED TIFF is not supported"), ("signed.tif", "int16 samples")):
        with pytest.raises(InputError, match=f"{name}: {match}") as info:
            read_image(tmp_path / name)
        assert "\n" not in str(info.value)


def test_hdr_written_by_imagecodecs_decodes_to_radiance_values(tmp_path, rng):
    import imagecodecs

    img = (rng.random((5, 40, 3)) ** 3 * 200).astype(np.float32)
    img[0, 0] = 0
    (tmp_path / "rle.hdr").write_bytes(imagecodecs.rgbe_encode(img))  # run-length encoded scanlines
    # The RGBE bytes any writer stores (Ward, Graphics Gems II, "Real pixels"): v = max channel =
    # f · 2^e with f in [0.5, 1); mantissas floor(channel · 256 f / v), exponent e + 128; 0 for black.
    v = img.max(axis=2).astype(np.float64)
    f, e = np.frexp(v)
    mant = np.where(v[..., None] > 1e-32, np.floor(img * (f * 256 / np.where(v > 0, v, 1))[..., None]), 0)
    expo = np.where(v > 1e-32, e + 128, 0)[..., None].astype(np.float64)
    theirs = imagecodecs.rgbe_decode((tmp_path / "rle.hdr").read_bytes())  # m · 2^(e − 136), no half step
    assert np.array_equal(theirs, np.where(expo > 0, mant * np.exp2(expo - 136), 0).astype(np.float32))
    # Radiance's own decoding (color.c, colr_color) takes the middle of the step: (m + 1/2) · 2^(e − 136).
    expected = np.where(expo > 0, (mant + 0.5) * np.exp2(expo - 136), 0.0).astype(np.float32)
    assert np.array_equal(read_image(tmp_path / "rle.hdr"), expected)
    rgbe = np.concatenate([mant, expo], axis=2).astype(np.uint8)
    (tmp_path / "flat.hdr").write_bytes(b"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y 5 +X 40\n" + rgbe.tobytes())
    assert np.array_equal(read_image(tmp_path / "flat.hdr"), expected)


def test_broken_and_mislabelled_photos_are_one_line_errors_naming_the_file(tmp_path):
    from PIL import Image

    Image.fromarray(_smooth_rgb(8, 8)).save(tmp_path / "good.png")
    Image.fromarray(_smooth_rgb(8, 8)).save(tmp_path / "good.jpg")
    png, jpg = (tmp_path / "good.png").read_bytes(), (tmp_path / "good.jpg").read_bytes()
    cases = {
        "cut.png": (png[: len(png) // 2], "cut.png: cannot read PNG"),
        "noise.png": (b"\x00" * 100, "noise.png: not a PNG file"),
        "cut.jpg": (jpg[: len(jpg) // 2], "cut.jpg: cannot read JPEG"),
        "png.jpg": (png, "png.jpg: not a JPEG file \\(it holds PNG\\)"),
        "noise.tif": (b"II*\x00garbage", "noise.tif: the TIFF holds no image"),
        "empty.tiff": (b"", "empty.tiff: cannot read TIFF"),
    }
    for name, (data, match) in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(InputError, match=match) as info:
            read_image(tmp_path / name)
        assert "\n" not in str(info.value), name


def test_write_image_16_bit_png_round_trips(tmp_path, rng):
    from PIL import Image

    img = rng.random((6, 9, 3)).astype(np.float32)
    for srgb in (True, False):
        write_image(tmp_path / "a.png", img, bits=16, srgb=srgb)
        back = read_image(tmp_path / "a.png", srgb=srgb)
        assert np.abs(back - img).max() < (2e-5 if srgb else 1e-5)  # half a 16-bit step (sRGB: × its slope)
    write_image(tmp_path / "g.png", img[..., 0], bits=16, srgb=False)
    with Image.open(tmp_path / "g.png") as im:  # another reader sees the same 16-bit codes
        assert np.array_equal(np.asarray(im), np.rint(img[..., 0] * 65535).astype(np.uint16))
    with pytest.raises(ValueError, match="bits must be 8 or 16"):
        write_image(tmp_path / "b.png", img, bits=12)


# -- 16-bit photos: clipping thresholds as fractions of full scale, and `recover` --------------------------


def test_16_bit_photo_excludes_pixels_at_the_scaled_thresholds(box_transport, tmp_path, rng):
    from sparselight.photo import prepare_photo

    T = box_transport
    h, w = T.image_shape
    codes = rng.integers(3000, 60000, size=(h, w, 3), dtype=np.uint16)
    geo = T.pixel_index
    pick = rng.permutation(len(geo))
    sat, dark, edge = geo[pick[:30]], geo[pick[30:45]], geo[pick[45:55]]
    flat = codes.reshape(-1, 3)
    flat[sat, 1] = 65278  # 254·257: saturated
    flat[dark] = [514, 3, 0]  # every channel ≤ 2·257: dark
    flat[edge[:5], 0] = 65277  # one code below: kept
    flat[edge[5:]] = [515, 0, 0]  # one code above: kept
    _png16(tmp_path / "p16.png", codes)
    expected = {"mask": 0, "saturated": 30, "dark": 15, "albedo": 0}
    for image, eight_bit in (
        (read_image(tmp_path / "p16.png"), None),
        (codes, None),
        (read_image(tmp_path / "p16.png", srgb=False), None),
        (read_image(tmp_path / "p16.png", srgb=False), "linear"),
    ):  # as `recover --linear`
        prep = prepare_photo(T, image, eight_bit=eight_bit)
        assert prep.excluded == expected
        assert set(T.pixel_index[np.setdiff1d(np.arange(T.n_pixels), prep.rows)]) == set(sat) | set(dark)
    # A 16-bit file of 8-bit content (codes 257·k) loses exactly what its 8-bit twin loses.
    from PIL import Image

    eight = (codes // 257).astype(np.uint8)
    eight.reshape(-1, 3)[geo[:9]] = [255, 254, 10]
    eight.reshape(-1, 3)[geo[9:20]] = [2, 2, 1]
    Image.fromarray(eight).save(tmp_path / "p8.png")
    _png16(tmp_path / "p8as16.png", eight.astype(np.uint16) * 257)
    assert prepare_photo(T, tmp_path / "p8.png").excluded == prepare_photo(T, tmp_path / "p8as16.png").excluded
    # A float render is on neither grid: nothing is excluded.
    assert prepare_photo(T, read_image(tmp_path / "p16.png") * np.float32(1.001)).n_excluded == 0


def test_a_16_bit_mask_counts_every_nonzero_code(tmp_path, rng):
    from sparselight.photo import load_mask

    mask = rng.random((6, 8)) < 0.3
    codes = np.zeros((6, 8, 4), np.uint16)
    codes[..., 1] = np.where(mask, 1, 0)  # code 1 of 65535: nonzero, though its high byte is 0
    codes[..., 3] = 65535 * (~mask)  # alpha is not used
    _png16(tmp_path / "m16.png", codes)
    assert np.array_equal(load_mask(tmp_path / "m16.png", (6, 8)), mask)


def test_recover_accepts_a_16_bit_linear_png(tmp_path, capsys, monkeypatch):
    import json

    from sparselight.cli import main

    monkeypatch.setenv("SPARSELIGHT_CACHE_DIR", str(tmp_path / "cache"))
    small = ["--size", "32", "32", "--directions", "120", "--spp", "1"]
    assert (
        main(
            ["synth", "teacup", "--envmap", "pedestrian_overpass", "--out", str(tmp_path / "t.exr"), "--quiet", *small]
        )
        == 0
    )
    capsys.readouterr()
    truth = read_image(tmp_path / "t.exr")
    scale = 0.9 / truth.max()  # exposed so that nothing clips
    _png16(tmp_path / "t.png", np.rint(truth * scale * 65535).astype(np.uint16))
    light = tmp_path / "light.json"
    code = main(
        [
            "recover",
            "teacup",
            str(tmp_path / "t.png"),
            "--linear",
            "--method",
            "sh",
            "--out",
            str(light),
            "--json",
            *small,
        ]
    )
    summary = json.loads(capsys.readouterr().out)
    assert code == 0 and summary["excluded"]["saturated"] == 0
    # The 16-bit quantisation costs nothing measurable: the fit is as good as on the float image.
    assert (
        main(
            [
                "recover",
                "teacup",
                str(tmp_path / "t.exr"),
                "--method",
                "sh",
                "--out",
                str(tmp_path / "l2.json"),
                "--json",
                *small,
            ]
        )
        == 0
    )
    reference = json.loads(capsys.readouterr().out)
    assert summary["rms255"] == pytest.approx(reference["rms255"], rel=0.01, abs=0.01)
