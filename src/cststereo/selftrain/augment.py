"""Strong photometric augmentation of the student's input (method.md 5, paper supplement 3.1).

Geometry never changes, so the teacher's pseudo-label and weights stay aligned. Parameters are
sampled once per sample from an explicit ``torch.Generator`` (:func:`sample_params`) and can be
replayed (:func:`apply_params`); the noise has its own recorded seed. Images are B,3,H,W float
in 0..255 (RGB) in and out; outputs are clamped to 0..255; inputs are not modified.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from cststereo.errors import ConfigError, InputError, check_shape

_GRAY = (0.299, 0.587, 0.114)


@dataclass(frozen=True)
class StrongAugConfig:
    """Ranges are (low, high) of a uniform draw; probabilities are per sample.

    saturation: blend factor with the grey image (0 = grey, 1 = unchanged), both views.
    brightness: multiplicative factor, both views.
    occlusion_prob / occlusion_frac: a rectangle of the RIGHT view, each side a U(frac) fraction
        of the image side, replaced by its own mean colour.
    blur_prob / blur_sigma: Gaussian blur (px), same sigma on both views.
    noise_prob / noise_std: additive Gaussian noise (0..255 units), independent per view/pixel.
    enabled: self-training augments the student's input only when True (``augment.enabled``).
    """

    saturation: tuple[float, float] = (0.0, 1.4)
    brightness: tuple[float, float] = (0.8, 1.2)
    occlusion_prob: float = 1.0
    occlusion_frac: tuple[float, float] = (0.1, 0.3)
    blur_prob: float = 0.5
    blur_sigma: tuple[float, float] = (0.1, 2.0)
    noise_prob: float = 0.5
    noise_std: tuple[float, float] = (1.0, 8.0)
    enabled: bool = True

    def __post_init__(self) -> None:
        for name in ("saturation", "brightness", "occlusion_frac", "blur_sigma", "noise_std"):
            lo, hi = getattr(self, name)
            if not 0.0 <= lo <= hi:
                raise ConfigError(f"augment {name}: need 0 <= low <= high, got {(lo, hi)}")
        if self.occlusion_frac[1] > 1.0:
            raise ConfigError(f"augment occlusion_frac must be <= 1, got {self.occlusion_frac}")
        for name in ("occlusion_prob", "blur_prob", "noise_prob"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"augment {name} must be in [0, 1], got {getattr(self, name)}")


@dataclass(frozen=True)
class AugParams:
    """The draws of one sample. occlusion = (top, left, height, width) px on the right view."""

    saturation: float
    brightness: float
    occlusion: tuple[int, int, int, int] | None
    blur_sigma: float | None
    noise_std: float | None
    noise_seed: int


def _uniform(u: float, bounds: tuple[float, float]) -> float:
    return bounds[0] + u * (bounds[1] - bounds[0])


def _sample_one(height: int, width: int, cfg: StrongAugConfig, g: torch.Generator) -> AugParams:
    u = torch.rand(11, generator=g, device=g.device).tolist()
    seed = int(torch.randint(0, 2**62, (1,), generator=g, device=g.device))
    occ = None
    if u[2] < cfg.occlusion_prob:
        oh = max(1, min(height, round(_uniform(u[3], cfg.occlusion_frac) * height)))
        ow = max(1, min(width, round(_uniform(u[4], cfg.occlusion_frac) * width)))
        occ = (min(int(u[5] * (height - oh + 1)), height - oh),
               min(int(u[6] * (width - ow + 1)), width - ow), oh, ow)
    blur = _uniform(u[8], cfg.blur_sigma) if u[7] < cfg.blur_prob else None
    noise = _uniform(u[10], cfg.noise_std) if u[9] < cfg.noise_prob else None
    return AugParams(saturation=_uniform(u[0], cfg.saturation), brightness=_uniform(u[1], cfg.brightness),
                     occlusion=occ, blur_sigma=blur, noise_std=noise, noise_seed=seed)


def sample_params(batch: int, height: int, width: int, cfg: StrongAugConfig,
                  generator: torch.Generator) -> list[AugParams]:
    """Draw the parameters of ``batch`` samples of size height x width, in order."""
    return [_sample_one(height, width, cfg, generator) for _ in range(batch)]


def adjust_saturation(img: torch.Tensor, factor: float) -> torch.Tensor:
    """Blend a 3,H,W RGB image with its grey version: grey + factor * (img - grey)."""
    w = torch.tensor(_GRAY, dtype=img.dtype, device=img.device).view(3, 1, 1)
    gray = (img * w).sum(dim=0, keepdim=True)  # 1,H,W
    return (gray + factor * (img - gray)).clamp(0.0, 255.0)


def occlude(img: torch.Tensor, box: tuple[int, int, int, int]) -> torch.Tensor:
    """Replace the rectangle (top, left, height, width) of a 3,H,W image by its mean colour."""
    top, left, h, w = box
    out = img.clone()
    region = out[:, top:top + h, left:left + w]
    region[:] = region.mean(dim=(1, 2), keepdim=True)
    return out


def gaussian_blur(img: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of a C,H,W image, radius ceil(3 sigma), replicate borders."""
    radius = max(1, math.ceil(3.0 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=img.dtype, device=img.device)
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    k = k / k.sum()
    c = img.shape[0]
    out = F.pad(img.unsqueeze(0), (radius, radius, radius, radius), mode="replicate")  # 1,C,H+2r,W+2r
    out = F.conv2d(out, k.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    out = F.conv2d(out, k.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)
    return out[0]


def _apply_one(left: torch.Tensor, right: torch.Tensor, p: AugParams) -> tuple[torch.Tensor, torch.Tensor]:
    views = [adjust_saturation(v, p.saturation) for v in (left, right)]
    views = [(v * p.brightness).clamp(0.0, 255.0) for v in views]
    if p.occlusion is not None:
        views[1] = occlude(views[1], p.occlusion)
    if p.blur_sigma is not None:
        views = [gaussian_blur(v, p.blur_sigma) for v in views]
    if p.noise_std is not None:
        g = torch.Generator().manual_seed(p.noise_seed)
        noise = torch.randn((2,) + tuple(left.shape), generator=g).to(left.device, left.dtype)
        views = [v + p.noise_std * n for v, n in zip(views, noise)]
    return views[0].clamp(0.0, 255.0), views[1].clamp(0.0, 255.0)


def apply_params(left: torch.Tensor, right: torch.Tensor, params: list[AugParams]
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply recorded per-sample parameters to B,3,H,W views; returns new B,3,H,W tensors."""
    dims = check_shape("left", left, ("B", 3, "H", "W"))
    check_shape("right", right, tuple(left.shape))
    if len(params) != dims["B"]:
        raise InputError(f"augment: {len(params)} parameter sets for a batch of {dims['B']}")
    pairs = [_apply_one(left[i].float(), right[i].float(), p) for i, p in enumerate(params)]
    return torch.stack([a for a, _ in pairs]), torch.stack([b for _, b in pairs])


def strong_augment(left: torch.Tensor, right: torch.Tensor, generator: torch.Generator,
                   cfg: StrongAugConfig = StrongAugConfig()
                   ) -> tuple[torch.Tensor, torch.Tensor, list[AugParams]]:
    """Sample and apply the strong augmentation; returns (left B,3,H,W, right B,3,H,W, params)."""
    dims = check_shape("left", left, ("B", 3, "H", "W"))
    params = sample_params(dims["B"], dims["H"], dims["W"], cfg, generator)
    aug_left, aug_right = apply_params(left, right, params)
    return aug_left, aug_right, params
