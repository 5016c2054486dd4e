"""Where over the bin the held object is let go: the place pose of each cycle.

From the held object's points as seen before the grasp (so in the gripper's frame, as it
hangs in the jaws) and the bin's inner box (`place.bin_min` / `bin_max`):

    `drop spots`  the k-th object placed goes over place.xyz + DROP_SPOTS_M[k mod 5]
                  (the middle, then 35 mm off it along either diagonal), or over the
                  middle where the object would come within SPOT_WALL_MARGIN_M of a wall
                  there: no tower grows under one spot. MuJoCo, 280 mm bin: with one
                  spot, objects let go onto the pile (a mug on a soap bar, a can and a
                  box) stayed on it between the fingers or bounced off it (System I
                  scenario 3 seeds 0-4 and 160-164, scenario 5 seeds 120-124 and
                  160-164, System II scenario 3 seeds 120-124: one lost attempt each);
                  with the spots, none. (Tried with the 220 mm bin, 4 cm off the middle,
                  more objects bounced out over the nearer wall than it saved.)

    `place_yaw`   the wrist turned by 45° or 90° when the held object would come nearer
                  than MIN_WALL_MARGIN_M to the walls at place.yaw_rad: a can as long as
                  the bin is wide goes in along its diagonal (MuJoCo, System I scenario 4
                  seed 0: at place.yaw_rad it bridged the walls and rolled out)

    `release_z`   with place.rim_z_m (the bin's wall tops; unset in the shipped configs),
                  the arm comes straight down from place.xyz until the held object's
                  lowest seen point is RIM_CLEARANCE_M above the rim, lets go, and rises
                  again: an object that hangs short is let go low. In MuJoCo it kept a
                  bouncing prism and a rolling can in the bin (System I scenarios 2 and 4,
                  seed 2) but lost a mug and a bottle elsewhere (scenario 3, seeds 1 and 3)
                  and cost 15-18 % picks per hour: no gain beyond the bin's noise

    `carry_over_z` when the jaws may hold more than was seen below the grasp (the
                  instance stops HIDDEN_HANG_M or more above the table under the TCP: a
                  bottle's neck that perception cut from its body, the top object of a
                  stack), the carry keeps the TCP at the lift height until over the drop spot
                  and comes straight down there; else one joint move. Whatever was lifted
                  stood on the table, so at the lift height it hangs at least
                  motion.lift_height_m above it. In MuJoCo (System II scenario 3, seed
                  122) a bottle held by its neck swung its body into the bin's wall on
                  the descending joint move and fell out

Measured and left out: rising straight up after the jaws open until the fingertips clear
where the object's top was (a mug let go onto the pile had stayed between the fingers and
been dragged out by the next transit): with the drop spots it changed no cell (the five
cells named there read 100 / 100 % both ways) and cost 5-8 % picks per hour.
"""

from __future__ import annotations

import math

import numpy as np

MIN_WALL_MARGIN_M = 0.01
HIDDEN_HANG_M = 0.01
RIM_CLEARANCE_M = 0.03
YAW_STEPS_RAD = (0.0, math.pi / 4, -math.pi / 4, math.pi / 2)
_D = 0.035
DROP_SPOTS_M = np.array([(0.0, 0.0), (_D, _D), (-_D, -_D), (_D, -_D), (-_D, _D)])  # x, y
SPOT_WALL_MARGIN_M = 0.04  # off the middle only with this much room to every wall


