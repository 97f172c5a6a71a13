"""Files: images (EXR and Radiance .hdr linear, PNG/JPEG sRGB), JSON documents, atomic writes.

Every image reader returns float32 linear radiance, (H, W) for one channel or (H, W, 3) for RGB,
and rejects NaN, infinite and negative values with an `InputError` naming the file; `read_json`
gives the same one-line errors for the JSON files (scene, lighting, camera, points, objects).
"""

import hashlib
import json
import os
import tempfile
from pathlib import Path

import numpy as np

from .errors import InputError

__all__ = ["atomic_write", "file_sha256", "read_json", "write_json", "read_image", "write_image", "read_exr", "write_exr", "read_hdr", "srgb_to_linear", "linear_to_srgb"]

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
        raise InputError(f"{path}: {what} is not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None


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


def read_exr(path):
    """Read an OpenEXR image: (H, W) for a one-channel file, else (H, W, 3) RGB; float32, validated."""
    import OpenEXR

    try:
        f = OpenEXR.File(str(path))
        channels = {name: ch.pixels for name, ch in f.channels().items()}
    except Exception as exc:  # OpenEXR raises RuntimeError and others on broken files
        raise InputError(f"{path}: cannot read EXR: {exc}") from None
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
            if 8 <= width < 32768 and buf[i] == 2 and buf[i + 1] == 2 and (int(buf[i + 2]) << 8 | int(buf[i + 3])) == width:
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


def read_image(path, *, srgb=True):
    """Read an image as linear float32 radiance, (H, W) or (H, W, 3).

    EXR and .hdr are linear; PNG/JPEG are 8-bit (PNG also 16-bit gray) and decoded from sRGB
    unless ``srgb`` is False; ``.npy`` holds a float array as is. A 16-bit colour or gray+alpha
    PNG is refused with an `InputError`: Pillow can only read it as 8-bit.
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
    if ext in (".png", ".jpg", ".jpeg"):
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as im:
                mode = im.mode
                rawmode = im.tile[0][3] if im.tile else mode
                arr = np.asarray(im)
        except (OSError, UnidentifiedImageError) as exc:
            raise InputError(f"{path}: cannot read image: {exc}") from None
        if mode in ("RGB", "RGBA", "LA") and ";16" in str(rawmode):
            # Pillow has 16-bit modes for plain gray only: colour or alpha it hands back as the
            # high bytes (measured, Pillow 13: errors up to 1/255 of the sRGB range). Refuse.
            raise InputError(f"{path}: 16-bit {str(rawmode).split(';')[0]} PNG, which Pillow can only read as 8-bit; save it as EXR (linear), 8-bit or 16-bit gray PNG")
        if arr.ndim == 3:
            arr = arr[..., :3]
        scale = 65535.0 if arr.dtype == np.uint16 or mode.startswith("I;16") else 255.0
        v = arr.astype(np.float32) / scale
        return srgb_to_linear(v) if srgb else v
    raise InputError(f"{path}: unsupported image type {ext or '(none)'} (use .exr, .hdr, .png, .jpg or .npy)")


def write_image(path, image):
    """Write linear radiance: ``.exr`` as float, ``.npy`` as is, ``.png`` sRGB-encoded 8-bit (clipped to [0, 1])."""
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
        from PIL import Image

        v = (linear_to_srgb(image) * 255.0 + 0.5).astype(np.uint8)
        return atomic_write(path, lambda tmp: Image.fromarray(v).save(tmp, format="PNG"))
    raise InputError(f"{path}: unsupported output type {ext or '(none)'} (use .exr, .png or .npy)")
