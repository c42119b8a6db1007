"""Stereo file I/O: PFM, KITTI-style 16-bit PNG disparity, images, Middlebury calib, masks.

Conventions (as in the package docstring of :mod:`cststereo`):

* disparity belongs to the LEFT image, is positive, in pixels; left ``(x, y)`` matches right
  ``(x - d, y)``;
* arrays returned here are numpy, row 0 = TOP of the image (PFM files are stored bottom to
  top and are flipped on read and write);
* every user-caused problem (missing, truncated or malformed file) raises
  :class:`~cststereo.errors.FileFormatError` naming the file and what is wrong.

Only numpy and Pillow are imported; nothing here imports matplotlib or torch.
"""
from __future__ import annotations

import math
import os
import re
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from cststereo.errors import FileFormatError, InputError

__all__ = [
    "MiddleburyCalib",
    "colorize_disparity",
    "read_disparity",
    "read_image",
    "read_mask_png",
    "read_middlebury_calib",
    "read_pfm",
    "write_disparity_png",
    "write_image",
    "write_kitti_disparity",
    "write_pfm",
]

PathLike = str | os.PathLike

# ----------------------------------------------------------------------------------------------
# helpers


def _existing(path: PathLike) -> Path:
    """``Path(path)``; raise :class:`FileFormatError` when it is not an existing file."""
    p = Path(path)
    if not p.is_file():
        what = "is a directory, not a file" if p.is_dir() else "not found"
        raise FileFormatError(f"{p}: {what}")
    return p


def _as_numpy(array) -> np.ndarray:
    """numpy view of an array-like or a (CPU or GPU) torch tensor."""
    if hasattr(array, "detach") and hasattr(array, "cpu"):
        array = array.detach().cpu().numpy()
    return np.asarray(array)


def _as_2d(name: str, array) -> np.ndarray:
    """An H,W array from H,W, 1,H,W or H,W,1 input."""
    arr = _as_numpy(array)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    elif arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2:
        raise InputError(f"{name}: expected an H,W array (or 1,H,W / H,W,1), got shape {arr.shape}")
    return arr


# ----------------------------------------------------------------------------------------------
# PFM

_WS = b" \t\r\n\v\f"
_PFM_HEADER_BYTES = 4096  # the header (4 tokens of at most 64 bytes each and whitespace) is read first


def _pfm_tokens(buf: bytes, count: int, path: Path) -> tuple[list[bytes], int]:
    """The first ``count`` whitespace-separated header tokens and the offset just after the last."""
    tokens: list[bytes] = []
    pos = 0
    n = len(buf)
    while len(tokens) < count:
        while pos < n and buf[pos] in _WS:
            pos += 1
        start = pos
        while pos < n and buf[pos] not in _WS and pos - start < 64:
            pos += 1
        if start == pos:
            raise FileFormatError(
                f"{path}: bad PFM header: expected 'PF'/'Pf', width, height and scale, "
                f"found only {len(tokens)} of these 4 fields"
            )
        tokens.append(buf[start:pos])
    return tokens, pos


