"""Grasp planning on the observed scene: candidates for every instance, checked against the
whole cloud, scored, and chosen (paper Alg. 1 with eq. 3/4 grasps made collision-aware).

`perception.grasp.grasp_pose` turns one instance's own points into one grasp (eq. 3
centre, eq. 4 yaw) and never looks at the rest of the scene. Here each instance gets a
family of top-down candidates — eq. 4's two edge directions plus a yaw grid, offsets of
the jaws' centre along and across the jaws, and grasp depths — held as arrays, one row
per candidate (graspnetAPI's GraspGroup style), and every candidate is checked at once
against the voxelised cloud the detector saw (graspnetAPI's model-free collision check:
the gripper is a few boxes in its own frame and the scene points are transformed into
every candidate's frame together):

    stage               what it does
    ------------------  ------------------------------------------------------------------
    `obstacle_points`   drops table points (within grasp_table_band_m of the fitted plane);
                        everything else, the target included, is an obstacle somewhere
    `join_loose`        unassigned points touching the target (grasp_join_radius_m) are
                        its own; fragments (SC −1) are unassigned (`scene_from_voxels`)
    `candidate_yaws`    eq. 4 (edge_yaw) and eq. 4 + 90°, then a grid every
                        grasp_yaw_step_deg
    `candidate_offsets` jaws' centre at the middle of the instance's extent, offset along
                        and across the jaws (judged only at yaws whose centred grasp fails)
    `rim_candidates`    rim ("pinch") grasps, for a gripper that can pre-shape and an
                        instance with no feasible candidate above (too wide for the
                        opening): jaws pre-shaped to a wall slab plus two clearances, the
                        outer pad just outside either end of the extent, the inner one in
                        the hollow (on a solid object it is refused as "pads hit the
                        target"; the target must show beyond it, `enclosed_inner_pad`);
                        the checks below with that opening, the pads on the wall's upper
                        part, no centring
    `depth_bounds`      the lowest fingertip height each region allows: both pads' columns
                        swept from above (anything, the target too), the palm's swept
                        footprint, other objects between the jaws, the table
    `mid_height_tips`   the preferred depth: the pads' middle at the target's mid-height,
                        or as near it as the bounds allow; pad overlaps 1, ..., 1/k of
                        the pad below the top only where no such candidate is feasible
                        (`prefer_mid_height`)
    `hidden_support`    a target that does not visibly reach the table is held above its
                        lowest seen points
    `slab_contacts`     the target's points between the pads at that depth: width across
                        the jaws, contact on both sides, contact depth, centring
    `antipodal_angles`  Dex-Net-style friction cone: each side's contact normal (PCA
                        normals; the top-view outline where only a rim or a silhouette is
                        seen) within grasp_friction_deg of the closing axis
    `clearance_to_pads` horizontal room around the pads (for the score only)
    `score_candidates`  antipodality, contact depth, centring, clearance, narrowness →
                        quality in [0, 1]
    `plan_grasps`       every instance, the reasons of every rejected family, and the
                        ranking (`grasp_selection`: "sc_order" = Alg. 1's SC order among
                        instances with a feasible grasp; "combined" = SC × quality)
    `pair_fallback`     only when no instance has a feasible grasp: an instance and the
                        neighbour between its jaws planned as one object

Measured effect (`cell bench sim`-style runs, scenarios 2–6 × seeds 0–4, geometric twin;
objects cleared of 144 and grasp attempts, System I / System II; all stages: 139 in 152 /
129 in 139 attempts; the scene-blind grasp_pose before: 101 in 178 / 92 in 172):
  - `depth_bounds` is the planner's core: "finger hits object k" and "objects a, b are all
    between the jaws" go from most of the failures to none (scenario 2: 39 → 100 % and
    64 → 100 % cleared);
  - offsets: without them 132 / 120 (scenario 6's touching blocks: the jaws slide past a
    neighbour's edge);
  - `hidden_support`: without it 133 in 153 / 125 in 144 (stacks whose support the top hides);
  - the yaw grid: with eq. 4's two yaws only 139 / 128 (the grid matters where eq. 4's
    closings both collide: rarely in these scenes);
  - antipodality: no effect on the geometric twin, which has no friction (cone 90°: 139 /
    129); a 30° cone instead of 35° refuses the doll's head, the capsule and the cone
    (scenario 4, System I: 16 instead of 20 of 25, measured before the hidden-support
    bound became a preference);
  - two pad overlaps instead of one: ±1 attempt.
(These ablations ran with an earlier stage that joined unassigned points to the instance
they touch; on the geometric twin it changed nothing cleared and cost System II 2 attempts,
and was removed. `join_loose`, its narrower successor — within grasp_join_radius_m and
nearer the target than any other instance, fragments unassigned — earns its place in
MuJoCo: seeds 20–24, System I scenario 2 clearance 96.4 → 100 %, System II scenario 4
96.3 → 100 %: a lying can's missed voxels and a bar's split-off side face no longer block
every grasp.)
Rim grasps (System II's 2F-85, MuJoCo twin, `cell eval grasping`, seeds 0–4, without →
with): cleared 87.5 → 100 % in scenario 3 and 93.1 → 96.6 % in scenario 5 (the 80 mm
bowls), 88 → 96 % in scenario 4 (the 84 mm rings), grasp success unchanged (100, 93.1 →
93.3, 100 %). The geometric twin's rules are a straddling grasp's (the whole object
across the jaws' line, its centroid near the TCP) and refuse every rim grasp: one or two
extra misses per bowl or ring before its spot is given up (grasp success 82.6 → 65.5 %
in scenario 3, cleared unchanged); `grasp_rim_slab_steps: 0` switches them off.

Frames: base frame, metres, radians. A candidate at yaw ψ closes its jaws along
e_u = (cos ψ, sin ψ, 0); e_v = (−sin ψ, cos ψ, 0) runs along the jaws; z is up. Its
TCP (middle of the pads) sits at the pads' mid-height, tool z down (perception.grasp's
convention: T_base_tcp = [Rz(ψ)·diag(1, −1, −1) | xyz]). The jaws are open to the
gripper's full opening while the arm descends (the cell opens them fully first), except
for rim grasps, which the cell pre-shapes to their `GraspCandidate.preshape_width_m`.

This module imports no device, cell or simulator code.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Iterable, Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from perception.errors import InvalidInput
from perception.grasp import EXTENT_PERCENTILE, edge_yaw, normalize_yaw
from perception.types import (GRASP_SELECTIONS, GraspCandidate, Instance, PerceptionParams,
                              SceneCloud, TablePlane)

# Why a candidate is refused (FEASIBLE: it is not). `_judge` reports the first that
# applies in the order: tried before, the depth bounds (pads, palm, between, table,
# hidden support), too wide, too narrow, one-sided, not a hollow (rim grasps),
# off-centre, not antipodal.
FEASIBLE, EXCLUDED, PADS, PALM, BETWEEN, TABLE, TOO_WIDE, TOO_NARROW, ONE_SIDED, \
    NOT_ANTIPODAL, OFF_CENTRE, HIDDEN, NOT_HOLLOW = range(13)
# Lower bounds on the fingertips' height: `depth_bounds`' columns, then `hidden_support`.
BOUND_NAMES = ("pads", "palm", "between", "table", "hidden support")
# A side's contact band: points this close (across the jaws) to the side's extreme.
CONTACT_BAND_M = 0.006
# A contact point whose (upward-oriented) normal faces the pad by less than this is an
# edge of a face seen from above: the side under it is hidden, and the top-view outline
# stands in for its normal (a vertical wall along the silhouette).
SIDE_MIN_SIN = math.sin(math.radians(20.0))
# Normals within this of horizontal are oriented away from the instance's axis instead
# of upwards (a vertical face's PCA normal has no reliable up/down sign).
HORIZONTAL_NZ = 0.2
# A side whose seen surface ends this far above the fingertips is a silhouette.
SILHOUETTE_GAP_M = 0.006
OUTLINE_BINS = 4  # the outline under each pad is fitted to this many bins along the jaws
CLEARANCE_REF_M = 0.01  # clearance counts in the score up to this much room
# Quality weights (sum 1): antipodality, contact depth, centring, clearance, narrowness.
WEIGHTS = {"antipodal": 0.3, "depth": 0.25, "centre": 0.15, "clearance": 0.2, "narrow": 0.1}
EQ4_TIE_BONUS = 0.01  # eq. 4's own yaws win ties with the grid
# Eq. 4's yaw and the extent middles are read off at most this many target points (a
# 5 mm voxel cloud of a large box has ~1000; the yaw moves by < 0.5°).
YAW_SAMPLE = 400
MAX_CANDIDATES_REPORTED = 8  # feasible candidates per instance handed on (motion may fail)
# A rim grasp's pads overlap the wall by at most this share of their depth: the pinch
# holds the wall's upper part, above a hollow's floor and the near wall that the camera
# may not see, and above where a bowl's wall flares inwards (less antipodal).
RIM_DEPTH_SHARE = 0.5


@dataclass(frozen=True)
class GripperGeometry:
    """The parallel-jaw gripper as boxes (metres). Pads: `finger_thickness_m` (across the
    jaws, outside the opening) × `finger_width_m` (along the jaws) × `finger_depth_m`
    (tall, their inner faces at ±opening/2); their columns up to the approach height are
    swept while descending. Palm: `palm_width_m` (across) × `palm_thickness_m` (along),
    its underside `finger_length_m` above the fingertips, also swept. `clearance_m` is
    kept between every box and anything else. `preshape`: the jaws can be sent to a given
    opening before a grasp (hal.base.Gripper.can_preshape), which rim grasps need."""

    opening_m: float
    min_width_m: float
    finger_depth_m: float
    finger_width_m: float
    finger_thickness_m: float
    finger_length_m: float
    palm_width_m: float
    palm_thickness_m: float
    clearance_m: float
    preshape: bool = False

    def __post_init__(self) -> None:
        values = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "preshape"}
        if not all(np.isfinite(v) and v >= 0 for v in values.values()):
            raise InvalidInput(f"gripper geometry must be finite and >= 0, got {values}")
        if not (self.opening_m > self.min_width_m and self.finger_depth_m > 0
                and self.finger_width_m > 0 and self.finger_length_m >= self.finger_depth_m):
            raise InvalidInput(f"inconsistent gripper geometry: {values}")

    @property
    def reach_m(self) -> float:
        """Largest distance of any gripper box (with clearance) from the TCP axis."""
        c = self.clearance_m
        return math.hypot(max(0.5 * self.opening_m + self.finger_thickness_m,
                              0.5 * self.palm_width_m) + c,
                          max(0.5 * self.finger_width_m, 0.5 * self.palm_thickness_m) + c)


@dataclass(frozen=True)
class FailedGrasp:
    """A grasp that was tried and failed: TCP position (base x, y) and yaw."""

    xy_m: tuple[float, float]
    yaw_rad: float


@dataclass
class GraspSet:
    """Every candidate of one instance, one row each (GraspGroup style)."""

    instance_id: int
    yaw: np.ndarray  # (C,) rad, in (−π/2, π/2]
    eq4: np.ndarray  # (C,) bool: the yaw is one of eq. 4's edge directions
    offset: np.ndarray  # (C, 2) TCP offset from the instance's extent middle (across, along)
    xy: np.ndarray  # (C, 2) TCP position, base frame
    tip_z: np.ndarray  # (C,) fingertip height
    top_z: np.ndarray  # (C,) the target's top between the jaws
    bound: np.ndarray  # (C,) which lower bound set the depth (index into BOUND_NAMES, −1: none)
    blocker: np.ndarray  # (C,) label of the point that set it (−1 unassigned, −2 none)
    width: np.ndarray  # (C,) target extent across the jaws between the pads
    contact_depth: np.ndarray  # (C,) how far the pads reach down the target
    angles: np.ndarray  # (C, 2) contact-normal angle to the closing axis, each side, rad
    clearance: np.ndarray  # (C,) horizontal room around the pads
    reason: np.ndarray  # (C,) FEASIBLE or the first check it fails
    quality: np.ndarray  # (C,) in [0, 1], meaningful where feasible
    preshape: np.ndarray  # (C,) a rim grasp's jaw opening while descending (NaN: fully open)
    mid_height: np.ndarray  # (C,) bool: the depth candidate of `mid_height_tips`

    def __len__(self) -> int:
        return len(self.yaw)

    @property
    def feasible(self) -> np.ndarray:
        return self.reason == FEASIBLE

    @property
    def rim(self) -> np.ndarray:
        return np.isfinite(self.preshape)

    def T_base_tcp(self, i: int, finger_depth_m: float) -> np.ndarray:
        yaw = float(self.yaw[i])
        c, s = math.cos(yaw), math.sin(yaw)
        T = np.eye(4)
        T[:3, :3] = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
        T[:3, 3] = [self.xy[i, 0], self.xy[i, 1], self.tip_z[i] + 0.5 * finger_depth_m]
        return T


@dataclass
class InstancePlan:
    instance: Instance
    grasps: GraspSet | None  # None: nothing of the instance stands above the table band
    summary: str = ""  # why it has no feasible candidate ("" when it has one)
    families: dict[str, int] = field(default_factory=dict)  # reason text → candidates


@dataclass
class GraspPlan:
    """The ranking and everything rejected on the way."""

    choices: list[GraspCandidate]  # feasible grasps in the order to try them
    plans: list[InstancePlan]
    selection: str
    timings_ms: dict[str, float]
    remaining: list[Instance] = field(default_factory=list)  # not planned (sc_order stops early)

    def rejected(self) -> list[dict]:
        """Instances without a feasible candidate, each with its reason and the count of
        candidates per reason (for cycles.jsonl)."""
        return [{"instance": p.instance.instance_id, "reason": p.summary,
                 "families": p.families} for p in self.plans if p.summary]


# ---------------------------------------------------------------- scene
def scene_from_voxels(voxels: np.ndarray, voxel_of_point: np.ndarray, idx_crop: np.ndarray,
                      n_cloud: int, instances: Iterable[Instance]) -> SceneCloud:
    """The detector's voxel cloud labelled with instance ids: a voxel holding any point of
    an instance takes its id (−1 for none; a fragment with SC −1, fewer than N_θ points,
    is no object to plan around either: its points are unassigned). `voxel_of_point` maps
    the cropped points (cloud indices `idx_crop`) to voxels; instances index the cloud of
    `n_cloud` points."""
    crop_pos = np.full(n_cloud, -1, dtype=np.int64)
    crop_pos[idx_crop] = np.arange(len(idx_crop))
    label = np.full(len(voxels), -1, dtype=np.int64)
    for inst in instances:
        if inst.score < 0:
            continue
        pos = crop_pos[np.asarray(inst.point_idx, dtype=np.int64)]
        label[voxel_of_point[pos[pos >= 0]]] = inst.instance_id
    return SceneCloud(np.asarray(voxels, dtype=float), label)


def scene_from_cloud(p_base: np.ndarray, instances: Sequence[Instance], box_min_m: np.ndarray,
                     box_max_m: np.ndarray, voxel_size_m: float) -> SceneCloud:
    """What a detector that keeps no scene of its own saw: the cloud cropped to the pick
    area and voxelised, labelled with its instances (slower than `scene_from_voxels`)."""
    from perception.baseline import crop_to_box, voxel_downsample

    p = np.asarray(p_base, dtype=float)
    idx = crop_to_box(p, np.asarray(box_min_m, float), np.asarray(box_max_m, float))
    if len(idx) == 0:
        return SceneCloud(np.zeros((0, 3)), np.zeros(0, dtype=np.int64))
    voxels, voxel_of_point, _ = voxel_downsample(p[idx], voxel_size_m)
    return scene_from_voxels(voxels, voxel_of_point, idx, len(p), instances)


def observed_scene(detector, p_base: np.ndarray, instances: Sequence[Instance],
                   box_min_m: np.ndarray, box_max_m: np.ndarray, voxel_size_m: float) -> SceneCloud:
    """The voxel cloud `detector` saw in its latest detect(), labelled with `instances`
    (its own `scene_cloud()`); for a detector that keeps none, `scene_from_cloud`."""
    scene = getattr(detector, "scene_cloud", lambda: None)()
    if scene is None:
        scene = scene_from_cloud(p_base, instances, box_min_m, box_max_m, voxel_size_m)
    return scene


def obstacle_points(scene: SceneCloud, table: TablePlane, band_m: float) -> np.ndarray:
    """Indices of the scene points more than `band_m` above the table: everything a
    gripper box can hit. Table points are left to the fingertips' own table bound (they
    would otherwise fill every pad column at noise height).
    Effect: 82–96 % of the pick area's 13–18 k voxels are table (scenarios 1–6, seed 0,
    both twins), so every later check runs on the remaining 0.5–3 k."""
    return np.flatnonzero(table.height_above(scene.p_base) > band_m)


# ---------------------------------------------------------------- candidates
def candidate_yaws(target_xy: np.ndarray, step_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 4's edge direction θ (perception.grasp.edge_yaw) and θ + 90° — the two
    closings grasp_pose chooses between — then a grid every `step_deg` (grid yaws within
    a quarter step of an eq. 4 yaw are dropped). Returns yaws in (−π/2, π/2] and a mask
    of eq. 4's. Effect: the grid is what lets a grasp turn away from a neighbour."""
    theta = edge_yaw(target_xy[::math.ceil(len(target_xy) / YAW_SAMPLE)])
    eq4 = [normalize_yaw(theta), normalize_yaw(theta + math.pi / 2)]
    step = math.radians(step_deg)
    grid = [normalize_yaw(a) for a in np.arange(-math.pi / 2 + step, math.pi / 2 + 1e-9, step)]
    keep = [g for g in grid if min(_yaw_gap(g, e) for e in eq4) > 0.25 * step]
    yaws = np.array(eq4 + keep)
    return yaws, np.arange(len(yaws)) < 2


