"""``cststereo adapt`` with its defaults on a split of a folder of real scenes, several seeds, merged.

    python benchmarks/adapt_real.py --root ../shared/data/real --split test --seeds 0 1 2 \
        --work runs/adapt_real --json adapt_real.json
    python benchmarks/adapt_real.py --root ../shared/data/real --split train --every 3 --seeds 0 \
        --adapt-args "--set steps=200" --work runs/tune --json tune.json   # a tuning subset

Each seed runs ``cststereo adapt --left L --right R --gt G --out WORK/seedN --seed N`` on the
split's scenes (left/right/disp of the folder, ground truth read only to score) and the script
prints the mean +- spread (half the range) over seeds of every method's EPE and bad-2, the
whole command's minutes and the steps the budget allowed. ``--reuse`` merges the finished
seeds in WORK instead of running them again. Never gates CI.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from _common import git_commit


def split_folders(root: Path, split: str, tmp: Path, every: int = 1) -> tuple[Path, Path, Path]:
    """left/, right/, disp/ of the split's scenes (every ``every``-th, links into ``root``) under ``tmp``."""
    names = json.loads((root / "splits.json").read_text())[split][::every]
    dirs = tuple(tmp / sub for sub in ("left", "right", "disp"))
    for d in dirs:
        d.mkdir(parents=True)
    for name in names:
        for d in dirs:
            src = next((root / d.name).glob(f"{name}.*"))
            (d / src.name).symlink_to(src.resolve())
    return dirs


def adapt_argv(left: Path, right: Path, disp: Path, out: Path, seed: int, threads: int, extra: list[str]) -> list[str]:
    """``cststereo adapt`` on the folders, the ground truth read only to score, into ``out``."""
    return ["adapt", "--left", str(left), "--right", str(right), "--gt", str(disp), "--out", str(out),
            "--seed", str(seed), "--threads", str(threads), "--no-progress", "--overwrite", *extra]


def merge(results: dict[int, dict]) -> dict:
    """Per method: mean and half-range over seeds of EPE and bad-2; the runs' minutes and steps."""
    def stat(vals):
        return {"mean": sum(vals) / len(vals), "spread": (max(vals) - min(vals)) / 2, "values": vals}

    methods = [row["method"] for row in next(iter(results.values()))["metrics"]]
    table = {}
    for m in methods:
        rows = [next(r for r in res["metrics"] if r["method"] == m) for res in results.values()]
        table[m] = {"epe": stat([r["EPE px"] for r in rows]), "bad2": stat([r["bad-2 %"] for r in rows])}
    return {"seeds": sorted(results), "methods": table,
            "minutes": stat([res["seconds"] / 60 for res in results.values()]),
            "steps_done": [res["steps_done"] for res in results.values()],
            "choice": next(iter(results.values()))["choice"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", required=True, type=Path, help="folder with left/ right/ disp/ splits.json")
    p.add_argument("--split", default="test")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--work", type=Path, default=Path("runs/adapt_real"))
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--every", type=int, default=1, help="every N-th scene of the split (a subset for tuning)")
    p.add_argument("--adapt-args", default="", help="more arguments for cststereo adapt, e.g. '--set steps=200'")
    p.add_argument("--reuse", action="store_true", help="merge the finished seeds in --work, run nothing")
    p.add_argument("--json", default="", help="write the merged results here")
    args = p.parse_args(argv)
    from cststereo.cli import main as cli

    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        left, right, disp = split_folders(args.root, args.split, Path(tmp), args.every)
        for seed in args.seeds:
            out = args.work / f"seed{seed}"
            if not args.reuse:
                rc = cli(adapt_argv(left, right, disp, out, seed, args.threads, args.adapt_args.split()))
                if rc:
                    return rc
            results[seed] = json.loads((out / "metrics.json").read_text())
    merged = merge(results)
    for m, row in merged["methods"].items():
        print(f"{m:52s} EPE {row['epe']['mean']:.2f} +- {row['epe']['spread']:.2f}  "
              f"bad-2 {row['bad2']['mean']:.1f} +- {row['bad2']['spread']:.1f}")
    print(f"minutes per seed {merged['minutes']['mean']:.1f} +- {merged['minutes']['spread']:.1f}, "
          f"steps {merged['steps_done']}")
    if args.json:
        Path(args.json).write_text(json.dumps({"commit": git_commit(), "command": " ".join(sys.argv),
                                               **merged}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
