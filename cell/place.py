"""Where over the bin the held object is let go: the place pose of each cycle.

From the held object's points as seen before the grasp (so in the gripper's frame, as it
hangs in the jaws) and the bin's inner box (`place.bin_min` / `bin_max`):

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

Measured and left out: drop spots taking turns 4 cm off the middle (so that no pile grows
under one spot) let more objects bounce out over the nearer wall than it saved (MuJoCo,
nine episodes that had lost an object: 4 of them lost one more, 1 recovered).
"""

from __future__ import annotations

import math

import numpy as np

MIN_WALL_MARGIN_M = 0.01
RIM_CLEARANCE_M = 0.03
YAW_STEPS_RAD = (0.0, math.pi / 4, -math.pi / 4, math.pi / 2)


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
               rim_z_m: float | None = None) -> tuple[np.ndarray, float]:
    """(T_base_tcp over place.xyz to carry the object to, TCP height to let it go at):
    `held_base` (N, 3) the object's points seen before the grasp at T_base_grasp (empty:
    place.xyz at place.yaw_rad, let go there)."""
    xyz = np.asarray(xyz, dtype=float)
    if len(held_base) == 0:
        return tool_down_pose(xyz, yaw_rad), float(xyz[2])
    T_tcp_base = np.linalg.inv(T_base_grasp)
    held_tcp = held_base @ T_tcp_base[:3, :3].T + T_tcp_base[:3, 3]  # tool z points down
    yaw, _ = place_yaw(held_tcp, xyz, yaw_rad, np.asarray(bin_min, float), np.asarray(bin_max, float))
    return tool_down_pose(xyz, yaw), release_z(float(xyz[2]), float(held_tcp[:, 2].max()), rim_z_m)