def _yaw_gap(a: float | np.ndarray, b: float | np.ndarray) -> np.ndarray:
    """|a − b| for jaw lines (mod π), in [0, π/2]."""
    return np.abs((np.asarray(a) - np.asarray(b) + np.pi / 2) % np.pi - np.pi / 2)


def _robust_range(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The EXTENT_PERCENTILE..(100 − it) range along the last axis (on at most YAW_SAMPLE
    values of each row)."""
    values = values[..., ::math.ceil(values.shape[-1] / YAW_SAMPLE)]
    lo, hi = np.percentile(values, [EXTENT_PERCENTILE, 100.0 - EXTENT_PERCENTILE], axis=-1)
    return lo, hi


def _robust_mid(values: np.ndarray) -> np.ndarray:
    """Middle of `_robust_range`."""
    lo, hi = _robust_range(values)
    return 0.5 * (lo + hi)


def candidate_offsets(u_t: np.ndarray, v_t: np.ndarray, gripper: GripperGeometry,
                      params: PerceptionParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per yaw (rows of u_t, v_t: the target's points across / along the jaws), the jaws'
    centre at the middle of the instance's extent (grasp_pose's centring, the best guess
    of the object's centroid, which the jaws must straddle) plus offsets: ±k ·
    grasp_offset_step_m along the jaws (k ≤ grasp_along_steps, and within half a pad
    minus the clearance, so the object cannot twist out) and across (k ≤
    grasp_across_steps; `centring` then bounds them by the width).
    Returns the yaw index, the across and along positions of each candidate, its offset
    (C, 2), and the extent middle per yaw (J, 2). Effect: offsets reach grasps beside a
    neighbour's edge at one yaw."""
    step = params.grasp_offset_step_m
    along_max = max(0.0, 0.5 * gripper.finger_width_m - gripper.clearance_m)
    along = [k * step for k in range(-params.grasp_along_steps, params.grasp_along_steps + 1)
             if abs(k * step) <= along_max + 1e-12]
    across = [k * step for k in range(-params.grasp_across_steps, params.grasp_across_steps + 1)]
    mid_u, mid_v = _robust_mid(u_t), _robust_mid(v_t)
    j, a, b = np.meshgrid(np.arange(len(mid_u)), across, along, indexing="ij")
    j, a, b = j.ravel(), a.ravel(), b.ravel()
    return (j, np.stack([mid_u[j] + a, mid_v[j] + b], axis=1), np.stack([a, b], axis=1),
            np.stack([mid_u, mid_v], axis=1))


def rim_widths(gripper: GripperGeometry, params: PerceptionParams) -> np.ndarray:
    """The rim grasps' pre-shape widths: each wall slab plus two clearances, those below
    the opening and above min_width_m."""
    P = params
    widths = 2.0 * gripper.clearance_m + np.linspace(P.grasp_rim_min_slab_m,
                                                     P.grasp_rim_max_slab_m,
                                                     P.grasp_rim_slab_steps)
    return widths[(widths < gripper.opening_m) & (widths > gripper.min_width_m)]


def rim_candidates(u_t: np.ndarray, v_t: np.ndarray, gripper: GripperGeometry,
                   params: PerceptionParams) -> tuple[np.ndarray, ...]:
    """Per yaw (rows of u_t, v_t), rim ("pinch") grasps at both ends of the instance's
    extent across the jaws: the jaws pre-shaped to each wall slab (grasp_rim_min_slab_m
    .. grasp_rim_max_slab_m in grasp_rim_slab_steps) plus two clearances, the outer pad's
    inner face a clearance plus k · grasp_offset_step_m (k = 0 .. 2 · grasp_across_steps:
    the extent is a percentile) outside the extent, the inner pad that pre-shape width
    further in; along the jaws at the extent's middle, where a round wall runs square to
    the closing. Returns, as `candidate_offsets`, the yaw index, the positions, the offsets
    from the extent middle and the middles, then each candidate's pre-shape width (C,)
    (`rim_widths`)."""
    P, c = params, gripper.clearance_m
    widths = rim_widths(gripper, params)
    out = P.grasp_offset_step_m * np.arange(2 * P.grasp_across_steps + 1)
    lo, hi = _robust_range(u_t)
    mid = np.stack([0.5 * (lo + hi), _robust_mid(v_t)], axis=1)
    j, side, k, w = (a.ravel() for a in np.meshgrid(np.arange(len(lo)), (-1.0, 1.0), out,
                                                     widths, indexing="ij"))
    across = np.where(side > 0, hi[j], lo[j]) + side * (c + k - 0.5 * w)
    pos = np.stack([across, mid[j, 1]], axis=1)
    return j, pos, pos - mid[j], mid, w


# ---------------------------------------------------------------- checks
def enclosed_inner_pad(du_t: np.ndarray, dv_t: np.ndarray, across_m: np.ndarray,
                       gripper: GripperGeometry, stray: int) -> np.ndarray:
    """Rim grasps (C,): the target shows beyond the inner pad, across the jaws' line (a
    bowl's or ring's far wall), so the inner pad goes down into a hollow the target
    encloses. `across_m` (C,): the jaws' offset from the extent middle (its sign says
    which end's wall is pinched, so which pad is the inner one). Effect: of a block half
    hidden under another, a 2 mm sliver was pinched, the inner pad beside it where the
    rest of the block was hidden (MuJoCo, System II scenario 5 seed 161: a blocked
    descent and a slip while lifting, then a straddling grasp of the top block; with
    the check the top block is picked first)."""
    g = gripper
    beyond = ((du_t * np.sign(across_m)[:, None] < -(0.5 * g.opening_m + g.finger_thickness_m))
              & (np.abs(dv_t) <= 0.5 * g.finger_width_m))
    return beyond.sum(axis=1) > stray


def _kth_highest(z_desc: np.ndarray, labels: np.ndarray, mask: np.ndarray,
                 k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row of `mask` (C, M) over points sorted by z descending along each row (`z_desc`,
    `labels`: (C, M)): the z of the (k+1)-th highest point inside (−inf when there are not
    that many — `k` stray points are forgiven) and its label (−2 when none)."""
    if mask.shape[1] == 0:
        return np.full(len(mask), -np.inf), np.full(len(mask), -2)
    count = np.cumsum(mask, axis=1, dtype=np.int32)
    hit = count[:, -1] > k
    idx = np.argmax(count > k, axis=1)[:, None]
    z = np.take_along_axis(z_desc, idx, axis=1)[:, 0]
    lab = np.take_along_axis(labels, idx, axis=1)[:, 0]
    return np.where(hit, z, -np.inf), np.where(hit, lab, -2)


def depth_bounds(du: np.ndarray, dv: np.ndarray, z_desc: np.ndarray, labels: np.ndarray,
                 is_target: np.ndarray, xy: np.ndarray, yaw: np.ndarray, table: TablePlane,
                 gripper: GripperGeometry, stray: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower bounds (C, 4) on the fingertips' height, one per region (BOUND_NAMES), and
    the label of the point that sets each (C, 4). `du`, `dv`, `z_desc`, `labels`,
    `is_target` (C, M): the obstacle points near each candidate, across / along its jaws,
    their heights (descending along each row), labels and whether they are the target's.

    - pads: each pad's box grown by the clearance, swept from the approach height down to
      the tips — no point at all (the target's own included: a target under a pad is too
      wide there) may lie in its column above the tips;
    - palm: its footprint (grown by the clearance) swept down to `finger_length_m` above
      the tips — nothing, the target included, above its underside;
    - between: the opening between the pads' inner faces (less the clearance) — no point
      of anything but the target above the tips (a neighbour or the object the target
      stands on there would be a second object between the jaws: the tips stay above
      it, which keeps them above any support);
    - table: the fingertips' outer corners a clearance above the fitted table.
    Effect: the pads' and between bounds are what refuse "finger hits object k" and
    "objects a, b are all between the jaws"."""
    g, c = gripper, gripper.clearance_m
    half_o, adu, adv = 0.5 * g.opening_m, np.abs(du), np.abs(dv)
    pad = (adu > half_o - c) & (adu < half_o + g.finger_thickness_m + c) \
        & (adv <= 0.5 * g.finger_width_m + c)
    palm = (adu <= 0.5 * g.palm_width_m + c) & (adv <= 0.5 * g.palm_thickness_m + c)
    between = (adu <= half_o - c) & (adv <= 0.5 * g.finger_width_m + c) & ~is_target
    bounds, blockers = np.empty((len(du), 4)), np.empty((len(du), 4), dtype=np.int64)
    for col, (mask, lift) in enumerate(((pad, c), (palm, c - g.finger_length_m), (between, c))):
        z, lab = _kth_highest(z_desc, labels, mask, stray)
        bounds[:, col], blockers[:, col] = z + lift, lab
    e_u = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    e_v = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    reach = half_o + g.finger_thickness_m
    n = table.normal
    corner_z = [(table.offset_m - (xy + su * reach * e_u + sv * 0.5 * g.finger_width_m * e_v)
                 @ n[:2]) / n[2] for su in (-1, 1) for sv in (-1, 1)]
    bounds[:, 3], blockers[:, 3] = np.max(corner_z, axis=0) + c, -2
    return bounds, blockers


def mid_height_tips(top_z: np.ndarray, xy: np.ndarray, table: TablePlane,
                    gripper: GripperGeometry) -> np.ndarray:
    """Fingertip heights that put the pads' middle at the target's mid-height (halfway
    from the table below `xy` to the target's top `top_z` there): as near the centre of
    mass of an upright object as the depth bounds then allow. A tall object held by its
    top swings about the jaws and slides out as the arm accelerates (MuJoCo, System I
    scenario 3 seed 81: a bottle pinched by its neck fell out on the way to the bin at
    full and at half the carry's acceleration; held by its body it stayed). `_judge`
    tries these first and the pad overlaps only where none of them is feasible (an
    outward-flaring bowl wall is not antipodal low down)."""
    return 0.5 * (top_z + table.z_at(xy[:, 0], xy[:, 1])) - 0.5 * gripper.finger_depth_m


def hidden_support(p_t: np.ndarray, table: TablePlane, min_gap_m: float,
                   pad_depth_m: float) -> float:
    """A bound on the tips for a target that does not visibly reach the table: when its
    lowest visible points (2nd percentile) lie more than `min_gap_m` above the table, it
    may rest on something the camera cannot see (an object overhanging a smaller one hides
    it: a box on a soap bar, a bowl on a can), so the pads' middle stays at or above that
    lowest visible height (tips half a pad lower); −inf otherwise (the table bound
    applies). Half a pad, not the tips at that height: a lying can's lowest seen points
    are its equator (the silhouette), and pads that end there hold only its upper half,
    which squeezes it out of the jaws (MuJoCo, System I scenario 4 seed 0: two slips of
    the centred can); a support hidden under the target is narrower than it, so pads
    outside the target's outline pass beside it. `_judge` drops it where it would
    leave the pads too little of the target: from one view above, a box whose sides the
    camera does not see looks the same as one overhanging a hidden support, and the
    former is the commoner. Effect (seeds 0–4, scenarios 3, 5, 6, hard bound vs none):
    failed grasps 3 vs 5 (System I) and 2 vs 4 (System II) for one object left on the
    table (a box seen only from above); as a preference it keeps that object."""
    h = table.height_above(p_t)
    low = float(np.percentile(h, 2.0))
    if low <= min_gap_m:
        return -np.inf
    return float(np.percentile(p_t[:, 2], 2.0)) - 0.5 * pad_depth_m


def slab_contacts(du_t: np.ndarray, dv_t: np.ndarray, z_t: np.ndarray, tip_z: np.ndarray,
                  gripper: GripperGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                     np.ndarray]:
    """The target's points between the pads at each candidate's depth (the slab |u| ≤
    opening/2, |v| ≤ pad width/2, tip ≤ z ≤ tip + pad depth: what the jaws close on).
    Returns the slab mask (C, Mt), the width across the jaws (C,) (0 when empty) and the
    slab's extremes across the jaws (C,) each (+u, −u; ∓inf when empty). Effect: the
    width check is grasp_pose's, taken where the pads are."""
    g = gripper
    slab = ((np.abs(du_t) <= 0.5 * g.opening_m) & (np.abs(dv_t) <= 0.5 * g.finger_width_m)
            & (z_t >= tip_z[:, None]) & (z_t <= tip_z[:, None] + g.finger_depth_m))
    hi = np.where(slab, du_t, -np.inf).max(axis=1)
    lo = np.where(slab, du_t, np.inf).min(axis=1)
    width = np.where(np.isfinite(hi), hi - lo, 0.0)
    return slab, width, hi, lo


def target_normals(p_t: np.ndarray, centre_xy: np.ndarray, k: int) -> np.ndarray:
    """Unit normals of the target's points by PCA of their k nearest target neighbours,
    oriented towards the camera above (n_z ≥ 0) — except near-horizontal ones (a vertical
    face, |n_z| < HORIZONTAL_NZ), which point away from the instance's vertical axis."""
    k = int(min(max(k, 3), len(p_t)))
    if len(p_t) < 3:
        return np.tile([0.0, 0.0, 1.0], (len(p_t), 1))
    _, nbr = cKDTree(p_t).query(p_t, k=k)
    local = p_t[nbr] - p_t[nbr].mean(axis=1, keepdims=True)
    n = np.linalg.eigh(np.einsum("nki,nkj->nij", local, local))[1][:, :, 0]
    n[n[:, 2] < 0] *= -1.0
    flat = np.abs(n[:, 2]) < HORIZONTAL_NZ
    out = np.einsum("ij,ij->i", n[:, :2], p_t[:, :2] - centre_xy) < 0
    n[flat & out] *= -1.0
    return n


def antipodal_angles(slab: np.ndarray, du_t: np.ndarray, dv_t: np.ndarray, z_t: np.ndarray,
                     hi: np.ndarray, lo: np.ndarray, cos_u: np.ndarray, tip_z: np.ndarray,
                     gripper: GripperGeometry) -> np.ndarray:
    """Each side's contact angle (C, 2) [−u side, +u side]: the angle between the surface
    normal at the contact and the closing axis (pointing out of the object towards that
    side's pad), averaged over the side's contact band (CONTACT_BAND_M from its extreme).

    A contact point whose normal faces that pad (by at least SIDE_MIN_SIN) is a seen side:
    its own angle counts. Any other is the edge of a face seen from above (a box's top
    rim, the high end of a slope): what lies under it is hidden, and the top-view outline
    there — a line fitted to the side's extreme per OUTLINE_BINS bins along the jaws —
    stands in for a vertical wall. The same holds for a whole side whose seen surface
    ends more than SILHOUETTE_GAP_M above the fingertips: the camera sees that side of a
    curved object (a ball, a can lying down) only down to where it turns away, so its
    lowest seen points are a silhouette, where the surface is along the line of sight
    (vertical for a camera above), and their upward-tilted PCA normals say nothing of the
    surface the pad meets below. Effect: a sloped face under one pad whose seen surface
    reaches down to the tips (a wedge closed across its slope) is refused; a box's rim and
    the hidden side of a ball are not."""
    half_w = 0.5 * gripper.finger_width_m
    edges = np.linspace(-half_w, half_w, OUTLINE_BINS + 1)
    centres = 0.5 * (edges[1:] + edges[:-1])
    n_cand = len(slab)
    r, m = np.nonzero(slab)  # the slab's (candidate, point) pairs: sparse from here on
    du_k, facing_k, z_k = du_t[r, m], cos_u[r, m], z_t[r, m]
    bin_k = np.clip(np.searchsorted(edges, dv_t[r, m], side="right") - 1, 0, OUTLINE_BINS - 1)
    angles = np.full((n_cand, 2), np.pi / 2)
    for col, (sign, ext) in enumerate(((-1.0, lo), (1.0, hi))):
        s_du = sign * du_k
        band = s_du >= sign * ext[r] - CONTACT_BAND_M
        # Outline: the extreme per bin along the jaws, a least-squares line through them.
        ext_bin = np.full((n_cand, OUTLINE_BINS), -np.inf)
        np.maximum.at(ext_bin, (r, bin_k), s_du)
        ok = np.isfinite(ext_bin)
        n_ok = ok.sum(axis=1)
        vb = np.where(ok, centres, 0.0)
        ub = np.where(ok, ext_bin, 0.0)
        v_mean = vb.sum(axis=1) / np.maximum(n_ok, 1)
        u_mean = ub.sum(axis=1) / np.maximum(n_ok, 1)
        dvb = np.where(ok, vb - v_mean[:, None], 0.0)
        dub = np.where(ok, ub - u_mean[:, None], 0.0)
        slope = (dvb * dub).sum(axis=1) / np.maximum((dvb ** 2).sum(axis=1), 1e-12)
        outline = np.where(n_ok >= 2, np.arctan(np.abs(slope)), 0.0)
        lowest = np.full(n_cand, np.inf)
        np.minimum.at(lowest, r[band], z_k[band])
        silhouette = lowest > tip_z + SILHOUETTE_GAP_M
        facing = sign * facing_k  # normal · (this side's outward closing axis)
        point = np.where((facing >= SIDE_MIN_SIN) & ~silhouette[r],
                         np.arccos(np.clip(facing, -1.0, 1.0)), outline[r])
        total = np.bincount(r[band], weights=point[band], minlength=n_cand)
        count = np.bincount(r[band], minlength=n_cand)
        angles[:, col] = np.where(count > 0, total / np.maximum(count, 1), np.pi / 2)
    return angles


def clearance_to_pads(du: np.ndarray, dv: np.ndarray, z_desc: np.ndarray, is_target: np.ndarray,
                      tip_z: np.ndarray, gripper: GripperGeometry) -> np.ndarray:
    """Room (C,) between the pads and the nearest point of anything else above the tips
    (horizontal distance to the nearer pad's box), capped at CLEARANCE_REF_M."""
    g = gripper
    half_o = 0.5 * g.opening_m
    adu = np.abs(du)
    dx = np.maximum(np.maximum(half_o - adu, adu - half_o - g.finger_thickness_m), 0.0)
    dy = np.maximum(np.abs(dv) - 0.5 * g.finger_width_m, 0.0)
    near = ~is_target & (z_desc >= tip_z[:, None] - g.clearance_m)
    d = np.where(near, np.hypot(dx, dy), CLEARANCE_REF_M)
    return np.minimum(d.min(axis=1, initial=CLEARANCE_REF_M), CLEARANCE_REF_M)


def excluded_by_failures(xy: np.ndarray, yaw: np.ndarray, failed: Sequence[FailedGrasp],
                         radius_m: float, angle_deg: float) -> np.ndarray:
    """Candidates (C,) within `radius_m` and `angle_deg` (jaw lines, mod π) of a grasp
    that was tried and failed: the same grasp is not tried again."""
    out = np.zeros(len(yaw), dtype=bool)
    for f in failed:
        near = np.hypot(*(xy - np.asarray(f.xy_m)).T) <= radius_m
        out |= near & (_yaw_gap(yaw, f.yaw_rad) <= math.radians(angle_deg))
    return out


def score_candidates(angles: np.ndarray, contact_depth: np.ndarray, offset: np.ndarray,
                     clearance: np.ndarray, width: np.ndarray, gripper: GripperGeometry,
                     params: PerceptionParams) -> np.ndarray:
    """Quality in [0, 1]: WEIGHTS of antipodality (1 − worst contact angle / cone),
    contact depth (share of the pad), centring (1 − offset / the largest offset),
    clearance (up to CLEARANCE_REF_M) and narrowness (1 − width / opening)."""
    cone = math.radians(params.grasp_friction_deg)
    max_off = max(math.hypot(params.grasp_across_steps, params.grasp_along_steps)
                  * params.grasp_offset_step_m, 1e-9)
    terms = {
        "antipodal": 1.0 - np.clip(angles.max(axis=1) / cone, 0.0, 1.0),
        "depth": np.clip(contact_depth / gripper.finger_depth_m, 0.0, 1.0),
        "centre": 1.0 - np.clip(np.hypot(*offset.T) / max_off, 0.0, 1.0),
        "clearance": np.clip(clearance / CLEARANCE_REF_M, 0.0, 1.0),
        "narrow": 1.0 - np.clip(width / gripper.opening_m, 0.0, 1.0),
    }
    return sum(WEIGHTS[k] * v for k, v in terms.items())


# ---------------------------------------------------------------- one instance
def _rows_of(sel: np.ndarray, u: np.ndarray, v: np.ndarray, z: np.ndarray, per_yaw: np.ndarray,
             flag: np.ndarray) -> tuple[np.ndarray, ...]:
    """Gather, per yaw (row of `sel`, (J, M)), the selected points' u, v (J, M arrays), z,
    a per-point value (`per_yaw`: (M,) labels or (J, M)) and a flag (M,), keeping their
    order, padded to the longest row with a point at u = +inf (outside every box), z =
    −inf, value −2, flag False."""
    J, M = sel.shape
    width = int(sel.sum(axis=1).max()) if M else 0
    order = np.argsort(~sel, axis=1, kind="stable")[:, :width]
    valid = np.take_along_axis(sel, order, axis=1)

    def take(a: np.ndarray, pad) -> np.ndarray:
        a2 = a if a.ndim == 2 else np.broadcast_to(a, (J, M))
        return np.where(valid, np.take_along_axis(a2, order, axis=1), pad)

    return (take(u, np.inf), take(v, np.inf), take(z, -np.inf), take(per_yaw, -2),
            take(flag, False))


@dataclass
class _Local:
    """One instance's neighbourhood, per yaw (rows): what `_judge` checks candidates on."""

    yaws: np.ndarray  # (J,)
    eq4: np.ndarray  # (J,) bool
    e_u: np.ndarray  # (J, 2)
    e_v: np.ndarray  # (J, 2)
    centre: np.ndarray  # (2,) u, v origin (base xy)
    U: np.ndarray  # (J, Mj) obstacle points across the jaws (+inf: padding)
    V: np.ndarray
    Z: np.ndarray  # heights, descending along each row
    L: np.ndarray  # labels
    T: np.ndarray  # the target's
    Ut: np.ndarray  # (J, Mtj) the target's points alone
    Vt: np.ndarray
    Zt: np.ndarray
    COS: np.ndarray  # (J, Mtj) their normals · e_u
    hidden_lb: float  # `hidden_support`'s bound on the tips (−inf: none)


def _local(q: np.ndarray, lab: np.ndarray, is_t: np.ndarray, centre: np.ndarray,
           table: TablePlane, gripper: GripperGeometry, params: PerceptionParams,
           rim: bool = False) -> tuple[_Local, tuple[np.ndarray, ...]]:
    """Yaws and positions of the candidates (`candidate_offsets`, or `rim_candidates`
    with `rim`), every obstacle point in every yaw's frame, and per yaw only the points
    some candidate of that yaw can reach (gripper boxes, offsets, the clearance looked
    at)."""
    g, P = gripper, params
    t_idx = np.flatnonzero(is_t)
    p_t = q[t_idx]
    yaws, eq4 = candidate_yaws(p_t[:, :2], P.grasp_yaw_step_deg)
    e_u = np.stack([np.cos(yaws), np.sin(yaws)], axis=1)
    e_v = np.stack([-np.sin(yaws), np.cos(yaws)], axis=1)
    rel = q[:, :2] - centre
    u_pts, v_pts = e_u @ rel.T, e_v @ rel.T  # (J, M)
    cands = (rim_candidates if rim else candidate_offsets)(u_pts[:, t_idx], v_pts[:, t_idx],
                                                           g, P)
    offset, mid = cands[2], cands[3]
    reach_u = (max(0.5 * g.opening_m + g.finger_thickness_m, 0.5 * g.palm_width_m)
               + g.clearance_m + CLEARANCE_REF_M + np.abs(offset[:, 0]).max())
    reach_v = (max(0.5 * g.finger_width_m, 0.5 * g.palm_thickness_m) + g.clearance_m
               + CLEARANCE_REF_M + np.abs(offset[:, 1]).max())
    sel = (np.abs(u_pts - mid[:, :1]) <= reach_u) & (np.abs(v_pts - mid[:, 1:]) <= reach_v)
    U, V, Z, L, T = _rows_of(sel, u_pts, v_pts, q[:, 2], lab, is_t)
    normals = target_normals(p_t, centre, P.grasp_normal_k)
    cos_all = (normals[:, :2] @ e_u.T).T  # (J, Mt)
    Ut, Vt, Zt, COS, _ = _rows_of(sel[:, t_idx], u_pts[:, t_idx], v_pts[:, t_idx], p_t[:, 2],
                                  cos_all, np.ones(len(t_idx), dtype=bool))
    hidden = hidden_support(p_t, table, P.grasp_hidden_support_m, g.finger_depth_m)
    return _Local(yaws, eq4, e_u, e_v, centre, U, V, Z, L, T, Ut, Vt, Zt, COS, hidden), cands


def _judge(loc: _Local, j: np.ndarray, pos: np.ndarray, offset: np.ndarray, instance_id: int,
           table: TablePlane, gripper: GripperGeometry, params: PerceptionParams,
           failed: Sequence[FailedGrasp], preshape_m: float | None = None) -> GraspSet:
    """Judge and score the candidates (yaw index `j`, position `pos` and `offset` across /
    along the jaws): the cascade of `plan_instance`. With `preshape_m`, rim grasps: the
    jaws opened only to it for every check (pad columns, palm, between, table, width,
    antipodal), the pads at most RIM_DEPTH_SHARE of their depth on the wall, and no
    centring check (a pinch is off the object's centre by design; both sides of the wall
    must still be held, antipodally)."""
    rim = preshape_m is not None
    g, P = (replace(gripper, opening_m=preshape_m) if rim else gripper), params
    yaw = loc.yaws[j]
    xy = loc.centre + pos[:, :1] * loc.e_u[j] + pos[:, 1:] * loc.e_v[j]
    du, dv = loc.U[j] - pos[:, :1], loc.V[j] - pos[:, 1:]

    # Depth: the deepest tips every region allows, for each preferred pad overlap.
    bounds, blockers = depth_bounds(du, dv, loc.Z[j], loc.L[j], loc.T[j], xy, yaw, table, g,
                                    P.grasp_stray_points)
    du_t, dv_t, z_t = loc.Ut[j] - pos[:, :1], loc.Vt[j] - pos[:, 1:], loc.Zt[j]
    in_column = (np.abs(du_t) <= 0.5 * g.opening_m) & (np.abs(dv_t) <= 0.5 * g.finger_width_m)
    top = np.where(in_column, z_t, -np.inf).max(axis=1)  # the target's top there
    # The hidden-support bound is a preference: where it would leave the pads less than
    # grasp_min_contact_m of the target, the target is taken to stand on its own hidden
    # sides (a box seen only from above) and the bound is dropped.
    hidden = np.full(len(bounds), loc.hidden_lb)
    if np.isfinite(loc.hidden_lb):
        hidden[~(top - hidden >= P.grasp_min_contact_m)] = -np.inf
    bounds = np.column_stack([bounds, hidden])
    blockers = np.column_stack([blockers, np.full(len(bounds), -2)])
    lower = bounds.max(axis=1)
    fractions = np.linspace(1.0, 1.0 / P.grasp_depth_steps, P.grasp_depth_steps)
    if rim:
        fractions = RIM_DEPTH_SHARE * fractions
    else:  # `mid_height` first: a full pad overlap or deeper (fraction 1, lowered below)
        fractions = np.concatenate([[1.0], fractions])
    rows = np.repeat(np.arange(len(yaw)), len(fractions))
    preferred = top[rows] - g.clearance_m - np.tile(fractions, len(yaw)) * g.finger_depth_m
    mid = np.tile(np.arange(len(fractions)) == 0, len(yaw)) & (not rim)
    preferred[mid] = np.minimum(preferred[mid], mid_height_tips(top, xy, table, g)[rows[mid]])
    tip = np.maximum(lower[rows], preferred)
    binding = np.where(lower[rows] >= preferred, np.argmax(bounds, axis=1)[rows], -1)
    # Shallower overlaps that the bounds push to the same tips are the same candidate.
    keep = np.ones(len(rows), dtype=bool)
    if len(fractions) > 1:
        tips = tip.reshape(len(yaw), len(fractions))
        same = np.isclose(tips[:, 1:], tips[:, :-1], atol=1e-4)
        keep[np.concatenate([np.zeros((len(yaw), 1), bool), same], axis=1).ravel()] = False
    rows, tip, binding, mid = rows[keep], tip[keep], binding[keep], mid[keep]
    blocker = np.where(binding >= 0, blockers[rows, np.maximum(binding, 0)], -2)
    n = len(rows)
    contact = np.where(np.isfinite(top[rows]), np.clip(top[rows] - tip, 0.0, g.finger_depth_m), 0.0)
    reason = np.full(n, FEASIBLE)
    too_shallow = ~np.isfinite(top[rows]) | (contact < P.grasp_min_contact_m)
    depth_code = np.array([PADS, PALM, BETWEEN, TABLE, HIDDEN])[np.maximum(binding, 0)]
    reason[too_shallow] = np.where(binding[too_shallow] >= 0, depth_code[too_shallow], PADS)
    excluded = excluded_by_failures(xy[rows], yaw[rows], failed, P.grasp_retry_radius_m,
                                    P.grasp_retry_deg)
    reason[excluded] = EXCLUDED

    # Slab: width, both sides held, centring — for the candidates left.
    width, angles = np.full(n, np.nan), np.full((n, 2), np.nan)
    clearance, quality = np.full(n, np.nan), np.full(n, np.nan)
    a = np.flatnonzero(reason == FEASIBLE)
    slab, w_a, hi, lo = slab_contacts(du_t[rows[a]], dv_t[rows[a]], z_t[rows[a]], tip[a], g)
    width[a] = w_a
    band = CONTACT_BAND_M
    sides = np.minimum((slab & (du_t[rows[a]] <= lo[:, None] + band)).sum(axis=1),
                       (slab & (du_t[rows[a]] >= hi[:, None] - band)).sum(axis=1))
    centred = rim | (np.abs(offset[rows[a], 0])
                     <= P.grasp_centre_tol * np.maximum(w_a, 1e-9) + 1e-9)
    # A rim grasp closes on a wall, which may be thinner than the contact band (a cup's
    # 4 mm): its two faces are the two sides.
    one_sided = (sides == 0) | ((hi - lo <= band) & (not rim))
    hollow = enclosed_inner_pad(du_t[rows[a]], dv_t[rows[a]], offset[rows[a], 0], g,
                                P.grasp_stray_points) if rim else np.ones(len(a), dtype=bool)
    for code, bad in ((OFF_CENTRE, ~centred), (NOT_HOLLOW, ~hollow), (ONE_SIDED, one_sided),
                      (TOO_NARROW, w_a < g.min_width_m),
                      (TOO_WIDE, w_a > g.opening_m - P.grasp_width_margin_m)):
        reason[a[bad]] = code  # lowest priority first: later ones overwrite

    # Antipodality (Dex-Net friction cone) for the candidates left.
    b_in_a = np.flatnonzero(reason[a] == FEASIBLE)
    b = a[b_in_a]
    if len(b):
        angles[b] = antipodal_angles(slab[b_in_a], du_t[rows[b]], dv_t[rows[b]], z_t[rows[b]],
                                     hi[b_in_a], lo[b_in_a], loc.COS[j[rows[b]]], tip[b], g)
        reason[b[angles[b].max(axis=1) > math.radians(P.grasp_friction_deg)]] = NOT_ANTIPODAL

    # Score the feasible ones.
    f = np.flatnonzero(reason == FEASIBLE)
    if len(f):
        clearance[f] = clearance_to_pads(du[rows[f]], dv[rows[f]], loc.Z[j[rows[f]]],
                                         loc.T[j[rows[f]]], tip[f], g)
        quality[f] = score_candidates(angles[f], contact[f], offset[rows[f]], clearance[f],
                                      width[f], g, P)
    return GraspSet(instance_id, yaw[rows], loc.eq4[j[rows]], offset[rows], xy[rows], tip,
                    top[rows], binding, blocker, width, contact, angles, clearance, reason,
                    quality, np.full(n, preshape_m if rim else np.nan), mid)


def _concat(a: GraspSet, b: GraspSet) -> GraspSet:
    return GraspSet(a.instance_id, *(np.concatenate([getattr(a, k), getattr(b, k)])
                                     for k in list(GraspSet.__dataclass_fields__)[1:]))


def _rows(a: GraspSet, k: np.ndarray) -> GraspSet:
    return GraspSet(a.instance_id, *(getattr(a, f)[k]
                                     for f in list(GraspSet.__dataclass_fields__)[1:]))


def prefer_mid_height(grasps: GraspSet) -> GraspSet:
    """The pad overlaps are fallbacks: where any mid-height candidate of the instance is
    feasible, the others are left out (`mid_height_tips`)."""
    if not np.any(grasps.feasible & grasps.mid_height):
        return grasps
    return _rows(grasps, np.flatnonzero(grasps.mid_height))


def plan_instance(scene: SceneCloud, obstacles: np.ndarray, inst: Instance, table: TablePlane,
                  gripper: GripperGeometry, params: PerceptionParams,
                  failed: Sequence[FailedGrasp] = ()) -> GraspSet | None:
    """Every candidate of one instance, judged (`reason`) and scored (`quality`). None when
    none of its points stands above the table band. `obstacles`: `obstacle_points`.

    A cascade (`_judge`): every candidate gets the depth bounds and the retry exclusion;
    those left the slab (width, both sides, centring); those left the antipodal test; the
    feasible ones clearance and quality. Values a candidate never reached stay NaN.
    The jaws centred on the instance's extent come first; the offsets are judged only at
    the yaws where no centred candidate is feasible (they exist to get round something
    there). Effect: ~5x fewer candidates judged in a typical scene, same choices in all
    but the offsets' clearance gains. Rim grasps (`rim_candidates`, one `_judge` per
    pre-shape width) come last, only for a gripper that can pre-shape and only when no
    straddling candidate is feasible (an object too wide for the opening)."""
    g, P = gripper, params
    p_obs = scene.p_base[obstacles]
    labels_all = join_loose(p_obs, scene.label[obstacles], inst.instance_id,
                            P.grasp_join_radius_m, g.opening_m)
    own = labels_all == inst.instance_id
    if not np.any(own):
        return None
    p_t = p_obs[own]
    centre = p_t[:, :2].mean(axis=0)
    radius = float(np.max(np.hypot(*(p_t[:, :2] - centre).T)))
    max_off = math.hypot(P.grasp_across_steps, P.grasp_along_steps) * P.grasp_offset_step_m
    widths = rim_widths(g, P) if g.preshape else np.zeros(0)
    if len(widths):  # a rim grasp's outer pad stands up to this far beyond the extent
        max_off = max(max_off, g.clearance_m + 2 * P.grasp_across_steps * P.grasp_offset_step_m)
    near = np.hypot(*(p_obs[:, :2] - centre).T) <= radius + g.reach_m + max_off + CLEARANCE_REF_M
    order = np.argsort(-p_obs[near, 2], kind="stable")
    q = p_obs[near][order]  # local obstacles, z descending
    lab = labels_all[near][order]
    is_t = lab == inst.instance_id
    loc, (j, pos, offset, _) = _local(q, lab, is_t, centre, table, g, P)
    centred = np.all(offset == 0.0, axis=1)
    grasps = _judge(loc, j[centred], pos[centred], offset[centred], inst.instance_id, table, g,
                    P, failed)
    done = np.unique(np.round(grasps.yaw[grasps.feasible], 9))
    retry = ~centred & ~np.isin(np.round(loc.yaws[j], 9), done)
    if np.any(retry):
        grasps = _concat(grasps, _judge(loc, j[retry], pos[retry], offset[retry],
                                        inst.instance_id, table, g, P, failed))
    grasps = prefer_mid_height(grasps)
    if not len(widths) or np.any(grasps.feasible):
        return grasps
    loc, (j, pos, offset, _, preshape) = _local(q, lab, is_t, centre, table, g, P, rim=True)
    for width in widths:
        m = preshape == width
        grasps = _concat(grasps, _judge(loc, j[m], pos[m], offset[m], inst.instance_id, table,
                                        g, P, failed, preshape_m=float(width)))
    return grasps


def join_loose(p: np.ndarray, label: np.ndarray, target: int, radius_m: float,
               reach_m: float) -> np.ndarray:
    """`label` with the target's loose points relabelled as the target: unassigned points
    (−1) within `radius_m` of the target's points and nearer to them than to any other
    instance's, and every unassigned point chained to those (each within `radius_m` of the
    next, within `reach_m` of the target's box) unless that chain also touches another
    instance. The voxels inside or along an object that its proposal missed (mask edges, a
    side face split off as a fragment below N_θ, a part of it the network's foreground
    left out) would otherwise block every grasp of it as "unassigned points between the
    jaws"; a missed part that reaches farther than one radius from what was found needs
    the chain (MuJoCo, the open model, seeds 0–4 and 80–84: 5 of 7 episodes that ended
    with an object left for "unassigned points" clear)."""
    own = label == target
    if not np.any(own):
        return label
    # Only points within reach_m of the target's bounding box can join it, and only
    # other instances' points within reach_m + radius_m can touch those.
    lo, hi = p[own].min(axis=0), p[own].max(axis=0)
    near = np.all((p >= lo - reach_m) & (p <= hi + reach_m), axis=1)
    loose = np.flatnonzero(near & (label < 0))
    if not len(loose):
        return label
    margin = reach_m + radius_m
    others = np.all((p >= lo - margin) & (p <= hi + margin), axis=1) & (label >= 0) & ~own
    d_own = cKDTree(p[own]).query(p[loose], distance_upper_bound=radius_m)[0]
    d_other = (cKDTree(p[others]).query(p[loose], distance_upper_bound=radius_m)[0]
               if np.any(others) else np.full(len(loose), np.inf))
    seeds = np.isfinite(d_own) & (d_own < d_other)
    pairs = cKDTree(p[loose]).query_pairs(radius_m, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])),
                       shape=(len(loose), len(loose)))
    _, comp = connected_components(graph, directed=False)
    touches_other = np.zeros(comp.max() + 1, dtype=bool)
    touches_other[comp[np.isfinite(d_other)]] = True
    seeded = np.zeros(comp.max() + 1, dtype=bool)
    seeded[comp[seeds]] = True
    joins = seeds | (seeded[comp] & ~touches_other[comp])
    out = label.copy()
    out[loose[joins]] = target
    return out


