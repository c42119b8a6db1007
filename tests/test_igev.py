"""IGEV-Stereo / Selective-IGEV: parity with the authors' code, checkpoints, options, DDE.

The fixture (tests/fixtures/igev_parity.*) was produced by tools/make_igev_fixture.py from the
authors' code (gangweiX/IGEV e61a675, Windsrain/Selective-Stereo c39acbf): every weight is
``seeded_tensor(key)`` rounded to fp16 except the calibrated BatchNorm2d/3d tensors and the two
tamed disparity-feedback convs, which are stored. Here the weights are rebuilt, written as a
``module.``-prefixed .pth like the authors' releases, loaded with ``load_checkpoint`` and run.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from cststereo.errors import ConfigError, InputError
from cststereo.models import create_model, load_checkpoint
from cststereo.models import igev_stereo as igev_module
from cststereo.models.checkpoint import seeded_tensor
from cststereo.models.igev_blocks import GeoEncodingLookup, context_upsample, gwc_volume
from cststereo.selftrain import filters
from cststereo.selftrain.teacher import FilterConfig, dde_from_output, teacher_pass

FIXTURES = Path(__file__).parent / "fixtures"
TOL = 1e-3  # px; the authors' own fp32 output moves by up to 2e-4 px across thread counts


@pytest.fixture(scope="module")
def fixture():
    meta = json.loads((FIXTURES / "igev_parity.json").read_text())
    return meta, load_file(str(FIXTURES / "igev_parity.safetensors"))


def fixture_weights(meta, ref, cfg: str) -> dict[str, torch.Tensor]:
    """The authors' state dict of configuration ``cfg`` (their key names, no prefix)."""
    out = {}
    for key, (shape, dtype) in meta["configs"][cfg]["keys"].items():
        v = seeded_tensor(key, tuple(shape), getattr(torch, dtype))
        out[key] = v.half().float() if v.is_floating_point() else v
    prefix = f"{cfg}.w."
    out.update({k[len(prefix):]: v.float() for k, v in ref.items() if k.startswith(prefix)})
    return out


@pytest.fixture(scope="module")
def authors_pth(fixture, tmp_path_factory):
    """cfg -> path of a module.-prefixed .pth of its weights, like the authors' releases (written once)."""
    meta, ref = fixture
    folder, cache = tmp_path_factory.mktemp("igev_pth"), {}

    def get(cfg: str) -> Path:
        if cfg not in cache:
            cache[cfg] = folder / f"{cfg}.pth"
            torch.save({"module." + k: v for k, v in fixture_weights(meta, ref, cfg).items()}, cache[cfg])
        return cache[cfg]

    return get


@pytest.fixture(scope="module")
def loaded(fixture, authors_pth):
    """cfg -> our model of the fixture's configuration, loaded from that .pth (built once, eval mode)."""
    meta, _ = fixture
    cache = {}

    def get(cfg: str):
        if cfg not in cache:
            spec = meta["configs"][cfg]
            cache[cfg] = load_checkpoint(authors_pth(cfg), model=create_model(spec["model"], **spec["overrides"]))
        return cache[cfg]

    return get


# ---------------------------------------------------------------------- parity
@pytest.mark.parametrize("cfg", ["igev", "igev_2gru", "selective", "selective_2gru"])
def test_parity_with_authors_every_iteration_and_init(fixture, loaded, cfg):
    meta, ref = fixture
    model = loaded(cfg)
    assert not model.training
    with torch.no_grad():
        out = model(ref["left"], ref["right"], iters=meta["iters"])
    expect = ref[f"{cfg}.iters"]
    assert len(out.disp_iters) == meta["iters"] == expect.shape[0]
    for i in range(meta["iters"]):
        assert (out.disp_iters[i] - expect[i]).abs().max() < TOL, f"iteration {i}"
    assert (out.aux["init_disp"] - ref[f"{cfg}.init"]).abs().max() < TOL
    assert (out.aux["init_disp_up"] - ref[f"{cfg}.init_up"]).abs().max() < TOL
    # the fixture is not trivial: the iterations move, the output is pixels away from zero
    assert float((expect[-1] - expect[0]).abs().mean()) > 0.1 and float(expect.abs().mean()) > 5


