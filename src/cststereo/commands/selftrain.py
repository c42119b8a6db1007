"""``cststereo selftrain``: consistency-aware self-training on unlabelled stereo pairs."""
from __future__ import annotations

HELP = "self-train a pretrained model on unlabelled stereo pairs (CST-Stereo)"
DESCRIPTION = """\
Teacher-student self-training with consistency-weighted pseudo-labels (CST-Stereo):
the EMA teacher predicts each unlabelled image at several scales (MRPCF weight w_rc) and keeps
its per-iteration predictions (IPCF weight w_ic); the student learns from the teacher's
prediction weighted by w_soft = w_rc * w_ic on strongly augmented crops. Labels of the
unlabelled datasets are never read.

Every ablation of the paper is a config value (use --set):
  filters.mode=none|hard|soft        filters.filter=both|mrpcf|ipcf|lrc|dde
  ema_every=K (or "never")           ema_decay=lambda
  filters.scales=[1.5,1,0.75]        cache=true|false   teacher_input=full|crop
  teacher_max_pixels=N (full-image teacher on images shrunk to at most N pixels; 0: off; coarser
  labels, a bounded cost per cache refill whatever the images' size, docs/method.md)
  teacher_batch_pixels=N (a step's full-image teacher passes of one image size batched, up to N
  pixels per pass; 0: off; faster for small images on CPU, labels changed only by rounding)
  cheaper teacher (options that change the labels, docs/method.md): filters.iters=8
  (fewer teacher iterations), filters.ipcf_res=low (IPCF from the low-resolution iterations);
  one that changes them only by rounding: compile_teacher=true (torch.compile, minutes of
  compiling per teacher input size; pays with teacher_input=crop, docs/speed.md)
  not in the paper: anchor=sgbm (OpenCV SGBM's checked disparities replace the pseudo-labels
  where SGBM has one, weight anchor_weight, with either teacher_input; anchor_uniqueness=N is
  SGBM's uniqueness ratio for them, 10: larger keeps fewer, cleaner anchors; the label-free
  selection also counts disagreement with them unless select_anchors=false; needs
  opencv-python-headless)
  volume_max_disp=N (IGEV-family students: the geometry volume's range in px, a multiple of 32;
  0 keeps the checkpoint's: 192 for the shipped selective_igev_tiny-synth, 96 for a tiny model
  trained by its preset; give 192 to those to self-train on views enlarged past that, e.g.
  --scale 1 1.5, docs/anchors.md)
  val_scale=S (a labelled val_dataset's views predicted at S times their size, scored at theirs,
  as evaluate --scale S: validate at the size the student will be used at)

The run ends by naming the checkpoint to use next and why. An --out that already holds a run
is refused unless --resume (continue it; alone it reads the saved config, --set steps=N
extends it) or --overwrite (start afresh). Ctrl-C names the last saved step and the command
that resumes it.

Presets (--preset NAME; any key still takes --set):
  real         the recipe measured on real scenes (docs/anchors.md): selective_igev_tiny-synth,
               SGBM anchors (needs opencv-python-headless), lr 3e-4 without strong augmentation,
               BatchNorm2d frozen, K=20, 200 steps; give the images with --unlabelled (best at
               their size and half: --scale 0.5 1)
  real-wide    the same anchors, lr and frozen BatchNorm2d on the images at their size and 1.5x it
               (--scale 1 1.5) with 128x256 crops, a frozen teacher, 400 steps; then predict at
               --scale 1.5 (stored-size views) or 2 (half-size views) while the disparities at that
               scale stay under the model's 192 px volume (docs/anchors.md)
  tiny-target  CST on the synthetic weak-texture target from raft_stereo_tiny-synth (CPU minutes)
  paper        the paper's recipe at full scale (RAFT-Stereo, a GPU job; give --init)

Examples:
  cststereo selftrain --init raft_stereo_tiny-synth --unlabelled folder --root my_pairs \\
      --out runs/cst --set steps=500 --threads 2
  cststereo selftrain --preset real --unlabelled folder --root my_pairs --scale 0.5 1 \\
      --out runs/cst_real --threads 2
  cststereo selftrain --preset real-wide --unlabelled folder --root my_pairs --scale 1 1.5 \\
      --out runs/cst_wide --threads 2
  cststereo selftrain --preset tiny-target --out runs/cst_synth --set filters.mode=hard
  cststereo selftrain --init raftstereo-sceneflow.pth --set model=raft_stereo \\
      --unlabelled holopix50k --root Holopix50k --set crop=[320,720] --out runs/holo
  torchrun --nproc_per_node 2 -m cststereo selftrain --preset tiny-target --out runs/cst2
(the fourth with the authors' RAFT-Stereo weights; on a GPU add --device cuda; the last on 2
processes: batch_size is the global batch, see docs/distributed.md). The first writes
runs/cst/best_student.safetensors, the checkpoint to use next (the run's last line says why).
A killed run resumes exactly with --resume (a damaged last trainer state falls back to the
previous one, trainer_state.prev.pt); a non-finite loss or gradient skips the step, and the
run stops after max_nonfinite_in_a_row (default 10) such steps in a row.
"""


