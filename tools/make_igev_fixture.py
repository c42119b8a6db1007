"""Build the IGEV-Stereo / Selective-IGEV parity fixture from the authors' code.

    python tools/make_igev_fixture.py --igev /path/to/IGEV/IGEV-Stereo \\
        --selective /path/to/Selective-Stereo/Selective-IGEV [--out tests/fixtures]

Each path is a checkout folder holding the authors' ``core/``; their ``IGEVStereo`` is imported
from it at run time and this file contains none of their code. Their ``core/extractor.py``
imports timm (``timm==0.5.4``; an install with ``--no-deps`` is enough, and torchvision may be a
stand-in module) and hard-codes ``pretrained=True``: ``timm.create_model`` is wrapped here to
force ``pretrained=False`` (every weight is overwritten anyway, and nothing is downloaded).
Selective-IGEV's ``core/update.py`` imports ``opt_einsum`` without using it; a stand-in is
installed when it is missing.

Weights, for each configuration below:

1. every state-dict entry = ``seeded_tensor(key, shape, dtype)`` rounded to float16;
2. BatchNorm calibration (so that eval-mode normalisation is neither the identity nor so far off
   that the 3-D hourglass kills the signal): every BatchNorm2d/3d gets ``momentum=None`` and
   reset statistics, their model runs ONE train-mode forward on a calibration pair, then the
   statistics and affine parameters are perturbed (``perturb_bn``, fixed generator) and rounded
   to float16;
3. the disparity feedback is tamed (``TAME``: the disparity head's last conv and the motion
   encoder's disparity conv are scaled down). With plain random weights each iteration's update
   is tens of pixels and the loop is chaotic: the authors' own output then moves by 0.2 px when
   the input moves by 1e-3 grey levels, so no re-implementation could be checked to 1e-3 px.
Only the tensors changed by steps 2 and 3 are stored (``<cfg>.w.<key>``, float16); the test
rebuilds the rest from the key list with ``seeded_tensor``.

Outputs, eval mode, their ``test_mode=False`` call: every iteration's full-resolution
disparity (``<cfg>.iters``: iters,B,1,H,W), the up-sampled initial disparity
(``<cfg>.init_up``) and the 1/4-resolution initial disparity (``<cfg>.init``, recorded from
their ``disparity_regression``). The sensitivity of the fixture is checked the same way: the
run is repeated with their ``build_gwc_volume`` returning zeros and the change is recorded
(``meta[cfg]["zero_volume_change_px"]``): it must be pixels, not 1e-4. An odd-size pair padded
by their ``InputPadder(divis_by=32)`` is run for IGEV in test mode (``odd.*``).
"""
from __future__ import annotations

import argparse
import json
import sys
import types
from pathlib import Path

import numpy as np
import torch

from cststereo.models.checkpoint import seeded_tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_raft_fixture import git_commit, make_pair  # noqa: E402  (the same input generator and commit lookup)

ITERS = 4
TAME = {"update_block.disp_head.conv2.weight": 0.05, "update_block.disp_head.conv2.bias": 0.05,
        "update_block.encoder.convd1.weight": 0.05}
SIZE = (64, 128)
SHIFT = 12  # px: 3 px at 1/4 resolution, inside max_disp
AUTHORS_DEFAULTS = dict(hidden_dims=[128] * 3, corr_implementation="reg", shared_backbone=False, corr_levels=2,
                        corr_radius=4, n_downsample=2, slow_fast_gru=False, n_gru_layers=3, max_disp=96,
                        mixed_precision=False, precision_dtype="float32")
# name -> (family, authors' args overrides, our registered name, our overrides)
CONFIGS = {
    "igev": ("igev", {}, "igev_stereo", dict(max_disp=96)),
    "igev_2gru": ("igev", dict(n_gru_layers=2, hidden_dims=[64] * 3, corr_levels=3, corr_radius=3),
                  "igev_stereo", dict(max_disp=96, n_gru_layers=2, hidden_dims=[64] * 3, corr_levels=3,
                                      corr_radius=3)),
    "selective": ("selective", {}, "selective_igev", dict(max_disp=96)),
    "selective_2gru": ("selective", dict(n_gru_layers=2), "selective_igev", dict(max_disp=96, n_gru_layers=2)),
}
INPUT_DOC = (f"numpy default_rng(20251216): smooth texture (bilinear-upsampled 1/8 noise + fine noise), right = left "
             f"shifted by {SHIFT} px plus noise, rounded to uint8 values, stored as float32; the calibration pair is "
             "the next draw of the same generator")


