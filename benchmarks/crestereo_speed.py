"""CPU speed of our CREStereo against the PyTorch port, and of a crestereo_tiny train step.

    python benchmarks/crestereo_speed.py --ref PATH_TO_CREStereo-Pytorch [--size HxW] [--batch B]
        [--iters N] [--threads 2] [--reps 5] [--protocol two_pass|single]
    python benchmarks/crestereo_speed.py --tiny-train [--threads 2] [--reps 5]

Port comparison: both models have the full configuration, the same input and weights (ours is
loaded from the port's state dict written as a plain .pth, through ``load_checkpoint``). The
port's code is imported from ``--ref`` at run time. Phases, timed in interleaved repetitions
(order alternating) in this process:

* ``forward``: eval mode, no grad, the chosen protocol (two_pass: the port called twice as its
  ``test_model.inference`` does; our model does both passes in one call). Both return every
  prediction at full resolution (the port always does unless constructed with test_mode).
* ``train``: train mode, the single call, forward + backward of an L1 loss over every prediction.

``--tiny-train``: one optimiser-free train step (forward + backward of the sequence loss over
every prediction, batch 4, crops 96x192 by default) of crestereo_tiny next to raft_stereo_tiny,
each with its preset ``train_iters``. Prints medians and ratios (< 1: the first is faster).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn


def import_port(ref: Path):
    sys.path.insert(0, str(ref))
    warnings.filterwarnings("ignore")
    from nets.crestereo import CREStereo

    return CREStereo


def build_pair(ref: Path, seed: int = 0):
    """(theirs, ours) with identical weights, ours loaded from the port's plain state dict."""
    from cststereo.models import load_checkpoint

    CREStereo = import_port(ref)
    torch.manual_seed(seed)
    theirs = CREStereo(max_disp=256, mixed_precision=False, test_mode=False)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "crestereo_port.pth")
        torch.save(theirs.state_dict(), path)
        ours = load_checkpoint(path, model="crestereo")
    return theirs, ours


def make_inputs(batch: int, h: int, w: int):
    g = torch.Generator().manual_seed(1)
    left = torch.rand(batch, 3, h, w, generator=g) * 255
    return left, torch.roll(left, shifts=-4, dims=3), torch.rand(batch, 1, h, w, generator=g) * 10


def _half(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=(x.shape[2] // 2, x.shape[3] // 2), mode="bilinear", align_corners=True)


def port_step(model: nn.Module, phase: str, protocol: str, left, right, target, iters: int) -> None:
    l_bgr, r_bgr = left.flip(1), right.flip(1)
    if phase == "forward":
        model.eval()
        with torch.no_grad():
            init = None
            if protocol == "two_pass":
                init = model(_half(l_bgr), _half(r_bgr), flow_init=None, iters=iters)[-1]
            model(l_bgr, r_bgr, flow_init=init, iters=iters)
        return
    model.train()
    preds = model(l_bgr, r_bgr, flow_init=None, iters=iters)
    sum((p[:, :1] - target).abs().mean() for p in preds).backward()
    model.zero_grad(set_to_none=True)


def our_step(model: nn.Module, phase: str, protocol: str, left, right, target, iters: int) -> None:
    if phase == "forward":
        model.eval()
        model.protocol = protocol
        with torch.no_grad():
            model(left, right, iters=iters)
        return
    model.train()
    out = model(left, right, iters=iters)
    sum((d - target).abs().mean() for d in out.disp_iters).backward()
    model.zero_grad(set_to_none=True)


def timed(reps: int, pairs) -> dict[str, list[float]]:
    """Interleaved repetitions of each (label, callable) in ``pairs``, order alternating."""
    times: dict[str, list[float]] = {label: [] for label, _ in pairs}
    for _, f in pairs:  # warm-up
        f()
    for r in range(reps):
        for label, f in (pairs if r % 2 == 0 else pairs[::-1]):
            t0 = time.perf_counter()
            f()
            times[label].append(time.perf_counter() - t0)
    return times


def tiny_train(reps: int, batch: int, size: tuple[int, int]) -> dict:
    from cststereo.losses import sequence_loss
    from cststereo.models import create_model

    torch.manual_seed(0)
    left, right, target = make_inputs(batch, *size)
    valid = torch.ones_like(target, dtype=torch.bool)
    models = {n: create_model(n).train() for n in ("crestereo_tiny", "raft_stereo_tiny")}

    def step(model):
        def run():
            out = model(left, right)
            loss, _ = sequence_loss(out.disp_iters, target, valid)
            loss.backward()
            model.zero_grad(set_to_none=True)
        return run

    times = timed(reps, [(n, step(m)) for n, m in models.items()])
    med = {n: statistics.median(v) for n, v in times.items()}
    return {"batch": batch, "size": list(size), "train_iters": {n: m.train_iters for n, m in models.items()},
            "predictions": {n: m.num_predictions(m.train_iters) for n, m in models.items()},
            "params": {n: m.num_parameters() for n, m in models.items()},
            "median_s": med,
            "ratio_crestereo_tiny_over_raft_stereo_tiny": med["crestereo_tiny"] / med["raft_stereo_tiny"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--ref", type=Path, default=None, help="CREStereo-Pytorch checkout (holds nets/)")
    p.add_argument("--tiny-train", action="store_true", help="time crestereo_tiny vs raft_stereo_tiny train steps")
    p.add_argument("--size", default=None, help="HxW (default 256x384; --tiny-train 96x192)")
    p.add_argument("--batch", type=int, default=None, help="batch (default 1; --tiny-train 4)")
    p.add_argument("--iters", type=int, default=10, help="iterations per call (default 10)")
    p.add_argument("--protocol", choices=["two_pass", "single"], default="two_pass")
    p.add_argument("--phases", default="forward,train")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--reps", type=int, default=5)
    opts = p.parse_args(argv)
    torch.set_num_threads(opts.threads)
    if opts.tiny_train:
        h, w = (int(v) for v in (opts.size or "96x192").split("x"))
        print(json.dumps(tiny_train(opts.reps, opts.batch or 4, (h, w)), indent=1))
        return 0
    if opts.ref is None:
        p.error("--ref is needed for the comparison with the port (or use --tiny-train)")
    h, w = (int(v) for v in (opts.size or "256x384").split("x"))
    theirs, ours = build_pair(opts.ref)
    left, right, target = make_inputs(opts.batch or 1, h, w)
    result = {"size": [h, w], "batch": opts.batch or 1, "iters": opts.iters, "protocol": opts.protocol,
              "threads": opts.threads, "reps": opts.reps, "phases": {}}
    for phase in opts.phases.split(","):
        times = timed(opts.reps, [
            ("theirs", lambda: port_step(theirs, phase, opts.protocol, left, right, target, opts.iters)),
            ("ours", lambda: our_step(ours, phase, opts.protocol, left, right, target, opts.iters))])
        med = {k: statistics.median(v) for k, v in times.items()}
        result["phases"][phase] = {"median_s": med, "ratio_ours_over_theirs": med["ours"] / med["theirs"]}
        print(f"{phase}: theirs {med['theirs']:.3f} s, ours {med['ours']:.3f} s, "
              f"ratio {med['ours'] / med['theirs']:.3f}", flush=True)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
