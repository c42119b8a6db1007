"""The shipped pretrained models side by side: synthetic source and target test sets, Motorcycle,
optionally the real Middlebury `test` split, parameters and CPU time per pair.

    python benchmarks/shipped_models.py [--models raft_stereo_tiny-synth selective_igev_tiny-synth]
        [--real-root ../shared/data/real] [--threads 2] [--reps 5] [--out docs/shipped_models.json]

Every model runs at its own default number of evaluation iterations, on the same data:
* synthetic held-out sets rendered here (never used for training or selection: seeds 4242+),
  ``source`` and ``source_wide`` at 128x256 (32 pairs each) and the four ``target_*`` presets
  at 160x320 (16 pairs each);
* Motorcycle (Middlebury 2014, bundled with scikit-image) at half size (250x370);
* with ``--real-root``: the 7 scenes of its ``test`` split at the stored size and at half size,
  with OpenCV SGBM (``cststereo.baselines``) as a reference row.
Metrics over all pixels with ground truth: EPE (px), bad-2 (%), D1 (%: error > 3 px and > 5 %),
per-scene means as ``cststereo evaluate`` prints them. Time: one forward pass of the Motorcycle pair
(250x370), eval mode, no grad, ``--threads`` threads, interleaved repetitions, median.
Prints a Markdown table and writes the numbers as JSON.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_commit  # noqa: E402

SYNTH = (("source", (128, 256), 32), ("source_wide", (128, 256), 32), ("target_weak", (160, 320), 16),
         ("target_blur", (160, 320), 16), ("target_slant", (160, 320), 16), ("target_real", (160, 320), 16))
KEYS = ("epe", "bad2", "d1")


def datasets(real_root: str | None) -> dict:
    from cststereo.data.registry import build_dataset

    out = {f"synthetic {p}": build_dataset("synthetic", preset=p, n=n, size=list(size), seed=4242 + i)
           for i, (p, size, n) in enumerate(SYNTH)}
    out["Motorcycle (half)"] = build_dataset("motorcycle", scale=0.5)
    if real_root:
        out["real test (stored)"] = build_dataset("folder", root=real_root, split="test", scale=1.0)
        out["real test (half)"] = build_dataset("folder", root=real_root, split="test", scale=0.5)
    return out


def score(model, ds) -> dict:
    from cststereo.engine.evaluate import evaluate

    t = evaluate(model, ds, benchmark=None, progress=False)["tables"]["all"]
    return {k: float(t[k]) for k in KEYS}


def time_per_pair(models: dict, reps: int) -> dict[str, float]:
    from cststereo.data.registry import build_dataset

    s = build_dataset("motorcycle", scale=0.5)[0]
    left, right = s.left.unsqueeze(0), s.right.unsqueeze(0)  # 1,3,250,370
    times = {k: [] for k in models}
    with torch.no_grad():
        for m in models.values():  # warm-up
            m(left, right, upsample_iters=1)
        for r in range(reps):
            for k in (list(models) if r % 2 == 0 else list(models)[::-1]):
                t0 = time.perf_counter()
                models[k](left, right, upsample_iters=1)
                times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv: list[str] | None = None) -> int:
    from cststereo.models import load_checkpoint
    from cststereo.models.checkpoint import shipped_checkpoints

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", nargs="+", default=None, help="checkpoint names or files (default: every shipped one)")
    ap.add_argument("--real-root", default=None, help="a folder dataset with a test split (e.g. ../shared/data/real)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--out", default=None, help="write the numbers as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    names = args.models or shipped_checkpoints()
    models = {n: load_checkpoint(n) for n in names}
    t_start = time.time()
    evals = datasets(args.real_root)
    result = {"commit": git_commit(), "threads": args.threads, "models": {}}
    for name, m in models.items():
        row = {"model": m.name, "params_m": m.num_parameters() / 1e6, "eval_iters": int(m.eval_iters), "sets": {}}
        for key, ds in evals.items():
            row["sets"][key] = score(m, ds)
            print(f"{name:28s} {key:26s} " + "  ".join(f"{k} {row['sets'][key][k]:6.2f}" for k in KEYS), flush=True)
        result["models"][name] = row
    if args.real_root:
        from cststereo import baselines

        result["sgbm"] = {}
        for key in ("real test (stored)", "real test (half)"):
            r = baselines.evaluate_sgbm(evals[key])["aggregate"]
            result["sgbm"][key] = {k: float(r[k]) for k in KEYS}
    for name, t in time_per_pair(models, args.reps).items():
        result["models"][name]["seconds_per_pair"] = t
    result["wall_min"] = (time.time() - t_start) / 60
    print(markdown(result))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


def markdown(result: dict) -> str:
    sets = list(next(iter(result["models"].values()))["sets"])
    head = "| set | " + " | ".join(f"{n} EPE / bad-2 / D1" for n in result["models"])
    lines = [head + (" | SGBM EPE / bad-2 / D1 |" if "sgbm" in result else " |"),
             "|---" * (len(result["models"]) + 1 + ("sgbm" in result)) + "|"]
    for s in sets:
        cells = [" / ".join(f"{r['sets'][s][k]:.2f}" for k in KEYS) for r in result["models"].values()]
        if "sgbm" in result:
            sg = result["sgbm"].get(s)
            cells.append(" / ".join(f"{sg[k]:.2f}" for k in KEYS) if sg else "")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    extra = [("parameters (M)", lambda r: f"{r['params_m']:.2f}"), ("eval iterations", lambda r: str(r["eval_iters"])),
             (f"CPU s per pair (250x370, {result['threads']} threads)", lambda r: f"{r['seconds_per_pair']:.2f}")]
    for label, fn in extra:
        lines.append(f"| {label} | " + " | ".join(fn(r) for r in result["models"].values())
                     + (" | |" if "sgbm" in result else " |"))
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
