"""Sparse 3D convolution on occupied voxel sites, in pure PyTorch (CPU and CUDA).

Every convolution here is one *kernel map* — for each kernel offset k the (input site,
output site) pairs it links — applied as gather → per-offset matmul with W_k → index_add
into the output. Three maps cover a MinkUNet:

- submanifold conv, kernel 3: output sites = input sites (Graham et al., the paper's
  "sparse convolution"), neighbours found by sorted linearised voxel keys + searchsorted;
- strided conv, kernel 2, stride 2: output sites = unique(coords // 2);
- transposed conv, kernel 2, stride 2: the strided map reversed, back to the finer sites.

Weights are (K, C_in, C_out). Offset index k follows `itertools.product`, so kernel-3
offset k is (dx, dy, dz) ∈ {−1, 0, 1}³ at `conv3d` weight[..., dx+1, dy+1, dz+1] and the
offset of index 26−k is −offset_k; kernel-2 index k = 4dx + 2dy + dz at weight[..., dx, dy, dz].

Coordinates of a tensor at stride s are indices on the grid of pitch s voxels. The maps of
one input's voxel hierarchy live in a `CoordCache` shared by every tensor derived from it,
so each UNet level builds its maps once.
"""

from __future__ import annotations

import itertools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import nn

from perception.errors import InvalidInput

OFFSETS_K3 = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)), dtype=torch.int64)
KERNEL_VOLUME_K3 = 27
KERNEL_VOLUME_K2 = 8


@dataclass(frozen=True)
class KernelMap:
    """(input, output) site pairs grouped by kernel offset: offset k owns the pairs
    bounds[k]:bounds[k+1] of `in_idx`/`out_idx`."""

    in_idx: torch.Tensor  # (P,) int64
    out_idx: torch.Tensor  # (P,) int64
    bounds: tuple[int, ...]  # K + 1 pair offsets; a Python tuple so slicing never syncs a GPU
    n_in: int
    n_out: int

    def transposed(self) -> KernelMap:
        """The map of the adjoint convolution (outputs become inputs, same offsets)."""
        return KernelMap(self.out_idx, self.in_idx, self.bounds, self.n_out, self.n_in)


def _gather_mm_scatter(x: torch.Tensor, weight: torch.Tensor, src: torch.Tensor,
                       dst: torch.Tensor, bounds: tuple[int, ...], n_dst: int) -> torch.Tensor:
    """out[dst_p] += x[src_p] @ weight[k] for every pair p of offset k.

    One gather of all pairs and per-offset matmuls into one preallocated buffer: measured
    on the 2-core CPU this is ~7× faster than one (N, 27·C) im2col matmul at C = 32, since a
    surface occupies only ~9 of the 27 neighbours and the thin im2col GEMM runs slowly."""
    gathered = x.index_select(0, src)
    y = x.new_empty(len(src), weight.shape[2])
    for k in range(weight.shape[0]):
        a, b = bounds[k], bounds[k + 1]
        if b > a:
            torch.mm(gathered[a:b], weight[k], out=y[a:b])
    return x.new_zeros(n_dst, weight.shape[2]).index_add_(0, dst, y)


