"""Files: images (EXR, Radiance .hdr, PNG, JPEG, TIFF), JSON documents, atomic writes.

`read_image` is the one image reader: EXR and .hdr are linear, float TIFF too; the integer codes of
8- and 16-bit PNG, JPEG and TIFF are scaled by their full scale and sRGB-decoded unless told they
are linear (`read_depth` reads depth maps instead, as stored). It returns float32 linear radiance,
(H, W) for one channel or (H, W, 3) for RGB, and rejects unreadable files and NaN, infinite and
negative values with an `InputError` naming the file; `read_json` gives the same one-line errors
for the JSON files (scene, lighting, camera, points, objects).
"""

import hashlib
import json
import os
import struct
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = [
    "atomic_write",
    "file_sha256",
    "read_json",
    "write_json",
    "read_image",
    "read_image_codes",
    "read_depth",
    "PHOTO_EXTENSIONS",
    "write_image",
    "read_exr",
    "write_exr",
    "read_hdr",
    "srgb_to_linear",
    "linear_to_srgb",
]

# OpenEXR DWA compression leaves tiny negative values in dark texels of some probes
# (shared/probes/README.md: interior.exr). Values above −1e-3 × the image maximum are taken as
# compression noise and clamped to 0; anything more negative is bad input.
_NEGATIVE_TOLERANCE = 1e-3


def atomic_write(path, write):
    """Write a file so that it appears complete or not at all.

    ``write(tmp)`` receives the `Path` of a temporary file in the target's folder and fills it; on
    success that file is renamed over ``path`` (`os.replace`, atomic on POSIX), on failure removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    try:
        write(Path(tmp))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp creates 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def file_sha256(path):
    """SHA-256 of a file's bytes, hex, read in 4 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    return h.hexdigest()


def read_json(path, what):
    """The JSON document in ``path``, or an `InputError` "PATH: <what> not found / is not valid JSON (...)".

    ``what`` names the kind of file in the message, e.g. "scene file". The document's structure is
    the caller's to check.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: {what} not found") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: {what} is not valid JSON (not UTF-8 text)") from None
    except OSError as exc:
        raise InputError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(
            f"{path}: {what} is not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        ) from None


def write_json(path, data):
    """Write ``data`` as indented JSON, atomically (numpy scalars as floats); returns the `Path`."""
    text = json.dumps(data, indent=1, default=float)
    atomic_write(Path(path), lambda tmp: tmp.write_text(text))
    return Path(path)


def srgb_to_linear(v):
    """sRGB-encoded values in [0, 1] to linear (IEC 61966-2-1)."""
    v = np.asarray(v, dtype=np.float32)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(v):
    """Linear values (clipped to [0, 1]) to sRGB encoding (IEC 61966-2-1)."""
    v = np.clip(np.asarray(v, dtype=np.float32), 0.0, 1.0)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055).astype(np.float32)


def _validate(img, path):
    if img.size == 0:
        raise InputError(f"{path}: the image is empty")
    if not np.all(np.isfinite(img)):
        raise InputError(f"{path}: the image has NaN or infinite values ({int(np.sum(~np.isfinite(img)))} of them)")
    vmin, vmax = float(img.min()), float(img.max())
    if vmin < 0:
        if vmin < -_NEGATIVE_TOLERANCE * max(vmax, 0.0):
            raise InputError(f"{path}: the image has negative radiance (minimum {vmin:.4g})")
        img = np.maximum(img, 0.0)
    return img


def _exr_channels(path):
    """An OpenEXR file's channels as stored: {name: (H, W) or (H, W, k) array} (OpenEXR groups RGB, RGBA)."""
    import OpenEXR

    try:
        f = OpenEXR.File(str(path))
        return {name: ch.pixels for name, ch in f.channels().items()}
    except Exception as exc:  # OpenEXR raises RuntimeError and others on broken files
        raise InputError(f"{path}: cannot read EXR: {exc}") from None


