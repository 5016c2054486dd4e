"""The Elite EC driver against the protocol-level emulator on loopback: moves, refusals,
dropped links, garbage, e-stop / alarm / collision, stop from another thread, tool I/O."""

import socket
import threading
import time

import numpy as np
import pytest

from cell.config import load_system
from cell.wiring import workspace_of
from hal import registry
from hal.arms.elite import EliteArm
from hal.arms.elite_protocol import RobotMode
from hal.base import ArmState
from hal.errors import (
    ConnectionLost, DeviceFault, DeviceTimeout, NotConnected, ProtocolError, SafetyViolation,
)
from motion.robot import RobotModel, robot_spec_from_dict
from motion.safety import SafetyLimits
from motion.trajectory import plan_joint_move, plan_linear_move
from motion.types import JointTrajectory
from simulators.arm_twin import SimArm
from simulators.context import SimContext
from simulators.emulators.elite import EliteEmulator
from simulators.scenarios import make_world

CFG = load_system("configs/system1.yaml")
MODEL = RobotModel(robot_spec_from_dict(CFG.robot.model_dump()))
SAFETY = SafetyLimits(MODEL, workspace_of(CFG))
MOVES = {"moveByJoint", "moveByLine"}
DQ = np.array([0.4, -0.15, 0.2, 0.3, 0.2, 0.3])


@pytest.fixture
def emu():
    twin = SimArm(MODEL, SAFETY, {}, SimContext(world=make_world(1, 0), speed_factor=50.0))
    with EliteEmulator(twin, port=0, monitor_port=0) as e:
        yield e


def make_arm(emu, **options) -> EliteArm:
    return EliteArm(MODEL, SAFETY, {"port": emu.port, "monitor_port": emu.monitor_port,
                                    **options}, None)


@pytest.fixture
def arm(emu):
    a = make_arm(emu)
    a.connect(3.0)
    yield a
    a.close()


def joint_move(arm, dq=DQ, label="move"):
    q0 = arm.get_joint_positions()
    return plan_joint_move(q0, q0 + dq, MODEL.limits, label=label)


def slow(emu, speed_factor=2.0):
    """Slow the twin so a move lasts long enough (wall time) to be interrupted."""
    emu.arm.sim.speed_factor = speed_factor


def run_in_thread(arm, emu, traj, timeout_s=10.0):
    out = {}

    def target():
        try:
            out["result"] = arm.execute(traj, timeout_s=timeout_s)
        except Exception as exc:  # handed to the test thread
            out["error"] = exc
        out["t"] = time.monotonic()

    th = threading.Thread(target=target)
    th.start()
    deadline = time.monotonic() + 3.0
    while emu.arm.get_status().state != ArmState.MOVING and time.monotonic() < deadline:
        time.sleep(0.002)
    assert emu.arm.get_status().state == ArmState.MOVING
    return th, out


def moves_sent(emu):
    return [m for m in emu.methods_received() if m in MOVES]


# ------------------------------------------------------------ normal operation
def test_registry_resolves_the_elite_driver():
    assert registry.driver_class("arm", "elite") is EliteArm


def test_connect_brings_the_servo_up_and_reads_the_twin(emu, arm):
    assert arm.get_status().state == ArmState.IDLE
    assert {"getRobotMode", "syncMotorStatus", "set_servo_status"} <= set(emu.methods_received())
    np.testing.assert_allclose(arm.get_joint_positions(), MODEL.home_rad, atol=1e-9)
    np.testing.assert_allclose(arm.get_tcp_pose(), MODEL.fk(MODEL.home_rad), atol=1e-9)


def test_joint_move_is_one_controller_move_that_reaches_the_target(emu, arm):
    traj = joint_move(arm)
    result = arm.execute(traj, timeout_s=10.0)
    assert result.completed
    # Speed% reproduces the planned duration; the duration is the controller's clock.
    assert result.duration_s == pytest.approx(traj.duration_s, abs=0.02)
    assert moves_sent(emu) == ["moveByJoint"]
    np.testing.assert_allclose(emu.arm.get_joint_positions(), traj.q_rad[-1], atol=1e-6)
    np.testing.assert_allclose(arm.get_joint_positions(), traj.q_rad[-1], atol=1e-6)
    assert arm.get_status().state == ArmState.IDLE


def test_slower_plan_sends_a_lower_speed_percent(emu, arm):
    q0 = arm.get_joint_positions()
    half = MODEL.limits
    half = type(half)(half.lower_rad, half.upper_rad, half.velocity_rad_s * 0.5,
                      half.acceleration_rad_s2 * 0.25, half.jerk_rad_s3 * 0.125)
    traj = plan_joint_move(q0, q0 + DQ, half)
    assert arm.execute(traj, timeout_s=10.0).completed
    (req,) = [r for r in emu.received if r.method == "moveByJoint"]
    assert req.params["speed"] == pytest.approx(50.0, abs=1.0)
    assert len(req.params["targetPos"]) == 8
    np.testing.assert_allclose(req.params["targetPos"][:6], np.degrees(traj.q_rad[-1]))


