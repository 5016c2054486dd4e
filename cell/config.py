"""System configuration: YAML files validated by pydantic, resolved into device specs.

A system file (configs/systemN.yaml) names each device by `model:` (resolved to
configs/robots/, configs/cameras/, configs/grippers/) and `driver:` (a HAL registry name).
Every problem in every file is collected and reported as
`file: key.path[i]: expected ..., found ...`; unknown keys are errors.

Nothing that could switch a safeguard off gets through: every number is finite (YAML's
.nan and .inf are refused everywhere), values that bound motion or waiting (heights,
speeds, timeouts) have documented caps, joint limits stay within the robot model's
datasheet (motion/datasheets.py), the workspace box within the arm's reach, boxes and
ranges are ordered, each driver's `options:` match its schema (hal/options.py), the
network weights load, and every file is read by the bounded loader of
perception/safe_yaml.py (size, node and alias caps; unreadable files are reported).
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass, fields, replace
from functools import lru_cache
from itertools import product
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (BaseModel, Field, TypeAdapter, ValidationError, create_model,
                      field_validator, model_validator)

from hal import registry
from hal.errors import UnknownDriver
from hal.options import STRICT, FilePath, Host, Text
from motion.datasheets import bounds_for, limit_violations, reach_sphere
from motion.types import LinkGeometry
from perception.safe_yaml import YamlRefused, load_yaml_file
from perception.types import PerceptionParams

# Caps on values that bound motion, waiting or geometry. Each is far above any sensible
# setting and far below what would disable the safeguard it feeds.
MAX_CELL_M = 10.0  # |coordinate| of any pose or box in the base frame: a cell is a few metres
MAX_LINK_M = 2.0  # |component| of a joint-origin or TCP offset: a 6-axis arm's link
MAX_HEIGHT_M = 0.5  # approach / lift heights above an object
MAX_TCP_SPEED_M_S = 1.0  # collaborative picking; faster needs its own risk assessment
MAX_MOVE_TIMEOUT_S = 600.0  # a silent controller faults the run within 10 minutes
MAX_DEPTH_M = 20.0  # far end of a depth camera's range
MAX_IMAGE_PX = 16384  # image width or height
MAX_CAPTURE_S = 10.0  # one capture (exposure to last byte); slower is a stalled camera
MAX_GRIPPER_M = 0.5  # gripper opening and pad sizes
MAX_CAPSULE_M = 0.5  # radius of a link or gripper capsule (robot geometry)
MAX_CLOSE_TIME_S = 10.0
MAX_GRIP_FORCE_N = 1000.0  # parallel jaws (datasheets: 2F-85 20-235 N, AG-95 45-160 N)
MAX_PERCEPTION_M = 1.0  # any perception length (voxel, radii, distances): the pick area is < 1 m
MAX_PERCEPTION_COUNT = 100_000  # neighbour counts and minimum point counts

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec6 = Annotated[list[float], Field(min_length=6, max_length=6)]
Pos = Annotated[float, Field(gt=0)]
Coord = Annotated[float, Field(ge=-MAX_CELL_M, le=MAX_CELL_M)]
Point3 = Annotated[list[Coord], Field(min_length=3, max_length=3)]
Offset3 = Annotated[list[Annotated[float, Field(ge=-MAX_LINK_M, le=MAX_LINK_M)]],
                    Field(min_length=3, max_length=3)]
Angles3 = Annotated[list[Annotated[float, Field(ge=-2 * math.pi, le=2 * math.pi)]],
                    Field(min_length=3, max_length=3)]
# A device model is a file name in configs/<kind>/: no path separators, no leading dot.
ModelName = Annotated[str, Field(pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$", max_length=64)]
_MODEL_NAME = TypeAdapter(ModelName)


def _upto(limit: float):
    """The type of a positive number at most `limit`."""
    return Annotated[float, Field(gt=0, le=limit)]


class Strict(BaseModel):
    model_config = STRICT  # unknown keys are errors; NaN and ±inf are refused


# ---------------------------------------------------------------- device model files
class JointOriginCfg(Strict):
    xyz: Offset3
    rpy: Angles3 = [0.0, 0.0, 0.0]


class KinematicsCfg(Strict):
    joints: Annotated[list[JointOriginCfg], Field(min_length=6, max_length=6)]
    tcp: JointOriginCfg


class LimitsCfg(Strict):
    position_lower: Vec6
    position_upper: Vec6
    velocity: Annotated[list[Pos], Field(min_length=6, max_length=6)]
    acceleration: Annotated[list[Pos], Field(min_length=6, max_length=6)]
    jerk: Annotated[list[Pos], Field(min_length=6, max_length=6)]

    @model_validator(mode="after")
    def _lower_below_upper(self):
        for i, (lo, hi) in enumerate(zip(self.position_lower, self.position_upper)):
            if lo >= hi:
                raise ValueError(f"position_lower[{i}] = {lo} must be below position_upper[{i}] = {hi}")
        return self


_GEOMETRY = LinkGeometry()  # defaults of a robot file without `geometry:`


class LinkCapsuleCfg(Strict):
    """Capsule around link i (frame i -> joint i + 1), its tube offset_m along joint i's
    axis (motion.types.LinkGeometry)."""

    radius_m: _upto(MAX_CAPSULE_M)
    offset_m: Annotated[float, Field(ge=-MAX_LINK_M, le=MAX_LINK_M)] = 0.0


class ToolCapsuleCfg(Strict):
    """Gripper capsules: body from the flange to length_m (default 70 % of the way to the
    TCP) along the flange->TCP direction, then a finger either side of the TCP
    (motion.types.LinkGeometry)."""

    radius_m: _upto(MAX_CAPSULE_M) = _GEOMETRY.tool_radius_m
    length_m: Annotated[float, Field(ge=0, le=MAX_LINK_M)] | None = None
    fingers_radius_m: _upto(MAX_CAPSULE_M) = _GEOMETRY.fingers_radius_m
    fingers_spread_m: Annotated[float, Field(ge=0, le=MAX_CAPSULE_M)] = _GEOMETRY.fingers_spread_m
    fingers_reach_m: Annotated[float, Field(ge=0, le=MAX_CAPSULE_M)] = _GEOMETRY.fingers_reach_m


class GeometryCfg(Strict):
    links: Annotated[list[LinkCapsuleCfg], Field(min_length=6, max_length=6)] = [
        LinkCapsuleCfg(radius_m=r, offset_m=o)
        for r, o in zip(_GEOMETRY.link_radius_m, _GEOMETRY.link_offset_m)]
    tool: ToolCapsuleCfg = ToolCapsuleCfg()


class RobotFile(Strict):
    model: ModelName
    vendor: Text = ""
    kinematics: KinematicsCfg
    limits: LimitsCfg
    home: Vec6
    # Link and gripper capsules (visibility, rendering); defaults when absent.
    geometry: GeometryCfg = GeometryCfg()
    driver_defaults: dict[str, Any] = {}

    @model_validator(mode="after")
    def _home_within_limits(self):
        lim = self.limits
        for i, q in enumerate(self.home):
            if not lim.position_lower[i] <= q <= lim.position_upper[i]:
                raise ValueError(f"home[{i}] = {q} rad is outside the joint limits")
        return self

    @model_validator(mode="after")
    def _tool_before_tcp(self):
        length, reach = self.geometry.tool.length_m, math.dist(self.kinematics.tcp.xyz, (0, 0, 0))
        if length is not None and length > reach + 1e-9:
            raise ValueError(f"geometry.tool.length_m = {length} m must not pass the TCP "
                             f"({reach:.3f} m from the flange)")
        return self


class ResolutionCfg(Strict):
    width: Annotated[int, Field(gt=0, le=MAX_IMAGE_PX)]
    height: Annotated[int, Field(gt=0, le=MAX_IMAGE_PX)]


class IntrinsicsCfg(Strict):
    fx: _upto(1e5)  # pixels; 1e5 px is a 100x telephoto on a 1 k image
    fy: _upto(1e5)
    cx: float  # inside the image: checked against the resolution in _camera_problems
    cy: float


class NoiseCfg(Strict):
    relative_sigma: Annotated[float, Field(ge=0, le=1)] = 0.0
    quadratic_sigma_per_m: Annotated[float, Field(ge=0, le=1)] = 0.0
    quantum_m: Annotated[float, Field(ge=0, le=0.1)] = 0.0
    edge_jump_m: _upto(1.0) = 0.01
    edge_dropout_prob: Annotated[float, Field(ge=0, le=1)] = 0.0
    hole_fraction: Annotated[float, Field(ge=0, le=0.5)] = 0.0
    hole_radius_px: Annotated[int, Field(ge=1, le=1000)] = 3


class ArtefactsCfg(Strict):
    """The twin's device artefacts under realism `sensor` (hal.specs.DepthArtefacts)."""

    flying_prob: Annotated[float, Field(ge=0, le=1)] = 0.0
    flying_width_px: Annotated[int, Field(ge=1, le=20)] = 2
    flying_jump_m: _upto(1.0) = 0.01
    stereo_baseline_m: Annotated[float, Field(ge=-1, le=1)] = 0.0
    speckle_density: Annotated[float, Field(ge=0, le=0.1)] = 0.0
    speckle_radius_px: Annotated[int, Field(ge=1, le=50)] = 2
    dark_albedo: Annotated[float, Field(ge=0, le=1)] = 0.0
    projector_offset_m: Annotated[list[Annotated[float, Field(ge=-1, le=1)]],
                                  Field(min_length=3, max_length=3)] = [0.0, 0.0, 0.0]
    specular_exponent: Annotated[float, Field(ge=0, le=1e4)] = 0.0
    specular_saturation: _upto(100.0) = 1.0


