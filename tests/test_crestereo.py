"""CREStereo: parity with the PyTorch port, the protocols, checkpoint loading, internals.

The parity fixture (tests/fixtures/crestereo_parity.*) was produced by
tools/make_crestereo_fixture.py from ibaiGorordo/CREStereo-Pytorch (commit in the JSON) with
weights from ``seeded_tensor`` (flow head x ``flow_gain``); here the same weights are rebuilt
from the key list, written as the port's plain .pth and loaded through ``load_checkpoint``.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from cststereo.errors import ConfigError
from cststereo.models import create_model, load_checkpoint
from cststereo.models import crestereo as cre
from cststereo.models.checkpoint import seeded_state_dict

FIXTURES = Path(__file__).parent / "fixtures"
TOL = 1e-4


@pytest.fixture(scope="module")
def parity():
    meta = json.loads((FIXTURES / "crestereo_parity.json").read_text())
    sd = seeded_state_dict(meta["keys"])
    for k in meta["gain_keys"]:
        sd[k] = sd[k] * meta["flow_gain"]
    return meta, load_file(str(FIXTURES / "crestereo_parity.safetensors")), sd


@pytest.fixture(scope="module")
def ported(parity, tmp_path_factory):
    """The fixture weights as the port's plain .pth (no prefix), loaded by name."""
    path = tmp_path_factory.mktemp("cre") / "crestereo_fixture.pth"
    torch.save(parity[2], path)
    return load_checkpoint(path, model="crestereo")


def max_err(ours, theirs) -> list[float]:
    assert len(ours) == len(theirs)
    return [float((a - b).abs().max()) for a, b in zip(ours, theirs)]


def run(model, t, protocol, left=None, **kw):
    model.protocol = protocol
    with torch.no_grad():
        return model(t["left"] if left is None else left, t["right"] if left is None else t["right"].flip(1),
                     iters=kw.pop("iters", 4), **kw)


