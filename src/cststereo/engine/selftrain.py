"""Consistency-aware self-training (CST-Stereo, method.md section 1): the loop that wires its parts.

Per step: pick unlabelled samples (step-indexed, so resume is exact), get the teacher's
pseudo-label P^O and weight map for each FULL image (:mod:`cststereo.selftrain.labels`, cached
until the next EMA update: the teacher does not change in between, so the cache changes no
number; SGBM anchors from :mod:`cststereo.selftrain.anchors`), crop image, label and weight
identically, strongly augment the student's copy, minimise the weighted L1 sequence loss, and
move the teacher towards the student every K steps; the run keeps the student that
:mod:`cststereo.selftrain.selector` chooses. The config is
:class:`cststereo.engine.selftrain_config.SelfTrainConfig`; the named recipes are in
:mod:`cststereo.engine.recipes`.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch

from cststereo.config import to_dict
from cststereo.engine.batches import StepBatches, step_generator
from cststereo.engine.distributed import SINGLE, Dist, init_distributed
from cststereo.engine.hooks import (EMAHook, EveryN, FitToDeadline, JSONLLogger, ProgressBar, RunClock, StopAfter,
                                    StopAtTime, _duration)
from cststereo.engine.phases import Phases
from cststereo.engine.selftrain_config import SelfTrainConfig
from cststereo.engine.trainer import Trainer, atomic_torch_save, fit_run, open_run, unwrap
from cststereo.errors import ConfigError, InputError
from cststereo.models.blocks import freeze_batchnorm2d
from cststereo.selftrain.anchors import with_anchor
from cststereo.selftrain.augment import apply_params, sample_params
from cststereo.selftrain.ema import EMATeacher
from cststereo.selftrain.labels import MAPS, PseudoLabeller
from cststereo.selftrain.selector import Selector
from cststereo.selftrain.teacher import _cap_exceed_frac, teacher_pass

__all__ = ["SelfTrainConfig", "SelfTrainStep", "in_view", "selftrain"]


def in_view(disp: torch.Tensor) -> torch.Tensor:
    """1 where a left pixel's match under ``disp`` (...,H,W, left view) lies inside the right
    view of the same width (column - disparity >= 0), else 0; non-finite disparities count as
    out of view."""
    cols = torch.arange(disp.shape[-1], device=disp.device, dtype=disp.dtype)
    return (cols - disp >= 0).to(disp.dtype)


_warned_small: set[str] = set()


def _cover_crop(sample, crop: tuple[int, int]):
    """An image smaller than the crop is enlarged (aspect kept, disparity scaled) until it covers it."""
    h, w = sample.size
    ch, cw = crop
    if h >= ch and w >= cw:
        return sample
    from cststereo.data.datasets import rescale_sample

    s = max(ch / h, cw / w)
    while round(h * s) < ch or round(w * s) < cw:
        s *= 1.001
    name = sample.name or "?"
    if name not in _warned_small:
        _warned_small.add(name)
        import warnings

        warnings.warn(f"image {name} is {h}x{w}, smaller than the crop {ch}x{cw}: enlarged by {s:.3f} "
                      "for self-training (lower `crop` to avoid this)", stacklevel=3)
    return rescale_sample(sample, s)


def _crop_box(h: int, w: int, crop: tuple[int, int], g: torch.Generator, name: str) -> tuple[int, int]:
    ch, cw = crop
    if h < ch or w < cw:
        raise InputError(f"image {name} is {h}x{w}, smaller than the crop {ch}x{cw}: lower crop")
    y = int(torch.randint(h - ch + 1, (1,), generator=g))
    x = int(torch.randint(w - cw + 1, (1,), generator=g))
    return y, x


class SelfTrainStep:
    """The step function: builds the batch for ``step`` and returns (loss, logs).

    In a distributed run (``dist``; ``student`` DDP-wrapped) it builds only this rank's share of
    the global batch: the same crops, pseudo-labels (cached per rank for its own images) and
    augmentation draws as those positions of the single-process batch; the loss is normalised
    by the global batch.
    """

    def __init__(self, student, teacher: EMATeacher, unlabelled: StepBatches | None,
                 labelled: StepBatches | None, cfg: SelfTrainConfig, device: torch.device,
                 dist: Dist = SINGLE, phases=None):
        self.student, self.teacher, self.cfg, self.device = student, teacher, cfg, device
        self.unlabelled, self.labelled = unlabelled, labelled
        t, a = cfg.teacher, cfg.anchor
        self.labeller = PseudoLabeller(teacher, cfg.filters, device, cache=t.cache, anchor=a.method,
                                       anchor_weight=a.weight, anchor_fill=a.fill, compile=t.compile,
                                       max_pixels=t.max_pixels, anchor_uniqueness=a.uniqueness, batch_pixels=t.batch_pixels, phases=phases)
        self.iters = cfg.train_iters or unwrap(student).train_iters
        self.dist = dist

    def precompute_plan(self) -> tuple[list[tuple[int, int]], bool, bool]:
        """What :meth:`precompute` would compute: the unlabelled (dataset, index) pairs, whether
        their labels (a frozen teacher on the full images, cached) and whether their anchors."""
        lab = self.labeller
        if not self.cfg.teacher.precompute or self.unlabelled is None:
            return [], False, False
        labels = self.cfg.teacher.input == "full" and lab.cache_enabled and lab.frozen
        anchors = lab.anchor != "none"
        # the datasets interleaved (the same images at two scales are two datasets), so that the
        # time per image so far, and with it the ETA, is representative from the first images on
        items = sorted(((d, i) for d, ds in enumerate(self.unlabelled.datasets) for i in range(len(ds))),
                       key=lambda di: (di[1], di[0]))
        return (items if labels or anchors else []), labels, anchors

    def precompute(self, say=None) -> int:
        """teacher.precompute: before the first step, the frozen teacher's labels and the SGBM
        anchors of every unlabelled image, one image after the other, with a progress line and
        an ETA per image (``say``: where the lines go). The steps then find them in the caches:
        the same maps as computing each image's when it is first drawn (the teacher does not move
        and an anchor is computed once per image either way). Returns the images computed."""
        items, labels, anchors = self.precompute_plan()
        what = ("teacher labels and SGBM anchors" if labels and anchors else
                "teacher labels" if labels else "SGBM anchors")
        t0 = time.perf_counter()
        for n, (d, i) in enumerate(items, 1):
            sample = self._load("u", d, i, self.unlabelled)
            key = ("u", d, i)
            if labels:
                self.labeller(key, sample.left, sample.right)  # the labels, and the anchor from them
            else:
                self.labeller.anchor_for(key, sample.left, sample.right)
            if say is not None:
                per = (time.perf_counter() - t0) / n
                say(f"{what} {n}/{len(items)} ({sample.name or i}, {sample.size[0]}x{sample.size[1]}), computed "
                    f"once before the first step: {per:.1f} s per image, {_duration(per * (len(items) - n))} left")
        return len(items)

    def _items(self, step: int):
        n_lab = self.cfg.data.labelled_per_batch
        items = []
        if self.unlabelled is not None and self.cfg.batch_size - n_lab > 0:
            items += [("u", d, i, self.unlabelled) for d, i in self.unlabelled.indices(step)]
        if self.labelled is not None and n_lab:
            items += [("l", d, i, self.labelled) for d, i in self.labelled.indices(step)]
        return items

    def _load(self, kind: str, d: int, i: int, pool: StepBatches):
        """Sample ``i`` of dataset ``d``, enlarged where it is smaller than the crop."""
        sample = pool.datasets[d][i]
        if kind == "u" and sample.disp is not None:
            raise InputError(f"unlabelled dataset {d} returned labels for {sample.name}: build it with labels=False")
        return _cover_crop(sample, self.cfg.crop)

    def _one(self, kind: str, d: int, i: int, sample, g: torch.Generator):
        """Crop of one loaded sample: (left, right, gt or None, valid or None, teacher maps or None)."""
        h, w = sample.size
        y, x = _crop_box(h, w, self.cfg.crop, g, sample.name or str(i))
        ch, cw = self.cfg.crop
        crop = lambda t: t[..., y:y + ch, x:x + cw]  # noqa: E731
        maps = None
        if self.cfg.teacher.input == "full":
            maps = {k: crop(v) for k, v in self.labeller((kind, d, i), sample.left, sample.right).items()}
        elif kind == "u" and self.cfg.anchor.enabled:  # the teacher runs on the crops later
            maps = {"anchor": crop(self.labeller.anchor_for((kind, d, i), sample.left, sample.right))}
        gt = valid = None
        if kind == "l":
            gt, valid = crop(sample.disp), crop(sample.valid)
        return crop(sample.left), crop(sample.right), gt, valid, maps

    def _crop_teacher(self, left: torch.Tensor, right: torch.Tensor) -> list[dict[str, torch.Tensor]]:
        """teacher_input="crop": one batched teacher pass on the crops (the paper's Algorithm 1)."""
        out = teacher_pass(self.labeller.model, left, right, self.cfg.filters)
        return [{k: getattr(out, k)[b] for k in MAPS if getattr(out, k, None) is not None}
                for b in range(left.shape[0])]

    def __call__(self, step: int):
        from cststereo.losses import selftrain_loss

        if self.cfg.freeze_bn:  # after the trainer's model.train()
            freeze_batchnorm2d(unwrap(self.student))
        items = self._items(step)
        share = self.dist.share(len(items)) if self.dist.enabled else range(len(items))
        samples = {b: self._load(*items[b]) for b in share}
        if self.cfg.teacher.input == "full":  # teacher.batch_pixels: this step's misses of one size batched
            self.labeller.prefetch([(tuple(items[b][:3]), s.left, s.right) for b, s in samples.items()])
        parts = [self._one(*items[b][:3], samples[b], step_generator(self.cfg.seed, step, salt=b + 1))
                 for b in share]
        left = torch.stack([p[0] for p in parts]).to(self.device)  # B,3,h,w
        right = torch.stack([p[1] for p in parts]).to(self.device)
        if self.cfg.teacher.input == "full":
            maps = [p[4] for p in parts]
        else:
            maps = self._crop_teacher(left, right)
            maps = [m if p[4] is None else with_anchor(m, p[4]["anchor"], self.cfg.anchor.weight,
                                                       self.cfg.anchor.fill)
                    for m, p in zip(maps, parts)]
        target = torch.stack([m["disp"] for m in maps])  # B,1,h,w
        weight = torch.stack([m["weight"] for m in maps])
        for b, (_, _, gt, valid, _) in enumerate(parts):
            if gt is not None:  # sparse GT: labels where valid, pseudo-labels elsewhere
                valid = valid.to(self.device)
                target[b] = torch.where(valid, gt.to(self.device), target[b])
                weight[b] = torch.where(valid, torch.ones_like(weight[b]), weight[b])
        if self.cfg.mask_out_of_view:
            weight = weight * in_view(target)
        if self.cfg.augment.enabled:  # the draws of the global batch, this rank's positions
            params = sample_params(len(items), left.shape[-2], left.shape[-1], self.cfg.augment,
                                   step_generator(self.cfg.seed, step, salt=9973))
            left, right = apply_params(left, right, [params[b] for b in share])
        with self.cfg.autocast(self.device):
            out = self.student(left, right, iters=self.iters)
        loss, logs = selftrain_loss([d.float() for d in out.disp_iters], target, weight, gamma=self.cfg.gamma,
                                    normalize=self.cfg.normalize, dist=self.dist if self.dist.enabled else None,
                                    init_up=out.aux.get("init_disp_up"), init_weight=self.cfg.init_loss_weight)
        for key in ("w_rc", "w_ic", "w_soft"):
            if all(key in m for m in maps):
                logs[f"mean_{key}"] = float(torch.stack([m[key] for m in maps]).mean())
        anchored = [m["anchored"] for m in maps if "anchored" in m]
        if anchored:  # share of the unlabelled crops' pixels whose label is an anchor
            logs["anchor_frac"] = float(torch.stack(anchored).mean())
        if all("w_soft" in m for m in maps):
            logs["frac_w_soft_gt_0.5"] = float((torch.stack([m["w_soft"] for m in maps]) > 0.5).float().mean())
        cap = _cap_exceed_frac(self.teacher.module, target, self.cfg.filters.scales)
        if cap is not None:  # share of pseudo-labels at the model's max_disp in the largest teacher scale
            logs["cap_exceed_frac"] = cap
        logs["teacher_version"] = float(self.teacher.version)
        return loss, logs


def _progress_say(progress):
    """Where the run's phase lines go: stderr unless ``progress`` is False."""
    if not progress:
        return None
    import sys

    return lambda text: print(f"selftrain: {text}", file=sys.stderr, flush=True)


def recorded_predict_scale(meta: dict[str, Any]) -> dict[str, float]:
    """``{"predict_scale": s}`` for a run's checkpoints: the largest scale its unlabelled images are
    self-trained at (where the recipes' students measured best, docs/recipes.md), which predict,
    evaluate and export then use by default; {} when its datasets have no scale."""
    from cststereo.models.checkpoint import dataset_scales

    scales = dataset_scales({"extra": meta})
    return {"predict_scale": max(scales)} if scales else {}


def _pool(specs, cfg: SelfTrainConfig, labels: bool, batch: int, salt: int) -> StepBatches | None:
    if not specs or batch <= 0:
        return None
    datasets = [s.build(labels=labels) for s in specs]
    return StepBatches(datasets, [s.weight for s in specs], batch_size=batch, transform=None,
                       seed=cfg.seed * 31 + salt, total_steps=cfg.steps)


def selftrain(cfg: SelfTrainConfig, out_dir: str | Path, *, resume: bool = False, progress: bool = True,
              tensorboard: bool = True, stop_after: int | None = None,
              dist_backend: str | None = None, deadline: float | None = None) -> dict[str, Path]:
    """Run CST self-training; writes student/teacher checkpoints, trainer state and logs in out_dir.

    ``stop_after`` stops after that many steps of this call (the run can be resumed later; a
    damaged last trainer state falls back to the previous one). ``deadline`` (``time.time()``
    seconds) is a time budget: early in a fresh single-process run (after 5-20 steps, and again
    every half check interval) the run is shortened to the steps that fit it, its lr schedule
    rebuilt for that length (the log's rows ``replanned_steps``); a run that still reaches it
    stops after the first step that ends past it (the selection's best student so far stays
    ``best_student``; the log's last row says ``budget_stop``). Under torchrun each rank trains
    its share of every global batch in DistributedDataParallel (``dist_backend``: auto, nccl or
    gloo); the EMA teacher is never wrapped and stays identical on every rank (it follows the
    synchronised student); rank 0 alone logs, validates, selects ``best_student`` (broadcast to
    the other ranks) and writes files.
    """
    if not cfg.data.datasets and cfg.data.labelled_per_batch < cfg.batch_size:
        raise ConfigError("self-training needs at least one unlabelled dataset (datasets)")
    if not cfg.init:
        raise ConfigError("self-training needs init: the checkpoint of a pretrained model")
    dist, device = init_distributed(cfg.device, dist_backend)
    try:
        return _selftrain(cfg, Path(out_dir), dist, device, resume, progress, tensorboard, stop_after, deadline)
    finally:
        dist.close()


def _selftrain(cfg, out, dist, device, resume, progress, tensorboard, stop_after, deadline) -> dict[str, Path]:
    from cststereo.engine.supervised import validate
    from cststereo.models import load_checkpoint, save_checkpoint

    if cfg.anchor.enabled:  # fail before any work, not at the first anchor
        from cststereo.baselines import require_opencv

        require_opencv("anchor.method=sgbm")
    torch.manual_seed(cfg.seed)
    phases = Phases()
    t_start = time.time()
    student = load_checkpoint(cfg.init, model=cfg.model, device=str(device), max_disp=cfg.volume_max_disp or None)
    n_lab = cfg.data.labelled_per_batch
    unl = _pool(cfg.data.datasets, cfg, labels=False, batch=cfg.batch_size - n_lab, salt=1)
    lab = _pool(cfg.data.labelled, cfg, labels=True, batch=n_lab, salt=2)
    state_path, state, _ = open_run(out, to_dict(cfg), resume, dist, upgrade=SelfTrainConfig.upgrade_dict)
    if state is not None and "model" not in state:  # a state saved before it held the weights
        student.load_state_dict(load_checkpoint(out / "student.safetensors").state_dict())
    teacher = EMATeacher(student, decay=cfg.teacher.ema_decay, every=cfg.teacher.ema_every)  # never DDP-wrapped
    opt, sched = cfg.build_optimizer(student.parameters(), cfg.steps)
    wrapped = dist.wrap(student, device)
    step_fn = SelfTrainStep(wrapped, teacher, unl, lab, cfg, device, dist, phases=phases)
    selector = Selector(cfg.selection, unl, out, resume and dist.is_main, device, interval=cfg.select_interval,
                        tolerance=cfg.tolerance, iters=cfg.data.val_iters, labeller=step_fn.labeller)
    trainer = Trainer(wrapped, opt, sched, step_fn, total_steps=cfg.steps, grad_clip=cfg.grad_clip,
                      extra_state={"ema": teacher, "selector": selector},
                      max_nonfinite_in_a_row=cfg.max_nonfinite_in_a_row, dist=dist)
    trainer.phases = phases
    if state is not None:
        state = dict(state)
        if "selector" not in state.get("extra", {}):  # older states: best_student.json alone
            state["extra"] = {**state.get("extra", {}), "selector": dist.broadcast(selector.state_dict())}
        trainer.load_state_dict(state)
    logger = JSONLLogger(out / "log.jsonl", every=cfg.log_every, tensorboard=tensorboard)
    data = cfg.data
    val_ds = data.val_dataset.build() if data.val_dataset is not None and dist.is_main else None
    paths = {"student": out / "student.safetensors", "teacher": out / "teacher.safetensors"}
    meta = {"selftrain_config": to_dict(cfg)}
    meta.update(recorded_predict_scale(meta))
    teacher_val: dict[str, Any] = {}  # the teacher's validation metrics and the version they are of

    def checkpoint(tr, step):
        dist.check_replicas({"student": tr.module, "EMA teacher": teacher.module})
        if dist.is_main:
            metrics: dict[str, Any] = {}
            due_val = val_ds is not None and data.val_every and (step % data.val_every == 0 or step == tr.total_steps)
            if due_val:
                for k, v in validate(tr.module, val_ds, iters=data.val_iters, device=device,
                                     scale=data.val_scale).items():
                    metrics[f"val_student_{k}"] = v
                if teacher_val.get("version") != teacher.version:  # a frozen teacher: scored once
                    teacher_val.clear()
                    teacher_val.update(version=teacher.version, metrics=validate(
                        teacher.module, val_ds, iters=data.val_iters, device=device, scale=data.val_scale))
                metrics.update({f"val_teacher_{k}": v for k, v in teacher_val["metrics"].items()})
            due_sel = (step % cfg.select_interval == 0 and step >= cfg.selection.after * tr.total_steps) \
                or step == tr.total_steps
            if due_sel:
                with phases("checks"):
                    metrics.update(selector.score(tr.module, metrics))
            if metrics:
                logger.write({"step": step, **metrics})
            save_checkpoint(paths["student"], tr.module, step=step, metrics=metrics, extra=meta)
            save_checkpoint(paths["teacher"], teacher.module, step=step, metrics=metrics,
                            extra={**meta, "teacher_version": teacher.version})
            if due_sel:
                selector.consider(tr.module, step, metrics, meta)
        selector.best = dist.broadcast(selector.best)  # rank 0's choice on every rank
        patience = cfg.selection.stop_patience
        if patience and step < tr.total_steps and selector.stale_checks(step) >= patience:
            tr.stop_requested = True  # the same decision on every rank (from the broadcast best)
            if dist.is_main:
                logger.write({"step": step, "stopped_early": True, "best_step": selector.best["step"]})
        if dist.is_main:
            atomic_torch_save(tr.state_dict(), state_path, keep_previous=True)

    every = min(cfg.save_every, cfg.select_interval, data.val_every or cfg.save_every)
    run_clock = RunClock(cfg.select_interval, cfg.selection.after)
    trainer.hooks = [run_clock, EMAHook(teacher)]
    if dist.is_main:
        trainer.hooks += [logger, ProgressBar(progress, desc="selftrain", run_clock=run_clock)]
    trainer.hooks.append(EveryN(every, checkpoint))
    if stop_after is not None:
        trainer.hooks.append(StopAfter(trainer.step + stop_after))
    budget = StopAtTime(deadline, every, is_check=run_clock.is_check) if deadline is not None else None
    if budget is not None and resume is False and not dist.enabled:  # the budget plans the run's length, once
        def replan(tr, steps):
            from cststereo.engine.trainer import one_cycle

            tr.total_steps = steps
            tr.scheduler = one_cycle(tr.optimizer, lr=cfg.lr, total_steps=steps, pct_start=cfg.pct_start,
                                     pad=cfg.schedule_pad, at_step=tr.step)
            if dist.is_main:
                logger.write({"step": tr.step, "replanned_steps": steps, "planned_steps": cfg.steps})
            if say is not None:
                say(f"the budget fits {steps} of the {cfg.steps} steps: the run and its lr schedule now end at "
                    f"step {steps}")

        at = max(5, min(20, cfg.steps // 20))
        trainer.hooks.append(FitToDeadline(deadline, run_clock, replan, at=at, again=max(at, cfg.select_interval // 2)))
    if budget is not None:
        trainer.hooks.append(budget)
    t0 = time.time()
    say = _progress_say(progress) if dist.is_main else None
    with phases("precompute"):  # its labels and anchors count as "teacher labels" and "anchors"
        step_fn.precompute(say)
    if resume is False:
        if dist.is_main:
            start: dict[str, Any] = {}
            if val_ds is not None and data.val_every:
                m = validate(student, val_ds, iters=data.val_iters, device=device, scale=data.val_scale)
                start.update({f"val_student_{k}": v for k, v in m.items()})
                start.update({f"val_teacher_{k}": v for k, v in m.items()})
                teacher_val.update(version=teacher.version, metrics=m)  # the teacher starts as the student
            t_check = time.time()
            if say is not None:
                say(f"label-free check of the start model on {sum(len(i) for _, i in selector.images)} image(s)"
                    if cfg.selection.rule == "unsupervised" else "checking the start model")
            with phases("checks"):
                start.update(selector.score(student, start))
            if budget is not None:  # a later check costs about what the start's did
                budget.expect_check(time.time() - t_check)
            run_clock.expect_check(time.time() - t_check)
            logger.write({"step": 0, **start})
            selector.consider(student, 0, start, meta)
        selector.best = dist.broadcast(selector.best)
    fit_run(trainer, out, dist)
    if dist.is_main:
        wall = time.time() - t_start
        other = wall - sum(phases.seconds.values())  # loading, checkpoints and logs
        logger.write({"step": trainer.step, "wall_seconds": time.time() - t0, "run_seconds": wall,
                      "phase_seconds": {**phases.seconds, "other": other}, "phase_counts": phases.counts,
                      "cache_hits": step_fn.labeller.hits, "cache_misses": step_fn.labeller.misses,
                      **({"budget_stop": True} if budget is not None and budget.stopped_at is not None else {})})
    dist.barrier()
    paths["best_student"] = out / "best_student.safetensors"
    return paths