def _label_name(label: int, target: int) -> str:
    if label == target:
        return "the target itself (too wide there)"
    return "unassigned points" if label < 0 else f"instance {label}"


def reason_text(grasps: GraspSet, i: int) -> str:
    """Why candidate `i` is refused, in words (rim grasps say so)."""
    code, who = int(grasps.reason[i]), _label_name(int(grasps.blocker[i]), grasps.instance_id)
    return ("rim grasp: " if grasps.rim[i] else "") + {
        EXCLUDED: "tried before at this place and yaw, and failed",
        PADS: f"pads hit {who}" if grasps.blocker[i] != -2 else "no grasp depth left",
        PALM: f"palm hits {who}",
        BETWEEN: f"{who} between the jaws",
        TABLE: "fingertips would reach the table",
        HIDDEN: "not enough of it seen above its lowest visible point (a hidden support?)",
        TOO_WIDE: "too wide for the opening",
        TOO_NARROW: "narrower than the gripper's min width",
        ONE_SIDED: "the target is not on both sides of the jaws",
        NOT_HOLLOW: "no wall of the target beyond the inner pad (not a hollow)",
        NOT_ANTIPODAL: "contact normals not antipodal (outside the friction cone)",
        OFF_CENTRE: "jaws off the object's centre",
    }.get(code, "feasible")


