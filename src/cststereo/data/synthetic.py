"""Procedural rectified stereo pairs with exact dense ground truth (see docs: synthetic.md).

A scene is a list of layers in the LEFT frame, back to front: a background plane that covers the
whole plane and ``N`` objects. Each layer has a support (ellipse, star polygon or blob) and an
affine disparity ``d(x, y) = a + b*x + c*y``.

* Left view: at every sample point the visible layer is the one with the largest disparity among
  the layers whose support holds the point.
* Right view: right point ``(u, y)`` sees, for layer ``k``, the left-frame point
  ``x_k = (u + a_k + c_k*y) / (1 - b_k)`` (the solution of ``x - d_k(x, y) = u``); the visible
  layer is the one with the largest ``d_k(x_k, y)`` among those whose support holds ``x_k``.
* Textures are functions of left-frame coordinates evaluated at those real-valued points, so both
  views sample one continuous function (no image warping).
* Anti-aliasing: every output pixel averages a 2x2 grid of sub-samples at offsets +-0.25 px (a 2x
  render box-downsampled). Ground truth is evaluated at the pixel centres, where for an affine
  layer it equals the box average of the sub-sample disparities.
* ``nocc``: left pixel ``(x, y)`` is visible in the right view when ``0 <= u <= W - 1`` for
  ``u = x - d(x, y)`` (the range where the right image can be sampled) and the right view's
  visible layer at ``(u, y)`` is the same layer at the same ``x`` (within ``1e-3`` px).

Pixel coordinates: pixel ``(i, j)`` has its centre at ``x = j, y = i``. Disparity convention of
the package: left pixel ``(x, y)`` matches right pixel ``(x - d, y)``.

Everything is vectorised numpy and deterministic for a seed. Public API: :class:`SynthPreset`,
:data:`PRESETS`, :func:`get_preset`, :func:`sample_scene`, :func:`render_scene`,
:func:`render_pair`, :func:`sample_seed`, :class:`SyntheticStereo`, :func:`write_dataset`.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cststereo.data.registry import register_dataset
from cststereo.errors import ConfigError, InputError
from cststereo.types import StereoSample

SHAPES = ("ellipse", "polygon", "blob", "thin")
TEXTURES = ("noise", "photo", "stripes", "checks", "ramp", "flat")
# Photos bundled with scikit-image. The Motorcycle pair is the evaluation target: never a texture.
PHOTO_NAMES = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry",
               "hubble_deep_field", "retina", "brick", "grass", "gravel")
NOCC_TOL = 1e-3  # px: "same x" tolerance of the nocc rule
MAX_SLANT = 0.45  # |b| and |c| are clipped to this (the right-view solve divides by 1 - b)


# --------------------------------------------------------------------------------------------
# Presets
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SynthPreset:
    """A domain of synthetic scenes as ranges; a seed then fixes one scene completely.

    Disparities (``disp_range``) are given in px for an image ``ref_width`` wide and scale with
    ``(width / ref_width) ** width_power`` (0.5: grows sub-linearly with width, so a model trained
    at 128x256..256x384 sees the target's range at every size; 1.0: the same scene at another
    resolution). Slants ``b, c`` are in px of disparity per px. Photometric fields act on 0..255.
    """

    name: str
    description: str = ""
    disp_range: tuple[float, float] = (1.0, 40.0)
    ref_width: int = 256
    width_power: float = 0.5
    bg_disp_frac: float = 0.4            # background disparity drawn in the lowest fraction of the range
    bg_slant: float = 0.04               # max |b|, |c| of the background plane
    n_objects: tuple[int, int] = (4, 12)
    object_radius: tuple[float, float] = (0.08, 0.45)  # fraction of the image height, log-uniform
    shape_weights: tuple[tuple[str, float], ...] = (("ellipse", 1.0), ("polygon", 1.0), ("blob", 1.0))
    slant: float = 0.08                  # max |b|, |c| of the objects
    near_power: float = 1.0              # object disparity d_under + (hi - d_under) * U**p (1: uniform)
    texture_weights: tuple[tuple[str, float], ...] = (
        ("noise", 0.35), ("photo", 0.35), ("stripes", 0.12), ("checks", 0.08), ("ramp", 0.1))
    contrast: tuple[float, float] = (0.6, 1.2)   # texture amplitude (1 = full range)
    detail: tuple[float, float] = (0.08, 0.2)    # fine noise added to every texture (fraction of 255)
    texture_scale: tuple[float, float] = (0.5, 1.5)  # texels per pixel of noise/photo textures
    stripe_period: tuple[float, float] = (5.0, 32.0)  # px
    shading: float = 0.3                 # max brightness change across a layer (Lambertian, both views)
    noise_sigma: tuple[float, float] = (0.0, 0.0)    # sensor noise std (0..255), independent per view
    blur_sigma: tuple[float, float] = (0.0, 0.0)     # Gaussian blur std (px), both views
    gamma: tuple[float, float] = (1.0, 1.0)          # camera gamma, both views
    color_shift: float = 0.0             # max relative per-channel gain, both views
    lr_gain: float = 0.0                 # max relative per-channel gain difference between views
    lr_gamma: float = 0.0                # max gamma difference between views
    lr_vignette: float = 0.0             # max view-dependent radial brightness falloff
    lr_light: float = 0.0                # max per-layer brightness change between views

    def __post_init__(self):
        def ordered(key, lo_min=None):
            lo, hi = getattr(self, key)
            if not lo <= hi or (lo_min is not None and lo < lo_min):
                raise ConfigError(f"SynthPreset {self.name!r}: {key} must be (lo, hi) with "
                                  f"{'' if lo_min is None else f'{lo_min} <= '}lo <= hi, got {(lo, hi)}")

        ordered("disp_range", 0.0)
        ordered("n_objects", 0)
        ordered("object_radius", 1e-3)
        for key in ("contrast", "detail", "texture_scale", "stripe_period", "noise_sigma",
                    "blur_sigma", "gamma"):
            ordered(key, 0.0)
        if self.texture_scale[0] <= 0 or self.stripe_period[0] < 2 or self.gamma[0] <= 0:
            raise ConfigError(f"SynthPreset {self.name!r}: texture_scale and gamma must be > 0 and "
                              "stripe_period >= 2 px")
        for key, known in (("shape_weights", SHAPES), ("texture_weights", TEXTURES)):
            pairs = getattr(self, key)
            bad = [k for k, _ in pairs if k not in known]
            if bad or not pairs or sum(w for _, w in pairs) <= 0 or any(w < 0 for _, w in pairs):
                raise ConfigError(f"SynthPreset {self.name!r}: {key} needs non-negative weights "
                                  f"of {', '.join(known)}; got {pairs}")
        for key in ("slant", "bg_slant"):
            if not 0 <= getattr(self, key) <= MAX_SLANT:
                raise ConfigError(f"SynthPreset {self.name!r}: {key} must be in [0, {MAX_SLANT}]")
        if self.near_power <= 0:
            raise ConfigError(f"SynthPreset {self.name!r}: near_power must be > 0")
        if self.ref_width <= 0:
            raise ConfigError(f"SynthPreset {self.name!r}: ref_width must be positive")

    def disp_range_at(self, width: int) -> tuple[float, float]:
        """Disparity range in px for an image ``width`` px wide."""
        f = (width / self.ref_width) ** self.width_power
        return self.disp_range[0] * f, self.disp_range[1] * f

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


PRESETS: dict[str, SynthPreset] = {
    p.name: p
    for p in (
        SynthPreset(
            name="source",
            description="clean, rich texture (noise, photos, stripes); disparity 1..40 px",
        ),
        SynthPreset(
            name="source_wide",
            description="real-like source: disparity 1..85 px at 256 px width (a third of the "
                        "width, scaling with the width), thin bars, textureless and repetitive "
                        "regions, photo textures, mild noise/blur and left/right exposure changes",
            disp_range=(1.0, 85.0), width_power=1.0, bg_disp_frac=0.5, bg_slant=0.1,
            n_objects=(4, 16), object_radius=(0.06, 0.5),
            shape_weights=(("ellipse", 1.0), ("polygon", 1.0), ("blob", 1.0), ("thin", 0.6)),
            slant=0.2, near_power=2.0,
            texture_weights=(("photo", 0.45), ("noise", 0.2), ("stripes", 0.08), ("checks", 0.05),
                             ("ramp", 0.12), ("flat", 0.1)),
            contrast=(0.25, 1.2), detail=(0.0, 0.15), noise_sigma=(0.0, 2.5), blur_sigma=(0.0, 0.8),
            gamma=(0.8, 1.25), color_shift=0.1, lr_gain=0.12, lr_gamma=0.1, lr_vignette=0.15,
            lr_light=0.06,
        ),
        SynthPreset(
            name="target_weak",
            description="weak/repetitive texture, sensor noise, gamma and colour shift",
            texture_weights=(("ramp", 0.3), ("flat", 0.15), ("stripes", 0.3), ("checks", 0.1),
                             ("noise", 0.15)),
            contrast=(0.15, 0.45), detail=(0.0, 0.03), noise_sigma=(2.0, 5.0),
            gamma=(0.7, 1.4), color_shift=0.15,
        ),
        SynthPreset(
            name="target_blur",
            description="disparity 1..64 px, blur, left/right photometric asymmetry",
            disp_range=(1.0, 64.0), blur_sigma=(0.8, 1.6), lr_gain=0.15, lr_gamma=0.15,
            lr_vignette=0.25, lr_light=0.1,
        ),
        SynthPreset(
            name="target_slant",
            description="strongly slanted surfaces (up to 0.3 px/px), larger objects",
            slant=0.3, bg_slant=0.12, object_radius=(0.15, 0.6), n_objects=(2, 6),
        ),
        SynthPreset(
            name="target_real",
            description="photo textures only, mild noise, blur, gamma and asymmetry",
            texture_weights=(("photo", 1.0),), detail=(0.0, 0.02), noise_sigma=(1.0, 2.5),
            blur_sigma=(0.3, 0.8), gamma=(0.85, 1.2), color_shift=0.08, lr_gain=0.05,
            lr_vignette=0.1, lr_light=0.04,
        ),
    )
}


def get_preset(preset: str | SynthPreset) -> SynthPreset:
    """Resolve a preset name (or pass a :class:`SynthPreset` through)."""
    if isinstance(preset, SynthPreset):
        return preset
    if preset not in PRESETS:
        raise ConfigError(f"unknown synthetic preset {preset!r}; known presets: {', '.join(PRESETS)}")
    return PRESETS[preset]


# --------------------------------------------------------------------------------------------
# Texture bank: noise fields and photos, built once per process (deterministic)
# --------------------------------------------------------------------------------------------
NOISE_BETAS = (1.0, 1.4, 1.8, 2.2, 2.6, 3.0)  # spectral slopes of the noise fields (rough .. smooth)
NOISE_SIZE = 512


@functools.lru_cache(maxsize=1)
def _noise_bank() -> tuple[np.ndarray, ...]:
    """Periodic 3-channel multi-scale noise fields (packed, NOISE_SIZE^2), zero mean, unit std."""
    rng = np.random.default_rng(20250611)
    fy = np.fft.fftfreq(NOISE_SIZE)[:, None]
    fx = np.fft.rfftfreq(NOISE_SIZE)[None, :]
    f = np.sqrt(fx ** 2 + fy ** 2)
    f[0, 0] = 1.0
    out = []
    for beta in NOISE_BETAS:
        amp = f ** (-beta / 2) * np.exp(-(f / 0.3) ** 2)  # band-limited: no texel-level aliasing
        amp[0, 0] = 0.0
        chans = []
        for _ in range(3):
            spec = (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) * amp
            ch = np.fft.irfft2(spec, s=(NOISE_SIZE, NOISE_SIZE))
            chans.append((ch - ch.mean()) / ch.std())
        out.append(_pack(np.stack(chans, -1).astype(np.float32)))
    return tuple(out)


@functools.lru_cache(maxsize=1)
def _photo_bank() -> tuple[tuple[np.ndarray, int, int], ...]:
    """skimage.data photos as (packed texture, h, w): 0..1 zero-mean per channel, <= ~700 px."""
    import skimage.data

    out = []
    for name in PHOTO_NAMES:
        img = np.asarray(getattr(skimage.data, name)(), dtype=np.float32) / 255.0
        if img.ndim == 2:
            img = np.repeat(img[..., None], 3, axis=-1)
        img = img[..., :3]
        k = max(1, int(round(max(img.shape[:2]) / 700)))
        h, w = img.shape[0] // k * k, img.shape[1] // k * k
        img = img[:h, :w].reshape(h // k, k, w // k, k, 3).mean(axis=(1, 3))
        img = img - img.mean(axis=(0, 1))
        out.append((_pack(img.astype(np.float32)), h // k, w // k))
    return tuple(out)


def _pack(img: np.ndarray) -> np.ndarray:
    """(h, w, 3) float32 -> flat (h*w,) complex128 holding (r, g, b, 0): one gather per texel."""
    h, w = img.shape[:2]
    rgba = np.zeros((h * w, 4), np.float32)
    rgba[:, :3] = img.reshape(-1, 3)
    return rgba.view(np.complex128).ravel()


def _bank_lookup(packed: np.ndarray, th: int, tw: int, affine: np.ndarray, x, y) -> np.ndarray:
    """Bilinear, wrap-around lookup of a packed (th*tw) texture at texels affine @ (x, y, 1).

    x, y: (N,) left-frame points; returns (N, 4) float32 (the 4th channel is 0).
    """
    a = affine.astype(np.float32)
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    tx = a[0, 0] * x + a[0, 1] * y + a[0, 2]
    ty = a[1, 0] * x + a[1, 1] * y + a[1, 2]
    x0 = np.floor(tx)
    y0 = np.floor(ty)
    fx = (tx - x0)[:, None]
    fy = (ty - y0)[:, None]
    ix0 = x0.astype(np.int32) % np.int32(tw)
    iy0 = y0.astype(np.int32) % np.int32(th)
    ix1 = np.where(ix0 == tw - 1, 0, ix0 + 1)
    r0 = iy0 * np.int32(tw)
    r1 = np.where(iy0 == th - 1, 0, r0 + tw)

    def gather(i):
        return np.take(packed, i).view(np.float32).reshape(-1, 4)

    top = gather(r0 + ix0)
    top += (gather(r0 + ix1) - top) * fx
    bot = gather(r1 + ix0)
    bot += (gather(r1 + ix1) - bot) * fx
    top += (bot - top) * fy
    return top


# --------------------------------------------------------------------------------------------
# Scene description
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Layer:
    """One surface: affine disparity a + b*x + c*y, a support, a texture, per-view light gains.

    shape: None (the whole plane) or (kind, params) with kind in SHAPES.
    bbox: (x0, x1, y0, y1) of the support in left coordinates (None for the whole plane).
    texture: (kind, params) evaluated by :func:`texture_rgb`.
    gains: brightness factor of this layer in the (left, right) view.
    """

    a: float
    b: float
    c: float
    shape: tuple[str, dict] | None
    bbox: tuple[float, float, float, float] | None
    texture: tuple[str, dict]
    gains: tuple[float, float] = (1.0, 1.0)

    def disparity(self, x, y):
        return self.a + self.b * x + self.c * y

    def solve_right(self, u, y):
        """Left-frame x seen by right point (u, y): the solution of x - d(x, y) = u."""
        return (u + self.a + self.c * y) / (1.0 - self.b)

    def contains(self, x, y) -> np.ndarray:
        """Support test at left-frame points (arrays of equal shape)."""
        if self.shape is None:
            return np.ones(np.broadcast(x, y).shape, bool)
        return _inside(self.shape, np.asarray(x, np.float64), np.asarray(y, np.float64))


@dataclass(frozen=True)
class Scene:
    """A full scene: layers (index 0 is the background, support = whole plane) and photometry."""

    height: int
    width: int
    layers: tuple[Layer, ...]
    photometric: dict = field(default_factory=dict)
    preset: str = ""


def _inside(shape: tuple[str, dict], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    kind, p = shape
    dx = x - p["cx"]
    dy = y - p["cy"]
    if kind == "ellipse":
        cs, sn = p["cos"], p["sin"]
        xr = (cs * dx + sn * dy) / p["ra"]
        yr = (-sn * dx + cs * dy) / p["rb"]
        return xr * xr + yr * yr <= 1.0
    if kind == "polygon":  # crossing-number test, star-shaped simple polygon
        vx, vy = p["vx"], p["vy"]
        inside = np.zeros(np.broadcast(dx, dy).shape, bool)
        for k in range(len(vx)):
            x1, y1, x2, y2 = vx[k - 1], vy[k - 1], vx[k], vy[k]
            if y1 == y2:
                continue
            cond = (y1 > dy) != (y2 > dy)
            xint = x1 + (dy - y1) * ((x2 - x1) / (y2 - y1))
            inside ^= cond & (dx < xint)
        return inside
    if kind == "blob":  # star-shaped: r <= r0 * (1 + sum_k amp_k cos(k*theta + phase_k))
        th = np.arctan2(dy, dx)
        rad = np.ones_like(th)
        for k, amp, ph in zip(p["k"], p["amp"], p["phase"]):
            rad += amp * np.cos(k * th + ph)
        return dx * dx + dy * dy <= (p["r0"] * rad) ** 2
    raise ConfigError(f"unknown shape kind {kind!r}")


def _choice(rng: np.random.Generator, pairs: tuple[tuple[str, float], ...]) -> str:
    names = [k for k, _ in pairs]
    w = np.asarray([v for _, v in pairs], np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]


def _sample_shape(rng, kind, cx, cy, r):
    """(shape, bbox) of one object support centred at (cx, cy) with size r."""
    if kind == "ellipse":
        ra, rb, th = r, r * rng.uniform(0.35, 1.0), rng.uniform(0, np.pi)
        cs, sn = np.cos(th), np.sin(th)
        hx = np.sqrt((ra * cs) ** 2 + (rb * sn) ** 2)
        hy = np.sqrt((ra * sn) ** 2 + (rb * cs) ** 2)
        params = {"cx": cx, "cy": cy, "ra": ra, "rb": rb, "cos": cs, "sin": sn}
        return (kind, params), (cx - hx, cx + hx, cy - hy, cy + hy)
    if kind == "polygon":
        n = int(rng.integers(3, 9))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n)) if n > 3 else \
            rng.uniform(0, 2 * np.pi) + np.array([0, 2.1, 4.2]) + rng.uniform(-0.3, 0.3, 3)
        rad = r * rng.uniform(0.45, 1.0, n)
        sy = rng.uniform(0.5, 1.0)  # squash
        vx, vy = rad * np.cos(ang), sy * rad * np.sin(ang)
        params = {"cx": cx, "cy": cy, "vx": vx, "vy": vy}
        return (kind, params), (cx + vx.min(), cx + vx.max(), cy + vy.min(), cy + vy.max())
    if kind == "thin":  # a thin bar (pole, wire, chair leg): a rotated rectangle 1.5..6 px wide
        half_len = r * rng.uniform(0.6, 1.6)
        half_wid = rng.uniform(0.75, 3.0)
        th = rng.uniform(0, np.pi)
        cs, sn = np.cos(th), np.sin(th)
        lx, ly = np.array([-1, 1, 1, -1]) * half_len, np.array([-1, -1, 1, 1]) * half_wid
        vx, vy = cs * lx - sn * ly, sn * lx + cs * ly
        params = {"cx": cx, "cy": cy, "vx": vx, "vy": vy}
        return ("polygon", params), (cx + vx.min(), cx + vx.max(), cy + vy.min(), cy + vy.max())
    ks = np.array([2, 3, 4, 5])
    amp = rng.uniform(0, 1, 4) * np.array([0.25, 0.18, 0.12, 0.08])
    params = {"cx": cx, "cy": cy, "r0": r, "k": ks, "amp": amp, "phase": rng.uniform(0, 2 * np.pi, 4)}
    rmax = r * (1 + amp.sum())
    return ("blob", params), (cx - rmax, cx + rmax, cy - rmax, cy + rmax)


def _clip_slant(b, c, d0, half_w, half_h, lo, hi):
    """Shrink (b, c) so that d0 +- (|b| half_w + |c| half_h) stays within [lo, hi]."""
    b, c = float(np.clip(b, -MAX_SLANT, MAX_SLANT)), float(np.clip(c, -MAX_SLANT, MAX_SLANT))
    spread = abs(b) * half_w + abs(c) * half_h
    room = max(min(d0 - lo, hi - d0), 0.0)
    if spread > room:
        s = room / spread
        b, c = b * s, c * s
    return b, c


def _random_colour(rng, lo=30.0, hi=225.0):
    return rng.uniform(lo, hi, 3)


def _random_affine(rng, scale_range, size_hw=None, bbox=None):
    """Left-frame (x, y) -> texel coords: random rotation and log-uniform scale, random offset."""
    s = float(np.exp(rng.uniform(*np.log(scale_range))))
    th = rng.uniform(-np.pi, np.pi) if size_hw is None else rng.uniform(-0.3, 0.3)
    cs, sn = np.cos(th) * s, np.sin(th) * s
    aff = np.array([[cs, -sn, 0.0], [sn, cs, 0.0]])
    if size_hw is None:
        aff[:, 2] = rng.uniform(0, NOISE_SIZE, 2)
        return aff
    # photo: place the bbox footprint inside the photo when it fits (no wrap seam)
    th_, tw_ = size_hw
    x0, x1, y0, y1 = bbox
    corners = aff[:, :2] @ np.array([[x0, x1, x0, x1], [y0, y0, y1, y1]])
    lo, hi = corners.min(axis=1), corners.max(axis=1)
    for axis, size in ((0, tw_), (1, th_)):
        free = size - (hi[axis] - lo[axis])
        aff[axis, 2] = -lo[axis] + (rng.uniform(0, free) if free > 0 else rng.uniform(0, size))
    return aff


def _sample_texture(rng, preset: SynthPreset, bbox, height, width) -> tuple[str, dict]:
    kind = _choice(rng, preset.texture_weights)
    contrast = rng.uniform(*preset.contrast)
    p: dict[str, Any] = {"base": _random_colour(rng)}
    if kind == "noise":
        p["bank"] = int(rng.integers(len(NOISE_BETAS)))
        p["affine"] = _random_affine(rng, preset.texture_scale)
        mix = rng.normal(0, 1, (3, 3)) * 0.35 + np.eye(3) * rng.uniform(-1, 1)
        mix += rng.normal(0, 1, (3, 1))  # a common luminance part
        p["mix"] = (mix / np.abs(mix).sum(axis=1, keepdims=True).max() * 45 * contrast).T
    elif kind == "photo":
        idx = int(rng.integers(len(PHOTO_NAMES)))
        _, th, tw = _photo_bank()[idx]
        p["bank"] = idx
        p["affine"] = _random_affine(rng, preset.texture_scale, (th, tw), bbox)
        tint = np.diag(rng.uniform(0.7, 1.3, 3))
        p["mix"] = (tint * 255 * contrast * rng.uniform(0.8, 1.3)).T
        p["base"] = _random_colour(rng, 70, 185)
    elif kind in ("stripes", "checks"):
        p["c1"] = _random_colour(rng)
        p["c0"] = p["base"]
        p["c1"] = p["c0"] + (p["c1"] - p["c0"]) * min(1.0, contrast)
        for k in ("u", "v") if kind == "checks" else ("u",):
            period = float(np.exp(rng.uniform(*np.log(preset.stripe_period))))
            th = rng.uniform(0, np.pi)
            p["f" + k] = (np.cos(th) / period, np.sin(th) / period, rng.uniform(0, 1))
        p["sharp"] = float(rng.uniform(0.5, 4.0))
    elif kind == "ramp":
        th = rng.uniform(0, 2 * np.pi)
        length = rng.uniform(0.3, 1.5) * max(height, width)
        p["dir"] = (np.cos(th) / length, np.sin(th) / length, rng.uniform(-0.5, 0.5))
        p["c1"] = p["base"] + (_random_colour(rng) - p["base"]) * min(1.0, contrast)
    det = rng.uniform(*preset.detail) * 255
    if det > 0:
        p["detail"] = (float(det) / 3.0, int(rng.integers(len(NOISE_BETAS) // 2)),
                       _random_affine(rng, (1.0, 2.0)))
    sh = preset.shading * rng.uniform(0, 1)
    th = rng.uniform(0, 2 * np.pi)
    p["shade"] = (sh * np.cos(th) / width, sh * np.sin(th) / height, width / 2, height / 2)
    return kind, p


def texture_rgb(texture: tuple[str, dict], x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Colour (N, 3) float32 (0..255, unclipped) of a layer texture at left-frame points (N,)."""
    kind, p = texture
    x = np.asarray(x, np.float32)
    y = np.asarray(y, np.float32)
    if kind in ("noise", "photo"):
        if kind == "noise":
            flat, th, tw = _noise_bank()[p["bank"]], NOISE_SIZE, NOISE_SIZE
        else:
            flat, th, tw = _photo_bank()[p["bank"]]
        rgb = _bank_lookup(flat, th, tw, p["affine"], x, y)[:, :3] @ p["mix"].astype(np.float32)
        rgb += p["base"].astype(np.float32)
    elif kind in ("stripes", "checks"):
        k = p["sharp"]
        wave = np.ones(x.shape, np.float32)
        for key in ("fu", "fv"):
            if key in p:
                fx, fy, ph = p[key]
                wave = wave * np.sin(2 * np.pi * (fx * x + fy * y + ph)).astype(np.float32)
        t = 0.5 + 0.5 * np.tanh(k * wave) / np.tanh(k)
        rgb = p["c0"].astype(np.float32) + t[:, None] * (p["c1"] - p["c0"]).astype(np.float32)
    elif kind == "ramp":
        fx, fy, off = p["dir"]
        t = np.clip(0.5 + fx * x + fy * y + off, 0, 1).astype(np.float32)
        rgb = p["base"].astype(np.float32) + t[:, None] * (p["c1"] - p["base"]).astype(np.float32)
    elif kind == "flat":
        rgb = np.broadcast_to(p["base"].astype(np.float32), (x.shape[0], 3)).copy()
    else:
        raise ConfigError(f"unknown texture kind {kind!r}")
    if "detail" in p:
        amp, bank, aff = p["detail"]
        rgb += np.float32(amp) * _bank_lookup(_noise_bank()[bank], NOISE_SIZE, NOISE_SIZE, aff, x, y)[:, :3]
    gx, gy, cx, cy = p["shade"]
    shade = (1.0 + gx * (x - cx) + gy * (y - cy)).astype(np.float32)
    return rgb * shade[:, None]


