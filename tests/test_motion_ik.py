"""Kinematic model (FK, Jacobian, reach, config loader) and inverse kinematics."""

import itertools
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml
from scipy.spatial.transform import Rotation

from motion.errors import IKFailed
from motion.ik import nearest_equivalent, solve_ik
from motion.robot import RobotModel, robot_spec_from_dict

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ROBOT_NAMES = ("elite_ec66", "dobot_cr5")
RAW = {n: yaml.safe_load((CONFIGS / "robots" / f"{n}.yaml").read_text()) for n in ROBOT_NAMES}
MODELS = {n: RobotModel(robot_spec_from_dict(RAW[n])) for n in ROBOT_NAMES}
REACH_M = {"elite_ec66": 0.914, "dobot_cr5": 0.900}
PLACE = ([0.25, -0.42, 0.18], 0.0)


def top_down(xyz, yaw):
    """TCP pose with tool z straight down, jaws along Rz(yaw)·x (as the cell grasps)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = xyz
    return T


def pose_errors(T_a, T_b):
    rot = np.linalg.norm(Rotation.from_matrix(T_a[:3, :3].T @ T_b[:3, :3]).as_rotvec())
    return np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]), rot


def pick_area_poses():
    grid = itertools.product(np.linspace(0.35, 0.60, 4), np.linspace(-0.18, 0.18, 4),
                             (0.005, 0.15, 0.30), np.linspace(-np.pi / 2, np.pi / 2, 5))
    return [top_down([x, y, z], yaw) for x, y, z, yaw in grid] + [top_down(*PLACE)]


def manual_fk(raw, q):
    """T_base_tcp by multiplying the URDF transforms: origin (xyz, Rz·Ry·Rx) then Rz(q)."""
    def transform(xyz, rpy):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", rpy).as_matrix()  # extrinsic x,y,z = Rz·Ry·Rx
        T[:3, 3] = xyz
        return T

    T = np.eye(4)
    for joint, qi in zip(raw["kinematics"]["joints"], q):
        T = T @ transform(joint["xyz"], joint["rpy"]) @ transform([0, 0, 0], [0, 0, qi])
    tcp = raw["kinematics"]["tcp"]
    return T @ transform(tcp["xyz"], tcp["rpy"])


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_fk_matches_the_urdf_chain(name):
    rng = np.random.default_rng(3)
    m = MODELS[name]
    for q in rng.uniform(-np.pi, np.pi, (20, 6)):
        np.testing.assert_allclose(m.fk(q), manual_fk(RAW[name], q), atol=1e-12)
        np.testing.assert_allclose(m.fk(q), m.fk_flange(q) @ m.spec.T_flange_tcp, atol=1e-12)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_reach_matches_the_datasheet(name):
    """Datasheet reach = the largest shoulder→wrist (joint 5) distance in the arm plane."""
    m = MODELS[name]
    data = m.model.createData()
    best = 0.0
    for q3, q4 in itertools.product(np.linspace(-2.79, 2.79, 121), np.linspace(-np.pi, np.pi, 61)):
        pin.forwardKinematics(m.model, data, np.array([0.0, 0.0, q3, q4, 0.0, 0.0]))
        shoulder, wrist = data.oMi[2], data.oMi[5]
        d = wrist.translation - shoulder.translation
        axis = shoulder.rotation[:, 2]
        best = max(best, float(np.linalg.norm(d - (d @ axis) * axis)))
    assert best == pytest.approx(REACH_M[name], abs=0.002)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_jacobian_is_the_tcp_twist_in_base_axes(name):
    m, h = MODELS[name], 1e-7
    q = np.random.default_rng(4).uniform(-2.0, 2.0, 6)
    J = m.jacobian(q)
    T = m.fk(q)
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = h
        T_h = m.fk(q + dq)
        np.testing.assert_allclose(J[:3, j], (T_h[:3, 3] - T[:3, 3]) / h, atol=1e-5)
        w = Rotation.from_matrix(T_h[:3, :3] @ T[:3, :3].T).as_rotvec() / h
        np.testing.assert_allclose(J[3:, j], w, atol=1e-5)


def test_within_limits_uses_the_config_limits():
    m = MODELS["dobot_cr5"]
    q = m.home_rad.copy()
    assert m.within_limits(q)
    q[2] = 2.80  # joint 3 is limited to ±2.792 rad
    assert not m.within_limits(q)
    assert m.within_limits(q, tol=0.01)


def test_home_is_the_config_home():
    for name in ROBOT_NAMES:
        np.testing.assert_array_equal(MODELS[name].home_rad, RAW[name]["home"])


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d["kinematics"]["joints"].pop(), r"kinematics.joints must list 6"),
        (lambda d: d["kinematics"]["joints"][2].update(xyz=[0.1, 0.2]), r"joints\[2\]\.xyz"),
        (lambda d: d["limits"].update(velocity=[1.0] * 5), r"limits\.velocity"),
        (lambda d: d["limits"].update(jerk=[0.0] * 6), r"limits\.jerk.*positive"),
        (lambda d: d.update(home=[0.0, 0.0, 3.0, 0.0, 0.0, 0.0]), r"home .* outside"),
        (lambda d: d["kinematics"].pop("tcp"), r"kinematics\.tcp"),
    ],
)
def test_spec_loader_rejects_bad_shapes(edit, message):
    d = yaml.safe_load((CONFIGS / "robots" / "elite_ec66.yaml").read_text())
    edit(d)
    with pytest.raises(ValueError, match=message):
        robot_spec_from_dict(d)


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_ik_round_trips_random_configurations(name):
    m = MODELS[name]
    rng = np.random.default_rng(11)
    lo, hi = m.limits.lower_rad, m.limits.upper_rad
    for q_true in rng.uniform(lo, hi, (60, 6)):
        T = m.fk(q_true)
        q = solve_ik(m, T, m.home_rad)
        assert m.within_limits(q)
        pos, rot = pose_errors(m.fk(q), T)
        assert pos < 1e-5 and rot < 1e-4


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_top_down_grasps_reachable_over_the_pick_area_and_place(name):
    """Every pick-area grasp (x 0.35–0.60, y ±0.18, z 0.005–0.30, yaw ±π/2) and the place
    pose solve from home, on the home's own branch (the seed attempt converges)."""
    m = MODELS[name]
    home = m.home_rad
    for T in pick_area_poses():
        q = solve_ik(m, T, home, restarts=0)
        pos, rot = pose_errors(m.fk(q), T)
        assert pos < 1e-4 and rot < 1e-4
        assert m.fk(q)[:3, 2] @ [0.0, 0.0, -1.0] > 1.0 - 1e-8  # tool z straight down


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_ik_prefers_the_solution_nearest_the_seed(name):
    m = MODELS[name]
    rng = np.random.default_rng(5)
    for q_true in rng.uniform(m.limits.lower_rad, m.limits.upper_rad, (20, 6)):
        seed = np.clip(q_true + rng.normal(0.0, 0.05, 6), m.limits.lower_rad, m.limits.upper_rad)
        q = solve_ik(m, m.fk(q_true), seed)
        # Same branch, same turn: other solutions differ by ≳ 0.5 rad (a loose bound, as
        # near a singularity the pose tolerance allows joint errors of a few mrad).
        np.testing.assert_allclose(q, q_true, atol=0.02)