def read_exr(path):
    """Read an OpenEXR image: (H, W) for a one-channel file, else (H, W, 3) RGB; float32, validated."""
    channels = _exr_channels(path)
    if "RGB" in channels or "RGBA" in channels:
        img = channels.get("RGB", channels.get("RGBA"))[..., :3]
    elif len(channels) == 1:
        img = next(iter(channels.values()))
    elif {"R", "G", "B"} <= set(channels):
        img = np.stack([channels[c] for c in "RGB"], axis=-1)
    else:
        raise InputError(f"{path}: EXR has no RGB or single channel (channels: {', '.join(channels)})")
    return _validate(np.ascontiguousarray(img, dtype=np.float32), path)


def write_exr(path, image):
    """Write (H, W) or (H, W, 3) linear radiance as a ZIP-compressed float32 EXR, atomically."""
    import OpenEXR

    img = np.ascontiguousarray(image, dtype=np.float32)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
        raise ValueError(f"image must have shape (H, W) or (H, W, 3); got {img.shape}")
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    channels = {"Y": img} if img.ndim == 2 else {"RGB": img}
    atomic_write(path, lambda tmp: OpenEXR.File(header, channels).write(str(tmp)))


def read_hdr(path):
    """Read a Radiance RGBE (.hdr) image, flat or run-length encoded: (H, W, 3) float32, validated."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror}") from None
    if not (data.startswith(b"#?RADIANCE") or data.startswith(b"#?RGBE")):
        raise InputError(f"{path}: not a Radiance .hdr file")
    pos = 0
    while True:  # header lines end with an empty line
        end = data.find(b"\n", pos)
        if end < 0:
            raise InputError(f"{path}: truncated .hdr header")
        line = data[pos:end].strip()
        pos = end + 1
        if line.startswith(b"FORMAT=") and line != b"FORMAT=32-bit_rle_rgbe":
            raise InputError(f"{path}: unsupported .hdr format {line[7:].decode(errors='replace')}")
        if not line:
            break
    end = data.find(b"\n", pos)
    size = data[pos:end].split()
    pos = end + 1
    if len(size) != 4 or size[0] != b"-Y" or size[2] != b"+X":
        raise InputError(f"{path}: unsupported .hdr orientation {b' '.join(size).decode(errors='replace')}")
    height, width = int(size[1]), int(size[3])
    buf = np.frombuffer(data, dtype=np.uint8, offset=pos)
    rgbe = np.empty((height, width, 4), dtype=np.uint8)
    i = 0
    try:
        for row in range(height):
            if (
                8 <= width < 32768
                and buf[i] == 2
                and buf[i + 1] == 2
                and (int(buf[i + 2]) << 8 | int(buf[i + 3])) == width
            ):
                i += 4
                for c in range(4):  # each channel run-length encoded separately
                    x = 0
                    while x < width:
                        count = int(buf[i])
                        if count > 128:
                            count -= 128
                            rgbe[row, x : x + count, c] = buf[i + 1]
                            i += 2
                        else:
                            rgbe[row, x : x + count, c] = buf[i + 1 : i + 1 + count]
                            i += 1 + count
                        x += count
            else:
                rgbe[row] = buf[i : i + 4 * width].reshape(width, 4)
                i += 4 * width
    except (IndexError, ValueError):
        raise InputError(f"{path}: truncated or corrupt .hdr pixel data") from None
    exponent = rgbe[..., 3].astype(np.int32)
    scale = np.where(exponent > 0, np.ldexp(1.0, exponent - 136), 0.0).astype(np.float32)
    img = (rgbe[..., :3].astype(np.float32) + np.where(exponent[..., None] > 0, 0.5, 0.0)) * scale[..., None]
    return _validate(img.astype(np.float32), path)


# -- photographs: PNG, JPEG, TIFF ------------------------------------------------------------------------
#
# Which library decodes what, and why (measured with Pillow 13, imagecodecs 2026.3, tifffile 2026.3):
# - PNG: imagecodecs' libpng decoder. It returns every colour type at its own bit depth: 16-bit gray,
#   gray+alpha, RGB and RGBA exactly, palettes expanded to RGB(A), 1/2/4-bit gray scaled to 0–255.
#   Pillow, and imageio's pillow plugin with it, hand a 16-bit colour or gray+alpha PNG back as its
#   high bytes only (uint8), which is why neither is used here.
# - JPEG: Pillow (libjpeg-turbo): gray, YCbCr, CMYK and YCCK, and the EXIF block.
# - TIFF: tifffile (with imagecodecs for its compressions), which reads 8/16-bit and float samples
#   exactly, contiguous or planar; the photometric interpretation is applied here.

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_EXIF_ORIENTATION = 0x0112  # tag 274, the same in EXIF and TIFF
# Orientation values other than 1 (row 0 at the top, column 0 at the left; TIFF 6.0, Sec. 8, tag
# Orientation; the same tag in EXIF 2.32), by how a viewer turns the stored pixels to show them.
_ORIENTATIONS = {
    2: "mirrored left-right",
    3: "rotated 180°",
    4: "mirrored top-bottom",
    5: "mirrored about the main diagonal",
    6: "rotated 90° clockwise",
    7: "mirrored about the anti-diagonal",
    8: "rotated 90° counter-clockwise",
}


def _one_line(exc):
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _check_orientation(path, orientation):
    """Refuse a photo whose Orientation tag asks a viewer to turn or mirror its pixels.

    The scene's camera (K, image size, pose) fits one pixel grid, and a file does not say whether
    the camera was calibrated on the stored pixels or on the turned ones (calibration tools differ).
    A 90° turn swaps width and height, which the size check would catch, but 180° and the mirrors
    keep the size, so a wrong guess would mirror the recovered light without a word; the user is
    asked to decide instead.
    """
    if isinstance(orientation, int) and orientation in _ORIENTATIONS:
        raise InputError(
            f"{path}: its orientation tag ({orientation}) asks to show the pixels {_ORIENTATIONS[orientation]}, "
            "and the scene's camera fits one pixel grid only: save the pixels in the orientation the camera "
            "was calibrated in, with orientation 1 (exiftool -n -Orientation=1 keeps the stored pixels)"
        )


def _exif_orientation(exif):
    """The Orientation value of a raw EXIF block (bytes, with or without the "Exif\\0\\0" prefix), or None."""
    from PIL import Image

    if not exif:
        return None
    parsed = Image.Exif()
    try:
        parsed.load(exif)
    except Exception:  # a malformed EXIF block: viewers ignore it and show the stored pixels; so do we
        return None
    return parsed.get(_EXIF_ORIENTATION)


def _png_exif(data):
    """The payload of a PNG's eXIf chunk, or None (chunks: length, type, data, CRC; PNG 3rd ed., Sec. 5.3)."""
    pos = len(_PNG_SIGNATURE)
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos : pos + 8])
        if kind == b"eXIf":
            return data[pos + 8 : pos + 8 + length]
        if kind == b"IEND":
            break
        pos += 12 + length
    return None