def _sample_photometric(rng, preset: SynthPreset, height, width) -> dict:
    def sym(r):
        return rng.uniform(-r, r) if r > 0 else 0.0

    gamma = rng.uniform(*preset.gamma)
    colour = 1.0 + np.array([sym(preset.color_shift) for _ in range(3)])
    views = []
    for _ in range(2):
        views.append({
            "gain": colour * (1.0 + np.array([sym(preset.lr_gain / 2) for _ in range(3)])),
            "gamma": gamma * (1.0 + sym(preset.lr_gamma / 2)),
            "vignette": rng.uniform(0, preset.lr_vignette) if preset.lr_vignette > 0 else 0.0,
            "vcenter": (rng.uniform(0, width), rng.uniform(0, height)),
            "noise": rng.uniform(*preset.noise_sigma),
        })
    return {"views": views, "blur": rng.uniform(*preset.blur_sigma),
            "noise_seed": int(rng.integers(2 ** 63))}


def sample_scene(preset: str | SynthPreset, height: int, width: int,
                 rng: np.random.Generator) -> Scene:
    """Draw one scene of ``preset`` for an image of ``height x width`` from ``rng``."""
    preset = get_preset(preset)
    lo, hi = preset.disp_range_at(width)
    span = hi - lo
    d_bg = rng.uniform(lo, lo + preset.bg_disp_frac * span)
    b, c = rng.uniform(-preset.bg_slant, preset.bg_slant, 2) if preset.bg_slant > 0 else (0.0, 0.0)
    b, c = _clip_slant(b, c, d_bg, width / 2, height / 2, lo, hi)
    # the right view sees left-frame x up to width - 1 + hi: keep photo seams out of that range
    bg_tex = _sample_texture(rng, preset, (0, width + hi, 0, height), height, width)
    light = preset.lr_light
    layers = [Layer(d_bg - b * width / 2 - c * height / 2, b, c, None, None, bg_tex,
                    (1.0, 1.0 + (rng.uniform(-light, light) if light else 0.0)))]
    n = int(rng.integers(preset.n_objects[0], preset.n_objects[1] + 1))
    for _ in range(n):
        cx, cy = rng.uniform(-0.1 * width, 1.1 * width), rng.uniform(-0.1 * height, 1.1 * height)
        r = float(np.exp(rng.uniform(*np.log(preset.object_radius)))) * height
        shape, bbox = _sample_shape(rng, _choice(rng, preset.shape_weights), cx, cy, r)
        d_under = layers[0].disparity(cx, cy)
        if preset.near_power == 1.0:
            d0 = rng.uniform(min(d_under, hi), hi)
        else:  # skewed towards the layer below: most objects are near it, a few far in front
            base = min(d_under, hi)
            d0 = base + (hi - base) * rng.uniform() ** preset.near_power
        ob, oc = rng.uniform(-preset.slant, preset.slant, 2) if preset.slant > 0 else (0.0, 0.0)
        ob, oc = _clip_slant(ob, oc, d0, (bbox[1] - bbox[0]) / 2, (bbox[3] - bbox[2]) / 2, lo, hi)
        bcx, bcy = (bbox[0] + bbox[1]) / 2, (bbox[2] + bbox[3]) / 2
        tex = _sample_texture(rng, preset, bbox, height, width)
        gains = (1.0, 1.0 + (rng.uniform(-light, light) if light else 0.0))
        layers.append(Layer(d0 - ob * bcx - oc * bcy, ob, oc, shape, bbox, tex, gains))
    photo = _sample_photometric(rng, preset, height, width)
    return Scene(height, width, tuple(layers), photo, preset.name)


