"""MinkUNet-style sparse 3D UNet, the backbone of the paper's reference pipeline
("Revisiting Closed-Set 3D Object Detection Pipeline", SSGC-Seg: MinkUnet on voxels)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from perception.errors import InvalidInput
from perception.nn.sparse import (DownConv3d, SparseBatchNorm, SparseConvBackend, SparseReLU,
                                  SparseTensor, SubMConv3d, UpConv3d)


def _conv_bn_relu(conv: nn.Module, channels: int) -> nn.Sequential:
    return nn.Sequential(conv, SparseBatchNorm(channels), SparseReLU())


class ResBlock(nn.Module):
    """Two submanifold convs with a skip: relu(bn(conv(relu(bn(conv(x))))) + skip(x));
    the skip is a 1×1 projection + BN when the width changes."""

    def __init__(self, in_channels: int, out_channels: int, backend: SparseConvBackend):
        super().__init__()
        self.main = nn.Sequential(
            _conv_bn_relu(SubMConv3d(in_channels, out_channels, backend), out_channels),
            SubMConv3d(out_channels, out_channels, backend), SparseBatchNorm(out_channels))
        self.project = (None if in_channels == out_channels else nn.Sequential(
            nn.Linear(in_channels, out_channels, bias=False), nn.BatchNorm1d(out_channels)))

    def forward(self, x: SparseTensor) -> SparseTensor:
        skip = x.feats if self.project is None else self.project(x.feats)
        return x.with_feats(torch.relu(self.main(x).feats + skip))


def _blocks(in_channels: int, out_channels: int, n: int,
            backend: SparseConvBackend) -> nn.Sequential:
    return nn.Sequential(ResBlock(in_channels, out_channels, backend),
                         *(ResBlock(out_channels, out_channels, backend) for _ in range(n - 1)))


class SparseUNet(nn.Module):
    """Stem conv, then per level `blocks` residual blocks and a strided conv down; back up
    by transposed convs, each concatenated with its level's skip and fused by residual
    blocks. Output: features of width widths[0] on the input sites."""

    def __init__(self, in_channels: int, widths: Sequence[int], blocks: int,
                 backend: SparseConvBackend):
        super().__init__()
        widths = [int(w) for w in widths]
        if len(widths) < 2 or min(widths) < 1 or blocks < 1 or in_channels < 1:
            raise InvalidInput(f"UNet needs ≥ 2 positive widths and ≥ 1 block per level, got "
                               f"widths {widths}, blocks {blocks}")
        self.widths = widths
        self.stem = _conv_bn_relu(SubMConv3d(in_channels, widths[0], backend), widths[0])
        self.encoders = nn.ModuleList(_blocks(w, w, blocks, backend) for w in widths)
        self.downs = nn.ModuleList(
            _conv_bn_relu(DownConv3d(a, b, backend), b) for a, b in zip(widths, widths[1:]))
        self.ups = nn.ModuleList(
            _conv_bn_relu(UpConv3d(b, a, backend), a) for a, b in zip(widths, widths[1:]))
        self.decoders = nn.ModuleList(_blocks(2 * w, w, blocks, backend) for w in widths[:-1])

    def forward(self, x: SparseTensor) -> SparseTensor:
        x = self.stem(x)
        skips = []
        for level, encoder in enumerate(self.encoders):
            x = encoder(x)
            if level < len(self.downs):
                skips.append(x)
                x = self.downs[level](x)
        for level in reversed(range(len(self.ups))):
            up = self.ups[level](x)
            x = self.decoders[level](up.with_feats(torch.cat([up.feats, skips[level].feats], 1)))
        return x
