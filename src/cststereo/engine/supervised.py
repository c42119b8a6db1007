"""Supervised training of a stereo model: config, presets and the ``train`` entry point."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from cststereo.config import from_dict, replace, to_dict
from cststereo.engine.batches import DatasetSpec, StepBatches, batch_loader
from cststereo.engine.hooks import EMAHook, EveryN, JSONLLogger, ProgressBar, StopAfter
from cststereo.engine.distributed import SINGLE, init_distributed
from cststereo.engine.trainer import OptimConfig, Trainer, atomic_torch_save, fit_run, open_run, unwrap
from cststereo.errors import ConfigError


@dataclass(frozen=True)
class AugmentConfig:
    """Joint augmentation of labelled training pairs (RAFT-Stereo's dense recipe by default)."""

    crop: tuple[int, int] = (320, 720)
    min_log2_scale: float = -0.2
    max_log2_scale: float = 0.4
    stretch_prob: float = 0.8
    max_stretch: float = 0.2
    spatial_prob: float = 1.0
    brightness: float = 0.4
    contrast: float = 0.4
    saturation: tuple[float, float] = (0.0, 1.4)
    hue: float = 0.5 / 3.141592653589793
    asymmetric_prob: float = 0.2
    eraser_prob: float = 0.5


@dataclass(frozen=True)
class TrainConfig(OptimConfig):
    """Supervised training; lr, weight_decay, pct_start, grad_clip, max_nonfinite_in_a_row, amp
    and schedule_pad come from :class:`cststereo.engine.trainer.OptimConfig`. ``batch_size`` is
    the global batch of a step (split over the ranks of a distributed run)."""

    model: str = "raft_stereo"
    model_kwargs: dict[str, Any] = field(default_factory=dict)
    init: str | None = None  # checkpoint to start from (project or authors' file, or asset name)
    datasets: tuple[DatasetSpec, ...] = ()
    val_dataset: DatasetSpec | None = None
    val_every: int = 0
    val_iters: int | None = None
    batch_size: int = 8
    steps: int = 200_000
    train_iters: int | None = None
    gamma: float = 0.9
    adjust_gamma: bool = True  # RAFT-Stereo's gamma' = gamma^(15/(n-1)); False: gamma^(n-1-i) as given
    max_disp: float = 700.0
    optimizer: Literal["adamw", "adam"] = "adamw"
    schedule: Literal["onecycle", "crestereo"] = "onecycle"
    epoch_steps: int = 500  # schedule=crestereo: steps per "epoch" of the authors' per-epoch rule
    augment: AugmentConfig = AugmentConfig()
    seed: int = 0
    save_every: int = 1000
    log_every: int = 10
    num_workers: int = 0
    device: str = "cpu"
    ema_decay: float | None = None  # also keep an EMA of the weights (saved as ema.safetensors)
    freeze_bn: bool = False  # keep BatchNorm2d in eval mode (IGEV's SceneFlow recipe; BatchNorm3d still trains)
    init_loss_weight: float = 1.0  # IGEV: weight of the smooth-L1 loss on the up-sampled initial disparity
    init_max_disp: float = 192.0  # IGEV: ground truth >= this is masked out of that loss (the authors' 192)


PRESETS: dict[str, TrainConfig] = {
    # The authors' SceneFlow recipe (train_stereo.py): 200k steps, batch 8, crop 320x720, lr 2e-4.
    "sceneflow": TrainConfig(
        model="raft_stereo",
        datasets=(
            DatasetSpec("sceneflow", {"root": "datasets", "render_pass": "clean"}, 1.0),
            DatasetSpec("sceneflow", {"root": "datasets", "render_pass": "final"}, 1.0),
        ),
        batch_size=8, steps=200_000, lr=2e-4, train_iters=22,
    ),
    # IGEV-Stereo's / Selective-IGEV's SceneFlow recipe (their train_stereo.py): finalpass only, batch 8,
    # 200k steps, crop 320x736, lr 2e-4, 22 iterations, BatchNorm2d frozen, init-disparity smooth L1
    # plus the sequence loss, ground truth >= 192 px masked.
    **{f"sceneflow-{fam}": TrainConfig(
        model=name,
        datasets=(DatasetSpec("sceneflow", {"root": "datasets", "render_pass": "final"}, 1.0),),
        batch_size=8, steps=200_000, lr=2e-4, train_iters=22, max_disp=192.0, freeze_bn=True,
        augment=AugmentConfig(crop=(320, 736)),
    ) for fam, name in (("igev", "igev_stereo"), ("selective", "selective_igev"))},
    # The synthetic source domain on CPU: the recipe of the shipped raft_stereo_tiny model.
    "tiny-synth": TrainConfig(
        model="raft_stereo_tiny",
        datasets=(DatasetSpec("synthetic", {"preset": "source", "n": 1_000_000, "size": [128, 256]}, 1.0),),
        val_dataset=DatasetSpec("synthetic", {"preset": "source", "n": 32, "size": [128, 256], "seed": 999}),
        val_every=250,
        batch_size=4, steps=3000, lr=4e-4, weight_decay=1e-5, pct_start=0.05, train_iters=8,
        augment=AugmentConfig(crop=(96, 192), min_log2_scale=-0.2, max_log2_scale=0.2,
                              stretch_prob=0.5, max_stretch=0.1),
        save_every=250, log_every=10, num_workers=1, ema_decay=0.998,
    ),
    # The tiny IGEV models on CPU (the shipped selective_igev_tiny-synth is trained with it): from
    # scratch on the mixture that raft_stereo_tiny-synth ends on (source_wide 0.75 + source 0.25),
    # 1400 steps (about an hour on 2 cores: a step costs ~2.5x raft_stereo_tiny's), otherwise the
    # tiny-synth recipe. max_disp 96 covers source_wide's disparities (<= a third of 256 px).
    **{f"tiny-synth-{fam}": TrainConfig(
        model=name,
        datasets=(DatasetSpec("synthetic", {"preset": "source_wide", "n": 1_000_000, "size": [128, 256]}, 0.75),
                  DatasetSpec("synthetic", {"preset": "source", "n": 1_000_000, "size": [128, 256],
                                            "seed": 1}, 0.25)),
        val_dataset=DatasetSpec("synthetic", {"preset": "source_wide", "n": 32, "size": [128, 256], "seed": 999}),
        val_every=200,
        batch_size=4, steps=1400, lr=4e-4, weight_decay=1e-5, pct_start=0.05, train_iters=8, init_max_disp=96.0,
        augment=AugmentConfig(crop=(96, 192), min_log2_scale=-0.2, max_log2_scale=0.2,
                              stretch_prob=0.5, max_stretch=0.1),
        save_every=250, log_every=10, num_workers=1, ema_decay=0.998,
    ) for fam, name in (("igev", "igev_stereo_tiny"), ("selective", "selective_igev_tiny"))},
    # Fine-tunes the tiny-synth model on the wider, real-like source domain (disparity up to a
    # third of the width, thin bars, textureless regions, exposure changes) mixed with the
    # original source domain against forgetting: the recipe of raft_stereo_tiny-wide.
    "tiny-wide": TrainConfig(
        model="raft_stereo_tiny",
        init="raft_stereo_tiny-synth",
        datasets=(DatasetSpec("synthetic", {"preset": "source_wide", "n": 1_000_000, "size": [128, 256]}, 0.75),
                  DatasetSpec("synthetic", {"preset": "source", "n": 1_000_000, "size": [128, 256],
                                            "seed": 1}, 0.25)),
        val_dataset=DatasetSpec("synthetic", {"preset": "source_wide", "n": 32, "size": [128, 256], "seed": 999}),
        val_every=250,
        batch_size=4, steps=3500, lr=2e-4, weight_decay=1e-5, pct_start=0.05, train_iters=8,
        augment=AugmentConfig(crop=(112, 224), min_log2_scale=-0.2, max_log2_scale=0.2,
                              stretch_prob=0.5, max_stretch=0.1),
        save_every=250, log_every=10, num_workers=1, ema_decay=0.998,
    ),
    # The CREStereo authors' recipe (megvii train.py, cfgs/train.yaml): Adam 4e-4, warm-up over 2 %,
    # constant to 60 %, linear decay to 5 % (epochs of 500 steps), no clipping, loss weight 0.8
    # over every prediction of the cascade, max_disp 256, crop 384x512, 8 GPUs x 2, 300k steps.
    # Their data (the CREStereo synthetic set) has no reader here: SceneFlow stands in.
    "crestereo": TrainConfig(
        model="crestereo",
        datasets=(
            DatasetSpec("sceneflow", {"root": "datasets", "render_pass": "clean"}, 1.0),
            DatasetSpec("sceneflow", {"root": "datasets", "render_pass": "final"}, 1.0),
        ),
        batch_size=16, steps=300_000, lr=4e-4, weight_decay=0.0, grad_clip=0.0, train_iters=10,
        gamma=0.8, adjust_gamma=False, max_disp=256.0, optimizer="adam", schedule="crestereo", epoch_steps=500,
        augment=AugmentConfig(crop=(384, 512), min_log2_scale=-0.737, max_log2_scale=0.0, stretch_prob=0.0,
                              brightness=0.2, contrast=0.2, saturation=(1.0, 1.0), hue=0.0,
                              asymmetric_prob=1.0, eraser_prob=0.5),
    ),
    # crestereo_tiny on the synthetic 'source' domain on CPU, the authors' optimiser and schedule
    # (600 "epochs" of 5 steps), loss and augmentation at the tiny-synth size.
    "crestereo-tiny-synth": TrainConfig(
        model="crestereo_tiny",
        datasets=(DatasetSpec("synthetic", {"preset": "source", "n": 1_000_000, "size": [128, 256]}, 1.0),),
        val_dataset=DatasetSpec("synthetic", {"preset": "source", "n": 32, "size": [128, 256], "seed": 999}),
        val_every=250,
        batch_size=4, steps=3000, lr=4e-4, weight_decay=0.0, grad_clip=0.0, train_iters=4,
        gamma=0.8, adjust_gamma=False, max_disp=256.0, optimizer="adam", schedule="crestereo", epoch_steps=5,
        augment=AugmentConfig(crop=(96, 192), min_log2_scale=-0.737, max_log2_scale=0.0, stretch_prob=0.0,
                              brightness=0.2, contrast=0.2, saturation=(1.0, 1.0), hue=0.0,
                              asymmetric_prob=1.0, eraser_prob=0.5),
        save_every=250, log_every=10, num_workers=1, ema_decay=0.998,
    ),
}


def get_preset(name: str, overrides: dict[str, Any] | None = None) -> TrainConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown training preset {name!r}; known: {', '.join(sorted(PRESETS))}")
    cfg = PRESETS[name]
    return replace(cfg, overrides) if overrides else cfg


def config_from_json(path: str) -> TrainConfig:
    with open(path) as fh:
        return from_dict(TrainConfig, json.load(fh))


def build_transform(aug: AugmentConfig):
    from cststereo.data import transforms as T

    return T.Compose([
        T.RandomRescale(min_log2=aug.min_log2_scale, max_log2=aug.max_log2_scale,
                        stretch_prob=aug.stretch_prob, max_stretch=aug.max_stretch,
                        prob=aug.spatial_prob, min_size=aug.crop),
        T.RandomCrop(*aug.crop),
        T.ColorJitter(brightness=aug.brightness, contrast=aug.contrast, saturation=aug.saturation,
                      hue=aug.hue, asymmetric_prob=aug.asymmetric_prob),
        T.RightEraser(prob=aug.eraser_prob),
    ])


def build_model(cfg: TrainConfig, device: torch.device):
    from cststereo.models import create_model, load_checkpoint

    if cfg.init:  # the architecture comes from the checkpoint; only the volume's range can change
        other = sorted(set(cfg.model_kwargs) - {"max_disp"})
        if other:
            raise ConfigError(f"model_kwargs {other} cannot change a model loaded from init={cfg.init!r} (its "
                              f"checkpoint fixes the architecture); only max_disp (a geometry volume's range) can")
        model = load_checkpoint(cfg.init, model=cfg.model, device=str(device), max_disp=cfg.model_kwargs.get("max_disp"))
    else:
        model = create_model(cfg.model, **cfg.model_kwargs)
    return model.to(device)


def supervised_step_fn(model, loader_iter, cfg: TrainConfig, device: torch.device, dist=SINGLE):
    """The step function of plain supervised training: the next batch, sequence loss (``model``
    may be DDP-wrapped; the batch is then this rank's share, the loss that of the global batch)."""
    from cststereo.losses import init_disparity_loss, sequence_loss
    from cststereo.models.blocks import freeze_batchnorm2d

    iters = cfg.train_iters or unwrap(model).train_iters
    autocast = cfg.autocast(device)

    def step_fn(step: int):
        if cfg.freeze_bn:  # after the trainer's model.train(); any model (DDP-wrapped too)
            freeze_batchnorm2d(unwrap(model))
        batch = next(loader_iter)
        left, right = batch["left"].to(device), batch["right"].to(device)
        disp, valid = batch["disp"].to(device), batch["valid"].to(device)
        with autocast:
            out = model(left, right, iters=iters)
        iters_fp32 = [d.float() for d in out.disp_iters]
        loss, metrics = sequence_loss(iters_fp32, disp, valid, gamma=cfg.gamma, max_disp=cfg.max_disp,
                                      adjust_gamma=cfg.adjust_gamma, dist=dist if dist.enabled else None)
        if "init_disp_up" in out.aux and cfg.init_loss_weight:
            init = init_disparity_loss(out.aux["init_disp_up"], disp, valid, max_disp=cfg.init_max_disp,
                                       dist=dist if dist.enabled else None)
            loss = loss + cfg.init_loss_weight * init
            metrics = {**metrics, "loss": float(loss.detach()), "init_loss": float(init.detach())}
        return loss, metrics

    return step_fn


def train(cfg: TrainConfig, out_dir: str | Path, *, resume: bool = False, progress: bool = True,
          tensorboard: bool = True, stop_after: int | None = None, dist_backend: str | None = None) -> Path:
    """Train a model with ``cfg``; writes ``out_dir/{last,best?}.safetensors``, trainer state, logs.

    With ``resume`` the run continues from ``out_dir/trainer_state.pt`` exactly where it stopped
    (same batches, same optimiser and schedule state; a damaged last state falls back to
    ``trainer_state.prev.pt``). ``stop_after`` ends this call after that many steps (resumable).
    Under torchrun every rank trains its share of each global batch in DistributedDataParallel
    (``dist_backend``: auto, nccl or gloo); rank 0 alone logs, validates and writes files.
    Returns the final checkpoint path.
    """
    dist, device = init_distributed(cfg.device, dist_backend)
    try:
        return _train(cfg, Path(out_dir), dist, device, resume, progress, tensorboard, stop_after)
    finally:
        dist.close()


def _train(cfg, out, dist, device, resume, progress, tensorboard, stop_after) -> Path:
    from cststereo.models import save_checkpoint

    torch.manual_seed(cfg.seed)
    if not cfg.datasets:
        raise ConfigError("TrainConfig.datasets is empty: name at least one dataset to train on")
    datasets = [spec.build() for spec in cfg.datasets]
    batches = StepBatches(datasets, [s.weight for s in cfg.datasets], batch_size=cfg.batch_size,
                          transform=build_transform(cfg.augment), seed=cfg.seed, total_steps=cfg.steps)
    batches.share = dist.share(cfg.batch_size) if dist.enabled else None
    model = build_model(cfg, device)
    opt, sched = cfg.build_optimizer(model.parameters(), cfg.steps, optimizer=cfg.optimizer,
                                     schedule=cfg.schedule, epoch_steps=cfg.epoch_steps)
    state_path, state, start = open_run(out, to_dict(cfg), resume, dist)
    extra = {}
    if cfg.ema_decay is not None:
        from cststereo.selftrain.ema import EMATeacher

        extra["ema"] = EMATeacher(model, decay=cfg.ema_decay, every=1)
    if state is not None and "model" not in state:  # a state saved before it held the weights
        from cststereo.models import load_checkpoint

        model.load_state_dict(load_checkpoint(out / "last.safetensors", model=cfg.model).state_dict())
    wrapped = dist.wrap(model, device)
    loader = batch_loader(batches, start, num_workers=cfg.num_workers)
    logger = JSONLLogger(out / "log.jsonl", every=cfg.log_every, tensorboard=tensorboard)
    trainer = Trainer(wrapped, opt, sched, supervised_step_fn(wrapped, loader, cfg, device, dist),
                      total_steps=cfg.steps, grad_clip=cfg.grad_clip, extra_state=extra,
                      max_nonfinite_in_a_row=cfg.max_nonfinite_in_a_row, dist=dist)
    if state is not None:
        trainer.load_state_dict(state)
    val_ds = cfg.val_dataset.build() if cfg.val_dataset is not None and dist.is_main else None

    def save(tr, step):
        replicas = {"model": tr.module, **({"EMA weights": extra["ema"].module} if "ema" in extra else {})}
        dist.check_replicas(replicas)
        if not dist.is_main:
            return None
        metrics = {}
        ema_metrics = {}
        if val_ds is not None and cfg.val_every and (step % cfg.val_every == 0 or step == tr.total_steps):
            metrics = validate(tr.module, val_ds, iters=cfg.val_iters, device=device)
            row = {f"val_{k}": v for k, v in metrics.items()}
            if "ema" in extra:
                ema_metrics = validate(extra["ema"].module, val_ds, iters=cfg.val_iters, device=device)
                row.update({f"val_ema_{k}": v for k, v in ema_metrics.items()})
            logger.write({"step": step, **row})
        meta = {"train_config": to_dict(cfg)}
        save_checkpoint(out / "last.safetensors", tr.module, step=step, metrics=metrics, extra=meta)
        if "ema" in extra:
            save_checkpoint(out / "ema.safetensors", extra["ema"].module, step=step, metrics=ema_metrics,
                            extra={**meta, "ema_decay": cfg.ema_decay})
        atomic_torch_save(tr.state_dict(), state_path, keep_previous=True)
        return None

    every = cfg.save_every if not cfg.val_every else min(cfg.save_every, cfg.val_every)
    trainer.hooks = [logger, ProgressBar(progress, desc="train")] if dist.is_main else []
    trainer.hooks.append(EveryN(every, save))
    if "ema" in extra:
        trainer.hooks.insert(0, EMAHook(extra["ema"]))
    if stop_after is not None:
        trainer.hooks.append(StopAfter(start + stop_after))
    t0 = time.time()
    fit_run(trainer, out, dist)
    if dist.is_main:
        logger.write({"step": trainer.step, "wall_seconds": time.time() - t0})
    dist.barrier()
    return out / "last.safetensors"


def validate(model, dataset, *, iters: int | None = None, device: torch.device | str = "cpu",
             scale: float = 1.0) -> dict:
    """EPE/bad-x of ``model`` on a labelled dataset (the same code path as ``cststereo evaluate``;
    ``scale``: the network runs on the views resized by it, scored at the dataset's size)."""
    from cststereo.engine.evaluate import evaluate

    result = evaluate(model, dataset, iters=iters, device=device, progress=False, scale=scale)
    return {k: v for k, v in result["aggregate"].items() if isinstance(v, (int, float))}
