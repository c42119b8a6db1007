"""Speed levers of the teacher and the model (issue 12): the exact ones change nothing."""
import pytest
import torch

from cststereo.errors import ConfigError, InputError
from cststereo.models import create_model
from cststereo.selftrain import filters
from cststereo.selftrain import teacher as T
from cststereo.selftrain.teacher import FilterConfig, lowres_ipcf_delta, teacher_pass
from cststereo.types import StereoOutput

OUTPUTS = ("disp", "weight", "w_rc", "w_ic", "w_soft", "sigma", "delta")


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    model = create_model("raft_stereo_tiny", eval_iters=6).eval()
    g = torch.Generator().manual_seed(3)
    left = torch.rand(1, 3, 44, 60, generator=g) * 255  # padded to 64x64; x0.75 -> 33x45 >= 32
    right = torch.roll(left, shifts=-3, dims=3)
    return model, left, right


def test_upsample_iters_keeps_the_last_iterations_only(tiny):
    model, left, right = tiny
    with torch.no_grad():
        full = model(left, right, iters=5)
        part = model(left, right, iters=5, upsample_iters=2)
        last = model(left, right, iters=5, upsample_iters=1)
    assert len(full.disp_iters) == 5 and len(part.disp_iters) == 2 and len(last.disp_iters) == 1
    for a, b in zip(part.disp_iters, full.disp_iters[-2:]):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    torch.testing.assert_close(last.disp, full.disp, atol=1e-5, rtol=0)
    assert len(last.aux["disp_lowres_iters"]) == 5  # the low-res iterations are all still there
    for bad in (0, 6):
        with pytest.raises(InputError, match="upsample_iters"):
            model(left, right, iters=5, upsample_iters=bad)


def test_upsample_iters_in_training_keeps_gradients(tiny):
    model, left, right = tiny
    model.train()
    try:
        out = model(left, right, iters=3, upsample_iters=1)
        out.disp.mean().backward()
        for w in (model.update_block.mask[2].weight, model.cnet.conv1.weight):
            assert w.grad is not None and float(w.grad.abs().sum()) > 0
    finally:
        model.zero_grad(set_to_none=True)
        model.eval()


def test_ipcf_delta_from_the_tail_equals_the_full_list():
    g = torch.Generator().manual_seed(0)
    its = [torch.rand(1, 1, 4, 5, generator=g) * 10 for _ in range(7)]  # n = 7: k = 4..6, P^4..P^7
    full = filters.ipcf_delta(its)
    by_hand = sum((its[k] - its[k - 1]).abs() for k in (4, 5, 6)) / 3  # 0-based P^{k+1} - P^k
    torch.testing.assert_close(full, by_hand)
    torch.testing.assert_close(filters.ipcf_delta(its[-4:], n=7), full)
    torch.testing.assert_close(filters.ipcf_delta(its[-6:], n=7), full)
    with pytest.raises(InputError, match="do not cover"):
        filters.ipcf_delta(its[-3:], n=7)


@pytest.mark.parametrize("cfg", [FilterConfig(), FilterConfig(filter="ipcf", iters=5, norm="px"),
                                 FilterConfig(compute_all=True)], ids=["default", "ipcf-5", "compute_all"])
def test_exact_speed_levers_leave_the_teacher_outputs_unchanged(tiny, cfg):
    """Upsampling only what the filters read (the default): every output within 1e-5."""
    _check_exact_levers(*tiny, cfg)


@pytest.mark.parametrize("name", ["selective_igev_tiny", "igev_stereo_tiny"])
def test_exact_speed_levers_on_igev_models(tiny, name):
    """The same for the IGEV family (its eval pass then also skips the init-disparity upsampling)."""
    _, left, right = tiny
    torch.manual_seed(0)
    model = create_model(name, eval_iters=6, max_disp=64).eval()
    _check_exact_levers(model, left, right, FilterConfig(compute_all=True))