# --------------------------------------------------------------------------------------------
# Visibility
# --------------------------------------------------------------------------------------------
def _layer_disp_bounds(layer: Layer) -> tuple[float, float]:
    x0, x1, y0, y1 = layer.bbox
    ds = [layer.disparity(x, y) for x in (x0, x1) for y in (y0, y1)]
    return min(ds), max(ds)


def visible_grid(scene: Scene, xs: np.ndarray, ys: np.ndarray, view: str):
    """Visible layer on the grid ``xs`` (columns, sorted) x ``ys`` (rows, sorted) of ``view``.

    Returns (label int16 h,w; left-frame x float64 h,w; disparity float64 h,w). For the right
    view ``xs`` are right-image coordinates u and the returned x solves x - d(x, y) = u.
    """
    return _visible_grid(scene, xs, ys, view)[:3]


def _visible_grid(scene: Scene, xs: np.ndarray, ys: np.ndarray, view: str):
    """:func:`visible_grid` plus each object's grid window {k: (r0, r1, c0, c1)}."""
    boxes = {}
    X = xs[None, :]
    Y = ys[:, None]
    shape = (len(ys), len(xs))
    bg = scene.layers[0]
    xl = np.broadcast_to(X, shape).copy() if view == "left" else \
        np.broadcast_to(bg.solve_right(X, Y), shape).copy()
    disp = bg.disparity(xl, Y)
    label = np.zeros(shape, np.int16)
    for k, layer in enumerate(scene.layers[1:], 1):
        x0, x1, y0, y1 = layer.bbox
        if view == "right":
            dlo, dhi = _layer_disp_bounds(layer)
            x0, x1 = x0 - dhi, x1 - dlo
        c0, c1 = np.searchsorted(xs, x0 - 1e-6), np.searchsorted(xs, x1 + 1e-6, "right")
        r0, r1 = np.searchsorted(ys, y0 - 1e-6), np.searchsorted(ys, y1 + 1e-6, "right")
        if c0 >= c1 or r0 >= r1:
            continue
        Xs, Ys = xs[None, c0:c1], ys[r0:r1, None]
        xk = np.broadcast_to(Xs if view == "left" else layer.solve_right(Xs, Ys), (r1 - r0, c1 - c0))
        dk = layer.disparity(xk, Ys)
        upd = layer.contains(xk, np.broadcast_to(Ys, xk.shape)) & (dk > disp[r0:r1, c0:c1])
        np.copyto(disp[r0:r1, c0:c1], dk, where=upd)
        np.copyto(xl[r0:r1, c0:c1], xk, where=upd)
        label[r0:r1, c0:c1][upd] = k
        boxes[k] = (r0, r1, c0, c1)
    return label, xl, disp, boxes


