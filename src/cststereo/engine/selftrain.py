"""Consistency-aware self-training (CST-Stereo, method.md section 1): config and loop.

Per step: pick unlabelled samples (step-indexed, so resume is exact), get the teacher's
pseudo-label P^O and weight map for each FULL image (cached until the next EMA update: the
teacher does not change in between, so the cache changes no number), crop image, label and
weight identically, strongly augment the student's copy, minimise the weighted L1 sequence
loss, and move the teacher towards the student every K steps.
"""
from __future__ import annotations

import copy
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
import torch.nn.functional as F

from cststereo.baselines import range_from_prediction as anchor_range  # SGBM's range from a prediction
from cststereo.config import replace, to_dict
from cststereo.engine.batches import DatasetSpec, StepBatches, step_generator
from cststereo.engine.distributed import SINGLE, Dist, init_distributed
from cststereo.engine.hooks import EMAHook, EveryN, JSONLLogger, ProgressBar, StopAfter
from cststereo.engine.trainer import OptimConfig, Trainer, atomic_torch_save, fit_run, open_run, unwrap
from cststereo.errors import ConfigError, InputError
from cststereo.models.blocks import freeze_batchnorm2d
from cststereo.resize import resize_disparity, resize_image
from cststereo.selftrain.augment import StrongAugConfig, apply_params, sample_params
from cststereo.selftrain.ema import EMATeacher, parse_every
from cststereo.selftrain.teacher import WEIGHT_FLOOR, FilterConfig, _cap_exceed_frac, teacher_pass

MAPS = ("disp", "weight", "w_rc", "w_ic", "w_soft")


