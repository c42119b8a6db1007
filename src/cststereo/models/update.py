"""RAFT-Stereo's multi-level update block, with the authors' module names (checkpoint keys).

Internally the flow is the x-component only (B,1,h,w, the authors' NEGATIVE convention). The
authors carry a 2-channel flow whose y-component is always 0: the y-input column of ``convf1``
and the y-output row of ``flow_head.conv2`` exist in the weights (so checkpoints load) but
would only ever multiply or produce zeros, so they are skipped; the motion features still end
with a zero y channel so that the GRU weights line up.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def pool2x(x: torch.Tensor) -> torch.Tensor:
    """Average pool 3x3, stride 2, padding 1 (next coarser GRU level)."""
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def interp(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """Bilinear (align_corners=True) resize of ``x`` to the spatial size of ``like``."""
    return F.interpolate(x, like.shape[2:], mode="bilinear", align_corners=True)


def conv3x3_to_one(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``F.conv2d(x, weight, bias, padding=1)`` for a 3x3 convolution with ONE output channel.

    x: B,C,H,W; weight: 1,C,3,3; bias: (1,) or None -> B,1,H,W. Computed as a 1x1 convolution to
    the 9 taps (B,9,H,W) and the sum of the 9 tap maps, each shifted by its offset over zero
    padding: the same sum in another order (float rounding apart), but oneDNN runs a convolution
    to one channel at a few per cent of its rate, so this is 2-4x faster on CPU forward and
    1.3-2x with the backward (docs/speed.md). Differentiable in x, weight and bias.
    """
    if weight.shape[0] != 1 or tuple(weight.shape[2:]) != (3, 3):
        raise ValueError(f"conv3x3_to_one: weight must be 1,C,3,3, got {tuple(weight.shape)}")
    height, width = x.shape[-2:]
    taps = F.conv2d(x, weight[0].permute(1, 2, 0).reshape(9, -1, 1, 1))  # tap k = 3i + j
    taps = F.pad(taps, (1, 1, 1, 1))
    out = taps[:, 4:5, 1:1 + height, 1:1 + width]  # the centre tap, unshifted
    if bias is not None:
        out = out + bias.view(1, 1, 1, 1)
    for k in (0, 1, 2, 3, 5, 6, 7, 8):
        i, j = divmod(k, 3)
        out = out + taps[:, k:k + 1, i:i + height, j:j + width]
    return out


class ConvGRU(nn.Module):
    """Convolutional GRU with context biases cz, cr, cq: h' = (1-z) h + z q.

    (Fusing the z and r convolutions into one was measured: no faster on CPU, slower at width 128.)
    """

    def __init__(self, hidden_dim: int, input_dim: int, kernel_size: int = 3):
        super().__init__()
        pad = kernel_size // 2
        self.convz = nn.Conv2d(hidden_dim + input_dim, hidden_dim, kernel_size, padding=pad)
        self.convr = nn.Conv2d(hidden_dim + input_dim, hidden_dim, kernel_size, padding=pad)
        self.convq = nn.Conv2d(hidden_dim + input_dim, hidden_dim, kernel_size, padding=pad)

    def forward(self, h: torch.Tensor, cz: torch.Tensor, cr: torch.Tensor, cq: torch.Tensor,
                *x_list: torch.Tensor) -> torch.Tensor:
        # h, cz, cr, cq: B,Ch,h,w; x_list: inputs concatenated along channels
        x = torch.cat(x_list, dim=1)
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx) + cz)
        r = torch.sigmoid(self.convr(hx) + cr)
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)) + cq)
        return h + z * (q - h)