class CameraFile(Strict):
    model: ModelName
    vendor: Text = ""
    resolution: ResolutionCfg
    intrinsics: IntrinsicsCfg
    depth_range_m: Annotated[list[_upto(MAX_DEPTH_M)], Field(min_length=2, max_length=2)]
    has_color: bool = True
    noise: NoiseCfg = NoiseCfg()
    artefacts: ArtefactsCfg = ArtefactsCfg()  # optional: none unless given
    # Seconds one capture takes, exposure to frame (the controller's simulated clock
    # counts it; a capture during the carry hides it).
    capture_time_s: Annotated[float, Field(ge=0, le=MAX_CAPTURE_S)] = 0.0
    driver_defaults: dict[str, Any] = {}

    @model_validator(mode="after")
    def _range_ordered(self):
        if self.depth_range_m[0] >= self.depth_range_m[1]:
            raise ValueError(f"depth_range_m {self.depth_range_m} must be [near, far] with near < far")
        return self


class GripperFile(Strict):
    model: ModelName
    vendor: Text = ""
    max_opening_m: _upto(MAX_GRIPPER_M)
    min_width_m: Annotated[float, Field(ge=0, le=MAX_GRIPPER_M)] = 0.002
    finger_depth_m: _upto(MAX_GRIPPER_M) = 0.04
    finger_width_m: _upto(MAX_GRIPPER_M) = 0.02
    finger_thickness_m: _upto(MAX_GRIPPER_M) = 0.008
    # Collision geometry for grasp planning (perception.grasp_planner): the palm's
    # underside finger_length_m above the fingertips, its footprint palm_width_m (across
    # the jaws) x palm_thickness_m (along them), collision_clearance_m around every box.
    finger_length_m: _upto(MAX_GRIPPER_M) = 0.06
    palm_width_m: _upto(MAX_GRIPPER_M) = 0.12
    palm_thickness_m: _upto(MAX_GRIPPER_M) = 0.06
    collision_clearance_m: Annotated[float, Field(ge=0, le=0.05)] = 0.003
    close_time_s: _upto(MAX_CLOSE_TIME_S) = 0.6
    # Grip force (N) the jaws squeeze with; the physics twin (sim.physics: mujoco) uses it.
    grip_force_n: _upto(MAX_GRIP_FORCE_N) = 60.0
    driver_defaults: dict[str, Any] = {}

    @model_validator(mode="after")
    def _min_below_max(self):
        # A closed width below min_width_m means "nothing held": at or above the opening,
        # every grasp would count as a miss.
        if self.min_width_m >= self.max_opening_m:
            raise ValueError(f"min_width_m = {self.min_width_m} must be below max_opening_m = "
                             f"{self.max_opening_m}")
        if self.finger_length_m < self.finger_depth_m:  # the pads are part of the fingers
            raise ValueError(f"finger_length_m = {self.finger_length_m} must be at least "
                             f"finger_depth_m = {self.finger_depth_m}")
        return self


