"""Deterministic batches indexed by step: the same step always gives the same batch.

A mixture of datasets with weights is sampled with a generator seeded from ``(seed, step)``;
each sample's joint transform draws its parameters from a generator seeded from
``(seed, step, b)``. Resuming at step s therefore replays exactly the batches of an
uninterrupted run, and a DataLoader can prefetch them in worker processes.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import torch

from cststereo.errors import ConfigError
from cststereo.types import StereoSample, collate


@dataclass(frozen=True)
class DatasetSpec:
    """One entry of a training mixture: registry name, constructor kwargs, sampling weight."""

    name: str
    kwargs: dict[str, Any] = field(default_factory=dict)
    weight: float = 1.0

    def build(self, **extra):
        from cststereo.data.registry import build_dataset

        return build_dataset(self.name, **{**self.kwargs, **extra})


def step_generator(seed: int, step: int, salt: int = 0) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed((int(seed) * 1_000_003 + int(step) * 7_919 + int(salt) * 104_729) % (2**63 - 1))
    return g


class StepBatches(torch.utils.data.Dataset):
    """``batches[step]`` -> a collated batch dict for that optimiser step.

    ``share`` (a range of batch positions, :meth:`cststereo.engine.distributed.Dist.share`)
    makes it this rank's part of the global batch: the same samples, drawn with the same
    per-position generators, as positions ``share`` of the single-process batch.
    """

    def __init__(self, datasets: Sequence, weights: Sequence[float], *, batch_size: int,
                 transform: Callable[[StereoSample, torch.Generator], StereoSample] | None,
                 seed: int, total_steps: int):
        if not datasets:
            raise ConfigError("training needs at least one dataset")
        if len(weights) != len(datasets) or any(w < 0 for w in weights) or sum(weights) <= 0:
            raise ConfigError(f"dataset weights must be >= 0 with a positive sum, got {list(weights)}")
        for ds in datasets:
            if len(ds) == 0:
                raise ConfigError(f"dataset {ds!r} is empty")
        self.datasets = list(datasets)
        self.weights = torch.tensor([float(w) for w in weights], dtype=torch.float64)
        self.batch_size = int(batch_size)
        self.transform = transform
        self.seed = int(seed)
        self.total_steps = int(total_steps)
        self.share: range | None = None

    def __len__(self) -> int:
        return self.total_steps

    def indices(self, step: int) -> list[tuple[int, int]]:
        g = step_generator(self.seed, step)
        which = torch.multinomial(self.weights, self.batch_size, replacement=True, generator=g)
        out = []
        for d in which.tolist():
            n = len(self.datasets[d])
            out.append((d, int(torch.randint(n, (1,), generator=g))))
        return out

    def __getitem__(self, step: int) -> dict[str, Any]:
        samples = []
        positions = range(self.batch_size) if self.share is None else self.share
        picks = self.indices(step)
        for b in positions:
            d, i = picks[b]
            s = self.datasets[d][i]
            if self.transform is not None:
                s = self.transform(s, step_generator(self.seed, step, salt=b + 1))
            samples.append(s)
        return collate(samples)


def batch_loader(batches: StepBatches, start_step: int, num_workers: int = 0):
    """Iterate batches for steps start_step.. in order, prefetched by ``num_workers`` processes."""
    steps = range(start_step, batches.total_steps)
    if num_workers <= 0:
        return (batches[s] for s in steps)
    return iter(torch.utils.data.DataLoader(batches, batch_size=None, sampler=steps,
                                            num_workers=num_workers, persistent_workers=False,
                                            prefetch_factor=2, worker_init_fn=_one_thread))


def _one_thread(_worker_id: int) -> None:
    # Data workers render/augment on one thread each so they do not fight the training threads.
    torch.set_num_threads(1)
