"""CPU speed and memory of our RAFT-Stereo against the authors' implementation.

    python benchmarks/raft_speed.py --ref PATH_TO_AUTHORS_CHECKOUT [--config tiny|realtime|default]
        [--size HxW] [--batch B] [--iters N] [--threads 2] [--reps 5] [--corr reg|alt]

Both models have the same configuration, input and weights (ours is loaded from theirs through
``load_checkpoint``'s key-mapping path). Their code is imported from ``--ref`` at run time. For
``tiny`` (method.md section 11) their classes are re-sized in place: their MultiBasicEncoder's
layers are rebuilt with their own ``_make_layer``/``ResidualBlock`` at widths 24/32/48/64 and
their shared ``conv2`` with 128 outputs; nothing else changes.

Phases, timed in interleaved repetitions (order alternating) in this process:
* ``forward``: eval mode, no grad; theirs with ``test_mode=True`` (upsamples the last iteration
  only), ours with ``upsample_iters=1`` (the same work: only the final prediction upsampled) and,
  as a third row, ours with every iteration upsampled (``disp_iters`` complete, the default);
* ``train``: train mode, forward + backward of an L1 loss over every iteration's prediction.
Peak memory: each (model, phase) runs in a fresh subprocess: once model and inputs exist the peak
resident set size is reset (Linux /proc/self/clear_refs) and the peak of one step above the
resident size before it is reported (the memory the step itself takes from the system).
Prints medians, the ratio ours/theirs (< 1 means ours is faster) and the memory figures.

Opt-in levers for ours: ``--channels-last`` (weights and inputs in channels_last memory format;
within 1e-4 of the parity fixture, tests/test_models.py) and ``--compile`` (``torch.compile`` of
our model; the compile time of each phase is printed, it is paid once per input shape).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_clock_argument, now, ours_theirs_line, peak_growth_mib, set_clock  # noqa: E402

CONFIGS = {
    "default": ("raft_stereo", {}),
    "realtime": ("raft_stereo_realtime", dict(shared_backbone=True, n_downsample=3, n_gru_layers=2,
                                              slow_fast_gru=True)),
    "tiny": ("raft_stereo_tiny", dict(shared_backbone=True, n_downsample=3, n_gru_layers=2, hidden_dims=[48] * 3,
                                      corr_levels=3, corr_radius=4, context_norm="instance")),
}
AUTHORS_DEFAULTS = dict(hidden_dims=[128] * 3, corr_implementation="reg", shared_backbone=False, corr_levels=4,
                        corr_radius=4, n_downsample=2, context_norm="batch", slow_fast_gru=False, n_gru_layers=3,
                        mixed_precision=False)


def import_authors(ref: Path):
    try:
        import opt_einsum  # noqa: F401
    except ImportError:  # imported but unused by their update.py
        sys.modules["opt_einsum"] = types.SimpleNamespace(contract=torch.einsum)
    sys.path.insert(0, str(ref))
    import warnings

    warnings.filterwarnings("ignore")
    from core import extractor
    from core.raft_stereo import RAFTStereo

    return RAFTStereo, extractor


def resize_to_tiny(model: nn.Module, extractor, widths=(24, 32, 48, 64), hidden=48, feature_dim=128) -> None:
    """Rebuild their shared-backbone model's encoder at the tiny widths with their own classes."""
    w1, w2, w3, w4 = widths
    cnet = model.cnet
    cnet.conv1 = nn.Conv2d(3, w1, kernel_size=7, stride=2, padding=3)  # n_downsample 3
    cnet.norm1 = nn.InstanceNorm2d(w1)
    cnet.in_planes = w1
    cnet.layer1 = cnet._make_layer(w1, stride=1)
    cnet.layer2 = cnet._make_layer(w2, stride=2)
    cnet.layer3 = cnet._make_layer(w3, stride=2)
    cnet.layer4 = cnet._make_layer(w4, stride=2)
    cnet.layer5 = cnet._make_layer(w4, stride=2)
    head = lambda width: nn.Sequential(extractor.ResidualBlock(width, width, "instance", stride=1),  # noqa: E731
                                       nn.Conv2d(width, hidden, 3, padding=1))
    cnet.outputs08 = nn.ModuleList([head(w3) for _ in range(2)])
    cnet.outputs16 = nn.ModuleList([head(w4) for _ in range(2)])
    cnet.outputs32 = nn.ModuleList([nn.Conv2d(w4, hidden, 3, padding=1) for _ in range(2)])
    model.conv2 = nn.Sequential(extractor.ResidualBlock(w3, w3, "instance", stride=1),
                                nn.Conv2d(w3, feature_dim, 3, padding=1))


