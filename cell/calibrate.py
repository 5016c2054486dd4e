"""`cell calibrate`: eye-to-hand calibration (paper eq. 3: p_base = R p_cam + T) with a
sphere on the flange.

Target: a matte sphere, 40 mm in diameter by default (`--sphere-diameter-mm`), whose centre
sits at a known offset `c_tcp` in the TCP frame (default 50 mm beyond the TCP along the
tool axis, `--sphere-offset-mm X Y Z`). The arm carries it through N poses; each capture
gives the sphere centre p_cam (perception.sphere), the arm gives T_base_tcp, so
p_base = T_base_tcp · c_tcp. T_base_cam is the rigid transform (no scale) that best maps
the p_cam onto the p_base: Kabsch/Umeyama, i.e. the SVD of the centred cross-covariance.

Poses: sphere centres from a scrambled Halton sequence over the pick area (which the
camera is set up to see) from MIN_CENTRE_HEIGHT_M above the floor to the workspace top, so
they spread in x, y and z; tool axes tilted TILT_RANGE_DEG from straight down at random
azimuth and roll. A candidate is kept only if: its TCP is inside the workspace box; the
configured T_base_cam (the initial guess) puts the sphere inside the image with a
margin for the guess's error and inside the depth range; the line of sight from the camera
to the sphere makes MIN_SIGHT_ANGLE_DEG or more with the direction from the sphere to the
flange (the gripper and flange do not hide the sphere); IK reaches it; and the joint moves
to it from the previous pose and back to the start keep the links and the sphere clear of
the workspace floor and the joints clear of the camera (clearance_problem), and pass the
arm's own safety check. The arm then runs through the poses with `Arm.execute` (which
checks every trajectory again) and returns to where it started.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from cell.config import ConfigError, SystemConfig, load_system
from hal.errors import DeviceError
from motion.errors import MotionError
from perception.sphere import SphereNotFound, find_sphere

if TYPE_CHECKING:
    from cell.wiring import Devices
    from hal.specs import CameraSpec
    from motion.robot import RobotModel
    from motion.safety import SafetyLimits
    from motion.types import JointTrajectory

# Kinematics, planning and device wiring (pinocchio, ruckig, scipy) are imported where they
# are used: `cell` builds every subcommand's parser, this one included, on each start, and
# operator commands such as `cell estop` must start fast.

DEFAULT_DIAMETER_MM = 40.0
DEFAULT_OFFSET_MM = (0.0, 0.0, 50.0)
MIN_POSES, MAX_POSES = 6, 200  # 3 points fix R, T exactly; residuals need more
LINK_CLEARANCE_M = 0.08  # joint origins above the floor: a link's radius (~6 cm) + 2 cm
TARGET_CLEARANCE_M = 0.05  # the sphere's surface above the floor
CAMERA_CLEARANCE_M = 0.2  # joint origins from the camera (its believed position)
MIN_CENTRE_HEIGHT_M = 0.12  # lowest sphere centre above the workspace floor
XY_INSET_M = 0.02  # sampled centres stay this far inside the pick area
TILT_RANGE_DEG = (20.0, 80.0)  # tool axis from straight down
MIN_SIGHT_ANGLE_DEG = 45.0  # between the line of sight and the sphere-to-flange direction
VIEW_MARGIN = 0.1  # image fraction kept free at each border for the initial guess's error
DEPTH_MARGIN_M = 0.05  # inside the camera's depth range
CANDIDATES_PER_POSE = 40  # give up after this many rejected candidates per wanted pose
ORIENTATIONS_PER_POSITION = 60  # drawn per sampled centre; the cheap checks reject most
IK_TRIES_PER_POSITION = 3
IK_RESTARTS = 4  # random restarts after the seed: an unreachable pose costs each one
SETTLE_S = 0.5  # a real arm rests this long after a move before the capture
SEARCH_RADIUS_M = 0.08  # the guess may be off by up to ~search radius − sphere radius
_TRAJ_CHECK_STRIDE = 4  # clearance is checked on every 4th sample (≤ 32 ms of motion apart)


class CalibrationError(RuntimeError):
    """Calibration could not run or could not produce a trustworthy result."""


@dataclass(frozen=True)
class SphereTarget:
    radius_m: float
    c_tcp_m: np.ndarray  # centre in the TCP frame

    def centre_base(self, T_base_tcp: np.ndarray) -> np.ndarray:
        return T_base_tcp[:3, :3] @ self.c_tcp_m + T_base_tcp[:3, 3]


@dataclass(frozen=True)
class CalibrationPose:
    T_base_tcp: np.ndarray
    q_rad: np.ndarray


@dataclass(frozen=True)
class Observation:
    pose: int  # 1-based index of the pose
    T_base_tcp: np.ndarray  # measured after the move
    p_base: np.ndarray  # sphere centre from the arm
    p_cam: np.ndarray | None  # sphere centre from the camera; None when not found
    reason: str = ""  # why it was not found


# ---------------------------------------------------------------- solving
def kabsch(p_cam: np.ndarray, p_base: np.ndarray) -> np.ndarray:
    """T_base_cam (4×4) minimising Σ‖R p_cam + T − p_base‖² over rotations R and
    translations T (Kabsch/Umeyama without scale). Needs ≥ 3 non-collinear pairs."""
    a, b = np.asarray(p_cam, dtype=float), np.asarray(p_base, dtype=float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] != 3 or len(a) < 3:
        raise ValueError(f"need matching (N ≥ 3, 3) point sets, got {a.shape} and {b.shape}")
    ca, cb = a.mean(axis=0), b.mean(axis=0)
    U, s, Vt = np.linalg.svd((b - cb).T @ (a - ca))
    if s[1] < 1e-9 * max(s[0], 1e-300):
        raise ValueError("the points are (nearly) collinear: the rotation is undetermined")
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])  # a rotation, never a reflection
    T = np.eye(4)
    T[:3, :3] = U @ D @ Vt
    T[:3, 3] = cb - T[:3, :3] @ ca
    return T


def residuals_m(T_base_cam: np.ndarray, p_cam: np.ndarray, p_base: np.ndarray) -> np.ndarray:
    """‖R p_cam + T − p_base‖ per pair."""
    return np.linalg.norm(p_cam @ T_base_cam[:3, :3].T + T_base_cam[:3, 3] - p_base, axis=1)


def pose_difference(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation distance in mm, rotation angle in degrees) between two poses."""
    d_mm = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]) * 1e3)
    R = T_a[:3, :3] @ T_b[:3, :3].T
    axial = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])  # 2 sin θ · axis
    angle = math.atan2(float(np.linalg.norm(axial)), float(np.trace(R)) - 1.0)  # exact near 0
    return d_mm, math.degrees(angle)


