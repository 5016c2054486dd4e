"""Where over the bin the held object is let go: the place pose of each cycle.

Two small stages, from the held object's points as seen before the grasp (so in the
gripper's frame, as it hangs in the jaws) and the bin's inner box (`place.bin_min` /
`bin_max`):

    `drop_spot`   spots on a square of ±place.spread_m around place.xyz, in turn, so that
                  the objects do not pile up under one spot (a pile under the TCP reached
                  the wall tops in MuJoCo, and the next object bounced out over them)
    `place_yaw`   the wrist turned by 45° or 90° when the held object would come nearer
                  than MIN_WALL_MARGIN_M to the walls at place.yaw_rad: a can longer than
                  the bin is wide goes in along its diagonal (MuJoCo scenario 4: it bridged
                  the walls and rolled off)

A spot the object does not fit at at any yaw falls back to place.xyz itself.
"""

from __future__ import annotations

import math

import numpy as np

MIN_WALL_MARGIN_M = 0.01
YAW_STEPS_RAD = (0.0, math.pi / 4, -math.pi / 4, math.pi / 2)
SPOTS = ((1, 1), (-1, -1), (1, -1), (-1, 1))  # alternate corners: consecutive drops apart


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


def drop_spot(xyz: np.ndarray, spread_m: float, n_placed: int) -> np.ndarray:
    sx, sy = SPOTS[n_placed % len(SPOTS)]
    return np.asarray(xyz, dtype=float) + spread_m * np.array([sx, sy, 0.0])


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


def place_pose(held_base: np.ndarray, T_base_grasp: np.ndarray, xyz: np.ndarray,
               yaw_rad: float, bin_min: np.ndarray, bin_max: np.ndarray, spread_m: float,
               n_placed: int) -> np.ndarray:
    """T_base_tcp to let go at: `held_base` (N, 3) the object's points seen before the
    grasp at T_base_grasp (empty: place.xyz, place.yaw_rad)."""
    bin_min, bin_max = np.asarray(bin_min, float), np.asarray(bin_max, float)
    if len(held_base) == 0:
        return tool_down_pose(np.asarray(xyz, float), yaw_rad)
    T_tcp_base = np.linalg.inv(T_base_grasp)
    held_tcp = held_base @ T_tcp_base[:3, :3].T + T_tcp_base[:3, 3]
    spot = drop_spot(xyz, spread_m, n_placed)
    yaw, margin = place_yaw(held_tcp, spot, yaw_rad, bin_min, bin_max)
    if margin < MIN_WALL_MARGIN_M and spread_m > 0:
        centre_yaw, centre_margin = place_yaw(held_tcp, np.asarray(xyz, float), yaw_rad,
                                              bin_min, bin_max)
        if centre_margin > margin:
            return tool_down_pose(np.asarray(xyz, float), centre_yaw)
    return tool_down_pose(spot, yaw)
