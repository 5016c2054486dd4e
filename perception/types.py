"""Perception data: clouds, instances, grasp candidates (base frame, metres, radians)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from perception.errors import InvalidInput


@dataclass
class PointCloud:
    p_base: np.ndarray  # (N, 3) float64, robot base frame
    rgb: np.ndarray | None = None  # (N, 3) uint8
    # (N,) row-major flat index of each point's pixel, for a cloud from a depth image
    pixel_index: np.ndarray | None = None


@dataclass(frozen=True)
class TablePlane:
    """Table top {p : normal · p = offset_m} in the base frame; `normal` is a unit vector
    pointing up (normal[2] > 0), so `height_above` is positive above the table."""

    normal: np.ndarray  # (3,)
    offset_m: float

    def __post_init__(self) -> None:
        n = np.asarray(self.normal, dtype=float)
        if n.shape != (3,) or not np.all(np.isfinite(n)) or not np.isfinite(self.offset_m):
            raise InvalidInput(f"table plane needs a finite (3,) normal, got {self.normal!r}")
        if abs(np.linalg.norm(n) - 1.0) > 1e-6 or n[2] <= 0.0:
            raise InvalidInput(f"table plane normal must be a unit vector pointing up, got {n}")
        object.__setattr__(self, "normal", n)

    @classmethod
    def horizontal(cls, z_m: float) -> "TablePlane":
        return cls(np.array([0.0, 0.0, 1.0]), float(z_m))

    def height_above(self, p_base: np.ndarray) -> np.ndarray:
        """Signed distance of (N, 3) points from the plane, metres, positive above."""
        return np.asarray(p_base, dtype=float) @ self.normal - self.offset_m

    def z_at(self, x_m, y_m):
        """z of the table top below (x, y): a float, or an array for arrays of x and y."""
        n = self.normal
        z = (self.offset_m - n[0] * np.asarray(x_m) - n[1] * np.asarray(y_m)) / n[2]
        return float(z) if np.ndim(z) == 0 else z


@dataclass
class Instance:
    """One detected object proposal.

    `score` is SC of paper eq. 5 (−1 when the proposal has fewer than N_θ points, or is
    cut by a side of the pick area: PerceptionParams.side_cut_voxels);
    `s_f` the proposal score, `h_m` the normalised mean height (both in [0, 1])."""

    instance_id: int
    point_idx: np.ndarray  # indices into the PointCloud given to the detector
    center_base: np.ndarray  # (3,), paper's C_i, base frame
    score: float
    s_f: float
    h_m: float
    n_points: int
    cut_by_side: bool = False  # reaches a side of the pick area (side_cut_voxels): SC −1


GRASP_SELECTIONS = ("sc_order", "combined")  # PerceptionParams.grasp_selection


@dataclass(frozen=True)
class PerceptionParams:
    """Parameters from the paper (Experiment Settings) plus the baseline's own."""

    voxel_size_m: float = 0.005
    n_theta: int = 60  # N_θ, minimum points of a proposal (eq. 5)
    alpha: float = 0.3  # α, weight of S_f (eq. 5)
    c_theta: float = 0.5  # C_θ, confidence threshold (Alg. 1)
    d_theta: int = 2  # d_θ, density threshold (Alg. 1)
    height_ref_m: float = 0.03  # H_m = clip(mean height above table / height_ref_m, 0, 1)
    cluster_radius_m: float = 0.01  # baseline Euclidean clustering radius
    plane_distance_m: float = 0.004  # baseline table-plane inlier distance
    # Veil pixels (perception.deproject.veil_pixels: mixed depths at depth edges, as stereo
    # cameras return) carry no point: pixels that fewer than three of their 8 neighbours
    # continue (a depth step at most a surface veil_angle_deg off the viewing ray makes,
    # or at most veil_min_jump_m). 0: keep every pixel (the default; README, "Veils":
    # System II, the D455, sets 20).
    veil_angle_deg: float = 0.0
    veil_min_jump_m: float = 0.005
    # --- Geo-Clustering on 0.005 m voxel clouds (perception.clustering); the points are
    # voxel centroids, so surface neighbours sit 5 mm (face) to 7.1 mm (diagonal) apart.
    # PointGroup ball-query radius: 1.5 voxels links diagonal neighbours on a tilted or
    # sparsely sampled face but not across a gap of one empty voxel.
    pointgroup_radius_m: float = 0.0075
    pointgroup_min_points: int = 10  # smaller PointGroup clusters are noise (−1)
    # PBNet density radius r for d_θ: the paper's d_θ = 2 was set for PBNet's own data; on
    # 5 mm voxels r = 1.2 voxels counts only the face neighbours (≤ 4 on a surface, 2 on a
    # line), so density > 2 keeps surface points and drops strands and specks into L.
    pbnet_radius_m: float = 0.006
    pbnet_min_fraction: float = 0.01  # H clusters below this share of the foreground dissolve
    pbnet_vote_radius_m: float = 0.012  # an L point joins its nearest cluster within this
    # Closed-set PointGroup's radius in offset-shifted coordinates, where an instance
    # collapses towards its centre (comparison only).
    shift_radius_m: float = 0.0075
    # --- Method `cdrgp` (perception.contact): split touching objects.
    contact_normal_k: int = 25  # PCA neighbours per normal (a 5 × 5 voxel patch)
    contact_adjacency_m: float = 0.0075  # points this close are neighbours (1.5 voxels)
    contact_angle_deg: float = 20.0  # region growing: max normal change between neighbours
    # Region growing: only points flatter than this grow a patch. Loose on purpose: a
    # tighter bound shatters flat faces at D455 noise levels.
    contact_max_curvature: float = 0.05
    contact_orient_radius_m: float = 0.02  # side-face orientation looks this far for the top
    contact_flat_angle_deg: float = 10.0  # LCCP: patches this parallel share a flat edge
    contact_convex_tol_deg: float = 10.0  # LCCP: concavity below this counts as convex
    contact_step_m: float = 0.006  # parallel patches this far apart are a height step
    # Predicted centres (p + offset) of two parts further apart than this are two objects.
    # Blocks touching side by side have centres ≥ 25 mm apart (the smallest block side),
    # but a centre is that of the VISIBLE points, pulled towards the faces the camera
    # sees: 22 mm between two touching 25 mm cubes on the D455. 18 mm keeps a margin
    # above the smoothed offset noise (≈ 3 mm) and below that.
    contact_veto_m: float = 0.018
    contact_centre_k: int = 8  # predicted centres are averaged over this many neighbours
    contact_bandwidth_m: float = 0.008  # mean-shift bandwidth on predicted centres
    # Offsets are used in a cluster only when they carry its points at least this share of
    # the way to a common centre (perception.contact.offset_gain); shorter ones (a network
    # that did not transfer to the camera) would cut clean objects into pieces.
    contact_min_offset_gain: float = 0.6
    # Offsets split only segments whose top view can be a row of seen blocks: sides
    # within this of block dimensions, a square one's convex hull filling this share of it.
    contact_footprint_tol_m: float = 0.003
    contact_row_min_fill: float = 0.9
    contact_row_min_planar: float = 0.5  # ... and this share of its points on planar faces
    contact_min_edge_points: int = 3  # parts touching along fewer points meet at a corner
    contact_min_curved_edge_points: int = 2  # ... where one is curved (a bowl's rim)
    # Shape prior (perception.contact.rectangle_cut) on planar patches (RMS distance to
    # their plane below contact_planar_rms_m): a patch filling at most
    # contact_rect_max_whole_fill of its minimum-area rectangle is cut where both sides
    # fill at least contact_rect_min_fill of theirs (an L of 50 × 25 + 25 × 25 fills 0.75).
    contact_planar_rms_m: float = 0.0015
    contact_rect_cell_m: float = 0.0025
    contact_rect_min_fill: float = 0.9
    contact_rect_max_whole_fill: float = 0.85
    # Stacks (perception.contact.split_stacked): a support's top face has its normals
    # within contact_support_angle_deg of up; the object on it is what lies higher than
    # contact_support_clear_m (or 3 σ of the face's heights) above the face and rises
    # contact_support_min_rise_m over it, and contact_support_min_outside of the face
    # lies outside its top view.
    contact_support_angle_deg: float = 20.0
    contact_support_clear_m: float = 0.0015
    contact_support_min_rise_m: float = 0.01
    contact_support_min_outside: float = 0.5
    contact_occluder_reach_m: float = 0.035  # an object across a support comes this near its strips
    contact_floor_inside: float = 0.9  # share of a container's floor inside its wall's top view
    # Colour (chromaticity, r, g, b shares of their sum) as a cue between touching
    # objects: patches are cut and parts kept apart where it changes by this (0.05 for
    # plain objects of different colours). 0 (the default): unused, because printed
    # objects are cut along their print and one-colour bins gain nothing (README,
    # "Realistic twins": it costs AP50 in 11 of 12 realistic rows and on real frames).
    contact_colour_tol: float = 0.0
    contact_min_part_points: int = 15  # smaller parts join their neighbour after the merge
    # An instance with at least this many voxels within one voxel of a side of the pick
    # area's box is cut by it: partly outside, so its centre and grasp are those of a part,
    # and on realistic scenes most often structure beyond the area (a box, a plate, a
    # cable). Its SC is −1, as a fragment's (policy methods). 0 (the default): no such
    # check, because an object that falls or rolls across a side is then left (README,
    # "Instances cut by a side of the pick area": 3 for a real cell).
    side_cut_voxels: int = 0
    # Background voxels more than this above the table inside an instance's top view (a
    # container's floor the network missed) join it (perception.floors, method cdrgp);
    # 0 = off.
    floor_min_height_m: float = 0.005
    # --- Grasp planning on the observed scene (perception.grasp_planner). Choosing among
    # instances with a feasible grasp: "sc_order" (Alg. 1's SC order) or "combined"
    # (SC × grasp quality); GRASP_SELECTIONS.
    grasp_selection: str = field(default="sc_order", metadata={"choices": GRASP_SELECTIONS})
    grasp_yaw_step_deg: float = 15.0  # yaw grid besides eq. 4's two edge directions
    grasp_offset_step_m: float = 0.003  # jaws' centre offsets, along and across the jaws
    grasp_along_steps: int = 2  # offsets −k..k steps along the jaws (within half a pad)
    grasp_across_steps: int = 1  # ... and across them
    grasp_depth_steps: int = 2  # fallback pad overlaps 1, ..., 1/k of the pad (mid_height_tips)
    grasp_min_contact_m: float = 0.008  # the pads must reach this far down the target
    grasp_width_margin_m: float = 0.01  # room the opening leaves around the width (grasp_pose's)
    grasp_table_band_m: float = 0.004  # points this close to the table are the table
    # A target whose lowest visible points are this far above the table rests on
    # something hidden: the fingertips stay at that lowest visible height.
    grasp_hidden_support_m: float = 0.015
    grasp_friction_deg: float = 35.0  # friction-cone half-angle for antipodality (μ ≈ 0.7)
    grasp_centre_tol: float = 0.15  # across-jaw offset allowed, a share of the width
    grasp_normal_k: int = 10  # PCA neighbours per normal (target points)
    grasp_stray_points: int = 1  # points a gripper box may hold (noise, flying pixels)
    # Unassigned points this close to the target (and nearer it than any other instance)
    # count as the target's own when its grasps are planned (grasp_planner.join_loose).
    grasp_join_radius_m: float = 0.0075
    # A grasp that failed is not tried again within this distance and yaw.
    grasp_retry_radius_m: float = 0.01
    grasp_retry_deg: float = 10.0
    # Rim ("pinch") grasps, for a gripper that can pre-shape its jaws and only for an
    # instance with no feasible straddling grasp: the jaws opened to a wall slab plus two
    # clearances, one pad just outside the instance, the other in its hollow. Slabs from
    # grasp_rim_min_slab_m to grasp_rim_max_slab_m in grasp_rim_slab_steps (0: none).
    grasp_rim_min_slab_m: float = 0.015
    grasp_rim_max_slab_m: float = 0.035
    grasp_rim_slab_steps: int = 3


@dataclass
class GraspCandidate:
    instance_id: int
    T_base_tcp: np.ndarray  # 4×4 grasp pose: tool z down, jaws closing along tool x
    yaw_rad: float  # paper eq. 4, about base z
    width_m: float  # object extent across the jaws
    center_base: np.ndarray  # (3,)
    top_z_m: float  # highest point of the instance
    quality: float = float("nan")  # grasp planner's score in [0, 1] (nan: not planned)
    checks: dict = field(default_factory=dict)  # the planner's checks, for the cycle record
    # A rim grasp's jaw opening while the arm descends (None: fully open)
    preshape_width_m: float | None = None


@dataclass(frozen=True)
class SceneCloud:
    """The voxelised cloud a detector saw (base frame) with the instance id of each voxel
    (−1: no instance): what grasp planning checks candidates against."""

    p_base: np.ndarray  # (V, 3)
    label: np.ndarray  # (V,) int


class Detector(Protocol):
    def detect(self, cloud: PointCloud, workspace_min_m: np.ndarray,
               workspace_max_m: np.ndarray) -> list[Instance]: ...

    def table_plane(self) -> TablePlane:
        """The table plane found by the latest detect() (grasp height, eq. 5's H_m)."""
        ...
