"""The arm twin: plays trajectories on the simulated clock, stop/e-stop/fault/timeout paths,
and the base-class safety refusal."""

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from hal import registry
from hal.base import ArmState
from hal.errors import DeviceFault, DeviceTimeout, NotConnected, SafetyViolation
from motion.ik import solve_ik
from motion.robot import RobotModel, robot_spec_from_dict
from motion.safety import SafetyLimits
from motion.trajectory import plan_joint_move
from motion.types import WorkspaceBox
from simulators.arm_twin import SimArm
from simulators.context import SimContext
from simulators.world import World

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
MODEL = RobotModel(robot_spec_from_dict(yaml.safe_load(
    (CONFIGS / "robots" / "elite_ec66.yaml").read_text())))
BOX = WorkspaceBox(np.array([0.15, -0.60, -0.01]), np.array([0.75, 0.40, 0.55]))


def make_arm(speed_factor=float("inf")) -> SimArm:
    sim = SimContext(world=World(table_normal=np.array([0.0, 0.0, 1.0]),
                                 table_point=np.zeros(3)), speed_factor=speed_factor)
    arm = SimArm(model=MODEL, safety=SafetyLimits(MODEL, BOX), options={"host": "x"}, sim=sim)
    arm.connect()
    return arm


def move_from(arm, dq=0.6, label="move"):
    q0 = arm.get_joint_positions()
    return plan_joint_move(q0, q0 + np.array([dq, -dq / 2, dq / 2, dq, dq, dq]), MODEL.limits,
                           label=label)


def run_in_thread(arm, traj, timeout_s=30.0):
    """Start execute() on another thread; returns (thread, box with 'result' or 'error')."""
    out = {}

    def target():
        try:
            out["result"] = arm.execute(traj, timeout_s=timeout_s)
        except Exception as exc:  # handed to the test thread
            out["error"] = exc

    th = threading.Thread(target=target)
    th.start()
    deadline = time.monotonic() + 5.0
    while arm.get_status().state != ArmState.MOVING and time.monotonic() < deadline:
        time.sleep(0.002)
    return th, out


def test_registered_as_the_sim_arm_driver():
    assert registry.driver_class("arm", "sim") is SimArm


def test_starts_at_home_and_publishes_the_tcp_on_connect():
    arm = make_arm()
    np.testing.assert_array_equal(arm.get_joint_positions(), MODEL.home_rad)
    np.testing.assert_allclose(arm.sim.T_base_tcp, MODEL.fk(MODEL.home_rad))
    np.testing.assert_allclose(arm.get_tcp_pose(), MODEL.fk(MODEL.home_rad))


def test_execute_requires_connect():
    arm = make_arm()
    arm.close()
    with pytest.raises(NotConnected):
        arm.execute(move_from(arm), timeout_s=5.0)


def test_execute_plays_the_trajectory_on_the_simulated_clock():
    arm = make_arm()
    traj = move_from(arm)
    result = arm.execute(traj, timeout_s=5.0)
    assert result.completed and result.duration_s == pytest.approx(traj.duration_s)
    assert arm.sim.sim_time_s == pytest.approx(traj.duration_s)
    np.testing.assert_array_equal(arm.get_joint_positions(), traj.q_rad[-1])
    np.testing.assert_allclose(arm.sim.T_base_tcp, MODEL.fk(traj.q_rad[-1]))
    status = arm.get_status()
    assert status.state == ArmState.IDLE
    np.testing.assert_array_equal(status.joint_velocity_rad_s, np.zeros(6))


def test_wall_time_follows_the_speed_factor_and_velocity_shows_while_moving():
    arm = make_arm(speed_factor=4.0)
    traj = move_from(arm)  # ~1 s of simulated time
    t0 = time.monotonic()
    th, out = run_in_thread(arm, traj)
    time.sleep(0.1)
    moving = arm.get_status()
    th.join()
    wall = time.monotonic() - t0
    assert moving.state == ArmState.MOVING
    assert np.max(np.abs(moving.joint_velocity_rad_s)) > 0.1
    assert out["result"].completed
    assert traj.duration_s / 4.0 * 0.9 < wall < traj.duration_s / 4.0 + 0.5


def test_stop_from_another_thread_halts_within_a_step():
    arm = make_arm(speed_factor=1.0)
    traj = move_from(arm)
    th, out = run_in_thread(arm, traj)
    time.sleep(0.2)
    t_stop, sim_at_stop = time.monotonic(), arm.sim.sim_time_s
    arm.stop()
    th.join(timeout=2.0)
    assert time.monotonic() - t_stop < 0.1  # the wait between samples is cut short
    result = out["result"]
    assert not result.completed and 0.1 < result.duration_s < traj.duration_s
    assert arm.sim.sim_time_s - sim_at_stop <= 0.008 + 1e-9  # at most the step under way
    assert arm.sim.sim_time_s == pytest.approx(result.duration_s)
    status = arm.get_status()
    assert status.state == ArmState.STOPPED
    np.testing.assert_array_equal(status.joint_velocity_rad_s, np.zeros(6))
    q = arm.get_joint_positions()
    i = int(np.argmin(np.abs(traj.t_s - result.duration_s)))
    np.testing.assert_array_equal(q, traj.q_rad[i])
    # STOPPED is healthy: the rest of the way can be planned and run from here.
    arm.sim.speed_factor = float("inf")
    assert arm.execute(plan_joint_move(q, traj.q_rad[-1], MODEL.limits), timeout_s=30.0).completed