def test_speed_percent_option_caps_the_speed(emu):
    arm = make_arm(emu, speed_percent=30)
    arm.connect(3.0)
    assert arm.execute(joint_move(arm), timeout_s=10.0).completed
    (req,) = [r for r in emu.received if r.method == "moveByJoint"]
    assert req.params["speed"] == pytest.approx(30.0)
    arm.close()


def test_linear_trajectory_becomes_one_move_by_line(emu, arm):
    T_goal = arm.get_tcp_pose()
    T_goal[:3, 3] += [0.05, 0.03, -0.04]
    traj = plan_linear_move(MODEL, arm.get_joint_positions(), T_goal, MODEL.limits, 0.25)
    result = arm.execute(traj, timeout_s=10.0)
    assert result.completed
    assert result.duration_s == pytest.approx(traj.duration_s, rel=0.1)
    assert moves_sent(emu) == ["moveByLine"]
    np.testing.assert_allclose(emu.arm.get_tcp_pose(), T_goal, atol=1e-5)


def test_move_linear_uses_the_controllers_ik_and_reaches_the_pose(emu, arm):
    T_goal = arm.get_tcp_pose()
    T_goal[:3, 3] += [0.0, 0.05, -0.06]
    assert arm.move_linear(T_goal, 0.2, timeout_s=10.0).completed
    assert emu.methods_received()[-2:] == ["inverseKinematic", "moveByLine"]
    req = emu.received[-1]
    assert req.params["speed"] == pytest.approx(200.0) and req.params["speed_type"] == 0
    np.testing.assert_allclose(emu.arm.get_tcp_pose(), T_goal, atol=1e-5)


def test_a_curved_joint_path_is_a_chain_of_joint_moves(emu, arm):
    q0 = arm.get_joint_positions()
    a = plan_joint_move(q0, q0 + np.array([0.3, 0, 0, 0, 0, 0]), MODEL.limits)
    b = plan_joint_move(a.q_rad[-1], a.q_rad[-1] + np.array([0, 0, 0.3, 0, 0, 0.3]),
                        MODEL.limits)
    traj = JointTrajectory(
        t_s=np.concatenate([a.t_s, a.t_s[-1] + b.t_s[1:]]),
        q_rad=np.vstack([a.q_rad, b.q_rad[1:]]), qd_rad_s=np.vstack([a.qd_rad_s, b.qd_rad_s[1:]]),
        qdd_rad_s2=np.vstack([a.qdd_rad_s2, b.qdd_rad_s2[1:]]), label="corner")
    assert arm.execute(traj, timeout_s=10.0).completed
    targets = [r.params["targetPos"][:6] for r in emu.received if r.method == "moveByJoint"]
    assert len(targets) == 2  # the corner (cut by at most the chord tolerance), then the end
    np.testing.assert_allclose(np.radians(targets[0]), a.q_rad[-1], atol=1e-3)
    np.testing.assert_allclose(emu.arm.get_joint_positions(), b.q_rad[-1], atol=1e-6)


def test_joint_velocity_is_reported_mid_move(emu, arm):
    slow(emu)
    th, out = run_in_thread(arm, emu, joint_move(arm))
    time.sleep(0.1)
    status = arm.get_status()
    th.join()
    assert status.state == ArmState.MOVING
    assert np.max(np.abs(status.joint_velocity_rad_s)) > 0.05
    assert out["result"].completed