# ---------------------------------------------------------------- system file
class DeviceRef(Strict):
    model: ModelName
    driver: Annotated[str, Field(min_length=1, max_length=64)]
    options: dict[str, Any] = {}  # checked against the driver's Options in _options_problems


class HandEyeCfg(Strict):
    """Paper eq. 3 for column vectors: p_base = R @ p_cam + T."""

    R: Annotated[list[Vec3], Field(min_length=3, max_length=3)]
    T: Point3

    @field_validator("R")
    @classmethod
    def _rotation(cls, R):
        m = np.asarray(R, dtype=float)
        err = float(np.abs(m.T @ m - np.eye(3)).max())
        if err > 1e-3 or np.linalg.det(m) < 0:
            raise ValueError(
                f"R must be a rotation matrix (orthonormal, det +1); found |RᵀR − I| = {err:.2g}, det = {np.linalg.det(m):.3f}"
            )
        return R


class CameraRef(DeviceRef):
    T_base_cam: HandEyeCfg


def _check_ordered(lo_name: str, lo: list[float], hi_name: str, hi: list[float]) -> None:
    for i, (a, b) in enumerate(zip(lo, hi)):
        if a >= b:
            raise ValueError(f"{lo_name}[{i}] = {a} must be below {hi_name}[{i}] = {b}")


