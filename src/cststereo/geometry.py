"""From disparity to metres: stereo calibration, depth, point clouds and a binary PLY writer.

Geometry of a rectified pair (left camera frame, OpenCV axes: x right, y down, z forward)::

    Z = fx * B / (d + doffs)      X = (x - cx) * Z / fx      Y = (y - cy) * Z / fy

``d`` is the left view's disparity in px, ``B`` the baseline in metres, ``doffs`` = cx_right -
cx_left in px (Middlebury's ``doffs``; 0 for KITTI's rectified cameras), ``x, y`` pixel centres
with (0, 0) the centre of the top-left pixel. Unknown depth is ``+inf`` (as in Middlebury PFM
ground truth) in float maps and 0 in 16-bit millimetre PNGs.

Calibration files read by :func:`read_calib` (the format is recognised from the contents):

* Middlebury 2014 / MiddEval3 / ETH3D ``calib.txt``: ``cam0=[f 0 cx; 0 f cy; 0 0 1]``,
  ``doffs``, ``baseline`` in mm, ``width``, ``height``;
* KITTI 2015 ``calib_cam_to_cam.txt``: ``P_rect_02``, ``P_rect_03`` (3x4, px and metres) and the
  rectified size ``S_rect_02``;
* KITTI 2012 / object ``calib/NNNNNN.txt``: ``P2:`` and ``P3:`` (colour cameras 2 and 3).

Only numpy is imported here.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cststereo.errors import FileFormatError, InputError
from cststereo.io import PathLike, _as_2d, _existing, read_middlebury_calib

__all__ = [
    "CALIB_FORMATS", "StereoCalib", "depth_from_disparity", "point_cloud", "read_calib",
    "read_kitti_calib", "write_depth_png", "write_ply",
]

CALIB_FORMATS = ("Middlebury/ETH3D calib.txt (cam0=, doffs=, baseline= in mm)",
                 "KITTI calib_cam_to_cam.txt (P_rect_02:, P_rect_03:)",
                 "KITTI P2:/P3: lines (KITTI 2012 and object calib)")

#: the largest depth a 16-bit millimetre PNG holds, in metres
DEPTH_PNG_MAX_M = 65.535


@dataclass(frozen=True)
class StereoCalib:
    """Pinhole calibration of a rectified pair in the pixels of the LEFT image.

    fx, fy, cx, cy: px; baseline: metres (> 0); doffs: cx_right - cx_left in px; width/height:
    the image size the numbers belong to (None when the file does not say).
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline: float
    doffs: float = 0.0
    width: int | None = None
    height: int | None = None
    source: str = ""

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy, self.baseline, self.doffs)
        if not all(math.isfinite(v) for v in vals):
            raise InputError(f"calibration {self.source}: values must be finite, got {vals}")
        if self.fx <= 0 or self.fy <= 0 or self.baseline <= 0:
            raise InputError(f"calibration {self.source}: focal length and baseline must be > 0, got "
                             f"fx={self.fx:g} px, fy={self.fy:g} px, baseline={self.baseline:g} m")

    @classmethod
    def from_focal(cls, focal: float, baseline: float, doffs: float = 0.0, *, width: int, height: int,
                   cx: float | None = None, cy: float | None = None) -> StereoCalib:
        """From a focal length (px), a baseline (m) and doffs (px); the principal point defaults to
        the image centre ((W - 1) / 2, (H - 1) / 2), which only moves the points sideways."""
        return cls(float(focal), float(focal), (width - 1) / 2 if cx is None else float(cx),
                   (height - 1) / 2 if cy is None else float(cy), float(baseline), float(doffs),
                   int(width), int(height), source="--focal/--baseline")

    def resized(self, width: int, height: int) -> StereoCalib:
        """The calibration for the same camera with its image resized to ``width`` x ``height``.

        fx, cx and doffs scale with the width ratio, fy and cy with the height ratio (pixel
        centres: cx' = (cx + 0.5) * s - 0.5); the baseline is unchanged, so the depth of a point
        does not change when image and disparity are resized together.
        """
        if self.width is None or self.height is None:
            raise InputError(f"calibration {self.source}: the file gives no image size to resize from")
        sx, sy = width / self.width, height / self.height
        return replace(self, fx=self.fx * sx, fy=self.fy * sy, cx=(self.cx + 0.5) * sx - 0.5,
                       cy=(self.cy + 0.5) * sy - 0.5, doffs=self.doffs * sx, width=int(width), height=int(height))

    def for_image(self, width: int, height: int, tolerance: float = 0.01) -> tuple[StereoCalib, bool]:
        """(calibration for an image of this size, whether it was resized). Raises when the
        image's aspect ratio differs from the calibrated one by more than ``tolerance`` (a crop)."""
        if self.width is None or self.height is None:
            return replace(self, width=int(width), height=int(height)), False
        if (width, height) == (self.width, self.height):
            return self, False
        sx, sy = width / self.width, height / self.height
        if abs(sx / sy - 1) > tolerance:
            raise InputError(f"calibration {self.source} is for {self.height}x{self.width} (HxW) images but the "
                             f"image is {height}x{width}: not a resized copy (the aspect ratio differs by "
                             f"{100 * abs(sx / sy - 1):.1f} %; a cropped image needs its own calibration)")
        return self.resized(width, height), True

    def describe(self) -> str:
        return (f"fx {self.fx:.2f} px, baseline {self.baseline:.4f} m, doffs {self.doffs:.2f} px, "
                f"principal point ({self.cx:.1f}, {self.cy:.1f})")


