"""spconv 2.x as a `SparseConvBackend`: its index-pair generation and gather–GEMM–scatter
kernels, through its functional API on our weights and our site order. The `spconv` wheel
of the optional extra is spconv's CPU build; its CUDA builds (spconv-cu1xx) have the same
API but are not tested here.

- Weights: ours are (K, C_in, C_out); spconv's native algorithm takes (C_out, K, C_in)
  (its "KRSC" layout with the kernel dims flattened) and numbers offsets as we do —
  row-major over the kernel window, applied as cross-correlation — so a permute converts.
- Sites: spconv wants int32 indices ≥ 0 inside a `spatial_shape`. Each level is shifted
  by an even `lo` per axis, so floor division by 2 — and with it the corner, our kernel-2
  offset — is the same before and after the shift.
- Order: a submanifold conv keeps its input sites. A strided conv's sites come out in
  spconv's hash order; its pairs are renumbered once into our order (lexicographic
  (batch, x, y, z), as `downsample_map` sorts them), so its output and the transposed
  conv's input need no per-call permutation. The transposed conv is spconv's inverse
  conv on the strided conv's pairs, exactly the adjoint map `TorchBackend.up` uses.
- Reuse: the pairs of each (kind, stride) are kept per `CoordCache` — the role of
  spconv's `indice_key` — so a UNet level generates them once per input.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import torch
from cumm import tensorview as tv
from spconv.core_cc.csrc.sparse.all import SpconvOps
from spconv.pytorch import functional as spconv_functional
from spconv.pytorch import ops as spconv_ops
from spconv.pytorch.ops import ConvAlgo

from perception.errors import InvalidInput
from perception.nn.sparse import CoordCache, SparseConvBackend, SparseTensor


def _patch_cpu_backward_stream() -> None:
    """The "stream patch": spconv 2.3's `ops.indice_conv_backward` asks
    `torch.cuda.current_stream()` for a stream before it branches on the device, so on a
    CPU-only torch every backward raises "Torch not compiled with CUDA enabled". Its CPU
    branch never uses the stream, so where CUDA is absent it gets 0, the null stream
    spconv's own CPU paths pass; with CUDA present nothing changes."""
    cuda_stream = spconv_ops.get_current_stream

    def current_stream() -> int:
        return cuda_stream() if torch.cuda.is_available() else 0

    spconv_ops.get_current_stream = current_stream


def _patch_cpu_scatter_add() -> None:
    """spconv 2.3's CPU `scatter_add_cpu` (every non-centre offset of every CPU conv,
    forward and backward) races: its OpenMP loop shares the row pointers it captures by
    reference, so with more than one thread a row now and then receives another row's
    product: on the 2-core dev machine, 1 to 4 wrong rows of 5000 in 20–60 % of calls.
    Torch's `index_add_` does the same accumulation, race-free, on the same memory (with
    an int64 index: an int32 one runs ~5× slower)."""

    def scatter_add_cpu(out: tv.Tensor, inp: tv.Tensor, inds: tv.Tensor) -> None:
        index = torch.from_numpy(inds.numpy_view()).long()
        rows = torch.from_numpy(inp.numpy_view())[:len(index)]
        torch.from_numpy(out.numpy_view()).index_add_(0, index, rows)

    SpconvOps.scatter_add_cpu = staticmethod(scatter_add_cpu)


_patch_cpu_backward_stream()
_patch_cpu_scatter_add()

# spconv's site indices are int32 (its hash keys widen to int64 on large grids).
_INT32_MAX = 2 ** 31 - 1


@dataclass(frozen=True)
class _Pairs:
    """spconv index pairs of one convolution: (2, K, ·) int32 (input, output) site
    indices per offset, offset k owning the first pair_num[k]."""

    pairs: torch.Tensor
    pair_num: torch.Tensor
    n_out: int