class BoxCfg(Strict):
    min: Point3
    max: Point3

    @model_validator(mode="after")
    def _ordered(self):
        _check_ordered("min", self.min, "max", self.max)
        return self


class PlaceCfg(Strict):
    xyz: Point3
    yaw_rad: Annotated[float, Field(ge=-2 * math.pi, le=2 * math.pi)] = 0.0
    bin_min: Point3  # the bin's inside: a held object is let go within these walls
    bin_max: Point3
    # Height of the bin's wall tops: the held object is let go with its lowest point a
    # little above them (lower than xyz when it hangs short; cell.place); null: at xyz.
    rim_z_m: Annotated[float, Field(allow_inf_nan=False)] | None = None

    @model_validator(mode="after")
    def _bin_ordered(self):
        _check_ordered("bin_min", self.bin_min, "bin_max", self.bin_max)
        return self


METHODS = ("baseline", "pointgroup", "pbnet", "cdrgp", "closed_pointgroup", "closed_pbnet")


def _perception_bounds(name: str, kind: type) -> dict:
    """Range of a perception parameter, by its name: eq. 5's α and Alg. 1's C_θ are
    shares; lengths (`_m`: voxel, radii, distances, H_m's reference height) are positive
    (0 divides by zero or loops) and below MAX_PERCEPTION_M; angles are degrees (the veil
    filter's below 90°, 0 = off); the floor fill's height may be 0 (off)."""
    if name in ("alpha", "c_theta"):
        return {"ge": 0, "le": 1}
    if name == "floor_min_height_m":
        return {"ge": 0, "le": MAX_PERCEPTION_M}
    if name.endswith("_m"):
        return {"gt": 0, "le": MAX_PERCEPTION_M}
    if name == "veil_angle_deg":  # a ray-step angle: 90° would mark every depth step
        return {"ge": 0, "lt": 90}
    if name.endswith("_deg"):
        return {"ge": 0, "le": 180}
    if kind is int:
        return {"ge": 0, "le": MAX_PERCEPTION_COUNT}
    return {"ge": 0}


