"""Real photos for fitting: known albedo, pixel masks, 8/16-bit clipping, robust fits (paper Sec. 6.3).

A photo breaks the synthetic model in three ways that this module handles:

1. **Albedo.** The transport already holds the scene's albedo ρ (T[p, k] ∝ ρ_p/π, DESIGN.md §2).
   When the real surface has a different, known albedo A (a texture, a measured map), a Lambertian
   pixel is I_p = (A_p / ρ_p) (T x)_p, so `prepare_photo` divides it out::

       b_p,c = I_p,c · ρ_p,c / A_p,c

   after which b matches the transport built with the scene's albedo. This is the paper's
   footnote 1 ("it is easy to remove the effects of known albedo by simply scaling image pixels by
   corresponding albedos"), written so that no second transport is needed. Equivalently one fits
   the shading I/A against the transport of the same scene with albedo 1; both give the same
   lighting (tests/test_photo.py). ρ_p,c is the mean RGB albedo of the scene surfaces seen by
   pixel p's sub-pixel samples (`Transport.albedo`).
2. **Pixels to ignore.** A user mask (nonzero = ignore) and, for photos from 8- or 16-bit files,
   clipped pixels: saturated (any channel ≥ 254 in 8-bit code values) and near-black (every
   channel ≤ 2) pixels carry no linear information. They are left out of the fit
   (`Transport.subset`). A 16-bit file has the same thresholds as fractions of its full scale,
   254·257 = 65278 and 2·257 = 514 of 65535 (65535 = 255·257): the margins stand for the sensor's
   knee below clipping and its noise floor, which do not shrink with the file's bit depth, and a
   16-bit file of 8-bit content (codes 257 k) loses exactly the pixels its 8-bit twin loses.
3. **Non-Lambertian pixels.** Glossy highlights on the table top and registration error along
   edges (paper Sec. 6.3.4) are outliers for a least-squares fit:
   `sparselight.methods.robust.RobustMethod` wraps any method in iteratively reweighted least
   squares with a robust loss.
"""

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import InputError
from .io import PHOTO_EXTENSIONS, linear_to_srgb, read_image, read_image_codes, srgb_to_linear

__all__ = ["PreparedPhoto", "prepare_photo", "load_mask", "SATURATED_CODE", "DARK_CODE"]

#: 8-bit code value from which a channel counts as clipped at white (any channel ≥ 254 of 255);
#: 16-bit files: 254·257 = 65278 of 65535, the same fraction of full scale.
SATURATED_CODE = 254
#: 8-bit code value up to which a pixel counts as black (every channel ≤ 2 of 255): below the
#: sensor's noise floor and JPEG's quantisation, its linear value says nothing about the light;
#: 16-bit files: 2·257 = 514 of 65535.
DARK_CODE = 2
# A value is on the 16-bit grid when it is within this relative distance of its grid point: 8 float32
# ULPs (the reader's float32 division and sRGB decoding), far below the grid's relative spacing
# (≥ 1.5e-5 in linear codes, ≥ 3.7e-5 in sRGB codes), so that float renders are not taken as 16-bit.
_GRID16_RTOL = 8 * 2.0**-23
#: Reasons a geometry pixel is left out, in the order they are tested (a pixel counts under the first).
REASONS = ("mask", "saturated", "dark", "albedo")


# -- albedo ----------------------------------------------------------------------------------------------


def _load_albedo_image(albedo_image, shape):
    """(H, W, 1 or 3) float64 albedo from an array or an image file (EXR/HDR/NPY linear; PNG/JPEG sRGB)."""
    name = "albedo image"
    if isinstance(albedo_image, (str, Path)):
        name = f"albedo image {albedo_image}"
        albedo_image = read_image(albedo_image)
    a = np.asarray(albedo_image, dtype=np.float64)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[:2] != shape or a.shape[2] not in (1, 3):
        raise InputError(
            f"{name} must have shape {shape} or {shape + (3,)} to match the photo; got {np.shape(albedo_image)}"
        )
    if not np.all(np.isfinite(a)):
        raise InputError(f"{name} has NaN or infinite values")
    if np.any(a < 0):
        raise InputError(f"{name} has negative albedo (minimum {a.min():.4g})")
    return a


# -- masks -------------------------------------------------------------------------------------------------


