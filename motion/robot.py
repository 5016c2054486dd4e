"""Kinematic model of a 6-axis arm, built in pinocchio from the joint origins of a RobotSpec.

Frames: "base" is the pinocchio world frame; "flange" sits on joint 6 with identity
placement; "tcp" is the gripper TCP at `spec.T_flange_tcp` in the flange frame.
"""

from __future__ import annotations

import threading
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

from motion.types import JointLimits, JointOrigin, LinkGeometry, RobotSpec

N_JOINTS = 6
MAX_CAPSULE_RADIUS_M = 0.5  # a link or gripper capsule thicker than this is a typo
MAX_OFFSET_M = 2.0  # |lateral offset| of a link tube: a 6-axis arm's link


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
        self._capsule_frame, self._capsule_local, self.capsule_radius_m, self.capsule_names = \
            _capsule_layout(spec)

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

    def capsule_arrays(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The link and gripper capsules at q as arrays: segment ends p0, p1 (n, 3) in
        base and radii (n,) (the same for every q). Order: base to the gripper's body,
        then its two fingers (see motion.types.LinkGeometry)."""
        q = self._as_q(q)
        R = np.empty((N_JOINTS + 1, 3, 3))
        t = np.empty((N_JOINTS + 1, 3))
        R[0], t[0] = np.eye(3), 0.0
        with self._lock:
            pin.forwardKinematics(self.model, self._data, q)
            for i in range(1, N_JOINTS + 1):
                M = self._data.oMi[i]
                R[i], t[i] = M.rotation, M.translation
        Rf, tf = R[self._capsule_frame], t[self._capsule_frame]
        # (n, 2, 3): both ends of every segment, rotated and moved into base.
        p = np.einsum("nij,nkj->nki", Rf, self._capsule_local) + tf[:, None, :]
        return p[:, 0], p[:, 1], self.capsule_radius_m

    def link_capsules(self, q: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, float]]:
        """(p0_base, p1_base, radius_m) of every capsule around the links and the gripper
        at q, base to the fingertips; `capsule_names` names them."""
        p0, p1, r = self.capsule_arrays(q)
        return [(p0[i], p1[i], float(r[i])) for i in range(len(r))]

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


def _capsule_layout(spec: RobotSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...]]:
    """Capsules in their parent frames, from spec.geometry (motion.types.LinkGeometry):
    frame index (n,) (0: base, i: joint i), segment ends (n, 2, 3) in that frame, radii
    (n,) and names."""
    g = spec.geometry
    frames, ends, radii, names = [], [], [], []
    for i in range(N_JOINTS):
        # Link i: origin of frame i -> origin of joint i + 1 (link 5 ends at joint 6, the
        # flange); offset d in frame i, whose z is joint i's axis (frame 0, the base: z up).
        dx, dy, dz = spec.joints[i].xyz_m
        s = g.link_offset_m[i]
        corners = np.array([(0.0, 0.0, 0.0), (0.0, 0.0, s), (dx, dy, s), (dx, dy, dz)])
        parts = [(a, b) for a, b in zip(corners, corners[1:]) if np.linalg.norm(b - a) > 1e-9]
        for a, b in parts or [(corners[0], corners[0])]:  # zero length: a sphere
            frames.append(i)
            ends.append((a, b))
            radii.append(g.link_radius_m[i])
            names.append(f"link{i}")
    # The gripper, in the flange frame (joint 6): body, then a finger either side of the
    # TCP along its closing axis, from the palm to the fingertips.
    T = np.asarray(spec.T_flange_tcp, dtype=float)
    tcp, x_tcp, z_tcp = T[:3, 3], T[:3, 0], T[:3, 2]
    reach = float(np.linalg.norm(tcp))
    u = tcp / reach if reach > 1e-9 else np.array([0.0, 0.0, 1.0])
    length = tool_length_m(spec)
    tip = tcp + z_tcp * max(g.fingers_reach_m - g.fingers_radius_m, 0.0)
    frames += [N_JOINTS] * 3
    ends += [(np.zeros(3), u * max(length - g.tool_radius_m, 0.0))]
    ends += [(u * length + side * g.fingers_spread_m * x_tcp, tip + side * g.fingers_spread_m * x_tcp)
             for side in (-1.0, 1.0)]
    radii += [g.tool_radius_m, g.fingers_radius_m, g.fingers_radius_m]
    names += ["gripper body", "gripper finger", "gripper finger"]
    return (np.array(frames, dtype=np.int64), np.array(ends, dtype=float),
            np.array(radii, dtype=float), tuple(names))


def tool_length_m(spec: RobotSpec) -> float:
    """Flange → far end of the gripper body along the flange→TCP direction."""
    reach = float(np.linalg.norm(np.asarray(spec.T_flange_tcp, dtype=float)[:3, 3]))
    length = spec.geometry.tool_length_m
    return 0.7 * reach if length is None else min(float(length), reach)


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
                     T_flange_tcp=T_flange_tcp, home_rad=home,
                     geometry=_geometry_from_dict(d.get("geometry"), name, T_flange_tcp))


def _number(d: dict, key: str, where: str, lo: float, hi: float, default, *,
            lo_open: bool = True):
    """d[key] (default when absent or None) as a finite float within (lo, hi] (lo_open)
    or [lo, hi]."""
    v = d.get(key, default)
    if v is None:
        return default
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise ValueError(f"{where}.{key}: expected a finite number, got {v!r}")
    if (v <= lo if lo_open else v < lo) or v > hi:
        raise ValueError(f"{where}.{key}: expected a value in {'(' if lo_open else '['}{lo}, "
                         f"{hi}], got {v!r}")
    return float(v)


def _geometry_from_dict(g, name: str, T_flange_tcp: np.ndarray) -> LinkGeometry:
    """LinkGeometry from a robot file's optional `geometry:` section (defaults for
    anything absent); ValueError on bad values."""
    default = LinkGeometry()
    if g is None:
        return default
    where = f"{name}: geometry"
    if not isinstance(g, dict):
        raise ValueError(f"{where}: expected a mapping, got {g!r}")
    radii, offsets = list(default.link_radius_m), list(default.link_offset_m)
    links = g.get("links")
    if links is not None:
        if not isinstance(links, list) or len(links) != N_JOINTS:
            raise ValueError(f"{where}.links: expected {N_JOINTS} links (base -> joint 1, ..., "
                             f"joint 5 -> joint 6), got {links!r}")
        for i, link in enumerate(links):
            w = f"{where}.links[{i}]"
            if not isinstance(link, dict):
                raise ValueError(f"{w}: expected a mapping with radius_m (and offset_m)")
            radii[i] = _number(link, "radius_m", w, 0.0, MAX_CAPSULE_RADIUS_M, radii[i])
            offsets[i] = _number(link, "offset_m", w, -MAX_OFFSET_M, MAX_OFFSET_M, 0.0,
                                 lo_open=False)
    tool = g.get("tool") or {}
    if not isinstance(tool, dict):
        raise ValueError(f"{where}.tool: expected a mapping, got {tool!r}")
    reach = float(np.linalg.norm(T_flange_tcp[:3, 3]))
    length = _number(tool, "length_m", f"{where}.tool", 0.0, MAX_OFFSET_M, None, lo_open=False)
    if length is not None and length > reach + 1e-9:
        raise ValueError(f"{where}.tool.length_m: the gripper body ({length} m) must end before "
                         f"the TCP ({reach:.3f} m from the flange)")
    return LinkGeometry(
        link_radius_m=tuple(radii), link_offset_m=tuple(offsets),
        tool_radius_m=_number(tool, "radius_m", f"{where}.tool", 0.0, MAX_CAPSULE_RADIUS_M,
                              default.tool_radius_m),
        tool_length_m=length,
        fingers_radius_m=_number(tool, "fingers_radius_m", f"{where}.tool", 0.0,
                                 MAX_CAPSULE_RADIUS_M, default.fingers_radius_m),
        fingers_spread_m=_number(tool, "fingers_spread_m", f"{where}.tool", 0.0,
                                 MAX_CAPSULE_RADIUS_M, default.fingers_spread_m, lo_open=False),
        fingers_reach_m=_number(tool, "fingers_reach_m", f"{where}.tool", 0.0,
                                MAX_CAPSULE_RADIUS_M, default.fingers_reach_m, lo_open=False))
