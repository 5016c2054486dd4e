"""Hand-eye calibration: Kabsch/Umeyama, the sphere finder, the sphere twin, pose planning
and `cell calibrate` end to end on both systems' twins (camera noise on) and through the
real drivers against the emulators."""

import argparse
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cell.calibrate import (DEFAULT_OFFSET_MM, CalibrationError, SphereTarget, add_calibrate_parser,
                            calibrated_text, clearance_problem, in_view, kabsch, plan_poses,
                            pose_difference, residuals_m)
from cell.config import load_system
from cell.emulate import start_emulators
from cell.wiring import T_base_cam_of, build_devices, camera_spec_of, pick_area_of
from motion.ik import solve_ik
from motion.trajectory import plan_joint_move
from perception.sphere import SphereNotFound, find_sphere, fit_sphere
from simulators.calibration_target import mount_sphere, perturbed_mount
from simulators.camera_twin import SimCamera

REPO = Path(__file__).resolve().parents[1]
SYSTEMS = [REPO / "configs/system1.yaml", REPO / "configs/system2.yaml"]
K_D455 = np.array([[640.0, 0.0, 639.5], [0.0, 640.0, 359.5], [0.0, 0.0, 1.0]])
RADIUS_M = 0.02
TARGET = SphereTarget(RADIUS_M, np.asarray(DEFAULT_OFFSET_MM) / 1e3)


def _random_pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng.integers(1 << 31)).as_matrix()
    T[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return T


def _apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


# ---------------------------------------------------------------- Kabsch / Umeyama
def test_kabsch_recovers_an_exact_transform_also_from_coplanar_points():
    rng = np.random.default_rng(1)
    T = _random_pose(rng)
    for p_cam in (rng.uniform(-0.3, 0.3, (10, 3)),
                  np.column_stack([rng.uniform(-0.3, 0.3, (8, 2)), np.zeros(8)])):  # a plane
        T_hat = kabsch(p_cam, _apply(T, p_cam))
        assert np.allclose(T_hat, T, atol=1e-9)
        assert np.linalg.det(T_hat[:3, :3]) == pytest.approx(1.0)  # never a reflection
        assert residuals_m(T_hat, p_cam, _apply(T, p_cam)).max() < 1e-9


def test_kabsch_with_noise_is_accurate_and_residuals_show_the_noise():
    rng = np.random.default_rng(2)
    T, sigma = _random_pose(rng), 0.0003
    p_cam = rng.uniform(-0.15, 0.15, (40, 3)) + [0.0, 0.0, 0.8]
    p_base = _apply(T, p_cam) + rng.normal(0.0, sigma, (40, 3))
    T_hat = kabsch(p_cam, p_base)
    d_mm, d_deg = pose_difference(T_hat, T)
    assert d_mm < 1.0 and d_deg < 0.08  # T sits 0.8 m from the points: rotation error × 0.8 m
    rms = float(np.sqrt(np.mean(residuals_m(T_hat, p_cam, p_base) ** 2)))
    assert 0.8 * sigma * math.sqrt(3) < rms < 1.1 * sigma * math.sqrt(3)


def test_kabsch_refuses_collinear_or_too_few_points():
    line = np.outer(np.linspace(0.0, 1.0, 5), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="collinear"):
        kabsch(line, line + 1.0)
    with pytest.raises(ValueError, match="N ≥ 3"):
        kabsch(np.zeros((2, 3)), np.zeros((2, 3)))


# ---------------------------------------------------------------- sphere fitting
def test_sphere_fit_on_a_noisy_cap():
    rng = np.random.default_rng(3)
    centre = np.array([0.05, -0.02, 0.7])
    # A cap of 60° half-angle facing the camera at the origin, 0.3 mm noise.
    theta = np.arccos(rng.uniform(np.cos(np.radians(60.0)), 1.0, 2000))
    phi = rng.uniform(0.0, 2.0 * np.pi, 2000)
    dirs = np.column_stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), -np.cos(theta)])
    points = centre + RADIUS_M * dirs + rng.normal(0.0, 0.0003, (2000, 3))
    c_fixed, r, rms = fit_sphere(points, RADIUS_M)
    assert np.linalg.norm(c_fixed - centre) < 1e-4 and r == RADIUS_M
    assert rms == pytest.approx(0.0003, rel=0.15)
    c_free, r_free, _ = fit_sphere(points)
    assert abs(r_free - RADIUS_M) < 5e-4 and np.linalg.norm(c_free - centre) < 5e-4


