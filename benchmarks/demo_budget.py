"""Does the demo's self-training gain from more steps? Measured on real scenes it never sees.

``make demo`` self-trains ``raft_stereo_tiny-synth`` on 8 bundled unlabelled scenes of the real
``train`` split (plus Motorcycle) and reports on the 7 ``test`` scenes. To choose its budget
without reading those, this runs the demo's own self-training (``engine.demo.selftrain_config``,
the demo's defaults with ``--steps`` changed) and scores the kept student, the last student and
the final EMA teacher on the OTHER ``train`` scenes of ``--root`` (the ones the demo does not
ship), at half size like the demo's table: mean over scenes of EPE px and bad-2 %.

    python benchmarks/demo_budget.py --root ../shared/data/real --steps 240 360 --seeds 2 --threads 2
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

from _common import git_commit


def held_out_folder(root: Path, shipped: set[str], into: Path) -> list[str]:
    """Links the labelled ``train`` scenes of ``root`` that are not in ``shipped`` into ``into``
    (the generic folder layout); returns their names."""
    names = [n for n in json.loads((root / "splits.json").read_text())["train"] if n not in shipped]
    for sub in ("left", "right", "disp"):
        (into / sub).mkdir(parents=True, exist_ok=True)
        for f in (root / sub).iterdir():
            if f.stem in names:
                os.symlink(f.resolve(), into / sub / f.name)
    return names


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, type=Path, help="folder with left/ right/ disp/ splits.json")
    p.add_argument("--steps", type=int, nargs="+", default=[240, 360])
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--work", default="runs/demo_budget", help="directory for the runs")
    p.add_argument("--json", default="", help="write the results here as JSON")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    from cststereo.data.registry import build_dataset
    from cststereo.engine import demo
    from cststereo.engine.evaluate import evaluate
    from cststereo.engine.selftrain import selftrain
    from cststereo.models import load_checkpoint

    shipped = {f.stem for f in (demo.REAL_DEMO / "unlabelled" / "left").iterdir()}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        names = held_out_folder(args.root, shipped, Path(tmp))
        held = build_dataset("folder", root=tmp, scale=0.5)
        print(f"scored on {len(names)} train scenes the demo does not ship (half size): {', '.join(names)}")

        def score(ckpt) -> dict:
            t = evaluate(load_checkpoint(ckpt), held, benchmark=None, progress=False)["tables"]["all"]
            return {"epe": t["epe"], "bad2": t["bad2"]}

        base = demo.DemoConfig()
        pre = score(demo.selftrain_config(base, [], "full", "none").init)
        print(f"pretrained  EPE {pre['epe']:.3f}  bad-2 {pre['bad2']:.2f}", flush=True)
        for steps in args.steps:
            for seed in range(args.seeds):
                cfg = demo.demo_config({"steps": steps, "seed": seed})
                _, unl, _ = demo.demo_datasets(cfg)
                out = Path(args.work) / f"steps{steps}_seed{seed}"
                torch.manual_seed(seed)
                t0 = time.time()
                paths = selftrain(demo.selftrain_config(cfg, unl, "full", "none"), out, progress=False,
                                  tensorboard=False)
                row = {"steps": steps, "seed": seed, "train_s": time.time() - t0,
                       "selected_step": json.loads((out / "best_student.json").read_text())["step"],
                       "student": score(paths["best_student"]), "last_student": score(paths["student"]),
                       "teacher": score(paths["teacher"])}
                rows.append(row)
                print(f"steps {steps} seed {seed} ({row['train_s']:.0f} s, kept step {row['selected_step']}): "
                      + "  ".join(f"{k} {row[k]['epe']:.3f} / {row[k]['bad2']:.2f}"
                                  for k in ("student", "last_student", "teacher")), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"commit": git_commit(), "command": " ".join(sys.argv),
                                               "scenes": names, "pretrained": pre, "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
