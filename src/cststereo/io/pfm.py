"""PFM files (``Pf``: one float32 channel, ``PF``: three; rows stored bottom to top): a header
parser that names what is wrong, :func:`read_pfm` (rows flipped to top first, the size checked
against the pixel limit of :func:`~cststereo.io.images.max_image_pixels`) and :func:`write_pfm`.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from cststereo.errors import FileFormatError, InputError
from cststereo.io.common import PathLike, _as_numpy, _existing
from cststereo.io.images import max_image_pixels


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
