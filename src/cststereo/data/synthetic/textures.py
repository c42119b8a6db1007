"""Layer textures of the synthetic scenes: the texture banks (band-limited noise fields and
scikit-image photos, built once per process, deterministic), their bilinear wrap-around lookup,
the random draw of one layer's texture from a preset (``_sample_texture``) and
:func:`texture_rgb`, which evaluates a texture at real-valued left-frame points so that both
views sample one continuous function.
"""
from __future__ import annotations

import functools
from typing import Any

import numpy as np

from cststereo.data.synthetic.presets import SynthPreset, _choice
from cststereo.errors import ConfigError


# Photos bundled with scikit-image. The Motorcycle pair is the evaluation target: never a texture.
PHOTO_NAMES = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry",
               "hubble_deep_field", "retina", "brick", "grass", "gravel")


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
# Texture sampling and evaluation
# --------------------------------------------------------------------------------------------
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
