"""The paper's policy as a `Detector` (Alg. 1, lines 2–12): crop → voxels → network →
SSGC-Seg foreground (eq. 1–2) → Geo-Clustering → ScoreNet‡ (eq. 5).

`PolicyDetector(net, params, method)` picks the clustering:

| method              | proposals from                                                     |
|---------------------|--------------------------------------------------------------------|
| "pointgroup"        | PointGroup distance clustering of the foreground, original coords  |
| "pbnet"             | PBNet binary clustering of the foreground, original coords (paper) |
| "cdrgp"             | "pointgroup" + splitting of touching objects (perception.contact)  |
|                     | + container floors the foreground missed (perception.floors)       |
| "closed_pointgroup" | closed-set PointGroup dual set per class + NMS (Table 1 only)      |
| "closed_pbnet"      | closed-set PBNet per class in shifted coords (Table 1 only)        |

The network is anything with `predict(xyz) -> prediction` (fields `sem_prob` (N, M) and
`offset_m` (N, 3)) and `score_proposals(prediction, proposals) -> S_f (K,)`, as
perception.nn.PolicyNet (docs/PERCEPTION_CONTRACTS.md); nothing here imports torch.
A class-agnostic network (`classes` AGNOSTIC_CLASSES: background / object) serves every
method but the closed-set ones, which cluster each block class apart.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from perception.baseline import (REFINE_SAMPLE, TablePlaneMemory, crop_cloud, fit_table_plane,
                                 group_means, refine_plane, voxel_downsample)
from perception.clustering import (closed_set_pbnet, closed_set_pointgroup, pbnet_cluster,
                                   pointgroup_cluster, proposals_of)
from perception.contact import cdrgp_cluster
from perception.dataset import AGNOSTIC_CLASSES, class_sizes_m
from perception.errors import InvalidCheckpoint, InvalidInput, PlaneNotFound, checked_points
from perception.floors import fill_floors
from perception.scoring import height_score, scorenet_ddagger
from perception.ssgc import foreground_mask
from perception.types import Instance, PerceptionParams, PointCloud, TablePlane

METHODS = ("pointgroup", "pbnet", "cdrgp", "closed_pointgroup", "closed_pbnet")
CLOSED_SET_METHODS = ("closed_pointgroup", "closed_pbnet")  # need the block classes
# PointGroup's test-time NMS threshold: of two dual-set proposals overlapping by more
# than this IoU, the one with the lower S_f is dropped.
NMS_IOU = 0.3
STAGES = ("crop", "voxelise", "network", "table", "clustering", "scoring")


class SegmentationNet(Protocol):
    """The network API the policy needs (perception.nn.PolicyNet implements it)."""

    def predict(self, xyz: np.ndarray) -> Any: ...

    def score_proposals(self, pred: Any, proposals: Sequence[np.ndarray]) -> np.ndarray: ...


def _nms(proposals: list[np.ndarray], s_f: np.ndarray, n: int,
         iou_threshold: float) -> list[int]:
    """Indices of the proposals kept by greedy NMS on S_f (highest first)."""
    masks = np.zeros((len(proposals), n), dtype=bool)
    for k, idx in enumerate(proposals):
        masks[k, idx] = True
    sizes = masks.sum(axis=1)
    kept: list[int] = []
    for k in np.argsort(-s_f, kind="stable"):
        inter = (masks[kept] & masks[k]).sum(axis=1)
        iou = inter / (sizes[kept] + sizes[k] - inter)
        if not np.any(iou > iou_threshold):
            kept.append(int(k))
    return kept


class PolicyDetector(TablePlaneMemory):
    """`Detector` (perception.types) of the paper's policy.

    Proposals are sets of 0.005 m voxels; `Instance.point_idx` lists the points of the
    cloud given to `detect()` that fall in those voxels, `n_points` counts them and
    `center_base` is their mean (the paper's C_i). N_θ of eq. 5 is applied to those cloud
    points, as the paper counts N^I_map (on a voxelised cloud, as in `cell eval`, that is
    the voxel count). Counting voxels on a raw cloud instead made 25 mm cubes (< 60 voxels
    once the mask trims their edges) score −1, so the cell never picked them.
    H_m is measured from the table plane fitted to the background voxels.
    Every instance is returned, fragments with SC = −1 included, best SC first.
    `last_timings_ms` holds the wall time of each stage of the latest call (STAGES; "table"
    is the plane fit for H_m, "network" includes eq. 1–2) and their "total"."""

    def __init__(self, net: SegmentationNet, params: PerceptionParams, method: str = "cdrgp",
                 seed: int = 0) -> None:
        if method not in METHODS:
            raise InvalidInput(f"unknown policy method {method!r}; expected one of {METHODS}")
        if method in CLOSED_SET_METHODS and getattr(net, "classes", None) == list(AGNOSTIC_CLASSES):
            raise InvalidCheckpoint(
                f"{getattr(net, 'source', None) or 'the network'}: method {method!r} clusters "
                f"each block class apart, but this network is class-agnostic (classes "
                f"{list(AGNOSTIC_CLASSES)}); use pointgroup, pbnet or cdrgp with it, or a "
                f"boxes checkpoint (models/boxes/policy.pt)")
        for name in ("voxel_size_m", "height_ref_m", "plane_distance_m", "pointgroup_radius_m",
                     "pbnet_radius_m", "pbnet_vote_radius_m", "shift_radius_m",
                     "contact_adjacency_m", "contact_bandwidth_m", "contact_veto_m",
                     "contact_rect_cell_m"):
            if not getattr(params, name) > 0:
                raise InvalidInput(f"PerceptionParams.{name} must be > 0")
        self.net, self.params, self.method, self.seed = net, params, method, seed
        self.last_timings_ms: dict[str, float] = {}
        self._plane: TablePlane | None = None

    def detect(self, cloud: PointCloud, workspace_min_m: np.ndarray,
               workspace_max_m: np.ndarray) -> list[Instance]:
        timings: dict[str, float] = {}
        clock = time.perf_counter()

        def lap(stage: str) -> None:
            nonlocal clock
            now = time.perf_counter()
            timings[stage] = (now - clock) * 1e3
            clock = now

        p, idx_crop = crop_cloud(cloud, workspace_min_m, workspace_max_m)
        p_crop = p[idx_crop]
        lap("crop")
        voxels, voxel_of_point, _ = voxel_downsample(p_crop, self.params.voxel_size_m)
        rgb = self._voxel_colours(cloud, len(p), idx_crop, voxel_of_point)
        lap("voxelise")
        pred = self.net.predict(voxels)
        sem_prob, offset_m = self._checked_prediction(pred, len(voxels))
        fg = foreground_mask(sem_prob)  # eq. 1–2
        lap("network")
        # The table first: a cloud with no background is refused before clustering it.
        self._plane = self._fit_table(p_crop, voxels, voxel_of_point, fg)
        lap("table")
        proposals = self._proposals(voxels, sem_prob, offset_m, fg, rgb)
        lap("clustering")
        at_side = (self._at_sides(voxels, workspace_min_m, workspace_max_m)
                   if self.params.side_cut_voxels > 0 else None)
        instances = self._scored(pred, proposals, len(voxels), p, idx_crop, voxel_of_point,
                                 at_side)
        self._remember_scene(voxels, voxel_of_point, idx_crop, len(p), instances)
        lap("scoring")
        timings["total"] = sum(timings.values())
        self.last_timings_ms = timings
        return instances

    @staticmethod
    def _checked_prediction(pred: Any, n: int) -> tuple[np.ndarray, np.ndarray]:
        sem_prob = np.asarray(pred.sem_prob)
        offset_m = np.asarray(pred.offset_m)
        if sem_prob.ndim != 2 or sem_prob.shape[0] != n or offset_m.shape != (n, 3):
            raise InvalidInput(f"network returned sem_prob {sem_prob.shape} and offset_m "
                               f"{offset_m.shape} for {n} points; expected (N, M) and (N, 3)")
        return sem_prob, checked_points(offset_m, 3, "offset_m")

    def _voxel_colours(self, cloud: PointCloud, n_points: int, idx_crop: np.ndarray,
                       voxel_of_point: np.ndarray) -> np.ndarray | None:
        """Mean colour of each voxel, when the cloud has colours and the colour cue is on
        (`contact_colour_tol` > 0, method `cdrgp`). Malformed colours are refused either way."""
        if cloud.rgb is None:
            return None
        rgb = np.asarray(cloud.rgb)
        if rgb.shape != (n_points, 3):
            raise InvalidInput(f"cloud.rgb must be ({n_points}, 3) like its points, "
                               f"got {rgb.shape}")
        if self.method != "cdrgp" or self.params.contact_colour_tol <= 0:
            return None
        return group_means(voxel_of_point, rgb[idx_crop].astype(float))

    def _proposals(self, v: np.ndarray, sem_prob: np.ndarray, offset_m: np.ndarray,
                   fg: np.ndarray, rgb: np.ndarray | None = None) -> list[np.ndarray]:
        """Proposals (voxel indices) of the configured method."""
        P = self.params
        if self.method == "closed_pointgroup":
            return closed_set_pointgroup(v, sem_prob, offset_m, P.pointgroup_radius_m,
                                         P.shift_radius_m, P.pointgroup_min_points)
        if self.method == "closed_pbnet":
            return proposals_of(closed_set_pbnet(v, sem_prob, offset_m, P.pbnet_radius_m,
                                                 P.d_theta, P.pbnet_min_fraction,
                                                 P.pbnet_vote_radius_m))
        fg_idx = np.flatnonzero(fg)
        if len(fg_idx) == 0:
            return []
        q = v[fg_idx]
        if self.method == "pointgroup":
            labels = pointgroup_cluster(q, P.pointgroup_radius_m, P.pointgroup_min_points)
        elif self.method == "pbnet":
            labels = pbnet_cluster(q, P.pbnet_radius_m, P.d_theta, P.pbnet_min_fraction,
                                   P.pbnet_vote_radius_m)
        else:
            # The seen blocks' sizes whatever the net's classes: a class-agnostic net's
            # training scenes hold those blocks too (scenarios 1 and 6), so its offsets
            # part blocks in a row as the boxes net's do.
            labels = cdrgp_cluster(q, offset_m[fg_idx], P, class_sizes_m(), self._plane,
                                   None if rgb is None else rgb[fg_idx])
        proposals = [fg_idx[members] for members in proposals_of(labels)]
        if self.method == "cdrgp":
            proposals = fill_floors(v, fg, proposals, self._plane, P.floor_min_height_m)
        return proposals

    def _fit_table(self, p_crop: np.ndarray, voxels: np.ndarray, voxel_of_point: np.ndarray,
                   fg: np.ndarray) -> TablePlane:
        """RANSAC on the background voxels, refined on their points (as the baseline does:
        sparse voxels at the noise fringe would bias the tilt)."""
        d = self.params.plane_distance_m
        if np.count_nonzero(~fg) < 3:
            raise PlaneNotFound("the network marked (almost) every voxel as foreground: "
                                "no background left to fit the table to")
        plane = fit_table_plane(voxels[~fg], d, np.random.default_rng(self.seed))
        bg_points = p_crop[~fg[voxel_of_point]]
        return refine_plane(bg_points[::math.ceil(len(bg_points) / REFINE_SAMPLE)], plane, d)

    def _at_sides(self, voxels: np.ndarray, box_min_m, box_max_m) -> np.ndarray:
        """(V,) bool: voxels within one voxel pitch of a vertical side of the pick area."""
        lo, hi = (np.asarray(a, dtype=float)[:2] for a in (box_min_m, box_max_m))
        d = self.params.voxel_size_m
        return np.any((voxels[:, :2] - lo < d) | (hi - voxels[:, :2] < d), axis=1)

    def _scored(self, pred: Any, proposals: list[np.ndarray], n_voxels: int, p: np.ndarray,
                idx_crop: np.ndarray, voxel_of_point: np.ndarray,
                at_side: np.ndarray | None) -> list[Instance]:
        """S_f from the network, SC by eq. 5 (−1 for a proposal cut by a side of the pick
        area: `at_side` marks the voxels at one, None when side_cut_voxels is off),
        instances best first (ids in that order)."""
        if not proposals:
            return []
        s_f = np.clip(np.asarray(self.net.score_proposals(pred, proposals), dtype=float), 0, 1)
        if s_f.shape != (len(proposals),) or not np.all(np.isfinite(s_f)):
            raise InvalidInput(f"score_proposals returned {s_f.shape} for {len(proposals)} "
                               f"proposals; expected one finite S_f each")
        keep = range(len(proposals))
        if self.method == "closed_pointgroup":
            keep = _nms(proposals, s_f, n_voxels, NMS_IOU)
        # Points of each voxel, grouped: proposal voxels → cloud indices without a scan of
        # the whole crop per proposal.
        order = np.argsort(voxel_of_point, kind="stable")
        starts = np.searchsorted(voxel_of_point[order], np.arange(n_voxels + 1))
        P = self.params
        scored = []
        for k in keep:
            vox = proposals[k]
            lengths = starts[vox + 1] - starts[vox]
            within = np.arange(lengths.sum()) - np.repeat(np.cumsum(lengths) - lengths, lengths)
            point_idx = np.sort(idx_crop[order[np.repeat(starts[vox], lengths) + within]])
            pts = p[point_idx]
            h_m = height_score(pts, self._plane, P.height_ref_m)
            cut = bool(at_side is not None
                       and np.count_nonzero(at_side[vox]) >= P.side_cut_voxels)
            sc = -1.0 if cut else scorenet_ddagger(len(point_idx), float(s_f[k]), h_m,
                                                   P.n_theta, P.alpha)
            scored.append((sc, point_idx, pts.mean(axis=0), float(s_f[k]), h_m, cut))
        scored.sort(key=lambda r: -r[0])
        return [Instance(instance_id=i, point_idx=idx, center_base=c, score=sc, s_f=sf, h_m=h,
                         n_points=len(idx), cut_by_side=cut)
                for i, (sc, idx, c, sf, h, cut) in enumerate(scored)]
