"""Losses: the supervised sequence loss and the consistency-weighted self-training loss.

Both supervise every iteration i = 0..n-1 of a sequence model with the weight
``gamma_adj ** (n - 1 - i)``, ``gamma_adj = gamma ** (15 / (n - 1))`` as RAFT-Stereo's training
code does (so the first of n iterations gets gamma**15 whatever n is); ``adjust_gamma=False``
gives the plain ``gamma ** (n - 1 - i)`` of method.md 4. With one prediction the weight is 1.
Everything is computed in float32; both return ``(loss, metrics)`` with python-float metrics.
"""
from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F

from cststereo.errors import InputError, check_shape


def iteration_weights(n: int, gamma: float = 0.9, adjust_gamma: bool = True) -> list[float]:
    """Weights of the n iterations, last = 1 (see module docstring)."""
    if n < 1:
        raise InputError("a sequence loss needs at least one prediction")
    if n == 1:
        return [1.0]
    g = gamma ** (15.0 / (n - 1)) if adjust_gamma else gamma
    return [g ** (n - 1 - i) for i in range(n)]


def _normaliser(local: torch.Tensor, floor: float, dist) -> torch.Tensor:
    """The denominator of a mean over the batch: ``max(local, floor)`` in one process; under
    DistributedDataParallel the global one divided by the number of ranks, so that the average of
    the ranks' gradients is the gradient of the global-batch mean."""
    return local.clamp(min=floor) if dist is None else dist.global_normaliser(local, floor)


def _check_iters(disp_iters: Sequence[torch.Tensor], ref: torch.Tensor, ref_name: str) -> None:
    if not isinstance(disp_iters, (list, tuple)) or not disp_iters:
        raise InputError("disp_iters: expected a non-empty list of B,1,H,W predictions")
    dims = check_shape(ref_name, ref, ("B", 1, "H", "W"))
    for i, d in enumerate(disp_iters):
        check_shape(f"disp_iters[{i}]", d, (dims["B"], 1, dims["H"], dims["W"]))


def sequence_loss(disp_iters: Sequence[torch.Tensor], gt: torch.Tensor, valid: torch.Tensor,
                  gamma: float = 0.9, max_disp: float = 700.0, adjust_gamma: bool = True,
                  dist=None) -> tuple[torch.Tensor, dict[str, float]]:
    """Supervised L1 sequence loss (RAFT-Stereo).

    disp_iters: list of B,1,H,W px predictions; gt: B,1,H,W px; valid: B,1,H,W (bool or >= 0.5).
    Pixels count where valid, gt finite and |gt| < max_disp; each iteration's L1 is the mean
    over those pixels of the whole batch (0 when there are none).
    Metrics (final prediction, valid pixels): loss, epe, bad1/bad3/bad5 (fraction with error > x px).
    ``dist`` (:class:`cststereo.engine.distributed.Dist`): the batch is this rank's share and the
    pixel count is that of the global batch (see :func:`_normaliser`).
    """
    _check_iters(disp_iters, gt, "gt")
    check_shape("valid", valid, tuple(gt.shape))
    gt32 = gt.float()
    mask = (valid >= 0.5) & torch.isfinite(gt32) & (gt32.abs() < max_disp)  # B,1,H,W
    gt32 = torch.where(mask, gt32, torch.zeros_like(gt32))
    count = _normaliser(mask.sum(), 1, dist)
    weights = iteration_weights(len(disp_iters), gamma, adjust_gamma)
    loss = sum(w * ((d.float() - gt32).abs() * mask).sum() / count
               for w, d in zip(weights, disp_iters))
    with torch.no_grad():
        err = (disp_iters[-1].float() - gt32).abs()[mask]
        n = max(err.numel(), 1)
        metrics = {"loss": float(loss.detach()), "epe": float(err.sum()) / n,
                   **{f"bad{t}": float((err > t).sum()) / n for t in (1, 3, 5)}}
    return loss, metrics


