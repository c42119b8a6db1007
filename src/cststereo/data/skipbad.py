"""``--skip-bad``: a dataset without the samples that cannot be read, each skip named and counted.

``build_dataset(name, skip_bad=True, ...)`` (``--skip-bad`` of ``evaluate`` and ``selftrain``,
or ``--data skip_bad=true``) wraps the reader in :class:`SkipBad`: every sample is read once when
the dataset is built; one that raises a user-input error (damaged, truncated or wrong-format
file, images of different sizes, a missing file) is left out and named on stderr, and the
count is kept in ``skipped``. The remaining samples keep their order, so indices (and the
batches a seeded run draws) are the same on every run over the same files.
"""
from __future__ import annotations

import sys
from typing import Callable

from torch.utils.data import Dataset

from cststereo.errors import CSTStereoError, FileFormatError

#: what counts as a bad sample (a bug in the code is never skipped)
BAD_SAMPLE_ERRORS = (CSTStereoError, OSError)


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class SkipBad(Dataset):
    """``dataset`` without its unreadable samples; ``skipped``: list of (name, error message)."""

    def __init__(self, dataset, name: str = "", log: Callable[[str], None] = _stderr):
        self.dataset = dataset
        self.name = name or getattr(dataset, "dataset", "") or type(dataset).__name__
        self.indices: list[int] = []
        self.skipped: list[tuple[str, str]] = []
        files = getattr(dataset, "files", None)
        n = len(dataset)
        for i in range(n):
            try:
                dataset[i]
            except BAD_SAMPLE_ERRORS as exc:
                label = files[i].name if files is not None and i < len(files) else f"#{i}"
                self.skipped.append((label, str(exc)))
                log(f"cststereo: {self.name}: skipped sample {label} ({len(self.skipped)} so far, skip_bad): {exc}")
                continue
            self.indices.append(i)
        if self.skipped:
            log(f"cststereo: {self.name}: skipped {len(self.skipped)} of {n} samples as bad (skip_bad), "
                f"{len(self.indices)} left")
        if n and not self.indices:
            raise FileFormatError(f"{self.name}: all {n} samples are bad (skip_bad); the first: "
                                  f"{self.skipped[0][0]}: {self.skipped[0][1]}")

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, index: int):
        return self.dataset[self.indices[index]]

    def __getattr__(self, attr):  # dataset, files, scale, ... of the wrapped reader
        if attr in ("dataset", "indices", "skipped", "name"):
            raise AttributeError(attr)
        return getattr(self.dataset, attr)
