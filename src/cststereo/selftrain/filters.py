"""Pseudo-label reliability filters: pure functions of B,1,H,W disparity tensors.

Every function computes in float32, checks its inputs with :func:`cststereo.errors.check_shape`
and returns weights in [0, 1] together with the raw score it was derived from:

- :func:`mrpcf`: multi-resolution prediction consistency (paper Eq. 1-2, sign fixed, method.md 2);
- :func:`ipcf`: iterative prediction consistency (paper Eq. 3-4, index range fixed, method.md 3);
- :func:`lrc`: left-right consistency baseline (method.md 7);
- :func:`dde_from_features` / :func:`dde_from_distribution` / :func:`dde_weight`: softmax-mass
  confidence of a 1-D correlation (or of a model's own distribution over disparities)
  row (DDE baseline for RAFT-Stereo-like models, method.md 7);
- :func:`combine`: the training weight of each ablation mode and filter (method.md 4).

Conventions: disparity is positive, in pixels of the map it lives on; a left pixel x matches the
right pixel x - d(x).
"""
from __future__ import annotations

import math
from typing import Sequence

import torch
import torch.nn.functional as F

from cststereo.errors import InputError, check_shape

MODES = ("none", "hard", "soft")
FILTERS = ("both", "mrpcf", "ipcf", "lrc", "dde")
HARD_THRESHOLD = 0.5


def soft_weight(x: torch.Tensor, eps: float, tau: float) -> torch.Tensor:
    """``1 / (1 + exp(eps * (x - tau)))``, decreasing in ``x``; 0.5 at ``x = tau``.

    Computed as ``sigmoid(-eps * (x - tau))`` in float32, which never overflows
    (``x = +inf`` gives exactly 0).
    """
    if eps <= 0:
        raise InputError(f"soft_weight: eps must be > 0 (a decreasing map), got {eps}")
    return torch.sigmoid(-eps * (x.float() - tau))


def _check_maps(name: str, maps: Sequence[torch.Tensor], min_len: int) -> torch.Tensor:
    """Check a list of B,1,H,W maps of one shape; return them stacked as N,B,1,H,W float32."""
    if not isinstance(maps, (list, tuple)) or len(maps) < min_len:
        got = len(maps) if isinstance(maps, (list, tuple)) else type(maps).__name__
        raise InputError(f"{name}: expected a list of at least {min_len} B,1,H,W maps, got {got}")
    ref = check_shape(f"{name}[0]", maps[0], ("B", 1, "H", "W"))
    for i, m in enumerate(maps[1:], start=1):
        got = check_shape(f"{name}[{i}]", m, ("B", 1, "H", "W"))
        if got != ref:
            raise InputError(f"{name}[{i}]: shape {tuple(m.shape)} differs from {name}[0] "
                             f"{tuple(maps[0].shape)}; resize every map to one size first")
    return torch.stack([m.float() for m in maps])  # N,B,1,H,W


