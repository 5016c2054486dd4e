"""hal.arms.moves: a planned trajectory as controller moves (joint line, TCP line, decimated
chain), the speed percentage and the start check, on the Elite EC66 model of system 1."""

import numpy as np
import pinocchio as pin
import pytest

from cell.config import load_system
from cell.wiring import workspace_of
from hal.arms.moves import (
    JOINT_LINE_TOL_RAD, checked_line, chord_deviation, controller_moves,
    decimate, is_tcp_line, speed_percent,
)
from hal.errors import SafetyViolation
from motion.robot import RobotModel, robot_spec_from_dict
from motion.safety import SafetyLimits
from motion.trajectory import plan_joint_move, plan_linear_move
from motion.types import JointTrajectory

CFG = load_system("configs/system1.yaml")
MODEL = RobotModel(robot_spec_from_dict(CFG.robot.model_dump()))
SAFETY = SafetyLimits(MODEL, workspace_of(CFG))
LIMITS = MODEL.limits
Q0 = MODEL.spec.home_rad
DQ = np.array([0.4, -0.15, 0.2, 0.3, 0.2, 0.3])


def _trajectory(q: np.ndarray, dt_s: float = 0.01) -> JointTrajectory:
    n = len(q)
    return JointTrajectory(np.arange(n) * dt_s, q, np.zeros((n, 6)), np.zeros((n, 6)), "test")


def test_joint_space_line_is_one_joint_move_to_the_last_sample():
    traj = plan_joint_move(Q0, Q0 + DQ, LIMITS)
    (move,) = controller_moves(traj, MODEL)
    assert move.kind == "joint"
    np.testing.assert_allclose(move.q_goal_rad, Q0 + DQ)
    assert move.duration_s == pytest.approx(traj.duration_s)


def test_tcp_line_is_one_linear_move():
    T_goal = MODEL.fk(Q0).copy()
    T_goal[:3, 3] += [0.05, -0.08, 0.06]
    traj = plan_linear_move(MODEL, Q0, T_goal, LIMITS, 0.2)
    assert chord_deviation(traj.q_rad) > JOINT_LINE_TOL_RAD  # not a joint-space line
    (move,) = controller_moves(traj, MODEL)
    assert move.kind == "linear"
    np.testing.assert_allclose(move.q_goal_rad, traj.q_rad[-1])
    assert move.duration_s == pytest.approx(traj.duration_s)
    np.testing.assert_allclose(MODEL.fk(move.q_goal_rad)[:3, 3], T_goal[:3, 3], atol=1e-4)


def test_a_line_shorter_than_min_line_is_not_a_linear_move():
    T_goal = MODEL.fk(Q0).copy()
    T_goal[:3, 3] += [0.05, -0.08, 0.06]
    traj = plan_linear_move(MODEL, Q0, T_goal, LIMITS, 0.2)
    moves = controller_moves(traj, MODEL, min_line_m=0.2)  # the line is ~0.11 m
    assert {m.kind for m in moves} == {"joint"}
    np.testing.assert_allclose(moves[-1].q_goal_rad, traj.q_rad[-1])


def test_turn_about_the_tcp_counts_as_a_line_unless_a_length_is_required():
    T0 = MODEL.fk(Q0)
    turn = [T0 @ _about_z(a) for a in np.linspace(0.0, 0.5, 20)]
    assert is_tcp_line(turn)
    assert not is_tcp_line(turn, min_length_m=1e-3)
    off_line = [T.copy() for T in turn]
    off_line[10][:3, 3] += [0.0, 0.0, 2e-3]  # 2 mm off the (point) path
    assert not is_tcp_line(off_line)
    wrong_turn = list(turn)
    wrong_turn[10] = T0 @ _about_z(0.25) @ _about_x(0.05)  # 0.05 rad off the slerp
    assert not is_tcp_line(wrong_turn)


