"""RAFT-Stereo (Lipson et al., 3DV 2021), checkpoint-compatible with the authors' releases.

Module and parameter names follow the authors' state dict (``cnet``, ``fnet`` or ``conv2``,
``context_zqr_convs``, ``update_block``), so their ``.pth`` files load through
:func:`cststereo.models.load_checkpoint`. The code is an independent implementation; see
``docs`` / reference-models.md for the facts it reproduces.

Conventions inside this module: the state is the authors' x-coordinate ``coords`` of the match in
the right image (B,1,h,w, low-res pixels) and ``flow = coords - x`` is NEGATIVE disparity. The
public output is converted once, in :meth:`RAFTStereo.forward_padded`, to positive disparity.
"""
from __future__ import annotations

from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from cststereo.errors import ConfigError
from cststereo.models.base import StereoModel, check_disp_init
from cststereo.models.blocks import NORMS, BasicEncoder, MultiBasicEncoder, ResidualBlock, freeze_batchnorm2d, lean
from cststereo.models.corr import CORR_IMPLEMENTATIONS
from cststereo.models.registry import preset_builder, register_model
from cststereo.models.update import BasicMultiUpdateBlock


def convex_upsample(flow: torch.Tensor, mask: torch.Tensor, factor: int) -> torch.Tensor:
    """Upsample flow B,C,h,w to B,C,fh,fw as a convex combination of its 3x3 neighbourhood.

    mask: B,9*f*f,h,w logits (channel = k*f*f + dy*f + dx, k the 3x3 neighbour, row-major),
    shared by the C channels. The flow is multiplied by f first (low-res pixels -> full-res
    pixels); outside the map the neighbours are 0 (as in the authors' ``F.unfold`` with zero
    padding).
    """
    b, c, h, w = flow.shape
    weights = torch.softmax(mask.view(b, 1, 9, factor * factor, h * w), dim=2)  # B,1,9,ff,hw
    neigh = F.unfold(factor * flow, [3, 3], padding=1).view(b, c, 9, 1, h * w)
    if torch.is_grad_enabled() and (flow.requires_grad or mask.requires_grad):
        up = (weights * neigh).sum(dim=2)  # B,C,ff,hw
    else:  # inference: accumulate in place, no 9x temporary (measured ~25 % faster)
        up = weights[:, :, 0] * neigh[:, :, 0]
        for k in range(1, 9):
            up.addcmul_(weights[:, :, k], neigh[:, :, k])
    return up.view(b, c, factor, factor, h, w).permute(0, 1, 4, 2, 5, 3).reshape(b, c, factor * h, factor * w)


