"""Model interface, RAFT-Stereo internals, and parity with the authors' RAFT-Stereo.

The parity fixture (tests/fixtures/raft_parity.*) was produced by tools/make_raft_fixture.py from
the authors' code with weights from ``seeded_tensor``; here the same weights are rebuilt from the
key names, written as a ``module.``-prefixed .pth, loaded through ``load_checkpoint`` and run.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file

from cststereo.errors import ConfigError, InputError
from cststereo.models import StereoModel, centred_padding, create_model, list_models, load_checkpoint
from cststereo.models.checkpoint import seeded_state_dict
from cststereo.models.corr import AltCorr1D, CorrPyramid1D
from cststereo.models.raft_stereo import convex_upsample
from cststereo.types import StereoOutput

FIXTURES = Path(__file__).parent / "fixtures"
TOL = 1e-4


def pair(b: int, h: int, w: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    left = torch.rand(b, 3, h, w, generator=g) * 255
    return left, torch.roll(left, shifts=-3, dims=3)


@pytest.fixture(scope="module", params=list_models())
def model(request) -> StereoModel:
    torch.manual_seed(0)
    return create_model(request.param).eval()


RAFT_NAMES = [n for n in list_models() if n.startswith("raft_stereo")]
# the heaviest checks (backward, three passes) skip the full-size IGEV models to keep the suite fast on
# 2 cores; their architecture is the tiny ones' with wider layers, and the parity tests run them forward
LIGHT_NAMES = [n for n in list_models() if n not in ("igev_stereo", "selective_igev")]


@pytest.fixture(scope="module", params=LIGHT_NAMES)
def light_model(request) -> StereoModel:
    torch.manual_seed(0)
    return create_model(request.param).eval()


@pytest.fixture(scope="module", params=RAFT_NAMES)
def raft_model(request) -> StereoModel:
    torch.manual_seed(0)
    return create_model(request.param).eval()


def _is_crestereo(model) -> bool:
    return model.name.startswith("crestereo")


def _is_igev(model) -> bool:
    return model.name.startswith(("igev_stereo", "selective_igev"))


def _trained_parts(model) -> list:
    """Sub-modules of every part of the network that a training loss must reach."""
    if _is_crestereo(model):
        return [model.fnet.conv1, model.update_block.gru, model.update_block.mask, model.self_att_fn,
                model.cross_att_fn, model.conv_offset_16, model.conv_offset_8]
    if _is_igev(model):
        return [model.cnet.conv1, model.feature.conv_stem, model.cost_agg.conv1, model.classifier,
                model.update_block.gru04, model.spx_gru, model.spx]
    feature_net = model.conv2 if model.shared_backbone else model.fnet
    return [model.cnet.conv1, feature_net, model.update_block.gru08, model.update_block.mask]


# ---------------------------------------------------------------------- registry
def test_registry_lists_presets_and_rejects_unknown_names():
    assert {"raft_stereo", "raft_stereo_realtime", "raft_stereo_tiny"} <= set(list_models())
    with pytest.raises(ConfigError, match="known models: .*raft_stereo_tiny"):
        create_model("raft_stero")


def test_create_model_overrides_and_rebuild_from_config():
    m = create_model("raft_stereo_tiny", eval_iters=3, corr_implementation="alt", hidden_dims=[32, 32, 32])
    assert (m.name, m.eval_iters, m.corr_implementation) == ("raft_stereo_tiny", 3, "alt")
    assert m.config["hidden_dims"] == [32, 32, 32] and m.config["n_downsample"] == 3
    json.dumps(m.config)  # JSON-able
    again = create_model(m.name, **m.config)
    assert again.config == m.config
    assert {k: v.shape for k, v in again.state_dict().items()} == {k: v.shape for k, v in m.state_dict().items()}
    with pytest.raises(ConfigError, match="unknown option.*hiden_dims.*allowed: .*hidden_dims"):
        create_model("raft_stereo_tiny", hiden_dims=[32] * 3)
    with pytest.raises(ConfigError, match="corr_implementation"):
        create_model("raft_stereo_tiny", corr_implementation="alt_cuda")
    with pytest.raises(ConfigError, match="equal"):
        create_model("raft_stereo", hidden_dims=[64, 96, 128])


def test_tiny_preset_matches_the_spec():
    m = create_model("raft_stereo_tiny")
    c = m.config
    assert (c["shared_backbone"], c["n_downsample"], c["n_gru_layers"], c["hidden_dims"], c["corr_levels"],
            c["corr_radius"], c["context_norm"], c["encoder_widths"], c["feature_dim"]) == (
        True, 3, 2, [48] * 3, 3, 4, "instance", [24, 32, 48, 64], 128)
    assert (m.train_iters, m.eval_iters) == (8, 12)
    assert 1.8e6 < m.num_parameters() < 2.3e6
    rt = create_model("raft_stereo_realtime")
    assert (rt.shared_backbone, rt.factor, rt.n_gru_layers, rt.slow_fast_gru, rt.eval_iters) == (True, 8, 2, True, 7)


# ---------------------------------------------------------------------- output contract (every model)
def test_output_contract_on_odd_sizes(model):
    left, right = pair(2, 35, 47)
    with torch.no_grad():
        out = model(left, right, iters=3)
    assert isinstance(out, StereoOutput)
    assert out.disp.shape == (2, 1, 35, 47) and out.disp.dtype == torch.float32
    n = model.num_predictions(3)  # RAFT-Stereo: 3; CREStereo: every level's, both passes
    assert len(out.disp_iters) == n and all(d.shape == (2, 1, 35, 47) for d in out.disp_iters)
    assert torch.equal(out.disp, out.disp_iters[-1])
    assert torch.isfinite(out.disp).all()
    f = out.aux["factor"]
    assert f == model.factor
    ph, pw = 64 // f, 64 // f  # 35x47 padded to 64x64
    assert [tuple(d.shape) for d in out.aux["disp_lowres_iters"]] == [(2, 1, ph, pw)] * 3
    channels = 96 if _is_igev(model) else model.config["feature_dim"]
    assert out.aux["fmap1"].shape == (2, channels, ph, pw) == out.aux["fmap2"].shape
    assert out.aux["pad"] == centred_padding(35, 47, 32) == (8, 9, 14, 15)
    # RAFT-Stereo scales the dot product by 1/sqrt(C); CREStereo's AGCL takes the channel mean; IGEV 1
    power = -1.0 if _is_crestereo(model) else -0.5
    assert out.aux["corr_scale"] == pytest.approx(1.0 if _is_igev(model) else channels ** power)
    if _is_igev(model):  # the geometry volume's initial disparity and distribution
        bins = model.max_disp // 4
        assert out.aux["init_disp"].shape == (2, 1, ph, pw) and out.aux["init_disp_up"].shape == (2, 1, 35, 47)
        assert out.aux["disp_prob"].shape == (2, bins, ph, pw)
        assert torch.allclose(out.aux["disp_prob"].sum(1), torch.ones(2, ph, pw), atol=1e-5)
        assert 0 <= float(out.aux["init_disp"].min()) and float(out.aux["init_disp"].max()) <= bins - 1
    # full-res prediction after each iteration = convex upsampling of that iteration's low-res one
    # (times f): every pixel lies within f * that map's range, and over the cells inside the image
    # the means agree
    assert not torch.allclose(out.disp_iters[0], out.disp_iters[-1])
    pl, _, pt, _ = out.aux["pad"]
    r0, r1, c0, c1 = -(-pt // f), (pt + 35) // f, -(-pl // f), (pl + 47) // f
    for low, full in zip(out.aux["disp_lowres_iters"], out.disp_iters[-3:]):
        span = f * float(low.max() - low.min())
        assert span > 0.1
        assert float(full.min()) >= f * float(low.min()) - 1e-4 and float(full.max()) <= f * float(low.max()) + 1e-4
        inner = full[..., r0 * f - pt:r1 * f - pt, c0 * f - pl:c1 * f - pl]
        assert float(inner.mean()) == pytest.approx(f * float(low[..., r0:r1, c0:c1].mean()), abs=0.05 * span)


def test_default_iterations_follow_the_mode(model):
    left, right = pair(2, 32, 32)  # batch 2: IGEV's 1/32 features are 1x1 here, train-mode BN needs 2 values
    saved = (model.train_iters, model.eval_iters)
    model.train_iters, model.eval_iters = 2, 3
    try:
        with torch.no_grad():
            assert len(model.eval()(left, right).disp_iters) == model.num_predictions(3)
            assert len(model.train()(left, right).disp_iters) == model.num_predictions(2)
    finally:
        model.train_iters, model.eval_iters = saved
        model.eval()


def test_train_mode_same_type_and_gradients_reach_encoders(light_model):
    model = light_model
    left, right = pair(1, 32, 64)
    model.train()
    try:
        out = model(left, right, iters=2)
        assert isinstance(out, StereoOutput) and len(out.disp_iters) == model.num_predictions(2)
        assert out.disp.shape == (1, 1, 32, 64) and torch.equal(out.disp, out.disp_iters[-1])
        model.zero_grad(set_to_none=True)
        loss = sum(d.mean() for d in out.disp_iters)
        if _is_igev(model):  # the classifier learns from the init-disparity loss only (iterations start detached)
            loss = loss + out.aux["init_disp_up"].mean()
        loss.backward()
        for part in _trained_parts(model):
            grads = [p.grad for p in part.parameters()]
            assert any(g is not None and float(g.abs().sum()) > 0 for g in grads)
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()


def test_padding_is_replicate_and_centred(model):
    left, right = pair(1, 37, 45, seed=3)
    pad = centred_padding(37, 45, model.divisor)
    big_l, big_r = F.pad(left, pad, mode="replicate"), F.pad(right, pad, mode="replicate")
    with torch.no_grad():
        small = model(left, right, iters=2).disp
        big = model(big_l, big_r, iters=2).disp  # already a multiple of 32: no padding inside
    l, r, t, b = pad
    assert torch.allclose(small, big[..., t:big.shape[-2] - b, l:big.shape[-1] - r], atol=1e-5)


def test_reg_and_alt_agree(raft_model):
    model = raft_model
    alt = create_model(model.name, **{**model.config, "corr_implementation": "alt"}).eval()
    alt.load_state_dict(model.state_dict())
    switched = create_model(model.name, **model.config)
    switched.corr_implementation = "alt"
    assert switched.config["corr_implementation"] == "alt"
    with pytest.raises(ConfigError):
        switched.corr_implementation = "reg_cuda"
    left, right = pair(1, 40, 96, seed=1)
    with torch.no_grad():
        a, b = model(left, right, iters=3), alt(left, right, iters=3)
    for x, y in zip(a.disp_iters, b.disp_iters):
        assert (x - y).abs().max() < TOL


def test_bad_inputs_raise_input_error(model):
    left, right = pair(1, 48, 64)
    with pytest.raises(InputError, match="left and right sizes differ: 48x64 vs 48x62"):
        model(left, right[..., :62])
    with pytest.raises(InputError, match="B,3,H,W"):
        model(left[0], right[0])
    with pytest.raises(InputError, match="B,3,H,W"):
        model(left[:, :1], right[:, :1])
    with pytest.raises(InputError, match="float"):
        model(left.to(torch.uint8), right.to(torch.uint8))
    with pytest.raises(InputError, match=f"minimum is {model.min_size}x{model.min_size}"):
        model(left[..., : model.min_size - 1, :], right[..., : model.min_size - 1, :])
    with pytest.raises(InputError, match="batch sizes differ"):
        model(left, torch.cat([right, right]))
    with pytest.raises(InputError, match="disp_init"):
        model(left, right, iters=1, disp_init=torch.zeros(1, 1, 3, 3))
    with pytest.raises(InputError, match="NaN"):
        model(left * float("nan"), right)


def test_disp_init_starts_the_iterations(light_model):
    model = light_model
    left, right = pair(1, 32, 64)
    f = model.factor
    init = torch.full((1, 1, 32 // f, 64 // f), 2.0)
    saved = getattr(model, "protocol", None)
    if saved is not None:  # CREStereo: the single call with iters=1 is the 1/4 stage from zero
        model.protocol = "single"
    try:
        with torch.no_grad():
            plain = model(left, right, iters=1)
            # RAFT-Stereo and CREStereo start from 0, IGEV from the geometry volume's soft-argmax
            start = plain.aux["init_disp"] if _is_igev(model) else torch.zeros_like(init)
            zero = model(left, right, iters=1, disp_init=start)
            moved = model(left, right, iters=1, disp_init=start + init)
    finally:
        if saved is not None:
            model.protocol = saved
    assert torch.allclose(zero.disp, plain.disp, atol=1e-6)
    assert not torch.allclose(moved.disp, plain.disp, atol=1e-3)


# ---------------------------------------------------------------------- building blocks
def _lookup_by_grid_sample(fmap1, fmap2, coords, levels, radius):
    """Independent reference: dense volume, 2**i pooling, grid_sample (zeros, align_corners)."""
    b, c, h, w = fmap1.shape
    vol = torch.einsum("bchx,bchy->bhxy", fmap1, fmap2) / c ** 0.5  # B,h,w,w2
    vol = vol.reshape(b * h * w, 1, 1, -1)
    out = []
    for i in range(levels):
        if i:
            vol = F.avg_pool2d(vol, [1, 2], stride=[1, 2])
        x = coords.permute(0, 2, 3, 1).reshape(-1, 1, 1, 1) / 2 ** i + torch.arange(-radius, radius + 1.0).view(
            1, 1, -1, 1)
        grid = torch.cat([2 * x / (vol.shape[-1] - 1) - 1, torch.zeros_like(x)], dim=-1)  # N,1,K,2
        out.append(F.grid_sample(vol, grid, align_corners=True).view(b, h, w, -1))
    return torch.cat(out, dim=-1).permute(0, 3, 1, 2)


@pytest.mark.parametrize("backend", [CorrPyramid1D, AltCorr1D])
def test_correlation_lookup_matches_grid_sample(backend):
    g = torch.Generator().manual_seed(5)
    fmap1, fmap2 = torch.randn(2, 16, 3, 21, generator=g), torch.randn(2, 16, 3, 21, generator=g)
    # positions inside, near the borders, far outside, and exactly integer
    coords = torch.rand(2, 1, 3, 21, generator=g) * 40 - 10
    coords[0, 0, 0, :4] = torch.tensor([0.0, 20.0, -200.0, 500.0])
    ref = _lookup_by_grid_sample(fmap1, fmap2, coords, levels=3, radius=2)
    got = backend(fmap1, fmap2, levels=3, radius=2)(coords)
    assert got.shape == (2, 15, 3, 21)
    assert (got - ref).abs().max() < 1e-5


@pytest.mark.parametrize("size, bias", [((2, 5, 7, 9), True), ((1, 3, 1, 4), False), ((1, 4, 6, 1), True)])
def test_conv3x3_to_one_equals_conv2d_forward_and_backward(size, bias):
    from cststereo.models.update import conv3x3_to_one

    g = torch.Generator().manual_seed(size[-1])
    x = torch.randn(size, generator=g, requires_grad=True)
    w = torch.randn(1, size[1], 3, 3, generator=g, requires_grad=True)  # asymmetric taps: a flip would show
    b = torch.randn(1, generator=g, requires_grad=True) if bias else None
    want = F.conv2d(x, w, b, padding=1)
    got = conv3x3_to_one(x, w, b)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    upstream = torch.randn(want.shape, generator=g)
    grads = lambda out: torch.autograd.grad(out, [x, w] + ([b] if bias else []), upstream)  # noqa: E731
    for a, c in zip(grads(got), grads(want)):
        torch.testing.assert_close(a, c, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="1,C,3,3"):
        conv3x3_to_one(x, torch.randn(2, size[1], 3, 3), None)


def test_convex_upsample_of_constant_flow_is_scaled_constant():
    g = torch.Generator().manual_seed(2)
    flow = torch.full((1, 1, 5, 6), -1.5)
    mask = torch.randn(1, 9 * 16, 5, 6, generator=g)
    up = convex_upsample(flow, mask, 4)
    assert up.shape == (1, 1, 20, 24)
    assert torch.allclose(up[..., 4:-4, 4:-4], torch.full((1, 1, 12, 16), -6.0), atol=1e-5)
    # a one-hot mask on the centre neighbour copies the scaled low-res value into its f x f block
    onehot = torch.full((1, 9, 16, 5, 6), -1e4)
    onehot[:, 4] = 0
    ramp = torch.arange(30.0).view(1, 1, 5, 6)
    expect = (4 * ramp).repeat_interleave(4, dim=2).repeat_interleave(4, dim=3)
    assert torch.allclose(convex_upsample(ramp, onehot.view(1, -1, 5, 6), 4), expect)


def test_convex_upsample_inference_path_equals_autograd_path():
    g = torch.Generator().manual_seed(4)
    flow, mask = torch.randn(2, 1, 4, 7, generator=g) * 5, torch.randn(2, 9 * 64, 4, 7, generator=g)
    with torch.no_grad():
        fast = convex_upsample(flow, mask, 8)
    slow = convex_upsample(flow, mask.requires_grad_(True), 8)
    assert slow.requires_grad and torch.allclose(fast, slow.detach(), atol=1e-5)
    # independent reference: per-pixel softmax-weighted sum over the zero-padded 3x3 neighbourhood
    padded = F.pad(8 * flow, (1, 1, 1, 1))
    w = torch.softmax(mask.detach().view(2, 9, 8, 8, 4, 7), dim=1)
    b, y, x, dy, dx = 1, 2, 5, 3, 6
    neigh = torch.stack([padded[b, 0, y + ky, x + kx] for ky in range(3) for kx in range(3)])
    assert torch.allclose(fast[b, 0, y * 8 + dy, x * 8 + dx], (w[b, :, dy, dx, y, x] * neigh).sum(), atol=1e-5)


# ---------------------------------------------------------------------- parity with the authors
@pytest.fixture(scope="module")
def parity():
    meta = json.loads((FIXTURES / "raft_parity.json").read_text())
    return meta, load_file(str(FIXTURES / "raft_parity.safetensors"))


_REGISTERED = {"default": "raft_stereo", "realtime": "raft_stereo_realtime"}


def _authors_model(meta, cfg: str, impl: str, tmp_path: Path):
    """Our model loaded from a module.-prefixed .pth holding the fixture's seeded weights."""
    spec = meta["configs"][cfg]
    weights = seeded_state_dict({k: (tuple(s), d) for k, (s, d) in spec["keys"].items()})
    path = tmp_path / f"{cfg}.pth"
    torch.save({"module." + k: v for k, v in weights.items()}, path)
    if cfg in _REGISTERED:
        target = create_model(_REGISTERED[cfg], corr_implementation=impl)
    else:
        target = create_model("raft_stereo", corr_implementation=impl, **spec["args"])
    assert set(target.state_dict()) == set(spec["keys"])  # same key names as the authors
    return load_checkpoint(path, model=target)


