"""The paper's Tables 1-3 at small scale: CST ablations on a synthetic source -> target task and
on the real Motorcycle pair, all from one shared pretrained start with the same budget and seeds.

Rows (every one a config switch of ``cststereo selftrain``):
  Table 1  baseline (no self-training); self-training with filter none / hard / soft
  Table 2  weights from MRPCF only, IPCF only, both (= soft), LRC, DDE
  Table 3  EMA interval K in {1, 10, 100, 1000, never}
Each self-training row runs ``--seeds`` seeds for ``--steps`` steps on the unlabelled target
images (synthetic target training pairs + Motorcycle crops); the final student is evaluated on
the held-out synthetic target set and on Motorcycle (GT used for evaluation only). Rows that do
not fit ``--budget-min`` are listed as not run, never estimated. Writes docs/results.md and a JSON.

    python benchmarks/ablation.py --threads 2 --seeds 3 --steps 60 --budget-min 45
    python benchmarks/ablation.py --model selective_igev_tiny --checkpoint runs/selective_tiny/ema.safetensors

``--model NAME`` runs the table for another registered model: its start is ``--checkpoint`` (a
project checkpoint of that model, or the authors' .pth) or else the shipped ``NAME-synth``.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from _common import git_commit

ROWS = [
    # name, table, overrides of SelfTrainConfig (None = no self-training)
    ("baseline", "1", None),
    ("ST, no filter", "1", {"filters.mode": "none"}),
    ("ST, hard filter", "1", {"filters.mode": "hard"}),
    ("ST, soft filter (CST)", "1,2,3", {}),
    ("MRPCF only", "2", {"filters.filter": "mrpcf"}),
    ("IPCF only", "2", {"filters.filter": "ipcf"}),
    ("LRC", "2", {"filters.filter": "lrc"}),
    ("DDE", "2", {"filters.filter": "dde", "filters.dde_rule": "percentile"}),
    ("K = 1", "3", {"ema_every": 1}),
    ("K = 100", "3", {"ema_every": 100}),
    ("K = 1000", "3", {"ema_every": 1000}),
    ("K = never", "3", {"ema_every": "never"}),
]
DEFAULT_K = 10  # the CST row's K (Table 3 lists it as K = 10)


def _score(model, datasets) -> dict:
    from cststereo.engine.evaluate import evaluate

    out = {}
    for key, ds in datasets.items():
        t = evaluate(model, ds, benchmark=None, progress=False)["tables"]["all"]
        out[key] = {k: t[k] for k in ("epe", "d1", "bad2")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", default=None,
                    help="the pretrained start (default: the shipped <model>-synth)")
    ap.add_argument("--model", default="raft_stereo_tiny", help="registered model name (default raft_stereo_tiny)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--teacher-input", choices=["crop", "full"], default="crop",
                    help="teacher on the student's crops (the paper's Algorithm 1, cheap) or on full images")
    ap.add_argument("--budget-min", type=float, default=120.0, help="stop starting new rows after this")
    ap.add_argument("--target", default="target_real", help="synthetic target preset")
    ap.add_argument("--out", default="docs/results.md")
    ap.add_argument("--work", default="runs/ablation")
    ap.add_argument("--rows", default=None,
                    help="row names to run, separated by ';' (names hold commas), e.g. "
                         "\"baseline;ST, soft filter (CST)\" (default: all)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from cststereo.config import replace, to_dict
    from cststereo.engine.batches import DatasetSpec
    from cststereo.engine.selftrain import SelfTrainConfig, selftrain
    from cststereo.models import load_checkpoint, resolve_checkpoint

    from cststereo.errors import CSTStereoError

    try:
        init = str(resolve_checkpoint(args.checkpoint or f"{args.model}-synth"))
        start = load_checkpoint(init, model=args.model)
    except CSTStereoError as exc:
        hint = "" if args.checkpoint else (
            f" (no shipped {args.model}-synth: train one, e.g. `cststereo train --preset tiny-synth-selective "
            "--out runs/selective_tiny`, and pass --checkpoint runs/selective_tiny/ema.safetensors)")
        sys.exit(f"ablation: {exc}{hint}")
    print(f"start: {init} ({start.name}, {start.num_parameters() / 1e6:.2f} M parameters)")
    size = [160, 320]
    train_spec = DatasetSpec("synthetic", {"preset": args.target, "n": 48, "size": size, "seed": 1000})
    test_spec = DatasetSpec("synthetic", {"preset": args.target, "n": 12, "size": size, "seed": 5000})
    moto = DatasetSpec("motorcycle", {"scale": 0.5})
    evals = {"synthetic_target": test_spec.build(), "motorcycle": moto.build()}
    base = SelfTrainConfig.build(init=init, model=args.model, datasets=(DatasetSpec(moto.name, moto.kwargs, 0.5),
                                                DatasetSpec(train_spec.name, train_spec.kwargs, 0.5)),
                           batch_size=4, crop=(96, 192), steps=args.steps, ema_every=DEFAULT_K,
                           save_every=args.steps, log_every=10, teacher_input=args.teacher_input)
    wanted = None if not args.rows else {r.strip() for r in args.rows.split(";") if r.strip()}
    unknown = sorted((wanted or set()) - {name for name, _, _ in ROWS})
    if unknown:
        sys.exit(f"ablation: unknown row(s) {unknown}; rows: {'; '.join(name for name, _, _ in ROWS)}")
    t0 = time.time()
    results, not_run = {}, []
    for name, table, over in ROWS:
        if wanted and name not in wanted:
            continue
        if over is None:
            results[name] = {"table": table, "runs": [_score(load_checkpoint(init, model=args.model), evals)],
                             "seconds": 0.0}
            continue
        k = over.get("ema_every", DEFAULT_K)
        if isinstance(k, int) and k > args.steps:
            not_run.append(f"{name}: with {args.steps} steps the teacher would never update, which is the "
                           "K = never row; not run separately")
            continue
        runs, t_row = [], time.time()
        for seed in range(args.seeds):
            if (time.time() - t0) / 60 > args.budget_min:
                break
            cfg = replace(base, {**over, "seed": seed})
            paths = selftrain(cfg, Path(args.work) / f"{name.replace(' ', '_').replace(',', '')}_s{seed}",
                              progress=False, tensorboard=False)
            runs.append(_score(load_checkpoint(paths["student"]), evals))
            print(f"{name} seed {seed}: {runs[-1]}  ({time.time() - t0:.0f} s)", flush=True)
        if len(runs) < args.seeds:
            not_run.append(f"{name} ({len(runs)} of {args.seeds} seeds fitted the budget)" if runs else name)
            if not runs:
                continue
        results[name] = {"table": table, "runs": runs, "seconds": time.time() - t_row,
                         "config": {k: v for k, v in to_dict(cfg).items() if k in ("filters", "ema_every", "ema_decay")}}
    elapsed = time.time() - t0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).with_suffix(".json").write_text(json.dumps({"results": results, "not_run": not_run,
                                                               "args": vars(args)}, indent=2))
    Path(args.out).write_text(render(results, not_run, args, elapsed, git_commit()))
    print(f"wrote {args.out} ({elapsed / 60:.1f} min)")


def _cell(vals: list[float]) -> str:
    if len(vals) == 1:
        return f"{vals[0]:.2f}"
    return f"{statistics.mean(vals):.2f} ± {statistics.stdev(vals):.2f}"


def render(results: dict, not_run: list[str], args, elapsed: float, commit: str) -> str:
    lines = ["# Ablations at small scale (paper Tables 1-3)", "",
             f"Command: `python benchmarks/ablation.py --threads {args.threads} --seeds {args.seeds} "
             f"--steps {args.steps} --budget-min {args.budget_min:g} --target {args.target}`  ",
             f"Commit: `{commit}`; runtime {elapsed / 60:.1f} min on {args.threads} CPU thread(s); start: `{args.checkpoint or args.model + '-synth'}`.  ",
             f"Each self-training row: {args.steps} steps, batch 4 crops of 96x192, lr 1e-4 one-cycle, "
             f"EMA lambda 0.99, K = {DEFAULT_K} unless the row says otherwise, scales 1.5/1/0.75, teacher on "
             f"the {'crops' if args.teacher_input == 'crop' else 'full images'}; unlabelled "
             f"data = Motorcycle (half size) crops + 48 synthetic `{args.target}` pairs (160x320), half of "
             "each batch from each. Evaluation: the final student (no checkpoint selection) on 12 held-out "
             "synthetic target pairs and on Motorcycle at 250x370 (GT for evaluation only).",
             "Cells: mean ± sample standard deviation over seeds (seed = crops, augmentation and sampling; "
             "the pretrained start is shared). A difference smaller than the spread is no difference.", ""]
    for table, title in (("1", "Table 1: filtering"), ("2", "Table 2: which filter (soft weights)"),
                         ("3", "Table 3: EMA interval K")):
        lines += [f"## {title}", "", "| row | seeds | synthetic EPE | synthetic bad-2 % | Motorcycle EPE | "
                  "Motorcycle bad-2 % | Motorcycle D1 % |", "|---|---|---|---|---|---|---|"]
        for name, r in results.items():
            if table not in r["table"].split(","):
                continue
            label = f"{name} (K = {DEFAULT_K})" if table == "3" and name.startswith("ST, soft") else name
            col = lambda d, k: _cell([run[d][k] for run in r["runs"]])  # noqa: E731
            lines.append(f"| {label} | {len(r['runs'])} | {col('synthetic_target', 'epe')} | "
                         f"{col('synthetic_target', 'bad2')} | {col('motorcycle', 'epe')} | "
                         f"{col('motorcycle', 'bad2')} | {col('motorcycle', 'd1')} |")
        lines.append("")
        if table == "1" and "baseline" in results:
            lines += ["The baseline has no spread: it is one deterministic evaluation of the shared start.", ""]
    if not_run:
        lines += ["## Not run", ""] + [f"- {n}" for n in not_run] + [""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