@dataclass(frozen=True)
class SelfTrainConfig(OptimConfig):
    """Every ablation of the paper is a field: filters.mode (none|hard|soft), filters.filter
    (mrpcf|ipcf|both|lrc|dde), ema_every (K; "never" freezes the teacher) and ema_decay (lambda).
    lr, weight_decay, pct_start, grad_clip, max_nonfinite_in_a_row, amp (bf16 autocast of the
    student's forward pass; the teacher always runs in float32) and schedule_pad come from
    OptimConfig.
    ``batch_size`` is the global batch of a step (split over the ranks of a distributed run)."""

    init: str = "raft_stereo_tiny-synth"
    model: str | None = None
    datasets: tuple[DatasetSpec, ...] = ()
    labelled: tuple[DatasetSpec, ...] = ()
    labelled_per_batch: int = 0
    val_dataset: DatasetSpec | None = None
    val_every: int = 0
    val_iters: int | None = None
    # the network runs on val_dataset's views resized by this factor, scored at the dataset's size
    # (``cststereo evaluate --scale``): validate at the size the student will be used at
    val_scale: float = 1.0
    # which student the run recommends (best_student.safetensors): "unsupervised" (lowest label-free
    # score on select_images of the unlabelled images, selftrain/selection.py), "val" (lowest EPE on
    # val_dataset) or "last"; checked every select_every steps (0: val_every, else save_every)
    select: Literal["unsupervised", "val", "last"] = "unsupervised"
    select_images: int = 8
    select_every: int = 0
    # a later check whose score is within this fraction of the lowest score so far replaces the
    # kept student (the score moves by about 1 % from check to check on curves that still fall:
    # of near-equal students keep the longer-trained one; 0: the lowest score alone). None: 0.01
    # with anchors (chosen on the train split's recorded anchored curves, docs/anchors.md
    # "Stopping"), 0 without (no train curve without anchors recorded the score to choose on)
    select_tolerance: float | None = None
    # label-free stopping: end the run once this many selection checks in a row have not lowered
    # the best select_score (0: run all steps); with select=val the EPE on val_dataset decides
    stop_patience: int = 0
    batch_size: int = 4
    crop: tuple[int, int] = (96, 192)
    steps: int = 1000
    lr: float = 1e-4
    train_iters: int | None = None
    gamma: float = 0.9
    filters: FilterConfig = FilterConfig()
    ema_decay: float = 0.99
    ema_every: int | str | None = 100
    strong_augment: bool = True
    augment: StrongAugConfig = StrongAugConfig()
    cache: bool = True
    teacher_input: Literal["full", "crop"] = "full"
    # teacher_input="full": bound the teacher's input to this many pixels (0: no bound). A larger
    # image is shrunk (aspect kept) for its teacher pass and the labels and weights are resized
    # back (disparity scaled by the width ratio), so a cache refill costs at most one pass of
    # this size whatever the user's image size; an option that changes the labels (coarser)
    teacher_max_pixels: int = 0
    # teacher_input="full": run a step's cache misses of one image size as one batched teacher pass
    # of at most this many working pixels (0: one pass per image). A speed option for small images
    # on CPU (batch-1 passes use the cores poorly; docs/speed.md); the labels change only by the
    # rounding of batch-size-dependent convolution kernels (up to ~3e-5 px, tested); the memory
    # of a pass grows with its batch
    teacher_batch_pixels: int = 0
    # torch.compile the teacher's forward (an opt-in speed option: same labels up to floating-point
    # noise; one graph per input size and teacher scale, each compiled once, minutes on a CPU, so it
    # pays with the teacher on the crops, whose sizes never change; docs/speed.md)
    compile_teacher: bool = False
    normalize: Literal["pixels", "weights"] = "pixels"
    # keep the student's BatchNorm2d in eval mode (the IGEV / RAFT-Stereo authors' fine-tuning
    # recipe: running statistics of the source domain kept, affine parameters trained; BatchNorm3d
    # still trains); False: train-mode batch statistics of the unlabelled crops, which also move
    # the running statistics towards them
    freeze_bn: bool = False
    # models with an initial disparity (IGEV-Stereo / Selective-IGEV): weight of the same weighted
    # pseudo-label loss (smooth L1) on it, as the supervised recipe's init loss; 0 leaves it out
    init_loss_weight: float = 1.0
    # classical anchors (an option of this project, not the paper's): "sgbm" replaces the teacher's
    # pseudo-label, wherever OpenCV SGBM's left-right-checked disparity of the full unlabelled
    # image exists, by that disparity with weight anchor_weight (teacher and w_soft elsewhere);
    # SGBM runs once per image, its range from the start model's prediction (labels never read)
    anchor: Literal["none", "sgbm"] = "none"
    anchor_weight: float = 1.0
    # SGBM's uniqueness ratio for the anchors (%, OpenCV's uniquenessRatio): a larger one leaves
    # out more ambiguous matches (fewer, cleaner anchors; the teacher labels the pixels left out).
    # 10 is the SGBM baseline's setting; 30 (42 % fewer wrong anchors) gained a little on `train`
    # and lost on `test` (docs/anchors.md "Stricter anchors")
    anchor_uniqueness: int = 10
    # with anchors, select=unsupervised also counts the share of the anchored pixels of its images
    # where the student disagrees with the anchor (selection.py; False: the photometric score alone)
    select_anchors: bool = True
    # weight 0 for the crops' pixels whose label puts their match left of the right crop (column
    # < label disparity): the student sees no match for them in its input, only the teacher (on
    # the full image) or SGBM did; False: they count as every other pixel (the paper's loss)
    mask_out_of_view: bool = False
    # IGEV-family students (IGEV-Stereo, Selective-IGEV): the geometry volume's range in px (a
    # multiple of 32) for student and teacher from the start; 0 keeps the checkpoint's. No weight
    # depends on it, so a wider range than the checkpoint's (e.g. 192 for a tiny preset's 96)
    # lets them learn disparities beyond it, as self-training on enlarged views needs
    # (docs/anchors.md "A wider geometry volume")
    volume_max_disp: int = 0
    seed: int = 0
    save_every: int = 500
    log_every: int = 10
    device: str = "cpu"

    def __post_init__(self) -> None:
        super().__post_init__()
        parse_every(self.ema_every)
        if self.labelled_per_batch > self.batch_size:
            raise ConfigError("labelled_per_batch cannot exceed batch_size")
        if self.labelled_per_batch and not self.labelled:
            raise ConfigError("labelled_per_batch > 0 needs labelled datasets")
        if self.select == "val" and (self.val_dataset is None or not self.val_every):
            raise ConfigError("select=val needs a labelled val_dataset and val_every > 0; use "
                              "select=unsupervised (label-free) or select=last")
        if self.select == "unsupervised" and self.select_images < 1:
            raise ConfigError(f"select_images must be >= 1, got {self.select_images}")
        if not (isinstance(self.val_scale, (int, float)) and not isinstance(self.val_scale, bool)
                and math.isfinite(self.val_scale) and self.val_scale > 0):
            raise ConfigError(f"val_scale is an inference scale, a number > 0; got {self.val_scale!r}")
        if self.select_every < 0:
            raise ConfigError(f"select_every must be >= 0, got {self.select_every}")
        if self.select_tolerance is not None and not 0 <= self.select_tolerance < 1:
            raise ConfigError(f"select_tolerance is a fraction of the best score, in [0, 1); got "
                              f"{self.select_tolerance}")
        if self.stop_patience < 0:
            raise ConfigError(f"stop_patience must be >= 0, got {self.stop_patience}")
        if self.stop_patience and self.select == "last":
            raise ConfigError("stop_patience stops when the selection score stops improving; "
                              "select=last has no score: use select=unsupervised or select=val")
        if self.anchor != "none" and not self.anchor_weight > 0:
            raise ConfigError(f"anchor_weight must be > 0, got {self.anchor_weight}")
        if not (isinstance(self.anchor_uniqueness, int) and not isinstance(self.anchor_uniqueness, bool)
                and 0 <= self.anchor_uniqueness <= 100):
            raise ConfigError("anchor_uniqueness is SGBM's uniqueness ratio, a whole percentage in "
                              f"0..100; got {self.anchor_uniqueness!r}")
        vmd = self.volume_max_disp
        if isinstance(vmd, bool) or not isinstance(vmd, int) or vmd < 0 or vmd % 32:
            raise ConfigError(f"volume_max_disp is the geometry volume's range in px, 0 (the checkpoint's) "
                              f"or a positive multiple of 32; got {vmd!r}")
        if self.teacher_max_pixels < 0:
            raise ConfigError(f"teacher_max_pixels must be >= 0 (0: no bound), got {self.teacher_max_pixels}")
        if self.teacher_batch_pixels < 0:
            raise ConfigError(f"teacher_batch_pixels must be >= 0 (0: one teacher pass per image), "
                              f"got {self.teacher_batch_pixels}")
        if 0 < self.teacher_max_pixels < 64 * 64:
            raise ConfigError(f"teacher_max_pixels={self.teacher_max_pixels} would shrink every image "
                              "below 64x64 px for the teacher; give at least 4096, or 0 for no bound")

    @property
    def tolerance(self) -> float:
        """The selection tolerance in effect (``select_tolerance``, or its default by ``anchor``)."""
        if self.select_tolerance is not None:
            return float(self.select_tolerance)
        return 0.01 if self.anchor != "none" else 0.0

    @property
    def select_interval(self) -> int:
        """Steps between two selection checks."""
        return self.select_every or self.val_every or self.save_every