# Every perception parameter of perception.types.PerceptionParams is a key of the
# `perception:` section (same name, same default), so the dataclass stays the one source;
# a parameter with `choices` in its field metadata (grasp_selection) takes one of them.
PerceptionCfg = create_model(
    "PerceptionCfg",
    __base__=Strict,
    method=(Literal[METHODS], "baseline"),
    # Network weights for the learned methods; relative paths are relative to the system file.
    checkpoint=(FilePath | None, None),
    **{f.name: (Literal[f.metadata["choices"]] if "choices" in f.metadata else
                Annotated[type(f.default), Field(**_perception_bounds(f.name, type(f.default)))],
                f.default)
       for f in fields(PerceptionParams)},
)


class MotionCfg(Strict):
    approach_height_m: _upto(MAX_HEIGHT_M) = 0.10
    lift_height_m: _upto(MAX_HEIGHT_M) = 0.15
    linear_speed_m_s: _upto(MAX_TCP_SPEED_M_S) = 0.25


class CellCfg(Strict):
    max_attempts_per_spot: Annotated[int, Field(ge=1, le=100)] = 2
    spot_radius_m: _upto(MAX_HEIGHT_M) = 0.02
    max_cycles: Annotated[int, Field(ge=1, le=100_000)] = 40
    move_timeout_s: _upto(MAX_MOVE_TIMEOUT_S) = 30.0
    # Capture and detect the next frame while the arm carries an object to the bin, once
    # it is out of the camera's view of the pick area (cell/prefetch.py).
    overlap_capture: bool = True


class SimCfg(Strict):
    speed_factor: _upto(10_000.0) = 25.0  # `cell run --speed inf` for no waiting at all
    scenario: Annotated[int, Field(ge=1, le=6)] = 1
    seed: Annotated[int, Field(ge=0)] = 0
    # How grasps turn out: `geometric` (the gripper twin's rules on the meshes) or `mujoco`
    # (contact physics, simulators/physics.py); `cell run --physics` overrides it.
    physics: Literal["geometric", "mujoco"] = "geometric"
    # Simulated seconds the cell's computer takes per cycle to perceive (frame -> instances)
    # and to plan (grasps, IK, trajectories); the twins' clock advances by them, so picks
    # per hour count them. null: the wall time measured on this machine (then simulated
    # time, and physics, vary from run to run). Defaults: what this 2-core CPU measured
    # (README "Cycle time": perception 0.3-1.0 s, planning 0.04-0.1 s), rounded up.
    perception_time_s: Annotated[float, Field(ge=0, le=60.0)] | None = 0.8
    planning_time_s: Annotated[float, Field(ge=0, le=60.0)] | None = 0.1


class ControlCfg(Strict):
    """The operator control plane of `cell run` (cell/control.py): API and HMI address.
    A host that is not loopback needs `token` (or $CDRGP_CONTROL_TOKEN)."""

    host: Host = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8765  # 0: any free port
    token: Annotated[str, Field(max_length=1024)] | None = None


class SystemFile(Strict):
    name: Text
    # Folder holding robots/, cameras/, grippers/ (relative to this file; default: its
    # own folder). Lets a generated file (`cell emulate --write-config`) live elsewhere.
    models_dir: FilePath | None = None
    robot: DeviceRef
    camera: CameraRef
    gripper: DeviceRef
    workspace: BoxCfg
    pick_area: BoxCfg
    place: PlaceCfg
    perception: PerceptionCfg = PerceptionCfg()
    motion: MotionCfg = MotionCfg()
    cell: CellCfg = CellCfg()
    sim: SimCfg = SimCfg()
    control: ControlCfg = ControlCfg()

    @model_validator(mode="after")
    def _inside_workspace(self):
        p, w, a = self.place.xyz, self.workspace, self.pick_area
        if not all(lo <= v <= hi for v, lo, hi in zip(p, w.min, w.max)):
            raise ValueError(f"place.xyz {p} lies outside the workspace box {w.min}..{w.max}")
        rim = self.place.rim_z_m
        if rim is not None and not w.min[2] <= rim < p[2]:
            raise ValueError(f"place.rim_z_m {rim} must lie between the workspace's floor "
                             f"{w.min[2]} and place.xyz's height {p[2]}")
        if not all(wl <= al and ah <= wh for al, ah, wl, wh in zip(a.min, a.max, w.min, w.max)):
            raise ValueError(f"pick_area {a.min}..{a.max} must lie inside the workspace box {w.min}..{w.max}")
        return self


