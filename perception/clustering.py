"""Geo-Clustering (paper "Geo-Clustering", Alg. 1 lines 4–11) and the closed-set originals.

The policy clusters the SSGC-Seg foreground in the ORIGINAL coordinates: a network's
offsets degrade when the camera changes, the geometry does not. Two interchangeable
variants, both returning a label per point (−1 = in no instance, else 0..K−1):

- `pointgroup_cluster`: PointGroup's distance clustering (ball query + BFS);
- `pbnet_cluster`: PBNet's binary clustering (density split, BFS on the dense points,
  voting for the sparse ones), the paper's choice.

`closed_set_pointgroup` / `closed_set_pbnet` are the original closed-set pipelines
(per semantic class, in offset-shifted coordinates); they exist only for the Table 1
comparison of closed-set vs. open-world clustering.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from perception.baseline import euclidean_clusters
from perception.errors import InvalidInput, checked_points


def _check_positive(**values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            raise InvalidInput(f"{name} must be > 0, got {value}")


def _relabelled(labels: np.ndarray) -> np.ndarray:
    """Labels renumbered 0..K−1 in order of first appearance of each kept cluster; −1 kept."""
    out = np.full(len(labels), -1, dtype=np.int64)
    kept = labels >= 0
    if np.any(kept):
        uniq, first = np.unique(labels[kept], return_index=True)
        rank = np.empty(len(uniq), dtype=np.int64)
        rank[np.argsort(first)] = np.arange(len(uniq))
        out[kept] = rank[np.searchsorted(uniq, labels[kept])]
    return out


def _drop_small(labels: np.ndarray, min_points: int) -> np.ndarray:
    """Clusters with fewer than `min_points` points become −1; the rest renumbered."""
    out = labels.copy()
    kept = out >= 0
    counts = np.bincount(out[kept]) if np.any(kept) else np.zeros(0, dtype=np.int64)
    out[kept & (counts[np.maximum(out, 0)] < min_points)] = -1
    return _relabelled(out)


def proposals_of(labels: np.ndarray) -> list[np.ndarray]:
    """Point indices of each cluster 0..K−1 of a label array (−1 left out)."""
    labels = np.asarray(labels)
    kept = np.flatnonzero(labels >= 0)
    order = kept[np.argsort(labels[kept], kind="stable")]
    if len(order) == 0:
        return []
    starts = np.flatnonzero(np.diff(labels[order])) + 1
    return np.split(order, starts)


def pointgroup_cluster(p: np.ndarray, radius_m: float, min_points: int) -> np.ndarray:
    """PointGroup distance clustering (Geo-Clustering, "PointGroup + Ours").

    Two points are linked when at most `radius_m` apart (ball query); clusters are the
    connected components (BFS over the links). Clusters with fewer than `min_points`
    points are noise (−1)."""
    p = checked_points(p, 3, "foreground points")
    _check_positive(radius_m=radius_m)
    return _drop_small(euclidean_clusters(p, radius_m), min_points)


def point_density(tree: cKDTree, p: np.ndarray, radius_m: float) -> np.ndarray:
    """Alg. 1 line 5: the density of each point, the number of OTHER points within
    `radius_m` of it."""
    return tree.query_ball_point(p, radius_m, return_length=True) - 1


def pbnet_cluster(p: np.ndarray, radius_m: float, d_theta: int, min_fraction: float,
                  vote_radius_m: float) -> np.ndarray:
    """PBNet binary clustering in the original coordinates (Alg. 1, lines 4–11).

    1. Density split (lines 4–9): points with density > d_θ form the high-density set H,
       the others the low-density set L (thin strands, isolated noise, sparse fringes).
    2. Group(H) (line 10): BFS over H — dense points are the cores that expand a cluster
       through every H point within `radius_m`. A cluster holding fewer than
       `min_fraction` of the foreground points is a fragment and dissolves into L, since
       density alone cannot tell a small object from a noise island and the size check
       must scale with how much of the scene is foreground.
    3. Voting(L) (line 11): each L point joins the cluster of its nearest clustered point
       when that point lies within `vote_radius_m` (sparse border points are absorbed
       but never bridge two clusters, so they cannot merge instances); farther ones
       stay −1."""
    p = checked_points(p, 3, "foreground points")
    _check_positive(radius_m=radius_m, vote_radius_m=vote_radius_m)
    if not 0.0 <= min_fraction < 1.0:
        raise InvalidInput(f"min_fraction must be in [0, 1), got {min_fraction}")
    if d_theta < 0:
        raise InvalidInput(f"d_theta must be ≥ 0, got {d_theta}")
    labels = np.full(len(p), -1, dtype=np.int64)
    high = np.flatnonzero(point_density(cKDTree(p), p, radius_m) > d_theta)
    if len(high) == 0:
        return labels
    labels[high] = euclidean_clusters(p[high], radius_m)
    labels = _drop_small(labels, int(np.ceil(min_fraction * len(p))))
    clustered = np.flatnonzero(labels >= 0)
    sparse = np.flatnonzero(labels < 0)
    if len(clustered) and len(sparse):
        dist, nearest = cKDTree(p[clustered]).query(p[sparse], k=1,
                                                    distance_upper_bound=vote_radius_m)
        found = np.isfinite(dist)
        labels[sparse[found]] = labels[clustered[nearest[found]]]
    return labels


def _classes_of(sem_prob: np.ndarray, n: int) -> np.ndarray:
    s = np.asarray(sem_prob)
    if s.ndim != 2 or s.shape[0] != n or s.shape[1] < 2:
        raise InvalidInput(f"sem_prob must be (N, M) with N = {n} points and M ≥ 2, "
                           f"got shape {s.shape}")
    return np.argmax(checked_points(s, s.shape[1], "sem_prob"), axis=1)


def checked_offsets(offset_m: np.ndarray, p: np.ndarray) -> np.ndarray:
    """The network's offsets as a finite float array shaped like the points `p`."""
    o = checked_points(offset_m, 3, "offset_m")
    if o.shape != p.shape:
        raise InvalidInput(f"offset_m must be {p.shape} like the points, got {o.shape}")
    return o