def _pfm_header(buf: bytes, path: Path, total: int | None = None) -> tuple[int, int, int, bool, int]:
    """Parse a PFM header from the file's first bytes ``buf`` (``total``: the file size, default
    ``len(buf)``): (channels, width, height, little_endian, data offset)."""
    if not buf.startswith((b"PF", b"Pf")):
        raise FileFormatError(f"{path}: not a PFM file (first bytes {buf[:2]!r}, expected b'PF' or b'Pf')")
    (magic, w_tok, h_tok, s_tok), pos = _pfm_tokens(buf, 4, path)
    if magic not in (b"PF", b"Pf"):
        raise FileFormatError(f"{path}: bad PFM header: magic {magic!r}, expected b'PF' or b'Pf'")
    channels = 3 if magic == b"PF" else 1
    try:
        width, height = int(w_tok), int(h_tok)
    except ValueError:
        raise FileFormatError(f"{path}: bad PFM header: width/height {w_tok!r} {h_tok!r} are not integers") from None
    if width <= 0 or height <= 0:
        raise FileFormatError(f"{path}: bad PFM header: size {height}x{width} (HxW) must be positive")
    try:
        scale = float(s_tok)
    except ValueError:
        raise FileFormatError(f"{path}: bad PFM header: scale {s_tok!r} is not a number") from None
    if scale == 0 or not math.isfinite(scale):
        raise FileFormatError(f"{path}: bad PFM header: scale {scale} must be non-zero (its sign gives the endianness)")
    # one whitespace byte ends the header; "\r\n" counts as one when the data size then fits exactly
    need = width * height * channels * 4
    total = len(buf) if total is None else total
    pos += 2 if buf[pos:pos + 2] == b"\r\n" and total - pos - 2 == need else 1
    return channels, width, height, scale < 0, pos


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM file into a float32 array, H,W (``Pf``) or H,W,3 (``PF``), row 0 = top.

    The sign of the scale line decides the byte order (negative = little-endian), its absolute
    value is ignored. Width and height may be separated by any whitespace (also a newline).
    Raises :class:`FileFormatError` for a bad header or truncated data.
    """
    p = _existing(path)
    total = p.stat().st_size
    with open(p, "rb") as fh:
        head = fh.read(_PFM_HEADER_BYTES)
    channels, width, height, little, pos = _pfm_header(head, p, total)
    count = width * height * channels
    need = count * 4
    have = total - pos
    if have < need:
        raise FileFormatError(
            f"{p}: truncated PFM data: {width}x{height}x{channels} float32 need {need} bytes, file has {max(have, 0)}"
        )
    if have - need >= 4:  # room for more values: another sample type, or a header that lies
        hint = " (8 bytes per value: float64 data? PFM holds float32)" if have == 2 * need else ""
        raise FileFormatError(f"{p}: PFM data has {have} bytes but {width}x{height}x{channels} float32 need "
                              f"{need}{hint}")
    limit = max_image_pixels()
    if width * height > limit:
        raise FileFormatError(f"{p}: PFM of {height}x{width} (HxW) = {width * height / 1e6:.0f} M pixels is above "
                              f"the limit of {limit / 1e6:.0f} M pixels; set CSTSTEREO_MAX_PIXELS to read it")
    buf = p.read_bytes()
    if len(buf) != total:
        raise FileFormatError(f"{p}: the file changed while it was read")
    data = np.frombuffer(buf, dtype="<f4" if little else ">f4", count=count, offset=pos)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.flipud(data.reshape(shape)).astype(np.float32)  # native byte order, top row first


def write_pfm(path: PathLike, array, little_endian: bool = True) -> None:
    """Write an H,W (``Pf``) or H,W,3 (``PF``) array as PFM (float32, rows bottom to top).

    ``little_endian`` picks the byte order; the scale line is ``-1.0`` (little) or ``1.0`` (big).
    """
    arr = _as_numpy(array).astype(np.float32)
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim == 2:
        magic = b"Pf"
    elif arr.ndim == 3 and arr.shape[-1] == 3:
        magic = b"PF"
    else:
        raise InputError(f"write_pfm: expected an H,W or H,W,3 array, got shape {arr.shape}")
    height, width = arr.shape[:2]
    header = magic + b"\n" + f"{width} {height}\n{-1.0 if little_endian else 1.0}\n".encode()
    data = np.ascontiguousarray(np.flipud(arr)).astype("<f4" if little_endian else ">f4")
    Path(path).write_bytes(header + data.tobytes())


# ----------------------------------------------------------------------------------------------
# images (Pillow is imported lazily so that `import cststereo.io` stays cheap)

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


# ----------------------------------------------------------------------------------------------
# disparity


def _read_png_disparity(path: Path, scale: float) -> np.ndarray:
    img = _open_image(path)
    if not _is_16bit_gray(img):
        raise FileFormatError(
            f"{path}: disparity PNG must be 16-bit single channel (d = value / {scale:g}), got mode {img.mode!r}"
        )
    return np.asarray(img).astype(np.float32) / np.float32(scale)


def check_npy_size(path: Path) -> None:
    """Refuse a .npy whose header claims more data than the file holds (before allocating it)."""
    fmt = np.lib.format
    with open(path, "rb") as fh:
        version = fmt.read_magic(fh)
        reader = {(1, 0): fmt.read_array_header_1_0, (2, 0): fmt.read_array_header_2_0}.get(version)
        if reader is None:  # a newer format version: np.load checks it itself
            return
        shape, _, dtype = reader(fh)
        offset = fh.tell()
    if dtype.hasobject:
        raise FileFormatError(f"{path}: .npy holds Python objects (needs pickle), not a numeric disparity array")
    need = math.prod(shape) * dtype.itemsize
    have = path.stat().st_size - offset
    if need != have:
        raise FileFormatError(f"{path}: .npy header claims shape {tuple(shape)} of {dtype} ({need} bytes) but "
                              f"the file holds {have} bytes of data (truncated or damaged)")
    limit = max_image_pixels()
    if len(shape) >= 2 and shape[-1] * shape[-2] > limit:
        raise FileFormatError(f"{path}: .npy of {shape[-2]}x{shape[-1]} (HxW) = {shape[-1] * shape[-2] / 1e6:.0f} "
                              f"M pixels is above the limit of {limit / 1e6:.0f} M pixels; set CSTSTEREO_MAX_PIXELS "
                              "to read it")


def load_npy(path: Path, what: str = "disparity") -> np.ndarray:
    """A .npy array read without pickle, its header checked against the file size first
    (:func:`check_npy_size`); a :class:`FileFormatError` naming ``what`` when it cannot be read."""
    try:
        check_npy_size(path)
        return np.load(path, allow_pickle=False)
    except FileFormatError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise FileFormatError(f"{path}: cannot read .npy {what} ({exc})") from exc


def _read_npy_disparity(path: Path) -> np.ndarray:
    arr = load_npy(path, "disparity")
    try:
        return _as_2d(str(path), arr).astype(np.float32)
    except InputError as exc:
        raise FileFormatError(str(exc)) from None


def read_disparity(path: PathLike, scale: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Read a left disparity map: ``(disp float32 H,W, valid bool H,W)``; invalid pixels get 0.

    By suffix:

    * ``.pfm``: valid = finite and d > 0 (+inf marks unknown in Middlebury/ETH3D). Dataset-level
      cuts such as SceneFlow's d < 512 are applied by the dataset readers, not here.
    * ``.png``: 16-bit, d = value / ``scale`` (default 256, KITTI; InStereo2K 100, CREStereo 32),
      value 0 = invalid.
    * ``.npy``: an H,W array; valid = finite and d > 0.

    ``scale`` applies to ``.png`` only. :func:`read_disparity_raw` gives the values as stored.
    """
    disp = read_disparity_raw(path, scale)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(disp) & (disp > 0)
    return np.where(valid, disp, np.float32(0)), valid