# ---------------------------------------------------------------- loading
@dataclass(frozen=True)
class Problem:
    file: str
    path: str
    expected: str
    found: str

    def __str__(self) -> str:
        where = f"{self.file}: {self.path}" if self.path else self.file
        return f"{where}: expected {self.expected}, found {self.found}"


class ConfigError(Exception):
    def __init__(self, problems: list[Problem]):
        super().__init__("\n".join(str(p) for p in problems))
        self.problems = problems

    def __reduce__(self):
        # Rebuilt from its problems, not its message, when it crosses a process pool.
        return ConfigError, (self.problems,)


@dataclass(frozen=True)
class SystemConfig:
    """A validated system file with its device model files resolved."""

    path: Path
    system: SystemFile
    robot: RobotFile
    camera: CameraFile
    gripper: GripperFile


def _loc_to_path(prefix: str, loc: tuple) -> str:
    out = prefix
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += f".{part}" if out else str(part)
    return out


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _expected(err: dict) -> str:
    kind = err["type"]
    if kind == "missing":
        return "this key (it is required)"
    if kind == "extra_forbidden":
        return "a known key (unknown keys are errors: check the spelling)"
    msg = err["msg"]
    for lead in ("Input should be ", "Value error, "):
        if msg.startswith(lead):
            msg = msg[len(lead):]
    return msg


def _problem(err: dict, file: str, prefix: str) -> Problem:
    loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
    found = "nothing" if err["type"] == "missing" else _short(err.get("input"))
    if err["type"] not in ("missing", "extra_forbidden") and isinstance(err.get("input"), dict):
        found = "a mapping"
    return Problem(file, _loc_to_path(prefix, loc), _expected(err), found)


def _problems_from(exc: ValidationError, file: str, prefix: str) -> list[Problem]:
    return [_problem(err, file, prefix) for err in exc.errors()]


def _read_yaml(path: Path, problems: list[Problem]) -> Any:
    try:
        data = load_yaml_file(path)
    except YamlRefused as exc:
        problems.append(Problem(str(path), "", exc.expected, exc.found))
        return None
    if not isinstance(data, dict):
        problems.append(Problem(str(path), "", "a mapping at the top level", _short(data)))
        return None
    return data


def _validate(model: type[BaseModel], data: Any, file: str, prefix: str, problems: list[Problem]):
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        problems.extend(_problems_from(exc, file, prefix))
        return None


_DEVICE_DIRS = {"robot": ("robots", RobotFile), "camera": ("cameras", CameraFile), "gripper": ("grippers", GripperFile)}
_DRIVER_KINDS = {"robot": "arm", "camera": "camera", "gripper": "gripper"}


def configs_root(system_path: Path, data: Any = None) -> Path:
    """Device model folders sit beside the system file (configs/robots/ for
    configs/system1.yaml) unless its `models_dir` names another folder."""
    base = system_path.resolve().parent
    models_dir = data.get("models_dir") if isinstance(data, dict) else None
    return base / models_dir if isinstance(models_dir, str) else base


def _model_name(ref: Any) -> str | None:
    """The `model:` of a device entry when it can name a file (no `../`: a system file
    must not make cdrgp read YAML outside the model folders); else None, and the system
    file's validation reports it."""
    name = ref.get("model") if isinstance(ref, dict) else None
    try:
        return _MODEL_NAME.validate_python(name)
    except ValidationError:
        return None


def _device_ref(ref: Any) -> DeviceRef | None:
    """The model, driver and options of a device entry, also when another key of it (or of
    the system file) is invalid, so that its options are checked all the same."""
    if not isinstance(ref, dict):
        return None
    try:
        return DeviceRef.model_validate({k: ref[k] for k in ("model", "driver", "options") if k in ref})
    except ValidationError:
        return None  # already reported by the system file validation