# ---------------------------------------------------------------- poses
def _tool_rotation(tilt_rad: float, azimuth_rad: float, roll_rad: float) -> np.ndarray:
    """R_base_tcp: tool z straight down, tilted by `tilt` towards `azimuth`, rolled about itself."""
    def rz(a: float) -> np.ndarray:
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    c, s = math.cos(tilt_rad), math.sin(tilt_rad)
    ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return rz(azimuth_rad) @ ry @ np.diag([1.0, -1.0, -1.0]) @ rz(roll_rad)


def configuration_problem(model: RobotModel, q: np.ndarray, target: SphereTarget,
                          floor_z_m: float, camera_m: np.ndarray) -> str | None:
    """Why joint positions q put a link or the sphere too close to the floor (the workspace
    box's bottom, the table) or a joint too close to the camera, or None. Links are straight
    between joint origins, so their lowest points are joint origins."""
    joints = model.joint_origins(q)[1:]  # joint 1 sits on the base
    z_low = float(joints[:, 2].min()) - floor_z_m
    if z_low < LINK_CLEARANCE_M:
        return (f"joint {int(np.argmin(joints[:, 2])) + 2} is {z_low:.3f} m above the floor "
                f"(need {LINK_CLEARANCE_M} m)")
    z_sphere = target.centre_base(model.fk(q))[2] - target.radius_m - floor_z_m
    if z_sphere < TARGET_CLEARANCE_M:
        return f"the sphere is {z_sphere:.3f} m above the floor (need {TARGET_CLEARANCE_M} m)"
    to_camera = float(np.linalg.norm(joints - camera_m, axis=1).min())
    if to_camera < CAMERA_CLEARANCE_M:
        return f"a joint is {to_camera:.3f} m from the camera (need {CAMERA_CLEARANCE_M} m)"
    return None


