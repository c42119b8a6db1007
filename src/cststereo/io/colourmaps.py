"""Colour-mapped PNGs for looking at maps: the viridis :func:`colorize_disparity`,
:func:`add_colour_bar` (a strip with the range and the units under a map),
:func:`write_disparity_png` and the grey :func:`write_confidence_png`.
"""
from __future__ import annotations

import math

import numpy as np

from cststereo.errors import InputError
from cststereo.io.common import PathLike, _as_2d, _as_numpy
from cststereo.io.images import write_image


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
