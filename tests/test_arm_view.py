"""The arm in the camera's view: link capsules, the view volume of the pick area
(motion.visibility), the camera twin rendering the arm, and the overlapped capture
(cell.prefetch) that must never use a frame with the arm in front of the pick area."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from cell.config import load_system, with_cell
from cell.prefetch import Prefetch
from cell.runner import RunOptions, run_cell
from cell.wiring import T_base_cam_of, build_devices, pick_area_of
from motion.ik import solve_ik
from motion.robot import RobotModel, robot_spec_from_dict
from motion.trajectory import plan_joint_move
from motion.visibility import ViewVolume
from simulators.camera_twin import ARM_LABEL

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _view(cfg) -> ViewVolume:
    box = pick_area_of(cfg)
    return ViewVolume(T_base_cam_of(cfg), box.min_m, box.max_m)


def _brute_distance(view: ViewVolume, p0, p1, n: int = 400) -> float:
    """Distance from segment p0–p1 to the volume by sampling the segment and the volume's
    surface densely (an upper bound, within the sampling step of the exact value)."""
    hull = ConvexHull(view.vertices_m)
    rng = np.random.default_rng(0)
    surface = []
    for tri in hull.simplices:
        a, b, c = view.vertices_m[tri]
        w = rng.dirichlet(np.ones(3), size=3000)
        surface.append(w[:, :1] * a + w[:, 1:2] * b + w[:, 2:] * c)
    surface = np.vstack(surface)
    seg = p0 + np.linspace(0.0, 1.0, n)[:, None] * (p1 - p0)
    if view.contains(seg).any():
        return 0.0
    d2 = ((seg[:, None, :] - surface[None, :, :]) ** 2).sum(-1)
    return float(np.sqrt(d2.min()))


@pytest.mark.parametrize("system", [1, 2])
def test_segment_distance_to_the_view_volume_is_exact(system):
    view = _view(load_system(CONFIGS / f"system{system}.yaml"))
    rng = np.random.default_rng(system)
    centre = view.vertices_m.mean(axis=0)
    for _ in range(12):
        p0 = centre + rng.normal(scale=0.5, size=3)
        p1 = p0 + rng.normal(scale=0.2, size=3)
        exact = float(view.segment_distances(p0[None], p1[None])[0])
        brute = _brute_distance(view, p0, p1)
        # The brute force samples the surface: it overestimates by at most a few mm.
        assert exact <= brute + 1e-6
        assert brute - exact < 0.01, (p0, p1, exact, brute)


@pytest.mark.parametrize("system", [1, 2])
def test_home_is_out_of_view_and_a_pose_over_the_pick_area_is_in_it(system):
    cfg = load_system(CONFIGS / f"system{system}.yaml")
    devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=math.inf)
    model, view = devices.model, _view(cfg)
    assert not view.occluded_by(model, model.home_rad)
    box = pick_area_of(cfg)
    T = np.diag([1.0, -1.0, -1.0, 1.0])  # tool z down
    T[:3, 3] = [*(0.5 * (box.min_m[:2] + box.max_m[:2])), box.min_m[2] + 0.10]
    q = solve_ik(model, T, model.home_rad)
    assert view.occluded_by(model, q)
    # A held object is a sphere around the TCP: big enough, even home hides the area.
    assert view.occluded_by(model, model.home_rad, held_radius_m=1.0)


def test_link_capsules_follow_the_kinematic_chain():
    cfg = load_system(CONFIGS / "system1.yaml")
    model = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=math.inf).model
    q = model.home_rad
    capsules = model.link_capsules(q)
    assert len(capsules) == len(model.capsule_names)
    # The two fingers end either side of the TCP, just past it along the tool axis; the
    # first capsule starts at the base origin.
    g = model.spec.geometry
    T = model.fk(q)
    tips = np.array([capsules[-2][1], capsules[-1][1]])
    np.testing.assert_allclose(tips.mean(axis=0), T[:3, 3] + T[:3, 2] * (
        g.fingers_reach_m - g.fingers_radius_m), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(tips[1] - tips[0]), 2 * g.fingers_spread_m)
    assert np.allclose(capsules[0][0], 0.0)
    # Every joint origin is an end of some link capsule: the chain passes through them.
    ends = np.array([e for a, b, _ in capsules for e in (a, b)])
    for p in model.joint_origins(q):
        assert np.min(np.linalg.norm(ends - p, axis=1)) < 1e-9


def test_robot_geometry_is_validated():
    d = {"model": "x", "kinematics": {}, "limits": {}, "home": []}
    with pytest.raises(ValueError):
        robot_spec_from_dict(d)  # incomplete file: refused before the geometry
    import yaml
    raw = yaml.safe_load((CONFIGS / "robots" / "elite_ec66.yaml").read_text())
    raw["geometry"]["links"] = raw["geometry"]["links"][:5]
    with pytest.raises(ValueError, match="links"):
        robot_spec_from_dict(raw)
    raw = yaml.safe_load((CONFIGS / "robots" / "elite_ec66.yaml").read_text())
    raw["geometry"]["tool"]["length_m"] = 1.0
    with pytest.raises(ValueError, match="TCP"):
        robot_spec_from_dict(raw)
    raw = yaml.safe_load((CONFIGS / "robots" / "elite_ec66.yaml").read_text())
    RobotModel(robot_spec_from_dict(raw))  # the shipped file loads


def _hides_pick_area(cfg, camera, frame, labels) -> int:
    """How many arm pixels lie in front of the pick area: the ray through the pixel
    crosses the pick-area box, and the arm's depth is less than where it leaves it."""
    from simulators.camera_twin import camera_rays
    rays = camera_rays(camera.spec, camera.T_base_cam).reshape(-1, 6).astype(float)
    box = pick_area_of(cfg)
    o, d = rays[:, :3], rays[:, 3:]
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (box.min_m - o) / d
        t1 = (box.max_m - o) / d
    near = np.nanmax(np.minimum(t0, t1), axis=1)
    far = np.nanmin(np.maximum(t0, t1), axis=1)  # ray parameter = camera-frame depth
    crosses = far >= np.maximum(near, 0.0)
    depth = frame.depth_m.reshape(-1)
    arm = labels.reshape(-1) == ARM_LABEL
    return int(np.sum(arm & crosses & (depth > 0) & (depth < far)))