@pytest.mark.parametrize("cfg", ["igev", "selective"])
def test_upsample_only_the_last_iterations_like_the_authors_test_mode(fixture, loaded, cfg):
    """upsample_iters=k (the authors' test_mode for k=1) keeps the fixture's last k iterations and,
    in eval mode, leaves out init_disp_up; the low-resolution iterations are all still there."""
    meta, ref = fixture
    model, expect = loaded(cfg), ref[f"{cfg}.iters"]
    with torch.no_grad():
        for k in (1, 2):
            out = model(ref["left"], ref["right"], iters=meta["iters"], upsample_iters=k)
            assert len(out.disp_iters) == k and "init_disp_up" not in out.aux
            assert len(out.aux["disp_lowres_iters"]) == meta["iters"]
            for j in range(k):
                assert (out.disp_iters[j] - expect[meta["iters"] - k + j]).abs().max() < TOL
    model = copy.deepcopy(model).train()  # a copy: train-mode batch norm moves its statistics
    out = model(ref["left"], ref["right"], iters=2, upsample_iters=1)  # training keeps what its loss needs
    assert out.aux["init_disp_up"].shape == out.disp.shape and len(out.disp_iters) == 1


def test_parity_odd_size_padding(fixture, loaded):
    meta, ref = fixture
    model = loaded("igev")
    with torch.no_grad():
        out = model(ref["odd.left"], ref["odd.right"], iters=meta["iters"])
    assert out.disp.shape == ref["odd.igev.test_up"].shape == (1, 1, 45, 110)
    assert (out.disp - ref["odd.igev.test_up"]).abs().max() < TOL


def test_fixture_fails_by_pixels_when_the_cost_volume_is_broken(fixture, loaded, monkeypatch):
    meta, ref = fixture
    model = loaded("selective")
    monkeypatch.setattr(igev_module, "gwc_volume", lambda a, b, d, g: gwc_volume(a, b, d, g) * 0)
    with torch.no_grad():
        out = model(ref["left"], ref["right"], iters=meta["iters"])
    change = float((out.disp - ref["selective.iters"][-1]).abs().mean())
    assert change > 0.5, change  # pixels, not 1e-4 (the authors' own zeroed run moved by ~1.1 px)


# ---------------------------------------------------------------------- checkpoints
def test_authors_checkpoint_loads_by_name_and_by_key_shapes(fixture, authors_pth, loaded):
    meta, ref = fixture
    path = authors_pth("selective")
    by_name = load_checkpoint(path, model="selective_igev")
    assert by_name.name == "selective_igev" and by_name.max_disp == 192  # max_disp changes no weight
    assert all(torch.equal(by_name.state_dict()[k], v) for k, v in loaded("selective").state_dict().items())
    assert load_checkpoint(path).name == "selective_igev"  # the only registered config with these keys
    assert load_checkpoint(authors_pth("igev")).name == "igev_stereo"


def test_wrong_family_and_damaged_checkpoints_name_the_keys(fixture, authors_pth, loaded, tmp_path):
    meta, ref = fixture
    igev_path = authors_pth("igev")
    with pytest.raises(ConfigError, match=r"selective_igev.*missing key.*cam\.fc.*unexpected key.*context_zqr_convs"
                                          r".*fits model 'igev_stereo'"):
        load_checkpoint(igev_path, model="selective_igev")
    with pytest.raises(ConfigError, match=r"igev_stereo.*fits model 'selective_igev'"):
        load_checkpoint(authors_pth("selective"), model="igev_stereo")
    weights = dict(loaded("igev").state_dict())
    del weights["feature.block2.0.0.conv_dw.weight"]
    weights["extra.weight"] = torch.zeros(1)
    torch.save({"module." + k: v for k, v in weights.items()}, tmp_path / "bad.pth")
    with pytest.raises(ConfigError, match=r"1 missing key.*feature\.block2\.0\.0\.conv_dw\.weight.*extra\.weight"):
        load_checkpoint(tmp_path / "bad.pth", model="igev_stereo")


