"""Update blocks of IGEV-Stereo (ConvGRUs with context biases) and Selective-IGEV (Selective Recurrent Units).

Module names are the authors' (``gru04/08/16``, ``encoder``, ``disp_head``, ``mask_feat_4``;
Selective-IGEV's ``small_gru``/``large_gru``, ``cam``/``sam`` live on the model). Hidden states
are listed finest first: ``net[0]`` at 1/4, ``net[1]`` at 1/8, ``net[2]`` at 1/16.
The disparity is POSITIVE (the authors' convention for these models).
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from cststereo.models.update import ConvGRU, conv3x3_to_one, interp, pool2x


class MotionEncoder(nn.Module):
    """Geometry features + disparity -> 128 motion features (127 learned, then the disparity)."""

    def __init__(self, *, geo_channels: int):
        super().__init__()
        self.convc1 = nn.Conv2d(geo_channels, 64, 1, padding=0)
        self.convc2 = nn.Conv2d(64, 64, 3, padding=1)
        self.convd1 = nn.Conv2d(1, 64, 7, padding=3)
        self.convd2 = nn.Conv2d(64, 64, 3, padding=1)
        self.conv = nn.Conv2d(64 + 64, 128 - 1, 3, padding=1)

    def forward(self, disp: torch.Tensor, geo: torch.Tensor) -> torch.Tensor:  # -> B,128,h,w
        cor = F.relu(self.convc2(F.relu(self.convc1(geo))))
        dis = F.relu(self.convd2(F.relu(self.convd1(disp))))
        return torch.cat([F.relu(self.conv(torch.cat([cor, dis], dim=1))), disp], dim=1)


class DispHead(nn.Module):
    """hidden -> disparity update B,1,h,w."""

    def __init__(self, input_dim: int, hidden_dim: int = 256):
        super().__init__()
        self.conv1 = nn.Conv2d(input_dim, hidden_dim, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_dim, 1, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return conv3x3_to_one(F.relu(self.conv1(x)), self.conv2.weight, self.conv2.bias)


class _UpdateBase(nn.Module):
    def _heads(self, h: int, geo_channels: int) -> None:
        self.encoder = MotionEncoder(geo_channels=geo_channels)
        self.disp_head = DispHead(h, 256)
        self.mask_feat_4 = nn.Sequential(nn.Conv2d(h, 32, 3, padding=1), nn.ReLU(inplace=True))


class IGEVUpdateBlock(_UpdateBase):
    """IGEV-Stereo: ConvGRUs whose gates get the context biases (cz, cr, cq) of ``context_zqr_convs``.

    gru08 and gru16 are always built (they are in every checkpoint). Returns (net, mask features
    B,32,h,w (unscaled), delta B,1,h,w).
    """

    mask_scale = 1.0

    def __init__(self, *, hidden_dim: int, n_gru_layers: int, geo_channels: int):
        super().__init__()
        h, n = hidden_dim, n_gru_layers
        self.n_gru_layers = n
        self._heads(h, geo_channels)
        self.gru04 = ConvGRU(h, 128 + h * (n > 1))
        self.gru08 = ConvGRU(h, h * (n == 3) + h)
        self.gru16 = ConvGRU(h, h)

    def forward(self, net: list[torch.Tensor], inp: list[list[torch.Tensor]], geo: torch.Tensor,
                disp: torch.Tensor, att=None):
        n = self.n_gru_layers
        if n == 3:
            net[2] = self.gru16(net[2], *inp[2], pool2x(net[1]))
        if n >= 2:
            extra = [interp(net[2], net[1])] if n == 3 else []
            net[1] = self.gru08(net[1], *inp[1], pool2x(net[0]), *extra)
        motion = self.encoder(disp, geo)
        extra = [interp(net[1], net[0])] if n > 1 else []
        net[0] = self.gru04(net[0], *inp[0], motion, *extra)
        return net, self.mask_feat_4(net[0]), self.disp_head(net[0])


class PlainConvGRU(nn.Module):
    """ConvGRU without context biases (the authors' ``RaftConvGRU``); ``kernel_size`` 1 or 3."""

    def __init__(self, hidden_dim: int, input_dim: int, kernel_size: int):
        super().__init__()
        pad = kernel_size // 2
        self.convz = nn.Conv2d(hidden_dim + input_dim, hidden_dim, kernel_size, padding=pad)
        self.convr = nn.Conv2d(hidden_dim + input_dim, hidden_dim, kernel_size, padding=pad)
        self.convq = nn.Conv2d(hidden_dim + input_dim, hidden_dim, kernel_size, padding=pad)

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        hx = torch.cat([h, x], dim=1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], dim=1)))
        return h + z * (q - h)


