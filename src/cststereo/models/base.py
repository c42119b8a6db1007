"""The adapter every stereo model in the package derives from.

:class:`StereoModel` owns the public calling convention: images in 0..255, any size, POSITIVE
disparity out, the same :class:`~cststereo.types.StereoOutput` in training and evaluation.
Input checks, padding to the network's divisor and unpadding live here, once; a subclass only
implements :meth:`StereoModel.forward_padded` on an already padded pair.
"""
from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from cststereo.errors import InputError, check_same_size
from cststereo.types import StereoOutput


def centred_padding(height: int, width: int, divisor: int) -> tuple[int, int, int, int]:
    """Padding ``(left, right, top, bottom)`` that makes H and W multiples of ``divisor``.

    Centred like RAFT-Stereo's ``InputPadder`` (the odd pixel goes right/bottom).
    """
    pad_h = (-height) % divisor
    pad_w = (-width) % divisor
    return pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2


def pad_images(x: torch.Tensor, pad: tuple[int, int, int, int]) -> torch.Tensor:
    """Replicate-pad ``x`` (B,C,H,W) by ``pad`` = (left, right, top, bottom)."""
    if not any(pad):
        return x
    return F.pad(x, pad, mode="replicate")


def unpad(x: torch.Tensor, pad: tuple[int, int, int, int]) -> torch.Tensor:
    """Crop the padding ``(left, right, top, bottom)`` off ``x`` (..., H, W)."""
    left, right, top, bottom = pad
    h, w = x.shape[-2:]
    return x[..., top:h - bottom, left:w - right]


def check_disp_init(disp_init: Any, b: int, h: int, w: int) -> torch.Tensor:
    """``disp_init`` as float32 if it is a B,1,h,w tensor (low-res grid of the padded input), else InputError."""
    if not isinstance(disp_init, torch.Tensor) or tuple(disp_init.shape) != (b, 1, h, w):
        got = tuple(disp_init.shape) if isinstance(disp_init, torch.Tensor) else type(disp_init).__name__
        raise InputError(f"disp_init: expected low-res disparity of shape {(b, 1, h, w)} "
                         f"(padded input / factor), got {got}")
    return disp_init.float()


class StereoModel(nn.Module):
    """Base class: a stereo network with the package's calling convention.

    Attributes set by subclasses:
        name: the registered name (set by :func:`~cststereo.models.create_model`).
        config: dict of the constructor keyword arguments (JSON-able, enough to rebuild).
        divisor: the padded input size must be a multiple of this.
        min_size: smallest accepted input height and width, in pixels.
        train_iters / eval_iters: default number of update iterations in train / eval mode.
    """

    name: str = ""
    divisor: int = 32
    min_size: int = 32
    train_iters: int = 1
    eval_iters: int = 1

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.config = dict(config)

    # ------------------------------------------------------------------ public API
    def forward(self, left: torch.Tensor, right: torch.Tensor, iters: int | None = None,
                disp_init: torch.Tensor | None = None) -> StereoOutput:
        """Predict the disparity of the left image.

        left, right: B,3,H,W float, RGB 0..255, any H, W >= ``min_size``.
        iters: update iterations; default ``train_iters`` in train mode, ``eval_iters`` in eval.
        disp_init: optional B,1,h,w POSITIVE low-resolution disparity (in low-res pixels) on the
            padded grid (h = padded H / factor), used to initialise the iterations.
        Returns StereoOutput with disp B,1,H,W (px, positive), disp_iters (one B,1,H,W per
        iteration, last == disp) and model-specific ``aux`` (see the subclass).
        """
        self.check_inputs(left, right)
        if iters is None:
            iters = self.train_iters if self.training else self.eval_iters
        if int(iters) < 1:
            raise InputError(f"iters must be >= 1, got {iters}")
        pad = centred_padding(left.shape[-2], left.shape[-1], self.divisor)
        disp_iters, aux = self.forward_padded(pad_images(left, pad), pad_images(right, pad),
                                              iters=int(iters), disp_init=disp_init)
        disp_iters = [unpad(d, pad) for d in disp_iters]  # each B,1,H,W
        aux["pad"] = pad
        return StereoOutput(disp=disp_iters[-1], disp_iters=disp_iters, aux=aux)

    def forward_padded(self, left: torch.Tensor, right: torch.Tensor, *, iters: int,
                       disp_init: torch.Tensor | None) -> tuple[list[torch.Tensor], dict[str, Any]]:
        """Subclass hook: padded B,3,H',W' pair -> (list of B,1,H',W' positive disparities, aux)."""
        raise NotImplementedError

    def check_inputs(self, left: Any, right: Any) -> None:
        """Raise :class:`InputError` unless left/right are equal-size float B,3,H,W tensors."""
        for label, img in (("left", left), ("right", right)):
            if not isinstance(img, torch.Tensor):
                raise InputError(f"{label}: expected a torch.Tensor, got {type(img).__name__}")
            if img.dim() != 4 or img.shape[1] != 3:
                raise InputError(f"{label}: expected shape B,3,H,W (RGB), got {tuple(img.shape)}")
            if not img.is_floating_point():
                raise InputError(f"{label}: expected a float tensor with values 0..255, got {img.dtype}; "
                                 "convert with .float()")
            if not bool(torch.isfinite(img).all()):
                raise InputError(f"{label}: the image holds NaN or inf values")
        check_same_size("left", left, "right", right)
        if left.shape[0] != right.shape[0]:
            raise InputError(f"left and right batch sizes differ: {left.shape[0]} vs {right.shape[0]}")
        h, w = left.shape[-2:]
        if h < self.min_size or w < self.min_size:
            raise InputError(f"images of {h}x{w} are too small for {self.name or type(self).__name__}: "
                             f"the minimum is {self.min_size}x{self.min_size} pixels")

    def num_predictions(self, iters: int) -> int:
        """len(disp_iters) of a call with ``iters`` update iterations in the current mode."""
        return int(iters)

    def num_parameters(self) -> int:
        """Number of parameters (duplicated registrations counted once)."""
        return sum(p.numel() for p in self.parameters())