def _sphere_depth(centre: np.ndarray, radius: float, K: np.ndarray, shape=(720, 1280),
                  background_m: float = 0.0) -> np.ndarray:
    """Depth image (z) of a sphere by exact ray casting: the near intersection per pixel."""
    v, u = np.mgrid[: shape[0], : shape[1]]
    d = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(shape)], axis=-1)
    a = np.einsum("hwk,hwk->hw", d, d)
    b = -2.0 * d @ centre
    disc = b**2 - 4.0 * a * (centre @ centre - radius**2)
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
    return np.where(disc > 0.0, t, background_m).astype(np.float32)


def test_find_sphere_in_a_depth_image_with_a_wrong_guess_and_a_background():
    centre = np.array([0.06, 0.03, 0.75])
    rng = np.random.default_rng(4)
    depth = _sphere_depth(centre, RADIUS_M, K_D455, background_m=0.84)
    depth += rng.normal(0.0, 0.0006, depth.shape).astype(np.float32)
    fit = find_sphere(depth, K_D455, RADIUS_M, centre + [0.03, -0.02, 0.02])  # guess 41 mm off
    assert np.linalg.norm(fit.centre_cam_m - centre) < 2e-4
    assert abs(fit.radius_free_m - RADIUS_M) < 1e-3 and fit.n_points > 500


def test_find_sphere_reports_why_it_found_nothing():
    centre = np.array([0.0, 0.0, 0.75])
    with pytest.raises(SphereNotFound, match="only 0 depth points"):
        find_sphere(np.zeros((720, 1280), np.float32), K_D455, RADIUS_M, centre)
    big = _sphere_depth(centre, 0.03, K_D455)  # a 60 mm ball where a 40 mm one was expected
    with pytest.raises(SphereNotFound, match="radius"):
        find_sphere(big, K_D455, RADIUS_M, centre)
    flat = np.full((720, 1280), 0.76, np.float32)  # a wall, no ball
    with pytest.raises(SphereNotFound, match="radius"):
        find_sphere(flat, K_D455, RADIUS_M, centre)


# ---------------------------------------------------------------- the twin and the poses
def _sim_devices(system: Path):
    cfg = load_system(system)
    devices = build_devices(cfg, sim=True, scenario=1, seed=0, speed_factor=float("inf"))
    return cfg, devices


def test_sphere_twin_follows_the_tcp_into_the_camera_twin():
    cfg, devices = _sim_devices(SYSTEMS[1])
    sim = devices.sim
    target = mount_sphere(sim, RADIUS_M, TARGET.c_tcp_m)
    assert [o.obj_id for o in sim.world.objects] == [target.obj_id]  # cleared table
    T_true = perturbed_mount(T_base_cam_of(cfg), 0.01, math.radians(2.0), np.random.default_rng(0))
    assert pose_difference(T_true, T_base_cam_of(cfg)) == pytest.approx((10.0, 2.0))
    camera = SimCamera(camera_spec_of(cfg), T_true, {}, sim)
    camera.connect()
    T_cam_base = np.linalg.inv(T_true)
    for xyz in ([0.45, -0.1, 0.2], [0.55, 0.12, 0.28]):
        T_tcp = np.eye(4)
        T_tcp[:3, 3] = xyz
        sim.set_tcp(T_tcp)
        frame, labels = camera.capture_with_labels()
        assert (labels == target.obj_id).sum() > 500
        truth_cam = _apply(T_cam_base, TARGET.centre_base(T_tcp)[None])[0]
        fit = find_sphere(frame.depth_m, frame.K, RADIUS_M, truth_cam + 0.02)
        assert np.linalg.norm(fit.centre_cam_m - truth_cam) < 5e-4


