"""Motion data: robot specs, limits, workspace box, timed joint trajectories (SI units)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class JointOrigin:
    """URDF-style fixed transform parent→joint, then rotation about the joint's local z."""

    xyz_m: tuple[float, float, float]
    rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class JointLimits:
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    velocity_rad_s: np.ndarray
    acceleration_rad_s2: np.ndarray
    jerk_rad_s3: np.ndarray


@dataclass(frozen=True)
class LinkGeometry:
    """Capsules around the arm's links and the gripper (metres), for visibility and
    rendering (motion.robot.RobotModel.link_capsules).

    Link i runs from the origin of frame i to that of joint i + 1 (frame 0: the base;
    link 5 ends at joint 6, the flange). Its origin offset d (in frame i, whose z is
    joint i's axis) is followed as the arm is built: from frame i's origin out along
    the axis by `link_offset_m[i]` (a joint housing), then across to the next joint at
    that lateral offset (the link's tube), then along the axis to the next origin (the
    next housing). The gripper: a body capsule from the flange to `tool_length_m`
    along the flange→TCP direction (its far end exactly there), then one capsule per
    finger from there to `fingers_reach_m` past the TCP (the fingertips, its cap
    included), `fingers_spread_m` either side of the TCP along the closing axis (TCP x):
    the fingers with the jaws fully open, so the space between them stays visible."""

    link_radius_m: tuple[float, ...] = (0.075, 0.07, 0.06, 0.05, 0.045, 0.045)
    link_offset_m: tuple[float, ...] = (0.0,) * 6
    tool_radius_m: float = 0.06
    tool_length_m: float | None = None  # None: 70 % of the flange→TCP distance
    fingers_radius_m: float = 0.013  # each finger
    fingers_spread_m: float = 0.045  # finger axis from the TCP, jaws open
    fingers_reach_m: float = 0.02  # fingertips past the TCP along tool z


@dataclass(frozen=True)
class RobotSpec:
    name: str
    joints: tuple[JointOrigin, ...]  # six revolute joints about local z
    limits: JointLimits
    T_flange_tcp: np.ndarray  # 4×4, gripper TCP in the flange frame
    home_rad: np.ndarray  # a safe, collision-free joint configuration
    geometry: LinkGeometry = field(default_factory=LinkGeometry)


@dataclass(frozen=True)
class WorkspaceBox:
    """Axis-aligned box in the robot base frame that every TCP target must stay inside."""

    min_m: np.ndarray
    max_m: np.ndarray

    def contains(self, p_base: np.ndarray, tol_m: float = 1e-9) -> bool:
        p = np.asarray(p_base, dtype=float)
        return bool(np.all(p >= self.min_m - tol_m) and np.all(p <= self.max_m + tol_m))


@dataclass
class JointTrajectory:
    """Samples of a joint-space trajectory at times `t_s` (from 0), shape (N,) and (N, 6)."""

    t_s: np.ndarray
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    qdd_rad_s2: np.ndarray
    label: str = ""

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1]) if len(self.t_s) else 0.0

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Joint positions and velocities at time t (linear interpolation between samples)."""
        t = float(np.clip(t, 0.0, self.duration_s))
        i = int(np.searchsorted(self.t_s, t, side="right")) - 1
        i = max(0, min(i, len(self.t_s) - 2)) if len(self.t_s) > 1 else 0
        if len(self.t_s) == 1:
            return self.q_rad[0].copy(), self.qd_rad_s[0].copy()
        t0, t1 = self.t_s[i], self.t_s[i + 1]
        a = 0.0 if t1 <= t0 else (t - t0) / (t1 - t0)
        q = (1 - a) * self.q_rad[i] + a * self.q_rad[i + 1]
        qd = (1 - a) * self.qd_rad_s[i] + a * self.qd_rad_s[i + 1]
        return q, qd


@dataclass
class Plan:
    """Chained trajectory segments (community ruckig has no waypoints: we chain)."""

    segments: list[JointTrajectory] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return sum(s.duration_s for s in self.segments)
