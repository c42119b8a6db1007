"""Scene description and sampling: :class:`Layer` (an affine-disparity surface with a support, a
texture and per-view light gains), :class:`Scene`, the object supports (ellipse, star polygon,
blob, thin bar) and their inside test, slant clipping, the photometric (camera) draw and
:func:`sample_scene`, which draws one scene of a preset from a random generator.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from cststereo.data.synthetic.presets import MAX_SLANT, SynthPreset, _choice, get_preset
from cststereo.data.synthetic.textures import _sample_texture
from cststereo.errors import ConfigError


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
