"""Run by test_distributed.py under torchrun: cststereo CLI commands, then each rank's weights.

usage: torchrun ... _dist_worker.py DUMP_DIR CMD1 ARGS... [:: CMD2 ARGS...]
After each command's training loop every rank saves its student (and EMA/teacher) state dict
and the keys of its pseudo-label cache to DUMP_DIR/<command index>-rank<r>.pt. The process
group that the first command opens is kept for the next ones (torchrun's store cannot host a
second rendezvous of the same workers) and closed after the last.
"""
import os
import sys

import torch

from cststereo.cli import main
from cststereo.engine import distributed as D
from cststereo.engine import trainer as T

dump, commands = sys.argv[1], " ".join(sys.argv[2:]).split(" :: ")
index = {"n": 0}
fit = T.Trainer.fit


def fit_and_dump(self):
    n = fit(self)
    ema = self.extra_state.get("ema")
    labeller = getattr(self.step_fn, "labeller", None)
    torch.save({"model": self.module.state_dict(), "ema": ema.module.state_dict() if ema else None,
                "cache": sorted(k[:3] for k in labeller._cache) if labeller else None},
               os.path.join(dump, f"{index['n']}-rank{self.dist.rank}.pt"))
    return n


T.Trainer.fit = fit_and_dump
D.Dist.close = lambda self: None
for i, command in enumerate(commands):
    index["n"] = i
    rc = main(command.split())
    if rc:
        sys.exit(rc)
torch.distributed.destroy_process_group()
