"""Middlebury ``calib.txt`` (also used by ETH3D two-view): :class:`MiddleburyCalib` and
:func:`read_middlebury_calib`, which checks the file, the required keys and their values.
"""
from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path

from cststereo.errors import FileFormatError
from cststereo.io.common import PathLike, _existing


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