def tool_down_pose(xyz: np.ndarray, yaw_rad: float) -> np.ndarray:
    """T_base_tcp with the tool z axis pointing down and jaws closing along Rz(yaw)·x."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])  # Rz(yaw)·diag(1,-1,-1)
    T[:3, 3] = xyz
    return T


def wall_margin_m(held_tcp: np.ndarray, T_place: np.ndarray, bin_min: np.ndarray,
                  bin_max: np.ndarray) -> float:
    """Smallest distance (x, y) from the held points to the bin's inner walls with the
    TCP at T_place; negative where a point lies beyond a wall."""
    xy = (held_tcp @ T_place[:3, :3].T + T_place[:3, 3])[:, :2]
    return float(min(np.min(xy - bin_min[:2]), np.min(bin_max[:2] - xy)))


def place_yaw(held_tcp: np.ndarray, xyz: np.ndarray, yaw_rad: float, bin_min: np.ndarray,
              bin_max: np.ndarray) -> tuple[float, float]:
    """(yaw, wall margin): place.yaw_rad if the object keeps MIN_WALL_MARGIN_M there, else
    the yaw step with the largest margin."""
    margins = [(wall_margin_m(held_tcp, tool_down_pose(xyz, yaw_rad + d), bin_min, bin_max),
                yaw_rad + d) for d in YAW_STEPS_RAD]
    if margins[0][0] >= MIN_WALL_MARGIN_M:
        return margins[0][1], margins[0][0]
    margin, yaw = max(margins, key=lambda m: m[0])
    return yaw, margin


def release_z(xyz_z: float, hang_m: float, rim_z_m: float | None) -> float:
    """TCP height to let go at: place.xyz's, or lower, down to the held object's lowest
    point RIM_CLEARANCE_M above the rim (`hang_m` below the TCP)."""
    if rim_z_m is None:
        return xyz_z
    return min(xyz_z, rim_z_m + max(hang_m, 0.0) + RIM_CLEARANCE_M)


def place_pose(held_base: np.ndarray, T_base_grasp: np.ndarray, xyz: np.ndarray,
               yaw_rad: float, bin_min: np.ndarray, bin_max: np.ndarray,
               rim_z_m: float | None = None, spot_index: int = 0) -> tuple[np.ndarray, float]:
    """(T_base_tcp over the bin to carry the object to, TCP height to let it go at):
    `held_base` (N, 3) the object's points seen before the grasp at T_base_grasp (empty:
    place.xyz at place.yaw_rad, let go there); `spot_index`: how many objects were placed
    before (the drop spot takes turns)."""
    xyz = np.asarray(xyz, dtype=float)
    if len(held_base) == 0:
        return tool_down_pose(xyz, yaw_rad), float(xyz[2])
    T_tcp_base = np.linalg.inv(T_base_grasp)
    held_tcp = held_base @ T_tcp_base[:3, :3].T + T_tcp_base[:3, 3]  # tool z points down
    lo, hi = np.asarray(bin_min, float), np.asarray(bin_max, float)
    offset = DROP_SPOTS_M[spot_index % len(DROP_SPOTS_M)]
    spot = xyz + [*offset, 0.0]
    yaw, margin = place_yaw(held_tcp, spot, yaw_rad, lo, hi)
    if margin < SPOT_WALL_MARGIN_M and offset.any():  # too near a wall there: the middle
        spot = xyz
        yaw, _ = place_yaw(held_tcp, spot, yaw_rad, lo, hi)
    return tool_down_pose(spot, yaw), release_z(float(spot[2]), float(held_tcp[:, 2].max()), rim_z_m)


def may_hold_unseen(held_height_m: np.ndarray) -> bool:
    """The held instance's seen points (their heights above the table) stop HIDDEN_HANG_M
    or more short of the table (2nd percentile): more of it, or what it stands on, may
    hang below them in the jaws, down to the table."""
    return len(held_height_m) > 0 and float(np.percentile(held_height_m, 2.0)) >= HIDDEN_HANG_M


def carry_over_z(held_height_m: np.ndarray, lift_z_m: float, place_z_m: float) -> float | None:
    """TCP height to carry at before coming straight down to place.xyz: the lift height
    when the jaws may hold more than was seen (`may_hold_unseen`) and the lift height is
    above place.xyz; else None (one joint move to place.xyz)."""
    return lift_z_m if may_hold_unseen(held_height_m) and lift_z_m > place_z_m else None

