"""Teacher passes: multi-scale predictions, the right-view pass and the pseudo-label weights.

Every pass runs the model in eval mode (each submodule's previous mode is restored afterwards),
under ``torch.no_grad()``, with autocast disabled and float32 inputs. The model follows the
package interface: ``model(left, right, iters=None) -> StereoOutput`` with positive disparity
in pixels at input resolution; it pads internally, so any input size works.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from typing import Any, Iterator, Literal, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from cststereo.errors import ConfigError, InputError, check_same_size, check_shape
from cststereo.models.base import StereoModel, unpad
from cststereo.resize import resize_disparity, resize_image, scaled_size
from cststereo.selftrain import filters
from cststereo.types import StereoOutput


@dataclass(frozen=True)
class FilterConfig:
    """How the teacher's pseudo-labels are weighted (method.md sections 2-4 and 7).

    scales: image scales of the MRPCF passes; must contain 1.0 (the pass giving P^O and the
        iterations for IPCF). eps_*/tau_*: the soft maps of MRPCF (rc) and IPCF (ic).
    mode: none (w = 1), hard (score > 0.5) or soft (the score). filter: the score used.
    iters: update iterations of the teacher (None: the model's ``eval_iters``).
    lrc_threshold / lrc_eps: LRC cut in teacher px and the slope of its soft variant.
    dde_rule: ``threshold`` (score = confidence, hard keeps > 0.5) or ``percentile`` (keep the
        ``dde_percentile`` % most confident pixels of each image, in both modes).
    dde_interp / dde_upsample: see :func:`cststereo.selftrain.filters.dde_from_features`.
    compute_all: also compute the maps the chosen filter does not need (for diagnostics).
    upsample: ``needed`` (default) brings to full resolution only what the filters read (the final
        prediction of every pass, plus P^ceil(n/2)..P^n of the scale-1 pass for IPCF), ``all`` every
        iteration of every pass (the reference path; same numbers, slower). Only models derived from
        :class:`~cststereo.models.base.StereoModel` can skip; others always return every iteration.
    ipcf_res: ``full`` (the paper: IPCF on the full-resolution iterations) or ``low``: the
        differences of the low-resolution iterations (``aux["disp_lowres_iters"]``, x factor), averaged
        over the same k, then bilinearly upsampled; only the final prediction is upsampled. A
        different (cheaper) map, see docs/method.md ("Teacher cost").
    norm: ``px`` compares sigma (px^2) and delta (px) with tau_rc / tau_ic as they are (the paper);
        ``disparity`` makes both scale-aware: sigma * (ref_disp / d)^2 and delta * ref_disp / d with
        d = max(P^O, min_disp), i.e. eps/tau are the paper's values at a disparity of ``ref_disp`` px
        and the thresholds grow with the disparity (tau_ic = 1.25 % of d, sqrt(tau_rc) = 3.5 % of d
        at the defaults), so a resize of the images by s leaves the weights unchanged.
    """

    scales: tuple[float, ...] = (1.5, 1.0, 0.75)
    eps_rc: float = 5.0
    tau_rc: float = 2.0
    eps_ic: float = 10.0
    tau_ic: float = 0.5
    mode: Literal["none", "hard", "soft"] = "soft"
    filter: Literal["both", "mrpcf", "ipcf", "lrc", "dde"] = "both"
    iters: int | None = None
    lrc_threshold: float = 1.0
    lrc_eps: float = 5.0
    dde_rule: Literal["threshold", "percentile"] = "threshold"
    dde_percentile: float = 50.0
    dde_interp: Literal["round", "linear"] = "round"
    dde_upsample: Literal["nearest", "bilinear"] = "nearest"
    compute_all: bool = False
    upsample: Literal["needed", "all"] = "needed"
    ipcf_res: Literal["full", "low"] = "full"
    norm: Literal["px", "disparity"] = "disparity"
    ref_disp: float = 40.0
    min_disp: float = 2.0

    def __post_init__(self) -> None:
        if self.norm not in ("px", "disparity"):
            raise ConfigError(f"norm must be 'px' or 'disparity', got {self.norm!r}")
        if self.ref_disp <= 0 or self.min_disp <= 0:
            raise ConfigError("ref_disp and min_disp must be > 0")
        if 1.0 not in self.scales:
            raise ConfigError(f"scales must contain 1.0 (the pass giving P^O), got {self.scales}")
        if any(s <= 0 for s in self.scales) or len(set(self.scales)) != len(self.scales):
            raise ConfigError(f"scales must be distinct and > 0, got {self.scales}")
        if min(self.eps_rc, self.eps_ic, self.lrc_eps) <= 0:
            raise ConfigError("eps_rc, eps_ic and lrc_eps must be > 0")
        if self.iters is not None and self.iters < 2:
            raise ConfigError(f"iters must be >= 2 for IPCF (or None), got {self.iters}")
        if not 0.0 < self.dde_percentile <= 100.0:
            raise ConfigError(f"dde_percentile must be in (0, 100], got {self.dde_percentile}")
        if self.upsample not in ("needed", "all") or self.ipcf_res not in ("full", "low"):
            raise ConfigError(f"upsample must be 'needed' or 'all' and ipcf_res 'full' or 'low', "
                              f"got {self.upsample!r}, {self.ipcf_res!r}")
        if self.mode not in filters.MODES or self.filter not in filters.FILTERS:
            raise ConfigError(f"mode must be one of {filters.MODES} and filter one of {filters.FILTERS}")

    def needs(self, name: str) -> bool:
        """Whether the map ``name`` (rc, lrc, dde) must be computed for this config."""
        used = {"rc": ("both", "mrpcf"), "lrc": ("lrc",), "dde": ("dde",)}[name]
        return self.compute_all or (self.mode != "none" and self.filter in used)


@dataclass
class TeacherOutput:
    """Pseudo-labels of one batch; every tensor is B,1,H,W float32, detached.

    disp: P^O (the scale-1 pass); preds_by_scale: back-resized predictions in original px;
    iters: the last full-resolution iterations of the scale-1 pass, P^(n-m+1)..P^n (all n with
    ``upsample="all"`` or a model that cannot skip; P^ceil(n/2)..P^n, what IPCF reads, by default;
    only P^n with ``ipcf_res="low"``), from ``aux["finest_start"]`` on for a cascaded model (its
    finest level, e.g. CREStereo's 1/4 iterations of its final pass); n_iters: n; w_rc/sigma and
    w_soft = w_rc * w_ic are None when MRPCF was not computed; weight: the training weight for
    ``cfg.mode``/``cfg.filter`` (values below ``WEIGHT_FLOOR`` = 1e-12 set to 0: no subnormal
    gradients in the student's backward);
    extras: ``disp_right``, ``lrc_diff``, ``w_lrc``, ``dde_conf``, ``w_dde`` when computed,
    ``cap_exceed_frac`` (float) for models with a ``max_disp``.
    """

    disp: torch.Tensor
    preds_by_scale: dict[float, torch.Tensor]
    iters: list[torch.Tensor]
    w_rc: torch.Tensor | None
    w_ic: torch.Tensor
    w_soft: torch.Tensor | None
    sigma: torch.Tensor | None
    delta: torch.Tensor
    extras: dict[str, Any] = field(default_factory=dict)
    weight: torch.Tensor | None = None
    n_iters: int | None = None

    def stats(self) -> dict[str, float]:
        """Per-batch pseudo-label statistics (method.md 8): means and kept fractions."""
        out: dict[str, float] = {"mean_w_ic": float(self.w_ic.mean())}
        if self.w_rc is not None:
            out["mean_w_rc"] = float(self.w_rc.mean())
        if self.w_soft is not None:
            out["mean_w_soft"] = float(self.w_soft.mean())
            out["frac_w_soft_gt_0.5"] = float((self.w_soft > 0.5).float().mean())
        if self.weight is not None:
            out["mean_weight"] = float(self.weight.mean())
        if "cap_exceed_frac" in self.extras:
            out["cap_exceed_frac"] = float(self.extras["cap_exceed_frac"])
        return out


@contextlib.contextmanager
def teacher_mode(model: nn.Module, device_type: str = "cpu") -> Iterator[None]:
    """Eval mode + no grad + no autocast; restores every submodule's training flag on exit.

    (``torch.inference_mode`` instead of ``no_grad`` was measured: no faster on CPU, docs/speed.md.)
    """
    modes = [(m, m.training) for m in model.modules()]
    model.eval()
    try:
        with torch.no_grad(), torch.autocast(device_type=device_type, enabled=False):
            yield
    finally:
        for m, was_training in modes:
            m.training = was_training


def normalised_stats(sigma: torch.Tensor | None, delta: torch.Tensor, disp: torch.Tensor,
                     cfg: FilterConfig) -> tuple[torch.Tensor | None, torch.Tensor]:
    """sigma and delta in the units that ``cfg.eps_*``/``cfg.tau_*`` are given in (see ``norm``)."""
    if cfg.norm == "px":
        return sigma, delta
    k = cfg.ref_disp / disp.abs().clamp_min(cfg.min_disp)
    return (None if sigma is None else sigma * k * k), delta * k


def _check_pair(left: torch.Tensor, right: torch.Tensor) -> None:
    check_shape("left", left, ("B", 3, "H", "W"))
    check_shape("right", right, tuple(left.shape))
    check_same_size("left", left, "right", right)


# Training weights below this are set to 0: they change a loss by less than 1e-12 of its value, and
# left in they make the backward pass compute on subnormal floats (measured: a CST step 3x slower on CPU).
WEIGHT_FLOOR = 1e-12


def _can_skip_upsampling(model: nn.Module) -> bool:
    base = getattr(model, "_orig_mod", model)  # a torch.compile'd model: the module it wraps
    return isinstance(base, StereoModel) and base.can_skip_upsampling


def _run(model: nn.Module, left: torch.Tensor, right: torch.Tensor, iters: int | None,
         keep: int | None = None) -> StereoOutput:
    """One eval pass; ``keep``: upsample only the last ``keep`` iterations (None: all)."""
    if keep is not None and _can_skip_upsampling(model):
        n = iters or model.eval_iters
        out = model(left.float(), right.float(), iters=iters, upsample_iters=min(keep, n))
    else:
        out = model(left.float(), right.float(), iters=iters)
    check_shape("model output disp", out.disp, (left.shape[0], 1, left.shape[-2], left.shape[-1]))
    return out


def _predict_at_scale(model: nn.Module, left: torch.Tensor, right: torch.Tensor, scale: float,
                      iters: int | None, keep: int | None = 1) -> tuple[torch.Tensor, StereoOutput]:
    """Disparity of the pass at ``scale``, resized back to H,W in original px (B,1,H,W).

    keep: full-resolution iterations the caller needs (None: all; the final one is always there).
    """
    height, width = left.shape[-2:]
    if scale == 1.0:
        out = _run(model, left, right, iters, keep)
        return out.disp.float(), out
    size = scaled_size(height, width, scale)
    min_size = int(getattr(model, "min_size", 1))
    if min(size) < min_size:
        raise InputError(f"teacher pass at scale {scale}: {size[0]}x{size[1]} is below the model's minimum "
                         f"{min_size}x{min_size}; use larger images or change `scales`")
    out = _run(model, resize_image(left.float(), size), resize_image(right.float(), size), iters, keep)
    return resize_disparity(out.disp.float(), height, width), out


def multiscale_predict(model: nn.Module, left: torch.Tensor, right: torch.Tensor,
                       scales: Sequence[float] = (1.5, 1.0, 0.75), iters: int | None = None
                       ) -> list[torch.Tensor]:
    """One teacher prediction per scale (same order), each B,1,H,W in original-image px.

    left, right: B,3,H,W 0..255. Each pass resizes both images by s (bilinear, antialias when
    s < 1), predicts, resizes the disparity back (bilinear) and multiplies it by W / W_s.
    """
    _check_pair(left, right)
    with teacher_mode(model, left.device.type):
        return [_predict_at_scale(model, left, right, s, iters, keep=1)[0] for s in scales]


def predict_right(model: nn.Module, left: torch.Tensor, right: torch.Tensor,
                  iters: int | None = None) -> torch.Tensor:
    """Positive disparity of the RIGHT view, B,1,H,W: mirror both images, swap, predict, mirror back."""
    _check_pair(left, right)
    with teacher_mode(model, left.device.type):
        out = _run(model, right.flip(-1), left.flip(-1), iters, keep=1)
    return out.disp.float().flip(-1)


def dde_from_output(out: StereoOutput, interp: str = "round", upsample: str = "nearest") -> torch.Tensor:
    """DDE confidence (B,1,H,W) of a model output whose ``aux`` holds its matching features.

    Reads ``aux["fmap1"]``, ``aux["fmap2"]`` (B,C,h,w at 1/``aux["factor"]`` of the padded
    input) and ``aux["pad"]`` = (left, right, top, bottom) full-res px (``F.pad`` order; zeros
    when absent). The low-res disparity is ``aux["disp_lowres_iters"][-1]`` when present, else
    the padded final disparity average-pooled by ``factor`` and divided by it. The correlation
    is scaled by ``aux["corr_scale"]`` when present, else 1/sqrt(C).
    A model whose aux holds ``disp_prob`` (B,D,h,w, IGEV-Stereo / Selective-IGEV: the geometry
    encoding volume's softmax over disparity bins) gets the DDE of that distribution instead
    (:func:`~cststereo.selftrain.filters.dde_from_distribution`).
    """
    aux = out.aux
    if "disp_prob" in aux and "factor" in aux and aux.get("disp_lowres_iters"):
        # models with a distribution over disparities (IGEV's geometry volume) use it directly
        return filters.dde_from_distribution(aux["disp_prob"], aux["disp_lowres_iters"][-1].float(),
                                             int(aux["factor"]), pad=tuple(int(p) for p in aux.get("pad", (0,) * 4)),
                                             interp=interp, upsample=upsample)
    missing = [k for k in ("fmap1", "fmap2", "factor") if k not in aux]
    if missing:
        raise InputError(f"DDE needs aux {', '.join(missing)} from the model; this model does not "
                         "expose its matching features; choose another filter")
    factor = int(aux["factor"])
    pad = tuple(int(p) for p in aux.get("pad", (0, 0, 0, 0)))
    h, w = aux["fmap1"].shape[-2:]
    full_h = out.disp.shape[-2] + pad[2] + pad[3]
    full_w = out.disp.shape[-1] + pad[0] + pad[1]
    if (full_h, full_w) != (h * factor, w * factor):
        raise InputError(f"DDE: padded input {full_h}x{full_w} is not {factor} x features {h}x{w}; "
                         "aux['pad'] must be (left, right, top, bottom)")
    if aux.get("disp_lowres_iters"):
        d_low = aux["disp_lowres_iters"][-1].float()
    else:
        d_pad = F.pad(out.disp.float(), pad, mode="replicate")
        d_low = F.avg_pool2d(d_pad, factor) / factor
    return filters.dde_from_features(aux["fmap1"], aux["fmap2"], d_low, factor, pad=pad, interp=interp,
                                     upsample=upsample, corr_scale=aux.get("corr_scale"))


def _has_features(out: StereoOutput) -> bool:
    return all(k in out.aux for k in ("fmap1", "fmap2", "factor"))


def _cap_exceed_frac(model: nn.Module, disp: torch.Tensor, scales: Sequence[float]) -> float | None:
    """Fraction of pixels whose disparity at the largest scale reaches the model's ``max_disp``."""
    cap = getattr(model, "max_disp", None)
    if not cap:
        return None
    return float((disp * max(scales) >= cap).float().mean())


def ipcf_keep(n: int, cfg: FilterConfig) -> int | None:
    """Full-resolution iterations of the scale-1 pass the teacher needs (None: all of them)."""
    if cfg.upsample == "all":
        return None
    if cfg.ipcf_res == "low":
        return 1
    return n - filters.ipcf_index_range(n).start + 1


def lowres_ipcf_delta(out: StereoOutput) -> torch.Tensor:
    """IPCF's delta from the low-resolution iterations, upsampled to the output's H,W (B,1,H,W px).

    mean over k = ceil(n/2)..n-1 (n iterations) of ``|p^{k+1} - p^k| * factor`` on the padded
    low-res grid (``aux["disp_lowres_iters"]``), bilinearly upsampled by ``factor`` and unpadded.
    """
    aux = out.aux
    if not aux.get("disp_lowres_iters") or "factor" not in aux:
        raise InputError("ipcf_res=low needs aux['disp_lowres_iters'] and aux['factor'] from the model; "
                         "this model does not expose them; use ipcf_res=full")
    factor = int(aux["factor"])
    low = filters.ipcf_delta([d.float() for d in aux["disp_lowres_iters"]]) * factor  # B,1,h,w
    pad = tuple(int(p) for p in aux.get("pad", (0, 0, 0, 0)))
    up = unpad(F.interpolate(low, scale_factor=factor, mode="bilinear", align_corners=False), pad)
    check_shape("low-res IPCF map", up, tuple(out.disp.shape))
    return up


def teacher_pass(model: nn.Module, left: torch.Tensor, right: torch.Tensor,
                 cfg: FilterConfig = FilterConfig()) -> TeacherOutput:
    """All teacher work for one unlabelled batch: P^O, its iterations, the filter maps, the weight.

    left, right: B,3,H,W 0..255. Scales other than 1.0 run only when MRPCF is needed
    (``cfg.needs("rc")``); the right-view pass only for LRC; DDE reads the scale-1 output's aux
    (with ``compute_all`` it is skipped for models without matching features).
    """
    _check_pair(left, right)
    scales = cfg.scales if cfg.needs("rc") else (1.0,)
    extras: dict[str, Any] = {}
    n = int(cfg.iters or getattr(model, "eval_iters", 0) or 0)
    keep_o = ipcf_keep(n, cfg) if n >= 2 else None
    keep_other = None if cfg.upsample == "all" else 1
    with teacher_mode(model, left.device.type):
        preds: dict[float, torch.Tensor] = {}
        for s in scales:
            preds[s], out = _predict_at_scale(model, left, right, s, cfg.iters,
                                              keep=keep_o if s == 1.0 else keep_other)
            if s == 1.0:
                out_o = out
        # IPCF: the finest level's iterations (a cascade such as CREStereo marks where they start)
        iters = [d.float() for d in out_o.disp_iters[int(out_o.aux.get("finest_start", 0)):]]
        n = len(out_o.aux.get("disp_lowres_iters") or iters)  # iters may hold only the last ones
        delta_low = lowres_ipcf_delta(out_o) if cfg.ipcf_res == "low" else None
        if cfg.needs("lrc"):
            extras["disp_right"] = predict_right(model, left, right, cfg.iters)
        if cfg.needs("dde") and (cfg.filter == "dde" or _has_features(out_o)):
            extras["dde_conf"] = dde_from_output(out_o, cfg.dde_interp, cfg.dde_upsample)
    disp = preds[1.0]
    if delta_low is None:
        w_ic, delta = filters.ipcf(iters, eps=cfg.eps_ic, tau=cfg.tau_ic, n=n)
    else:
        delta = delta_low
        w_ic = filters.soft_weight(delta, cfg.eps_ic, cfg.tau_ic)
    w_rc = sigma = w_soft = None
    if cfg.needs("rc"):
        w_rc, sigma = filters.mrpcf(list(preds.values()), eps=cfg.eps_rc, tau=cfg.tau_rc)
    if cfg.norm != "px":
        x_rc, x_ic = normalised_stats(sigma, delta, disp, cfg)
        w_ic = filters.soft_weight(x_ic, cfg.eps_ic, cfg.tau_ic)
        if x_rc is not None:
            w_rc = filters.soft_weight(x_rc, cfg.eps_rc, cfg.tau_rc)
    if w_rc is not None:
        w_soft = w_rc * w_ic
    if "disp_right" in extras:
        extras["w_lrc"], extras["lrc_diff"] = filters.lrc(
            disp, extras["disp_right"], threshold=cfg.lrc_threshold, soft=True, eps=cfg.lrc_eps)
    if "dde_conf" in extras:
        extras["w_dde"] = (filters.dde_weight(extras["dde_conf"], "percentile", keep_percent=cfg.dde_percentile)
                           if cfg.dde_rule == "percentile" else extras["dde_conf"])
    cap = _cap_exceed_frac(model, disp, cfg.scales)
    if cap is not None:
        extras["cap_exceed_frac"] = cap
    weight = filters.combine(cfg.mode, cfg.filter, w_rc=w_rc, w_ic=w_ic, w_lrc=extras.get("w_lrc"),
                             w_dde=extras.get("w_dde"), like=disp)
    weight = weight.masked_fill(weight < WEIGHT_FLOOR, 0.0)  # see WEIGHT_FLOOR
    return TeacherOutput(disp=disp, preds_by_scale=preds, iters=iters, w_rc=w_rc, w_ic=w_ic,
                         w_soft=w_soft, sigma=sigma, delta=delta, extras=extras, weight=weight, n_iters=n)
