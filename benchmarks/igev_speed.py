"""CPU speed of our IGEV-Stereo / Selective-IGEV: the tiny presets against raft_stereo_tiny, and
the full models against the authors' implementation.

    python benchmarks/igev_speed.py tiny [--threads 2] [--reps 3]
    python benchmarks/igev_speed.py authors --igev PATH/IGEV-Stereo --selective PATH/Selective-IGEV
        [--size 128x256] [--iters 4] [--threads 2] [--reps 3]

``tiny``: one training step (train mode, forward + backward of the sequence loss, plus IGEV's
init-disparity loss) of a batch of 4 random 96x192 crops with 8 iterations, for
raft_stereo_tiny, igev_stereo_tiny and selective_igev_tiny, timed in interleaved repetitions.

``authors``: the same configuration (authors' defaults, max_disp 192), input and weights
(``seeded_tensor`` of every key, loaded into ours from their state dict) for both; their code is
imported from the given folders at run time (see tools/make_igev_fixture.py for the timm 0.5.4
requirement). Phases: ``forward`` (eval, no grad; theirs ``test_mode=True``, which upsamples the
last iteration only, ours upsamples every iteration since ``disp_iters`` is part of our output)
and ``train`` (forward + backward of an L1 loss over every iteration and the initial disparity).
Prints medians and the ratio ours/theirs (< 1: ours is faster). Peak memory is not measured here.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))


def _loss(out, target):
    loss = sum((d - target).abs().mean() for d in out.disp_iters)
    if "init_disp_up" in out.aux:
        loss = loss + torch.nn.functional.smooth_l1_loss(out.aux["init_disp_up"], target)
    return loss


def interleaved(fns: dict, reps: int) -> dict[str, list[float]]:
    times = {k: [] for k in fns}
    for fn in fns.values():  # warm-up
        fn()
    for r in range(reps):
        order = list(fns) if r % 2 == 0 else list(fns)[::-1]
        for k in order:
            t0 = time.perf_counter()
            fns[k]()
            times[k].append(time.perf_counter() - t0)
    return times


def run_tiny(opts) -> None:
    from cststereo.models import create_model

    torch.manual_seed(0)
    left = torch.rand(4, 3, 96, 192) * 255
    right = torch.roll(left, -6, dims=3)
    target = torch.full((4, 1, 96, 192), 6.0)
    fns = {}
    for name in ("raft_stereo_tiny", "igev_stereo_tiny", "selective_igev_tiny"):
        model = create_model(name).train()

        def step(model=model):
            model.zero_grad(set_to_none=True)
            _loss(model(left, right, iters=8), target).backward()

        fns[name] = step
    times = interleaved(fns, opts.reps)
    base = statistics.median(times["raft_stereo_tiny"])
    print(f"train step, batch 4 of 96x192, 8 iterations, {opts.threads} threads, median of {opts.reps}:")
    for name, t in times.items():
        print(f"  {name:22s} {statistics.median(t):7.2f} s   x{statistics.median(t) / base:.2f} of raft_stereo_tiny")


def run_authors(opts) -> None:
    import make_igev_fixture as fx

    from cststereo.models import create_model
    from cststereo.models.checkpoint import seeded_tensor

    h, w = (int(v) for v in opts.size.lower().split("x"))
    torch.manual_seed(0)
    left = torch.rand(1, 3, h, w) * 255
    right = torch.roll(left, -8, dims=3)
    target = torch.full((1, 1, h, w), 8.0)
    for family, path, ours_name in (("igev", opts.igev, "igev_stereo"), ("selective", opts.selective,
                                                                          "selective_igev")):
        igev, _ = fx.import_authors(Path(path))
        args = argparse.Namespace(**{**fx.AUTHORS_DEFAULTS, "max_disp": 192})
        theirs = igev.IGEVStereo(args)
        sd = {k: seeded_tensor(k, tuple(v.shape), v.dtype) for k, v in theirs.state_dict().items()}
        theirs.load_state_dict(sd)
        ours = create_model(ours_name)
        ours.load_state_dict(sd)

        def fwd_theirs():
            with torch.no_grad():
                theirs.eval()(left, right, iters=opts.iters, test_mode=True)

        def fwd_ours():
            with torch.no_grad():
                ours.eval()(left, right, iters=opts.iters)

        def train_theirs():
            theirs.train().zero_grad(set_to_none=True)
            init, preds = theirs(left, right, iters=opts.iters)
            (sum((p - target).abs().mean() for p in preds)
             + torch.nn.functional.smooth_l1_loss(init, target)).backward()

        def train_ours():
            ours.train().zero_grad(set_to_none=True)
            _loss(ours(left, right, iters=opts.iters), target).backward()

        for phase, fns in (("forward", {"theirs": fwd_theirs, "ours": fwd_ours}),
                           ("train", {"theirs": train_theirs, "ours": train_ours})):
            t = interleaved(fns, opts.reps)
            a, b = statistics.median(t["theirs"]), statistics.median(t["ours"])
            print(f"{family:9s} {phase:7s} {h}x{w}, {opts.iters} iterations: theirs {a:6.2f} s, ours {b:6.2f} s, "
                  f"ratio ours/theirs {b / a:.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mode", choices=["tiny", "authors"])
    parser.add_argument("--igev", default=None, help="the authors' IGEV-Stereo folder (authors mode)")
    parser.add_argument("--selective", default=None, help="the authors' Selective-IGEV folder (authors mode)")
    parser.add_argument("--size", default="128x256")
    parser.add_argument("--iters", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reps", type=int, default=3)
    opts = parser.parse_args(argv)
    torch.set_num_threads(opts.threads)
    if opts.mode == "tiny":
        run_tiny(opts)
    else:
        if not (opts.igev and opts.selective):
            parser.error("authors mode needs --igev and --selective")
        run_authors(opts)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
