"""Build the CREStereo parity fixture from the PyTorch port's code.

    python tools/make_crestereo_fixture.py /path/to/CREStereo-Pytorch-checkout [--out tests/fixtures]

The port's ``nets.crestereo.CREStereo`` (ibaiGorordo/CREStereo-Pytorch) is imported at run time
from the checkout given on the command line; this file contains none of its code.

Weights: EVERY state-dict entry is ``cststereo.models.checkpoint.seeded_tensor(key, shape)``
(so the test rebuilds them from the key list alone), except that ``update_block.flow_head.conv2``
(weight and bias) is multiplied by ``FLOW_GAIN`` so that the flows reach a few pixels (the
fact sheet: otherwise sign and sampling errors hide); the LayerNorm affine parameters are
random through ``seeded_tensor`` already (1 + 0.1 n and 0.05 n).

Runs (CPU, float32, ``ITERS`` iterations, the port called by keyword as its signature differs
from MegEngine's), the images fed to the port in BGR (the stored pair is RGB, as the package's
input):

* ``single``: one call, ``flow_init=None``: every prediction (2*(ITERS//2) + ITERS, each B,2,H,W);
* ``two_pass``: the official protocol of the port's ``test_model.inference``: ``pass1`` on both
  images resized to H/2 x W/2 (bilinear, align_corners=True), then ``pass2`` at full size with
  ``flow_init`` = pass 1's last prediction;
* ``init``: one call with ``flow_init`` = [d, 0] at 1/4 resolution (``init.disp_init`` = d).

Stored values are the port's outputs as returned: POSITIVE disparity in channel 0, y in channel 1.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_raft_fixture import git_commit, make_pair  # noqa: E402

from cststereo.models.checkpoint import seeded_tensor  # noqa: E402

ITERS = 4
FLOW_GAIN = 2.0
GAIN_KEYS = ("update_block.flow_head.conv2.weight", "update_block.flow_head.conv2.bias")
INPUT_DOC = ("tools/make_raft_fixture.make_pair(numpy default_rng(20260601), 2, 64, 128, shift=6): smooth "
             "texture, right = left shifted by 6 px plus noise, integer values 0..255 stored as float32, RGB")


def fixture_weights(shapes: dict[str, tuple[int, ...]]) -> dict[str, torch.Tensor]:
    """The fixture's weights for the key -> shape map (see the module docstring)."""
    out = {k: seeded_tensor(k, tuple(s)) for k, s in shapes.items()}
    for k in GAIN_KEYS:
        out[k] = out[k] * FLOW_GAIN
    return out


def import_port(ref: Path):
    sys.path.insert(0, str(ref))
    from nets.crestereo import CREStereo

    return CREStereo


def half(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=(x.shape[2] // 2, x.shape[3] // 2), mode="bilinear", align_corners=True)


@torch.no_grad()
def run(CREStereo, left: torch.Tensor, right: torch.Tensor, rng: np.random.Generator) -> tuple[dict, dict]:
    model = CREStereo(max_disp=256, mixed_precision=False, test_mode=False)
    shapes = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    model.load_state_dict(fixture_weights(shapes), strict=True)
    model.eval()
    l_bgr, r_bgr = left.flip(1), right.flip(1)
    t = {"left": left, "right": right}
    t["single"] = torch.stack(model(l_bgr, r_bgr, flow_init=None, iters=ITERS))
    pass1 = model(half(l_bgr), half(r_bgr), flow_init=None, iters=ITERS)
    t["two_pass.pass1"] = torch.stack(pass1)
    t["two_pass.pass2"] = torch.stack(model(l_bgr, r_bgr, flow_init=pass1[-1], iters=ITERS))
    b, _, h, w = left.shape
    d = torch.from_numpy(2 + 3 * rng.random((b, 1, h // 4, w // 4), dtype=np.float32))
    t["init.disp_init"] = d
    t["init"] = torch.stack(model(l_bgr, r_bgr, flow_init=torch.cat([d, torch.zeros_like(d)], 1), iters=ITERS))
    keys = {k: [list(s), "float32"] for k, s in shapes.items()}
    return t, keys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("ref", type=Path, help="path of the CREStereo-Pytorch checkout (holds nets/)")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "tests" / "fixtures")
    parser.add_argument("--commit", default=None, help="the port's commit, recorded in the fixture")
    opts = parser.parse_args(argv)
    torch.set_num_threads(1)
    CREStereo = import_port(opts.ref)
    rng = np.random.default_rng(20260601)
    left, right = make_pair(rng, 2, 64, 128, shift=6)
    tensors, keys = run(CREStereo, left, right, rng)
    for name in ("single", "two_pass.pass1", "two_pass.pass2", "init"):
        v = tensors[name]
        print(f"{name}: {tuple(v.shape)}, |x| mean {float(v[:, :, 0].abs().mean()):.2f} px, "
              f"|y| mean {float(v[:, :, 1].abs().mean()):.2f} px")
    meta = {"iters": ITERS, "flow_gain": FLOW_GAIN, "gain_keys": list(GAIN_KEYS), "keys": keys,
            "commit": opts.commit or git_commit(opts.ref), "repo": "ibaiGorordo/CREStereo-Pytorch",
            "inputs": INPUT_DOC, "weights": "seeded_tensor(key, shape) for every entry, gain_keys x flow_gain",
            "values": "the port's outputs: positive disparity in channel 0, its y component in channel 1"}
    from safetensors.torch import save_file

    opts.out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.float().contiguous() for k, v in tensors.items()}, str(opts.out / "crestereo_parity.safetensors"))
    (opts.out / "crestereo_parity.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    print(f"wrote {opts.out / 'crestereo_parity.safetensors'} and crestereo_parity.json")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
