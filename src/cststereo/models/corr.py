"""1-D correlation pyramids of RAFT-Stereo, pure PyTorch, no grid_sample.

Both backends return, for each left pixel at x-coordinate ``c`` (``coords``: B,1,h,w, absolute
x position in the right feature map, in low-res pixels), ``levels * (2r+1)`` values: for level
``i`` and offset ``k`` in -r..r, the correlation of the left feature with the right features
(average-pooled 2**i times along W) linearly interpolated at ``c / 2**i + k``, zero outside the
row. Channels are level-major, exactly like the authors' ``CorrBlock1D``. Correlations are dot
products scaled by 1/sqrt(C).

Because every offset is an integer, all 2r+1 samples of a level share one fractional part:
both backends read the 2r+2 integer taps ``floor(c / 2**i) + (-r .. r+1)`` and blend neighbours.

* ``reg``: all-pairs volume B,h,w,w' per level, built once; lookup = gather (memory ~ h*w*w').
* ``alt``: no volume; each tap is a dot product with gathered right features (memory ~ C*h*w per tap).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def pool_width(x: torch.Tensor) -> torch.Tensor:
    """Average adjacent pairs along the last axis (odd last element dropped, like avg_pool2d).

    A row narrower than 2 becomes empty (every lookup of that level then reads 0).
    """
    w = x.shape[-1] // 2
    if w == 0:
        return x[..., :0]
    return F.avg_pool1d(x.reshape(-1, 1, x.shape[-1]), kernel_size=2, stride=2).reshape(*x.shape[:-1], w)


def _taps(coords: torch.Tensor, level: int, radius: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Integer tap indices (shifted by +1 for a one-column zero pad) and the blend weight.

    coords: B,1,h,w absolute x in level-0 pixels. Returns idx B,h,w,2r+2 (long, in 0..width+1,
    where 0 and width+1 are the zero columns) and frac B,h,w,1.
    """
    c = coords[:, 0] / (2 ** level)  # B,h,w
    # Clamp far-out positions: every tap stays outside the row, so the result (0) is unchanged.
    c = c.clamp(-(radius + 2.0), width + radius + 1.0)
    base = torch.floor(c)
    frac = (c - base).unsqueeze(-1)  # B,h,w,1
    offsets = torch.arange(-radius, radius + 2, device=coords.device)
    idx = base.long().unsqueeze(-1) + offsets + 1  # B,h,w,2r+2
    return idx.clamp_(0, width + 1), frac


def _blend(taps: torch.Tensor, frac: torch.Tensor) -> torch.Tensor:
    """taps B,h,w,2r+2 -> linear interpolation at the 2r+1 offsets: B,h,w,2r+1."""
    return taps[..., :-1] * (1 - frac) + taps[..., 1:] * frac


class CorrPyramid1D:
    """``reg`` backend: all-pairs correlation volume, pooled along the right image's width."""

    def __init__(self, fmap1: torch.Tensor, fmap2: torch.Tensor, *, levels: int, radius: int,
                 scale: float | None = None):
        # fmap1, fmap2: B,C,h,w; scale: None = 1/sqrt(C) (RAFT-Stereo), 1.0 = unnormalised (IGEV)
        self.levels, self.radius = levels, radius
        c = fmap1.shape[1]
        f1 = fmap1.permute(0, 2, 3, 1)  # B,h,w,C
        f2 = fmap2.permute(0, 2, 1, 3)  # B,h,C,w2
        vol = torch.matmul(f1, f2)  # B,h,w,w2
        if scale is None or scale != 1.0:
            vol = vol / math.sqrt(c) if scale is None else vol * scale
        self.pyramid = []  # each B,h,w,w2_i+2 (a zero column each side)
        for i in range(levels):
            if i > 0:
                vol = pool_width(vol)
            self.pyramid.append(F.pad(vol, (1, 1)))

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        """coords B,1,h,w -> correlation features B,levels*(2r+1),h,w."""
        out = []
        for i, vol in enumerate(self.pyramid):
            idx, frac = _taps(coords, i, self.radius, vol.shape[-1] - 2)
            out.append(_blend(torch.gather(vol, 3, idx), frac))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2)


class AltCorr1D:
    """``alt`` backend: correlations computed on the fly from gathered right-feature rows.

    Features are kept channels-last (B,h,w,C) so that each tap gathers whole C-vectors; the
    transient memory is one B,h,w,C tensor per tap instead of a B,h,w,w' volume.
    """

    def __init__(self, fmap1: torch.Tensor, fmap2: torch.Tensor, *, levels: int, radius: int):
        self.levels, self.radius = levels, radius
        self.fmap1 = (fmap1 / math.sqrt(fmap1.shape[1])).permute(0, 2, 3, 1)  # B,h,w,C
        self.fmap2 = []  # each (B*h*(w2_i+2), C): rows of the right features with a zero column each side
        self.widths = []
        for i in range(levels):
            if i > 0:
                fmap2 = pool_width(fmap2)
            padded = F.pad(fmap2, (1, 1)).permute(0, 2, 3, 1)  # B,h,w2_i+2,C
            self.widths.append(padded.shape[2])
            self.fmap2.append(padded.reshape(-1, padded.shape[3]))

    def __call__(self, coords: torch.Tensor) -> torch.Tensor:
        """coords B,1,h,w -> correlation features B,levels*(2r+1),h,w."""
        b, h, w, c = self.fmap1.shape
        rows = torch.arange(b * h, device=coords.device).view(b, h, 1, 1)
        out = []
        for i, (rows2, w2) in enumerate(zip(self.fmap2, self.widths)):
            idx, frac = _taps(coords, i, self.radius, w2 - 2)
            flat = idx + rows * w2  # B,h,w,2r+2 row numbers in rows2
            taps = [(rows2.index_select(0, flat[..., j].reshape(-1)).view(b, h, w, c) * self.fmap1).sum(-1)
                    for j in range(flat.shape[-1])]  # each B,h,w
            out.append(_blend(torch.stack(taps, dim=-1), frac))
        return torch.cat(out, dim=-1).permute(0, 3, 1, 2)


CORR_IMPLEMENTATIONS = {"reg": CorrPyramid1D, "alt": AltCorr1D}
