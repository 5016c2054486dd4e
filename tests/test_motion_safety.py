"""Safety checks: joint limits, joint velocities, and the TCP workspace box per sample."""

import itertools
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from motion.ik import solve_ik
from motion.robot import RobotModel, robot_spec_from_dict
from motion.safety import SafetyLimits
from motion.trajectory import plan_joint_move, plan_linear_move
from motion.types import JointTrajectory, WorkspaceBox
from motion.visibility import ViewVolume

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
SYSTEMS = {s: yaml.safe_load((CONFIGS / f"{s}.yaml").read_text()) for s in ("system1", "system2")}
ROBOT_NAMES = ("elite_ec66", "dobot_cr5")
MODELS = {n: RobotModel(robot_spec_from_dict(yaml.safe_load(
    (CONFIGS / "robots" / f"{n}.yaml").read_text()))) for n in ROBOT_NAMES}


def workspace(system: dict) -> WorkspaceBox:
    w = system["workspace"]
    return WorkspaceBox(np.array(w["min"], float), np.array(w["max"], float))


def safety_for(system_name: str) -> SafetyLimits:
    s = SYSTEMS[system_name]
    return SafetyLimits(MODELS[s["robot"]["model"]], workspace(s))


def top_down(xyz, yaw):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = xyz
    return T


def test_joint_target_outside_the_limits_names_the_joint():
    safety = safety_for("system2")
    q = MODELS["dobot_cr5"].home_rad.copy()
    assert safety.check_joint_target(q) is None
    q[2] = 2.9
    assert safety.check_joint_target(q) == "joint 3 = 2.900 rad outside [-2.792, 2.792]"
    assert "6 finite numbers" in safety.check_joint_target(np.full(6, np.nan))


def test_pose_outside_the_box_names_the_axis_and_bound():
    safety = safety_for("system1")
    T = top_down([0.4, 0.0, -0.034], 0.0)
    assert safety.check_pose(T) == "TCP z=-0.034 m below workspace min -0.010 m"
    T[:3, 3] = [0.80, 0.0, 0.2]
    assert safety.check_pose(T) == "TCP x=0.800 m above workspace max 0.750 m"
    T[:3, 3] = [0.4, 0.0, 0.2]
    assert safety.check_pose(T) is None


def descend_to(model, z_goal):
    q_pre = solve_ik(model, top_down([0.45, 0.0, 0.15], 0.3), model.home_rad)
    return plan_linear_move(model, q_pre, top_down([0.45, 0.0, z_goal], 0.3), model.limits,
                            0.25, label="approach")


def test_trajectory_dipping_below_the_box_is_refused_at_the_first_bad_sample():
    safety = safety_for("system1")
    m = MODELS["elite_ec66"]
    traj = descend_to(m, -0.05)
    z = np.array([m.fk(q)[2, 3] for q in traj.q_rad])
    i = int(np.argmax(z < -0.01))
    problem = safety.check_trajectory(traj)
    assert problem.startswith(f"segment 'approach' sample {i} at t={traj.t_s[i]:.3f} s: TCP z=")
    assert "below workspace min -0.010 m" in problem
    assert safety.check_trajectory(descend_to(m, 0.0)) is None


def test_only_the_last_sample_outside_is_still_caught():
    safety = safety_for("system1")
    m = MODELS["elite_ec66"]
    traj = descend_to(m, 0.0)
    bad_end = solve_ik(m, top_down([0.45, 0.0, -0.02], 0.3), traj.q_rad[-1])
    traj.q_rad = np.vstack([traj.q_rad, bad_end])
    traj.qd_rad_s = np.vstack([traj.qd_rad_s, np.zeros(6)])
    traj.t_s = np.append(traj.t_s, traj.t_s[-1] + 0.008)
    n = len(traj.t_s) - 1
    assert safety.check_trajectory(traj).startswith(f"segment 'approach' sample {n} at")


def test_velocity_over_the_limit_is_refused_with_one_percent_tolerance():
    safety = safety_for("system2")
    m = MODELS["dobot_cr5"]
    traj = plan_joint_move(m.home_rad, m.home_rad + 0.5, m.limits, label="fast")
    assert safety.check_trajectory(traj) is None
    traj.qd_rad_s[10, 1] = m.limits.velocity_rad_s[1] * 1.005  # within tolerance
    assert safety.check_trajectory(traj) is None
    traj.qd_rad_s[10, 1] = m.limits.velocity_rad_s[1] * 1.02
    assert safety.check_trajectory(traj) == (
        f"segment 'fast' sample 10 at t={traj.t_s[10]:.3f} s: joint 2 velocity 2.132 rad/s "
        "over limit 2.090 rad/s")