def clearance_problem(model: RobotModel, traj: JointTrajectory, target: SphereTarget,
                      floor_z_m: float, camera_m: np.ndarray) -> str | None:
    """configuration_problem along `traj` (every few samples and the last), or None."""
    idx = np.unique(np.append(np.arange(0, len(traj.t_s), _TRAJ_CHECK_STRIDE), len(traj.t_s) - 1))
    for i in idx:
        problem = configuration_problem(model, traj.q_rad[i], target, floor_z_m, camera_m)
        if problem is not None:
            return f"{problem} at t={traj.t_s[i]:.2f} s of the move"
    return None


def _checked_move(model: RobotModel, safety: SafetyLimits, target: SphereTarget,
                  camera_m: np.ndarray, q_from: np.ndarray, q_to: np.ndarray,
                  label: str) -> JointTrajectory:
    """A joint move that passes the arm's safety check and clearance_problem."""
    from motion.trajectory import plan_joint_move

    traj = plan_joint_move(q_from, q_to, model.limits, label=label)
    problem = safety.check_trajectory(traj) or clearance_problem(
        model, traj, target, float(safety.workspace.min_m[2]), camera_m)
    if problem is not None:
        raise MotionError(problem)
    return traj


def in_view(spec: CameraSpec, T_base_cam: np.ndarray, p_base: np.ndarray, radius_m: float) -> bool:
    """True when a sphere at p_base projects inside the image minus the margins and lies
    inside the depth range (with T_base_cam the camera pose believed)."""
    p = np.linalg.inv(T_base_cam) @ np.append(p_base, 1.0)
    z = p[2]
    if not spec.depth_min_m + DEPTH_MARGIN_M + radius_m <= z <= spec.depth_max_m - DEPTH_MARGIN_M:
        return False
    K = spec.intrinsics
    u, v = K.fx * p[0] / z + K.cx, K.fy * p[1] / z + K.cy
    mu = VIEW_MARGIN * K.width_px + K.fx * radius_m / z
    mv = VIEW_MARGIN * K.height_px + K.fy * radius_m / z
    return mu <= u <= K.width_px - 1 - mu and mv <= v <= K.height_px - 1 - mv