# ----------------------------------------------------------------------------------------------
# calibration files


def _kitti_rows(text: str) -> dict[str, list[float]]:
    """``key: v v v ...`` lines with numeric values -> key -> values (other lines are skipped)."""
    rows: dict[str, list[float]] = {}
    for line in text.splitlines():
        m = re.match(r"\s*([A-Za-z0-9_]+)\s*:\s*(.*?)\s*$", line)
        if not m:
            continue
        try:
            rows[m.group(1)] = [float(v) for v in m.group(2).split()]
        except ValueError:
            continue  # e.g. calib_time: 09-Jan-2012 13:57:47
    return rows


def read_kitti_calib(path: PathLike, cameras: tuple[int, int] = (2, 3)) -> StereoCalib:
    """KITTI calibration: ``P_rect_0L``/``P_rect_0R`` (calib_cam_to_cam.txt, size from
    ``S_rect_0L``) or ``PL:``/``PR:`` lines, for the cameras ``(L, R)`` (default the colour pair 2, 3).

    The rectified projections are P = K [I | t] with P[0, 3] = fx * t_x, so the baseline is
    (P_L[0, 3] - P_R[0, 3]) / fx and doffs = cx_R - cx_L.
    """
    p = _existing(path)
    rows = _kitti_rows(p.read_text(errors="replace"))
    left, right = cameras
    names = [(f"P_rect_{left:02d}", f"P_rect_{right:02d}"), (f"P{left}", f"P{right}")]
    keys = next((k for k in names if k[0] in rows and k[1] in rows), None)
    if keys is None:
        raise FileFormatError(f"{p}: no {' and '.join(names[0])} (calib_cam_to_cam.txt) or "
                              f"{names[1][0]}:/{names[1][1]}: lines; expected one of: {'; '.join(CALIB_FORMATS)}")
    mats = []
    for k in keys:
        if len(rows[k]) != 12:
            raise FileFormatError(f"{p}: {k} must hold 12 numbers (a 3x4 projection matrix), got {len(rows[k])}")
        mats.append(np.asarray(rows[k], dtype=np.float64).reshape(3, 4))
    pl, pr = mats
    fx = pl[0, 0]
    if fx <= 0:
        raise FileFormatError(f"{p}: {keys[0]} has focal length {fx:g} px; expected > 0")
    baseline = (pl[0, 3] - pr[0, 3]) / fx
    if not baseline > 0:
        raise FileFormatError(f"{p}: {keys[1]} is not to the right of {keys[0]} (baseline {baseline:g} m); "
                              "give the left camera first")
    size = rows.get(f"S_rect_{left:02d}")
    width, height = (int(round(size[0])), int(round(size[1]))) if size and len(size) == 2 else (None, None)
    return StereoCalib(fx, pl[1, 1], pl[0, 2], pl[1, 2], baseline, pr[0, 2] - pl[0, 2], width, height, source=str(p))


def read_calib(path: PathLike) -> StereoCalib:
    """Read a calibration file of one of :data:`CALIB_FORMATS`, recognised by its contents."""
    p = _existing(path)
    text = p.read_text(errors="replace")
    if re.search(r"^\s*cam0\s*=", text, flags=re.MULTILINE):
        c = read_middlebury_calib(p)
        return StereoCalib(c.focal, c.cam0[1][1], c.cx, c.cy, c.baseline / 1000.0, c.doffs, c.width, c.height,
                           source=str(p))
    if re.search(r"^\s*(P_rect_\d\d|P\d)\s*:", text, flags=re.MULTILINE):
        return read_kitti_calib(p)
    raise FileFormatError(f"{p}: not a calibration file this reads; expected one of: {'; '.join(CALIB_FORMATS)}")


# ----------------------------------------------------------------------------------------------
# depth and points


