"""A model's real-scene error against the number of update iterations it runs at inference.

Iterative models (RAFT-Stereo, IGEV-Stereo, Selective-IGEV) refine their disparity at every
update; ``cststereo evaluate --iters N`` and ``predict --iters N`` choose how many. This scores
each ``--model`` on the labelled scenes of ``--split`` at each ``--iters`` and each ``--scale``
(mean over scenes of per-scene EPE px and bad-2 % over all GT pixels, like the real-adaptation
benchmark's tables) and the seconds per image. Choose a count on the ``train`` split only.

    python benchmarks/eval_iters.py --root ../shared/data/real --split train \\
        --model student=runs/x/best_student.safetensors --iters 8 12 16 24 --threads 2
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from _common import add_scene_arguments, git_commit, parse_models


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scene_arguments(p, split="train")
    p.add_argument("--iters", type=int, nargs="+", default=[8, 12, 16, 24])
    p.add_argument("--scale", type=float, nargs="+", default=[0.5, 1.0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default="", help="write the results here as JSON")
    args = p.parse_args(argv)
    if any(n < 1 for n in args.iters):
        p.error("--iters must be >= 1")
    models = parse_models(p, args.model)
    torch.set_num_threads(args.threads)

    from cststereo.data.registry import build_dataset
    from cststereo.engine.evaluate import evaluate
    from cststereo.models import load_checkpoint

    rows = []
    for label, ckpt in models.items():
        model = load_checkpoint(ckpt)
        for scale in args.scale:
            data = build_dataset("folder", root=args.root, split=args.split, scale=scale)
            for n in args.iters:
                t0 = time.perf_counter()
                res = evaluate(model, data, iters=n, benchmark=None, progress=False)
                t = res["tables"]["all"]
                row = {"model": label, "scale": scale, "iters": n, "epe": t["epe"], "bad2": t["bad2"],
                       "seconds_per_image": res.get("seconds_per_image"), "wall": time.perf_counter() - t0}
                rows.append(row)
                print(f"{label:12s} scale {scale:<4g} iters {n:3d}  EPE {t['epe']:.3f}  bad-2 {t['bad2']:.2f}"
                      f"  ({row['seconds_per_image']:.2f} s/image)", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"commit": git_commit(), "command": " ".join(sys.argv),
                                               "split": args.split, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