# ------------------------------------------------------------ refusals: nothing sent
def test_out_of_limit_trajectory_is_refused_before_anything_is_sent(emu, arm):
    traj = joint_move(arm)
    traj.q_rad[len(traj.q_rad) // 2, 2] = 3.0  # joint 3 limit is ±2.79 rad
    with pytest.raises(SafetyViolation, match="joint 3"):
        arm.execute(traj, timeout_s=5.0)
    assert moves_sent(emu) == []


def test_trajectory_not_starting_at_the_measured_position_is_refused(emu, arm):
    q0 = arm.get_joint_positions() + 0.01
    with pytest.raises(SafetyViolation, match="measured joint positions"):
        arm.execute(plan_joint_move(q0, q0 + DQ, MODEL.limits), timeout_s=5.0)
    assert moves_sent(emu) == []


def test_linear_goal_outside_the_workspace_is_refused_before_ik(emu, arm):
    T_goal = arm.get_tcp_pose()
    T_goal[2, 3] = 0.9  # above the box
    with pytest.raises(SafetyViolation, match="above workspace max"):
        arm.move_linear(T_goal, 0.2, timeout_s=5.0)
    assert "inverseKinematic" not in emu.methods_received() and moves_sent(emu) == []


def test_unreachable_linear_goal_is_refused_by_the_drivers_own_check(emu, arm):
    T_goal = arm.get_tcp_pose()
    T_goal[:3, 3] = [0.74, 0.39, 0.54]  # in the box, beyond the EC66's reach from here
    with pytest.raises(SafetyViolation, match="linear move refused"):
        arm.move_linear(T_goal, 0.2, timeout_s=5.0)
    assert moves_sent(emu) == []


# ------------------------------------------------------------ links
def test_connect_to_nothing_times_out_naming_host_and_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # bound, not listening: connections are refused
        arm = EliteArm(MODEL, SAFETY, {"port": port, "monitor_port": port}, None)
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match=f"127.0.0.1:{port}"):
            arm.connect(0.5)
        assert time.monotonic() - t0 < 1.5
    with pytest.raises(NotConnected):
        arm.get_joint_positions()


def test_controller_not_in_remote_mode_is_refused_at_connect(emu):
    emu.mode = RobotMode.TECH
    arm = make_arm(emu)
    with pytest.raises(DeviceFault, match="REMOTE") as exc:
        arm.connect(3.0)
    assert exc.value.code == int(RobotMode.TECH)
    assert not arm.is_connected
    assert not [t for t in threading.enumerate() if t.name.startswith("elite-monitor")]


def test_controller_tool_other_than_the_models_tcp_is_refused_at_connect(emu):
    d = CFG.robot.model_dump()
    d["kinematics"]["tcp"]["xyz"] = [0.0, 0.0, 0.10]  # 60 mm shorter than the controller's
    d["geometry"]["tool"]["length_m"] = 0.06  # its gripper body ends before that TCP
    other = RobotModel(robot_spec_from_dict(d))
    arm = EliteArm(other, SafetyLimits(other, workspace_of(CFG)),
                   {"port": emu.port, "monitor_port": emu.monitor_port}, None)
    with pytest.raises(DeviceFault, match="active tool"):
        arm.connect(3.0)


def test_dropped_connection_mid_move_raises_in_time_and_needs_clear(emu, arm):
    slow(emu)
    emu.drop_connections(after_s=0.1)
    traj = joint_move(arm)
    t0 = time.monotonic()
    with pytest.raises((ConnectionLost, DeviceTimeout)):
        arm.execute(traj, timeout_s=2.0)
    assert time.monotonic() - t0 < 2.0
    assert arm.get_status().state == ArmState.FAULT
    with pytest.raises(DeviceFault, match="clear_fault"):  # no resume without a reset
        arm.execute(joint_move(arm), timeout_s=5.0)
    assert emu.methods_received()[-1] == "stop"  # sent on a fresh link after losing track
    arm.clear_fault()
    assert arm.get_status().state == ArmState.IDLE
    slow(emu, 50.0)
    traj = joint_move(arm, dq=-DQ / 2)
    assert arm.execute(traj, timeout_s=10.0).completed
    np.testing.assert_allclose(emu.arm.get_joint_positions(), traj.q_rad[-1], atol=1e-6)


def test_garbage_reply_is_a_protocol_error_and_the_driver_recovers(emu, arm):
    emu.send_garbage(1, packets=False)
    with pytest.raises(ProtocolError, match="setOutput: reply is not"):
        arm.set_tool_output(0, True)
    arm.set_tool_output(0, True)  # reconnected
    assert emu.output(0)


def test_garbage_monitor_packet_while_idle_is_survived(emu, arm):
    emu.send_garbage(1, replies=False)
    time.sleep(0.05)  # a few monitor periods: the garbled packet has gone out
    np.testing.assert_allclose(arm.get_joint_positions(), MODEL.home_rad, atol=1e-9)
    traj = joint_move(arm)
    assert arm.execute(traj, timeout_s=10.0).completed
    np.testing.assert_allclose(emu.arm.get_joint_positions(), traj.q_rad[-1], atol=1e-6)


def test_garbage_on_the_monitor_mid_move_faults_until_cleared(emu, arm):
    slow(emu)
    th, out = run_in_thread(arm, emu, joint_move(arm))
    emu.send_garbage(1, replies=False)
    th.join()
    assert isinstance(out["error"], ProtocolError)
    assert "lost sync" in str(out["error"])
    assert arm.get_status().state == ArmState.FAULT
    arm.clear_fault()
    assert arm.get_status().state == ArmState.IDLE