def depth_from_disparity(disp, calib: StereoCalib, confidence=None,
                         min_confidence: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(depth float32 H,W in metres, known bool H,W)``; depth = fx * B / (d + doffs).

    Unknown (``+inf``, known False) where d is not finite, d <= 0, d + doffs <= 0, or
    ``confidence`` (H,W in 0..1) is below ``min_confidence``.
    """
    d = _as_2d("disp", disp).astype(np.float64)
    with np.errstate(invalid="ignore"):
        known = np.isfinite(d) & (d > 0) & (d + calib.doffs > 0)
    if min_confidence is not None:
        if confidence is None:
            raise InputError("depth_from_disparity: min_confidence needs a confidence map")
        c = _as_2d("confidence", confidence)
        if c.shape != d.shape:
            raise InputError(f"confidence {c.shape} and disparity {d.shape} sizes differ")
        with np.errstate(invalid="ignore"):
            known &= c >= min_confidence
    depth = np.full(d.shape, np.inf, np.float64)
    depth[known] = calib.fx * calib.baseline / (d[known] + calib.doffs)
    return depth.astype(np.float32), known


def point_cloud(depth, calib: StereoCalib, known=None) -> tuple[np.ndarray, np.ndarray]:
    """``(points N,3 float32 in metres, index N int64)`` of the known pixels, row-major order.

    ``index`` is the flat pixel index (y * W + x), to pick colours or confidences of the points.
    """
    z = _as_2d("depth", depth).astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    if known is not None:
        ok &= _as_2d("known", known).astype(bool)
    ys, xs = np.nonzero(ok)
    zz = z[ys, xs]
    pts = np.stack([(xs - calib.cx) * zz / calib.fx, (ys - calib.cy) * zz / calib.fy, zz], axis=1)
    return pts.astype(np.float32), (ys * z.shape[1] + xs).astype(np.int64)


def write_depth_png(path: PathLike, depth, known=None) -> int:
    """Write depth as a 16-bit PNG in millimetres (0 = unknown); returns how many known pixels
    lie beyond :data:`DEPTH_PNG_MAX_M` and were written as 0 too (the PFM keeps them)."""
    from PIL import Image

    z = _as_2d("depth", depth).astype(np.float64)
    ok = np.isfinite(z) & (z > 0)
    if known is not None:
        ok &= _as_2d("known", known).astype(bool)
    mm = np.where(ok, np.round(np.where(ok, z, 0) * 1000.0), 0)
    too_far = ok & (mm > 65535)
    png = np.where(too_far, 0, mm).astype(np.uint16)
    Image.fromarray(png).save(Path(path), format="PNG")
    return int(too_far.sum())


# ----------------------------------------------------------------------------------------------
# PLY

_PLY_TYPES = {np.dtype("float32"): "float", np.dtype("float64"): "double", np.dtype("uint8"): "uchar",
              np.dtype("int32"): "int", np.dtype("uint32"): "uint", np.dtype("int16"): "short",
              np.dtype("uint16"): "ushort", np.dtype("int8"): "char"}


def write_ply(path: PathLike, points, colors=None, properties: dict | None = None,
              comments: tuple[str, ...] = ()) -> None:
    """Write a binary little-endian PLY point cloud: float x, y, z; uchar red, green, blue when
    ``colors`` (N,3 uint8) is given; one scalar vertex property per ``properties`` entry
    (name -> N array; its dtype, e.g. float32 confidence). Opens in MeshLab, Open3D, CloudCompare."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"write_ply: points must be N,3, got shape {pts.shape}")
    n = len(pts)
    fields = [("x", np.float32, pts[:, 0]), ("y", np.float32, pts[:, 1]), ("z", np.float32, pts[:, 2])]
    if colors is not None:
        col = np.asarray(colors)
        if col.shape != (n, 3):
            raise InputError(f"write_ply: colors must be N,3 = {(n, 3)}, got shape {col.shape}")
        fields += [(c, np.uint8, col[:, k]) for k, c in enumerate(("red", "green", "blue"))]
    for name, values in (properties or {}).items():
        v = np.asarray(values)
        if v.shape != (n,) or v.dtype not in _PLY_TYPES or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", name):
            raise InputError(f"write_ply: property {name!r} must be an N={n} array of a PLY scalar type, "
                             f"got shape {v.shape} dtype {v.dtype}")
        fields.append((name, v.dtype, v))
    record = np.dtype([(name, np.dtype(t).newbyteorder("<")) for name, t, _ in fields])
    data = np.empty(n, dtype=record)
    for name, _, values in fields:
        data[name] = values
    header = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments),
              f"element vertex {n}",
              *(f"property {_PLY_TYPES[np.dtype(t)]} {name}" for name, t, _ in fields), "end_header"]
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(data.tobytes())
