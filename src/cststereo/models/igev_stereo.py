"""IGEV-Stereo (Xu et al., CVPR 2023) and Selective-IGEV (Wang et al., CVPR 2024), one implementation.

``selective=False`` is IGEV-Stereo: ConvGRUs with context biases from ``context_zqr_convs``.
``selective=True`` is Selective-IGEV: the context goes through the shared channel attention
``cam`` into the GRU input, the shared spatial attention ``sam`` gives each level's map that
blends the Selective Recurrent Units' 1x1 and 3x3 GRUs, and the mask features are scaled by 0.25.
Everything else (MobileNetV2 features, group-wise correlation volume, 3-D hourglass, geometry
encoding lookups, context upsampling) is shared. Module names follow the authors' state dicts,
so their ``.pth`` files load through :func:`cststereo.models.load_checkpoint`; the code is an
independent implementation of the facts in ``docs/igev.md``.

Disparity is POSITIVE throughout (the authors' convention for these models).
"""
from __future__ import annotations

from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from cststereo.errors import ConfigError, InputError
from cststereo.models.base import StereoModel, unpad
from cststereo.models.blocks import InstanceNorm2d, MultiBasicEncoder, freeze_batchnorm2d
from cststereo.models.igev_blocks import (
    BasicConv,
    BasicConvIN,
    Conv2x,
    FeatureAtt,
    GeoEncodingLookup,
    Hourglass,
    MobileNetV2Feature,
    context_upsample,
    gwc_volume,
    soft_argmax,
)
from cststereo.models.igev_update import ChannelAttention, IGEVUpdateBlock, SelectiveUpdateBlock, SpatialAttention
from cststereo.models.registry import preset_builder, register_model

GROUPS = 8  # channels of the group-wise correlation volume


def _stem(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(BasicConvIN(cin, cout, kernel_size=3, stride=2, padding=1),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), InstanceNorm2d(cout), nn.ReLU())