# ---------------------------------------------------------------------- options and bad input
def test_max_disp_and_options_are_validated():
    for bad in (100, 0, 16, 96.0, "192"):
        with pytest.raises(ConfigError, match="max_disp must be a positive multiple of 32"):
            create_model("igev_stereo_tiny", max_disp=bad)
    with pytest.raises(ConfigError, match="n_gru_layers must be 2..3 for selective"):
        create_model("selective_igev_tiny", n_gru_layers=1)
    with pytest.raises(ConfigError, match="unknown option.*feature_dim"):
        create_model("igev_stereo", feature_dim=3)
    m = create_model("igev_stereo_tiny", max_disp=64)
    assert m.max_disp == 64 and m.config["max_disp"] == 64
    assert create_model(m.name, **m.config).config == m.config
    tiny = create_model("selective_igev_tiny")
    assert (tiny.max_disp, tiny.n_gru_layers, tiny.config["hidden_dims"], tiny.train_iters) == (96, 2, [48] * 3, 8)


def test_feature_width_and_compact_context_of_the_tiny_presets(tmp_path):
    """MobileNetV2 x0.5 has timm's rounded widths and about a quarter of the x1 parameters; the
    tiny presets leave out the context layers their 2 GRU levels never read; bad widths are refused;
    a checkpoint written before these options existed (config without them) loads as x1."""
    import json

    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    from cststereo.models import load_checkpoint, save_checkpoint
    from cststereo.models.igev_blocks import MobileNetV2Feature, mobilenet_channels

    # timm's make_divisible(c * 0.5, 8): 16, 8, 16, 16, 32, 48, 80 (0.9 rule lifts 12 -> 16)
    assert [mobilenet_channels(c, 0.5) for c in (32, 16, 24, 32, 64, 96, 160)] == [16, 8, 16, 16, 32, 48, 80]
    assert [mobilenet_channels(c, 1.0) for c in (32, 16, 24, 32, 64, 96, 160)] == [32, 16, 24, 32, 64, 96, 160]
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    wide, half = MobileNetV2Feature(1.0), MobileNetV2Feature(0.5)
    assert wide.out_channels == (48, 64, 192, 160) and half.out_channels == (32, 32, 96, 80)
    assert 0.2 < count(half) / count(wide) < 0.3
    x = torch.rand(2, 3, 64, 96) * 2 - 1
    shapes = [tuple(f.shape) for f in half.eval()(x)]
    assert shapes == [(2, 32, 16, 24), (2, 32, 8, 12), (2, 96, 4, 6), (2, 80, 2, 3)]

    tiny = create_model("selective_igev_tiny")
    assert (tiny.config["feature_width"], tiny.config["full_context"]) == (0.5, False)
    keys = set(tiny.state_dict())
    assert not any(k.startswith(("cnet.layer5.", "cnet.outputs16.")) for k in keys)
    full = create_model("selective_igev_tiny", feature_width=1.0, full_context=True)
    assert {k for k in full.state_dict() if k.startswith(("cnet.layer5.", "cnet.outputs16."))}
    assert count(tiny) < 0.65 * count(full)
    left = torch.rand(1, 3, 64, 96) * 255
    with torch.no_grad():
        assert tiny.eval()(left, torch.roll(left, -3, dims=3), iters=2).disp.shape == (1, 1, 64, 96)
    for bad in (0.1, 3, True, "0.5"):
        with pytest.raises(ConfigError, match="feature_width must be a number"):
            create_model("igev_stereo_tiny", feature_width=bad)

    # an old checkpoint: its stored config has no feature_width / full_context
    path = save_checkpoint(tmp_path / "old.safetensors", full)
    with safe_open(str(path), "pt") as f:
        meta = json.loads(f.metadata()["cststereo"])
    for k in ("feature_width", "full_context"):
        del meta["config"][k]
    save_file(load_file(str(path)), str(tmp_path / "older.safetensors"), metadata={"cststereo": json.dumps(meta)})
    old = load_checkpoint(tmp_path / "older.safetensors")
    assert (old.config["feature_width"], old.config["full_context"], count(old)) == (1.0, True, count(full))


