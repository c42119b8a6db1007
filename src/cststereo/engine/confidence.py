"""How well each pseudo-label filter ranks the teacher's errors (method.md section 8).

For every labelled image: one teacher pass with every map computed, the absolute error of
P^O against GT, and per confidence map a sparsification curve (remove the least confident
pixels first), its AUC and AUSE against the oracle (remove by true error), plus the EPE of the
50 % most confident pixels. Curves and numbers are per image, then averaged over images.

Rankings use log-weights computed from sigma and delta (``-softplus(eps * (x - tau))``): the
same order as the weights themselves, without the ties that float32 saturation of the sigmoid
creates at w = 1 or w = 0.
"""
from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from cststereo import metrics as M
from cststereo.errors import InputError
from cststereo.selftrain.teacher import FilterConfig, normalised_stats, teacher_pass

FILTER_NAMES = ("w_rc", "w_ic", "w_soft", "lrc", "dde")


def confidence_maps(t, cfg: FilterConfig) -> dict[str, torch.Tensor]:
    """Ranking scores (higher = more trusted) for each filter of a TeacherOutput ``t``."""
    out: dict[str, torch.Tensor] = {}
    sigma, delta = normalised_stats(t.sigma, t.delta, t.disp, cfg)
    log_ic = -F.softplus(cfg.eps_ic * (delta - cfg.tau_ic))
    out["w_ic"] = log_ic
    if sigma is not None:
        log_rc = -F.softplus(cfg.eps_rc * (sigma - cfg.tau_rc))
        out["w_rc"] = log_rc
        out["w_soft"] = log_rc + log_ic
    if "lrc_diff" in t.extras:
        diff = t.extras["lrc_diff"]
        out["lrc"] = -torch.where(torch.isfinite(diff), diff, torch.full_like(diff, 1e6))
    if "dde_conf" in t.extras:
        out["dde"] = t.extras["dde_conf"]
    return out


def evaluate_confidence(model, dataset: Iterable, *, cfg: FilterConfig | None = None,
                        metric: str = "epe", threshold: float | None = None, use_nocc: bool = False,
                        limit: int | None = None, device: str | torch.device = "cpu",
                        progress: bool = True, seed: int = 0) -> dict[str, Any]:
    """Sparsification analysis of every filter on a labelled dataset.

    Returns ``{"filters": {name: {"ause", "auc", "keep50_epe", ...}}, "curves": {name: (density,
    value)}, "per_image": [{"name", map name: its report}], "metric": ..., "n_images": N,
    "cap_exceed_frac": mean over images or None}`` with
    ``random`` and ``oracle`` rows included (``per_image`` has no oracle row).
    """
    from tqdm.auto import tqdm

    cfg = cfg or FilterConfig()
    cfg = FilterConfig(**{**cfg.__dict__, "compute_all": True})
    device = torch.device(device)
    n = len(dataset) if limit is None else min(limit, len(dataset))
    reports: dict[str, list[dict]] = {}
    curves: dict[str, list] = {}
    names: list[str] = []
    rng = np.random.default_rng(seed)
    caps: list[float] = []
    for i in tqdm(range(n), desc="confidence", disable=not progress, dynamic_ncols=True):
        s = dataset[i]
        if s.disp is None:
            raise InputError(f"sample {s.name or i} has no ground truth: confidence evaluation needs labels")
        names.append(s.name or str(i))
        t = teacher_pass(model, s.left[None].to(device), s.right[None].to(device), cfg)
        if "cap_exceed_frac" in t.extras:
            caps.append(float(t.extras["cap_exceed_frac"]))
        gt = s.disp[0].numpy()
        mask = s.valid[0].numpy() & np.isfinite(gt)
        if use_nocc and s.nocc is not None:
            mask &= s.nocc[0].numpy()
        err = M.abs_error(t.disp[0, 0].cpu().numpy(), np.where(mask, gt, 0.0))
        maps = {k: v[0, 0].cpu().numpy() for k, v in confidence_maps(t, cfg).items()}
        maps["random"] = rng.random(err.shape)
        kw = dict(metric=metric, threshold=threshold)
        for name, conf in maps.items():
            reports.setdefault(name, []).append(M.confidence_report(conf, err, mask, **kw))
            curves.setdefault(name, []).append(M.sparsification_curve(conf, err, mask, **kw))
        curves.setdefault("oracle", []).append(M.oracle_curve(err, mask, **kw))
    if not reports:
        raise InputError("the confidence dataset is empty")
    result = {name: M.mean_reports(r) for name, r in reports.items()}
    result["oracle"] = {"ause": 0.0, "auc": result["random"]["auc_oracle"],
                        "keep50": _at_density(curves["oracle"], 0.5), "n_images": result["random"]["n_images"]}
    if metric == "epe":
        result["oracle"]["keep50_epe"] = result["oracle"]["keep50"]
    mean_curves = {k: M.mean_curve(v) for k, v in curves.items()}
    per_image = [{"name": name, **{k: reports[k][j] for k in reports}} for j, name in enumerate(names)]
    return {"filters": result, "curves": {k: (c.density.tolist(), c.value.tolist()) for k, c in mean_curves.items()},
            "per_image": per_image,
            "metric": metric, "threshold": threshold, "n_images": n,
            "ranking": "log-weights from sigma/delta (same order as w_rc, w_ic, w_soft)",
            # models with a max_disp (IGEV): share of pixels whose disparity x the largest scale reaches it
            "cap_exceed_frac": float(np.mean(caps)) if caps else None}


def _at_density(curves: Sequence, density: float) -> float:
    """Mean over images of each curve's value at the sample nearest ``density``."""
    vals = [float(c.value[int(np.argmin(np.abs(np.asarray(c.density) - density)))]) for c in curves]
    return float(np.mean(vals))


def format_confidence_table(filters: dict[str, dict]) -> str:
    lines = [f"{'filter':10s}{'AUSE':>9s}{'AUC':>9s}{'keep50':>9s}"]
    order = [k for k in ("oracle", "w_soft", "w_rc", "w_ic", "lrc", "dde", "random") if k in filters]
    for k in order:
        r = filters[k]
        lines.append(f"{k:10s}{r['ause']:9.3f}{r['auc']:9.3f}{r.get('keep50_epe', float('nan')):9.3f}")
    return "\n".join(lines)