class BasicMotionEncoder(nn.Module):
    """Correlation + flow -> 128 motion features (126 learned, then flow x and a zero y)."""

    def __init__(self, *, corr_channels: int):
        super().__init__()
        self.convc1 = nn.Conv2d(corr_channels, 64, 1, padding=0)
        self.convc2 = nn.Conv2d(64, 64, 3, padding=1)
        self.convf1 = nn.Conv2d(2, 64, 7, padding=3)
        self.convf2 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv = nn.Conv2d(64 + 64, 128 - 2, 3, padding=1)

    def forward(self, flow: torch.Tensor, corr: torch.Tensor) -> torch.Tensor:
        # flow: B,1,h,w (x only); corr: B,L*(2r+1),h,w
        cor = F.relu(self.convc2(F.relu(self.convc1(corr))))
        flo = F.relu(F.conv2d(flow, self.convf1.weight[:, :1], self.convf1.bias, padding=3))
        flo = F.relu(self.convf2(flo))
        out = F.relu(self.conv(torch.cat([cor, flo], dim=1)))
        return torch.cat([out, flow, torch.zeros_like(flow)], dim=1)  # B,128,h,w


class FlowHead(nn.Module):
    """hidden -> x-update of the flow (the y row of conv2 is loaded but unused)."""

    def __init__(self, input_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.conv1 = nn.Conv2d(input_dim, hidden_dim, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_dim, 2, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # B,Ch,h,w -> B,1,h,w
        y = F.relu(self.conv1(x))
        return conv3x3_to_one(y, self.conv2.weight[:1], self.conv2.bias[:1])


class BasicMultiUpdateBlock(nn.Module):
    """GRUs at 1/f (gru08), 1/2f (gru16), 1/4f (gru32) + flow head + upsampling-mask head.

    gru16 and gru32 are always built, with the input widths the authors give them.
    """

    def __init__(self, *, hidden_dim: int, n_gru_layers: int, corr_channels: int, factor: int):
        super().__init__()
        h = hidden_dim
        self.n_gru_layers = n_gru_layers
        self.encoder = BasicMotionEncoder(corr_channels=corr_channels)
        self.gru08 = ConvGRU(h, 128 + h * (n_gru_layers > 1))
        self.gru16 = ConvGRU(h, h * (n_gru_layers == 3) + h)
        self.gru32 = ConvGRU(h, h)
        self.flow_head = FlowHead(h, hidden_dim=256)
        self.mask = nn.Sequential(nn.Conv2d(h, 256, 3, padding=1), nn.ReLU(inplace=True),
                                  nn.Conv2d(256, factor * factor * 9, 1, padding=0))

    def update_coarse(self, net: list[torch.Tensor], inp: list[list[torch.Tensor]], *,
                      iter32: bool, iter16: bool) -> list[torch.Tensor]:
        """Update the 1/4f and/or 1/2f hidden states (the slow-fast passes), in place."""
        if iter32:
            net[2] = self.gru32(net[2], *inp[2], pool2x(net[1]))
        if iter16:
            if self.n_gru_layers > 2:
                net[1] = self.gru16(net[1], *inp[1], pool2x(net[0]), interp(net[2], net[1]))
            else:
                net[1] = self.gru16(net[1], *inp[1], pool2x(net[0]))
        return net

    def forward(self, net: list[torch.Tensor], inp: list[list[torch.Tensor]], corr: torch.Tensor,
                flow: torch.Tensor, with_mask: bool = True
                ) -> tuple[list[torch.Tensor], torch.Tensor | None, torch.Tensor]:
        """One full update. Returns (hidden states, mask B,9f^2,h,w (x0.25) or None when not
        ``with_mask``, delta flow B,1,h,w)."""
        n = self.n_gru_layers
        net = self.update_coarse(net, inp, iter32=n == 3, iter16=n >= 2)
        motion = self.encoder(flow, corr)
        if n > 1:
            net[0] = self.gru08(net[0], *inp[0], motion, interp(net[1], net[0]))
        else:
            net[0] = self.gru08(net[0], *inp[0], motion)
        delta = self.flow_head(net[0])
        return net, self.upsampling_mask(net[0]) if with_mask else None, delta

    def upsampling_mask(self, h: torch.Tensor) -> torch.Tensor:
        """0.25 * mask(h), B,9f^2,h,w (the authors' gradient-balancing scale).

        The 0.25 is folded into the last 1x1 conv's weight and bias: a power-of-two scale, so the
        result is bit-identical and one pass over the large output is saved.
        """
        last = self.mask[2]
        return F.conv2d(self.mask[1](self.mask[0](h)), 0.25 * last.weight, 0.25 * last.bias)
