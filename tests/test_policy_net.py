"""PolicyNet: voxelisation, per-point outputs, ScoreNet, checkpoints, losses."""

import numpy as np
import pytest
import torch

from perception.errors import EmptyCloud, InvalidCheckpoint, InvalidInput
from perception.nn.losses import offset_losses, score_loss, soft_iou_target
from perception.nn.model import PolicyNet, load_checkpoint, table_level, voxelize

VOXEL = 0.005
SMALL = dict(num_classes=3, widths=(8, 16), voxel_size_m=VOXEL)


def tabletop_points(seed: int, table_z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A 0.12 m table patch sampled every 2.5 mm (0.3 mm z noise) with one 25 mm block
    (top and sides every 2.5 mm). Returns xyz (N, 3) and the object id per point
    (−1 table, 0 block)."""
    rng = np.random.default_rng(seed)
    g = np.arange(0.0, 0.12, 0.0025)
    table = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    table = np.c_[table, np.full(len(table), table_z)]
    s = np.arange(0.0, 0.025, 0.0025)
    u, v = [a.ravel() for a in np.meshgrid(s, s, indexing="ij")]
    x0, y0 = 0.04 + rng.uniform(0, 0.04, size=2)
    faces = [np.c_[u, v, np.full_like(u, 0.025)], np.c_[u, np.zeros_like(u), v],
             np.c_[u, np.full_like(u, 0.025), v], np.c_[np.zeros_like(u), u, v],
             np.c_[np.full_like(u, 0.025), u, v]]
    block = np.concatenate(faces) + [x0, y0, table_z]
    xyz = np.concatenate([table, block])
    xyz[:, 2] += rng.normal(0.0, 0.0003, len(xyz))
    return xyz, np.r_[np.full(len(table), -1), np.zeros(len(block), dtype=int)]


def small_net(seed: int = 0) -> PolicyNet:
    torch.manual_seed(seed)
    return PolicyNet(**SMALL)


def test_table_plane_sits_mid_voxel_so_it_fills_one_layer():
    # A table exactly on a boundary of the absolute grid (z = 2 voxels): floor(z / voxel)
    # splits its noise into two layers, the net's grid must not.
    xyz, obj = tabletop_points(seed=0, table_z=2 * VOXEL)
    table = xyz[obj < 0]
    naive = np.floor(table / VOXEL)
    assert len(np.unique(naive, axis=0)) > 1.5 * len(np.unique(naive[:, :2], axis=0))
    grid = voxelize(table, VOXEL)
    assert np.ptp(grid.coords[:, 2]) == 0  # one voxel per column
    # Every point maps to the voxel whose centroid is the mean of its points.
    np.testing.assert_allclose(grid.centroid_m[grid.voxel_of_point], table, atol=VOXEL)
    counts = np.bincount(grid.voxel_of_point)
    np.testing.assert_allclose(np.bincount(grid.voxel_of_point, weights=table[:, 0]) / counts,
                               grid.centroid_m[:, 0])


def test_predict_gives_per_point_outputs_mapped_back_from_voxels():
    xyz, _ = tabletop_points(seed=1)
    net = small_net()
    pred = net.predict(xyz)
    n = len(xyz)
    assert pred.sem_prob.shape == (n, 3) and pred.sem_prob.dtype == np.float32
    assert pred.offset_m.shape == (n, 3) and pred.offset_m.dtype == np.float32
    assert pred.features.shape == (n, 8) and pred.features.dtype == np.float32
    np.testing.assert_allclose(pred.sem_prob.sum(1), 1.0, atol=1e-5)
    # All points of a voxel vote for the same centre and carry the same features.
    centre = xyz + pred.offset_m
    for v in np.unique(pred.voxel_idx)[:50]:
        members = pred.voxel_idx == v
        np.testing.assert_allclose(centre[members], centre[members][:1].repeat(members.sum(), 0),
                                   atol=1e-6)
        assert np.all(pred.features[members] == pred.features[members][0])
    # The output follows the points: a permuted cloud gives permuted outputs.
    perm = np.random.default_rng(0).permutation(n)
    again = net.predict(xyz[perm])
    np.testing.assert_allclose(again.sem_prob, pred.sem_prob[perm], atol=1e-5)
    np.testing.assert_allclose(again.offset_m, pred.offset_m[perm], atol=1e-6)
    assert net.training  # predict() restores the mode it found


def test_predict_refuses_bad_clouds():
    net = small_net()
    with pytest.raises(InvalidInput, match=r"\(N, 3\)"):
        net.predict(np.zeros((5, 2)))
    with pytest.raises(InvalidInput, match="NaN"):
        net.predict(np.array([[0.0, 0.0, np.nan]]))
    with pytest.raises(EmptyCloud):
        net.predict(np.zeros((0, 3)))


def test_score_proposals_in_unit_interval_and_independent_of_point_density():
    xyz, obj = tabletop_points(seed=2)
    net = small_net()
    pred = net.predict(xyz)
    block, table = np.flatnonzero(obj == 0), np.flatnonzero(obj < 0)
    s = net.score_proposals(pred, [block, table, block[:40]])
    assert s.shape == (3,) and np.all((s > 0) & (s < 1))
    assert len({round(float(v), 6) for v in s}) == 3  # different proposals, different scores
    assert net.score_proposals(pred, []).shape == (0,)
    # Every point twice: the same voxels, so the same scores (pooling is over voxels).
    doubled = net.predict(np.concatenate([xyz, xyz]))
    s2 = net.score_proposals(doubled, [np.r_[block, block + len(xyz)], table, block[:40]])
    np.testing.assert_allclose(s2, s, atol=1e-5)


def test_score_proposals_refuses_bad_indices():
    xyz, _ = tabletop_points(seed=3)
    net = small_net()
    pred = net.predict(xyz)
    with pytest.raises(InvalidInput, match="outside"):
        net.score_proposals(pred, [np.array([0, len(xyz)])])
    with pytest.raises(InvalidInput, match="non-empty"):
        net.score_proposals(pred, [np.array([], dtype=int)])
    with pytest.raises(InvalidInput, match="integer"):
        net.score_proposals(pred, [np.array([0.0, 1.0])])


def test_checkpoint_round_trip_with_weights_only(tmp_path):
    xyz, obj = tabletop_points(seed=4)
    net = small_net(seed=5)
    net.train()
    net([xyz])  # one training-mode pass moves the batch-norm running statistics
    path = tmp_path / "net.pt"
    net.save(path, extra={"step": 7, "note": "x", "hist": [0.5, None]})
    raw = torch.load(path, weights_only=True)
    assert raw["config"] == {"num_classes": 3, "widths": [8, 16], "voxel_size_m": VOXEL,
                             "backend": "torch", "blocks": 1, "features": "xyz"}
    loaded, extra = load_checkpoint(path)
    assert extra == {"step": 7, "note": "x", "hist": [0.5, None]}
    a, b = net.predict(xyz), PolicyNet.load(path).predict(xyz)
    np.testing.assert_array_equal(a.sem_prob, b.sem_prob)
    np.testing.assert_array_equal(a.offset_m, b.offset_m)
    proposal = [np.flatnonzero(obj == 0)]
    assert net.score_proposals(a, proposal) == loaded.score_proposals(b, proposal)


def test_a_height_feature_net_does_not_see_where_in_the_scene_a_voxel_lies(tmp_path):
    """features="height": one input channel, z above the table. Adding a patch of table 1 m
    away moves the scene centre: the xyz net's outputs on the block change, the height
    net's do not (no sparse conv reaches across the gap). Files without the key (the
    boxes model's) load as "xyz"."""
    xyz, obj = tabletop_points(seed=6)
    far = tabletop_points(seed=7)[0][::4] + [1.0, 0.0, 0.0]
    far[:, 2] = table_level(xyz[:, 2], VOXEL)  # the table level stays where it was
    block = np.flatnonzero(obj == 0)
    assert voxelize(xyz, VOXEL, "height").feats.shape[1] == 1
    np.testing.assert_array_equal(voxelize(xyz, VOXEL, "height").feats[:, 0],
                                  voxelize(xyz, VOXEL).feats[:, 2])
    torch.manual_seed(0)
    height = PolicyNet(**SMALL, features="height")
    xyz_net = small_net()
    for net, same in ((height, True), (xyz_net, False)):
        alone = net.predict(xyz)
        beside = net.predict(np.concatenate([xyz, far]))
        diff = np.abs(alone.offset_m[block] - beside.offset_m[block]).max()
        assert (diff < 1e-6) == same, (net.features, diff)
    height.save(tmp_path / "h.pt")
    assert PolicyNet.load(tmp_path / "h.pt").features == "height"
    raw = torch.load(tmp_path / "h.pt", weights_only=True)
    del raw["config"]["features"]
    raw["state_dict"] = xyz_net.state_dict()
    torch.save(raw, tmp_path / "old.pt")
    assert PolicyNet.load(tmp_path / "old.pt").features == "xyz"
    with pytest.raises(InvalidInput, match="features must be one of"):
        PolicyNet(**SMALL, features="rgb")


def test_checkpoint_errors(tmp_path):
    net = small_net()
    with pytest.raises(InvalidInput, match="ndarray"):
        net.save(tmp_path / "x.pt", extra={"a": np.zeros(2)})
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(InvalidCheckpoint, match="not a cdrgp-policynet-v1"):
        PolicyNet.load(tmp_path / "other.pt")
    with pytest.raises(InvalidCheckpoint, match="not found"):
        PolicyNet.load(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(InvalidCheckpoint, match="readable"):
        PolicyNet.load(tmp_path / "junk.pt")


def test_backward_reaches_every_backbone_and_head_parameter():
    xyz, obj = tabletop_points(seed=6)
    net = small_net()
    out = net([xyz])[0]
    score = net.proposal_logits(out.voxel_features, out.voxel_idx.numpy(), xyz,
                                [np.flatnonzero(obj == 0)])
    (out.sem_logits.sum() + out.offset_m.sum() + score.sum()).backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.any()]
    assert missing == []


def test_offset_and_direction_losses():
    true = torch.tensor([[0.01, 0.0, 0.0], [0.0, 0.02, 0.0], [5.0, 5.0, 5.0]])
    fg = torch.tensor([True, True, False])  # the background row must not count
    l1, direction = offset_losses(true.clone(), true, fg, unit_m=0.01)
    assert float(l1) == 0.0 and float(direction) == pytest.approx(-1.0)
    pred = torch.tensor([[0.0, 0.0, 0.0], [0.0, -0.02, 0.0], [0.0, 0.0, 0.0]])
    l1, direction = offset_losses(pred, true, fg, unit_m=0.01)
    assert float(l1) == pytest.approx((1.0 + 4.0) / 2)  # cm, summed over xyz, mean over points
    assert float(direction) == pytest.approx((0.0 + 1.0) / 2)
    none = torch.zeros(3, dtype=torch.bool)
    assert [float(v) for v in offset_losses(pred, true, none, 0.01)] == [0.0, 0.0]


def test_score_target_is_pointgroup_soft_iou():
    iou = torch.tensor([0.0, 0.25, 0.5, 0.75, 0.9])
    torch.testing.assert_close(soft_iou_target(iou), torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0]))
    logits = torch.tensor([-20.0, 20.0])
    assert float(score_loss(logits, torch.tensor([0.1, 0.95]))) < 1e-6
    assert float(score_loss(logits, torch.tensor([0.95, 0.1]))) > 10.0
