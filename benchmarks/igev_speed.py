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
last iteration only and skips the init-disparity upsampling; ours ``upsample_iters=1``, the same
work, and as a third figure ours with every iteration upsampled, ``disp_iters`` complete) and
``train`` (forward + backward of an L1 loss over every iteration and the initial disparity).
Prints medians and the ratio ours/theirs (< 1: ours is faster); peak memory of one call of each
(model, phase) is measured in a fresh subprocess (``_common.peak_growth_mib``; ``--no-memory``
skips it).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_clock_argument, now, ours_theirs_line, peak_growth_mib, set_clock  # noqa: E402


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
            t0 = now()
            fns[k]()
            times[k].append(now() - t0)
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


def build_authors_pair(family: str, path: str):
    """(theirs, ours) at the authors' defaults (max_disp 192) with the same seeded weights."""
    import make_igev_fixture as fx

    from cststereo.models import create_model
    from cststereo.models.checkpoint import seeded_tensor

    igev, _ = fx.import_authors(Path(path))
    args = argparse.Namespace(**{**fx.AUTHORS_DEFAULTS, "max_disp": 192})
    theirs = igev.IGEVStereo(args)
    sd = {k: seeded_tensor(k, tuple(v.shape), v.dtype) for k, v in theirs.state_dict().items()}
    theirs.load_state_dict(sd)
    ours = create_model({"igev": "igev_stereo", "selective": "selective_igev"}[family])
    ours.load_state_dict(sd)
    return theirs, ours


def authors_inputs(size: str):
    h, w = (int(v) for v in size.lower().split("x"))
    torch.manual_seed(0)
    left = torch.rand(1, 3, h, w) * 255
    return left, torch.roll(left, -8, dims=3), torch.full((1, 1, h, w), 8.0)


def authors_steps(theirs, ours, left, right, target, iters: int) -> dict:
    """name -> one call. forward: theirs test_mode (last iteration upsampled, no init-disparity
    upsampling), ours upsample_iters=1 (the same work) and ours with every iteration upsampled."""

    def fwd_theirs():
        with torch.no_grad():
            theirs.eval()(left, right, iters=iters, test_mode=True)

    def fwd_ours(keep=1):
        with torch.no_grad():
            ours.eval()(left, right, iters=iters, upsample_iters=keep)

    def train_theirs():
        theirs.train().zero_grad(set_to_none=True)
        init, preds = theirs(left, right, iters=iters)
        (sum((p - target).abs().mean() for p in preds)
         + torch.nn.functional.smooth_l1_loss(init, target)).backward()

    def train_ours():
        ours.train().zero_grad(set_to_none=True)
        _loss(ours(left, right, iters=iters), target).backward()

    return {"forward": {"theirs": fwd_theirs, "ours": fwd_ours, "ours_all_iters": lambda: fwd_ours(None)},
            "train": {"theirs": train_theirs, "ours": train_ours}}


def authors_child(opts) -> None:
    """Subprocess mode: the peak RSS growth of one call of one (model, phase), MiB, as JSON."""
    path = opts.igev if opts.family == "igev" else opts.selective
    theirs, ours = build_authors_pair(opts.family, path)
    fn = authors_steps(theirs, ours, *authors_inputs(opts.size), opts.iters)[opts.phase][opts.child]
    print(json.dumps({"peak_growth_mib": peak_growth_mib(fn)}))


def authors_peak(opts, family: str, phase: str, which: str) -> float:
    cmd = [sys.executable, __file__, "authors", "--igev", str(opts.igev), "--selective", str(opts.selective),
           "--size", opts.size, "--iters", str(opts.iters), "--threads", str(opts.threads),
           "--family", family, "--phase", phase, "--child", which]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])["peak_growth_mib"]


def run_authors(opts) -> None:
    left, right, target = authors_inputs(opts.size)
    print(f"authors' defaults (max_disp 192), 1x{opts.size}, {opts.iters} iterations, {opts.threads} thread(s), "
          f"{opts.reps} interleaved reps, clock {opts.clock}, torch {torch.__version__}")
    for family, path in (("igev", opts.igev), ("selective", opts.selective)):
        theirs, ours = build_authors_pair(family, path)
        with torch.no_grad():
            a = theirs.eval()(left, right, iters=opts.iters, test_mode=True)
            b = ours.eval()(left, right, iters=opts.iters, upsample_iters=1).disp
        print(f"{family}: same weights and input, max |ours - theirs| = {float((a - b).abs().max()):.2e} px")
        for phase, fns in authors_steps(theirs, ours, left, right, target, opts.iters).items():
            t = interleaved(fns, opts.reps)
            med = {k: statistics.median(v) for k, v in t.items()}
            mem = None if opts.no_memory else {k: authors_peak(opts, family, phase, k) for k in ("ours", "theirs")}
            line = ours_theirs_line(f"{family:9s} {phase:7s}", med, mem)
            print(line, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mode", choices=["tiny", "authors"])
    parser.add_argument("--igev", default=None, help="the authors' IGEV-Stereo folder (authors mode)")
    parser.add_argument("--selective", default=None, help="the authors' Selective-IGEV folder (authors mode)")
    parser.add_argument("--size", default="128x256")
    parser.add_argument("--iters", type=int, default=4)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--no-memory", action="store_true", help="authors mode: skip the peak-memory subprocesses")
    parser.add_argument("--family", choices=["igev", "selective"], help=argparse.SUPPRESS)
    parser.add_argument("--phase", choices=["forward", "train"], help=argparse.SUPPRESS)
    parser.add_argument("--child", choices=["ours", "ours_all_iters", "theirs"], help=argparse.SUPPRESS)
    add_clock_argument(parser)
    opts = parser.parse_args(argv)
    set_clock(opts.clock)
    torch.set_num_threads(opts.threads)
    if opts.child:
        authors_child(opts)
    elif opts.mode == "tiny":
        run_tiny(opts)
    else:
        if not (opts.igev and opts.selective):
            parser.error("authors mode needs --igev and --selective")
        run_authors(opts)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