def add_arguments(p) -> None:
    from cststereo.commands._common import add_run_args, add_runtime_args, add_scale_arg

    p.add_argument("--preset", default=None, help="named recipe: real, tiny-target, paper (listed above)")
    p.add_argument("--config", default=None, help="JSON file with a full SelfTrainConfig")
    p.add_argument("--init", default=None, help="checkpoint to start teacher and student from")
    p.add_argument("--unlabelled", default=None, metavar="DATASET",
                   help="registered dataset to self-train on (its labels are never read)")
    p.add_argument("--root", default=None, help="root folder of --unlabelled")
    p.add_argument("--data", action="append", default=[], metavar="KEY=VALUE",
                   help="extra option of --unlabelled (e.g. split=train); repeatable")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (dotted for nesting); repeatable")
    add_scale_arg(p, "sets the scale option of the unlabelled datasets (as --data scale=S); the "
                     "checkpoints remember it (train_scale) and predict then uses it by default. "
                     "Several values (--scale 0.5 1) self-train on the images at each scale, one "
                     "dataset per scale with equal weight (the checkpoints then record no single "
                     "train_scale: predict uses 1 unless given --scale)", many=True)
    p.add_argument("--skip-bad", action="store_true",
                   help="leave out the unlabelled pairs that cannot be read (each named on stderr and counted; "
                        "sets skip_bad=true on the datasets, kept in the run's config)")
    add_run_args(p)
    p.add_argument("--print-config", action="store_true", help="print the resolved config and exit")
    add_runtime_args(p)


def run(args) -> int:
    import json
    import sys

    from cststereo.commands import _common as C
    from cststereo.config import from_dict, parse_overrides, replace
    from cststereo.engine import selftrain as ST
    from cststereo.engine.distributed import is_main_process
    from cststereo.engine.trainer import saved_step
    from cststereo.errors import ConfigError
    from cststereo.selftrain.ema import parse_every

    C.setup_runtime(args)
    if args.preset and args.config:
        raise ConfigError("give at most one of --preset and --config")
    alone = args.resume and not (args.preset or args.config or args.init or args.unlabelled)
    if args.config:
        with open(args.config) as fh:
            cfg = from_dict(ST.SelfTrainConfig, json.load(fh))
    elif args.preset:
        cfg = ST.get_preset(args.preset)
    elif alone:  # --resume alone: the run's own config
        cfg = C.resume_alone_config(ST.SelfTrainConfig, args.out)
    else:
        cfg = None
    overrides = parse_overrides(args.set)
    if args.device_given:
        overrides.setdefault("device", args.device)
    elif not args.resume:
        overrides.setdefault("device", args.device)
    elif "device" not in overrides and C.saved_device(args.out):
        overrides["device"] = C.saved_device(args.out)
    if args.init:
        overrides["init"] = args.init
    scales = list(args.scale) if args.scale is not None else None
    shown = "--scale " + " ".join(f"{s:g}" for s in scales or ())
    if scales is not None and len(set(scales)) < len(scales):
        raise ConfigError(f"{shown}: a scale is given twice")
    if args.unlabelled:
        kw = parse_overrides(args.data)
        if args.root:
            kw["root"] = args.root
        if scales is not None and "scale" in kw and [float(kw["scale"])] != scales:
            raise ConfigError(f"{shown} and --data scale={kw['scale']} disagree; give one")
        overrides["datasets"] = [{"name": args.unlabelled, "kwargs": {**kw, "scale": s} if s is not None else kw,
                                  "weight": 1.0} for s in (scales or [None])]
        if args.preset:  # the preset's validation set belongs to its own data
            overrides.setdefault("val_dataset", None)
            overrides.setdefault("val_every", 0)
    elif args.data or args.root:
        raise ConfigError("--data and --root describe --unlabelled DATASET; give --unlabelled too")
    if args.preset and not cfg.datasets and "datasets" not in overrides:
        raise ConfigError(f"the preset {args.preset} names no images to self-train on: give --unlabelled "
                          "DATASET (e.g. --unlabelled folder --root my_pairs)")
    if cfg is None:
        if "init" not in overrides or "datasets" not in overrides:
            raise ConfigError("give --init CHECKPOINT and --unlabelled DATASET (or --preset / --config, "
                              "or --resume alone to continue the run in --out)")
        cfg = ST.SelfTrainConfig()
    cfg = replace(cfg, overrides)
    if scales is not None and not args.unlabelled:  # the datasets of --preset / --config / the run
        cfg = replace(cfg, {"datasets": _with_scale(cfg.datasets, scales)})
    if args.skip_bad:
        cfg = replace(cfg, {"datasets": [{"name": d.name, "kwargs": {**d.kwargs, "skip_bad": True},
                                          "weight": d.weight} for d in cfg.datasets]})
    code, created = C.start_run(args, cfg, command="selftrain",
                                on_finished=lambda: print(recommendation(args.out, cfg)))
    if code is not None:
        return code
    every = parse_every(cfg.ema_every)
    if every is not None and every > cfg.steps:
        print(f"cststereo selftrain: warning: ema_every={every} exceeds steps={cfg.steps}: the teacher is "
              "never updated and teacher.safetensors stays the --init model; lower it (e.g. --set "
              f"ema_every={max(1, cfg.steps // 10)}) or write ema_every=never to mean it", file=sys.stderr)
    progress = "lines" if args.no_progress else True
    paths = C.guard_run(lambda: ST.selftrain(cfg, args.out, resume=args.resume, progress=progress,
                                             dist_backend=args.dist_backend),
                        args, command="selftrain", created=created, total_steps=cfg.steps)
    if not isinstance(paths, dict):  # interrupted: the exit code
        return paths
    if not is_main_process():
        return 0
    for k, v in paths.items():
        print(f"{k}: {v}")
    step = saved_step(args.out)
    if step < cfg.steps:  # label-free stopping (stop_patience) ended the run
        import shlex

        print(f"stopped at step {step} of steps={cfg.steps}: the selection score did not improve in "
              f"{cfg.stop_patience} checks in a row (stop_patience). To train on anyway: cststereo selftrain "
              f"--out {shlex.quote(str(args.out))} --resume --set stop_patience=0")
    print(recommendation(args.out, cfg, step))
    return 0


