"""Where the held object is let go (cell.place): the wrist turned for an object that would
not fit the bin at the configured yaw."""

import math

import numpy as np
import pytest

from cell.place import (DROP_SPOTS_M, HIDDEN_HANG_M, MIN_WALL_MARGIN_M, SPOT_WALL_MARGIN_M, RIM_CLEARANCE_M, carry_over_z,
                        may_hold_unseen, place_pose, tool_down_pose, wall_margin_m)

XYZ = np.array([0.25, -0.42, 0.18])
BIN_MIN, BIN_MAX = np.array([0.145, -0.525, -0.05]), np.array([0.355, -0.315, 0.30])  # 210 mm


def held_bar(length_m: float, width_m: float, yaw: float = 0.3) -> tuple[np.ndarray, np.ndarray]:
    """Points of a bar lying on the table, grasped across its width at its middle
    (its length along the jaws), and that grasp's pose."""
    T_grasp = tool_down_pose(np.array([0.5, 0.1, 0.03]), yaw)
    u, v = np.meshgrid(np.linspace(-width_m / 2, width_m / 2, 5),
                       np.linspace(-length_m / 2, length_m / 2, 21))
    local = np.column_stack([u.ravel(), v.ravel(), np.zeros(u.size)])  # tool x across, y along
    return local @ T_grasp[:3, :3].T + T_grasp[:3, 3], T_grasp


def test_an_object_longer_than_the_bin_is_wide_goes_in_along_a_diagonal():
    """A 200 mm can held across its middle: along the bin's side it would stand within
    5 mm of both walls (it bridged them and rolled off in MuJoCo); turned 45°, it fits."""
    held, T_grasp = held_bar(0.20, 0.05)
    straight = tool_down_pose(XYZ, 0.0)
    T_tcp_base = np.linalg.inv(T_grasp)
    held_tcp = held @ T_tcp_base[:3, :3].T + T_tcp_base[:3, 3]
    assert wall_margin_m(held_tcp, straight, BIN_MIN, BIN_MAX) < MIN_WALL_MARGIN_M
    T, _ = place_pose(held, T_grasp, XYZ, 0.0, BIN_MIN, BIN_MAX)
    yaw = math.atan2(T[1, 0], T[0, 0])
    assert abs(abs(yaw) - math.pi / 4) < 1e-9
    np.testing.assert_allclose(T[:3, 3], XYZ)
    assert wall_margin_m(held_tcp, T, BIN_MIN, BIN_MAX) > 0.0


def test_an_object_that_fits_keeps_the_configured_yaw():
    held, T_grasp = held_bar(0.08, 0.06)
    np.testing.assert_allclose(place_pose(held, T_grasp, XYZ, 0.2, BIN_MIN, BIN_MAX)[0],
                               tool_down_pose(XYZ, 0.2))
    T, z = place_pose(np.zeros((0, 3)), T_grasp, XYZ, 0.2, BIN_MIN, BIN_MAX, rim_z_m=0.06)
    np.testing.assert_allclose(T, tool_down_pose(XYZ, 0.2))  # nothing seen of it: as configured
    assert z == XYZ[2]


def test_an_object_that_hangs_short_is_let_go_just_above_the_rim():
    held, T_grasp = held_bar(0.05, 0.025)  # points at the TCP's height: it hangs 0 below it
    T, z = place_pose(held, T_grasp, XYZ, 0.0, BIN_MIN, BIN_MAX, rim_z_m=0.06)
    assert T[2, 3] == XYZ[2] and z == pytest.approx(0.06 + RIM_CLEARANCE_M)  # carried high
    tall = held.copy()
    tall[:, 2] -= 0.15  # its lowest points 15 cm below the TCP: already high enough at xyz
    assert place_pose(tall, T_grasp, XYZ, 0.0, BIN_MIN, BIN_MAX, rim_z_m=0.06)[1] == XYZ[2]
    assert place_pose(held, T_grasp, XYZ, 0.0, BIN_MIN, BIN_MAX)[1] == XYZ[2]  # no rim given


def test_a_held_instance_that_stops_short_of_the_table_is_carried_at_the_lift_height():
    """A bottle's neck cut from its body: its seen points end 12 cm above the table, so the
    body may hang below them; the carry stays at the lift height (0.32 m) and comes down
    over the bin. An instance seen down to the table goes in one move."""
    neck = np.linspace(0.12, 0.17, 20)  # heights above the table
    assert may_hold_unseen(neck)
    assert carry_over_z(neck, lift_z_m=0.32, place_z_m=XYZ[2]) == 0.32
    assert carry_over_z(neck, lift_z_m=0.15, place_z_m=XYZ[2]) is None  # lifted below xyz
    stray = np.concatenate([np.linspace(0.12, 0.17, 100), [0.0]])  # one mixed-depth point
    assert may_hold_unseen(stray)
    assert not may_hold_unseen(np.linspace(0.0, 0.17, 60))
    assert carry_over_z(np.linspace(0.0, 0.17, 60), 0.32, XYZ[2]) is None
    assert not may_hold_unseen(np.linspace(HIDDEN_HANG_M - 1e-3, 0.05, 40))
    assert not may_hold_unseen(np.zeros(0))  # nothing seen of it: as configured


def test_successive_objects_are_let_go_at_spots_taking_turns_unless_a_wall_is_near():
    """The twins' 270 mm bin: five 50 mm blocks in a row go to five spots (the middle and
    35 mm off it along both diagonals), so no tower grows under one spot; a 200 mm can
    would come within SPOT_WALL_MARGIN_M of a wall off the middle, and goes to the middle."""
    lo, hi = np.array([0.115, -0.555, -0.05]), np.array([0.385, -0.285, 0.30])
    held, T_grasp = held_bar(0.05, 0.05)
    spots = [place_pose(held, T_grasp, XYZ, 0.0, lo, hi, spot_index=k)[0][:3, 3]
             for k in range(len(DROP_SPOTS_M) + 1)]
    assert len({tuple(np.round(p[:2], 6)) for p in spots}) == len(DROP_SPOTS_M)
    np.testing.assert_allclose(spots[-1], spots[0])  # round again
    np.testing.assert_allclose(np.array(spots[:-1])[:, :2] - XYZ[:2], DROP_SPOTS_M, atol=1e-12)
    assert all(p[2] == XYZ[2] for p in spots)
    can, T_can = held_bar(0.20, 0.066)
    for k in range(1, len(DROP_SPOTS_M)):
        T, _ = place_pose(can, T_can, XYZ, 0.0, lo, hi, spot_index=k)
        np.testing.assert_allclose(T[:3, 3], XYZ)
        T_can_tcp = np.linalg.inv(T_can)
        held_tcp = can @ T_can_tcp[:3, :3].T + T_can_tcp[:3, 3]
        assert wall_margin_m(held_tcp, T, lo, hi) >= MIN_WALL_MARGIN_M
    assert SPOT_WALL_MARGIN_M > MIN_WALL_MARGIN_M
