"""Label-free checkpoint selection: a score computed from unlabelled stereo pairs alone.

A checkpoint whose disparity is right makes the two views agree: the right view, sampled at
``x - d(x)``, reproduces the left view, and the left and right disparity maps are consistent.
:func:`unsupervised_score` turns both into one number in one unit (lower is better):

* both views are converted to grey and locally normalised (zero mean, unit contrast in a
  ``window`` x ``window`` box), so that an exposure or gain difference between the cameras does
  not count as an error;
* the per-pixel photometric error is ``min(|n_L(x) - n_R(x - d(x))|, cap)`` (a robust,
  truncated L1 on the normalised images);
* a pixel whose left-right check fails (``|d_L(x) - d_R(x - d_L(x))| > lrc_tol(d)``) or whose match
  falls outside the right image counts as ``cap`` (an unverifiable pixel is as bad as the worst
  match, so a model cannot lower its score by predicting nonsense that is hard to check);
* the score is the mean over pixels, then over images.

``lrc_tol(d) = lrc_abs + lrc_rel * d`` grows with the disparity, so the rule does not depend on the
image resolution (a resize by s scales d and its errors by s). No label is read anywhere: the
images are the only input (tests poison the labels and get the same choice).

With classical anchors (self-training's ``anchor=sgbm``: OpenCV SGBM's left-right-checked
disparities of the same unlabelled images, computed once from the images alone) the score also
counts the share of anchored pixels where the prediction disagrees with the anchor by more than
``lrc_tol(anchor)`` (:func:`anchor_disagreement`, in [0, 1] like the photometric term), and the
selection score is ``(1 - anchor_share) * photometric + anchor_share * disagreement``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F

from cststereo.errors import InputError
from cststereo.selftrain.filters import warp_right_to_left
from cststereo.selftrain.teacher import _check_pair, _run, predict_right, teacher_mode

SELECT_MODES = ("unsupervised", "val", "last")


@dataclass(frozen=True)
class SelectionConfig:
    """Parameters of :func:`unsupervised_score` (the defaults need no tuning per dataset)."""

    window: int = 7
    cap: float = 1.0
    lrc_abs: float = 1.0
    lrc_rel: float = 0.02
    contrast_floor: float = 2.0  # grey levels: keeps flat regions from amplifying noise
    anchor_share: float = 0.5  # weight of the anchor disagreement when anchors are given

    def __post_init__(self) -> None:
        if self.window < 3 or self.window % 2 == 0:
            raise InputError(f"selection window must be an odd number >= 3, got {self.window}")
        if min(self.cap, self.contrast_floor) <= 0 or self.lrc_abs < 0 or self.lrc_rel < 0:
            raise InputError("selection cap and contrast_floor must be > 0, lrc_abs/lrc_rel >= 0")
        if not 0 <= self.anchor_share <= 1:
            raise InputError(f"selection anchor_share must be in [0, 1], got {self.anchor_share}")


def _normalise(img: torch.Tensor, window: int, floor: float) -> torch.Tensor:
    """B,3,H,W 0..255 -> B,1,H,W grey, zero mean and unit std in each window (reflect borders)."""
    grey = (0.299 * img[:, 0:1] + 0.587 * img[:, 1:2] + 0.114 * img[:, 2:3]).float()
    pad = window // 2
    padded = F.pad(grey, (pad, pad, pad, pad), mode="reflect")
    mean = F.avg_pool2d(padded, window, stride=1)
    sq = F.avg_pool2d(padded * padded, window, stride=1)
    std = (sq - mean * mean).clamp_min(0).sqrt()
    return (grey - mean) / (std + floor)


def pair_error_map(left: torch.Tensor, right: torch.Tensor, disp_left: torch.Tensor,
                   disp_right: torch.Tensor, cfg: SelectionConfig = SelectionConfig()) -> torch.Tensor:
    """Per-pixel error B,1,H,W in [0, cap] of a left/right disparity pair (see the module doc)."""
    photo, in_bounds = _photometric(left, right, disp_left, cfg)
    ok = _lr_consistent(disp_left, disp_right, in_bounds, cfg) & torch.isfinite(disp_left)
    return torch.where(ok, photo, torch.full_like(photo, cfg.cap))


def _photometric(left, right, disp_left, cfg: SelectionConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """The truncated error B,1,H,W of the locally normalised grey views matched by ``disp_left``,
    and where the match lies inside the right view."""
    _check_pair(left, right)
    n_l = _normalise(left, cfg.window, cfg.contrast_floor)
    n_r = _normalise(right, cfg.window, cfg.contrast_floor)
    warped_r, in_bounds = warp_right_to_left(n_r, disp_left)
    return (n_l - warped_r).abs().clamp_max(cfg.cap), in_bounds


def _lr_consistent(disp_left, disp_right, in_bounds, cfg: SelectionConfig) -> torch.Tensor:
    """Where the match is inside the right view and passes the left-right check within lrc_tol."""
    d_r_at, _ = warp_right_to_left(disp_right, disp_left)
    return in_bounds & ((disp_left - d_r_at).abs() <= cfg.lrc_abs + cfg.lrc_rel * disp_left.abs())


def score_prediction(left, right, disp_left, disp_right, cfg: SelectionConfig = SelectionConfig()) -> float:
    """The criterion of one pair from given left and right disparities (lower is better)."""
    return float(pair_error_map(left, right, disp_left, disp_right, cfg).mean())


def anchor_disagreement(disp: torch.Tensor, anchor: torch.Tensor, cfg: SelectionConfig = SelectionConfig()) -> float:
    """Share of the anchored pixels (finite ``anchor``) where ``|disp - anchor| > lrc_tol(anchor)``;
    NaN when no pixel is anchored. ``disp`` and ``anchor`` broadcast (e.g. 1,1,H,W and 1,H,W)."""
    anchor = anchor.to(disp.device, torch.float32)
    ok = torch.isfinite(anchor).expand_as(disp)
    if not bool(ok.any()):
        return float("nan")
    a = torch.nan_to_num(anchor).expand_as(disp)
    bad = ((disp.float() - a).abs() > cfg.lrc_abs + cfg.lrc_rel * a.abs()) | ~torch.isfinite(disp)
    return float(bad[ok].float().mean())


def label_free_figures(left: torch.Tensor, right: torch.Tensor, disp_left: torch.Tensor,
                       disp_right: torch.Tensor | None = None, *, sgbm: torch.Tensor | None = None,
                       checked: torch.Tensor | None = None,
                       cfg: SelectionConfig = SelectionConfig()) -> dict[str, float]:
    """How far a disparity map (1,1,H,W) of one pair (1,3,H,W views) agrees with the images and
    with SGBM, without labels (report figures; percentages):

    * ``lr_consistency``: share of pixels whose match lies inside the right view and passes the
      left-right check against ``disp_right`` (a method without a right-view map gives its own
      ``checked`` mask instead, e.g. SGBM's left-right check);
    * ``photometric``: mean truncated error of the locally normalised grey views (the selection
      score's photometric term, in [0, cap]) over the pixels whose match lies inside the right view;
    * ``sgbm_agreement``: share of the pixels where SGBM has a checked disparity (finite ``sgbm``)
      at which ``disp_left`` is within ``lrc_tol`` of it.
    """
    photo, in_bounds = _photometric(left, right, disp_left, cfg)
    out = {"photometric": float(photo[in_bounds].mean()) if bool(in_bounds.any()) else float("nan")}
    if disp_right is not None:
        ok = _lr_consistent(disp_left, disp_right, in_bounds, cfg)
        out["lr_consistency"] = 100.0 * float(ok.float().mean())
    elif checked is not None:
        out["lr_consistency"] = 100.0 * float(checked.float().mean())
    if sgbm is not None:
        out["sgbm_agreement"] = 100.0 * (1.0 - anchor_disagreement(disp_left, sgbm, cfg))
    return out


def unsupervised_score(model, dataset, *, indices=None, iters: int | None = None,
                       device: torch.device | str = "cpu", cfg: SelectionConfig = SelectionConfig(),
                       anchors: dict[str, torch.Tensor] | None = None) -> dict[str, Any]:
    """Label-free score of ``model`` on images ``indices`` of ``dataset`` (default: all).

    Returns ``{"score": mean over images, "per_image": {name: score}, "photo": {name: photometric
    + left-right term}}`` (lower is better); with ``anchors`` (``{name: 1,H,W}``, NaN = no anchor,
    for example from ``sgbm_anchor``) also ``"anchor": {name: disagreement}``, and each image's
    score mixes both (module doc). Only ``sample.left`` and ``sample.right`` are read.
    """
    idx = list(range(len(dataset))) if indices is None else list(indices)
    if not idx:
        raise InputError("unsupervised_score: no images to score")
    per_image: dict[str, float] = {}
    photo: dict[str, float] = {}
    agree: dict[str, float] = {}
    with teacher_mode(model, torch.device(device).type):
        for i in idx:
            sample = dataset[i]
            name = sample.name or str(i)
            left = sample.left[None].to(device).float()
            right = sample.right[None].to(device).float()
            d_l = _run(model, left, right, iters, keep=1).disp.float()  # final prediction only
            d_r = predict_right(model, left, right, iters)
            photo[name] = per_image[name] = score_prediction(left, right, d_l, d_r, cfg)
            if anchors is not None and name in anchors:
                agree[name] = anchor_disagreement(d_l, anchors[name], cfg)
                if agree[name] == agree[name]:  # no anchored pixel: the photometric term alone
                    per_image[name] = (1 - cfg.anchor_share) * photo[name] + cfg.anchor_share * agree[name]
    out: dict[str, Any] = {"score": sum(per_image.values()) / len(per_image), "per_image": per_image,
                           "photo": photo}
    if anchors is not None:
        out["anchor"] = agree
    return out


def spread_indices(n: int, k: int) -> list[int]:
    """``k`` indices spread evenly over ``range(n)`` (all of them when ``k >= n``)."""
    if k <= 0 or n <= 0:
        return []
    if k >= n:
        return list(range(n))
    return sorted({round(j * (n - 1) / (k - 1)) if k > 1 else 0 for j in range(k)})