# ---------------------------------------------------------------- checks across fields and files
def _robot_problems(robot: RobotFile, file: str) -> list[Problem]:
    """Joint limits within the model's datasheet (or generic physical bounds)."""
    lim = robot.limits
    return [Problem(file, f"robot.limits.{key}[{i}]", expected, _short(found))
            for key, i, found, expected in limit_violations(
                bounds_for(robot.model), lim.position_lower, lim.position_upper, lim.velocity,
                lim.acceleration, lim.jerk)]


def _camera_problems(camera: CameraFile, file: str) -> list[Problem]:
    """The principal point inside the image: outside it, the intrinsics are of another
    resolution (or a typo) and every deprojected point lands in the wrong place."""
    k, res = camera.intrinsics, camera.resolution
    return [Problem(file, f"camera.intrinsics.{axis}", f"a principal point inside the "
                    f"{size}-pixel image (0..{size})", _short(c))
            for axis, c, size in (("cx", k.cx, res.width), ("cy", k.cy, res.height))
            if not 0 <= c <= size]


def _reach_problems(system: SystemFile, robot: RobotFile, file: str) -> list[Problem]:
    """Every corner of the workspace box within the arm's reach (motion.datasheets)."""
    centre, radius = reach_sphere([j.xyz for j in robot.kinematics.joints], robot.kinematics.tcp.xyz)
    w = system.workspace
    corners = np.array(list(product(*zip(w.min, w.max))))
    dist = np.linalg.norm(corners - centre, axis=1)
    worst = int(np.argmax(dist))
    if dist[worst] <= radius:
        return []
    return [Problem(file, "workspace", f"a box within the {robot.model}'s reach (every corner "
                    f"within {radius:.3f} m of joint 1 at {np.round(centre, 3).tolist()})",
                    f"corner {np.round(corners[worst], 3).tolist()} at {dist[worst]:.3f} m")]


def _options_schema(key: str, driver: str) -> type[BaseModel] | None:
    """The `Options` model of a driver; None for a driver without one or one not known
    here (an unknown name is refused by `cell run` without --sim, as before, and --sim
    needs none; a driver whose dependency is missing cannot be checked here)."""
    try:
        cls = registry.driver_class(_DRIVER_KINDS[key], driver)
    except (UnknownDriver, ImportError):
        return None
    schema = getattr(cls, "Options", None)
    return schema if isinstance(schema, type) and issubclass(schema, BaseModel) else None


def _options_problems(key: str, ref: DeviceRef, device: BaseModel, system_file: str,
                      device_file: str) -> list[Problem]:
    """The model file's `driver_defaults` merged with the system file's `options` (as the
    driver gets them) against the driver's schema; each problem is named in the file its
    key comes from."""
    schema = _options_schema(key, ref.driver)
    if schema is None:
        return []
    try:
        schema.model_validate({**device.driver_defaults, **ref.options})
        return []
    except ValidationError as exc:
        problems = []
        for err in exc.errors():
            name = err["loc"][0] if err["loc"] else None
            if name in device.driver_defaults and name not in ref.options:
                problems.append(_problem(err, device_file, f"{key}.driver_defaults"))
            else:
                problems.append(_problem(err, system_file, f"{key}.options"))
        return problems


@lru_cache(maxsize=8)
def _checkpoint_load_error(path: str, mtime_ns: int, size: int) -> str | None:
    """Why the weights at `path` do not load as a PolicyNet checkpoint (None: they do).
    Keyed on the file's mtime and size, so a process validating one system many times
    loads its weights once."""
    from perception.errors import InvalidCheckpoint
    from perception.nn import load_checkpoint  # torch: imported only for a learned method

    try:
        load_checkpoint(path)  # torch.load(weights_only=True): a checkpoint cannot run code
    except InvalidCheckpoint as exc:
        return str(exc)
    return None


