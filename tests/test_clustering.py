"""Geo-Clustering (Alg. 1 lines 4–11) and the closed-set originals, on synthetic voxel
clouds: box surfaces sampled on a 5 mm grid like the policy's voxel centroids."""

from __future__ import annotations

import numpy as np
import pytest

from scipy.spatial import cKDTree

from perception.clustering import (closed_set_pbnet, closed_set_pointgroup, pbnet_cluster,
                                   point_density, pointgroup_cluster, proposals_of)
from perception.errors import EmptyCloud, InvalidInput
from perception.types import PerceptionParams

P = PerceptionParams()
PITCH = 0.005


def box_surface(x: float, y: float, sx: float, sy: float, sz: float) -> np.ndarray:
    """Top and four sides of an axis-aligned box standing on z = 0, sampled every 5 mm."""
    u = np.arange(PITCH / 2, sx, PITCH) - sx / 2
    v = np.arange(PITCH / 2, sy, PITCH) - sy / 2
    w = np.arange(PITCH / 2, sz, PITCH)
    top = np.array([(a, b, sz) for a in u for b in v])
    sides = [np.array([(s * sx / 2, b, c) for b in v for c in w]) for s in (-1, 1)]
    sides += [np.array([(a, s * sy / 2, c) for a in u for c in w]) for s in (-1, 1)]
    return np.vstack([top, *sides]) + [x, y, 0.0]


def pbnet(p, **kw):
    args = dict(radius_m=P.pbnet_radius_m, d_theta=P.d_theta, min_fraction=P.pbnet_min_fraction,
                vote_radius_m=P.pbnet_vote_radius_m) | kw
    return pbnet_cluster(p, **args)


def same_partition(labels: np.ndarray, truth: np.ndarray) -> bool:
    pairs = {(a, b) for a, b in zip(labels, truth)}
    return len(pairs) == len(set(labels)) == len(set(truth))


A = box_surface(0.0, 0.0, 0.05, 0.025, 0.025)
B = box_surface(0.08, 0.0, 0.025, 0.025, 0.025)
TWO = np.vstack([A, B])
TRUTH = np.r_[np.zeros(len(A), int), np.ones(len(B), int)]


@pytest.mark.parametrize("cluster", [lambda p: pointgroup_cluster(p, P.pointgroup_radius_m,
                                                                  P.pointgroup_min_points),
                                     pbnet])
def test_separate_boxes_are_separate_clusters(cluster):
    labels = cluster(TWO)
    assert same_partition(labels, TRUTH)
    assert set(labels) == {0, 1}


def test_density_counts_the_other_points_within_r():
    # On a 5 mm surface grid r = 6 mm reaches the 4 face neighbours only.
    grid = np.array([(a, b, 0.0) for a in range(5) for b in range(5)]) * PITCH
    density = point_density(cKDTree(grid), grid, P.pbnet_radius_m)
    assert density.reshape(5, 5)[2, 2] == 4 and density.reshape(5, 5)[0, 0] == 2
    assert density.reshape(5, 5)[0, 2] == 3


def test_thin_strand_bridges_pointgroup_but_not_pbnet():
    # A 1-voxel-wide line (density 2 ≤ d_θ) from box A to box B: PointGroup's distance
    # clustering merges the boxes, PBNet's density split keeps the line out of H, so it
    # cannot link them; its points near a box join that box, the middle stays out.
    x = np.arange(0.025 + PITCH, 0.0675 - PITCH / 2, PITCH)
    strand = np.c_[x, np.zeros_like(x), np.full_like(x, 0.0225)]
    p = np.vstack([TWO, strand])
    pg = pointgroup_cluster(p, P.pointgroup_radius_m, P.pointgroup_min_points)
    assert len(set(pg)) == 1
    pb = pbnet(p)
    assert same_partition(pb[:len(TWO)], TRUTH)
    d_a, d_b = cKDTree(A).query(strand)[0], cKDTree(B).query(strand)[0]
    nearer = np.where(d_a < d_b, pb[0], pb[len(A)])
    line = pb[len(TWO):]
    joined = line >= 0
    assert np.all(line[joined] == nearer[joined])
    assert np.all(joined[np.minimum(d_a, d_b) <= P.pbnet_vote_radius_m])
    assert not np.all(joined)  # the middle of the line is near neither box


def test_isolated_specks_are_unassigned():
    specks = np.array([[0.3, 0.3, 0.01], [0.3, 0.4, 0.01], [-0.3, 0.2, 0.02]])
    p = np.vstack([TWO, specks])
    for labels in (pointgroup_cluster(p, P.pointgroup_radius_m, P.pointgroup_min_points),
                   pbnet(p)):
        assert np.all(labels[-3:] == -1)
        assert same_partition(labels[:-3], TRUTH)