def summarise(grasps: GraspSet) -> tuple[str, dict[str, int]]:
    """Per-reason candidate counts and, when nothing is feasible, one line naming the
    commonest reasons, each with the number of yaws it rules out entirely."""
    keys = np.stack([grasps.reason, np.where(np.isin(grasps.reason, (PADS, PALM, BETWEEN)),
                                             grasps.blocker, -3), grasps.rim], axis=1)
    uniq, first, inverse = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    names = [reason_text(grasps, int(i)) for i in first]
    counts = np.bincount(inverse, minlength=len(uniq))
    families: dict[str, int] = {}
    for k in np.argsort(-counts, kind="stable"):
        families[names[k]] = families.get(names[k], 0) + int(counts[k])
    if np.any(grasps.feasible):
        return "", families
    yaw_keys = np.unique(np.round(grasps.yaw, 4), return_inverse=True)[1].ravel()
    n_yaws = int(yaw_keys.max()) + 1

    def whole_yaws(text: str) -> int:
        mine = np.isin(inverse, [k for k, nm in enumerate(names) if nm == text])
        return int(np.sum(np.bincount(yaw_keys, weights=mine, minlength=n_yaws)
                          == np.bincount(yaw_keys, minlength=n_yaws)))

    if len(families) == 1:
        text = next(iter(families))
        return (f"every candidate: {text} ({whole_yaws(text)} of {n_yaws} yaws, "
                f"{len(grasps)} candidates)"), families
    def part(text: str, count: int) -> str:
        n = whole_yaws(text)
        return f"{text} x{count}" + (f" (every candidate at {n} yaw(s))" if n else "")

    parts = [part(text, count) for text, count in list(families.items())[:3]]
    return (f"no feasible candidate of {len(grasps)} over {n_yaws} yaws: "
            + "; ".join(parts)), families