def init_disparity_loss(init_up: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                        max_disp: float = 192.0, dist=None) -> torch.Tensor:
    """IGEV-Stereo's loss on the up-sampled initial disparity: smooth L1 (beta 1) over the pixels
    that are valid, finite and below ``max_disp`` (mean over them; 0 when there are none).

    init_up, gt, valid: B,1,H,W (px; valid bool or >= 0.5). ``dist``: as in :func:`sequence_loss`
    (the mean is over the pixels of the global batch).
    """
    _check_iters([init_up], gt, "gt")
    check_shape("valid", valid, tuple(gt.shape))
    gt32 = gt.float()
    mask = (valid >= 0.5) & torch.isfinite(gt32) & (gt32.abs() < max_disp)
    total = F.smooth_l1_loss(init_up.float()[mask], gt32[mask], beta=1.0, reduction="sum")
    return total / _normaliser(mask.sum(), 1, dist)


def selftrain_loss(disp_iters: Sequence[torch.Tensor], pseudo: torch.Tensor, weight: torch.Tensor,
                   inside_mask: torch.Tensor | None = None, gamma: float = 0.9,
                   normalize: str = "pixels", adjust_gamma: bool = True, dist=None,
                   init_up: torch.Tensor | None = None, init_weight: float = 1.0
                   ) -> tuple[torch.Tensor, dict[str, float]]:
    """Consistency-weighted self-training loss (method.md 4, paper Eq. 6).

    disp_iters: the student's B,1,H,W px predictions (gradient flows into these only);
    pseudo: P^O, B,1,H,W px; weight: w, B,1,H,W in [0, 1]; inside_mask: m, B,1,H,W (pixels
    inside the image after augmentation; all ones when None). pseudo and weight are detached.
    Per iteration: ``sum(w * |P_i - P^O| * m) / max(sum(m), 1)`` (``normalize="pixels"``) or
    ``/ max(sum(w * m), 1e-6)`` (``"weights"``), then gamma-weighted over iterations.
    Metrics: loss, mean_weight (over m), frac_weight_gt_0.5, l1 (unweighted, final, over m).
    ``dist``: as in :func:`sequence_loss` (the denominator is that of the global batch).
    ``init_up``: a model's B,1,H,W up-sampled initial disparity (IGEV's geometry-volume estimate,
    whose classifier the iterations never reach): adds ``init_weight * sum(w * m * smoothL1_1(
    init_up - P^O)) / denom`` (the supervised recipe's init loss, weighted like the iterations;
    metric ``init_loss``).
    """
    _check_iters(disp_iters, pseudo, "pseudo")
    check_shape("weight", weight, tuple(pseudo.shape))
    if normalize not in ("pixels", "weights"):
        raise InputError(f"normalize must be 'pixels' or 'weights', got {normalize!r}")
    target = pseudo.detach().float()
    w = weight.detach().float()
    if inside_mask is None:
        m = torch.ones_like(target)
    else:
        check_shape("inside_mask", inside_mask, tuple(pseudo.shape))
        m = inside_mask.detach().float()
    wm = w * m
    denom = _normaliser(m.sum(), 1.0, dist) if normalize == "pixels" else _normaliser(wm.sum(), 1e-6, dist)
    weights = iteration_weights(len(disp_iters), gamma, adjust_gamma)
    loss = sum(g * (wm * (d.float() - target).abs()).sum() / denom
               for g, d in zip(weights, disp_iters))
    init_term = None
    if init_up is not None and init_weight:
        check_shape("init_up", init_up, tuple(pseudo.shape))
        init_term = (wm * F.smooth_l1_loss(init_up.float(), target, beta=1.0, reduction="none")).sum() / denom
        loss = loss + init_weight * init_term
    with torch.no_grad():
        n_in = float(m.sum().clamp(min=1.0))
        metrics = {
            "loss": float(loss.detach()),
            "mean_weight": float(wm.sum()) / n_in,
            "frac_weight_gt_0.5": float(((w > 0.5).float() * m).sum()) / n_in,
            "l1": float(((disp_iters[-1].float() - target).abs() * m).sum()) / n_in,
        }
        if init_term is not None:
            metrics["init_loss"] = float(init_term)
    return loss, metrics
