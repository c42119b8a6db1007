"""High-resolution inference: the memory-lean encoder path (banded and in-place convolutions,
in-place norms, one image at a time) gives the values of the ordinary path; predict --corr."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from cststereo import io
from cststereo.cli import main
from cststereo.models import blocks, create_model
from cststereo.models.blocks import ResidualBlock, conv_rows, conv_rows_


@pytest.mark.parametrize("kernel, stride, padding", [(3, 1, 1), (7, 1, 3), (7, 2, 3), (3, 2, 1), (1, 2, 0), (1, 1, 0),
                                                     (5, 1, 2)])
@pytest.mark.parametrize("height", [2, 17, 18, 33])
def test_highres_banded_conv_equals_conv(kernel, stride, padding, height):
    torch.manual_seed(kernel * 10 + height)
    conv = nn.Conv2d(6, 6, kernel, stride=stride, padding=padding)
    x = torch.randn(2, 6, height, 23)
    with torch.no_grad():
        want = conv(x)
        for chunk in (1, 2 * 6 * 23 * 3, 10**9):  # one row, three rows, everything at once
            torch.testing.assert_close(conv_rows(conv, x, chunk=chunk), want, rtol=0, atol=1e-5)
            y = x.clone()
            out = conv_rows_(conv, y, chunk=chunk)
            torch.testing.assert_close(out, want, rtol=0, atol=1e-5)
            if stride == 1:
                assert out.data_ptr() == y.data_ptr()  # written over its input: no second map


@pytest.mark.parametrize("chunk", [1, 700, 10**9])  # one channel map at a time, bands of channels, all at once
def test_highres_inplace_instance_norm_equals_the_layer(monkeypatch, chunk):
    monkeypatch.setattr(blocks, "LEAN_CHUNK", chunk)
    torch.manual_seed(2)
    x = torch.randn(3, 10, 13, 17) * torch.linspace(0.1, 5, 10).view(1, 10, 1, 1) + 3
    norm = blocks.InstanceNorm2d(10)
    want = norm(x)
    y = x.clone()
    got = blocks.norm_(norm, y)
    assert got.data_ptr() == y.data_ptr()  # written over its input
    mean, std = x.mean((2, 3), keepdim=True), x.var((2, 3), unbiased=False, keepdim=True).add(1e-5).sqrt()
    torch.testing.assert_close(got, (x - mean) / std, rtol=0, atol=1e-5)  # independent of the layer
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)


@pytest.mark.parametrize("norm", ["instance", "batch", "group", "none"])
@pytest.mark.parametrize("in_planes, planes, stride", [(8, 8, 1), (8, 16, 2), (8, 16, 1)])
def test_highres_lean_residual_block_equals_the_ordinary_one(monkeypatch, norm, in_planes, planes, stride):
    monkeypatch.setattr(blocks, "LEAN_CHUNK", 700)  # several bands at this small size
    torch.manual_seed(1)
    block = ResidualBlock(in_planes, planes, norm=norm, stride=stride)
    for m in block.modules():  # non-trivial running statistics and affine parameters
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    block.eval()
    x = torch.randn(2, in_planes, 21, 30)
    keep = x.clone()
    want = block(x)  # grad enabled: the ordinary path
    with torch.no_grad():
        got = block(x)
    torch.testing.assert_close(got, want.detach(), rtol=1e-5, atol=1e-5)
    assert torch.equal(x, keep)  # the block's input is never written


@pytest.mark.parametrize("name, overrides", [("raft_stereo_tiny", {}),
                                             ("raft_stereo", dict(hidden_dims=[16] * 3, encoder_widths=[8, 8, 16, 16],
                                                                  feature_dim=16))])
def test_highres_lean_model_equals_the_ordinary_path(monkeypatch, name, overrides):
    monkeypatch.setattr(blocks, "LEAN_CHUNK", 5000)
    torch.manual_seed(0)
    model = create_model(name, **overrides).eval()
    left, right = torch.rand(1, 3, 64, 96) * 255, torch.rand(1, 3, 64, 96) * 255
    want = model(left, right, iters=3).disp.detach()
    with torch.no_grad():
        got = model(left, right, iters=3).disp
    assert float(want.abs().max()) > 0.1
    torch.testing.assert_close(got, want, rtol=0, atol=1e-4)


def test_highres_predict_corr_option(tmp_path, capsys):
    rng = np.random.default_rng(0)
    tex = rng.integers(0, 256, size=(64, 112, 3), dtype=np.uint8)
    io.write_image(tmp_path / "im0.png", tex[:, 8:104])
    io.write_image(tmp_path / "im1.png", tex[:, :96])
    outs = {}
    for corr in ("reg", "alt"):
        rc = main(["predict", "-c", "raft_stereo_tiny-synth", "--left", str(tmp_path / "im0.png"), "--right",
                   str(tmp_path / "im1.png"), "--out", str(tmp_path / corr), "--corr", corr, "--iters", "4"])
        assert rc == 0, capsys.readouterr().err
        outs[corr] = io.read_pfm(tmp_path / corr / "im0.pfm")
    assert float(np.abs(outs["reg"]).max()) > 1.0
    np.testing.assert_allclose(outs["alt"], outs["reg"], atol=1e-3)  # same weights, same numbers


def test_highres_out_of_memory_is_one_line_with_the_remedy(tmp_path, capsys, monkeypatch):
    from cststereo.engine import evaluate

    def no_memory(*a, **k):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:117] data. DefaultCPUAllocator: not enough memory: "
                           "you tried to allocate 19327352832 bytes.")

    monkeypatch.setattr(evaluate, "predict", no_memory)
    io.write_image(tmp_path / "im0.png", np.zeros((64, 96, 3), np.uint8))
    rc = main(["predict", "-c", "raft_stereo_tiny-synth", "--left", str(tmp_path / "im0.png"), "--right",
               str(tmp_path / "im0.png"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert "out of memory predicting a 64x96 (HxW) pair" in err and "--corr alt" in err
    assert not (tmp_path / "out").exists()


def test_highres_keep_iters_off_upsamples_only_the_last_iteration():
    torch.manual_seed(0)
    model = create_model("raft_stereo_tiny").eval()
    left, right = torch.rand(1, 3, 64, 96) * 255, torch.rand(1, 3, 64, 96) * 255
    with torch.no_grad():
        full = model(left, right, iters=4)
        model.keep_iters = False
        last = model(left, right, iters=4)
        assert len(full.disp_iters) == 4 and len(last.disp_iters) == 1
        assert len(last.aux["disp_lowres_iters"]) == 4
        torch.testing.assert_close(last.disp, full.disp, rtol=0, atol=1e-6)
        model.train()  # training (the loss needs every iteration) ignores it
        assert len(model(left, right, iters=4).disp_iters) == 4