def plan_poses(model: RobotModel, safety: SafetyLimits, spec: CameraSpec,
               T_base_cam_guess: np.ndarray, area_min_m: np.ndarray, area_max_m: np.ndarray,
               target: SphereTarget, n: int, q_start: np.ndarray,
               seed: int) -> list[CalibrationPose]:
    """`n` reachable, collision-free poses with the sphere in view, spread over the area
    (x, y from the pick area, z from MIN_CENTRE_HEIGHT_M above the floor to the workspace
    top); see the module docstring for every check."""
    from scipy.stats import qmc

    from motion.ik import solve_ik

    rng = np.random.default_rng(seed)
    floor = float(safety.workspace.min_m[2])
    lo = np.array([*(np.asarray(area_min_m[:2]) + XY_INSET_M), floor + MIN_CENTRE_HEIGHT_M])
    hi = np.array([*(np.asarray(area_max_m[:2]) - XY_INSET_M), float(safety.workspace.max_m[2])])
    halton = qmc.Halton(d=3, scramble=True, seed=seed)
    T_flange_tcp_inv = np.linalg.inv(model.spec.T_flange_tcp)
    cam = T_base_cam_guess[:3, 3]
    q_start = np.asarray(q_start, dtype=float)
    problem = configuration_problem(model, q_start, target, floor, cam)
    if problem is not None:
        raise CalibrationError(f"at the start pose {problem}: jog the arm to a safe start above "
                               "the table first")
    cos_sight = math.cos(math.radians(MIN_SIGHT_ANGLE_DEG))
    tilt = np.radians(TILT_RANGE_DEG)
    poses: list[CalibrationPose] = []
    q_prev = q_start
    for _ in range(CANDIDATES_PER_POSE * n):
        if len(poses) == n:
            break
        centre = lo + halton.random(1)[0] * (hi - lo)
        if not in_view(spec, T_base_cam_guess, centre, target.radius_m):
            continue
        ik_tries = 0
        for _ in range(ORIENTATIONS_PER_POSITION):
            T = np.eye(4)
            T[:3, :3] = _tool_rotation(rng.uniform(*tilt), rng.uniform(-np.pi, np.pi),
                                       rng.uniform(-np.pi, np.pi))
            T[:3, 3] = centre - T[:3, :3] @ target.c_tcp_m
            flange = (T @ T_flange_tcp_inv)[:3, 3]
            sight, to_flange = cam - centre, flange - centre
            if (safety.check_pose(T) is not None or sight @ to_flange
                    > cos_sight * np.linalg.norm(sight) * np.linalg.norm(to_flange)):
                continue  # cheap checks first: orientations are cheap to draw, IK is not
            ik_tries += 1
            try:
                q = solve_ik(model, T, q_prev, restarts=IK_RESTARTS)
                _checked_move(model, safety, target, cam, q_prev, q, "check")
                _checked_move(model, safety, target, cam, q, q_start, "check")
            except MotionError:
                if ik_tries == IK_TRIES_PER_POSITION:
                    break
                continue
            poses.append(CalibrationPose(T, q))
            q_prev = q
            break
    if len(poses) < n:
        raise CalibrationError(
            f"found only {len(poses)} of {n} reachable, collision-free poses with the sphere in "
            f"view (camera guess, pick area and workspace box of the config); ask for fewer "
            f"--poses or check camera.T_base_cam")
    return poses


# ---------------------------------------------------------------- running
def collect(devices: Devices, poses: list[CalibrationPose], target: SphereTarget,
            T_base_cam_guess: np.ndarray, move_timeout_s: float,
            echo: Callable[[str], None], settle_s: float = SETTLE_S,
            search_radius_m: float = SEARCH_RADIUS_M) -> list[Observation]:
    """Move through `poses` (each move safety-checked by Arm.execute), capture, find the
    sphere; then return to the start. A pose whose sphere is not found is kept with its
    reason (and left out of the solve)."""
    arm, model, safety = devices.arm, devices.model, devices.safety
    T_cam_base_guess = np.linalg.inv(T_base_cam_guess)
    q_start = arm.get_joint_positions()
    out: list[Observation] = []

    def move(q: np.ndarray, label: str) -> None:
        traj = _checked_move(model, safety, target, T_base_cam_guess[:3, 3],
                             arm.get_joint_positions(), q, label)
        if not arm.execute(traj, timeout_s=move_timeout_s).completed:
            raise DeviceError(f"move '{label}' was interrupted")

    for i, pose in enumerate(poses, start=1):
        move(pose.q_rad, f"calibration pose {i}")
        if devices.sim is None:
            time.sleep(settle_s)
        frame = devices.camera.capture(timeout_s=5.0)
        T_base_tcp = arm.get_tcp_pose()
        p_base = target.centre_base(T_base_tcp)
        expected = T_cam_base_guess[:3, :3] @ p_base + T_cam_base_guess[:3, 3]
        try:
            fit = find_sphere(frame.depth_m, frame.K, target.radius_m, expected,
                              search_radius_m=search_radius_m, seed=i)
        except SphereNotFound as exc:
            out.append(Observation(i, T_base_tcp, p_base, None, reason=str(exc)))
            echo(f"calibrate: pose {i:2d}/{len(poses)}: sphere not found: {exc}")
            continue
        out.append(Observation(i, T_base_tcp, p_base, fit.centre_cam_m))
        echo(f"calibrate: pose {i:2d}/{len(poses)}: TCP {_fmt(T_base_tcp[:3, 3])} m, sphere "
             f"{fit.n_points} points, radius {fit.radius_free_m * 1e3:.2f} mm, p_cam "
             f"{_fmt(fit.centre_cam_m)} m")
    move(q_start, "back to start")
    return out


