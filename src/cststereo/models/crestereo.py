"""CREStereo (Li et al., CVPR 2022), checkpoint-compatible with the PyTorch port's converted weights.

Module and parameter names follow ibaiGorordo/CREStereo-Pytorch (``fnet``, ``update_block``,
``self_att_fn``, ``cross_att_fn``, ``conv_offset_16``, ``conv_offset_8``; no prefix), so its
``crestereo_eth3d.pth`` loads through :func:`cststereo.models.load_checkpoint`. The code is an
independent implementation of the facts in the shared reference-models.md (sections 4 and 5).

Conventions inside this module: the state is the authors' 2-channel flow (x, y) at the level's
resolution, NEGATIVE in x (the right image is sampled at ``x + flow``); their per-iteration outputs
are the negated, upsampled flow, i.e. POSITIVE disparity in channel 0 (the y channel is kept in
``aux``). Quirks reproduced on purpose (see the docstring of :meth:`CREStereo.cascade`): the
stage hand-offs negate the flow again (megvii-research/CREStereo issue #54), the network reads
BGR images (the package's input is RGB; the channels are flipped inside), the position encoding
keeps LoFTR's "buggy" frequency formula.

Inference protocols (``protocol``, eval mode only; training always runs the single call):

* ``"two_pass"`` (default, the official test script): a pass on the image pair resized to half
  size (bilinear, align_corners) whose final output initialises a full-size pass that runs only
  the 1/4 stage. The padded input must be a multiple of 32 (``divisor``).
* ``"single"``: one cascade from 1/16 (iters/2 at 1/16, iters/2 at 1/8, iters at 1/4).
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from cststereo.errors import ConfigError, InputError
from cststereo.models.base import StereoModel, check_disp_init
from cststereo.models.blocks import InstanceNorm2d, ResidualBlock, init_encoder_weights
from cststereo.models.raft_stereo import convex_upsample
from cststereo.models.registry import preset_builder, register_model

PROTOCOLS = ("two_pass", "single")
GROUPS = 4  # AGCL correlation groups
SEARCH = 9  # window size: 1x9 or 3x3
# The stage hand-offs multiply the (negative) flow by -scale: the sign flips at each hand-off,
# megvii-research/CREStereo issue #54. The released weights were trained with it; kept as is.
HANDOFF_SIGN = -1.0


# ---------------------------------------------------------------------- features
class FeatureEncoder(nn.Module):
    """``fnet``: conv1 7x7/2 + layer1 (s1), layer2 (s2), layer3 (s1) + 1x1 conv2; output at 1/4.

    Instance norm without affine; every residual block has a 1x1 projection (``downsample.0``).
    """

    def __init__(self, *, output_dim: int, widths: Sequence[int]):
        super().__init__()
        w1, w2, w3 = widths
        self.conv1 = nn.Conv2d(3, w1, kernel_size=7, stride=2, padding=3)
        self.norm1 = InstanceNorm2d(w1)
        self.relu1 = nn.ReLU(inplace=True)
        self.layer1 = self._stage(w1, w1, 1)
        self.layer2 = self._stage(w1, w2, 2)
        self.layer3 = self._stage(w2, w3, 1)
        self.conv2 = nn.Conv2d(w3, output_dim, kernel_size=1)
        init_encoder_weights(self)

    @staticmethod
    def _stage(cin: int, cout: int, stride: int) -> nn.Sequential:
        return nn.Sequential(ResidualBlock(cin, cout, norm="instance", stride=stride, project=True),
                             ResidualBlock(cout, cout, norm="instance", stride=1, project=True))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # B,3,H,W -> B,D,H/4,W/4
        x = self.relu1(self.norm1(self.conv1(x)))
        return self.conv2(self.layer3(self.layer2(self.layer1(x))))


# ---------------------------------------------------------------------- attention (LoFTR layer)
class LinearAttentionLayer(nn.Module):
    """One LoFTR encoder layer with linear (elu + 1) attention: ``x + LN2(mlp([x, LN1(merge(attn))]))``."""

    def __init__(self, d_model: int, nhead: int):
        super().__init__()
        self.nhead, self.dim = nhead, d_model // nhead
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * d_model, 2 * d_model, bias=False), nn.ReLU(),
                                 nn.Linear(2 * d_model, d_model, bias=False))
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, source: torch.Tensor) -> torch.Tensor:  # N,L,C and N,S,C -> N,L,C
        n = x.shape[0]
        q = F.elu(self.q_proj(x).view(n, -1, self.nhead, self.dim)) + 1  # N,L,H,D
        k = F.elu(self.k_proj(source).view(n, -1, self.nhead, self.dim)) + 1  # N,S,H,D
        v = self.v_proj(source).view(n, -1, self.nhead, self.dim)
        s = v.shape[1]
        kv = torch.einsum("nshd,nshv->nhdv", k, v / s)  # values / S against fp16 overflow, as the authors
        z = 1 / (torch.einsum("nlhd,nhd->nlh", q, k.sum(dim=1)) + 1e-6)
        msg = torch.einsum("nlhd,nhdv,nlh->nlhv", q, kv, z) * s
        msg = self.norm1(self.merge(msg.reshape(n, -1, self.nhead * self.dim)))
        return x + self.norm2(self.mlp(torch.cat([x, msg], dim=2)))


class AttentionBlock(nn.Module):
    """``self_att_fn`` / ``cross_att_fn``: one layer (key ``layers.0``) applied to both views.

    self: each view attends to itself; cross: view 0 attends to view 1, then view 1 to the
    UPDATED view 0 (the authors' order).
    """

    def __init__(self, d_model: int, nhead: int, kind: str):
        super().__init__()
        self.kind = kind
        self.layers = nn.ModuleList([LinearAttentionLayer(d_model, nhead)])
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def forward(self, f0: torch.Tensor, f1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # f0, f1: B,C,h,w -> the same, attended
        b, c, h, w = f0.shape
        x0, x1 = (f.flatten(2).transpose(1, 2) for f in (f0, f1))  # B,hw,C
        layer = self.layers[0]
        if self.kind == "self":
            x0, x1 = layer(x0, x0), layer(x1, x1)
        else:
            x0 = layer(x0, x1)
            x1 = layer(x1, x0)
        return tuple(x.transpose(1, 2).reshape(b, c, h, w) for x in (x0, x1))


def position_encoding(d_model: int, h: int, w: int, device=None) -> torch.Tensor:
    """LoFTR's sine encoding, 1,C,h,w, with its original ("buggy") frequencies.

    div_term = exp(arange(0, C/2, 2) * ((-ln 1e4 / C) // 2)) (= exp(-k) for C > 9); positions
    start at 1; channels interleave sin x, cos x, sin y, cos y.
    """
    # Python ints: a traced size here would make the exported ONNX graph floor-divide by truncation
    d_model, h, w = int(d_model), int(h), int(w)
    step = (-math.log(10000.0) / d_model) // 2
    div = torch.exp(torch.arange(0, d_model // 2, 2, dtype=torch.float32) * step).view(-1, 1, 1)
    ys = torch.arange(1, h + 1, dtype=torch.float32).view(1, h, 1).expand(1, h, w)
    xs = torch.arange(1, w + 1, dtype=torch.float32).view(1, 1, w).expand(1, h, w)
    pe = torch.zeros(d_model, h, w)
    pe[0::4], pe[1::4] = torch.sin(xs * div), torch.cos(xs * div)
    pe[2::4], pe[3::4] = torch.sin(ys * div), torch.cos(ys * div)
    return pe.unsqueeze(0).to(device)


# ---------------------------------------------------------------------- adaptive group correlation
def window(small: bool, device=None) -> torch.Tensor:
    """The 9 window offsets (dx, dy), ordered by dy then dx: 3x3 when ``small``, else 1x9."""
    ry, rx = (1, 1) if small else (0, 4)
    dy, dx = torch.meshgrid(torch.arange(-ry, ry + 1.0), torch.arange(-rx, rx + 1.0), indexing="ij")
    return torch.stack([dx.reshape(-1), dy.reshape(-1)], dim=-1).to(device)  # 9,2


def sample(img: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    """Bilinear sample of img B,C,H,W at pixel coords B,h,w,2 (x, y); zeros outside.

    The same function as the authors' align_corners=True sampler, written with
    align_corners=False so that it stays defined for a map 1 px wide or high.
    """
    h, w = img.shape[-2:]
    scale = torch.tensor([2.0 / w, 2.0 / h], device=coords.device, dtype=coords.dtype)
    grid = (coords + 0.5) * scale - 1
    return F.grid_sample(img, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def base_grid(b: int, h: int, w: int, device=None) -> torch.Tensor:
    """Pixel coordinates B,h,w,2 (x, y)."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    return torch.stack([xs, ys], dim=-1).to(device).expand(b, h, w, 2)


def group_mean(left: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Per-group channel mean of left * right: B,C,... x B,C,... -> B,GROUPS,..."""
    prod = left * right
    b, c = prod.shape[:2]
    return prod.view(b, GROUPS, c // GROUPS, *prod.shape[2:]).mean(dim=2)


def corr_offset(fmap1: torch.Tensor, fmap2: torch.Tensor, flow: torch.Tensor, offset: torch.Tensor,
                small: bool) -> torch.Tensor:
    """AGCL at 1/16 and 1/8: the window plus learned offsets, sampled bilinearly (zero padding).

    fmap1, fmap2: B,C,h,w; flow: B,2,h,w; offset: B,18,h,w (x0, y0, ..., x8, y8) in px, shared
    by the groups. Returns B,36,h,w, channel = group * 9 + window index.
    """
    b, c, h, w = fmap1.shape
    offs = offset.view(b, SEARCH, 2, h, w).permute(0, 1, 3, 4, 2) + window(small, fmap1.device).view(
        1, SEARCH, 1, 1, 2)  # B,9,h,w,2
    coords = base_grid(b, h, w, fmap1.device) + flow.permute(0, 2, 3, 1)  # B,h,w,2
    coords = (coords.unsqueeze(1) + offs).reshape(b, SEARCH * h, w, 2)
    right = sample(fmap2, coords).view(b, c, SEARCH, h, w)
    return group_mean(fmap1.unsqueeze(2), right).reshape(b, GROUPS * SEARCH, h, w)


def corr_local(fmap1: torch.Tensor, fmap2: torch.Tensor, flow: torch.Tensor, small: bool) -> torch.Tensor:
    """AGCL at 1/4: warp fmap2 by the flow (zero padding), then the window on the warped map with
    replicate padding. Returns B,36,h,w, channel = group * 9 + window index (dy, then dx)."""
    b, c, h, w = fmap1.shape
    warped = sample(fmap2, base_grid(b, h, w, fmap1.device) + flow.permute(0, 2, 3, 1))
    ry, rx = (1, 1) if small else (0, 4)
    padded = F.pad(warped, (rx, rx, ry, ry), mode="replicate")
    taps = [group_mean(fmap1, padded[:, :, i:i + h, j:j + w]) for i in range(2 * ry + 1) for j in range(2 * rx + 1)]
    return torch.stack(taps, dim=2).reshape(b, GROUPS * SEARCH, h, w)


# ---------------------------------------------------------------------- update block
class MotionEncoder(nn.Module):
    """Correlation (36) + flow (2) -> motion features (``dims[4]`` channels, the flow last)."""

    def __init__(self, dims: Sequence[int]):
        super().__init__()
        c1, c2, f1, f2, out = dims
        self.convc1 = nn.Conv2d(GROUPS * SEARCH, c1, 1)
        self.convc2 = nn.Conv2d(c1, c2, 3, padding=1)
        self.convf1 = nn.Conv2d(2, f1, 7, padding=3)
        self.convf2 = nn.Conv2d(f1, f2, 3, padding=1)
        self.conv = nn.Conv2d(c2 + f2, out - 2, 3, padding=1)

    def forward(self, flow: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        cor = F.relu(self.convc2(F.relu(self.convc1(corr))))
        flo = F.relu(self.convf2(F.relu(self.convf1(flow))))
        return torch.cat([F.relu(self.conv(torch.cat([cor, flo], dim=1))), flow], dim=1)


class SepConvGRU(nn.Module):
    """GRU with a horizontal (1x5) then a vertical (5x1) pass, no context biases."""

    def __init__(self, hidden_dim: int, input_dim: int):
        super().__init__()
        cin = hidden_dim + input_dim
        for suffix, k, p in (("1", (1, 5), (0, 2)), ("2", (5, 1), (2, 0))):
            for gate in "zrq":
                setattr(self, f"conv{gate}{suffix}", nn.Conv2d(cin, hidden_dim, k, padding=p))

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        for suffix in "12":
            hx = torch.cat([h, x], dim=1)
            z = torch.sigmoid(getattr(self, f"convz{suffix}")(hx))
            r = torch.sigmoid(getattr(self, f"convr{suffix}")(hx))
            q = torch.tanh(getattr(self, f"convq{suffix}")(torch.cat([r * h, x], dim=1)))
            h = (1 - z) * h + z * q
        return h


class FlowHead(nn.Module):
    """hidden -> 2-channel flow update (x, y)."""

    def __init__(self, input_dim: int, hidden_dim: int):
        super().__init__()
        self.conv1 = nn.Conv2d(input_dim, hidden_dim, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_dim, 2, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(x)))


class UpdateBlock(nn.Module):
    """``update_block``: motion encoder, SepConvGRU, flow head, x4 upsampling mask (x0.25).

    One block serves all three levels.
    """

    def __init__(self, *, hidden_dim: int, motion_dims: Sequence[int], head_dim: int):
        super().__init__()
        self.encoder = MotionEncoder(motion_dims)
        self.gru = SepConvGRU(hidden_dim, motion_dims[4] + hidden_dim)
        self.flow_head = FlowHead(hidden_dim, head_dim)
        self.mask = nn.Sequential(nn.Conv2d(hidden_dim, head_dim, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(head_dim, 16 * 9, 1))

    def forward(self, net, inp, corr, flow):
        """(hidden, context, corr, flow) -> (hidden, mask B,144,h,w, delta flow B,2,h,w)."""
        net = self.gru(net, torch.cat([inp, self.encoder(flow, corr)], dim=1))
        return net, 0.25 * self.mask(net), self.flow_head(net)


# ---------------------------------------------------------------------- the model
def _resize(x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)


class CREStereo(StereoModel):
    """CREStereo with the port's architecture; widths are options (the port's defaults).

    feature_dim: fnet output width D (split D/2 hidden + D/2 context; must divide by 4 groups
        and by ``nhead``). encoder_widths: conv1/layer1, layer2, layer3 (port: 64, 96, 128).
    motion_dims: convc1, convc2, convf1, convf2, motion output (port: 256, 192, 128, 64, 128).
    head_dim: flow-head and mask hidden width (port: 256). nhead: attention heads (port: 8).
    protocol: eval-mode inference, "two_pass" (official) or "single"; settable on the model.
    divisor: padded input size (a multiple of 32 for two_pass, of 16 for single).

    ``aux`` of the output (grids are the PADDED input's; ``aux["pad"]`` the padding):
    ``flow_iters`` (B,2,H,W per prediction of the final pass: channel 0 = disparity, 1 = the
    authors' y component), ``pass1_flow_iters`` (two_pass: the half-size pass, B,2,H/2,W/2 in
    half-size px), ``finest_start`` (index in ``disp_iters`` of the first 1/4-level iteration
    of the final pass: IPCF uses ``disp_iters[finest_start:]``), ``disp_lowres_iters`` (the
    final pass's 1/4 iterations, B,1,H/4,W/4 positive, 1/4 px), ``factor`` (4), ``fmap1`` /
    ``fmap2`` (the final pass's fnet features at 1/4), ``corr_scale`` (1/D: AGCL's correlation
    is a channel mean), ``protocol``.
    """

    name = "crestereo"
    can_skip_upsampling = False  # every level's predictions are upsampled (forward keeps the last ones)

    def __init__(self, *, feature_dim: int = 256, encoder_widths: Sequence[int] = (64, 96, 128), nhead: int = 8,
                 motion_dims: Sequence[int] = (256, 192, 128, 64, 128), head_dim: int = 256,
                 protocol: str = "two_pass", train_iters: int = 10, eval_iters: int = 20, divisor: int = 32):
        config = dict(feature_dim=int(feature_dim), encoder_widths=[int(v) for v in encoder_widths],
                      nhead=int(nhead), motion_dims=[int(v) for v in motion_dims], head_dim=int(head_dim),
                      protocol=protocol, train_iters=int(train_iters), eval_iters=int(eval_iters),
                      divisor=int(divisor))
        _validate(config)
        super().__init__(config)
        c = self.config
        self.factor = 4
        self.hidden_dim = c["feature_dim"] // 2
        self.train_iters, self.eval_iters, self.divisor = c["train_iters"], c["eval_iters"], c["divisor"]
        self.min_size = 32
        d = c["feature_dim"]
        self.fnet = FeatureEncoder(output_dim=d, widths=c["encoder_widths"])
        self.update_block = UpdateBlock(hidden_dim=self.hidden_dim, motion_dims=c["motion_dims"],
                                        head_dim=c["head_dim"])
        self.self_att_fn = AttentionBlock(d, c["nhead"], "self")
        self.cross_att_fn = AttentionBlock(d, c["nhead"], "cross")
        self.conv_offset_16 = nn.Conv2d(d, 2 * SEARCH, 3, padding=1)
        self.conv_offset_8 = nn.Conv2d(d, 2 * SEARCH, 3, padding=1)

    @property
    def protocol(self) -> str:
        """Eval-mode inference protocol, "two_pass" or "single" (kept in ``config``)."""
        return self.config["protocol"]

    @protocol.setter
    def protocol(self, value: str) -> None:
        _validate({**self.config, "protocol": value})
        self.config["protocol"] = value

    def num_predictions(self, iters: int) -> int:
        """len(disp_iters) of a call with ``iters`` in the current mode."""
        cascade = 2 * (iters // 2) + iters
        return cascade + iters if (not self.training and self.protocol == "two_pass") else cascade

    # ------------------------------------------------------------------ one cascade
    def cascade(self, image1: torch.Tensor, image2: torch.Tensor, iters: int,
                flow_init: torch.Tensor | None = None) -> dict[str, Any]:
        """The port's forward on a BGR pair (0..255, H and W multiples of 16).

        flow_init: None (cascade 1/16 -> 1/8 -> 1/4) or the internal (negative) B,2,H/4,W/4 flow
        that starts the 1/4 stage (the only stage then run).
        Returns ``preds`` (list of B,2,H,W positive), ``lowres`` (the 1/4 stage's internal flows),
        ``n_coarse`` (predictions before the 1/4 stage), ``fmap1``, ``fmap2``.

        Per iteration: flow.detach(); correlation with the 1x9 window on even and 3x3 on odd
        iterations; update; 1/16: prediction = -4 * bilinear_x4(convex_x4(flow)); 1/8:
        -2 * bilinear_x2(convex_x4(flow)); 1/4: -convex_x4(flow). Hand-offs (quirk kept):
        next = -(h_next / h_up) * bilinear(convex_x4(flow)), the sign flipped again.
        """
        fmap1, fmap2 = self.fnet(torch.cat([2 * (image1 / 255.0) - 1.0, 2 * (image2 / 255.0) - 1.0])).float().chunk(2)
        b, _, h4, w4 = fmap1.shape
        net, inp = torch.split(fmap1, [self.hidden_dim, self.hidden_dim], dim=1)
        net, inp = torch.tanh(net), F.relu(inp)
        preds: list[torch.Tensor] = []
        if flow_init is None:
            levels = []
            for k, offset_conv in ((4, self.conv_offset_16), (2, self.conv_offset_8)):
                f1, f2 = F.avg_pool2d(fmap1, k, stride=k), F.avg_pool2d(fmap2, k, stride=k)
                offset = 2.0 * (torch.sigmoid(offset_conv(f1)) - 0.5)  # range 1 px
                if k == 4:
                    pe = position_encoding(f1.shape[1], f1.shape[2], f1.shape[3], f1.device)
                    f1, f2 = self.self_att_fn(f1 + pe, f2 + pe)
                    f1, f2 = self.cross_att_fn(f1, f2)  # the authors redo this in every call, same result
                levels.append((k, f1, f2, offset, F.avg_pool2d(net, k, stride=k), F.avg_pool2d(inp, k, stride=k)))
            flow = torch.zeros(b, 2, h4 // 4, w4 // 4, device=fmap1.device)
            for k, f1, f2, offset, net_k, inp_k in levels:
                if iters < 2:  # no coarse iterations (the port fails here): start the 1/4 stage at 0
                    flow = torch.zeros(b, 2, h4, w4, device=fmap1.device)
                    break
                if flow.shape[-2:] != f1.shape[-2:]:  # hand-off from the 1/16 stage's x4 map
                    flow = HANDOFF_SIGN * (f1.shape[2] / flow.shape[2]) * _resize(flow, f1.shape[-2:])
                for itr in range(iters // 2):
                    flow = flow.detach()
                    corr = corr_offset(f1, f2, flow, offset, small=itr % 2 == 1)
                    net_k, mask, delta = self.update_block(net_k, inp_k, corr, flow)
                    flow = flow + delta
                    up = convex_upsample(flow, mask, 4)  # at 4/k of the level: 1/4 or 1/2
                    preds.append(-k * _resize(up, (k * up.shape[2], k * up.shape[3])))
                flow = up
            if flow.shape[-2:] != (h4, w4):
                flow = HANDOFF_SIGN * (h4 / flow.shape[2]) * _resize(flow, (h4, w4))
        else:
            flow = flow_init
        n_coarse, lowres = len(preds), []
        for itr in range(iters):
            flow = flow.detach()
            corr = corr_local(fmap1, fmap2, flow, small=itr % 2 == 1)
            net, mask, delta = self.update_block(net, inp, corr, flow)
            flow = flow + delta
            lowres.append(flow)
            preds.append(-convex_upsample(flow, mask, 4))
        return {"preds": preds, "lowres": lowres, "n_coarse": n_coarse, "fmap1": fmap1, "fmap2": fmap2}

    # ------------------------------------------------------------------ public hook
    def forward_padded(self, left: torch.Tensor, right: torch.Tensor, *, iters: int,
                       disp_init: torch.Tensor | None) -> tuple[list[torch.Tensor], dict[str, Any]]:
        image1, image2 = left.flip(1), right.flip(1)  # RGB -> BGR, the authors' channel order
        h, w = image1.shape[-2:]
        protocol = "single" if self.training else self.protocol
        need = 32 if protocol == "two_pass" and disp_init is None else 16
        if h % need or w % need:
            raise InputError(f"crestereo ({protocol}): the padded input {h}x{w} must be a multiple of {need}; "
                             f"set divisor={need}")
        flow_init = None
        if disp_init is not None:
            init = check_disp_init(disp_init, left.shape[0], h // 4, w // 4)
            flow_init = torch.cat([-init, torch.zeros_like(init)], dim=1)
        aux: dict[str, Any] = {"protocol": protocol}
        first: list[torch.Tensor] = []
        if protocol == "two_pass" and flow_init is None:
            half = (h // 2, w // 2)
            p1 = self.cascade(_resize(image1, half), _resize(image2, half), iters)
            aux["pass1_flow_iters"] = p1["preds"]
            last = p1["preds"][-1]
            flow_init = -(h // 4 / last.shape[2]) * _resize(last, (h // 4, w // 4))
            first = [(w / half[1]) * _resize(p[:, :1], (h, w)) for p in p1["preds"]]
        out = self.cascade(image1, image2, iters, flow_init)
        disp_iters = first + [p[:, :1] for p in out["preds"]]
        aux.update(flow_iters=out["preds"], finest_start=len(first) + out["n_coarse"],
                   disp_lowres_iters=[-f[:, :1] for f in out["lowres"]], factor=self.factor,
                   fmap1=out["fmap1"], fmap2=out["fmap2"], corr_scale=1.0 / out["fmap1"].shape[1])
        return disp_iters, aux


def _validate(c: dict[str, Any]) -> None:
    """Raise ConfigError for option values the architecture cannot build."""
    if c["protocol"] not in PROTOCOLS:
        raise ConfigError(f"protocol {c['protocol']!r} is not one of {', '.join(PROTOCOLS)}")
    d = c["feature_dim"]
    if d < 8 or d % 2 or d % GROUPS or d % max(c["nhead"], 1) or c["nhead"] < 1:
        raise ConfigError(f"feature_dim must be even and divisible by {GROUPS} groups and by nhead "
                          f"({c['nhead']}), got {d}")
    if len(c["encoder_widths"]) != 3 or min(c["encoder_widths"]) < 8:
        raise ConfigError(f"encoder_widths must be 3 widths >= 8 (conv1/layer1, layer2, layer3), "
                          f"got {c['encoder_widths']}")
    if len(c["motion_dims"]) != 5 or min(c["motion_dims"]) < 1 or c["motion_dims"][4] < 3:
        raise ConfigError(f"motion_dims must be 5 widths (convc1, convc2, convf1, convf2, output >= 3), "
                          f"got {c['motion_dims']}")
    for key in ("head_dim", "train_iters", "eval_iters"):
        if c[key] < 1:
            raise ConfigError(f"{key} must be >= 1, got {c[key]}")
    need = 32 if c["protocol"] == "two_pass" else 16
    if c["divisor"] < 1 or c["divisor"] % need:
        raise ConfigError(f"divisor must be a multiple of {need} for protocol {c['protocol']!r}, got {c['divisor']}")


# ---------------------------------------------------------------------- registered presets
PRESETS: dict[str, dict[str, Any]] = {
    "crestereo": {},
    "crestereo_tiny": dict(feature_dim=96, encoder_widths=(32, 48, 64), nhead=4, motion_dims=(64, 48, 32, 16, 64),
                           head_dim=96, train_iters=4, eval_iters=6),
}


register_model("crestereo", doc="CREStereo, the PyTorch port's architecture (loads its crestereo_eth3d.pth)")(
    preset_builder(CREStereo, PRESETS["crestereo"]))
register_model("crestereo_tiny", doc="slim CREStereo for 2 CPU cores (feature width 96)")(
    preset_builder(CREStereo, PRESETS["crestereo_tiny"]))