def build_pair(ref: Path, config: str, corr: str, seed: int = 0):
    """(theirs, ours) with identical weights; ours loaded from a module.-prefixed .pth of theirs."""
    from cststereo.models import load_checkpoint

    RAFTStereo, extractor = import_authors(ref)
    name, cfg = CONFIGS[config]
    torch.manual_seed(seed)
    theirs = RAFTStereo(types.SimpleNamespace(**{**AUTHORS_DEFAULTS, **cfg, "corr_implementation": corr}))
    if config == "tiny":
        resize_to_tiny(theirs, extractor)
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "theirs.pth")
        torch.save({"module." + k: v for k, v in theirs.state_dict().items()}, path)
        from cststereo.models import create_model

        ours = load_checkpoint(path, model=create_model(name, corr_implementation=corr))
    return theirs, ours


def make_inputs(batch: int, h: int, w: int):
    g = torch.Generator().manual_seed(1)
    left = torch.rand(batch, 3, h, w, generator=g) * 255
    right = torch.roll(left, shifts=-4, dims=3)
    target = torch.rand(batch, 1, h, w, generator=g) * 10
    return left, right, target


def step(which: str, model: nn.Module, phase: str, left, right, target, iters: int) -> None:
    """One forward (or forward + backward) of ``model`` (``which`` = ours | ours_all_iters |
    ours_eager | theirs)."""
    if phase == "forward":
        model.eval()
        with torch.no_grad():
            if which == "theirs":
                model(left, right, iters=iters, test_mode=True)
            else:
                model(left, right, iters=iters, upsample_iters=None if which == "ours_all_iters" else 1)
        return
    model.train()
    preds = model(left, right, iters=iters)
    preds = [-p for p in preds] if which == "theirs" else preds.disp_iters
    loss = sum((p - target).abs().mean() for p in preds)
    model.zero_grad(set_to_none=True)
    loss.backward()


def time_interleaved(models: dict, phase: str, inputs, iters: int, reps: int) -> dict[str, list[float]]:
    """inputs: (theirs' inputs, ours' inputs) (they differ in memory format with --channels-last)."""
    times = {k: [] for k in models}
    pick = lambda which: inputs[0] if which == "theirs" else inputs[1]  # noqa: E731
    for which, model in models.items():  # warm-up
        step(which, model, phase, *pick(which), iters)
    for rep in range(reps):
        order = list(models) if rep % 2 == 0 else list(models)[::-1]
        for which in order:
            t0 = now()
            step(which, models[which], phase, *pick(which), iters)
            times[which].append(now() - t0)
    return times


def child(opts) -> None:
    """Subprocess mode: one phase of one model; print the peak RSS growth over that phase, MiB
    (``_common.peak_growth_mib``: measured once the model and inputs exist)."""
    torch.set_num_threads(opts.threads)
    theirs, ours = build_pair(opts.ref, opts.config, opts.corr)
    model = ours if opts.child == "ours" else theirs
    h, w = opts.size
    inputs = make_inputs(opts.batch, h, w)
    growth = peak_growth_mib(lambda: step(opts.child, model, opts.phase, *inputs, opts.iters))
    print(json.dumps({"peak_growth_mib": growth}))


def peak_memory(opts, which: str, phase: str) -> float:
    cmd = [sys.executable, __file__, "--ref", str(opts.ref), "--config", opts.config, "--size",
           f"{opts.size[0]}x{opts.size[1]}", "--batch", str(opts.batch), "--iters", str(opts.iters), "--threads",
           str(opts.threads), "--corr", opts.corr, "--child", which, "--phase", phase]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])["peak_growth_mib"]