@pytest.mark.parametrize("impl", ["reg", "alt"])
@pytest.mark.parametrize("cfg", ["default", "realtime", "instance_sf3", "group_1gru"])
def test_parity_with_authors(parity, cfg, impl, tmp_path):
    meta, ref = parity
    model = _authors_model(meta, cfg, impl, tmp_path)
    left, right, iters = ref["left"], ref["right"], meta["iters"]
    with torch.no_grad():
        test = model(left, right, iters=iters)  # eval mode, seeded running statistics
        model.train()
        train = model(left, right, iters=iters)
    expect = -ref[f"{cfg}.{impl}.train"]  # iters,B,1,H,W, sign flipped
    assert len(train.disp_iters) == iters
    for i in range(iters):
        assert (train.disp_iters[i] - expect[i]).abs().max() < TOL, f"iteration {i}"
    assert (test.disp - -ref[f"{cfg}.{impl}.test_up"]).abs().max() < TOL
    assert (test.aux["disp_lowres_iters"][-1] - -ref[f"{cfg}.{impl}.test_lowres"]).abs().max() < TOL
    assert float(expect.abs().max()) > 1.0  # the fixture is not trivially zero


@pytest.mark.parametrize("cfg", ["default", "realtime"])
def test_parity_with_speed_levers(parity, cfg, tmp_path):
    """upsample_iters=1 (final prediction only) and channels_last weights/inputs: still within 1e-4."""
    meta, ref = parity
    model = _authors_model(meta, cfg, "reg", tmp_path).to(memory_format=torch.channels_last)
    cl = [ref[k].contiguous(memory_format=torch.channels_last) for k in ("left", "right")]
    with torch.no_grad():
        test = model(*cl, iters=meta["iters"], upsample_iters=1)
    assert len(test.disp_iters) == 1
    assert (test.disp - -ref[f"{cfg}.reg.test_up"]).abs().max() < TOL
    assert (test.aux["disp_lowres_iters"][-1] - -ref[f"{cfg}.reg.test_lowres"]).abs().max() < TOL


