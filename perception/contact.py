"""Method `cdrgp` (beyond the paper): split geometric clusters that hold several touching
objects, without retraining for a new camera.

Distance and density clustering (perception.clustering) merge objects standing side by
side or stacked (gaps < 1 mm). `cdrgp_cluster` starts from the PointGroup clusters (the
PBNet density split loses the thin rims of bowls and mugs) and splits each one with
instance cues that are not distance:

- surface shape, always: normals (PCA of the k nearest voxels) → smooth patches by region
  growing → LCCP merge (Stein et al., CVPR 2014): adjacent patches join only across a
  convex edge; the crease where a taller block's side meets a lower block's top is
  concave, a height step between parallel tops is a step, and both stay cut;
- a shape prior: a planar patch that is not a rectangle but two (an L, a T, a notched
  rectangle: the coplanar faces of touching blocks of different sizes) is cut along the
  seam, and the two pieces never merge again;
- support faces: an object standing on another's top face lies wholly above that
  horizontal face, which shows around it (`split_stacked`) — a height cut, the only cue
  where the two objects' side faces are flush and join into one smooth patch; and the
  converse merges: a container's floor, which LCCP cuts from its wall, joins the wall
  around it (`merge_floors`), and the two strips of a support that an object across its
  middle leaves in view join again (`merge_occluded`);
- colour, where the cloud has it (`contact_colour_tol` > 0): patches are cut and parts
  kept apart where the chromaticity (shading-free) changes — touching objects of
  different colours. It cannot tell apart objects of one colour, and would cut an object
  printed in several colours along its print;
- predicted centres, only where they can be right: the network's offsets o_i (point →
  instance centre) group points by the mean-shift mode of their (neighbour-averaged)
  predicted centre p + o, and adjacent parts whose predicted centres disagree by more
  than `contact_veto_m` never merge. Offsets are a closed-set cue — trained on the seen
  blocks, they point at several block-sized "centres" on a mug, a bottle or a snack box
  — so a shape segment is cut by them only when its top view can be seen blocks in a row
  (`is_block_row`: sides within `contact_footprint_tol_m` of lengths the training
  classes' dimensions make). Offsets that do not gather points at all (`offset_gain`, a
  network on a camera it does not know) are ignored too.

Measured with the shipped network (`cell eval table`, README): unseen everyday objects stay
whole (scenario 3 AP50 at PointGroup's level, where ungated offsets cut them to pieces),
touching and stacked objects split where shape, a support face or colour shows them. Known
limits without colour: two touching blocks whose union is itself a block (two 25 mm cubes
= one 50 × 25 × 25 block; the network, too, predicts one centre for them), groups in an L
or two rows, and stacks whose support's top is hidden under the object on it.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull, QhullError, cKDTree

from perception.clustering import checked_offsets, pointgroup_cluster, proposals_of
from perception.errors import InvalidInput, checked_points
from perception.types import PerceptionParams, TablePlane

# Base +z stands for the table normal: the table is levelled within a few degrees
# (perception.baseline.MAX_TABLE_TILT_RAD), plenty to tell tops from sides.
UP = np.array([0.0, 0.0, 1.0])
# Normals within 45° of UP belong to surfaces seen from above (tops); steeper ones to sides.
STEEP_COS = float(np.cos(np.deg2rad(45.0)))


def estimate_normals(p: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals and curvature of each point from PCA of its k nearest neighbours.

    The normal is the covariance's smallest eigenvector, the curvature the surface
    variation λ_min / (λ_0 + λ_1 + λ_2) (0 on a plane, 1/3 for isotropic scatter). Normals
    are not oriented here (see `orient_normals`)."""
    k = min(k, len(p))
    _, nbr = cKDTree(p).query(p, k=k)
    nbr = nbr.reshape(len(p), k)
    local = p[nbr] - p[nbr].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", local, local) / k
    evals, evecs = np.linalg.eigh(cov)
    curvature = evals[:, 0] / np.maximum(evals.sum(axis=1), 1e-18)
    return evecs[:, :, 0], curvature


def orient_normals(p: np.ndarray, normals: np.ndarray, face: np.ndarray, up: np.ndarray,
                   radius_m: float) -> np.ndarray:
    """Normals turned outward, for a camera that looks down on the table.

    A surface facing up (within 45° of `up`) is seen from above, so its normal points up.
    A steep surface (a side face) has its object's body on the side where the object
    rises above it: each steep point votes with Σ (p_j − p_i)·n_i over its neighbours j
    within `radius_m` that lie higher by a quarter of that radius (positive: n_i points
    into the body), and all steep points of one `face` (a region-growing patch) flip
    together on the sum of their votes — low points of a side face may have no higher
    point of the top within reach, the face as a whole has. This stays right at a concave
    crease, where the lower neighbour's top is on the OUTER side of the taller block's
    face but below it."""
    n = normals.copy()
    n[n @ up < 0] *= -1.0
    steep = np.abs(n @ up) < STEEP_COS
    if not np.any(steep):
        return n
    # One sign per face first: on a vertical face n·up is noise, so "up" leaves the
    # signs mixed. Each steep face point is aligned with its face's principal normal
    # direction (largest eigenvector of Σ n nᵀ); crease points (face −1) are their own
    # group.
    group = np.where(face >= 0, face, -1 - np.arange(len(p)))
    groups, group_of = np.unique(np.where(steep, group, np.iinfo(np.int64).min),
                                 return_inverse=True)
    outer = np.stack([np.bincount(group_of, weights=n[:, a] * n[:, b], minlength=len(groups))
                      for a in range(3) for b in range(3)], axis=1).reshape(-1, 3, 3)
    reference = np.linalg.eigh(outer)[1][:, :, 2]
    reference[reference @ up < 0] *= -1.0  # eigh's sign is arbitrary; keep "up" where it says
    n[steep & (np.einsum("ij,ij->i", n, reference[group_of]) < 0)] *= -1.0
    h = p @ up
    pairs = cKDTree(p).query_pairs(radius_m, output_type="ndarray")
    pairs = np.concatenate([pairs, pairs[:, ::-1]])  # (i, j): j a neighbour of i
    i, j = pairs[:, 0], pairs[:, 1]
    above = steep[i] & (h[j] > h[i] + 0.25 * radius_m)
    i, j = i[above], j[above]
    vote = np.bincount(i, weights=np.einsum("ij,ij->i", p[j] - p[i], n[i]), minlength=len(p))
    inward = np.bincount(group_of, weights=vote, minlength=len(groups)) > 0
    n[steep & inward[group_of]] *= -1.0
    return n