def _check_exact_levers(model, left, right, cfg):
    ref = teacher_pass(model, left, right, FilterConfig(**{**cfg.__dict__, "upsample": "all"}))
    fast = teacher_pass(model, left, right, cfg)
    for k in OUTPUTS:
        a, b = getattr(fast, k), getattr(ref, k)
        assert (a is None) == (b is None), k
        if a is not None:
            torch.testing.assert_close(a, b, atol=1e-5, rtol=0, msg=k)
    for s in ref.preds_by_scale:
        torch.testing.assert_close(fast.preds_by_scale[s], ref.preds_by_scale[s], atol=1e-5, rtol=0)
    for k in ("disp_right", "lrc_diff", "dde_conf"):
        if k in ref.extras:
            torch.testing.assert_close(fast.extras[k], ref.extras[k], atol=1e-5, rtol=0)
    n = cfg.iters or model.eval_iters
    assert ref.n_iters == fast.n_iters == n and len(ref.iters) == n
    assert len(fast.iters) == n - filters.ipcf_index_range(n).start + 1  # what IPCF reads
    for a, b in zip(fast.iters, ref.iters[-len(fast.iters):]):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)


def test_lowres_ipcf_by_hand():
    """Low-res differences x factor, bilinearly upsampled, padding cropped."""
    b, h, w, f = 1, 3, 4, 2
    base = torch.zeros(b, 1, h, w)
    step = torch.zeros(b, 1, h, w)
    step[..., :, 2:] = 1.0  # right half oscillates by 1 low-res px
    its = [base, base + step, base, base + step]  # n = 4: k = 2, 3 -> |P3-P2|, |P4-P3| = step
    pad = (1, 1, 0, 2)  # full padded 6x8 -> output 4x6
    out = StereoOutput(disp=torch.zeros(b, 1, h * f - 2, w * f - 2), disp_iters=[],
                       aux={"disp_lowres_iters": its, "factor": f, "pad": pad})
    delta = lowres_ipcf_delta(out)
    assert delta.shape == (1, 1, 4, 6)
    up = torch.nn.functional.interpolate(step * f, scale_factor=f, mode="bilinear", align_corners=False)
    torch.testing.assert_close(delta, up[..., 0:4, 1:7])
    assert float(delta[0, 0, 0, 0]) == 0.0 and float(delta[0, 0, 0, -1]) == 2.0
    with pytest.raises(InputError, match="ipcf_res=low"):
        lowres_ipcf_delta(StereoOutput(disp=out.disp, disp_iters=[], aux={}))


def test_lowres_ipcf_option_on_the_model(tiny):
    model, left, right = tiny
    full = teacher_pass(model, left, right, FilterConfig())
    low = teacher_pass(model, left, right, FilterConfig(ipcf_res="low"))
    torch.testing.assert_close(low.disp, full.disp, atol=1e-5, rtol=0)  # P^O is the same
    torch.testing.assert_close(low.w_rc, full.w_rc, atol=1e-5, rtol=0)
    assert len(low.iters) == 1 and low.delta.shape == full.delta.shape
    # the same statistic at a coarser resolution (random weights here): related, not equal
    c = torch.corrcoef(torch.stack([low.delta.flatten(), full.delta.flatten()]))[0, 1]
    assert 0.25 < c < 0.999
    with pytest.raises(ConfigError, match="ipcf_res"):
        FilterConfig(ipcf_res="half")


def test_selection_score_unchanged_by_final_only_upsampling(tiny):
    from types import SimpleNamespace

    from cststereo.selftrain.selection import SelectionConfig, score_prediction, unsupervised_score
    from cststereo.selftrain.teacher import predict_right

    model, left, right = tiny
    ds = [SimpleNamespace(left=left[0], right=right[0], name="a")]
    got = unsupervised_score(model, ds, iters=4)["score"]
    with torch.no_grad():
        d_l = model(left, right, iters=4).disp  # every iteration upsampled
    expect = score_prediction(left, right, d_l, predict_right(model, left, right, 4), SelectionConfig())
    assert got == pytest.approx(float(expect), abs=1e-5)


def test_tiny_training_weights_are_flushed_to_zero():
    """Weights < 1e-12 become 0 (no subnormal gradients); the diagnostic maps keep their values."""
    from test_teacher import H, W, FakeStereo, make_pair

    green = torch.linspace(0, 255, W).expand(H, W)  # iteration differences 0..10 px
    left, right = make_pair(5.0, green)
    out = teacher_pass(FakeStereo(osc=5.0), left, right, FilterConfig(filter="ipcf", norm="px"))
    tiny = out.w_ic < T.WEIGHT_FLOOR
    assert bool(tiny.any()) and bool((out.w_ic[tiny] > 0).any())  # subnormal weights do occur
    assert torch.equal(out.weight, torch.where(tiny, torch.zeros_like(out.w_ic), out.w_ic))
