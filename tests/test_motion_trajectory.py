"""Joint and linear trajectory planning (ruckig) and segment chaining."""

import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

import motion.trajectory as trajectory
from motion.errors import PlanningFailed
from motion.robot import RobotModel, robot_spec_from_dict
from motion.trajectory import chain, plan_joint_move, plan_linear_move

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ROBOT_NAMES = ("elite_ec66", "dobot_cr5")
MODELS = {n: RobotModel(robot_spec_from_dict(yaml.safe_load(
    (CONFIGS / "robots" / f"{n}.yaml").read_text()))) for n in ROBOT_NAMES}


def shifted(T, dxyz, yaw=0.0):
    """T translated by dxyz (base) and turned by yaw about its own z."""
    T = T.copy()
    T[:3, 3] += dxyz
    T[:3, :3] = T[:3, :3] @ Rotation.from_euler("z", yaw).as_matrix()
    return T


def tcp_path(m, traj):
    return np.array([m.fk(q) for q in traj.q_rad])


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_joint_move_respects_limits_and_ends_at_rest_on_the_goal(name):
    m = MODELS[name]
    L = m.limits
    q0 = m.home_rad
    q1 = q0 + np.array([0.8, -0.4, 0.6, 1.2, -0.9, 2.0])
    traj = plan_joint_move(q0, q1, L, dt_s=0.008, label="transit")
    assert traj.label == "transit"
    np.testing.assert_array_equal(traj.q_rad[0], q0)
    np.testing.assert_array_equal(traj.q_rad[-1], q1)
    np.testing.assert_allclose(traj.qd_rad_s[[0, -1]], 0.0, atol=1e-9)
    np.testing.assert_allclose(np.diff(traj.t_s)[:-1], 0.008)
    assert 0 < traj.t_s[-1] - traj.t_s[-2] <= 0.008
    assert np.all(np.abs(traj.qd_rad_s) <= L.velocity_rad_s * (1 + 1e-9))
    assert np.all(np.abs(traj.qdd_rad_s2) <= L.acceleration_rad_s2 * (1 + 1e-9))
    jerk = np.diff(traj.qdd_rad_s2, axis=0) / np.diff(traj.t_s)[:, None]
    assert np.all(np.abs(jerk) <= L.jerk_rad_s3 * (1 + 1e-6))
    # Some joint is at a limit: time-optimal for the slowest joint.
    assert np.max(np.abs(traj.qd_rad_s) / L.velocity_rad_s) > 0.99 or np.max(
        np.abs(traj.qdd_rad_s2) / L.acceleration_rad_s2) > 0.99
    # Velocities integrate to the positions (the samples are one consistent profile).
    mean_qd = (traj.qd_rad_s[1:] + traj.qd_rad_s[:-1]) / 2
    q_int = q0 + np.sum(mean_qd * np.diff(traj.t_s)[:, None], axis=0)
    np.testing.assert_allclose(q_int, q1, atol=2e-3)


def test_joint_move_to_the_same_place_is_one_sample():
    L = MODELS["elite_ec66"].limits
    q = MODELS["elite_ec66"].home_rad
    traj = plan_joint_move(q, q, L)
    assert traj.duration_s == 0.0 and traj.q_rad.shape == (1, 6)


def test_joint_move_stays_a_joint_space_line():
    # Even with a joint barely moving (IK round-off), the move is the straight line
    # a controller's joint move makes (the vendor drivers send it as one).
    L = MODELS["elite_ec66"].limits
    q1 = MODELS["elite_ec66"].home_rad
    q0 = q1 + np.array([4.04e-01, -7.0e-03, 5.5e-01, -7.94e-01, -1e-8, 4.28e-01])
    traj = plan_joint_move(q0, q1, L)  # ruckig phase sync: 0.027 rad off the line
    s = (traj.q_rad - q0) @ (q1 - q0) / np.dot(q1 - q0, q1 - q0)
    off_line = traj.q_rad - (q0 + s[:, None] * (q1 - q0))
    assert np.abs(off_line).max() < 1e-4
    np.testing.assert_array_equal(traj.q_rad[-1], q1)


def test_joint_move_refuses_a_goal_outside_the_limits():
    m = MODELS["dobot_cr5"]
    goal = m.home_rad.copy()
    goal[2] = 3.0
    with pytest.raises(PlanningFailed, match=r"goal joint 3 = 3.000 rad outside"):
        plan_joint_move(m.home_rad, goal, m.limits, label="bad")