def read_disparity_raw(path: PathLike, scale: float | None = None) -> np.ndarray:
    """A disparity file's values as stored, float32 H,W (inf, NaN and d <= 0 kept; a 16-bit PNG's
    invalid 0 stays 0), with the format checks of :func:`read_disparity`."""
    p = _existing(path)
    suffix = p.suffix.lower()
    if scale is not None and suffix != ".png":
        raise InputError(f"read_disparity: 'scale' applies to 16-bit PNG disparity only, not {p.name}")
    if suffix == ".pfm":
        disp = read_pfm(p)
        if disp.ndim != 2:
            raise FileFormatError(f"{p}: disparity PFM must have 1 channel ('Pf'), got 3 ('PF')")
    elif suffix == ".png":
        disp = _read_png_disparity(p, 256.0 if scale is None else float(scale))
    elif suffix == ".npy":
        disp = _read_npy_disparity(p)
    else:
        raise FileFormatError(f"{p}: unknown disparity format {suffix!r}; expected .pfm, .png (16-bit) or .npy")
    return disp.astype(np.float32, copy=False)


def write_kitti_disparity(path: PathLike, disp, valid=None, scale: float = 256.0) -> None:
    """Write disparity as a KITTI 16-bit PNG: value = round(d * ``scale``) clipped to 0..65535.

    Pixels where ``valid`` is False, d is not finite or d <= 0 are written as 0 (invalid).
    ``disp`` and ``valid``: H,W (or 1,H,W) arrays or tensors.
    """
    from PIL import Image

    d = _as_2d("disp", disp).astype(np.float64)
    ok = np.isfinite(d) & (d > 0)
    if valid is not None:
        v = _as_2d("valid", valid).astype(bool)
        if v.shape != d.shape:
            raise InputError(f"write_kitti_disparity: valid {v.shape} and disp {d.shape} sizes differ")
        ok &= v
    vals = np.where(ok, np.round(np.where(ok, d, 0) * scale), 0)
    png = np.clip(vals, 0, 65535).astype(np.uint16)
    Image.fromarray(png).save(Path(path), format="PNG")


