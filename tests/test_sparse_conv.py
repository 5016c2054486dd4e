"""The pure-PyTorch sparse convolutions against dense conv3d / conv_transpose3d."""

import pytest
import torch
import torch.nn.functional as F

from perception.errors import InvalidInput
from perception.nn.sparse import (CoordCache, DownConv3d, SparseTensor, SubMConv3d, UpConv3d,
                                  downsample_map, get_backend, map_conv, submanifold_map)

LO, HI = -4, 4  # coordinate range, negative on purpose (floor division at the origin)
B, C_IN, C_OUT = 2, 3, 5


def random_sites(n: int, seed: int) -> torch.Tensor:
    """(n, 4) distinct random (batch, x, y, z) sites in [LO, HI)³."""
    g = torch.Generator().manual_seed(seed)
    side = HI - LO
    flat = torch.randperm(B * side ** 3, generator=g)[:n]
    b, rest = flat // side ** 3, flat % side ** 3
    xyz = torch.stack([rest // side ** 2, rest // side % side, rest % side], 1) + LO
    return torch.cat([b[:, None], xyz], 1)


def dense(coords: torch.Tensor, feats: torch.Tensor, lo: int, side: int) -> torch.Tensor:
    """(B, C, side, side, side) grid holding `feats` at `coords` (origin `lo`), zero elsewhere."""
    grid = feats.new_zeros(B, feats.shape[1], side, side, side)
    c = coords[:, 1:] - lo
    grid[coords[:, 0], :, c[:, 0], c[:, 1], c[:, 2]] = feats
    return grid


def at_sites(grid: torch.Tensor, coords: torch.Tensor, lo: int) -> torch.Tensor:
    c = coords[:, 1:] - lo
    return grid[coords[:, 0], :, c[:, 0], c[:, 1], c[:, 2]]


def test_submanifold_matches_dense_conv_masked_to_input_sites():
    coords = random_sites(150, seed=0)
    feats = torch.randn(len(coords), C_IN, dtype=torch.float64)
    w_dense = torch.randn(C_OUT, C_IN, 3, 3, 3, dtype=torch.float64)
    ref = at_sites(F.conv3d(dense(coords, feats, LO, HI - LO), w_dense, padding=1), coords, LO)
    conv = SubMConv3d(C_IN, C_OUT, get_backend("torch")).double()
    with torch.no_grad():
        conv.weight.copy_(w_dense.permute(2, 3, 4, 1, 0).reshape(27, C_IN, C_OUT))
    out = conv(SparseTensor(coords, feats))
    assert out.coords is coords
    torch.testing.assert_close(out.feats, ref)


def test_strided_conv_matches_dense_stride_2():
    coords = random_sites(150, seed=1)
    feats = torch.randn(len(coords), C_IN, dtype=torch.float64)
    w_dense = torch.randn(C_OUT, C_IN, 2, 2, 2, dtype=torch.float64)
    ref_grid = F.conv3d(dense(coords, feats, LO, HI - LO), w_dense, stride=2)
    conv = DownConv3d(C_IN, C_OUT, get_backend("torch")).double()
    with torch.no_grad():
        conv.weight.copy_(w_dense.permute(2, 3, 4, 1, 0).reshape(8, C_IN, C_OUT))
    out = conv(SparseTensor(coords, feats))
    parents = torch.div(coords, 2, rounding_mode="floor")
    parents[:, 0] = coords[:, 0]
    assert out.stride == 2
    assert len(out.coords) == len(torch.unique(parents, dim=0))
    torch.testing.assert_close(out.feats, at_sites(ref_grid, out.coords, LO // 2))


def test_transposed_conv_matches_dense_back_to_the_finer_sites():
    coords = random_sites(150, seed=2)
    x = SparseTensor(coords, torch.zeros(len(coords), C_IN, dtype=torch.float64))
    coarse_coords, _ = downsample_map(coords)
    coarse_feats = torch.randn(len(coarse_coords), C_IN, dtype=torch.float64)
    w_dense = torch.randn(C_IN, C_OUT, 2, 2, 2, dtype=torch.float64)
    ref_grid = F.conv_transpose3d(dense(coarse_coords, coarse_feats, LO // 2, (HI - LO) // 2),
                                  w_dense, stride=2)
    up = UpConv3d(C_IN, C_OUT, get_backend("torch")).double()
    with torch.no_grad():
        up.weight.copy_(w_dense.permute(2, 3, 4, 0, 1).reshape(8, C_IN, C_OUT))
    x.cache.down(1)  # registers the coarse sites, as a strided conv does
    torch.testing.assert_close(x.cache.coords[2], coarse_coords)
    out = up(x.at_stride(2, coarse_feats))
    assert out.stride == 1 and out.coords is coords
    torch.testing.assert_close(out.feats, at_sites(ref_grid, coords, LO))


@pytest.mark.parametrize("kind", ["submanifold", "down", "up"])
def test_gradients_match_finite_differences(kind):
    coords = random_sites(14, seed=3)
    kmap = submanifold_map(coords) if kind == "submanifold" else downsample_map(coords)[1]
    kmap = kmap.transposed() if kind == "up" else kmap
    feats = torch.randn(kmap.n_in, 2, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(len(kmap.bounds) - 1, 2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda f, w: map_conv(f, w, kmap), (feats, weight))


def test_maps_are_built_once_per_stride_and_reused():
    coords = random_sites(80, seed=4)
    x = SparseTensor(coords, torch.randn(len(coords), C_IN))
    backend = get_backend("torch")
    a = SubMConv3d(C_IN, C_IN, backend)(x)
    kmap = x.cache.submanifold(1)
    SubMConv3d(C_IN, C_IN, backend)(a)
    assert x.cache.submanifold(1) is kmap
    down = DownConv3d(C_IN, C_IN, backend)(a)
    assert down.coords is x.cache.coords[2]
    assert UpConv3d(C_IN, C_IN, backend)(down).coords is coords


def test_bad_input_is_refused():
    coords = random_sites(10, seed=5)
    with pytest.raises(InvalidInput, match="int64"):
        SparseTensor(coords.int(), torch.zeros(10, 1))
    with pytest.raises(InvalidInput, match="feats"):
        SparseTensor(coords, torch.zeros(9, 1))
    with pytest.raises(InvalidInput, match="unknown sparse backend"):
        get_backend("nope")
    cache = CoordCache()
    SparseTensor(coords, torch.zeros(10, 1), cache=cache)
    with pytest.raises(InvalidInput, match="other sites"):
        SparseTensor(coords.clone(), torch.zeros(10, 1), cache=cache)
    with pytest.raises(InvalidInput, match="no finer sites"):
        UpConv3d(1, 1, get_backend("torch"))(SparseTensor(coords, torch.zeros(10, 1), stride=2))