def _pairs_graph(pairs: np.ndarray, keep: np.ndarray, n: int) -> np.ndarray:
    """Connected-component labels of n nodes linked by pairs[keep]."""
    kept = pairs[keep]
    graph = coo_matrix((np.ones(len(kept), dtype=np.int8), (kept[:, 0], kept[:, 1])),
                       shape=(n, n))
    return connected_components(graph, directed=False)[1]


def region_growing(p: np.ndarray, normals: np.ndarray, curvature: np.ndarray,
                   radius_m: float, max_angle_rad: float, max_curvature: float) -> np.ndarray:
    """Smooth patches (PCL-style region growing, as one graph computation).

    Neighbours within `radius_m` whose normals differ by < `max_angle_rad` are linked;
    only smooth points (curvature < `max_curvature`) grow a region, so a link needs one
    smooth end and an edge point with a blended normal joins a face without bridging two
    faces. Points left alone (creases) are labelled −1."""
    pairs = cKDTree(p).query_pairs(radius_m, output_type="ndarray")
    if len(pairs) == 0:
        return np.full(len(p), -1, dtype=np.int64)
    cos = np.abs(np.einsum("ij,ij->i", normals[pairs[:, 0]], normals[pairs[:, 1]]))
    smooth = curvature < max_curvature
    similar = cos > np.cos(max_angle_rad)
    core = similar & smooth[pairs[:, 0]] & smooth[pairs[:, 1]]
    labels = np.full(len(p), -1, dtype=np.int64)
    comp = _pairs_graph(pairs, core, len(p))
    labels[smooth] = comp[smooth]
    # Edge points (not smooth) join the patch of their most similar smooth neighbour.
    border = similar & (smooth[pairs[:, 0]] != smooth[pairs[:, 1]])
    if np.any(border):
        bp = pairs[border]
        rough, anchor = np.where(smooth[bp[:, 0]][:, None], bp[:, ::-1], bp).T
        best = np.lexsort((-cos[border], rough))
        first = np.ones(len(best), dtype=bool)
        first[1:] = rough[best][1:] != rough[best][:-1]
        labels[rough[best][first]] = labels[anchor[best][first]]
    return labels


def smoothed_centres(p: np.ndarray, offset_m: np.ndarray, k: int) -> np.ndarray:
    """Predicted centres p + o averaged over each point's k nearest neighbours (itself
    included). Per-point offset errors are largely independent, the true centre is the
    same for neighbours on one object, so the average is √k times tighter; at a seam a
    few points average two centres, which the mode assignment absorbs."""
    k = min(k, len(p))
    nbr = cKDTree(p).query(p, k=k)[1].reshape(len(p), k)
    return (p + offset_m)[nbr].mean(axis=1)


def mean_shift_modes(q: np.ndarray, bandwidth_m: float, iterations: int = 30) -> np.ndarray:
    """Mode of each predicted centre q (N, 3) under a Gaussian kernel of `bandwidth_m`.

    Seeds are the occupied cells of a grid of pitch `bandwidth_m` (bin seeding: one seed
    per cell does the work of all its points); seeds converging within one bandwidth are
    one mode, and each point takes the nearest mode."""
    cell = np.floor(q / bandwidth_m).astype(np.int64)
    _, seed_of_point = np.unique(cell, axis=0, return_inverse=True)
    seed_of_point = seed_of_point.reshape(-1)
    counts = np.bincount(seed_of_point)
    y = np.stack([np.bincount(seed_of_point, weights=q[:, i]) / counts for i in range(3)],
                 axis=1)
    inv = -0.5 / bandwidth_m**2
    tree = cKDTree(q)
    for _ in range(iterations):
        # The kernel is cut at 3 bandwidths (weights < 1.2 %), so each seed only sees
        # the centres near it: cost grows with the points, not points × seeds.
        w = cKDTree(y).sparse_distance_matrix(tree, 3.0 * bandwidth_m, output_type="coo_matrix")
        w.data = np.exp(inv * w.data**2)
        w = w.tocsr()
        total = np.asarray(w.sum(axis=1)).reshape(-1)
        y_new = np.where(total[:, None] > 0, (w @ q) / np.maximum(total, 1e-300)[:, None], y)
        moved = np.abs(y_new - y).max()
        y = y_new
        if moved < 1e-2 * bandwidth_m:
            break
    pairs = cKDTree(y).query_pairs(bandwidth_m, output_type="ndarray")
    mode_of_seed = _pairs_graph(pairs, np.ones(len(pairs), dtype=bool), len(y))
    n_modes = int(mode_of_seed.max()) + 1
    modes = np.stack([np.bincount(mode_of_seed, weights=y[:, i], minlength=n_modes)
                      for i in range(3)], axis=1) / np.bincount(mode_of_seed)[:, None]
    # Each point takes its nearest mode: a grid cell may straddle two basins.
    return cKDTree(modes).query(q, k=1)[1]


