"""Building blocks of IGEV-Stereo and Selective-IGEV, with the authors' module names (checkpoint keys).

* :class:`MobileNetV2Feature`: the authors' ``feature`` network, a slice of timm 0.5.4's
  ``mobilenetv2_100`` (``conv_stem``, ``bn1``, ``act1``, ``block0..4`` with the
  ``blockK.S.B.{conv_pw,bn1,conv_dw,bn2,conv_pwl,bn3}`` paths) plus the U-Net decoder
  (``deconv32_16``, ``deconv16_8``, ``deconv8_4``, ``conv4``). Written here: no timm, no
  torchvision, no ImageNet download.
* :class:`BasicConv` (batch norm, ``bn`` always registered) / :class:`BasicConvIN`, :class:`Conv2x`,
  :class:`FeatureAtt`, :class:`Hourglass`: the 3-D cost aggregation.
* :func:`gwc_volume`, :func:`soft_argmax`, :func:`context_upsample`, :class:`GeoEncodingLookup`.

Shapes: B batch, C channels, D = max_disp / 4 disparity bins, h, w = H/4, W/4.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cststereo.models.blocks import InstanceNorm2d
from cststereo.models.corr import CorrPyramid1D, _blend, _taps, pool_width


# ---------------------------------------------------------------------- conv + norm + LeakyReLU
class BasicConv(nn.Module):
    """conv (no bias) -> BatchNorm (2-D or 3-D) -> LeakyReLU(0.01).

    As in the authors' code ``bn`` is always created, also when ``bn=False`` (it is then unused,
    but its weights and statistics are in every checkpoint).
    """

    def __init__(self, in_channels: int, out_channels: int, *, deconv: bool = False, is_3d: bool = False,
                 bn: bool = True, relu: bool = True, kernel_size=3, stride=1, padding=1):
        super().__init__()
        self.use_bn, self.relu = bn, relu
        if is_3d:
            conv = nn.ConvTranspose3d if deconv else nn.Conv3d
            self.bn = nn.BatchNorm3d(out_channels)
        else:
            conv = nn.ConvTranspose2d if deconv else nn.Conv2d
            self.bn = nn.BatchNorm2d(out_channels)
        self.conv = conv(in_channels, out_channels, kernel_size, stride=stride, padding=padding, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv(x)
        if self.use_bn:
            x = self.bn(x)
        return F.leaky_relu(x, 0.01) if self.relu else x


class BasicConvIN(nn.Module):
    """2-D conv (no bias) -> instance norm (no affine) -> LeakyReLU(0.01); the authors' ``BasicConv_IN``."""

    def __init__(self, in_channels: int, out_channels: int, *, deconv: bool = False, kernel_size=3, stride=1,
                 padding=1):
        super().__init__()
        conv = nn.ConvTranspose2d if deconv else nn.Conv2d
        self.conv = conv(in_channels, out_channels, kernel_size, stride=stride, padding=padding, bias=False)
        self.IN = InstanceNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(self.IN(self.conv(x)), 0.01)


class Conv2x(nn.Module):
    """x2 up-convolution (4x4 transposed, stride 2), concat with the skip, 3x3 conv to 2*out channels.

    ``instance``: instance-norm convs (the authors' ``Conv2x_IN``), else batch norm (``Conv2x``).
    """

    def __init__(self, in_channels: int, out_channels: int, *, instance: bool):
        super().__init__()
        if instance:
            self.conv1 = BasicConvIN(in_channels, out_channels, deconv=True, kernel_size=4, stride=2, padding=1)
            self.conv2 = BasicConvIN(2 * out_channels, 2 * out_channels, kernel_size=3, stride=1, padding=1)
        else:
            self.conv1 = BasicConv(in_channels, out_channels, deconv=True, kernel_size=4, stride=2, padding=1)
            self.conv2 = BasicConv(2 * out_channels, 2 * out_channels, kernel_size=3, stride=1, padding=1)

    def forward(self, x: torch.Tensor, rem: torch.Tensor) -> torch.Tensor:  # -> B,2*out,h_rem,w_rem
        x = self.conv1(x)
        if x.shape[-2:] != rem.shape[-2:]:
            x = F.interpolate(x, size=rem.shape[-2:], mode="nearest")
        return self.conv2(torch.cat([x, rem], dim=1))


