"""The main job: evaluate the shipped model, self-train it with CST on unlabelled target images,
evaluate again, and write a report a person can read.

Real target data: the Middlebury 2014 Motorcycle pair bundled in scikit-image (its GT is used
for evaluation only, never for training or for choosing steps), or the user's own pairs. A
synthetic target domain supplies more unlabelled training pairs and a held-out labelled set on
which the self-trained checkpoint is chosen (the unsupervised-with-respect-to-the-real-data
criterion the issue asks for).
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cststereo.config import to_dict
from cststereo.engine.batches import DatasetSpec

METRIC_KEYS = ("epe", "d1", "bad1", "bad2", "bad3", "bad4", "rmse", "n_pixels")


@dataclass(frozen=True)
class DemoConfig:
    checkpoint: str = "raft_stereo_tiny-synth"
    real_scale: float = 0.5  # Motorcycle: 500x741 -> 250x370, the scale the shipped model suits
    left: tuple[str, ...] = ()  # user pairs instead of Motorcycle
    right: tuple[str, ...] = ()
    gt: tuple[str, ...] = ()
    target_preset: str = "target_real"
    target_size: tuple[int, int] = (160, 320)
    target_train: int = 48
    target_test: int = 16
    real_weight: float = 0.5  # share of the self-training batches drawn from the real pairs
    steps: int = 240
    val_every: int = 40
    batch_size: int = 4
    crop: tuple[int, int] = (96, 192)
    lr: float = 1e-4
    ema_every: int = 10
    ema_decay: float = 0.99
    scales: tuple[float, ...] = (1.5, 1.0, 0.75)
    mode: str = "soft"
    filter: str = "both"
    seed: int = 0
    device: str = "cpu"


QUICK = dict(target_train=6, target_test=3, steps=12, val_every=6, target_size=(128, 256))


def _metrics(m: dict) -> dict:
    return {k: m[k] for k in METRIC_KEYS if k in m}


def _real_specs(cfg: DemoConfig) -> tuple[DatasetSpec, str]:
    if cfg.left:
        kw = {"left": list(cfg.left), "right": list(cfg.right), "scale": cfg.real_scale}
        if cfg.gt:
            kw["gt"] = list(cfg.gt)
        return DatasetSpec("pairs", kw), "user_pairs"
    return DatasetSpec("motorcycle", {"scale": cfg.real_scale}), "motorcycle"


def _synth_specs(cfg: DemoConfig) -> tuple[DatasetSpec, DatasetSpec]:
    size = list(cfg.target_size)
    train = DatasetSpec("synthetic", {"preset": cfg.target_preset, "n": cfg.target_train, "size": size,
                                      "seed": 1000 + cfg.seed})
    test = DatasetSpec("synthetic", {"preset": cfg.target_preset, "n": cfg.target_test, "size": size,
                                     "seed": 5000})
    return train, test


def _save_pred(path: Path, arr: np.ndarray) -> None:
    from cststereo.io import write_pfm

    path.parent.mkdir(parents=True, exist_ok=True)
    write_pfm(path, arr.astype(np.float32))


def run_demo(cfg: DemoConfig, out_dir: str | Path, *, progress: bool = True) -> dict[str, Any]:
    """Run the whole job; returns the metrics.json content (also written to ``out_dir``)."""
    from cststereo.engine.confidence import evaluate_confidence
    from cststereo.engine.evaluate import evaluate
    from cststereo.engine.selftrain import SelfTrainConfig, selftrain
    from cststereo.models import load_checkpoint, resolve_checkpoint
    from cststereo.selftrain.teacher import FilterConfig

    t_start = time.time()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    real_spec, real_key = _real_specs(cfg)
    train_spec, test_spec = _synth_specs(cfg)
    real_eval = real_spec.build()
    has_gt = real_eval[0].disp is not None
    synth_test = test_spec.build()
    model = load_checkpoint(cfg.checkpoint, device=cfg.device)
    say = (lambda s: print(s, flush=True)) if progress else (lambda s: None)

    first_pred: dict[str, np.ndarray] = {}  # tag -> prediction of the first real pair (for the report)

    def score(m, tag: str) -> dict[str, dict]:
        res: dict[str, dict] = {}
        if has_gt:
            r = evaluate(m, real_eval, benchmark=None, device=cfg.device, progress=False, keep_predictions=True)
            res[real_key] = _metrics(r["tables"]["all"])
            preds = list(r["predictions"].items())
        else:
            from cststereo.engine.evaluate import predict

            preds = [(s.name, predict(m, s.left[None].to(cfg.device), s.right[None].to(cfg.device)).disp[0, 0].cpu().numpy())
                     for s in (real_eval[i] for i in range(len(real_eval)))]
        for name, pred in preds:
            stem = name.lower() if real_key == "motorcycle" else name
            _save_pred(out / "predictions" / f"{stem}_{tag}.pfm", pred)
        first_pred[tag] = preds[0][1]
        r = evaluate(m, synth_test, benchmark=None, device=cfg.device, progress=False)
        res["synthetic_target"] = _metrics(r["tables"]["all"])
        return res

    say(f"[1/4] evaluating {cfg.checkpoint} before self-training")
    before = score(model, "before")
    filt = FilterConfig(scales=cfg.scales, mode=cfg.mode, filter=cfg.filter)
    confidence = {}
    conf_curves = {}
    if has_gt:
        say("[2/4] ranking quality of the pseudo-label weights on the pretrained teacher")
        c = evaluate_confidence(model, real_eval, cfg=filt, device=cfg.device, progress=False)
        confidence[real_key] = {k: {"ause": v["ause"], "keep50_epe": v.get("keep50_epe"), "auc": v["auc"]}
                                for k, v in c["filters"].items()}
        conf_curves = c["curves"]
    say(f"[3/4] self-training for {cfg.steps} steps on unlabelled target images")
    st_cfg = SelfTrainConfig(
        init=str(resolve_checkpoint(cfg.checkpoint)),
        datasets=(DatasetSpec(real_spec.name, real_spec.kwargs, cfg.real_weight),
                  DatasetSpec(train_spec.name, train_spec.kwargs, 1.0 - cfg.real_weight)),
        val_dataset=test_spec, val_every=cfg.val_every, select="val", batch_size=cfg.batch_size,
        crop=cfg.crop, steps=cfg.steps, lr=cfg.lr, filters=filt, ema_every=cfg.ema_every,
        ema_decay=cfg.ema_decay, seed=cfg.seed, save_every=cfg.val_every, log_every=5, device=cfg.device)
    run_dir = out / "selftrain"
    paths = selftrain(st_cfg, run_dir, progress=progress, tensorboard=False)
    best_meta = json.loads((run_dir / "best_student.json").read_text())
    say(f"[4/4] evaluating the self-trained student (step {best_meta['step']}, chosen on the synthetic "
        "target's held-out set) and the final teacher")
    after = score(load_checkpoint(paths["best_student"], device=cfg.device), "after")
    after_teacher = score(load_checkpoint(paths["teacher"], device=cfg.device), "after_teacher")
    result = {
        "before": before, "after": after, "after_teacher": after_teacher, "confidence": confidence,
        "steps": cfg.steps, "selected_step": best_meta["step"], "seconds": time.time() - t_start,
        "resolution": _resolution(real_eval, cfg, real_key),
        "selection": "student checkpoint with the lowest EPE on the held-out synthetic target set "
                     "(validated every val_every steps, step 0 included); real GT never used",
        "config": to_dict(cfg), "checkpoint": cfg.checkpoint,
    }
    from cststereo.commands._common import write_json

    write_json(str(out / "metrics.json"), result)
    from cststereo.engine.demo_report import build_demo_report

    build_demo_report(out, result, real_eval, model, first_pred["before"], first_pred["after"],
                      conf_curves, filt, real_key)
    result["seconds"] = time.time() - t_start
    write_json(str(out / "metrics.json"), result)
    return result


def _resolution(ds, cfg: DemoConfig, key: str) -> str:
    h, w = ds[0].size
    return (f"{key} evaluated at {h}x{w} (scale {cfg.real_scale} of the files; disparities in pixels of "
            f"that size); synthetic target at {cfg.target_size[0]}x{cfg.target_size[1]}")
