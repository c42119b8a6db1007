"""Peak memory (RSS) and time of ``cststereo predict`` against image size, for ``--corr reg`` and ``alt``.

    OMP_NUM_THREADS=1 python benchmarks/memory.py [--sizes 500x725,1000x1450,2000x2900]
        [--corr reg,alt] [--model raft_stereo] [--iters 4] [--threads 1] [--json out.json]

Every (size, corr) runs ``python -m cststereo predict`` in a FRESH subprocess on one pair of that
size (random texture, the right view shifted by 40 px) with a random-weight checkpoint of
``--model`` (seed 0; the weights do not change memory or time). The peak resident set size is the
child's ``ru_maxrss`` (``os.wait4``): everything the command needs, Python, torch, the model, image
reading and the written outputs included. ``time`` is the network's forward time printed by
``predict``, ``wall`` the whole command's, ``cpu`` its CPU time (user + system; on a machine
shared with other work this is the stable figure, the wall times grow with the load). Sizes run smallest first, reg before alt (the machine
must have the memory of the largest reg run).

Memory grows with the iterations only by the kept per-iteration disparities (``disp_iters``, one
H x W float32 map each: 23 MB at 2000x2900), so a few iterations measure the peak of the default
count up to that; the time is encoder + iterations * (time per iteration).
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def make_pair(folder: Path, h: int, w: int, shift: int = 40, seed: int = 0) -> tuple[Path, Path]:
    """A textured pair of h x w px: the right view is the left one moved ``shift`` px to the left."""
    import numpy as np

    from cststereo import io

    rng = np.random.default_rng(seed)
    coarse = rng.uniform(0, 255, size=(h // 8 + 2, (w + shift) // 8 + 2, 3))
    tex = np.repeat(np.repeat(coarse, 8, axis=0), 8, axis=1)[:h, :w + shift]
    tex = np.clip(tex + rng.normal(0, 12, size=tex.shape), 0, 255).astype(np.uint8)
    left, right = folder / f"{h}x{w}_left.png", folder / f"{h}x{w}_right.png"
    io.write_image(left, tex[:, shift:])
    io.write_image(right, tex[:, :w])
    return left, right


def make_checkpoint(folder: Path, model: str) -> Path:
    import torch

    from cststereo.models import create_model, save_checkpoint

    torch.manual_seed(0)
    path = folder / f"{model}-random.safetensors"
    save_checkpoint(path, create_model(model), step=0)
    return path


def run_one(ckpt: Path, left: Path, right: Path, corr: str, iters: int, threads: int, out: Path) -> dict:
    """``cststereo predict`` in a fresh process: peak RSS (GB), network and wall time (s)."""
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "PYTHONPATH": str(ROOT / "src")}
    cmd = [sys.executable, "-m", "cststereo", "predict", "-c", str(ckpt), "--left", str(left), "--right",
           str(right), "--out", str(out), "--corr", corr, "--iters", str(iters), "--threads", str(threads),
           "--no-progress"]
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    text = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        raise SystemExit(f"predict failed ({code}):\n{text}")
    m = re.search(r", ([0-9.]+) s\n", text)
    return {"peak_rss_gb": usage.ru_maxrss * 1024 / 1e9, "time_s": float(m.group(1)) if m else None,
            "wall_s": wall, "cpu_s": usage.ru_utime + usage.ru_stime}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="500x725,1000x1450,2000x2900", help="HxW list")
    parser.add_argument("--corr", default="reg,alt")
    parser.add_argument("--model", default="raft_stereo")
    parser.add_argument("--iters", type=int, default=4)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="also write the rows as JSON")
    opts = parser.parse_args(argv)
    sys.path.insert(0, str(ROOT / "src"))
    sizes = [tuple(int(v) for v in s.split("x")) for s in opts.sizes.split(",")]
    corrs = opts.corr.split(",")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        ckpt = make_checkpoint(tmp, opts.model)
        print(f"{opts.model} (random weights), {opts.iters} iterations, {opts.threads} thread(s), "
              f"one fresh process per row")
        print("| size (HxW) | corr | peak RSS | network time (wall) | whole command (wall) | whole command (CPU) |\n"
              "|---|---|---|---|---|---|")
        for h, w in sizes:
            left, right = make_pair(tmp, h, w)
            for corr in corrs:
                r = run_one(ckpt, left, right, corr, opts.iters, opts.threads, tmp / f"out_{h}_{corr}")
                rows.append({"size": [h, w], "corr": corr, "iters": opts.iters, "threads": opts.threads, **r})
                t = f"{r['time_s']:.1f} s" if r["time_s"] is not None else "?"
                print(f"| {h}x{w} | {corr} | {r['peak_rss_gb']:.2f} GB | {t} | {r['wall_s']:.1f} s | "
                      f"{r['cpu_s']:.1f} s |", flush=True)
    if opts.json:
        Path(opts.json).write_text(json.dumps({"model": opts.model, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
