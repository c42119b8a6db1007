"""Resizing a pair and its disparity between the input size and a network's working size.

One definition for every layer that runs a network at another scale (evaluation with ``scale``,
the CST teacher's multi-scale passes, the self-training's enlarged images): the working size is
the input size times ``scale``, rounded; disparity is horizontal, so a map resized from width w to
W is multiplied by W / w (the ratio actually applied, which is 1/scale only when W * scale is whole).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def scaled_size(height: int, width: int, scale: float) -> tuple[int, int]:
    """The size ``scale`` resizes a ``height`` x ``width`` image to (rounded, at least 1 px)."""
    return max(1, round(height * scale)), max(1, round(width * scale))


def resize_image(img: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinear resize of a B,C,H,W image; antialiased when shrinking."""
    shrink = size[0] < img.shape[-2] or size[1] < img.shape[-1]
    return F.interpolate(img, size=size, mode="bilinear", align_corners=False, antialias=shrink)


def resize_view(img: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """A B,3,H,W view (0..255) at ``size`` for a network run at another scale: bilinear with
    antialiasing, as float32, clamped to 0..255 (antialiasing overshoots at sharp edges)."""
    return F.interpolate(img.float(), size=size, mode="bilinear", antialias=True,
                         align_corners=False).clamp_(0.0, 255.0)


def resize_disparity(disp: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """B,1,h,w disparity in working pixels -> B,1,height,width in input pixels (bilinear)."""
    h, w = disp.shape[-2:]
    if (h, w) == (height, width):
        return disp
    up = F.interpolate(disp.float(), size=(height, width), mode="bilinear", align_corners=False)
    return up * (width / w)