def test_parity_odd_size_padding_and_init(parity, tmp_path):
    meta, ref = parity
    rt = _authors_model(meta, "realtime", "reg", tmp_path)
    with torch.no_grad():
        odd = rt(ref["odd.left"], ref["odd.right"], iters=meta["iters"])
    assert odd.disp.shape == ref["odd.realtime.reg.test_up"].shape == (1, 1, 45, 110)
    assert (odd.disp - -ref["odd.realtime.reg.test_up"]).abs().max() < TOL
    default = _authors_model(meta, "default", "reg", tmp_path)
    with torch.no_grad():
        out = default(ref["left"], ref["right"], iters=meta["iters"], disp_init=ref["init.disp_init"])
    assert (out.disp - -ref["init.default.reg.test_up"]).abs().max() < TOL
    assert (out.aux["disp_lowres_iters"][-1] - -ref["init.default.reg.test_lowres"]).abs().max() < TOL


def test_rvc_preset_is_the_default_keys_without_context_norm_entries(parity):
    meta, _ = parity
    default = set(meta["configs"]["default"]["keys"])
    norm_keys = {k for k in default if k.startswith("cnet.") and (".norm" in k or ".downsample.1." in k)}
    with torch.device("meta"):
        rvc = create_model("raft_stereo_rvc")
    assert norm_keys and set(rvc.state_dict()) == default - norm_keys


def test_plain_state_dict_is_matched_to_its_registered_config(parity, tmp_path):
    meta, _ = parity
    spec = meta["configs"]["realtime"]
    weights = seeded_state_dict({k: (tuple(s), d) for k, (s, d) in spec["keys"].items()})
    path = tmp_path / "rt.pth"
    torch.save({"module." + k: v for k, v in weights.items()}, path)
    model = load_checkpoint(path)  # no model given: the key shapes identify the preset
    assert model.name == "raft_stereo_realtime" and not model.training