# ---------------------------------------------------------------- the whole scene
def candidate_of(grasps: GraspSet, i: int, inst: Instance, gripper: GripperGeometry,
                 params: PerceptionParams) -> GraspCandidate:
    checks = {
        "quality": round(float(grasps.quality[i]), 4),
        "antipodal_deg": [round(math.degrees(a), 1) for a in grasps.angles[i]],
        "contact_depth_m": round(float(grasps.contact_depth[i]), 4),
        "clearance_m": round(float(grasps.clearance[i]), 4),
        "offset_m": [round(float(v), 4) for v in grasps.offset[i]],
        "tip_z_m": round(float(grasps.tip_z[i]), 4),
        "depth_set_by": (BOUND_NAMES[grasps.bound[i]] if grasps.bound[i] >= 0 else
                         "mid-height" if grasps.mid_height[i] else "pad overlap"),
        "yaw_family": "eq4" if grasps.eq4[i] else f"grid {params.grasp_yaw_step_deg:g} deg",
        "grasp": "rim" if grasps.rim[i] else "straddle",
        "feasible_candidates": int(np.count_nonzero(grasps.feasible)),
        "candidates": len(grasps),
    }
    preshape = float(grasps.preshape[i]) if grasps.rim[i] else None
    if preshape is not None:
        checks["preshape_m"] = round(preshape, 4)
    return GraspCandidate(instance_id=inst.instance_id,
                          T_base_tcp=grasps.T_base_tcp(i, gripper.finger_depth_m),
                          yaw_rad=float(grasps.yaw[i]), width_m=float(grasps.width[i]),
                          center_base=np.asarray(inst.center_base, dtype=float).copy(),
                          top_z_m=float(grasps.top_z[i]), quality=float(grasps.quality[i]),
                          checks=checks, preshape_width_m=preshape)