def _can_see(path: Path, test=Path.exists) -> bool:
    """`test(path)` (exists, is_file), False where the OS cannot even look: a name longer
    than NAME_MAX, a parent without search permission. A config file must not crash its
    loader with OSError."""
    try:
        return test(path)
    except OSError:
        return False


def _checkpoint_problems(system: SystemFile, file: str, path: Path, load: bool) -> list[Problem]:
    """The network weights of a learned method: an existing, non-empty zip archive (what
    torch.save writes) and, when `load`, a PolicyNet checkpoint that loads."""
    p = system.perception
    if p.method == "baseline":
        return []
    where = "perception.checkpoint"
    if p.checkpoint is None:
        return [Problem(file, where, f"network weights for method {p.method!r}", "nothing")]
    weights = configs_root(path) / p.checkpoint
    if not _can_see(weights, Path.is_file):
        found = "is not a regular file" if _can_see(weights) else "does not exist"
        return [Problem(file, where, "an existing file (relative to the system file)",
                        f"{p.checkpoint!r}, which {found}")]
    st = weights.stat()
    if st.st_size == 0 or not zipfile.is_zipfile(weights):
        found = "an empty file" if st.st_size == 0 else "a file that is not one (text?)"
        return [Problem(file, where, "a PolicyNet checkpoint (a torch.save zip archive)",
                        f"{p.checkpoint!r}: {found}")]
    if not load:
        return []
    error = _checkpoint_load_error(str(weights.resolve()), st.st_mtime_ns, st.st_size)
    return [Problem(file, where, "a PolicyNet checkpoint that loads", error)] if error else []


# ---------------------------------------------------------------- loading
def with_cell(cfg: SystemConfig, **changes) -> SystemConfig:
    """`cfg` with some of its `cell:` settings changed (a command-line override)."""
    cell = cfg.system.cell.model_copy(update=changes)
    return replace(cfg, system=cfg.system.model_copy(update={"cell": cell}))


def load_system(path: str | Path) -> SystemConfig:
    """Load and validate a system file and the device model files it names; raise
    ConfigError listing every problem found."""
    path = Path(path)
    problems: list[Problem] = []
    data = _read_yaml(path, problems)
    if data is None:
        raise ConfigError(problems)
    system = _validate(SystemFile, data, str(path), "", problems)

    devices: dict[str, BaseModel | None] = {}
    device_files: dict[str, str] = {}
    for key, (folder, model) in _DEVICE_DIRS.items():
        name = _model_name(data.get(key))
        if name is None:
            continue  # already reported by the system file validation
        dev_dir = configs_root(path, data) / folder
        dev_path = dev_dir / f"{name}.yaml"
        if not _can_see(dev_path):
            known = sorted(p.stem for p in dev_dir.glob("*.yaml")) if _can_see(dev_dir) else []
            problems.append(Problem(str(path), f"{key}.model", f"a {key} model in {dev_dir} ({', '.join(known) or 'none there'})", _short(name)))
            continue
        dev_data = _read_yaml(dev_path, problems)
        if dev_data is None:
            continue
        devices[key] = _validate(model, dev_data, str(dev_path), key, problems)
        device_files[key] = str(dev_path)
        if devices[key] is not None and devices[key].model != name:
            problems.append(Problem(str(dev_path), f"{key}.model", _short(name) + " (the file's name)", _short(devices[key].model)))

    robot, camera = devices.get("robot"), devices.get("camera")
    if robot is not None:
        problems.extend(_robot_problems(robot, device_files["robot"]))
    if camera is not None:
        problems.extend(_camera_problems(camera, device_files["camera"]))
    for key, device in devices.items():
        ref = _device_ref(data.get(key))
        if device is not None and ref is not None:
            problems.extend(_options_problems(key, ref, device, str(path), device_files[key]))
    if system is not None:
        if robot is not None:
            problems.extend(_reach_problems(system, robot, str(path)))
        # Loading the weights needs torch (~1.5 s to import): only once all else is valid.
        problems.extend(_checkpoint_problems(system, str(path), path, load=not problems))
    if problems or system is None:
        raise ConfigError(problems)
    return SystemConfig(path, system, devices["robot"], devices["camera"], devices["gripper"])