# ----------------------------------------------------------------------------------------------
# visualisation

# viridis (perceptually uniform, CC0), 17 evenly spaced anchors, linearly interpolated
_VIRIDIS_ANCHORS = np.array([
    [68, 1, 84], [72, 24, 106], [71, 45, 123], [66, 64, 134], [59, 82, 139], [51, 99, 141],
    [44, 114, 142], [38, 130, 142], [33, 145, 140], [31, 160, 136], [40, 174, 128],
    [63, 188, 115], [94, 201, 98], [132, 212, 75], [173, 220, 48], [216, 226, 25], [253, 231, 37],
], dtype=np.float64)


def _colour_lut(n: int = 256) -> np.ndarray:
    """n,3 uint8 lookup table interpolated from the anchors."""
    x = np.linspace(0.0, 1.0, len(_VIRIDIS_ANCHORS))
    t = np.linspace(0.0, 1.0, n)
    lut = np.stack([np.interp(t, x, _VIRIDIS_ANCHORS[:, k]) for k in range(3)], axis=1)
    return np.round(lut).astype(np.uint8)


_LUT = _colour_lut()


def colorize_disparity(disp, vmin: float, vmax: float, invalid=None) -> np.ndarray:
    """Map an H,W disparity to an H,W,3 uint8 image (viridis: ``vmin`` dark, ``vmax`` bright).

    Values are clipped to [vmin, vmax]. Pixels that are non-finite or where ``invalid`` (bool
    H,W) is True are black (viridis itself never reaches black).
    """
    d = _as_2d("disp", disp).astype(np.float64)
    if not (math.isfinite(vmin) and math.isfinite(vmax)) or vmax < vmin:
        raise InputError(f"colorize_disparity: need finite vmin <= vmax, got {vmin}, {vmax}")
    bad = ~np.isfinite(d)
    if invalid is not None:
        inv = _as_2d("invalid", invalid).astype(bool)
        if inv.shape != d.shape:
            raise InputError(f"colorize_disparity: invalid {inv.shape} and disp {d.shape} sizes differ")
        bad |= inv
    t = (np.where(bad, vmin, d) - vmin) / max(vmax - vmin, 1e-12)
    idx = np.round(np.clip(t, 0.0, 1.0) * (len(_LUT) - 1)).astype(np.int64)
    rgb = _LUT[idx]
    rgb[bad] = 0
    return rgb


#: height in px of the strip :func:`add_colour_bar` puts under a map
COLOUR_BAR_HEIGHT = 46
#: a map narrower than this is padded on the right so that the bar's text fits
COLOUR_BAR_MIN_WIDTH = 240
_GREY_LUT = np.repeat(np.arange(256, dtype=np.uint8)[:, None], 3, axis=1)


def _fmt_tick(v: float) -> str:
    return f"{v:.0f}" if abs(v) >= 100 else f"{v:.1f}" if abs(v) >= 1 or v == 0 else f"{v:.2g}"


