"""Domains of synthetic scenes: :class:`SynthPreset` (the ranges a scene is drawn from), the named
:data:`PRESETS` and :func:`get_preset`; the shape and texture kinds a preset may weight, the slant
bound, and ``_choice``, the weighted draw of one kind that shape and texture sampling share.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from cststereo.errors import ConfigError


SHAPES = ("ellipse", "polygon", "blob", "thin")
TEXTURES = ("noise", "photo", "stripes", "checks", "ramp", "flat")
MAX_SLANT = 0.45  # |b| and |c| are clipped to this (the right-view solve divides by 1 - b)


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


def _choice(rng: np.random.Generator, pairs: tuple[tuple[str, float], ...]) -> str:
    names = [k for k, _ in pairs]
    w = np.asarray([v for _, v in pairs], np.float64)
    return names[int(rng.choice(len(names), p=w / w.sum()))]