def _with_scale(datasets, scales: list[float]) -> list[dict]:
    """The unlabelled datasets with their ``scale`` option set to each of ``scales`` (one copy per
    scale, the weight shared equally, where the reader has the option; others kept as they are)."""
    from cststereo.data.registry import dataset_options
    from cststereo.errors import ConfigError

    out, took = [], False
    for d in datasets:
        if "scale" not in dataset_options(d.name):
            out.append({"name": d.name, "kwargs": dict(d.kwargs), "weight": d.weight})
            continue
        took = True
        out.extend({"name": d.name, "kwargs": {**d.kwargs, "scale": s}, "weight": d.weight / len(scales)}
                   for s in scales)
    if not took:
        names = ", ".join(sorted({d.name for d in datasets})) or "none"
        raise ConfigError(f"--scale: none of the unlabelled datasets ({names}) has a scale option")
    return out


def recommendation(out, cfg, end_step: int | None = None) -> str:
    """One line naming the checkpoint of ``out`` to use next, and why (``end_step``: where the
    run ended, if not at cfg.steps)."""
    import json
    from pathlib import Path

    from cststereo.selftrain.ema import parse_every

    out = Path(out)
    every = parse_every(cfg.ema_every)
    last = cfg.steps if end_step is None else end_step
    n_updates = 0 if every is None else last // every
    moved = 1 - cfg.ema_decay ** n_updates
    teacher = ("the teacher never moved (it is the --init model)" if n_updates == 0 else
               f"teacher.safetensors is the EMA teacher ({n_updates} updates, each {1 - cfg.ema_decay:g} of the "
               f"way to the student: about {100 * moved:.0f} % of the way from the start)")
    info_path = out / "best_student.json"
    info = {}
    if info_path.is_file() and (out / "best_student.safetensors").is_file():
        try:
            info = json.loads(info_path.read_text())
        except ValueError:
            info = {}
    rule, step, value = info.get("select", "val"), info.get("step"), info.get("value")
    if step is not None:
        shown = f"{value:.4g}" if isinstance(value, (int, float)) else "?"
        kept, low_step = info.get("kept_value", value), info.get("min_step", step)
        if low_step != step and isinstance(kept, (int, float)):  # a later, near-equal check
            shown = (f"{kept:.4g}, within select_tolerance={cfg.tolerance:g} of the lowest, {shown} "
                     f"at step {low_step}: of near-equal students the later")
        why = {"unsupervised": f"the lowest label-free consistency score ({shown}) on unlabelled images",
               "val": f"the lowest validation EPE ({shown} px) on the labelled val_dataset",
               "last": "the last step (select=last)"}.get(rule, f"select={rule}")
        head = f"use: {out / 'best_student.safetensors'}: the student of step {step}, chosen by {why}"
        if step == 0 and rule != "last":
            head += "; it is the unchanged start (--init): no self-trained step scored better"
        elif step == last:
            head += " (the last step)"
        return f"{head}. student.safetensors is the last step; {teacher}."
    return (f"use: {out / 'student.safetensors'}: the self-trained student of the last step (no checkpoint "
            f"selection was saved); {teacher}.")