def add_colour_bar(rgb, vmin: float, vmax: float, label: str, *, lut=None,
                   tick_labels: tuple[str, str] | None = None) -> np.ndarray:
    """``rgb`` (H,W,3 uint8, a colour-mapped map) with a colour bar strip under it.

    The map keeps its pixels unchanged at the top left (rows 0..H-1, columns 0..W-1); below it
    a strip of :data:`COLOUR_BAR_HEIGHT` px holds the bar from ``vmin`` (left) to ``vmax``
    (right) in the colours of ``lut`` (n,3 uint8; default the disparity colours), the end values
    (or ``tick_labels``) under its ends and ``label`` centred under them. Maps narrower than
    :data:`COLOUR_BAR_MIN_WIDTH` are padded on the right (white) so the text fits.
    """
    from PIL import Image, ImageDraw, ImageFont

    rgb = _as_numpy(rgb)
    if rgb.ndim != 3 or rgb.shape[-1] != 3:
        raise InputError(f"add_colour_bar: expected an H,W,3 image, got shape {rgb.shape}")
    lut = _LUT if lut is None else np.asarray(lut, dtype=np.uint8)
    h, w = rgb.shape[:2]
    width = max(w, COLOUR_BAR_MIN_WIDTH)
    canvas = np.full((h + COLOUR_BAR_HEIGHT, width, 3), 255, np.uint8)
    canvas[:h, :w] = rgb
    canvas[h] = 128  # a grey line between the map and the bar (a white map would merge with it)
    margin, top, bar_h = 8, h + 4, 10
    n = width - 2 * margin
    idx = np.round(np.linspace(0, len(lut) - 1, n)).astype(np.int64)
    canvas[top:top + bar_h, margin:margin + n] = lut[idx][None]
    canvas[top - 1, margin - 1:margin + n + 1] = canvas[top + bar_h, margin - 1:margin + n + 1] = 0
    canvas[top - 1:top + bar_h + 1, margin - 1] = canvas[top - 1:top + bar_h + 1, margin + n] = 0
    img = Image.fromarray(canvas)
    draw = ImageDraw.Draw(img)
    font = ImageFont.load_default()
    lo_text, hi_text = tick_labels or (_fmt_tick(vmin), _fmt_tick(vmax))
    y = top + bar_h + 2
    draw.text((margin, y), lo_text, fill=(0, 0, 0), font=font)
    draw.text((margin + n - draw.textlength(hi_text, font=font), y), hi_text, fill=(0, 0, 0), font=font)
    draw.text(((width - draw.textlength(label, font=font)) / 2, y + 14), label, fill=(0, 0, 0), font=font)
    return np.asarray(img)


def write_confidence_png(path: PathLike, conf, label: str = "confidence: white 1 = trusted, black 0 = rejected",
                         colorbar: bool = True) -> None:
    """Write an H,W confidence map in 0..1 as a grey PNG (black 0, white 1; NaN black), with a
    colour bar saying what white means unless ``colorbar`` is False."""
    c = _as_2d("conf", conf).astype(np.float64)
    g = np.round(np.clip(np.nan_to_num(c, nan=0.0), 0.0, 1.0) * 255).astype(np.uint8)
    rgb = np.repeat(g[..., None], 3, axis=2)
    if colorbar:
        rgb = add_colour_bar(rgb, 0.0, 1.0, label, lut=_GREY_LUT, tick_labels=("0 rejected", "1 trusted"))
    write_image(path, rgb)


def write_disparity_png(path: PathLike, disp, vmin: float | None = None, vmax: float | None = None,
                        invalid=None, colorbar: bool = False, label: str = "disparity [px]") -> tuple[float, float]:
    """Write a colour-mapped disparity PNG (see :func:`colorize_disparity`); return (vmin, vmax).

    When ``vmin``/``vmax`` are None they default to 0 and the 99th percentile of the finite,
    valid values (1 when there are none), so maps of one scene can share the returned range.
    With ``colorbar`` the map is followed by a colour bar (:func:`add_colour_bar`) giving the
    range and ``label`` (the units); the map's own pixels stay at the top left.
    """
    d = _as_2d("disp", disp).astype(np.float64)
    ok = np.isfinite(d)
    if invalid is not None:
        ok &= ~_as_2d("invalid", invalid).astype(bool)
    lo = 0.0 if vmin is None else float(vmin)
    if vmax is None:
        hi = float(np.percentile(d[ok], 99)) if ok.any() else lo + 1.0
        hi = hi if hi > lo else lo + 1.0
    else:
        hi = float(vmax)
    rgb = colorize_disparity(d, lo, hi, invalid=~ok)
    if colorbar:
        rgb = add_colour_bar(rgb, lo, hi, label)
    write_image(path, rgb)
    return lo, hi


# ----------------------------------------------------------------------------------------------
# Middlebury calib.txt (also used by ETH3D two-view)


