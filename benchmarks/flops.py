"""FLOP efficiency of a raft_stereo_tiny training step and of CST steps (issue 12).

Counts the floating-point operations of one step (forward + backward, the optimiser's update
excluded) with ``torch.utils.flop_counter.FlopCounterMode`` (it counts matrix products and
convolutions: everything else is memory-bound work it ignores), measures the machine's sustained
fp32 rate with a large matmul on the same threads (before and between the step timings), times
the steps in interleaved repetitions and prints achieved GFLOP/s and their share of the
sustained rate. Then profiles one training step (``torch.profiler``) and prints the share of
self CPU time of the counted operators against the rest, and the largest uncounted ones: they
explain a share below 100 %.

    python benchmarks/flops.py --threads 2 --reps 5

Same steps as ``benchmarks/selftrain_speed.py`` (batch 4 crops of 96x192, unlabelled images of
128x256, teacher at scales 1.5/1/0.75 with 12 iterations).
"""
from __future__ import annotations

import argparse
import statistics
import sys
from collections import defaultdict
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import add_clock_argument, git_commit, now, set_clock  # noqa: E402
from selftrain_speed import build_steps  # noqa: E402

# operators whose FLOPs FlopCounterMode counts: convolutions, matrix products and their backward
MATMULS = ("mm", "bmm", "addmm", "baddbmm", "matmul", "linear", "_scaled_dot_product")


def sustained_gflops(n: int = 2048, reps: int = 8) -> float:
    """Median fp32 rate of an n x n matmul, GFLOP/s."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    for _ in range(2):
        a @ b
    times = []
    for _ in range(reps):
        t0 = now()
        a @ b
        times.append(now() - t0)
    return 2 * n ** 3 / statistics.median(times) / 1e9


def run_step(fn, opt, step: int, backward: bool = True):
    loss, _ = fn(step)
    opt.zero_grad(set_to_none=True)
    if backward:
        loss.backward()


def count_flops(fn, opt, step: int) -> int:
    with FlopCounterMode(display=False) as counter:
        run_step(fn, opt, step)
    return counter.get_total_flops()


def is_counted(op: str) -> bool:
    name = op.split("::")[-1].lower()
    return "conv" in name or name.startswith(MATMULS)


def profile_shares(fn, opt, step: int, top: int = 8) -> tuple[float, list[tuple[str, float]]]:
    """(share of self CPU time in counted operators, [(uncounted operator, share)] largest first)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        run_step(fn, opt, step)
    self_us: dict[str, float] = defaultdict(float)
    for ev in prof.key_averages():
        if ev.key.startswith("aten::") or ev.key.startswith("autograd::"):
            self_us[ev.key] += ev.self_cpu_time_total
        elif "Backward" in ev.key:  # autograd nodes: their own (non-aten) time
            self_us[ev.key] += ev.self_cpu_time_total
    total = sum(self_us.values()) or 1.0
    counted = sum(v for k, v in self_us.items() if is_counted(k)) / total
    rest = sorted(((k, v / total) for k, v in self_us.items() if not is_counted(k)), key=lambda kv: -kv[1])
    return counted, rest[:top]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--matmul", type=int, default=2048, help="size of the square fp32 matmul")
    ap.add_argument("--no-profile", action="store_true")
    add_clock_argument(ap)
    args = ap.parse_args()
    set_clock(args.clock)
    torch.set_num_threads(args.threads)
    fns, opt, _ = build_steps("raft_stereo_tiny", 4, (96, 192), (128, 256), 8, 100,
                              variants=("cst_crop_teacher", "cst_cache_off"))
    names = {"supervised": "training step (supervised)", "cst_crop_teacher": "CST step, teacher on the crops",
             "cst_cache_off": "CST step, full-image teacher, no cache"}
    step = 0
    flops = {}
    for k, fn in fns.items():  # also the warm-up
        step += 1
        flops[k] = count_flops(fn, opt, step)
    rates = [sustained_gflops(args.matmul)]
    times = {k: [] for k in fns}
    for rep in range(args.reps):
        order = list(fns) if rep % 2 == 0 else list(fns)[::-1]
        for k in order:
            step += 1
            t0 = now()
            run_step(fns[k], opt, step)
            times[k].append(now() - t0)
        rates.append(sustained_gflops(args.matmul))
    peak = statistics.median(rates)
    print(f"raft_stereo_tiny, batch 4, crops 96x192, threads {args.threads}, {args.reps} interleaved reps, "
          f"commit {git_commit()}, torch {torch.__version__}")
    print(f"sustained fp32 rate ({args.matmul}x{args.matmul} matmul, {len(rates)} measurements): "
          f"median {peak:.1f} GFLOP/s (min {min(rates):.1f}, max {max(rates):.1f})")
    print(f"{'step':40s}{'GFLOP':>8s}{'s/step':>9s}{'GFLOP/s':>9s}{'share':>8s}")
    for k in fns:
        med = statistics.median(times[k])
        achieved = flops[k] / med / 1e9
        print(f"{names[k]:40s}{flops[k] / 1e9:8.2f}{med:9.3f}{achieved:9.1f}{achieved / peak:8.0%}")
    if not args.no_profile:
        counted, rest = profile_shares(fns["supervised"], opt, step + 1)
        print(f"training step, profiler: {counted:.0%} of self CPU time in the counted operators "
              f"(convolutions, matrix products and their backward); largest uncounted:")
        for op, share in rest:
            print(f"  {op:44s}{share:7.1%}")


if __name__ == "__main__":
    main()
