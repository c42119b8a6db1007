"""Pseudo-labels of the teacher for self-training (method.md section 1), and the teacher's options.

:class:`PseudoLabeller` runs the teacher (:func:`cststereo.selftrain.teacher.teacher_pass`: MRPCF,
IPCF and the soft weight) on each FULL unlabelled image and caches its maps by (dataset, index,
image size, teacher version): the teacher does not change between two EMA updates, so the cache
changes no number. With anchors (:mod:`cststereo.selftrain.anchors`) SGBM's disparities replace
the labels where SGBM has one. :class:`TeacherConfig` holds the options of the teacher and its
labels (``--set teacher.KEY=VALUE``).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from cststereo.errors import ConfigError
from cststereo.resize import resize_disparity, resize_image
from cststereo.selftrain.anchors import anchor_range, sgbm_anchor, with_anchor
from cststereo.selftrain.ema import EMATeacher, parse_every
from cststereo.selftrain.teacher import WEIGHT_FLOOR, FilterConfig, teacher_pass

MAPS = ("disp", "weight", "w_rc", "w_ic", "w_soft")


@dataclass(frozen=True)
class TeacherConfig:
    """The EMA teacher and how its pseudo-labels are computed (the filters are ``filters``).

    ema_every: K, steps between two EMA updates of the teacher; "never" freezes it (its labels and
        the anchors are then computed once per image). ema_decay: lambda.
    cache: keep each full image's labels until the next EMA update (changes no number).
    input: "full" (the teacher on each full image, its maps cropped like the student's input) or
        "crop" (the paper's Algorithm 1: one teacher pass on the student's crops each step).
    max_pixels: input="full": bound the teacher's input to this many pixels (0: no bound). A larger
        image is shrunk (aspect kept) for its teacher pass and the labels and weights are resized
        back (disparity scaled by the width ratio), so a cache refill costs at most one pass of
        this size whatever the user's image size; an option that changes the labels (coarser).
    batch_pixels: input="full": run a step's cache misses of one image size as one batched teacher
        pass of at most this many working pixels (0: one pass per image). A speed option for small
        images on CPU (batch-1 passes use the cores poorly; docs/speed.md); the labels change only
        by the rounding of batch-size-dependent convolution kernels (up to ~3e-5 px, tested).
    compile: torch.compile the teacher's forward (an opt-in speed option: same labels up to
        floating-point noise; one graph per input size and teacher scale, each compiled once,
        minutes on a CPU, so it pays with the teacher on the crops, whose sizes never change).
    precompute: before the first step, compute in one pass (a progress line with an ETA) what is
        computed once per image anyway: the SGBM anchors of every unlabelled image and, with a
        frozen teacher on the full images, its labels. The steps then find them in the cache; the
        same numbers as computing each when first drawn (tested), the time moved to the start.
        One difference with ``max_pixels``: every anchor's search range then comes from the
        teacher's (bounded) labels, where without it the images scored by the start's label-free
        check took theirs from a plain full-size pass (so a resumed run equals an uninterrupted one).
    """

    ema_decay: float = 0.99
    ema_every: int | str | None = 100
    cache: bool = True
    input: Literal["full", "crop"] = "full"
    max_pixels: int = 0
    batch_pixels: int = 0
    compile: bool = False
    precompute: bool = True

    def __post_init__(self) -> None:
        parse_every(self.ema_every)
        if self.max_pixels < 0:
            raise ConfigError(f"teacher.max_pixels must be >= 0 (0: no bound), got {self.max_pixels}")
        if self.batch_pixels < 0:
            raise ConfigError(f"teacher.batch_pixels must be >= 0 (0: one teacher pass per image), "
                              f"got {self.batch_pixels}")
        if 0 < self.max_pixels < 64 * 64:
            raise ConfigError(f"teacher.max_pixels={self.max_pixels} would shrink every image below "
                              "64x64 px for the teacher; give at least 4096, or 0 for no bound")


class PseudoLabeller:
    """Teacher pseudo-labels per full image, cached by (dataset, index, teacher version)."""

    def __init__(self, teacher: EMATeacher, cfg: FilterConfig, device: torch.device, cache: bool = True,
                 anchor: str = "none", anchor_weight: float = 1.0, anchor_fill: str = "teacher", compile: bool = False,
                 max_pixels: int = 0, anchor_uniqueness: int = 10, batch_pixels: int = 0, phases=None):
        from cststereo.engine.phases import Phases

        self.phases = phases if phases is not None else Phases()  # "teacher labels", "anchors"
        self.teacher = teacher
        self.max_pixels = int(max_pixels)  # 0: the teacher sees every image at its own size
        self.batch_pixels = int(batch_pixels)  # 0: prefetch does nothing (one pass per image)
        # what the teacher passes call: the EMA module itself or its compiled wrapper (which reads
        # the same parameters, so EMA updates in place reach it)
        self.model = torch.compile(teacher.module, dynamic=False) if compile else teacher.module
        self.cfg = cfg
        self.device = device
        self.cache_enabled = cache
        self.anchor, self.anchor_weight, self.anchor_fill = anchor, float(anchor_weight), anchor_fill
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
        return with_anchor(maps, self.anchor_for(key, left, right, maps["disp"]), self.anchor_weight,
                           self.anchor_fill)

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
        with self.phases("teacher labels"):
            return self._teacher_maps(left, right)

    def _teacher_maps(self, left: torch.Tensor, right: torch.Tensor) -> dict[str, torch.Tensor]:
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
            with self.phases("anchors"):
                if teacher_disp is None or self.teacher.version != 0:
                    teacher_disp = full_prediction(self._start, left, right, self.device, self.cfg.iters)
                self._anchors[key] = sgbm_anchor(left, right, anchor_range(teacher_disp),
                                                 uniqueness=self.anchor_uniqueness).to(self.device)
        return self._anchors[key]

    @property
    def frozen(self) -> bool:
        """The teacher never moves (``ema_every`` never): its labels of an image are final."""
        return self.teacher.every is None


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


def full_prediction(model, left: torch.Tensor, right: torch.Tensor, device, iters: int | None = None) -> torch.Tensor:
    """``model``'s final disparity 1,H,W of one full pair (3,H,W each), in inference mode."""
    from cststereo.selftrain.teacher import _run, teacher_mode

    with teacher_mode(model, torch.device(device).type):
        out = _run(model, left[None].to(device).float(), right[None].to(device).float(), iters, keep=1)
    return out.disp[0].float()