def pair_fallback(scene: SceneCloud, obstacles: np.ndarray, plans: Sequence[InstancePlan],
                  table: TablePlane, gripper: GripperGeometry, params: PerceptionParams,
                  failed: Sequence[FailedGrasp] = ()) -> list[tuple[int, float, GraspCandidate]]:
    """When no instance has a feasible grasp: the first instance (SC order) that can be
    grasped together with the neighbour most often "between the jaws" of its candidates,
    the two planned as one object. Such a pair is one object cut in two by perception (a
    box cut along its print, a split-off face) or two touching objects whose gap takes no
    pad (lifted together, both land in the bin). Pool rows as plan_grasps's; the chosen
    candidate's checks name the partner (`pair_with`). Effect: in a trial of a 100 mm-deep
    bin (MuJoCo, System II scenario 6 seed 1, whose run took another course than with the
    shipped bin) three touching blocks left on the table were seen as four instances, each
    part blocking the other: the run ended with 3 of 8 objects left; with the fallback it
    cleared all 8 in 7 attempts (one pair). It never runs while any instance has a
    feasible grasp, so runs that end with nothing graspable left are the only ones it
    changes."""
    by_id = {p.instance.instance_id: p.instance for p in plans}
    for rank, plan in enumerate(plans):
        g = plan.grasps
        if g is None:
            continue
        partners = g.blocker[(g.reason == BETWEEN) & (g.blocker >= 0)]
        if not len(partners):
            continue
        a = plan.instance
        b = by_id.get(int(np.bincount(partners).argmax()))
        if b is None:  # the neighbour is no candidate for picking (SC below C_θ)
            continue
        label = np.where(scene.label == b.instance_id, a.instance_id, scene.label)
        n = a.n_points + b.n_points
        pair = replace(a, point_idx=np.concatenate([a.point_idx, b.point_idx]), n_points=n,
                       center_base=(a.n_points * np.asarray(a.center_base)
                                    + b.n_points * np.asarray(b.center_base)) / n)
        grasps = plan_instance(replace(scene, label=label), obstacles, pair, table, gripper,
                               params, failed)
        if grasps is None or not np.any(grasps.feasible):
            continue
        ok = np.flatnonzero(grasps.feasible)
        best = ok[np.argsort(-grasps.quality[ok], kind="stable")][:MAX_CANDIDATES_REPORTED]
        rows = []
        for i in best:
            c = candidate_of(grasps, i, pair, gripper, params)
            c.checks["pair_with"] = b.instance_id
            rows.append((rank, float(grasps.quality[i]), c))
        return rows
    return []