def test_ruckig_errors_become_planning_failed():
    m = MODELS["dobot_cr5"]
    bad = replace(m.limits, velocity_rad_s=-m.limits.velocity_rad_s)
    with pytest.raises(PlanningFailed, match="ruckig"):
        plan_joint_move(m.home_rad, m.home_rad + 0.1, bad)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_linear_move_stays_on_the_line_at_the_speed_limit(name):
    m = MODELS[name]
    L = m.limits
    q0 = m.home_rad
    T0 = m.fk(q0)
    T1 = shifted(T0, [0.15, 0.20, -0.25])
    traj = plan_linear_move(m, q0, T1, L, max_speed_m_s=0.25, label="descend")
    P = tcp_path(m, traj)
    p = P[:, :3, 3]
    u = (T1[:3, 3] - T0[:3, 3]) / np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    rel = p - T0[:3, 3]
    deviation = np.linalg.norm(rel - np.outer(rel @ u, u), axis=1)
    assert deviation.max() < 1e-3
    assert np.all(np.diff(rel @ u) >= -1e-9)  # never backs up
    np.testing.assert_allclose(P[-1], T1, atol=1e-6)
    np.testing.assert_array_equal(traj.q_rad[0], q0)
    for R in P[:, :3, :3]:  # pure translation: orientation is held
        assert np.linalg.norm(Rotation.from_matrix(R.T @ T0[:3, :3]).as_rotvec()) < 1e-4
    speed = np.linalg.norm(np.diff(p, axis=0), axis=1) / np.diff(traj.t_s)
    assert speed.max() <= 0.25 * 1.01 and speed.max() > 0.2
    assert np.all(np.abs(traj.qd_rad_s) <= L.velocity_rad_s)
    assert np.all(np.abs(traj.qdd_rad_s2) <= L.acceleration_rad_s2)
    np.testing.assert_allclose(traj.qd_rad_s[[0, -1]], 0.0)


def test_linear_move_slerps_the_orientation():
    m = MODELS["elite_ec66"]
    T0 = m.fk(m.home_rad)
    T1 = shifted(T0, [0.1, 0.1, -0.1], yaw=1.2)
    traj = plan_linear_move(m, m.home_rad, T1, m.limits, 0.25)
    P = tcp_path(m, traj)
    np.testing.assert_allclose(P[-1], T1, atol=1e-6)
    # Slerp about the tool z: the angle turned grows in step with the distance travelled.
    along = np.linalg.norm(P[:, :3, 3] - T0[:3, 3], axis=1) / np.linalg.norm(T1[:3, 3] - T0[:3, 3])
    angle = np.array([np.linalg.norm(Rotation.from_matrix(T0[:3, :3].T @ R).as_rotvec())
                      for R in P[:, :3, :3]])
    np.testing.assert_allclose(angle, 1.2 * along, atol=1e-4)


def test_linear_move_slows_down_for_tight_joint_limits():
    m = MODELS["dobot_cr5"]
    slow = replace(m.limits, velocity_rad_s=np.full(6, 0.1), acceleration_rad_s2=np.full(6, 0.3))
    T1 = shifted(m.fk(m.home_rad), [0.0, 0.0, -0.1], yaw=0.8)
    fast = plan_linear_move(m, m.home_rad, T1, m.limits, 0.25)
    traj = plan_linear_move(m, m.home_rad, T1, slow, 0.25)
    assert traj.duration_s > 3 * fast.duration_s
    assert np.all(np.abs(traj.qd_rad_s) <= 0.1)
    assert np.all(np.abs(traj.qdd_rad_s2) <= 0.3)
    np.testing.assert_allclose(m.fk(traj.q_rad[-1]), T1, atol=1e-6)


def test_linear_move_to_an_unreachable_pose_fails():
    m = MODELS["elite_ec66"]
    T1 = shifted(m.fk(m.home_rad), [1.0, 0.0, 0.0])
    with pytest.raises(PlanningFailed, match=r"'out'.*IK failed at s="):
        plan_linear_move(m, m.home_rad, T1, m.limits, 0.25, label="out")


def test_linear_move_of_ten_cm_plans_fast():
    m = MODELS["elite_ec66"]
    T1 = shifted(m.fk(m.home_rad), [0.0, 0.0, -0.10])
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        plan_linear_move(m, m.home_rad, T1, m.limits, 0.25)
        times.append(time.perf_counter() - t0)
    assert min(times) < 0.1


def test_chain_accepts_continuous_segments_and_refuses_gaps():
    m = MODELS["elite_ec66"]
    a = plan_joint_move(m.home_rad, m.home_rad + 0.2, m.limits, label="a")
    b = plan_joint_move(a.q_rad[-1], m.home_rad, m.limits, label="b")
    plan = chain([a, b])
    assert plan.segments == [a, b]
    assert plan.duration_s == pytest.approx(a.duration_s + b.duration_s)
    c = plan_joint_move(m.home_rad + 0.1, m.home_rad, m.limits, label="c")
    with pytest.raises(PlanningFailed, match=r"segment 'c' starts .* of segment 'a'"):
        chain([a, c])


def test_linear_move_replans_slower_when_the_sampled_joints_exceed_the_limits(monkeypatch):
    """With the path-grid bound made 4× too optimistic, the sampled check must catch it."""
    m = MODELS["dobot_cr5"]
    slow = replace(m.limits, velocity_rad_s=np.full(6, 0.1), acceleration_rad_s2=np.full(6, 0.3))
    T1 = shifted(m.fk(m.home_rad), [0.0, 0.0, -0.1], yaw=0.8)
    monkeypatch.setattr(trajectory, "_BOUND_MARGIN", 4.0)
    calls = []
    real = trajectory._calculate
    monkeypatch.setattr(trajectory, "_calculate",
                        lambda inp, label: calls.append(1) or real(inp, label))
    traj = plan_linear_move(m, m.home_rad, T1, slow, 0.25)
    assert len(calls) > 1
    assert np.all(np.abs(traj.qd_rad_s) <= 0.1)
    assert np.all(np.abs(traj.qdd_rad_s2) <= 0.3)
