"""Helpers shared by the benchmark scripts (run them as ``python benchmarks/NAME.py``)."""
from __future__ import annotations

import gc
import resource
import subprocess
import time
from pathlib import Path

# The named sizes of a folder of real scenes (real_adaptation, real_recipe): the dataset scale of each.
VIEW_SCALES = {"half": 0.5, "stored": 1.0}


def selftrain_overrides(parser, items: list[str]) -> dict:
    """``--set KEY=VALUE`` items as SelfTrainConfig overrides, checked now (an unknown key or a bad
    value is a parser error before any work, not after the first minutes of evaluation)."""
    from cststereo.config import parse_overrides, replace
    from cststereo.engine.selftrain import SelfTrainConfig
    from cststereo.errors import ConfigError

    try:
        overrides = parse_overrides(items)
        replace(SelfTrainConfig(), overrides)
    except ConfigError as exc:
        parser.error(str(exc))
    return overrides


def add_scene_arguments(parser, split: str) -> None:
    """``--root``, ``--split`` and repeatable ``--model LABEL=CHECKPOINT`` of the real-scene scripts."""
    parser.add_argument("--root", required=True, help="folder with left/ right/ disp/ splits.json")
    parser.add_argument("--split", default=split)
    parser.add_argument("--model", action="append", required=True, metavar="LABEL=CHECKPOINT",
                        help="a model to score (name or file); repeat for several")


def parse_models(parser, items: list[str], reserved: tuple[str, ...] = ()) -> dict[str, str]:
    """``--model`` items as label -> checkpoint; a malformed item or a repeated (or ``reserved``)
    label is a parser error."""
    models: dict[str, str] = {}
    for item in items:
        label, _, ckpt = item.partition("=")
        if not label or not ckpt:
            parser.error(f"--model takes LABEL=CHECKPOINT, got {item!r}")
        if label in models or label in reserved:
            parser.error(f"--model: the label {label!r} is used twice (or is reserved: "
                         f"{', '.join(reserved) or 'none'}); give each model its own")
        models[label] = ckpt
    return models


def git_commit() -> str:
    """The short commit of the checkout the benchmark runs from ("unknown" outside git)."""
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except Exception:
        return "unknown"


CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
_clock = time.perf_counter


def add_clock_argument(parser) -> None:
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall",
                        help="wall: elapsed time; cpu: CPU seconds of this process (steadier on a shared "
                             "machine; with --threads 1 it equals the wall time of an idle machine)")


def set_clock(kind: str) -> None:
    global _clock
    _clock = CLOCKS[kind]


def now() -> float:
    """The benchmark clock chosen by :func:`set_clock` (default: wall time)."""
    return _clock()


def _status_kib(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def peak_growth_mib(fn) -> float:
    """Run ``fn()`` once; the peak resident memory it took above the resident size before it, MiB.

    Linux: the peak (VmHWM) is reset through /proc/self/clear_refs first, so the figure is the
    peak of this call (one-time kernel caches included). Elsewhere: the growth of ru_maxrss (0
    when an earlier peak, e.g. model building, was higher). Call it in a fresh process per figure.
    """
    gc.collect()
    before = _status_kib("VmRSS")
    try:
        Path("/proc/self/clear_refs").write_text("5")
        reset = True
    except OSError:
        reset, before = False, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    fn()
    after = _status_kib("VmHWM") if reset else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return (after - before) / 1024.0


def ours_theirs_line(prefix: str, med: dict[str, float], mem: dict[str, float] | None = None) -> str:
    """One result line of an ours-vs-authors benchmark: medians (s) of ``ours`` and ``theirs``, the
    ratio, the every-iteration figure when ``med`` has ``ours_all_iters``, peak memory if given (MiB)."""
    line = (f"{prefix} ours {med['ours']:.3f} s  theirs {med['theirs']:.3f} s  "
            f"ratio ours/theirs {med['ours'] / med['theirs']:.3f}")
    if "ours_all_iters" in med:
        line += (f"  (ours, every iteration upsampled: {med['ours_all_iters']:.3f} s, "
                 f"ratio {med['ours_all_iters'] / med['theirs']:.3f})")
    if mem:
        line += (f"  peak RSS growth ours {mem['ours']:.0f} MiB  theirs {mem['theirs']:.0f} MiB  "
                 f"ratio {mem['ours'] / max(mem['theirs'], 1e-9):.2f}")
    return line