def plan_grasps(scene: SceneCloud, instances: Sequence[Instance], table: TablePlane,
                gripper: GripperGeometry, params: PerceptionParams,
                failed: Sequence[FailedGrasp] = (), selection: str | None = None,
                stop_at_first: bool | None = None) -> GraspPlan:
    """Plan every instance in `instances` (the caller's candidates for picking, in Alg. 1's
    SC order: perception.scoring.grasp_order) and rank the feasible grasps.

    `selection` (default `params.grasp_selection`): "sc_order" — Alg. 1: the instances in
    SC order, each one's feasible grasps best quality first, so the first instance with a
    feasible grasp is picked; "combined" — every feasible grasp by SC × quality. Each
    instance hands on at most MAX_CANDIDATES_REPORTED grasps (the cell tries the next when
    motion planning fails). `failed`: grasps tried before that failed (excluded).
    `stop_at_first` (default: for "sc_order"): stop after the first instance with a
    feasible grasp — the later ones could not be chosen — and leave the rest in
    `remaining` (plan them if none of the choices can be reached)."""
    selection = selection or params.grasp_selection
    if selection not in GRASP_SELECTIONS:
        raise InvalidInput(f"grasp_selection must be one of {GRASP_SELECTIONS}, got {selection!r}")
    if params.grasp_depth_steps < 1 or not params.grasp_friction_deg > 0:
        raise InvalidInput(f"grasp_depth_steps must be >= 1 and grasp_friction_deg > 0, got "
                           f"{params.grasp_depth_steps} and {params.grasp_friction_deg}")
    if not params.grasp_rim_min_slab_m <= params.grasp_rim_max_slab_m:
        raise InvalidInput(f"grasp_rim_min_slab_m must not exceed grasp_rim_max_slab_m, got "
                           f"{params.grasp_rim_min_slab_m} and {params.grasp_rim_max_slab_m}")
    if stop_at_first is None:
        stop_at_first = selection == "sc_order"
    t0 = time.perf_counter()
    obstacles = obstacle_points(scene, table, params.grasp_table_band_m)
    timings = {"obstacles": (time.perf_counter() - t0) * 1e3}
    plans, pool, remaining = [], [], []
    for rank, inst in enumerate(instances):
        if stop_at_first and pool:
            remaining = list(instances[rank:])
            break
        t1 = time.perf_counter()
        grasps = plan_instance(scene, obstacles, inst, table, gripper, params, failed)
        if grasps is None:
            plans.append(InstancePlan(inst, None, "no point of it stands above the table "
                                      f"band ({params.grasp_table_band_m * 1e3:.0f} mm)"))
            continue
        summary, families = summarise(grasps)
        plans.append(InstancePlan(inst, grasps, summary, families))
        ok = np.flatnonzero(grasps.feasible)
        best = ok[np.argsort(-(grasps.quality[ok] + EQ4_TIE_BONUS * grasps.eq4[ok]),
                             kind="stable")]
        for i in best[:MAX_CANDIDATES_REPORTED]:
            value = (inst.score * grasps.quality[i] if selection == "combined"
                     else grasps.quality[i])
            pool.append((rank, float(value), candidate_of(grasps, i, inst, gripper, params)))
        timings[f"instance {inst.instance_id}"] = (time.perf_counter() - t1) * 1e3
    if not pool and not remaining:
        t1 = time.perf_counter()
        pool = pair_fallback(scene, obstacles, plans, table, gripper, params, failed)
        timings["pairs"] = (time.perf_counter() - t1) * 1e3
    if selection == "combined":
        pool.sort(key=lambda r: (-r[1], r[0]))
    else:
        pool.sort(key=lambda r: (r[0], -r[1]))
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return GraspPlan([c for _, _, c in pool], plans, selection, timings, remaining)
