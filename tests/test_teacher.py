"""Teacher passes against a fake model whose disparity is known."""
import numpy as np
import pytest
import torch
import torch.nn as nn

from cststereo.config import from_dict
from cststereo.errors import ConfigError, InputError
from cststereo.losses import selftrain_loss
from cststereo.selftrain.filters import dde_from_features, soft_weight
from cststereo.selftrain.teacher import (FilterConfig, dde_from_output, multiscale_predict, normalised_stats,
                                         predict_right, teacher_pass)
from cststereo.types import StereoOutput

H, W = 16, 24  # W * 1.5 and W * 0.75 are whole


class FakeStereo(nn.Module):
    """Reads the disparity from the left image's red channel (px of a ref_width-wide image).

    Output at input width w: red * w / ref_width * gain + bias (bias in px of the input), iterations
    P^k = final + amp * ((-1) ** (n - k) - 1) with amp = osc * green / 255, so every adjacent
    difference is 2 * amp. In training mode it adds 100 px (a teacher must never run like that).
    """

    def __init__(self, ref_width=W, bias=0.0, osc=0.0, max_disp=None, features=False):
        super().__init__()
        self.gain = nn.Parameter(torch.tensor(1.0))
        self.bn = nn.BatchNorm2d(1)
        self.ref_width, self.bias, self.osc, self.features = ref_width, bias, osc, features
        self.eval_iters, self.train_iters, self.divisor = 6, 3, 8
        if max_disp is not None:
            self.max_disp = max_disp
        self.calls = []

    def forward(self, left, right, iters=None):
        n = iters or (self.train_iters if self.training else self.eval_iters)
        self.calls.append({"training": self.training, "size": tuple(left.shape[-2:]), "iters": n,
                           "left": left, "right": right})
        final = self.gain * left[:, :1] * (left.shape[-1] / self.ref_width) + self.bias
        if self.training:
            final = final + 100.0
        amp = self.osc * left[:, 1:2] / 255.0
        its = [final + amp * ((-1.0) ** (n - k) - 1.0) for k in range(1, n + 1)]
        aux = {}
        if self.features:
            g = torch.Generator().manual_seed(left.shape[-1])
            shape = (left.shape[0], 4, left.shape[-2] // 4, left.shape[-1] // 4)
            aux = {"fmap1": torch.randn(shape, generator=g), "fmap2": torch.randn(shape, generator=g),
                   "factor": 4, "pad": (0, 0, 0, 0)}
        return StereoOutput(disp=its[-1], disp_iters=its, aux=aux)


def make_pair(red, green=None, batch=1):
    left = torch.zeros(batch, 3, H, W)
    left[:, 0] = red
    if green is not None:
        left[:, 1] = green
    return left, torch.full((batch, 3, H, W), 50.0)


def test_constant_disparity_agrees_at_every_scale():
    model = FakeStereo()
    left, right = make_pair(7.0)
    preds = multiscale_predict(model, left, right, scales=(1.5, 1.0, 0.75))
    assert [c["size"] for c in model.calls] == [(24, 36), (16, 24), (12, 18)]
    for p in preds:
        assert p.shape == (1, 1, H, W)
        torch.testing.assert_close(p, torch.full_like(p, 7.0))


def test_ramp_disparity_agrees_in_the_interior():
    model = FakeStereo()
    x = torch.arange(W, dtype=torch.float32)
    y = torch.arange(H, dtype=torch.float32).view(-1, 1)
    left, right = make_pair(2.0 + 0.3 * x + 0.1 * y)
    preds = multiscale_predict(model, left, right, scales=(1.5, 1.0, 0.75))
    inner = (slice(None), slice(None), slice(2, -2), slice(2, -2))
    torch.testing.assert_close(preds[0][inner], preds[1][inner], atol=1e-4, rtol=0)
    # the antialiased shrink is not exactly linear on a ramp (off-centre discrete kernel): ~5e-3 px
    torch.testing.assert_close(preds[2][inner], preds[1][inner], atol=2e-2, rtol=0)


def test_back_scaling_divides_by_s():
    """bias b px at every input size -> b / s px after back-scaling; sigma against numpy."""
    bias, c = 1.2, 7.0
    model = FakeStereo(bias=bias)
    left, right = make_pair(c)
    out = teacher_pass(model, left, right, FilterConfig(norm="px"))
    for s, p in out.preds_by_scale.items():
        torch.testing.assert_close(p, torch.full_like(p, c + bias / s))
    vals = np.array([c + bias / s for s in (1.5, 1.0, 0.75)])
    torch.testing.assert_close(out.sigma, torch.full((1, 1, H, W), float(vals.var())))
    torch.testing.assert_close(out.w_rc, soft_weight(out.sigma, 5.0, 2.0))


def test_teacher_pass_iterations_weights_and_modes():
    model = FakeStereo(osc=0.4)
    green = torch.linspace(0, 255, W).expand(H, W)
    left, right = make_pair(5.0, green, batch=2)
    out = teacher_pass(model, left, right, FilterConfig(norm="px"))
    amp = 0.4 * green / 255.0
    assert len(out.iters) == model.eval_iters and all(c["iters"] == 6 for c in model.calls)
    torch.testing.assert_close(out.disp, out.iters[-1])
    torch.testing.assert_close(out.delta[0, 0], 2 * amp)
    torch.testing.assert_close(out.w_ic, soft_weight(out.delta, 10.0, 0.5))
    torch.testing.assert_close(out.w_soft, out.w_rc * out.w_ic)
    torch.testing.assert_close(out.weight, out.w_soft)
    assert out.stats()["mean_w_soft"] == pytest.approx(float(out.w_soft.mean()))
    hard = teacher_pass(model, left, right, FilterConfig(mode="hard", norm="px"))
    assert torch.equal(hard.weight, (out.w_soft > 0.5).float())


def test_disparity_normalised_weights_by_hand_and_scale_free():
    """norm=disparity: the paper's eps/tau apply at ref_disp px and scale with d (delta) and d^2 (sigma)."""
    model = FakeStereo(osc=0.4, bias=0.8)
    green = torch.linspace(0, 255, W).expand(H, W)
    left, right = make_pair(25.0, green)
    cfg = FilterConfig(norm="disparity", ref_disp=40.0)
    out = teacher_pass(model, left, right, cfg)
    k = 40.0 / out.disp.clamp_min(2.0)
    torch.testing.assert_close(out.w_ic, soft_weight(out.delta * k, 10.0, 0.5))
    torch.testing.assert_close(out.w_rc, soft_weight(out.sigma * k * k, 5.0, 2.0))
    torch.testing.assert_close(out.w_soft, out.w_rc * out.w_ic)
    px = teacher_pass(model, left, right, FilterConfig(norm="px"))
    torch.testing.assert_close(px.delta, out.delta)  # the raw statistics do not change
    assert not torch.allclose(px.w_soft, out.w_soft)
    # a resize by s scales d, delta by s and sigma by s^2: the weights stay the same
    sig, dlt, d = out.sigma, out.delta, out.disp
    for s in (0.5, 2.0):
        a = normalised_stats(sig * s * s, dlt * s, d * s, cfg)
        b = normalised_stats(sig, dlt, d, cfg)
        torch.testing.assert_close(a[0], b[0])
        torch.testing.assert_close(a[1], b[1])


def test_single_pass_when_mrpcf_not_needed():
    model = FakeStereo()
    left, right = make_pair(3.0)
    out = teacher_pass(model, left, right, FilterConfig(filter="ipcf"))
    assert len(model.calls) == 1 and out.w_rc is None and out.w_soft is None
    assert list(out.preds_by_scale) == [1.0]
    assert torch.equal(out.weight, out.w_ic)
    model.calls.clear()
    none = teacher_pass(model, left, right, FilterConfig(mode="none"))
    assert len(model.calls) == 1 and torch.equal(none.weight, torch.ones(1, 1, H, W))
    model.calls.clear()
    teacher_pass(model, left, right, FilterConfig(mode="none", compute_all=True))
    assert len(model.calls) == 4  # three scales + the right-view pass


def test_no_grad_and_modes_restored():
    teacher, student = FakeStereo(), FakeStereo()
    teacher.train()
    teacher.bn.eval()  # a frozen submodule must stay frozen
    left, right = make_pair(4.0)
    out = teacher_pass(teacher, left, right, FilterConfig(scales=(1.0, 0.75)))
    assert all(not c["training"] for c in teacher.calls)
    assert teacher.training and not teacher.bn.training
    for t in [out.disp, out.weight, out.w_rc, out.w_ic, *out.iters, *out.preds_by_scale.values()]:
        assert not t.requires_grad and t.dtype == torch.float32
    torch.testing.assert_close(out.disp, torch.full((1, 1, H, W), 4.0))  # eval path, no +100
    student.train()
    pred = student(left, right)
    loss, _ = selftrain_loss(pred.disp_iters, out.disp, out.weight)
    loss.backward()
    assert teacher.gain.grad is None and student.gain.grad is not None


def test_fp32_inputs_under_autocast():
    model = FakeStereo()
    left, right = make_pair(6.0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = teacher_pass(model, left.double(), right.double(), FilterConfig())
    assert all(c["left"].dtype == torch.float32 for c in model.calls)
    assert out.disp.dtype == torch.float32


def test_predict_right_mirrors_and_swaps():
    model = FakeStereo()
    left, right = make_pair(3.0)
    right[:, 0] = torch.arange(W, dtype=torch.float32)  # the fake reads its "left" input's red
    d_right = predict_right(model, left, right)
    torch.testing.assert_close(d_right, right[:, :1])
    call = model.calls[-1]
    assert torch.equal(call["left"], right.flip(-1)) and torch.equal(call["right"], left.flip(-1))


def test_lrc_filter_on_a_consistent_plane():
    model = FakeStereo()
    left, right = make_pair(3.0)
    right[:, 0] = 3.0
    out = teacher_pass(model, left, right, FilterConfig(filter="lrc", mode="hard"))
    assert torch.all(out.weight[..., 3:] == 1) and torch.all(out.weight[..., :3] == 0)
    assert torch.all(out.extras["lrc_diff"][..., 3:] == 0)


def test_dde_filter_reads_the_output_features():
    model = FakeStereo(features=True)
    left, right = make_pair(2.0)
    out = teacher_pass(model, left, right, FilterConfig(filter="dde"))
    ref = model.eval()(left, right)
    d_low = torch.nn.functional.avg_pool2d(ref.disp, 4) / 4
    expect = dde_from_features(ref.aux["fmap1"], ref.aux["fmap2"], d_low, 4)
    torch.testing.assert_close(out.extras["dde_conf"], expect)
    torch.testing.assert_close(out.weight, expect)
    pct = teacher_pass(model, left, right, FilterConfig(filter="dde", dde_rule="percentile",
                                                        dde_percentile=25.0, mode="hard"))
    assert float(pct.weight.mean()) >= 0.25 and set(pct.weight.unique().tolist()) <= {0.0, 1.0}


def test_dde_from_output_with_padding():
    g = torch.Generator().manual_seed(3)
    f1, f2 = torch.randn(1, 4, 3, 5, generator=g), torch.randn(1, 4, 3, 5, generator=g)
    disp = torch.rand(1, 1, 10, 17, generator=g) * 8  # padded to 12 x 20 by (1, 2, 0, 2)
    out = StereoOutput(disp=disp, disp_iters=[disp], aux={"fmap1": f1, "fmap2": f2, "factor": 4,
                                                           "pad": (1, 2, 0, 2)})
    d_low = torch.nn.functional.avg_pool2d(torch.nn.functional.pad(disp, (1, 2, 0, 2), mode="replicate"), 4) / 4
    expect = dde_from_features(f1, f2, d_low, 4, pad=(1, 2, 0, 2))
    torch.testing.assert_close(dde_from_output(out), expect)
    assert expect.shape == (1, 1, 10, 17)
    low = torch.rand(1, 1, 3, 5, generator=g)
    out.aux["disp_lowres_iters"] = [low * 0, low]
    torch.testing.assert_close(dde_from_output(out), dde_from_features(f1, f2, low, 4, pad=(1, 2, 0, 2)))
    out.aux["corr_scale"] = 2.0
    torch.testing.assert_close(dde_from_output(out),
                               dde_from_features(f1, f2, low, 4, pad=(1, 2, 0, 2), corr_scale=2.0))
    assert not torch.allclose(dde_from_output(out), dde_from_features(f1, f2, low, 4, pad=(1, 2, 0, 2)))
    out.aux["pad"] = (0, 0, 0, 0)
    with pytest.raises(InputError, match="pad"):
        dde_from_output(out)
    with pytest.raises(InputError, match="fmap1"):
        dde_from_output(StereoOutput(disp=disp, disp_iters=[disp]))


def test_cap_exceed_fraction_is_logged():
    model = FakeStereo(max_disp=10)
    left, right = make_pair(8.0)
    left[..., : W // 2] = 0.0  # half the image at 0 px
    out = teacher_pass(model, left, right, FilterConfig())
    assert out.extras["cap_exceed_frac"] == pytest.approx(0.5)  # 8 * 1.5 >= 10


def test_filter_config_defaults_and_validation():
    cfg = FilterConfig()
    assert (cfg.scales, cfg.eps_rc, cfg.tau_rc, cfg.eps_ic, cfg.tau_ic) == ((1.5, 1.0, 0.75), 5.0, 2.0, 10.0, 0.5)
    assert (cfg.mode, cfg.filter, cfg.lrc_threshold) == ("soft", "both", 1.0)
    assert from_dict(FilterConfig, {"scales": "2,1,0.5"}).scales == (2.0, 1.0, 0.5)
    with pytest.raises(ConfigError, match="allowed"):
        from_dict(FilterConfig, {"scale": [1.0]})
    with pytest.raises(ConfigError, match="1.0"):
        FilterConfig(scales=(2.0, 0.5))
    with pytest.raises(ConfigError):
        from_dict(FilterConfig, {"mode": "medium"})
    with pytest.raises(InputError):
        teacher_pass(FakeStereo(), torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 9))
    small = FakeStereo()
    small.min_size = 13
    with pytest.raises(InputError, match="scale 0.75"):
        teacher_pass(small, *make_pair(1.0))