@pytest.mark.parametrize("system", [1, 2])
def test_the_camera_twin_renders_the_arm_where_it_is(system):
    cfg = load_system(CONFIGS / f"system{system}.yaml")
    devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=math.inf)
    devices.arm.connect()
    devices.camera.connect()
    sim, model, cam = devices.sim, devices.model, devices.camera
    assert _hides_pick_area(cfg, cam, *cam.capture_with_labels()) == 0  # at home
    box = pick_area_of(cfg)
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] = [*(0.5 * (box.min_m[:2] + box.max_m[:2])), box.min_m[2] + 0.10]
    sim.arm_q_rad = solve_ik(model, T, model.home_rad)
    frame, labels = cam.capture_with_labels()
    assert _hides_pick_area(cfg, cam, frame, labels) > 500  # the gripper over the table
    # Where the arm is drawn it is nearer than the world behind it: the arm-less frame
    # (arm far away) is deeper at those pixels.
    sim.arm_model = None
    frame_without, _ = cam.capture_with_labels()
    arm = (labels == ARM_LABEL) & (frame.depth_m > 0) & (frame_without.depth_m > 0)
    assert np.median(frame_without.depth_m[arm] - frame.depth_m[arm]) > 0.1


@pytest.mark.parametrize("config", ["system1.yaml", "system2.yaml"])
def test_overlapped_capture_never_sees_the_arm(config, tmp_path):
    cfg = with_cell(load_system(CONFIGS / config), overlap_capture=True)
    devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=math.inf)
    cam = devices.camera
    seen: list[int] = []
    capture = cam.capture_with_labels

    def watched(timeout_s: float = 2.0):
        frame, labels = capture(timeout_s)
        seen.append(_hides_pick_area(cfg, cam, frame, labels))
        return frame, labels

    cam.capture_with_labels = watched
    report = run_cell(cfg, devices, RunOptions(sim=True, scenario=1, seed=0, max_cycles=4,
                                               speed_factor=math.inf), tmp_path)
    records = [json.loads(line) for line in (tmp_path / "cycles.jsonl").read_text().splitlines()]
    overlapped = [r for r in records if r["overlapped"]]
    assert report["objects_picked"] >= 3
    assert len(overlapped) >= 2  # the overlap really happened
    assert seen and max(seen) == 0, seen  # no capture ever had the arm over the pick area


def test_a_carry_that_stays_in_view_is_not_overlapped():
    cfg = load_system(CONFIGS / "system1.yaml")
    devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=math.inf)
    model, view = devices.model, _view(cfg)
    box = pick_area_of(cfg)
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    T[:3, 3] = [*(0.5 * (box.min_m[:2] + box.max_m[:2])), box.min_m[2] + 0.15]
    q_over = solve_ik(model, T, model.home_rad)
    # From home to over the pick area: the end is in view, so no sample is usable.
    into_view = plan_joint_move(model.home_rad, q_over, model.limits)
    assert view.first_clear_index(model, into_view.q_rad) is None
    pre = Prefetch(devices.arm, devices.camera, model, view, into_view, 0.0,
                   perceive=lambda f: (None, [], 0.0), sim=devices.sim).start()
    assert not pre.possible and pre.take(timeout_s=1.0) is None
    assert "does not leave" in pre.why_not
    # The way back leaves the view part-way: the samples from there on are all clear.
    out_of_view = plan_joint_move(q_over, model.home_rad, model.limits)
    i = view.first_clear_index(model, out_of_view.q_rad)
    assert 0 < i < len(out_of_view.q_rad)
    assert view.occluded_by(model, out_of_view.q_rad[i - 1])
    assert not any(view.occluded_by(model, q) for q in out_of_view.q_rad[i:])