# ---------------------------------------------------------------------- parity with the port
def test_parity_single_call_every_iteration(parity, ported):
    meta, t, _ = parity
    assert meta["repo"] == "ibaiGorordo/CREStereo-Pytorch" and meta["commit"].startswith("b6c7a9f")
    out = run(ported, t, "single", iters=meta["iters"])
    assert len(out.disp_iters) == 2 * (meta["iters"] // 2) + meta["iters"] == t["single"].shape[0]
    assert max(max_err(out.aux["flow_iters"], t["single"])) < TOL  # x and y, every prediction
    assert max(max_err(out.disp_iters, t["single"][:, :, :1])) < TOL
    assert out.aux["finest_start"] == 4 and float(t["single"][:, :, 0].abs().mean()) > 3  # pixels, not noise


def test_parity_official_two_pass_every_iteration(parity, ported):
    meta, t, _ = parity
    out = run(ported, t, "two_pass", iters=meta["iters"])
    assert max(max_err(out.aux["pass1_flow_iters"], t["two_pass.pass1"])) < TOL
    assert max(max_err(out.aux["flow_iters"], t["two_pass.pass2"])) < TOL
    n1 = t["two_pass.pass1"].shape[0]
    assert len(out.disp_iters) == n1 + t["two_pass.pass2"].shape[0] and out.aux["finest_start"] == n1
    assert max(max_err(out.disp_iters[n1:], t["two_pass.pass2"][:, :, :1])) < TOL
    # pass 1 in disp_iters: its half-size prediction at full size, x2 in value
    up = 2 * F.interpolate(t["two_pass.pass1"][-1][:, :1], size=(64, 128), mode="bilinear", align_corners=True)
    assert float((out.disp_iters[n1 - 1] - up).abs().max()) < TOL
    assert ported.num_predictions(meta["iters"]) == len(out.disp_iters)


def test_parity_flow_init_runs_only_the_quarter_stage(parity, ported):
    meta, t, _ = parity
    out = run(ported, t, "two_pass", iters=meta["iters"], disp_init=t["init.disp_init"])
    assert max(max_err(out.aux["flow_iters"], t["init"])) < TOL
    assert out.aux["finest_start"] == 0 and len(out.aux["disp_lowres_iters"]) == meta["iters"]


def test_the_fixture_catches_a_broken_model(parity, ported, monkeypatch):
    """Each quirk matters by pixels on the fixture: RGB instead of BGR, the sign at the hand-offs,
    LoFTR's corrected position-encoding formula instead of the buggy one."""
    meta, t, _ = parity
    ref = t["single"][:, :, :1]
    rgb = run(ported, t, "single", left=t["left"].flip(1))  # the network then sees RGB
    assert max(max_err(rgb.disp_iters, ref)) > 0.5
    monkeypatch.setattr(cre, "HANDOFF_SIGN", 1.0)
    assert max(max_err(run(ported, t, "single").disp_iters, ref)) > 1.0
    monkeypatch.setattr(cre, "HANDOFF_SIGN", -1.0)

    def fixed_pe(d, h, w, device=None):
        div = torch.exp(torch.arange(0, d // 2, 2).float() * (-math.log(10000.0) / (d // 2))).view(-1, 1, 1)
        ys = torch.arange(1, h + 1.0).view(1, h, 1).expand(1, h, w)
        xs = torch.arange(1, w + 1.0).view(1, 1, w).expand(1, h, w)
        pe = torch.zeros(d, h, w)
        pe[0::4], pe[1::4], pe[2::4], pe[3::4] = (torch.sin(xs * div), torch.cos(xs * div), torch.sin(ys * div),
                                                  torch.cos(ys * div))
        return pe.unsqueeze(0)

    monkeypatch.setattr(cre, "position_encoding", fixed_pe)
    assert max(max_err(run(ported, t, "single").disp_iters, ref)) > 0.1


# ---------------------------------------------------------------------- checkpoints
def test_port_checkpoint_keys_and_errors(parity, tmp_path):
    meta, _, sd = parity
    with torch.device("meta"):
        model = create_model("crestereo")
    assert len(sd) == 94 and model.num_parameters() == 5_432_948
    assert {k: tuple(v.shape) for k, v in model.state_dict().items()} == {k: tuple(v.shape) for k, v in sd.items()}
    plain = tmp_path / "plain.pth"
    torch.save(sd, plain)
    assert load_checkpoint(plain).name == "crestereo"  # the one registered config with these keys
    broken = dict(sd)
    del broken["update_block.flow_head.conv1.weight"]
    broken["extra.weight"] = torch.zeros(1)
    torch.save(broken, tmp_path / "broken.pth")
    with pytest.raises(ConfigError, match=r"1 missing key\(s\) \(update_block.flow_head.conv1.weight\), "
                                          r"1 unexpected key\(s\) \(extra.weight\)"):
        load_checkpoint(tmp_path / "broken.pth", model="crestereo")
    with pytest.raises(ConfigError, match="shape"):
        load_checkpoint(plain, model="crestereo_tiny")


# ---------------------------------------------------------------------- options and internals
def test_options_protocol_and_errors():
    m = create_model("crestereo_tiny")
    assert (m.protocol, m.train_iters, m.eval_iters, m.factor, m.divisor) == ("two_pass", 4, 6, 4, 32)
    assert 0.7e6 < m.num_parameters() < 1.0e6
    assert create_model(m.name, **m.config).config == m.config
    m.protocol = "single"
    assert m.config["protocol"] == "single"
    with pytest.raises(ConfigError, match="protocol"):
        m.protocol = "three_pass"
    with pytest.raises(ConfigError, match="divisor must be a multiple of 32"):
        create_model("crestereo_tiny", divisor=16)
    assert create_model("crestereo_tiny", protocol="single", divisor=16).divisor == 16
    with pytest.raises(ConfigError, match="feature_dim"):
        create_model("crestereo_tiny", feature_dim=90)
    with pytest.raises(ConfigError, match="unknown option"):
        create_model("crestereo_tiny", hidden_dims=[3])


def test_training_runs_the_single_call_and_iters_one_works():
    torch.manual_seed(0)
    m = create_model("crestereo_tiny").train()
    left = torch.rand(1, 3, 32, 64) * 255
    out = m(left, left.roll(-2, 3), iters=2)
    assert out.aux["protocol"] == "single" and len(out.disp_iters) == m.num_predictions(2) == 4
    m.eval()
    with torch.no_grad():
        one = m(left, left.roll(-2, 3), iters=1)  # no coarse iterations: the 1/4 stage from zero
    assert len(one.disp_iters) == 2 and one.aux["finest_start"] == 1


def test_position_encoding_formula():
    pe = cre.position_encoding(16, 2, 3)[0]
    # C = 16: div_term = exp(-k), k = 0, 2; positions start at 1
    assert torch.allclose(pe[0, 1, 2], torch.tensor(math.sin(3.0)))
    assert torch.allclose(pe[4, 0, 0], torch.tensor(math.sin(1.0 * math.exp(-2))))
    assert torch.allclose(pe[3, 1, 0], torch.tensor(math.cos(2.0)))
    assert torch.allclose(pe[6, 1, 2], torch.tensor(math.sin(2.0 * math.exp(-2))))


def test_group_correlation_matches_a_direct_computation():
    g = torch.Generator().manual_seed(0)
    f1, f2 = torch.randn(1, 8, 3, 12, generator=g), torch.randn(1, 8, 3, 12, generator=g)
    flow = torch.zeros(1, 2, 3, 12)
    flow[:, 0] = -1.0  # integer shift: sampling is exact
    offset = torch.zeros(1, 18, 3, 12)
    corr = cre.corr_offset(f1, f2, flow, offset, small=False)  # 1x9 window, dx = -4..4
    y, x, k = 1, 6, 2  # window index 2: dx = -2 -> right column x - 1 - 2
    want = (f1[0, 4:6, y, x] * f2[0, 4:6, y, x - 3]).mean()  # group 2 = channels 4, 5
    assert torch.allclose(corr[0, 2 * 9 + k, y, x], want, atol=1e-6)
    local = cre.corr_local(f1, f2, flow, small=True)  # 3x3: index 0 = (dy -1, dx -1)
    want = (f1[0, 6:8, 1, 6] * f2[0, 6:8, 0, 4]).mean()  # group 3, warped by -1 then dx -1
    assert torch.allclose(local[0, 27, 1, 6], want, atol=1e-6)
    # replicate padding of the warped map at the 1/4 level: top row reuses row 0
    assert torch.allclose(local[0, 27, 0, 6], (f1[0, 6:8, 0, 6] * f2[0, 6:8, 0, 4]).mean(), atol=1e-6)


def test_protocol_and_divisor_must_fit():
    m = create_model("crestereo_tiny", protocol="single", divisor=16).eval()
    with pytest.raises(ConfigError, match="multiple of 32"):
        m.protocol = "two_pass"
    left = torch.rand(1, 3, 40, 40) * 255  # padded to 48x48: fine for the single call
    with torch.no_grad():
        assert m(left, left, iters=2).disp.shape == (1, 1, 40, 40)


def test_convex_upsample_channels_share_the_mask():
    from cststereo.models.raft_stereo import convex_upsample

    g = torch.Generator().manual_seed(1)
    flow, mask = torch.randn(2, 2, 3, 5, generator=g), torch.randn(2, 144, 3, 5, generator=g)
    with torch.no_grad():
        both = convex_upsample(flow, mask, 4)
    assert both.shape == (2, 2, 12, 20)
    for c in range(2):
        assert torch.allclose(both[:, c:c + 1], convex_upsample(flow[:, c:c + 1], mask, 4), atol=1e-6)
    assert torch.allclose(convex_upsample(flow, mask.requires_grad_(True), 4).detach(), both, atol=1e-5)


# ---------------------------------------------------------------------- CST with a cascade
def test_teacher_ipcf_uses_the_finest_level_and_dde_applies():
    from cststereo.selftrain import FilterConfig, dde_from_output, teacher_pass
    from cststereo.selftrain.filters import ipcf

    torch.manual_seed(0)
    m = create_model("crestereo_tiny").eval()
    left = torch.rand(1, 3, 40, 72) * 255
    right = left.roll(-3, 3)
    t = teacher_pass(m, left, right, FilterConfig(scales=(1.0, 0.8), iters=4))
    with torch.no_grad():
        out = m(left, right, iters=4)
    finest = out.disp_iters[out.aux["finest_start"]:]
    assert len(out.disp_iters) == 8 + 4 and len(t.iters) == len(finest) == 4
    assert all(torch.equal(a, b) for a, b in zip(t.iters, finest))
    assert torch.allclose(t.delta, ipcf(finest)[1]) and not torch.allclose(t.delta, ipcf(out.disp_iters)[1])
    assert torch.equal(t.disp, out.disp) and set(t.preds_by_scale) == {1.0, 0.8}
    conf = dde_from_output(out)
    assert conf.shape == (1, 1, 40, 72) and float(conf.min()) >= 0 and float(conf.max()) <= 1


def test_cli_selftrain_of_crestereo_tiny(tmp_path, capsys):
    from cststereo.cli import main
    from cststereo.models import read_checkpoint_metadata, save_checkpoint

    torch.manual_seed(0)
    init = tmp_path / "init.safetensors"
    save_checkpoint(init, create_model("crestereo_tiny"), step=0)
    out = tmp_path / "run"
    rc = main(["selftrain", "--init", str(init), "--unlabelled", "synthetic", "--data", "preset=target_blur",
               "--data", "n=2", "--data", "size=[44,72]", "--out", str(out), "--no-progress",
               "--set", "steps=2", "--set", "batch_size=1", "--set", "crop=[32,64]", "--set", "train_iters=2",
               "--set", "filters.iters=2", "--set", "ema_every=1", "--set", "save_every=2", "--set", "log_every=1",
               "--set", "select_images=1", "--set", "val_every=0"])
    assert rc == 0, capsys.readouterr().err
    assert "selftrain step 2/2" in capsys.readouterr().err
    meta = read_checkpoint_metadata(out / "student.safetensors")
    assert meta["model"] == "crestereo_tiny" and meta["step"] == 2
    rows = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert any("loss" in r and math.isfinite(r["loss"]) for r in rows)


# ---------------------------------------------------------------------- training recipe
def test_authors_learning_rate_rule_and_presets():
    from cststereo.engine.supervised import get_preset
    from cststereo.engine.trainer import crestereo_lr_factor, make_optimizer

    # megvii train.py with 600 epochs: epoch 1 at 0.05 + 0.95/12, constant 13..360, 0.05 at 600
    assert crestereo_lr_factor(1, 600) == pytest.approx(0.05 + 0.95 / 12)
    assert crestereo_lr_factor(12, 600) == pytest.approx(1.0) and crestereo_lr_factor(360, 600) == 1.0
    assert crestereo_lr_factor(480, 600) == pytest.approx(1 - 0.95 * 120 / 240)
    assert crestereo_lr_factor(600, 600) == pytest.approx(0.05) and crestereo_lr_factor(2, 0.4) == 0.05
    p = torch.nn.Parameter(torch.zeros(1))
    opt, sched = make_optimizer([p], lr=4e-4, weight_decay=0.0, total_steps=3000, optimizer="adam",
                                schedule="crestereo", epoch_steps=5)
    assert type(opt) is torch.optim.Adam and opt.param_groups[0]["lr"] == pytest.approx(4e-4 * (0.05 + 0.95 / 12))
    for _ in range(5):
        opt.step()
        sched.step()
    assert opt.param_groups[0]["lr"] == pytest.approx(4e-4 * (0.05 + 0.95 * 2 / 12))  # step 5: epoch 2
    with pytest.raises(ConfigError, match="schedule"):
        make_optimizer([p], lr=1e-3, weight_decay=0.0, total_steps=10, schedule="cosine")
    for name, model in (("crestereo", "crestereo"), ("crestereo-tiny-synth", "crestereo_tiny")):
        cfg = get_preset(name)
        assert (cfg.model, cfg.lr, cfg.gamma, cfg.adjust_gamma, cfg.max_disp, cfg.optimizer, cfg.schedule,
                cfg.grad_clip, cfg.weight_decay) == (model, 4e-4, 0.8, False, 256.0, "adam", "crestereo", 0.0, 0.0)
    assert get_preset("crestereo").augment.crop == (384, 512) and get_preset("crestereo").steps == 300_000


def test_tiny_synth_preset_trains_two_steps(tmp_path):
    from cststereo.engine.supervised import get_preset, train
    from cststereo.models import read_checkpoint_metadata

    cfg = get_preset("crestereo-tiny-synth", {"steps": 2, "batch_size": 1, "num_workers": 0, "save_every": 2,
                                              "val_every": 0, "log_every": 1, "augment.crop": [48, 96],
                                              "datasets": [{"name": "synthetic", "kwargs": {
                                                  "preset": "source", "n": 4, "size": [64, 112]}}]})
    last = train(cfg, tmp_path / "run", progress=False, tensorboard=False)
    meta = read_checkpoint_metadata(last)
    assert meta["model"] == "crestereo_tiny" and meta["step"] == 2
    rows = [json.loads(x) for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    lrs = [r["lr"] for r in rows if "lr" in r]  # lr of the next step: 2 steps are < 1 "epoch" of 5
    assert lrs == pytest.approx([4e-4 * 0.05] * 2) and all(math.isfinite(r["loss"]) for r in rows if "loss" in r)


def test_cli_evaluate_predict_confidence_take_a_port_style_pth(tmp_path, capsys):
    from cststereo import io
    from cststereo.cli import main
    from cststereo.data.synthetic import write_dataset

    torch.manual_seed(0)
    pth = tmp_path / "tiny.pth"
    model = create_model("crestereo_tiny").eval()
    torch.save(model.state_dict(), pth)  # plain state dict, no prefix, as the port's file
    write_dataset(tmp_path / "pairs", "source", n=1, size=(48, 80), seed=0, progress=False)
    common = ["-c", str(pth), "--model", "crestereo_tiny", "--iters", "2"]
    assert main(["evaluate", *common, "--dataset", "folder", "--root", str(tmp_path / "pairs"),
                 "--out", str(tmp_path / "eval"), "--no-progress"]) == 0
    res = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert len(res["per_image"]) == 1 and math.isfinite(res["tables"]["all"]["epe"])
    left = tmp_path / "pairs" / "left" / "000000.png"
    assert main(["predict", *common, "--left", str(left), "--right", str(tmp_path / "pairs" / "right" / "000000.png"),
                 "--out", str(tmp_path / "pred")]) == 0
    l_img = torch.from_numpy(io.read_image(left, dtype="float32")).permute(2, 0, 1)[None]
    r_img = torch.from_numpy(io.read_image(tmp_path / "pairs" / "right" / "000000.png",
                                           dtype="float32")).permute(2, 0, 1)[None]
    with torch.no_grad():
        ref = model(l_img, r_img, iters=2).disp[0, 0].clamp_min(0).numpy()  # official two-pass protocol
    assert abs(io.read_pfm(tmp_path / "pred" / "000000.pfm") - ref).max() < 1e-4
    assert main(["confidence", *common, "--dataset", "folder", "--root", str(tmp_path / "pairs"),
                 "--scales", "1,0.75", "--json"]) == 0
    assert "ause" in capsys.readouterr().out.lower()
