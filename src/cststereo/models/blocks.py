"""Convolutional encoders of RAFT-Stereo, with the authors' module names (checkpoint keys).

Widths are arguments: ``widths = (w1, w2, w3, w4)`` are the channels of conv1/layer1, layer2,
layer3 and layer4/layer5; the authors' encoders are (64, 96, 128, 128).
Resolution: conv1 has stride 2 when ``downsample > 2``, layer2 when ``> 1``, layer3 when ``> 0``,
so layer3 runs at 1/2**downsample; layer4 and layer5 halve it again.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cststereo.errors import ConfigError

NORMS = ("batch", "instance", "group", "none")


class InstanceNorm2d(nn.InstanceNorm2d):
    """Instance norm without affine parameters or running statistics (no state-dict keys).

    Computed as a group norm with one group per channel: the same statistic (biased variance,
    eps inside the square root), but PyTorch's group-norm CPU kernel is several times faster
    than its instance-norm path (which goes through a reshaped batch norm).
    """

    def __init__(self, num_features: int, eps: float = 1e-5):
        super().__init__(num_features, eps=eps, affine=False, track_running_stats=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # B,C,H,W -> B,C,H,W
        return F.group_norm(x, self.num_features, eps=self.eps)


def make_norm(kind: str, channels: int, groups: int) -> nn.Module:
    """A 2-D normalisation layer: batch / instance (no affine, no stats) / group / none."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "instance":
        return InstanceNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(num_groups=groups, num_channels=channels)
    if kind == "none":
        return nn.Identity()
    raise ConfigError(f"unknown norm {kind!r}; choose one of {', '.join(NORMS)}")


def lean(x: torch.Tensor) -> bool:
    """True when a block may compute in place to save memory: no autograd graph is being built
    (``torch.no_grad``/inference, e.g. ``predict`` on a Middlebury-F-sized pair) and no graph is
    being traced for export (a trace of the in-place, banded path would bake in its shapes)."""
    return not torch.is_grad_enabled() and not torch.jit.is_tracing()