class RAFTStereo(StereoModel):
    """RAFT-Stereo with the authors' options as explicit keyword arguments.

    hidden_dims: GRU hidden/context widths per level, authors' order (1/4f, 1/2f, 1/f); the
        authors' update block only works with equal widths, so they must be equal.
    encoder_widths: channels of conv1/layer1, layer2, layer3, layer4/5 (authors: 64,96,128,128).
    feature_dim: width of the matching features (authors: 256).
    corr_implementation: "reg" (all-pairs volume) or "alt" (on the fly, memory light).
    divisor: inputs are padded to a multiple of this (the authors' scripts use 32).

    ``aux`` of the output: ``disp_lowres_iters`` (list of B,1,h,w positive disparities in low-res
    pixels, on the PADDED grid), ``factor`` (f = 2**n_downsample), ``fmap1``/``fmap2``
    (B,C,h,w matching features of the PADDED images at 1/f; ``aux["pad"]`` = (left, right, top,
    bottom) padding in input pixels), ``corr_scale`` (1/sqrt(C), the scale of the correlation).
    """

    name = "raft_stereo"
    #: False: in eval mode without autograd only the LAST iteration is upsampled to full size
    #: (``disp_iters`` then holds just the final disparity; the low-res ones are all kept). What
    #: ``predict`` uses when nothing needs every iteration: 23 MB less per iteration at 2000x2900.
    keep_iters = True

    def __init__(self, *, hidden_dims: Sequence[int] = (128, 128, 128), corr_implementation: str = "reg",
                 shared_backbone: bool = False, corr_levels: int = 4, corr_radius: int = 4,
                 n_downsample: int = 2, context_norm: str = "batch", slow_fast_gru: bool = False,
                 n_gru_layers: int = 3, encoder_widths: Sequence[int] = (64, 96, 128, 128),
                 feature_dim: int = 256, train_iters: int = 22, eval_iters: int = 32, divisor: int = 32):
        config = dict(hidden_dims=[int(v) for v in hidden_dims], corr_implementation=corr_implementation,
                      shared_backbone=bool(shared_backbone), corr_levels=int(corr_levels),
                      corr_radius=int(corr_radius), n_downsample=int(n_downsample), context_norm=context_norm,
                      slow_fast_gru=bool(slow_fast_gru), n_gru_layers=int(n_gru_layers),
                      encoder_widths=[int(v) for v in encoder_widths], feature_dim=int(feature_dim),
                      train_iters=int(train_iters), eval_iters=int(eval_iters), divisor=int(divisor))
        _validate(config)
        super().__init__(config)
        c = self.config
        self.n_gru_layers, self.slow_fast_gru = c["n_gru_layers"], c["slow_fast_gru"]
        self.shared_backbone = c["shared_backbone"]
        self.corr_levels, self.corr_radius = c["corr_levels"], c["corr_radius"]
        self.factor = 2 ** c["n_downsample"]
        self.train_iters, self.eval_iters, self.divisor = c["train_iters"], c["eval_iters"], c["divisor"]
        self.min_size = 2 * 2 ** (c["n_downsample"] + self.n_gru_layers - 1)
        hidden, widths = c["hidden_dims"][0], tuple(c["encoder_widths"])

        self.cnet = MultiBasicEncoder(hidden_dim=hidden, norm=c["context_norm"], downsample=c["n_downsample"],
                                      widths=widths)
        self.update_block = BasicMultiUpdateBlock(hidden_dim=hidden, n_gru_layers=self.n_gru_layers,
                                                  corr_channels=self.corr_levels * (2 * self.corr_radius + 1),
                                                  factor=self.factor)
        self.context_zqr_convs = nn.ModuleList(
            [nn.Conv2d(hidden, hidden * 3, 3, padding=1) for _ in range(self.n_gru_layers)])
        if self.shared_backbone:
            self.conv2 = nn.Sequential(ResidualBlock(widths[2], widths[2], norm="instance", stride=1),
                                       nn.Conv2d(widths[2], c["feature_dim"], 3, padding=1))
        else:
            self.fnet = BasicEncoder(output_dim=c["feature_dim"], norm="instance", downsample=c["n_downsample"],
                                     widths=widths)

    @property
    def corr_implementation(self) -> str:
        """The correlation backend, "reg" or "alt" (same weights); settable, kept in ``config``."""
        return self.config["corr_implementation"]

    @corr_implementation.setter
    def corr_implementation(self, value: str) -> None:
        _validate({**self.config, "corr_implementation": value})
        self.config["corr_implementation"] = value

    def freeze_bn(self) -> None:
        """Put every BatchNorm2d in eval mode (the authors' training recipe does this from step 0)."""
        freeze_batchnorm2d(self)

    # ------------------------------------------------------------------ features
    def encode(self, image1: torch.Tensor, image2: torch.Tensor):
        """Normalised images B,3,H,W -> (hidden states, context zqr biases, fmap1, fmap2)."""
        n = self.n_gru_layers
        if lean(image1) and not self.training:  # inference: one image at a time through the encoders
            # (half the memory; in eval mode every norm is per image or fixed: the same values)
            if self.shared_backbone:
                trunk1 = self.cnet.trunk(image1)
                heads, fmap1 = self.cnet.heads(trunk1, n), self.conv2(trunk1)
                del trunk1
                fmap2 = self.conv2(self.cnet.trunk(image2))
            else:
                heads = self.cnet.heads(self.cnet.trunk(image1), n)
                fmap1 = self.fnet(image1)
                fmap2 = self.fnet(image2)
        elif self.shared_backbone:
            both = self.cnet.trunk(torch.cat([image1, image2], dim=0))  # 2B,w3,h,w
            heads = self.cnet.heads(both[: image1.shape[0]], n)
            fmap1, fmap2 = self.conv2(both).chunk(2, dim=0)  # B,D,h,w each
        else:
            heads = self.cnet.heads(self.cnet.trunk(image1), n)
            fmap1, fmap2 = self.fnet(torch.cat([image1, image2], dim=0)).chunk(2, dim=0)
        net = [torch.tanh(h[0]) for h in heads]
        inp = [list(conv(torch.relu(h[1])).chunk(3, dim=1)) for h, conv in zip(heads, self.context_zqr_convs)]
        return net, inp, fmap1.float(), fmap2.float()

    # ------------------------------------------------------------------ iterations
    def forward_padded(self, left: torch.Tensor, right: torch.Tensor, *, iters: int,
                       disp_init: torch.Tensor | None, upsample_iters: int | None = None
                       ) -> tuple[list[torch.Tensor], dict[str, Any]]:
        image1 = 2 * (left / 255.0) - 1.0  # B,3,H,W in [-1, 1]
        image2 = 2 * (right / 255.0) - 1.0
        net, inp, fmap1, fmap2 = self.encode(image1, image2)
        corr_fn = CORR_IMPLEMENTATIONS[self.corr_implementation](fmap1, fmap2, levels=self.corr_levels,
                                                                 radius=self.corr_radius)
        b, _, h, w = fmap1.shape
        coords0 = torch.arange(w, device=fmap1.device, dtype=torch.float32).view(1, 1, 1, w).expand(b, 1, h, w)
        coords1 = coords0
        if disp_init is not None:
            coords1 = coords1 - self._check_init(disp_init, b, h, w)
        flow_iters, up_iters = [], []
        keep = iters if upsample_iters is None else upsample_iters
        if not (self.keep_iters or self.training or torch.is_grad_enabled()):
            keep = 1  # keep_iters=False (predict without confidence): only the last one is upsampled
        first_up = iters - keep
        for it in range(iters):
            coords1 = coords1.detach()
            corr = corr_fn(coords1)  # B,L*(2r+1),h,w
            flow = coords1 - coords0  # B,1,h,w, negative disparity
            if self.slow_fast_gru and self.n_gru_layers == 3:
                net = self.update_block.update_coarse(net, inp, iter32=True, iter16=False)
            if self.slow_fast_gru and self.n_gru_layers >= 2:
                net = self.update_block.update_coarse(net, inp, iter32=self.n_gru_layers == 3, iter16=True)
            net, mask, delta = self.update_block(net, inp, corr, flow, with_mask=it >= first_up)
            coords1 = coords1 + delta
            flow = coords1 - coords0
            flow_iters.append(-flow)
            if mask is not None:  # iterations before the last ``keep`` skip the mask head too
                up_iters.append(-convex_upsample(flow, mask, self.factor))
        aux = {"disp_lowres_iters": flow_iters, "factor": self.factor, "fmap1": fmap1, "fmap2": fmap2,
               "corr_scale": float(fmap1.shape[1]) ** -0.5}
        return up_iters, aux