class PseudoLabeller:
    """Teacher pseudo-labels per full image, cached by (dataset, index, teacher version)."""

    def __init__(self, teacher: EMATeacher, cfg: FilterConfig, device: torch.device, cache: bool = True,
                 anchor: str = "none", anchor_weight: float = 1.0, compile: bool = False,
                 max_pixels: int = 0, anchor_uniqueness: int = 10, batch_pixels: int = 0):
        self.teacher = teacher
        self.max_pixels = int(max_pixels)  # 0: the teacher sees every image at its own size
        self.batch_pixels = int(batch_pixels)  # 0: prefetch does nothing (one pass per image)
        # what the teacher passes call: the EMA module itself or its compiled wrapper (which reads
        # the same parameters, so EMA updates in place reach it)
        self.model = torch.compile(teacher.module, dynamic=False) if compile else teacher.module
        self.cfg = cfg
        self.device = device
        self.cache_enabled = cache
        self.anchor, self.anchor_weight = anchor, float(anchor_weight)
        self.anchor_uniqueness = int(anchor_uniqueness)
        self._cache: dict[tuple, dict[str, torch.Tensor]] = {}
        self._pending: dict[tuple, dict[str, torch.Tensor]] = {}  # prefetched, used by the next call
        self._anchors: dict[tuple, torch.Tensor] = {}  # per image, whatever the teacher's version
        # the anchors' search ranges come from the START model (the teacher as it is now, before a
        # resumed run loads its state), so that they do not depend on when an image is first drawn
        # or on a resume; a frozen copy is kept only when anchors are on
        self._start = copy.deepcopy(teacher.module).requires_grad_(False) if anchor != "none" else None
        self._version = teacher.version
        self.hits = self.misses = 0

    def __call__(self, key: tuple, left: torch.Tensor, right: torch.Tensor) -> dict[str, torch.Tensor]:
        """left/right: 3,H,W; returns 1,H,W maps (disp, weight, w_rc, w_ic, w_soft)."""
        full_key = self._full_key(key, left)
        if self.cache_enabled and full_key in self._cache:
            self.hits += 1
            maps = self._cache[full_key]
        else:
            self.misses += 1
            maps = self._pending.pop(full_key, None)
            if maps is None:
                maps = self.teacher_maps(left, right)
            if self.cache_enabled:
                self._cache[full_key] = maps
        if self.anchor == "none":
            return maps
        return with_anchor(maps, self.anchor_for(key, left, right, maps["disp"]), self.anchor_weight)

    def _full_key(self, key: tuple, left: torch.Tensor) -> tuple:
        if self.teacher.version != self._version:  # the teacher moved: every cached label is stale
            self._cache.clear()
            self._pending.clear()
            self._version = self.teacher.version
        return (*key, tuple(left.shape[-2:]), self._version)  # the size: see anchor_for

    def prefetch(self, requests: list[tuple[tuple, torch.Tensor, torch.Tensor]]) -> None:
        """Compute the maps of the requests ``(key, left, right)`` that would miss the cache in
        batched teacher passes, pairs of one size together (at most ``batch_pixels`` working
        pixels per pass; 0: nothing is done); the next call for each key uses them. Every
        per-image computation of a teacher pass is independent of the batch, so these are the
        maps of one pass per pair up to the rounding of the convolution kernels, which differs
        with the batch size (tested)."""
        if not self.batch_pixels:
            return
        groups: dict[tuple[int, int], list[tuple[tuple, torch.Tensor, torch.Tensor]]] = {}
        seen: set[tuple] = set()  # the same image twice in one step: one pass
        for key, left, right in requests:
            full_key = self._full_key(key, left)
            if (self.cache_enabled and full_key in self._cache) or full_key in self._pending or full_key in seen:
                continue
            seen.add(full_key)
            groups.setdefault(tuple(left.shape[-2:]), []).append((full_key, left, right))
        for (h, w), members in groups.items():
            per_pass = max(1, self.batch_pixels // max(1, math.prod(bounded_size(h, w, self.max_pixels))))
            for start in range(0, len(members), per_pass):
                chunk = members[start:start + per_pass]
                if len(chunk) == 1:
                    continue  # a lone pair gains nothing: the call computes it
                maps = self.teacher_maps(torch.stack([m[1] for m in chunk]), torch.stack([m[2] for m in chunk]))
                for b, (full_key, _, _) in enumerate(chunk):
                    self._pending[full_key] = {k: v[b] for k, v in maps.items()}

    def teacher_maps(self, left: torch.Tensor, right: torch.Tensor) -> dict[str, torch.Tensor]:
        """One teacher pass on a full pair (3,H,W), shrunk first to at most ``max_pixels``; the
        1,H,W maps at the pair's own size. A batch (B,3,H,W) gives B,1,H,W maps."""
        single = left.dim() == 3
        l, r = (left[None], right[None]) if single else (left, right)
        l, r = l.to(self.device), r.to(self.device)
        full = tuple(left.shape[-2:])
        size = bounded_size(*full, self.max_pixels)
        if size != full:
            l, r = resize_image(l.float(), size), resize_image(r.float(), size)
        out = teacher_pass(self.model, l, r, self.cfg)
        maps = {k: getattr(out, k).detach() for k in MAPS if getattr(out, k, None) is not None}
        if size != full:
            maps = enlarge_maps(maps, full)
        return {k: v[0] for k, v in maps.items()} if single else maps

    def anchor_for(self, key: tuple, left: torch.Tensor, right: torch.Tensor,
                   teacher_disp: torch.Tensor | None = None) -> torch.Tensor:
        """The full image's anchor 1,H,W (NaN = none), computed once per image and size (an image
        smaller than the crop is enlarged for training, while the selection scores it at its own
        size). Its search range comes from the start model's full-image prediction:
        ``teacher_disp`` (the teacher's pseudo-label) while the teacher is still the start model,
        else one plain pass of the kept start model (teacher on the crops, or the image first
        drawn after an EMA update)."""
        key = (*key, tuple(left.shape[-2:]))
        if key not in self._anchors:
            if teacher_disp is None or self.teacher.version != 0:
                teacher_disp = full_prediction(self._start, left, right, self.device, self.cfg.iters)
            self._anchors[key] = sgbm_anchor(left, right, anchor_range(teacher_disp),
                                             uniqueness=self.anchor_uniqueness).to(self.device)
        return self._anchors[key]


def bounded_size(height: int, width: int, max_pixels: int) -> tuple[int, int]:
    """(height, width) shrunk with its aspect kept to at most ``max_pixels`` pixels (0: as is)."""
    if not max_pixels or height * width <= max_pixels:
        return height, width
    s = math.sqrt(max_pixels / (height * width))
    h, w = max(1, math.floor(height * s)), max(1, math.floor(width * s))
    return h, w


def enlarge_maps(maps: dict[str, torch.Tensor], size: tuple[int, int]) -> dict[str, torch.Tensor]:
    """Teacher maps (1,h,w or B,1,h,w each) bilinearly resized to ``size``; the disparity is
    multiplied by the width ratio (it is measured in the image's pixels), weights below
    WEIGHT_FLOOR set to 0."""
    out = {}
    for k, v in maps.items():
        x = v[None] if v.dim() == 3 else v
        if k == "disp":
            big = resize_disparity(x, *size)
        else:
            big = F.interpolate(x.float(), size=size, mode="bilinear", align_corners=False)
            big = big.masked_fill(big < WEIGHT_FLOOR, 0.0)
        out[k] = (big[0] if v.dim() == 3 else big).to(v.dtype)
    return out


def with_anchor(maps: dict[str, torch.Tensor], anchor: torch.Tensor, weight: float) -> dict[str, torch.Tensor]:
    """Teacher maps with the pseudo-label replaced by ``anchor`` where it is finite (weight
    ``weight`` there); adds ``anchored`` (1 where replaced)."""
    anchor = anchor.to(maps["disp"].device)
    ok = torch.isfinite(anchor)
    return {**maps, "disp": torch.where(ok, anchor, maps["disp"]), "anchored": ok.float(),
            "weight": torch.where(ok, torch.full_like(maps["weight"], weight), maps["weight"])}


def full_prediction(model, left: torch.Tensor, right: torch.Tensor, device, iters: int | None = None) -> torch.Tensor:
    """``model``'s final disparity 1,H,W of one full pair (3,H,W each), in inference mode."""
    from cststereo.selftrain.teacher import _run, teacher_mode

    with teacher_mode(model, torch.device(device).type):
        out = _run(model, left[None].to(device).float(), right[None].to(device).float(), iters, keep=1)
    return out.disp[0].float()


def in_view(disp: torch.Tensor) -> torch.Tensor:
    """1 where a left pixel's match under ``disp`` (...,H,W, left view) lies inside the right
    view of the same width (column - disparity >= 0), else 0; non-finite disparities count as
    out of view."""
    cols = torch.arange(disp.shape[-1], device=disp.device, dtype=disp.dtype)
    return (cols - disp >= 0).to(disp.dtype)


def sgbm_anchor(left: torch.Tensor, right: torch.Tensor, max_disp: float, uniqueness: int = 10) -> torch.Tensor:
    """OpenCV SGBM's left-right-checked disparity of one unlabelled pair (3,H,W views), 1,H,W,
    NaN where SGBM has none, searched up to ``max_disp`` (see :func:`anchor_range`) with
    uniqueness ratio ``uniqueness``."""
    from cststereo.baselines import sgbm_views

    return torch.from_numpy(sgbm_views(left, right, max_disp, fill=False, uniqueness=uniqueness))[None]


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
                 dist: Dist = SINGLE):
        self.student, self.teacher, self.cfg, self.device = student, teacher, cfg, device
        self.unlabelled, self.labelled = unlabelled, labelled
        self.labeller = PseudoLabeller(teacher, cfg.filters, device, cache=cfg.cache, anchor=cfg.anchor,
                                       anchor_weight=cfg.anchor_weight, compile=cfg.compile_teacher,
                                       max_pixels=cfg.teacher_max_pixels,
                                       anchor_uniqueness=cfg.anchor_uniqueness,
                                       batch_pixels=cfg.teacher_batch_pixels)
        self.iters = cfg.train_iters or unwrap(student).train_iters
        self.dist = dist

    def _items(self, step: int):
        n_lab = self.cfg.labelled_per_batch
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
        if self.cfg.teacher_input == "full":
            maps = {k: crop(v) for k, v in self.labeller((kind, d, i), sample.left, sample.right).items()}
        elif kind == "u" and self.cfg.anchor != "none":  # the teacher runs on the crops later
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
        if self.cfg.teacher_input == "full":  # teacher_batch_pixels: this step's misses of one size batched
            self.labeller.prefetch([(tuple(items[b][:3]), s.left, s.right) for b, s in samples.items()])
        parts = [self._one(*items[b][:3], samples[b], step_generator(self.cfg.seed, step, salt=b + 1))
                 for b in share]
        left = torch.stack([p[0] for p in parts]).to(self.device)  # B,3,h,w
        right = torch.stack([p[1] for p in parts]).to(self.device)
        if self.cfg.teacher_input == "full":
            maps = [p[4] for p in parts]
        else:
            maps = self._crop_teacher(left, right)
            maps = [m if p[4] is None else with_anchor(m, p[4]["anchor"], self.cfg.anchor_weight)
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
        if self.cfg.strong_augment:  # the draws of the global batch, this rank's positions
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


def _pool(specs, cfg: SelfTrainConfig, labels: bool, batch: int, salt: int) -> StepBatches | None:
    if not specs or batch <= 0:
        return None
    datasets = [s.build(labels=labels) for s in specs]
    return StepBatches(datasets, [s.weight for s in specs], batch_size=batch, transform=None,
                       seed=cfg.seed * 31 + salt, total_steps=cfg.steps)


def selftrain(cfg: SelfTrainConfig, out_dir: str | Path, *, resume: bool = False, progress: bool = True,
              tensorboard: bool = True, stop_after: int | None = None,
              dist_backend: str | None = None) -> dict[str, Path]:
    """Run CST self-training; writes student/teacher checkpoints, trainer state and logs in out_dir.

    ``stop_after`` stops after that many steps of this call (the run can be resumed later; a
    damaged last trainer state falls back to the previous one). Under torchrun each rank trains
    its share of every global batch in DistributedDataParallel (``dist_backend``: auto, nccl or
    gloo); the EMA teacher is never wrapped and stays identical on every rank (it follows the
    synchronised student); rank 0 alone logs, validates, selects ``best_student`` (broadcast to
    the other ranks) and writes files.
    """
    if not cfg.datasets and cfg.labelled_per_batch < cfg.batch_size:
        raise ConfigError("self-training needs at least one unlabelled dataset (datasets)")
    if not cfg.init:
        raise ConfigError("self-training needs init: the checkpoint of a pretrained model")
    dist, device = init_distributed(cfg.device, dist_backend)
    try:
        return _selftrain(cfg, Path(out_dir), dist, device, resume, progress, tensorboard, stop_after)
    finally:
        dist.close()


def _selftrain(cfg, out, dist, device, resume, progress, tensorboard, stop_after) -> dict[str, Path]:
    from cststereo.engine.supervised import validate
    from cststereo.models import load_checkpoint, save_checkpoint

    if cfg.anchor == "sgbm":  # fail before any work, not at the first anchor
        from cststereo.baselines import require_opencv

        require_opencv("anchor=sgbm")
    torch.manual_seed(cfg.seed)
    student = load_checkpoint(cfg.init, model=cfg.model, device=str(device), max_disp=cfg.volume_max_disp or None)
    n_lab = cfg.labelled_per_batch
    unl = _pool(cfg.datasets, cfg, labels=False, batch=cfg.batch_size - n_lab, salt=1)
    lab = _pool(cfg.labelled, cfg, labels=True, batch=n_lab, salt=2)
    state_path, state, _ = open_run(out, to_dict(cfg), resume, dist)
    if state is not None and "model" not in state:  # a state saved before it held the weights
        student.load_state_dict(load_checkpoint(out / "student.safetensors").state_dict())
    teacher = EMATeacher(student, decay=cfg.ema_decay, every=cfg.ema_every)  # never DDP-wrapped
    opt, sched = cfg.build_optimizer(student.parameters(), cfg.steps)
    wrapped = dist.wrap(student, device)
    step_fn = SelfTrainStep(wrapped, teacher, unl, lab, cfg, device, dist)
    selector = _Selector(cfg, unl, out, resume and dist.is_main, device, labeller=step_fn.labeller)
    trainer = Trainer(wrapped, opt, sched, step_fn, total_steps=cfg.steps, grad_clip=cfg.grad_clip,
                      extra_state={"ema": teacher, "selector": selector},
                      max_nonfinite_in_a_row=cfg.max_nonfinite_in_a_row, dist=dist)
    if state is not None:
        state = dict(state)
        if "selector" not in state.get("extra", {}):  # older states: best_student.json alone
            state["extra"] = {**state.get("extra", {}), "selector": dist.broadcast(selector.state_dict())}
        trainer.load_state_dict(state)
    logger = JSONLLogger(out / "log.jsonl", every=cfg.log_every, tensorboard=tensorboard)
    val_ds = cfg.val_dataset.build() if cfg.val_dataset is not None and dist.is_main else None
    paths = {"student": out / "student.safetensors", "teacher": out / "teacher.safetensors"}
    meta = {"selftrain_config": to_dict(cfg)}
    teacher_val: dict[str, Any] = {}  # the teacher's validation metrics and the version they are of

    def checkpoint(tr, step):
        dist.check_replicas({"student": tr.module, "EMA teacher": teacher.module})
        if dist.is_main:
            metrics: dict[str, Any] = {}
            due_val = val_ds is not None and cfg.val_every and (step % cfg.val_every == 0 or step == tr.total_steps)
            if due_val:
                for k, v in validate(tr.module, val_ds, iters=cfg.val_iters, device=device,
                                     scale=cfg.val_scale).items():
                    metrics[f"val_student_{k}"] = v
                if teacher_val.get("version") != teacher.version:  # a frozen teacher: scored once
                    teacher_val.clear()
                    teacher_val.update(version=teacher.version, metrics=validate(
                        teacher.module, val_ds, iters=cfg.val_iters, device=device, scale=cfg.val_scale))
                metrics.update({f"val_teacher_{k}": v for k, v in teacher_val["metrics"].items()})
            due_sel = step % cfg.select_interval == 0 or step == tr.total_steps
            if due_sel:
                metrics.update(selector.score(tr.module, metrics))
            if metrics:
                logger.write({"step": step, **metrics})
            save_checkpoint(paths["student"], tr.module, step=step, metrics=metrics, extra=meta)
            save_checkpoint(paths["teacher"], teacher.module, step=step, metrics=metrics,
                            extra={**meta, "teacher_version": teacher.version})
            if due_sel:
                selector.consider(tr.module, step, metrics, meta)
        selector.best = dist.broadcast(selector.best)  # rank 0's choice on every rank
        if cfg.stop_patience and step < tr.total_steps and selector.stale_checks(step) >= cfg.stop_patience:
            tr.stop_requested = True  # the same decision on every rank (from the broadcast best)
            if dist.is_main:
                logger.write({"step": step, "stopped_early": True, "best_step": selector.best["step"]})
        if dist.is_main:
            atomic_torch_save(tr.state_dict(), state_path, keep_previous=True)

    every = min(cfg.save_every, cfg.select_interval, cfg.val_every or cfg.save_every)
    trainer.hooks = [EMAHook(teacher)]
    if dist.is_main:
        trainer.hooks += [logger, ProgressBar(progress, desc="selftrain")]
    trainer.hooks.append(EveryN(every, checkpoint))
    if stop_after is not None:
        trainer.hooks.append(StopAfter(trainer.step + stop_after))
    t0 = time.time()
    if resume is False:
        if dist.is_main:
            start: dict[str, Any] = {}
            if val_ds is not None and cfg.val_every:
                m = validate(student, val_ds, iters=cfg.val_iters, device=device, scale=cfg.val_scale)
                start.update({f"val_student_{k}": v for k, v in m.items()})
                start.update({f"val_teacher_{k}": v for k, v in m.items()})
                teacher_val.update(version=teacher.version, metrics=m)  # the teacher starts as the student
            start.update(selector.score(student, start))
            logger.write({"step": 0, **start})
            selector.consider(student, 0, start, meta)
        selector.best = dist.broadcast(selector.best)
    fit_run(trainer, out, dist)
    if dist.is_main:
        logger.write({"step": trainer.step, "wall_seconds": time.time() - t0,
                      "cache_hits": step_fn.labeller.hits, "cache_misses": step_fn.labeller.misses})
    dist.barrier()
    paths["best_student"] = out / "best_student.safetensors"
    return paths


class _Selector:
    """Keeps ``best_student.safetensors`` (+ ``best_student.json``) by the config's ``select`` rule."""

    def __init__(self, cfg: SelfTrainConfig, unlabelled: StepBatches | None, out: Path, resume: bool,
                 device: torch.device, labeller: PseudoLabeller | None = None):
        self.cfg, self.out, self.device = cfg, out, device
        self.path, self.info_path = out / "best_student.safetensors", out / "best_student.json"
        self.best: dict[str, Any] = {"value": float("inf"), "step": None, "select": cfg.select}
        if resume and self.info_path.exists():
            self.best.update(json.loads(self.info_path.read_text()))
        self.images: list[tuple[Any, list[int]]] = []
        self._anchors: dict[int, dict[str, torch.Tensor]] = {}  # dataset index -> its images' anchors
        # with anchors the selection scores against the training's own anchors of its images (the
        # labeller computes each once, its range from the start model, so a resume gets the same)
        use = cfg.select == "unsupervised" and cfg.select_anchors and labeller is not None and labeller.anchor != "none"
        self.labeller = labeller if use else None
        if cfg.select == "unsupervised":
            if unlabelled is None:
                raise ConfigError("select=unsupervised scores the unlabelled images, but this run has "
                                  "none; use select=val or select=last")
            from cststereo.selftrain.selection import spread_indices

            sizes = [len(d) for d in unlabelled.datasets]
            total = sum(sizes)
            for ds, n in zip(unlabelled.datasets, sizes):  # share of select_images by dataset size
                k = max(1, round(cfg.select_images * n / total))
                self.images.append((ds, spread_indices(n, k)))

    def state_dict(self) -> dict[str, Any]:
        """The best choice so far (saved with the trainer state for an exact resume)."""
        return {"best": dict(self.best)}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.best = dict(state["best"])

    def _anchors_of(self, j: int, ds, idx: list[int]) -> dict[str, torch.Tensor] | None:
        """The training's anchors of the selection images of unlabelled dataset ``j`` (None
        without anchors); read once, so later checks load no image only to look them up."""
        if self.labeller is None:
            return None
        if j not in self._anchors:
            anchors = {}
            for i in idx:
                sample = ds[i]
                anchors[sample.name or str(i)] = self.labeller.anchor_for(("u", j, i), sample.left, sample.right)
            self._anchors[j] = anchors
        return self._anchors[j]

    def score(self, model, metrics: dict[str, Any]) -> dict[str, Any]:
        """The selection metrics of ``model`` (``select_score``: lower is better)."""
        if self.cfg.select == "unsupervised":
            from cststereo.selftrain.selection import unsupervised_score

            scores, photo, agree = {}, [], []
            for j, (ds, idx) in enumerate(self.images):
                anchors = self._anchors_of(j, ds, idx)
                r = unsupervised_score(model, ds, indices=idx, iters=self.cfg.val_iters, device=self.device,
                                       anchors=anchors)
                prefix = f"{j}/" if len(self.images) > 1 else ""  # names may repeat across datasets
                scores.update({prefix + name: v for name, v in r["per_image"].items()})
                photo += list(r["photo"].values())
                agree += [v for v in r.get("anchor", {}).values() if v == v]
            # the images' own scores too: a later replay can compare two checks image by image
            out = {"select_score": sum(scores.values()) / len(scores), "select_per_image": scores}
            if self.labeller is not None:  # with anchors: the two terms, for the record
                out["select_photo"] = sum(photo) / len(photo)
                if agree:
                    out["select_anchor"] = sum(agree) / len(agree)
            return out
        if self.cfg.select == "val":
            return {"select_score": metrics["val_student_epe"]} if "val_student_epe" in metrics else {}
        return {}

    def stale_checks(self, step: int) -> int:
        """Selection checks since the one with the lowest score (0 when ``step`` is it); a kept
        later student within ``select_tolerance`` does not reset the count."""
        best_step = self.best.get("min_step", self.best["step"])
        if best_step is None:
            return 0
        return (step - best_step) // self.cfg.select_interval

    def consider(self, model, step: int, metrics: dict[str, Any], meta: dict) -> None:
        from cststereo.models import save_checkpoint

        value = metrics.get("select_score")
        if self.cfg.select == "last":
            better = True
            self.best["value"] = float(value) if value is not None else None
        elif value is None:
            better = False
        else:  # the lowest score so far, or a later one within select_tolerance of it
            low = self.best["value"]
            better = value < low or value <= low + self.cfg.tolerance * abs(low)
            if value < low:
                self.best.update(value=float(value), min_step=step)
        if better:
            self.best.update(step=step, kept_value=float(value) if value is not None else None)
            save_checkpoint(self.path, model, step=step, metrics=metrics,
                            extra={**meta, "selected_by": self.cfg.select})
            self.info_path.write_text(json.dumps(self.best))


# The recipe measured on real scenes (docs/anchors.md; the datasets come from --unlabelled,
# best at the images' own size and half of it: --scale 0.5 1): the shipped Selective-IGEV
# tiny, OpenCV SGBM's checked disparities as anchors, lr 3e-4 without strong augmentation of
# the student's input, its BatchNorm2d frozen (all three chosen on the real `train` split),
# K=20, 200 steps, the label-free selection every 25 steps.
_REAL = SelfTrainConfig(
    init="selective_igev_tiny-synth", anchor="sgbm", lr=3e-4, strong_augment=False, freeze_bn=True,
    batch_size=4, crop=(96, 192), steps=200, ema_every=20, ema_decay=0.99, select_every=25, save_every=25,
)

PRESETS: dict[str, SelfTrainConfig] = {
    # CST on the synthetic weak-texture target domain from the shipped tiny model (CPU).
    "tiny-target": SelfTrainConfig(
        init="raft_stereo_tiny-synth",
        datasets=(DatasetSpec("synthetic", {"preset": "target_weak", "n": 64, "size": [128, 256], "seed": 100}),),
        val_dataset=DatasetSpec("synthetic", {"preset": "target_weak", "n": 16, "size": [128, 256], "seed": 900}),
        val_every=100, batch_size=4, crop=(96, 192), steps=300, ema_every=10, save_every=100,
    ),
    "real": _REAL,
    # The same anchors, learning rate and frozen BatchNorm2d with the shipped model's 192 px volume
    # used for enlarged views (docs/anchors.md "The wide recipe for 200 steps" and "real-wide for
    # 400 steps", chosen on the real `train` split): the images at their own size and 1.5x it
    # (--scale 1 1.5), 128x256 crops, the teacher frozen (its labels and the anchors computed once
    # per image), 400 steps; predict the images at 1.5x their size (predict/evaluate --scale 1.5)
    # while their disparities x 1.5 stay inside the volume.
    "real-wide": replace(_REAL, {"crop": (128, 256), "ema_every": "never", "steps": 400, "select_every": 50,
                                 "save_every": 50}),
    # The paper's recipe at full scale (a GPU job): K=100, lambda=0.99, lr 1e-4.
    "paper": SelfTrainConfig(init="", model="raft_stereo", batch_size=8, crop=(320, 720), steps=50_000,
                             ema_every=100, ema_decay=0.99, lr=1e-4, save_every=5000),
}


def get_preset(name: str, overrides: dict[str, Any] | None = None) -> SelfTrainConfig:
    if name not in PRESETS:
        raise ConfigError(f"unknown self-training preset {name!r}; known: {', '.join(sorted(PRESETS))}")
    return replace(PRESETS[name], overrides) if overrides else PRESETS[name]