def test_bent_path_is_a_chain_through_the_corner_with_skipped_samples_near_its_chords():
    a = plan_joint_move(Q0, Q0 + DQ, LIMITS)
    b = plan_joint_move(Q0 + DQ, Q0 + DQ * [1, 1, -1, 1, -1, 1], LIMITS)
    q = np.vstack([a.q_rad, b.q_rad[1:]])
    traj = _trajectory(q)
    moves = controller_moves(traj, MODEL)
    assert [m.kind for m in moves] == ["joint", "joint"]
    # The corner: a waypoint within the tolerance of it (the next sample may still fit).
    assert np.max(np.abs(moves[0].q_goal_rad - (Q0 + DQ))) <= JOINT_LINE_TOL_RAD
    np.testing.assert_allclose(moves[1].q_goal_rad, q[-1])
    assert sum(m.duration_s for m in moves) == pytest.approx(traj.duration_s)


def test_decimation_keeps_every_skipped_sample_within_tolerance_and_chords_maximal():
    s = np.linspace(0.0, 1.0, 300)[:, None]
    q = Q0 + np.hstack([np.sin(3 * s), s**2, np.cos(2 * s) - 1, s, 0.5 * s**3, 0 * s])
    tol = 1e-3
    ends = [0] + decimate(q, tol)
    assert ends[-1] == len(q) - 1 and len(ends) > 2
    for a, b in zip(ends, ends[1:]):
        assert chord_deviation(q[a:b + 1]) <= tol
        if b + 1 < len(q):  # one more sample would break the tolerance
            assert chord_deviation(q[a:b + 2]) > tol
    chain = controller_moves(_trajectory(q), MODEL)
    assert [m.kind for m in chain] == ["joint"] * (len(ends) - 1)
    np.testing.assert_allclose([m.q_goal_rad for m in chain], q[ends[1:]])


def test_trajectory_without_motion_needs_no_move():
    assert controller_moves(plan_joint_move(Q0, Q0, LIMITS), MODEL) == []
    assert controller_moves(_trajectory(np.tile(Q0, (5, 1))), MODEL) == []


def test_chord_deviation_is_the_largest_per_joint_distance():
    q = np.zeros((3, 6))
    q[2, 0] = 1.0
    q[1] = [0.5, 0.0, 0.02, 0.0, -0.03, 0.0]
    assert chord_deviation(q) == pytest.approx(0.03)
    q[2] = 0.0  # there and back: distance from the (point) chord
    assert chord_deviation(q) == pytest.approx(0.5)


def test_speed_percent_stretches_the_full_speed_move_and_clamps():
    assert speed_percent(1.0, 4.0) == pytest.approx(25.0)
    assert speed_percent(1.0, 0.5) == 100.0  # planned faster than the controller can
    assert speed_percent(1.0, 0.5, cap=60.0) == 60.0
    assert speed_percent(1.0, 1000.0) == 1.0  # the controller's slowest
    assert speed_percent(0.0, 0.0) == 1.0
    assert speed_percent(1.0, 0.0) == 100.0


def test_checked_line_plans_the_line_and_refuses_one_leaving_the_workspace():
    T_goal = MODEL.fk(Q0).copy()
    T_goal[:3, 3] += [0.05, -0.08, 0.06]
    plan = checked_line(MODEL, SAFETY, Q0, T_goal, 0.2)
    np.testing.assert_allclose(MODEL.fk(plan.q_rad[-1])[:3, 3], T_goal[:3, 3], atol=1e-4)
    high = MODEL.fk(Q0).copy()
    high[2, 3] = SAFETY.workspace.max_m[2] + 0.05
    with pytest.raises(SafetyViolation, match="linear move refused: .*above workspace max"):
        checked_line(MODEL, SAFETY, Q0, high, 0.2)


def _about_z(angle: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = pin.exp3(np.array([0.0, 0.0, angle]))
    return T


def _about_x(angle: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = pin.exp3(np.array([angle, 0.0, 0.0]))
    return T
