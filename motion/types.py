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
class RobotSpec:
    name: str
    joints: tuple[JointOrigin, ...]  # six revolute joints about local z
    limits: JointLimits
    T_flange_tcp: np.ndarray  # 4×4, gripper TCP in the flange frame
    home_rad: np.ndarray  # a safe, collision-free joint configuration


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