def import_authors(ref: Path):
    """Import ``core.igev_stereo`` and ``core.utils.utils.InputPadder`` from the checkout ``ref``."""
    import timm

    if not getattr(timm.create_model, "_no_pretrained", False):
        original = timm.create_model

        def create_model(*args, **kwargs):
            kwargs["pretrained"] = False
            return original(*args, **kwargs)

        create_model._no_pretrained = True
        timm.create_model = create_model
    try:
        import opt_einsum  # noqa: F401
    except ImportError:
        sys.modules["opt_einsum"] = types.SimpleNamespace(contract=torch.einsum)
    for name in [m for m in sys.modules if m == "core" or m.startswith("core.")]:
        del sys.modules[name]  # the two checkouts both call their package ``core``
    sys.path.insert(0, str(ref))
    try:
        import core.igev_stereo as igev
        from core.utils.utils import InputPadder
    finally:
        sys.path.remove(str(ref))
    return igev, InputPadder


def perturb_bn(bn: torch.nn.modules.batchnorm._BatchNorm, gen: torch.Generator) -> None:
    """Move calibrated statistics and the affine parameters off their neutral values (in place)."""
    c = bn.num_features
    std = bn.running_var.clamp_min(1e-6).sqrt()
    bn.running_mean += 0.2 * std * torch.randn(c, generator=gen)
    bn.running_var *= 0.6 + 0.8 * torch.rand(c, generator=gen)
    bn.weight.data = 1 + 0.2 * torch.randn(c, generator=gen)
    bn.bias.data = 0.1 * torch.randn(c, generator=gen)


def half(x: torch.Tensor) -> torch.Tensor:
    return x.half().to(x.dtype) if x.is_floating_point() else x


@torch.no_grad()
def build(igev, args: argparse.Namespace, calib_left, calib_right) -> torch.nn.Module:
    model = igev.IGEVStereo(args)
    model.load_state_dict({k: half(seeded_tensor(k, tuple(v.shape), v.dtype)) for k, v in model.state_dict().items()})
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    for m in bns:
        m.momentum = None
        m.reset_running_stats()
    model.train()
    model(calib_left, calib_right, iters=1)
    gen = torch.Generator().manual_seed(7)
    for m in bns:
        perturb_bn(m, gen)
        for t in (m.weight.data, m.bias.data, m.running_mean, m.running_var):
            t.copy_(half(t))
        m.momentum = 0.1
    params = dict(model.named_parameters())
    for key, factor in TAME.items():
        params[key].data.copy_(half(params[key].data * factor))
    return model.eval()


@torch.no_grad()
def run(igev, model, left, right):
    """(iters list, init_up, init at 1/4) of their eval-mode, test_mode=False call."""
    seen = []
    original = igev.disparity_regression

    def record(x, maxdisp):
        out = original(x, maxdisp)
        seen.append(out)
        return out

    igev.disparity_regression = record
    try:
        init_up, preds = model(left, right, iters=ITERS)
    finally:
        igev.disparity_regression = original
    return torch.stack([p.contiguous() for p in preds]), init_up.contiguous(), seen[0].contiguous()


@torch.no_grad()
def zero_volume_change(igev, model, left, right, ref: torch.Tensor) -> float:
    original = igev.build_gwc_volume
    igev.build_gwc_volume = lambda a, b, d, g: original(a, b, d, g) * 0
    try:
        broken, _, _ = run(igev, model, left, right)
    finally:
        igev.build_gwc_volume = original
    return float((broken - ref).abs().mean())


