"""The spconv backend against the pure-PyTorch one: same sites, same outputs, same
gradients, per convolution and through the whole network; its patched CPU scatter; and a
clear refusal without spconv installed."""

import sys

import numpy as np
import pytest
import torch
from spconv.core_cc.csrc.sparse.all import SpconvOps
from spconv.pytorch.cppcore import torch_tensor_to_tv

from perception.errors import InvalidInput
from perception.nn import sparse
from perception.nn.model import PolicyNet
from perception.nn.sparse import SparseTensor, get_backend
from perception.nn.spconv_backend import SpconvBackend

TOL = dict(atol=1e-5, rtol=1e-5)
C_IN, C_OUT = 3, 5


def random_sites(n: int, seed: int) -> torch.Tensor:
    """(n, 4) distinct random (batch, x, y, z) sites, 2 scenes, in [−5, 4)³: negative and an
    odd extent on purpose (the shift to spconv's indices ≥ 0, the last layer of a stride)."""
    g = torch.Generator().manual_seed(seed)
    lo, side = -5, 9
    flat = torch.randperm(2 * side ** 3, generator=g)[:n]
    b, rest = flat // side ** 3, flat % side ** 3
    xyz = torch.stack([rest // side ** 2, rest // side % side, rest % side], 1) + lo
    return torch.cat([b[:, None], xyz], 1)


def run(backend_name: str, kind: str, coords: torch.Tensor, feats: torch.Tensor,
        weight: torch.Tensor) -> tuple[SparseTensor, torch.Tensor, torch.Tensor]:
    """Output of one conv and the gradients of a fixed random loss w.r.t. feats and weight."""
    backend = get_backend(backend_name)
    feats = feats.clone().requires_grad_()
    weight = weight.clone().requires_grad_()
    x = SparseTensor(coords, torch.zeros(len(coords), C_IN))
    if kind == "up":  # a strided conv first registers the coarse sites, as in a UNet
        x = backend.down(x, torch.zeros(8, C_IN, C_IN))
    out = getattr(backend, kind)(x.with_feats(feats), weight)
    g = torch.Generator().manual_seed(7)
    (out.feats * torch.randn(out.feats.shape, generator=g)).sum().backward()
    return out, feats.grad, weight.grad


@pytest.mark.parametrize("kind", ["submanifold", "down", "up"])
def test_each_conv_matches_the_torch_backend_with_gradients(kind):
    torch.manual_seed(0)
    coords = random_sites(600, seed=0)
    n_in = len(coords) if kind != "up" else len(sparse.downsample_map(coords)[0])
    feats = torch.randn(n_in, C_IN)
    weight = torch.randn(27 if kind == "submanifold" else 8, C_IN, C_OUT)
    ref, ref_dfeats, ref_dweight = run("torch", kind, coords, feats, weight)
    out, dfeats, dweight = run("spconv", kind, coords, feats, weight)
    assert out.stride == ref.stride
    assert torch.equal(out.coords, ref.coords)
    if kind != "down":
        assert out.coords is coords
    torch.testing.assert_close(out.feats, ref.feats, **TOL)
    torch.testing.assert_close(dfeats, ref_dfeats, **TOL)
    torch.testing.assert_close(dweight, ref_dweight, **TOL)


def test_backends_share_a_coordinate_cache():
    # Coarse sites registered by the torch backend are the ones spconv's pairs number into.
    torch.manual_seed(1)
    coords = random_sites(300, seed=1)
    x = SparseTensor(coords, torch.randn(len(coords), C_IN))
    torch_down = get_backend("torch").down(x, torch.randn(8, C_IN, C_OUT))
    spconv = get_backend("spconv")
    spconv_down = spconv.down(x, torch.randn(8, C_IN, C_OUT))
    assert spconv_down.coords is torch_down.coords
    w = torch.randn(8, C_OUT, C_IN)
    torch.testing.assert_close(spconv.up(spconv_down, w).feats,
                               get_backend("torch").up(spconv_down, w).feats, **TOL)


def scene(seed: int) -> np.ndarray:
    """A 0.1 m table patch with a 25 mm block on it, 2 mm apart with noise."""
    rng = np.random.default_rng(seed)
    g = np.arange(0.0, 0.1, 0.002)
    table = np.c_[np.stack(np.meshgrid(g, g), -1).reshape(-1, 2), np.zeros(len(g) ** 2)]
    s = np.arange(0.0, 0.025, 0.002)
    u, v = [a.ravel() for a in np.meshgrid(s, s)]
    block = np.concatenate([np.c_[u, v, np.full_like(u, 0.025)], np.c_[u, np.zeros_like(u), v],
                            np.c_[np.zeros_like(u), u, v]]) + [0.04, 0.03, 0.0]
    xyz = np.concatenate([table, block])
    return xyz + rng.normal(0.0, 0.0003, xyz.shape)


@pytest.mark.parametrize("train", [False, True])
def test_policy_net_matches_with_the_same_weights(train):
    torch.manual_seed(0)
    nets = {name: PolicyNet(num_classes=3, widths=(8, 16, 24), backend=name)
            for name in ("torch", "spconv")}
    nets["spconv"].load_state_dict(nets["torch"].state_dict())
    scenes = [scene(0), scene(1)]
    outs, grads = {}, {}
    for name, net in nets.items():
        net.train(train)
        outs[name] = net(scenes)
        loss = sum((o.sem_logits.square().mean() + o.offset_m.square().mean())
                   for o in outs[name])
        loss.backward()
        grads[name] = {k: p.grad for k, p in net.named_parameters() if p.grad is not None}
    for ref, out in zip(outs["torch"], outs["spconv"]):
        torch.testing.assert_close(out.sem_logits, ref.sem_logits, **TOL)
        torch.testing.assert_close(out.offset_m, ref.offset_m, **TOL)
        torch.testing.assert_close(out.voxel_features, ref.voxel_features, **TOL)
    assert grads["torch"].keys() == grads["spconv"].keys()
    for k, g in grads["torch"].items():
        torch.testing.assert_close(grads["spconv"][k], g, atol=1e-4, rtol=1e-4, msg=k)


def test_cpu_scatter_add_is_exact():
    # Unpatched, spconv's kernel misplaced rows in 20–60 % of such calls on the
    # 2-core dev machine (the race needs two threads running at once: a loaded one hides it).
    g = torch.Generator().manual_seed(2)
    for _ in range(50):
        index = torch.randperm(20000, generator=g)[:5000].int()
        rows = torch.randn(5000, 16, generator=g)
        out = torch.zeros(20000, 16)
        SpconvOps.scatter_add_cpu(torch_tensor_to_tv(out), torch_tensor_to_tv(rows),
                                  torch_tensor_to_tv(index))
        assert torch.equal(out, torch.zeros(20000, 16).index_add_(0, index.long(), rows))


def test_the_backend_comes_from_get_backend():
    assert isinstance(get_backend("spconv"), SpconvBackend)


def test_without_spconv_get_backend_says_which_extra_to_install(monkeypatch):
    monkeypatch.delitem(sparse.BACKENDS, "spconv", raising=False)
    monkeypatch.delitem(sys.modules, "perception.nn.spconv_backend")
    # A None entry makes `import` raise ImportError, as if spconv were not installed.
    for name in [m for m in sys.modules if m == "spconv" or m.startswith("spconv.")]:
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(InvalidInput, match=r"pip install 'cdrgp\[spconv\]'"):
        get_backend("spconv")
    with pytest.raises(InvalidInput, match="unknown sparse backend.*'spconv'"):
        get_backend("nope")
