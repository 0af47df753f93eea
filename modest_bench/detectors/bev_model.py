"""Torch side of the ``bev`` detector: a small strided CNN with one upsampling stage and a
CenterPoint-style head, its losses and peak extraction. Imported only when torch is
installed (the ``detector`` extra)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .bev_data import REG_NAMES


def _cbr(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class BEVNet(nn.Module):
    """BEV grid ``(B, C, nx, ny)`` -> heatmap logits ``(B, G, nx/s, ny/s)`` (one map per size
    group, ``heads``) and regression ``(B, 8, nx/s, ny/s)``, ``s`` = ``stride`` (1, 2, 4 or 8).

    The backbone reaches the head resolution with strided convolutions, goes two more
    times coarser for context, and comes back with one transposed convolution and a skip.
    """

    def __init__(self, in_channels: int, widths=(16, 24, 48), stride: int = 2, heads: int = 1):
        super().__init__()
        c0, c1, c2 = widths
        layers, cin = [], in_channels
        s = stride
        while s > 1:
            layers.append(_cbr(cin, c0, 2))
            cin, s = c0, s // 2
        layers.append(_cbr(cin, c1))
        self.stem = nn.Sequential(*layers)
        self.down = nn.Sequential(_cbr(c1, c2, 2), _cbr(c2, c2), _cbr(c2, c2))
        self.up = nn.Sequential(nn.ConvTranspose2d(c2, c1, 2, 2, bias=False), nn.BatchNorm2d(c1),
                                nn.ReLU(inplace=True))
        # one shared 3x3 layer feeds both 1x1 heads: most of a CPU budget goes to the
        # full-resolution layers, so they are kept few
        self.fuse = nn.Sequential(_cbr(2 * c1, c1), _cbr(c1, c1))
        self.heat = nn.Conv2d(c1, heads, 1)
        self.reg = nn.Conv2d(c1, len(REG_NAMES), 1)
        # start the heatmap at a prior of 0.01 so the focal loss does not explode (CenterNet)
        nn.init.constant_(self.heat.bias, -4.6)

    def forward(self, x):
        a = self.stem(x)
        b = self.up(self.down(a))
        f = self.fuse(torch.cat([a, b], 1))
        return self.heat(f), self.reg(f)


def focal_loss(logits, target, weight):
    """CenterNet's penalty-reduced focal loss (alpha 2, beta 4), summed over the cells with
    ``weight`` 1 and divided by the number of peaks (at least 1), each heatmap (channel) by
    its own peaks; the channels' losses are added."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1 - pos
    pos_l = torch.log(p) * (1 - p) ** 2 * pos
    neg_l = torch.log(1 - p) * p ** 2 * (1 - target) ** 4 * neg
    n = (pos * weight).sum(dim=(0, 2, 3)).clamp(min=1.0)
    return -(((pos_l + neg_l) * weight).sum(dim=(0, 2, 3)) / n).sum()


def reg_loss(pred, target, mask):
    """L1 over the 8 regression channels, weighted by ``mask`` (1 at the centre cells, less
    around them), per box (divided by the number of centre cells)."""
    m = mask.unsqueeze(1)
    n = mask.ge(1.0).sum().clamp(min=1.0)
    return (F.l1_loss(pred * m, target * m, reduction="sum")) / n


def peaks(heat, kernels=(3,)):
    """Bool mask of local maxima of ``heat`` (B, G, H, W), map g over a ``kernels[g]`` window
    (the last kernel for the maps past the list; a window of 1 keeps every cell)."""
    out = []
    for g in range(heat.shape[1]):
        k = kernels[min(g, len(kernels) - 1)]
        h = heat[:, g:g + 1]
        out.append(h.eq(F.max_pool2d(h, k, 1, k // 2)))
    return torch.cat(out, 1)