class FeatureAtt(nn.Module):
    """Cost volume B,C,D,h,w scaled by sigmoid(att(feature)) broadcast along D."""

    def __init__(self, cv_chan: int, feat_chan: int):
        super().__init__()
        self.feat_att = nn.Sequential(BasicConv(feat_chan, feat_chan // 2, kernel_size=1, stride=1, padding=0),
                                      nn.Conv2d(feat_chan // 2, cv_chan, 1))

    def forward(self, cv: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.feat_att(feat)).unsqueeze(2) * cv


def _conv3d(cin: int, cout: int, k: int = 3, stride: int = 1) -> BasicConv:
    return BasicConv(cin, cout, is_3d=True, kernel_size=k, stride=stride, padding=k // 2)


class Hourglass(nn.Module):
    """3-D U-Net over the cost volume, guided by the left features at 1/8, 1/16, 1/32.

    feat_chans: channels of those features (authors: 64, 192, 160). Output: 8 channels at 1/4.
    """

    def __init__(self, c: int, feat_chans: tuple[int, int, int]):
        super().__init__()
        f8, f16, f32 = feat_chans
        self.conv1 = nn.Sequential(_conv3d(c, 2 * c, stride=2), _conv3d(2 * c, 2 * c))
        self.conv2 = nn.Sequential(_conv3d(2 * c, 4 * c, stride=2), _conv3d(4 * c, 4 * c))
        self.conv3 = nn.Sequential(_conv3d(4 * c, 6 * c, stride=2), _conv3d(6 * c, 6 * c))
        up = dict(deconv=True, is_3d=True, kernel_size=4, stride=2, padding=1)
        self.conv3_up = BasicConv(6 * c, 4 * c, **up)
        self.conv2_up = BasicConv(4 * c, 2 * c, **up)
        self.conv1_up = BasicConv(2 * c, 8, bn=False, relu=False, **up)
        self.agg_0 = nn.Sequential(_conv3d(8 * c, 4 * c, k=1), _conv3d(4 * c, 4 * c), _conv3d(4 * c, 4 * c))
        self.agg_1 = nn.Sequential(_conv3d(4 * c, 2 * c, k=1), _conv3d(2 * c, 2 * c), _conv3d(2 * c, 2 * c))
        self.feature_att_8 = FeatureAtt(2 * c, f8)
        self.feature_att_16 = FeatureAtt(4 * c, f16)
        self.feature_att_32 = FeatureAtt(6 * c, f32)
        self.feature_att_up_16 = FeatureAtt(4 * c, f16)
        self.feature_att_up_8 = FeatureAtt(2 * c, f8)

    def forward(self, x: torch.Tensor, features: list[torch.Tensor]) -> torch.Tensor:
        conv1 = self.feature_att_8(self.conv1(x), features[1])
        conv2 = self.feature_att_16(self.conv2(conv1), features[2])
        conv3 = self.feature_att_32(self.conv3(conv2), features[3])
        conv2 = self.agg_0(torch.cat([self.conv3_up(conv3), conv2], dim=1))
        conv2 = self.feature_att_up_16(conv2, features[2])
        conv1 = self.agg_1(torch.cat([self.conv2_up(conv2), conv1], dim=1))
        conv1 = self.feature_att_up_8(conv1, features[1])
        return self.conv1_up(conv1)


# ---------------------------------------------------------------------- MobileNetV2 slice
class _DepthwiseSeparable(nn.Module):
    """timm's DepthwiseSeparableConv: dw 3x3 -> BN -> ReLU6 -> pw 1x1 -> BN (no activation)."""

    def __init__(self, cin: int, cout: int, stride: int):
        super().__init__()
        self.conv_dw = nn.Conv2d(cin, cin, 3, stride=stride, padding=1, groups=cin, bias=False)
        self.bn1 = nn.BatchNorm2d(cin)
        self.conv_pw = nn.Conv2d(cin, cout, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv_pw(F.relu6(self.bn1(self.conv_dw(x)))))
        return x + y if self.residual else y


class _InvertedResidual(nn.Module):
    """timm's InvertedResidual: pw 1x1 (x6) -> BN -> ReLU6 -> dw 3x3 -> BN -> ReLU6 -> pwl 1x1 -> BN."""

    def __init__(self, cin: int, cout: int, stride: int, expand: int = 6):
        super().__init__()
        mid = cin * expand
        self.conv_pw = nn.Conv2d(cin, mid, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(mid)
        self.conv_dw = nn.Conv2d(mid, mid, 3, stride=stride, padding=1, groups=mid, bias=False)
        self.bn2 = nn.BatchNorm2d(mid)
        self.conv_pwl = nn.Conv2d(mid, cout, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(cout)
        self.residual = stride == 1 and cin == cout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu6(self.bn1(self.conv_pw(x)))
        y = self.bn3(self.conv_pwl(F.relu6(self.bn2(self.conv_dw(y)))))
        return x + y if self.residual else y


# mobilenetv2_100 stages 0..5 as (repeats, stride, out channels); stage 6 (c320) is not used.
_MOBILENET_STAGES = ((1, 1, 16), (2, 2, 24), (3, 2, 32), (4, 2, 64), (3, 1, 96), (3, 2, 160))
# the authors' slices of the stage list: block0 = [0:1], block1 = [1:2], ..., block3 = [3:5], block4 = [5:6]
_SLICES = ((0, 1), (1, 2), (2, 3), (3, 5), (5, 6))


def _mobilenet_stage(cin: int, repeats: int, stride: int, cout: int, first: bool) -> nn.Sequential:
    if first:
        return nn.Sequential(_DepthwiseSeparable(cin, cout, stride))
    return nn.Sequential(*[_InvertedResidual(cin if i == 0 else cout, cout, stride if i == 0 else 1)
                           for i in range(repeats)])


def mobilenet_channels(c: int, width: float) -> int:
    """timm's channel rounding for a width multiplier: nearest multiple of 8, at least 8 and at
    least 90 % of ``c * width`` (``width`` 1 leaves every MobileNetV2 channel count unchanged)."""
    v = c * width
    r = max(8, int(v + 4) // 8 * 8)
    return r + 8 if r < 0.9 * v else r


class MobileNetV2Feature(nn.Module):
    """The authors' ``Feature``: MobileNetV2 encoder + U-Net decoder.

    B,3,H,W in [-1, 1] -> [x4, x8, x16, x32] at 1/4 .. 1/32; with ``width`` 1 (the authors'
    ``mobilenetv2_100``) they have 48, 64, 192, 160 channels (:attr:`out_channels`). ``width``
    scales every encoder and decoder width like timm's ``mobilenetv2_<width*100>`` (0.5: 32, 32,
    96, 80 channels, a quarter of the parameters); only width 1 loads the authors' checkpoints.
    """

    def __init__(self, width: float = 1.0):
        super().__init__()
        ch = lambda c: mobilenet_channels(c, width)  # noqa: E731
        stem = ch(32)
        self.conv_stem = nn.Conv2d(3, stem, 3, stride=2, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.act1 = nn.ReLU6()
        stages, cin, outs = [], stem, []
        for i, (repeats, stride, cout) in enumerate(_MOBILENET_STAGES):
            stages.append(_mobilenet_stage(cin, repeats, stride, ch(cout), first=i == 0))
            cin = ch(cout)
            outs.append(cin)
        for k, (a, b) in enumerate(_SLICES):
            setattr(self, f"block{k}", nn.Sequential(*stages[a:b]))
        chans = [outs[0], outs[1], outs[2], outs[4], outs[5]]  # ends of block0..4 (authors: 16, 24, 32, 96, 160)
        self.deconv32_16 = Conv2x(chans[4], chans[3], instance=True)
        self.deconv16_8 = Conv2x(chans[3] * 2, chans[2], instance=True)
        self.deconv8_4 = Conv2x(chans[2] * 2, chans[1], instance=True)
        self.conv4 = BasicConvIN(chans[1] * 2, chans[1] * 2, kernel_size=3, stride=1, padding=1)
        self.out_channels = (chans[1] * 2, chans[2] * 2, chans[3] * 2, chans[4])

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        x = self.act1(self.bn1(self.conv_stem(x)))
        x4 = self.block1(self.block0(x))
        x8 = self.block2(x4)
        x16 = self.block3(x8)
        x32 = self.block4(x16)
        x16 = self.deconv32_16(x32, x16)
        x8 = self.deconv16_8(x16, x8)
        x4 = self.conv4(self.deconv8_4(x8, x4))
        return [x4, x8, x16, x32]


# ---------------------------------------------------------------------- volumes and lookups
def gwc_volume(left: torch.Tensor, right: torch.Tensor, bins: int, groups: int) -> torch.Tensor:
    """Group-wise correlation volume: B,C,h,w pair -> B,groups,bins,h,w.

    volume[b, g, d, y, x] = mean over the C/groups channels of group g of left[x] * right[x - d];
    0 where x - d < 0.
    """
    b, c, h, w = left.shape
    l5 = left.view(b, groups, c // groups, h, w)
    r5 = right.view(b, groups, c // groups, h, w)
    vol = left.new_zeros(b, groups, bins, h, w)
    for d in range(min(bins, w)):
        vol[:, :, d, :, d:] = (l5[..., d:] * r5[..., : w - d]).mean(dim=2)
    return vol


def soft_argmax(prob: torch.Tensor) -> torch.Tensor:
    """B,D,h,w probabilities over bins 0..D-1 -> expected bin B,1,h,w."""
    bins = torch.arange(prob.shape[1], dtype=prob.dtype, device=prob.device).view(1, -1, 1, 1)
    return (prob * bins).sum(dim=1, keepdim=True)


def context_upsample(disp: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """x4 upsampling B,1,h,w -> B,1,4h,4w: each full-res pixel mixes the 3x3 neighbourhood of its cell.

    weights: B,9,4h,4w (softmax-normalised over the 9 neighbours, row-major); neighbours outside
    the map are 0 (zero-padded unfold), as in the authors' ``context_upsample``. The disparity is
    NOT rescaled here (the caller multiplies by 4).
    """
    b, _, h, w = disp.shape
    neigh = F.unfold(disp, 3, padding=1).view(b, 9, h, 1, w, 1)
    out = (weights.view(b, 9, h, 4, w, 4) * neigh).sum(dim=1)  # B,h,4,w,4
    return out.reshape(b, 1, 4 * h, 4 * w)


class GeoEncodingLookup:
    """The authors' ``Combined_Geo_Encoding_Volume``: geometry-volume and all-pairs lookups.

    geo: B,C,D,h,w geometry encoding volume (pooled along D into ``levels``);
    fmap1, fmap2: B,F,h,w matching features (unnormalised dot-product volume pooled along W).
    ``__call__(disp)`` with disp B,1,h,w (positive, 1/4 px) returns B,levels*(C+1)*(2r+1),h,w:
    per level i, C*(2r+1) channel-major samples of the volume at d/2^i + k, then 2r+1 samples of
    the correlation at (x - d)/2^i + k, k = -r..r, linear interpolation, 0 outside.
    """

    def __init__(self, fmap1: torch.Tensor, fmap2: torch.Tensor, geo: torch.Tensor, *, levels: int, radius: int):
        self.levels, self.radius = levels, radius
        vol = geo.permute(0, 3, 4, 1, 2)  # B,h,w,C,D
        self.geo = []  # each B,h,w,C,D_i+2 (a zero bin each side)
        for i in range(levels):
            if i > 0:
                vol = pool_width(vol)
            self.geo.append(F.pad(vol, (1, 1)))
        self.corr = CorrPyramid1D(fmap1, fmap2, levels=levels, radius=radius, scale=1.0)

    def __call__(self, disp: torch.Tensor) -> torch.Tensor:
        b, _, h, w = disp.shape
        xs = torch.arange(w, device=disp.device, dtype=disp.dtype).view(1, 1, 1, w)
        corr = self.corr(xs - disp).split(2 * self.radius + 1, dim=1)  # per level B,2r+1,h,w
        out = []
        for i, vol in enumerate(self.geo):
            idx, frac = _taps(disp, i, self.radius, vol.shape[-1] - 2)  # B,h,w,2r+2
            c = vol.shape[3]
            taps = torch.gather(vol, 4, idx.unsqueeze(3).expand(-1, -1, -1, c, -1))  # B,h,w,C,2r+2
            sampled = _blend(taps, frac.unsqueeze(3))  # B,h,w,C,2r+1
            out.append(sampled.reshape(b, h, w, -1).permute(0, 3, 1, 2))
            out.append(corr[i])
        return torch.cat(out, dim=1)