class IGEVStereo(StereoModel):
    """IGEV-Stereo / Selective-IGEV with the authors' options as keyword arguments.

    max_disp: disparity range of the geometry volume (px, a multiple of 32; D = max_disp / 4
        bins at 1/4 resolution). The iterations may go beyond it, but the volume reads 0 there.
    hidden_dims: GRU widths per level (3 equal values, as the authors' code needs).
    context_widths: channels of the context encoder's conv1/layer1, layer2, layer3, layer4/5
        (authors: 64, 96, 128, 128).
    corr_levels / corr_radius: lookup pyramid (authors: 2, 4). n_gru_layers: 1..3 (2..3 selective).
    selective: Selective-IGEV's SRU + attention instead of IGEV's context-biased GRUs.
    feature_width: width multiplier of the MobileNetV2 feature network (authors: 1; 0.5 has a
        quarter of its 2.1 M parameters; only 1 loads the authors' checkpoints).
    full_context: build the context encoder's layer5 and coarsest heads also when
        ``n_gru_layers`` < 3 leaves them unused (the authors always do; False drops 0.2 M
        parameters of the tiny configuration).

    ``aux`` of the output (on the PADDED 1/4 grid unless said otherwise): ``disp_lowres_iters``
    (B,1,h,w per iteration, 1/4 px), ``init_disp`` (B,1,h,w, the soft-argmax of the geometry
    volume, 1/4 px), ``init_disp_up`` (B,1,H,W full-res px, UNPADDED, context-upsampled like the
    authors' train-mode output; absent in eval mode when ``upsample_iters`` < ``iters``),
    ``disp_prob`` (B,D,h,w, the geometry volume's distribution over bins 0..D-1, used by DDE),
    ``factor`` 4, ``fmap1``/``fmap2`` (B,96,h,w matching features), ``corr_scale`` 1.0 (the
    all-pairs correlation is an unnormalised dot product), ``max_disp``.
    """

    name = "igev_stereo"
    can_skip_upsampling = True  # forward_padded upsamples only the last ``upsample_iters`` iterations
    factor = 4

    def __init__(self, *, max_disp: int = 192, hidden_dims: Sequence[int] = (128, 128, 128),
                 context_widths: Sequence[int] = (64, 96, 128, 128), corr_levels: int = 2, corr_radius: int = 4,
                 n_gru_layers: int = 3, selective: bool = False, train_iters: int = 22, eval_iters: int = 32,
                 feature_width: float = 1.0, full_context: bool = True):
        config = dict(max_disp=max_disp, hidden_dims=[int(v) for v in hidden_dims],
                      context_widths=[int(v) for v in context_widths], corr_levels=int(corr_levels),
                      corr_radius=int(corr_radius), n_gru_layers=int(n_gru_layers), selective=bool(selective),
                      train_iters=int(train_iters), eval_iters=int(eval_iters), feature_width=feature_width,
                      full_context=bool(full_context))
        _validate(config)
        super().__init__(config)
        c = self.config
        self.max_disp, self.selective, self.n_gru_layers = c["max_disp"], c["selective"], c["n_gru_layers"]
        self.corr_levels, self.corr_radius = c["corr_levels"], c["corr_radius"]
        self.train_iters, self.eval_iters = c["train_iters"], c["eval_iters"]
        hidden = c["hidden_dims"][0]

        self.cnet = MultiBasicEncoder(hidden_dim=hidden, norm="batch", downsample=2, widths=tuple(c["context_widths"]),
                                      head_names=("outputs04", "outputs08", "outputs16"),
                                      levels=3 if c["full_context"] else self.n_gru_layers)
        geo_channels = self.corr_levels * (2 * self.corr_radius + 1) * (GROUPS + 1)
        block = SelectiveUpdateBlock if self.selective else IGEVUpdateBlock
        self.update_block = block(hidden_dim=hidden, n_gru_layers=self.n_gru_layers, geo_channels=geo_channels)
        if self.selective:
            self.sam = SpatialAttention()
            self.cam = ChannelAttention(hidden)
        else:
            self.context_zqr_convs = nn.ModuleList(
                [nn.Conv2d(hidden, hidden * 3, 3, padding=1) for _ in range(self.n_gru_layers)])
        self.feature = MobileNetV2Feature(width=c["feature_width"])
        f4 = self.feature.out_channels[0] + 48  # the 1/4 features beside stem_4 (authors: 96)
        self.stem_2 = _stem(3, 32)
        self.stem_4 = _stem(32, 48)
        self.spx = nn.Sequential(nn.ConvTranspose2d(2 * 32, 9, kernel_size=4, stride=2, padding=1))
        self.spx_2 = Conv2x(24, 32, instance=True)
        self.spx_4 = nn.Sequential(BasicConvIN(f4, 24, kernel_size=3, stride=1, padding=1),
                                   nn.Conv2d(24, 24, 3, 1, 1, bias=False), InstanceNorm2d(24), nn.ReLU())
        self.spx_2_gru = Conv2x(32, 32, instance=False)
        self.spx_gru = nn.Sequential(nn.ConvTranspose2d(2 * 32, 9, kernel_size=4, stride=2, padding=1))
        self.conv = BasicConvIN(f4, 96, kernel_size=3, padding=1, stride=1)
        self.desc = nn.Conv2d(96, 96, kernel_size=1, padding=0, stride=1)
        self.corr_stem = BasicConv(GROUPS, GROUPS, is_3d=True, kernel_size=3, stride=1, padding=1)
        self.corr_feature_att = FeatureAtt(GROUPS, f4)
        self.cost_agg = Hourglass(GROUPS, self.feature.out_channels[1:])
        self.classifier = nn.Conv3d(GROUPS, 1, 3, 1, 1, bias=False)

    def freeze_bn(self) -> None:
        """Put every BatchNorm2d in eval mode; the BatchNorm3d layers keep training (the authors' recipe)."""
        freeze_batchnorm2d(self)

    def set_max_disp(self, max_disp: int) -> None:
        """Change the geometry volume's range to ``max_disp`` px (a multiple of 32), in place.

        No weight depends on the number of disparity bins (the volume's layers are 3-D convolutions
        along it and the classifier a soft-argmax over it), so a checkpoint trained with one range
        runs with another; the config (and so a saved checkpoint) records the new one. A range
        wider than the one trained with is only worth it after training with it: on views whose
        disparities stay inside the old range the extra bins cost accuracy until then
        (docs/anchors.md).
        """
        _validate({**self.config, "max_disp": max_disp})
        self.config["max_disp"] = self.max_disp = max_disp

    # ------------------------------------------------------------------ public API
    def forward(self, left, right, iters=None, disp_init=None, upsample_iters=None):
        """As :meth:`StereoModel.forward`. With ``upsample_iters`` given in eval mode (a caller that
        wants only the last predictions, as the authors' ``test_mode``) below ``iters``,
        ``init_disp_up`` is not computed and left out of ``aux``; in train mode it is always there."""
        out = super().forward(left, right, iters=iters, disp_init=disp_init, upsample_iters=upsample_iters)
        if "init_disp_up" in out.aux:
            out.aux["init_disp_up"] = unpad(out.aux["init_disp_up"], out.aux["pad"])
        return out

    # ------------------------------------------------------------------ stages
    def volume(self, image1: torch.Tensor, image2: torch.Tensor) -> dict[str, torch.Tensor]:
        """Normalised images -> features, geometry encoding volume and its initial disparity.

        Both images go through the feature network as one batch (faster on CPU). In eval mode, or
        with ``freeze_bn()`` (the authors' recipe), this equals their two separate calls; with
        BatchNorm2d in train mode its batch statistics cover both views (theirs: one view each).
        """
        b = image1.shape[0]
        both = torch.cat([image1, image2], dim=0)
        feats = self.feature(both)  # [x4, x8, x16, x32], each 2B,...
        stem_2 = self.stem_2(both)
        stem_4 = self.stem_4(stem_2)
        f0 = torch.cat([feats[0], stem_4], dim=1)  # 2B,96,h,w (feature_width 1)
        match = self.desc(self.conv(f0))
        match_left, match_right = match[:b], match[b:]
        features_left = [f0[:b]] + [f[:b] for f in feats[1:]]
        gwc = gwc_volume(match_left, match_right, self.max_disp // 4, GROUPS)  # B,8,D,h,w
        gwc = self.corr_feature_att(self.corr_stem(gwc), features_left[0])
        geo = self.cost_agg(gwc, features_left)  # B,8,D,h,w
        prob = F.softmax(self.classifier(geo).squeeze(1), dim=1)  # B,D,h,w
        return {"geo": geo, "prob": prob, "init_disp": soft_argmax(prob), "match_left": match_left,
                "match_right": match_right, "f0_left": f0[:b], "stem_2x": stem_2[:b]}

    def context(self, image1: torch.Tensor) -> tuple[list[torch.Tensor], list, list[torch.Tensor] | None]:
        """Left image -> (hidden states, GRU context, spatial attention maps or None)."""
        heads = self.cnet.heads(self.cnet.trunk(image1), self.n_gru_layers)
        net = [torch.tanh(h[0]) for h in heads]
        ctx = [torch.relu(h[1]) for h in heads]
        if self.selective:
            ctx = [self.cam(x) * x for x in ctx]
            return net, ctx, [self.sam(x) for x in ctx]
        return net, [list(conv(x).chunk(3, dim=1)) for x, conv in zip(ctx, self.context_zqr_convs)], None

    def upsample(self, disp: torch.Tensor, mask_feat: torch.Tensor, stem_2x: torch.Tensor) -> torch.Tensor:
        """1/4 disparity + GRU mask features -> full-res disparity (px)."""
        weights = F.softmax(self.spx_gru(self.spx_2_gru(mask_feat, stem_2x)), dim=1)  # B,9,H,W
        return context_upsample(4.0 * disp, weights)

    def forward_padded(self, left: torch.Tensor, right: torch.Tensor, *, iters: int,
                       disp_init: torch.Tensor | None, upsample_iters: int | None = None
                       ) -> tuple[list[torch.Tensor], dict[str, Any]]:
        b, _, h, w = left.shape
        if b * (h // 32) * (w // 32) == 1 and any(m.training for m in self.feature.modules()
                                                  if isinstance(m, nn.BatchNorm2d)):
            raise InputError(f"a batch of 1 image of {h}x{w} (padded) leaves one value per channel at 1/32, too "
                             "few for train-mode batch norm: use a batch >= 2, larger images or freeze_bn()")
        image1 = 2 * (left / 255.0) - 1.0  # B,3,H,W in [-1, 1]
        image2 = 2 * (right / 255.0) - 1.0
        v = self.volume(image1, image2)
        keep = iters if upsample_iters is None else upsample_iters
        init_up = None
        if self.training or keep == iters:  # the authors' test_mode skips it
            spx = F.softmax(self.spx(self.spx_2(self.spx_4(v["f0_left"]), v["stem_2x"])), dim=1)
            init_up = context_upsample(4.0 * v["init_disp"], spx)
        net, ctx, att = self.context(image1)
        lookup = GeoEncodingLookup(v["match_left"].float(), v["match_right"].float(), v["geo"].float(),
                                   levels=self.corr_levels, radius=self.corr_radius)
        b, _, h, w = v["init_disp"].shape
        disp = v["init_disp"] if disp_init is None else self._check_init(disp_init, b, h, w)
        low_iters, up_iters = [], []
        for i in range(iters):
            disp = disp.detach()
            net, mask_feat, delta = self.update_block(net, ctx, lookup(disp), disp, att)
            disp = disp + delta
            low_iters.append(disp)
            if i >= iters - keep:
                up_iters.append(self.upsample(disp, mask_feat, v["stem_2x"]))
        aux = {"disp_lowres_iters": low_iters, "init_disp": v["init_disp"],
               "disp_prob": v["prob"], "factor": self.factor, "fmap1": v["match_left"], "fmap2": v["match_right"],
               "corr_scale": 1.0, "max_disp": self.max_disp}
        if init_up is not None:
            aux["init_disp_up"] = init_up
        return up_iters, aux


def _validate(c: dict[str, Any]) -> None:
    """Raise ConfigError for option values the architecture cannot build."""
    md = c["max_disp"]
    if isinstance(md, bool) or not isinstance(md, int) or md < 32 or md % 32:
        raise ConfigError(f"max_disp must be a positive multiple of 32 (the geometry volume has max_disp/4 bins, "
                          f"halved 3 times by the hourglass), got {md!r}")
    low = 2 if c["selective"] else 1
    if not low <= c["n_gru_layers"] <= 3:
        raise ConfigError(f"n_gru_layers must be {low}..3{' for selective' if c['selective'] else ''}, "
                          f"got {c['n_gru_layers']}")
    if len(c["hidden_dims"]) != 3 or len(set(c["hidden_dims"])) != 1 or c["hidden_dims"][0] < 1:
        raise ConfigError(f"hidden_dims must be 3 equal positive widths, got {c['hidden_dims']}")
    if len(c["context_widths"]) != 4 or min(c["context_widths"]) < 8:
        raise ConfigError(f"context_widths must be 4 widths >= 8, got {c['context_widths']}")
    fw = c["feature_width"]
    if isinstance(fw, bool) or not isinstance(fw, (int, float)) or not 0.25 <= fw <= 2:
        raise ConfigError(f"feature_width must be a number in [0.25, 2] (1 = the authors' MobileNetV2), got {fw!r}")
    c["feature_width"] = float(fw)
    for key, lo in (("corr_levels", 1), ("corr_radius", 0), ("train_iters", 1), ("eval_iters", 1)):
        if c[key] < lo:
            raise ConfigError(f"{key} must be >= {lo}, got {c[key]}")


# ---------------------------------------------------------------------- registered presets
_TINY = dict(max_disp=96, hidden_dims=(48, 48, 48), context_widths=(24, 32, 48, 64), n_gru_layers=2,
             train_iters=8, eval_iters=12, feature_width=0.5, full_context=False)
PRESETS: dict[str, dict[str, Any]] = {
    "igev_stereo": {},
    "selective_igev": dict(selective=True),
    "igev_stereo_tiny": dict(_TINY),
    "selective_igev_tiny": dict(_TINY, selective=True),
}
_DOCS = {
    "igev_stereo": "IGEV-Stereo, authors' defaults (sceneflow/kitti releases), max_disp 192",
    "selective_igev": "Selective-IGEV, authors' defaults (sceneflow/middlebury/eth3d releases), max_disp 192",
    "igev_stereo_tiny": "slim IGEV-Stereo for the CPU demo (max_disp 96, 2 GRUs of width 48, MobileNetV2 x0.5)",
    "selective_igev_tiny": "slim Selective-IGEV for the CPU demo (max_disp 96, 2 SRUs of width 48, MobileNetV2 x0.5)",
}




for _name, _preset in PRESETS.items():
    register_model(_name, doc=_DOCS[_name])(preset_builder(IGEVStereo, _preset, _DOCS[_name]))