@torch.no_grad()
def noise_change(igev, model, left, right, ref: torch.Tensor) -> float:
    """Largest change of their output when the left image moves by N(0, 1e-3) grey levels (conditioning)."""
    noisy = left + 1e-3 * torch.randn(left.shape, generator=torch.Generator().manual_seed(3))
    moved, _, _ = run(igev, model, noisy, right)
    return float((moved - ref).abs().max())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--igev", type=Path, required=True, help="the authors' IGEV-Stereo folder (holds core/)")
    parser.add_argument("--selective", type=Path, required=True, help="the authors' Selective-IGEV folder")
    parser.add_argument("--igev-commit", default=None, help="gangweiX/IGEV commit, recorded in the fixture")
    parser.add_argument("--selective-commit", default=None, help="Windsrain/Selective-Stereo commit")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "tests" / "fixtures")
    opts = parser.parse_args(argv)
    torch.set_num_threads(1)
    rng = np.random.default_rng(20251216)
    left, right = make_pair(rng, 1, *SIZE, shift=SHIFT)
    calib_left, calib_right = make_pair(rng, 1, *SIZE, shift=SHIFT)
    odd_left, odd_right = make_pair(rng, 1, 45, 110, shift=SHIFT)
    tensors = {"left": left, "right": right, "odd.left": odd_left, "odd.right": odd_right}
    commits = {"igev": opts.igev_commit or git_commit(opts.igev),
               "selective": opts.selective_commit or git_commit(opts.selective)}
    meta = {"iters": ITERS, "inputs": INPUT_DOC, "commits": commits, "configs": {},
            "weights": "seeded_tensor(key) rounded to float16, then BatchNorm calibrated + perturbed (stored, fp16)"}
    paths = {"igev": opts.igev, "selective": opts.selective}
    for name, (family, over, ours, ours_over) in CONFIGS.items():
        igev, InputPadder = import_authors(paths[family])
        args = argparse.Namespace(**{**AUTHORS_DEFAULTS, **over})
        model = build(igev, args, calib_left, calib_right)
        iters, init_up, init = run(igev, model, left, right)
        tensors.update({f"{name}.iters": iters, f"{name}.init_up": init_up, f"{name}.init": init})
        sd = model.state_dict()
        for k, v in sd.items():  # every entry that differs from its seeded value (aliases included)
            if v.is_floating_point() and not torch.equal(v, half(seeded_tensor(k, tuple(v.shape), v.dtype))):
                tensors[f"{name}.w.{k}"] = v.half()
        change = zero_volume_change(igev, model, left, right, iters)
        meta["configs"][name] = {
            "family": family, "model": ours, "overrides": ours_over,
            "args": {k: v for k, v in vars(args).items()},
            "keys": {k: [list(v.shape), str(v.dtype).replace("torch.", "")] for k, v in sd.items()},
            "zero_volume_change_px": change, "input_noise_change_px": noise_change(igev, model, left, right, iters),
            "mean_abs_update_px": float((iters[1:] - iters[:-1]).abs().mean())}
        c = meta["configs"][name]
        print(f"{name}: {len(sd)} keys, final disparity mean {float(iters[-1].mean()):.3f} px, mean update "
              f"{c['mean_abs_update_px']:.3f} px; zeroing the cost volume moves it by {change:.3f} px on average; "
              f"1e-3 input noise by {c['input_noise_change_px']:.2e} px at most")
        if name == "igev":
            padder = InputPadder(odd_left.shape, divis_by=32)
            pl, pr = padder.pad(odd_left, odd_right)
            with torch.no_grad():
                up = model(pl, pr, iters=ITERS, test_mode=True)
            tensors["odd.igev.test_up"] = padder.unpad(up).contiguous()
    from safetensors.torch import save_file

    opts.out.mkdir(parents=True, exist_ok=True)
    save_file({k: (v if v.dtype == torch.float16 else v.float()).contiguous() for k, v in tensors.items()},
              str(opts.out / "igev_parity.safetensors"))
    (opts.out / "igev_parity.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    print(f"wrote {opts.out / 'igev_parity.safetensors'} and igev_parity.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