def test_small_images_and_train_mode_batch_of_one_get_clear_errors():
    model = create_model("igev_stereo_tiny").eval()
    left = torch.rand(1, 3, 31, 64) * 255
    with pytest.raises(InputError, match="minimum is 32x32"):
        model(left, left)
    model.train()
    with pytest.raises(InputError, match="batch >= 2"):
        model(torch.rand(1, 3, 32, 32) * 255, torch.rand(1, 3, 32, 32) * 255, iters=1)
    model.freeze_bn()  # the authors' recipe: BatchNorm2d frozen, BatchNorm3d training
    assert all(not m.training for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert all(m.training for m in model.modules() if isinstance(m, torch.nn.BatchNorm3d))
    assert model(torch.rand(1, 3, 32, 32) * 255, torch.rand(1, 3, 32, 32) * 255, iters=1).disp.shape == (1, 1, 32, 32)


# ---------------------------------------------------------------------- building blocks
def test_gwc_volume_and_lookup_against_direct_formulas():
    g = torch.Generator().manual_seed(0)
    f1, f2 = torch.randn(1, 16, 2, 12, generator=g), torch.randn(1, 16, 2, 12, generator=g)
    vol = gwc_volume(f1, f2, 5, 4)
    b, y, x, d, grp = 0, 1, 7, 3, 2
    assert torch.allclose(vol[b, grp, d, y, x], (f1[b, 8:12, y, x] * f2[b, 8:12, y, x - d]).mean())
    assert float(vol[:, :, 4, :, :4].abs().max()) == 0.0  # x - d < 0 reads nothing
    geo = torch.randn(1, 3, 6, 2, 12, generator=g)
    disp = torch.tensor([[[[2.25] * 12, [0.5] * 12]]])
    feats = GeoEncodingLookup(f1, f2, geo, levels=2, radius=1)(disp)  # B, 2*(3+1)*3, h, w
    assert feats.shape == (1, 24, 2, 12)
    # level 0, channel 1, offset +1 at (y=0, x=5): volume at d = 3.25, linear between bins 3 and 4
    assert torch.allclose(feats[0, 1 * 3 + 2, 0, 5], 0.75 * geo[0, 1, 3, 0, 5] + 0.25 * geo[0, 1, 4, 0, 5])
    # level 0 correlation (channels 9..11), offset -1 at (y=1, x=5): x - d - 1 = 3.5, unnormalised dot product
    dots = (f1[0, :, 1, 5:6] * f2[0, :, 1, :]).sum(0)
    assert torch.allclose(feats[0, 9, 1, 5], 0.5 * dots[3] + 0.5 * dots[4], atol=1e-5)
    # level 1 volume is pooled over pairs of bins: d/2 = 1.125 at offset 0 -> bins (2,3) and (4,5) averaged
    pooled = 0.5 * (geo[0, 0, 0::2] + geo[0, 0, 1::2])
    assert torch.allclose(feats[0, 12 + 1, 0, 5], 0.875 * pooled[1, 0, 5] + 0.125 * pooled[2, 0, 5], atol=1e-6)


def test_context_upsample_of_a_constant_is_the_constant():
    disp = torch.full((1, 1, 3, 4), 2.5)
    w = torch.softmax(torch.randn(1, 9, 12, 16), dim=1)
    up = context_upsample(disp, w)
    assert up.shape == (1, 1, 12, 16)
    assert torch.allclose(up[..., 4:8, 4:12], torch.full((1, 1, 4, 8), 2.5), atol=1e-6)  # interior
    assert float(up[0, 0, 0, 0]) < 2.5  # the zero-padded border neighbours pull it down


# ---------------------------------------------------------------------- CST: DDE and the max_disp cap
def test_dde_uses_the_geometry_volume_and_the_cap_share_is_reported():
    torch.manual_seed(0)
    model = create_model("selective_igev_tiny", max_disp=32).eval()
    left = torch.rand(1, 3, 40, 72) * 255
    right = torch.roll(left, -4, dims=3)
    with torch.no_grad():
        out = model(left, right, iters=2)
    conf = dde_from_output(out)
    expect = filters.dde_from_distribution(out.aux["disp_prob"], out.aux["disp_lowres_iters"][-1], 4,
                                           pad=out.aux["pad"])
    assert conf.shape == (1, 1, 40, 72) and torch.equal(conf, expect)
    # independent check of one pixel: the mass of the 3 bins around round(d) of the distribution
    pl, _, pt, _ = out.aux["pad"]
    yy, xx = (pt + 20) // 4, (pl + 30) // 4
    d = float(out.aux["disp_lowres_iters"][-1][0, 0, yy, xx])
    p = out.aux["disp_prob"][0, :, yy, xx]
    k = round(d)
    mass = float(sum(p[j] for j in range(k - 1, k + 2) if 0 <= j < p.numel()))
    assert conf[0, 0, 20, 30].item() == pytest.approx(mass, abs=1e-5)
    # the teacher counts the pixels whose up-scaled disparity reaches max_disp
    cfg = FilterConfig(scales=(2.0, 1.0), mode="soft", filter="dde", iters=2)
    with torch.no_grad():
        res = teacher_pass(model, left, right, cfg)
    share = float((res.disp * 2.0 >= 32).float().mean())
    assert res.extras["cap_exceed_frac"] == pytest.approx(share) and res.stats()["cap_exceed_frac"] == pytest.approx(share)
    with torch.no_grad():
        assert torch.allclose(res.extras["dde_conf"], dde_from_output(model(left, right, iters=2)), atol=1e-6)


# ---------------------------------------------------------------------- trained models
@pytest.mark.parametrize("name", ["igev_stereo_tiny", "selective_igev_tiny"])
def test_briefly_trained_tiny_models_predict_positive_disparity_and_learn(name):
    """A few supervised steps on synthetic pairs (the losses of the tiny-synth recipe): the error on
    held-out pairs falls well below the untrained one and the prediction is positive."""
    from cststereo.data.registry import build_dataset
    from cststereo.losses import init_disparity_loss, sequence_loss

    train = build_dataset("synthetic", preset="source", n=4, size=(64, 128), seed=11)
    test = build_dataset("synthetic", preset="source", n=2, size=(64, 128), seed=4243)
    stack = lambda ds, k: torch.stack([getattr(ds[i], k) for i in range(len(ds))])  # noqa: E731
    left, right, gt, valid = (stack(train, k) for k in ("left", "right", "disp", "valid"))
    tl, tr, tgt, tvalid = (stack(test, k) for k in ("left", "right", "disp", "valid"))

    def test_epe(model):
        with torch.no_grad():
            d = model.eval()(tl, tr, iters=4).disp
        return float((d - tgt).abs()[tvalid].mean()), float((d > 0).float().mean())

    torch.manual_seed(0)
    model = create_model(name, max_disp=64, train_iters=3)
    before, _ = test_epe(model)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    for _ in range(24):  # 12 steps left the ratio anywhere in 0.43..0.85, by the init
        model.train()
        out = model(left, right)
        loss, _ = sequence_loss(out.disp_iters, gt, valid, max_disp=64)
        loss = loss + init_disparity_loss(out.aux["init_disp_up"], gt, valid, max_disp=64)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after, positive = test_epe(model)
    assert after < 0.6 * before, (before, after)
    assert positive > 0.99


def test_a_wider_geometry_volume_reaches_disparities_beyond_the_checkpoints_range(tmp_path):
    """set_max_disp changes no weight, only the geometry volume's bins (max_disp / 4): the shipped
    tiny model with a 96 px volume cannot reach the pixels of synthetic renders whose disparity
    exceeds 96 px (up to about 150 here), with 192 px it comes several times closer to them; a
    checkpoint saved after the change records the range and reloads to the same output. A range
    that is not a multiple of 32 is refused."""
    from cststereo.data.registry import build_dataset
    from cststereo.models import save_checkpoint

    renders = [build_dataset("synthetic", preset="source_wide", n=4, size=(128, 448), seed=7)[i] for i in range(4)]
    assert all(float((r.disp > 96).float().mean()) > 0.01 for r in renders)
    model = load_checkpoint("selective_igev_tiny-synth")
    errors, outs = {}, {}
    for md in (192, 96):
        model.set_max_disp(md)
        err = []
        for r in renders:
            with torch.no_grad():
                out = model(r.left[None], r.right[None], iters=4)
            err.append(float((out.disp[0] - r.disp)[r.disp > 96].abs().mean()))
        assert out.aux["disp_prob"].shape[1] == md // 4 and model.config["max_disp"] == md
        outs[md], errors[md] = out.disp, sum(err) / len(err)
    assert errors[96] > 40 and errors[192] < 0.4 * errors[96], errors
    path = save_checkpoint(tmp_path / "narrow.safetensors", model)  # saved with the 96 px volume
    again = load_checkpoint(path)
    assert again.max_disp == 96 and again.config["max_disp"] == 96
    with torch.no_grad():
        assert torch.equal(again(renders[-1].left[None], renders[-1].right[None], iters=4).disp, outs[96])
    for bad in (100, 0, True):
        with pytest.raises(ConfigError, match="max_disp"):
            model.set_max_disp(bad)
    assert model.max_disp == 96  # a refused range leaves the model as it was
