"""Images through Pillow (imported lazily so that ``import cststereo.io`` stays cheap): the pixel
limit (:data:`MAX_IMAGE_PIXELS`, or ``CSTSTEREO_MAX_PIXELS``) and the PNG size check applied
before any pixel is decoded, :func:`read_image`, :func:`write_image` and :func:`read_mask_png`.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from cststereo.errors import FileFormatError, InputError
from cststereo.io.common import PathLike, _as_numpy, _existing


_PIL_ERRORS = (OSError, SyntaxError, ValueError, EOFError)

#: largest image (width * height) read before decoding is refused; the environment variable
#: ``CSTSTEREO_MAX_PIXELS`` changes it (a 100 M pixel RGB image takes 1.2 GB as float32)
MAX_IMAGE_PIXELS = 100_000_000
#: deflate (PNG) never expands data more than about 1032:1, so a PNG whose header claims more
#: pixel bytes than this times the file size cannot hold them (a damaged or forged header)
_DEFLATE_MAX_RATIO = 1100


def max_image_pixels() -> int:
    """The pixel limit of :func:`read_image` & co.: ``CSTSTEREO_MAX_PIXELS`` or :data:`MAX_IMAGE_PIXELS`."""
    raw = os.environ.get("CSTSTEREO_MAX_PIXELS", "").strip()
    if not raw:
        return MAX_IMAGE_PIXELS
    try:
        value = int(float(raw))
    except ValueError:
        raise InputError(f"CSTSTEREO_MAX_PIXELS={raw!r} is not a number of pixels") from None
    if value <= 0:
        raise InputError(f"CSTSTEREO_MAX_PIXELS={raw!r} must be > 0")
    return value


def _check_image_size(img, p: Path, limit: int) -> None:
    """Refuse, before decoding, images above ``limit`` pixels and PNGs whose header claims more
    pixel data than the file can hold."""
    w, h = img.size
    if w <= 0 or h <= 0:
        raise FileFormatError(f"{p}: image header gives an empty size {h}x{w} (HxW)")
    if w * h > limit:
        raise FileFormatError(f"{p}: image header claims {h}x{w} (HxW) = {w * h / 1e6:.0f} M pixels, above the "
                              f"limit of {limit / 1e6:.0f} M pixels (a decompression bomb or a damaged file); "
                              "set CSTSTEREO_MAX_PIXELS to read larger images")
    if img.format == "PNG":
        least = h * (1 + (w + 7) // 8)  # the filtered rows at 1 bit per pixel: the smallest possible data
        size = p.stat().st_size
        if least > size * _DEFLATE_MAX_RATIO:
            raise FileFormatError(f"{p}: PNG header claims {h}x{w} (HxW) pixels, at least {least} bytes of image "
                                  f"data, which a file of {size} bytes cannot hold (truncated or damaged)")


def _open_image(path: PathLike):
    """A fully decoded PIL image; any decoding problem becomes a :class:`FileFormatError`.

    The size in the header is checked (:func:`_check_image_size`) before any pixel is decoded.
    """
    import warnings

    from PIL import Image

    p = _existing(path)
    limit = max_image_pixels()
    if Image.MAX_IMAGE_PIXELS is not None and limit > Image.MAX_IMAGE_PIXELS:
        Image.MAX_IMAGE_PIXELS = limit  # a limit raised by the user also lifts Pillow's own (2x) refusal
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)  # the limit is ours (below)
            img = Image.open(p)
        _check_image_size(img, p, limit)
        img.load()
    except Image.DecompressionBombError as exc:
        raise FileFormatError(f"{p}: image header claims more than the limit of {limit / 1e6:.0f} M pixels "
                              f"(a decompression bomb or a damaged file: {exc})") from None
    except _PIL_ERRORS as exc:
        raise FileFormatError(f"{p}: cannot decode image ({type(exc).__name__}: {exc})") from exc
    return img


def _is_16bit_gray(img) -> bool:
    return img.mode in ("I;16", "I;16L", "I;16B", "I;16N", "I")


def read_image(path: PathLike, dtype: str = "uint8") -> np.ndarray:
    """Read an image as H,W,3 RGB, ``uint8`` or ``float32`` (both in 0..255).

    Grayscale is repeated to 3 channels, alpha is dropped, palette images are converted;
    16-bit images are scaled to 0..255 (value / 257; ``float32`` keeps the fractions).
    A corrupt or truncated file raises :class:`FileFormatError`.
    """
    if dtype not in ("uint8", "float32"):
        raise InputError(f"read_image: dtype must be 'uint8' or 'float32', got {dtype!r}")
    img = _open_image(path)
    if _is_16bit_gray(img):  # mode "I" (32-bit int) is assumed to hold 16-bit values too
        gray = np.asarray(img).astype(np.float32) / 257.0  # 65535 -> 255
        arr = np.repeat(np.clip(gray, 0, 255)[..., None], 3, axis=2)
    elif img.mode == "F":
        arr = np.repeat(np.clip(np.asarray(img, dtype=np.float32), 0, 255)[..., None], 3, axis=2)
    else:
        if img.mode == "P" and "transparency" in img.info:
            img = img.convert("RGBA")
        arr = np.asarray(img.convert("RGB"), dtype=np.float32)
    if dtype == "uint8":
        return np.round(arr).astype(np.uint8)
    return np.ascontiguousarray(arr, dtype=np.float32)


def write_image(path: PathLike, array) -> None:
    """Write an H,W or H,W,3 image (uint8, or float in 0..255: clipped and rounded).

    The format follows the file suffix (``.png``, ``.jpg``, ...).
    """
    from PIL import Image

    arr = _as_numpy(array)
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[-1] in (1, 3))):
        raise InputError(f"write_image: expected an H,W or H,W,3 array, got shape {arr.shape}")
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.dtype != np.uint8:
        arr = arr.astype(np.float64)
        if not np.isfinite(arr).all():
            raise InputError("write_image: array holds NaN or inf values")
        arr = np.clip(np.round(arr), 0, 255).astype(np.uint8)
    try:
        Image.fromarray(np.ascontiguousarray(arr)).save(Path(path))
    except (KeyError, ValueError) as exc:  # Pillow: unknown suffix
        raise InputError(f"write_image: cannot write {path} ({exc}); use a .png or .jpg name") from exc


def read_mask_png(path: PathLike, value: int = 255) -> np.ndarray:
    """Read a mask PNG as bool H,W: ``True`` where the pixel equals ``value``.

    Middlebury / ETH3D ``mask0nocc.png``: 255 = non-occluded, 128 = occluded, 0 = unknown,
    so the default gives the non-occluded mask. RGB masks must have equal channels.
    """
    img = _open_image(path)
    if img.mode == "1":
        img = img.convert("L")
    if img.mode in ("L", "P") or _is_16bit_gray(img):
        arr = np.asarray(img.convert("L") if img.mode == "P" else img)
    else:
        rgb = np.asarray(img.convert("RGB"))
        if not ((rgb[..., 0] == rgb[..., 1]).all() and (rgb[..., 0] == rgb[..., 2]).all()):
            raise FileFormatError(f"{path}: mask image has differing colour channels; expected a grayscale mask")
        arr = rgb[..., 0]
    return arr == value