class _MapConv(torch.autograd.Function):
    """Kernel-map convolution with a hand-written backward: the input gradient is the
    same gather–matmul–scatter on the transposed map with W_kᵀ, and the gathered inputs
    are recomputed instead of kept, so a level saves only its input features."""

    @staticmethod
    def forward(ctx, feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
        ctx.save_for_backward(feats, weight)
        ctx.kmap = kmap
        return _gather_mm_scatter(feats, weight, kmap.in_idx, kmap.out_idx, kmap.bounds,
                                  kmap.n_out)

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        feats, weight = ctx.saved_tensors
        m: KernelMap = ctx.kmap
        grad_out = grad_out.contiguous()
        grad_feats = grad_weight = None
        if ctx.needs_input_grad[0]:
            grad_feats = _gather_mm_scatter(grad_out, weight.transpose(1, 2), m.out_idx,
                                            m.in_idx, m.bounds, m.n_in)
        if ctx.needs_input_grad[1]:
            x_in = feats.index_select(0, m.in_idx)
            g_out = grad_out.index_select(0, m.out_idx)
            grad_weight = torch.empty_like(weight)
            for k in range(weight.shape[0]):
                a, b = m.bounds[k], m.bounds[k + 1]
                torch.mm(x_in[a:b].T, g_out[a:b], out=grad_weight[k])
        return grad_feats, grad_weight, None


def map_conv(feats: torch.Tensor, weight: torch.Tensor, kmap: KernelMap) -> torch.Tensor:
    """Apply the convolution `weight` (K, C_in, C_out) along `kmap` to `feats` (n_in, C_in)."""
    return _MapConv.apply(feats, weight, kmap)


def _bounds(offset_of_pair: torch.Tensor, kernel_volume: int) -> tuple[int, ...]:
    counts = torch.bincount(offset_of_pair, minlength=kernel_volume)
    return (0, *torch.cumsum(counts, 0).tolist())


class _KeySpace:
    """Linearisation of (batch, x, y, z) into one int64 key, with a one-voxel margin on
    every side so neighbours of any site (offsets ±1) get valid, distinct keys."""

    def __init__(self, coords: torch.Tensor):
        self.lo = coords[:, 1:].amin(0) - 1
        self.dims = (coords[:, 1:].amax(0) - self.lo + 2).tolist()
        if math.prod(self.dims) * (int(coords[:, 0].max()) + 1) >= 2 ** 62:
            raise InvalidInput(f"voxel grid {self.dims} too large to linearise into int64 keys")

    def keys(self, coords: torch.Tensor) -> torch.Tensor:
        s = coords[..., 1:] - self.lo
        d0, d1, d2 = self.dims
        return ((coords[..., 0] * d0 + s[..., 0]) * d1 + s[..., 1]) * d2 + s[..., 2]

    def decode(self, keys: torch.Tensor) -> torch.Tensor:
        d0, d1, d2 = self.dims
        z, rest = keys % d2, keys // d2
        y, rest = rest % d1, rest // d1
        x, b = rest % d0, rest // d0
        return torch.stack([b, x + self.lo[0], y + self.lo[1], z + self.lo[2]], dim=1)


def submanifold_map(coords: torch.Tensor) -> KernelMap:
    """Kernel-3 map with output sites = input sites: offset k links input c + offset_k to
    output c wherever both are occupied.

    Only the 13 offsets before the centre are searched: a pair (i → j) of offset k is the
    pair (j → i) of offset 26 − k, and the centre links every site to itself."""
    n = len(coords)
    space = _KeySpace(coords)
    sorted_keys, order = torch.sort(space.keys(coords))
    half = KERNEL_VOLUME_K3 // 2
    shifted = coords.unsqueeze(0).repeat(half, 1, 1)
    shifted[:, :, 1:] += OFFSETS_K3[:half].to(coords.device)[:, None, :]
    queries = space.keys(shifted)  # (13, N)
    pos = torch.searchsorted(sorted_keys, queries).clamp_(max=n - 1)
    hit = sorted_keys[pos] == queries
    # nonzero is row-major, so the pairs come out grouped by offset as KernelMap needs.
    offset_of_pair, out_idx = hit.nonzero(as_tuple=True)
    in_idx = order[pos[offset_of_pair, out_idx]]
    counts = torch.bincount(offset_of_pair, minlength=half).tolist()
    starts = [0, *itertools.accumulate(counts)]
    # Offsets 14..26 mirror 12..0: their pairs are those of offset 26 − k, swapped.
    mirror = [slice(starts[k], starts[k + 1]) for k in reversed(range(half))]
    centre = torch.arange(n, device=coords.device)
    all_in = torch.cat([in_idx, centre, *(out_idx[m] for m in mirror)])
    all_out = torch.cat([out_idx, centre, *(in_idx[m] for m in mirror)])
    bounds = (0, *itertools.accumulate([*counts, n, *reversed(counts)]))
    return KernelMap(all_in, all_out, bounds, n, n)


def downsample_map(coords: torch.Tensor) -> tuple[torch.Tensor, KernelMap]:
    """Sites of the stride-2 grid (unique(coords // 2), sorted by key) and the kernel-2
    map from each fine site to its parent, the offset being the child's corner (c mod 2)."""
    parent = coords.clone()
    parent[:, 1:] = torch.div(coords[:, 1:], 2, rounding_mode="floor")
    corner = coords[:, 1:] - 2 * parent[:, 1:]
    offset = corner[:, 0] * 4 + corner[:, 1] * 2 + corner[:, 2]
    space = _KeySpace(parent)
    coarse_keys, parent_idx = torch.unique(space.keys(parent), return_inverse=True)
    order = torch.argsort(offset, stable=True)
    kmap = KernelMap(order, parent_idx[order], _bounds(offset, KERNEL_VOLUME_K2),
                     len(coords), len(coarse_keys))
    return space.decode(coarse_keys), kmap


class CoordCache:
    """Sites and kernel maps of one input's voxel hierarchy, by tensor stride."""

    def __init__(self) -> None:
        self.coords: dict[int, torch.Tensor] = {}
        self._submanifold: dict[int, KernelMap] = {}
        self._down: dict[int, KernelMap] = {}

    def check(self, coords: torch.Tensor, stride: int) -> None:
        """Register `coords` at `stride`, or refuse other sites under a stride already held
        (they would silently reuse the wrong maps)."""
        held = self.coords.setdefault(stride, coords)
        if held is not coords:
            raise InvalidInput(f"stride {stride} of this coordinate cache holds other sites; "
                               f"build a new SparseTensor (fresh cache) for new coordinates")

    def submanifold(self, stride: int) -> KernelMap:
        if stride not in self._submanifold:
            self._submanifold[stride] = submanifold_map(self.coords[stride])
        return self._submanifold[stride]

    def down(self, stride: int) -> KernelMap:
        """Map from stride to 2·stride; registers the coarse sites."""
        if stride not in self._down:
            coarse, kmap = downsample_map(self.coords[stride])
            self.coords.setdefault(2 * stride, coarse)
            self._down[stride] = kmap
        return self._down[stride]


class SparseTensor:
    """Features on occupied voxel sites: `coords` (N, 4) int64 = (batch, x, y, z) on the
    grid of pitch `stride` voxels, `feats` (N, C) float."""

    def __init__(self, coords: torch.Tensor, feats: torch.Tensor, stride: int = 1,
                 cache: CoordCache | None = None):
        if coords.dtype != torch.int64 or coords.ndim != 2 or coords.shape[1] != 4:
            raise InvalidInput(f"coords must be (N, 4) int64, got {tuple(coords.shape)} "
                               f"{coords.dtype}")
        if feats.ndim != 2 or len(feats) != len(coords) or not feats.is_floating_point():
            raise InvalidInput(f"feats must be (N, C) float with N = {len(coords)}, got "
                               f"{tuple(feats.shape)} {feats.dtype}")
        if len(coords) == 0:
            raise InvalidInput("a SparseTensor needs at least one site")
        if feats.device != coords.device:
            raise InvalidInput(f"coords on {coords.device} but feats on {feats.device}")
        if stride < 1:
            raise InvalidInput(f"stride must be ≥ 1, got {stride}")
        self.coords, self.feats, self.stride = coords, feats, stride
        self.cache = cache if cache is not None else CoordCache()
        self.cache.check(coords, stride)

    def with_feats(self, feats: torch.Tensor) -> SparseTensor:
        """Same sites (and cache), new features."""
        return SparseTensor(self.coords, feats, self.stride, self.cache)

    def at_stride(self, stride: int, feats: torch.Tensor) -> SparseTensor:
        """The cached sites of `stride`, carrying `feats`."""
        return SparseTensor(self.cache.coords[stride], feats, stride, self.cache)


class SparseConvBackend(ABC):
    """The three convolutions a sparse UNet needs; `weight` is (K, C_in, C_out)."""

    @abstractmethod
    def submanifold(self, x: SparseTensor, weight: torch.Tensor) -> SparseTensor:
        """Kernel 3, output sites = input sites."""

    @abstractmethod
    def down(self, x: SparseTensor, weight: torch.Tensor) -> SparseTensor:
        """Kernel 2, stride 2: to the sites unique(coords // 2) at 2·stride."""

    @abstractmethod
    def up(self, x: SparseTensor, weight: torch.Tensor) -> SparseTensor:
        """Transposed kernel 2, stride 2: back to the cached sites at stride / 2."""


class TorchBackend(SparseConvBackend):
    """Kernel maps + gather–matmul–scatter in plain PyTorch."""

    def submanifold(self, x: SparseTensor, weight: torch.Tensor) -> SparseTensor:
        return x.with_feats(map_conv(x.feats, weight, x.cache.submanifold(x.stride)))

    def down(self, x: SparseTensor, weight: torch.Tensor) -> SparseTensor:
        feats = map_conv(x.feats, weight, x.cache.down(x.stride))
        return x.at_stride(2 * x.stride, feats)

    def up(self, x: SparseTensor, weight: torch.Tensor) -> SparseTensor:
        fine = x.stride // 2
        if x.stride % 2 or fine not in x.cache.coords:
            raise InvalidInput(f"no finer sites cached below stride {x.stride} to go up to")
        feats = map_conv(x.feats, weight, x.cache.down(fine).transposed())
        return x.at_stride(fine, feats)


BACKENDS: dict[str, type[SparseConvBackend]] = {"torch": TorchBackend}


def _import_spconv_backend() -> type[SparseConvBackend]:
    """spconv is an optional extra, imported on first use: the pure backend needs none of it."""
    try:
        from perception.nn.spconv_backend import SpconvBackend
    except ImportError as exc:
        raise InvalidInput(f"sparse backend 'spconv' needs the spconv package ({exc}); install "
                           f"the optional extra: pip install 'cdrgp[spconv]'") from None
    return SpconvBackend


# Backends of optional extras: name → loader, run once on first use.
OPTIONAL_BACKENDS: dict[str, Callable[[], type[SparseConvBackend]]] = {
    "spconv": _import_spconv_backend}


def get_backend(name: str) -> SparseConvBackend:
    if name not in BACKENDS and name in OPTIONAL_BACKENDS:
        BACKENDS[name] = OPTIONAL_BACKENDS[name]()
    if name not in BACKENDS:
        raise InvalidInput(f"unknown sparse backend {name!r}; available: "
                           f"{sorted({*BACKENDS, *OPTIONAL_BACKENDS})}")
    return BACKENDS[name]()


class _SparseConv(nn.Module):
    """A bias-free sparse conv (each one here is followed by batch norm)."""

    def __init__(self, kernel_volume: int, fan_in: int, in_channels: int, out_channels: int,
                 backend: SparseConvBackend):
        super().__init__()
        self.backend = backend
        # He initialisation for the ReLU that follows.
        self.weight = nn.Parameter(torch.randn(kernel_volume, in_channels, out_channels)
                                   * math.sqrt(2.0 / fan_in))


class SubMConv3d(_SparseConv):
    def __init__(self, in_channels: int, out_channels: int, backend: SparseConvBackend):
        super().__init__(KERNEL_VOLUME_K3, KERNEL_VOLUME_K3 * in_channels, in_channels,
                         out_channels, backend)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.backend.submanifold(x, self.weight)


class DownConv3d(_SparseConv):
    def __init__(self, in_channels: int, out_channels: int, backend: SparseConvBackend):
        super().__init__(KERNEL_VOLUME_K2, KERNEL_VOLUME_K2 * in_channels, in_channels,
                         out_channels, backend)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.backend.down(x, self.weight)


class UpConv3d(_SparseConv):
    def __init__(self, in_channels: int, out_channels: int, backend: SparseConvBackend):
        # Each fine site receives exactly one offset's contribution: fan-in = C_in.
        super().__init__(KERNEL_VOLUME_K2, in_channels, in_channels, out_channels, backend)

    def forward(self, x: SparseTensor) -> SparseTensor:
        return self.backend.up(x, self.weight)


class SparseBatchNorm(nn.BatchNorm1d):
    def forward(self, x: SparseTensor) -> SparseTensor:  # type: ignore[override]
        return x.with_feats(super().forward(x.feats))


class SparseReLU(nn.Module):
    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.with_feats(torch.relu(x.feats))