def load_mask(mask, shape=None):
    """A user mask of pixels to ignore, as an (H, W) bool array (True = ignore).

    Parameters
    ----------
    mask : path-like or array_like
        A PNG/JPEG/TIFF image (any channel of R, G, B nonzero = ignore, palettes by their colours;
        alpha is not used; read by `read_image_codes`), a ``.npy`` array, or an array: (H, W),
        (H, W, 1) or (H, W, 3), nonzero = ignore.
    shape : (H, W), optional
        The photo's size, which the mask must match.
    """
    name = "mask"
    if isinstance(mask, (str, Path)):
        path = Path(mask)
        name = f"mask {path}"
        if not path.is_file():
            raise InputError(f"{path}: file not found")
        ext = path.suffix.lower()
        if ext == ".npy":
            try:
                mask = np.load(path, allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise InputError(f"{path}: cannot read .npy: {exc}") from None
        elif ext in PHOTO_EXTENSIONS:
            mask = read_image_codes(path)[0]
        else:
            raise InputError(f"{path}: unsupported mask type {ext or '(none)'} (use .png, .tif or .npy)")
    m = np.asarray(mask)
    if m.ndim == 3 and m.shape[2] in (1, 3, 4):
        m = m[..., :3]
        m = np.any(m != 0, axis=2)
    if m.ndim != 2:
        raise InputError(f"{name} must be an (H, W) image; got shape {m.shape}")
    if m.dtype.kind not in "biuf":
        raise InputError(f"{name} must hold numbers or booleans; got dtype {m.dtype}")
    if m.dtype.kind == "f" and not np.all(np.isfinite(m)):
        raise InputError(f"{name} has NaN or infinite values")
    if shape is not None and m.shape != tuple(shape):
        raise InputError(f"{name} must have shape {tuple(shape)} to match the photo; got {m.shape}")
    return m != 0


# -- 8/16-bit clipping ------------------------------------------------------------------------------------


def _grid_codes(v, encoding, full):
    """Code values (n, C) int64 of linear values ``v`` in a file of full scale ``full``, and whether
    every value lies on that file's grid (as `read_image` returns it)."""
    if encoding == "srgb":
        codes = np.rint(linear_to_srgb(v).astype(np.float64) * full).astype(np.int64)
        back = srgb_to_linear(codes / float(full)).astype(np.float64)
    else:
        codes = np.rint(np.clip(v, 0.0, 1.0) * full).astype(np.int64)
        back = codes / float(full)
    if full == 255:  # the 8-bit tolerances as they always were
        tol = 1e-6 + 1e-5 * np.abs(v) if encoding == "srgb" else 1e-6
    else:
        tol = _GRID16_RTOL * np.abs(v)
    return codes, bool(np.all(np.abs(back - v) <= tol))


def _clip_codes(values, eight_bit):
    """Code values (n, C) int of linear values and their full scale (255 or 65535), or None.

    ``eight_bit``: None detects the file (values on the sRGB-decoded 8-bit grid, as `read_image`
    returns for an 8-bit PNG/JPEG/TIFF; then the linear 8-bit grid k/255, as ``read_image(srgb=False)``
    gives; then the same two 16-bit grids, k/65535), None when on none; True or "srgb": sRGB-encoded,
    "linear": linear codes, of the 16-bit file when the values lie on its grid and not on the 8-bit
    one, else 8-bit (rounded); False: no codes.
    """
    if eight_bit is False:
        return None
    if eight_bit not in (None, True, "srgb", "linear"):
        raise InputError(f"eight_bit must be None, True, False, 'srgb' or 'linear'; got {eight_bit!r}")
    v = np.asarray(values, dtype=np.float64)
    encodings = ("srgb", "linear") if eight_bit is None else ("linear",) if eight_bit == "linear" else ("srgb",)
    for full in (255, 65535):
        for encoding in encodings:
            codes, on_grid = _grid_codes(v, encoding, full)
            if on_grid:
                return codes, full
    return None if eight_bit is None else (_grid_codes(v, encodings[0], 255)[0], 255)


# -- preparing a photo ----------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PreparedPhoto:
    """A photo reduced to the geometry pixels that a fit may use.

    Attributes
    ----------
    rows : (d',) int64
        Kept geometry pixels, as indices 0..d−1 into the full transport's pixels.
    pixels : (d', C) float64
        Their linear values, C = 1 or 3, with the known albedo divided out.
    excluded : dict
        Geometry pixels left out, by reason, each pixel under the first that applies:
        ``mask`` (the user mask), ``saturated`` (an 8-bit channel ≥ 254, 16-bit ≥ 65278), ``dark``
        (every channel ≤ 2, 16-bit ≤ 514), ``albedo`` (the albedo image or the scene albedo is 0 there).
    transport : Transport
        ``full.subset(rows)``, or ``full`` itself when no pixel is excluded (so that what is
        cached with it, TᵀT and the `sparse` method's Gram data, serves the fit): fit any method
        on it, ``method.fit(prep.transport, prep.pixels)``.
    full : Transport
        The transport it came from; render the recovered lighting on it.
    """

    rows: np.ndarray
    pixels: np.ndarray
    excluded: dict
    transport: object
    full: object

    @property
    def n_excluded(self):
        return int(sum(self.excluded.values()))

    @property
    def keep_mask(self):
        """(H, W) bool: the pixels the fit uses."""
        h, w = self.full.image_shape
        m = np.zeros(h * w, dtype=bool)
        m[self.full.pixel_index[self.rows]] = True
        return m.reshape(h, w)

    def fit(self, method):
        """``method.fit(self.transport, self.pixels)``: the lighting recovered from the kept pixels."""
        return method.fit(self.transport, self.pixels)

    def summary(self):
        """One line for a log."""
        d = self.full.n_pixels
        parts = [f"{n} {reason}" for reason, n in self.excluded.items() if n]
        text = f"fitting {len(self.rows)} of {d} geometry pixels"
        return text + (f"; excluded {', '.join(parts)}" if parts else "")


def prepare_photo(transport, image, *, mask=None, albedo_image=None, eight_bit=None):
    """Select and correct the pixels of a photo for fitting on ``transport``.

    Parameters
    ----------
    transport : Transport
        The registered scene's transport at the photo's resolution (an unweighted one).
    image : (H, W) or (H, W, 3) array_like, or path-like
        The photo as linear radiance (what `read_image` returns; a path is read with it). A uint8
        array is taken as sRGB-encoded 8-bit code values, a uint16 one as sRGB-encoded 16-bit.
    mask : (H, W) array_like or path-like, optional
        Pixels to ignore, nonzero = ignore (`load_mask`: PNG or ``.npy``).
    albedo_image : (H, W) or (H, W, 3) array_like or path-like, optional
        The true albedo of the photographed surfaces per pixel, in [0, 1] on the same scale as the
        scene's albedo (EXR/HDR/NPY read as is, PNG/JPEG decoded from sRGB). Divided out as
        b = I · ρ_transport / A (module docstring); a gray map applies to every channel, and a
        colour map is averaged to gray for a one-channel photo.
    eight_bit : {None, True, False, "srgb", "linear"}, default=None
        Whether the photo came from an 8- or 16-bit file, for excluding clipped pixels: None
        detects it from the values (exactly on the 8-bit grid, else on the 16-bit one); True/"srgb":
        sRGB-encoded codes; "linear": linear codes (k/255, or k/65535 when the values are exactly
        on that grid); False: no automatic exclusion.

    Returns
    -------
    PreparedPhoto

    Raises
    ------
    InputError
        An image, mask or albedo image of the wrong size or with bad values, or no pixel left.
    """
    if isinstance(image, (str, Path)):
        image = read_image(image)
    img = np.asarray(image)
    if img.dtype == np.uint8:  # code values, sRGB-encoded as in an 8-bit PNG/JPEG
        img = srgb_to_linear(img / 255.0)
        eight_bit = True if eight_bit is None else eight_bit
    elif img.dtype == np.uint16:  # code values of a 16-bit file, sRGB-encoded
        img = srgb_to_linear(img / 65535.0)
        eight_bit = True if eight_bit is None else eight_bit
    elif img.dtype.kind not in "f":
        raise InputError(f"photo must be linear float radiance or uint8/uint16 code values; got dtype {img.dtype}")
    values = transport.from_image(img, name="photo")
    values = values.reshape(transport.n_pixels, -1)
    channels = values.shape[1]
    shape = transport.image_shape
    d = transport.n_pixels

    reason = np.full(d, -1)  # index into REASONS, −1 = kept

    def mark(where, name):
        reason[(reason < 0) & where] = REASONS.index(name)

    if mask is not None:
        mark(load_mask(mask, shape).reshape(-1)[transport.pixel_index], "mask")
    clip = _clip_codes(values, eight_bit)
    if clip is not None:
        codes, full = clip
        per_8bit_code = full // 255  # 1, or 257 for a 16-bit file: thresholds as fractions of full scale
        mark(np.any(codes >= SATURATED_CODE * per_8bit_code, axis=1), "saturated")
        mark(np.all(codes <= DARK_CODE * per_8bit_code, axis=1), "dark")

    b = values.copy()
    if albedo_image is not None:
        A = _load_albedo_image(albedo_image, shape).reshape(shape[0] * shape[1], -1)[transport.pixel_index]
        rho = transport.albedo
        if channels == 1:
            A, rho = A.mean(axis=1, keepdims=True), rho.mean(axis=1, keepdims=True)
        valid = np.all(A > 0, axis=1) & np.all(rho > 0, axis=1)
        mark(~valid, "albedo")
        with np.errstate(divide="ignore", invalid="ignore"):
            b = np.where(valid[:, None], b * rho / np.where(A > 0, A, 1.0), 0.0)

    rows = np.flatnonzero(reason < 0)
    excluded = {name: int(np.sum(reason == i)) for i, name in enumerate(REASONS)}
    if len(rows) == 0:
        detail = ", ".join(f"{n} {r}" for r, n in excluded.items() if n)
        raise InputError(f"no geometry pixel of the photo is left to fit (excluded: {detail})")
    rows.setflags(write=False)
    pixels = b[rows]
    pixels.setflags(write=False)
    fit_on = transport if len(rows) == transport.n_pixels else transport.subset(rows)
    return PreparedPhoto(rows=rows, pixels=pixels, excluded=excluded, transport=fit_on, full=transport)
