"""Disparity files: :func:`read_disparity` and :func:`read_disparity_raw` for PFM, 16-bit PNG
(KITTI-style, d = value / scale) and .npy (read without pickle, its header checked against the
file size first: :func:`check_npy_size`, :func:`load_npy`), and :func:`write_kitti_disparity`.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cststereo.errors import FileFormatError, InputError
from cststereo.io.common import PathLike, _as_2d, _existing
from cststereo.io.images import _is_16bit_gray, _open_image, max_image_pixels
from cststereo.io.pfm import read_pfm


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