def mrpcf(preds: Sequence[torch.Tensor], eps: float = 5.0, tau: float = 2.0
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """Multi-resolution prediction consistency filter.

    preds: list of B,1,H,W disparities (px of the original image), already resized back.
    Returns ``(w_rc, sigma)``: sigma = population variance over the list at each pixel (divide
    by ``len(preds)``, Eq. 1), ``w_rc = soft_weight(sigma, eps, tau)`` (decreasing form of Eq. 2).
    """
    stack = _check_maps("mrpcf preds", preds, min_len=2)  # N,B,1,H,W
    # two-pass population variance; torch.var over the leading dim is ~40x slower on CPU (docs/speed.md)
    sigma = (stack - stack.mean(dim=0)).square_().mean(dim=0)  # B,1,H,W
    return soft_weight(sigma, eps, tau), sigma


def ipcf_index_range(n: int) -> range:
    """The 1-based k of the differences ``|P^{k+1} - P^k|`` that IPCF averages: ceil(n/2)..n-1."""
    if n < 2:
        raise InputError(f"ipcf: needs at least 2 iterations, got {n}")
    return range(math.ceil(n / 2), n)


def ipcf_delta(iters: Sequence[torch.Tensor], n: int | None = None) -> torch.Tensor:
    """IPCF's statistic: delta = mean over k = ceil(n/2)..n-1 (1-based) of ``|P^{k+1} - P^k|``.

    iters: P^1..P^n, each B,1,H,W; or, when the total ``n`` is given, only the last m of them
    (P^{n-m+1}..P^n, m >= n - ceil(n/2) + 1: the iterations the average reads). Returns B,1,H,W.
    """
    stack = _check_maps("ipcf iters", iters, min_len=2)  # N,B,1,H,W
    n = stack.shape[0] if n is None else int(n)
    ks = ipcf_index_range(n)
    first = n - stack.shape[0]  # 0-based index of stack[0] within P^1..P^n
    if first < 0 or ks.start - 1 < first:
        raise InputError(f"ipcf: {stack.shape[0]} trailing iterations of n={n} do not cover "
                         f"P^{ks.start}..P^{n}")
    a = ks.start - first  # 1-based P^{k+1} - P^k is 0-based stack[k - first] - stack[k - 1 - first]
    diffs = (stack[a:a + len(ks)] - stack[a - 1:a - 1 + len(ks)]).abs()  # len(ks),B,1,H,W
    return diffs.mean(dim=0)  # B,1,H,W


def ipcf(iters: Sequence[torch.Tensor], eps: float = 10.0, tau: float = 0.5, n: int | None = None
         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Iterative prediction consistency filter.

    iters: the n >= 2 full-resolution predictions P^1..P^n of one pass, each B,1,H,W (or their
    tail with ``n`` given, see :func:`ipcf_delta`). delta = mean over k = ceil(n/2)..n-1 (1-based)
    of ``|P^{k+1} - P^k|`` (method.md 3, which replaces Eq. 3's out-of-range k = n);
    ``w_ic = soft_weight(delta, eps, tau)``. Returns ``(w_ic, delta)``.
    """
    delta = ipcf_delta(iters, n)
    return soft_weight(delta, eps, tau), delta


def warp_right_to_left(disp_right: torch.Tensor, disp_left: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Sample ``disp_right`` at ``x - disp_left(x)`` along each row (linear interpolation).

    Both B,1,H,W px. Returns ``(warped B,1,H,W, inside B,1,H,W bool)``; ``inside`` is False
    where ``x - d_L(x)`` lies outside ``[0, W-1]`` (the warped value there is meaningless).
    """
    check_shape("disp_left", disp_left, ("B", 1, "H", "W"))
    check_shape("disp_right", disp_right, tuple(disp_left.shape))
    dl, dr = disp_left.float(), disp_right.float()
    width = dl.shape[-1]
    xs = torch.arange(width, dtype=torch.float32, device=dl.device).view(1, 1, 1, width)
    src = xs - dl  # B,1,H,W, x coordinate in the right view
    inside = (src >= 0) & (src <= width - 1)
    if width == 1:
        return dr.clone(), inside
    src = src.clamp(0, width - 1)
    x0 = src.floor().clamp(max=width - 2)
    frac = src - x0
    x0 = x0.long()
    v0 = dr.gather(-1, x0)
    v1 = dr.gather(-1, x0 + 1)
    return v0 + frac * (v1 - v0), inside


def lrc(disp_left: torch.Tensor, disp_right: torch.Tensor, threshold: float = 1.0,
        soft: bool = False, eps: float = 5.0, tau: float | None = None
        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Left-right consistency filter.

    disp_left: B,1,H,W px, left view; disp_right: B,1,H,W px, right view (positive; the right
    pixel x_r matches the left pixel x_r + d_R).
    diff = |d_L(x) - d_R(x - d_L(x))| with d_R linearly interpolated; diff = +inf where
    x - d_L(x) is outside the image (those pixels always get weight 0).
    Hard: ``w = (diff < threshold)``; soft: ``w = soft_weight(diff, eps, tau)`` with
    ``tau = threshold`` by default, so that ``soft > 0.5`` is the hard rule.
    Returns ``(w B,1,H,W float32 in [0,1], diff B,1,H,W)``.
    """
    warped, inside = warp_right_to_left(disp_right, disp_left)
    diff = (disp_left.float() - warped).abs()
    diff = torch.where(inside, diff, torch.full_like(diff, float("inf")))
    if soft:
        w = soft_weight(diff, eps, threshold if tau is None else tau)
    else:
        w = (diff < threshold).float()
    return w, diff


def _window_mass(prob: torch.Tensor, centre: torch.Tensor, interp: str) -> torch.Tensor:
    """Mass of ``prob`` (...,W bins) in the 3 bins around a real-valued ``centre`` (...,1).

    ``round``: bins round(c)-1..round(c)+1; ``linear``: the 3-bin mass linearly interpolated
    between centres floor(c) and floor(c)+1. Bins outside 0..W-1 hold no mass.
    """
    width = prob.shape[-1]
    padded = F.pad(prob, (3, 3))  # ...,W+6
    # window sums for centres c = -2..W+1 (index c+2); centres -2 and W+1 are 0
    wsum = padded[..., :-2] + padded[..., 1:-1] + padded[..., 2:]  # ...,W+4

    def at(c: torch.Tensor) -> torch.Tensor:
        idx = (c.clamp(-2, width + 1) + 2).long()
        return wsum.gather(-1, idx)

    if interp == "round":
        return at(torch.round(centre))
    if interp == "linear":
        c0 = centre.floor()
        a = centre - c0
        return (1 - a) * at(c0) + a * at(c0 + 1)
    raise InputError(f"dde: interp must be 'round' or 'linear', got {interp!r}")


def correlation_softmax(fmap1: torch.Tensor, fmap2: torch.Tensor, corr_scale: float | None = None
                        ) -> torch.Tensor:
    """Softmax over the right-view column of the 1-D correlation of two feature maps.

    fmap1, fmap2: B,C,h,w. corr[b,y,x1,x2] = <fmap1[b,:,y,x1], fmap2[b,:,y,x2]> * corr_scale,
    corr_scale = 1/sqrt(C) by default (RAFT-Stereo's level-0 volume); the softmax runs over
    every x2 of the row (all disparities x1 - x2 the volume holds). Returns B,h,w,w float32.
    Memory grows as h*w^2.
    """
    dims = check_shape("fmap1", fmap1, ("B", "C", "h", "w"))
    check_shape("fmap2", fmap2, tuple(fmap1.shape))
    f1 = fmap1.float().permute(0, 2, 3, 1)  # B,h,w,C
    f2 = fmap2.float().permute(0, 2, 1, 3)  # B,h,C,w
    scale = 1.0 / math.sqrt(dims["C"]) if corr_scale is None else float(corr_scale)
    corr = torch.matmul(f1, f2) * scale  # B,h,w(x1),w(x2)
    return corr.softmax(dim=-1)


def dde_from_features(fmap1: torch.Tensor, fmap2: torch.Tensor, disp_lowres: torch.Tensor,
                      factor: int, pad: Sequence[int] = (0, 0, 0, 0), interp: str = "round",
                      upsample: str = "nearest", corr_scale: float | None = None) -> torch.Tensor:
    """DDE confidence of a RAFT-Stereo-like model from its matching features.

    fmap1, fmap2: B,C,h,w features at 1/``factor`` of the (padded) input.
    disp_lowres: B,1,h,w, the final disparity in low-res pixels on the same grid.
    pad: (left, right, top, bottom) full-res pixels the model added before the encoder
    (``F.pad`` order); they are cropped after upsampling. corr_scale: see
    :func:`correlation_softmax` (default 1/sqrt(C)).
    Confidence of a low-res pixel = softmax mass (:func:`correlation_softmax`) within +-1 bin of
    its estimate x1 - d (``interp`` ``round`` or ``linear``, see :func:`_window_mass`), then
    upsampled by ``factor`` (``nearest``: each full-res pixel takes its low-res cell's value;
    ``bilinear``: align_corners=False) and cropped. Returns B,1,H,W float32 in [0, 1].
    """
    dims = check_shape("fmap1", fmap1, ("B", "C", "h", "w"))
    check_shape("disp_lowres", disp_lowres, (dims["B"], 1, dims["h"], dims["w"]))
    if factor < 1 or len(pad) != 4 or min(pad) < 0:
        raise InputError(f"dde: factor must be >= 1 and pad 4 non-negative ints, got {factor}, {pad}")
    prob = correlation_softmax(fmap1, fmap2, corr_scale)  # B,h,w,w
    xs = torch.arange(dims["w"], dtype=torch.float32, device=fmap1.device)
    centre = xs.view(1, 1, -1) - disp_lowres.float()[:, 0]  # B,h,w: matching column x2
    conf = _window_mass(prob, centre.unsqueeze(-1), interp)[..., 0]  # B,h,w
    return _upsample_conf(conf.unsqueeze(1), factor, pad, upsample)


def dde_from_distribution(prob: torch.Tensor, disp_lowres: torch.Tensor, factor: int,
                          pad: Sequence[int] = (0, 0, 0, 0), interp: str = "round",
                          upsample: str = "nearest") -> torch.Tensor:
    """DDE confidence from a distribution over disparity bins (IGEV's geometry volume).

    prob: B,D,h,w, probabilities of the disparities 0..D-1 (low-res px) on the padded grid;
    disp_lowres: B,1,h,w final disparity in low-res px. Confidence = mass within +-1 bin of the
    estimate (bins outside 0..D-1 hold none), then upsampled and cropped as in
    :func:`dde_from_features`. Returns B,1,H,W float32 in [0, 1].
    """
    dims = check_shape("prob", prob, ("B", "D", "h", "w"))
    check_shape("disp_lowres", disp_lowres, (dims["B"], 1, dims["h"], dims["w"]))
    if factor < 1 or len(pad) != 4 or min(pad) < 0:
        raise InputError(f"dde: factor must be >= 1 and pad 4 non-negative ints, got {factor}, {pad}")
    p = prob.float().permute(0, 2, 3, 1)  # B,h,w,D
    conf = _window_mass(p, disp_lowres.float()[:, 0].unsqueeze(-1), interp)[..., 0]  # B,h,w
    return _upsample_conf(conf.unsqueeze(1), factor, pad, upsample)


def _upsample_conf(conf: torch.Tensor, factor: int, pad: Sequence[int], upsample: str) -> torch.Tensor:
    """B,1,h,w low-res confidence -> B,1,H,W: ``nearest`` / ``bilinear`` x factor, padding cropped."""
    size = (conf.shape[-2] * factor, conf.shape[-1] * factor)
    if upsample == "nearest":
        conf = F.interpolate(conf, size=size, mode="nearest")
    elif upsample == "bilinear":
        conf = F.interpolate(conf, size=size, mode="bilinear", align_corners=False)
    else:
        raise InputError(f"dde: upsample must be 'nearest' or 'bilinear', got {upsample!r}")
    left, right, top, bottom = (int(p) for p in pad)
    conf = conf[..., top:size[0] - bottom, left:size[1] - right]
    return conf.clamp(0.0, 1.0)


def dde_weight(conf: torch.Tensor, rule: str = "threshold", threshold: float = HARD_THRESHOLD,
               keep_percent: float = 50.0) -> torch.Tensor:
    """Binary DDE weight from a B,1,H,W confidence.

    ``threshold``: keep ``conf > threshold`` (the cited filter: 0.5).
    ``percentile``: keep the ``keep_percent`` % most confident pixels of each image (ties at
    the cut are kept). Returns B,1,H,W float32 of 0/1.
    """
    check_shape("conf", conf, ("B", 1, "H", "W"))
    conf = conf.float()
    if rule == "threshold":
        return (conf > threshold).float()
    if rule != "percentile":
        raise InputError(f"dde_weight: rule must be 'threshold' or 'percentile', got {rule!r}")
    if not 0.0 < keep_percent <= 100.0:
        raise InputError(f"dde_weight: keep_percent must be in (0, 100], got {keep_percent}")
    flat = conf.flatten(1)  # B,N
    n_keep = max(1, int(math.ceil(flat.shape[1] * keep_percent / 100.0)))
    cut = flat.topk(n_keep, dim=1).values[:, -1]  # B
    return (conf >= cut.view(-1, 1, 1, 1)).float()


def filter_score(filter: str, *, w_rc: torch.Tensor | None = None, w_ic: torch.Tensor | None = None,
                 w_lrc: torch.Tensor | None = None, w_dde: torch.Tensor | None = None
                 ) -> torch.Tensor:
    """The reliability score of ``filter``: both = w_rc * w_ic (Eq. 5), else the named map."""
    needed = {"both": ("w_rc", "w_ic"), "mrpcf": ("w_rc",), "ipcf": ("w_ic",),
              "lrc": ("w_lrc",), "dde": ("w_dde",)}
    if filter not in needed:
        raise InputError(f"filter must be one of {', '.join(FILTERS)}, got {filter!r}")
    maps = {"w_rc": w_rc, "w_ic": w_ic, "w_lrc": w_lrc, "w_dde": w_dde}
    missing = [k for k in needed[filter] if maps[k] is None]
    if missing:
        raise InputError(f"filter {filter!r} needs {', '.join(missing)}; compute it first")
    if filter == "both":
        return w_rc.float() * w_ic.float()
    return maps[needed[filter][0]].float()


def combine(mode: str = "soft", filter: str = "both", *, w_rc: torch.Tensor | None = None,
            w_ic: torch.Tensor | None = None, w_lrc: torch.Tensor | None = None,
            w_dde: torch.Tensor | None = None, like: torch.Tensor | None = None) -> torch.Tensor:
    """Training weight of one ablation (method.md 4), B,1,H,W float32.

    mode ``none``: 1 everywhere (shape of ``like`` or of any given map); ``hard``:
    ``score > 0.5``; ``soft``: the score itself, where score = :func:`filter_score`.
    """
    if mode not in MODES:
        raise InputError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    if mode == "none":
        ref = next((t for t in (like, w_rc, w_ic, w_lrc, w_dde) if t is not None), None)
        if ref is None:
            raise InputError("combine(mode='none') needs `like` or any map to take the shape from")
        return torch.ones_like(ref, dtype=torch.float32)
    score = filter_score(filter, w_rc=w_rc, w_ic=w_ic, w_lrc=w_lrc, w_dde=w_dde)
    if mode == "hard":
        return (score > HARD_THRESHOLD).float()
    return score