def test_slow_reply_times_out_and_later_calls_work(emu, arm):
    emu.reply_delay_s = 0.5
    t0 = time.monotonic()
    with pytest.raises(DeviceTimeout, match="getInput"):
        arm.get_tool_input(0, timeout_s=0.2)
    assert time.monotonic() - t0 < 0.5
    emu.reply_delay_s = 0.0
    emu.set_input(1, True)
    assert arm.get_tool_input(1) is True
    assert arm.get_tool_input(0) is False


def test_move_timeout_stops_the_arm(emu, arm):
    slow(emu, 1.0)
    with pytest.raises(DeviceTimeout, match="did not finish"):
        arm.execute(joint_move(arm), timeout_s=0.2)
    assert emu.methods_received()[-1] == "stop"
    assert arm.get_status().state == ArmState.STOPPED


# ------------------------------------------------------------ faults
def test_estop_mid_move_is_a_fault_latched_until_released_and_cleared(emu, arm):
    slow(emu)
    th, out = run_in_thread(arm, emu, joint_move(arm))
    emu.press_estop()
    th.join()
    assert isinstance(out["error"], DeviceFault) and out["error"].code == 2
    status = arm.get_status()
    assert status.state == ArmState.ESTOP and status.error_code == 2
    with pytest.raises(DeviceFault, match="ESTOP"):
        arm.clear_fault()  # the button is still pressed
    assert arm.get_status().state == ArmState.ESTOP
    emu.release_estop()
    arm.clear_fault()
    assert arm.get_status().state == ArmState.IDLE
    slow(emu, 50.0)
    assert arm.execute(joint_move(arm, dq=-DQ / 2), timeout_s=10.0).completed


def test_alarm_mid_move_carries_the_vendor_alarm_number(emu, arm):
    slow(emu)
    th, out = run_in_thread(arm, emu, joint_move(arm))
    emu.raise_alarm(1234)
    th.join()
    assert isinstance(out["error"], DeviceFault) and out["error"].code == 1234
    status = arm.get_status()
    assert status.state == ArmState.FAULT and status.error_code == 1234
    with pytest.raises(DeviceFault, match="latched"):
        arm.execute(joint_move(arm), timeout_s=5.0)
    arm.clear_fault()
    assert arm.get_status().state == ArmState.IDLE
    assert arm.execute(joint_move(arm, dq=-DQ / 4), timeout_s=10.0).completed


def test_collision_mid_move_is_a_fault_with_the_collision_state_code(emu, arm):
    slow(emu)
    th, out = run_in_thread(arm, emu, joint_move(arm))
    emu.collision()
    th.join()
    assert isinstance(out["error"], DeviceFault) and out["error"].code == 5
    assert "collision" in str(out["error"])
    assert arm.get_status().state == ArmState.FAULT
    arm.clear_fault()
    assert arm.get_status().state == ArmState.IDLE


def test_alarm_while_idle_is_latched_from_the_monitor(emu, arm):
    emu.raise_alarm(77)
    deadline = time.monotonic() + 1.0
    while arm.get_status().state != ArmState.FAULT and time.monotonic() < deadline:
        time.sleep(0.01)
    assert arm.get_status().state == ArmState.FAULT
    arm.clear_fault()
    assert arm.get_status().state == ArmState.IDLE


def test_driver_emergency_stop_latches_estop(emu, arm):
    slow(emu)
    th, out = run_in_thread(arm, emu, joint_move(arm))
    arm.emergency_stop()
    th.join()
    assert isinstance(out["error"], DeviceFault)
    assert arm.get_status().state == ArmState.ESTOP
    assert emu.methods_received()[-1] == "stop"
    deadline = time.monotonic() + 1.0  # the twin halts within a sample of the stop
    while emu.arm.get_status().state == ArmState.MOVING and time.monotonic() < deadline:
        time.sleep(0.005)
    assert emu.arm.get_status().state == ArmState.STOPPED
    arm.clear_fault()
    assert arm.get_status().state == ArmState.IDLE


# ------------------------------------------------------------ stop
def test_stop_from_another_thread_ends_the_move_not_completed(emu, arm):
    slow(emu)
    traj = joint_move(arm)
    th, out = run_in_thread(arm, emu, traj)
    time.sleep(0.05)
    arm.stop()
    th.join()
    assert out["result"].completed is False
    assert out["result"].duration_s < traj.duration_s
    assert arm.get_status().state == ArmState.STOPPED
    q_stop = emu.arm.get_joint_positions()
    assert np.max(np.abs(q_stop - traj.q_rad[-1])) > 0.01
    slow(emu, 50.0)
    assert arm.execute(joint_move(arm, dq=-DQ / 2), timeout_s=10.0).completed  # healthy
    assert arm.get_status().state == ArmState.IDLE