class SelectiveConvGRU(nn.Module):
    """Selective Recurrent Unit: h' = small(h, x) * att + large(h, x) * (1 - att), kernels 1 and 3."""

    def __init__(self, hidden_dim: int, input_dim: int):
        super().__init__()
        self.small_gru = PlainConvGRU(hidden_dim, input_dim, 1)
        self.large_gru = PlainConvGRU(hidden_dim, input_dim, 3)

    def forward(self, att: torch.Tensor, h: torch.Tensor, *x_list: torch.Tensor) -> torch.Tensor:
        x = torch.cat(x_list, dim=1)
        small = self.small_gru(h, x)
        return small * att + self.large_gru(h, x) * (1 - att)


class SelectiveUpdateBlock(_UpdateBase):
    """Selective-IGEV: SRUs fed [context, ...]; mask features scaled by 0.25.

    gru16 exists only with 3 GRU levels, gru08 with >= 2 (as in the authors' code, which needs
    at least 2). x orders: gru16 [ctx, pool(net08)]; gru08 [ctx, pool(net04), interp(net16)];
    gru04 [ctx, motion, interp(net08)].
    """

    mask_scale = 0.25

    def __init__(self, *, hidden_dim: int, n_gru_layers: int, geo_channels: int):
        super().__init__()
        h, n = hidden_dim, n_gru_layers
        self.n_gru_layers = n
        self._heads(h, geo_channels)
        if n == 3:
            self.gru16 = SelectiveConvGRU(h, h + h)
        self.gru08 = SelectiveConvGRU(h, h * (n == 3) + h + h)
        self.gru04 = SelectiveConvGRU(h, 128 + h + h)

    def forward(self, net: list[torch.Tensor], inp: list[torch.Tensor], geo: torch.Tensor, disp: torch.Tensor,
                att: list[torch.Tensor]):
        n = self.n_gru_layers
        if n == 3:
            net[2] = self.gru16(att[2], net[2], inp[2], pool2x(net[1]))
        extra = [interp(net[2], net[1])] if n == 3 else []
        net[1] = self.gru08(att[1], net[1], inp[1], pool2x(net[0]), *extra)
        motion = self.encoder(disp, geo)
        net[0] = self.gru04(att[0], net[0], inp[0], motion, interp(net[1], net[0]))
        return net, 0.25 * self.mask_feat_4(net[0]), self.disp_head(net[0])


class ChannelAttention(nn.Module):
    """The authors' ``ChannelAttentionEnhancement`` (CBAM channel attention; hidden width C // 16)."""

    def __init__(self, channels: int):
        super().__init__()
        mid = max(channels // 16, 1)
        self.fc = nn.Sequential(nn.Conv2d(channels, mid, 1, bias=False), nn.ReLU(),
                                nn.Conv2d(mid, channels, 1, bias=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # B,C,h,w -> B,C,1,1 in (0, 1)
        return torch.sigmoid(self.fc(x.mean(dim=(2, 3), keepdim=True)) + self.fc(x.amax(dim=(2, 3), keepdim=True)))


class SpatialAttention(nn.Module):
    """The authors' ``SpatialAttentionExtractor``: sigmoid(conv7x7([mean_c, max_c])) -> B,1,h,w."""

    def __init__(self, kernel_size: int = 7):
        super().__init__()
        self.samconv = nn.Conv2d(2, 1, kernel_size, padding=kernel_size // 2, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        stats = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        return torch.sigmoid(self.samconv(stats))
