"""Build the devices of a system from its validated config: registry lookup by `driver:`,
or the simulated twin of the same model with `--sim`. The only module that joins hal,
motion and simulators."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cell.config import SystemConfig, load_system
from hal import registry
from hal.base import Arm, Camera, CameraIntrinsics, Gripper
from hal.specs import CameraSpec, DepthArtefacts, DepthNoise, GripperSpec
from motion.robot import RobotModel, robot_spec_from_dict
from motion.safety import SafetyLimits
from motion.types import WorkspaceBox
from perception.grasp_planner import GripperGeometry


@dataclass
class Devices:
    camera: Camera
    arm: Arm
    gripper: Gripper
    model: RobotModel
    safety: SafetyLimits
    sim: object | None  # simulators.context.SimContext when simulated

    def connect(self, timeout_s: float = 10.0) -> None:
        for dev in (self.arm, self.gripper, self.camera):
            dev.connect(timeout_s)

    def close(self) -> None:
        for dev in (self.camera, self.gripper, self.arm):
            dev.close()


def T_base_cam_of(cfg: SystemConfig) -> np.ndarray:
    """Hand-eye calibration as a 4×4 (paper eq. 3: p_base = R p_cam + T)."""
    he = cfg.system.camera.T_base_cam
    T = np.eye(4)
    T[:3, :3] = np.asarray(he.R, dtype=float)
    T[:3, 3] = he.T
    return T


def _box(b) -> WorkspaceBox:
    return WorkspaceBox(np.asarray(b.min, dtype=float), np.asarray(b.max, dtype=float))


def workspace_of(cfg: SystemConfig) -> WorkspaceBox:
    return _box(cfg.system.workspace)


def pick_area_of(cfg: SystemConfig) -> WorkspaceBox:
    return _box(cfg.system.pick_area)


def gripper_geometry_of(cfg: SystemConfig, preshape: bool) -> GripperGeometry:
    """The grasp planner's gripper (configs/grippers/); `preshape`: the driver can open
    to a given width (hal.base.Gripper.can_preshape), which rim grasps need."""
    g = cfg.gripper
    return GripperGeometry(
        opening_m=g.max_opening_m, min_width_m=g.min_width_m, finger_depth_m=g.finger_depth_m,
        finger_width_m=g.finger_width_m, finger_thickness_m=g.finger_thickness_m,
        finger_length_m=g.finger_length_m, palm_width_m=g.palm_width_m,
        palm_thickness_m=g.palm_thickness_m, clearance_m=g.collision_clearance_m,
        preshape=preshape)


def camera_spec_of(cfg: SystemConfig) -> CameraSpec:
    cam = cfg.camera
    return CameraSpec(
        model=cam.model,
        intrinsics=CameraIntrinsics(cam.resolution.width, cam.resolution.height, cam.intrinsics.fx,
                                    cam.intrinsics.fy, cam.intrinsics.cx, cam.intrinsics.cy),
        depth_min_m=cam.depth_range_m[0],
        depth_max_m=cam.depth_range_m[1],
        noise=DepthNoise(**cam.noise.model_dump()),
        artefacts=DepthArtefacts(**{**cam.artefacts.model_dump(),
                                    "projector_offset_m": tuple(cam.artefacts.projector_offset_m)}),
        serial=str(cfg.system.camera.options.get("serial", cam.driver_defaults.get("serial", ""))),
        has_color=cam.has_color,
        capture_time_s=cam.capture_time_s,
    )


def gripper_spec_of(cfg: SystemConfig) -> GripperSpec:
    g = cfg.gripper.model_dump(exclude={"vendor", "driver_defaults"})
    return GripperSpec(**g)


def capture_rig_of_system(system_yaml: str | Path):
    """The camera-twin capture rig (camera model, hand-eye pose, pick area, voxel pitch) of a
    system file, for datasets and evaluation (cell.config.ConfigError when invalid)."""
    from simulators.dataset import CaptureRig

    cfg = load_system(system_yaml)
    box = pick_area_of(cfg)
    return CaptureRig(camera_spec_of(cfg), T_base_cam_of(cfg), box.min_m, box.max_m,
                      cfg.system.perception.voxel_size_m)


def build_devices(cfg: SystemConfig, *, sim: bool, scenario: int, seed: int,
                  speed_factor: float, physics: str | None = None) -> Devices:
    """The devices of `cfg`; with `sim`, twins on one SimContext whose grasp outcomes come
    from `physics` (`geometric` or `mujoco`; default the system file's `sim.physics`)."""
    model = RobotModel(robot_spec_from_dict(cfg.robot.model_dump()))
    safety = SafetyLimits(model, workspace_of(cfg))
    sim_ctx = None
    if sim:
        # Imported here: simulators are only needed for --sim.
        from simulators.context import SimContext
        from simulators.scenarios import make_world

        place = cfg.system.place
        sim_ctx = SimContext(world=make_world(scenario, seed), speed_factor=speed_factor, seed=seed,
                             place_region_min_m=np.asarray(place.bin_min, dtype=float),
                             place_region_max_m=np.asarray(place.bin_max, dtype=float))
        mode = physics or cfg.system.sim.physics
        if mode == "mujoco":
            from simulators.physics import MujocoPhysics  # the scene settles here

            sim_ctx.attach_physics(MujocoPhysics(sim_ctx.world, gripper_spec_of(cfg)))
        elif mode != "geometric":
            raise ValueError(f"physics must be geometric or mujoco, got {mode!r}")
    s = cfg.system

    def make(kind: str, ref, model_file, **kwargs):
        cls = registry.driver_class(kind, "sim" if sim else ref.driver)
        return cls(options={**model_file.driver_defaults, **ref.options}, sim=sim_ctx, **kwargs)

    arm = make("arm", s.robot, cfg.robot, model=model, safety=safety)
    # A tool-I/O gripper is driven through the arm's tool outputs.
    extra = {"arm": arm} if not sim and s.gripper.driver == "tool_io" else {}
    gripper = make("gripper", s.gripper, cfg.gripper, spec=gripper_spec_of(cfg), **extra)
    camera = make("camera", s.camera, cfg.camera, spec=camera_spec_of(cfg), T_base_cam=T_base_cam_of(cfg))
    return Devices(camera, arm, gripper, model, safety, sim_ctx)


def checkpoint_path(cfg: SystemConfig, checkpoint: str | None = None) -> Path:
    """The network weights of the learned methods: `checkpoint` or `perception.checkpoint`,
    relative to the system file."""
    ref = checkpoint or cfg.system.perception.checkpoint
    if ref is None:
        raise ValueError(f"{cfg.path}: perception.method {cfg.system.perception.method!r} needs "
                         f"perception.checkpoint (the trained network weights)")
    path = Path(ref)
    return path if path.is_absolute() or checkpoint else cfg.path.parent / path


def build_detector(cfg: SystemConfig, method: str | None = None, checkpoint: str | None = None,
                   params=None):
    """The detector of `method` (default: the config's `perception.method`) with `params`
    (a PerceptionParams; default: the config's `perception:` section)."""
    from perception.types import PerceptionParams

    p = cfg.system.perception
    method = method or p.method
    if params is None:
        params = PerceptionParams(**p.model_dump(exclude={"method", "checkpoint"}))
    if method == "baseline":
        from perception.baseline import BaselineDetector

        return BaselineDetector(params)
    from perception.nn import PolicyNet
    from perception.policy import PolicyDetector

    return PolicyDetector(PolicyNet.load(checkpoint_path(cfg, checkpoint)), params, method)