def test_emergency_stop_latches_until_clear_fault():
    arm = make_arm(speed_factor=1.0)
    th, out = run_in_thread(arm, move_from(arm))
    time.sleep(0.1)
    arm.emergency_stop()
    th.join(timeout=2.0)
    assert isinstance(out["error"], DeviceFault) and "emergency stop" in str(out["error"])
    assert arm.get_status().state == ArmState.ESTOP
    q = arm.get_joint_positions()
    with pytest.raises(DeviceFault, match="emergency stop is latched"):
        arm.execute(move_from(arm), timeout_s=5.0)
    np.testing.assert_array_equal(arm.get_joint_positions(), q)
    arm.clear_fault()
    assert arm.get_status().state == ArmState.IDLE
    arm.sim.speed_factor = float("inf")
    assert arm.execute(move_from(arm, 0.1), timeout_s=5.0).completed


def test_injected_fault_stops_a_move_with_its_code():
    arm = make_arm(speed_factor=1.0)
    th, out = run_in_thread(arm, move_from(arm))
    time.sleep(0.1)
    arm.inject_fault(1042, "joint 2 overcurrent")
    th.join(timeout=2.0)
    err = out["error"]
    assert isinstance(err, DeviceFault) and err.code == 1042 and "overcurrent" in str(err)
    status = arm.get_status()
    assert (status.state, status.error_code, status.message) == (
        ArmState.FAULT, 1042, "joint 2 overcurrent")
    with pytest.raises(DeviceFault, match="faulted"):
        arm.execute(move_from(arm), timeout_s=5.0)
    arm.clear_fault()
    assert arm.get_status().state == ArmState.IDLE and arm.get_status().error_code is None


def test_a_persistent_fault_survives_clear_fault():
    arm = make_arm()
    arm.inject_fault(7, "encoder lost", persistent=True)
    with pytest.raises(DeviceFault, match="persists"):
        arm.clear_fault()
    assert arm.get_status().state == ArmState.FAULT


def test_timeout_on_wall_time():
    arm = make_arm(speed_factor=1.0)
    traj = move_from(arm)
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="did not finish within 0.10 s"):
        arm.execute(traj, timeout_s=0.1)
    assert time.monotonic() - t0 < 0.5
    assert arm.get_status().state == ArmState.STOPPED
    assert 0.0 < arm.sim.sim_time_s <= 0.1 + 0.008  # the clock stopped with the arm


def test_target_outside_the_workspace_is_refused_and_nothing_moves():
    arm = make_arm()
    q0, T0, t0 = arm.get_joint_positions(), arm.sim.T_base_tcp.copy(), arm.sim.sim_time_s
    T_below = arm.get_tcp_pose()
    T_below[:3, 3] = [0.45, 0.0, -0.05]  # under the table
    q_bad = solve_ik(MODEL, T_below, q0)
    with pytest.raises(SafetyViolation, match="below workspace min"):
        arm.execute(plan_joint_move(q0, q_bad, MODEL.limits, label="dive"), timeout_s=5.0)
    np.testing.assert_array_equal(arm.get_joint_positions(), q0)
    np.testing.assert_array_equal(arm.sim.T_base_tcp, T0)
    assert arm.sim.sim_time_s == t0
    assert arm.get_status().state == ArmState.IDLE


def test_trajectory_that_does_not_start_at_the_arm_is_refused():
    arm = make_arm()
    q0 = arm.get_joint_positions()
    traj = plan_joint_move(q0 + 0.05, q0, MODEL.limits, label="elsewhere")
    with pytest.raises(SafetyViolation, match="starts 0.0500 rad away"):
        arm.execute(traj, timeout_s=5.0)
    np.testing.assert_array_equal(arm.get_joint_positions(), q0)


def test_move_linear_reaches_the_goal_along_a_straight_line():
    arm = make_arm()
    T_start = arm.get_tcp_pose()
    T_goal = T_start.copy()
    T_goal[:3, 3] += [0.10, 0.05, -0.15]
    result = arm.move_linear(T_goal, speed_m_s=0.2, timeout_s=10.0)
    assert result.completed and arm.sim.sim_time_s == pytest.approx(result.duration_s)
    assert np.linalg.norm(arm.get_tcp_pose()[:3, 3] - T_goal[:3, 3]) < 1e-4


def test_move_linear_outside_the_workspace_is_refused_and_nothing_moves():
    arm = make_arm()
    q0, t0 = arm.get_joint_positions(), arm.sim.sim_time_s
    T_goal = arm.get_tcp_pose()
    T_goal[2, 3] = -0.05  # below the box floor (-0.01 m)
    with pytest.raises(SafetyViolation, match="below workspace min"):
        arm.move_linear(T_goal, speed_m_s=0.2, timeout_s=10.0)
    assert np.array_equal(arm.get_joint_positions(), q0) and arm.sim.sim_time_s == t0
