"""Helpers shared by the benchmark scripts (run them as ``python benchmarks/NAME.py``)."""
from __future__ import annotations

import subprocess
import time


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