def parse_size(text: str) -> tuple[int, int]:
    h, w = text.lower().split("x")
    return int(h), int(w)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ref", type=Path, required=True, help="the authors' RAFT-Stereo checkout (holds core/)")
    parser.add_argument("--config", choices=sorted(CONFIGS), default="tiny")
    parser.add_argument("--size", type=parse_size, default=(96, 192), help="HxW, multiples of 32 (default 96x192)")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--iters", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--corr", choices=["reg", "alt"], default="reg")
    parser.add_argument("--no-memory", action="store_true", help="skip the peak-memory subprocesses")
    parser.add_argument("--channels-last", action="store_true", help="ours in channels_last memory format")
    parser.add_argument("--compile", action="store_true", help="torch.compile ours (compile time reported)")
    parser.add_argument("--child", choices=["ours", "theirs"], help=argparse.SUPPRESS)
    parser.add_argument("--phase", choices=["forward", "train"], help=argparse.SUPPRESS)
    add_clock_argument(parser)
    opts = parser.parse_args(argv)
    set_clock(opts.clock)
    if opts.child:
        child(opts)
        return 0
    torch.set_num_threads(opts.threads)
    theirs, ours = build_pair(opts.ref, opts.config, opts.corr)
    h, w = opts.size
    inputs = make_inputs(opts.batch, h, w)
    ours_inputs = inputs
    if opts.channels_last:
        ours = ours.to(memory_format=torch.channels_last)
        ours_inputs = tuple(t.contiguous(memory_format=torch.channels_last) for t in inputs)
    print(f"config {opts.config}, batch {opts.batch}, {h}x{w}, {opts.iters} iterations, corr {opts.corr}, "
          f"{opts.threads} thread(s), {opts.reps} interleaved reps, torch {torch.__version__}, "
          f"{ours.num_parameters() / 1e6:.2f} M parameters")
    theirs.eval(), ours.eval()
    with torch.no_grad():
        diff = (ours(*ours_inputs[:2], iters=opts.iters).disp
                + theirs(*inputs[:2], iters=opts.iters, test_mode=True)[1])
    print(f"same weights and input: max |disp ours - (-flow theirs)| = {float(diff.abs().max()):.2e} px"
          f"{' (channels_last)' if opts.channels_last else ''}")
    run_ours = ours
    if opts.compile:
        run_ours = torch.compile(ours)
    for phase in ("forward", "train"):
        if opts.compile:
            t0 = time.perf_counter()
            step("ours", run_ours, phase, *ours_inputs, opts.iters)
            print(f"{phase:8s} torch.compile: first call (compile + run) {time.perf_counter() - t0:.1f} s wall")
            if phase == "forward":
                with torch.no_grad():
                    a = run_ours(*ours_inputs[:2], iters=opts.iters, upsample_iters=1).disp
                    b = ours(*ours_inputs[:2], iters=opts.iters, upsample_iters=1).disp
                print(f"compiled vs eager: max |disp difference| = {float((a - b).abs().max()):.2e} px")
        models = {"ours": run_ours, "theirs": theirs}
        if phase == "forward":
            models["ours_all_iters"] = run_ours
        if opts.compile:  # the eager model in the same interleaved run: what compiling buys
            models["ours_eager"] = ours
        times = time_interleaved(models, phase, (inputs, ours_inputs), opts.iters, opts.reps)
        med = {k: statistics.median(v) for k, v in times.items()}
        mem = None if opts.no_memory else {k: peak_memory(opts, k, phase) for k in ("ours", "theirs")}
        line = ours_theirs_line(f"{phase:8s}", med, mem)
        if opts.compile:
            eager = med["ours_eager"]
            line += (f"  (ours eager {eager:.3f} s, ratio to theirs {eager / med['theirs']:.3f}; "
                     f"compiled / eager {med['ours'] / eager:.3f})")
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