def test_planned_poses_are_reachable_in_view_and_spread():
    cfg, devices = _sim_devices(SYSTEMS[1])
    area, spec, T_guess = pick_area_of(cfg), camera_spec_of(cfg), T_base_cam_of(cfg)
    poses = plan_poses(devices.model, devices.safety, spec, T_guess, area.min_m, area.max_m, TARGET,
                       12, devices.model.home_rad, seed=0)
    assert len(poses) == 12
    centres = np.array([TARGET.centre_base(p.T_base_tcp) for p in poses])
    for p, c in zip(poses, centres):
        assert np.allclose(devices.model.fk(p.q_rad), p.T_base_tcp, atol=1e-4)
        assert devices.safety.check_pose(p.T_base_tcp) is None and in_view(spec, T_guess, c, RADIUS_M)
    span = centres.max(axis=0) - centres.min(axis=0)
    assert span[0] > 0.2 and span[1] > 0.25 and span[2] > 0.12
    tool_z = np.array([p.T_base_tcp[:3, 2] for p in poses])
    assert np.ptp(np.degrees(np.arccos(np.clip(-tool_z[:, 2], -1, 1)))) > 25.0  # varied tilts


def test_moves_and_start_poses_near_the_table_are_refused():
    cfg, devices = _sim_devices(SYSTEMS[0])
    model = devices.model
    T_low = model.fk(model.home_rad)
    T_low[:3, 3] = [0.45, 0.0, 0.02]  # sphere (50 mm below the TCP) would be under the table
    q_low = solve_ik(model, T_low, model.home_rad)
    traj = plan_joint_move(model.home_rad, q_low, model.limits)
    problem = clearance_problem(model, traj, TARGET, -0.01, T_base_cam_of(cfg)[:3, 3])
    assert problem is not None and "above the floor" in problem and "at t=" in problem
    area = pick_area_of(cfg)
    with pytest.raises(CalibrationError, match="at the start pose .* jog the arm"):
        plan_poses(model, devices.safety, camera_spec_of(cfg), T_base_cam_of(cfg), area.min_m,
                   area.max_m, TARGET, 6, q_low, seed=0)


# ---------------------------------------------------------------- the command
def _run(argv: list[str], capsys) -> tuple[int, str, str]:
    parser = argparse.ArgumentParser(prog="cell")
    add_calibrate_parser(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["calibrate", *argv])
    rc = args.func(args)
    out = capsys.readouterr()
    return rc, out.out, out.err


@pytest.mark.parametrize("system", SYSTEMS, ids=["system1_ainstec", "system2_d455"])
def test_calibrate_finds_a_perturbed_camera_mount(system: Path, tmp_path: Path, capsys):
    out = tmp_path / "calibrated.yaml"
    rc, stdout, stderr = _run(["--config", str(system), "--sim", "--poses", "12", "--out", str(out),
                               "--perturb-mm", "10", "--perturb-deg", "2", "--seed", "3",
                               "--speed", "inf", "--json"], capsys)
    assert rc == 0, stderr
    result = json.loads(stdout)
    assert result["n_poses"] == result["n_used"] == 12
    assert result["translation_error_mm"] < 1.0 and result["rotation_error_deg"] < 0.1
    assert result["correction_mm"] == pytest.approx(10.0, abs=1.0)
    assert result["correction_deg"] == pytest.approx(2.0, abs=0.1)
    assert result["residual_rms_mm"] < 0.5 and len(result["residuals_mm"]) == 12
    assert "residual RMS" in stderr and len(re.findall(r"pose +\d+: residual", stderr)) == 12
    written = T_base_cam_of(load_system(out))
    assert np.allclose(written[:3, :3], result["T_base_cam"]["R"], atol=1e-5)
    assert np.allclose(written[:3, 3], result["T_base_cam"]["T"], atol=1e-5)
    text = out.read_text()
    assert "residual RMS" in text and "# Hand-eye calibration (paper eq. 3)" in text