@dataclass(frozen=True)
class MiddleburyCalib:
    """Contents of a Middlebury ``calib.txt`` (pixels unless noted).

    focal/cx/cy from ``cam0``; ``doffs`` = cx1 - cx0; ``baseline`` in mm; depth
    Z = baseline * focal / (d + doffs). ``ndisp``: loose upper bound on d; vmin/vmax: tight range.
    """

    focal: float
    cx: float
    cy: float
    doffs: float
    baseline: float
    width: int
    height: int
    ndisp: int
    vmin: float
    vmax: float
    cam0: tuple[tuple[float, ...], ...]
    cam1: tuple[tuple[float, ...], ...] | None = None

    def to_dict(self) -> dict:
        return asdict(self)

    def depth(self, disp):
        """Depth in mm for disparity ``disp`` (array or tensor, px)."""
        return self.baseline * self.focal / (disp + self.doffs)


_CALIB_MAX_BYTES = 64 * 1024
_CALIB_REQUIRED = ("cam0", "doffs", "baseline", "width", "height", "ndisp", "vmin", "vmax")


def _parse_matrix(text: str, path: Path, key: str) -> tuple[tuple[float, ...], ...]:
    rows = [r.split() for r in text.strip().strip("[]").split(";")]
    try:
        mat = tuple(tuple(float(v) for v in r) for r in rows)
    except ValueError:
        raise FileFormatError(f"{path}: {key} is not a numeric matrix: {text!r}") from None
    if len(mat) != 3 or any(len(r) != 3 for r in mat):
        raise FileFormatError(f"{path}: {key} must be a 3x3 matrix '[f 0 cx; 0 f cy; 0 0 1]', got {text!r}")
    return mat


def _calib_number(raw: dict[str, str], key: str, path: Path) -> float:
    try:
        return float(raw[key])
    except ValueError:
        raise FileFormatError(f"{path}: {key}={raw[key]!r} is not a number") from None


def read_middlebury_calib(path: PathLike) -> MiddleburyCalib:
    """Parse a Middlebury/ETH3D ``calib.txt`` (``key=value`` lines).

    Needs cam0, doffs, baseline, width, height, ndisp, vmin and vmax; a missing key raises
    :class:`FileFormatError` listing them.
    """
    p = _existing(path)
    size = p.stat().st_size
    if size > _CALIB_MAX_BYTES:
        raise FileFormatError(f"{p}: {size} bytes is too large for a calib.txt (a few hundred bytes of key=value "
                              "lines); wrong file?")
    data = p.read_bytes()
    if b"\0" in data:
        raise FileFormatError(f"{p}: calib.txt holds NUL bytes: not a plain text file "
                              "(UTF-16 or binary? save it as ASCII/UTF-8 key=value lines)")
    raw: dict[str, str] = {}
    for line in data.decode("utf-8", errors="replace").splitlines():
        m = re.match(r"\s*([A-Za-z0-9_]+)\s*=\s*(.*?)\s*$", line)
        if m:
            raw[m.group(1)] = m.group(2)
    missing = [k for k in _CALIB_REQUIRED if k not in raw]
    if missing:
        raise FileFormatError(f"{p}: calib.txt lacks {', '.join(missing)} (needs {', '.join(_CALIB_REQUIRED)})")
    cam0 = _parse_matrix(raw["cam0"], p, "cam0")
    cam1 = _parse_matrix(raw["cam1"], p, "cam1") if "cam1" in raw else None
    num = {k: _calib_number(raw, k, p) for k in _CALIB_REQUIRED if k != "cam0"}
    for key in ("width", "height", "ndisp"):
        if not (math.isfinite(num[key]) and num[key] == int(num[key]) and num[key] > 0):
            raise FileFormatError(f"{p}: {key}={raw[key]!r} must be a positive whole number")
    for key in ("doffs", "baseline", "vmin", "vmax"):
        if not math.isfinite(num[key]):
            raise FileFormatError(f"{p}: {key}={raw[key]!r} must be finite")
    return MiddleburyCalib(
        focal=cam0[0][0], cx=cam0[0][2], cy=cam0[1][2], doffs=num["doffs"], baseline=num["baseline"],
        width=int(num["width"]), height=int(num["height"]), ndisp=int(num["ndisp"]),
        vmin=num["vmin"], vmax=num["vmax"], cam0=cam0, cam1=cam1,
    )


def write_json(path, obj) -> None:
    """Write ``obj`` as indented JSON atomically (temp file + rename); numpy values become numbers."""
    import json
    import os

    path = str(path)
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=2, default=_json_default)
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