def visible_points(scene: Scene, u: np.ndarray, y: np.ndarray, view: str):
    """Visible layer at arbitrary points (u, y) (equal-shape arrays) of ``view``.

    Same rule and outputs as :func:`visible_grid` (label, left-frame x, disparity).
    """
    u = np.asarray(u, np.float64)
    y = np.broadcast_to(np.asarray(y, np.float64), u.shape)
    bg = scene.layers[0]
    xl = u.copy() if view == "left" else bg.solve_right(u, y)
    disp = bg.disparity(xl, y)
    label = np.zeros(u.shape, np.int16)
    for k, layer in enumerate(scene.layers[1:], 1):
        x0, x1, y0, y1 = layer.bbox
        if view == "right":
            dlo, dhi = _layer_disp_bounds(layer)
            x0, x1 = x0 - dhi, x1 - dlo
        idx = np.nonzero((u >= x0 - 1e-6) & (u <= x1 + 1e-6) & (y >= y0 - 1e-6) & (y <= y1 + 1e-6))
        if not idx[0].size:
            continue
        us, ys = u[idx], y[idx]
        xk = us if view == "left" else layer.solve_right(us, ys)
        dk = layer.disparity(xk, ys)
        upd = layer.contains(xk, ys) & (dk > disp[idx])
        sel = tuple(i[upd] for i in idx)
        disp[sel], xl[sel], label[sel] = dk[upd], xk[upd], k
    return label, xl, disp


