"""Pre-motion safety checks: joint position/velocity limits and the TCP workspace box.

`hal.base.Arm.execute` calls `check_trajectory` before any driver sends anything; every
check returns None when fine or a human-readable reason.
"""

from __future__ import annotations

import numpy as np

from motion.robot import N_JOINTS, RobotModel
from motion.types import JointLimits, JointTrajectory, WorkspaceBox

START_TOL_RAD = 1e-3  # how far a trajectory's first sample may be from the measured joints

POSITION_TOL_RAD = 1e-6  # float round-off of planned samples that end on a limit
VELOCITY_TOL = 0.01  # relative: finite-difference velocities may graze the limit
_AXES = "xyz"


class SafetyLimits:
    """Joint limits (the model's unless given) and the workspace box of one arm."""

    def __init__(
        self, model: RobotModel, workspace: WorkspaceBox, limits: JointLimits | None = None
    ) -> None:
        self.model = model
        self.workspace = workspace
        self.limits = limits if limits is not None else model.limits

    def check_joint_target(self, q: np.ndarray) -> str | None:
        """Why joint positions q (rad) are not allowed, or None."""
        q = np.asarray(q, dtype=float)
        if q.shape != (N_JOINTS,) or not np.all(np.isfinite(q)):
            return f"joint vector must be {N_JOINTS} finite numbers, got {np.array2string(q)}"
        lo, hi = self.limits.lower_rad, self.limits.upper_rad
        bad = np.flatnonzero((q < lo - POSITION_TOL_RAD) | (q > hi + POSITION_TOL_RAD))
        if bad.size:
            j = int(bad[0])
            return f"joint {j + 1} = {q[j]:.3f} rad outside [{lo[j]:.3f}, {hi[j]:.3f}]"
        return None

    def check_pose(self, T_base_tcp: np.ndarray) -> str | None:
        """Why a TCP pose (4×4, base frame) is not allowed, or None."""
        T = np.asarray(T_base_tcp, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            return f"TCP pose must be a finite 4×4 matrix, got shape {T.shape}"
        p = T[:3, 3]
        lo, hi = self.workspace.min_m, self.workspace.max_m
        for i in range(3):
            if p[i] < lo[i]:
                return f"TCP {_AXES[i]}={p[i]:.3f} m below workspace min {lo[i]:.3f} m"
            if p[i] > hi[i]:
                return f"TCP {_AXES[i]}={p[i]:.3f} m above workspace max {hi[i]:.3f} m"
        return None

    def check_start(self, traj: JointTrajectory, q_measured_rad: np.ndarray) -> str | None:
        """A trajectory must start at the measured joints: a real arm would lurch to its
        first sample."""
        if len(traj.t_s) == 0:
            return f"{traj.label or 'trajectory'}: no samples"
        offset = float(np.max(np.abs(np.asarray(traj.q_rad[0], dtype=float)
                                     - np.asarray(q_measured_rad, dtype=float))))
        if not offset <= START_TOL_RAD:
            return (f"trajectory {traj.label!r} starts {offset:.4f} rad away from the arm's "
                    f"measured joint positions (tolerance {START_TOL_RAD} rad)")
        return None

    def check_trajectory(self, traj: JointTrajectory) -> str | None:
        """Why `traj` may not run, or None: checks every sample's joint positions, joint
        velocities (within VELOCITY_TOL of the limit) and TCP position (FK) in the box."""
        name = f"segment {traj.label!r}" if traj.label else "trajectory"
        problem = self._check_shapes(traj)
        if problem is not None:
            return f"{name}: {problem}"
        q_all = np.asarray(traj.q_rad, dtype=float)
        qd_all = np.asarray(traj.qd_rad_s, dtype=float)
        lo = self.limits.lower_rad - POSITION_TOL_RAD
        hi = self.limits.upper_rad + POSITION_TOL_RAD
        vmax = self.limits.velocity_rad_s * (1.0 + VELOCITY_TOL)
        # Joint checks vectorised; FK (the costly part) only up to the first joint problem.
        joint_bad = (np.any((q_all < lo) | (q_all > hi), axis=1)
                     | np.any(np.abs(qd_all) > vmax, axis=1))
        first_joint_bad = int(np.argmax(joint_bad)) if joint_bad.any() else len(q_all)
        for i in range(min(first_joint_bad + 1, len(q_all))):
            if i == first_joint_bad:
                problem = (self.check_joint_target(q_all[i])
                           or self._velocity_problem(qd_all[i], vmax))
            else:
                problem = self.check_pose(self.model.fk(q_all[i]))
            if problem is not None:
                return f"{name} sample {i} at t={traj.t_s[i]:.3f} s: {problem}"
        return None

    def _velocity_problem(self, qd: np.ndarray, vmax: np.ndarray) -> str:
        j = int(np.argmax(np.abs(qd) > vmax))
        return (f"joint {j + 1} velocity {qd[j]:.3f} rad/s over limit "
                f"{self.limits.velocity_rad_s[j]:.3f} rad/s")

    @staticmethod
    def _check_shapes(traj: JointTrajectory) -> str | None:
        t = np.asarray(traj.t_s)
        n = len(t)
        if n == 0:
            return "trajectory has no samples"
        for what, a in (("q_rad", traj.q_rad), ("qd_rad_s", traj.qd_rad_s)):
            if np.shape(a) != (n, N_JOINTS):
                return f"{what} has shape {np.shape(a)}, expected ({n}, {N_JOINTS})"
            if not np.all(np.isfinite(a)):
                return f"{what} contains non-finite values"
        if not np.all(np.isfinite(t)) or t[0] < 0 or np.any(np.diff(t) <= 0):
            return "sample times must be finite, start at or after 0 and strictly increase"
        return None
