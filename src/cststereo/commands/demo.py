"""``cststereo demo``: the main job, end to end on real data with the shipped model."""
from __future__ import annotations

import argparse

HELP = "the main job: evaluate, self-train with CST on unlabelled target images, evaluate, report"
DESCRIPTION = """\
Runs the whole method on CPU with the shipped pretrained model, offline:
  1. evaluates it, and OpenCV's SGBM, on 7 held-out real Middlebury scenes (shipped in the
     package at half size) and on the Middlebury 2014 Motorcycle pair (bundled with
     scikit-image, at half of its 500x741 size);
  2. measures how well the MRPCF/IPCF weights rank its errors (vs LRC, DDE, random, oracle);
  3. self-trains it with CST on UNLABELLED real images (8 other Middlebury scenes shipped
     without labels, and Motorcycle's images), choosing the student by a label-free score
     computed on those images (no ground truth is used to train or to choose);
  4. evaluates again and writes OUT/report.html, OUT/report.md, OUT/metrics.json and
     OUT/predictions/SET/*.pfm; the report names the checkpoint to keep.
The full run takes about 6 minutes on 2 cores, --quick about 1 minute.

For your own pairs use `cststereo adapt --left L --right R --out DIR` (the recommended recipe,
sized from your pairs, SGBM side by side; `demo --left/--right` now says so).

Examples:
  cststereo demo --out demo_out
  cststereo demo --quick --out demo_quick
"""


def add_arguments(p) -> None:
    from cststereo.commands._common import add_runtime_args, add_scale_arg

    p.add_argument("--out", default="demo_out", help="output folder (default demo_out)")
    p.add_argument("--quick", action="store_true", help="a short run (a few steps) to check the set-up")
    p.add_argument("--checkpoint", "-c", default=None,
                   help="pretrained model to start from (default: the demo recipe's, raft_stereo_tiny-synth)")
    for flag in ("--left", "--right", "--gt"):  # moved to `cststereo adapt`: a pointer, not "unrecognized"
        p.add_argument(flag, default=None, help=argparse.SUPPRESS)
    add_scale_arg(p, "here the Motorcycle pair is resized by S for the evaluation and the self-training, and "
                     "the report's maps are at that size (default 0.5)")
    p.add_argument("--steps", type=int, default=None, help="self-training steps (default: the demo recipe's 240, --quick 12)")
    p.add_argument("--anchor", choices=("none", "sgbm"), default=None,
                   help="sgbm: OpenCV SGBM's left-right-checked disparities of the unlabelled images replace "
                        "the teacher's pseudo-labels where SGBM has one, and count in the label-free choice "
                        "of the student (an option of this project, not the paper's; needs "
                        "opencv-python-headless). Default none")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a DemoConfig value, or a key of its self-training recipe `demo` "
                        "(cststereo selftrain --list-presets), e.g. steps=120 or teacher.ema_every=20")
    p.add_argument("--seed", type=int, default=0)
    add_runtime_args(p)


def run(args) -> int:
    from cststereo.commands._common import setup_runtime
    from cststereo.config import parse_overrides
    from cststereo.engine.demo import QUICK, demo_config, run_demo
    from cststereo.errors import ConfigError

    setup_runtime(args)
    over = dict(QUICK) if args.quick else {}
    over.update(checkpoint=args.checkpoint, seed=args.seed, device=args.device)
    if args.left or args.right or args.gt:
        raise ConfigError("the demo runs on its bundled scenes; for your own pairs use `cststereo adapt --left L "
                          "--right R --out DIR [--gt G]` (the recommended recipe sized from your pairs, SGBM side "
                          "by side; cststereo adapt --help)")
    if args.scale is not None:
        over["real_scale"] = args.scale
    if args.anchor is not None:
        over["anchor"] = args.anchor
    if args.steps is not None:
        over["steps"] = args.steps
        over.setdefault("check_every", max(1, args.steps // 6))
    over.update(parse_overrides(args.set))
    cfg = demo_config(over)
    result = run_demo(cfg, args.out, progress=not args.no_progress)
    key = result["main_set"]
    b, a = result["before"][key], result["after"][key]
    print(f"{key}: EPE {b['epe']:.2f} -> {a['epe']:.2f} px, bad-2 {b['bad2']:.1f} -> {a['bad2']:.1f} %"
          if "epe" in b else f"{key}: predictions written")
    if key in result["sgbm"]:
        g = result["sgbm"][key]
        print(f"{key}: SGBM EPE {g['epe']:.2f} px, bad-2 {g['bad2']:.1f} %")
    if key in result.get("after_fused", {}):
        f = result["after_fused"][key]
        print(f"{key}: student + SGBM (predict --fuse-sgbm) EPE {f['epe']:.2f} px, bad-2 {f['bad2']:.1f} %")
    print(f"keep: {result['keep']}")
    print(f"report: {args.out}/report.html  metrics: {args.out}/metrics.json  ({result['seconds']:.0f} s)")
    return 0