# --------------------------------------------------------------------------------------------
# Rendering
# --------------------------------------------------------------------------------------------
def _shade_view(scene: Scene, label, xl, ys, boxes, view_index: int, light: bool) -> np.ndarray:
    """Colour (h, w, 3) float32 of the visible layers' textures at (xl, y) (with light gains)."""
    img = np.empty(label.shape + (3,), np.float32)
    Y = np.broadcast_to(ys[:, None], label.shape)
    for k, layer in enumerate(scene.layers):
        win = (slice(None), slice(None))
        if k:
            if k not in boxes:
                continue
            r0, r1, c0, c1 = boxes[k]
            win = (slice(r0, r1), slice(c0, c1))
        mask = label[win] == k
        if not mask.any():
            continue
        rgb = texture_rgb(layer.texture, xl[win][mask], Y[win][mask])
        if light and layer.gains[view_index] != 1.0:
            rgb *= np.float32(layer.gains[view_index])
        img[win][mask] = rgb
    return img


def _box_down(img: np.ndarray, s: int) -> np.ndarray:
    """Average s x s blocks of (h*s, w*s, 3)."""
    if s == 1:
        return img
    if s == 2:
        out = img[0::2, 0::2] + img[0::2, 1::2]
        out += img[1::2, 0::2]
        out += img[1::2, 1::2]
        return out * np.float32(0.25)
    h, w = img.shape[0] // s, img.shape[1] // s
    return img.reshape(h, s, w, s, 3).mean(axis=(1, 3))


