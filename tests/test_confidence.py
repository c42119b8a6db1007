"""Confidence evaluation of the filters: ranking scores, sparsification table, CLI output."""
import json

import numpy as np
import pytest
import torch

from cststereo.engine.confidence import confidence_maps, evaluate_confidence
from cststereo.models import create_model, save_checkpoint
from cststereo.selftrain.teacher import FilterConfig, TeacherOutput


def _fake_output(sigma, delta):
    z = torch.zeros_like(sigma)
    return TeacherOutput(disp=z, preds_by_scale={1.0: z}, iters=[z, z], w_rc=None, w_ic=z, w_soft=None,
                         sigma=sigma, delta=delta)


def test_ranking_scores_order_like_the_weights_without_saturation_ties():
    cfg = FilterConfig(norm="px")
    g = torch.Generator().manual_seed(0)
    sigma = torch.rand(1, 1, 20, 30, generator=g) * 6
    delta = torch.rand(1, 1, 20, 30, generator=g) * 2
    maps = confidence_maps(_fake_output(sigma, delta), cfg)
    w_rc = 1 / (1 + np.exp(cfg.eps_rc * (sigma.double().numpy() - cfg.tau_rc)))
    w_ic = 1 / (1 + np.exp(cfg.eps_ic * (delta.double().numpy() - cfg.tau_ic)))
    for name, ref in (("w_rc", w_rc), ("w_ic", w_ic), ("w_soft", w_rc * w_ic)):
        np.testing.assert_allclose(np.exp(maps[name].double().numpy()), ref, rtol=1e-5, atol=1e-12)
    # far in the tails the float32 weights tie at 0, the log scores still rank
    tail = torch.tensor([[[[30.0, 40.0]]]])
    m = confidence_maps(_fake_output(tail, torch.zeros_like(tail)), cfg)["w_rc"]
    assert m[0, 0, 0, 0] > m[0, 0, 0, 1]


def test_evaluate_confidence_structure_and_oracle():
    torch.manual_seed(0)
    from cststereo.data.registry import build_dataset

    ds = build_dataset("synthetic", preset="source", n=2, size=(48, 80), seed=3)
    model = create_model("raft_stereo_tiny").eval()
    res = evaluate_confidence(model, ds, cfg=FilterConfig(iters=3), progress=False)
    f = res["filters"]
    assert set(f) >= {"w_rc", "w_ic", "w_soft", "lrc", "dde", "random", "oracle"}
    assert f["oracle"]["ause"] == 0.0
    for name in ("w_rc", "w_ic", "w_soft", "lrc", "dde", "random"):
        assert f[name]["ause"] >= -1e-9  # nothing beats the oracle
        assert f[name]["keep50_epe"] >= f["oracle"]["keep50_epe"] - 1e-9
    # the oracle keeps the smallest errors: its curve rises with density
    dens, vals = res["curves"]["oracle"]
    assert np.all(np.diff(vals) >= -1e-9) and dens[-1] == 1.0
    # each map's keep50_epe is the EPE of its 50 % highest-scored GT pixels, recomputed here from
    # the teacher pass of each image (brute force: sort, keep ceil(N/2), no tie in float64 scores)
    from cststereo.selftrain.teacher import teacher_pass

    cfg = FilterConfig(iters=3, compute_all=True)
    for j, row in enumerate(res["per_image"]):
        s = ds[j]
        t = teacher_pass(model, s.left[None], s.right[None], cfg)
        gt, m = s.disp[0].numpy(), s.valid[0].numpy() & np.isfinite(s.disp[0].numpy())
        err = np.abs(t.disp[0, 0].numpy().astype(np.float64) - gt)[m]
        maps = confidence_maps(t, cfg)
        for name in ("w_rc", "w_ic", "w_soft", "lrc", "dde"):
            score = maps[name][0, 0].numpy().astype(np.float64)[m]
            keep = np.argsort(-score, kind="stable")[:int(np.ceil(0.5 * err.size))]
            assert row[name]["keep50_epe"] == pytest.approx(err[keep].mean(), rel=1e-5), name
        assert len({round(row[k]["keep50_epe"], 6) for k in ("w_rc", "w_ic", "lrc", "dde")}) == 4  # distinct maps


def test_confidence_cli_writes_json_and_plot(tmp_path, capsys):
    from cststereo.cli import main

    torch.manual_seed(0)
    ckpt = tmp_path / "m.safetensors"
    save_checkpoint(ckpt, create_model("raft_stereo_tiny"))
    rc = main(["confidence", "-c", str(ckpt), "--dataset", "synthetic", "--data", "n=1", "--data", "size=[48,80]",
               "--iters", "3", "--out", str(tmp_path / "conf"), "--no-progress"])
    assert rc == 0
    res = json.loads((tmp_path / "conf" / "confidence.json").read_text())
    assert res["n_images"] == 1 and "w_soft" in res["filters"]
    assert (tmp_path / "conf" / "sparsification.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "AUSE" in capsys.readouterr().out
