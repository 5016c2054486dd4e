"""Top-down parallel-jaw grasp pose from an instance's points (paper "Robot Grasping", eq. 4).

Convention: the TCP sits at the middle of the finger pads; tool z points straight down
(base −z) and the jaws close along tool x. A grasp at yaw ψ (about base z) has
R_base_tcp = Rz(ψ) · diag(1, −1, −1), i.e. tool x = (cos ψ, sin ψ, 0) is the closing
direction, tool y = (sin ψ, −cos ψ, 0) and tool z = (0, 0, −1). A parallel gripper is
symmetric under ψ → ψ + π, so ψ is reported in (−π/2, π/2].
"""

from __future__ import annotations

import math

import numpy as np

from perception.errors import InvalidInput, NoGraspFound, checked_points
from perception.types import GraspCandidate, TablePlane

# Eq. 4 reads the yaw off extreme points; on a rectangle lying (almost) along the axes the
# extreme points are picked by noise and the yaw is arbitrary. When eq. 4's bounding
# rectangle is this much larger than the smallest one, the minimum-area yaw is used.
EQ4_AREA_TOLERANCE = 0.10
# Extents use this percentile at each end (1 %: a 25 mm face loses < 0.5 mm).
EXTENT_PERCENTILE = 1.0
RANGE_SAMPLE = 5000
# Angular resolution of the minimum-area-rectangle scan (0.5°: < 0.2 mm at 25 mm width).
RECT_SCAN_STEP_RAD = float(np.deg2rad(0.5))
# The top of an instance is this percentile of its z values, so one flying pixel above
# the object cannot lift the grasp.
TOP_PERCENTILE = 99.0


def _check_xy(p_xy: np.ndarray) -> np.ndarray:
    return checked_points(p_xy, 2, "xy points for a yaw")


def grasp_yaw_eq4(p_xy: np.ndarray) -> float:
    """Paper eq. 4: θ = arctan((y_xmax − y_min) / (x_ymax − x_min)).

    x_min, y_min are the smallest x and y of the instance's points (base frame, seen from
    above); y_xmax is the y of the point with the largest x, and x_ymax the x of the point
    with the largest y. For a rectangle rotated by φ ∈ [0, π/2) the lowest corner is joined
    to the rightmost corner by an edge of direction φ, whose rise is y_xmax − y_min and
    whose run equals x_ymax − x_min, so θ = φ: the direction of one edge, in [0, π/2].

    Both differences are ≥ 0, so arctan2 is the same arctan with the zero run guarded:
    a zero run gives π/2 (a vertical edge), and a zero rise and run (one point) gives 0."""
    p_xy = _check_xy(p_xy)
    x, y = p_xy[:, 0], p_xy[:, 1]
    y_xmax = y[np.argmax(x)]
    x_ymax = x[np.argmax(y)]
    return float(np.arctan2(y_xmax - y.min(), x_ymax - x.min()))


def _range_along(p_xy: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Robust (low, high) ends, shape (len(yaws),) each, of the points' projections onto
    the directions `yaws`: the EXTENT_PERCENTILE-th and (100 − it)-th percentiles, so a
    few millimetres of depth noise do not widen the object. Large instances are thinned
    to RANGE_SAMPLE points first (the percentiles barely move)."""
    p_xy = p_xy[::math.ceil(len(p_xy) / RANGE_SAMPLE)]
    along = p_xy @ np.stack([np.cos(yaws), np.sin(yaws)])
    low, high = np.percentile(along, [EXTENT_PERCENTILE, 100.0 - EXTENT_PERCENTILE], axis=0)
    return low, high


def _extent(p_xy: np.ndarray, yaws: np.ndarray) -> np.ndarray:
    low, high = _range_along(p_xy, yaws)
    return high - low


def min_area_rect_yaw(p_xy: np.ndarray) -> float:
    """Edge direction in [0, π/2) of the smallest-area rectangle around the points, found
    by scanning yaws at RECT_SCAN_STEP_RAD (a rectangle repeats every π/2)."""
    p_xy = _check_xy(p_xy)
    yaws = np.arange(0.0, np.pi / 2, RECT_SCAN_STEP_RAD)
    areas = _extent(p_xy, yaws) * _extent(p_xy, yaws + np.pi / 2)
    return float(yaws[np.argmin(areas)])


def normalize_yaw(yaw_rad: float) -> float:
    """The same jaw line in (−π/2, π/2] (a parallel gripper is symmetric under +π)."""
    return float(np.pi / 2 - np.mod(np.pi / 2 - yaw_rad, np.pi))


def edge_yaw(p_xy: np.ndarray) -> float:
    """Eq. 4's edge direction, unless it is degenerate (its bounding rectangle exceeds the
    minimum-area one by EQ4_AREA_TOLERANCE, as for noisy axis-aligned rectangles); then
    the minimum-area rectangle's edge direction."""
    p_xy = _check_xy(p_xy)
    theta_eq4 = grasp_yaw_eq4(p_xy)
    theta_rect = min_area_rect_yaw(p_xy)
    yaws = np.array([theta_eq4, theta_rect])
    areas = _extent(p_xy, yaws) * _extent(p_xy, yaws + np.pi / 2)
    return theta_rect if areas[0] > (1.0 + EQ4_AREA_TOLERANCE) * areas[1] else theta_eq4