def _spconv_sites(coords: torch.Tensor) -> tuple[torch.Tensor, list[int], int, torch.Tensor]:
    """int32 indices, spatial shape, batch size and the (even) shift `lo` of our sites.

    The shape is rounded up to even: spconv's kernel-2 stride-2 output shape is
    (D − 2) // 2 + 1, which for odd D would drop the sites in the last layer."""
    lo = torch.div(coords[:, 1:].amin(0), 2, rounding_mode="floor") * 2
    shifted = coords[:, 1:] - lo
    shape = ((shifted.amax(0) // 2 + 1) * 2).tolist()
    if max(shape) > _INT32_MAX:
        raise InvalidInput(f"voxel grid {shape} too large for spconv's int32 indices")
    batch_size = int(coords[:, 0].max()) + 1
    indices = torch.cat([coords[:, :1], shifted], 1).int().contiguous()
    return indices, shape, batch_size, lo


class SpconvBackend(SparseConvBackend):
    """spconv's native (gather–GEMM–scatter) algorithm on its own index pairs."""

    def __init__(self) -> None:
        # Per coordinate cache: pairs by ("subm" | "down", stride). Weak keys, so the pairs
        # go with the input they belong to.
        self._pairs: weakref.WeakKeyDictionary[CoordCache, dict[tuple[str, int], _Pairs]] = (
            weakref.WeakKeyDictionary())

    def _held(self, cache: CoordCache) -> dict[tuple[str, int], _Pairs]:
        return self._pairs.setdefault(cache, {})

    def _submanifold_pairs(self, cache: CoordCache, stride: int) -> _Pairs:
        held = self._held(cache)
        if ("subm", stride) not in held:
            coords = cache.coords[stride]
            indices, shape, batch_size, _ = _spconv_sites(coords)
            _, pairs, pair_num = spconv_ops.get_indice_pairs(
                indices, batch_size, shape, ConvAlgo.Native, ksize=[3] * 3, stride=[1] * 3,
                padding=[1] * 3, dilation=[1] * 3, out_padding=[0] * 3, subm=True)
            held["subm", stride] = _Pairs(pairs, pair_num, len(coords))
        return held["subm", stride]

    def _down_pairs(self, cache: CoordCache, stride: int) -> _Pairs:
        """Pairs from `stride` to 2·stride with outputs renumbered into our order; registers
        the coarse sites unless the cache holds them (then they must be the same)."""
        held = self._held(cache)
        if ("down", stride) not in held:
            indices, shape, batch_size, lo = _spconv_sites(cache.coords[stride])
            out_ids, pairs, pair_num = spconv_ops.get_indice_pairs(
                indices, batch_size, shape, ConvAlgo.Native, ksize=[2] * 3, stride=[2] * 3,
                padding=[0] * 3, dilation=[1] * 3, out_padding=[0] * 3)
            out = out_ids.long()
            d0, d1, d2 = (s // 2 for s in shape)
            order = torch.argsort(((out[:, 0] * d0 + out[:, 1]) * d1 + out[:, 2]) * d2
                                  + out[:, 3])
            coarse = out[order]
            coarse[:, 1:] += lo // 2
            held_coarse = cache.coords.setdefault(2 * stride, coarse)
            if held_coarse is not coarse and not torch.equal(held_coarse, coarse):
                raise InvalidInput(f"stride {2 * stride} of this coordinate cache holds sites "
                                   f"other than the strided conv's")
            rank = torch.empty_like(order)
            rank[order] = torch.arange(len(order), device=order.device)
            pairs = pairs.clone()
            valid = (torch.arange(pairs.shape[2], device=pairs.device)[None, :]
                     < pair_num.to(pairs.device)[:, None])
            pairs[1][valid] = rank[pairs[1][valid].long()].int()
            held["down", stride] = _Pairs(pairs, pair_num, len(coarse))
        return held["down", stride]

    def submanifold(self, x: SparseTensor, weight: torch.Tensor) -> SparseTensor:
        p = self._submanifold_pairs(x.cache, x.stride)
        feats = spconv_functional.indice_subm_conv(x.feats, _filters(weight), p.pairs,
                                                   p.pair_num, p.n_out, ConvAlgo.Native)
        return x.with_feats(feats)

    def down(self, x: SparseTensor, weight: torch.Tensor) -> SparseTensor:
        p = self._down_pairs(x.cache, x.stride)
        feats = spconv_functional.indice_conv(x.feats, _filters(weight), p.pairs, p.pair_num,
                                              p.n_out, ConvAlgo.Native)
        return x.at_stride(2 * x.stride, feats)

    def up(self, x: SparseTensor, weight: torch.Tensor) -> SparseTensor:
        fine = x.stride // 2
        if x.stride % 2 or fine not in x.cache.coords:
            raise InvalidInput(f"no finer sites cached below stride {x.stride} to go up to")
        p = self._down_pairs(x.cache, fine)
        feats = spconv_functional.indice_inverse_conv(x.feats, _filters(weight), p.pairs,
                                                      p.pair_num, len(x.cache.coords[fine]),
                                                      ConvAlgo.Native)
        return x.at_stride(fine, feats)


def _filters(weight: torch.Tensor) -> torch.Tensor:
    """Our (K, C_in, C_out) weight as spconv's (C_out, K, C_in)."""
    return weight.permute(2, 0, 1).contiguous()
