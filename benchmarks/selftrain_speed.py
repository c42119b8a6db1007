"""One CST self-training step vs one supervised step of the same model and crop.

Measured side by side in one process, interleaved (supervised, CST cache off, CST cache on,
repeat), so machine noise hits all three alike; prints medians and ratios. Images are
pre-rendered into memory so data generation is not timed for either. The CST step includes
the teacher (three scales + iterations) on the full unlabelled image; with the cache on the
teacher's maps are reused until the next EMA update (every K steps). A fourth row runs the
teacher on the student's crops instead (``teacher_input="crop"``, the paper's Algorithm 1),
where no cache is possible. ``--compile-teacher`` adds that row again with the teacher compiled
(``compile_teacher=True``: torch.compile, one graph per teacher scale; its first-call compile time
is printed and not timed); the crops' sizes never change, so the compile is paid once.
``--teacher-iters N`` and ``--teacher-max-pixels N`` run every teacher with those options
(``filters.iters``, ``teacher_max_pixels`` for the full-image teacher); both change the labels.
``--teacher-batch-pixels N`` batches a step's full-image teacher passes (``teacher_batch_pixels``;
labels changed only by rounding).

    python benchmarks/selftrain_speed.py --threads 2 --reps 6
Targets: CST / supervised <= 2.5 with the cache off, <= 1.3 with it on (<= 64 images, issue 4),
<= 2.0 with the teacher on the crops (issue 12).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_clock_argument, now, set_clock  # noqa: E402


class InMemory(torch.utils.data.Dataset):
    def __init__(self, samples):
        self.samples = samples

    def __len__(self):
        return len(self.samples)

    def __getitem__(self, i):
        return self.samples[i]


def timed_step(fn, step: int, opt) -> float:
    """Seconds (of the benchmark's clock) of one optimiser step of the step function ``fn``."""
    t0 = now()
    loss, _ = fn(step)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return now() - t0


def build_steps(model_name: str, batch: int, crop: tuple[int, int], size: tuple[int, int], images: int,
                ema_every: int, variants=("cst_cache_off", "cst_cache_on", "cst_crop_teacher"), filters=None,
                teacher_max_pixels: int = 0, teacher_batch_pixels: int = 0):
    """(step functions by name, the optimizer, the unlabelled set) sharing one student model.

    Names: supervised, cst_cache_off, cst_cache_on, cst_crop_teacher (``variants`` picks the CST
    ones); ``filters``: the teacher's FilterConfig (default: the package default);
    ``teacher_max_pixels`` / ``teacher_batch_pixels``: the full-image teacher's bound and batching
    (the SelfTrainConfig fields of those names).
    """
    from cststereo.data.synthetic import SyntheticStereo
    from cststereo.engine.batches import StepBatches
    from cststereo.engine.selftrain import SelfTrainConfig, SelfTrainStep
    from cststereo.engine.supervised import AugmentConfig, TrainConfig, build_transform, supervised_step_fn
    from cststereo.models import create_model
    from cststereo.selftrain.ema import EMATeacher
    from cststereo.selftrain.teacher import FilterConfig

    torch.manual_seed(0)
    labelled = InMemory([SyntheticStereo("source", n=32, size=size, seed=1)[i] for i in range(32)])
    unlabelled = InMemory([SyntheticStereo("target_weak", n=images, size=size, seed=2, labels=False)[i]
                           for i in range(images)])
    steps = 10_000
    model = create_model(model_name)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    tcfg = TrainConfig(model=model_name, augment=AugmentConfig(crop=crop, min_log2_scale=0, max_log2_scale=0))
    sup_batches = StepBatches([labelled], [1.0], batch_size=batch, transform=build_transform(tcfg.augment),
                              seed=0, total_steps=steps)
    sup_iter = (sup_batches[s] for s in range(steps))
    fns = {"supervised": supervised_step_fn(model, sup_iter, tcfg, torch.device("cpu"))}
    teacher = EMATeacher(model, decay=0.99, every=ema_every)
    pool = StepBatches([unlabelled], [1.0], batch_size=batch, transform=None, seed=0, total_steps=steps)
    full_image = dict(teacher_max_pixels=teacher_max_pixels, teacher_batch_pixels=teacher_batch_pixels)
    kinds = {"cst_cache_off": dict(cache=False, **full_image), "cst_cache_on": dict(cache=True, **full_image),
             "cst_crop_teacher": dict(teacher_input="crop"),
             "cst_crop_teacher_compiled": dict(teacher_input="crop", compile_teacher=True)}
    for name in variants:
        cfg = SelfTrainConfig.build(init="-", crop=crop, batch_size=batch, ema_every=ema_every,
                              filters=filters or FilterConfig(), **kinds[name])
        fns[name] = SelfTrainStep(model, teacher, pool, None, cfg, torch.device("cpu"))
    return fns, opt, unlabelled


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="raft_stereo_tiny")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=6)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--crop", default="96x192")
    ap.add_argument("--image", default="128x256", help="size of the unlabelled images")
    ap.add_argument("--images", type=int, default=16, help="number of unlabelled images (<= 64 for the target)")
    ap.add_argument("--ema-every", type=int, default=100)
    ap.add_argument("--compile-teacher", action="store_true",
                    help="also time the crop-teacher step with the teacher torch.compile'd (compile_teacher=True)")
    ap.add_argument("--teacher-iters", type=int, default=None,
                    help="filters.iters of the teacher (an option that changes the labels; default: eval_iters)")
    ap.add_argument("--teacher-max-pixels", type=int, default=0,
                    help="teacher_max_pixels of the full-image teacher (an option that changes the labels; "
                         "default 0: no bound)")
    ap.add_argument("--teacher-batch-pixels", type=int, default=0,
                    help="teacher_batch_pixels of the full-image teacher (a step's passes of one size batched "
                         "up to N pixels; default 0: one pass per image)")
    add_clock_argument(ap)
    args = ap.parse_args()
    set_clock(args.clock)
    torch.set_num_threads(args.threads)
    crop = tuple(int(v) for v in args.crop.split("x"))
    size = tuple(int(v) for v in args.image.split("x"))
    from cststereo.selftrain.teacher import FilterConfig

    variants = ("cst_cache_off", "cst_cache_on", "cst_crop_teacher")
    variants += ("cst_crop_teacher_compiled",) if args.compile_teacher else ()
    fns, opt, unlabelled = build_steps(args.model, args.batch, crop, size, args.images, args.ema_every,
                                       variants=variants, filters=FilterConfig(iters=args.teacher_iters),
                                       teacher_max_pixels=args.teacher_max_pixels,
                                       teacher_batch_pixels=args.teacher_batch_pixels)

    def one(fn, step):
        return timed_step(fn, step, opt)

    # warm-up, then interleaved repetitions; the CST cache sees a realistic hit rate because its
    # steps walk through the unlabelled set as in training (EMA updates every K steps).
    times = {k: [] for k in fns}
    step = 0
    for k, fn in fns.items():
        t0 = time.perf_counter()
        one(fn, step)
        if k.endswith("_compiled"):
            print(f"  {k}: first step (torch.compile + run) {time.perf_counter() - t0:.1f} s wall", flush=True)
    if "cst_crop_teacher_compiled" in fns:  # same labels? one batch of crops through both teachers
        from cststereo.selftrain.teacher import teacher_pass

        ch, cw = crop
        first = range(min(args.batch, len(unlabelled)))
        views = [torch.stack([getattr(unlabelled[i], v)[..., :ch, :cw] for i in first]) for v in ("left", "right")]
        cfg = fns["cst_crop_teacher"].cfg.filters
        a = teacher_pass(fns["cst_crop_teacher"].labeller.model, *views, cfg)
        b = teacher_pass(fns["cst_crop_teacher_compiled"].labeller.model, *views, cfg)
        print("  compiled vs eager teacher, max |difference|: " + ", ".join(
            f"{k} {float((getattr(a, k) - getattr(b, k)).abs().max()):.1e}" for k in ("disp", "weight", "w_soft")))
    labeller = fns["cst_cache_on"].labeller
    t0 = now()
    for i in range(len(unlabelled)):  # fill the cache: the cost paid once per image per teacher version
        labeller(("u", 0, i), unlabelled[i].left, unlabelled[i].right)
    t_fill = (now() - t0) / len(unlabelled)
    for r in range(args.reps):
        for k, fn in fns.items():
            step += 1
            times[k].append(one(fn, step))
    med = {k: statistics.median(v) for k, v in times.items()}
    on = fns["cst_cache_on"].labeller
    print(f"model {args.model}, batch {args.batch}, crop {crop[0]}x{crop[1]}, unlabelled {args.images} images of "
          f"{size[0]}x{size[1]}, K={args.ema_every}, threads {args.threads}, {args.reps} interleaved reps, "
          f"teacher iters {args.teacher_iters or 'eval_iters'}, full-image teacher bound "
          f"{args.teacher_max_pixels or 'none'} px, batched up to {args.teacher_batch_pixels or 'no'} px, "
          f"clock {args.clock}")
    for k, v in med.items():
        print(f"  {k:16s} median {v:.3f} s/step  (min {min(times[k]):.3f})")
    print(f"  ratio cst(cache off) / supervised = {med['cst_cache_off'] / med['supervised']:.2f}  (target <= 2.5)")
    print(f"  ratio cst(cache on)  / supervised = {med['cst_cache_on'] / med['supervised']:.2f}  (target <= 1.3)")
    print(f"  ratio cst(teacher on the crops, no cache possible) / supervised = "
          f"{med['cst_crop_teacher'] / med['supervised']:.2f}  (target <= 2.0, issue 12)")
    if "cst_crop_teacher_compiled" in med:
        print(f"  ratio cst(teacher on the crops, compiled) / supervised = "
              f"{med['cst_crop_teacher_compiled'] / med['supervised']:.2f}  (compiled / eager teacher step "
              f"{med['cst_crop_teacher_compiled'] / med['cst_crop_teacher']:.2f})")
    amortised = med["cst_cache_on"] + t_fill * len(unlabelled) / args.ema_every
    print(f"  teacher pass per full image (cache fill): {t_fill:.3f} s; cache hits/misses (fill included): {on.hits}/{on.misses}")
    print(f"  amortised cache-on step incl. refilling all {len(unlabelled)} images every K={args.ema_every} steps: "
          f"{amortised:.3f} s -> ratio {amortised / med['supervised']:.2f}")


if __name__ == "__main__":
    main()