def _read_png(path):
    """A PNG's code values, (H, W) or (H, W, 3) uint8 or uint16 (alpha dropped), and their full scale."""
    import imagecodecs

    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(f"{path}: cannot read: {exc.strerror or exc}") from None
    if not data.startswith(_PNG_SIGNATURE):
        raise InputError(f"{path}: not a PNG file")
    _check_orientation(path, _exif_orientation(_png_exif(data)))
    try:
        codes = imagecodecs.png_decode(data)
    except Exception as exc:  # imagecodecs.PngError and others on broken files
        raise InputError(f"{path}: cannot read PNG: {_one_line(exc)}") from None
    if codes.ndim == 3 and codes.shape[2] in (2, 4):  # gray+alpha, RGBA: the alpha is not used
        codes = codes[..., :-1]
    if codes.ndim == 3 and codes.shape[2] == 1:
        codes = codes[..., 0]
    return codes, np.iinfo(codes.dtype).max


def _read_jpeg(path):
    """A JPEG's code values, (H, W) or (H, W, 3) uint8, and their full scale (255); CMYK made RGB.

    Pillow reads every CMYK JPEG with Adobe's polarity (stored values inverted, 0 = full ink), which
    Photoshop and other print tools write together with an Adobe APP14 segment. A CMYK JPEG without
    that segment stores plain ink amounts, so Pillow's values are inverted back before the
    conversion. Note that libjpeg writes the APP14 segment for CMYK whatever the polarity of the
    values given to it, so a plain-ink CMYK file from a program that does not follow Adobe's
    convention cannot be told apart, and is read inverted, as by every Adobe-convention reader.
    CMYK to RGB is Pillow's: R = (1 − C)(1 − K), G = (1 − M)(1 − K), B = (1 − Y)(1 − K) in 8-bit codes,
    without the file's ICC profile.
    """
    from PIL import Image, ImageChops

    try:
        with Image.open(path) as im:
            if im.format != "JPEG":
                raise InputError(f"{path}: not a JPEG file (it holds {im.format or 'an unknown format'})")
            _check_orientation(path, im.getexif().get(_EXIF_ORIENTATION))
            if im.mode not in ("L", "RGB", "CMYK"):
                raise InputError(f"{path}: unsupported JPEG mode {im.mode} (use gray, RGB or CMYK)")
            if im.mode == "CMYK":
                cmyk = im if "adobe" in im.info else ImageChops.invert(im)
                return np.asarray(cmyk.convert("RGB")), 255
            return np.asarray(im), 255
    except InputError:
        raise
    except Exception as exc:  # PIL.UnidentifiedImageError, OSError (truncated data) and others
        raise InputError(f"{path}: cannot read JPEG: {_one_line(exc)}") from None