def _gaussian_blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Separable Gaussian blur of (h, w, 3) with reflected borders."""
    if sigma <= 0:
        return img
    rad = max(1, int(np.ceil(3 * sigma)))
    t = np.arange(-rad, rad + 1, dtype=np.float32)
    ker = np.exp(-0.5 * (t / sigma) ** 2)
    ker /= ker.sum()
    for axis in (0, 1):
        pad = [(0, 0)] * 3
        pad[axis] = (rad, rad)
        p = np.pad(img, pad, mode="reflect")
        n = img.shape[axis]
        acc = np.zeros_like(img)
        for i, w in enumerate(ker):
            acc += w * (p[i:i + n] if axis == 0 else p[:, i:i + n])
        img = acc
    return img


def _degrade(img: np.ndarray, photo: dict, view: int, rng: np.random.Generator) -> np.ndarray:
    """Camera model on (h, w, 3) 0..255: vignetting, gain, gamma, blur, noise."""
    h, w = img.shape[:2]
    v = photo["views"][view]
    if v["vignette"] > 0:
        cx, cy = v["vcenter"]
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - cx) ** 2 + (yy - cy) ** 2) / float(h * h + w * w)
        img = img * (1.0 - v["vignette"] * r2)[..., None]
    img = np.clip(img * v["gain"].astype(np.float32), 0, 255)
    if v["gamma"] != 1.0:
        img = 255.0 * (img / 255.0) ** np.float32(v["gamma"])
    img = _gaussian_blur(img.astype(np.float32), photo["blur"])
    if v["noise"] > 0:
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * np.float32(v["noise"])
    return img


def render_scene(scene: Scene, degrade: bool = True, supersample: int = 2) -> dict[str, np.ndarray]:
    """Render both views and the exact labels of ``scene``.

    Returns left, right (uint8 H,W,3), disp, disp_right (float32 H,W, px), nocc, nocc_right
    (bool H,W), layer (int16 H,W: visible layer of each left pixel). ``degrade=False`` gives the
    clean pair: no camera model (vignetting, gain, gamma, blur, noise) and no view-dependent
    lighting, so the views differ by geometry only;
    ``supersample`` sub-samples per pixel and axis (2: anti-aliased; 1: point samples).
    """
    H, W = scene.height, scene.width
    s = int(supersample)
    offs = (np.arange(s) + 0.5) / s - 0.5
    xs2 = (np.arange(W)[:, None] + offs[None, :]).ravel()
    ys2 = (np.arange(H)[:, None] + offs[None, :]).ravel()
    rng = np.random.default_rng(scene.photometric.get("noise_seed", 0))
    images = []
    for vi, view in enumerate(("left", "right")):
        label, xl, _, boxes = _visible_grid(scene, xs2, ys2, view)
        img = _box_down(_shade_view(scene, label, xl, ys2, boxes, vi, degrade), s)
        if degrade:
            img = _degrade(img, scene.photometric, vi, rng)
        images.append(np.clip(np.rint(img), 0, 255).astype(np.uint8))
    xs, ys = np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64)
    lab_l, x_l, d_l = visible_grid(scene, xs, ys, "left")
    lab_r, x_r, d_r = visible_grid(scene, xs, ys, "right")
    Y = np.broadcast_to(ys[:, None], (H, W))
    u = x_l - d_l
    lab_u, x_u, _ = visible_points(scene, u, Y, "right")
    nocc = (lab_u == lab_l) & (np.abs(x_u - x_l) <= NOCC_TOL) & (u >= 0) & (u <= W - 1)
    xr = np.broadcast_to(xs[None, :], (H, W)) + d_r  # left point seen by each right pixel
    lab_x, _, _ = visible_points(scene, xr, Y, "left")
    nocc_r = (lab_x == lab_r) & (np.abs(xr - x_r) <= NOCC_TOL) & (xr >= 0) & (xr <= W - 1)
    return {"left": images[0], "right": images[1], "disp": d_l.astype(np.float32),
            "disp_right": d_r.astype(np.float32), "nocc": nocc, "nocc_right": nocc_r,
            "layer": lab_l}


def _as_rng(seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def render_pair(preset: str | SynthPreset, height: int, width: int, seed=0,
                degrade: bool = True) -> dict[str, np.ndarray]:
    """Draw and render one scene: see :func:`render_scene` for the returned arrays.

    ``seed``: int, ``numpy.random.SeedSequence`` or ``Generator``; the same seed gives the same
    pair. ``degrade=False`` gives the clean pair of the same scene (no camera model).
    """
    _check_size(height, width)
    scene = sample_scene(preset, height, width, _as_rng(seed))
    return render_scene(scene, degrade=degrade)


def _check_size(height: int, width: int) -> None:
    if int(height) != height or int(width) != width or height < 8 or width < 8:
        raise InputError(f"synthetic image size must be integers >= 8, got {height}x{width}")


def sample_seed(seed: int, index: int, preset_name: str) -> np.random.SeedSequence:
    """Seed of sample ``index`` of a dataset: independent of every other index."""
    return np.random.SeedSequence([int(seed), int(index), zlib.crc32(preset_name.encode())])


# --------------------------------------------------------------------------------------------
# Dataset and files
# --------------------------------------------------------------------------------------------
def pair_to_sample(pair: dict[str, np.ndarray], name: str, labels: bool = True,
                   meta: dict | None = None) -> StereoSample:
    """Convert :func:`render_pair` arrays to a :class:`StereoSample` (right-view labels in meta)."""
    def img(a):  # H,W,3 uint8 -> 3,H,W float32
        return torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1))).float()

    def mapt(a):  # H,W -> 1,H,W
        return torch.from_numpy(np.ascontiguousarray(a))[None]

    meta = dict(meta or {})
    if not labels:
        return StereoSample(img(pair["left"]), img(pair["right"]), name=name, dataset="synthetic",
                            meta=meta)
    disp = mapt(pair["disp"])
    meta.update(disp_right=mapt(pair["disp_right"]), nocc_right=mapt(pair["nocc_right"]),
                valid_right=torch.ones_like(disp, dtype=torch.bool))
    return StereoSample(img(pair["left"]), img(pair["right"]), disp,
                        torch.ones_like(disp, dtype=torch.bool), mapt(pair["nocc"]), name,
                        "synthetic", 1.0, meta)


@register_dataset("synthetic", "procedural stereo pairs with exact dense disparity and nocc, "
                               f"rendered on the fly (presets: {', '.join(PRESETS)})")
class SyntheticStereo(torch.utils.data.Dataset):
    """``n`` synthetic pairs of ``preset`` at ``size`` = (H, W), rendered on demand (no disk).

    Sample ``i`` is seeded by (seed, i, preset name) only, so any index is reproducible on its
    own. ``labels=False`` returns unlabelled samples. Labelled samples carry the right view's
    ``disp_right``, ``valid_right`` and ``nocc_right`` (1,H,W) in ``meta`` (for flips and LRC).
    """

    def __init__(self, preset: str | SynthPreset = "source", n: int = 100,
                 size: tuple[int, int] = (128, 256), seed: int = 0, labels: bool = True,
                 degrade: bool = True):
        self.preset = get_preset(preset)
        if int(n) != n or n < 0:
            raise ConfigError(f"synthetic dataset size n must be a non-negative integer, got {n!r}")
        self.n, self.size, self.seed = int(n), (int(size[0]), int(size[1])), int(seed)
        _check_size(*self.size)
        self.labels, self.degrade = bool(labels), bool(degrade)

    def __len__(self) -> int:
        return self.n

    def name_of(self, index: int) -> str:
        return f"synthetic_{self.preset.name}_{index:06d}"

    def __getitem__(self, index: int) -> StereoSample:
        index = int(index)
        if index < 0:
            index += self.n
        if not 0 <= index < self.n:
            raise IndexError(f"index {index} out of range for {self.n} synthetic pairs")
        pair = render_pair(self.preset, *self.size, seed=sample_seed(self.seed, index, self.preset.name),
                           degrade=self.degrade)
        return pair_to_sample(pair, self.name_of(index), self.labels,
                              {"preset": self.preset.name, "index": index, "seed": self.seed})


def write_dataset(out_dir: str | Path, preset: str | SynthPreset = "source", n: int = 100,
                  size: tuple[int, int] = (128, 256), seed: int = 0, progress: bool = True,
                  right_disp: bool = False, degrade: bool = True) -> Path:
    """Render ``n`` pairs into the generic folder layout and return ``out_dir``.

    Layout: ``left/NNNNNN.png``, ``right/NNNNNN.png`` (RGB), ``disp/NNNNNN.pfm`` (float32 px),
    ``nocc/NNNNNN.png`` (255 = visible in both views, 0 = occluded), optionally
    ``disp_right/NNNNNN.pfm``, plus ``synth.json`` (preset, size, seed, n). Pair ``i`` is the
    same as ``SyntheticStereo(preset, n, size, seed)[i]``.
    """
    from PIL import Image

    from cststereo.io import write_pfm

    preset = get_preset(preset)
    height, width = int(size[0]), int(size[1])
    _check_size(height, width)
    out = Path(out_dir)
    subdirs = ["left", "right", "disp", "nocc"] + (["disp_right"] if right_disp else [])
    for sub in subdirs:
        (out / sub).mkdir(parents=True, exist_ok=True)
    indices = range(int(n))
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"synth {preset.name}", unit="pair")
    for i in indices:
        pair = render_pair(preset, height, width, seed=sample_seed(seed, i, preset.name),
                           degrade=degrade)
        stem = f"{i:06d}"
        Image.fromarray(pair["left"]).save(out / "left" / f"{stem}.png")
        Image.fromarray(pair["right"]).save(out / "right" / f"{stem}.png")
        Image.fromarray(pair["nocc"].astype(np.uint8) * 255).save(out / "nocc" / f"{stem}.png")
        write_pfm(out / "disp" / f"{stem}.pfm", pair["disp"])
        if right_disp:
            write_pfm(out / "disp_right" / f"{stem}.pfm", pair["disp_right"])
    info = {"generator": "cststereo.data.synthetic", "preset": preset.to_dict(), "n": int(n),
            "size": [height, width], "seed": int(seed), "degrade": bool(degrade)}
    (out / "synth.json").write_text(json.dumps(info, indent=2))
    return out