def norm_(norm: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``norm(x)`` written into ``x`` when the layer allows it (instance norm, eval-mode batch norm,
    identity), else ``norm(x)``; for inference on a tensor nobody else holds (no second copy of a
    full-resolution feature map)."""
    if isinstance(norm, InstanceNorm2d):
        # group norm (one group per channel) of a band of channels of one image at a time, copied
        # back: the layer's own kernel (var_mean + in-place ops was ~20x slower on CPU, docs/speed.md)
        # with a work buffer of at most LEAN_CHUNK values (one channel map where that is larger);
        # per-channel statistics make the bands' result that of the whole map.
        b, c = x.shape[:2]
        if x.numel() <= LEAN_CHUNK:
            return x.copy_(F.group_norm(x, c, eps=norm.eps))
        step = max(1, min(c, LEAN_CHUNK // max(1, x[0, 0].numel())))
        for i in range(b):
            for c0 in range(0, c, step):
                band = x[i:i + 1, c0:c0 + step]
                band.copy_(F.group_norm(band, band.shape[1], eps=norm.eps))
        return x
    if isinstance(norm, nn.BatchNorm2d) and not norm.training and norm.running_var is not None:
        scale = torch.rsqrt(norm.running_var + norm.eps)
        if norm.weight is not None:
            scale = scale * norm.weight
        shift = -norm.running_mean * scale
        if norm.bias is not None:
            shift = shift + norm.bias
        return x.mul_(scale.view(1, -1, 1, 1)).add_(shift.view(1, -1, 1, 1))
    if isinstance(norm, nn.Identity):
        return x
    return norm(x)


#: a lean convolution computes at most about this many output values at a time
LEAN_CHUNK = 1 << 22


def conv_rows(conv: nn.Conv2d, x: torch.Tensor, chunk: int | None = None) -> torch.Tensor:
    """``conv(x)`` computed a band of output rows at a time into one output tensor.

    The same values (each band sees exactly the input rows, and zero rows at the image's top and
    bottom, that the whole convolution would), but the convolution's own work buffers (im2col,
    reordered copies) are those of one band instead of the whole map. For inference on large
    images; small maps are convolved in one call.
    """
    chunk = LEAN_CHUNK if chunk is None else chunk
    if conv.groups != 1 or conv.dilation != (1, 1) or isinstance(conv.padding, str) or conv.padding_mode != "zeros":
        return conv(x)
    b, _, h, w = x.shape
    (kh, _), (sh, _), (ph, pw) = conv.kernel_size, conv.stride, conv.padding
    out_h = (h + 2 * ph - kh) // sh + 1
    out_w = (w + 2 * pw - conv.kernel_size[1]) // conv.stride[1] + 1
    rows = max(1, chunk // max(1, b * conv.out_channels * out_w))
    if rows >= out_h:
        return conv(x)
    out = x.new_empty(b, conv.out_channels, out_h, out_w)
    for o0 in range(0, out_h, rows):
        o1 = min(out_h, o0 + rows)
        top, bottom = o0 * sh - ph, (o1 - 1) * sh - ph + kh  # input rows [top, bottom) incl. padding
        band = x[:, :, max(top, 0):min(bottom, h)]
        if top < 0 or bottom > h:
            band = F.pad(band, (0, 0, max(0, -top), max(0, bottom - h)))
        out[:, :, o0:o1] = F.conv2d(band, conv.weight, conv.bias, stride=conv.stride, padding=(0, pw))
    return out


def conv_rows_(conv: nn.Conv2d, x: torch.Tensor, chunk: int | None = None) -> torch.Tensor:
    """``conv(x)`` written over ``x`` band by band (a stride-1 'same' convolution with as many
    output as input channels; others go to :func:`conv_rows`). ``x`` must be the caller's own.

    Each band reads the input rows it needs: rows above it were overwritten already, so the
    ``padding`` rows just above the band are kept aside before the band is written. The same
    values as ``conv(x)``; no second full-size map.
    """
    chunk = LEAN_CHUNK if chunk is None else chunk
    b, c, h, w = x.shape
    (kh, kw), (ph, pw) = conv.kernel_size, (-1, -1) if isinstance(conv.padding, str) else conv.padding
    if (conv.stride != (1, 1) or conv.dilation != (1, 1) or conv.groups != 1 or conv.padding_mode != "zeros"
            or conv.in_channels != conv.out_channels or (kh, kw) != (2 * ph + 1, 2 * pw + 1)):
        return conv_rows(conv, x, chunk)
    rows = max(ph, 1, chunk // max(1, b * c * w))
    if rows >= h:
        return x.copy_(conv(x))
    above = x.new_zeros(b, c, ph, w)  # the original rows just above the current band
    for o0 in range(0, h, rows):
        o1 = min(h, o0 + rows)
        parts = [above, x[:, :, o0:min(o1 + ph, h)]]
        if o1 + ph > h:
            parts.append(x.new_zeros(b, c, o1 + ph - h, w))
        result = F.conv2d(torch.cat(parts, dim=2), conv.weight, conv.bias, padding=(0, pw))
        above = x[:, :, o1 - ph:o1].clone()
        x[:, :, o0:o1] = result
    return x


def freeze_batchnorm2d(module: nn.Module) -> None:
    """Put every BatchNorm2d of ``module`` in eval mode (running statistics used and kept; the
    affine parameters still train); BatchNorm3d layers keep training (the authors' ``freeze_bn``).
    Call it after ``module.train()``."""
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eval()


def init_encoder_weights(module: nn.Module) -> None:
    """Kaiming-normal (fan_out, relu) convs; norm scale 1, shift 0 (the authors' encoder init)."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        elif isinstance(m, (nn.BatchNorm2d, nn.InstanceNorm2d, nn.GroupNorm)):
            if m.weight is not None:
                nn.init.ones_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class ResidualBlock(nn.Module):
    """Two 3x3 conv+norm+relu with a skip; a 1x1 projection when stride or width changes.

    As in the authors' code the projection's norm is registered twice (``norm3`` and
    ``downsample.1``), so checkpoints carry both keys. ``project=True`` builds the projection
    even at stride 1 and equal widths (CREStereo's blocks always have one).
    """

    def __init__(self, in_planes: int, planes: int, *, norm: str, stride: int = 1, project: bool = False):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, kernel_size=3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        groups = max(planes // 8, 1)
        self.norm1 = make_norm(norm, planes, groups)
        self.norm2 = make_norm(norm, planes, groups)
        self.downsample: nn.Module | None = None
        if project or stride != 1 or in_planes != planes:
            self.norm3 = make_norm(norm, planes, groups)
            self.downsample = nn.Sequential(nn.Conv2d(in_planes, planes, kernel_size=1, stride=stride),
                                            self.norm3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # B,Cin,H,W -> B,C,H/s,W/s
        if lean(x):  # the same values in place: 2 feature maps alive at the peak instead of 4-5
            y = norm_(self.norm1, conv_rows(self.conv1, x)).relu_()
            y = norm_(self.norm2, conv_rows_(self.conv2, y)).relu_()
            skip = x if self.downsample is None else norm_(self.norm3, conv_rows(self.downsample[0], x))
            return y.add_(skip).relu_()
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


def _stage(in_planes: int, planes: int, *, norm: str, stride: int) -> nn.Sequential:
    return nn.Sequential(ResidualBlock(in_planes, planes, norm=norm, stride=stride),
                         ResidualBlock(planes, planes, norm=norm, stride=1))


class _Trunk(nn.Module):
    """conv1 + norm1 + layer1..3 (shared by both encoders)."""

    def _build_trunk(self, widths: tuple[int, ...], norm: str, downsample: int) -> None:
        w1, w2, w3 = widths[:3]
        self.norm1 = make_norm(norm, w1, 8)
        self.conv1 = nn.Conv2d(3, w1, kernel_size=7, stride=1 + (downsample > 2), padding=3)
        self.relu1 = nn.ReLU(inplace=True)
        self.layer1 = _stage(w1, w1, norm=norm, stride=1)
        self.layer2 = _stage(w1, w2, norm=norm, stride=1 + (downsample > 1))
        self.layer3 = _stage(w2, w3, norm=norm, stride=1 + (downsample > 0))

    def trunk(self, x: torch.Tensor) -> torch.Tensor:  # B,3,H,W -> B,w3,H/f,W/f
        if lean(x):  # block by block, so that only the current block's input stays alive
            x = norm_(self.norm1, conv_rows(self.conv1, x)).relu_()
            for block in (*self.layer1, *self.layer2, *self.layer3):
                x = block(x)
            return x
        x = self.relu1(self.norm1(self.conv1(x)))
        return self.layer3(self.layer2(self.layer1(x)))


class BasicEncoder(_Trunk):
    """Matching-feature encoder (``fnet``): trunk + 1x1 conv to ``output_dim``."""

    def __init__(self, *, output_dim: int, norm: str, downsample: int, widths: tuple[int, ...]):
        super().__init__()
        self._build_trunk(widths, norm, downsample)
        self.conv2 = nn.Conv2d(widths[2], output_dim, kernel_size=1)
        init_encoder_weights(self)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # B,3,H,W -> B,D,H/f,W/f
        return self.conv2(self.trunk(x))


class MultiBasicEncoder(_Trunk):
    """Context encoder (``cnet``): trunk, layer4/5, and per level a (hidden, context) head pair.

    ``outputs08/16/32`` are the heads at 1/f, 1/2f, 1/4f (the authors' names, whatever f is;
    IGEV-Stereo calls the same heads ``outputs04/08/16``: ``head_names``);
    index 0 of each pair feeds the GRU hidden state, index 1 the context.
    By default layer4, layer5 and the coarsest heads are always built (their weights are in every
    checkpoint of the authors'); ``levels`` 1 or 2 builds only what that many GRU levels read.
    """

    def __init__(self, *, hidden_dim: int, norm: str, downsample: int, widths: tuple[int, ...],
                 head_names: tuple[str, str, str] = ("outputs08", "outputs16", "outputs32"), levels: int = 3):
        super().__init__()
        w3, w4 = widths[2], widths[3]
        self._build_trunk(widths, norm, downsample)
        self.head_names = tuple(head_names)
        self.levels = int(levels)
        # two guarded groups on purpose: the layers, then the heads, in the order every earlier
        # version registered them, so a seeded random initialisation of levels=3 is unchanged
        if self.levels >= 2:
            self.layer4 = _stage(w3, w4, norm=norm, stride=2)
        if self.levels >= 3:
            self.layer5 = _stage(w4, w4, norm=norm, stride=2)
        setattr(self, head_names[0], nn.ModuleList([self._head(w3, hidden_dim, norm) for _ in range(2)]))
        if self.levels >= 2:
            setattr(self, head_names[1], nn.ModuleList([self._head(w4, hidden_dim, norm) for _ in range(2)]))
        if self.levels >= 3:
            setattr(self, head_names[2], nn.ModuleList([nn.Conv2d(w4, hidden_dim, 3, padding=1) for _ in range(2)]))
        init_encoder_weights(self)

    @staticmethod
    def _head(width: int, dim: int, norm: str) -> nn.Sequential:
        return nn.Sequential(ResidualBlock(width, width, norm=norm, stride=1),
                             nn.Conv2d(width, dim, 3, padding=1))

    def heads(self, x: torch.Tensor, num_layers: int) -> list[list[torch.Tensor]]:
        """Trunk output x (B,w3,h,w) -> [[hidden, context] per GRU level], finest first."""
        if num_layers > self.levels:
            raise ValueError(f"this context encoder was built for {self.levels} GRU levels, asked for {num_layers}")
        fine, mid, coarse = (getattr(self, n, None) for n in self.head_names)
        out = [[f(x) for f in fine]]
        if num_layers >= 2:
            y = self.layer4(x)
            out.append([f(y) for f in mid])
            if num_layers >= 3:
                z = self.layer5(y)
                out.append([f(z) for f in coarse])
        return out
