"""torchrun + DistributedDataParallel on 2 CPU processes (gloo): the ranks stay bit-identical and
the losses are those of one process training on the same global batch."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from cststereo.cli import main
from cststereo.engine.batches import DatasetSpec, StepBatches
from cststereo.engine.distributed import Dist, choose_backend
from cststereo.errors import ConfigError

WORKER = Path(__file__).with_name("_dist_worker.py")
UNL = ["--unlabelled", "synthetic", "--data", "preset=target_weak", "--data", "n=4", "--data", "size=[48,80]",
       "--data", "seed=3"]
ST_SET = {"steps": 2, "batch_size": 2, "crop": "[32,64]", "train_iters": 2, "filters.iters": 3, "filters.filter": "ipcf", "ema_every": 1,
          "ema_decay": 0.5, "save_every": 2, "log_every": 1, "select_images": 1, "lr": 1e-3}
TR_SET = {"datasets": '[{"name":"synthetic","kwargs":{"preset":"source","n":4,"size":[48,80]}}]',
          "val_dataset": "null", "val_every": 0, "batch_size": 2, "steps": 2, "train_iters": 2,
          "augment.crop": "[32,64]", "num_workers": 0, "save_every": 2, "log_every": 1, "ema_decay": 0.5}


def _sets(d):
    return [x for k, v in d.items() for x in ("--set", f"{k}={v}")]


def _losses(out):
    rows = [json.loads(x) for x in open(Path(out) / "log.jsonl")]
    return {r["step"]: r["loss"] for r in rows if "loss" in r}


def test_distributed_two_ranks_match_one_process(tmp_path):
    st = ["selftrain", "--init", "raft_stereo_tiny-synth", *UNL, "--no-progress", "--threads", "1", *_sets(ST_SET)]
    tr = ["train", "--preset", "tiny-synth", "--no-progress", "--threads", "1", *_sets(TR_SET)]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", str(WORKER),
           str(tmp_path), *st, "--out", str(tmp_path / "st2"), "::", *tr, "--out", str(tmp_path / "tr2")]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # the same commands in this process (one rank, the whole global batch)
    assert main([*st, "--out", str(tmp_path / "st1")]) == 0
    assert main([*tr, "--out", str(tmp_path / "tr1")]) == 0
    for i, name in enumerate(("st", "tr")):
        ranks = [torch.load(tmp_path / f"{i}-rank{r}.pt", weights_only=True) for r in (0, 1)]
        for part in ("model", "ema"):  # student/teacher (selftrain), model/EMA (train): bit-identical
            a, b = ranks[0][part], ranks[1][part]
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), (name, part)
        one, two = _losses(tmp_path / f"{name}1"), _losses(tmp_path / f"{name}2")
        assert sorted(one) == sorted(two) == list(range(1, len(one) + 1))
        assert all(abs(one[s] - two[s]) <= 1e-5 for s in one), (one, two)
        assert len({round(v, 3) for v in one.values()}) == len(one)  # the steps really differ
    # the pseudo-label cache of each rank holds its own images: after the EMA update of step 1
    # only the last step (index 1) was labelled, by rank r its position r of the global batch
    picks = StepBatches([DatasetSpec("synthetic", {"preset": "target_weak", "n": 4, "size": [48, 80],
                                                   "seed": 3}).build(labels=False)], [1.0], batch_size=2,
                        transform=None, seed=0 * 31 + 1, total_steps=2).indices(1)
    for r in (0, 1):
        cache = torch.load(tmp_path / f"0-rank{r}.pt", weights_only=True)["cache"]
        assert cache == [("u", *picks[r])]
    # best_student: chosen on rank 0 as in one process
    best2, best1 = (json.loads((tmp_path / d / "best_student.json").read_text()) for d in ("st2", "st1"))
    assert best2["step"] == best1["step"] and abs(best2["value"] - best1["value"]) < 1e-5
    assert not (tmp_path / "st2" / ".trainer_state.pt.tmp").exists()


def test_distributed_shares_and_backend_choice(monkeypatch):
    shares = [Dist(rank=r, world_size=3).share(8) for r in range(3)]
    assert [list(s) for s in shares] == [[0, 1], [2, 3, 4], [5, 6, 7]]
    assert list(Dist().share(5)) == [0, 1, 2, 3, 4]
    with pytest.raises(ConfigError, match="smaller than the 4 ranks"):
        Dist(rank=0, world_size=4).share(2)
    monkeypatch.delenv("CSTSTEREO_DIST_BACKEND", raising=False)
    assert choose_backend("cpu") == "gloo" and choose_backend("cuda:0") == "nccl"
    assert choose_backend("cuda", "gloo") == "gloo"
    monkeypatch.setenv("CSTSTEREO_DIST_BACKEND", "gloo")
    assert choose_backend("cuda") == "gloo"
    with pytest.raises(ConfigError, match="nccl needs"):
        choose_backend("cpu", "nccl")
    with pytest.raises(ConfigError, match="not one of"):
        choose_backend("cpu", "mpi")