def _validate(c: dict[str, Any]) -> None:
    """Raise ConfigError for option values the architecture cannot build."""
    if c["corr_implementation"] not in CORR_IMPLEMENTATIONS:
        raise ConfigError(f"corr_implementation {c['corr_implementation']!r} is not one of "
                          f"{', '.join(CORR_IMPLEMENTATIONS)} (reg_cuda/alt_cuda runs use 'reg', same weights)")
    if c["context_norm"] not in NORMS:
        raise ConfigError(f"context_norm {c['context_norm']!r} is not one of {', '.join(NORMS)}")
    if c["n_gru_layers"] not in (1, 2, 3):
        raise ConfigError(f"n_gru_layers must be 1, 2 or 3, got {c['n_gru_layers']}")
    if len(c["hidden_dims"]) != 3 or len(set(c["hidden_dims"])) != 1 or c["hidden_dims"][0] < 1:
        raise ConfigError(f"hidden_dims must be 3 equal positive widths (RAFT-Stereo's update block needs "
                          f"equal widths), got {c['hidden_dims']}")
    if len(c["encoder_widths"]) != 4 or min(c["encoder_widths"]) < 8:
        raise ConfigError(f"encoder_widths must be 4 widths >= 8 (conv1/layer1, layer2, layer3, layer4/5), "
                          f"got {c['encoder_widths']}")
    for key, low in (("n_downsample", 0), ("corr_levels", 1), ("corr_radius", 0), ("feature_dim", 1),
                     ("train_iters", 1), ("eval_iters", 1), ("divisor", 1)):
        if c[key] < low:
            raise ConfigError(f"{key} must be >= {low}, got {c[key]}")
    if c["n_downsample"] > 4:
        raise ConfigError(f"n_downsample must be <= 4, got {c['n_downsample']}")


# ---------------------------------------------------------------------- registered presets
PRESETS: dict[str, dict[str, Any]] = {
    "raft_stereo": {},
    "raft_stereo_realtime": dict(shared_backbone=True, n_downsample=3, n_gru_layers=2, slow_fast_gru=True,
                                 eval_iters=7),
    "raft_stereo_rvc": dict(context_norm="instance"),
    "raft_stereo_tiny": dict(shared_backbone=True, n_downsample=3, n_gru_layers=2, hidden_dims=(48, 48, 48),
                             corr_levels=3, corr_radius=4, context_norm="instance",
                             encoder_widths=(24, 32, 48, 64), feature_dim=128, train_iters=8, eval_iters=12),
}


register_model("raft_stereo", doc="RAFT-Stereo, authors' defaults (sceneflow/middlebury/eth3d releases)")(
    preset_builder(RAFTStereo, PRESETS["raft_stereo"], "RAFT-Stereo defaults"))
register_model("raft_stereo_realtime", doc="RAFT-Stereo realtime release: shared backbone, 1/8, 2 GRUs, "
               "slow-fast, 7 iterations")(preset_builder(RAFTStereo, PRESETS["raft_stereo_realtime"], "RAFT-Stereo realtime"))
register_model("raft_stereo_rvc", doc="RAFT-Stereo with instance-norm context encoder (iraftstereo_rvc release)")(
    preset_builder(RAFTStereo, PRESETS["raft_stereo_rvc"], "RAFT-Stereo RVC"))
register_model("raft_stereo_tiny", doc="slim RAFT-Stereo for the CPU demo (~2 M parameters)")(
    preset_builder(RAFTStereo, PRESETS["raft_stereo_tiny"], "slim RAFT-Stereo"))