def _fmt(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.4f}" for x in v) + ")"


# ---------------------------------------------------------------- the new system file
def _content_indent(line: str) -> int | None:
    """Indentation of a line holding a key or value; None for blank and comment lines."""
    stripped = line.lstrip(" ")
    return None if not stripped.strip() or stripped.startswith("#") else len(line) - len(stripped)


def _key_span(lines: list[str], path: tuple[str, ...]) -> tuple[int, int, int] | None:
    """(first line, end line, indent) of the block-style mapping entry at `path`, or None."""
    lo, hi = 0, len(lines)
    for depth, key in enumerate(path):
        indents = [d for d in map(_content_indent, lines[lo:hi]) if d is not None]
        if not indents:
            return None
        child = min(indents)
        start = next((i for i in range(lo, hi) if _content_indent(lines[i]) == child
                      and re.match(rf"{re.escape(key)}\s*:", lines[i].lstrip(" "))), None)
        if start is None:
            return None
        end = start + 1
        while end < hi and (_content_indent(lines[end]) is None or _content_indent(lines[end]) > child):
            end += 1
        while end > start + 1 and not lines[end - 1].strip():
            end -= 1  # trailing blank lines belong to what follows
        while end > start + 1 and lines[end - 1].lstrip().startswith("#") and (
                len(lines[end - 1]) - len(lines[end - 1].lstrip(" ")) <= child):
            end -= 1  # so do comments at the next key's level
        if depth == len(path) - 1:
            return start, end, child
        lo, hi = start + 1, end
    return None


def _relative_ref(value: str, src_dir: Path, out_dir: Path) -> str:
    """A path relative to src_dir re-expressed relative to out_dir (absolute stays)."""
    if Path(value).is_absolute():
        return value
    target = (src_dir / value).resolve()
    try:
        return os.path.relpath(target, out_dir.resolve())
    except ValueError:  # another drive
        return str(target)


def _rewrite_path(lines: list[str], path: tuple[str, ...], src_dir: Path, out_dir: Path) -> bool:
    """Re-express the one-line path value at `path` for out_dir; False when there is none."""
    span = _key_span(lines, path)
    if span is None:
        return False
    m = re.match(rf"(\s*{path[-1]}:\s*)(['\"]?)([^'\"#\s]+)\2(.*)$", lines[span[0]])
    if m:
        lines[span[0]] = m.group(1) + _relative_ref(m.group(3), src_dir, out_dir) + m.group(4)
    return True


def _replace_boxes(lines: list[str], boxes: dict[str, tuple[np.ndarray, np.ndarray]],
                   src: Path) -> None:
    """Replace the top-level min/max box entries named in `boxes` (pick_area, workspace)."""
    for key, (lo, hi) in boxes.items():
        span = _key_span(lines, (key,))
        if span is None:
            raise CalibrationError(f"{src}: no block-style {key} entry to replace")
        start, end, ind = span
        pad = " " * ind
        lines[start:end] = [f"{pad}{key}:", f"{pad}  min: [{', '.join(f'{x:.4f}' for x in lo)}]",
                            f"{pad}  max: [{', '.join(f'{x:.4f}' for x in hi)}]"]


