"""What the teacher's cheaper OPTIONS change (issue 12): confidence quality, P^O's error, time.

For the shipped ``raft_stereo_tiny-synth`` teacher, on Motorcycle (250x370, real) and on the
synthetic target domains (``--synth-n`` scenes of 128x256 each, seed 900), runs
:func:`cststereo.engine.confidence.evaluate_confidence` once per option: the default teacher
(IPCF from the full-resolution iterations, 12 iterations), ``ipcf_res=low`` and fewer
iterations, and prints AUSE of w_ic and w_soft (lower is better), EPE of P^O and the teacher's
time per image (sequential, not interleaved: indicative only, see teacher_levers.py for timings).

    python benchmarks/teacher_options.py --threads 2
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_commit  # noqa: E402

OPTIONS = {
    "default (ipcf_res=full, 12 it)": {},
    "ipcf_res=low": {"ipcf_res": "low"},
    "iters=8": {"iters": 8},
    "iters=6": {"iters": 6},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--synth-n", type=int, default=6)
    ap.add_argument("--targets", default="target_weak,target_blur,target_slant,target_real")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    from cststereo.data.registry import build_dataset
    from cststereo.engine.confidence import evaluate_confidence
    from cststereo.models import load_checkpoint
    from cststereo.selftrain.teacher import FilterConfig

    model = load_checkpoint("raft_stereo_tiny-synth")
    sets = {"motorcycle": build_dataset("motorcycle")}
    for t in args.targets.split(","):
        sets[t] = build_dataset("synthetic", preset=t, n=args.synth_n, size=[128, 256], seed=900)
    print(f"raft_stereo_tiny-synth teacher, scales 1.5/1/0.75, threads {args.threads}, commit {git_commit()}")
    print(f"{'dataset':14s}{'option':32s}{'AUSE w_ic':>10s}{'AUSE w_soft':>12s}{'EPE P^O':>9s}{'s/image':>9s}")
    for name, ds in sets.items():
        for label, over in OPTIONS.items():
            t0 = time.perf_counter()
            res = evaluate_confidence(model, ds, cfg=FilterConfig(**over), progress=False)
            dt = (time.perf_counter() - t0) / len(ds)
            f = res["filters"]
            print(f"{name:14s}{label:32s}{f['w_ic']['ause']:10.3f}{f['w_soft']['ause']:12.3f}"
                  f"{f['random']['full']:9.3f}{dt:9.2f}", flush=True)


if __name__ == "__main__":
    main()