def _read_tiff(path):
    """A TIFF's first image: code values and their full scale, or float samples and None.

    Gray (black or white is zero), RGB and palette images, contiguous or planar; further samples
    (alpha) are dropped; integer samples of b bits have full scale 2ᵇ − 1, float samples are linear.
    """
    import tifffile

    try:
        with tifffile.TiffFile(path) as tif:
            if not len(tif.pages):
                raise InputError(f"{path}: the TIFF holds no image")
            page = tif.pages[0]  # the first image; later ones (thumbnails, a stack) are not read
            _check_orientation(path, page.tags.valueof(_EXIF_ORIENTATION))
            photometric, axes, bits, colormap = page.photometric, page.axes, page.bitspersample, page.colormap
            kind = getattr(photometric, "name", f"photometric {photometric}")
            values = page.asarray()
    except InputError:
        raise
    except Exception as exc:  # tifffile.TiffFileError, ValueError for unknown compressions, and others
        raise InputError(f"{path}: cannot read TIFF: {_one_line(exc)}") from None
    if axes == "SYX":  # planar configuration 2: one plane per sample
        values = np.moveaxis(values, 0, -1)
    elif axes not in ("YX", "YXS"):
        raise InputError(f"{path}: a TIFF image must be 2-D with samples; got axes {axes} and shape {values.shape}")
    P = tifffile.PHOTOMETRIC
    colour = {P.MINISWHITE: 1, P.MINISBLACK: 1, P.RGB: 3, P.PALETTE: 1}.get(photometric)
    if colour is None or (values.ndim == 2 and colour == 3):
        raise InputError(f"{path}: {kind} TIFF is not supported (use gray, RGB or palette)")
    if values.ndim == 3:
        values = values[..., 0] if colour == 1 else values[..., :3]
    if values.dtype.kind == "f" and photometric != P.MINISWHITE:
        return values, None
    if values.dtype.kind not in "ub":
        raise InputError(
            f"{path}: {values.dtype} samples in a {kind} TIFF are not supported "
            "(use unsigned 8- or 16-bit integers or floats)"
        )
    if photometric == P.PALETTE:
        # Colormap entries are 16-bit (TIFF 6.0, Sec. 5). Pillow writes 8-bit colours as c·256, and some
        # old writers c itself (libtiff's tools take a map of entries < 256 as 8-bit): both are read as
        # the 8-bit colours they are.
        cmap = np.asarray(colormap, dtype=np.uint16)
        if np.all(cmap % 256 == 0):
            return (cmap // 256).astype(np.uint8)[:, values].transpose(1, 2, 0), 255
        if cmap.max() < 256:
            return cmap.astype(np.uint8)[:, values].transpose(1, 2, 0), 255
        return cmap[:, values].transpose(1, 2, 0), 65535
    full = 2 ** int(bits) - 1
    if photometric == P.MINISWHITE:
        values = full - values.astype(np.uint32 if bits > 16 else np.uint16)
    return values, full


_PHOTO_READERS = {".png": _read_png, ".jpg": _read_jpeg, ".jpeg": _read_jpeg, ".tif": _read_tiff, ".tiff": _read_tiff}
#: File extensions of the photographs that `read_image_codes` reads.
PHOTO_EXTENSIONS = tuple(_PHOTO_READERS)


def read_image_codes(path):
    """The stored values of a PNG, JPEG or TIFF photograph, as `read_image` reads them before scaling.

    Returns
    -------
    values : (H, W) or (H, W, 3) ndarray
        Integer code values (uint8 or uint16, also bool for a 1-bit TIFF), palettes expanded to
        RGB, CMYK made RGB, alpha dropped; or the float samples of a float TIFF.
    full_scale : int or None
        The code of full scale, 2ᵇ − 1 for b bits per sample (255, 65535); None for float samples.

    Raises
    ------
    InputError
        As `read_image`; also for a file that is not one of `PHOTO_EXTENSIONS`.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    ext = path.suffix.lower()
    if ext not in _PHOTO_READERS:
        raise InputError(f"{path}: unsupported photo type {ext or '(none)'} (use .png, .jpg or .tif)")
    return _PHOTO_READERS[ext](path)


def read_depth(path):
    """The stored values of a one-channel depth map, exactly, as (H, W) float64.

    No scaling and no sRGB decoding: the caller converts the values to lengths. NaN and ±inf are
    kept as stored (depth maps mark missing depth with them, or with 0).

    Parameters
    ----------
    path : path-like
        By extension: ``.npy`` (a 2-D array of real numbers, or (H, W, 1)); ``.png`` and ``.tif``/
        ``.tiff`` (one channel: the integer codes as `read_image_codes` reads them, 8 or 16 bits,
        or the float samples of a float TIFF; an alpha channel is dropped); ``.exr`` (its only
        channel, or the one named ``Z``).

    Returns
    -------
    (H, W) float64

    Raises
    ------
    InputError
        One line naming the file: not found, an unsupported type, broken data, more than one
        channel, not 2-D.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    ext = path.suffix.lower()
    if ext == ".npy":
        with open(path, "rb") as f:
            if f.read(6) != b"\x93NUMPY":  # the format's magic string (numpy.lib.format)
                raise InputError(f"{path}: not a .npy file")
        try:
            values = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: cannot read .npy: {_one_line(exc)}") from None
        if values.dtype.kind not in "iuf":
            raise InputError(f"{path}: a depth map must hold real numbers; got dtype {values.dtype}")
    elif ext == ".exr":
        channels = _exr_channels(path)
        if len(channels) != 1 and "Z" not in channels:
            raise InputError(f"{path}: a depth EXR needs one channel or one named Z; got {', '.join(channels)}")
        values = channels["Z"] if "Z" in channels else next(iter(channels.values()))
    elif ext in (".png", ".tif", ".tiff"):
        values = read_image_codes(path)[0]
    else:
        raise InputError(f"{path}: unsupported depth map type {ext or '(none)'} (use .npy, .png, .exr or .tif)")
    if values.ndim == 3 and values.shape[2] == 1:
        values = values[..., 0]
    if values.ndim != 2:
        raise InputError(f"{path}: a depth map must have one channel, shape (H, W); got shape {values.shape}")
    if values.size == 0:
        raise InputError(f"{path}: the depth map is empty")
    return np.asarray(values, dtype=np.float64)


def read_image(path, *, srgb=True):
    """Read an image as linear float32 radiance, (H, W) or (H, W, 3).

    Parameters
    ----------
    path : path-like
        By extension: ``.exr`` and ``.hdr`` (Radiance RGBE) are linear; ``.npy`` holds a float array
        as is; ``.png``, ``.jpg``/``.jpeg``, ``.tif``/``.tiff`` are photographs: 8- and 16-bit PNG
        (gray, gray+alpha, RGB, RGBA, palette), JPEG (gray, RGB, CMYK), TIFF (gray, RGB, palette;
        8/16-bit integer or float samples).
    srgb : bool, default=True
        Whether integer code values are sRGB-encoded (decoded to linear here, IEC 61966-2-1) or
        already linear. Float TIFF samples are linear either way, as EXR.

    Returns
    -------
    (H, W) or (H, W, 3) float32
        Linear radiance. Integer codes c of a file of b bits per sample give c / (2ᵇ − 1) before
        decoding (8-bit: c/255, 16-bit: c/65535); palettes become RGB, CMYK becomes RGB
        (`_read_jpeg`), and alpha is dropped (the pixels are used as they are, as for masks).

    Raises
    ------
    InputError
        One line naming the file: not found, an unsupported type, broken data, NaN, infinite or
        negative values, or an orientation tag that turns or mirrors the image (the scene's camera
        would no longer match: `_check_orientation`).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found")
    ext = path.suffix.lower()
    if ext == ".exr":
        return read_exr(path)
    if ext == ".hdr":
        return read_hdr(path)
    if ext == ".npy":
        try:
            img = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise InputError(f"{path}: cannot read .npy: {exc}") from None
        if img.ndim not in (2, 3):
            raise InputError(f"{path}: an image must have 2 or 3 dimensions; got shape {img.shape}")
        return _validate(np.asarray(img, dtype=np.float32), path)
    if ext not in _PHOTO_READERS:
        raise InputError(f"{path}: unsupported image type {ext or '(none)'} (use .exr, .hdr, .png, .jpg, .tif or .npy)")
    values, full = read_image_codes(path)
    if full is None:
        return _validate(np.asarray(values, dtype=np.float32), path)
    v = values.astype(np.float32) / np.float32(full)
    return _validate(srgb_to_linear(v) if srgb else v, path)


def write_image(path, image, *, bits=8, srgb=True):
    """Write linear radiance: ``.exr`` as float, ``.npy`` as is, ``.png`` as integer codes.

    Parameters
    ----------
    path : path-like
    image : (H, W) or (H, W, 3) array_like
        Linear radiance.
    bits : {8, 16}, default=8
        Bits per sample of a PNG.
    srgb : bool, default=True
        Whether a PNG is sRGB-encoded, else linear; its values are clipped to [0, 1] and rounded
        to the nearest of the 2ᵇ − 1 steps (what `read_image` with the same ``srgb`` reads back).
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext == ".exr":
        return write_exr(path, image)
    if ext == ".npy":

        def write(tmp):
            with open(tmp, "wb") as f:
                np.save(f, np.asarray(image, dtype=np.float32))

        return atomic_write(path, write)
    if ext == ".png":
        import imagecodecs

        if bits not in (8, 16):
            raise ValueError(f"bits must be 8 or 16; got {bits!r}")
        v = linear_to_srgb(image) if srgb else np.clip(np.asarray(image, dtype=np.float32), 0.0, 1.0)
        codes = (v * float(2**bits - 1) + 0.5).astype(np.uint8 if bits == 8 else np.uint16)
        return atomic_write(path, lambda tmp: tmp.write_bytes(imagecodecs.png_encode(codes)))
    raise InputError(f"{path}: unsupported output type {ext or '(none)'} (use .exr, .png or .npy)")
