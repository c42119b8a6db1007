"""CPU speed of an exported graph: PyTorch eager vs TorchScript vs onnxruntime (fp32, int8).

    python benchmarks/export_speed.py [-c raft_stereo_tiny-synth] [--size 256x512] [--iters N]
        [--threads 2] [--reps 10] [--accuracy] [--json FILE]

Speed: one pair of ``--size`` (a rendered synthetic pair), the same weights and iterations in
every runner, all in this process; each repetition times every runner once, in an order that
rotates from repetition to repetition, so that a busy machine slows all of them alike. Reported:
median seconds per pair and the ratio to eager (< 1 is faster).

* ``eager``: ``model(left, right, iters=N)`` under ``torch.no_grad()``, the Python API (it returns
  every iteration's full-resolution disparity, so it upsamples every iteration);
* ``torchscript``: the frozen ``cststereo export --format torchscript`` module (torch.jit);
* ``onnxruntime``: ``cststereo export --format onnx`` run by onnxruntime's CPU provider;
* ``onnxruntime-int8``: the same graph after ``--quantize int8`` (dynamic int8 weights).
The exported graphs compute only what their outputs need (the last upsampling).

``--accuracy``: EPE (mean over images, valid pixels) of eager, onnxruntime and onnxruntime-int8
on the synthetic test set (``source``, 32 pairs of 128x256, seed 999: the shipped model's held-out
set) and on Motorcycle at half size (250x370), each exported at that size; with the mean and
largest |disparity - eager| of each.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import git_commit  # noqa: E402

from cststereo.engine.export import ExportedModel, InferenceGraph, export_graph, parse_size, time_call  # noqa: E402
from cststereo.models import load_checkpoint  # noqa: E402

RUNNERS = ("eager", "torchscript", "onnxruntime", "onnxruntime-int8")


def export_all(model, size, iters, out_dir: Path, threads: int, formats=RUNNERS[1:]) -> dict:
    """runner name -> callable(left, right) -> disp ndarray B,1,H,W."""
    graph = InferenceGraph(model, *size, iters=iters)
    how = {"torchscript": ("torchscript", "none", "pt"), "onnxruntime": ("onnx", "none", "onnx"),
           "onnxruntime-int8": ("onnx", "int8", "int8.onnx")}
    runners = {}

    def eager(left, right):
        with torch.no_grad():
            return model(torch.from_numpy(left), torch.from_numpy(right), iters=iters).disp.numpy()

    runners["eager"] = eager
    for name in formats:
        fmt, quant, suffix = how[name]
        path = out_dir / f"{size[0]}x{size[1]}.{suffix}"
        export_graph(graph, path, fmt, quantize=quant)
        exported = ExportedModel(path, threads=threads)
        runners[name] = lambda left, right, e=exported: e(left, right)["disp"]
        runners[name].file_mib = path.stat().st_size / 2**20
    return runners


def speed(model, size, iters, reps, threads, out_dir) -> dict:
    from cststereo.data.synthetic import SyntheticStereo

    s = SyntheticStereo("source", n=1, size=size, seed=1)[0]
    left, right = s.left[None].numpy(), s.right[None].numpy()
    runners = export_all(model, size, iters, out_dir, threads)
    times = {k: [] for k in runners}
    for fn in runners.values():
        fn(left, right)  # warm-up
    names = list(runners)
    for rep in range(reps):
        for name in names[rep % len(names):] + names[:rep % len(names)]:
            times[name] += time_call(runners[name], (left, right), 1)
    med = {k: statistics.median(v) for k, v in times.items()}
    return {k: {"median_s": med[k], "ratio_to_eager": med[k] / med["eager"],
                "file_mib": getattr(runners[k], "file_mib", None)} for k in names}


def accuracy(model, iters, threads, out_dir) -> dict:
    from cststereo.data.registry import build_dataset
    from cststereo.metrics import disparity_metrics

    sets = {"synthetic source test, 32 pairs": build_dataset("synthetic", preset="source", n=32,
                                                                  size=(128, 256), seed=999),
            "Motorcycle, half size": build_dataset("motorcycle", scale=0.5)}
    result = {}
    for label, ds in sets.items():
        samples = list(ds)
        size = tuple(samples[0].left.shape[-2:])
        runners = export_all(model, size, iters, out_dir, threads, formats=("onnxruntime", "onnxruntime-int8"))
        epe = {k: [] for k in runners}
        dev = {k: [] for k in runners}
        for s in samples:
            left, right = s.left[None].numpy(), s.right[None].numpy()
            gt, valid = s.disp[0].numpy(), s.valid[0].numpy()
            ref = None
            for name, fn in runners.items():
                d = fn(left, right)[0, 0]
                ref = d if ref is None else ref
                epe[name].append(disparity_metrics(d, gt, valid)["epe"])
                dev[name].append(np.abs(d - ref))
        result[label] = {"size": list(size), "images": len(samples), **{
            name: {"epe": float(np.mean(epe[name])), "mean_abs_diff_to_eager": float(np.mean(np.concatenate(
                [x.ravel() for x in dev[name]]))), "max_abs_diff_to_eager": float(max(x.max() for x in dev[name]))}
            for name in runners}}
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], allow_abbrev=False)
    p.add_argument("-c", "--checkpoint", default="raft_stereo_tiny-synth")
    p.add_argument("--size", default="256x512", help="HxW of the timed pair")
    p.add_argument("--iters", type=int, default=None, help="update iterations (default: the model's eval count)")
    p.add_argument("--threads", type=int, default=2, help="torch and onnxruntime intra-op threads")
    p.add_argument("--reps", type=int, default=10)
    p.add_argument("--accuracy", action="store_true", help="also EPE on the synthetic test set and Motorcycle")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = load_checkpoint(args.checkpoint)
    iters = args.iters or model.eval_iters
    size = parse_size(args.size)
    out = {"checkpoint": args.checkpoint, "model": model.name, "iters": iters, "size": list(size),
           "threads": args.threads, "reps": args.reps, "commit": git_commit(), "torch": torch.__version__}
    with tempfile.TemporaryDirectory() as tmp:
        out["speed"] = speed(model, size, iters, args.reps, args.threads, Path(tmp))
        print(f"{model.name}, {iters} iterations, one {size[0]}x{size[1]} (HxW) pair, {args.threads} thread(s), "
              f"median of {args.reps} interleaved repetitions")
        print("| runner | s per pair | ratio to eager | file MiB |\n|---|---|---|---|")
        for name, r in out["speed"].items():
            mib = f"{r['file_mib']:.1f}" if r["file_mib"] else "-"
            print(f"| {name} | {r['median_s']:.3f} | {r['ratio_to_eager']:.2f} | {mib} |")
        if args.accuracy:
            out["accuracy"] = accuracy(model, iters, args.threads, Path(tmp))
            print("\n| data | runner | EPE px | mean / max abs diff to eager px |\n|---|---|---|---|")
            for label, rows in out["accuracy"].items():
                for name in ("eager", "onnxruntime", "onnxruntime-int8"):
                    r = rows[name]
                    print(f"| {label} ({rows['size'][0]}x{rows['size'][1]}) | {name} | {r['epe']:.3f} | "
                          f"{r['mean_abs_diff_to_eager']:.2g} / {r['max_abs_diff_to_eager']:.2g} |")
    try:
        import onnxruntime

        out["onnxruntime"] = onnxruntime.__version__
    except ImportError:  # pragma: no cover
        pass
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