def test_small_dense_fragment_dissolves_and_is_voted_or_dropped():
    # 3 × 3 dense patches (density up to 4 > d_θ) under 5 % of the foreground: one far
    # away (stays −1), one 8 mm from box B's side (joins B by voting).
    patch = np.array([(a, b, 0.0) for a in range(3) for b in range(3)]) * PITCH
    far = patch + [0.3, 0.3, 0.01]
    near = patch[:, [2, 0, 1]] + [0.0925 + 0.008, -0.005, 0.0025]  # parallel to the side
    p = np.vstack([TWO, far, near])
    assert 9 < 0.05 * len(p)
    labels = pbnet(p, min_fraction=0.05)
    assert np.all(labels[len(TWO):len(TWO) + 9] == -1)
    assert set(labels[len(TWO) + 9:]) == {labels[len(A)]}
    # Without the size check both patches are instances of their own.
    assert len(set(pbnet(p, min_fraction=0.0)) - {-1}) == 4


def test_pointgroup_min_points():
    labels = pointgroup_cluster(TWO, P.pointgroup_radius_m, min_points=len(B) + 1)
    assert set(labels[len(A):]) == {-1} and set(labels[:len(A)]) == {0}


def test_proposals_of_lists_indices_per_cluster():
    labels = np.array([1, -1, 0, 1, 0])
    assert [x.tolist() for x in proposals_of(labels)] == [[2, 4], [0, 3]]
    assert proposals_of(np.array([-1, -1])) == []


# Two touching boxes (1 mm gap): geometry merges them; classes or offsets separate them.
C = box_surface(0.0255, 0.0, 0.025, 0.025, 0.025) + [0.001, 0.0, 0.0]
TOUCHING = np.vstack([A, C])
CENTRES = np.array([A.mean(axis=0), C.mean(axis=0)])
OFFSETS = CENTRES[TRUTH] - TOUCHING


def sem_prob(classes: np.ndarray, m: int = 4) -> np.ndarray:
    s = np.full((len(classes), m), 0.1 / (m - 1))
    s[np.arange(len(classes)), classes] = 0.9
    return s


def test_touching_boxes_merge_in_original_coordinates():
    assert len(set(pbnet(TOUCHING))) == 1
    assert len(set(pointgroup_cluster(TOUCHING, P.pointgroup_radius_m,
                                      P.pointgroup_min_points))) == 1


def test_closed_set_pbnet_separates_by_class_and_by_shifted_coordinates():
    labels = closed_set_pbnet(TOUCHING, sem_prob(TRUTH + 1), np.zeros_like(TOUCHING),
                              P.pbnet_radius_m, P.d_theta, P.pbnet_min_fraction,
                              P.pbnet_vote_radius_m)
    assert same_partition(labels, TRUTH)
    noisy = OFFSETS + np.random.default_rng(0).normal(0, 0.002, OFFSETS.shape)
    same_class = sem_prob(np.ones(len(TOUCHING), int))
    labels = closed_set_pbnet(TOUCHING, same_class, noisy, P.pbnet_radius_m, P.d_theta,
                              P.pbnet_min_fraction, P.pbnet_vote_radius_m)
    assert same_partition(labels, TRUTH)


def test_closed_set_pbnet_drops_background_class():
    classes = TRUTH + 1
    classes[:10] = 0
    labels = closed_set_pbnet(TOUCHING, sem_prob(classes), OFFSETS, P.pbnet_radius_m, P.d_theta,
                              P.pbnet_min_fraction, P.pbnet_vote_radius_m)
    assert np.all(labels[:10] == -1) and np.all(labels[10:] >= 0)


def test_closed_set_pointgroup_dual_set_holds_both_groupings():
    proposals = closed_set_pointgroup(TOUCHING, sem_prob(np.ones(len(TOUCHING), int)), OFFSETS,
                                      P.pointgroup_radius_m, P.shift_radius_m,
                                      P.pointgroup_min_points)
    as_sets = [frozenset(x.tolist()) for x in proposals]
    assert frozenset(range(len(TOUCHING))) in as_sets  # original coordinates: merged
    assert frozenset(np.flatnonzero(TRUTH == 0).tolist()) in as_sets  # shifted: exact
    assert frozenset(np.flatnonzero(TRUTH == 1).tolist()) in as_sets


def test_bad_inputs():
    with pytest.raises(EmptyCloud):
        pbnet(np.zeros((0, 3)))
    with pytest.raises(InvalidInput):
        pointgroup_cluster(np.zeros((5, 2)), 0.01, 1)
    with pytest.raises(InvalidInput, match="radius_m"):
        pointgroup_cluster(TWO, 0.0, 1)
    with pytest.raises(InvalidInput, match="min_fraction"):
        pbnet(TWO, min_fraction=1.0)
    with pytest.raises(InvalidInput, match="d_theta"):
        pbnet(TWO, d_theta=-1)
    with pytest.raises(InvalidInput, match="offset_m"):
        closed_set_pbnet(TWO, sem_prob(TRUTH + 1), np.zeros((3, 3)), 0.006, 2, 0.01, 0.012)
    with pytest.raises(InvalidInput, match="sem_prob"):
        closed_set_pointgroup(TWO, np.ones((len(TWO), 1)), np.zeros_like(TWO), 0.0075, 0.0075, 1)
