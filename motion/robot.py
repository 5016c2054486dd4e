"""Kinematic model of a 6-axis arm, built in pinocchio from the joint origins of a RobotSpec.

Frames: "base" is the pinocchio world frame; "flange" sits on joint 6 with identity
placement; "tcp" is the gripper TCP at `spec.T_flange_tcp` in the flange frame.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from motion.types import JointLimits, JointOrigin, RobotSpec

N_JOINTS = 6


def pose_from_xyz_rpy(xyz: Sequence[float], rpy: Sequence[float]) -> np.ndarray:
    """4×4 transform, URDF convention: translation xyz, rotation Rz(yaw)·Ry(pitch)·Rx(roll)."""
    T = np.eye(4)
    T[:3, :3] = pin.rpy.rpyToMatrix(*(float(a) for a in rpy))
    T[:3, 3] = np.asarray(xyz, dtype=float)
    return T


class RobotModel:
    """Forward kinematics and Jacobians of one arm. Safe to share between threads."""

    def __init__(self, spec: RobotSpec) -> None:
        if len(spec.joints) != N_JOINTS:
            raise ValueError(f"{spec.name}: expected {N_JOINTS} joints, got {len(spec.joints)}")
        self.spec = spec
        self.limits: JointLimits = spec.limits
        model = pin.Model()
        model.name = spec.name
        parent = 0
        for i, origin in enumerate(spec.joints):
            placement = pin.SE3(pose_from_xyz_rpy(origin.xyz_m, origin.rpy_rad))
            parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{i + 1}")
            # A tiny body keeps pinocchio's mass-based algorithms well defined; FK ignores it.
            model.appendBodyToJoint(parent, pin.Inertia.FromSphere(1.0, 0.05), pin.SE3.Identity())
        model.lowerPositionLimit = np.asarray(spec.limits.lower_rad, dtype=float)
        model.upperPositionLimit = np.asarray(spec.limits.upper_rad, dtype=float)
        model.velocityLimit = np.asarray(spec.limits.velocity_rad_s, dtype=float)
        self._flange_id = model.addFrame(
            pin.Frame("flange", parent, pin.SE3.Identity(), pin.FrameType.OP_FRAME)
        )
        self._tcp_id = model.addFrame(
            pin.Frame("tcp", parent, pin.SE3(np.asarray(spec.T_flange_tcp, dtype=float)),
                      pin.FrameType.OP_FRAME)
        )
        self.model = model
        self._data = model.createData()
        # One pinocchio Data is shared, so calls from different threads take turns.
        self._lock = threading.Lock()

    @property
    def home_rad(self) -> np.ndarray:
        return np.array(self.spec.home_rad, dtype=float)

    def _frame_pose(self, q: np.ndarray, frame_id: int) -> np.ndarray:
        q = self._as_q(q)
        with self._lock:
            pin.forwardKinematics(self.model, self._data, q)
            return pin.updateFramePlacement(self.model, self._data, frame_id).homogeneous

    def fk(self, q: np.ndarray) -> np.ndarray:
        """T_base_tcp (4×4) at joint positions q (rad)."""
        return self._frame_pose(q, self._tcp_id)

    def fk_flange(self, q: np.ndarray) -> np.ndarray:
        """T_base_flange (4×4) at joint positions q (rad)."""
        return self._frame_pose(q, self._flange_id)

    def joint_origins(self, q: np.ndarray) -> np.ndarray:
        """Positions of the six joint frames in base, shape (6, 3) (for clearance checks)."""
        q = self._as_q(q)
        with self._lock:
            pin.forwardKinematics(self.model, self._data, q)
            return np.array([self._data.oMi[i].translation for i in range(1, N_JOINTS + 1)])

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """6×6 TCP Jacobian [v; ω] in the base-aligned frame at the TCP (LOCAL_WORLD_ALIGNED)."""
        return self._tcp_jacobian(q, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)[1]

    def tcp_pose_and_local_jacobian(self, q: np.ndarray) -> tuple[pin.SE3, np.ndarray]:
        """T_base_tcp as pin.SE3 and the TCP Jacobian in the TCP frame (for IK)."""
        return self._tcp_jacobian(q, pin.ReferenceFrame.LOCAL)

    def _tcp_jacobian(self, q: np.ndarray, ref: pin.ReferenceFrame) -> tuple[pin.SE3, np.ndarray]:
        q = self._as_q(q)
        with self._lock:
            # computeJointJacobians also runs forward kinematics (computeFrameJacobian
            # alone leaves the joint placements stale).
            pin.computeJointJacobians(self.model, self._data, q)
            T = pin.updateFramePlacement(self.model, self._data, self._tcp_id).copy()
            J = pin.getFrameJacobian(self.model, self._data, self._tcp_id, ref)
        return T, J

    def within_limits(self, q: np.ndarray, tol: float = 1e-9) -> bool:
        """True when every joint is inside [lower - tol, upper + tol]."""
        q = self._as_q(q)
        return bool(
            np.all(q >= self.limits.lower_rad - tol) and np.all(q <= self.limits.upper_rad + tol)
        )

    @staticmethod
    def _as_q(q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (N_JOINTS,):
            raise ValueError(f"joint vector must have shape ({N_JOINTS},), got {q.shape}")
        return q


def _vector(d: dict, key: str, where: str, n: int = N_JOINTS) -> np.ndarray:
    if key not in d:
        raise ValueError(f"{where}: missing key {key!r}")
    try:
        v = np.asarray(d[key], dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}.{key}: expected {n} numbers, got {d[key]!r}") from exc
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{where}.{key}: expected {n} finite numbers, got {d[key]!r}")
    return v


def robot_spec_from_dict(d: dict) -> RobotSpec:
    """RobotSpec from the parsed YAML of configs/robots/<model>.yaml; ValueError on bad shapes."""
    if not isinstance(d, dict):
        raise ValueError(f"robot config must be a mapping, got {type(d).__name__}")
    name = d.get("model")
    if not isinstance(name, str) or not name:
        raise ValueError("robot config: 'model' must be a non-empty string")
    kin = d.get("kinematics")
    if not isinstance(kin, dict):
        raise ValueError(f"{name}: missing 'kinematics' mapping")
    joints_raw = kin.get("joints")
    if not isinstance(joints_raw, list) or len(joints_raw) != N_JOINTS:
        raise ValueError(f"{name}: kinematics.joints must list {N_JOINTS} joint origins")
    joints = []
    for i, j in enumerate(joints_raw):
        where = f"{name}: kinematics.joints[{i}]"
        if not isinstance(j, dict):
            raise ValueError(f"{where}: expected a mapping with xyz and rpy")
        rpy = _vector(j, "rpy", where, 3) if "rpy" in j else np.zeros(3)
        joints.append(JointOrigin(tuple(_vector(j, "xyz", where, 3)), tuple(rpy)))
    tcp = kin.get("tcp")
    if not isinstance(tcp, dict):
        raise ValueError(f"{name}: missing kinematics.tcp mapping with xyz and rpy")
    T_flange_tcp = pose_from_xyz_rpy(
        _vector(tcp, "xyz", f"{name}: kinematics.tcp", 3),
        _vector(tcp, "rpy", f"{name}: kinematics.tcp", 3) if "rpy" in tcp else np.zeros(3),
    )
    lim = d.get("limits")
    if not isinstance(lim, dict):
        raise ValueError(f"{name}: missing 'limits' mapping")
    where = f"{name}: limits"
    limits = JointLimits(
        lower_rad=_vector(lim, "position_lower", where),
        upper_rad=_vector(lim, "position_upper", where),
        velocity_rad_s=_vector(lim, "velocity", where),
        acceleration_rad_s2=_vector(lim, "acceleration", where),
        jerk_rad_s3=_vector(lim, "jerk", where),
    )
    if np.any(limits.lower_rad >= limits.upper_rad):
        raise ValueError(f"{where}: position_lower must be below position_upper on every joint")
    for key, v in (("velocity", limits.velocity_rad_s),
                   ("acceleration", limits.acceleration_rad_s2), ("jerk", limits.jerk_rad_s3)):
        if np.any(v <= 0):
            raise ValueError(f"{where}.{key}: every value must be positive, got {v.tolist()}")
    home = _vector(d, "home", name)
    if np.any(home < limits.lower_rad) or np.any(home > limits.upper_rad):
        raise ValueError(f"{name}: home {home.tolist()} is outside the joint position limits")
    return RobotSpec(name=name, joints=tuple(joints), limits=limits,
                     T_flange_tcp=T_flange_tcp, home_rad=home)
