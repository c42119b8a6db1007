"""The tiny IGEV models through the CLI: a few-step selftrain of each, train with the init-disparity
loss, confidence with the max_disp cap share; the init-disparity loss against a direct formula."""
from __future__ import annotations

import json
import re

import pytest
import torch

from cststereo.cli import main
from cststereo.losses import init_disparity_loss
from cststereo.models import create_model, save_checkpoint


def _rows(out):
    return [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def tiny_ckpts(tmp_path_factory):
    folder = tmp_path_factory.mktemp("igev_ckpt")
    torch.manual_seed(0)
    paths = {}
    for name in ("igev_stereo_tiny", "selective_igev_tiny"):
        paths[name] = str(folder / f"{name}.safetensors")
        save_checkpoint(paths[name], create_model(name, max_disp=32), step=0)
    return paths


@pytest.mark.parametrize("name", ["igev_stereo_tiny", "selective_igev_tiny"])
def test_few_step_selftrain_from_the_cli_logs_the_cap_share(tiny_ckpts, name, tmp_path, capsys):
    out = tmp_path / "st"
    rc = main(["selftrain", "--init", tiny_ckpts[name], "--unlabelled", "synthetic", "--data", "preset=target_blur",
               "--data", "n=2", "--data", "size=[48,80]", "--out", str(out), "--no-progress",
               "--set", "steps=2", "--set", "batch_size=1", "--set", "crop=[32,64]", "--set", "train_iters=1",
               "--set", "filters.iters=2", "--set", "ema_every=1", "--set", "save_every=2", "--set", "log_every=1",
               "--set", "select=last", "--set", "filters.mode=none"])  # weight 1: a random teacher's soft weights are 0
    assert rc == 0, capsys.readouterr().err
    steps = [r for r in _rows(out) if "loss" in r and r.get("step", 0) >= 1]
    assert steps and all(0.0 <= r["cap_exceed_frac"] <= 1.0 for r in steps)
    # the initial disparity learns from the pseudo-labels too: its term is part of the loss
    assert all(0.0 < r["init_loss"] < r["loss"] for r in steps)
    assert (out / "student.safetensors").is_file()


def test_train_preset_adds_the_init_disparity_loss(tmp_path, capsys):
    out = tmp_path / "tr"
    rc = main(["train", "--preset", "tiny-synth-igev", "--out", str(out), "--no-progress", "--set", "steps=1",
               "--set", "batch_size=2", "--set", "augment.crop=[32,64]", "--set", "val_every=0",
               "--set", "num_workers=0", "--set", "train_iters=1", "--set", "save_every=1",
               "--set", "ema_decay=null", "--set", "model_kwargs={\"max_disp\": 32}"])
    assert rc == 0, capsys.readouterr().err
    row = _rows(out)[0]
    assert row["init_loss"] > 0 and row["loss"] > row["init_loss"]


def test_confidence_reports_the_cap_share(tiny_ckpts, capsys):
    rc = main(["confidence", "-c", tiny_ckpts["selective_igev_tiny"], "--dataset", "synthetic",
               "--data", "preset=target_blur", "--data", "n=1", "--data", "size=[48,80]", "--limit", "1",
               "--scales", "4,1", "--no-progress", "--json"])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "dde" in json.loads(captured.out)
    m = re.search(r"max_disp cap: ([0-9.]+) % of the pixels reach the model's max_disp", captured.err)
    assert m, captured.err
    # the share recomputed from the teacher's disparity: pixels whose disparity at the largest scale
    # (4 here; this random model predicts about 3-10 px) reaches max_disp (32)
    from cststereo.data.registry import build_dataset
    from cststereo.models import load_checkpoint
    from cststereo.selftrain.teacher import FilterConfig, teacher_pass

    s = build_dataset("synthetic", preset="target_blur", n=1, size=[48, 80], labels=False)[0]
    disp = teacher_pass(load_checkpoint(tiny_ckpts["selective_igev_tiny"]), s.left[None], s.right[None],
                        FilterConfig(scales=(4.0, 1.0))).disp
    want = 100 * float((disp * 4 >= 32).float().mean())
    assert 5 < want < 95 and float(m.group(1)) == pytest.approx(want, abs=0.006)


def test_init_disparity_loss_is_the_masked_smooth_l1():
    g = torch.Generator().manual_seed(0)
    pred = torch.rand(2, 1, 4, 5, generator=g) * 200
    gt = torch.rand(2, 1, 4, 5, generator=g) * 250
    valid = torch.rand(2, 1, 4, 5, generator=g) > 0.3
    gt[0, 0, 0, 0] = float("inf")
    m = valid & torch.isfinite(gt) & (gt < 192)
    d = (pred - gt)[m].abs()
    expect = torch.where(d < 1, 0.5 * d * d, d - 0.5).mean()
    assert torch.allclose(init_disparity_loss(pred, gt, valid), expect)
    assert float(init_disparity_loss(pred, gt, torch.zeros_like(valid))) == 0.0