def test_restarts_rescue_poses_the_seed_cannot_reach_and_keep_the_seeds_turn():
    """Restarts sample one turn, [-π, π]; with a seed a turn up, each answer is moved by
    whole turns to the in-limit copy nearest the seed."""
    m = MODELS["elite_ec66"]
    wraps = np.arange(6) != 2  # joint 3 spans less than one turn
    seed = m.home_rad + np.where(wraps & (m.home_rad < 0), 2 * np.pi, 0.0)
    rng = np.random.default_rng(7)
    rescued = 0
    lo, hi = np.maximum(m.limits.lower_rad, -np.pi), np.minimum(m.limits.upper_rad, np.pi)
    for q_true in rng.uniform(lo, hi, (40, 6)):
        T = m.fk(q_true)
        try:
            solve_ik(m, T, seed, restarts=0)
        except IKFailed:
            q = solve_ik(m, T, seed)
            pos, rot = pose_errors(m.fk(q), T)
            assert pos < 1e-5 and rot < 1e-4
            for other in (q - 2 * np.pi, q + 2 * np.pi):  # no in-limit copy is nearer
                nearer = np.abs(other - seed) < np.abs(q - seed)
                assert not np.any(nearer & (other >= m.limits.lower_rad)
                                  & (other <= m.limits.upper_rad))
            rescued += 1
    assert rescued > 0


def test_equivalent_angles_are_wrapped_toward_the_seed_within_limits():
    lo = np.array([-6.28, -6.28, -2.79, -6.28, -6.28, -6.28])
    q = np.array([-0.3, 0.3, 0.1, 3.0, -3.0, 6.0])
    seed = np.array([5.9, 0.2, 0.1, -3.1, 3.1, -0.2])
    wrapped = nearest_equivalent(q, seed, lo, -lo)
    np.testing.assert_allclose(wrapped, [-0.3 + 2 * np.pi, 0.3, 0.1, 3.0 - 2 * np.pi,
                                         -3.0 + 2 * np.pi, 6.0 - 2 * np.pi])
    # A copy beyond the limits is not used: 5.8 + 2π > 6.28.
    assert nearest_equivalent(np.full(6, -5.8), np.full(6, 6.2), lo, -lo)[0] == pytest.approx(
        -5.8 + 2 * np.pi)
    assert nearest_equivalent(np.full(6, 0.5), np.full(6, 6.2), lo, -lo)[2] == 0.5


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_ik_refuses_an_unreachable_pose(name):
    m = MODELS[name]
    T = top_down([1.4, 0.0, 0.3], 0.0)  # beyond the ~0.9 m reach
    with pytest.raises(IKFailed) as info:
        solve_ik(m, T, m.home_rad)
    assert info.value.position_error_m > 0.3


def test_ik_is_fast_from_a_nearby_seed():
    m = MODELS["elite_ec66"]
    q0 = m.home_rad
    T = m.fk(q0 + 0.05)
    times = []
    for _ in range(20):
        t0 = time.perf_counter()
        solve_ik(m, T, q0)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.020