def offset_gain(p: np.ndarray, q: np.ndarray, mode: np.ndarray) -> float:
    """How much of the way to a common centre the predicted centres q move the points p,
    pooled over the modes: g = 1 − Σ (q − q̄)·(p − p̄) / Σ |p − p̄|², means per mode.

    Offsets that reach the centre leave q uncorrelated with p (g ≈ 1); offsets that fall
    short by a factor s — a network on a camera it was not trained for — leave
    q − q̄ = (1 − s)(p − p̄), so g ≈ s; no offsets at all give 0. Independent offset noise
    does not correlate with p, so unlike a spread ratio this does not punish noise."""
    counts = np.bincount(mode).astype(float)

    def centred(x: np.ndarray) -> np.ndarray:
        mean = np.stack([np.bincount(mode, weights=x[:, i]) for i in range(3)], axis=1)
        return x - (mean / counts[:, None])[mode]

    dp = centred(p)
    return float(1.0 - np.einsum("ij,ij->", centred(q), dp) / max(np.einsum("ij,ij->", dp, dp),
                                                                  1e-18))


def _part_stats(p: np.ndarray, n: np.ndarray, q: np.ndarray | None, part: np.ndarray,
                n_parts: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Per part 0..n_parts−1: point count, centroid, unit mean normal, mean predicted
    centre (None without q)."""
    counts = np.bincount(part, minlength=n_parts).astype(float)

    def mean(x):
        return np.stack([np.bincount(part, weights=x[:, i], minlength=n_parts) for i in range(3)],
                        axis=1) / np.maximum(counts, 1)[:, None]

    normal = mean(n)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    return counts, mean(p), normal, (mean(q) if q is not None else None)


def _convex_edges(centroid: np.ndarray, normal: np.ndarray, a: np.ndarray, b: np.ndarray,
                  params: PerceptionParams) -> np.ndarray:
    """LCCP edge test between parts a[i] and b[i]: True where they may merge.

    Nearly parallel normals (< contact_flat_angle_deg) are a flat edge: mergeable unless the
    two parts are parallel planes `contact_step_m` or more apart (a height step between two
    tops). Otherwise the edge is convex when the normals open away from each other,
    (n_a − n_b)·(c_a − c_b) > 0, allowing `contact_convex_tol_deg` of noise."""
    d = centroid[a] - centroid[b]
    dist = np.maximum(np.linalg.norm(d, axis=1), 1e-12)
    cos = np.einsum("ij,ij->i", normal[a], normal[b])
    flat = cos > np.cos(np.deg2rad(params.contact_flat_angle_deg))
    step = np.abs(np.einsum("ij,ij->i", d, normal[a] + normal[b])) / 2
    opening = np.einsum("ij,ij->i", normal[a] - normal[b], d) / dist
    convex = opening > -np.sin(np.deg2rad(params.contact_convex_tol_deg))
    return np.where(flat, step < params.contact_step_m, convex)


def _min_area_frame(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) points in the frame of their minimum-area bounding rectangle (a side of it
    lies along an edge of the convex hull), shifted to start at 0, and the 2 × 2 rotation
    R with frame = uv @ R (+ shift)."""
    identity = np.eye(2)
    try:
        hull = uv[ConvexHull(uv).vertices]
    except QhullError:  # collinear or too few points: any frame will do
        return uv - uv.min(axis=0), identity
    edge = np.roll(hull, -1, axis=0) - hull
    best, best_R, best_area = uv, identity, np.inf
    for angle in np.unique(np.mod(np.arctan2(edge[:, 1], edge[:, 0]), np.pi / 2)):
        c, s = np.cos(angle), np.sin(angle)
        R = np.array([[c, -s], [s, c]])
        r = uv @ R
        area = np.prod(r.max(axis=0) - r.min(axis=0))
        if area < best_area:
            best, best_R, best_area = r, R, area
    return best - best.min(axis=0), best_R


def rectangle_cut(p: np.ndarray, params: PerceptionParams) -> np.ndarray | None:
    """Shape prior: where a planar patch is two rectangles side by side (an L, a T or a
    notched rectangle: the top or side faces of touching blocks of different sizes),
    the side of the seam each point lies on; None when the patch is one rectangle.

    The patch is seen in its plane, in the frame of its minimum-area rectangle, on a
    lattice of `contact_rect_cell_m`; a lattice node is covered when a point lies within
    0.8 voxel of it (so the sampling pattern of the voxels does not matter). The fill of a
    region is its covered share of its own bounding rectangle. Straight cuts along the
    lattice are tried; the best one (largest smaller fill of the two sides) is taken when
    both sides fill at least `contact_rect_min_fill`, the whole patch at most
    `contact_rect_max_whole_fill`, and each side holds `contact_min_part_points` points.
    On a steep patch (a side face) only vertical seams are tried: objects stand side by
    side on the table, and an L of a tall and a low block's sides also splits into a
    top band and a lower rectangle, which is no pair of objects."""
    centred = p - p.mean(axis=0)
    basis = np.linalg.eigh(centred.T @ centred)[1]
    r, R = _min_area_frame(centred @ basis[:, 1:])
    frame_axes = basis[:, 1:] @ R  # columns: the frame's axes in 3D
    steep = abs(basis[:, 0] @ UP) < STEEP_COS
    axes = [int(np.argmin(np.abs(frame_axes.T @ UP)))] if steep else [0, 1]
    cell = params.contact_rect_cell_m
    size = np.floor(r.max(axis=0) / cell).astype(int) + 1
    if np.any(size < 2):
        return None
    nodes = np.stack(np.meshgrid(*(np.arange(n) * cell for n in size), indexing="ij"), axis=-1)
    reach = 0.8 * params.voxel_size_m
    covered = (cKDTree(r).query(nodes.reshape(-1, 2), k=1, distance_upper_bound=reach)[0]
               < np.inf).reshape(size)
    cell_of_point = np.minimum(np.floor(r / cell).astype(int), size - 1)

    def fill(mask: np.ndarray) -> float:
        lo = np.floor(r[mask].min(axis=0) / cell).astype(int)
        hi = np.ceil(r[mask].max(axis=0) / cell).astype(int) + 1
        return float(covered[lo[0]:hi[0], lo[1]:hi[1]].mean())

    whole = fill(np.ones(len(r), dtype=bool))
    if whole > params.contact_rect_max_whole_fill:
        return None
    best, best_side = params.contact_rect_min_fill, None
    for axis in axes:
        for cut in range(1, size[axis]):
            side = cell_of_point[:, axis] < cut
            n_side = np.count_nonzero(side)
            if min(n_side, len(r) - n_side) < params.contact_min_part_points:
                continue
            worst = min(fill(side), fill(~side))
            if worst >= best:
                best, best_side = worst, side
    return best_side


def cut_non_rectangular(p: np.ndarray, patch: np.ndarray, smooth: np.ndarray,
                        params: PerceptionParams) -> tuple[np.ndarray, set[tuple[int, int]]]:
    """`rectangle_cut` applied to every planar patch, again on the pieces until none
    splits. `patch` labels every point (crease points included: they carry the outline
    of a face); a patch is planar when the RMS distance of its `smooth` points to their
    plane is below `contact_planar_rms_m`. Returns the new labels and the pairs (lower
    label first) of patches that lie across a seam, never to be merged."""
    patch = patch.copy()
    seams: set[tuple[int, int]] = set()
    todo = [int(k) for k in np.unique(patch)]
    next_label = int(patch.max()) + 1
    while todo:
        k = todo.pop()
        members = np.flatnonzero(patch == k)
        flat = members[smooth[members]]
        if len(flat) < 2 * params.contact_min_part_points:
            continue
        if plane_rms(p[flat]) > params.contact_planar_rms_m:
            continue
        side = rectangle_cut(p[members], params)
        if side is None:
            continue
        patch[members[side]] = next_label
        # Both pieces inherit the seams of the patch they came from.
        seams |= {(k, next_label)} | {(min(o, next_label), max(o, next_label))
                                      for pair in seams if k in pair
                                      for o in pair if o != k}
        todo += [k, next_label]
        next_label += 1
    return patch, seams


def _fill_from_nearest(p: np.ndarray, labels: np.ndarray) -> np.ndarray:
    """Labels with every −1 replaced by the label of the nearest labelled point."""
    out = labels.copy()
    rest, done = np.flatnonzero(out < 0), np.flatnonzero(out >= 0)
    if len(rest) and len(done):
        out[rest] = out[done[cKDTree(p[done]).query(p[rest], k=1)[1]]]
    return out


def _part_edges(pairs: np.ndarray, part: np.ndarray,
                big: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Adjacent pairs of big parts (E, 2), lower first, and for each the number of points
    along their shared edge (the smaller of the two sides' counts of points that have a
    neighbour in the other part)."""
    pa, pb = part[pairs[:, 0]], part[pairs[:, 1]]
    cross = (pa != pb) & big[pa] & big[pb]
    # (this part, other part, point of this part) for both ends of every crossing pair
    ends = np.unique(np.concatenate([np.stack([pa[cross], pb[cross], pairs[cross, 0]], axis=1),
                                     np.stack([pb[cross], pa[cross], pairs[cross, 1]], axis=1)]),
                     axis=0)
    directed, count = np.unique(ends[:, :2], axis=0, return_counts=True)
    lower = directed[:, 0] < directed[:, 1]
    edges = directed[lower]
    # Every edge (a, b) appears in both directions; its points on b's side are (b, a).
    reverse = {(int(b), int(a)): c for (b, a), c in zip(directed[~lower], count[~lower])}
    contact = np.array([min(c, reverse[(int(b), int(a))]) for (a, b), c in
                        zip(edges, count[lower])], dtype=np.int64)
    return edges.reshape(-1, 2), contact


def plane_rms(p: np.ndarray) -> float:
    """RMS distance of the points (N, 3) to their least-squares plane."""
    centred = p - p.mean(axis=0)
    return float(np.sqrt(max(np.linalg.eigvalsh(centred.T @ centred)[0], 0.0) / len(p)))


def _planar_parts(p: np.ndarray, part: np.ndarray, n_parts: int, rms_m: float) -> np.ndarray:
    """Per part 0..n_parts−1: whether its points lie within rms_m (RMS) of their plane."""
    counts = np.maximum(np.bincount(part, minlength=n_parts), 1).astype(float)
    mean = np.stack([np.bincount(part, weights=p[:, i], minlength=n_parts) for i in range(3)],
                    axis=1) / counts[:, None]
    d = p - mean[part]
    cov = np.stack([np.bincount(part, weights=d[:, a] * d[:, b], minlength=n_parts)
                    for a in range(3) for b in range(3)], axis=1).reshape(-1, 3, 3)
    return np.sqrt(np.maximum(np.linalg.eigvalsh(cov / counts[:, None, None])[:, 0], 0.0)) <= rms_m


def chromaticity(rgb: np.ndarray) -> np.ndarray:
    """(N, 3) colours → r, g, b shares of their sum: unchanged when a surface turns from
    the light (Lambertian shading scales all three), so the faces of one object agree."""
    rgb = np.asarray(rgb, dtype=float)
    return rgb / np.maximum(rgb.sum(axis=1, keepdims=True), 1.0)


def split_by_colour(p: np.ndarray, patch: np.ndarray, chroma: np.ndarray, radius_m: float,
                    tol: float) -> np.ndarray:
    """Patches (−1: in none) cut where the colour changes: neighbours within radius_m stay
    linked when they are in one patch and their chromaticities differ by less than tol."""
    pairs = cKDTree(p).query_pairs(radius_m, output_type="ndarray")
    if len(pairs) == 0:
        return patch
    a, b = pairs[:, 0], pairs[:, 1]
    keep = (patch[a] == patch[b]) & (patch[a] >= 0) \
        & (np.linalg.norm(chroma[a] - chroma[b], axis=1) < tol)
    comp = _pairs_graph(pairs, keep, len(p))
    return np.where(patch >= 0, comp, -1)


def split_touching(p: np.ndarray, normals: np.ndarray, curvature: np.ndarray,
                   offset_m: np.ndarray | None, params: PerceptionParams,
                   chroma: np.ndarray | None = None) -> np.ndarray:
    """Segments (labels 0..K−1, every point labelled) of ONE geometric cluster.

    1. smooth patches by region growing (with `chroma`, cut where the colour changes by
       `contact_colour_tol`: touching objects of different colours); crease points (in
       no patch) join the patch of their nearest point, so that patches on either side
       of a crease are adjacent, but a patch's normal and centroid come from its smooth
       points only; normals are then turned outward face by face;
    2. planar patches that are two rectangles are cut at the seam (`cut_non_rectangular`);
    3. with offsets that pass `offset_gain`, each patch is cut further by the mean-shift
       mode of its predicted centres; the pieces split into spatially connected parts;
    4. adjacent parts (points within `contact_adjacency_m`) merge when they share an edge
       of at least `contact_min_edge_points` points, the edge passes the LCCP test, it is
       no seam of step 2, with offsets their mean predicted centres agree within
       `contact_veto_m` and with `chroma` their mean colours within `contact_colour_tol`;
    5. parts with fewer than `contact_min_part_points` smooth points take no part in the
       merge and join the segment of their nearest point afterwards (a crease strip or a
       noisy speck is no object)."""
    adj = params.contact_adjacency_m
    patch = region_growing(p, normals, curvature, adj, np.deg2rad(params.contact_angle_deg),
                           params.contact_max_curvature)
    if chroma is not None:
        patch = split_by_colour(p, patch, chroma, adj, params.contact_colour_tol)
    smooth = patch >= 0
    if not np.any(smooth):
        return np.zeros(len(p), dtype=np.int64)
    # Region growing compares normals up to sign; LCCP needs them outward.
    normals = orient_normals(p, normals, patch, UP, params.contact_orient_radius_m)
    filled, seams = cut_non_rectangular(p, _fill_from_nearest(p, patch), smooth, params)
    key = filled
    q = None
    if offset_m is not None:
        q = smoothed_centres(p, offset_m, params.contact_centre_k)
        mode = mean_shift_modes(q, params.contact_bandwidth_m)
        if offset_gain(p, q, mode) >= params.contact_min_offset_gain:
            key = key * (mode.max() + 1) + mode
        else:
            q = None  # offsets that do not gather points carry no instance cue here
    pairs = cKDTree(p).query_pairs(adj, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros(len(p), dtype=np.int64)
    part = _pairs_graph(pairs, key[pairs[:, 0]] == key[pairs[:, 1]], len(p))
    n_parts = int(part.max()) + 1
    counts, centroid, normal, centre = _part_stats(
        p[smooth], normals[smooth], q[smooth] if q is not None else None, part[smooth], n_parts)
    big = counts >= params.contact_min_part_points
    edges, contact = _part_edges(pairs, part, big)
    ok = _convex_edges(centroid, normal, edges[:, 0], edges[:, 1], params)
    # Parts meeting at a corner only (a taller block's side and the lower block's top
    # beside it) share no edge to judge. Curved parts may meet along a thin line: the
    # outer and inner wall of a bowl join only along its rim, a voxel or two wide.
    planar = _planar_parts(p[smooth], part[smooth], n_parts, params.contact_planar_rms_m)
    ok &= contact >= np.where(planar[edges[:, 0]] & planar[edges[:, 1]],
                              params.contact_min_edge_points,
                              params.contact_min_curved_edge_points)
    patch_of_part = np.empty(n_parts, dtype=np.int64)
    patch_of_part[part] = filled
    across = np.sort(patch_of_part[edges], axis=1)
    ok &= np.array([(int(a), int(b)) not in seams for a, b in across], dtype=bool)
    if centre is not None:
        ok &= np.linalg.norm(centre[edges[:, 0]] - centre[edges[:, 1]], axis=1) \
            <= params.contact_veto_m
    if chroma is not None:
        colour = _part_stats(p[smooth], normals[smooth], chroma[smooth], part[smooth], n_parts)[3]
        ok &= np.linalg.norm(colour[edges[:, 0]] - colour[edges[:, 1]], axis=1) \
            < params.contact_colour_tol
    segment = _pairs_graph(edges.reshape(-1, 2), ok, n_parts)
    labels = np.where(big[part], segment[part], -1)
    if not np.any(labels >= 0):
        return np.zeros(len(p), dtype=np.int64)
    return np.unique(_fill_from_nearest(p, labels), return_inverse=True)[1]


def is_block_row(p: np.ndarray, seen_sizes_m: np.ndarray, tol_m: float,
                 min_fill: float) -> bool:
    """Whether the top view of the points can be two or more seen blocks in a row: within
    tol_m, the short side of the minimum-area rectangle is a dimension of a seen block and
    the long side a length that two or more of them laid end to end make. A nearly square
    outline must also be a rectangle (its convex hull filling `min_fill` of it; a disc
    fills π/4), or a round object of a block's width would pass."""
    dims = np.unique(np.asarray(seen_sizes_m, dtype=float))
    if len(dims) == 0 or len(p) < 3:
        return False
    xy = p[:, :2] - p[:, :2].mean(axis=0)
    r, _ = _min_area_frame(xy)
    long, short = np.sort(r.max(axis=0))[::-1]  # r starts at 0 on both axes
    if not np.any(np.abs(dims - short) <= tol_m):
        return False
    ones, rows = {float(d) for d in dims}, set()  # lengths of one block, of two or more
    frontier = ones
    while frontier:
        frontier = {a + d for a in frontier for d in dims if a + d <= long + tol_m} - rows
        rows |= frontier
    if not any(abs(length - long) <= tol_m for length in rows):
        return False
    if long - short >= dims[0] - tol_m:
        return True
    try:
        hull_area = ConvexHull(xy).volume  # in 2-D, "volume" is the area
    except QhullError:
        return False
    return bool(hull_area >= min_fill * long * short)


def planar_share(p: np.ndarray, params: PerceptionParams) -> float:
    """Share of the points on planar faces: region-growing patches of at least
    `contact_min_part_points` whose RMS distance to their plane is at most
    `contact_planar_rms_m` (a block is all faces; a cylinder lying down is one curved
    patch, whatever its outline)."""
    normals, curvature = estimate_normals(p, params.contact_normal_k)
    patch = region_growing(p, normals, curvature, params.contact_adjacency_m,
                           np.deg2rad(params.contact_angle_deg), params.contact_max_curvature)
    planar = 0
    for k in np.unique(patch[patch >= 0]):
        face = p[patch == k]
        if len(face) < params.contact_min_part_points:
            continue
        if plane_rms(face) <= params.contact_planar_rms_m:
            planar += len(face)
    return planar / max(len(p), 1)


def block_row_segments(p: np.ndarray, geometric: np.ndarray, seen_sizes_m: np.ndarray,
                       params: PerceptionParams) -> list[int]:
    """The geometric segments that can be seen blocks in a row: their outline
    (`is_block_row`, tolerance `contact_footprint_tol_m`) and their faces (`planar_share`
    ≥ `contact_row_min_planar`: a can lying down has a block row's outline, not its
    faces). Only these may be cut by the offsets (`_gated_offset_split`)."""
    rows = []
    for g in np.unique(geometric):
        members = np.flatnonzero(geometric == g)
        if (len(members) >= 2 * params.contact_min_part_points
                and is_block_row(p[members], seen_sizes_m, params.contact_footprint_tol_m,
                                 params.contact_row_min_fill)
                and planar_share(p[members], params) >= params.contact_row_min_planar):
            rows.append(int(g))
    return rows


def _gated_offset_split(p: np.ndarray, geometric: np.ndarray, with_offsets: np.ndarray,
                        rows: list[int], params: PerceptionParams) -> np.ndarray:
    """Offsets are a closed-set cue: the network was trained to point at the centres of
    seen blocks only, and on an unseen object (a mug, a snack box) they point at several
    block-sized "centres". So a geometric segment is cut by its offsets only where it can
    be seen blocks in a row (`rows`, from `block_row_segments`), into the pieces of at
    least `contact_min_part_points` the offsets give it. The pieces' own outlines are no
    test: the offsets place the seam only roughly."""
    out = geometric.copy()
    next_label = int(geometric.max()) + 1
    for g in rows:
        members = np.flatnonzero(geometric == g)
        sub = with_offsets[members]
        pieces, counts = np.unique(sub, return_counts=True)
        big = pieces[counts >= params.contact_min_part_points]
        if len(big) < 2:
            continue
        # Small pieces (seam strips) join their nearest big piece.
        sub = _fill_from_nearest(p[members], np.where(np.isin(sub, big), sub, -1))
        for k in big[1:]:
            out[members[sub == k]] = next_label
            next_label += 1
    return np.unique(out, return_inverse=True)[1]


def _is_horizontal_plane(p: np.ndarray, normals: np.ndarray, params: PerceptionParams) -> bool:
    """Whether a patch is a flat face seen from above: its (unoriented) normals within
    `contact_support_angle_deg` of UP (median) and its points within
    `contact_planar_rms_m` (RMS) of their plane."""
    if np.median(np.abs(normals @ UP)) < np.cos(np.deg2rad(params.contact_support_angle_deg)):
        return False
    return plane_rms(p) <= params.contact_planar_rms_m


def inside_hull(hull: ConvexHull, xy: np.ndarray) -> np.ndarray:
    """Whether each point (N, 2) lies inside the 2-D convex hull."""
    return np.all(xy @ hull.equations[:, :2].T + hull.equations[:, 2] <= 1e-9, axis=1)


def _top_view_hulls(p: np.ndarray, members) -> dict:
    """Key → 2-D convex hull of the top view of the points p[members[key]]; a member set
    that is a line in top view encloses nothing and has none."""
    hulls = {}
    for k, m in members.items():
        try:
            hulls[k] = ConvexHull(p[m, :2])
        except QhullError:
            pass
    return hulls


def split_stacked(p: np.ndarray, normals: np.ndarray, curvature: np.ndarray,
                  height_m: np.ndarray, params: PerceptionParams) -> np.ndarray | None:
    """Where ONE segment is an object standing on another's top face, True for the
    points of the object on top (of the lowest such face); None when it is none.

    A stacked object rests on its support's top face: a horizontal planar patch at height
    h (`_is_horizontal_plane`), with the object wholly above it — points higher than
    h + `contact_support_clear_m` (or three times the face's height noise), rising
    `contact_support_min_rise_m` or more — while most of the visible face
    (`contact_support_min_outside`) lies outside the top view of
    what is above it: the support's top around the object. That last test tells a
    support from the floor of a cup or bowl, which lies inside the walls above it. The
    cut is a height cut, so the flush side faces that join a stacked pair into one smooth
    patch (and defeat LCCP) do not matter to it. `height_m` is each point's height above
    the table."""
    patch = region_growing(p, normals, curvature, params.contact_adjacency_m,
                           np.deg2rad(params.contact_angle_deg), params.contact_max_curvature)
    best: tuple[float, np.ndarray] | None = None
    for k in np.unique(patch[patch >= 0]):
        face = np.flatnonzero(patch == k)
        if (len(face) < params.contact_min_part_points
                or not _is_horizontal_plane(p[face], normals[face], params)):
            continue
        h = float(np.median(height_m[face]))
        if best is not None and h >= best[0]:
            continue
        # Above the face's own noise band; the face itself stays with the support.
        clear = max(params.contact_support_clear_m, 3.0 * float(np.std(height_m[face])))
        top = height_m > h + clear
        top[face] = False
        n_top = int(np.count_nonzero(top))
        if (min(n_top, len(p) - n_top) < 2 * params.contact_min_part_points
                or height_m[top].max() - h < params.contact_support_min_rise_m):
            continue
        try:
            top_view = ConvexHull(p[top, :2])
        except QhullError:  # what is above is a line in top view: no footprint to judge
            continue
        if np.mean(~inside_hull(top_view, p[face, :2])) >= params.contact_support_min_outside:
            best = (h, top)
    return None if best is None else best[1]


def split_stacks(p: np.ndarray, normals: np.ndarray, curvature: np.ndarray,
                 height_m: np.ndarray, segments: np.ndarray,
                 params: PerceptionParams) -> np.ndarray:
    """`split_stacked` applied to every segment (labels 0..K−1), and again to both
    pieces of every cut until none splits (a tower of three or more)."""
    out = segments.copy()
    todo = [int(k) for k in np.unique(segments)]
    next_label = int(segments.max()) + 1
    while todo:
        g = todo.pop()
        members = np.flatnonzero(out == g)
        if len(members) < 4 * params.contact_min_part_points:
            continue
        top = split_stacked(p[members], normals[members], curvature[members], height_m[members],
                            params)
        if top is None:
            continue
        out[members[top]] = next_label
        todo += [g, next_label]
        next_label += 1
    return np.unique(out, return_inverse=True)[1]


def merge_floors(p: np.ndarray, normals: np.ndarray, height_m: np.ndarray,
                 segments: np.ndarray, params: PerceptionParams) -> np.ndarray:
    """Segments (labels 0..K−1) with the floor of a container joined to its walls.

    LCCP cuts a cup's or a box's inner floor from its wall at their concave crease, and
    a camera looking down sees the floor as an object of its own. A floor is a
    horizontal planar segment (`_is_horizontal_plane`) lying inside the top view of
    another segment (`contact_floor_inside` of its points in that segment's convex hull)
    whose wall reaches down near it (within `contact_support_min_rise_m`: the camera may
    not see the wall's foot) and rises that much above it. An object stacked on another
    lies above it, and an object under another below its bottom, so neither passes."""
    labels = list(np.unique(segments))
    members = {k: np.flatnonzero(segments == k) for k in labels}
    hulls = _top_view_hulls(p, members)
    out = segments.copy()
    for f in labels:
        floor = members[f]
        if (len(floor) < params.contact_min_part_points
                or not _is_horizontal_plane(p[floor], normals[floor], params)):
            continue
        level = float(np.median(height_m[floor]))
        for w, hull in hulls.items():
            wall = height_m[members[w]]
            if (w != f and np.percentile(wall, 5) <= level + params.contact_support_min_rise_m
                    and wall.max() >= height_m[floor].max() + params.contact_support_min_rise_m
                    and np.mean(inside_hull(hull, p[floor, :2])) >= params.contact_floor_inside):
                out[floor] = w
                break
    return np.unique(out, return_inverse=True)[1]


def merge_occluded(p: np.ndarray, height_m: np.ndarray, segments: np.ndarray,
                   params: PerceptionParams, chroma: np.ndarray | None = None) -> np.ndarray:
    """Segments (labels 0..K−1) with the pieces of one support joined again where the
    object standing on it hides its middle.

    An object across the middle of another's top face leaves two strips of that face in
    view, each with its side faces, and nothing joins them. Two segments are one support
    when their tops lie at one height (within `contact_step_m`), what lies between them
    (the midpoint of their centroids in top view) is covered by the top view of a third
    segment that stands on that height (its foot no lower than their tops, by
    `contact_step_m`), rises `contact_support_min_rise_m` above it and comes within
    `contact_occluder_reach_m` of both (the mask often drops the points where they
    touch; seen blocks stand farther apart than that), and, with colour,
    their mean chromaticities agree within `contact_colour_tol`. A tall object standing
    on the table between two low ones has its foot below their tops. (An object bridging
    two supports of one height would join them: no scenario has one.)"""
    labels = np.unique(segments)
    if len(labels) < 3:
        return segments
    members = [np.flatnonzero(segments == k) for k in labels]
    top = np.array([np.percentile(height_m[m], 95) for m in members])
    foot = np.array([np.percentile(height_m[m], 5) for m in members])
    trees = [cKDTree(p[m]) for m in members]
    centre = np.array([p[m, :2].mean(axis=0) for m in members])
    colour = None if chroma is None else np.array([chroma[m].mean(axis=0) for m in members])
    hulls = _top_view_hulls(p, dict(enumerate(members)))

    def stands_between(t: int, a: int, b: int) -> bool:
        level = max(top[a], top[b])
        return (t in hulls and t not in (a, b)
                and foot[t] >= level - params.contact_step_m
                and top[t] >= level + params.contact_support_min_rise_m
                and inside_hull(hulls[t], (centre[a] + centre[b])[None] / 2)[0]
                and all(trees[t].query(p[members[k]], k=1)[0].min()
                        <= params.contact_occluder_reach_m for k in (a, b)))

    join = []
    for a in range(len(labels)):
        for b in range(a + 1, len(labels)):
            if abs(top[a] - top[b]) >= params.contact_step_m:
                continue
            if (colour is not None
                    and np.linalg.norm(colour[a] - colour[b]) >= params.contact_colour_tol):
                continue
            if any(stands_between(t, a, b) for t in range(len(labels))):
                join.append((a, b))
    if not join:
        return segments
    merged = _pairs_graph(np.array(join), np.ones(len(join), dtype=bool), len(labels))
    return np.unique(merged[np.searchsorted(labels, segments)], return_inverse=True)[1]


def cdrgp_cluster(p: np.ndarray, offset_m: np.ndarray | None, params: PerceptionParams,
                  seen_sizes_m: np.ndarray | None = None,
                  table: TablePlane | None = None,
                  rgb: np.ndarray | None = None) -> np.ndarray:
    """Method `cdrgp`: PointGroup clusters (original coordinates), each split into its
    touching objects by `split_touching` — by surface shape always, by the network's
    offsets where `_gated_offset_split` accepts them — and its stacked objects by
    `split_stacks`. Labels (N,), −1 = unclustered.

    `offset_m` (N, 3) are the network's point → centre offsets, or None to split by
    surface shape alone; `seen_sizes_m` (S, 3) the dimensions of the training classes
    (without them offsets are never used); `table` the fitted table top (without it
    stacks are not split: heights are measured from it); `rgb` (N, 3) the points'
    colours, a cue where `contact_colour_tol` > 0."""
    p = checked_points(p, 3, "foreground points")
    if offset_m is not None:
        offset_m = checked_offsets(offset_m, p)
    seen = np.zeros((0, 3)) if seen_sizes_m is None else np.asarray(seen_sizes_m, dtype=float)
    labels = pointgroup_cluster(p, params.pointgroup_radius_m, params.pointgroup_min_points)
    clustered = np.flatnonzero(labels >= 0)
    if len(clustered) == 0:
        return labels
    normals, curvature = estimate_normals(p[clustered], params.contact_normal_k)
    chroma = None
    if rgb is not None and params.contact_colour_tol > 0:
        chroma = chromaticity(checked_points(rgb, 3, "rgb"))
        if len(chroma) != len(p):
            raise InvalidInput(f"rgb has {len(chroma)} rows for {len(p)} points")
    out = np.full(len(p), -1, dtype=np.int64)
    position = np.empty(len(p), dtype=np.int64)
    position[clustered] = np.arange(len(clustered))
    n_used = 0
    for members in proposals_of(labels):
        local = position[members]
        colour = None if chroma is None else chroma[members]
        seg = split_touching(p[members], normals[local], curvature[local], None, params, colour)
        # The split by offsets (mean shift: most of the clustering time on a real frame)
        # only where a segment could be cut by it.
        rows = block_row_segments(p[members], seg, seen, params) if offset_m is not None \
            and len(seen) else []
        if rows:
            cut = split_touching(p[members], normals[local], curvature[local], offset_m[members],
                                 params, colour)
            seg = _gated_offset_split(p[members], seg, cut, rows, params)
        if table is not None:
            height = table.height_above(p[members])
            seg = split_stacks(p[members], normals[local], curvature[local], height, seg, params)
            seg = merge_floors(p[members], normals[local], height, seg, params)
        out[members] = seg + n_used
        n_used += int(seg.max()) + 1
    if table is not None:
        # A support's pieces may be separate clusters: the foreground mask often drops the
        # points where the object on it touches it.
        out[clustered] = merge_occluded(p[clustered], table.height_above(p[clustered]),
                                        out[clustered], params,
                                        None if chroma is None else chroma[clustered])
    return out
