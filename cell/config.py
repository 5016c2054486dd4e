"""System configuration: YAML files validated by pydantic, resolved into device specs.

A system file (configs/systemN.yaml) names each device by `model:` (resolved to
configs/robots/, configs/cameras/, configs/grippers/) and `driver:` (a HAL registry name).
Every problem in every file is collected and reported as
`file: key.path[i]: expected ..., found ...`; unknown keys are errors.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import (BaseModel, ConfigDict, Field, ValidationError, create_model, field_validator,
                      model_validator)

from perception.types import PerceptionParams

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Vec6 = Annotated[list[float], Field(min_length=6, max_length=6)]
Pos = Annotated[float, Field(gt=0)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


# ---------------------------------------------------------------- device model files
class JointOriginCfg(Strict):
    xyz: Vec3
    rpy: Vec3 = [0.0, 0.0, 0.0]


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


class RobotFile(Strict):
    model: str
    vendor: str = ""
    kinematics: KinematicsCfg
    limits: LimitsCfg
    home: Vec6
    driver_defaults: dict[str, Any] = {}

    @model_validator(mode="after")
    def _home_within_limits(self):
        lim = self.limits
        for i, q in enumerate(self.home):
            if not lim.position_lower[i] <= q <= lim.position_upper[i]:
                raise ValueError(f"home[{i}] = {q} rad is outside the joint limits")
        return self


class ResolutionCfg(Strict):
    width: Annotated[int, Field(gt=0)]
    height: Annotated[int, Field(gt=0)]


class IntrinsicsCfg(Strict):
    fx: Pos
    fy: Pos
    cx: float
    cy: float


class NoiseCfg(Strict):
    relative_sigma: Annotated[float, Field(ge=0)] = 0.0
    quadratic_sigma_per_m: Annotated[float, Field(ge=0)] = 0.0
    quantum_m: Annotated[float, Field(ge=0)] = 0.0
    edge_jump_m: Pos = 0.01
    edge_dropout_prob: Annotated[float, Field(ge=0, le=1)] = 0.0
    hole_fraction: Annotated[float, Field(ge=0, le=0.5)] = 0.0
    hole_radius_px: Annotated[int, Field(ge=1)] = 3


class CameraFile(Strict):
    model: str
    vendor: str = ""
    resolution: ResolutionCfg
    intrinsics: IntrinsicsCfg
    depth_range_m: Annotated[list[Pos], Field(min_length=2, max_length=2)]
    has_color: bool = True
    noise: NoiseCfg = NoiseCfg()
    driver_defaults: dict[str, Any] = {}

    @model_validator(mode="after")
    def _range_ordered(self):
        if self.depth_range_m[0] >= self.depth_range_m[1]:
            raise ValueError(f"depth_range_m {self.depth_range_m} must be [near, far] with near < far")
        return self


class GripperFile(Strict):
    model: str
    vendor: str = ""
    max_opening_m: Pos
    min_width_m: Annotated[float, Field(ge=0)] = 0.002
    finger_depth_m: Pos = 0.04
    finger_width_m: Pos = 0.02
    finger_thickness_m: Pos = 0.008
    close_time_s: Pos = 0.6
    driver_defaults: dict[str, Any] = {}


# ---------------------------------------------------------------- system file
class DeviceRef(Strict):
    model: str
    driver: str
    options: dict[str, Any] = {}


class HandEyeCfg(Strict):
    """Paper eq. 3 for column vectors: p_base = R @ p_cam + T."""

    R: Annotated[list[Vec3], Field(min_length=3, max_length=3)]
    T: Vec3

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


class BoxCfg(Strict):
    min: Vec3
    max: Vec3

    @model_validator(mode="after")
    def _ordered(self):
        for i, (lo, hi) in enumerate(zip(self.min, self.max)):
            if lo >= hi:
                raise ValueError(f"min[{i}] = {lo} must be below max[{i}] = {hi}")
        return self


class PlaceCfg(Strict):
    xyz: Vec3
    yaw_rad: float = 0.0
    bin_min: Vec3
    bin_max: Vec3


METHODS = ("baseline", "pointgroup", "pbnet", "cdrgp", "closed_pointgroup", "closed_pbnet")

def _perception_ranges(cfg):
    for f in fields(PerceptionParams):
        value = getattr(cfg, f.name)
        if value < 0 or (f.name in ("alpha", "c_theta") and value > 1):
            raise ValueError(f"perception.{f.name} = {value} is out of range "
                             f"({'[0, 1]' if f.name in ('alpha', 'c_theta') else '>= 0'})")
    return cfg


# Every perception parameter of perception.types.PerceptionParams is a key of the
# `perception:` section (same name, same default), so the dataclass stays the one source.
PerceptionCfg = create_model(
    "PerceptionCfg",
    __base__=Strict,
    __validators__={"_ranges": model_validator(mode="after")(_perception_ranges)},
    method=(Literal[METHODS], "baseline"),
    # Network weights for the learned methods; relative paths are relative to the system file.
    checkpoint=(str | None, None),
    **{f.name: (type(f.default), f.default) for f in fields(PerceptionParams)},
)


class MotionCfg(Strict):
    approach_height_m: Pos = 0.10
    lift_height_m: Pos = 0.15
    linear_speed_m_s: Pos = 0.25


class CellCfg(Strict):
    max_attempts_per_spot: Annotated[int, Field(ge=1)] = 2
    spot_radius_m: Pos = 0.02
    max_cycles: Annotated[int, Field(ge=1)] = 40
    move_timeout_s: Pos = 30.0


class SimCfg(Strict):
    speed_factor: Pos = 25.0
    scenario: Annotated[int, Field(ge=1, le=6)] = 1
    seed: Annotated[int, Field(ge=0)] = 0


class ControlCfg(Strict):
    """The operator control plane of `cell run` (cell/control.py): API and HMI address.
    A host that is not loopback needs `token` (or $CDRGP_CONTROL_TOKEN)."""

    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8765  # 0: any free port
    token: str | None = None


class SystemFile(Strict):
    name: str
    # Folder holding robots/, cameras/, grippers/ (relative to this file; default: its
    # own folder). Lets a generated file (`cell emulate --write-config`) live elsewhere.
    models_dir: str | None = None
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


def _problems_from(exc: ValidationError, file: str, prefix: str) -> list[Problem]:
    problems = []
    for err in exc.errors():
        loc = tuple(p for p in err["loc"] if not (isinstance(p, str) and p.startswith("function-")))
        found = "nothing" if err["type"] == "missing" else _short(err.get("input"))
        if err["type"] not in ("missing", "extra_forbidden") and isinstance(err.get("input"), dict):
            found = "a mapping"
        problems.append(Problem(file, _loc_to_path(prefix, loc), _expected(err), found))
    return problems


def _read_yaml(path: Path, problems: list[Problem]) -> Any:
    try:
        with open(path, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except FileNotFoundError:
        problems.append(Problem(str(path), "", "a readable YAML file", "no such file"))
        return None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1} column {mark.column + 1}" if mark else "unknown position"
        problems.append(Problem(str(path), "", "valid YAML", f"{getattr(exc, 'problem', exc)} at {where}"))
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


def configs_root(system_path: Path, data: Any = None) -> Path:
    """Device model folders sit beside the system file (configs/robots/ for
    configs/system1.yaml) unless its `models_dir` names another folder."""
    base = system_path.resolve().parent
    models_dir = data.get("models_dir") if isinstance(data, dict) else None
    return base / models_dir if isinstance(models_dir, str) else base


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
    for key, (folder, model) in _DEVICE_DIRS.items():
        ref = data.get(key)
        name = ref.get("model") if isinstance(ref, dict) else None
        if not isinstance(name, str):
            continue  # already reported by the system file validation
        dev_dir = configs_root(path, data) / folder
        dev_path = dev_dir / f"{name}.yaml"
        if not dev_path.exists():
            known = sorted(p.stem for p in dev_dir.glob("*.yaml"))
            problems.append(Problem(str(path), f"{key}.model", f"a {key} model in {dev_dir} ({', '.join(known) or 'none there'})", _short(name)))
            continue
        dev_data = _read_yaml(dev_path, problems)
        if dev_data is None:
            continue
        devices[key] = _validate(model, dev_data, str(dev_path), key, problems)
        if devices[key] is not None and devices[key].model != name:
            problems.append(Problem(str(dev_path), f"{key}.model", _short(name) + " (the file's name)", _short(devices[key].model)))

    if system is not None and system.perception.method != "baseline":
        ref = system.perception.checkpoint
        if ref is None:
            problems.append(Problem(str(path), "perception.checkpoint",
                                    f"network weights for method {system.perception.method!r}", "nothing"))
        elif not (configs_root(path) / ref).is_file():
            problems.append(Problem(str(path), "perception.checkpoint", "an existing file (relative "
                                    "to the system file)", f"{ref!r}, which does not exist"))
    if problems or system is None:
        raise ConfigError(problems)
    return SystemConfig(path, system, devices["robot"], devices["camera"], devices["gripper"])
