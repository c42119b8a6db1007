"""Turn a finished ``tiny-synth`` training run into the checkpoint shipped inside the package.

    cststereo train --preset tiny-synth --out runs/tiny-synth --threads 2
    python tools/ship_model.py runs/tiny-synth

Picks the EMA weights or the last weights, whichever has the lower EPE on the run's own
validation set (synthetic SOURCE domain; no target data is used to choose; ``--select ema|last``
takes the one named instead, for a choice made elsewhere, e.g. on the real ``train`` split, said
with ``--select-note``, never on the data it is reported on), stores them as
float16 (half the size; loading casts back to float32), and records in the metadata the training
config, steps, seed, git commit, the selection and, for reference only, the metrics on the
synthetic source/target test sets and on Motorcycle at half size.
"""
from __future__ import annotations

import argparse
import copy
import json
import subprocess
from pathlib import Path

import torch


def pick_weights(run: Path, select: str = "val", note: str | None = None) -> tuple[Path, dict[str, float]]:
    """The weights to ship from a run directory and the validation EPE of each candidate.

    ``val``: of ``ema.safetensors`` and ``last.safetensors``, the lower EPE recorded by the run's
    validation; ``ema`` / ``last``: that file, which must exist, with ``note`` saying why."""
    from cststereo.models import read_checkpoint_metadata

    cands = [p for p in (run / "ema.safetensors", run / "last.safetensors") if p.exists()]
    if not cands:
        raise ValueError(f"{run} holds neither ema.safetensors nor last.safetensors: is it a training run?")
    val = {p.name: read_checkpoint_metadata(p)["metrics"].get("epe", float("inf")) for p in cands}
    if select == "val":
        return min(cands, key=lambda p: val[p.name]), val
    if select not in ("ema", "last"):
        raise ValueError(f"select must be val, ema or last, not {select!r}")
    best = run / f"{select}.safetensors"
    if best not in cands:
        raise ValueError(f"--select {select}: {best} does not exist")
    if not note:
        raise ValueError("--select ema|last needs --select-note saying how that choice was made")
    return best, val


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", help="training run directory (with last.safetensors, ema.safetensors, log.jsonl)")
    ap.add_argument("--name", default="raft_stereo_tiny-synth")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None, help="write here instead of into the package's assets")
    ap.add_argument("--real", default=None,
                    help="folder with splits.json (e.g. ../shared/data/real): also record the metrics on its "
                         "train and test splits at half and stored size (reference only)")
    ap.add_argument("--select", choices=("val", "ema", "last"), default="val",
                    help="val (default): the lower synthetic validation EPE; ema / last: those weights")
    ap.add_argument("--select-note", default=None,
                    help="with --select ema|last: how that choice was made (stored in the metadata)")
    ap.add_argument("--reproduce", default=None, help="the commands that reproduce the run (stored in the metadata)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from cststereo.data.registry import build_dataset
    from cststereo.engine.evaluate import evaluate
    from cststereo.models import load_checkpoint, read_checkpoint_metadata, save_checkpoint

    run = Path(args.run)
    try:
        best, val = pick_weights(run, args.select, args.select_note)
    except ValueError as e:
        ap.error(str(e))
    meta = read_checkpoint_metadata(best)
    model = load_checkpoint(best).half().float()  # evaluate exactly the float16 weights that ship
    sets = {
        "synthetic_source_test": build_dataset("synthetic", preset="source", n=32, size=(128, 256), seed=999),
        "synthetic_target_real_test": build_dataset("synthetic", preset="target_real", n=16, size=(160, 320), seed=5000),
        "motorcycle_half": build_dataset("motorcycle", scale=0.5),
    }
    if args.real:
        for split in ("train", "test"):
            for tag, scale in (("half", 0.5), ("stored", 1.0)):
                sets[f"real_{split}_{tag}"] = build_dataset("folder", root=args.real, split=split, scale=scale)
    metrics = {}
    for key, ds in sets.items():
        t = evaluate(model, ds, benchmark=None, progress=False)["tables"]["all"]
        metrics[key] = {k: round(float(t[k]), 4) for k in ("epe", "d1", "bad1", "bad2", "bad3", "bad4", "rmse")}
        print(key, metrics[key])
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except Exception:
        commit = "unknown"
    half = copy.deepcopy(model).half()  # lossless: the weights are float16 values already
    half.name, half.config = model.name, model.config
    extra = {
        "train_config": meta["extra"].get("train_config"),
        "selected": best.name, "validation_epe": val, "stored_dtype": "float16",
        "commit": commit, "seed": meta["extra"].get("train_config", {}).get("seed"),
        "reproduce": args.reproduce or (f"cststereo train --preset tiny-synth --out {run} --threads 2 && "
                                        f"python tools/ship_model.py {run}"),
        "metrics_note": ("reference only: synthetic source val chose the weights; target/Motorcycle GT never used"
                         if args.select == "val" else f"reference only; the weights were chosen by: {args.select_note}"),
    }
    out = (Path(args.out) if args.out else
           Path(__file__).resolve().parents[1] / "src" / "cststereo" / "assets" / f"{args.name}.safetensors")
    save_checkpoint(out, half, step=meta["step"], metrics=metrics, extra=extra)
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB) from {best.name} at step {meta['step']}")
    print(json.dumps(val))


if __name__ == "__main__":
    main()