def calibrated_text(cfg: SystemConfig, out: Path, T_base_cam: np.ndarray, comment: list[str],
                    boxes: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> str:
    """The system file's text with camera.T_base_cam replaced (comments kept, `comment`
    lines above the new value) and the `boxes` given (name → (min, max)); folder
    references re-expressed for out's folder."""
    src = Path(cfg.path)
    lines = src.read_text(encoding="utf-8").splitlines()
    if boxes:
        _replace_boxes(lines, boxes, src)
    span = _key_span(lines, ("camera", "T_base_cam"))
    if span is None:
        raise CalibrationError(f"{src}: no block-style camera.T_base_cam entry to replace")
    start, end, ind = span
    pad = " " * ind
    R, t = T_base_cam[:3, :3], T_base_cam[:3, 3]
    rows = ", ".join("[" + ", ".join(f"{x:.6f}" for x in row) + "]" for row in R)
    block = ([f"{pad}# {c}" for c in comment] + [f"{pad}T_base_cam:", f"{pad}  R: [{rows}]",
             f"{pad}  T: [{', '.join(f'{x:.5f}' for x in t)}]"])
    lines[start:end] = block
    src_dir, out_dir = src.resolve().parent, out.resolve().parent
    if src_dir != out_dir:
        _rewrite_path(lines, ("perception", "checkpoint"), src_dir, out_dir)
        if not _rewrite_path(lines, ("models_dir",), src_dir, out_dir):
            name = _key_span(lines, ("name",))
            lines.insert(name[1] if name is not None else 0,
                         f"models_dir: {_relative_ref('.', src_dir, out_dir)}  # the device model "
                         f"files beside {src.name}")
    return "\n".join(lines) + "\n"


def check_out_path(cfg: SystemConfig, out: Path, force: bool) -> None:
    """Refuse the input file itself (always) and an existing file (unless force)."""
    if out.resolve() == Path(cfg.path).resolve():
        raise CalibrationError(f"--out {out} is the input system file; calibration writes a new "
                               "file (copy it over the old one once you have checked it)")
    if out.exists() and not force:
        raise CalibrationError(f"--out {out} already exists; give another name or --force")


def write_calibrated(cfg: SystemConfig, out: Path, T_base_cam: np.ndarray, comment: list[str],
                     force: bool, boxes: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> None:
    """Write the new system file and check that it loads with the new T_base_cam."""
    from cell.wiring import T_base_cam_of

    check_out_path(cfg, out, force)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_name(out.name + ".partial")  # beside out: same relative references
    partial.write_text(calibrated_text(cfg, out, T_base_cam, comment, boxes), encoding="utf-8")
    try:
        written = T_base_cam_of(load_system(partial))
    except ConfigError as exc:
        partial.unlink()
        raise CalibrationError(f"the new file would not load, nothing written: {exc}") from exc
    if not np.allclose(written, T_base_cam, atol=1e-5):
        partial.unlink()
        raise CalibrationError("the new file did not read back the calibrated T_base_cam; "
                               "nothing written")
    os.replace(partial, out)


# ---------------------------------------------------------------- command line
def add_calibrate_parser(subparsers) -> argparse.ArgumentParser:
    c = subparsers.add_parser("calibrate", help="hand-eye calibration (eye-to-hand) with a "
                              "sphere on the flange; writes a new system file")
    c.add_argument("--config", required=True)
    c.add_argument("--sim", action="store_true", help="calibrate the simulated twins")
    c.add_argument("--poses", type=int, required=True,
                   help=f"number of poses ({MIN_POSES}-{MAX_POSES})")
    c.add_argument("--out", required=True, help="the new system file (never the input)")
    c.add_argument("--force", action="store_true", help="overwrite --out if it exists")
    c.add_argument("--sphere-diameter-mm", type=float, default=DEFAULT_DIAMETER_MM)
    c.add_argument("--sphere-offset-mm", type=float, nargs=3, default=list(DEFAULT_OFFSET_MM),
                   metavar=("X", "Y", "Z"), help="sphere centre in the TCP frame")
    c.add_argument("--seed", type=int, default=0, help="pose sampling (and --sim perturbation/noise)")
    c.add_argument("--perturb-mm", type=float, default=0.0,
                   help="--sim: move the twin's true camera mount this far from the config's")
    c.add_argument("--perturb-deg", type=float, default=0.0,
                   help="--sim: turn the twin's true camera mount this much")
    c.add_argument("--speed", type=float, help="--sim: speed factor (default: the config's)")
    c.add_argument("--settle-s", type=float, default=SETTLE_S,
                   help="hardware: rest after each move before the capture")
    c.add_argument("--json", action="store_true", help="print one JSON object")
    c.set_defaults(func=cmd_calibrate)
    return c


def _argument_problem(args) -> str | None:
    if not MIN_POSES <= args.poses <= MAX_POSES:
        return f"--poses must be between {MIN_POSES} and {MAX_POSES}, got {args.poses}"
    if not args.sphere_diameter_mm > 0:
        return f"--sphere-diameter-mm must be positive, got {args.sphere_diameter_mm}"
    if not args.sim and (args.perturb_mm or args.perturb_deg or args.speed is not None):
        return "--perturb-mm, --perturb-deg and --speed only apply with --sim"
    if args.perturb_mm < 0 or args.perturb_deg < 0 or args.settle_s < 0:
        return "--perturb-mm, --perturb-deg and --settle-s must not be negative"
    return None


def calibrate(cfg: SystemConfig, args, echo: Callable[[str], None]) -> dict:
    """Run the calibration of `args` (see add_calibrate_parser) and write --out."""
    from cell.wiring import T_base_cam_of, build_devices, camera_spec_of, pick_area_of

    out = Path(args.out)
    check_out_path(cfg, out, args.force)  # before anything moves
    target = SphereTarget(args.sphere_diameter_mm / 2e3, np.asarray(args.sphere_offset_mm) / 1e3)
    T_guess = T_base_cam_of(cfg)
    s = cfg.system
    devices = build_devices(cfg, sim=args.sim, scenario=s.sim.scenario, seed=args.seed,
                            speed_factor=args.speed if args.speed is not None else s.sim.speed_factor)
    T_true = None
    if args.sim:
        from simulators.calibration_target import mount_sphere, perturbed_mount
        from simulators.camera_twin import SimCamera

        T_true = perturbed_mount(T_guess, args.perturb_mm / 1e3, math.radians(args.perturb_deg),
                                 np.random.default_rng([args.seed, 5]))
        devices.camera = SimCamera(camera_spec_of(cfg), T_true, {}, devices.sim)
        mount_sphere(devices.sim, target.radius_m, target.c_tcp_m)
    area = pick_area_of(cfg)
    try:
        # Not the gripper: initialising it opens the jaws, which may hold the sphere's stem.
        for device in (devices.arm, devices.camera):
            device.connect(10.0)
        poses = plan_poses(devices.model, devices.safety, camera_spec_of(cfg), T_guess, area.min_m,
                           area.max_m, target, args.poses, devices.arm.get_joint_positions(), args.seed)
        centres = np.array([target.centre_base(p.T_base_tcp) for p in poses])
        span = ", ".join(f"{a} {lo:.3f}..{hi:.3f}"
                         for a, lo, hi in zip("xyz", centres.min(0), centres.max(0)))
        echo(f"calibrate: {s.name}: {len(poses)} poses planned, sphere "
             f"Ø{args.sphere_diameter_mm:g} mm at {_fmt(target.c_tcp_m)} m in the TCP frame; "
             f"centres span {span} m")
        obs = collect(devices, poses, target, T_guess, s.cell.move_timeout_s, echo,
                      settle_s=args.settle_s)
    except KeyboardInterrupt:
        devices.arm.stop()
        raise CalibrationError("interrupted: the arm was stopped where it was; nothing written")
    finally:
        devices.close()
    used = [o for o in obs if o.p_cam is not None]
    if len(used) < MIN_POSES:
        raise CalibrationError(f"the sphere was found in only {len(used)} of {len(obs)} poses "
                               f"(need {MIN_POSES}); see the reasons above")
    p_cam = np.array([o.p_cam for o in used])
    p_base = np.array([o.p_base for o in used])
    T = kabsch(p_cam, p_base)
    res = residuals_m(T, p_cam, p_base)
    for o, r in zip(used, res):
        echo(f"calibrate: pose {o.pose:2d}: residual {r * 1e3:.3f} mm")
    rms, worst = float(np.sqrt(np.mean(res**2))), float(res.max())
    corr_mm, corr_deg = pose_difference(T, T_guess)
    echo(f"calibrate: residual RMS {rms * 1e3:.3f} mm, max {worst * 1e3:.3f} mm over {len(used)} "
         f"poses; correction to the config: {corr_mm:.2f} mm, {corr_deg:.3f} deg")
    stamp = time.strftime("%Y-%m-%d %H:%M:%S")
    write_calibrated(cfg, out, T, [
        f"Calibrated by `cell calibrate` {stamp} from {cfg.path}"
        + (" (simulated twins):" if args.sim else ":"),
        f"{len(used)} sphere poses, residual RMS {rms * 1e3:.3f} mm, max {worst * 1e3:.3f} mm; "
        f"moved {corr_mm:.2f} mm / {corr_deg:.3f} deg from the previous value.",
    ], args.force)
    echo(f"calibrate: wrote {out}; check it, then copy it over {cfg.path}")
    result = {
        "system": s.name, "sim": bool(args.sim), "n_poses": len(obs), "n_used": len(used),
        "residual_rms_mm": round(rms * 1e3, 4), "residual_max_mm": round(worst * 1e3, 4),
        "residuals_mm": [round(float(r) * 1e3, 4) for r in res],
        "not_found": [{"pose": o.pose, "reason": o.reason} for o in obs if o.p_cam is None],
        "correction_mm": round(corr_mm, 4), "correction_deg": round(corr_deg, 5),
        "translation_error_mm": None, "rotation_error_deg": None,
        "T_base_cam": {"R": np.round(T[:3, :3], 6).tolist(), "T": np.round(T[:3, 3], 6).tolist()},
        "out": str(out),
    }
    if T_true is not None:
        err_mm, err_deg = pose_difference(T, T_true)
        result["translation_error_mm"] = round(err_mm, 4)
        result["rotation_error_deg"] = round(err_deg, 5)
    return result


def cmd_calibrate(args) -> int:
    from cell.cli import EXIT_CONFIG, EXIT_FAILED, EXIT_OK, _load, _print_problems

    problem = _argument_problem(args)
    if problem is not None:
        print(f"cell calibrate: {problem}", file=sys.stderr)
        return EXIT_CONFIG
    cfg, err = _load(args.config)
    if err is not None:
        _print_problems(f"{args.config}: invalid, nothing moved", err)
        return EXIT_CONFIG
    try:
        check_out_path(cfg, Path(args.out), args.force)
    except CalibrationError as exc:
        print(f"cell calibrate: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    stream = sys.stderr if args.json else sys.stdout

    def echo(line: str) -> None:
        print(line, file=stream, flush=True)

    try:
        result = calibrate(cfg, args, echo)
    except CalibrationError as exc:
        print(f"cell calibrate: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except (DeviceError, MotionError, ValueError) as exc:
        print(f"cell calibrate: stopped: {type(exc).__name__}: {exc}", file=sys.stderr)
        return EXIT_FAILED
    if args.json:
        print(json.dumps(result))
    return EXIT_OK