def test_calibrate_through_the_real_drivers_against_the_emulators(tmp_path: Path, capsys):
    """Elite JSON-RPC arm driver and AiNSTEC SDK camera driver on loopback, the camera
    emulator mounted 10 mm / 2° away from what the system file says."""
    cfg = load_system(SYSTEMS[0])
    T_guess = T_base_cam_of(cfg)
    T_true = perturbed_mount(T_guess, 0.01, math.radians(2.0), np.random.default_rng(7))
    true_file = tmp_path / "true.yaml"
    true_file.write_text(calibrated_text(cfg, true_file, T_true, ["the emulator's mount"]))
    with start_emulators(load_system(true_file), scenario=1, seed=0, speed_factor=50.0,
                         vendor_ports=False) as emulated:
        target = mount_sphere(emulated.sim, RADIUS_M, TARGET.c_tcp_m)
        wired = load_system(emulated.write_config(tmp_path / "emulated.yaml"))
        guess_file = tmp_path / "guess.yaml"
        guess_file.write_text(calibrated_text(wired, guess_file, T_guess, ["the old calibration"]))
        out = tmp_path / "calibrated.yaml"
        rc, stdout, stderr = _run(["--config", str(guess_file), "--poses", "6", "--out", str(out),
                                   "--settle-s", "0", "--json"], capsys)
        assert emulated.sim.held_obj_id == target.obj_id  # the gripper was left alone
    assert rc == 0, stderr
    result = json.loads(stdout)
    assert result["sim"] is False and result["translation_error_mm"] is None
    err_mm, err_deg = pose_difference(T_base_cam_of(load_system(out)), T_true)
    assert err_mm < 1.0 and err_deg < 0.1


def test_calibrated_text_changes_only_the_hand_eye_block(config_copy: Path):
    cfg = load_system(config_copy / "system2.yaml")
    T = _random_pose(np.random.default_rng(5))
    out = config_copy / "system2_calibrated.yaml"
    new = calibrated_text(cfg, out, T, ["a note"]).splitlines()
    old = (config_copy / "system2.yaml").read_text().splitlines()
    changed = [line for line in new if line not in old]
    assert changed[0].strip() == "# a note" and len(changed) == 3  # note, R, T
    assert sum(1 for line in old if line not in new) == 2  # the old R and T
    out.write_text("\n".join(new) + "\n")
    assert np.allclose(T_base_cam_of(load_system(out)), T, atol=1e-5)


def test_calibrate_refuses_to_overwrite_the_input_or_an_existing_file(config_copy: Path, capsys):
    system = config_copy / "system1.yaml"
    before = system.read_text()
    rc, _, err = _run(["--config", str(system), "--sim", "--poses", "12", "--out", str(system),
                       "--force"], capsys)
    assert rc == 2 and "is the input system file" in err
    assert system.read_text() == before
    existing = config_copy / "old.yaml"
    existing.write_text("keep me\n")
    rc, _, err = _run(["--config", str(system), "--sim", "--poses", "12", "--out", str(existing)],
                      capsys)
    assert rc == 2 and "already exists" in err and existing.read_text() == "keep me\n"


@pytest.mark.parametrize("extra, message", [
    (["--poses", "2"], "--poses must be between 6 and 200, got 2"),
    (["--poses", "-1"], "--poses must be between 6 and 200, got -1"),
    (["--poses", "12", "--perturb-mm", "10"], "only apply with --sim"),
])
def test_calibrate_rejects_bad_arguments_clearly(extra, message, tmp_path: Path, capsys):
    rc, _, err = _run(["--config", str(SYSTEMS[0]), "--out", str(tmp_path / "x.yaml"), *extra], capsys)
    assert rc == 2 and message in err
    assert not (tmp_path / "x.yaml").exists()