def _rot_z(yaw_rad: float) -> np.ndarray:
    cy, sy = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])


def grasp_pose(instance_points_base: np.ndarray, center_base: np.ndarray, table: TablePlane, *,
               max_opening_m: float, finger_depth_m: float, clearance_m: float = 0.003,
               width_margin_m: float = 0.01, instance_id: int = -1) -> GraspCandidate:
    """Top-down grasp of one instance (paper eq. 3 centre, eq. 4 yaw).

    Gripper: `max_opening_m` and `finger_depth_m` (pad length along tool z) of the
    parallel-jaw gripper; `clearance_m` keeps the fingertips above the table and the pad
    tops below the object top; `width_margin_m` is the room the opening must leave around
    the object for pose and depth errors. `instance_id` labels the candidate and errors.

    Yaw: eq. 4 gives one edge direction θ (see `edge_yaw`); the jaws may close along θ or
    along θ + π/2, and the direction across which the instance is narrower is taken.
    Raises NoGraspFound when even that width exceeds max_opening_m − width_margin_m.

    Position: across the jaws the TCP goes to the middle of the instance's extent, so both
    fingers reach it together; along the jaws it keeps the instance centre C_i. Height:
    z = max(top − finger_depth/2 − clearance, table + finger_depth/2 + clearance), i.e. as
    deep as the object allows while the fingertips stay `clearance_m` above the table
    (taken below the TCP; a few degrees of tilt change it by < 1 mm across the pads)."""
    p = checked_points(instance_points_base, 3, "instance points")
    c = np.asarray(center_base, dtype=float)
    if c.shape != (3,) or not np.all(np.isfinite(c)):
        raise InvalidInput(f"center_base must be a finite (3,) point, got {center_base!r}")
    if not (max_opening_m > 0 and finger_depth_m > 0 and clearance_m >= 0
            and 0 <= width_margin_m < max_opening_m):
        raise InvalidInput(f"inconsistent gripper geometry: opening {max_opening_m} m, finger "
                           f"depth {finger_depth_m} m, clearance {clearance_m} m, margin "
                           f"{width_margin_m} m")
    p_xy = _check_xy(p[:, :2])
    theta = edge_yaw(p_xy)
    closing = np.array([theta, theta + np.pi / 2])
    low, high = _range_along(p_xy, closing)
    best = int(np.argmin(high - low))
    width_m = float(high[best] - low[best])
    max_width_m = max_opening_m - width_margin_m
    if width_m > max_width_m:
        raise NoGraspFound(f"instance {instance_id} is {width_m:.3f} m across its narrowest "
                           f"side; the gripper takes {max_width_m:.3f} m", width_m,
                           max_width_m)
    u = np.array([np.cos(closing[best]), np.sin(closing[best])])  # closing direction
    v = np.array([-u[1], u[0]])  # along the jaws
    xy = u * 0.5 * (low[best] + high[best]) + v * (c[:2] @ v)
    yaw = normalize_yaw(closing[best])
    top_z_m = float(np.percentile(p[:, 2], TOP_PERCENTILE))
    half_depth = 0.5 * finger_depth_m
    z = max(top_z_m - half_depth - clearance_m,
            table.z_at(xy[0], xy[1]) + half_depth + clearance_m)
    T_base_tcp = np.eye(4)
    T_base_tcp[:3, :3] = _rot_z(yaw) @ np.diag([1.0, -1.0, -1.0])
    T_base_tcp[:3, 3] = [xy[0], xy[1], z]
    return GraspCandidate(instance_id=instance_id, T_base_tcp=T_base_tcp, yaw_rad=yaw,
                          width_m=width_m, center_base=c.copy(), top_z_m=top_z_m)