def closed_set_pointgroup(p: np.ndarray, sem_prob: np.ndarray, offset_m: np.ndarray,
                          radius_m: float, shift_radius_m: float,
                          min_points: int) -> list[np.ndarray]:
    """The original closed-set PointGroup dual-set grouping (comparison only).

    For each object class c ≥ 1 (argmax of the semantic SoftMax, background dropped) the
    points of class c are clustered twice: in the original coordinates (`radius_m`) and in
    the offset-shifted coordinates p + o (`shift_radius_m`, where an instance collapses
    towards its centre). The two sets overlap; the caller keeps the best by NMS on S_f,
    as PointGroup does after its ScoreNet. Returns the proposals as index arrays."""
    p = checked_points(p, 3, "points")
    q = p + checked_offsets(offset_m, p)
    cls = _classes_of(sem_prob, len(p))
    _check_positive(radius_m=radius_m, shift_radius_m=shift_radius_m)
    proposals = []
    for c in np.unique(cls[cls > 0]):
        idx = np.flatnonzero(cls == c)
        for coords, r in ((p, radius_m), (q, shift_radius_m)):
            for members in proposals_of(pointgroup_cluster(coords[idx], r, min_points)):
                proposals.append(idx[members])
    return proposals


def closed_set_pbnet(p: np.ndarray, sem_prob: np.ndarray, offset_m: np.ndarray,
                     radius_m: float, d_theta: int, min_fraction: float,
                     vote_radius_m: float) -> np.ndarray:
    """The original closed-set PBNet binary clustering (comparison only): `pbnet_cluster`
    run per object class c ≥ 1 in the offset-shifted coordinates p + o. Labels per
    point, −1 for background and unclustered points."""
    p = checked_points(p, 3, "points")
    q = p + checked_offsets(offset_m, p)
    cls = _classes_of(sem_prob, len(p))
    labels = np.full(len(p), -1, dtype=np.int64)
    n_used = 0
    for c in np.unique(cls[cls > 0]):
        idx = np.flatnonzero(cls == c)
        lab = pbnet_cluster(q[idx], radius_m, d_theta, min_fraction, vote_radius_m)
        labels[idx[lab >= 0]] = lab[lab >= 0] + n_used
        n_used += int(lab.max()) + 1 if np.any(lab >= 0) else 0
    return labels