def test_joint_limit_breach_inside_a_trajectory_is_refused():
    safety = safety_for("system2")
    m = MODELS["dobot_cr5"]
    traj = plan_joint_move(m.home_rad, m.home_rad + 0.3, m.limits)
    traj.q_rad[5, 2] = 2.85
    assert safety.check_trajectory(traj).startswith(
        f"trajectory sample 5 at t={traj.t_s[5]:.3f} s: joint 3 = 2.850 rad outside")


def test_trajectory_must_start_at_the_measured_joints():
    safety = safety_for("system2")
    m = MODELS["dobot_cr5"]
    traj = plan_joint_move(m.home_rad, m.home_rad + 0.3, m.limits, label="reach")
    assert safety.check_start(traj, m.home_rad + 5e-4) is None  # within 1e-3 rad
    assert safety.check_start(traj, m.home_rad + [0, 0, 0.002, 0, 0, 0]).startswith(
        "trajectory 'reach' starts 0.0020 rad away")
    assert "nan" in safety.check_start(traj, np.full(6, np.nan))


def test_malformed_trajectories_are_refused():
    safety = safety_for("system1")
    q = np.tile(MODELS["elite_ec66"].home_rad, (3, 1))
    zeros = np.zeros((3, 6))
    assert "no samples" in safety.check_trajectory(
        JointTrajectory(np.zeros(0), np.zeros((0, 6)), np.zeros((0, 6)), np.zeros((0, 6))))
    assert "strictly increase" in safety.check_trajectory(
        JointTrajectory(np.array([0.0, 0.1, 0.1]), q, zeros, zeros))
    assert "shape" in safety.check_trajectory(
        JointTrajectory(np.array([0.0, 0.1, 0.2]), q[:, :5], zeros, zeros))


@pytest.mark.parametrize("system_name", SYSTEMS)
def test_home_is_tool_down_inside_the_box_and_off_the_cameras_view(system_name):
    s = SYSTEMS[system_name]
    m = MODELS[s["robot"]["model"]]
    T_home = m.fk(m.home_rad)
    assert safety_for(system_name).check_pose(T_home) is None
    assert T_home[:3, 2] @ [0.0, 0.0, -1.0] > 1.0 - 1e-9
    # No link or gripper capsule comes within 2 cm of the camera's view of the pick area
    # (the cone from the camera's centre over the whole pick-area box, not just the table).
    cam = np.eye(4)
    cam[:3, :3] = np.array(s["camera"]["T_base_cam"]["R"], float)
    cam[:3, 3] = s["camera"]["T_base_cam"]["T"]
    view = ViewVolume(cam, s["pick_area"]["min"], s["pick_area"]["max"])
    assert view.clearance_m(m, m.home_rad) > 0.01
    assert not view.occluded_by(m, m.home_rad)


@pytest.mark.parametrize("system_name", SYSTEMS)
def test_pick_cycle_moves_from_home_pass_the_safety_check(system_name):
    """home → pre-grasp (joint) → descend → lift (linear) → place (joint) → home, over
    the corners and centre of the pick area at grasp heights 0.005 and 0.15 m."""
    s = SYSTEMS[system_name]
    m = MODELS[s["robot"]["model"]]
    safety, L = safety_for(system_name), m.limits
    T_place = top_down(s["place"]["xyz"], s["place"]["yaw_rad"])
    for x, y, z, yaw in itertools.product((0.35, 0.60), (-0.18, 0.18), (0.005, 0.15),
                                          (-np.pi / 2, 0.0, np.pi / 2)):
        T_grasp = top_down([x, y, z], yaw)
        T_pre, T_lift = T_grasp.copy(), T_grasp.copy()
        T_pre[2, 3] += 0.10
        T_lift[2, 3] += 0.15
        q_pre = solve_ik(m, T_pre, m.home_rad)
        segs = [plan_joint_move(m.home_rad, q_pre, L, label="transit")]
        segs.append(plan_linear_move(m, q_pre, T_grasp, L, 0.25, label="descend"))
        segs.append(plan_linear_move(m, segs[-1].q_rad[-1], T_lift, L, 0.25, label="lift"))
        q_place = solve_ik(m, T_place, segs[-1].q_rad[-1])
        segs.append(plan_joint_move(segs[-1].q_rad[-1], q_place, L, label="to_place"))
        segs.append(plan_joint_move(q_place, m.home_rad, L, label="home"))
        for seg in segs:
            assert safety.check_trajectory(seg) is None, (x, y, z, yaw)
